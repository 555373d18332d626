set -u
R=/tmp/root; mkdir -p $R/runs
tar -xJf data/carry/ab_run.tar.xz -C $R/runs; tar -xJf data/carry/ab_eval.tar.xz -C $R/runs/peract_anybimanual_20demos; tar -xJf data/carry/lang.tar.xz -C $R
nvidia-smi --query-gpu=name --format=csv,noheader; date -u
run_dir=$R/runs/peract_anybimanual_20demos
timeout 290 python3 -m experiments.evaluate --run $run_dir --tasks lift_ball,push_box,lift_tray --episodes 100 --batch 100 \
  --compile-workers 3 --image-size 64 --lang $R/lang > $OUT/evaluate_B.log 2>&1
echo "== exit $? at $SECONDS"; grep -v warp $OUT/evaluate_B.log | grep -v "^|" | tail -12
tar -cJf $OUT/ab_eval_B.tar.xz -C $run_dir eval
