"""MJX environments of anybimanual_jax (imports nothing from anybimanual_jax).

Public API:
  load(name, **overrides) -> Env; Env.reset(rng[, variation]) -> State; Env.step(state, action) -> State
  ALL_BIMANUAL_TASKS, ALL_UNIMANUAL_TASKS: registered task names; TABLE1_TASKS: the bimanual ones of the
  paper's Table 1 (all but the optional put_item_in_drawer); instructions(name) -> all variations'.
Tasks register themselves: every module under envs/tasks/ (and its bimanual/ and unimanual/ folders) is
imported here, so adding a task is adding one file.
"""
from __future__ import annotations

import importlib
import pkgutil

from envs import cpu_linalg

cpu_linalg.install()   # before anything compiles: see envs/cpu_linalg.py (a jaxlib < 0.11.2 deadlock)

from envs import tasks as _tasks  # noqa: E402
from envs.controller import ACTION_SHAPE, ControllerConfig, make_action
from envs.env import Env, EnvConfig, State, load
from envs.tasks.base import REGISTRY, Task, register


def _discover() -> None:
  for pkg_name in ("envs.tasks", "envs.tasks.bimanual", "envs.tasks.unimanual"):
    pkg = importlib.import_module(pkg_name)
    for mod in pkgutil.iter_modules(pkg.__path__):
      if not mod.ispkg and mod.name != "base":
        importlib.import_module(f"{pkg_name}.{mod.name}")


_discover()
ALL_BIMANUAL_TASKS = tuple(sorted(n for n, t in REGISTRY.items() if t.kind == "bimanual"))
ALL_UNIMANUAL_TASKS = tuple(sorted(n for n, t in REGISTRY.items() if t.kind == "unimanual"))
TABLE1_TASKS = tuple(n for n in ALL_BIMANUAL_TASKS if REGISTRY[n].in_table1)


def instructions(name: str) -> tuple[str, ...]:
  """The instruction of every variation of a registered task (no scene is built)."""
  if name not in REGISTRY:
    raise ValueError(f"unknown task {name!r}; known tasks: {sorted(REGISTRY)}")
  return REGISTRY[name]().instructions()
