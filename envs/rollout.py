"""Batched, jitted keyframe rollouts of a policy in an env (one loop over keyframes).

A policy here is `policy(env, state, rng) -> action [2, 9]` for one env; `rollout` vmaps it. The
scripted expert, a no-op (hold still) and a random-keyframe policy are provided; the evaluation of
learned policies (anybimanual_jax.evaluation) builds on the same loop.
"""
from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp

from envs import controller as controller_lib
from envs import env as env_lib
from envs import robot

Policy = Callable[[env_lib.Env, env_lib.State, jax.Array], jax.Array]

# Workspace box where random keyframes are drawn (world frame, metres): above the table.
RANDOM_LOW = (-0.05, -0.35, 0.76)
RANDOM_HIGH = (0.5, 0.35, 1.15)


def expert_policy(env: env_lib.Env, state: env_lib.State, rng: jax.Array) -> jax.Array:
  del rng
  return env.expert_action(state)


def noop_policy(env: env_lib.Env, state: env_lib.State, rng: jax.Array) -> jax.Array:
  """Hold still: the current TCP poses, gripper states unchanged, straight paths."""
  del rng
  pos, mat = env.controller.tcp_pose(state.data)
  quat = jax.vmap(robot.mat_to_quat)(mat)
  return controller_lib.make_action(pos, quat, state.info["gripper_open"], jnp.ones(2))


def random_policy(env: env_lib.Env, state: env_lib.State, rng: jax.Array) -> jax.Array:
  """Uniform positions in the workspace box, random orientations and gripper states."""
  del env, state
  k_pos, k_quat, k_grip, k_col = jax.random.split(rng, 4)
  pos = jax.random.uniform(k_pos, (2, 3), minval=jnp.array(RANDOM_LOW), maxval=jnp.array(RANDOM_HIGH))
  quat = jax.random.normal(k_quat, (2, 4))
  grip = jax.random.bernoulli(k_grip, 0.5, (2,)).astype(jnp.float32)
  col = jax.random.bernoulli(k_col, 0.5, (2,)).astype(jnp.float32)
  return controller_lib.make_action(pos, quat, grip, col)


def switch_policy(policies: tuple[Policy, ...]) -> Policy:
  """One policy that runs `policies[state.info["policy"]]`: different policies in one compiled
  rollout (episode b uses `policy_index[b]` of `rollout`). All branches are evaluated under vmap,
  so combine only cheap policies (expert / no-op / random)."""
  def policy(env, state, rng):
    branches = [lambda s, k, p=p: p(env, s, k) for p in policies]
    return jax.lax.switch(state.info["policy"], branches, state, rng)
  return policy


def rollout(env: env_lib.Env, policy: Policy, rng: jax.Array, variations: jax.Array,
            num_steps: int | None = None, record_obs: bool = False,
            policy_index: jax.Array | None = None):
  """Runs B episodes in parallel, stopping each at success (later actions are ignored), and the whole
  batch once all have succeeded (without `record_obs`).

  Args:
    env: the environment.
    policy: per-env policy function (see `switch_policy` to mix several in one rollout).
    rng: one PRNG key (split into B episode keys), or B episode keys (shape [B]) so that an
      episode's outcome depends only on its own key, not on the batch it runs in. Each episode key
      gives the reset key (fold_in 0) and the policy key of keyframe k (fold_in 1, then k).
    variations: int [B] variation of each episode.
    num_steps: keyframes to run (default: the env's episode length).
    record_obs: also return the per-keyframe observations and actions (the demo recorder uses it).
    policy_index: int [B], stored in `state.info["policy"]` for `switch_policy` (default zeros).

  Returns:
    dict with success [B] bool, steps [B] (keyframes until success or the budget), keyframes (how
    many keyframes the batch ran: the budget, or fewer once all succeeded), and, with
    record_obs, obs (each [T+1, B, ...]: the observation before each keyframe and the final one) and
    actions [T, B, 2, 9].
  """
  num_steps = num_steps or env.episode_length
  variations = jnp.asarray(variations, jnp.int32)
  batch = variations.shape[0]
  keys = rng if (rng.ndim == 1 and rng.shape[0] == batch) else jax.random.split(rng, batch)
  fold = jax.vmap(jax.random.fold_in, in_axes=(0, None))
  state = jax.vmap(env.reset)(fold(keys, 0), variations)
  index = jnp.zeros(batch, jnp.int32) if policy_index is None else jnp.asarray(policy_index, jnp.int32)
  state = state.replace(info={**state.info, "policy": index})
  policy_keys = fold(keys, 1)

  def one_step(state, k):
    action = jax.vmap(lambda s, key: policy(env, s, key))(state, fold(policy_keys, k))
    new = jax.vmap(env.step)(state, action)
    finished = state.metrics["success"]
    # Episodes that already succeeded stay as they were (no more actions are executed).
    new = jax.tree.map(lambda a, b: jnp.where(_bcast(finished, a), a, b), state, new)
    out = (state.obs, action) if record_obs else None
    return new, out

  if record_obs:
    state, trace = jax.lax.scan(one_step, state, jnp.arange(num_steps))
    keyframes = jnp.int32(num_steps)
  else:
    # Nothing to record: stop once every episode has succeeded (a batch of expert episodes ends after
    # the expert's keyframes, not the whole budget). The outcome is the scan's, keyframe for keyframe.
    def unfinished(carry):
      k, state = carry
      return (k < num_steps) & ~jnp.all(state.metrics["success"])

    def next_keyframe(carry):
      k, state = carry
      return k + 1, one_step(state, k)[0]

    keyframes, state = jax.lax.while_loop(unfinished, next_keyframe, (jnp.zeros((), jnp.int32), state))
  success = state.metrics["success"]
  result = {"success": success, "steps": state.info["step"], "keyframes": keyframes}
  if record_obs:
    obs, actions = trace
    result["obs"] = jax.tree.map(lambda seq, last: jnp.concatenate([seq, last[None]]), obs, state.obs)
    result["actions"] = actions
  return result


def _bcast(flag, x):
  return flag.reshape(flag.shape + (1,) * (x.ndim - flag.ndim))


def success_rate(env: env_lib.Env, policy: Policy, rng: jax.Array, variations,
                 num_steps: int | None = None) -> jax.Array:
  return jnp.mean(rollout(env, policy, rng, variations, num_steps)["success"])
