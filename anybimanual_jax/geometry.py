"""Geometry: voxelisation of point clouds and the PerAct action discretisation.

Conventions (other modules depend on them):

* **Bounds** are array-like ``[6] = (xmin, ymin, zmin, xmax, ymax, zmax)`` in metres, world frame;
  ``SCENE_BOUNDS`` is the paper's 1 m cube.
* **Voxel grid** of side ``V`` (``voxel_size``; 100 in the paper) is indexed ``grid[ix, iy, iz]``; voxel
  ``i`` along an axis covers ``[min + i * s, min + (i + 1) * s)`` with ``s = (max - min) / V`` (the upper
  bound itself belongs to voxel ``V - 1``). A point is inside the bounds iff ``min <= p <= max`` on all
  three axes.
* **Grid channels** (``3 + F + 3 + 1``; 10 for rgb): mean xyz of the points in the voxel (world metres),
  mean of the caller's features (rgb as given, not rescaled), normalised voxel index ``i / (V - 1)`` in
  [0, 1] (for every voxel, occupied or not), occupancy (0/1). Empty voxels hold zeros in the mean channels.
* **Quaternions** are ``wxyz`` (MuJoCo), unit norm, ``w >= 0`` after ``normalize_quaternion``.
* **Euler angles** follow scipy's lowercase ``'xyz'`` (extrinsic x, then y, then z:
  ``R = Rz(c) @ Ry(b) @ Rx(a)``), radians unless the name says degrees. PerAct's rotation bins are
  ``round((degrees + 180) / resolution)`` per axis with bin ``360 / resolution`` wrapped to 0 (72 bins at
  5 degrees).
* **Cameras** follow MuJoCo: the camera looks along ``-z`` of its frame, ``+y`` is up in the image, ``+x``
  right; ``fovy`` is the vertical field of view in degrees; depth is z-depth along the optical axis.

Everything is pure ``jax.numpy``, jit- and vmap-able; ``voxel_size`` and ``resolution`` are static Python
ints. Bad static arguments raise ``ValueError`` naming the argument.
"""
from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

SCENE_BOUNDS = (-0.3, -0.5, 0.6, 0.7, 0.5, 1.6)
"""Paper scene bounds (xmin, ymin, zmin, xmax, ymax, zmax), metres."""

ROTATION_RESOLUTION = 5
"""Degrees per euler bin (72 bins per axis)."""


# --------------------------------------------------------------------------------------------------
# Argument checks (run at trace time; they only look at static values)
# --------------------------------------------------------------------------------------------------

def _check_voxel_size(voxel_size) -> int:
  if isinstance(voxel_size, (bool, np.bool_)) or not isinstance(voxel_size, (int, np.integer)):
    raise ValueError(
        f"voxel_size must be a Python int >= 1 (static), got {voxel_size!r} of type "
        f"{type(voxel_size).__name__}")
  if voxel_size < 1:
    raise ValueError(f"voxel_size must be >= 1, got {voxel_size}")
  return int(voxel_size)


def _check_resolution(resolution) -> int:
  if isinstance(resolution, (bool, np.bool_)) or not isinstance(resolution, (int, np.integer)):
    raise ValueError(f"resolution must be a Python int (degrees per bin), got {resolution!r}")
  if resolution < 1 or 360 % resolution != 0:
    raise ValueError(
        f"resolution must be a positive divisor of 360 (degrees per bin), got {resolution}")
  return int(resolution)


def _check_bounds(bounds) -> jax.Array:
  """Returns bounds as a float32 [6] array; checks min < max when the values are known."""
  try:
    concrete = np.asarray(bounds, dtype=np.float64)
  except (jax.errors.TracerArrayConversionError, jax.errors.ConcretizationTypeError):
    concrete = None
  if concrete is not None:
    if concrete.shape != (6,):
      raise ValueError(
          f"bounds must have shape [6] = (xmin, ymin, zmin, xmax, ymax, zmax), got shape "
          f"{concrete.shape}")
    if not np.all(np.isfinite(concrete)):
      raise ValueError(f"bounds must be finite, got {concrete.tolist()}")
    if np.any(concrete[:3] >= concrete[3:]):
      raise ValueError(
          "bounds must satisfy min < max on every axis (xmin, ymin, zmin, xmax, ymax, zmax), got "
          f"{concrete.tolist()}")
    return jnp.asarray(concrete, jnp.float32)
  bounds = jnp.asarray(bounds, jnp.float32)
  if bounds.shape != (6,):
    raise ValueError(
        f"bounds must have shape [6] = (xmin, ymin, zmin, xmax, ymax, zmax), got shape {bounds.shape}")
  return bounds


