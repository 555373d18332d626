#!/usr/bin/env bash
# Issue 8's first results on one GPU, in calls that each fit the device's 10 minutes:
#
#   bash scripts/gpu_first_results.sh ROOT [SECONDS] [STEPS] [ROWS] [TASKS]
#
# ROOT holds (or gets) the reproduce layout (experiments/reproduce.py): demos/ (bimanual, 20 per task),
# demos_uni/ (unimanual, 20 per task), lang/, pretrain/, runs/<row>_20demos/. Demos found there are used
# as they are (they may be generated elsewhere, e.g. on a CPU, and carried in); the rest is made here.
# ROWS (default peract2,peract_anybimanual): PerAct2 (trained from scratch) and PerAct + AnyBimanual
# (the small unimanual PerAct pretrained on every unimanual task, then transferred), the same STEPS
# (default 3000) at the small variant's batch 8 for each, then evaluated on 100 episodes per task of
# TASKS (default lift_ball,push_box,handover_easy; `all` = the 12 of Table 1). Each row is one
# reproduce process; with two rows the processes share the GPU (each under half of its memory). A row
# compiles its evaluation rollouts while it trains (reproduce with --compile-workers > 1).
# Every stage resumes (an evaluation after its last finished task), so a call cut short by SECONDS
# (default 540) is continued by the next one on the same machine (ROOT kept). When
# every row is done, a last reproduce writes ROOT/table1.md. Rows run in separate calls: gather their
# run directories into one ROOT and write the table with `experiments.reproduce ... --table-only`.
# Logs: ROOT/logs/.
set -u
root=${1:?ROOT}; budget=${2:-540}; steps=${3:-3000}
rows=${4:-peract2,peract_anybimanual}; tasks=${5:-lift_ball,push_box,handover_easy}
end=$((SECONDS + budget))
left() { echo $((end - SECONDS > 1 ? end - SECONDS : 1)); }
mkdir -p "$root/logs"
IFS=, read -r -a row_list <<< "$rows"
workers=$((12 / ${#row_list[@]}))
args=(--table 1 --variant small --out "$root" --uni-tasks all
      --demos 20 --uni-demos 20 --episodes 100 --batch 100 --compile-workers "$workers"
      --set "train.num_steps=$steps" --set train.checkpoint_every=500 --set train.keep_checkpoints=1)
[ "$tasks" = all ] || args+=(--tasks "$tasks")
if [ "${#row_list[@]}" -gt 1 ]; then
  export XLA_PYTHON_CLIENT_MEM_FRACTION=0.45   # two processes on one GPU
fi
pids=()
for row in "${row_list[@]}"; do
  timeout "$(left)" python3 -m experiments.reproduce "${args[@]}" --rows "$row" \
    > "$root/logs/$row.$(date +%H%M%S).log" 2>&1 &
  pids+=($!)
done
status=0
for pid in "${pids[@]}"; do wait "$pid" || status=$?; done
echo "rows finished with status $status after $SECONDS s"
if [ "$status" = 0 ]; then
  timeout "$(left)" python3 -m experiments.reproduce "${args[@]}" --rows "$rows" \
    > "$root/logs/table.log" 2>&1 && cat "$root/table1.md"
fi
exit "$status"
