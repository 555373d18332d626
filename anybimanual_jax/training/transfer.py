"""Transfer a unimanual PerAct checkpoint into AnyBimanual, and freezing of the loaded weights.

Works on params pytrees (nested dicts of arrays), so it does not depend on the checkpoint format:
`params = load_unimanual(peract_params, template, cfg)` where `template` is an initialised
AnyBimanual `params` (its new modules keep their initialisation).

Mapping (target <- source, paths relative to the PerAct params):
  backbone 'peract':  right_arm/* <- *,  left_arm/* <- *  (every PerAct parameter, twice)
  backbone 'peract2': backbone/{encoder, lang_proj, pos_encoding, upsampler} <- same;
                      backbone/latents <- perceiver/latents;
                      backbone/{right,left}_cross_attn <- perceiver/cross_attn;
                      backbone/{right,left}_latents/{cross_ff, layers} <- perceiver/{cross_ff, layers};
                      backbone/{right,left}_decoder_attn <- decoder_attn;
                      backbone/{right,left}_heads <- heads;  backbone/joint: new
  skill_manager*, visual_aligner, skill_primitives: new (kept from the template).
Where AnyBimanual is wider than PerAct, the source is expanded (D = token width 128, W = 2D):
  pos_encoding [L + N, D] -> [2L + N, D]: the language rows serve both the skill and the
      instruction rows (with a skill manager);
  'input' weights of the W-wide sequence (cross-attention to_kv kernel, decoder to_q kernel, the
      upsampler's first kernel, and with the 'peract2' backbone the proprio kernel [low_dim] ->
      [2 low_dim]): duplicated along the input axis (`expand='duplicate'`, the official code) or
      zero-padded (`expand='zero'`: the new inputs start with no effect);
  LayerNorm scale/bias over the W-wide sequence and the decoder's output projection (kernel columns,
      bias) [D] -> [W]: always duplicated (the two halves of the decoded grid start equal);
  heads/dense0 kernel: its rows for the decoded grid's pooled features (spatial softmax 3 per
      channel + max-pool 1 per channel) are mapped per channel (channel c + D <- channel c, or zero
      rows with expand='zero'). The official code instead appends the first 512 rows again, which
      does not line up with the features; ours does.
Every other parameter is copied and must have the same shape. Errors (ValueError) name the first
mismatching parameter (e.g. a checkpoint of another voxel size or width) with both shapes, a
missing source parameter, or a source parameter that nothing uses.

PerAct2 ("PerAct2 + pretraining", the paper's Table 1): pass the PerAct2's `PerActConfig` as `cfg`
(and PerAct2 params as `template`). The mapping is the 'peract2' backbone's, one level up, with the
shared encoder cross-attention: cross_attn <- perceiver/cross_attn (both arms' latents start from the
one PerAct cross-attention); {right,left}_latents, decoders, heads, encoder, lang_proj,
pos_encoding, upsampler, latents as above; joint: new; the proprio kernel [low_dim] -> [2 low_dim]
is the only expanded parameter (`expand` as above: 'duplicate' makes the shared encoder see the sum
of the two arms' proprio features at first, 'zero' only the right arm's).

Freezing: `transfer_labels(template, cfg)` labels every leaf 'copied', 'expanded' or 'new';
`trainable_mask(template, cfg, freeze)` is True for trainable leaves (freeze='none' | 'loaded':
copied and expanded leaves frozen, as the official code freezes every parameter whose name is in the
checkpoint | 'copied': only unchanged copies frozen, the expanded ones train);
`freeze_optimizer(tx, template, cfg, freeze)` wraps an optax optimizer with `optax.multi_transform`
so frozen leaves get zero updates (and no optimizer state, no weight decay); with template=None the
labels are computed from the params the optimizer is initialised with.
"""
from __future__ import annotations

from typing import Optional

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import traverse_util

from anybimanual_jax.models import anybimanual
from anybimanual_jax.models import config as config_lib
from anybimanual_jax.models import peract

_EXPAND = ("duplicate", "zero")
_FREEZE = ("none", "loaded", "copied")
ARM_NAMES = config_lib.ARM_NAMES


def _as_target(template, cfg):
    """(template, AnyBimanualConfig, unwrap): a PerAct2 target (cfg a PerActConfig) becomes the
    'peract2' backbone of an AnyBimanual without modules, its params under 'backbone'."""
    if isinstance(cfg, config_lib.PerActConfig):
        wrapped = None if template is None else {"backbone": template}
        ab = anybimanual.AnyBimanualConfig(peract=cfg, backbone="peract2", use_skill_manager=False,
                                           use_visual_aligner=False)
        return wrapped, ab, lambda tree: tree["backbone"]
    if not isinstance(cfg, anybimanual.AnyBimanualConfig):
        raise TypeError(f"cfg must be an AnyBimanualConfig or a PerActConfig (PerAct2), got {type(cfg)}")
    return template, cfg, lambda tree: tree


