"""The on-device demo buffer, the multi-task keyframe sampler and batch construction (jit-able).

Samples. An episode with T keyframes (the on-disk format of `envs.demos`: rgb uint8 [T+1, C, H, W, 3],
depth float16 [T+1, C, H, W], camera_pos [T+1, C, 3], camera_mat [T+1, C, 3, 3], proprio [T+1, 2, 4],
actions [T, 2, 9]) gives T training samples: sample k = observation frame k with the action k taken
from it (k = 0 .. T-1); the final frame T is not used. The proprio's time feature is already stored.
An action per arm is (x, y, z, qw, qx, qy, qz, gripper_open, ignore_collisions); the targets use it as
stored (gripper_open / ignore_collisions rounded to 0/1).

`build_buffer` stacks every sample of every task on the device (`DemoBuffer`), keeps only the configured
cameras, and attaches a table of the instructions' token embeddings looked up by text in a
`language.EmbeddingCache` (a text the cache lacks is an error naming it). With `skill_texts` (AnyBimanual:
the first K of `language.SKILL_TEXTS`) it also holds the skill bank, the K primitives' token embeddings
looked up in the same cache, once, on device; every `Batch` then carries it (`Batch.skill_bank`, the
same [K, L, D] / [K, L] arrays, not per sample), so models take it as an input and nothing is re-encoded.

In the jitted step (`sample_indices`, `make_batch`): draw task ids uniformly, then a sample uniformly
within each task; gather; depth -> world points per camera (`geometry.depth_to_points`, valid =
depth > 0); SE(3)-augment points and both arms' targets together (`augment`); voxelise
(`geometry.voxelize`, V from the model config) with the 0..255 rgb as features; targets = voxel index of
the position, euler bins of the quaternion (`geometry.quaternion_to_discrete_euler`), gripper open,
ignore collisions. The result is a `Batch` of the models' `Observation` (proprio [B, 8] = right | left)
and `Action` with a leading arm axis `[2, B, ...]` (0 = right); unimanual models pick one arm.

This module imports no `envs` code: episodes are duck-typed (`.arrays`, `.instruction`) and the camera
description comes from the demo manifest dict.
"""
from __future__ import annotations

import dataclasses
from typing import Any, Mapping, NamedTuple, Optional, Sequence

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from anybimanual_jax import geometry
from anybimanual_jax.models import config as config_lib
from anybimanual_jax.models import skill_manager as skill_lib
from anybimanual_jax.training import augment as augment_lib

CAMERA_NAMES = ("front", "overhead", "over_shoulder_left", "over_shoulder_right", "wrist_left",
                "wrist_right")
"""The six cameras of the demo format, in the renderer's order."""

_ARRAYS = ("rgb", "depth", "camera_pos", "camera_mat", "proprio", "actions")


@dataclasses.dataclass(frozen=True)
class DataConfig:
    """What the buffer holds and how batches are made.

    Attributes:
      cameras: camera names to use (a subset of the demos' cameras, in any order).
      bounds: scene bounds (xmin, ymin, zmin, xmax, ymax, zmax), metres.
      tasks: task names to train on; () = every task found in the data directory.
      max_episodes: episodes per task (0 = all).
    """
    cameras: tuple[str, ...] = CAMERA_NAMES
    bounds: tuple[float, ...] = geometry.SCENE_BOUNDS
    tasks: tuple[str, ...] = ()
    max_episodes: int = 0

    def __post_init__(self):
        validate(self)


def validate(config: DataConfig) -> None:
    if not config.cameras:
        raise ValueError(f"data.cameras must name at least one camera of {CAMERA_NAMES}")
    unknown = [c for c in config.cameras if c not in CAMERA_NAMES]
    if unknown:
        raise ValueError(f"data.cameras: unknown cameras {unknown}; allowed: {CAMERA_NAMES}")
    if len(set(config.cameras)) != len(config.cameras):
        raise ValueError(f"data.cameras has duplicates: {config.cameras}")
    b = config.bounds
    if len(b) != 6 or not all(np.isfinite(b)) or any(b[i] >= b[i + 3] for i in range(3)):
        raise ValueError("data.bounds must be 6 finite numbers (xmin, ymin, zmin, xmax, ymax, zmax) "
                         f"with min < max, got {b}")
    if isinstance(config.max_episodes, bool) or not isinstance(config.max_episodes, int) \
            or config.max_episodes < 0:
        raise ValueError(f"data.max_episodes must be an int >= 0 (0 = all), got {config.max_episodes!r}")


