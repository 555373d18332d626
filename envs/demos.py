"""Scripted demonstrations: vectorised generation, keyframe discovery, and the on-disk demo dataset.

Generation runs a task's scripted expert on B episodes at once (one jitted rollout, vmapped over
episode seeds) and keeps the successful ones. Every episode records the observation before each
keyframe and the final one (T + 1 frames) and the T keyframe actions of both arms.

On disk (one directory per task):

    <root>/<task>/manifest.json          format, generator version, task, camera config, episodes
    <root>/<task>/episode_<seed>.npz     one file per episode (numpy, no pickle)

Arrays of an episode with T keyframes and C = 6 cameras of H x W pixels:

    rgb         uint8   [T+1, C, H, W, 3]
    depth       float16 [T+1, C, H, W]      z-depth in metres, 0 = ray hit nothing
    camera_pos  float32 [T+1, C, 3]         camera frames (the wrist cameras move); with depth and the
    camera_mat  float32 [T+1, C, 3, 3]      manifest's fovy they give the world points
    proprio     float32 [T+1, 2, 4]
    actions     float32 [T, 2, 9]

That is 5 bytes per pixel and camera: ~0.49 MB per keyframe at 6 x 128 x 128 (12 tasks x 100 demos x
~10 keyframes ~ 6 GB, which fits on one GPU beside the model). Files are written under a temporary name
and renamed, and the manifest (rewritten the same way after each episode) lists only complete episodes
with their sha256, so a run killed mid-write never leaves an episode that reads as valid.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import tempfile
from typing import Any, Iterable

import jax
import jax.numpy as jnp
import numpy as np

from envs import env as env_lib
from envs import rollout

GENERATOR_VERSION = 1
FORMAT = "anybimanual_jax.demos"
MANIFEST = "manifest.json"


def storage_spec(num_keyframes: int, num_cameras: int, height: int, width: int) -> dict:
  """Expected (shape, dtype) of every stored array."""
  t1, c = num_keyframes + 1, num_cameras
  return {
      "rgb": ((t1, c, height, width, 3), np.uint8),
      "depth": ((t1, c, height, width), np.float16),
      "camera_pos": ((t1, c, 3), np.float32),
      "camera_mat": ((t1, c, 3, 3), np.float32),
      "proprio": ((t1, 2, 4), np.float32),
      "actions": ((num_keyframes, 2, 9), np.float32),
  }


def bytes_per_keyframe(num_cameras: int, height: int, width: int) -> int:
  spec = storage_spec(1, num_cameras, height, width)
  per_frame = sum(int(np.prod(s[1:])) * np.dtype(d).itemsize for k, (s, d) in spec.items()
                  if k != "actions")
  return per_frame + 2 * 9 * 4


@dataclasses.dataclass
class Episode:
  task: str
  seed: int
  variation: int
  instruction: str
  arrays: dict[str, np.ndarray]

  @property
  def num_keyframes(self) -> int:
    return int(self.arrays["actions"].shape[0])


# -------------------------------------------------------------------------------------------------
# Generation

def episode_keys(seeds: Iterable[int]) -> jax.Array:
  return jax.vmap(jax.random.key)(jnp.asarray(list(seeds), jnp.uint32))


def make_expert_rollout(env: env_lib.Env):
  """Jitted `(keys [B], variations [B]) -> rollout dict` of the expert with recorded observations."""
  steps = env.task.num_expert_steps
  if steps < 1:
    raise ValueError(f"task {env.name!r} has no scripted expert (num_expert_steps = {steps})")
  if env.renderer is None:
    raise ValueError("demo generation needs rendered observations: load the env with render=True")
  return jax.jit(lambda keys, variations: rollout.rollout(
      env, rollout.expert_policy, keys, variations, num_steps=steps, record_obs=True))


def to_episodes(env: env_lib.Env, result: dict, seeds, variations) -> tuple[list[Episode], np.ndarray]:
  """Successful episodes of one batched expert rollout, cut to their length, in storage dtypes."""
  result = jax.device_get(result)
  success = np.asarray(result["success"])
  episodes = []
  for b, (seed, var) in enumerate(zip(seeds, variations)):
    if not success[b]:
      continue
    t = int(result["steps"][b])
    obs = result["obs"]
    arrays = {
        "rgb": np.clip(np.rint(obs["rgb"][: t + 1, b]), 0, 255).astype(np.uint8),
        "depth": obs["depth"][: t + 1, b].astype(np.float16),
        "camera_pos": obs["camera_pos"][: t + 1, b].astype(np.float32),
        "camera_mat": obs["camera_mat"][: t + 1, b].astype(np.float32),
        "proprio": obs["proprio"][: t + 1, b].astype(np.float32),
        "actions": np.asarray(result["actions"][:t, b], np.float32),
    }
    episodes.append(Episode(env.name, int(seed), int(var), env.instruction(int(var)), arrays))
  return episodes, success


def balanced_variations(seeds: Iterable[int], num_variations: int) -> np.ndarray:
  return np.asarray([s % num_variations for s in seeds], np.int32)


# -------------------------------------------------------------------------------------------------
# Keyframe discovery (RLBench / PerAct2's heuristic) on dense trajectories

def dense_expert_trajectory(env: env_lib.Env, seed: int, variation: int, stride: int = 10):
  """Runs the expert on one episode, recording every `stride`-th physics substep.

  Returns (frames, windows): frames = {"qvel": [N, 2, 7], "gripper_open": [N, 2], "success": bool}
  and, per expert keyframe, the dense frames [first, last] during which the arms stand at the
  keyframe's pose (from the end of the motion to the end of the gripper action): [K, 2].
  """
  substeps = env.controller.config.substeps
  if substeps % stride:
    raise ValueError(f"stride must divide the controller's {substeps} substeps per keyframe, got {stride}")
  steps = env.task.num_expert_steps

  @jax.jit
  def run(key, variation):
    state = env.reset(key, variation)

    def body(state, _):
      state, trace = env.step_with_trace(state, env.expert_action(state))
      return state, trace

    state, trace = jax.lax.scan(body, state, None, length=steps)
    return state, trace

  state, trace = run(jax.random.key(seed), jnp.int32(variation))
  qvel = np.asarray(trace["qvel"]).reshape(steps * substeps, 2, 7)[stride - 1::stride]
  grip = np.asarray(trace["gripper_open"]).reshape(steps * substeps, 2)[stride - 1::stride]
  per_key = substeps // stride
  first = np.arange(steps) * per_key + env.controller.config.move_substeps // stride - 1
  last = np.arange(1, steps + 1) * per_key - 1
  frames = {"qvel": qvel, "gripper_open": grip, "success": bool(state.metrics["success"])}
  return frames, np.stack([first, last], axis=-1)


def discover_keyframes(qvel: np.ndarray, gripper_open: np.ndarray, velocity_tol: float = 0.1,
                       cooldown: int = 4) -> list[int]:
  """Keyframe indices of a dense two-arm trajectory (PerAct2's heuristic, made robust to slow starts).

  A frame is a keyframe if either gripper's open state changed since the previous frame, or both arms
  are stopped (all joint velocities within `velocity_tol`, at this frame and the next, with the
  grippers unchanged over frames i-2 .. i+1 and no stop within the last `cooldown` frames), or it is
  the last frame. Two additions make it exact on our controller's trajectories: the next frame must
  be still too (the slow start of a smooth motion is no stop), and a stop needs motion since the
  previous keyframe (a long pause is one stop, not one every `cooldown` frames). Keyframes with no motion between them (one pause, e.g. a stop and then a
  gripper action) are one event and the later frame is kept -- except that two gripper changes stay
  two keyframes (a handover closes one gripper, then opens the other, without moving).

  Args:
    qvel: [N, 2, 7] joint velocities of both arms; gripper_open: [N, 2] bool.
  """
  n = qvel.shape[0]
  grip = np.asarray(gripper_open).astype(bool)
  still = np.all(np.abs(np.asarray(qvel)) <= velocity_tol, axis=(1, 2))          # [N]
  events: list[tuple[int, bool]] = []   # (frame, includes a gripper change)
  buffer = 0
  for i in range(1, n):
    steady = bool(np.all(grip[max(i - 2, 0): i + 2] == grip[i]))
    changed = bool(np.any(grip[i] != grip[i - 1]))
    moved = not np.all(still[(events[-1][0] if events else 0): i])
    stopped = buffer <= 0 and moved and still[i] and i + 1 < n and still[i + 1] and steady
    buffer = cooldown if stopped else buffer - 1
    if not (changed or stopped or i == n - 1):
      continue
    if events and np.all(still[events[-1][0] + 1: i + 1]) and not (events[-1][1] and changed):
      events[-1] = (i, events[-1][1] or changed)
    else:
      events.append((i, changed))
  return [frame for frame, _ in events]


# -------------------------------------------------------------------------------------------------
# On-disk dataset

def _atomic_write(path: str, write_fn, suffix: str) -> None:
  directory = os.path.dirname(os.path.abspath(path))
  fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix=suffix, dir=directory)
  os.close(fd)
  try:
    write_fn(tmp)
    os.chmod(tmp, 0o644)
    os.replace(tmp, path)
  except BaseException:
    if os.path.exists(tmp):
      os.remove(tmp)
    raise


def _sha256(path: str) -> str:
  h = hashlib.sha256()
  with open(path, "rb") as f:
    for chunk in iter(lambda: f.read(1 << 20), b""):
      h.update(chunk)
  return h.hexdigest()


def camera_manifest(env: env_lib.Env) -> dict:
  r = env.renderer
  return {"names": list(r.config.names), "height": r.config.height, "width": r.config.width,
          "fovy": [float(f) for f in r.fovy]}


def new_manifest(env: env_lib.Env) -> dict:
  return {"format": FORMAT, "generator_version": GENERATOR_VERSION, "task": env.name,
          "episode_length": env.episode_length, "camera": camera_manifest(env), "episodes": []}


def read_manifest(task_dir: str) -> dict:
  path = os.path.join(task_dir, MANIFEST)
  if not os.path.exists(path):
    raise FileNotFoundError(f"{path}: no demo manifest (generate demos with experiments.generate_demos)")
  try:
    with open(path) as f:
      manifest = json.load(f)
  except json.JSONDecodeError as e:
    raise ValueError(f"{path}: corrupted manifest (not valid JSON: {e})") from e
  for key in ("format", "generator_version", "task", "camera", "episodes"):
    if key not in manifest:
      raise ValueError(f"{path}: manifest lacks the field {key!r}")
  if manifest["format"] != FORMAT:
    raise ValueError(f"{path}: format is {manifest['format']!r}, expected {FORMAT!r}")
  if manifest["generator_version"] != GENERATOR_VERSION:
    raise ValueError(f"{path}: generator_version {manifest['generator_version']} but this code reads "
                     f"version {GENERATOR_VERSION}; regenerate the demos")
  return manifest


def write_manifest(task_dir: str, manifest: dict) -> None:
  def write(tmp):
    with open(tmp, "w") as f:
      json.dump(manifest, f, indent=1)
  _atomic_write(os.path.join(task_dir, MANIFEST), write, ".json")


def write_episode(task_dir: str, episode: Episode, manifest: dict) -> str:
  """Writes one episode atomically and records it in the manifest (rewritten atomically)."""
  os.makedirs(task_dir, exist_ok=True)
  cam = manifest["camera"]
  spec = storage_spec(episode.num_keyframes, len(cam["names"]), cam["height"], cam["width"])
  _check_arrays(episode.arrays, spec, f"episode seed {episode.seed}")
  name = f"episode_{episode.seed:07d}.npz"
  path = os.path.join(task_dir, name)
  _atomic_write(path, lambda tmp: np.savez(tmp, **episode.arrays), ".npz")
  entry = {"file": name, "seed": episode.seed, "variation": episode.variation,
           "instruction": episode.instruction, "num_keyframes": episode.num_keyframes,
           "sha256": _sha256(path)}
  manifest["episodes"] = [e for e in manifest["episodes"] if e["file"] != name] + [entry]
  write_manifest(task_dir, manifest)
  return path


def _check_arrays(arrays: dict, spec: dict, where: str) -> None:
  missing = sorted(set(spec) - set(arrays))
  if missing:
    raise ValueError(f"{where}: missing arrays {missing}")
  for key, (shape, dtype) in spec.items():
    a = arrays[key]
    if tuple(a.shape) != tuple(shape) or a.dtype != np.dtype(dtype):
      raise ValueError(f"{where}: array {key!r} is {a.dtype}{list(a.shape)}, expected "
                       f"{np.dtype(dtype)}{list(shape)}")


def read_episode(task_dir: str, entry: dict, manifest: dict, verify_hash: bool = True) -> Episode:
  path = os.path.join(task_dir, entry["file"])
  if not os.path.exists(path):
    raise FileNotFoundError(f"{path}: listed in the manifest but missing")
  if verify_hash and _sha256(path) != entry["sha256"]:
    raise ValueError(f"{path}: corrupted (sha256 differs from the manifest's)")
  try:
    with np.load(path, allow_pickle=False) as f:
      arrays = {k: f[k] for k in f.files}
  except Exception as e:  # zipfile / format errors of a damaged file
    raise ValueError(f"{path}: cannot be read as an episode ({type(e).__name__}: {e})") from e
  cam = manifest["camera"]
  spec = storage_spec(int(entry["num_keyframes"]), len(cam["names"]), cam["height"], cam["width"])
  _check_arrays(arrays, spec, path)
  return Episode(manifest["task"], int(entry["seed"]), int(entry["variation"]), entry["instruction"],
                 arrays)


def load_task(task_dir: str, max_episodes: int | None = None, verify_hash: bool = True,
              expect_camera: dict | None = None) -> tuple[list[Episode], dict]:
  """Reads and validates the episodes of one task directory. Returns (episodes, manifest)."""
  manifest = read_manifest(task_dir)
  if expect_camera is not None and manifest["camera"] != expect_camera:
    raise ValueError(f"{os.path.join(task_dir, MANIFEST)}: camera config {manifest['camera']} differs "
                     f"from the expected {expect_camera}")
  entries = manifest["episodes"][:max_episodes]
  return [read_episode(task_dir, e, manifest, verify_hash) for e in entries], manifest


def describe(manifest: dict) -> dict[str, Any]:
  cam = manifest["camera"]
  return {"task": manifest["task"], "episodes": len(manifest["episodes"]),
          "keyframes": sum(e["num_keyframes"] for e in manifest["episodes"]),
          "bytes_per_keyframe": bytes_per_keyframe(len(cam["names"]), cam["height"], cam["width"])}
