"""The unimanual PerAct Q-network (Flax linen) and the sub-modules the bimanual models reuse.

Data flow (paper sizes; `config.py` documents the input/output conventions):
  voxels [B,100^3,10] -> stem Dense 10->64 (a 1x1x1 conv) + lrelu = `stem` [B,100^3,64]
  -> patchify conv k5 s5 + lrelu -> 20^3 = 8000 tokens x 64; proprio Dense low_dim->64 + lrelu, tiled
  and concatenated -> voxel tokens [B, 8000, 128]                                  (`encode_voxels`)
  language tokens [B,77,lang_dim] -> Dense -> [B,77,128]                          (`embed_language`)
  seq = [language ; voxel tokens] + learned positional encoding [(77+8000), 128]  (`add_positions`)
  Perceiver: 2048 x 512 latents, cross-attention (1 x 64) + GEGLU FF, depth x self-attention (8 x 64)
  + FF                                                                                 (`perceive`)
  decoder cross-attention voxel tokens -> latents (language queries dropped) -> 20^3 x 128 grid
  -> transposed conv k5 s5 -> 100^3 x 64, concat with `stem`, 3x3x3 conv 128->64 = `u`
  -> 3x3x3 conv 64->1 = translation logits; spatial-softmax + global max-pool features of `stem`,
  the decoded grid and `u` -> Dense 256 -> Dense 64 -> 3 x 72 rotation + 2 gripper + 2 collision
                                                                               (`decode`, `predict`)
`perceive`, `decode` and `predict` accept any token width (Flax infers input widths), so a wrapper can
feed e.g. 256-wide tokens (AnyBimanual's masked | unmasked voxel tokens); `PerAct(lang_len=...)` sets
the number of language tokens the positional encoding covers.

Deviations from the official PyTorch code (documented choices): patchify uses non-overlapping patches
(VALID, no replicate padding of 2); the upsampling is a transposed conv k=s=patch (`upsample='transpose'`,
REFERENCE) rather than conv k5 / trilinear / conv k5 (`upsample='trilinear'` is available); 3x3x3 convs
zero-pad by default (`conv_padding='replicate'` is available); spatial-softmax coordinates are ordered
(x, y, z) along the grid axes.
"""
from __future__ import annotations

import functools
from typing import NamedTuple, Optional

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from anybimanual_jax.models import config as config_lib
from anybimanual_jax.models import perceiver

PerActConfig = config_lib.PerActConfig
Observation = config_lib.Observation
QOutputs = config_lib.QOutputs
Action = config_lib.Action

LRELU_SLOPE = 0.02
# kaiming-uniform for leaky-relu layers (as the reference's Conv3DBlock/DenseBlock), xavier otherwise.
lrelu_init = nn.initializers.variance_scaling(2.0 / (1.0 + LRELU_SLOPE ** 2), "fan_in", "uniform")
linear_init = nn.initializers.xavier_uniform()


def lrelu(x):
    return jax.nn.leaky_relu(x, LRELU_SLOPE)


class VoxelEncoding(NamedTuple):
    """Output of `encode_voxels`."""
    tokens: jax.Array         # [B, N, token_dim] voxel tokens (patch features | proprio), no positions
    stem: jax.Array           # [B, V, V, V, stem_dim] stem features (decoder skip connection)
    stem_features: jax.Array  # [B, 4 * stem_dim] float32 spatial-softmax + max-pool of `stem`