# --------------------------------------------------------------------------------------------------
# Positions <-> voxel indices
# --------------------------------------------------------------------------------------------------

def _continuous_index(xyz: jax.Array, bounds: jax.Array, voxel_size: int) -> jax.Array:
  lo, hi = bounds[:3], bounds[3:]
  return (xyz - lo) * (voxel_size / (hi - lo))


def point_to_voxel_index(xyz, bounds=SCENE_BOUNDS, voxel_size: int = 100) -> jax.Array:
  """World positions [..., 3] -> int32 voxel indices [..., 3], clipped to [0, V - 1]."""
  voxel_size = _check_voxel_size(voxel_size)
  bounds = _check_bounds(bounds)
  xyz = jnp.asarray(xyz, jnp.float32)
  idx = jnp.floor(_continuous_index(xyz, bounds, voxel_size))
  return jnp.clip(idx, 0, voxel_size - 1).astype(jnp.int32)


def voxel_index_to_point(index, bounds=SCENE_BOUNDS, voxel_size: int = 100) -> jax.Array:
  """Voxel indices [..., 3] -> the voxel centres [..., 3] (world metres)."""
  voxel_size = _check_voxel_size(voxel_size)
  bounds = _check_bounds(bounds)
  lo, hi = bounds[:3], bounds[3:]
  index = jnp.asarray(index).astype(jnp.float32)
  return lo + (index + 0.5) * ((hi - lo) / voxel_size)


def voxel_centers(bounds=SCENE_BOUNDS, voxel_size: int = 100) -> jax.Array:
  """All voxel centres as [V, V, V, 3]."""
  voxel_size = _check_voxel_size(voxel_size)
  r = jnp.arange(voxel_size)
  idx = jnp.stack(jnp.meshgrid(r, r, r, indexing="ij"), axis=-1)
  return voxel_index_to_point(idx, bounds, voxel_size)


def points_in_bounds(xyz, bounds=SCENE_BOUNDS) -> jax.Array:
  """bool [...]: whether each point [..., 3] lies inside the bounds (inclusive)."""
  bounds = _check_bounds(bounds)
  xyz = jnp.asarray(xyz)
  return jnp.all((xyz >= bounds[:3]) & (xyz <= bounds[3:]), axis=-1)


# --------------------------------------------------------------------------------------------------
# Voxelisation
# --------------------------------------------------------------------------------------------------

def voxel_channels(num_features: int = 3) -> int:
  """Number of grid channels for F features: 3 + F + 3 + 1 (10 for rgb)."""
  return 3 + num_features + 3 + 1


