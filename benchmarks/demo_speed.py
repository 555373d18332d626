"""Demo generation speed: demos per minute per task (batched expert rollouts with six cameras).

    python -m benchmarks.demo_speed [--tasks all] [--episodes 100] [--batch-size 100] [--image-size 128]

For each task: compile the batched expert rollout once (timed separately), then time generating
`--episodes` episodes (seeds 0..N-1, balanced variations) including the transfer of the recorded
observations to the host and their conversion to the storage dtypes (not the disk writes). Reports the
expert's success rate on those seeds, and prints a Markdown table.
"""
from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp

import envs
from envs import demos


def time_task(task: str, episodes: int, batch_size: int, image_size: int) -> dict:
  env = envs.load(task, camera={"height": image_size, "width": image_size})
  run = demos.make_expert_rollout(env)
  seeds = list(range(episodes))
  batch_size = min(batch_size, episodes)
  t0 = time.perf_counter()
  warm = seeds[:batch_size]
  jax.block_until_ready(run(demos.episode_keys(warm),
                            jnp.asarray(demos.balanced_variations(warm, env.num_variations))))
  compile_s = time.perf_counter() - t0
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
  return {"task": task, "episodes": episodes, "succeeded": succeeded, "seconds": seconds,
          "compile_s": compile_s, "demos_per_min": 60 * episodes / seconds}


def main(argv=None) -> None:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--tasks", default="all")
  parser.add_argument("--episodes", type=int, default=100)
  parser.add_argument("--batch-size", type=int, default=100)
  parser.add_argument("--image-size", type=int, default=128)
  args = parser.parse_args(argv)
  tasks = envs.ALL_BIMANUAL_TASKS if args.tasks == "all" else args.tasks.split(",")
  dev = jax.devices()[0]
  print(f"device: {dev.platform} {dev.device_kind}; six cameras {args.image_size}x{args.image_size}; "
        f"{args.episodes} episodes per task, batch {args.batch_size}\n")
  print("| task | demos/min | seconds | compile s | expert success |")
  print("|---|---:|---:|---:|---:|")
  total = 0.0
  for task in tasks:
    r = time_task(task, args.episodes, args.batch_size, args.image_size)
    total += r["seconds"]
    print(f"| {task} | {r['demos_per_min']:,.0f} | {r['seconds']:.1f} | {r['compile_s']:.0f} | "
          f"{r['succeeded']}/{r['episodes']} |", flush=True)
  print(f"\ntotal generation time (excluding compiles): {total:.1f} s for {len(tasks)} tasks")


if __name__ == "__main__":
  main()
