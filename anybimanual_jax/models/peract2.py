"""Bimanual baselines: PerAct2 and the leader-follower PerAct-LF (Flax linen).

Both return `QOutputs` with a leading arm axis `[2, B, ...]` (0 = right, 1 = left) and take
`Observation.proprio` as `[B, 2 * low_dim]` = `[right | left]`.

PerAct2 (one network for both arms, as the official PerAct2 code):
  shared voxel encoder (proprio of both arms, 2 * low_dim -> stem_dim), language projection, positional
  encoding, latents and encoder cross-attention; the latents are split into right/left halves, each
  with its own cross-FF and `depth` self-attention layers; a joint self-attention + FF layer over all
  latents; split again; per-arm decoder cross-attention (voxel tokens -> that arm's latents); a shared
  upsampler (transposed conv + skip + 3x3x3 conv, run once per arm); per-arm translation conv and
  rotation/gripper/collision MLPs.

PerAct-LF: two unimanual PerActs. The leader (right arm) sees the right proprio; the follower (left
arm) sees the left proprio concatenated with the leader's action encoded as 8 numbers in [-1, 1]
(`encode_leader_action`): translation index / (V - 1), rotation bins / (num_rotation_bins - 1),
gripper open and ignore-collisions, each mapped as `2 * x - 1`. Training passes the ground-truth
leader action; at test time (`leader_action=None`) the leader's greedy (argmax) action is used.
"""
from __future__ import annotations

from typing import Optional

import flax.linen as nn
import jax.numpy as jnp

from anybimanual_jax.models import config as config_lib
from anybimanual_jax.models import peract
from anybimanual_jax.models import perceiver

PerActConfig = config_lib.PerActConfig
Observation = config_lib.Observation
QOutputs = config_lib.QOutputs
Action = config_lib.Action
ARM_NAMES = config_lib.ARM_NAMES


def check_bimanual_config(config: PerActConfig) -> None:
    if config.num_latents % 2:
        raise ValueError("PerActConfig.num_latents must be even for PerAct2 (the latents are split "
                         f"into right/left halves), got {config.num_latents}")


class ArmLatents(nn.Module):
    """One arm's half of the latents: x + cross-FF(x), then `depth` self-attention layers."""
    config: PerActConfig

    @nn.compact
    def __call__(self, x, deterministic: bool = True):
        c = self.config
        x = x + perceiver.FeedForward(c.ff_mult, dtype=c.dtype, name="cross_ff")(x)
        return peract.latent_stack(c, name="layers")(x, deterministic)


class PerAct2(nn.Module):
    """The PerAct2 bimanual Q-network: `apply(params, obs, deterministic) -> QOutputs [2, B, ...]`."""
    config: PerActConfig

    def setup(self):
        c = self.config
        check_bimanual_config(c)
        self.encoder = peract.VoxelEncoder(c)
        self.lang_proj = peract.language_projection(c)
        self.pos_encoding = peract.positional_encoding(self, c, c.lang_len)
        self.latents = self.param("latents", nn.initializers.normal(1.0),
                                  (c.num_latents, c.latent_dim))
        self.cross_attn = peract.cross_attention(c)
        self.right_latents = ArmLatents(c)
        self.left_latents = ArmLatents(c)
        self.joint = peract.self_attention_layer(c)
        self.right_decoder_attn = peract.cross_attention(c, dropout=c.decoder_dropout)
        self.left_decoder_attn = peract.cross_attention(c, dropout=c.decoder_dropout)
        self.upsampler = peract.VoxelUpsampler(c)  # shared by both arms (as the official code)
        self.right_heads = peract.ActionHeads(c)
        self.left_heads = peract.ActionHeads(c)

    def encode_voxels(self, voxels, proprio) -> peract.VoxelEncoding:
        """proprio: [B, 2 * low_dim] (right | left)."""
        return self.encoder(voxels, proprio)

    def perceive(self, seq, mask=None, deterministic: bool = True):
        """Sequence [B, T, D] -> per-arm latents [2, B, num_latents / 2, latent_dim]."""
        x = jnp.broadcast_to(self.latents.astype(self.config.dtype),
                             (seq.shape[0],) + self.latents.shape)
        x = x + self.cross_attn(x, seq, mask, deterministic)
        right, left = jnp.split(x, 2, axis=1)
        right = self.right_latents(right, deterministic)
        left = self.left_latents(left, deterministic)
        x = self.joint(jnp.concatenate([right, left], axis=1), deterministic)
        return jnp.stack(jnp.split(x, 2, axis=1))

    def decode(self, seq, latents, encoding: peract.VoxelEncoding, num_lang: int,
               deterministic: bool = True) -> QOutputs:
        queries = seq[:, num_lang:]
        outputs = []
        for i, arm in enumerate(ARM_NAMES):
            attn = getattr(self, f"{arm}_decoder_attn")
            decoded = attn(queries, latents[i], deterministic=deterministic)
            outputs.append(peract.predict_arm(decoded, encoding, self.upsampler,
                                              getattr(self, f"{arm}_heads"), self.config))
        return peract.stack_arms(*outputs)

    def __call__(self, obs: Observation, deterministic: bool = True) -> QOutputs:
        enc = self.encode_voxels(obs.voxels, obs.proprio)
        lang = self.lang_proj(obs.lang_tokens.astype(self.config.dtype))
        seq = jnp.concatenate([lang, enc.tokens], axis=1)
        seq = seq + self.pos_encoding.astype(seq.dtype)
        mask = peract.sequence_mask(obs.lang_mask, enc.tokens.shape[1], self.config)
        latents = self.perceive(seq, mask, deterministic)
        return self.decode(seq, latents, enc, lang.shape[1], deterministic)


def encode_leader_action(action: Action, config: PerActConfig):
    """A leader `Action` ([B, ...]) -> [B, LEADER_ACTION_DIM] float32 numbers in [-1, 1]."""
    scale = lambda x, n: x.astype(jnp.float32) / max(n - 1, 1) * 2.0 - 1.0
    return jnp.concatenate([
        scale(action.translation_index, config.voxel_size),
        scale(action.rotation_bins, config.num_rotation_bins),
        scale(action.gripper_open[..., None], 2),
        scale(action.ignore_collisions[..., None], 2)], axis=-1)


class PerActLF(nn.Module):
    """Leader-follower PerAct: `apply(params, obs, leader_action=None, deterministic=True)`.

    `leader_action`: the right arm's ground-truth `Action` ([B, ...]) in training; None uses the
    leader's greedy action (test time). Returns `QOutputs [2, B, ...]` (0 = leader/right).
    """
    config: PerActConfig

    def setup(self):
        self.leader = peract.PerAct(self.config)
        self.follower = peract.PerAct(self.config)

    def __call__(self, obs: Observation, leader_action: Optional[Action] = None,
                 deterministic: bool = True) -> QOutputs:
        low = self.config.low_dim
        right_obs = obs._replace(proprio=obs.proprio[:, :low])
        leader_out = self.leader(right_obs, deterministic)
        if leader_action is None:
            leader_action = peract.greedy_action(leader_out)
        cond = encode_leader_action(leader_action, self.config).astype(obs.proprio.dtype)
        left_obs = obs._replace(proprio=jnp.concatenate([obs.proprio[:, low:2 * low], cond], -1))
        follower_out = self.follower(left_obs, deterministic)
        return peract.stack_arms(leader_out, follower_out)