def voxelize(points, features, valid=None, bounds=SCENE_BOUNDS, voxel_size: int = 100) -> jax.Array:
  """Scatters a point cloud into a voxel grid (a point count, then one scatter of the means).

  Args:
    points: [..., N, 3] world positions (metres). Leading dims are batch dims.
    features: [..., N, F] per-point features (e.g. rgb in 0..255; averaged, not rescaled).
    valid: optional [..., N] bool; invalid points are ignored (as are points outside the bounds).
    bounds: [6] (xmin, ymin, zmin, xmax, ymax, zmax).
    voxel_size: V, static int >= 1.

  Returns:
    float32 [..., V, V, V, 3 + F + 3 + 1]: mean xyz, mean features, normalised index, occupancy.
  """
  voxel_size = _check_voxel_size(voxel_size)
  bounds = _check_bounds(bounds)
  points = jnp.asarray(points, jnp.float32)
  features = jnp.asarray(features, jnp.float32)
  if points.ndim < 2 or points.shape[-1] != 3:
    raise ValueError(f"points must have shape [..., N, 3], got {points.shape}")
  if features.ndim != points.ndim or features.shape[:-1] != points.shape[:-1]:
    raise ValueError(
        f"features must have shape [..., N, F] matching points {points.shape[:-1]}, got "
        f"{features.shape}")
  batch_shape, n = points.shape[:-2], points.shape[-2]
  if valid is None:
    valid = jnp.ones(points.shape[:-1], bool)
  else:
    valid = jnp.asarray(valid)
    if valid.shape != points.shape[:-1]:
      raise ValueError(f"valid must have shape {points.shape[:-1]} (like points[..., 0]), got "
                       f"{valid.shape}")
    valid = valid.astype(bool)

  nv = voxel_size ** 3
  nb = math.prod(batch_shape)
  num_features = features.shape[-1]

  keep = valid & points_in_bounds(points, bounds)
  ijk = point_to_voxel_index(points, bounds, voxel_size)
  flat = (ijk[..., 0] * voxel_size + ijk[..., 1]) * voxel_size + ijk[..., 2]
  # The whole batch as one flat grid of nb * nv voxels: offset each batch element's ids; dropped
  # points go to id nb * nv, which the scatters drop (out of range).
  offset = (jnp.arange(nb, dtype=jnp.int32) * nv).reshape(batch_shape + (1,))
  seg = jnp.where(keep, flat + offset, nb * nv).reshape(-1)
  # Each point adds (xyz, features) / count to its voxel, so the grid is written once: the constant
  # channels (index) are its initial value and the means are scattered straight into it, instead of
  # summing into a separate grid and dividing that (two more full-grid passes, the cost at V = 100).
  count = jax.ops.segment_sum(jnp.ones(seg.shape, jnp.float32), seg, num_segments=nb * nv)
  point_weight = jnp.where(keep.reshape(-1),
                           1.0 / jnp.maximum(jnp.take(count, seg, mode="clip"), 1.0), 0.0)
  data = jnp.concatenate([points, features], -1).reshape(nb * n, 3 + num_features)
  r = jnp.arange(voxel_size, dtype=jnp.float32) / max(voxel_size - 1, 1)
  index = jnp.stack(jnp.meshgrid(r, r, r, indexing="ij"), axis=-1).reshape(nv, 3)
  channels = 3 + num_features + 3 + 1
  init = jnp.concatenate([jnp.zeros((nv, 3 + num_features), jnp.float32), index,
                          jnp.zeros((nv, 1), jnp.float32)], -1)
  grid = jnp.broadcast_to(init, (nb, nv, channels)).reshape(nb * nv, channels)
  grid = grid.at[seg, :3 + num_features].add(data * point_weight[:, None], mode="drop")
  grid = grid.at[seg, channels - 1].set(1.0, mode="drop")                     # occupancy
  return grid.reshape(batch_shape + (voxel_size,) * 3 + (channels,))


def voxelize_cameras(points, rgb, valid, bounds=SCENE_BOUNDS, voxel_size: int = 100) -> jax.Array:
  """Voxelises camera output: points [..., C, H, W, 3], rgb [..., C, H, W, 3], valid [..., C, H, W].

  Leading dims before the camera axis are batch dims. Returns [..., V, V, V, 10].
  """
  points = jnp.asarray(points)
  if points.ndim < 4 or points.shape[-1] != 3:
    raise ValueError(f"points must have shape [..., C, H, W, 3], got {points.shape}")
  batch = points.shape[:-4]
  rgb = jnp.asarray(rgb)
  return voxelize(points.reshape(batch + (-1, 3)), rgb.reshape(batch + (-1, rgb.shape[-1])),
                  jnp.asarray(valid).reshape(batch + (-1,)), bounds, voxel_size)


# --------------------------------------------------------------------------------------------------
# Quaternions (wxyz) and rotation matrices
# --------------------------------------------------------------------------------------------------

def normalize_quaternion(q) -> jax.Array:
  """Unit norm and w >= 0 (q and -q are the same rotation)."""
  q = jnp.asarray(q, jnp.float32)
  q = q / jnp.maximum(jnp.linalg.norm(q, axis=-1, keepdims=True), 1e-12)
  return jnp.where(q[..., :1] < 0, -q, q)


def quaternion_multiply(a, b) -> jax.Array:
  """Hamilton product a * b of wxyz quaternions (apply b first, then a)."""
  a, b = jnp.asarray(a), jnp.asarray(b)
  aw, ax, ay, az = jnp.moveaxis(a, -1, 0)
  bw, bx, by, bz = jnp.moveaxis(b, -1, 0)
  return jnp.stack([
      aw * bw - ax * bx - ay * by - az * bz,
      aw * bx + ax * bw + ay * bz - az * by,
      aw * by - ax * bz + ay * bw + az * bx,
      aw * bz + ax * by - ay * bx + az * bw,
  ], axis=-1)


def quaternion_conjugate(q) -> jax.Array:
  """Inverse rotation of a unit wxyz quaternion."""
  q = jnp.asarray(q)
  return q * jnp.array([1.0, -1.0, -1.0, -1.0], q.dtype)


