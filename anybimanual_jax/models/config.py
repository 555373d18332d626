"""Model configuration and the typed containers shared by every Q-network.

`PerActConfig` describes one PerAct-style Q-network; the bimanual models (PerAct2, PerAct-LF) and the
AnyBimanual wrapper take the same config. Variants: `tiny` (CPU tests), `small` (one GPU, minutes),
`paper` (the PerAct / PerAct2 paper sizes: V=100, 2048 x 512 latents, depth 6).

Conventions (used everywhere in the models and losses):
  * Voxel grid: `[B, V, V, V, C]` float, indexed `[x, y, z]`, channels-last. With `in_channels=10` the
    channels are `[mean xyz (3, metres), mean rgb (3, 0..255), normalised voxel index (3),
    occupancy (1)]`. With `normalize_rgb=True` (default) the model maps rgb of occupied voxels to
    [-1, 1] (`rgb / 127.5 - 1`) and leaves empty voxels at 0, as PerAct does.
  * Proprio: `low_dim` numbers *per arm* (4: gripper_open, finger 1, finger 2, t). A unimanual PerAct
    takes `[B, low_dim]`; PerAct2 and PerAct-LF take `[B, 2 * low_dim]` = `[right | left]`.
  * Outputs (`QOutputs`): per arm `translation [B, V, V, V]` logits, `rotation [B, 3, num_rotation_bins]`,
    `gripper [B, 2]`, `collision [B, 2]`, all float32. Bimanual models stack a leading arm axis:
    `[2, B, ...]`, index 0 = right, 1 = left.
  * Actions / targets (`Action`): `translation_index [B, 3]` int (voxel index x, y, z),
    `rotation_bins [B, 3]` int in 0..num_rotation_bins-1, `gripper_open [B]` int 0/1,
    `ignore_collisions [B]` int 0/1; bimanual: leading arm axis `[2, B, ...]` as above.
"""
from __future__ import annotations

import dataclasses
from typing import Any, NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np

NUM_ARMS = 2
RIGHT, LEFT = 0, 1
ARM_NAMES = ("right", "left")
# Voxel channel layout (in_channels == 10).
RGB_CHANNELS = slice(3, 6)
OCCUPANCY_CHANNEL = 9
# A leader action as seen by the PerAct-LF follower: 3 translation + 3 rotation + gripper + collision.
LEADER_ACTION_DIM = 8

_DTYPES = {"float32": jnp.float32, "bfloat16": jnp.bfloat16, "float16": jnp.float16}
_UPSAMPLE = ("transpose", "trilinear")
_PADDING = ("zeros", "replicate")
_ATTENTION_IMPL = (None, "xla", "cudnn")


class Observation(NamedTuple):
    """Model inputs. `proprio` is `[B, low_dim]` (unimanual) or `[B, 2 * low_dim]` (right | left)."""
    voxels: jax.Array       # [B, V, V, V, in_channels] float
    proprio: jax.Array      # [B, low_dim] or [B, 2 * low_dim] float
    lang_tokens: jax.Array  # [B, lang_len, lang_dim] float (text-encoder token embeddings)
    lang_mask: jax.Array    # [B, lang_len] bool, True for real (non-padding) tokens


class QOutputs(NamedTuple):
    """Q-network logits for one arm (`[B, ...]`) or both arms (`[2, B, ...]`, 0 = right)."""
    translation: jax.Array  # [..., V, V, V]
    rotation: jax.Array     # [..., 3, num_rotation_bins]
    gripper: jax.Array      # [..., 2]
    collision: jax.Array    # [..., 2]


class Action(NamedTuple):
    """A discrete keyframe action (targets, leader conditioning, greedy predictions)."""
    translation_index: jax.Array  # [..., 3] int32, voxel index (x, y, z)
    rotation_bins: jax.Array      # [..., 3] int32, euler xyz bins
    gripper_open: jax.Array       # [...] int32, 0/1
    ignore_collisions: jax.Array  # [...] int32, 0/1


