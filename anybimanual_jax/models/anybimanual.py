"""AnyBimanual: a unimanual PerAct policy transferred to two arms with a skill manager and a visual
aligner (Flax linen). `AnyBimanual(cfg).apply(variables, obs, ...) -> (QOutputs [2, B, ...], aux)`.

Per arm a (0 = right, 1 = left), paper sizes (T = token width 128, N = 8000 voxel tokens, L = 77):
  voxel tokens  t_a [B, N, T]     the backbone's voxel encoding (stem, patchify, proprio of arm a)
  instruction   l_a [B, L, T]     the backbone's language projection of the instruction tokens
  visual aligner (`use_visual_aligner`): masks m_a [B, N, T]; masked tokens t_a * m_a
  skill manager (`use_skill_manager`): weights w_a [B, K] over the skill bank from (t_a * m_a, l_a);
      skill tokens s_a = language projection of (sum_k w_ak z_k + eps_a) [B, L, T]
  language part  [s_a ; l_a]                    (2L = 154 tokens; only l_a without a skill manager)
  Perceiver input [B, 2L + N, 2T]: channels = [ ([s_a; l_a; t_a * m_a] + positional encoding)
                                               | [s_a; l_a; t_a] ]      (the official layout)
      without an aligner: [s_a; l_a; t_a] + positions, T wide (the plain PerAct input)
  -> that arm's Perceiver, decoder and heads -> QOutputs of arm a (the same outputs as PerAct2, so
     `training.losses.bimanual_losses`, the training loop and evaluation are shared).
Backbones (`backbone`):
  'peract'  two copies of the unimanual PerAct (`right_arm`, `left_arm`), each with its own encoder
            (proprio of its arm, `low_dim`), language projection, Perceiver, decoder and heads.
  'peract2' the official code's layout: one PerAct2-style network (`backbone`) with a shared encoder
            (both arms' proprio), language projection and positional encoding; per-arm encoder
            cross-attention (the arms' contexts differ), cross-FF and self-attention stacks; a joint
            self-attention layer; per-arm decoders and heads; a shared upsampler.
The skill manager and the visual aligner are shared by the two arms (as the official code; the
aligner has a head per arm; `shared_skill_manager=False` gives each arm its own skill manager).

Ablations (the paper's Table 2 rows; `ablation_configs` makes all four): 'baseline' (no modules:
two PerActs fine-tuned on the plain input), 'skill_manager', 'visual_aligner', 'full'. A row
without a module feeds the backbone exactly the input that module would have replaced, so the
backbone's shapes shrink to PerAct's (no 154-token language part / no 256-wide tokens).

Variables: `{'params': ..., 'constants': {'skill_tokens', 'skill_mask'}}`. The skill bank (`SkillBank`,
[K, L, D] + mask) must be passed at init (`skill_bank=`). With primitives='fixed' the tokens live in the
'constants' collection: not trained and out of reach of weight decay (an optimizer over 'params' never
sees them); a `skill_bank` passed at apply time replaces them. With primitives='learnable' they are
the param `skill_primitives` initialised from the bank (only the mask stays a constant; an
apply-time `skill_bank` then supplies only the mask).

aux (all float32):
  'skill_loss'   L_skill, unweighted ('paper' or 'official' form, `skill_loss`); 0 without a skill
                 manager
  'voxel_loss'   L_voxel, unweighted by lambda_voxel but including the official inner 1e-2 when
                 voxel_loss_scaling='official'; 0 without an aligner
  'aux_loss'     lambda_skill * skill_loss + voxel_loss_weight * voxel_loss: the term the training
                 loss adds to the behaviour-cloning loss (`auxiliary_loss` computes it the same way)
  'skill_l1', 'skill_l21'  the two parts of skill_loss (unweighted)
  'skill_weights' [2, B, K] per-arm weights per keyframe (zeros without a skill manager)
  'entropy'      [2, B] decomposability entropy of the weights (nats; log K = even mix)
  'compensation_norm' [2, B] ||eps||_{2,1}
  'mask_stats'   {'mean', 'std', 'active': [2], 'cosine': []} (all-ones masks without an aligner)
"""
from __future__ import annotations

