"""Demo generation speed: demos per minute per task (batched expert rollouts with six cameras).

    python -m benchmarks.demo_speed [--tasks all|bimanual|unimanual|names] [--episodes 100]
        [--batch-size 100] [--image-size 128] [--compile-workers 1] [--json rows.json]

For each task: compile the batched expert rollout once (timed separately; `--compile-workers` tasks
at a time), run it once untimed, then time generating
`--episodes` episodes (seeds 0..N-1, balanced variations) including the transfer of the recorded
observations to the host and their conversion to the storage dtypes (not the disk writes). Reports the
expert's success rate on those seeds and the physics substeps simulated per second (every episode of a
batch runs the expert's `num_expert_steps` keyframes; rendering included), and prints a Markdown table.
"""
from __future__ import annotations

import argparse
import functools
import json
import os
import time

import jax
import jax.numpy as jnp

import envs
from anybimanual_jax import fileio
from anybimanual_jax import compile_pool
from envs import demos
from experiments import generate_demos


def compile_task(task: str, batch_size: int, image_size: int):
  """(env, its batched expert rollout compiled for `batch_size` episodes, {lower_s, xla_compile_s}).

  lower_s is tracing and lowering to StableHLO (Python, holding the GIL); xla_compile_s is XLA's
  compile of the lowered module (autotuning included on a GPU).
  """
  env = envs.load(task, camera={"height": image_size, "width": image_size})
  seeds = list(range(batch_size))
  t0 = time.perf_counter()
  lowered = demos.make_expert_rollout(env).lower(
      demos.episode_keys(seeds), jnp.asarray(demos.balanced_variations(seeds, env.num_variations)))
  t1 = time.perf_counter()
  run = lowered.compile()
  return env, run, {"lower_s": t1 - t0, "xla_compile_s": time.perf_counter() - t1}


def time_task(env, run, episodes: int, batch_size: int) -> dict:
  """Generates `episodes` demos (seeds 0..N-1) with the compiled rollout -> timings and success."""
  seeds = list(range(episodes))
  jax.block_until_ready(run(demos.episode_keys(seeds[:batch_size]),   # warm-up (allocations)
                            jnp.asarray(demos.balanced_variations(seeds[:batch_size], env.num_variations))))
  t0 = time.perf_counter()
  succeeded = 0
  for start in range(0, episodes, batch_size):
    chunk = seeds[start:start + batch_size]
    chunk = chunk + [chunk[-1]] * (batch_size - len(chunk))
    var = demos.balanced_variations(chunk, env.num_variations)
    result = run(demos.episode_keys(chunk), jnp.asarray(var))
    eps, _ = demos.to_episodes(env, result, chunk[: min(batch_size, episodes - start)],
                               var[: min(batch_size, episodes - start)])
    succeeded += len(eps)
  seconds = time.perf_counter() - t0
  batches = -(-episodes // batch_size)
  substeps = batches * batch_size * env.task.num_expert_steps * env.controller.config.substeps
  return {"episodes": episodes, "succeeded": succeeded, "seconds": seconds,
          "demos_per_min": 60 * episodes / seconds, "substeps_per_s": substeps / seconds}


def main(argv=None) -> list[dict]:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--tasks", default="all", help="bimanual, unimanual, all (both) or names")
  parser.add_argument("--episodes", type=int, default=100)
  parser.add_argument("--batch-size", type=int, default=100)
  parser.add_argument("--image-size", type=int, default=128)
  parser.add_argument("--compile-workers", type=int, default=1,
                      help="tasks compiled at once (threads; the timed generation runs one task at a time)")
  parser.add_argument("--json", default=None, help="also write the rows to this JSON file")
  args = parser.parse_args(argv)
  tasks = generate_demos.parse_suites(args.tasks)
  batch_size = min(args.batch_size, args.episodes)
  dev = jax.devices()[0]
  print(f"device: {dev.platform} {dev.device_kind}; six cameras {args.image_size}x{args.image_size}; "
        f"{args.episodes} episodes per task, batch {batch_size}, {args.compile_workers} compile workers\n")
  t0 = time.perf_counter()
  compiled = compile_pool.build_all(
      {t: functools.partial(compile_task, t, batch_size, args.image_size) for t in tasks},
      args.compile_workers)
  print(f"compiled {len(tasks)} tasks in {time.perf_counter() - t0:.0f} s\n")
  print("| task | demos/min | physics substeps/s | seconds | compile s (lower + XLA) | expert success |")
  print("|---|---:|---:|---:|---:|---:|")
  rows = []
  for task, ((env, run, compile_split), compile_s) in compiled.items():
    r = {"task": task, "compile_s": compile_s, **compile_split,
         "xla_flags": os.environ.get("XLA_FLAGS", ""),
         **time_task(env, run, args.episodes, batch_size)}
    rows.append(r)
    print(f"| {task} | {r['demos_per_min']:,.0f} | {r['substeps_per_s']:,.0f} | {r['seconds']:.1f} | "
          f"{r['compile_s']:.0f} ({r['lower_s']:.0f} + {r['xla_compile_s']:.0f}) | "
          f"{r['succeeded']}/{r['episodes']} |", flush=True)
    if args.json:
      fileio.atomic_write_text(args.json, json.dumps(rows, indent=1))
  total = sum(r["seconds"] for r in rows)
  print(f"\ntotal generation time (excluding compiles): {total:.1f} s for {len(tasks)} tasks")
  return rows


if __name__ == "__main__":
  main()
