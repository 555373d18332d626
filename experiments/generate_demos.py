"""Generate scripted expert demos for bimanual (or unimanual) tasks and write the demo dataset.

    python -m experiments.generate_demos --tasks push_box,lift_ball --episodes 100 --out data/demos
    python -m experiments.generate_demos --tasks all --episodes 100 --out data/demos

For each task, seeds seed_offset, seed_offset + 1, ... are run in batches (variation = seed mod the
number of variations) until `--episodes` successful demos exist; failed expert episodes are skipped
and counted. The expert's success rate per task is printed and stored in the manifest. Already
written episodes (same seed) are kept, so an interrupted run resumes where it stopped (the stored
success rate then counts the seeds of all runs).

`--workers N` runs the tasks in N separate processes at once, each compiling and generating its own
tasks (a task's compile takes minutes on a GPU host, its 100 demos seconds). Processes, not threads:
tracing an MJX rollout is Python holding the GIL, so threads would trace one task at a time. On one
GPU the processes share its memory: each gets XLA_PYTHON_CLIENT_MEM_FRACTION = 0.9 / N unless that is
set.
"""
from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time

import jax.numpy as jnp
import tqdm

import envs
from envs import demos


def parse_tasks(spec: str, kind: str = "bimanual") -> list[str]:
  known = envs.ALL_BIMANUAL_TASKS if kind == "bimanual" else envs.ALL_UNIMANUAL_TASKS
  if spec == "all":
    return list(known)
  tasks = [t.strip() for t in spec.split(",") if t.strip()]
  unknown = [t for t in tasks if t not in envs.REGISTRY]
  if unknown:
    raise SystemExit(f"--tasks: unknown tasks {unknown}; known {kind} tasks: {list(known)}")
  return tasks


def parse_suites(spec: str) -> list[str]:
  """`bimanual`, `unimanual`, `all` (both suites, bimanual first) or comma-separated task names."""
  if spec in ("bimanual", "unimanual"):
    return parse_tasks("all", kind=spec)
  if spec == "all":
    return parse_tasks("all", "bimanual") + parse_tasks("all", "unimanual")
  return parse_tasks(spec)


def generate_task(task: str, episodes: int, out: str, image_size: int, batch_size: int,
                  seed_offset: int = 0, max_attempts_factor: int = 3) -> dict:
  env = envs.load(task, camera={"height": image_size, "width": image_size})
  task_dir = os.path.join(out, task)
  try:
    manifest = demos.read_manifest(task_dir)
    if manifest["camera"] != demos.camera_manifest(env):
      raise SystemExit(f"{task_dir}: existing demos use camera {manifest['camera']}; choose another --out")
  except FileNotFoundError:
    manifest = demos.new_manifest(env)
  done_seeds = {e["seed"] for e in manifest["episodes"]}
  run = demos.make_expert_rollout(env)
  tried = failed = 0
  seed = seed_offset
  max_seed = seed_offset + max_attempts_factor * episodes
  bar = tqdm.tqdm(total=episodes, initial=min(len(done_seeds), episodes), desc=task, unit="demo")
  start = time.time()
  while len(manifest["episodes"]) < episodes and seed < max_seed:
    seeds = []
    while len(seeds) < batch_size and seed < max_seed:
      if seed not in done_seeds:
        seeds.append(seed)
      seed += 1
    if not seeds:
      break
    padded = seeds + [seeds[-1]] * (batch_size - len(seeds))       # one compiled batch shape
    variations = demos.balanced_variations(padded, env.num_variations)
    result = run(demos.episode_keys(padded), jnp.asarray(variations))
    new, success = demos.to_episodes(env, result, seeds, variations[: len(seeds)])
    tried += len(seeds)
    failed += int(len(seeds) - success[: len(seeds)].sum())
    for ep in new[: episodes - len(manifest["episodes"])]:
      demos.write_episode(task_dir, ep, manifest)
      done_seeds.add(ep.seed)
      bar.update(1)
  bar.close()
  # The expert's success rate counts every seed tried for this dataset, over resumed runs too.
  before = manifest.get("expert_success_rate") or {"tried": 0, "succeeded": 0}
  total, succeeded = before["tried"] + tried, before["succeeded"] + tried - failed
  rate = succeeded / max(total, 1)
  if tried or "expert_success_rate" not in manifest:
    manifest["expert_success_rate"] = {"tried": total, "succeeded": succeeded, "rate": rate}
    demos.write_manifest(task_dir, manifest)
  info = demos.describe(manifest)
  info.update(expert_success=rate, tried=total, seconds=time.time() - start)
  return info


def run_workers(tasks: list[str], task_args: list[str], workers: int) -> None:
  """Runs `python -m experiments.generate_demos TASK_ARGS --tasks T` for every task, `workers` at a
  time; raises SystemExit naming the tasks whose process failed (after all have run). Interrupted,
  it terminates the running processes."""
  env = dict(os.environ, TQDM_DISABLE="1")
  env.setdefault("XLA_PYTHON_CLIENT_MEM_FRACTION", f"{0.9 / min(workers, len(tasks)):.3f}")
  pending, running, failed = list(tasks), {}, []
  try:
    while pending or running:
      while pending and len(running) < workers:
        task = pending.pop(0)
        running[task] = subprocess.Popen(
            [sys.executable, "-m", "experiments.generate_demos", *task_args, "--tasks", task], env=env)
      for task, proc in list(running.items()):
        if proc.poll() is not None:
          del running[task]
          if proc.returncode != 0:
            failed.append(f"{task} (exit {proc.returncode})")
      time.sleep(0.2)
  finally:   # interrupted (Ctrl-C): stop the children; their episodes are written atomically
    for proc in running.values():
      proc.terminate()
  if failed:
    raise SystemExit(f"generate_demos: the processes of these tasks failed: {', '.join(failed)}")


def main(argv=None) -> None:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--tasks", default="all", help="comma-separated task names, or 'all'")
  parser.add_argument("--kind", default="bimanual", choices=("bimanual", "unimanual"),
                      help="which task set 'all' means")
  parser.add_argument("--episodes", type=int, default=100)
  parser.add_argument("--out", default="data/demos")
  parser.add_argument("--image-size", type=int, default=128)
  parser.add_argument("--batch-size", type=int, default=32)
  parser.add_argument("--seed-offset", type=int, default=0)
  parser.add_argument("--workers", type=int, default=1,
                      help="tasks generated at once, each in its own process (see the module docstring)")
  args = parser.parse_args(argv)
  if min(args.episodes, args.batch_size, args.image_size, args.workers) < 1:
    raise SystemExit("--episodes, --batch-size, --image-size and --workers must be >= 1")
  tasks = parse_tasks(args.tasks, args.kind)
  if args.workers > 1 and len(tasks) > 1:
    start = time.time()
    run_workers(tasks, ["--kind", args.kind, "--episodes", str(args.episodes), "--out", args.out,
                        "--image-size", str(args.image_size), "--batch-size", str(args.batch_size),
                        "--seed-offset", str(args.seed_offset)], args.workers)
    print(f"{len(tasks)} tasks in {time.time() - start:.0f} s ({args.workers} processes at once)")
    return
  for task in tasks:
    info = generate_task(task, args.episodes, args.out, args.image_size, args.batch_size,
                         args.seed_offset)
    print(f"{task}: {info['episodes']} demos ({info['keyframes']} keyframes, "
          f"{info['bytes_per_keyframe'] / 1e6:.2f} MB per keyframe); expert success "
          f"{100 * info['expert_success']:.1f}% of {info['tried']} seeds; {info['seconds']:.0f} s")


if __name__ == "__main__":
  main()