# ---------------------------------------------------------------------------------------------------
# Layers
# ---------------------------------------------------------------------------------------------------
class Conv3D(nn.Module):
    """Channels-last 3D conv (NDHWC), stride 1, 'same' size; optional leaky-relu."""
    features: int
    kernel_size: int
    activation: bool = True
    padding_mode: str = "zeros"
    dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, x):
        k = self.kernel_size
        pads = [((k - 1) // 2, k // 2)] * 3
        if self.padding_mode == "replicate" and k > 1:
            x = jnp.pad(x, [(0, 0)] + pads + [(0, 0)], mode="edge")
            pads = "VALID"
        y = nn.Conv(self.features, (k, k, k), padding=pads, dtype=self.dtype,
                    kernel_init=lrelu_init if self.activation else linear_init, name="conv")(x)
        return lrelu(y) if self.activation else y


class PatchUnembed(nn.Module):
    """Transposed conv with kernel = stride = `patch_size` (non-overlapping): [B,P,P,P,D] ->
    [B,P*p,P*p,P*p,F] with y[p*n + i] = x[n] @ kernel[i] + bias (PyTorch ConvTranspose3d semantics).

    Written as one matmul + a depth-to-space reshape, so no FLOPs are spent on the zeros that a
    dilated-convolution lowering inserts.
    """
    features: int
    patch_size: int
    dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, x):
        p, (b, nx, ny, nz, d) = self.patch_size, x.shape
        kernel = self.param("kernel", lrelu_init, (p, p, p, d, self.features))
        bias = self.param("bias", nn.initializers.zeros, (self.features,))
        y = jnp.einsum("bxyzd,ijkdf->bxiyjzkf", x.astype(self.dtype), kernel.astype(self.dtype))
        y = y.reshape(b, nx * p, ny * p, nz * p, self.features)
        return y + bias.astype(self.dtype)


@functools.partial(jax.checkpoint, static_argnums=(1,))
def spatial_softmax_3d(x, temperature: float):
    """[B, X, Y, Z, C] -> [B, 3C]: per channel, the expected grid coordinates (x, y, z) in [-1, 1]
    under softmax(x / temperature) over the grid (channel-major: c0x c0y c0z c1x ...). float32;
    recomputed in the backward pass instead of storing the V^3 probabilities."""
    b, *spatial, c = x.shape
    logits = x.astype(jnp.float32).reshape(b, -1, c) / temperature
    probs = jax.nn.softmax(logits, axis=1).reshape(b, *spatial, c)
    coords = []
    for axis, n in enumerate(spatial):
        others = tuple(1 + a for a in range(3) if a != axis)
        marginal = probs.sum(axis=others)                       # [B, n, C]
        coords.append(jnp.einsum("bnc,n->bc", marginal, jnp.linspace(-1.0, 1.0, n)))
    return jnp.stack(coords, axis=-1).reshape(b, 3 * c)


def pooled_features(x, temperature: float):
    """Head features of a feature grid: [spatial softmax (3C), global max-pool (C)], float32."""
    gmax = x.max(axis=(1, 2, 3)).astype(jnp.float32)
    return jnp.concatenate([spatial_softmax_3d(x, temperature), gmax], axis=-1)


def preprocess_voxels(voxels, config: PerActConfig):
    """Maps rgb (0..255) of occupied voxels to [-1, 1] (empty voxels stay 0) if `normalize_rgb`."""
    if not config.normalize_rgb:
        return voxels
    occ = voxels[..., config_lib.OCCUPANCY_CHANNEL:config_lib.OCCUPANCY_CHANNEL + 1] > 0
    rgb = jnp.where(occ, voxels[..., config_lib.RGB_CHANNELS] / 127.5 - 1.0, 0.0)
    return jnp.concatenate([voxels[..., :3], rgb, voxels[..., 6:]], axis=-1)


def sequence_mask(lang_mask, num_voxel_tokens: int, config: PerActConfig):
    """Key mask [B, L + N] for the [language ; voxel] sequence, or None if masking is off."""
    if not config.mask_lang_padding:
        return None
    voxel = jnp.ones((lang_mask.shape[0], num_voxel_tokens), dtype=bool)
    return jnp.concatenate([lang_mask.astype(bool), voxel], axis=1)


# ---------------------------------------------------------------------------------------------------
# Building blocks from a config
# ---------------------------------------------------------------------------------------------------
def cross_attention(config: PerActConfig, dropout: Optional[float] = None, name=None):
    rate = config.dropout if dropout is None else dropout
    return perceiver.Attention(config.cross_heads, config.cross_head_dim, dropout_rate=rate,
                               dropout_on_probs=config.dropout_on_attention_probs,
                               implementation=config.attention_impl, dtype=config.dtype, name=name)


def self_attention_layer(config: PerActConfig, name=None):
    return perceiver.SelfAttentionLayer(config.self_heads, config.self_head_dim, config.ff_mult,
                                        config.dropout, config.dropout_on_attention_probs,
                                        config.attention_impl, config.dtype, name=name)


def latent_stack(config: PerActConfig, name=None):
    return perceiver.LatentStack(config.depth, config.self_heads, config.self_head_dim,
                                 config.ff_mult, config.dropout, config.dropout_on_attention_probs,
                                 config.attention_impl, config.dtype, name=name)


def positional_encoding(module: nn.Module, config: PerActConfig, lang_len: int):
    """The learned positional encoding over (lang_len + N) x token_dim (std 1, as the reference)."""
    shape = (lang_len + config.num_voxel_tokens, config.token_dim)
    return module.param("pos_encoding", nn.initializers.normal(1.0), shape)


def language_projection(config: PerActConfig, name=None):
    return nn.Dense(config.token_dim, dtype=config.dtype, kernel_init=perceiver.torch_linear_init,
                    name=name)


class VoxelEncoder(nn.Module):
    """Stem (1x1x1 conv) + patchify conv + proprio -> `VoxelEncoding`."""
    config: PerActConfig

    @nn.compact
    def __call__(self, voxels, proprio):
        c, dt = self.config, self.config.dtype
        x = preprocess_voxels(voxels, c).astype(dt)
        stem = lrelu(nn.Dense(c.stem_dim, dtype=dt, kernel_init=lrelu_init, name="stem")(x))
        p = c.patch_size
        patches = nn.Conv(c.stem_dim, (p, p, p), strides=(p, p, p), padding="VALID", dtype=dt,
                          kernel_init=lrelu_init, name="patchify")(stem)
        tokens = lrelu(patches).reshape(patches.shape[0], -1, c.stem_dim)
        if c.low_dim > 0:
            prop = nn.Dense(c.stem_dim, dtype=dt, kernel_init=lrelu_init, name="proprio")
            prop = lrelu(prop(proprio.astype(dt)))
            tokens = jnp.concatenate(
                [tokens, jnp.broadcast_to(prop[:, None, :], tokens.shape)], axis=-1)
        return VoxelEncoding(tokens, stem, pooled_features(stem, c.spatial_softmax_temperature))


class PerceiverEncoder(nn.Module):
    """Latents <- cross-attention to the input sequence + FF, then `depth` self-attention layers."""
    config: PerActConfig

    @nn.compact
    def __call__(self, seq, mask=None, deterministic: bool = True):
        c = self.config
        latents = self.param("latents", nn.initializers.normal(1.0), (c.num_latents, c.latent_dim))
        x = jnp.broadcast_to(latents.astype(c.dtype), (seq.shape[0],) + latents.shape)
        x = x + cross_attention(c, name="cross_attn")(x, seq, mask, deterministic)
        x = x + perceiver.FeedForward(c.ff_mult, dtype=c.dtype, name="cross_ff")(x)
        return latent_stack(c, name="layers")(x, deterministic)


class VoxelUpsampler(nn.Module):
    """Decoded token grid [B,P,P,P,D] -> upsample to V^3 -> concat stem -> 3x3x3 conv = `u`."""
    config: PerActConfig

    @nn.compact
    def __call__(self, grid, stem):
        c, dt = self.config, self.config.dtype
        if c.upsample == "transpose":
            up = lrelu(PatchUnembed(c.final_dim, c.patch_size, dtype=dt, name="up")(grid))
        else:  # the official Conv3DUpsampleBlock: conv k, trilinear x patch, conv k
            up = Conv3D(c.final_dim, c.patch_size, True, c.conv_padding, dt, name="up_conv0")(grid)
            up = jax.image.resize(up, stem.shape[:4] + (c.final_dim,), "trilinear")
            up = Conv3D(c.final_dim, c.patch_size, True, c.conv_padding, dt, name="up_conv1")(up)
        x = jnp.concatenate([stem.astype(dt), up.astype(dt)], axis=-1)
        return Conv3D(c.final_dim, 3, True, c.conv_padding, dt, name="final")(x)


class ActionHeads(nn.Module):
    """`u` -> translation logits (3x3x3 conv); pooled features -> MLP -> rotation/gripper/collision."""
    config: PerActConfig

    @nn.compact
    def __call__(self, u, features):
        """u: [B,V,V,V,final_dim]; features: [B, K] pooled features of earlier stages."""
        c, dt = self.config, self.config.dtype
        trans = Conv3D(1, 3, False, c.conv_padding, dt, name="translation")(u)[..., 0]
        feats = jnp.concatenate([features, pooled_features(u, c.spatial_softmax_temperature)], -1)
        h = lrelu(nn.Dense(c.head_hidden_dim, dtype=dt, kernel_init=lrelu_init, name="dense0")(
            feats.astype(dt)))
        h = lrelu(nn.Dense(c.final_dim, dtype=dt, kernel_init=lrelu_init, name="dense1")(h))
        out = nn.Dense(c.num_head_outputs, dtype=dt, kernel_init=linear_init, name="out")(h)
        out, nb = out.astype(jnp.float32), c.num_rotation_bins
        return QOutputs(translation=trans.astype(jnp.float32),
                        rotation=out[:, :3 * nb].reshape(-1, 3, nb),
                        gripper=out[:, 3 * nb:3 * nb + 2],
                        collision=out[:, 3 * nb + 2:])


def predict_arm(decoded, encoding: VoxelEncoding, upsampler: VoxelUpsampler, heads: ActionHeads,
                config: PerActConfig) -> QOutputs:
    """Decoded voxel tokens [B, N, D] -> one arm's `QOutputs` (upsampler may be shared by arms)."""
    n = config.patches_per_side
    grid = decoded.reshape(decoded.shape[0], n, n, n, decoded.shape[-1])
    feats = [encoding.stem_features, pooled_features(grid, config.spatial_softmax_temperature)]
    u = upsampler(grid, encoding.stem)
    return heads(u, jnp.concatenate(feats, axis=-1))


# ---------------------------------------------------------------------------------------------------
# PerAct
# ---------------------------------------------------------------------------------------------------
class PerAct(nn.Module):
    """Unimanual PerAct Q-network: `apply(params, obs, deterministic) -> QOutputs` (`[B, ...]`).

    Attributes:
      config: the `PerActConfig`.
      lang_len: language tokens in the Perceiver sequence (default `config.lang_len`); only the
        positional encoding depends on it.
    Dropout needs `rngs={'dropout': key}` when `deterministic=False`.
    """
    config: PerActConfig
    lang_len: Optional[int] = None

    def setup(self):
        c = self.config
        self.encoder = VoxelEncoder(c)
        self.lang_proj = language_projection(c)
        self.pos_encoding = positional_encoding(self, c, self.lang_len or c.lang_len)
        self.perceiver = PerceiverEncoder(c)
        self.decoder_attn = cross_attention(c, dropout=c.decoder_dropout)
        self.upsampler = VoxelUpsampler(c)
        self.heads = ActionHeads(c)

    def encode_voxels(self, voxels, proprio) -> VoxelEncoding:
        return self.encoder(voxels, proprio)

    def embed_language(self, lang_tokens):
        return self.lang_proj(lang_tokens.astype(self.config.dtype))

    def add_positions(self, seq):
        """seq [B, L + N, token_dim] + positional encoding."""
        return seq + self.pos_encoding.astype(seq.dtype)

    def perceive(self, seq, mask=None, deterministic: bool = True):
        """Input sequence [B, T, D] (+ key mask [B, T]) -> latents [B, num_latents, latent_dim]."""
        return self.perceiver(seq, mask, deterministic)

    def decode(self, seq, latents, encoding: VoxelEncoding, num_lang: int,
               deterministic: bool = True) -> QOutputs:
        """Decoder cross-attention from the voxel part of `seq` (after `num_lang` language tokens)."""
        decoded = self.decoder_attn(seq[:, num_lang:], latents, deterministic=deterministic)
        return self.predict(decoded, encoding)

    def predict(self, decoded, encoding: VoxelEncoding) -> QOutputs:
        return predict_arm(decoded, encoding, self.upsampler, self.heads, self.config)

    def __call__(self, obs: Observation, deterministic: bool = True) -> QOutputs:
        enc = self.encode_voxels(obs.voxels, obs.proprio)
        lang = self.embed_language(obs.lang_tokens)
        seq = self.add_positions(jnp.concatenate([lang, enc.tokens], axis=1))
        mask = sequence_mask(obs.lang_mask, enc.tokens.shape[1], self.config)
        latents = self.perceive(seq, mask, deterministic)
        return self.decode(seq, latents, enc, lang.shape[1], deterministic)


# ---------------------------------------------------------------------------------------------------
# Utilities
# ---------------------------------------------------------------------------------------------------
def greedy_action(outputs: QOutputs) -> Action:
    """Argmax action of `QOutputs` with any leading dims (`[B]` or `[2, B]`)."""
    t = outputs.translation
    v = t.shape[-1]
    flat = jnp.argmax(t.reshape(*t.shape[:-3], -1), axis=-1).astype(jnp.int32)
    index = jnp.stack([flat // (v * v), (flat // v) % v, flat % v], axis=-1)
    argmax = lambda x: jnp.argmax(x, axis=-1).astype(jnp.int32)
    return Action(index, argmax(outputs.rotation), argmax(outputs.gripper), argmax(outputs.collision))


def stack_arms(right, left):
    """Stacks two per-arm pytrees (`QOutputs`/`Action`) on a leading arm axis (0 = right)."""
    return jax.tree_util.tree_map(lambda r, l: jnp.stack([r, l]), right, left)


def select_arm(tree, arm: int):
    """One arm (0 = right, 1 = left) of a pytree with a leading arm axis."""
    return jax.tree_util.tree_map(lambda x: x[arm], tree)


def abstract_params(model: nn.Module, *args, **kwargs):
    """Parameter shapes of `model.init(key, *args, **kwargs)` via `jax.eval_shape` (no arrays).

    `args` may be arrays or `jax.ShapeDtypeStruct`s (e.g. `config.observation_spec(...)`); `kwargs`
    are static."""
    init = lambda *a: model.init(jax.random.PRNGKey(0), *a, **kwargs)
    return jax.eval_shape(init, *args)["params"]


def param_count(params) -> int:
    """Number of scalars in a parameter pytree (concrete arrays or `ShapeDtypeStruct`s)."""
    return int(sum(np.prod(x.shape) for x in jax.tree_util.tree_leaves(params)))
