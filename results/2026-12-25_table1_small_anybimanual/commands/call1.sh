# Issue 8/10 in one call: pretrain (18 unimanual tasks) + AnyBimanual transfer training (12 tasks) in
# one process; three evaluation processes compile their 4 tasks' rollouts from the run's config while
# it trains, then evaluate the step-2000 checkpoint. Outputs to $OUT.
set -u
R=/tmp/root; mkdir -p $R/logs
tar -xJf data/carry/inputs.tar.xz -C $R
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader | tee $OUT/card.txt
date -u | tee -a $OUT/card.txt
run_dir=$R/runs/peract_anybimanual_20demos
XLA_PYTHON_CLIENT_MEM_FRACTION=0.4 python3 -m experiments.reproduce --table 1 --variant small --out $R \
  --uni-tasks all --demos 20 --uni-demos 20 --episodes 100 --batch 100 --compile-workers 1 \
  --set train.num_steps=2000 --set train.checkpoint_every=500 --set train.keep_checkpoints=1 \
  --rows peract_anybimanual > $R/logs/train.log 2>&1 &
train_pid=$!
groups=(bimanual_sweep_to_dustpan,press_buttons,handover_easy,lift_ball
        straighten_rope,pick_plate,handover_item,push_box
        take_out_tray,put_in_fridge,pick_laptop,lift_tray)
pids=()
for i in 0 1 2; do
  XLA_PYTHON_CLIENT_PREALLOCATE=false python3 data/carry/evaldrv.py $run_dir $R/lang ${groups[$i]} 4 2000 64 \
    > $R/logs/eval$i.log 2>&1 &
  pids+=($!)
done
while kill -0 $train_pid 2>/dev/null && [ ! -d $run_dir/checkpoints/2000 ] && [ $SECONDS -lt 450 ]; do sleep 2; done
echo "== checkpoint 2000 at $SECONDS s"; sleep 3; kill $train_pid 2>/dev/null; wait $train_pid 2>/dev/null
grep -v warp $R/logs/train.log | tail -8
XLA_PYTHON_CLIENT_PREALLOCATE=false python3 $R/strip.py $run_dir /tmp/ship/peract_anybimanual_20demos 2>&1 | tail -1
tar -cJf $OUT/ab_run.tar.xz -C /tmp/ship peract_anybimanual_20demos
echo "== shipped at $SECONDS s"
while [ $SECONDS -lt 560 ]; do
  alive=0; for p in "${pids[@]}"; do kill -0 $p 2>/dev/null && alive=1; done
  [ $alive = 0 ] && break; sleep 2
done
echo "== evals stopped waiting at $SECONDS s"
for i in 0 1 2; do grep -v warp $R/logs/eval$i.log | grep -v "^|" | tail -8; done
[ -d $run_dir/eval ] && tar -cJf $OUT/ab_eval.tar.xz -C $run_dir eval
tar -cJf $OUT/logs.tar.xz -C $R logs pretrain/metrics.jsonl pretrain/config.json
ls -la $OUT; echo "end $SECONDS"
