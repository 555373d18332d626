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


# --------------------------------------------------------------------------------------------------
# A tiny real demo dataset (training tests): 2 tasks x 4 demos, 16 x 16 cameras.
TINY_DEMO_TASKS = ("press_buttons", "handover_easy")
TINY_DEMO_EPISODES = 4
TINY_DEMO_IMAGE = 16


def _envs_source_hash() -> str:
  import hashlib
  import pathlib
  root = pathlib.Path(__file__).resolve().parent.parent / "envs"
  files = sorted(root.glob("*.py")) + sorted((root / "tasks").glob("*.py")) + [
      root / "tasks" / "bimanual" / f"{task}.py" for task in TINY_DEMO_TASKS]
  h = hashlib.sha256()
  for path in files:   # the env core and the two tasks' modules (other tasks do not matter)
    h.update(str(path.relative_to(root)).encode())
    h.update(path.read_bytes())
  return h.hexdigest()[:16]


def make_tiny_demos(root) -> dict:
  """Generates (or reuses) the tiny demo dataset under `root`; returns {task: (episodes, manifest)}.

  Under pytest-xdist the workers share `root`: a lock file makes one of them generate it while the
  others wait, then read it.
  """
  import fcntl
  from envs import demos
  from experiments import generate_demos
  os.makedirs(str(root), exist_ok=True)
  out = {}
  with open(os.path.join(str(root), ".lock"), "w") as lock:
    fcntl.flock(lock, fcntl.LOCK_EX)
    for task in TINY_DEMO_TASKS:
      task_dir = os.path.join(str(root), task)
      try:
        complete = len(demos.read_manifest(task_dir)["episodes"]) >= TINY_DEMO_EPISODES
      except (FileNotFoundError, ValueError):
        complete = False
      if not complete:
        generate_demos.generate_task(task, TINY_DEMO_EPISODES, str(root), TINY_DEMO_IMAGE,
                                     batch_size=TINY_DEMO_EPISODES)
      out[task] = demos.load_task(task_dir, max_episodes=TINY_DEMO_EPISODES)
  return out


@pytest.fixture(scope="session")
def tiny_demo_root(request, tmp_path_factory):
  """Directory of the tiny real demo dataset (press_buttons, handover_easy; 4 demos; 16 x 16).

  Generating it compiles two tasks' expert rollouts (minutes on 2 CPU cores), so it is cached in
  pytest's cache directory (or a temporary one with `-p no:cacheprovider`) under a hash of the envs
  sources that it depends on: a changed env regenerates it.
  """
  cache = getattr(request.config, "cache", None)
  base = cache.mkdir("anybimanual_demos") if cache is not None else tmp_path_factory.mktemp("demos")
  root = base / _envs_source_hash()
  make_tiny_demos(root)
  return str(root)


@pytest.fixture(scope="session")
def tiny_demos(tiny_demo_root):
  """{task: (episodes, manifest)} of the tiny real demo dataset."""
  return make_tiny_demos(tiny_demo_root)


# --------------------------------------------------------------------------------------------------
# pytest-xdist (the README's test command runs `-n 2 --dist loadgroup`): tests that share compiled
# functions run on the same worker. One group per test module; the modules whose module-scoped `runner`
# fixture is parametrised by task (one compiled episode runner per task) get one group per task.

def pytest_collection_modifyitems(items):
  for item in items:
    group = item.module.__name__
    callspec = getattr(item, "callspec", None)
    if callspec is not None and "runner" in callspec.params:
      group += f"[{callspec.params['runner']}]"
    item.add_marker(pytest.mark.xdist_group(group))
