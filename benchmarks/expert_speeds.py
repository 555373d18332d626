"""Peak joint speeds the scripted experts command, against the Panda's published limits.

    python -m benchmarks.expert_speeds [--tasks all|bimanual|unimanual|names] [--seeds 8]

For every keyframe of `--seeds` expert episodes per task (reset keys `demos.episode_keys(0..N-1)`,
balanced variations; keyframes until the episode succeeds), the controller's planned joint path (`Controller.plan`) is followed with its
min-jerk time scaling over `move_substeps`, and the peak speed of each joint is divided by the Panda's
limit (2.175 rad/s for joints 1-4, 2.61 rad/s for joints 5-7). Reports per task the largest ratio, its
90th percentile over arm-keyframes, the share of arm-keyframes over the limit (and over twice it), and
the largest speed in rad/s. Unimanual tasks count the acting arm only.
"""
from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np

import envs
from envs import controller as controller_lib
from envs import demos
from experiments import generate_demos

PANDA_JOINT_SPEED = np.array([2.175] * 4 + [2.61] * 3)   # rad/s, Franka Panda datasheet


def commanded_peak_speeds(env, waypoints: jax.Array) -> jax.Array:
  """Peak |dq/dt| [arms, 7] of the set-points along planned paths `waypoints` [arms, K, 7]."""
  n = env.config.controller.move_substeps
  t = jnp.arange(n + 1, dtype=jnp.float32)
  q = jax.vmap(lambda ti: controller_lib.setpoint(waypoints, ti, n))(t)         # [n+1, arms, 7]
  return jnp.abs(jnp.diff(q, axis=0)).max(axis=0) / float(env.mj_model.opt.timestep)


def measure_task(task: str, seeds: int) -> dict:
  env = envs.load(task, render=False)

  def run(keys, variations):
    state = jax.vmap(env.reset)(keys, variations)

    def body(state, _):
      action = jax.vmap(env.expert_action)(state)
      plans = jax.vmap(lambda s, a: env.controller.plan(s.data, a)[0])(state, action)
      speeds = jax.vmap(lambda w: commanded_peak_speeds(env, w))(plans)
      return jax.vmap(env.step)(state, action), (speeds, ~state.metrics["success"])

    return jax.lax.scan(body, state, None, length=env.task.num_expert_steps)[1]

  episodes = list(range(seeds))
  variations = jnp.asarray(demos.balanced_variations(episodes, env.num_variations))
  speeds, active = jax.jit(run)(demos.episode_keys(episodes), variations)
  speeds, active = np.asarray(speeds), np.asarray(active)          # [T, B, arms, 7], [T, B]
  if env.acting_arm is not None:
    speeds = speeds[:, :, env.acting_arm:env.acting_arm + 1]
  speeds = speeds[active]                                             # [arm-keyframes..., arms, 7]
  ratio = (speeds / PANDA_JOINT_SPEED).max(axis=-1).reshape(-1)
  return {"task": task, "arm_keyframes": int(ratio.size), "max_ratio": float(ratio.max()),
          "p90_ratio": float(np.percentile(ratio, 90)), "over_1": float((ratio > 1).mean()),
          "over_2": float((ratio > 2).mean()), "max_rad_s": float(speeds.max())}


def main(argv=None) -> list[dict]:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--tasks", default="all", help="bimanual, unimanual, all (both) or names")
  parser.add_argument("--seeds", type=int, default=8, help="expert episodes per task")
  args = parser.parse_args(argv)
  print("| task | arm-keyframes | peak / Panda limit, max | p90 | over the limit | over 2x | max rad/s |")
  print("|---|---:|---:|---:|---:|---:|---:|")
  rows = []
  for task in generate_demos.parse_suites(args.tasks):
    t0 = time.perf_counter()
    r = measure_task(task, args.seeds)
    rows.append(r)
    print(f"| {task} | {r['arm_keyframes']} | {r['max_ratio']:.2f} | {r['p90_ratio']:.2f} | "
          f"{r['over_1']:.0%} | {r['over_2']:.0%} | {r['max_rad_s']:.2f} |  ({time.perf_counter() - t0:.0f} s)",
          flush=True)
  return rows


if __name__ == "__main__":
  main()