@dataclasses.dataclass(frozen=True)
class PerActConfig:
    """Hyper-parameters of a PerAct-style Q-network (defaults = the paper config).

    Attributes:
      voxel_size: V, voxels per side of the grid.
      in_channels: channels of the voxel grid (10; see the module docstring for the layout).
      patch_size: side of the non-overlapping voxel patches (V / patch_size patches per side).
      stem_dim: width of the 1x1x1 stem and the patch embedding (64); tokens are `2 * stem_dim` wide
        (patch features | proprio features).
      low_dim: proprio numbers per arm (4).
      lang_dim: width of the text encoder's token embeddings (384 MiniLM, 512 CLIP).
      lang_len: number of language tokens (77).
      num_latents, latent_dim: Perceiver latent array (PerAct2 splits the latents in two halves).
      cross_heads, cross_head_dim: encoder/decoder cross-attention heads.
      self_heads, self_head_dim: latent self-attention heads.
      depth: latent self-attention layers (per arm in PerAct2).
      ff_mult: GEGLU feed-forward expansion.
      dropout: attention dropout of the encoder cross-attention and the latent self-attention.
      decoder_dropout: attention dropout of the decoder cross-attention (0 in the reference).
      dropout_on_attention_probs: True drops attention probabilities (the reference; materialises the
        attention matrix); False drops the attention output before its projection, which keeps the
        fused `jax.nn.dot_product_attention` path.
      final_dim: channels of the upsampled decoder features and the final 3x3x3 conv.
      head_hidden_dim: hidden width of the rotation/gripper/collision MLP (256 -> final_dim -> out).
      num_rotation_bins: bins per euler axis (72 = 5 degrees).
      spatial_softmax_temperature: temperature of the spatial-softmax head features (0.01).
      upsample: 'transpose' (transposed conv k=s=patch_size, the default and the fast path) or
        'trilinear' (the official code's conv k / trilinear x patch_size / conv k block).
      conv_padding: 'zeros' or 'replicate' (the official code) for the 3x3x3 convs.
      normalize_rgb: map voxel rgb (0..255) of occupied voxels to [-1, 1] inside the model.
      mask_lang_padding: mask padding language tokens out of the encoder cross-attention keys (the
        official code attends to all 77 CLIP tokens).
      attention_impl: `implementation` of `jax.nn.dot_product_attention`: None, 'xla' or 'cudnn'.
      dtype: compute dtype (float32 or bfloat16); params are always float32, logits float32.
    """
    voxel_size: int = 100
    in_channels: int = 10
    patch_size: int = 5
    stem_dim: int = 64
    low_dim: int = 4
    lang_dim: int = 384
    lang_len: int = 77
    num_latents: int = 2048
    latent_dim: int = 512
    cross_heads: int = 1
    cross_head_dim: int = 64
    self_heads: int = 8
    self_head_dim: int = 64
    depth: int = 6
    ff_mult: int = 4
    dropout: float = 0.1
    decoder_dropout: float = 0.0
    dropout_on_attention_probs: bool = False
    final_dim: int = 64
    head_hidden_dim: int = 256
    num_rotation_bins: int = 72
    spatial_softmax_temperature: float = 0.01
    upsample: str = "transpose"
    conv_padding: str = "zeros"
    normalize_rgb: bool = True
    mask_lang_padding: bool = True
    attention_impl: Optional[str] = None
    dtype: Any = jnp.float32

    def __post_init__(self):
        _validate(self)

    # ---- derived sizes -------------------------------------------------------------------------
    @property
    def patches_per_side(self) -> int:
        return self.voxel_size // self.patch_size

    @property
    def num_voxel_tokens(self) -> int:
        return self.patches_per_side ** 3

    @property
    def token_dim(self) -> int:
        """Width of the voxel tokens and of the Perceiver input sequence (128 in the paper)."""
        return self.stem_dim * (2 if self.low_dim > 0 else 1)

    @property
    def num_head_outputs(self) -> int:
        return 3 * self.num_rotation_bins + 2 + 2

    def replace(self, **changes) -> "PerActConfig":
        return dataclasses.replace(self, **changes)

    # ---- variants ------------------------------------------------------------------------------
    @classmethod
    def tiny(cls, **overrides) -> "PerActConfig":
        """CPU tests: V=16, 4^3 patches of 4, 8 latents x 32, depth 1."""
        base = dict(voxel_size=16, patch_size=4, stem_dim=8, num_latents=8, latent_dim=32,
                    cross_heads=1, cross_head_dim=16, self_heads=2, self_head_dim=16, depth=1,
                    ff_mult=2, final_dim=8, head_hidden_dim=32)
        return cls(**{**base, **overrides})

    @classmethod
    def small(cls, **overrides) -> "PerActConfig":
        """One GPU, minutes: V=48 (2 cm voxels), 12^3 patches of 4, 256 latents x 128, depth 2."""
        base = dict(voxel_size=48, patch_size=4, stem_dim=32, num_latents=256, latent_dim=128,
                    cross_heads=1, cross_head_dim=64, self_heads=4, self_head_dim=32, depth=2,
                    ff_mult=4, final_dim=32, head_hidden_dim=128)
        return cls(**{**base, **overrides})

    @classmethod
    def paper(cls, **overrides) -> "PerActConfig":
        """The PerAct / PerAct2 paper config (V=100, patch 5, 2048 x 512 latents, depth 6)."""
        return cls(**overrides)


def _positive_int(config: PerActConfig, name: str, minimum: int = 1) -> None:
    value = getattr(config, name)
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < minimum:
        raise ValueError(f"PerActConfig.{name} must be an int >= {minimum}, got {value!r}")


