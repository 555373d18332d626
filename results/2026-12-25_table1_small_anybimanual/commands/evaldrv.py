"""Compile a group of tasks' evaluation rollouts as soon as the run's config exists (from the config
alone, while the run trains in another process), then wait for checkpoint STEP and evaluate them."""
import os, sys, time
from experiments import evaluate
from anybimanual_jax.training import train as train_lib

run_dir, lang_dir, tasks, workers, step, size = sys.argv[1], sys.argv[2], sys.argv[3].split(","), \
    int(sys.argv[4]), sys.argv[5], int(sys.argv[6])
t0 = time.time()
while not os.path.exists(os.path.join(run_dir, train_lib.CONFIG_FILE)):
  time.sleep(2)
print(f"config found after {time.time() - t0:.0f} s", flush=True)
config = train_lib.read_config(run_dir)
lang, bank = evaluate.task_language(tasks, config, lang_dir)
t1 = time.time()
compiled = evaluate.compile_rollouts(config, tasks, lang, bank, (size, size), None, 100, workers)
print(f"compiled {tasks} in {time.time() - t1:.0f} s (at {time.time() - t0:.0f} s)", flush=True)
while not os.path.isdir(os.path.join(run_dir, train_lib.CHECKPOINT_DIR, step)):
  time.sleep(2)
time.sleep(5)
print(f"checkpoint {step} found at {time.time() - t0:.0f} s", flush=True)
evaluate.main(["--run", run_dir, "--tasks", ",".join(tasks), "--episodes", "100", "--batch", "100",
               "--image-size", str(size), "--lang", lang_dir], compiled)
print(f"done at {time.time() - t0:.0f} s", flush=True)
