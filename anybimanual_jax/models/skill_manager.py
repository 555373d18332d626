"""AnyBimanual's skill manager: a bank of K skill primitives and, per arm, their weights (Flax linen).

The K = 18 skill primitives `z_k` are the text-encoder token embeddings `[K, L, D]` (L = 77 token
slots, D = the encoder width: 384 MiniLM, 512 CLIP) of the 18 unimanual task templates
(`language.SKILL_TEXTS`, in order), with their padding masks `[K, L]`: a `SkillBank`.
`skill_bank_from_cache` builds it from an `EmbeddingCache`; `random_skill_bank` makes one for tests.

Per arm (`SkillManager.__call__`, paper sizes):
  arm voxel tokens [B, 8000, 128] (masked by the visual aligner) -> average-pool by 16 along the
  token axis -> 500 tokens -> Dense 128->d = `embed_voxel`; projected instruction tokens [B, 77, 128]
  -> Dense 128->d = `embed_lang`; sequence [language (77); voxel (500)] -> LayerNorm `embed_ln`
  -> embedding dropout -> `depth` GPT-2 blocks (causal, pre-LN, `heads` heads, MLP 4d with tanh-GELU,
  residual dropout) -> final LayerNorm `ln_f` -> mean over the (valid) positions -> Dense d->K
  `predict_logits` -> weights w [B, K]:
    weights='softmax' (the official code): w = softmax(logits), on the simplex;
    weights='sparse': w = relu(logits) (bias initialised to 1/K), non-negative and unnormalised, the
      sparse-coding reading of the paper (its L1 term then drives weights to exactly zero; on the
      simplex ||w||_1 = 1 is a constant and the L1 term has no gradient).
  Compensation (the paper's epsilon; the official code has none): eps [B, L, D] =
  Dense d->D `compensation` (zero-initialised) of the language positions' hidden states plus the
  pooled hidden state (the language positions alone are arm-independent under the causal mask),
  restricted to the bank's valid token slots.
  Skill representation: z_hat = sum_k w_k z_k + eps  [B, L, D], float32, with the token mask
  `bank.mask.any(0)` (the union of the primitives' masks). The wrapper projects it with the
  backbone's language projection (D -> 128), as the official code does.

The official transformer is Hugging Face GPT-2 as modified by Decision Transformer (no position
embeddings); we keep that (order is only visible through the causal mask), with GPT-2's init
(normal 0.02, residual projections 0.02 / sqrt(2 depth)) and torch-default init for the three
Linear layers around it. Deviations: attention dropout is not applied (embedding and residual dropout
are); language padding is masked out of the keys and the mean-pool when `mask_padding`; the voxel
tokens are pooled before `embed_voxel` (identical: an affine map commutes with averaging; a last
partial window, if N is not a multiple of `pool`, is averaged over its own length).

Losses (float32; batch-averaged, whereas the official code sums over the batch):
  `paper_skill_loss`   = sum_arms ||w||_1 + lambda_eps * sum_arms ||eps||_{2,1}
  `official_skill_loss` = sum_arms (||s||_1 + 1e-4 ||s||_F + 0.01 ||s||_{2,1}) on the projected skill
                          tokens s [B, L, 128] (valid token slots only).
`||x||_{2,1}` = sum over token slots of the L2 norm over channels (a zero-safe norm: gradient 0 at 0).
"""
from __future__ import annotations

from typing import NamedTuple, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from anybimanual_jax import language
from anybimanual_jax.models import perceiver

GPT2_INIT_STD = 0.02
GPT2_LN_EPS = 1e-5
OFFICIAL_L1_FROBENIUS = 1e-4   # l1_norm(x) = sum|x| + 1e-4 ||x||_F in the official code
OFFICIAL_L21_WEIGHT = 0.01     # L_skill = l1 + 0.01 * l21 in the official code
_WEIGHTS = ("softmax", "sparse")


class SkillBank(NamedTuple):
    """The skill primitives: token embeddings of the K task templates and their padding masks."""
    tokens: jax.Array  # [K, L, D] float32 (0 at padding)
    mask: jax.Array    # [K, L] bool, True for real tokens


class SkillOutput(NamedTuple):
    """One arm's skill manager output (float32)."""
    weights: jax.Array       # [B, K] weights over the primitives
    logits: jax.Array        # [B, K] pre-activation of the weights
    compensation: jax.Array  # [B, L, D] epsilon (zeros when compensation is off)
    tokens: jax.Array        # [B, L, D] skill representation sum_k w_k z_k + eps
    mask: jax.Array          # [B, L] bool, valid token slots of the skill representation


def skill_bank_from_cache(cache, texts: Sequence[str] = language.SKILL_TEXTS) -> SkillBank:
    """The bank of `texts` (default: the 18 unimanual templates, in order) from a
    `language.EmbeddingCache` (raises `language.MissingTextError` naming texts it lacks)."""
    tokens, mask, _ = cache.lookup(list(texts))
    return SkillBank(jnp.asarray(tokens, jnp.float32), jnp.asarray(mask, bool))


