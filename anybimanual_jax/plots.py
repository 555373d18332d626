"""Figures of training runs and of AnyBimanual's introspection outputs (matplotlib, host-side numpy).

  training_curves        metrics.jsonl records -> loss terms and per-arm accuracies over steps
  skill_weights_figure   one episode's per-arm skill weights over keyframes (the skill-manager figure)
  voxel_masks_figure     one frame's left/right visual-aligner masks on the patch grid (projections)
  skill_clustering_figure  PCA of skill-weight vectors over an evaluation set, k-means clusters
  entropy_success_figure decomposability entropy (mean over recorded keyframes) vs success per task

`pca` and `kmeans` are small numpy implementations (deterministic for a seed) used by the clustering
figure. Every figure is written atomically (fileio) and its path returned.
"""
from __future__ import annotations

import json
import math
import os
from typing import Mapping, Optional, Sequence

import numpy as np

from anybimanual_jax import fileio

ARM_NAMES = ("right", "left")
# metrics.jsonl keys shown by training_curves, by panel (those present are drawn).
CURVE_PANELS = (
    ("loss", ("loss", "bc")),
    ("per-arm translation loss", ("right/translation_loss", "left/translation_loss")),
    ("per-arm translation accuracy", ("right/translation_acc", "left/translation_acc")),
    ("rotation / gripper accuracy", ("right/rotation_acc", "left/rotation_acc", "right/gripper_acc",
                                     "left/gripper_acc")),
    ("AnyBimanual terms", ("skill_loss", "voxel_loss", "aux_loss")),
    ("skill entropy / masks", ("skill_entropy", "mask_mean", "mask_cosine")),
    ("gradient norm", ("grad_norm",)),
)


def _pyplot():
  import matplotlib
  matplotlib.use("Agg")
  import matplotlib.pyplot as plt
  return plt


def _save(fig, path: str) -> str:
  plt = _pyplot()
  fmt = os.path.splitext(path)[1][1:] or "png"
  out = str(fileio.atomic_write(path, lambda f: fig.savefig(f, dpi=90, format=fmt,
                                                             bbox_inches="tight")))
  plt.close(fig)
  return out


# -------------------------------------------------------------------------------------------------
# Training curves

def read_metrics(path: str) -> list[dict]:
  """The records of a metrics.jsonl (one JSON object per line; blank lines skipped)."""
  with open(path) as f:
    return [json.loads(line) for line in f if line.strip()]


def training_curves(records: Sequence[Mapping], path: str, title: str = "") -> str:
  """One panel per group of CURVE_PANELS that has data, each metric against 'step'."""
  if not records:
    raise ValueError("training_curves: no metrics records")
  panels = [(name, [k for k in keys if any(k in r for r in records)]) for name, keys in CURVE_PANELS]
  panels = [(name, keys) for name, keys in panels if keys]
  plt = _pyplot()
  cols = min(3, len(panels))
  rows = math.ceil(len(panels) / cols)
  fig, axes = plt.subplots(rows, cols, figsize=(4.5 * cols, 3.2 * rows), squeeze=False)
  for ax, (name, keys) in zip(axes.flat, panels):
    for k in keys:
      pts = [(r["step"], r[k]) for r in records if k in r]
      ax.plot(*zip(*pts), label=k, marker="." if len(pts) < 30 else None)
    ax.set(title=name, xlabel="step")
    if name.startswith("loss") or name == "gradient norm":
      values = [r[k] for r in records for k in keys if k in r]
      if min(values) > 0 and max(values) / min(values) > 20:
        ax.set_yscale("log")
    ax.legend(fontsize=7)
  for ax in list(axes.flat)[len(panels):]:
    ax.axis("off")
  if title:
    fig.suptitle(title)
  fig.tight_layout()
  return _save(fig, path)


# -------------------------------------------------------------------------------------------------
# Skill manager

