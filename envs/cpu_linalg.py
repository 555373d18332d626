"""A work-around for a deadlock of jaxlib < 0.11.2 on CPU: batched Cholesky and LU one matrix at a time.

jaxlib 0.10.x runs a batched Cholesky (`potrf`) or LU (`getrf`) by splitting the batch over XLA's
intra-op thread pool and waiting for the parts (`ParallelBatchMap`) on a worker of that same pool.
When every worker waits so at once, no thread is left to run the parts and the program hangs with
the CPU idle. MJX runs batched Cholesky factorisations every physics step (the dense mass matrix,
the Newton solver) and the controller's IK an LU per arm, so on a 2-core machine (a pool of two
workers) long vmapped rollouts hung now and then (gdb, 2026-12-18: both `tf_XLAEigen` workers in
`BlockingCounter::Wait <- ParallelBatchMap <- CholeskyFactorization <- lapack_spotrf_ffi`, the
main thread in `BlockUntilReady`). jaxlib 0.11.2 runs those parts inline instead.

`install()` (called by `import envs`) lowers batched Cholesky and LU on CPU to a loop over the
batch of unbatched LAPACK calls, which ParallelBatchMap runs inline (a batch of one is never split);
unbatched calls, GPUs, and jaxlib >= 0.11.2 are left as they are. It relies on jax._src.lax.linalg
(stable across the 0.10 series that needs it). Not slower: a take_out_tray keyframe of 32 envs took
71 ms per physics substep with it and 84 without (2-core CPU, 2026-12-18). XLA's own Cholesky op
(what JAX uses where LAPACK is missing) also avoids the deadlock but made that step 39% slower.
"""
from __future__ import annotations

import functools

import jax
from jax._src.interpreters import mlir
from jax._src.lax import linalg as _linalg

FIXED_IN = (0, 11, 2)     # jaxlib runs ParallelBatchMap's parts inline from this version on
_installed = False


def _version(text: str) -> tuple[int, ...]:
  return tuple(int("".join(c for c in part if c.isdigit()) or 0) for part in text.split(".")[:3])


def needed() -> bool:
  """True for a jaxlib with the deadlock."""
  import jaxlib
  return _version(jaxlib.__version__) < FIXED_IN


def _one_at_a_time(prim, lapack_rule, multiple_results):
  """A CPU lowering of `prim` that runs a batched operand as a loop over unbatched calls."""
  def unbatched(operand, **params):
    lead = operand.shape[:-2]
    flat = operand.reshape((-1,) + operand.shape[-2:])
    out = jax.lax.map(lambda x: prim.bind(x, **params), flat)
    reshape = lambda y: y.reshape(lead + y.shape[1:])
    return [reshape(y) for y in out] if multiple_results else reshape(out)

  looped = mlir.lower_fun(unbatched, multiple_results=multiple_results)

  def rule(ctx, operand, **params):
    if len(ctx.avals_in[0].shape) == 2:
      return lapack_rule(ctx, operand, **params)
    return looped(ctx, operand, **params)
  return rule


def install() -> bool:
  """Registers the CPU lowerings once; returns whether they are in use."""
  global _installed
  if not _installed and needed():
    mlir.register_lowering(
        _linalg.cholesky_p, _one_at_a_time(_linalg.cholesky_p, _linalg._cholesky_cpu_lowering, False),
        platform="cpu")
    lu_cpu = functools.partial(_linalg._lu_cpu_gpu_lowering, target_name_prefix="cpu")
    mlir.register_lowering(_linalg.lu_p, _one_at_a_time(_linalg.lu_p, lu_cpu, True), platform="cpu")
    _installed = True
  return _installed
