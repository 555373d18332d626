"""Vectorised evaluation: B episodes per task in parallel with the policy in the loop.

Each keyframe step of an episode: the env's six cameras (already rendered into `state.obs`) ->
world point cloud -> `geometry.voxelize` -> the policy's greedy discrete action (voxel index, euler
bins, gripper, collision flag) -> continuous keyframe action -> `env.step`; up to the episode budget
(25 keyframes), stopping each episode at success. One `lax.scan` (envs.rollout) per batch of episodes.

Seeds. Episode i of a task uses seed `EVAL_SEED_OFFSET + i` and variation `seed % num_variations`;
demo generation uses seeds from 0 (experiments.generate_demos), so with fewer than one million demos
per task the two never meet.

Results: per task successes / episodes, the mean and its 95% Wilson interval; the ablation groups
(Long, Generalized, Sync) and the average over tasks; written as Markdown, CSV and JSON, plus one
JSON line per episode (task, seed, variation, steps, success).
"""
from __future__ import annotations

import csv
import dataclasses
import functools
import io
import json
import math
import os
from typing import Callable, Iterable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from anybimanual_jax import fileio
from anybimanual_jax import geometry
from anybimanual_jax.models import config as model_config
from anybimanual_jax.models import peract

EVAL_SEED_OFFSET = 1_000_000

# The paper's task groups (Table 2); tasks that are not registered are skipped.
GROUPS = {
    "Long": ("pick_plate", "pick_laptop", "put_in_fridge", "handover_item", "bimanual_sweep_to_dustpan",
             "take_out_tray", "handover_easy"),
    "Generalized": ("press_buttons", "handover_item"),
    "Sync": ("lift_ball", "lift_tray", "straighten_rope", "push_box"),
}


@dataclasses.dataclass(frozen=True)
class VoxelSpec:
  """How observations become the policy's voxel grid."""
  bounds: tuple[float, ...] = geometry.SCENE_BOUNDS
  voxel_size: int = 100
  rotation_resolution: int = geometry.ROTATION_RESOLUTION
  cameras: tuple[int, ...] | None = None   # camera indices that feed the grid (None = all)


# -------------------------------------------------------------------------------------------------
# Continuous keyframe actions <-> discrete policy actions

def discretize(action: jax.Array, spec: VoxelSpec) -> model_config.Action:
  """Keyframe actions [..., 9] (xyz, quat wxyz, gripper_open, ignore_collisions) -> Action."""
  action = jnp.asarray(action, jnp.float32)
  return model_config.Action(
      translation_index=geometry.point_to_voxel_index(action[..., :3], spec.bounds, spec.voxel_size),
      rotation_bins=geometry.quaternion_to_discrete_euler(
          geometry.normalize_quaternion(action[..., 3:7]), spec.rotation_resolution),
      gripper_open=(action[..., 7] > 0.5).astype(jnp.int32),
      ignore_collisions=(action[..., 8] > 0.5).astype(jnp.int32))


def undiscretize(action: model_config.Action, spec: VoxelSpec) -> jax.Array:
  """Action -> keyframe actions [..., 9]: voxel centre, quaternion of the bins, flags."""
  pos = geometry.voxel_index_to_point(action.translation_index, spec.bounds, spec.voxel_size)
  quat = geometry.discrete_euler_to_quaternion(action.rotation_bins, spec.rotation_resolution)
  flags = jnp.stack([action.gripper_open, action.ignore_collisions], -1).astype(jnp.float32)
  return jnp.concatenate([pos, quat, flags], axis=-1)


def voxelize_observation(obs: dict, spec: VoxelSpec) -> jax.Array:
  """One env's camera observation -> [V, V, V, 10]."""
  cams = slice(None) if spec.cameras is None else jnp.asarray(spec.cameras)
  return geometry.voxelize_cameras(obs["points"][cams], obs["rgb"][cams], obs["valid"][cams],
                                   spec.bounds, spec.voxel_size)


# -------------------------------------------------------------------------------------------------
# Policies (per env, vmapped by envs.rollout)

PredictFn = Callable[[object, model_config.Observation], model_config.QOutputs]


def model_policy(predict: PredictFn, params, spec: VoxelSpec, lang_tokens: jax.Array,
                 lang_mask: jax.Array, acting_arm: int | None = None):
  """A policy from a Q-network.

  Args:
    predict: `(params, Observation) -> QOutputs` with a leading arm axis `[2, B, ...]` for bimanual
      models, or `[B, ...]` for a unimanual PerAct (then `acting_arm` says which arm it drives).
    params: the network's variables, as `predict` takes them.
    spec: voxelisation settings (bounds and V must match the network).
    lang_tokens, lang_mask: [num_variations, L, D] / [num_variations, L]: the task's instructions.
    acting_arm: None for bimanual networks; 0/1 for a unimanual PerAct.
  """
  bound = functools.partial(_model_policy, predict, spec, acting_arm)
  # A pytree policy: the parameters and instructions are arguments of the compiled rollout, not
  # constants in it (see `make_runner`).
  return jax.tree_util.Partial(bound, params, jnp.asarray(lang_tokens), jnp.asarray(lang_mask))


