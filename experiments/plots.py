"""Figures of a run: training curves and, from an evaluation with recorded episodes (experiments.evaluate
--videos K), AnyBimanual's skill weights, voxel masks, skill-weight clustering and entropy vs success.

    python -m experiments.plots --run runs/anybimanual_small [--eval RUN/eval/step_N] [--out DIR]

  --eval  an evaluation directory (default: the newest RUN/eval/step_N).
  --out   where the figures go (default RUN/plots).

Writes (those whose inputs exist): training_curves.png (RUN/metrics.jsonl); and per task, from
introspection/<task>.npz: skill_weights_<task>.png (the first recorded episode's per-arm weights over
keyframes), voxel_masks_<task>.png (its first frame's left/right masks); over all tasks:
skill_clustering.png (PCA + k-means of the weight vectors of every recorded keyframe and arm) and
entropy_vs_success.png (mean entropy of each task's recorded keyframes vs its success rate in
results.json). Prints the path of each figure.
"""
from __future__ import annotations

import argparse
import glob
import json
import os
import re
import sys

import numpy as np

from anybimanual_jax import language
from anybimanual_jax import plots


def latest_eval(run_dir: str):
    found = []
    for d in glob.glob(os.path.join(run_dir, "eval", "step_*")):
        m = re.fullmatch(r"step_(\d+)", os.path.basename(d))
        if m and os.path.isfile(os.path.join(d, "results.json")):
            found.append((int(m.group(1)), d))
    return max(found)[1] if found else None


def _load_npz(path: str) -> dict:
    with np.load(path, allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


def _recorded_keyframes(z: dict, key: str) -> np.ndarray:
    """[T+1, 2, K, ...] per-frame arrays -> the frames each episode actually saw, stacked
    [M, 2, ...] (frames 0 .. steps of episode b)."""
    out = [z[key][:int(steps) + 1, :, b] for b, steps in enumerate(z["steps"])]
    return np.concatenate(out, 0)


def eval_figures(eval_dir: str, out_dir: str, k: int = 4) -> list[str]:
    written = []
    files = sorted(glob.glob(os.path.join(eval_dir, "introspection", "*.npz")))
    success = {}
    results = os.path.join(eval_dir, "results.json")
    if os.path.isfile(results):
        with open(results) as f:
            success = {r["name"]: r["success"] for r in json.load(f) if r["kind"] == "task"}
    rows, groups, per_task = [], [], {}
    for path in files:
        task = os.path.splitext(os.path.basename(path))[0]
        z = _load_npz(path)
        if "skill_weights" in z and z["skill_weights"].size:
            w = z["skill_weights"]                      # [T+1, 2, K_ep, S]
            s = w.shape[-1]
            names = list(language.SKILL_TASKS[:s]) if s <= len(language.SKILL_TASKS) else None
            written.append(plots.skill_weights_figure(
                w[:, :, 0], os.path.join(out_dir, f"skill_weights_{task}.png"), names,
                steps=int(z["steps"][0]), title=f"{task}, seed {int(z['seeds'][0])}"))
            frames = _recorded_keyframes(z, "skill_weights")   # [M, 2, S]
            for a, arm in enumerate(plots.ARM_NAMES):
                rows.append(frames[:, a])
                groups += [f"{task}/{arm}"] * len(frames)
            if task in success:
                ent = plots.entropy(frames)                    # [M, 2]
                per_task[task] = {"success": success[task], "entropy": ent.mean(0)}
        if "masks" in z:
            written.append(plots.voxel_masks_figure(
                z["masks"], os.path.join(out_dir, f"voxel_masks_{task}.png"),
                title=f"{task}, seed {int(z['seeds'][0])}, first frame"))
    if rows:
        weights = np.concatenate(rows, 0)
        path, _ = plots.skill_clustering_figure(weights, groups,
                                                os.path.join(out_dir, "skill_clustering.png"), k=k)
        written.append(path)
    if per_task:
        s = rows[0].shape[-1]
        written.append(plots.entropy_success_figure(
            per_task, os.path.join(out_dir, "entropy_vs_success.png"), num_skills=s))
    return written


def main(argv=None) -> list[str]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter,
                                     epilog="\n".join(__doc__.splitlines()[1:]))
    parser.add_argument("--run", required=True)
    parser.add_argument("--eval", default=None)
    parser.add_argument("--out", default=None)
    parser.add_argument("--clusters", type=int, default=4, help="k of the k-means clustering")
    args = parser.parse_args(argv)
    if not os.path.isdir(args.run):
        raise FileNotFoundError(f"--run {args.run!r} is not a directory")
    out = args.out or os.path.join(args.run, "plots")
    written = []
    metrics = os.path.join(args.run, "metrics.jsonl")
    if os.path.isfile(metrics):
        records = plots.read_metrics(metrics)
        if records:
            written.append(plots.training_curves(records, os.path.join(out, "training_curves.png"),
                                                 title=os.path.basename(os.path.normpath(args.run))))
    else:
        print(f"no {metrics}: no training curves")
    eval_dir = args.eval or latest_eval(args.run)
    if eval_dir is None:
        print(f"no evaluation under {args.run}/eval (run experiments.evaluate --videos K)")
    else:
        written += eval_figures(eval_dir, out, args.clusters)
    for path in written:
        print(path)
    return written


if __name__ == "__main__":
    try:
        main()
    except (ValueError, FileNotFoundError) as e:
        sys.exit(f"error: {e}")
