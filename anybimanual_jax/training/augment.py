"""SE(3) data augmentation for keyframe behaviour cloning, bimanual-consistent (pure jnp).

PerAct / PerAct2 augment each training sample with one random rigid motion applied to the point cloud
*before* voxelisation and to the arms' target poses alike, so that the (voxelised) scene and the
action targets move together:

  * translation `t`: uniform in `+- translation_frac * (max - min)` of the bounds, per axis (x, y, z);
  * yaw `psi` (rotation about world +z): uniform over `{-range, -range + step, ..., range}` degrees
    (PerAct: +-45 degrees in 5-degree steps, 19 values);
  * every point and every arm's target position maps to `R(psi) (p - c) + c + t`, about one pivot `c`
    (below); every target orientation becomes `q_yaw(psi) * q` (rotated in the world frame);
  * a motion that would put *any* arm's target outside the bounds is rejected; `max_tries` candidate
    motions are drawn at once and the first accepted one is used. If none is accepted the sample is left
    unchanged (identity), so augmentation never produces a target that the voxel grid cannot index.

Pivot (`pivot`): 'bounds' (default) = the centre of the scene bounds; 'scene' = the mean of the valid
points inside the bounds; 'targets' = the mean of the arms' target positions (PerAct rotates about its
single target; for two arms we use their midpoint so that both arms get the same motion). Only the
pivot's x and y matter for a yaw.

Everything acts on one sample (`points [N, 3]`, targets `[A, 3]` / `[A, 4]`, A = 1 for a unimanual
PerAct and 2 for bimanual); `jax.vmap` over the batch with one key per sample. Rotations are written as
elementwise products (no matmuls), so the result is full float32 on GPUs too.
"""
from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

from anybimanual_jax import geometry

PIVOTS = ("bounds", "scene", "targets")


@dataclasses.dataclass(frozen=True)
class AugmentConfig:
    """SE(3) augmentation settings (defaults = PerAct / PerAct2).

    Attributes:
      enabled: apply the augmentation in training (evaluation never does).
      translation_frac: translation range per axis, as a fraction of the bounds' extent (+-12.5%).
      yaw_range_deg: yaw range, +- degrees (a multiple of `yaw_step_deg`; 0 = no rotation).
      yaw_step_deg: yaw resolution in degrees (> 0).
      max_tries: candidate motions drawn per sample; the first that keeps every target in bounds wins.
      pivot: rotation centre, one of PIVOTS (see the module docstring).
    """
    enabled: bool = True
    translation_frac: float = 0.125
    yaw_range_deg: float = 45.0
    yaw_step_deg: float = 5.0
    max_tries: int = 10
    pivot: str = "bounds"

    def __post_init__(self):
        validate(self)


def validate(config: AugmentConfig) -> None:
    """Raises ValueError naming the offending field and its allowed values."""
    if not isinstance(config.enabled, bool):
        raise ValueError(f"augment.enabled must be a bool, got {config.enabled!r}")
    if not 0.0 <= config.translation_frac <= 1.0:
        raise ValueError(f"augment.translation_frac must be in [0, 1], got {config.translation_frac!r}")
    if not config.yaw_step_deg > 0:
        raise ValueError(f"augment.yaw_step_deg must be > 0, got {config.yaw_step_deg!r}")
    if not 0.0 <= config.yaw_range_deg <= 180.0:
        raise ValueError(f"augment.yaw_range_deg must be in [0, 180], got {config.yaw_range_deg!r}")
    steps = config.yaw_range_deg / config.yaw_step_deg
    if abs(steps - round(steps)) > 1e-6:
        raise ValueError(f"augment.yaw_range_deg ({config.yaw_range_deg}) must be a multiple of "
                         f"augment.yaw_step_deg ({config.yaw_step_deg})")
    if isinstance(config.max_tries, bool) or not isinstance(config.max_tries, int) or config.max_tries < 1:
        raise ValueError(f"augment.max_tries must be an int >= 1, got {config.max_tries!r}")
    if config.pivot not in PIVOTS:
        raise ValueError(f"augment.pivot must be one of {PIVOTS}, got {config.pivot!r}")


class SE3(NamedTuple):
    """A yaw-plus-translation motion: p -> R_z(yaw) (p - pivot) + pivot + translation."""
    translation: jax.Array  # [3] metres
    yaw: jax.Array          # [] radians


class Augmented(NamedTuple):
    points: jax.Array    # [N, 3]
    arm_pos: jax.Array   # [A, 3]
    arm_quat: jax.Array  # [A, 4] wxyz, unit, w >= 0
    motion: SE3          # the motion applied (identity if no candidate was accepted)
    pivot: jax.Array     # [3]
    accepted: jax.Array  # [] bool: False when all max_tries candidates were rejected


def identity() -> SE3:
    return SE3(jnp.zeros((3,), jnp.float32), jnp.zeros((), jnp.float32))


def sample_se3(rng, bounds=geometry.SCENE_BOUNDS, translation_frac: float = 0.125,
               yaw_range_deg: float = 45.0, yaw_step_deg: float = 5.0) -> SE3:
    """One random motion: translation uniform in +-frac * extent per axis; yaw on the step grid."""
    bounds = jnp.asarray(bounds, jnp.float32)
    k_t, k_r = jax.random.split(rng)
    extent = bounds[3:] - bounds[:3]
    t = jax.random.uniform(k_t, (3,), jnp.float32, -1.0, 1.0) * (translation_frac * extent)
    n = int(round(yaw_range_deg / yaw_step_deg))
    steps = jax.random.randint(k_r, (), -n, n + 1) if n > 0 else jnp.zeros((), jnp.int32)
    yaw = steps.astype(jnp.float32) * jnp.float32(math.radians(yaw_step_deg))
    return SE3(t, yaw)