import dataclasses
from typing import Optional

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from anybimanual_jax.models import config as config_lib
from anybimanual_jax.models import peract
from anybimanual_jax.models import peract2
from anybimanual_jax.models import skill_manager as skill_lib
from anybimanual_jax.models import visual_aligner as aligner_lib

PerActConfig = config_lib.PerActConfig
Observation = config_lib.Observation
QOutputs = config_lib.QOutputs
SkillBank = skill_lib.SkillBank
ARM_NAMES = config_lib.ARM_NAMES

_BACKBONES = ("peract", "peract2")
_PRIMITIVES = ("fixed", "learnable")
_WEIGHTS = ("softmax", "sparse")
_SKILL_LOSSES = ("paper", "official")
_VOXEL_SCALINGS = ("paper", "official")
_VOXEL_INPUTS = ("masks", "masked_tokens")
DEFAULT_LAMBDA_VOXEL = {"paper": 1e-3, "official": 1e-2}
ABLATIONS = {  # Table 2 rows: (use_skill_manager, use_visual_aligner)
    "baseline": (False, False),
    "skill_manager": (True, False),
    "visual_aligner": (False, True),
    "full": (True, True),
}
# The official code's switches (apply to a size variant: AnyBimanualConfig.paper(**OFFICIAL)).
OFFICIAL = dict(backbone="peract2", primitives="fixed", weights="softmax", compensation=False,
                skill_loss="official", voxel_loss_scaling="official",
                voxel_loss_input="masked_tokens")


