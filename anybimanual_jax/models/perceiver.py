"""Perceiver IO blocks (Flax linen): pre-norm attention, GEGLU feed-forward, latent self-attention.

Follows the PerAct Perceiver (lucidrains-style): `Attention` = LayerNorm(query) [+ LayerNorm(context)]
-> q (no bias), kv (no bias) -> multi-head attention -> output projection (with bias) back to the query
width. Residuals are added by the caller (the decoder cross-attention of PerAct has none).

Attention runs through `jax.nn.dot_product_attention` (layout `[B, T, N, H]`), which computes logits and
the softmax in float32 and can dispatch to cuDNN flash attention on GPU (`implementation='cudnn'`).
Dropout: by default it is applied to the attention output before the projection (fused path); with
`dropout_on_probs=True` it is applied to the attention probabilities as in the reference, through an
explicit (materialising) softmax.
"""
from __future__ import annotations

from typing import Any, Optional

import flax.linen as nn
import jax
import jax.numpy as jnp

# torch.nn.Linear's default init (kaiming-uniform with a = sqrt(5)) = U(+-1/sqrt(fan_in)).
torch_linear_init = nn.initializers.variance_scaling(1.0 / 3.0, "fan_in", "uniform")
LAYER_NORM_EPS = 1e-5  # torch default
# cuDNN flash attention (as called by jax) rejects sequence lengths such as 8077: pad to a multiple.
CUDNN_SEQ_MULTIPLE = 64


def pack_valid_keys(k, v, mask):
    """Reorders keys/values so that the valid ones (mask True) come first, in order.

    Attention is invariant to the order of its keys, so masked attention equals attention over the
    packed keys with `key_value_seq_lengths = mask.sum(1)`, which cuDNN flash attention supports
    (it rejects a broadcast boolean mask). Returns (k, v, lengths [B] int32).
    """
    order = jnp.argsort(~mask, axis=1, stable=True)[:, :, None, None]
    lengths = mask.sum(axis=1).astype(jnp.int32)
    return jnp.take_along_axis(k, order, axis=1), jnp.take_along_axis(v, order, axis=1), lengths


def _pad_seq(x, multiple):
    pad = -x.shape[1] % multiple
    return jnp.pad(x, [(0, 0), (0, pad), (0, 0), (0, 0)]) if pad else x


def _attend_cudnn(q, k, v, mask, multiple=CUDNN_SEQ_MULTIPLE):
    """cuDNN flash attention: mask as key lengths (packed keys), sequences padded to `multiple`."""
    if mask is None:
        lengths = jnp.full((k.shape[0],), k.shape[1], jnp.int32)
    else:
        k, v, lengths = pack_valid_keys(k, v, mask)
    t = q.shape[1]
    out = jax.nn.dot_product_attention(
        _pad_seq(q, multiple), _pad_seq(k, multiple), _pad_seq(v, multiple),
        query_seq_lengths=jnp.full((q.shape[0],), t, jnp.int32), key_value_seq_lengths=lengths,
        implementation="cudnn")
    return out[:, :t]


def attend(q, k, v, mask=None, *, implementation=None, dropout_rate=0.0, dropout_rng=None,
           pack_keys=False):
    """Multi-head attention on `[B, T, N, H]` queries and `[B, S, N, H]` keys/values.

    Args:
      mask: optional bool key mask `[B, S]` (True = attend).
      implementation: passed to `jax.nn.dot_product_attention` (None, 'xla', 'cudnn').
      dropout_rate, dropout_rng: when both are set, dropout on the attention probabilities (explicit
        float32 softmax; the attention matrix is materialised).
      pack_keys: express `mask` as key lengths after `pack_valid_keys` (always done for 'cudnn').
    Returns:
      `[B, T, N, H]` in the dtype of `v`.
    """
    if dropout_rng is None or dropout_rate == 0.0:
        if implementation == "cudnn":
            return _attend_cudnn(q, k, v, mask)
        lengths = None
        if mask is not None and pack_keys:
            k, v, lengths = pack_valid_keys(k, v, mask)
            mask = None
        mask4 = None if mask is None else mask[:, None, None, :]
        return jax.nn.dot_product_attention(q, k, v, mask=mask4, key_value_seq_lengths=lengths,
                                            implementation=implementation)
    scale = q.shape[-1] ** -0.5
    logits = jnp.einsum("btnh,bsnh->bnts", q, k, preferred_element_type=jnp.float32) * scale
    if mask is not None:
        logits = jnp.where(mask[:, None, None, :], logits, jnp.finfo(jnp.float32).min)
    probs = jax.nn.softmax(logits, axis=-1)
    keep = jax.random.bernoulli(dropout_rng, 1.0 - dropout_rate, probs.shape)
    probs = jnp.where(keep, probs / (1.0 - dropout_rate), 0.0).astype(v.dtype)
    return jnp.einsum("bnts,bsnh->btnh", probs, v)


