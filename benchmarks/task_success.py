"""The task suites' bars: scripted expert, no-op and random-keyframe success per task and variation.

    python -m benchmarks.task_success [--tasks bimanual|unimanual|all|name,name] [--seeds 32]
                                      [--batch-size 64] [--compile-workers 1] [--json out.json]

For every task, one compiled rollout (render off, the task's own scene defaults) runs, for each
variation, `--seeds` episodes of the expert, of the expert's keyframes through the policy's action
discretisation (V=100 voxels, 5-degree bins: what a perfect learned policy could output), of the
no-op (hold still) and of the random-keyframe policy, each over the whole episode budget; the policy is picked per episode (`rollout.switch_policy`)
so a task compiles once. Seeds are 0..seeds-1 per variation (episode keys from `demos.episode_keys`,
the same as demo generation). Prints a Markdown table and whether each task meets the bars of the
task issues (expert and discretised expert >= 95% on every variation, no-op 0%, random < 5%); `--json` also writes the numbers.

The unit tests run the same policies on a few seeds; this is where the full 32 seeds per variation are
reported (benchmarks/RESULTS.md).
"""
from __future__ import annotations

import argparse
import functools
import json
import time

import jax
import jax.numpy as jnp
import numpy as np

import envs
from anybimanual_jax import evaluation
from anybimanual_jax import fileio
from benchmarks import compile_pool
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


def measure_task(task: str, env, run, seeds: int, batch_size: int) -> dict:
  """{policy: success rate per variation [V]} plus timings, over `seeds` seeds per variation, with
  `run` and `batch_size` from `compile_task`."""
  # Every (policy, variation, seed) episode, in fixed-size batches (the last one padded).
  jobs = [(p, v, s) for p in range(len(POLICIES)) for v in range(env.num_variations) for s in range(seeds)]
  success = np.zeros(len(jobs), bool)
  t0 = time.perf_counter()
  for start in range(0, len(jobs), batch_size):
    chunk = jobs[start:start + batch_size]
    padded = chunk + [chunk[-1]] * (batch_size - len(chunk))
    p, v, s = (np.asarray(x, np.int32) for x in zip(*padded))
    # The episode key depends on (variation, seed) only: the three policies see the same scenes.
    keys = demos.episode_keys((v * 100_000 + s).tolist())
    out = np.asarray(run(keys, jnp.asarray(v), jnp.asarray(p)))
    success[start:start + len(chunk)] = out[:len(chunk)]
  seconds = time.perf_counter() - t0
  rates = success.reshape(len(POLICIES), env.num_variations, seeds).mean(axis=-1)
  result = {"task": task, "seeds_per_variation": seeds, "variations": env.num_variations,
            "episodes": len(jobs), "seconds": seconds}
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
    r = {**measure_task(task, env, run, args.seeds, batch_size), "compile_s": compile_s}
    results.append(r)
    print(f"| {task} | {r['variations']} | {_fmt(r['expert'])} | {_fmt(r['discretized'])} | {np.mean(r['noop']):.0%} | "
          f"{np.mean(r['random']):.0%} | {'yes' if r['meets_bars'] else 'NO'} | {r['seconds']:.0f} |",
          flush=True)
    if args.json:  # after every task: a run cut short keeps what it measured
      fileio.atomic_write_text(args.json, json.dumps(
          {"device": f"{dev.platform} {dev.device_kind}", "results": results}, indent=1))

if __name__ == "__main__":
  main()
