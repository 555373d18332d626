"""Behaviour-cloning losses of the PerAct-style Q-networks (pure jnp/optax, float32).

Per arm, the cross-entropy of each head against the discrete keyframe action (as PerAct/PerAct2):
  translation: softmax over the V^3 voxels, target = the voxel index flattened x-major
               (`(x * V + y) * V + z`, the row-major order of `translation [B, V, V, V]`);
  rotation:    one softmax over num_rotation_bins per euler axis; the three axes' losses are summed;
  gripper:     2-way (open); collision: 2-way (ignore collisions).
Each term is averaged over the batch; the arm total is the weighted sum of the four terms; the
bimanual total is the sum over both arms. Accuracies are argmax exact matches (rotation: mean over
the three axes).
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import optax

from anybimanual_jax.models import config as config_lib

QOutputs = config_lib.QOutputs
Action = config_lib.Action


class LossWeights(NamedTuple):
    translation: float = 1.0
    rotation: float = 1.0
    gripper: float = 1.0
    collision: float = 1.0


def flat_voxel_index(index, voxel_size: int):
    """[..., 3] voxel index (x, y, z) -> [...] x-major flat index into V^3."""
    index = index.astype(jnp.int32)
    return (index[..., 0] * voxel_size + index[..., 1]) * voxel_size + index[..., 2]


def cross_entropy(logits, labels):
    """Per-example softmax cross-entropy [...] of logits [..., K] (float32) and int labels [...]."""
    return optax.softmax_cross_entropy_with_integer_labels(
        logits.astype(jnp.float32), labels.astype(jnp.int32))


def accuracy(logits, labels):
    return (jnp.argmax(logits, axis=-1) == labels).astype(jnp.float32)


def arm_losses(outputs: QOutputs, targets: Action, weights: LossWeights = LossWeights()):
    """One arm: `outputs` [B, ...], `targets` [B, ...] -> (total scalar, metrics dict of scalars)."""
    v = outputs.translation.shape[-1]
    trans_logits = outputs.translation.reshape(outputs.translation.shape[0], -1)
    trans_labels = flat_voxel_index(targets.translation_index, v)
    terms = {
        "translation": cross_entropy(trans_logits, trans_labels),
        "rotation": cross_entropy(outputs.rotation, targets.rotation_bins).sum(axis=-1),
        "gripper": cross_entropy(outputs.gripper, targets.gripper_open),
        "collision": cross_entropy(outputs.collision, targets.ignore_collisions),
    }
    metrics = {f"{k}_loss": x.mean() for k, x in terms.items()}
    total = sum(getattr(weights, k) * metrics[f"{k}_loss"] for k in terms)
    metrics.update(
        translation_acc=accuracy(trans_logits, trans_labels).mean(),
        rotation_acc=accuracy(outputs.rotation, targets.rotation_bins).mean(),
        gripper_acc=accuracy(outputs.gripper, targets.gripper_open).mean(),
        collision_acc=accuracy(outputs.collision, targets.ignore_collisions).mean(),
        total=total)
    return total, metrics


def bimanual_losses(outputs: QOutputs, targets: Action, weights: LossWeights = LossWeights()):
    """Both arms (leading arm axis [2, B, ...], 0 = right) -> (total, metrics).

    metrics: 'total' (sum over arms) and every per-arm metric of `arm_losses` as 'right/<name>',
    'left/<name>'.
    """
    totals, per_arm = jax.vmap(lambda o, t: arm_losses(o, t, weights))(outputs, targets)
    metrics = {"total": totals.sum()}
    for i, arm in enumerate(config_lib.ARM_NAMES):
        metrics.update({f"{arm}/{k}": x[i] for k, x in per_arm.items()})
    return totals.sum(), metrics
