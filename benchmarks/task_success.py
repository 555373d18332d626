"""The task suites' bars: scripted expert, no-op and random-keyframe success per task and variation.

    python -m benchmarks.task_success [--tasks bimanual|unimanual|all|name,name] [--seeds 32]
                                      [--batch-size 64] [--compile-workers 1] [--json out.json]
                                      [--progress-dir DIR]

For every task, one compiled rollout (render off, the task's own scene defaults) runs, for each
variation, `--seeds` episodes of the expert, of the expert's keyframes through the policy's action
discretisation (V=100 voxels, 5-degree bins: what a perfect learned policy could output), of the
no-op (hold still) and of the random-keyframe policy, each over the whole episode budget; the policy is picked per episode (`rollout.switch_policy`)
so a task compiles once. Seeds are 0..seeds-1 per variation (episode keys from `demos.episode_keys`,
the same as demo generation). Prints a Markdown table and whether each task meets the bars of the
task issues (expert and discretised expert >= 95% on every variation, no-op 0%, random < 5%); `--json` also writes the numbers.

With `--progress-dir`, every finished batch is saved there (one JSON file per task, written
atomically) with a fingerprint of the code it ran (`code_fingerprint`: the `envs` and `anybimanual_jax`
packages and this file, less the other tasks' modules); a rerun with the same arguments skips the batches already saved, so a long task can be
measured over several sittings. A file whose fingerprint, seeds, batch size or variations differ is
an error, never silently mixed in.

The unit tests run the same policies on a few seeds; this is where the full 32 seeds per variation are
reported (benchmarks/RESULTS.md).
"""
from __future__ import annotations

import argparse
import ast
import functools
import hashlib
import inspect
import os
import json
import pathlib
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

import envs
from anybimanual_jax import evaluation
from anybimanual_jax import fileio
from anybimanual_jax import compile_pool
from envs import demos
from envs import rollout
from experiments import generate_demos

EXPERT, DISCRETIZED, NOOP, RANDOM = 0, 1, 2, 3
POLICIES = ("expert", "discretized", "noop", "random")
EXPERT_BAR, RANDOM_BAR = 0.95, 0.05


def compile_task(task: str, batch_size: int, seeds: int):
  """The task's env (render off), one rollout of all four policies compiled for the batch size, and
  that size: `batch_size`, or fewer when the task has fewer (policy, variation, seed) episodes."""
  env = envs.load(task, render=False)
  batch_size = min(batch_size, len(POLICIES) * env.num_variations * seeds)
  policy = rollout.switch_policy((rollout.expert_policy,
                                  evaluation.discretized_expert_policy(evaluation.VoxelSpec()),
                                  rollout.noop_policy, rollout.random_policy))
  run = jax.jit(lambda keys, variations, index: rollout.rollout(
      env, policy, keys, variations, policy_index=index)["success"])
  index = jnp.zeros(batch_size, jnp.int32)
  return env, run.lower(demos.episode_keys(list(range(batch_size))), index, index).compile(), batch_size


def _task_module_files(root: pathlib.Path) -> set[pathlib.Path]:
  """The task modules (one task each) under `root`/tasks/<suite>/: the files a task's fingerprint
  leaves out unless they are its own or imported by it."""
  return {f for f in root.glob("tasks/*/*.py") if not f.name.startswith("_")}


def _imported_task_files(path: pathlib.Path, envs_root: pathlib.Path,
                         task_files: set[pathlib.Path]) -> set[pathlib.Path]:
  """`path` and, transitively, the task modules it imports (`from envs.tasks.S import name`,
  `from envs.tasks.S.name import ...`, `import envs.tasks.S.name`)."""
  seen, todo = set(), [path]
  while todo:
    f = todo.pop()
    if f in seen:
      continue
    seen.add(f)
    candidates = []
    for node in ast.walk(ast.parse(f.read_text())):
      if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("envs."):
        candidates += [node.module] + [f"{node.module}.{a.name}" for a in node.names]
      elif isinstance(node, ast.Import):
        candidates += [a.name for a in node.names if a.name.startswith("envs.")]
    for name in candidates:
      module_file = envs_root.joinpath(*name.split(".")[1:]).with_suffix(".py")
      if module_file in task_files:
        todo.append(module_file)
  return seen