def unimanual_template(cfg):
    """Parameter shapes of the unimanual PerAct that `cfg` transfers from (eval_shape)."""
    pc = _as_target(None, cfg)[1].peract
    return peract.abstract_params(peract.PerAct(pc), config_lib.observation_spec(pc, 1, num_arms=1))


def _join(path) -> str:
    return "/".join(str(p) for p in path)


def _source_path(target: tuple, cfg) -> Optional[tuple]:
    """The PerAct param path that initialises `target`, or None (a new parameter)."""
    if cfg.backbone == "peract":
        return target[1:] if target[0] in ("right_arm", "left_arm") else None
    if target[0] != "backbone":
        return None
    head, rest = target[1], target[2:]
    if head in ("encoder", "lang_proj", "pos_encoding", "upsampler"):
        return target[1:]
    if head == "latents":
        return ("perceiver", "latents")
    if head in ("right_cross_attn", "left_cross_attn", "cross_attn"):   # (cross_attn: PerAct2)
        return ("perceiver", "cross_attn") + rest
    if head in ("right_latents", "left_latents"):
        return ("perceiver",) + rest
    if head in ("right_decoder_attn", "left_decoder_attn"):
        return ("decoder_attn",) + rest
    if head in ("right_heads", "left_heads"):
        return ("heads",) + rest
    return None  # joint


def _rule(source: tuple) -> Optional[tuple]:
    """(kind, axis) of the expansion of a PerAct param whose AnyBimanual copy is larger."""
    s = source
    if s == ("pos_encoding",):
        return ("positions", 0)
    if s[:3] == ("perceiver", "cross_attn", "norm_context") or s[:2] == ("decoder_attn", "norm"):
        return ("duplicate", 0)
    if s in (("perceiver", "cross_attn", "to_kv", "kernel"), ("decoder_attn", "to_q", "kernel"),
             ("encoder", "proprio", "kernel")):
        return ("input", 0)
    if s == ("decoder_attn", "to_out", "kernel"):
        return ("duplicate", 1)
    if s == ("decoder_attn", "to_out", "bias"):
        return ("duplicate", 0)
    if s in (("upsampler", "up", "kernel"), ("upsampler", "up_conv0", "conv", "kernel")):
        return ("input", 3)
    if s == ("heads", "dense0", "kernel"):
        return ("dense0", 0)
    return None


def _expected_source_shape(kind: str, axis: int, target_shape: tuple, cfg) -> Optional[tuple]:
    shape = list(target_shape)
    if kind == "positions":
        shape[0] -= cfg.lang_len - cfg.peract.lang_len
    elif kind == "dense0":
        shape[0] -= 4 * (cfg.input_width - cfg.peract.token_dim)
    else:
        if shape[axis] % 2:
            return None
        shape[axis] //= 2
    return tuple(shape)


def _dense0_rows(cfg, expand: str) -> np.ndarray:
    """Source row per target row of heads/dense0 (-1 = a zero row)."""
    pc = cfg.peract
    s, d, w, f = pc.stem_dim, pc.token_dim, cfg.input_width, pc.final_dim
    channel = np.arange(w)
    src_channel = np.where(channel < d, channel, channel - d if expand == "duplicate" else -1)
    ss = np.stack([np.where(src_channel >= 0, 3 * src_channel + a, -1) for a in range(3)], axis=1)
    grid_ss = np.where(ss >= 0, 4 * s + ss, -1).reshape(-1)
    grid_max = np.where(src_channel >= 0, 4 * s + 3 * d + src_channel, -1)
    head = np.arange(4 * s)
    tail = 4 * s + 4 * d + np.arange(4 * f)
    return np.concatenate([head, grid_ss, grid_max, tail])


def _expand(x, kind: str, axis: int, cfg, expand: str):
    if kind == "positions":
        lang = x[:cfg.peract.lang_len]
        reps = cfg.lang_len // cfg.peract.lang_len
        return jnp.concatenate([lang] * reps + [x[cfg.peract.lang_len:]], axis=0)
    if kind == "dense0":
        rows = _dense0_rows(cfg, expand)
        taken = jnp.take(x, jnp.asarray(np.maximum(rows, 0)), axis=0)
        return jnp.where(jnp.asarray(rows >= 0)[:, None], taken, 0).astype(x.dtype)
    second = x if (kind == "duplicate" or expand == "duplicate") else jnp.zeros_like(x)
    return jnp.concatenate([x, second], axis=axis)