@dataclasses.dataclass(frozen=True)
class AnyBimanualConfig:
    """Hyper-parameters of AnyBimanual (defaults: paper sizes, see `tiny`/`small`/`paper`).

    Attributes:
      peract: the backbone's `PerActConfig` (that of the unimanual checkpoint to transfer).
      backbone: 'peract' (two PerAct copies) or 'peract2' (the official PerAct2-style layout).
      num_skills: K, skill primitives in the bank (18).
      skill_depth, skill_heads, skill_width: the skill manager's causal transformer (12, 4, 128).
      skill_dropout: its embedding/residual dropout (GPT-2's 0.1).
      pool: average-pooling factor of the voxel tokens fed to the skill manager (16).
      shared_skill_manager: one skill manager for both arms (the official code) or one per arm.
      primitives: 'fixed' (the official code; a constant) or 'learnable' (a param from the bank).
      compensation: the paper's per-arm compensation epsilon (the official code has none).
      weights: 'softmax' (the official code) or 'sparse' (relu, for the L1 term; skill_manager.py).
      skill_loss: 'paper' (||w||_1 + lambda_eps ||eps||_{2,1}) or 'official' (L1 + 0.01 L2,1 of the
        projected skill tokens).
      lambda_skill: weight of L_skill in the total loss (1e-4).
      lambda_eps: weight of the compensation's L2,1 norm inside the 'paper' L_skill.
      lambda_voxel: weight of L_voxel; None = 1e-3 with the paper scaling, 1e-2 with the official one
        (whose L_voxel already includes a factor 1e-2).
      voxel_loss_scaling: 'paper' or 'official' (the inner 1e-2).
      voxel_loss_input: 'masks' (the paper) or 'masked_tokens' (the official code).
      aligner_hidden: channels of the visual aligner's trunk (None = 2 * token width).
      use_skill_manager, use_visual_aligner: the ablation switches (`ABLATIONS`).
    """
    peract: PerActConfig = dataclasses.field(default_factory=PerActConfig.paper)
    backbone: str = "peract"
    num_skills: int = 18
    skill_depth: int = 12
    skill_heads: int = 4
    skill_width: int = 128
    skill_dropout: float = 0.1
    pool: int = 16
    shared_skill_manager: bool = True
    primitives: str = "fixed"
    compensation: bool = True
    weights: str = "softmax"
    skill_loss: str = "official"
    lambda_skill: float = 1e-4
    lambda_eps: float = 1e-2
    lambda_voxel: Optional[float] = None
    voxel_loss_scaling: str = "paper"
    voxel_loss_input: str = "masks"
    aligner_hidden: Optional[int] = None
    use_skill_manager: bool = True
    use_visual_aligner: bool = True

    def __post_init__(self):
        _validate(self)

    # ---- derived ---------------------------------------------------------------------------------
    @property
    def voxel_loss_weight(self) -> float:
        """lambda_voxel as resolved (the multiplier of aux['voxel_loss'] in the total loss)."""
        if self.lambda_voxel is not None:
            return float(self.lambda_voxel)
        return DEFAULT_LAMBDA_VOXEL[self.voxel_loss_scaling]

    @property
    def voxel_loss_scale(self) -> float:
        """The factor inside L_voxel (1e-2 for the official scaling)."""
        return aligner_lib.OFFICIAL_VOXEL_SCALE if self.voxel_loss_scaling == "official" else 1.0

    @property
    def lang_len(self) -> int:
        """Language tokens of each arm's Perceiver input (skill + instruction, or instruction)."""
        return self.peract.lang_len * (2 if self.use_skill_manager else 1)

    @property
    def input_width(self) -> int:
        """Width of each arm's Perceiver input (masked | unmasked tokens, or the tokens)."""
        return self.peract.token_dim * (2 if self.use_visual_aligner else 1)

    @property
    def ablation(self) -> str:
        key = (self.use_skill_manager, self.use_visual_aligner)
        return next(name for name, value in ABLATIONS.items() if value == key)

    def replace(self, **changes) -> "AnyBimanualConfig":
        return dataclasses.replace(self, **changes)

    def with_ablation(self, name: str) -> "AnyBimanualConfig":
        if name not in ABLATIONS:
            raise ValueError(f"ablation must be one of {tuple(ABLATIONS)}, got {name!r}")
        sm, va = ABLATIONS[name]
        return self.replace(use_skill_manager=sm, use_visual_aligner=va)

    # ---- variants --------------------------------------------------------------------------------
    @classmethod
    def tiny(cls, **overrides) -> "AnyBimanualConfig":
        """CPU tests: PerActConfig.tiny() backbone, skill transformer depth 1, 2 heads, width 16."""
        base = dict(peract=PerActConfig.tiny(), skill_depth=1, skill_heads=2, skill_width=16)
        return cls(**{**base, **overrides})

    @classmethod
    def small(cls, **overrides) -> "AnyBimanualConfig":
        """One GPU, minutes: PerActConfig.small() backbone, skill transformer depth 4 x 4 heads x 64."""
        base = dict(peract=PerActConfig.small(), skill_depth=4, skill_heads=4, skill_width=64)
        return cls(**{**base, **overrides})

    @classmethod
    def paper(cls, **overrides) -> "AnyBimanualConfig":
        """Paper sizes: PerActConfig.paper() backbone, skill transformer depth 12 x 4 heads x 128."""
        return cls(**overrides)


def ablation_configs(base: AnyBimanualConfig) -> dict:
    """The four Table 2 rows of `base`: {'baseline', 'skill_manager', 'visual_aligner', 'full'}."""
    return {name: base.with_ablation(name) for name in ABLATIONS}


