"""Tests for anybimanual_jax.geometry: voxeliser, voxel/euler discretisation, quaternion helpers."""
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from anybimanual_jax import geometry

UNIT = (0.0, 0.0, 0.0, 1.0, 1.0, 1.0)


def _wxyz(rot: Rotation) -> np.ndarray:
  xyzw = rot.as_quat()
  return np.concatenate([xyzw[..., 3:], xyzw[..., :3]], -1)


def _hand_cloud():
  """Points chosen to be exactly representable, with their expected voxels (V=4, unit bounds)."""
  points = np.array([
      [0.125, 0.125, 0.125],    # voxel (0, 0, 0)
      [0.1875, 0.0625, 0.125],  # voxel (0, 0, 0)
      [0.875, 0.625, 0.375],    # voxel (3, 2, 1)
      [1.0, 1.0, 1.0],          # on the upper bound: voxel (3, 3, 3)
      [0.375, 0.375, 0.375],    # voxel (1, 1, 1) but invalid
      [1.25, 0.5, 0.5],         # outside (x > max)
      [0.5, -0.0625, 0.5],      # outside (y < min)
      [0.5, 0.5, 1.5],          # outside (z > max)
  ], np.float32)
  rgb = np.array([[10, 20, 30], [30, 40, 50], [255, 0, 0], [1, 2, 3], [200, 200, 200],
                  [9, 9, 9], [9, 9, 9], [9, 9, 9]], np.float32)
  valid = np.array([1, 1, 1, 1, 0, 1, 1, 1], bool)
  return points, rgb, valid


@pytest.fixture(scope="session")
def voxelize_v4():
  return jax.jit(lambda p, f, v: geometry.voxelize(p, f, v, UNIT, 4))


def test_voxelize_hand_built(voxelize_v4):
  points, rgb, valid = _hand_cloud()
  grid = np.asarray(voxelize_v4(points, rgb, valid))
  assert grid.shape == (4, 4, 4, 10)
  assert geometry.voxel_channels(3) == 10

  expected = np.zeros((4, 4, 4, 10), np.float32)
  r = np.arange(4) / 3.0
  expected[..., 6:9] = np.stack(np.meshgrid(r, r, r, indexing="ij"), -1)
  expected[0, 0, 0, :6] = [0.15625, 0.09375, 0.125, 20, 30, 40]
  expected[0, 0, 0, 9] = 1
  expected[3, 2, 1, :6] = [0.875, 0.625, 0.375, 255, 0, 0]
  expected[3, 2, 1, 9] = 1
  expected[3, 3, 3, :6] = [1, 1, 1, 1, 2, 3]
  expected[3, 3, 3, 9] = 1
  # Means and occupancy exact; index channel to float32 rounding of i / 3.
  np.testing.assert_array_equal(grid[..., :6], expected[..., :6])
  np.testing.assert_array_equal(grid[..., 9], expected[..., 9])
  np.testing.assert_allclose(grid[..., 6:9], expected[..., 6:9], rtol=0, atol=1e-7)
  assert grid[..., 9].sum() == 3  # the invalid and the three outside points are ignored


def test_voxelize_valid_defaults_to_all(voxelize_v4):
  points, rgb, _ = _hand_cloud()
  grid = geometry.voxelize(points[:4], rgb[:4], None, UNIT, 4)
  np.testing.assert_array_equal(grid, voxelize_v4(points[:4], rgb[:4], np.ones(4, bool)))


def test_voxelize_batched_and_vmap(voxelize_v4):
  points, rgb, valid = _hand_cloud()
  p2 = np.stack([points, points[::-1] * 0.5])
  f2 = np.stack([rgb, rgb[::-1]])
  v2 = np.stack([valid, valid[::-1]])
  batched = geometry.voxelize(p2, f2, v2, UNIT, 4)  # leading batch dims, one scatter
  vmapped = jax.vmap(voxelize_v4)(p2, f2, v2)
  assert batched.shape == (2, 4, 4, 4, 10)
  np.testing.assert_array_equal(batched, vmapped)
  for b in range(2):
    np.testing.assert_array_equal(batched[b], voxelize_v4(p2[b], f2[b], v2[b]))