def code_fingerprint(task_module_file: str | os.PathLike | None = None) -> str:
  """sha256 over the relative paths and contents of the files a task's success depends on: this
  file, every file of the `anybimanual_jax` and `envs` packages (caches excluded) except the other
  tasks' modules; with `task_module_file` None, every task module too. A fix to one task therefore
  leaves the saved batches of the others valid."""
  this = pathlib.Path(__file__).resolve()
  files = [(this, this.parent.parent)]
  for package in (envs, evaluation):
    root = pathlib.Path(package.__file__).resolve().parent
    files += [(f, root.parent) for f in root.rglob("*")]
  envs_root = pathlib.Path(envs.__file__).resolve().parent
  left_out = set()
  if task_module_file is not None:
    task_files = _task_module_files(envs_root)
    left_out = task_files - _imported_task_files(pathlib.Path(task_module_file).resolve(), envs_root, task_files)
  digest = hashlib.sha256()
  for path, anchor in sorted(files):
    if path.is_file() and "__pycache__" not in path.parts and path not in left_out:
      digest.update(str(path.relative_to(anchor)).encode() + b"\0" + path.read_bytes() + b"\0")
  return digest.hexdigest()


def _load_progress(path: pathlib.Path, header: dict) -> list[bool]:
  """The saved successes of the finished batches in `path` ([] when there is none); an error when the
  file was written for other arguments or other code."""
  if not path.exists():
    return []
  try:
    saved = json.loads(path.read_text())
    done = saved["success"]
  except (ValueError, KeyError, TypeError) as e:
    raise ValueError(f"{path}: not a task_success progress file ({e}); delete it to start over") from e
  for key, value in header.items():
    if saved.get(key) != value:
      raise ValueError(f"{path}: saved with {key}={saved.get(key)!r}, this run has {value!r}; "
                       "delete the file to start over, or rerun with the arguments and code it was saved with")
  if not isinstance(done, list) or len(done) > header["episodes"]:
    raise ValueError(f"{path}: field 'success' must be a list of at most {header['episodes']} booleans")
  return [bool(x) for x in done]


def _task_file(env) -> str | None:
  """The source file of `env`'s task class (None for an env without one, as in the unit tests)."""
  task = getattr(env, "task", None)
  return None if task is None else inspect.getsourcefile(type(task))