def _validate(c: AnyBimanualConfig) -> None:
    """Raises ValueError naming the offending field and its allowed values."""
    if not isinstance(c.peract, PerActConfig):
        raise ValueError(f"AnyBimanualConfig.peract must be a PerActConfig, got {type(c.peract)}")
    for name, allowed in (("backbone", _BACKBONES), ("primitives", _PRIMITIVES),
                          ("weights", _WEIGHTS), ("skill_loss", _SKILL_LOSSES),
                          ("voxel_loss_scaling", _VOXEL_SCALINGS),
                          ("voxel_loss_input", _VOXEL_INPUTS)):
        if getattr(c, name) not in allowed:
            raise ValueError(f"AnyBimanualConfig.{name} must be one of {allowed}, "
                             f"got {getattr(c, name)!r}")
    for name in ("num_skills", "skill_depth", "skill_heads", "skill_width", "pool"):
        value = getattr(c, name)
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
            raise ValueError(f"AnyBimanualConfig.{name} must be an int >= 1, got {value!r}")
    if c.skill_width % c.skill_heads:
        raise ValueError(f"AnyBimanualConfig.skill_width ({c.skill_width}) must be divisible by "
                         f"AnyBimanualConfig.skill_heads ({c.skill_heads})")
    if c.aligner_hidden is not None and (isinstance(c.aligner_hidden, bool) or
                                         not isinstance(c.aligner_hidden, (int, np.integer))
                                         or c.aligner_hidden < 1):
        raise ValueError("AnyBimanualConfig.aligner_hidden must be None or an int >= 1, "
                         f"got {c.aligner_hidden!r}")
    if not 0.0 <= c.skill_dropout < 1.0:
        raise ValueError(f"AnyBimanualConfig.skill_dropout must be in [0, 1), got {c.skill_dropout!r}")
    for name in ("lambda_skill", "lambda_eps", "lambda_voxel"):
        value = getattr(c, name)
        if value is not None and not (isinstance(value, (int, float)) and value >= 0):
            raise ValueError(f"AnyBimanualConfig.{name} must be a float >= 0"
                             f"{' or None' if name == 'lambda_voxel' else ''}, got {value!r}")
    for name in ("shared_skill_manager", "compensation", "use_skill_manager", "use_visual_aligner"):
        if not isinstance(getattr(c, name), (bool, np.bool_)):
            raise ValueError(f"AnyBimanualConfig.{name} must be a bool, got {getattr(c, name)!r}")
    if c.backbone == "peract2":
        peract2.check_bimanual_config(c.peract)


def auxiliary_loss(aux: dict, config: AnyBimanualConfig):
    """lambda_skill * aux['skill_loss'] + voxel_loss_weight * aux['voxel_loss'] (= aux['aux_loss'])."""
    return config.lambda_skill * aux["skill_loss"] + config.voxel_loss_weight * aux["voxel_loss"]


