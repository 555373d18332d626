"""Shared pytest configuration.

Compiled functions are expensive on CPU (MJX compiles take 20-30 s), so tests share them through
session-scoped fixtures defined next to the tests that use them.
"""
import os

# Keep JAX on the CPU in tests and make XLA use the few cores it has without oversubscription.
os.environ.setdefault("JAX_PLATFORMS", "cpu")
# Most tests compile large programs (an MJX step per task, tiny models' train steps) and run them on
# tiny batches for a few steps, so XLA's compile time dominates them on CPU: they compile with most of
# XLA's optimisations off (`jax_disable_most_optimizations`: LLVM -O0 without its expensive passes;
# floating point semantics unchanged). A test marked `xla_optimized` runs its programs for long
# (hundreds of train steps, the task modules' episodes) and compiles with the optimisations on.
# Measured on this 2-core CPU alone, 2026-12-23 (tests/test_tasks_unimanual's runner, batch 2, with the
# fusion-emitter flag below): turn_tap's runner compiled in 18.8 s off / 25.5 s on and ran its 4
# expert keyframes in 4.2 s off / 0.7 s on; stack_cups 23.8 s / 28.5 s and 12 keyframes 45.4 s / 12.2 s.
# Subprocesses of the tests inherit the "off" default through the environment.
os.environ.setdefault("JAX_DISABLE_MOST_OPTIMIZATIONS", "1")
# XLA's CPU fusion emitters compile slower than its older loop emitters (same measurement: turn_tap's
# runner 26.4-27.4 s -> 18.8-20.2 s off, stack_cups 43.9 s -> 28.5 s on, running as fast or faster).
FAST_COMPILE_FLAG = "--xla_cpu_use_fusion_emitters=false"
if FAST_COMPILE_FLAG not in os.environ.get("XLA_FLAGS", ""):
  os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} {FAST_COMPILE_FLAG}".strip()

import jax
import pytest


@pytest.hookimpl(tryfirst=True)
def pytest_runtest_setup(item):
  """Picks XLA's optimisation level for the test before its fixtures are set up (they compile too)."""
  optimized = item.get_closest_marker("xla_optimized") is not None
  jax.config.update("jax_disable_most_optimizations", not optimized)


def pytest_configure(config):
  """Turns on JAX's persistent compilation cache for the test run.

  Many tests compile the same programs (an env's reset and step, a tiny model's train step) through
  separate `jax.jit` wrappers, and the two pytest-xdist workers compile the same ones again; XLA's
  compile of an MJX step takes 30-40 s on these CPUs. The cache lives in pytest's cache directory (so
  a second local run reuses it), or with `-p no:cacheprovider` in a temporary directory that the
  controller creates and its workers inherit through ANYBIMANUAL_TEST_JAX_CACHE.
  """
  path = os.environ.get("ANYBIMANUAL_TEST_JAX_CACHE")
  if not path:
    cache = getattr(config, "cache", None)
    if cache is not None:
      path = str(cache.mkdir("jax_compilation"))
    else:
      import tempfile
      path = tempfile.mkdtemp(prefix="anybimanual-jax-cache-")
    os.environ["ANYBIMANUAL_TEST_JAX_CACHE"] = path
  jax.config.update("jax_compilation_cache_dir", path)
  jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
  jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)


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


COMMITTED_TINY_DEMOS = os.path.join(os.path.dirname(os.path.abspath(__file__)), "fixtures", "tiny_demos")


def _committed_tiny_demos_current() -> bool:
  """Whether the committed tiny demo set (tests/fixtures/tiny_demos) was made from the current envs
  sources (its SOURCE_HASH file); warns when it is stale."""
  try:
    with open(os.path.join(COMMITTED_TINY_DEMOS, "SOURCE_HASH")) as f:
      committed = f.read().strip()
  except FileNotFoundError:
    return False
  current = _envs_source_hash()
  if committed != current:
    import warnings
    warnings.warn(f"tests/fixtures/tiny_demos is stale (made from envs sources {committed}, now "
                  f"{current}): the tests regenerate it (minutes); refresh the committed copy with "
                  "`python tests/conftest.py`")
  return committed == current


def make_tiny_demos(root, use_committed: bool = True) -> dict:
  """Fills `root` with the tiny demo dataset (copied from the committed set while that is current,
  else generated) unless it is there; returns {task: (episodes, manifest)}.

  Under pytest-xdist the workers share `root`: a lock file makes one of them fill it while the
  others wait, then read it.
  """
  import fcntl
  import shutil
  from envs import demos
  from experiments import generate_demos
  os.makedirs(str(root), exist_ok=True)
  committed = use_committed and _committed_tiny_demos_current()
  out = {}
  with open(os.path.join(str(root), ".lock"), "w") as lock:
    fcntl.flock(lock, fcntl.LOCK_EX)
    for task in TINY_DEMO_TASKS:
      task_dir = os.path.join(str(root), task)
      if committed and not os.path.isdir(task_dir):
        shutil.copytree(os.path.join(COMMITTED_TINY_DEMOS, task), task_dir)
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

  Generating it compiles two tasks' expert rollouts (about 10 minutes on 2 CPU cores), so a copy is
  committed (tests/fixtures/tiny_demos, with the hash of the envs sources it was made from) and used
  while that hash matches; otherwise it is generated in pytest's cache directory (or a temporary one
  with `-p no:cacheprovider`) under the hash: a changed env regenerates it.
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
# A group name must not end in ']': xdist reads the group from the node id's '@' suffix only when
# that comes after the last ']' (a parametrised test's id), and otherwise schedules the test on its
# own, so both workers compiled the same runner at once.

def xdist_group(module: str, runner_param=None) -> str:
  return module if runner_param is None else f"{module}--{runner_param}"


def pytest_collection_modifyitems(items):
  for item in items:
    callspec = getattr(item, "callspec", None)
    param = callspec.params.get("runner") if callspec is not None else None
    item.add_marker(pytest.mark.xdist_group(xdist_group(item.module.__name__, param)))


if __name__ == "__main__":
  # Refreshes the committed tiny demo set: `python tests/conftest.py` (after changing envs/).
  import shutil
  import tempfile
  parent = os.path.dirname(COMMITTED_TINY_DEMOS)
  tmp = tempfile.mkdtemp(prefix=".tiny_demos-", dir=parent)
  make_tiny_demos(tmp, use_committed=False)
  os.remove(os.path.join(tmp, ".lock"))
  with open(os.path.join(tmp, "SOURCE_HASH"), "w") as f:
    f.write(_envs_source_hash() + "\n")
  old = COMMITTED_TINY_DEMOS + ".old"
  if os.path.isdir(COMMITTED_TINY_DEMOS):
    os.rename(COMMITTED_TINY_DEMOS, old)
  os.rename(tmp, COMMITTED_TINY_DEMOS)
  shutil.rmtree(old, ignore_errors=True)
  print(f"wrote {COMMITTED_TINY_DEMOS} (envs sources {_envs_source_hash()})")
