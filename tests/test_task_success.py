"""benchmarks/task_success.py's bookkeeping: per-batch progress files and resuming from them.

The rollout is replaced by a fake (no MJX compile): these tests check which episodes run and how their
successes are counted, not the tasks (tests/test_tasks_*.py and the benchmark itself do that).
"""
import json
import pathlib
import types

import jax
import numpy as np
import pytest

from benchmarks import task_success

VARIATIONS, SEEDS, BATCH = 2, 5, 4   # 4 policies x 2 variations x 5 seeds = 40 episodes = 10 batches


class FakeRun:
  """Success = (episode-key parity + policy + variation) is odd, so every policy/variation gets a distinct rate;
  raises after `fail_after` calls (a crash mid-run)."""

  def __init__(self, fail_after=None):
    self.calls, self.fail_after = [], fail_after

  def __call__(self, keys, variations, policy_index):
    if self.fail_after is not None and len(self.calls) == self.fail_after:
      raise KeyboardInterrupt("simulated crash")
    self.calls.append((np.asarray(policy_index).tolist(), np.asarray(variations).tolist()))
    key_parity = np.asarray(jax.random.key_data(keys), np.int64).sum(-1) % 2   # fixed per (variation, seed)
    return (np.asarray(policy_index) + np.asarray(variations) + key_parity) % 2 == 1


ENV = types.SimpleNamespace(num_variations=VARIATIONS)


def _measure(run, progress=None):
  return task_success.measure_task("fake", ENV, run, SEEDS, BATCH, progress)


def test_resume_after_crash_matches_an_uninterrupted_run(tmp_path):
  whole = _measure(FakeRun())
  progress = tmp_path / "fake.json"
  crashing = FakeRun(fail_after=3)
  with pytest.raises(KeyboardInterrupt):
    _measure(crashing, progress)
  saved = json.loads(progress.read_text())
  assert len(saved["success"]) == 3 * BATCH   # the three finished batches, nothing of the fourth
  resumed_run = FakeRun()
  resumed = _measure(resumed_run, progress)
  assert len(resumed_run.calls) == 10 - 3      # the saved batches were not run again
  assert resumed["episodes_resumed"] == 3 * BATCH
  for name in task_success.POLICIES:
    assert resumed[name] == whole[name]
  assert resumed["meets_bars"] == whole["meets_bars"]
  # A finished file resumes to the same numbers without running anything.
  again = FakeRun()
  assert _measure(again, progress)["expert"] == whole["expert"] and not again.calls


def test_rates_count_each_policy_and_variation():
  result = _measure(FakeRun())
  assert result["episodes"] == 4 * VARIATIONS * SEEDS
  rates = np.array([result[name] for name in task_success.POLICIES])
  assert rates.shape == (4, VARIATIONS)
  # The fake's success flips with policy + variation parity: neighbours sum to one episode's worth.
  np.testing.assert_allclose(rates[0, 0] + rates[1, 0], 1.0)
  np.testing.assert_allclose(rates[0, 0] + rates[0, 1], 1.0)


@pytest.mark.parametrize("field, value", [("seeds_per_variation", 7), ("batch_size", 8), ("code", "0" * 64),
                                          ("variations", 3)])
def test_progress_of_other_arguments_or_code_is_refused(tmp_path, field, value):
  progress = tmp_path / "fake.json"
  with pytest.raises(KeyboardInterrupt):
    _measure(FakeRun(fail_after=2), progress)
  saved = json.loads(progress.read_text())
  saved[field] = value
  progress.write_text(json.dumps(saved))
  with pytest.raises(ValueError, match=field):
    _measure(FakeRun(), progress)


def test_unreadable_progress_file_is_refused(tmp_path):
  progress = tmp_path / "fake.json"
  progress.write_text("{not json")
  with pytest.raises(ValueError, match="not a task_success progress file"):
    _measure(FakeRun(), progress)


def test_fingerprint_follows_the_task_and_the_task_modules_it_imports(monkeypatch, tmp_path):
  before = task_success.code_fingerprint()
  assert before == task_success.code_fingerprint() and len(before) == 64
  # A stand-in envs package: task b imports task a; task c is unrelated; base is shared code.
  tasks = tmp_path / "envs" / "tasks" / "suite"
  tasks.mkdir(parents=True)
  (tmp_path / "envs" / "__init__.py").write_text("")
  (tmp_path / "envs" / "tasks" / "base.py").write_text("shared = 1\n")
  (tasks / "a.py").write_text("x = 1\n")
  (tasks / "b.py").write_text("from envs.tasks.suite import a\n")
  (tasks / "c.py").write_text("y = 1\n")
  monkeypatch.setattr(task_success, "envs", types.SimpleNamespace(__file__=str(tmp_path / "envs" / "__init__.py")))
  whole, of_b = task_success.code_fingerprint(), task_success.code_fingerprint(tasks / "b.py")
  assert whole != before and of_b != whole
  monkeypatch.chdir(tmp_path)                                 # a relative path names the same module
  assert task_success.code_fingerprint(pathlib.Path("envs/tasks/suite/b.py")) == of_b

  def changed(path, text):
    path.write_text(text)
    return task_success.code_fingerprint(tasks / "b.py") != of_b

  assert not changed(tasks / "c.py", "y = 2\n")              # another task's module: left out
  assert task_success.code_fingerprint() != whole             # ... but not from the whole-package one
  assert changed(tasks / "a.py", "x = 2\n")                  # a task module b imports
  (tasks / "a.py").write_text("x = 1\n")
  assert changed(tasks / "b.py", "from envs.tasks.suite import a  # edited\n")   # its own module
  (tasks / "b.py").write_text("from envs.tasks.suite import a\n")
  assert changed(tmp_path / "envs" / "tasks" / "base.py", "shared = 2\n")     # shared code