def measure_task(task: str, env, run, seeds: int, batch_size: int,
                 progress_path: str | pathlib.Path | None = None) -> dict:
  """{policy: success rate per variation [V]} plus timings, over `seeds` seeds per variation, with
  `run` and `batch_size` from `compile_task`. With `progress_path`, the successes so far are saved
  there after every batch, and batches already saved there are not run again."""
  # Every (policy, variation, seed) episode, in fixed-size batches (the last one padded).
  jobs = [(p, v, s) for p in range(len(POLICIES)) for v in range(env.num_variations) for s in range(seeds)]
  success = np.zeros(len(jobs), bool)
  first = 0
  if progress_path is not None:
    progress_path = pathlib.Path(progress_path)
    header = {"task": task, "seeds_per_variation": seeds, "variations": env.num_variations,
              "batch_size": batch_size, "episodes": len(jobs), "policies": list(POLICIES),
              "code": code_fingerprint(_task_file(env))}
    done = _load_progress(progress_path, header)
    first = len(done)
    success[:first] = done
    if first:
      print(f"{task}: resuming from {progress_path}: {first} of {len(jobs)} episodes saved",
            file=sys.stderr, flush=True)
  t0 = time.perf_counter()
  for start in range(first, len(jobs), batch_size):
    chunk = jobs[start:start + batch_size]
    padded = chunk + [chunk[-1]] * (batch_size - len(chunk))
    p, v, s = (np.asarray(x, np.int32) for x in zip(*padded))
    # The episode key depends on (variation, seed) only: the three policies see the same scenes.
    keys = demos.episode_keys((v * 100_000 + s).tolist())
    out = np.asarray(run(keys, jnp.asarray(v), jnp.asarray(p)))
    success[start:start + len(chunk)] = out[:len(chunk)]
    end = start + len(chunk)
    if progress_path is not None:
      fileio.atomic_write_text(progress_path, json.dumps(
          {**header, "success": success[:end].astype(int).tolist()}))
    print(f"{task}: {end}/{len(jobs)} episodes ({POLICIES[chunk[0][0]]}...{POLICIES[chunk[-1][0]]}), "
          f"{time.perf_counter() - t0:.0f} s", file=sys.stderr, flush=True)
  seconds = time.perf_counter() - t0
  rates = success.reshape(len(POLICIES), env.num_variations, seeds).mean(axis=-1)
  result = {"task": task, "seeds_per_variation": seeds, "variations": env.num_variations,
            "episodes": len(jobs), "seconds": seconds, "episodes_resumed": first}
  for i, name in enumerate(POLICIES):
    result[name] = rates[i].tolist()
  result["meets_bars"] = bool((rates[EXPERT] >= EXPERT_BAR).all()
                              and (rates[DISCRETIZED] >= EXPERT_BAR).all() and (rates[NOOP] == 0).all()
                              and rates[RANDOM].mean() < RANDOM_BAR)
  return result


def _fmt(rates: list[float]) -> str:
  if len(rates) == 1:
    return f"{rates[0]:.0%}"
  return f"min {min(rates):.0%} / mean {np.mean(rates):.0%}"


def main(argv=None) -> None:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--tasks", default="all", help="bimanual, unimanual, all, or names (comma-separated)")
  parser.add_argument("--seeds", type=int, default=32, help="episodes per variation and policy")
  parser.add_argument("--batch-size", type=int, default=64)
  parser.add_argument("--compile-workers", type=int, default=1, help="tasks compiled at once (threads)")
  parser.add_argument("--json", default=None, help="also write the numbers to this JSON file")
  parser.add_argument("--progress-dir", default=None,
                      help="save every finished batch here (TASK.json) and resume from what is saved")
  args = parser.parse_args(argv)
  if args.seeds < 1 or args.batch_size < 1:
    parser.error("--seeds and --batch-size must be >= 1")
  tasks = generate_demos.parse_suites(args.tasks)
  dev = jax.devices()[0]
  print(f"device: {dev.platform} {dev.device_kind}; {args.seeds} seeds per variation and policy, "
        f"whole episode budget, batch {args.batch_size}\n")
  print("| task | variations | expert (per variation) | discretised expert | no-op | random | bars met | seconds |")
  print("|---|---:|---|---|---:|---:|:---:|---:|")
  compiled = compile_pool.build_all(
      {t: functools.partial(compile_task, t, args.batch_size, args.seeds) for t in tasks},
      args.compile_workers)
  results = []
  for task, ((env, run, batch_size), compile_s) in compiled.items():
    progress = None if args.progress_dir is None else pathlib.Path(args.progress_dir) / f"{task}.json"
    r = {**measure_task(task, env, run, args.seeds, batch_size, progress), "compile_s": compile_s}
    results.append(r)
    print(f"| {task} | {r['variations']} | {_fmt(r['expert'])} | {_fmt(r['discretized'])} | {np.mean(r['noop']):.0%} | "
          f"{np.mean(r['random']):.0%} | {'yes' if r['meets_bars'] else 'NO'} | {r['seconds']:.0f}"
          f"{f' (this sitting; {resumed} episodes resumed)' if (resumed := r['episodes_resumed']) else ''} |",
          flush=True)
    if args.json:  # after every task: a run cut short keeps what it measured
      fileio.atomic_write_text(args.json, json.dumps(
          {"device": f"{dev.platform} {dev.device_kind}", "results": results}, indent=1))

if __name__ == "__main__":
  main()