# ---------------------------------------------------------------------------------------------------
# The official (PerAct2-style) backbone
# ---------------------------------------------------------------------------------------------------
class BimanualBackbone(nn.Module):
    """PerAct2 with per-arm encoder cross-attention, as AnyBimanual's official network.

    Param names follow `peract2.PerAct2` (its `cross_attn` becomes `right_cross_attn` and
    `left_cross_attn`). `lang_len` sets the positional encoding's language rows.
    """
    config: PerActConfig
    lang_len: int

    def setup(self):
        c = self.config
        peract2.check_bimanual_config(c)
        self.encoder = peract.VoxelEncoder(c)
        self.lang_proj = peract.language_projection(c)
        self.pos_encoding = peract.positional_encoding(self, c, self.lang_len)
        self.latents = self.param("latents", nn.initializers.normal(1.0),
                                  (c.num_latents, c.latent_dim))
        self.right_cross_attn = peract.cross_attention(c)
        self.left_cross_attn = peract.cross_attention(c)
        self.right_latents = peract2.ArmLatents(c)
        self.left_latents = peract2.ArmLatents(c)
        self.joint = peract.self_attention_layer(c)
        self.right_decoder_attn = peract.cross_attention(c, dropout=c.decoder_dropout)
        self.left_decoder_attn = peract.cross_attention(c, dropout=c.decoder_dropout)
        self.upsampler = peract.VoxelUpsampler(c)
        self.right_heads = peract.ActionHeads(c)
        self.left_heads = peract.ActionHeads(c)

    def encode_voxels(self, voxels, proprio) -> peract.VoxelEncoding:
        """proprio: [B, 2 * low_dim] (right | left)."""
        return self.encoder(voxels, proprio)

    def embed_language(self, tokens):
        return self.lang_proj(tokens.astype(self.config.dtype))

    def add_positions(self, seq):
        return seq + self.pos_encoding.astype(seq.dtype)

    def perceive(self, seq_right, seq_left, mask_right=None, mask_left=None,
                 deterministic: bool = True):
        """Per-arm sequences -> (right, left) latents [B, num_latents / 2, latent_dim] each."""
        b = seq_right.shape[0]
        x = jnp.broadcast_to(self.latents.astype(self.config.dtype), (b,) + self.latents.shape)
        right, left = jnp.split(x, 2, axis=1)
        right = right + self.right_cross_attn(right, seq_right, mask_right, deterministic)
        left = left + self.left_cross_attn(left, seq_left, mask_left, deterministic)
        right = self.right_latents(right, deterministic)
        left = self.left_latents(left, deterministic)
        x = self.joint(jnp.concatenate([right, left], axis=1), deterministic)
        return tuple(jnp.split(x, 2, axis=1))

    def decode(self, arm: int, seq, latents, encoding: peract.VoxelEncoding, num_lang: int,
               deterministic: bool = True) -> QOutputs:
        name = ARM_NAMES[arm]
        decoded = getattr(self, f"{name}_decoder_attn")(seq[:, num_lang:], latents,
                                                        deterministic=deterministic)
        return peract.predict_arm(decoded, encoding, self.upsampler,
                                  getattr(self, f"{name}_heads"), self.config)


