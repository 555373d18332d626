"""envs.rollout's keyframe loop on a stand-in env without physics: episodes freeze at success, and a
batch without recorded observations stops once all have succeeded, with the same outcome."""
import jax
import jax.numpy as jnp
import numpy as np

from envs import env as env_lib
from envs import rollout


class _CountdownEnv:
  """Episode b succeeds after `variation` keyframes (never, for a variation beyond the budget);
  obs "t" counts the keyframes the episode has executed."""
  episode_length = 8

  def reset(self, rng, variation):
    del rng
    zero = jnp.zeros((), jnp.int32)
    return env_lib.State(data=jnp.zeros(()), obs={"t": zero}, reward=jnp.zeros(()),
                         done=jnp.zeros((), bool), metrics={"success": jnp.zeros((), bool)},
                         info={"step": zero, "variation": variation})

  def step(self, state, action):
    del action
    step = state.info["step"] + 1
    return state.replace(obs={"t": step}, metrics={"success": step >= state.info["variation"]},
                         info={**state.info, "step": step})


def _policy(env, state, rng):
  del env, state, rng
  return jnp.zeros((2, 9))


def _run(variations, **kwargs):
  out = jax.jit(lambda v: rollout.rollout(_CountdownEnv(), _policy, jax.random.key(0), v, **kwargs))(
      jnp.asarray(variations, jnp.int32))
  return jax.device_get(out)


def test_batch_stops_once_every_episode_succeeded():
  out = _run([3, 5, 1])
  np.testing.assert_array_equal(out["success"], [True, True, True])
  np.testing.assert_array_equal(out["steps"], [3, 5, 1])
  assert out["keyframes"] == 5


def test_an_unfinished_episode_runs_the_whole_budget():
  out = _run([3, 99])
  np.testing.assert_array_equal(out["success"], [True, False])
  np.testing.assert_array_equal(out["steps"], [3, 8])
  assert out["keyframes"] == 8
  assert _run([3, 99], num_steps=4)["keyframes"] == 4


def test_recording_runs_the_budget_with_the_same_outcome():
  variations = [3, 5, 1]
  early, recorded = _run(variations), _run(variations, record_obs=True)
  np.testing.assert_array_equal(early["success"], recorded["success"])
  np.testing.assert_array_equal(early["steps"], recorded["steps"])
  assert recorded["keyframes"] == 8
  # The observation before each keyframe, then the final one; a finished episode stays frozen.
  np.testing.assert_array_equal(recorded["obs"]["t"][:, 0], [0, 1, 2, 3, 3, 3, 3, 3, 3])
  assert recorded["actions"].shape == (8, 3, 2, 9)