def random_skill_bank(rng, num_skills: int = language.NUM_SKILLS, length: int = language.MAX_LEN,
                      width: int = 384) -> SkillBank:
    """A random bank for tests: normal tokens, valid lengths 2..length, zeros at padding."""
    k_tok, k_len = jax.random.split(rng)
    lengths = jax.random.randint(k_len, (num_skills,), 2, length + 1)
    mask = jnp.arange(length)[None, :] < lengths[:, None]
    tokens = jax.random.normal(k_tok, (num_skills, length, width)) * mask[..., None]
    return SkillBank(tokens.astype(jnp.float32), mask)


def check_bank(bank: SkillBank, num_skills: int, length: int, width: int) -> None:
    """Raises ValueError naming the field if the bank does not have shape [K, L, D] / [K, L]."""
    want = (num_skills, length, width)
    if tuple(bank.tokens.shape) != want:
        raise ValueError(f"skill bank tokens have shape {tuple(bank.tokens.shape)}, expected "
                         f"{want} (AnyBimanualConfig.num_skills, PerActConfig.lang_len, "
                         "PerActConfig.lang_dim)")
    if tuple(bank.mask.shape) != want[:2]:
        raise ValueError(f"skill bank mask has shape {tuple(bank.mask.shape)}, expected {want[:2]}")


def pool_tokens(x, pool: int):
    """Average-pools [B, N, C] by `pool` along the tokens -> [B, ceil(N / pool), C] (a last partial
    window is averaged over its own length)."""
    b, n, c = x.shape
    m = -(-n // pool)
    pad = m * pool - n
    xs = jnp.pad(x, [(0, 0), (0, pad), (0, 0)]).reshape(b, m, pool, c).sum(axis=2)
    counts = np.full((m,), pool, np.float32)
    counts[-1] = pool - pad
    return xs / jnp.asarray(counts, xs.dtype)[None, :, None]


def safe_norm(x, axis=-1):
    """L2 norm with a zero gradient (not NaN) where x == 0."""
    sq = jnp.sum(jnp.square(x), axis=axis)
    positive = sq > 0
    return jnp.where(positive, jnp.sqrt(jnp.where(positive, sq, 1.0)), 0.0)


def l21_norm(x, mask=None):
    """[B, L, C] -> [B]: sum over token slots (valid ones if `mask` [B, L]) of the L2 norm over C."""
    norms = safe_norm(x.astype(jnp.float32), axis=-1)
    if mask is not None:
        norms = norms * mask
    return norms.sum(axis=-1)


def weight_entropy(weights):
    """Decomposability entropy (nats) of skill weights [..., K]: H(w / sum w); 0 for all-zero w.

    log K means an even mix of all primitives, 0 a single primitive."""
    w = weights.astype(jnp.float32)
    total = w.sum(axis=-1, keepdims=True)
    p = w / jnp.where(total > 0, total, 1.0)
    return jax.scipy.special.entr(p).sum(axis=-1)


def paper_skill_loss(right: SkillOutput, left: SkillOutput, lambda_eps: float):
    """||w_r||_1 + ||w_l||_1 + lambda_eps (||eps_r||_{2,1} + ||eps_l||_{2,1}), batch mean.

    Returns (loss, terms) with terms 'skill_l1' and 'skill_l21' (unweighted, summed over arms)."""
    l1 = sum(jnp.abs(o.weights).sum(axis=-1).mean() for o in (right, left))
    l21 = sum(l21_norm(o.compensation, o.mask).mean() for o in (right, left))
    return l1 + lambda_eps * l21, {"skill_l1": l1, "skill_l21": l21}


def official_skill_loss(right_tokens, left_tokens, right_mask, left_mask):
    """The official regulariser on the projected skill tokens s [B, L, C] of both arms, batch mean:
    sum_arms (sum|s| + 1e-4 ||s||_F + 0.01 ||s||_{2,1}) over the valid token slots `mask` [B, L].

    Returns (loss, terms) with terms 'skill_l1' (incl. the Frobenius part) and 'skill_l21'."""
    l1 = l21 = 0.0
    for s, m in ((right_tokens, right_mask), (left_tokens, left_mask)):
        s = s.astype(jnp.float32) * m[..., None]
        frob = safe_norm(s.reshape(s.shape[0], -1), axis=-1)
        l1 = l1 + (jnp.abs(s).sum(axis=(1, 2)) + OFFICIAL_L1_FROBENIUS * frob).mean()
        l21 = l21 + l21_norm(s, m).mean()
    return l1 + OFFICIAL_L21_WEIGHT * l21, {"skill_l1": l1, "skill_l21": l21}


# ---------------------------------------------------------------------------------------------------
# The causal transformer
# ---------------------------------------------------------------------------------------------------
class CausalBlock(nn.Module):
    """GPT-2 block: x + Dropout(proj(CausalAttn(LN(x)))); x + Dropout(MLP(LN(x)))."""
    heads: int
    depth: int  # number of blocks of the stack (scales the residual projections' init)
    dropout: float = 0.1
    dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, x, key_mask=None, deterministic: bool = True):
        b, s, d = x.shape
        dh = d // self.heads
        init = nn.initializers.normal(GPT2_INIT_STD)
        proj_init = nn.initializers.normal(GPT2_INIT_STD / np.sqrt(2 * self.depth))
        dense = lambda f, name, k_init=init: nn.Dense(f, dtype=self.dtype, kernel_init=k_init,
                                                      name=name)
        ln = lambda name: nn.LayerNorm(epsilon=GPT2_LN_EPS, dtype=self.dtype, name=name)
        drop = lambda y: nn.Dropout(self.dropout)(y, deterministic=deterministic)

        h = ln("ln_1")(x)
        q, k, v = jnp.split(dense(3 * d, "c_attn")(h), 3, axis=-1)
        split = lambda t: t.reshape(b, s, self.heads, dh)
        mask = None if key_mask is None else key_mask[:, None, None, :]
        att = jax.nn.dot_product_attention(split(q), split(k), split(v), mask=mask, is_causal=True)
        x = x + drop(dense(d, "c_proj", proj_init)(att.reshape(b, s, d)))
        h = jax.nn.gelu(dense(4 * d, "c_fc")(ln("ln_2")(x)), approximate=True)
        return x + drop(dense(d, "mlp_proj", proj_init)(h))