def _model_policy(predict, spec, acting_arm, params, lang_tokens, lang_mask, env, state, rng):
  del env, rng
  voxels = voxelize_observation(state.obs, spec)
  proprio = state.obs["proprio"]
  proprio = proprio.reshape(-1) if acting_arm is None else proprio[acting_arm]
  var = state.info["variation"]
  obs = model_config.Observation(voxels[None], proprio[None], lang_tokens[var][None],
                                 lang_mask[var][None])
  greedy = peract.greedy_action(predict(params, obs))
  if acting_arm is None:
    return undiscretize(jax.tree.map(lambda x: x[:, 0], greedy), spec)        # [2, 9]
  arm_action = undiscretize(jax.tree.map(lambda x: x[0], greedy), spec)       # [9]
  return jnp.zeros((2, 9), jnp.float32).at[acting_arm].set(arm_action)


def discretized_expert_policy(spec: VoxelSpec):
  """The scripted expert's keyframes passed through the policy's discretisation (replay check)."""

  def policy(env, state, rng):
    del rng
    return undiscretize(discretize(env.expert_action(state), spec), spec)

  return policy


# -------------------------------------------------------------------------------------------------
# Running and summarising

class EpisodeRecord(NamedTuple):
  task: str
  seed: int
  variation: int
  steps: int
  success: bool


def evaluation_seeds(num_episodes: int, seed_offset: int = EVAL_SEED_OFFSET) -> np.ndarray:
  return np.arange(seed_offset, seed_offset + num_episodes)


def as_pytree_policy(policy) -> jax.tree_util.Partial:
  """`policy` as a pytree that a jitted function takes as an argument (a plain function becomes a
  `jax.tree_util.Partial` without arrays)."""
  return policy if isinstance(policy, jax.tree_util.Partial) else jax.tree_util.Partial(policy)


class Runner(NamedTuple):
  """`runner(seeds [B]) -> rollout dict`; `runner.compile(B)` compiles it ahead of time."""
  fn: Callable          # jitted (policy, seeds) -> rollout dict
  policy: jax.tree_util.Partial

  def __call__(self, seeds):
    return self.fn(self.policy, seeds)

  def compile(self, batch_size: int) -> "Runner":
    """The runner compiled for `batch_size` episodes (seeds [B] int32). The policy's arrays may be
    `jax.ShapeDtypeStruct`s: the program depends only on their shapes and dtypes, so it can be
    compiled before the parameters exist and given them later (`with_policy_arrays`)."""
    seeds = jax.ShapeDtypeStruct((batch_size,), jnp.int32)
    return Runner(self.fn.lower(self.policy, seeds).compile(), self.policy)

  def with_policy_arrays(self, *args) -> "Runner":
    """The same runner with the policy's array arguments replaced (same pytree structure, shapes and
    dtypes; checked, naming the first leaf that differs)."""
    old = jax.tree_util.tree_flatten_with_path(self.policy.args)[0]
    new = jax.tree_util.tree_flatten_with_path(args)[0]
    old_paths = [jax.tree_util.keystr(k) for k, _ in old]
    new_paths = [jax.tree_util.keystr(k) for k, _ in new]
    if old_paths != new_paths:
      missing = sorted(set(old_paths) - set(new_paths)) or sorted(set(new_paths) - set(old_paths))
      raise ValueError(f"policy arrays differ in structure from the compiled runner's (first "
                       f"difference: {(missing or [new_paths])[0]})")
    for (path, a), (_, b) in zip(old, new):
      if (tuple(a.shape), jnp.dtype(a.dtype)) != (tuple(jnp.shape(b)), jnp.result_type(b)):
        raise ValueError(f"policy array {jax.tree_util.keystr(path)} is {jnp.result_type(b)}"
                         f"{list(jnp.shape(b))}; the runner was compiled for {jnp.dtype(a.dtype)}"
                         f"{list(a.shape)}")
    leaves = [b for _, b in new]
    args = jax.tree_util.tree_unflatten(jax.tree_util.tree_structure(self.policy.args), leaves)
    return self._replace(policy=jax.tree_util.Partial(self.policy.func, *args))


