"""Losses against values worked out by hand on tiny inputs (V=2, 4 rotation bins)."""
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from anybimanual_jax.models import config as config_lib
from anybimanual_jax.training import losses

LOG2, LOG3, LOG5 = math.log(2.0), math.log(3.0), math.log(5.0)
# jitted once per signature: eager dispatch compiles every primitive separately (slow on CPU)
arm_losses = jax.jit(losses.arm_losses, static_argnums=2)
bimanual_losses = jax.jit(losses.bimanual_losses)


def _outputs_and_targets():
    """Two examples on a 2x2x2 grid with 4 rotation bins; expected values derived in comments."""
    trans = np.zeros((2, 2, 2, 2), np.float32)
    trans[0, 1, 0, 1] = LOG3   # example 0: voxel (1,0,1) = flat 5 has weight 3, others 1 -> p = 3/10
    trans[1, 0, 1, 1] = LOG3   # example 1: voxel (0,1,1) = flat 3 has p = 3/10; target is (1,1,0)
    rot = np.zeros((2, 3, 4), np.float32)
    rot[0, 1, 0] = LOG2        # ex 0 axis 1: p(bin 0) = 2/5
    rot[0, 2, 3] = LOG5        # ex 0 axis 2: p(bin 3) = 5/8
    rot[1, :, 2] = LOG3        # ex 1 all axes: p(bin 2) = 3/6
    grip = np.array([[LOG3, 0.0], [0.0, 0.0]], np.float32)   # ex 0: p(0) = 3/4; ex 1: 1/2
    coll = np.array([[0.0, 0.0], [0.0, LOG3]], np.float32)   # ex 0: 1/2; ex 1: p(1) = 3/4
    outputs = config_lib.QOutputs(jnp.asarray(trans), jnp.asarray(rot), jnp.asarray(grip),
                                  jnp.asarray(coll))
    targets = config_lib.Action(
        translation_index=jnp.array([[1, 0, 1], [1, 1, 0]]),
        rotation_bins=jnp.array([[1, 0, 3], [2, 2, 0]]),
        gripper_open=jnp.array([0, 1]),
        ignore_collisions=jnp.array([1, 1]))
    return outputs, targets


# Hand-computed per-example values.
TRANS = [-math.log(0.3), -math.log(0.1)]                         # ex 1 target (1,1,0) has p = 1/10
ROT = [math.log(4) - math.log(0.4) - math.log(5 / 8),            # axis 0 uniform: log 4
       -math.log(0.5) - math.log(0.5) - math.log(1 / 6)]         # ex 1 axis 2 target bin 0: 1/6
GRIP = [-math.log(0.75), LOG2]
COLL = [LOG2, -math.log(0.75)]


def test_flat_voxel_index_is_x_major():
    idx = jnp.array([[1, 0, 1], [1, 1, 0], [0, 0, 1], [2, 3, 4]])
    np.testing.assert_array_equal(losses.flat_voxel_index(idx, 5), [26, 30, 1, 2 * 25 + 3 * 5 + 4])
    grid = np.arange(5 ** 3).reshape(5, 5, 5)
    assert grid[2, 3, 4] == 2 * 25 + 3 * 5 + 4


def test_arm_losses_match_hand_values():
    outputs, targets = _outputs_and_targets()
    total, m = arm_losses(outputs, targets)
    np.testing.assert_allclose(m["translation_loss"], np.mean(TRANS), rtol=1e-5)
    np.testing.assert_allclose(m["rotation_loss"], np.mean(ROT), rtol=1e-5)
    np.testing.assert_allclose(m["gripper_loss"], np.mean(GRIP), rtol=1e-5)
    np.testing.assert_allclose(m["collision_loss"], np.mean(COLL), rtol=1e-5)
    expected = np.mean(TRANS) + np.mean(ROT) + np.mean(GRIP) + np.mean(COLL)
    np.testing.assert_allclose(total, expected, rtol=1e-5)
    np.testing.assert_allclose(m["total"], expected, rtol=1e-5)


def test_arm_accuracies():
    outputs, targets = _outputs_and_targets()
    _, m = arm_losses(outputs, targets)
    assert float(m["translation_acc"]) == pytest.approx(0.5)   # ex 0 argmax 5 = target; ex 1 not
    # rotation argmaxes: ex 0 -> (0, 0, 3) vs (1, 0, 3); ex 1 -> (2, 2, 2) vs (2, 2, 0): 4 of 6
    assert float(m["rotation_acc"]) == pytest.approx(4 / 6)
    assert float(m["gripper_acc"]) == pytest.approx(0.5)       # ex 0: 0 = 0; ex 1: argmax 0 != 1
    assert float(m["collision_acc"]) == pytest.approx(0.5)     # ex 0: argmax 0 != 1; ex 1: 1 = 1


def test_loss_weights():
    outputs, targets = _outputs_and_targets()
    w = losses.LossWeights(translation=2.0, rotation=0.0, gripper=1.0, collision=0.5)
    total, _ = arm_losses(outputs, targets, w)
    expected = 2 * np.mean(TRANS) + np.mean(GRIP) + 0.5 * np.mean(COLL)
    np.testing.assert_allclose(total, expected, rtol=1e-5)


def test_bimanual_losses_sum_arms():
    outputs, targets = _outputs_and_targets()
    # left arm: the same logits; only the gripper targets differ (both open)
    stack = lambda a, b: jnp.stack([a, b])
    left_targets = targets._replace(gripper_open=jnp.array([1, 1]))   # ex 0 grip: p(1) = 1/4
    outputs2 = config_lib.QOutputs(*[stack(x, x) for x in outputs])
    targets2 = config_lib.Action(*[stack(a, b) for a, b in zip(targets, left_targets)])
    total, m = bimanual_losses(outputs2, targets2)
    right = np.mean(TRANS) + np.mean(ROT) + np.mean(GRIP) + np.mean(COLL)
    left_grip = np.mean([-math.log(0.25), LOG2])
    left = right - np.mean(GRIP) + left_grip
    np.testing.assert_allclose(total, right + left, rtol=1e-5)
    np.testing.assert_allclose(m["total"], right + left, rtol=1e-5)
    np.testing.assert_allclose(m["right/total"], right, rtol=1e-5)
    np.testing.assert_allclose(m["left/gripper_loss"], left_grip, rtol=1e-5)
    assert float(m["left/gripper_acc"]) == pytest.approx(0.0)
    assert {"right/translation_acc", "left/rotation_loss", "left/collision_acc"} <= set(m)


def test_losses_are_float32_for_bf16_logits():
    outputs, targets = _outputs_and_targets()
    outputs = config_lib.QOutputs(*[x.astype(jnp.bfloat16) for x in outputs])
    total, m = arm_losses(outputs, targets)
    assert total.dtype == jnp.float32
    np.testing.assert_allclose(m["translation_loss"], np.mean(TRANS), rtol=2e-2)