@flax.struct.dataclass
class DemoBuffer:
    """Every training sample of every task, on device. N samples, C cameras of H x W.

    Arrays:
      rgb uint8 [N, C, H, W, 3]; depth float16 [N, C, H, W] (0 = no hit); camera_pos float32 [N, C, 3];
      camera_mat float32 [N, C, 3, 3] (columns = camera axes in world); proprio float32 [N, 2, 4];
      action float32 [N, 2, 9]; lang_index int32 [N] (row of `lang_tokens`); task_id int32 [N];
      episode int32 [N] (episode number within its task); keyframe int32 [N];
      lang_tokens float32 [M, L, D], lang_mask bool [M, L] (one row per instruction);
      task_start, task_count int32 [num_tasks]: samples of task i are task_start[i] + 0..task_count[i]-1.
      skill_tokens float32 [K, L, D], skill_mask bool [K, L]: the skill bank (None without one).
    Static: camera names and fovy (degrees), task names, instructions (texts of the M rows).
    """
    rgb: jax.Array
    depth: jax.Array
    camera_pos: jax.Array
    camera_mat: jax.Array
    proprio: jax.Array
    action: jax.Array
    lang_index: jax.Array
    task_id: jax.Array
    episode: jax.Array
    keyframe: jax.Array
    lang_tokens: jax.Array
    lang_mask: jax.Array
    task_start: jax.Array
    task_count: jax.Array
    skill_tokens: Optional[jax.Array] = None
    skill_mask: Optional[jax.Array] = None
    cameras: tuple[str, ...] = flax.struct.field(pytree_node=False, default=())
    fovy: tuple[float, ...] = flax.struct.field(pytree_node=False, default=())
    tasks: tuple[str, ...] = flax.struct.field(pytree_node=False, default=())
    instructions: tuple[str, ...] = flax.struct.field(pytree_node=False, default=())

    @property
    def num_samples(self) -> int:
        return int(self.action.shape[0])

    @property
    def num_skills(self) -> int:
        """K, primitives of the skill bank (0 without one)."""
        return 0 if self.skill_tokens is None else int(self.skill_tokens.shape[0])

    @property
    def skill_bank(self) -> Optional[skill_lib.SkillBank]:
        """(tokens [K, L, D], mask [K, L]) or None."""
        if self.skill_tokens is None:
            return None
        return skill_lib.SkillBank(self.skill_tokens, self.skill_mask)

    @property
    def image_size(self) -> tuple[int, int]:
        return tuple(self.depth.shape[-2:])

    def describe(self) -> dict:
        counts = np.asarray(jax.device_get(self.task_count)).tolist()
        return {"samples": self.num_samples, "tasks": dict(zip(self.tasks, counts)),
                "cameras": list(self.cameras), "image_size": list(self.image_size),
                "instructions": len(self.instructions), "skills": self.num_skills,
                "bytes": int(sum(x.nbytes for x in jax.tree_util.tree_leaves(self)))}


class Batch(NamedTuple):
    """A training batch: model inputs, per-arm targets ([2, B, ...], 0 = right) and bookkeeping."""
    obs: config_lib.Observation     # voxels [B,V,V,V,10], proprio [B, 8], lang [B, L, D], mask [B, L]
    action: config_lib.Action       # [2, B, ...]
    task_id: jax.Array              # [B] int32
    index: jax.Array                # [B] int32 buffer rows
    skill_bank: Optional[skill_lib.SkillBank] = None   # the buffer's bank (not per sample)


# ---------------------------------------------------------------------------------------------------
# Building the buffer (host side)
# ---------------------------------------------------------------------------------------------------
def _get(obj, name):
    return obj[name] if isinstance(obj, Mapping) else getattr(obj, name)