def yaw_quaternion(yaw) -> jax.Array:
    """Rotation by `yaw` radians about +z as a wxyz quaternion [..., 4]."""
    half = 0.5 * jnp.asarray(yaw, jnp.float32)
    zero = jnp.zeros_like(half)
    return jnp.stack([jnp.cos(half), zero, zero, jnp.sin(half)], axis=-1)


def apply_to_points(motion: SE3, points, pivot) -> jax.Array:
    """points [..., 3] -> R_z(yaw) (p - pivot) + pivot + translation."""
    points = jnp.asarray(points, jnp.float32)
    c, s = jnp.cos(motion.yaw), jnp.sin(motion.yaw)
    d = points - pivot
    x = c * d[..., 0] - s * d[..., 1]
    y = s * d[..., 0] + c * d[..., 1]
    rotated = jnp.stack([x, y, d[..., 2]], axis=-1)
    return rotated + pivot + motion.translation


def apply_to_quaternions(motion: SE3, quat) -> jax.Array:
    """Target orientations [..., 4] (wxyz) -> q_yaw * q, unit with w >= 0."""
    q = geometry.quaternion_multiply(yaw_quaternion(motion.yaw), jnp.asarray(quat, jnp.float32))
    return geometry.normalize_quaternion(q)


def pivot_point(points, valid, arm_pos, bounds, pivot: str) -> jax.Array:
    """The rotation centre [3] for `pivot` in PIVOTS."""
    bounds = jnp.asarray(bounds, jnp.float32)
    centre = 0.5 * (bounds[:3] + bounds[3:])
    if pivot == "bounds":
        return centre
    if pivot == "targets":
        return jnp.mean(jnp.asarray(arm_pos, jnp.float32), axis=0)
    if pivot == "scene":
        keep = jnp.asarray(valid, bool) & geometry.points_in_bounds(points, bounds)
        w = keep.astype(jnp.float32)[:, None]
        mean = (jnp.asarray(points, jnp.float32) * w).sum(0) / jnp.maximum(w.sum(), 1.0)
        return jnp.where(keep.any(), mean, centre)
    raise ValueError(f"pivot must be one of {PIVOTS}, got {pivot!r}")


def augment(points, valid, arm_pos, arm_quat, rng, bounds=geometry.SCENE_BOUNDS, *,
            translation_frac: float = 0.125, yaw_range_deg: float = 45.0, yaw_step_deg: float = 5.0,
            max_tries: int = 10, pivot: str = "bounds") -> Augmented:
    """Applies one random in-bounds SE(3) motion to a sample's point cloud and all arms' targets.

    Args:
      points: [N, 3] world points (metres); valid: [N] bool (used by pivot='scene' only; invalid
        points are moved too and stay invalid).
      arm_pos: [A, 3] target positions; arm_quat: [A, 4] target orientations (wxyz).
      rng: a PRNG key for this sample.
      bounds: [6] scene bounds; a candidate motion is accepted iff every moved target is inside.
      translation_frac, yaw_range_deg, yaw_step_deg, max_tries, pivot: see `AugmentConfig`.

    Returns:
      `Augmented` (moved points and targets, the motion, the pivot, whether a candidate was accepted).
    """
    if max_tries < 1:
        raise ValueError(f"max_tries must be >= 1, got {max_tries}")
    bounds = jnp.asarray(bounds, jnp.float32)
    arm_pos = jnp.asarray(arm_pos, jnp.float32)
    c = pivot_point(points, valid, arm_pos, bounds, pivot)
    keys = jax.random.split(rng, max_tries)
    candidates = jax.vmap(lambda k: sample_se3(k, bounds, translation_frac, yaw_range_deg,
                                               yaw_step_deg))(keys)
    moved = jax.vmap(lambda m: apply_to_points(m, arm_pos, c))(candidates)          # [T, A, 3]
    inside = jnp.all(geometry.points_in_bounds(moved, bounds), axis=-1)               # [T]
    accepted = jnp.any(inside)
    first = jnp.argmax(inside)
    motion = jax.tree_util.tree_map(lambda x, e: jnp.where(accepted, x[first], e), candidates,
                                    identity())
    return Augmented(apply_to_points(motion, points, c), apply_to_points(motion, arm_pos, c),
                     apply_to_quaternions(motion, arm_quat), motion, c, accepted)


def augment_with_config(points, valid, arm_pos, arm_quat, rng, bounds, config: AugmentConfig):
    """`augment` with the settings of an `AugmentConfig` (returns the inputs unchanged if disabled)."""
    if not config.enabled:
        arm_quat = geometry.normalize_quaternion(arm_quat)
        return Augmented(jnp.asarray(points, jnp.float32), jnp.asarray(arm_pos, jnp.float32),
                         arm_quat, identity(), jnp.zeros((3,), jnp.float32), jnp.ones((), bool))
    return augment(points, valid, arm_pos, arm_quat, rng, bounds,
                   translation_frac=config.translation_frac, yaw_range_deg=config.yaw_range_deg,
                   yaw_step_deg=config.yaw_step_deg, max_tries=config.max_tries, pivot=config.pivot)
