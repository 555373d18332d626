"""envs.cpu_linalg: batched Cholesky and LU on CPU run one matrix at a time (jaxlib < 0.11.2 deadlock)."""
from __future__ import annotations

import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs  # noqa: F401  (installs the lowerings)
from envs import cpu_linalg


def _spd(batch, n, seed=0):
  a = np.random.default_rng(seed).normal(size=(batch, n, n)).astype(np.float32)
  return a @ a.transpose(0, 2, 1) + n * np.eye(n, dtype=np.float32)


@pytest.mark.skipif(not cpu_linalg.needed(), reason="this jaxlib has no ParallelBatchMap deadlock")
def test_batched_factorisations_call_lapack_on_single_matrices():
  assert cpu_linalg.install(), "import envs installs the lowerings"
  spd, rhs = _spd(8, 12), np.ones((8, 12), np.float32)
  chol = jax.vmap(lambda m: jax.scipy.linalg.cho_factor(m, lower=True)[0])
  solve = jax.vmap(lambda m, b: jnp.linalg.solve(m, b))
  for fn, args, target in ((chol, (spd,), "potrf"), (solve, (spd, rhs), "getrf")):
    text = jax.jit(fn).lower(*args).compile().as_text()
    calls = [line for line in text.splitlines() if f"lapack_s{target}_ffi" in line and "custom-call" in line]
    assert calls, f"{target}: expected a LAPACK call in the HLO"
    for line in calls:
      shape = re.search(r"custom-call\(.*?\).*?operand_layout_constraints=\{f32\[([\d,]*)\]", line).group(1)
      assert len(shape.split(",")) == 2, f"{target} called on a batch ({shape}): {line[:200]}"


def test_results_match_numpy():
  spd, rhs = _spd(6, 10, seed=1), np.random.default_rng(2).normal(size=(6, 10)).astype(np.float32)
  lower = jax.jit(jax.vmap(lambda m: jax.scipy.linalg.cho_factor(m, lower=True)[0]))(spd)
  np.testing.assert_allclose(np.tril(np.asarray(lower)), np.linalg.cholesky(spd), rtol=1e-5, atol=1e-5)
  x = jax.jit(jax.vmap(jnp.linalg.solve))(spd, rhs)
  np.testing.assert_allclose(np.asarray(x), np.linalg.solve(spd, rhs[..., None])[..., 0], rtol=1e-4, atol=1e-5)
  # Nested batch dimensions and a single matrix take the same lowering.
  nested = jax.jit(jax.vmap(jax.vmap(lambda m: jnp.linalg.cholesky(m))))(spd.reshape(2, 3, 10, 10))
  np.testing.assert_allclose(np.asarray(nested).reshape(6, 10, 10), np.linalg.cholesky(spd), rtol=1e-5, atol=1e-5)
  np.testing.assert_allclose(np.asarray(jnp.linalg.cholesky(spd[0])), np.linalg.cholesky(spd[0]), rtol=1e-5, atol=1e-5)


def test_version_gate():
  assert cpu_linalg._version("0.10.2") < cpu_linalg.FIXED_IN <= cpu_linalg._version("0.11.2")
  assert cpu_linalg._version("0.12.0.dev20270101") > cpu_linalg.FIXED_IN