class Attention(nn.Module):
    """Pre-norm multi-head (cross- or self-) attention; output has the query width (or `out_dim`)."""
    heads: int
    head_dim: int
    out_dim: Optional[int] = None
    dropout_rate: float = 0.0
    dropout_on_probs: bool = False
    implementation: Optional[str] = None
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x, context=None, mask=None, deterministic: bool = True):
        """x: `[B, T, Dq]`; context: `[B, S, Dc]` or None (self-attention); mask: `[B, S]` bool."""
        dense = lambda features, name, bias=False: nn.Dense(
            features, use_bias=bias, dtype=self.dtype, kernel_init=torch_linear_init, name=name)
        x_n = nn.LayerNorm(epsilon=LAYER_NORM_EPS, dtype=self.dtype, name="norm")(x)
        if context is None:
            c_n = x_n
        else:
            c_n = nn.LayerNorm(epsilon=LAYER_NORM_EPS, dtype=self.dtype, name="norm_context")(context)
        inner = self.heads * self.head_dim
        q = dense(inner, "to_q")(x_n).reshape(*x.shape[:-1], self.heads, self.head_dim)
        k, v = jnp.split(dense(2 * inner, "to_kv")(c_n), 2, axis=-1)
        k = k.reshape(*c_n.shape[:-1], self.heads, self.head_dim)
        v = v.reshape(*c_n.shape[:-1], self.heads, self.head_dim)
        use_dropout = self.dropout_rate > 0.0 and not deterministic
        prob_rng = self.make_rng("dropout") if use_dropout and self.dropout_on_probs else None
        out = attend(q, k, v, mask, implementation=self.implementation,
                     dropout_rate=self.dropout_rate, dropout_rng=prob_rng)
        out = out.reshape(*x.shape[:-1], inner)
        if use_dropout and not self.dropout_on_probs:
            out = nn.Dropout(self.dropout_rate)(out, deterministic=False)
        return dense(self.out_dim or x.shape[-1], "to_out", bias=True)(out)


class FeedForward(nn.Module):
    """Pre-norm GEGLU feed-forward: LN -> Dense(2 * mult * D) -> a * gelu(b) -> Dense(D)."""
    mult: int = 4
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x):
        dim = x.shape[-1]
        h = nn.LayerNorm(epsilon=LAYER_NORM_EPS, dtype=self.dtype, name="norm")(x)
        h = nn.Dense(2 * self.mult * dim, dtype=self.dtype, kernel_init=torch_linear_init,
                     name="proj_in")(h)
        a, gates = jnp.split(h, 2, axis=-1)
        h = a * jax.nn.gelu(gates, approximate=False)
        return nn.Dense(dim, dtype=self.dtype, kernel_init=torch_linear_init, name="proj_out")(h)


class SelfAttentionLayer(nn.Module):
    """x + SelfAttention(x); x + FeedForward(x)."""
    heads: int
    head_dim: int
    ff_mult: int = 4
    dropout_rate: float = 0.0
    dropout_on_probs: bool = False
    implementation: Optional[str] = None
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x, deterministic: bool = True):
        x = x + Attention(self.heads, self.head_dim, dropout_rate=self.dropout_rate,
                          dropout_on_probs=self.dropout_on_probs,
                          implementation=self.implementation, dtype=self.dtype,
                          name="attn")(x, deterministic=deterministic)
        return x + FeedForward(self.ff_mult, dtype=self.dtype, name="ff")(x)


class LatentStack(nn.Module):
    """`depth` latent self-attention layers (named `layer_0 ...`)."""
    depth: int
    heads: int
    head_dim: int
    ff_mult: int = 4
    dropout_rate: float = 0.0
    dropout_on_probs: bool = False
    implementation: Optional[str] = None
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x, deterministic: bool = True):
        for i in range(self.depth):
            x = SelfAttentionLayer(self.heads, self.head_dim, self.ff_mult, self.dropout_rate,
                                   self.dropout_on_probs, self.implementation, self.dtype,
                                   name=f"layer_{i}")(x, deterministic)
        return x