def test_voxelize_cameras_layout():
  points = np.full((2, 3, 2, 2, 3), 0.5, np.float32)  # [B, C, H, W, 3]
  rgb = np.full((2, 3, 2, 2, 3), 7.0, np.float32)
  valid = np.zeros((2, 3, 2, 2), bool)
  valid[0, 1, 0, 1] = True
  grid = np.asarray(geometry.voxelize_cameras(points, rgb, valid, UNIT, 2))
  assert grid.shape == (2, 2, 2, 2, 10)
  assert grid[0, ..., 9].sum() == 1 and grid[1, ..., 9].sum() == 0
  np.testing.assert_array_equal(grid[0, 1, 1, 1, :6], [0.5, 0.5, 0.5, 7, 7, 7])


def test_voxelize_paper_size_places_points_by_index():
  rng = np.random.default_rng(0)
  lo, hi = np.array(geometry.SCENE_BOUNDS[:3]), np.array(geometry.SCENE_BOUNDS[3:])
  pts = (lo + rng.uniform(size=(50, 3)) * (hi - lo)).astype(np.float32)
  grid = geometry.voxelize(pts, np.ones((50, 1), np.float32), None, geometry.SCENE_BOUNDS, 100)
  assert grid.shape == (100, 100, 100, 8)
  idx = np.asarray(geometry.point_to_voxel_index(pts, geometry.SCENE_BOUNDS, 100))
  occ = np.asarray(grid[..., -1])
  assert occ[idx[:, 0], idx[:, 1], idx[:, 2]].min() == 1
  assert occ.sum() == len({tuple(i) for i in idx})


@pytest.mark.parametrize("bad", [0, -3, 2.5, True, "100"])
def test_bad_voxel_size_names_field(bad):
  with pytest.raises(ValueError, match="voxel_size"):
    geometry.voxelize(np.zeros((2, 3)), np.zeros((2, 3)), None, UNIT, bad)
  with pytest.raises(ValueError, match="voxel_size"):
    geometry.point_to_voxel_index(np.zeros(3), UNIT, bad)


@pytest.mark.parametrize("bad", [(0, 0, 0, 1, 0, 1), (0, 0, 0, 1, 1, -1), (0, 0, 0, 1, 1)])
def test_bad_bounds_names_field(bad):
  with pytest.raises(ValueError, match="bounds"):
    geometry.voxelize(np.zeros((2, 3)), np.zeros((2, 3)), None, bad, 4)
  with pytest.raises(ValueError, match="bounds"):
    geometry.voxel_index_to_point(np.zeros(3, np.int32), bad, 4)


def test_bad_shapes_name_field():
  with pytest.raises(ValueError, match="features"):
    geometry.voxelize(np.zeros((5, 3)), np.zeros((4, 3)), None, UNIT, 4)
  with pytest.raises(ValueError, match="valid"):
    geometry.voxelize(np.zeros((5, 3)), np.zeros((5, 3)), np.zeros(4, bool), UNIT, 4)
  with pytest.raises(ValueError, match="points"):
    geometry.voxelize(np.zeros((5, 2)), np.zeros((5, 3)), None, UNIT, 4)


def test_bounds_may_be_traced():
  f = jax.jit(lambda b: geometry.point_to_voxel_index(jnp.array([0.5, 0.5, 0.5]), b, 4))
  np.testing.assert_array_equal(f(jnp.array(UNIT)), [2, 2, 2])


def test_voxel_index_round_trip_exact():
  v = 100
  r = np.arange(v)
  idx = np.stack(np.meshgrid(r, r, r, indexing="ij"), -1).reshape(-1, 3)
  centres = geometry.voxel_index_to_point(idx, geometry.SCENE_BOUNDS, v)
  back = np.asarray(geometry.point_to_voxel_index(centres, geometry.SCENE_BOUNDS, v))
  np.testing.assert_array_equal(back, idx)
  np.testing.assert_allclose(centres[0], [-0.295, -0.495, 0.605], atol=1e-6)
  np.testing.assert_allclose(geometry.voxel_centers(UNIT, 2)[1, 0, 1], [0.75, 0.25, 0.75])


