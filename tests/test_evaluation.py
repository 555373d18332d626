"""Evaluation: action (un)discretisation, Wilson intervals, tables, the policy-in-the-loop rollout."""
import json
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from anybimanual_jax import evaluation
from anybimanual_jax.models import config as model_config
from anybimanual_jax.models import peract2
from envs.tasks import base as task_base

SPEC = evaluation.VoxelSpec()


def test_discretize_round_trip():
  rng = np.random.default_rng(0)
  pos = rng.uniform([-0.25, -0.45, 0.65], [0.65, 0.45, 1.55], (64, 3))
  yaw = rng.uniform(-np.pi, np.pi, 64)
  quat = np.stack([np.asarray(task_base.top_down_quat(y)) for y in yaw])
  flags = rng.integers(0, 2, (64, 2)).astype(np.float32)
  action = jnp.asarray(np.concatenate([pos, quat, flags], -1), jnp.float32)
  back = evaluation.undiscretize(evaluation.discretize(action, SPEC), SPEC)
  half_voxel = 0.5 * (SPEC.bounds[3] - SPEC.bounds[0]) / SPEC.voxel_size
  assert np.abs(np.asarray(back[:, :3]) - pos).max() <= half_voxel + 1e-6
  dot = np.abs(np.sum(np.asarray(back[:, 3:7]) * quat, -1))
  assert np.degrees(2 * np.arccos(np.clip(dot, 0, 1))).max() < 7.6   # <= 2.5 deg per euler axis
  np.testing.assert_array_equal(back[:, 7:], flags)
  # Discrete -> continuous -> discrete is exact.
  again = evaluation.discretize(back, SPEC)
  first = evaluation.discretize(action, SPEC)
  np.testing.assert_array_equal(again.translation_index, first.translation_index)
  np.testing.assert_array_equal(again.rotation_bins, first.rotation_bins)


def test_wilson_interval_known_values():
  lo, hi = evaluation.wilson_interval(5, 10)
  np.testing.assert_allclose([lo, hi], [0.2366, 0.7634], atol=1e-4)
  assert evaluation.wilson_interval(0, 100)[0] == 0.0
  np.testing.assert_allclose(evaluation.wilson_interval(100, 100)[1], 1.0)
  lo, hi = evaluation.wilson_interval(0, 100)
  np.testing.assert_allclose(hi, 0.0370, atol=1e-4)


def test_summary_tables_and_files(tmp_path):
  R = evaluation.EpisodeRecord
  records = ([R("press_buttons", i, i % 5, 3, i < 3) for i in range(4)] +
             [R("lift_ball", i, 0, 25, i == 0) for i in range(4)])
  rows = evaluation.write_results(str(tmp_path), records, header="# test")
  by_name = {r["name"]: r for r in rows}
  assert by_name["press_buttons"]["success"] == 0.75 and by_name["lift_ball"]["success"] == 0.25
  assert by_name["Generalized"]["tasks"] == ["press_buttons"]
  assert by_name["Sync"]["tasks"] == ["lift_ball"]
  assert by_name["Average"]["success"] == 0.5
  assert "Long" not in by_name   # no task of that group evaluated
  for name in ("results.md", "results.csv", "results.json", "episodes.jsonl"):
    assert os.path.exists(tmp_path / name)
  lines = (tmp_path / "episodes.jsonl").read_text().splitlines()
  assert len(lines) == 8 and json.loads(lines[0])["task"] == "press_buttons"
  assert "| press_buttons | 75.0 |" in (tmp_path / "results.md").read_text()


def test_evaluation_seeds_are_disjoint_from_demo_seeds():
  seeds = evaluation.evaluation_seeds(100)
  assert seeds.min() >= evaluation.EVAL_SEED_OFFSET > 100_000


def test_model_policy_in_the_loop():
  """A (random) tiny PerAct2 drives the env through the evaluation loop: shapes, no NaN."""
  env = envs.load("press_buttons", camera={"height": 8, "width": 8}, episode_length=2)
  cfg = model_config.PerActConfig.tiny()
  model = peract2.PerAct2(cfg)
  spec = evaluation.VoxelSpec(voxel_size=cfg.voxel_size)
  obs = model_config.example_observation(cfg, 1, num_arms=2)
  params = model.init(jax.random.key(0, impl="rbg"), obs)
  nv = env.num_variations
  lang = jnp.zeros((nv, cfg.lang_len, cfg.lang_dim))
  mask = jnp.ones((nv, cfg.lang_len), bool)
  policy = evaluation.model_policy(lambda p, o: model.apply(p, o), params, spec, lang, mask)
  records = evaluation.evaluate_task(env, policy, num_episodes=3, batch_size=2)
  assert [r.seed for r in records] == list(evaluation.evaluation_seeds(3))
  assert all(1 <= r.steps <= 2 for r in records)
  assert [r.variation for r in records] == [s % nv for s in evaluation.evaluation_seeds(3)]


def test_runner_policy_arrays_are_replaced_only_by_same_shapes():
  """`Runner.with_policy_arrays`: the parameters a runner was compiled for (here abstract) are swapped
  for others of the same structure, shapes and dtypes; anything else is an error naming the leaf."""
  abstract = {"w": jax.ShapeDtypeStruct((2, 3), jnp.float32)}
  tokens = jnp.zeros((1, 4, 5))
  policy = jax.tree_util.Partial(lambda params, tok, env, state, rng: None, abstract, tokens)
  runner = evaluation.Runner(fn=lambda p, s: p.args[0]["w"], policy=policy)
  bound = runner.with_policy_arrays({"w": jnp.ones((2, 3))}, tokens)
  assert bound.policy.func is policy.func
  assert float(bound(jnp.zeros(2, jnp.int32)).sum()) == 6.0
  with pytest.raises(ValueError, match=r"\['w'\] is float32\[3, 2\]"):
    runner.with_policy_arrays({"w": jnp.ones((3, 2))}, tokens)
  with pytest.raises(ValueError, match=r"int32.*compiled for float32"):
    runner.with_policy_arrays({"w": jnp.ones((2, 3), jnp.int32)}, tokens)
  with pytest.raises(ValueError, match="structure"):
    runner.with_policy_arrays({"v": jnp.ones((2, 3))}, tokens)


# press_buttons has the smallest geometric tolerance (a fingertip on a 26 mm cap); every task is
# measured by benchmarks/task_success.py (the "discretised expert" column). (lift_ball was replayed
# here too until 2026-12-23: ~70 s of the CPU suite, which ran past the CI limit.)
@pytest.mark.slow
@pytest.mark.parametrize("task", ["press_buttons"])
def test_discretized_expert_replay_succeeds(task):
  """The expert's keyframes through the policy's discretisation (V=100) still solve the task."""
  env = envs.load(task, render=False)
  policy = evaluation.discretized_expert_policy(SPEC)
  n = max(4, env.num_variations)
  records = evaluation.evaluate_task(env, policy, num_episodes=n, batch_size=n,
                                     num_steps=env.task.num_expert_steps)
  rate = np.mean([r.success for r in records])
  print(f"\n{task}: discretised expert replay {100 * rate:.0f}% of {n}")
  assert rate >= 0.95
