"""Plots: numpy PCA / k-means / entropy against known answers, and every figure written from tiny
inputs (the AnyBimanual ones from a tiny AnyBimanual model's real aux outputs and aligner masks)."""
import json
import math
import os

import jax
import numpy as np
import pytest

from anybimanual_jax import plots
from anybimanual_jax.models import anybimanual


def test_kmeans_recovers_separated_blobs():
  rng = np.random.default_rng(0)
  centres = np.array([[0.0, 0.0, 5.0], [5.0, 0.0, 0.0], [0.0, 5.0, 0.0]])
  truth = np.repeat(np.arange(3), 20)
  x = centres[truth] + 0.1 * rng.normal(size=(60, 3))
  labels, found = plots.kmeans(x, 3, seed=1)
  # Same partition up to a permutation of the cluster ids.
  mapping = {t: labels[truth == t][0] for t in range(3)}
  assert len(set(mapping.values())) == 3
  assert all((labels[truth == t] == mapping[t]).all() for t in range(3))
  np.testing.assert_allclose(np.sort(found, axis=0), np.sort(centres, axis=0), atol=0.1)


def test_pca_of_rank_one_data():
  t = np.linspace(-1, 1, 50)[:, None]
  x = t * np.array([[1.0, 2.0, 2.0]]) + 3.0
  proj, ratio = plots.pca(x, 2)
  np.testing.assert_allclose(ratio[0], 1.0, atol=1e-9)
  np.testing.assert_allclose(np.abs(proj[:, 0]), np.abs(t[:, 0]) * 3.0, atol=1e-9)   # |(1,2,2)| = 3


def test_entropy_known_values():
  w = np.array([[1.0, 0.0, 0.0, 0.0], [0.25, 0.25, 0.25, 0.25], [0.0, 0.0, 0.0, 0.0], [2.0, 2.0, 0, 0]])
  np.testing.assert_allclose(plots.entropy(w), [0.0, math.log(4), 0.0, math.log(2)], atol=1e-12)


@pytest.fixture(scope="module")
def tiny_aux():
  """(aux, masks) of a tiny AnyBimanual on a batch of 3 random observations (masks [2, 3, N, C])."""
  cfg = anybimanual.AnyBimanualConfig.tiny(num_skills=6)
  obs, bank = anybimanual.example_inputs(cfg, 3)
  model = anybimanual.AnyBimanual(cfg)
  is_aligner = lambda m, name: type(m).__name__ == "VisualAligner" and name == "__call__"

  @jax.jit
  def run(obs, bank):
    variables = model.init(jax.random.PRNGKey(0), obs, bank)
    (_, aux), state = model.apply(variables, obs, deterministic=True,
                                  capture_intermediates=is_aligner, mutable=["intermediates"])
    (masks,) = state["intermediates"]["visual_aligner"]["__call__"]
    return aux, masks

  aux, masks = jax.device_get(run(obs, bank))
  return aux, np.stack(masks), cfg


def test_figures_from_tiny_anybimanual(tiny_aux, tmp_path):
  aux, masks, cfg = tiny_aux
  weights = np.transpose(aux["skill_weights"], (1, 0, 2))            # [T=3 keyframes, 2, K]
  assert weights.shape == (3, 2, 6)
  np.testing.assert_allclose(weights.sum(-1), 1.0, atol=1e-5)        # softmax weights
  np.testing.assert_allclose(plots.entropy(weights).T, aux["entropy"], atol=1e-5)
  out = [plots.skill_weights_figure(weights, str(tmp_path / "sw.png"), steps=2)]
  n = cfg.peract.num_voxel_tokens
  assert masks.shape == (2, 3, n, cfg.peract.token_dim)
  out.append(plots.voxel_masks_figure(masks[:, 0], str(tmp_path / "masks.png")))
  rows = weights.reshape(-1, 6)
  path, labels = plots.skill_clustering_figure(rows, ["a/right", "a/left"] * 3,
                                               str(tmp_path / "cluster.png"), k=2)
  assert labels.shape == (6,)
  out.append(path)
  out.append(plots.entropy_success_figure(
      {"a": {"success": 0.5, "entropy": [0.3, 0.9]}, "b": {"success": 0.1, "entropy": [1.2, 1.0]}},
      str(tmp_path / "ent.png"), num_skills=6))
  records = [{"step": s, "loss": 5.0 / s, "bc": 4.0 / s, "right/translation_acc": 0.1 * s,
              "left/translation_acc": 0.05 * s, "skill_loss": 1.0, "grad_norm": 2.0} for s in (1, 2, 3)]
  out.append(plots.training_curves(records, str(tmp_path / "curves.png")))
  for p in out:
    assert os.path.getsize(p) > 2000, p
  assert not [f for f in os.listdir(tmp_path) if f.endswith(".tmp")]
  with pytest.raises(ValueError, match="cube"):
    plots.voxel_masks_figure(np.ones((2, 7, 4)), str(tmp_path / "bad.png"))


def test_plots_cli_from_run_files(tiny_aux, tmp_path):
  """experiments.plots on a run directory laid out as experiments.train / evaluate write it."""
  from experiments import plots as plots_cli
  aux, masks, _ = tiny_aux
  run = tmp_path / "run"
  ev = run / "eval" / "step_4"
  (ev / "introspection").mkdir(parents=True)
  with open(run / "metrics.jsonl", "w") as f:
    for s in (2, 4):
      f.write(json.dumps({"step": s, "loss": 10.0 / s, "bc": 9.0 / s}) + "\n")
  json.dump([{"name": "lift_ball", "kind": "task", "success": 0.5, "successes": 1, "episodes": 2},
             {"name": "Average", "kind": "average", "success": 0.5, "tasks": ["lift_ball"]}],
            open(ev / "results.json", "w"))
  # Two recorded episodes, 3 frames each ([T+1, 2, K_ep, S]); episode 0 took 2 keyframes.
  w = np.transpose(aux["skill_weights"], (1, 0, 2))[:, :, None].repeat(2, axis=2)
  np.savez(ev / "introspection" / "lift_ball.npz", seeds=np.array([1000000, 1000001]),
           variations=np.zeros(2, int), steps=np.array([2, 1]), success=np.array([True, False]),
           skill_weights=w, entropy=np.zeros((3, 2, 2)), masks=masks[:, 0].astype(np.float16))
  written = plots_cli.main(["--run", str(run), "--clusters", "2"])
  names = sorted(os.path.basename(p) for p in written)
  assert names == ["entropy_vs_success.png", "skill_clustering.png", "skill_weights_lift_ball.png",
                   "training_curves.png", "voxel_masks_lift_ball.png"]
  assert all(os.path.dirname(p) == str(run / "plots") for p in written)
