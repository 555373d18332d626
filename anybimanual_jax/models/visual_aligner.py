"""AnyBimanual's visual aligner: per-token, per-channel soft masks of the voxel tokens for each arm.

On the voxel tokens [B, N, C] (N = 8000, C = 128 in the paper: after stem, patchify and the proprio
concat; the token axis is the flattened x-major patch grid), as the official code:
  Conv1d along the tokens C->H k3 + ReLU = f;  f = f + Conv1d k3(ReLU(Conv1d k3(f)))  (residual block)
  m_right = ReLU(Conv1d H->C k3 (f_right)),  m_left = ReLU(Conv1d H->C k3 (f_left))
with H = 2C by default (256). The masked tokens are `tokens * m`. Convolutions zero-pad by 1.
`VisualAligner(tokens_right, tokens_left)`: the trunk is shared; given the same array twice (a shared
encoder, as the official code) it runs once, otherwise once per arm's tokens (two backbone copies
with their own encoders and proprio).

L_voxel (`symmetric_kl_loss`): the negative symmetric KL divergence between the two arms'
channel-softmaxed inputs (log-probabilities clamped to [-10, 10] as the official code):
  -(KL(p_l || p_r) + KL(p_r || p_l)) / 2, each KL summed over tokens and channels and averaged over the
  batch (torch's 'batchmean'), times `scale` (1 for the paper scaling, 1e-2 for the official one,
  which multiplies by 1e-2 inside and by lambda 1e-2 outside). Minimising it pushes the masks apart.
  The clamp bounds it below by about -10 N per example. The official code applies it to the masked
  tokens, the paper to the masks: both are available (`AnyBimanualConfig.voxel_loss_input`).
"""
from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

from anybimanual_jax.models import perceiver
from anybimanual_jax.models import skill_manager

LOG_PROB_CLAMP = 10.0
OFFICIAL_VOXEL_SCALE = 1e-2


class VisualAligner(nn.Module):
    """Soft masks (m_right, m_left), each [B, N, C] >= 0 in the input's dtype.

    Attributes:
      hidden: H, channels of the trunk (None: 2 * C).
      dtype: compute dtype.
    """
    hidden: int | None = None
    dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, tokens_right, tokens_left=None):
        c = tokens_right.shape[-1]
        h = self.hidden or 2 * c
        conv = lambda f, name: nn.Conv(f, (3,), padding=((1, 1),), dtype=self.dtype,
                                       kernel_init=perceiver.torch_linear_init, name=name)
        stem, res1, res2 = conv(h, "conv1"), conv(h, "conv_res1"), conv(h, "conv_res2")

        def trunk(x):
            f = jax.nn.relu(stem(x.astype(self.dtype)))
            return f + res2(jax.nn.relu(res1(f)))

        f_right = trunk(tokens_right)
        same = tokens_left is None or tokens_left is tokens_right
        f_left = f_right if same else trunk(tokens_left)
        m_right = jax.nn.relu(conv(c, "head_right")(f_right))
        m_left = jax.nn.relu(conv(c, "head_left")(f_left))
        return m_right, m_left


def _kl(log_p, log_q):
    """KL(p || q) summed over all but the batch axis, batch mean (inputs: clamped log-probs)."""
    kl = jnp.exp(log_p) * (log_p - log_q)
    return kl.reshape(kl.shape[0], -1).sum(axis=-1).mean()


def symmetric_kl_loss(x_right, x_left, scale: float = 1.0):
    """-(KL(l||r) + KL(r||l)) / 2 * scale on channel-softmaxed [B, N, C] inputs (float32)."""
    log_r = jnp.clip(jax.nn.log_softmax(x_right.astype(jnp.float32), axis=-1),
                     -LOG_PROB_CLAMP, LOG_PROB_CLAMP)
    log_l = jnp.clip(jax.nn.log_softmax(x_left.astype(jnp.float32), axis=-1),
                     -LOG_PROB_CLAMP, LOG_PROB_CLAMP)
    return -(_kl(log_l, log_r) + _kl(log_r, log_l)) / 2.0 * scale


def mask_statistics(m_right, m_left):
    """Scalars for plots: per arm ([2], 0 = right) mean, std and active fraction (> 0) of the masks,
    and 'cosine': the mean over tokens of the cosine similarity of the two arms' channel vectors."""
    m = jnp.stack([m_right, m_left]).astype(jnp.float32)
    axes = tuple(range(1, m.ndim))
    norm_r = skill_manager.safe_norm(m[0], axis=-1)
    norm_l = skill_manager.safe_norm(m[1], axis=-1)
    dot = (m[0] * m[1]).sum(axis=-1)
    cosine = jnp.where((norm_r > 0) & (norm_l > 0), dot / jnp.maximum(norm_r * norm_l, 1e-30), 0.0)
    return {"mean": m.mean(axis=axes), "std": m.std(axis=axes),
            "active": (m > 0).mean(axis=axes), "cosine": cosine.mean()}


def identity_mask_statistics():
    """`mask_statistics` of all-ones masks (the model without a visual aligner)."""
    return {"mean": jnp.ones(2), "std": jnp.zeros(2), "active": jnp.ones(2),
            "cosine": jnp.ones(())}