def _camera_selection(manifest: dict, cameras: Sequence[str], where: str):
    cam = manifest["camera"]
    names = list(cam["names"])
    missing = [c for c in cameras if c not in names]
    if missing:
        raise ValueError(f"{where}: cameras {missing} are not in the demos (they have {names})")
    idx = [names.index(c) for c in cameras]
    fovy = tuple(float(cam["fovy"][i]) for i in idx)
    return idx, fovy, (int(cam["height"]), int(cam["width"]))


def build_buffer(datasets: Mapping[str, tuple[Sequence[Any], dict]], lang_cache,
                 cameras: Sequence[str] = CAMERA_NAMES, max_episodes: int = 0,
                 device: Optional[Any] = None,
                 skill_texts: Optional[Sequence[str]] = None) -> DemoBuffer:
    """Stacks the demos of several tasks into one `DemoBuffer` on device.

    Args:
      datasets: {task: (episodes, manifest)} as `envs.demos.load_task` returns for each task; an
        episode has `.arrays` (the six arrays of the demo format) and `.instruction` (attributes or
        dict keys). Tasks keep the mapping's order (task id = position).
      lang_cache: a `language.EmbeddingCache` (anything with `lookup(texts) -> (tokens, mask, pooled)`).
      cameras: the camera names to keep, in this order.
      max_episodes: episodes per task (0 = all).
      device: a `jax.Device` or `jax.sharding.Sharding` for the arrays (default: jax's default).
      skill_texts: texts of the skill primitives (e.g. `language.SKILL_TEXTS[:K]`), looked up in
        `lang_cache` as the skill bank; None = no skill bank.

    Raises:
      ValueError on an empty task, mismatching camera setups or malformed arrays; the language cache's
      `MissingTextError` (a KeyError) naming any instruction or skill text it lacks.
    """
    if not datasets:
        raise ValueError("build_buffer: no tasks given")
    cameras = tuple(cameras)
    rows: dict[str, list] = {k: [] for k in ("rgb", "depth", "camera_pos", "camera_mat", "proprio",
                                            "action", "instruction", "task_id", "episode", "keyframe")}
    fovy = image = None
    for task_id, (task, (episodes, manifest)) in enumerate(datasets.items()):
        if max_episodes:
            episodes = list(episodes)[:max_episodes]
        if not episodes:
            raise ValueError(f"build_buffer: task {task!r} has no episodes")
        idx, task_fovy, task_image = _camera_selection(manifest, cameras, f"task {task!r}")
        if fovy is None:
            fovy, image = task_fovy, task_image
        elif (task_fovy, task_image) != (fovy, image):
            raise ValueError(f"build_buffer: task {task!r} has cameras {task_image} fovy {task_fovy}, "
                             f"other tasks {image} fovy {fovy}; all tasks need the same camera setup")
        for e, episode in enumerate(episodes):
            arrays = _get(episode, "arrays")
            missing = [k for k in _ARRAYS if k not in arrays]
            if missing:
                raise ValueError(f"task {task!r} episode {e}: missing arrays {missing}")
            t = int(arrays["actions"].shape[0])
            if t < 1 or arrays["rgb"].shape[0] != t + 1 or arrays["actions"].shape[1:] != (2, 9):
                raise ValueError(f"task {task!r} episode {e}: expected actions [T, 2, 9] with T >= 1 and "
                                 f"T + 1 frames, got actions {arrays['actions'].shape}, rgb "
                                 f"{arrays['rgb'].shape}")
            if tuple(arrays["depth"].shape[-2:]) != image:
                raise ValueError(f"task {task!r} episode {e}: images {arrays['depth'].shape[-2:]} differ "
                                 f"from the manifest's {image}")
            rows["rgb"].append(np.asarray(arrays["rgb"][:t][:, idx], np.uint8))
            rows["depth"].append(np.asarray(arrays["depth"][:t][:, idx], np.float16))
            rows["camera_pos"].append(np.asarray(arrays["camera_pos"][:t][:, idx], np.float32))
            rows["camera_mat"].append(np.asarray(arrays["camera_mat"][:t][:, idx], np.float32))
            rows["proprio"].append(np.asarray(arrays["proprio"][:t], np.float32))
            rows["action"].append(np.asarray(arrays["actions"], np.float32))
            rows["instruction"] += [str(_get(episode, "instruction"))] * t
            rows["task_id"].append(np.full((t,), task_id, np.int32))
            rows["episode"].append(np.full((t,), e, np.int32))
            rows["keyframe"].append(np.arange(t, dtype=np.int32))

    instructions = tuple(dict.fromkeys(rows["instruction"]))
    tokens, mask, _ = lang_cache.lookup(list(instructions))
    lookup = {text: i for i, text in enumerate(instructions)}
    task_id = np.concatenate(rows["task_id"])
    counts = np.bincount(task_id, minlength=len(datasets)).astype(np.int32)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int32)
    host = dict(
        rgb=np.concatenate(rows["rgb"]), depth=np.concatenate(rows["depth"]),
        camera_pos=np.concatenate(rows["camera_pos"]), camera_mat=np.concatenate(rows["camera_mat"]),
        proprio=np.concatenate(rows["proprio"]), action=np.concatenate(rows["action"]),
        lang_index=np.array([lookup[t] for t in rows["instruction"]], np.int32), task_id=task_id,
        episode=np.concatenate(rows["episode"]), keyframe=np.concatenate(rows["keyframe"]),
        lang_tokens=np.asarray(tokens, np.float32), lang_mask=np.asarray(mask, bool),
        task_start=starts, task_count=counts)
    if skill_texts is not None:
        if isinstance(skill_texts, str) or not len(skill_texts):
            raise ValueError(f"build_buffer: skill_texts must be a non-empty list of texts, got {skill_texts!r}")
        skill_tokens, skill_mask, _ = lang_cache.lookup(list(skill_texts))
        host.update(skill_tokens=np.asarray(skill_tokens, np.float32),
                    skill_mask=np.asarray(skill_mask, bool))
    host = jax.device_put(host, device)
    return DemoBuffer(**host, cameras=cameras, fovy=fovy, tasks=tuple(datasets),
                      instructions=instructions)


