"""Quick start: build the scene, reset a batch of envs, run a few keyframes, render, voxelise, save a picture.

    python -m experiments.quickstart --out outputs/quickstart

Writes `cameras.png` (the six camera views of env 0 after the keyframes, rgb and depth) and
`voxels.png` (the occupied voxels of the fused point cloud, coloured by their mean rgb).
"""
from __future__ import annotations

import argparse
import os
import time

import jax
import jax.numpy as jnp
import numpy as np

import envs
from anybimanual_jax import geometry
from envs import cameras
from envs.tasks import base as task_base


def scripted_actions(num_envs: int) -> jax.Array:
  """A few keyframes: both arms reach over the table, descend, close, lift. [K, B, 2, 9]."""
  down = jnp.stack([task_base.top_down_quat(jnp.pi / 2), task_base.top_down_quat(-jnp.pi / 2)])
  keyframes = [
      ([[0.25, -0.15, 0.95], [0.25, 0.15, 0.95]], 1.0, 0.0),
      ([[0.25, -0.15, 0.85], [0.25, 0.15, 0.85]], 1.0, 1.0),
      ([[0.25, -0.15, 0.85], [0.25, 0.15, 0.85]], 0.0, 1.0),
      ([[0.30, -0.05, 1.05], [0.30, 0.05, 1.05]], 0.0, 1.0),
  ]
  acts = [envs.make_action(jnp.array(p), down, jnp.full(2, g), jnp.full(2, c)) for p, g, c in keyframes]
  return jnp.broadcast_to(jnp.stack(acts)[:, None], (len(acts), num_envs, 2, 9))


def save_pictures(obs: dict, grid: np.ndarray, out: str) -> list[str]:
  import matplotlib
  matplotlib.use("Agg")
  import matplotlib.pyplot as plt

  names = cameras.CAMERA_NAMES
  fig, axes = plt.subplots(2, len(names), figsize=(3 * len(names), 6))
  for i, name in enumerate(names):
    axes[0, i].imshow(np.clip(np.asarray(obs["rgb"][i]) / 255.0, 0, 1))
    axes[0, i].set_title(name, fontsize=9)
    axes[1, i].imshow(np.asarray(obs["depth"][i]), cmap="viridis")
    for ax in axes[:, i]:
      ax.axis("off")
  fig.tight_layout()
  cam_path = os.path.join(out, "cameras.png")
  fig.savefig(cam_path + ".tmp.png", dpi=80)
  os.replace(cam_path + ".tmp.png", cam_path)
  plt.close(fig)

  occ = grid[..., -1] > 0
  colours = np.clip(grid[..., 3:6][occ] / 255.0, 0, 1)
  ijk = np.argwhere(occ)
  fig = plt.figure(figsize=(6, 6))
  ax = fig.add_subplot(projection="3d")
  ax.scatter(ijk[:, 0], ijk[:, 1], ijk[:, 2], c=colours, marker="s", s=4, depthshade=False)
  v = grid.shape[0]
  ax.set(xlim=(0, v), ylim=(0, v), zlim=(0, v), xlabel="x", ylabel="y", zlabel="z")
  ax.view_init(elev=35, azim=-150)
  vox_path = os.path.join(out, "voxels.png")
  fig.savefig(vox_path + ".tmp.png", dpi=80)
  os.replace(vox_path + ".tmp.png", vox_path)
  plt.close(fig)
  return [cam_path, vox_path]


def main(argv=None) -> None:
  parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  parser.add_argument("--out", default="outputs/quickstart")
  parser.add_argument("--task", default="empty")
  parser.add_argument("--num-envs", type=int, default=2)
  parser.add_argument("--image-size", type=int, default=128)
  parser.add_argument("--voxel-size", type=int, default=100)
  parser.add_argument("--seed", type=int, default=0)
  args = parser.parse_args(argv)
  os.makedirs(args.out, exist_ok=True)

  t0 = time.time()
  env = envs.load(args.task, camera={"height": args.image_size, "width": args.image_size})
  reset, step = jax.jit(jax.vmap(env.reset)), jax.jit(jax.vmap(env.step))
  state = reset(jax.random.split(jax.random.key(args.seed), args.num_envs))
  for k, action in enumerate(scripted_actions(args.num_envs)):
    state = step(state, action)
    print(f"keyframe {k}: tcp ik error {np.asarray(state.metrics['ik_pos_err'][0])} m, "
          f"held {np.asarray(state.info['held'][0])}")
  obs0 = jax.tree.map(lambda x: x[0], state.obs)
  grid = jax.jit(geometry.voxelize_cameras, static_argnames="voxel_size")(
      obs0["points"], obs0["rgb"], obs0["valid"], voxel_size=args.voxel_size)
  paths = save_pictures(obs0, np.asarray(grid), args.out)
  print(f"{args.num_envs} envs, {len(scripted_actions(1))} keyframes, {int(grid[..., -1].sum())} "
        f"occupied voxels of {args.voxel_size}^3; wrote {', '.join(paths)} in {time.time() - t0:.0f} s")


if __name__ == "__main__":
  main()
