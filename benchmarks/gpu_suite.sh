#!/usr/bin/env bash
# The GPU benchmarks of benchmarks/RESULTS.md, in stages that each fit one 10-minute device call.
#
#   bash benchmarks/gpu_suite.sh OUT_DIR STAGE [SECONDS] [TASKS]
#
# STAGE train:   train_speed at batch 4 in bf16, PerAct2-paper and AnyBimanual-paper in one run, compiled
#                together and timed one after the other (issue 6's overhead; the two compiles take
#                2-3 minutes each on an H100 or H200);
#       train_official: the same with AnyBimanual's '+official' switches (a PerAct2-style backbone, as
#                the official code whose 5% overhead issue 6 quotes);
#       train_fp32: the same in fp32;
#       train_b16: PerAct2-paper at batch 16, bf16 and fp32 (issue 5).
#       sim:     demo_speed (100 demos of every task, 128 px) and eval_speed (small policy, all tasks,
#                100 episodes x 25 keyframes; the paper policy on one task), tasks compiled 12
#                at a time.
#       eval:    eval_speed: the full protocol (AnyBimanual-small, every bimanual task, 100 episodes
#                x 25 keyframes in one batch, 64 px as the small runs), cold then again with JAX's
#                persistent compilation cache warm; AnyBimanual-paper on TASKS' first task (128 px,
#                batch 50), after the small one (compiled beside it, it ran out of GPU memory).
#       success: task_success, every task, 32 seeds per variation and policy.
#       render:  render_speed at 64 and 256 envs (128 px, V = 100), the task-free scene and the `empty`
#                task's (issue 2's target scene: three cubes more), alternating, three times each.
#       eval_paper: eval_speed of AnyBimanual-`paper` alone on TASKS' first task (lift_ball for all):
#                one batch of 50 episodes x 25 keyframes at 128 px after compile (issue 8's `paper` row).
#       scaling: train_speed data-parallel over 1, 2, 4, 8 GPUs (as many as the host has), PerAct2- and
#                AnyBimanual-`paper`, batch 4 per GPU in bf16 (issue 11), then one GPU at the largest
#                global batch, whose final loss the largest mesh's must match. NVLink multicast off.
# TASKS (sim and success; default all) is a suite name or comma-separated task names: compiling all 30
# tasks takes most of a call, so these stages are run a part at a time.
# SECONDS bounds the whole stage (default 540): each benchmark gets what is left, and every benchmark
# writes its JSON after each configuration or task, so a stage cut short keeps what it measured.
# Logs and JSON files go to OUT_DIR.
set -u
out=${1:?OUT_DIR}; stage=${2:?STAGE}; budget=${3:-540}; tasks=${4:-all}
mkdir -p "$out"
end=$((SECONDS + budget))
left() { echo $((end - SECONDS > 1 ? end - SECONDS : 1)); }
run() {  # run NAME ARGS...: python -m ARGS, bounded by the time left, output to OUT/NAME.log
  local name=$1; shift
  echo "== $name ($(left) s left): $*"
  timeout "$(left)" python3 -m "$@" > "$out/$name.log" 2>&1
  echo "== $name exit $?"; tail -n 25 "$out/$name.log"
}
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader || true
case $stage in
  train)  # AnyBimanual against its PerAct2 baseline, in one run: compiled together, timed in turn
    run train_pair_b4_bf16 benchmarks.train_speed --kind peract2,anybimanual --variant paper \
      --batch 4 --precision bfloat16 --compile-together --out "$out/train_pair_b4_bf16.json" ;;
  train_official)
    run train_official_pair_b4_bf16 benchmarks.train_speed --kind peract2,anybimanual \
      --variant paper,paper+official --batch 4 --precision bfloat16 --compile-together \
      --out "$out/train_official_pair_b4_bf16.json" ;;
  train_fp32)
    run train_pair_b4_fp32 benchmarks.train_speed --kind peract2,anybimanual --variant paper \
      --batch 4 --precision float32 --compile-together --out "$out/train_pair_b4_fp32.json" ;;
  train_b16)
    run train_peract2_b16 benchmarks.train_speed --kind peract2 --variant paper --batch 16 \
      --precision bfloat16,float32 --out "$out/train_peract2_b16.json" ;;
  sim)
    run demo_speed benchmarks.demo_speed --tasks "$tasks" --episodes 100 --batch-size 100 --image-size 128 \
      --compile-workers 12 --json "$out/demo_speed.json"
    run eval_speed benchmarks.eval_speed --config experiments/configs/peract2.py:small --tasks "$tasks" \
      --batch 50 --episodes 100 --image-size 128 --max-steps 25 --compile-workers 12 \
      --json "$out/eval_speed.json"
    run eval_speed_paper benchmarks.eval_speed --config experiments/configs/peract2.py:paper \
      --tasks lift_ball --batch 50 --episodes 100 --image-size 128 --max-steps 25 \
      --json "$out/eval_speed_paper.json" ;;
  eval)
    export JAX_COMPILATION_CACHE_DIR=/tmp/anybimanual_eval_cache
    paper_task=${tasks%%,*}; [ "$paper_task" = all ] && paper_task=lift_ball
    small=(benchmarks.eval_speed --config experiments/configs/anybimanual.py:small --tasks all --batch 100
           --episodes 100 --image-size 64 --max-steps 25 --repeats 0 --compile-workers 12)
    paper=(benchmarks.eval_speed --config experiments/configs/anybimanual.py:paper --tasks "$paper_task"
           --batch 50 --episodes 100 --image-size 128 --max-steps 25 --repeats 1)
    run eval_speed_small "${small[@]}" --json "$out/eval_speed_small.json"
    run eval_speed_paper "${paper[@]}" --json "$out/eval_speed_paper.json"
    run eval_speed_small_warm "${small[@]}" --json "$out/eval_speed_small_warm.json" ;;
  render)
    for i in 1 2 3; do
      for scene in real empty; do
        run "render_speed_${scene}_$i" benchmarks.render_speed --scene "$scene" --batch 64,256 --height 128 \
          --width 128 --voxel-size 100 --repeats 7
      done
    done ;;
  eval_paper)
    paper_task=${tasks%%,*}; [ "$paper_task" = all ] && paper_task=lift_ball
    run eval_speed_paper benchmarks.eval_speed --config experiments/configs/anybimanual.py:paper \
      --tasks "$paper_task" --batch 50 --episodes 50 --image-size 128 --max-steps 25 --repeats 1 \
      --json "$out/eval_speed_paper.json" ;;
  scaling)
    export NCCL_NVLS_ENABLE=0
    gpus=$(nvidia-smi -L | wc -l); counts=1; top=1
    for n in 2 4 8; do [ "$n" -le "$gpus" ] && counts="$counts,$n" && top=$n; done
    run scaling benchmarks.train_speed --kind peract2,anybimanual --variant paper --batch 4 \
      --precision bfloat16 --devices "$counts" --out "$out/scaling.json"
    run scaling_one_gpu benchmarks.train_speed --kind peract2,anybimanual --variant paper \
      --batch $((4 * top)) --precision bfloat16 --devices 1 --out "$out/scaling_one_gpu.json" ;;
  success)
    # Every finished batch is saved under progress/ (one file per task), packed into one archive at
    # the end since a call returns at most 8 files.
    run task_success benchmarks.task_success --tasks "$tasks" --seeds 32 --batch-size 512 \
      --compile-workers 12 --json "$out/task_success.json" --progress-dir "$out/progress"
    tar -czf "$out/progress.tgz" -C "$out" progress && rm -rf "$out/progress" ;;
  *) echo "unknown stage $stage (train, train_official, train_fp32, train_b16, sim, eval, success, render,"
     echo "eval_paper, scaling)"; exit 2 ;;
esac