# ---------------------------------------------------------------------------------------------------
# Sampling and batch construction (jit-able)
# ---------------------------------------------------------------------------------------------------
def sample_indices(rng, buffer: DemoBuffer, batch_size: int) -> jax.Array:
    """[B] buffer rows: a task uniformly, then one of its samples uniformly (independent per row)."""
    k_task, k_sample = jax.random.split(rng)
    num_tasks = buffer.task_count.shape[0]
    task = jax.random.randint(k_task, (batch_size,), 0, num_tasks)
    count = buffer.task_count[task]
    u = jax.random.uniform(k_sample, (batch_size,))
    offset = jnp.minimum((u * count).astype(jnp.int32), count - 1)
    return buffer.task_start[task] + offset


def sample_points(depth, camera_pos, camera_mat, fovy):
    """One sample's cameras -> world points [C, H, W, 3] and valid [C, H, W] (depth > 0)."""
    fovy = jnp.asarray(fovy, jnp.float32)
    points = jax.vmap(geometry.depth_to_points)(depth, fovy, camera_pos, camera_mat)
    return points, depth > 0


def action_targets(pos, quat, action, voxel_size: int, num_rotation_bins: int,
                   bounds) -> config_lib.Action:
    """Per-arm targets ([A, ...]) of positions [A, 3], quaternions [A, 4] and the raw actions [A, 9]."""
    if 360 % num_rotation_bins:
        raise ValueError(f"num_rotation_bins must divide 360, got {num_rotation_bins}")
    resolution = 360 // num_rotation_bins
    to_int = lambda x: (x > 0.5).astype(jnp.int32)
    return config_lib.Action(
        translation_index=geometry.point_to_voxel_index(pos, bounds, voxel_size),
        rotation_bins=geometry.quaternion_to_discrete_euler(quat, resolution),
        gripper_open=to_int(action[..., 7]),
        ignore_collisions=to_int(action[..., 8]))


def _one_sample(rgb, depth, camera_pos, camera_mat, action, rng, fovy, bounds,
                augment_config: augment_lib.AugmentConfig):
    points, valid = sample_points(depth, camera_pos, camera_mat, fovy)
    points, valid = points.reshape(-1, 3), valid.reshape(-1)
    out = augment_lib.augment_with_config(points, valid, action[:, :3], action[:, 3:7], rng, bounds,
                                          augment_config)
    return out.points, valid, rgb.reshape(-1, 3).astype(jnp.float32), out.arm_pos, out.arm_quat