def test_point_to_voxel_index_clips_and_bins():
  pts = np.array([[-5, 0.5, 0.5], [0.0, 0.249, 0.25], [2, 2, 2], [1.0, 0.75, 0.999]], np.float32)
  np.testing.assert_array_equal(geometry.point_to_voxel_index(pts, UNIT, 4),
                                [[0, 2, 2], [0, 0, 1], [3, 3, 3], [3, 3, 3]])
  assert geometry.point_to_voxel_index(pts, UNIT, 4).dtype == jnp.int32


# ------------------------------------------------------------------------------------------------
# Rotations
# ------------------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def random_rotations():
  return Rotation.random(2000, random_state=1)


def test_quaternion_matrix_against_scipy(random_rotations):
  q = _wxyz(random_rotations)
  np.testing.assert_allclose(geometry.quaternion_to_matrix(q), random_rotations.as_matrix(), atol=1e-6)
  back = np.asarray(geometry.matrix_to_quaternion(random_rotations.as_matrix()))
  np.testing.assert_allclose(back, np.where(q[:, :1] < 0, -q, q), atol=1e-6)
  assert back[:, 0].min() >= 0
  pts = np.random.default_rng(0).normal(size=(2000, 3))
  np.testing.assert_allclose(geometry.rotate_points(q, pts), random_rotations.apply(pts), atol=1e-5)


def test_quaternion_multiply_and_normalize(random_rotations):
  a, b = random_rotations[:1000], random_rotations[1000:]
  ab = np.asarray(geometry.normalize_quaternion(geometry.quaternion_multiply(_wxyz(a), _wxyz(b))))
  ref = _wxyz(a * b)
  np.testing.assert_allclose(ab, np.where(ref[:, :1] < 0, -ref, ref), atol=1e-6)
  q = np.array([[-2.0, 0.0, 0.0, 0.0], [0.0, 3.0, 0.0, 4.0], [-1.0, 1.0, -1.0, 1.0]])
  np.testing.assert_allclose(geometry.normalize_quaternion(q),
                             [[1, 0, 0, 0], [0, 0.6, 0, 0.8], [0.5, -0.5, 0.5, -0.5]], atol=1e-7)
  ident = geometry.quaternion_multiply(_wxyz(a), geometry.quaternion_conjugate(_wxyz(a)))
  np.testing.assert_allclose(np.abs(ident[:, 0]), 1.0, atol=1e-6)


def test_euler_against_scipy(random_rotations):
  q = _wxyz(random_rotations)
  e = np.asarray(geometry.quaternion_to_euler(q))
  ref = random_rotations.as_euler("xyz")
  d = np.angle(np.exp(1j * (e - ref)))  # wrap to (-pi, pi]
  assert np.abs(d).max() < 1e-4
  back = Rotation.from_euler("xyz", ref)
  q2 = np.asarray(geometry.euler_to_quaternion(ref))
  assert np.abs(np.sum(q2 * _wxyz(back), -1)).min() > 1 - 1e-6


def _peract_bins(rot: Rotation, resolution=5):
  """PerAct's quaternion_to_discrete_euler (scipy), the reference."""
  euler = rot.as_euler("xyz", degrees=True) + 180
  disc = np.around(euler / resolution).astype(int)
  disc[disc == int(360 / resolution)] = 0
  return disc, euler / resolution


def test_discrete_euler_matches_peract(random_rotations):
  bins = np.asarray(jax.jit(geometry.quaternion_to_discrete_euler)(_wxyz(random_rotations)))
  ref, cont = _peract_bins(random_rotations)
  assert bins.dtype == np.int32 and bins.min() >= 0 and bins.max() < 72
  # Disagreement is allowed only within float32 noise of a rounding boundary (x.5 bins).
  near_half = np.abs(np.abs(cont - np.floor(cont)) - 0.5) < 1e-3
  assert np.all((bins == ref) | near_half)
  assert (bins == ref).mean() > 0.99


def test_discrete_euler_specific_values():
  ident = geometry.quaternion_to_discrete_euler(np.array([1.0, 0, 0, 0]))
  np.testing.assert_array_equal(ident, [36, 36, 36])
  # 180 degrees about x -> euler x = +-180 -> bin 72 or 0 -> wrapped to 0.
  np.testing.assert_array_equal(geometry.quaternion_to_discrete_euler(np.array([0.0, 1, 0, 0])),
                                [0, 36, 36])
  q = geometry.discrete_euler_to_quaternion(np.array([36, 36, 54]))  # 90 degrees about z
  np.testing.assert_allclose(q, [np.sqrt(0.5), 0, 0, np.sqrt(0.5)], atol=1e-6)
  assert geometry.num_rotation_bins() == 72
  with pytest.raises(ValueError, match="resolution"):
    geometry.quaternion_to_discrete_euler(np.array([1.0, 0, 0, 0]), resolution=7)


