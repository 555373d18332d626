# Call 2 (H100): issue 8's full protocol, AnyBimanual-small, the 12 Table-1 tasks, cold compile.
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader
export XLA_FLAGS=--xla_gpu_triton_gemm_any=true
timeout 560 python3 -m benchmarks.eval_speed --config experiments/configs/anybimanual.py:small --tasks bimanual_sweep_to_dustpan,handover_easy,handover_item,lift_ball,lift_tray,pick_laptop,pick_plate,press_buttons,push_box,put_in_fridge,straighten_rope,take_out_tray --batch 100 --episodes 100 --image-size 64 --max-steps 25 --repeats 0 --compile-workers 12 --json $OUT/eval_speed_small.json > $OUT/eval_speed_small.log 2>&1
echo "rc $?"; grep -v -i warp $OUT/eval_speed_small.log | tail -25; echo "end $SECONDS s"
