"""Environment throughput: physics steps/s, keyframe steps/s, rendered and voxelised env-frames/s.

    python -m benchmarks.env_speed [--task empty] [--batch 1,8,64] [--physics-steps 100]
        [--image-size 128] [--voxel-size 100] [--skip-render]

* physics: `mjx.step` of the task's scene, vmapped over B envs, `--physics-steps` steps in one jitted
  `lax.scan` (arms holding their home posture under the position servos, cubes resting);
  reports env-steps/s = B * steps / seconds.
* keyframe: `env.step` (IK + controller.substeps physics steps + gripper + grasp logic, no rendering)
  of a fixed reachable action, vmapped over B envs; reports env-keyframes/s.
* render / voxelise / combined: six cameras at the given size and V^3 voxelisation, from
  benchmarks.render_speed, on the same scene.
Each number is the best of `--repeats` timed calls after a compile call. Prints Markdown tables.
"""
from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
from mujoco import mjx

import envs
from benchmarks import render_speed
from envs.tasks import base as task_base


def _best_time(fn, *args, repeats: int) -> float:
  jax.block_until_ready(fn(*args))
  best = float("inf")
  for _ in range(repeats):
    start = time.perf_counter()
    jax.block_until_ready(fn(*args))
    best = min(best, time.perf_counter() - start)
  return best


def _reach_action() -> jax.Array:
  quat = jnp.stack([task_base.top_down_quat(jnp.pi / 2), task_base.top_down_quat(-jnp.pi / 2)])
  return envs.make_action(jnp.array([[0.25, -0.15, 0.95], [0.25, 0.15, 0.95]]), quat, jnp.ones(2),
                          jnp.zeros(2))


def physics_and_keyframe(task: str, batch_sizes, physics_steps: int, repeats: int) -> list[dict]:
  env = envs.load(task, render=False)
  reset = jax.jit(jax.vmap(env.reset))
  m = env.mjx_model

  @jax.jit
  def physics(d):
    def body(d, _):
      return jax.vmap(mjx.step, in_axes=(None, 0))(m, d), None
    return jax.lax.scan(body, d, None, length=physics_steps)[0]

  keyframe = jax.jit(jax.vmap(env.step))
  rows = []
  for b in batch_sizes:
    state = reset(jax.random.split(jax.random.key(0), b))
    t_phys = _best_time(physics, state.data, repeats=repeats)
    action = jnp.broadcast_to(_reach_action(), (b, 2, 9))
    t_key = _best_time(keyframe, state, action, repeats=repeats)
    rows.append(dict(batch=b, physics_sps=b * physics_steps / t_phys, keyframe_sps=b / t_key,
                     substeps=env.controller.config.substeps))
  return rows, env


def main(argv=None) -> None:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--task", default="empty")
  parser.add_argument("--batch", default="1,8,64", help="comma-separated batch sizes")
  parser.add_argument("--render-batch", default=None, help="batch sizes for rendering (default --batch)")
  parser.add_argument("--physics-steps", type=int, default=100)
  parser.add_argument("--image-size", type=int, default=128)
  parser.add_argument("--voxel-size", type=int, default=100)
  parser.add_argument("--repeats", type=int, default=3)
  parser.add_argument("--skip-render", action="store_true")
  args = parser.parse_args(argv)
  batches = tuple(int(b) for b in args.batch.split(","))
  dev = jax.devices()[0]
  rows, env = physics_and_keyframe(args.task, batches, args.physics_steps, args.repeats)
  m = env.mj_model
  print(f"device: {dev.platform} {dev.device_kind}; task {args.task}: nq={m.nq} nv={m.nv} "
        f"ngeom={m.ngeom}, timestep {m.opt.timestep} s, {rows[0]['substeps']} physics steps per "
        f"keyframe; best of {args.repeats}\n")
  print("| envs | physics env-steps/s | keyframe env-steps/s |")
  print("|---:|---:|---:|")
  for r in rows:
    print(f"| {r['batch']} | {r['physics_sps']:,.0f} | {r['keyframe_sps']:,.2f} |")
  if args.skip_render:
    return
  rbatches = tuple(int(b) for b in (args.render_batch or args.batch).split(","))
  rrows = render_speed.run(m, rbatches, args.image_size, args.image_size, args.voxel_size,
                           repeats=args.repeats)
  print(f"\nsix cameras {args.image_size}x{args.image_size}, V={args.voxel_size}\n")
  print("| envs | render env-frames/s | voxelise env-frames/s | render+voxelise env-frames/s |")
  print("|---:|---:|---:|---:|")
  for r in rrows:
    print(f"| {r['batch']} | {r['render_fps']:,.1f} | {r['voxelise_fps']:,.1f} | "
          f"{r['combined_fps']:,.1f} |")


if __name__ == "__main__":
  main()