def plan(source, template, cfg):
    """Checks `source` (PerAct params) against `template` (AnyBimanual params; arrays or
    ShapeDtypeStructs) and returns {target path: (source path or None, kind)} with kind in
    'copy', 'new', 'positions', 'duplicate', 'input', 'dense0' (and its axis: (path, kind, axis)).
    Raises ValueError naming the first problem. (A PerAct2 target: paths under 'backbone'.)"""
    template, cfg, _ = _as_target(template, cfg)
    src = traverse_util.flatten_dict(dict(source))
    tgt = traverse_util.flatten_dict(dict(template))
    out, used = {}, set()
    for path, leaf in tgt.items():
        s_path = _source_path(path, cfg)
        if s_path is None:
            out[path] = (None, "new", 0)
            continue
        if s_path not in src:
            raise ValueError(f"unimanual checkpoint has no parameter {_join(s_path)} "
                             f"(needed for {_join(path)} {tuple(leaf.shape)}); is it a PerAct "
                             "checkpoint of this config?")
        used.add(s_path)
        s_shape, t_shape = tuple(src[s_path].shape), tuple(leaf.shape)
        if s_shape == t_shape:
            out[path] = (s_path, "copy", 0)
            continue
        rule = _rule(s_path)
        expected = None if rule is None else _expected_source_shape(*rule, t_shape, cfg)
        if expected != s_shape:
            want = f"expected {expected}" if expected else "no expansion rule for it"
            raise ValueError(f"unimanual checkpoint parameter {_join(s_path)} has shape {s_shape}, "
                             f"but {_join(path)} has shape {t_shape} ({want}); the checkpoint's "
                             "PerActConfig (voxel size, widths, lang_dim, ...) differs from "
                             "AnyBimanualConfig.peract")
        out[path] = (s_path,) + rule
    unused = [p for p in src if p not in used]
    if unused:
        raise ValueError(f"unimanual checkpoint parameter {_join(unused[0])} is not used by the "
                         f"AnyBimanual template ({len(unused)} unused); is it a unimanual PerAct "
                         "checkpoint?")
    return out


def load_unimanual(peract_params, template, cfg, expand: str = "duplicate"):
    """AnyBimanual params: `template` with every backbone parameter loaded from `peract_params`
    (expanded where wider, see the module docstring). `expand`: 'duplicate' or 'zero'."""
    if expand not in _EXPAND:
        raise ValueError(f"expand must be one of {_EXPAND}, got {expand!r}")
    template, cfg, unwrap = _as_target(template, cfg)
    mapping = plan(peract_params, template, cfg)
    src = traverse_util.flatten_dict(dict(peract_params))
    tgt = traverse_util.flatten_dict(dict(template))
    loaded = {}
    for path, (s_path, kind, axis) in mapping.items():
        if kind == "new":
            loaded[path] = tgt[path]
        elif kind == "copy":
            loaded[path] = jnp.asarray(src[s_path], tgt[path].dtype)
        else:
            x = _expand(jnp.asarray(src[s_path], tgt[path].dtype), kind, axis, cfg, expand)
            assert x.shape == tuple(tgt[path].shape), (path, x.shape, tgt[path].shape)
            loaded[path] = x
    return unwrap(traverse_util.unflatten_dict(loaded))


def transfer_labels(template, cfg):
    """Pytree like `template` of 'copied' | 'expanded' | 'new' (needs only shapes)."""
    wrapped, ab, unwrap = _as_target(template, cfg)
    mapping = plan(unimanual_template(ab), wrapped, ab)
    names = {"new": "new", "copy": "copied"}
    flat = {p: names.get(kind, "expanded") for p, (_, kind, _) in mapping.items()}
    return unwrap(traverse_util.unflatten_dict(flat))


def trainable_mask(template, cfg, freeze: str = "loaded"):
    """Pytree of bools like `template`: True = trained. freeze: 'none', 'loaded' (copied and
    expanded leaves frozen; the official code's choice) or 'copied' (only unchanged copies)."""
    if freeze not in _FREEZE:
        raise ValueError(f"freeze must be one of {_FREEZE}, got {freeze!r}")
    frozen = {"none": (), "loaded": ("copied", "expanded"), "copied": ("copied",)}[freeze]
    return jax.tree_util.tree_map(lambda label: label not in frozen, transfer_labels(template, cfg))


def freeze_optimizer(tx: optax.GradientTransformation, template, cfg, freeze: str = "loaded"):
    """`tx` on the trainable leaves, zero updates (no state) on the frozen ones. template=None: the
    labels come from the params passed to `init` (shapes only)."""
    def labels(params):
        return jax.tree_util.tree_map(lambda t: "train" if t else "freeze",
                                      trainable_mask(params, cfg, freeze))
    if freeze not in _FREEZE:
        raise ValueError(f"freeze must be one of {_FREEZE}, got {freeze!r}")
    return optax.multi_transform({"train": tx, "freeze": optax.set_to_zero()},
                                 labels if template is None else labels(template))