def test_bins_to_quaternion_to_bins_exact():
  # Every canonical bin triple away from gimbal lock: y bin in 19..53 (pitch strictly inside +-90).
  r = np.arange(72)
  ry = np.arange(19, 54)
  bins = np.stack(np.meshgrid(r, ry, r, indexing="ij"), -1).reshape(-1, 3)
  q = geometry.discrete_euler_to_quaternion(bins)
  assert float(jnp.min(q[:, 0])) >= 0
  np.testing.assert_array_equal(geometry.quaternion_to_discrete_euler(q), bins)
  # Same rotation as scipy's from_euler (PerAct's discrete_euler_to_quaternion).
  sub = bins[::97]
  ref = _wxyz(Rotation.from_euler("xyz", sub * 5 - 180, degrees=True))
  assert np.abs(np.sum(np.asarray(q[::97]) * ref, -1)).min() > 1 - 1e-6


def test_quaternion_to_bins_to_quaternion_within_half_bin(random_rotations):
  q = _wxyz(random_rotations)
  q2 = np.asarray(geometry.discrete_euler_to_quaternion(geometry.quaternion_to_discrete_euler(q)))
  e = random_rotations.as_euler("xyz", degrees=True)
  with warnings.catch_warnings():
    warnings.simplefilter("ignore")  # scipy gimbal-lock warnings
    e2 = Rotation.from_quat(np.concatenate([q2[:, 1:], q2[:, :1]], -1)).as_euler("xyz", degrees=True)
  away = np.abs(e[:, 1]) < 85
  diff = np.abs((e2 - e + 180) % 360 - 180)[away]
  assert diff.max() <= 2.5 + 1e-3
  # Geodesic angle between q and its binned version: at most the three half-bins combined.
  dot = np.clip(np.abs(np.sum(q * q2, -1)), 0, 1)
  assert np.degrees(2 * np.arccos(dot)).max() <= 7.5 + 1e-3


# ------------------------------------------------------------------------------------------------
# Cameras
# ------------------------------------------------------------------------------------------------

def test_depth_to_points_by_hand():
  # 2x2 image, 90 degree vertical fov: pixel centres at (+-0.5, +-0.5) at unit depth.
  depth = np.full((2, 2), 2.0, np.float32)
  pts = np.asarray(geometry.depth_to_points(depth, 90.0, [0, 0, 2], np.eye(3)))
  np.testing.assert_allclose(pts, [[[-1, 1, 0], [1, 1, 0]], [[-1, -1, 0], [1, -1, 0]]], atol=1e-6)
  k = geometry.camera_intrinsics(2, 2, 90.0)
  np.testing.assert_allclose(k, [[1, 0, 1], [0, 1, 1], [0, 0, 1]], atol=1e-12)


def test_robot_mat_to_quat_round_trips_every_rotation_including_half_turns():
  """envs.robot.mat_to_quat (the controller's and the experts' conversion) against quat_to_mat, on random
  rotations and on exact half turns about random axes, whose off-diagonal differences are zero: a
  conversion that takes the components' signs from those differences flips some of them."""
  from envs import robot
  rng = np.random.default_rng(0)
  quats = rng.normal(size=(256, 4))
  axes = rng.normal(size=(256, 3))
  quats = np.concatenate([quats, np.concatenate([np.zeros((256, 1)), axes], 1)])
  quats /= np.linalg.norm(quats, axis=1, keepdims=True)
  quats[quats[:, 0] < 0] *= -1
  back = np.asarray(jax.vmap(lambda q: robot.mat_to_quat(robot.quat_to_mat(q)))(jnp.asarray(quats, jnp.float32)))
  error = np.minimum(np.abs(back - quats).max(1), np.abs(back + quats).max(1))   # q and -q: one rotation
  assert error.max() < 1e-5, (error.max(), quats[error.argmax()])
