"""SE(3) augmentation: sampling ranges, one rigid motion for the cloud and both arms, bounds rejection,
world-frame yaw of the orientations (euler z bin shifts by exactly yaw / 5 degrees), config errors."""
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from anybimanual_jax import geometry
from anybimanual_jax.training import augment

BOUNDS = np.array(geometry.SCENE_BOUNDS, np.float32)
LO, HI = BOUNDS[:3], BOUNDS[3:]


def _rz(yaw):
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


@pytest.fixture(scope="module")
def augment_fn():
    """One jitted, vmapped `augment` (PerAct defaults, pivot as a static choice)."""
    def run(points, valid, pos, quat, keys, pivot="bounds", frac=0.125, yaw=45.0, tries=10):
        f = lambda k: augment.augment(points, valid, pos, quat, k, BOUNDS, translation_frac=frac,
                                      yaw_range_deg=yaw, max_tries=tries, pivot=pivot)
        return jax.vmap(f)(keys)
    return jax.jit(run, static_argnames=("pivot", "frac", "yaw", "tries"))


@pytest.fixture(scope="module")
def sample():
    rng = np.random.default_rng(0)
    points = rng.uniform(LO, HI, (64, 3)).astype(np.float32)
    valid = rng.uniform(size=64) > 0.2
    pos = np.array([[0.2, -0.2, 0.9], [0.25, 0.2, 1.0]], np.float32)
    quat = np.array(geometry.euler_to_quaternion(np.radians([[180.0, 0.0, 30.0], [170.0, 10.0, -60.0]])))
    return points, valid, pos, quat


def test_sample_ranges():
    keys = jax.random.split(jax.random.key(0), 4000)
    motion = jax.jit(jax.vmap(lambda k: augment.sample_se3(k, BOUNDS)))(keys)
    t, yaw = np.asarray(motion.translation), np.degrees(np.asarray(motion.yaw))
    limit = 0.125 * (HI - LO)
    assert np.all(np.abs(t) <= limit + 1e-6)
    assert np.all(t.max(0) > 0.9 * limit) and np.all(t.min(0) < -0.9 * limit)
    steps = yaw / 5.0
    np.testing.assert_allclose(steps, np.round(steps), atol=1e-4)
    assert set(np.round(steps).astype(int)) == set(range(-9, 10))     # all 19 yaws, none beyond 45


def test_one_rigid_motion_for_cloud_and_both_arms(augment_fn, sample):
    points, valid, pos, quat = sample
    # Append the targets to the cloud: they must move exactly like the targets.
    cloud = np.concatenate([points, pos])
    out = augment_fn(cloud, np.concatenate([valid, [True, True]]), pos, quat,
                     jax.random.split(jax.random.key(1), 32))
    out = jax.device_get(out)
    assert out.accepted.all()
    got_r = np.asarray(geometry.quaternion_to_matrix(out.arm_quat))         # [32, 2, 3, 3]
    base_r = np.asarray(geometry.quaternion_to_matrix(quat))                # [2, 3, 3]
    for b in range(32):
        r = _rz(out.motion.yaw[b])
        expected = (cloud - out.pivot[b]) @ r.T + out.pivot[b] + out.motion.translation[b]
        np.testing.assert_allclose(out.points[b], expected, atol=1e-5)
        np.testing.assert_allclose(out.points[b, -2:], out.arm_pos[b], atol=1e-6)
        # Both arms: the inter-arm vector rotates by the same yaw (one motion, not one per arm).
        np.testing.assert_allclose(out.arm_pos[b, 1] - out.arm_pos[b, 0], r @ (pos[1] - pos[0]), atol=1e-5)
        # Orientation rotated in the world frame: R' = Rz(yaw) R.
        np.testing.assert_allclose(got_r[b], r @ base_r, atol=1e-5)
        assert np.all(out.arm_quat[b, :, 0] >= 0)
    assert len(set(np.round(np.degrees(out.motion.yaw)).tolist())) > 3


def test_targets_stay_in_bounds(augment_fn, sample):
    points, valid, _, quat = sample
    near_edge = np.array([[LO[0] + 0.05, -0.1, 1.0], [0.2, HI[1] - 0.05, 1.0]], np.float32)
    keys = jax.random.split(jax.random.key(2), 256)
    once = jax.device_get(augment_fn(points, valid, near_edge, quat, keys, tries=1))
    assert 0.05 < once.accepted.mean() < 0.8      # a single draw often pushes an arm out ...
    out = jax.device_get(augment_fn(points, valid, near_edge, quat, keys, tries=20))
    assert out.accepted.mean() > 0.95             # ... resampling finds an in-bounds motion
    inside = np.all((out.arm_pos >= LO) & (out.arm_pos <= HI), axis=(1, 2))
    assert inside.all()
    moved = np.abs(out.motion.translation).sum(-1) + np.abs(out.motion.yaw) > 0
    assert moved[out.accepted].all() and not moved[~out.accepted].any()