def skill_weights_figure(weights: np.ndarray, path: str, skill_names: Optional[Sequence[str]] = None,
                         steps: Optional[int] = None, title: str = "") -> str:
  """weights [T, 2, K]: per-arm weights over the K skill primitives at each keyframe of one episode
  (`steps`: keyframes actually taken; frames after it are not drawn). One heatmap per arm
  (primitives x keyframes) and the per-arm entropy over keyframes."""
  w = np.asarray(weights, np.float64)
  if w.ndim != 3 or w.shape[1] != 2:
    raise ValueError(f"weights must be [T, 2, K], got {w.shape}")
  if steps is not None:
    w = w[:steps + 1]
  t, _, k = w.shape
  names = list(skill_names) if skill_names is not None else [f"skill {i}" for i in range(k)]
  plt = _pyplot()
  fig, axes = plt.subplots(1, 3, figsize=(4 + 0.5 * t * 2 + 4, 0.3 * k + 2),
                           gridspec_kw={"width_ratios": [1, 1, 0.8]})
  vmax = max(w.max(), 1e-9)
  for a in range(2):
    im = axes[a].imshow(w[:, a].T, aspect="auto", cmap="viridis", vmin=0, vmax=vmax)
    axes[a].set(title=f"{ARM_NAMES[a]} arm", xlabel="keyframe")
    axes[a].set_xticks(range(t))
    axes[a].set_yticks(range(k))
    axes[a].set_yticklabels(names if a == 0 else [], fontsize=7)
  fig.colorbar(im, ax=axes[1], shrink=0.8, label="weight")
  ent = entropy(w)
  for a in range(2):
    axes[2].plot(range(t), ent[:, a], marker="o", label=ARM_NAMES[a])
  axes[2].axhline(math.log(k), color="0.6", ls="--", lw=1, label="log K (even mix)")
  axes[2].set(title="decomposability entropy", xlabel="keyframe", ylabel="nats")
  axes[2].legend(fontsize=7)
  if title:
    fig.suptitle(title)
  fig.tight_layout()
  return _save(fig, path)


def entropy(weights: np.ndarray) -> np.ndarray:
  """Entropy (nats) of weights [..., K] normalised to sum 1 (0 for all-zero rows)."""
  w = np.asarray(weights, np.float64)
  total = w.sum(-1, keepdims=True)
  p = w / np.where(total > 0, total, 1.0)
  with np.errstate(divide="ignore", invalid="ignore"):
    terms = np.where(p > 0, -p * np.log(p), 0.0)
  return terms.sum(-1)


def pca(x: np.ndarray, n: int = 2) -> tuple[np.ndarray, np.ndarray]:
  """-> (projections [M, n], explained variance ratio [n]) of the rows of x (centred SVD)."""
  x = np.asarray(x, np.float64)
  centred = x - x.mean(0)
  _, s, vt = np.linalg.svd(centred, full_matrices=False)
  var = s ** 2
  ratio = var[:n] / max(var.sum(), 1e-30)
  proj = centred @ vt[:n].T
  if proj.shape[1] < n:   # fewer dimensions than asked: pad with zeros
    proj = np.pad(proj, ((0, 0), (0, n - proj.shape[1])))
    ratio = np.pad(ratio, (0, n - len(ratio)))
  return proj, ratio


def kmeans(x: np.ndarray, k: int, seed: int = 0, iters: int = 100) -> tuple[np.ndarray, np.ndarray]:
  """Lloyd's k-means with k-means++ initialisation -> (labels [M], centres [k, D]). Deterministic
  for a seed; k is clipped to the number of distinct rows."""
  x = np.asarray(x, np.float64)
  k = max(1, min(k, len(np.unique(x, axis=0))))
  rng = np.random.default_rng(seed)
  centres = [x[rng.integers(len(x))]]
  for _ in range(1, k):
    d2 = np.min(((x[:, None] - np.array(centres)[None]) ** 2).sum(-1), axis=1)
    centres.append(x[rng.choice(len(x), p=d2 / d2.sum())])
  centres = np.array(centres)
  labels = np.zeros(len(x), int)
  for _ in range(iters):
    labels = ((x[:, None] - centres[None]) ** 2).sum(-1).argmin(1)
    new = np.array([x[labels == j].mean(0) if np.any(labels == j) else centres[j] for j in range(k)])
    if np.allclose(new, centres):
      break
    centres = new
  return labels, centres


