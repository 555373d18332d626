"""Compile many jitted functions at once, then time them one by one.

MJX rollouts take tens of seconds to compile each (DESIGN.md) and a benchmark over every task
compiles one per task; XLA compiles without holding the GIL, so threads overlap the compiles on a
many-core host. Only the compiles overlap: the timed runs that follow use the device alone.
"""
from __future__ import annotations

import concurrent.futures
import time
from typing import Callable, Mapping, TypeVar

T = TypeVar("T")


def build_all(builders: Mapping[str, Callable[[], T]], workers: int) -> dict[str, tuple[T, float]]:
  """{name: builder} -> {name: (builder(), seconds it took)}, `workers` builders at a time.

  A builder typically traces, lowers and compiles (`jax.jit(f).lower(*args).compile()`). With
  `workers` > 1 the seconds of one builder include waiting for the others (they share the CPUs).
  Results keep the order of `builders`; the first exception is raised.
  """
  def timed(build):
    start = time.perf_counter()
    value = build()
    return value, time.perf_counter() - start

  if workers <= 1:
    return {name: timed(build) for name, build in builders.items()}
  with concurrent.futures.ThreadPoolExecutor(max_workers=workers) as pool:
    futures = {name: pool.submit(timed, build) for name, build in builders.items()}
    return {name: future.result() for name, future in futures.items()}