class SkillManager(nn.Module):
    """One arm's skill weights, compensation and skill representation.

    Attributes:
      num_skills: K.
      width, depth, heads: the causal transformer (128, 12, 4 in the official code).
      pool: voxel tokens are average-pooled by this factor (16).
      weights: 'softmax' or 'sparse' (see the module docstring).
      compensation: predict the per-arm epsilon.
      dropout: embedding and residual dropout of the transformer (GPT-2's 0.1).
      mask_padding: mask language padding out of the attention keys and the mean-pool.
      dtype: compute dtype of the transformer (logits, weights and outputs are float32).
    """
    num_skills: int = 18
    width: int = 128
    depth: int = 12
    heads: int = 4
    pool: int = 16
    weights: str = "softmax"
    compensation: bool = True
    dropout: float = 0.1
    mask_padding: bool = True
    dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, voxel_tokens, lang_tokens, lang_mask, primitives, primitive_mask,
                 deterministic: bool = True) -> SkillOutput:
        """voxel_tokens [B, N, C]; lang_tokens [B, L, C'] (projected instruction); lang_mask [B, L];
        primitives [K, L', D] float32; primitive_mask [K, L'] bool."""
        if self.weights not in _WEIGHTS:
            raise ValueError(f"SkillManager.weights must be one of {_WEIGHTS}, got {self.weights!r}")
        dt, d = self.dtype, self.width
        linear = lambda f, name, **kw: nn.Dense(f, dtype=dt, kernel_init=perceiver.torch_linear_init,
                                                name=name, **kw)
        vox = linear(d, "embed_voxel")(pool_tokens(voxel_tokens.astype(dt), self.pool))
        lang = linear(d, "embed_lang")(lang_tokens.astype(dt))
        x = jnp.concatenate([lang, vox], axis=1)
        x = nn.LayerNorm(epsilon=perceiver.LAYER_NORM_EPS, dtype=dt, name="embed_ln")(x)
        x = nn.Dropout(self.dropout)(x, deterministic=deterministic)
        b, num_lang = lang.shape[:2]
        valid = None
        if self.mask_padding:
            valid = jnp.concatenate([lang_mask.astype(bool),
                                     jnp.ones((b, vox.shape[1]), bool)], axis=1)
        for i in range(self.depth):
            x = CausalBlock(self.heads, self.depth, self.dropout, dt, name=f"layer_{i}")(
                x, valid, deterministic)
        x = nn.LayerNorm(epsilon=GPT2_LN_EPS, dtype=dt, name="ln_f")(x).astype(jnp.float32)
        if valid is None:
            pooled = x.mean(axis=1)
        else:
            pooled = (x * valid[..., None]).sum(axis=1) / valid.sum(axis=1, keepdims=True)

        k = self.num_skills
        bias_init = (nn.initializers.constant(1.0 / k) if self.weights == "sparse"
                     else nn.initializers.zeros)
        logits = nn.Dense(k, kernel_init=perceiver.torch_linear_init, bias_init=bias_init,
                          name="predict_logits")(pooled)
        w = jax.nn.softmax(logits, axis=-1) if self.weights == "softmax" else jax.nn.relu(logits)

        primitives = primitives.astype(jnp.float32)
        slots = primitive_mask.astype(bool).any(axis=0)                    # [L']
        z = jnp.einsum("bk,kld->bld", w, primitives)
        if self.compensation:
            if primitives.shape[1] != num_lang:
                raise ValueError(f"compensation needs bank length {primitives.shape[1]} == "
                                 f"instruction length {num_lang}")
            h = x[:, :num_lang] + pooled[:, None, :]
            eps = nn.Dense(primitives.shape[-1], kernel_init=nn.initializers.zeros,
                           name="compensation")(h) * slots[None, :, None]
        else:
            eps = jnp.zeros_like(z)
        mask = jnp.broadcast_to(slots[None, :], (b, slots.shape[0]))
        return SkillOutput(w, logits, eps, z + eps, mask)