def make_runner(env, policy, num_steps: int | None = None) -> Runner:
  """The jitted episode runner of one env and policy (compiled once per batch size).

  The policy's arrays (a model policy's parameters and instructions) are arguments of the compiled
  rollout, not constants folded into it: its program does not depend on their values, so every
  checkpoint of a run (and every run of a sweep point's shape) compiles the same program, which
  JAX's compilation cache can reuse.
  """
  from envs import rollout  # envs' public API (imports nothing from us)

  @jax.jit
  def run(policy, seeds):
    keys = jax.vmap(jax.random.key)(seeds.astype(jnp.uint32))
    return rollout.rollout(env, policy, keys, seeds % env.num_variations, num_steps)

  return Runner(run, as_pytree_policy(policy))


def evaluate_task(env, policy, num_episodes: int, batch_size: int = 50,
                  seed_offset: int = EVAL_SEED_OFFSET, num_steps: int | None = None,
                  runner=None) -> list[EpisodeRecord]:
  """Runs `num_episodes` episodes in batches of `batch_size` (the last batch is padded)."""
  run = runner or make_runner(env, policy, num_steps)
  seeds = evaluation_seeds(num_episodes, seed_offset)
  records = []
  for start in range(0, num_episodes, batch_size):
    chunk = seeds[start:start + batch_size]
    padded = np.concatenate([chunk, np.full(batch_size - len(chunk), chunk[-1])])
    out = jax.device_get(run(jnp.asarray(padded, jnp.int32)))
    for b, seed in enumerate(chunk):
      records.append(EpisodeRecord(env.name, int(seed), int(seed % env.num_variations),
                                   int(out["steps"][b]), bool(out["success"][b])))
  return records


def wilson_interval(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
  """95% Wilson score interval of a binomial proportion."""
  if n == 0:
    return (0.0, 0.0)
  p = successes / n
  denom = 1 + z * z / n
  centre = (p + z * z / (2 * n)) / denom
  half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
  return (max(0.0, centre - half), min(1.0, centre + half))


def summarize(records: Iterable[EpisodeRecord]) -> list[dict]:
  """Rows: one per task (sorted), then the groups present, then 'Average' (mean over tasks)."""
  by_task: dict[str, list[EpisodeRecord]] = {}
  for r in records:
    by_task.setdefault(r.task, []).append(r)
  rows = []
  for task in sorted(by_task):
    recs = by_task[task]
    k, n = sum(r.success for r in recs), len(recs)
    lo, hi = wilson_interval(k, n)
    rows.append({"name": task, "kind": "task", "successes": k, "episodes": n,
                 "success": k / n, "ci_low": lo, "ci_high": hi})
  task_rows = {r["name"]: r for r in rows}
  for group, members in GROUPS.items():
    present = [task_rows[t] for t in members if t in task_rows]
    if present:
      rows.append({"name": group, "kind": "group", "tasks": [r["name"] for r in present],
                   "success": float(np.mean([r["success"] for r in present]))})
  if task_rows:
    rows.append({"name": "Average", "kind": "average", "tasks": sorted(task_rows),
                 "success": float(np.mean([r["success"] for r in task_rows.values()]))})
  return rows


def markdown_table(rows: list[dict]) -> str:
  lines = ["| task | success % | 95% CI | episodes |", "|---|---:|---:|---:|"]
  for r in rows:
    if r["kind"] == "task":
      lines.append(f"| {r['name']} | {100 * r['success']:.1f} | {100 * r['ci_low']:.1f}-"
                   f"{100 * r['ci_high']:.1f} | {r['episodes']} |")
    else:
      lines.append(f"| **{r['name']}** ({len(r['tasks'])} tasks) | {100 * r['success']:.1f} | | |")
  return "\n".join(lines) + "\n"


def write_results(out_dir: str, records: list[EpisodeRecord], header: str = "") -> list[dict]:
  """Writes results.md / results.csv / results.json / episodes.jsonl into out_dir; returns rows."""
  rows = summarize(records)
  fileio.atomic_write_text(os.path.join(out_dir, "results.md"), (header + "\n\n" if header else "") +
               markdown_table(rows))
  buf = io.StringIO()
  writer = csv.DictWriter(buf, fieldnames=["name", "kind", "success", "ci_low", "ci_high",
                                           "successes", "episodes"], extrasaction="ignore")
  writer.writeheader()
  writer.writerows(rows)
  fileio.atomic_write_text(os.path.join(out_dir, "results.csv"), buf.getvalue())
  fileio.atomic_write_text(os.path.join(out_dir, "results.json"), json.dumps(rows, indent=1))
  fileio.atomic_write_text(os.path.join(out_dir, "episodes.jsonl"),
               "".join(json.dumps(r._asdict()) + "\n" for r in records))
  return rows
