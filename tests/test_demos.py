"""Demo generation, keyframe discovery and the on-disk demo dataset (round trip, corruption, atomicity)."""
import json
import os

import jax.numpy as jnp
import numpy as np
import pytest

import envs
from envs import demos

TASK = "press_buttons"


@pytest.fixture(scope="module")
def demo_env():
  return envs.load(TASK, camera={"height": 8, "width": 8})


@pytest.fixture(scope="module")
def episodes(demo_env):
  seeds = [0, 1]
  variations = demos.balanced_variations(seeds, demo_env.num_variations)
  result = demos.make_expert_rollout(demo_env)(demos.episode_keys(seeds), jnp.asarray(variations))
  eps, success = demos.to_episodes(demo_env, result, seeds, variations)
  assert success.all(), "the expert failed on a test seed"
  return eps


@pytest.fixture()
def written(tmp_path, demo_env, episodes):
  task_dir = str(tmp_path / TASK)
  manifest = demos.new_manifest(demo_env)
  for ep in episodes:
    demos.write_episode(task_dir, ep, manifest)
  return task_dir


def test_episode_contents(demo_env, episodes):
  for ep in episodes:
    t = ep.num_keyframes
    assert 1 <= t <= demo_env.task.num_expert_steps
    spec = demos.storage_spec(t, 6, 8, 8)
    for key, (shape, dtype) in spec.items():
      assert ep.arrays[key].shape == shape and ep.arrays[key].dtype == dtype, key
    assert ep.instruction == demo_env.instruction(ep.variation)
    # Proprio time runs from 1 down by 2/(L-1) per keyframe.
    np.testing.assert_allclose(ep.arrays["proprio"][0, :, 3], 1.0)
    assert (np.diff(ep.arrays["proprio"][:, 0, 3]) < 0).all()
    assert (ep.arrays["depth"] > 0).any() and ep.arrays["rgb"].max() > 0


def test_round_trip_is_identical(written, episodes):
  loaded, manifest = demos.load_task(written)
  assert [e.seed for e in loaded] == [e.seed for e in episodes]
  for a, b in zip(episodes, loaded):
    assert (a.variation, a.instruction) == (b.variation, b.instruction)
    for key in a.arrays:
      np.testing.assert_array_equal(a.arrays[key], b.arrays[key])
  assert manifest["generator_version"] == demos.GENERATOR_VERSION
  assert manifest["camera"]["height"] == 8 and len(manifest["camera"]["fovy"]) == 6
  assert not [f for f in os.listdir(written) if f.startswith(".tmp")]


def test_corrupted_episode_is_named(written):
  manifest = demos.read_manifest(written)
  path = os.path.join(written, manifest["episodes"][0]["file"])
  with open(path, "r+b") as f:
    f.seek(100)
    f.write(b"\x00garbage\x00")
  with pytest.raises(ValueError, match=os.path.basename(path) + ".*corrupted"):
    demos.load_task(written)
  # Without the hash check the damage still surfaces as a clear error naming the file (or loads
  # arrays that then fail validation) -- never as silently wrong data for the checked fields.
  with open(path, "wb") as f:
    f.write(b"not an npz")
  with pytest.raises(ValueError, match=os.path.basename(path)):
    demos.load_task(written, verify_hash=False)


def test_mismatched_shapes_are_named(written):
  manifest = demos.read_manifest(written)
  entry = manifest["episodes"][0]
  entry["num_keyframes"] += 1
  demos.write_manifest(written, manifest)
  with pytest.raises(ValueError, match=entry["file"] + r".*array 'rgb'"):
    demos.load_task(written, verify_hash=False)


def test_bad_manifests(tmp_path, written):
  with pytest.raises(FileNotFoundError, match="no demo manifest"):
    demos.load_task(str(tmp_path / "nothing_here"))
  path = os.path.join(written, demos.MANIFEST)
  manifest = json.load(open(path))
  manifest["generator_version"] = demos.GENERATOR_VERSION + 1
  json.dump(manifest, open(path, "w"))
  with pytest.raises(ValueError, match="generator_version.*regenerate"):
    demos.load_task(written)
  with open(path, "w") as f:
    f.write("{ truncated")
  with pytest.raises(ValueError, match="corrupted manifest"):
    demos.load_task(written)


def test_missing_listed_file_is_named(written):
  manifest = demos.read_manifest(written)
  os.remove(os.path.join(written, manifest["episodes"][1]["file"]))
  with pytest.raises(FileNotFoundError, match=manifest["episodes"][1]["file"] + ".*missing"):
    demos.load_task(written)


