# Call 1 (H100): issue 3 (six tasks, 100 demos each, --workers 6, alone), then issue 9 demo_speed beside
# two lift_ball compile tests (XLA flags), then the render A/B of issue 2 if time is left.
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader
T=--xla_gpu_triton_gemm_any=true
echo "== issue3 start $(date +%T)"
s0=$SECONDS
XLA_FLAGS=$T timeout 200 python3 -m experiments.generate_demos --tasks push_box,lift_ball,lift_tray,press_buttons,handover_item,handover_easy --episodes 100 --batch-size 100 --image-size 128 --workers 6 --out /tmp/d3 > $OUT/issue3_generate_demos.log 2>&1
echo "== issue3 rc $? wall $((SECONDS - s0)) s $(date +%T)"; grep -v -i warp $OUT/issue3_generate_demos.log | tail -8
du -sh /tmp/d3; ls /tmp/d3/*/ | head -3
ds() { name=$1; flags=$2; frac=$3; shift 3; echo "== start $name $(date +%T)"; XLA_PYTHON_CLIENT_MEM_FRACTION=$frac XLA_FLAGS="$flags" timeout 240 python3 -m benchmarks.demo_speed --episodes 100 --batch-size 100 --image-size 128 --json $OUT/$name.json "$@" > $OUT/$name.log 2>&1; echo "== end $name rc $? $(date +%T)"; }
ds demo_speed_issue9 "$T" 0.25 --tasks take_out_tray,put_item_in_drawer --compile-workers 2 &
ds flags_triton "$T" 0.15 --tasks lift_ball &
ds flags_triton_autotune0 "$T --xla_gpu_autotune_level=0" 0.15 --tasks lift_ball &
ds flags_triton_nofusionautotuner "$T --xla_gpu_experimental_enable_fusion_autotuner=false" 0.15 --tasks lift_ball &
ds flags_none "" 0.15 --tasks lift_ball &
wait
for f in $OUT/demo_speed_issue9.log $OUT/flags_*.log; do echo "## $f"; grep -v -i warp $f | tail -5; done
export XLA_FLAGS=$T
echo "== render A/B at $SECONDS s"
rs() { echo "# $1 $(date +%T)" >> $OUT/render_speed_ab.txt; timeout 100 python3 -m benchmarks.render_speed --scene real --batch 64 --height 128 --width 128 --voxel-size 100 --repeats 7 2>&1 | grep -v -i warp >> $OUT/render_speed_ab.txt; }
if [ $SECONDS -lt 330 ]; then
  rs "per-type reduce (new)"
  cp envs/cameras.py /tmp/cameras_new.py; cp data/ab/cameras_old.py envs/cameras.py
  rs "concatenated [R, G] reduce (13941a6)"
  cp /tmp/cameras_new.py envs/cameras.py
  [ $SECONDS -lt 480 ] && rs "per-type reduce (new), again"
  cat $OUT/render_speed_ab.txt
fi
(cd $OUT && tar czf logs.tgz *.log && rm -f *.log); ls $OUT; echo "end $SECONDS s"