def _choice(config: PerActConfig, name: str, allowed) -> None:
    value = getattr(config, name)
    if value not in allowed:
        raise ValueError(f"PerActConfig.{name} must be one of {allowed}, got {value!r}")


def _validate(config: PerActConfig) -> None:
    """Raises ValueError naming the offending field and its allowed values."""
    for name in ("voxel_size", "in_channels", "patch_size", "stem_dim", "lang_dim", "lang_len",
                 "num_latents", "latent_dim", "cross_heads", "cross_head_dim", "self_heads",
                 "self_head_dim", "ff_mult", "final_dim", "head_hidden_dim", "num_rotation_bins"):
        _positive_int(config, name)
    _positive_int(config, "depth", minimum=0)
    _positive_int(config, "low_dim", minimum=0)
    if config.voxel_size % config.patch_size:
        raise ValueError(f"PerActConfig.voxel_size ({config.voxel_size}) must be divisible by "
                         f"PerActConfig.patch_size ({config.patch_size})")
    for name in ("dropout", "decoder_dropout"):
        value = getattr(config, name)
        if not 0.0 <= value < 1.0:
            raise ValueError(f"PerActConfig.{name} must be in [0, 1), got {value!r}")
    if not config.spatial_softmax_temperature > 0:
        raise ValueError("PerActConfig.spatial_softmax_temperature must be > 0, got "
                         f"{config.spatial_softmax_temperature!r}")
    _choice(config, "upsample", _UPSAMPLE)
    _choice(config, "conv_padding", _PADDING)
    _choice(config, "attention_impl", _ATTENTION_IMPL)
    dtype_name = _dtype_name(config.dtype)
    if dtype_name not in _DTYPES:
        raise ValueError(f"PerActConfig.dtype must be one of {tuple(_DTYPES)}, got {config.dtype!r}")
    if config.attention_impl == "cudnn" and dtype_name == "float32":
        raise ValueError("PerActConfig.attention_impl='cudnn' needs dtype bfloat16 or float16, "
                         "got float32")
    if config.normalize_rgb and config.in_channels != 10:
        raise ValueError("PerActConfig.normalize_rgb=True needs the 10-channel voxel layout "
                         f"(in_channels=10), got in_channels={config.in_channels}")


def _dtype_name(dtype) -> str:
    try:
        return jnp.dtype(dtype).name
    except TypeError:
        return repr(dtype)


def observation_spec(config: PerActConfig, batch_size: int, num_arms: int = 1) -> Observation:
    """`jax.ShapeDtypeStruct`s of an observation (for `jax.eval_shape`; no arrays are created)."""
    v = config.voxel_size
    return Observation(
        voxels=jax.ShapeDtypeStruct((batch_size, v, v, v, config.in_channels), jnp.float32),
        proprio=jax.ShapeDtypeStruct((batch_size, num_arms * config.low_dim), jnp.float32),
        lang_tokens=jax.ShapeDtypeStruct((batch_size, config.lang_len, config.lang_dim), jnp.float32),
        lang_mask=jax.ShapeDtypeStruct((batch_size, config.lang_len), jnp.bool_))


def example_observation(config: PerActConfig, batch_size: int, num_arms: int = 1,
                        rng: Optional[jax.Array] = None) -> Observation:
    """A random observation with the right shapes (small configs only: it allocates V^3 arrays)."""
    rng = jax.random.PRNGKey(0) if rng is None else rng
    k_occ, k_rgb, k_xyz, k_prop, k_lang = jax.random.split(rng, 5)
    v, b = config.voxel_size, batch_size
    occ = (jax.random.uniform(k_occ, (b, v, v, v, 1)) < 0.1).astype(jnp.float32)
    xyz = jax.random.uniform(k_xyz, (b, v, v, v, 3), minval=-0.5, maxval=1.5) * occ
    rgb = jax.random.uniform(k_rgb, (b, v, v, v, 3), maxval=255.0) * occ
    grid = jnp.stack(jnp.meshgrid(*[jnp.linspace(0.0, 1.0, v)] * 3, indexing="ij"), axis=-1)
    index = jnp.broadcast_to(grid, (b, v, v, v, 3))
    voxels = jnp.concatenate([xyz, rgb, index, occ], axis=-1)
    if config.in_channels != 10:
        voxels = jax.random.normal(k_xyz, (b, v, v, v, config.in_channels))
    lengths = jnp.arange(b) % config.lang_len + 1
    return Observation(
        voxels=voxels,
        proprio=jax.random.uniform(k_prop, (b, num_arms * config.low_dim), minval=-1.0),
        lang_tokens=jax.random.normal(k_lang, (b, config.lang_len, config.lang_dim)),
        lang_mask=jnp.arange(config.lang_len)[None, :] < lengths[:, None])
