#!/usr/bin/env bash
# Issue 8's first results on one GPU, in calls that each fit the device's 10 minutes:
#
#   bash scripts/gpu_first_results.sh ROOT [SECONDS] [STEPS]
#
# ROOT holds (or gets) the reproduce layout (experiments/reproduce.py): demos/ (bimanual, 20 per task),
# demos_uni/ (unimanual, 20 per task), lang/, pretrain/, runs/<row>_20demos/. Demos found there are used
# as they are (they may be generated elsewhere, e.g. on a CPU, and carried in); the rest is made here.
# Two reproduce processes share the GPU: PerAct2 (trained from scratch) and PerAct + AnyBimanual (the
# small unimanual PerAct pretrained on every unimanual task, then transferred), the same STEPS
# (default 3000) at the small variant's batch 8 for each, then evaluated on 100 episodes per task.
# Every stage resumes, so a call cut short by SECONDS (default 540) is continued by the next one. When
# both rows are done, a last reproduce writes ROOT/table1.md with both. Logs: ROOT/logs/.
set -u
root=${1:?ROOT}; budget=${2:-540}; steps=${3:-3000}
end=$((SECONDS + budget))
left() { echo $((end - SECONDS > 1 ? end - SECONDS : 1)); }
mkdir -p "$root/logs"
args=(--table 1 --variant small --out "$root" --tasks lift_ball,push_box,handover_easy --uni-tasks all
      --demos 20 --uni-demos 20 --episodes 100 --batch 100 --compile-workers 3
      --set "train.num_steps=$steps" --set train.checkpoint_every=500 --set train.keep_checkpoints=1)
# Two processes on one GPU: each may take under half of its memory.
export XLA_PYTHON_CLIENT_MEM_FRACTION=0.45
pids=()
for row in peract2 peract_anybimanual; do
  timeout "$(left)" python3 -m experiments.reproduce "${args[@]}" --rows "$row" \
    > "$root/logs/$row.$(date +%H%M%S).log" 2>&1 &
  pids+=($!)
done
status=0
for pid in "${pids[@]}"; do wait "$pid" || status=$?; done
echo "rows finished with status $status after $SECONDS s"
if [ "$status" = 0 ]; then
  timeout "$(left)" python3 -m experiments.reproduce "${args[@]}" --rows peract2,peract_anybimanual \
    > "$root/logs/table.log" 2>&1 && cat "$root/table1.md"
fi
exit "$status"