def make_batch(buffer: DemoBuffer, indices, rng, *, voxel_size: int, num_rotation_bins: int,
               data_config: DataConfig, augment_config: augment_lib.AugmentConfig,
               per_sample_voxelize: bool = False) -> Batch:
    """Gathers rows `indices` [B], augments (per-sample keys from `rng`), voxelises -> `Batch`.

    `per_sample_voxelize` vmaps the voxeliser over the batch (a scatter with an explicit batch
    dimension, which a batch-sharded computation partitions) instead of one scatter over the
    flattened batch (the single-device path); the results are identical."""
    bounds = jnp.asarray(data_config.bounds, jnp.float32)
    take = lambda x: jnp.take(x, indices, axis=0)
    keys = jax.random.split(rng, indices.shape[0])
    points, valid, rgb, pos, quat = jax.vmap(
        lambda *a: _one_sample(*a, fovy=buffer.fovy, bounds=bounds, augment_config=augment_config))(
            take(buffer.rgb), take(buffer.depth).astype(jnp.float32), take(buffer.camera_pos),
            take(buffer.camera_mat), take(buffer.action), keys)
    if per_sample_voxelize:
        voxels = jax.vmap(lambda p, f, v: geometry.voxelize(p, f, v, bounds, voxel_size))(points, rgb, valid)
    else:
        voxels = geometry.voxelize(points, rgb, valid, bounds, voxel_size)
    action = take(buffer.action)
    targets = action_targets(pos, quat, action, voxel_size, num_rotation_bins, bounds)   # [B, 2, ...]
    targets = jax.tree_util.tree_map(lambda x: jnp.swapaxes(x, 0, 1), targets)          # [2, B, ...]
    proprio = take(buffer.proprio).reshape(indices.shape[0], -1)                         # right | left
    lang = take(buffer.lang_index)
    obs = config_lib.Observation(voxels=voxels, proprio=proprio,
                                 lang_tokens=jnp.take(buffer.lang_tokens, lang, axis=0),
                                 lang_mask=jnp.take(buffer.lang_mask, lang, axis=0))
    return Batch(obs, targets, take(buffer.task_id), indices.astype(jnp.int32), buffer.skill_bank)


def batch_spec(buffer: DemoBuffer, batch_size: int, *, voxel_size: int, num_rotation_bins: int,
               data_config: DataConfig, augment_config: augment_lib.AugmentConfig) -> Batch:
    """`jax.ShapeDtypeStruct`s of `make_batch`'s output (via `jax.eval_shape`, no compute)."""
    fn = lambda buf, idx, rng: make_batch(buf, idx, rng, voxel_size=voxel_size,
                                          num_rotation_bins=num_rotation_bins,
                                          data_config=data_config, augment_config=augment_config)
    return jax.eval_shape(fn, buffer, jax.ShapeDtypeStruct((batch_size,), jnp.int32),
                          jax.random.key(0))


def check_buffer(buffer: DemoBuffer, data_config: DataConfig, lang_dim: int, lang_len: int) -> None:
    """Raises ValueError if the buffer does not match the config (cameras, language width/length)."""
    if tuple(buffer.cameras) != tuple(data_config.cameras):
        raise ValueError(f"buffer cameras {buffer.cameras} differ from data.cameras "
                         f"{data_config.cameras}; rebuild the buffer with the config's cameras")
    if buffer.lang_tokens.shape[1:] != (lang_len, lang_dim):
        raise ValueError(f"buffer language tokens are {tuple(buffer.lang_tokens.shape[1:])} (len, width) "
                         f"but the model expects model.lang_len={lang_len}, model.lang_dim={lang_dim}")
    if buffer.skill_tokens is not None and buffer.skill_tokens.shape[1:] != (lang_len, lang_dim):
        raise ValueError(f"buffer skill bank tokens are {tuple(buffer.skill_tokens.shape[1:])} (len, width) "
                         f"but the model expects model.lang_len={lang_len}, model.lang_dim={lang_dim}")
