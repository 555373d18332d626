"""Shared pytest configuration.

Compiled functions are expensive on CPU (MJX compiles take 20-30 s), so tests share them through
session-scoped fixtures defined next to the tests that use them.
"""
import os

# Keep JAX on the CPU in tests and make XLA use the few cores it has without oversubscription.
os.environ.setdefault("JAX_PLATFORMS", "cpu")

import jax
import pytest


@pytest.fixture(scope="session")
def empty_env():
  """The `empty` task with tiny cameras; its jitted batched reset/step are shared by all env tests."""
  import envs
  return envs.load("empty", camera={"height": 16, "width": 16})


@pytest.fixture(scope="session")
def empty_fns(empty_env):
  """(reset, step) jitted and vmapped over a batch axis, compiled once per session."""
  return jax.jit(jax.vmap(empty_env.reset)), jax.jit(jax.vmap(empty_env.step))
