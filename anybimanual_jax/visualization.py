"""Videos and figures of episodes: the six camera views, and the voxel grid with each arm's predicted
translation heatmap. Pillow / matplotlib only, on the host; files are written atomically.
"""
from __future__ import annotations

import os

import numpy as np

from anybimanual_jax import fileio

CAMERA_GRID = (2, 3)   # rows x columns of the six camera tiles


def tile_cameras(rgb: np.ndarray) -> np.ndarray:
  """[C, H, W, 3] (0..255) -> one [rows*H, cols*W, 3] uint8 image, cameras row-major."""
  rgb = np.clip(np.asarray(rgb), 0, 255).astype(np.uint8)
  c, h, w, _ = rgb.shape
  rows, cols = CAMERA_GRID
  if c > rows * cols:
    raise ValueError(f"rgb has {c} cameras; the grid holds {rows * cols}")
  canvas = np.zeros((rows * h, cols * w, 3), np.uint8)
  for i in range(c):
    r, k = divmod(i, cols)
    canvas[r * h:(r + 1) * h, k * w:(k + 1) * w] = rgb[i]
  return canvas


def camera_video(rgb_frames: np.ndarray, path: str, seconds_per_frame: float = 0.5) -> str:
  """Writes a GIF of an episode: rgb_frames [T, C, H, W, 3], `seconds_per_frame` per keyframe. GIF
  writers merge identical consecutive frames into one shown for longer (a keyframe that changed
  nothing, e.g. one undone after the physics diverged), so the GIF may hold fewer than T frames; its
  total duration is always T * seconds_per_frame (`video_keyframes` reads it back)."""
  from PIL import Image

  frames = [Image.fromarray(tile_cameras(f)) for f in np.asarray(rgb_frames)]
  if not frames:
    raise ValueError("rgb_frames is empty")

  def write(f):
    frames[0].save(f, format="GIF", save_all=True, append_images=frames[1:],
                   duration=int(1000 * seconds_per_frame), loop=0)
  return str(fileio.atomic_write(path, write))


def video_keyframes(path: str, seconds_per_frame: float = 0.5) -> int:
  """How many keyframes a GIF written by `camera_video` shows (its total duration / the frame time)."""
  from PIL import Image, ImageSequence

  with Image.open(path) as im:
    total_ms = sum(frame.info["duration"] for frame in ImageSequence.Iterator(im))
  return round(total_ms / (1000 * seconds_per_frame))


def heatmap_figure(voxels: np.ndarray, translation_logits: np.ndarray, path: str,
                   top_k: int = 200, arm_names=("right", "left")) -> str:
  """Side-by-side 3D views: the occupied voxels (mean rgb) and, per arm, the `top_k` most likely
  translation voxels of the predicted heatmap (softmax over the grid), coloured by probability.

  Args:
    voxels: [V, V, V, 10] grid (channels: xyz, rgb 0..255, index, occupancy).
    translation_logits: [A, V, V, V] per-arm translation logits (A = 1 or 2).
  """
  import matplotlib
  matplotlib.use("Agg")
  import matplotlib.pyplot as plt

  voxels = np.asarray(voxels)
  logits = np.asarray(translation_logits, np.float64)
  v = voxels.shape[0]
  occ = voxels[..., -1] > 0
  ijk = np.argwhere(occ)
  colours = np.clip(voxels[..., 3:6][occ] / 255.0, 0, 1)
  fig = plt.figure(figsize=(5 * (1 + len(logits)), 5))
  ax = fig.add_subplot(1, 1 + len(logits), 1, projection="3d")
  ax.scatter(ijk[:, 0], ijk[:, 1], ijk[:, 2], c=colours, marker="s", s=3, depthshade=False)
  ax.set_title("voxel grid")
  for a, arm_logits in enumerate(logits):
    flat = arm_logits.reshape(-1)
    prob = np.exp(flat - flat.max())
    prob /= prob.sum()
    top = np.argsort(prob)[-top_k:]
    pts = np.stack(np.unravel_index(top, arm_logits.shape), -1)
    axh = fig.add_subplot(1, 1 + len(logits), 2 + a, projection="3d")
    axh.scatter(ijk[:, 0], ijk[:, 1], ijk[:, 2], c="0.8", marker="s", s=1, alpha=0.3)
    sc = axh.scatter(pts[:, 0], pts[:, 1], pts[:, 2], c=prob[top], cmap="hot", s=12)
    best = np.unravel_index(np.argmax(prob), arm_logits.shape)
    axh.set_title(f"{arm_names[a]} translation (argmax {tuple(int(i) for i in best)})")
    fig.colorbar(sc, ax=axh, shrink=0.6)
  for axis in fig.axes:
    if hasattr(axis, "set_zlim"):
      axis.set(xlim=(0, v), ylim=(0, v), zlim=(0, v))
      axis.view_init(elev=35, azim=-150)
  fig.tight_layout()
  out = str(fileio.atomic_write(path, lambda f: fig.savefig(f, dpi=80,
                                                            format=os.path.splitext(path)[1][1:])))
  plt.close(fig)
  return out