def test_killed_write_leaves_no_valid_episode(tmp_path, demo_env, episodes, monkeypatch):
  """A crash inside the episode write leaves neither the episode nor a manifest entry behind."""
  task_dir = str(tmp_path / TASK)
  manifest = demos.new_manifest(demo_env)
  demos.write_episode(task_dir, episodes[0], manifest)

  def crash(path, **arrays):
    with open(path, "wb") as f:
      f.write(b"half an episode")
    raise KeyboardInterrupt("killed mid-write")

  monkeypatch.setattr(np, "savez", crash)
  with pytest.raises(KeyboardInterrupt):
    demos.write_episode(task_dir, episodes[1], manifest)
  monkeypatch.undo()
  files = sorted(os.listdir(task_dir))
  assert files == [f"episode_{episodes[0].seed:07d}.npz", demos.MANIFEST]
  loaded, _ = demos.load_task(task_dir)
  assert [e.seed for e in loaded] == [episodes[0].seed]


def test_discover_keyframes_on_synthetic_trajectory():
  """Move, stop (gripper closes during the pause), move, stop, last frame."""
  moving, still = np.full((2, 7), 1.0), np.zeros((2, 7))
  qvel = np.stack([moving] * 5 + [still] * 4 + [moving] * 5 + [still] * 4)
  grip = np.ones((18, 2), bool)
  grip[7:] = False       # closes in the middle of the first pause (frames 5..8 are still)
  # The stop at 5 and the gripper change at 7 are one event (no motion between): 7 is kept.
  assert demos.discover_keyframes(qvel, grip) == [7, 17]
  # A slow start of a motion (one still frame followed by motion) is no stop.
  qvel2 = qvel.copy()
  qvel2[9] = still
  qvel2[10] = moving
  assert demos.discover_keyframes(qvel2, grip) == [7, 17]
  # Without the gripper change, the pause is a stop at its first frame.
  assert demos.discover_keyframes(qvel, np.ones((18, 2), bool)) == [5, 17]


@pytest.mark.parametrize("task", ["press_buttons", "handover_easy"])
def test_keyframe_discovery_recovers_expert_keyframes(task):
  env = envs.load(task, render=False)
  frames, windows = demos.dense_expert_trajectory(env, seed=0, variation=0, stride=10)
  found = np.asarray(demos.discover_keyframes(frames["qvel"], frames["gripper_open"]))
  print(f"\n{task}: expert keyframe windows {windows.tolist()}, discovered {found.tolist()}")
  assert len(found) == len(windows)
  for (first, last), k in zip(windows, found):
    assert first <= k <= last


def test_resuming_a_complete_dataset_keeps_the_expert_success_rate(tiny_demo_root, tmp_path):
  """generate_demos on a task that already has its demos tries no seed and keeps the stored rate."""
  import shutil
  from experiments import generate_demos
  from conftest import TINY_DEMO_EPISODES, TINY_DEMO_IMAGE
  task = "press_buttons"
  shutil.copytree(os.path.join(tiny_demo_root, task), tmp_path / task)
  before = demos.read_manifest(str(tmp_path / task))["expert_success_rate"]
  assert before["tried"] >= TINY_DEMO_EPISODES
  info = generate_demos.generate_task(task, TINY_DEMO_EPISODES, str(tmp_path), TINY_DEMO_IMAGE,
                                      batch_size=TINY_DEMO_EPISODES)
  assert demos.read_manifest(str(tmp_path / task))["expert_success_rate"] == before
  assert info["tried"] == before["tried"] and info["expert_success"] == before["rate"]


def test_generate_demos_workers_run_each_task_in_its_own_process(tiny_demo_root, tmp_path, capsys):
  """--workers runs one process per task (here: complete datasets, so no seed is tried) and reports
  the tasks whose process failed by name."""
  import shutil
  from experiments import generate_demos
  from conftest import TINY_DEMO_EPISODES, TINY_DEMO_IMAGE
  tasks = ["press_buttons", "handover_easy"]
  for task in tasks:
    shutil.copytree(os.path.join(tiny_demo_root, task), tmp_path / task)
  before = {t: demos.read_manifest(str(tmp_path / t)) for t in tasks}
  common = ["--tasks", ",".join(tasks), "--episodes", str(TINY_DEMO_EPISODES), "--out", str(tmp_path),
            "--batch-size", str(TINY_DEMO_EPISODES), "--workers", "2"]
  generate_demos.main(common + ["--image-size", str(TINY_DEMO_IMAGE)])
  assert "2 tasks in" in capsys.readouterr().out
  assert {t: demos.read_manifest(str(tmp_path / t)) for t in tasks} == before
  # Another image size than the stored demos': each child refuses, and the parent names both tasks.
  with pytest.raises(SystemExit, match=r"press_buttons \(exit 1\), handover_easy \(exit 1\)|"
                                       r"handover_easy \(exit 1\), press_buttons \(exit 1\)"):
    generate_demos.main(common + ["--image-size", str(2 * TINY_DEMO_IMAGE)])