def quaternion_to_matrix(q) -> jax.Array:
  """Unit wxyz quaternions [..., 4] -> rotation matrices [..., 3, 3] (q is normalised first)."""
  q = jnp.asarray(q, jnp.float32)
  q = q / jnp.maximum(jnp.linalg.norm(q, axis=-1, keepdims=True), 1e-12)
  w, x, y, z = jnp.moveaxis(q, -1, 0)
  rows = [
      [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
      [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
      [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
  ]
  return jnp.stack([jnp.stack(r, axis=-1) for r in rows], axis=-2)


def matrix_to_quaternion(mat) -> jax.Array:
  """Rotation matrices [..., 3, 3] -> unit wxyz quaternions [..., 4] with w >= 0.

  Uses the largest of (w, x, y, z) as the pivot (Shepperd), so it is accurate for every rotation.
  """
  m = jnp.asarray(mat, jnp.float32)
  m00, m01, m02 = m[..., 0, 0], m[..., 0, 1], m[..., 0, 2]
  m10, m11, m12 = m[..., 1, 0], m[..., 1, 1], m[..., 1, 2]
  m20, m21, m22 = m[..., 2, 0], m[..., 2, 1], m[..., 2, 2]
  # 4 * (w^2, x^2, y^2, z^2)
  t = jnp.stack([1 + m00 + m11 + m22, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22,
                 1 - m00 - m11 + m22], axis=-1)
  # Candidate quaternions (each scaled by 4 * its pivot component).
  cands = jnp.stack([
      jnp.stack([t[..., 0], m21 - m12, m02 - m20, m10 - m01], -1),
      jnp.stack([m21 - m12, t[..., 1], m01 + m10, m02 + m20], -1),
      jnp.stack([m02 - m20, m01 + m10, t[..., 2], m12 + m21], -1),
      jnp.stack([m10 - m01, m02 + m20, m12 + m21, t[..., 3]], -1),
  ], axis=-2)
  best = jnp.argmax(t, axis=-1)
  q = jnp.take_along_axis(cands, best[..., None, None], axis=-2)[..., 0, :]
  return normalize_quaternion(q)


def _matvec(mat: jax.Array, vec: jax.Array) -> jax.Array:
  """mat [..., 3, 3] @ vec [..., 3] as an elementwise sum (full float32 on GPUs, where matmuls may use
  TF32)."""
  return jnp.sum(mat * vec[..., None, :], axis=-1)


def rotate_points(q, points) -> jax.Array:
  """Rotates points [..., 3] by wxyz quaternions [..., 4] (broadcasting)."""
  return _matvec(quaternion_to_matrix(q), jnp.asarray(points, jnp.float32))


def transform_points(points, rotation, translation) -> jax.Array:
  """points [..., 3] -> rotation @ p + translation, with rotation [3, 3] and translation [3]."""
  return _matvec(jnp.asarray(rotation, jnp.float32), jnp.asarray(points, jnp.float32)) + jnp.asarray(
      translation, jnp.float32)


# --------------------------------------------------------------------------------------------------
# Euler angles ('xyz' extrinsic, scipy convention) and PerAct rotation bins
# --------------------------------------------------------------------------------------------------

def euler_to_quaternion(euler) -> jax.Array:
  """Extrinsic 'xyz' euler angles [..., 3] (radians) -> wxyz quaternion (w >= 0).

  R = Rz(euler[2]) @ Ry(euler[1]) @ Rx(euler[0]), like scipy's Rotation.from_euler('xyz', ...).
  """
  e = jnp.asarray(euler, jnp.float32) * 0.5
  c, s = jnp.cos(e), jnp.sin(e)
  zero = jnp.zeros_like(c[..., 0])
  qx = jnp.stack([c[..., 0], s[..., 0], zero, zero], -1)
  qy = jnp.stack([c[..., 1], zero, s[..., 1], zero], -1)
  qz = jnp.stack([c[..., 2], zero, zero, s[..., 2]], -1)
  return normalize_quaternion(quaternion_multiply(qz, quaternion_multiply(qy, qx)))


def quaternion_to_euler(q) -> jax.Array:
  """wxyz quaternions [..., 4] -> extrinsic 'xyz' euler angles [..., 3] in radians.

  Ranges: x, z in [-pi, pi], y in [-pi/2, pi/2]. At gimbal lock (|y| = pi/2) the z angle is set to 0
  and x takes the whole rotation about the free axis.
  """
  m = quaternion_to_matrix(q)
  # R = Rz(c) Ry(b) Rx(a): R20 = -sin b, R21 = cos b sin a, R22 = cos b cos a,
  # R10 = sin c cos b, R00 = cos c cos b.
  cb = jnp.sqrt(jnp.square(m[..., 0, 0]) + jnp.square(m[..., 1, 0]))
  b = jnp.arctan2(-m[..., 2, 0], cb)
  locked = cb < 1e-6
  a = jnp.arctan2(m[..., 2, 1], m[..., 2, 2])
  c = jnp.arctan2(m[..., 1, 0], m[..., 0, 0])
  # Gimbal lock (cos b = 0, sin b = s): with c = 0, R01 = s sin a, R11 = cos a, so a = atan2(-R12, R11)
  # after expanding R = Ry(b) Rx(a): R12 = -sin a, R11 = cos a.
  a_locked = jnp.arctan2(-m[..., 1, 2], m[..., 1, 1])
  a = jnp.where(locked, a_locked, a)
  c = jnp.where(locked, 0.0, c)
  return jnp.stack([a, b, c], axis=-1)


def quaternion_to_discrete_euler(q, resolution: int = ROTATION_RESOLUTION) -> jax.Array:
  """wxyz quaternions [..., 4] -> int32 euler bins [..., 3] in [0, 360 / resolution) (PerAct).

  bins = round((degrees('xyz' euler) + 180) / resolution), with bin 360 / resolution wrapped to 0.
  """
  resolution = _check_resolution(resolution)
  deg = jnp.degrees(quaternion_to_euler(q)) + 180.0
  bins = jnp.round(deg / resolution).astype(jnp.int32)
  return jnp.where(bins >= 360 // resolution, bins - 360 // resolution, bins)


def discrete_euler_to_quaternion(bins, resolution: int = ROTATION_RESOLUTION) -> jax.Array:
  """int euler bins [..., 3] -> wxyz quaternions [..., 4] with w >= 0 (PerAct)."""
  resolution = _check_resolution(resolution)
  deg = jnp.asarray(bins).astype(jnp.float32) * resolution - 180.0
  return euler_to_quaternion(jnp.radians(deg))


def num_rotation_bins(resolution: int = ROTATION_RESOLUTION) -> int:
  """Bins per euler axis (72 at 5 degrees)."""
  return 360 // _check_resolution(resolution)


# --------------------------------------------------------------------------------------------------
# Cameras: depth -> world points
# --------------------------------------------------------------------------------------------------

def camera_ray_directions(height: int, width: int, fovy_deg) -> jax.Array:
  """Camera-frame ray directions [H, W, 3] through pixel centres, scaled so that z = -1.

  Row 0 is the top of the image; MuJoCo convention (looks along -z, +y up, +x right), vertical fov
  ``fovy_deg`` and square pixels.
  """
  t = jnp.tan(jnp.radians(jnp.asarray(fovy_deg, jnp.float32)) / 2)
  ys = (1.0 - 2.0 * (jnp.arange(height, dtype=jnp.float32) + 0.5) / height) * t
  xs = (2.0 * (jnp.arange(width, dtype=jnp.float32) + 0.5) / width - 1.0) * t * (width / height)
  x, y = jnp.meshgrid(xs, ys, indexing="xy")
  return jnp.stack([x, y, -jnp.ones_like(x)], axis=-1)


def depth_to_points(depth, fovy_deg, cam_pos, cam_mat) -> jax.Array:
  """z-depth [H, W] (metres along the optical axis) + camera pose -> world points [H, W, 3].

  ``cam_pos`` [3] and ``cam_mat`` [3, 3] (columns = camera axes in world, as MuJoCo's
  ``data.cam_xpos`` / ``data.cam_xmat``). Pixels with depth 0 map to the camera position.
  """
  depth = jnp.asarray(depth, jnp.float32)
  h, w = depth.shape[-2:]
  dirs = camera_ray_directions(h, w, fovy_deg) * depth[..., None]
  return _matvec(jnp.asarray(cam_mat, jnp.float32), dirs) + jnp.asarray(cam_pos, jnp.float32)


def camera_intrinsics(height: int, width: int, fovy_deg) -> np.ndarray:
  """OpenCV-style 3x3 intrinsics (pixels; +v down, +z forward) for a MuJoCo camera of vertical fov."""
  f = 0.5 * height / math.tan(math.radians(float(fovy_deg)) / 2)
  return np.array([[f, 0.0, width / 2.0], [0.0, f, height / 2.0], [0.0, 0.0, 1.0]])