# ---------------------------------------------------------------------------------------------------
# AnyBimanual
# ---------------------------------------------------------------------------------------------------
class AnyBimanual(nn.Module):
    """`apply({'params': p, 'constants': c}, obs, skill_bank=None, deterministic=True,
    rngs={'dropout': k}) -> (QOutputs [2, B, ...] (0 = right), aux)`; see the module docstring.

    `obs.proprio` is `[B, 2 * low_dim]` (right | left); `obs.lang_tokens` / `lang_mask` are the
    instruction's token embeddings. Init: `init(key, obs, bank)`. `skill_bank` is the second
    positional argument (as PerActLF's `leader_action`), so a caller that applies with
    `{'params': p}` only can pass the bank as an input instead of the 'constants' collection.
    """
    config: AnyBimanualConfig

    @nn.compact
    def __call__(self, obs: Observation, skill_bank: Optional[SkillBank] = None,
                 deterministic: bool = True):
        c, pc = self.config, self.config.peract
        low, lang_len = pc.low_dim, self.config.lang_len
        if c.backbone == "peract":
            nets = (peract.PerAct(pc, lang_len=lang_len, name="right_arm"),
                    peract.PerAct(pc, lang_len=lang_len, name="left_arm"))
            encs = [net.encode_voxels(obs.voxels, obs.proprio[:, i * low:(i + 1) * low])
                    for i, net in enumerate(nets)]
            instr = [net.embed_language(obs.lang_tokens) for net in nets]
            embed = [net.embed_language for net in nets]
            add_positions = [net.add_positions for net in nets]
        else:
            net = BimanualBackbone(pc, lang_len, name="backbone")
            enc = net.encode_voxels(obs.voxels, obs.proprio[:, :2 * low])
            lang = net.embed_language(obs.lang_tokens)
            encs, instr = [enc, enc], [lang, lang]
            embed, add_positions = [net.embed_language] * 2, [net.add_positions] * 2
        tokens = [e.tokens for e in encs]

        # ---- visual aligner ------------------------------------------------------------------------
        aux = {}
        if c.use_visual_aligner:
            masks = aligner_lib.VisualAligner(c.aligner_hidden, pc.dtype, name="visual_aligner")(
                tokens[0], tokens[1])
            masked = [t * m.astype(t.dtype) for t, m in zip(tokens, masks)]
            kl_inputs = masks if c.voxel_loss_input == "masks" else masked
            aux["voxel_loss"] = aligner_lib.symmetric_kl_loss(*kl_inputs, scale=c.voxel_loss_scale)
            aux["mask_stats"] = aligner_lib.mask_statistics(*masks)
        else:
            masked = tokens
            aux["voxel_loss"] = jnp.zeros((), jnp.float32)
            aux["mask_stats"] = aligner_lib.identity_mask_statistics()

        # ---- skill manager -------------------------------------------------------------------------
        b = obs.voxels.shape[0]
        lang_parts = [[x] for x in instr]
        lang_masks = [[obs.lang_mask.astype(bool)] for _ in range(2)]
        if c.use_skill_manager:
            primitives, primitive_mask = self._skill_bank(skill_bank)
            make = lambda name: skill_lib.SkillManager(
                c.num_skills, c.skill_width, c.skill_depth, c.skill_heads, c.pool, c.weights,
                c.compensation, c.skill_dropout, pc.mask_lang_padding, pc.dtype, name=name)
            if c.shared_skill_manager:
                # Both arms through the one manager as a batch of 2B (every op of it is per sample):
                # half the kernels of two calls, which at small batches is most of its time.
                both = make("skill_manager")(
                    jnp.concatenate(masked, axis=0), jnp.concatenate(instr, axis=0),
                    jnp.concatenate([obs.lang_mask] * 2, axis=0), primitives, primitive_mask,
                    deterministic)
                outs = [jax.tree_util.tree_map(lambda x: x[:b], both),
                        jax.tree_util.tree_map(lambda x: x[b:], both)]
            else:
                outs = [make(f"{arm}_skill_manager")(masked[i], instr[i], obs.lang_mask, primitives,
                                                     primitive_mask, deterministic)
                        for i, arm in enumerate(ARM_NAMES)]
            projected = [embed[i](o.tokens) for i, o in enumerate(outs)]
            for i in range(2):
                lang_parts[i].insert(0, projected[i])
                lang_masks[i].insert(0, outs[i].mask)
            if c.skill_loss == "paper":
                loss, terms = skill_lib.paper_skill_loss(outs[0], outs[1], c.lambda_eps)
            else:
                loss, terms = skill_lib.official_skill_loss(projected[0], projected[1],
                                                            outs[0].mask, outs[1].mask)
            aux.update(skill_loss=loss, **terms)
            aux["skill_weights"] = jnp.stack([o.weights for o in outs])
            aux["compensation_norm"] = jnp.stack([skill_lib.l21_norm(o.compensation, o.mask)
                                                  for o in outs])
        else:
            zero = jnp.zeros((), jnp.float32)
            aux.update(skill_loss=zero, skill_l1=zero, skill_l21=zero)
            aux["skill_weights"] = jnp.zeros((2, b, c.num_skills), jnp.float32)
            aux["compensation_norm"] = jnp.zeros((2, b), jnp.float32)
        aux["entropy"] = skill_lib.weight_entropy(aux["skill_weights"])
        aux["aux_loss"] = auxiliary_loss(aux, c)

        # ---- per-arm Perceiver input ---------------------------------------------------------------
        seqs, seq_masks, num_lang = [], [], None
        for i in range(2):
            lang = jnp.concatenate(lang_parts[i], axis=1)
            num_lang = lang.shape[1]
            seq = add_positions[i](jnp.concatenate([lang, masked[i]], axis=1))
            if c.use_visual_aligner:
                seq = jnp.concatenate([seq, jnp.concatenate([lang, tokens[i]], axis=1)], axis=-1)
            seqs.append(seq)
            seq_masks.append(peract.sequence_mask(jnp.concatenate(lang_masks[i], axis=1),
                                                  tokens[i].shape[1], pc))

        if c.backbone == "peract":
            outputs = [net.decode(seqs[i], net.perceive(seqs[i], seq_masks[i], deterministic),
                                  encs[i], num_lang, deterministic)
                       for i, net in enumerate(nets)]
        else:
            latents = net.perceive(seqs[0], seqs[1], seq_masks[0], seq_masks[1], deterministic)
            outputs = [net.decode(i, seqs[i], latents[i], encs[i], num_lang, deterministic)
                       for i in range(2)]
        return peract.stack_arms(*outputs), aux

    def _skill_bank(self, skill_bank: Optional[SkillBank]):
        """(primitives [K, L, D] float32, mask [K, L] bool) from the variables or `skill_bank`."""
        c, pc = self.config, self.config.peract
        if skill_bank is not None:
            skill_lib.check_bank(skill_bank, c.num_skills, pc.lang_len, pc.lang_dim)
        init = self.is_initializing()
        have_constants = self.has_variable("constants", "skill_mask")
        if skill_bank is None and not have_constants:
            raise ValueError("AnyBimanual needs the skill bank: pass skill_bank=SkillBank(...) to "
                             "init (skill_manager.skill_bank_from_cache) and the 'constants' "
                             "collection of the init's variables to apply")
        if skill_bank is not None and not init:
            mask = jnp.asarray(skill_bank.mask, bool)
            if c.primitives == "fixed":
                return jnp.asarray(skill_bank.tokens, jnp.float32), mask
        else:
            mask = self.variable("constants", "skill_mask",
                                 lambda: jnp.asarray(skill_bank.mask, bool)).value
        if c.primitives == "fixed":
            tokens = self.variable("constants", "skill_tokens",
                                   lambda: jnp.asarray(skill_bank.tokens, jnp.float32)).value
        else:
            if skill_bank is None and not self.has_variable("params", "skill_primitives"):
                raise ValueError("AnyBimanual: params lack 'skill_primitives' "
                                 "(primitives='learnable'); init with skill_bank=...")
            # (flax evaluates the init fn abstractly at apply time too, to check the shape)
            shape = (c.num_skills, pc.lang_len, pc.lang_dim)
            tokens = self.param("skill_primitives", lambda _: (
                jnp.zeros(shape, jnp.float32) if skill_bank is None
                else jnp.asarray(skill_bank.tokens, jnp.float32)))
        return tokens, mask


def example_inputs(config: AnyBimanualConfig, batch_size: int, rng=None):
    """(Observation with both arms' proprio, random SkillBank) for tests (small configs only)."""
    rng = jax.random.PRNGKey(0) if rng is None else rng
    k_obs, k_bank = jax.random.split(rng)
    pc = config.peract
    obs = config_lib.example_observation(pc, batch_size, num_arms=2, rng=k_obs)
    bank = skill_lib.random_skill_bank(k_bank, config.num_skills, pc.lang_len, pc.lang_dim)
    return obs, bank


def abstract_variables(config: AnyBimanualConfig, batch_size: int = 1):
    """Variable shapes ({'params', 'constants'}) via `jax.eval_shape` (no arrays are allocated)."""
    pc = config.peract
    obs = config_lib.observation_spec(pc, batch_size, num_arms=2)
    bank = SkillBank(jax.ShapeDtypeStruct((config.num_skills, pc.lang_len, pc.lang_dim), jnp.float32),
                     jax.ShapeDtypeStruct((config.num_skills, pc.lang_len), jnp.bool_))
    model = AnyBimanual(config)
    return jax.eval_shape(lambda o, s: model.init(jax.random.PRNGKey(0), o, s), obs, bank)