def skill_clustering_figure(weights: np.ndarray, groups: Sequence[str], path: str, k: int = 4,
                            seed: int = 0, title: str = "") -> tuple[str, np.ndarray]:
  """weights [M, K] (one row per arm x keyframe of the evaluation set), groups [M] (e.g.
  'task/right'): a 2-D PCA scatter coloured by k-means cluster (left) and by group (right).
  Returns (path, cluster labels [M])."""
  w = np.asarray(weights, np.float64)
  if w.ndim != 2 or len(w) != len(groups):
    raise ValueError(f"weights must be [M, K] with M = len(groups), got {w.shape} and {len(groups)}")
  labels, _ = kmeans(w, k, seed)
  proj, ratio = pca(w, 2)
  plt = _pyplot()
  fig, axes = plt.subplots(1, 2, figsize=(11, 4.5))
  tab10 = plt.get_cmap("tab10")
  for j in range(labels.max() + 1):
    sel = labels == j
    axes[0].scatter(proj[sel, 0], proj[sel, 1], s=18, color=tab10(j % 10),
                    label=f"cluster {j} ({sel.sum()})")
  axes[0].set(title=f"k-means (k={labels.max() + 1})", xlabel=f"PC1 ({100 * ratio[0]:.0f}%)",
              ylabel=f"PC2 ({100 * ratio[1]:.0f}%)")
  axes[0].legend(fontsize=7, loc="best")
  names = list(dict.fromkeys(groups))
  cmap = plt.get_cmap("tab20")
  for i, g in enumerate(names):
    sel = np.array([x == g for x in groups])
    axes[1].scatter(proj[sel, 0], proj[sel, 1], s=18, color=cmap(i % 20), label=g)
  axes[1].set(title="by task / arm", xlabel="PC1", ylabel="PC2")
  axes[1].legend(fontsize=7, loc="best")
  if title:
    fig.suptitle(title)
  fig.tight_layout()
  return _save(fig, path), labels


def entropy_success_figure(per_task: Mapping[str, Mapping], path: str, num_skills: Optional[int] = None,
                           title: str = "") -> str:
  """per_task {task: {'success': rate 0..1, 'entropy': [right, left] mean entropy (nats)}}: one point
  per task and arm (decomposability entropy vs success rate), labelled with the task."""
  if not per_task:
    raise ValueError("entropy_success_figure: no tasks")
  plt = _pyplot()
  fig, ax = plt.subplots(figsize=(6, 4.5))
  for a, marker in enumerate(("o", "s")):
    xs = [float(v["entropy"][a]) for v in per_task.values()]
    ys = [100 * float(v["success"]) for v in per_task.values()]
    ax.scatter(xs, ys, marker=marker, label=f"{ARM_NAMES[a]} arm")
    for x, y, task in zip(xs, ys, per_task):
      ax.annotate(task, (x, y), fontsize=7, xytext=(3, 3), textcoords="offset points")
  if num_skills:
    ax.axvline(math.log(num_skills), color="0.6", ls="--", lw=1, label="log K")
  ax.set(xlabel="mean decomposability entropy (nats)", ylabel="success %",
         title=title or "skill-weight entropy vs success")
  ax.legend(fontsize=8)
  fig.tight_layout()
  return _save(fig, path)


# -------------------------------------------------------------------------------------------------
# Visual aligner

def voxel_masks_figure(masks: np.ndarray, path: str, title: str = "") -> str:
  """masks [2, N, C] (right, left) of one frame, N = p^3 tokens of the x-major patch grid: per arm
  the channel-mean mask as max projections over z (top view) and over x (side view), and the
  right - left difference."""
  m = np.asarray(masks, np.float64)
  if m.ndim != 3 or m.shape[0] != 2:
    raise ValueError(f"masks must be [2, N, C], got {m.shape}")
  p = round(m.shape[1] ** (1 / 3))
  if p ** 3 != m.shape[1]:
    raise ValueError(f"masks have {m.shape[1]} tokens, not a cube of patches")
  grid = m.mean(-1).reshape(2, p, p, p)          # [arm, x, y, z]
  views = [("top (max over z)", lambda g: g.max(-1), "x patch"),          # [x, y]
           ("side (max over x)", lambda g: g.max(0).T, "z patch")]       # [z, y]
  plt = _pyplot()
  fig, axes = plt.subplots(2, 3, figsize=(11, 7))
  vmax = max(grid.max(), 1e-9)
  for r, (name, view, rows) in enumerate(views):
    for c in range(3):
      axes[r, c].set(xlabel="y patch", ylabel=rows)
    for a in range(2):
      im = axes[r, a].imshow(view(grid[a]), origin="lower", cmap="magma", vmin=0, vmax=vmax)
      axes[r, a].set(title=f"{ARM_NAMES[a]} mask, {name}")
    fig.colorbar(im, ax=axes[r, 1], shrink=0.8)
    diff = view(grid[0]) - view(grid[1])
    lim = max(np.abs(diff).max(), 1e-9)
    im = axes[r, 2].imshow(diff, origin="lower", cmap="coolwarm", vmin=-lim, vmax=lim)
    axes[r, 2].set(title=f"right - left, {name}")
    fig.colorbar(im, ax=axes[r, 2], shrink=0.8)
  if title:
    fig.suptitle(title)
  fig.tight_layout()
  return _save(fig, path)