def test_no_acceptable_motion_leaves_sample_unchanged(augment_fn, sample):
    points, valid, _, quat = sample
    corners = np.stack([LO, HI]).astype(np.float32)     # any motion moves one of them out
    out = jax.device_get(augment_fn(points, valid, corners, quat, jax.random.split(jax.random.key(3), 256),
                                    tries=20))
    assert not out.accepted.any()
    np.testing.assert_allclose(out.points, np.broadcast_to(points, out.points.shape), atol=1e-6)
    np.testing.assert_allclose(out.arm_pos, np.broadcast_to(corners, out.arm_pos.shape), atol=1e-6)


@pytest.mark.parametrize("pivot", ["bounds", "scene", "targets"])
def test_pivot_is_fixed_by_pure_rotation(augment_fn, sample, pivot):
    points, valid, pos, quat = sample
    out = jax.device_get(augment_fn(points, valid, pos, quat, jax.random.split(jax.random.key(4), 8),
                                    pivot=pivot, frac=0.0))
    expected = {"bounds": 0.5 * (LO + HI), "targets": pos.mean(0),
                "scene": points[valid & np.all((points >= LO) & (points <= HI), -1)].mean(0)}[pivot]
    np.testing.assert_allclose(out.pivot[0], expected, atol=1e-5)
    for b in range(8):
        np.testing.assert_allclose(out.points[b, :, 2], points[:, 2], atol=1e-6)       # yaw keeps z
        d0 = np.linalg.norm((points - expected)[:, :2], axis=-1)
        d1 = np.linalg.norm((out.points[b] - expected)[:, :2], axis=-1)
        np.testing.assert_allclose(d1, d0, atol=1e-5)                                 # about the pivot


def test_yaw_shifts_the_euler_z_bin():
    """Extrinsic xyz euler: R' = Rz(yaw) Rz(c) Ry(b) Rx(a) -> the z bin moves by yaw / 5 degrees."""
    quat = geometry.euler_to_quaternion(np.radians([180.0, 0.0, 30.0]))
    for steps in (-9, -3, 1, 9):
        motion = augment.SE3(jnp.zeros(3), jnp.float32(math.radians(5 * steps)))
        bins = np.asarray(geometry.quaternion_to_discrete_euler(augment.apply_to_quaternions(motion, quat)))
        base = np.asarray(geometry.quaternion_to_discrete_euler(quat))
        assert (bins[2] - base[2]) % 72 == steps % 72
        assert (bins[0] - base[0]) % 72 == 0 and bins[1] == base[1]


def test_disabled_config_is_identity(sample):
    points, valid, pos, quat = sample
    cfg = augment.AugmentConfig(enabled=False)
    out = augment.augment_with_config(points, valid, pos, quat, jax.random.key(0), BOUNDS, cfg)
    np.testing.assert_array_equal(out.points, points)
    np.testing.assert_array_equal(out.arm_pos, pos)
    np.testing.assert_allclose(out.arm_quat, geometry.normalize_quaternion(quat), atol=1e-7)


def test_unimanual_single_arm(augment_fn, sample):
    points, valid, pos, quat = sample
    out = augment_fn(points, valid, pos[:1], quat[:1], jax.random.split(jax.random.key(5), 4))
    assert out.arm_pos.shape == (4, 1, 3) and out.arm_quat.shape == (4, 1, 4)
    assert out.points.shape == (4,) + points.shape and bool(out.accepted.all())


@pytest.mark.parametrize("kwargs, match", [
    (dict(yaw_range_deg=42.0), "multiple of augment.yaw_step_deg"),
    (dict(yaw_step_deg=0.0), "yaw_step_deg must be > 0"),
    (dict(pivot="gripper"), r"pivot must be one of \('bounds', 'scene', 'targets'\)"),
    (dict(max_tries=0), "max_tries must be an int >= 1"),
    (dict(translation_frac=-0.1), r"translation_frac must be in \[0, 1\]"),
    (dict(enabled="yes"), "enabled must be a bool"),
])
def test_bad_config(kwargs, match):
    with pytest.raises(ValueError, match=match):
        augment.AugmentConfig(**kwargs)
