"""Behaviour-cloning training of the PerAct-style policies: config schema, TrainState, model kinds, the
jitted multi-step update, `train(...)`, evaluation on the buffer, checkpoints (orbax) and resume.

One update (`train_step`, all inside one jitted call that runs `train.updates_per_call` updates with
`lax.scan`, the state donated):
  rng = fold_in(base key, step) -> (sample, augment, dropout) keys; task ids uniformly, then keyframes
  (`data.sample_indices`); gather, depth -> points, SE(3) augmentation, voxelisation, targets
  (`data.make_batch`); forward with dropout; loss = sum over arms of the per-head cross-entropies
  (weighted by `loss.*`) + the kind's extra terms (e.g. AnyBimanual's `loss.skill * L_skill +
  loss.voxel * L_voxel`); gradients; optional global-norm clipping; LAMB (constant learning rate,
  decoupled weight decay); params stay float32 whatever `model.dtype` (bf16 = mixed precision).

Multi-device: a 1-D `jax.sharding.Mesh` ('data') over the local devices; the buffer, params and
optimizer state are replicated, the batch is sharded along its batch axis and XLA inserts the gradient
all-reduce, so N devices compute the same update as one device for the same global batch.

Outputs in `out_dir`: `config.json` (the `ExperimentConfig`), `checkpoints/<step>/` (orbax, atomic,
the last `train.keep_checkpoints` kept), `metrics.jsonl` (one JSON record per log step: the step, wall
time, throughput and the means of every metric since the previous record). A run finding checkpoints in
`out_dir` resumes from the latest one and, for the same config and data, ends with the same parameters
as an uninterrupted run. A non-finite loss stops training with a `FloatingPointError` naming the step and
the first non-finite loss term, before anything of that state is saved.

Model kinds (`MODEL_KINDS`, `register_model_kind`): how to build a module from the config, which
inputs/targets it takes from a `Batch` and how to read its output (`ModelKind`). Built in: 'peract'
(unimanual: trains the arm `config.arm`, seeing that arm's proprio and targets), 'peract2',
'peract_lf' (the follower gets the ground-truth leader action) and 'anybimanual' (the model config
from `model` + `anybimanual` + the loss weights, `anybimanual_config`; its skill bank comes from the
buffer, `skill_texts(config)`, through `Batch.skill_bank`; L_skill and L_voxel are the extra terms
'skill' / 'voxel', logged unweighted as 'skill_loss' / 'voxel_loss' beside 'skill_entropy',
'aux_loss' and, with the aligner, 'mask_mean' / 'mask_cosine').

Transfer (`init_from`, kinds TRANSFER_KINDS = 'anybimanual' and 'peract2'): a run that starts with
`config.init_from` = a unimanual PerAct run directory loads its latest checkpoint and maps it onto the
model (`transferred_params`, training/transfer.py; checked before compiling), writes the per-parameter
report `transfer.json`, and freezes per `transfer.freeze` (the kind's optimizer hook). A kind whose apply returns
`(QOutputs, aux)` maps aux scalars to extra loss terms by name; each name must be a field of
`LossConfig` (its weight), e.g. AnyBimanual: `outputs=lambda raw, cfg: (raw[0], {'skill':
raw[1]['skill_loss'], 'voxel': raw[1]['voxel_loss']})`.
"""
from __future__ import annotations

import dataclasses
import json
import math
import os
import time
import typing
from typing import Any, Callable, Mapping, NamedTuple, Optional, Sequence

import chex
import flax.linen as nn
import flax.struct
import jax
import jax.numpy as jnp
import numpy as np
import optax
import orbax.checkpoint as ocp
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

from anybimanual_jax import fileio
from anybimanual_jax import language
from anybimanual_jax.models import anybimanual as anybimanual_lib
from anybimanual_jax.models import config as config_lib
from anybimanual_jax.models import peract
from anybimanual_jax.models import peract2
from anybimanual_jax.training import augment as augment_lib
from anybimanual_jax.training import data as data_lib
from anybimanual_jax.training import losses
from anybimanual_jax.training import transfer as transfer_lib

PerActConfig = config_lib.PerActConfig
AugmentConfig = augment_lib.AugmentConfig
DataConfig = data_lib.DataConfig
Batch = data_lib.Batch
DemoBuffer = data_lib.DemoBuffer

CONFIG_FILE = "config.json"
TRANSFER_FILE = "transfer.json"
METRICS_FILE = "metrics.jsonl"
CHECKPOINT_DIR = "checkpoints"
RNG_IMPLS = ("threefry2x32", "rbg", "unsafe_rbg")
VARIANTS = ("tiny", "small", "paper")
HEADS = ("translation", "rotation", "gripper", "collision")
# Fields that may change when a run is resumed (they do not change the computation of a step).
# (init_from: the initial parameters only matter when a run starts.)
RESUMABLE_FIELDS = ("train.num_steps", "train.log_every", "train.checkpoint_every",
                    "train.keep_checkpoints", "init_from")
# Model fields that only choose how a model executes, not its parameters (ignored by load_checkpoint).
EXECUTION_FIELDS = ("model.dtype", "model.attention_impl")
# Model fields that only act in training (dropout); a transfer source may differ in them.
TRAINING_ONLY_FIELDS = ("model.dropout", "model.decoder_dropout", "model.dropout_on_attention_probs")
# Kinds whose parameters `--init-from` can initialise from a unimanual PerAct run (transfer.py).
TRANSFER_KINDS = ("anybimanual", "peract2")


# ---------------------------------------------------------------------------------------------------
# Config schema
# ---------------------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class OptimConfig:
    """LAMB with a constant learning rate.

    Attributes:
      learning_rate: constant learning rate (5e-4, PerAct).
      weight_decay: LAMB's decoupled weight decay (1e-6).
      grad_clip: clip gradients to this global norm before LAMB; 0 = no clipping.
      frozen: parameter path prefixes ('/'-joined module path, e.g. 'leader/' or 'encoder/stem')
        whose parameters are not updated (e.g. transferred weights); each must match a parameter.
    """
    learning_rate: float = 5e-4
    weight_decay: float = 1e-6
    grad_clip: float = 0.0
    frozen: tuple[str, ...] = ()


@dataclasses.dataclass(frozen=True)
class LossConfig:
    """Weights of the loss terms: the four per-arm heads, then the extra terms kinds may return.

    Attributes:
      translation, rotation, gripper, collision: cross-entropy weights of each head (per arm).
      skill: lambda_skill of AnyBimanual's L_skill (1e-4, official code).
      voxel: lambda_voxel of AnyBimanual's L_voxel (1e-2 official code; 1e-3 in the paper).
    """
    translation: float = 1.0
    rotation: float = 1.0
    gripper: float = 1.0
    collision: float = 1.0
    skill: float = 1e-4
    voxel: float = 1e-2


@dataclasses.dataclass(frozen=True)
class AnyBimanualOptions:
    """AnyBimanual's switches and sizes (kind 'anybimanual' only; ignored by the other kinds).

    The fields of `models.anybimanual.AnyBimanualConfig` except `peract` (= the experiment's `model`)
    and the two loss weights (= `loss.skill`, `loss.voxel`): `anybimanual_config(config)` builds the
    model config from the three. See AnyBimanualConfig for the meaning of each field; the ablation rows
    are `use_skill_manager` x `use_visual_aligner`, the official code's variant is
    `anybimanual.OFFICIAL` (backbone='peract2', fixed primitives, no compensation, official losses).
    `num_skills` (K) <= 18: the skill bank is the first K templates of `language.SKILL_TEXTS`.
    """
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
    lambda_eps: float = 1e-2
    voxel_loss_scaling: str = "paper"
    voxel_loss_input: str = "masks"
    aligner_hidden: Optional[int] = None
    use_skill_manager: bool = True
    use_visual_aligner: bool = True


# AnyBimanualConfig fields that the experiment config holds elsewhere (model, loss.skill, loss.voxel).
_ANYBIMANUAL_ELSEWHERE = ("peract", "lambda_skill", "lambda_voxel")


@dataclasses.dataclass(frozen=True)
class TransferConfig:
    """How `init_from` (a unimanual PerAct run) initialises a kind of TRANSFER_KINDS (transfer.py).

    Attributes:
      expand: 'duplicate' (the official code: widened input weights repeat the unimanual ones) or
        'zero' (the new inputs start with no effect).
      freeze: 'none' (train everything), 'loaded' (the copied and the expanded parameters get no
        updates, as the official code) or 'copied' (only the unchanged copies are frozen). Needs
        `init_from`.
    """
    expand: str = "duplicate"
    freeze: str = "none"


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Loop settings.

    Attributes:
      batch_size: global batch (split over the devices; must be divisible by their number).
      num_steps: total updates (a multiple of updates_per_call).
      updates_per_call: updates per jitted call (`lax.scan`); Python only logs and checkpoints between.
      log_every: steps per metrics record (JSONL + stdout).
      checkpoint_every: steps per checkpoint (a multiple of updates_per_call); the last step is saved too.
      keep_checkpoints: how many checkpoints to keep (the newest).
      seed: seed of the parameter init and of the step keys (fold_in(key, step)).
      rng_impl: PRNG implementation: 'threefry2x32' (default; identical numbers on any number of
        devices), 'rbg' or 'unsafe_rbg' (faster to compile and run).
      num_devices: local devices to train on; 0 = all.
    """
    batch_size: int = 4
    num_steps: int = 100_000
    updates_per_call: int = 10
    log_every: int = 100
    checkpoint_every: int = 5000
    keep_checkpoints: int = 3
    seed: int = 0
    rng_impl: str = "threefry2x32"
    num_devices: int = 0


@dataclasses.dataclass(frozen=True)
class ExperimentConfig:
    """Everything a training run depends on (`experiments/configs/*.py` build these).

    Attributes:
      kind: the model kind, a key of MODEL_KINDS ('peract', 'peract2', 'peract_lf', 'anybimanual').
      variant: the size variant it was made from ('tiny', 'small', 'paper'; informational).
      arm: the arm a unimanual kind ('peract') is trained on: 'right' or 'left'.
      model: the Q-network config (`model.dtype` bfloat16 = mixed precision; params stay float32);
        for 'anybimanual' the backbone's (= the unimanual checkpoint's) config.
      anybimanual: AnyBimanual's modules and switches (kind 'anybimanual'; `AnyBimanualOptions`).
      init_from: a unimanual PerAct run directory whose parameters initialise the model when a run
        starts (kinds TRANSFER_KINDS; '' = the seed's initialisation); see `transfer`.
      data, augment, optim, loss, train, transfer: see DataConfig, AugmentConfig, OptimConfig,
        LossConfig, TrainConfig, TransferConfig.
    """
    kind: str = "peract2"
    variant: str = "paper"
    arm: str = "right"
    model: PerActConfig = dataclasses.field(default_factory=PerActConfig)
    anybimanual: AnyBimanualOptions = dataclasses.field(default_factory=AnyBimanualOptions)
    init_from: str = ""
    data: DataConfig = dataclasses.field(default_factory=DataConfig)
    augment: AugmentConfig = dataclasses.field(default_factory=AugmentConfig)
    optim: OptimConfig = dataclasses.field(default_factory=OptimConfig)
    loss: LossConfig = dataclasses.field(default_factory=LossConfig)
    train: TrainConfig = dataclasses.field(default_factory=TrainConfig)
    transfer: TransferConfig = dataclasses.field(default_factory=TransferConfig)

    def __post_init__(self):
        validate(self)

    def replace(self, **changes) -> "ExperimentConfig":
        return dataclasses.replace(self, **changes)


def _int_field(name: str, value, minimum: int) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < minimum:
        raise ValueError(f"{name} must be an int >= {minimum}, got {value!r}")


def _float_field(name: str, value, minimum: float = 0.0, strict: bool = False) -> None:
    ok = isinstance(value, (int, float, np.floating)) and not isinstance(value, bool) \
        and math.isfinite(value) and (value > minimum if strict else value >= minimum)
    if not ok:
        raise ValueError(f"{name} must be a finite number {'>' if strict else '>='} {minimum}, "
                         f"got {value!r}")


def validate(config: ExperimentConfig) -> None:
    """Raises ValueError naming the first bad field and its allowed values (sub-configs validate
    themselves when constructed)."""
    if config.kind not in MODEL_KINDS:
        raise ValueError(f"kind must be one of {tuple(MODEL_KINDS)}, got {config.kind!r}")
    if config.variant not in VARIANTS:
        raise ValueError(f"variant must be one of {VARIANTS}, got {config.variant!r}")
    if config.arm not in config_lib.ARM_NAMES:
        raise ValueError(f"arm must be one of {config_lib.ARM_NAMES}, got {config.arm!r}")
    for name, cls in (("model", PerActConfig), ("anybimanual", AnyBimanualOptions),
                      ("data", DataConfig), ("augment", AugmentConfig), ("optim", OptimConfig),
                      ("loss", LossConfig), ("train", TrainConfig), ("transfer", TransferConfig)):
        if not isinstance(getattr(config, name), cls):
            raise ValueError(f"{name} must be a {cls.__name__}, got {type(getattr(config, name))}")
    if config.kind == "peract2" and config.model.num_latents % 2:
        raise ValueError("model.num_latents must be even for kind 'peract2' (the latents are split "
                         f"into right/left halves), got {config.model.num_latents}")
    if 360 % config.model.num_rotation_bins:
        raise ValueError("model.num_rotation_bins must divide 360 (bins of whole degrees), got "
                         f"{config.model.num_rotation_bins}")
    o, t = config.optim, config.train
    _float_field("optim.learning_rate", o.learning_rate, strict=True)
    _float_field("optim.weight_decay", o.weight_decay)
    _float_field("optim.grad_clip", o.grad_clip)
    for name in HEADS + ("skill", "voxel"):
        _float_field(f"loss.{name}", getattr(config.loss, name))
    for name in ("batch_size", "num_steps", "updates_per_call", "log_every", "checkpoint_every",
                 "keep_checkpoints"):
        _int_field(f"train.{name}", getattr(t, name), 1)
    _int_field("train.seed", t.seed, 0)
    _int_field("train.num_devices", t.num_devices, 0)
    if t.rng_impl not in RNG_IMPLS:
        raise ValueError(f"train.rng_impl must be one of {RNG_IMPLS}, got {t.rng_impl!r}")
    for name in ("num_steps", "checkpoint_every"):
        if getattr(t, name) % t.updates_per_call:
            raise ValueError(f"train.{name} ({getattr(t, name)}) must be a multiple of "
                             f"train.updates_per_call ({t.updates_per_call})")
    if config.kind == "anybimanual":
        anybimanual_config(config)          # validates the options against the backbone
        if config.anybimanual.num_skills > language.NUM_SKILLS:
            raise ValueError(f"anybimanual.num_skills must be <= {language.NUM_SKILLS} (the skill bank "
                             f"is the first K unimanual task templates), got {config.anybimanual.num_skills}")
    _validate_transfer(config)


def _validate_transfer(config: ExperimentConfig) -> None:
    tr = config.transfer
    if tr.expand not in transfer_lib._EXPAND:
        raise ValueError(f"transfer.expand must be one of {transfer_lib._EXPAND}, got {tr.expand!r}")
    if tr.freeze not in transfer_lib._FREEZE:
        raise ValueError(f"transfer.freeze must be one of {transfer_lib._FREEZE}, got {tr.freeze!r}")
    if not isinstance(config.init_from, str):
        raise ValueError(f"init_from must be a run directory (a string), got {config.init_from!r}")
    if config.init_from and config.kind not in TRANSFER_KINDS:
        raise ValueError(f"init_from (--init-from) initialises kinds {TRANSFER_KINDS} from a unimanual "
                         f"PerAct run; kind {config.kind!r} cannot use it")
    if tr.freeze != "none" and not config.init_from:
        raise ValueError(f"transfer.freeze={tr.freeze!r} freezes transferred weights: it needs init_from "
                         "(--init-from RUN_DIR)")
    if tr.freeze != "none" and config.optim.frozen:
        raise ValueError("use either transfer.freeze or optim.frozen, not both (got transfer.freeze="
                         f"{tr.freeze!r}, optim.frozen={config.optim.frozen})")


def anybimanual_config(config: ExperimentConfig) -> anybimanual_lib.AnyBimanualConfig:
    """The model config of kind 'anybimanual': `model` as the backbone, `anybimanual.*`, and the loss
    weights `loss.skill` / `loss.voxel` as lambda_skill / lambda_voxel (so the model's aux['aux_loss']
    is the term the training loss adds). Raises ValueError naming the `anybimanual.` field."""
    options = {f.name: getattr(config.anybimanual, f.name)
               for f in dataclasses.fields(AnyBimanualOptions)}
    try:
        return anybimanual_lib.AnyBimanualConfig(peract=config.model, lambda_skill=config.loss.skill,
                                                 lambda_voxel=config.loss.voxel, **options)
    except ValueError as e:
        raise ValueError(str(e).replace("AnyBimanualConfig.", "anybimanual.")) from None


# ---- config <-> plain dicts (JSON) ----------------------------------------------------------------
def _dtype_name(x) -> str:
    return jnp.dtype(x).name


def config_to_dict(config) -> dict:
    """A config dataclass tree -> nested dict of JSON values (tuples -> lists, dtypes -> names)."""
    out = {}
    for f in dataclasses.fields(config):
        v = getattr(config, f.name)
        if dataclasses.is_dataclass(v):
            out[f.name] = config_to_dict(v)
        elif f.name == "dtype":
            out[f.name] = _dtype_name(v)
        elif isinstance(v, tuple):
            out[f.name] = list(v)
        else:
            out[f.name] = v
    return out


def _type_name(tp) -> str:
    return getattr(tp, "__name__", None) or str(tp).replace("typing.", "")


def coerce(value, tp, where: str):
    """Checks/converts a JSON-like `value` to the annotated type `tp` (raises ValueError naming
    `where`). Handles bool, int, float, str, Optional[...], tuple[X, ...] and Any."""
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if tp is Any:
        return value
    if origin is typing.Union:
        if value is None and type(None) in args:
            return None
        inner = [a for a in args if a is not type(None)]
        return coerce(value, inner[0], where)
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise ValueError(f"{where} must be a list of {_type_name(args[0])}, got {value!r}")
        return tuple(coerce(v, args[0], f"{where}[{i}]") for i, v in enumerate(value))
    if tp is bool:
        if not isinstance(value, (bool, np.bool_)):
            raise ValueError(f"{where} must be a bool (true/false), got {value!r}")
        return bool(value)
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
            raise ValueError(f"{where} must be an int, got {value!r}")
        return int(value)
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float, np.number)):
            raise ValueError(f"{where} must be a number, got {value!r}")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ValueError(f"{where} must be a string, got {value!r}")
        return value
    return value


def field_types(cls) -> dict[str, Any]:
    """{field name: resolved annotation} of a config dataclass."""
    hints = typing.get_type_hints(cls)
    return {f.name: hints[f.name] for f in dataclasses.fields(cls)}


def _from_dict(cls, d: Mapping, prefix: str):
    if not isinstance(d, Mapping):
        raise ValueError(f"{prefix or 'config'} must be a mapping, got {d!r}")
    types = field_types(cls)
    unknown = [k for k in d if k not in types]
    if unknown:
        raise ValueError(f"unknown config field {prefix}{unknown[0]!r}; allowed fields of "
                         f"{prefix.rstrip('.') or 'the config'}: {sorted(types)}")
    kwargs = {}
    for name, value in d.items():
        tp, where = types[name], f"{prefix}{name}"
        if dataclasses.is_dataclass(tp):
            kwargs[name] = _from_dict(tp, value, where + ".")
        elif name == "dtype" and cls is PerActConfig:
            allowed = tuple(config_lib._DTYPES)
            if value not in allowed:
                raise ValueError(f"{where} must be one of {allowed}, got {value!r}")
            kwargs[name] = config_lib._DTYPES[value]
        else:
            kwargs[name] = coerce(value, tp, where)
    return cls(**kwargs)


def config_from_dict(d: Mapping) -> ExperimentConfig:
    """Inverse of `config_to_dict`; missing fields take their defaults, unknown ones raise ValueError
    naming the field and listing the allowed ones; values are type-checked and validated."""
    return _from_dict(ExperimentConfig, d, "")


def _flatten(d: Mapping, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        if isinstance(v, Mapping):
            out.update(_flatten(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def config_diff(a: ExperimentConfig, b: ExperimentConfig, ignore: Sequence[str] = ()) -> list:
    """[(dotted field, value in a, value in b)] of the fields that differ, in field order."""
    fa, fb = _flatten(config_to_dict(a)), _flatten(config_to_dict(b))
    return [(k, fa.get(k), fb.get(k)) for k in dict.fromkeys([*fa, *fb])
            if k not in ignore and fa.get(k) != fb.get(k)]


def save_config(config: ExperimentConfig, out_dir: str) -> str:
    path = os.path.join(out_dir, CONFIG_FILE)
    fileio.atomic_write_text(path, json.dumps(config_to_dict(config), indent=1) + "\n")
    return path


def read_config(out_dir: str) -> ExperimentConfig:
    path = os.path.join(out_dir, CONFIG_FILE)
    if not os.path.exists(path):
        raise FileNotFoundError(f"{path}: no config (is {out_dir} a training run directory?)")
    with open(path) as f:
        try:
            raw = json.load(f)
        except json.JSONDecodeError as e:
            raise ValueError(f"{path}: not valid JSON ({e})") from e
    try:
        return config_from_dict(raw)
    except ValueError as e:
        raise ValueError(f"{path}: {e}") from e


# ---------------------------------------------------------------------------------------------------
# Model kinds
# ---------------------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class ModelKind:
    """How to train one kind of policy.

    Attributes:
      build: config -> flax module; `module.apply({'params': p}, *inputs, deterministic=...,
        rngs={'dropout': key})` must work.
      inputs: (batch, config) -> (the positional apply args, the targets): targets are an `Action`
        `[2, B, ...]` if `bimanual` else `[B, ...]`.
      outputs: (raw apply output, config) -> (QOutputs, {extra term name: scalar}); each name must be
        a `LossConfig` field, whose value weights the term.
      bimanual: whether the outputs/targets have the leading arm axis.
      optimizer: optional (optax transformation, config) -> transformation, applied to the configured
        optimizer (e.g. a kind-specific freezing of transferred weights with optax.multi_transform).
      metrics: optional (raw apply output, config) -> {name: scalar} logged with the losses but not
        added to them (e.g. AnyBimanual's skill-weight entropy).
      num_skills: optional config -> K: the kind needs a buffer with a skill bank of K primitives
        (`data.build_buffer(..., skill_texts=language.SKILL_TEXTS[:K])`); `Batch.skill_bank` holds it.
    """
    build: Callable[[ExperimentConfig], nn.Module]
    inputs: Callable[[Batch, ExperimentConfig], tuple]
    outputs: Callable[[Any, ExperimentConfig], tuple] = lambda raw, config: (raw, {})
    bimanual: bool = True
    optimizer: Optional[Callable[[optax.GradientTransformation, ExperimentConfig],
                                 optax.GradientTransformation]] = None
    metrics: Optional[Callable[[Any, ExperimentConfig], dict]] = None
    num_skills: Optional[Callable[[ExperimentConfig], int]] = None


MODEL_KINDS: dict[str, ModelKind] = {}


def register_model_kind(name: str, kind: ModelKind) -> None:
    if name in MODEL_KINDS:
        raise ValueError(f"model kind {name!r} is already registered")
    MODEL_KINDS[name] = kind


def _arm_index(config: ExperimentConfig) -> int:
    return config_lib.ARM_NAMES.index(config.arm)


def _peract_inputs(batch: Batch, config: ExperimentConfig):
    arm, low = _arm_index(config), config.model.low_dim
    obs = batch.obs._replace(proprio=batch.obs.proprio[:, arm * low:(arm + 1) * low])
    return (obs,), peract.select_arm(batch.action, arm)


def _lf_inputs(batch: Batch, config: ExperimentConfig):
    return (batch.obs, peract.select_arm(batch.action, config_lib.RIGHT)), batch.action


def transfer_target(config: ExperimentConfig):
    """What transfer.py maps a unimanual PerAct onto for this kind: an AnyBimanualConfig
    ('anybimanual') or the PerActConfig of a PerAct2 ('peract2')."""
    if config.kind == "anybimanual":
        return anybimanual_config(config)
    if config.kind == "peract2":
        return config.model
    raise ValueError(f"kind {config.kind!r} has no transfer from a unimanual PerAct (kinds: {TRANSFER_KINDS})")


def _transfer_freezing(tx: optax.GradientTransformation, config: ExperimentConfig):
    """`transfer.freeze` applied to the optimizer (zero updates for the frozen transferred leaves)."""
    if config.transfer.freeze == "none":
        return tx
    return transfer_lib.freeze_optimizer(tx, None, transfer_target(config), config.transfer.freeze)


def _anybimanual_inputs(batch: Batch, config: ExperimentConfig):
    return (batch.obs, batch.skill_bank), batch.action


def _anybimanual_metrics(raw, config: ExperimentConfig) -> dict:
    aux = raw[1]
    out = {"skill_entropy": jnp.mean(aux["entropy"]), "aux_loss": aux["aux_loss"]}
    if config.anybimanual.use_visual_aligner:
        out["mask_mean"] = jnp.mean(aux["mask_stats"]["mean"])
        out["mask_cosine"] = aux["mask_stats"]["cosine"]
    return {k: jnp.asarray(v, jnp.float32) for k, v in out.items()}


register_model_kind("peract", ModelKind(build=lambda c: peract.PerAct(c.model),
                                        inputs=_peract_inputs, bimanual=False))
register_model_kind("peract2", ModelKind(build=lambda c: peract2.PerAct2(c.model),
                                         inputs=lambda b, c: ((b.obs,), b.action),
                                         optimizer=_transfer_freezing))
register_model_kind("peract_lf", ModelKind(build=lambda c: peract2.PerActLF(c.model),
                                           inputs=_lf_inputs))
register_model_kind("anybimanual", ModelKind(
    build=lambda c: anybimanual_lib.AnyBimanual(anybimanual_config(c)),
    inputs=_anybimanual_inputs,
    outputs=lambda raw, c: (raw[0], {"skill": raw[1]["skill_loss"], "voxel": raw[1]["voxel_loss"]}),
    optimizer=_transfer_freezing, metrics=_anybimanual_metrics,
    num_skills=lambda c: c.anybimanual.num_skills))


def build_model(config: ExperimentConfig) -> nn.Module:
    return MODEL_KINDS[config.kind].build(config)


# ---------------------------------------------------------------------------------------------------
# State, loss, update
# ---------------------------------------------------------------------------------------------------
@flax.struct.dataclass
class TrainState:
    """step: int32 [] (updates done); params (float32); opt_state; rng: uint32 key data of the step
    key (the key of update `step` is fold_in(rng, step), so it never changes; the seed's key is split
    into (init, steps) purposes)."""
    step: jax.Array
    params: Any
    opt_state: Any
    rng: jax.Array


def param_paths(params) -> dict[str, tuple]:
    """{'/'-joined parameter path: shape} of a parameter tree (arrays or ShapeDtypeStructs)."""
    return {_path_str(p): tuple(x.shape) for p, x in jax.tree_util.tree_leaves_with_path(params)}


def _is_frozen(path: str, frozen: Sequence[str]) -> bool:
    return any(path.startswith(prefix) for prefix in frozen)


def make_optimizer(config: OptimConfig) -> optax.GradientTransformation:
    """LAMB (+ global-norm clipping if grad_clip > 0); parameters under `frozen` get zero updates.

    The learning rate and weight decay live in the optimizer state (optax.inject_hyperparams), not
    in the compiled program: runs that differ only in them (a learning-rate sweep) share one compile
    (and XLA's persistent compilation cache serves the later ones).
    """
    tx = optax.inject_hyperparams(optax.lamb)(learning_rate=config.learning_rate,
                                              weight_decay=config.weight_decay)
    if config.grad_clip > 0:
        tx = optax.chain(optax.clip_by_global_norm(config.grad_clip), tx)
    if not config.frozen:
        return tx
    labels = lambda params: jax.tree_util.tree_map_with_path(
        lambda p, _: "frozen" if _is_frozen(_path_str(p), config.frozen) else "train", params)
    return optax.multi_transform({"train": tx, "frozen": optax.set_to_zero()}, labels)


def build_optimizer(config: ExperimentConfig) -> optax.GradientTransformation:
    """`make_optimizer(config.optim)`, wrapped by the model kind's `optimizer` hook if it has one."""
    tx = make_optimizer(config.optim)
    hook = MODEL_KINDS[config.kind].optimizer
    return tx if hook is None else hook(tx, config)


def check_params(params, abstract_params, where: str) -> None:
    """Raises ValueError naming the first parameter whose presence or shape differs."""
    have, want = param_paths(params), param_paths(abstract_params)
    for name in sorted(set(have) | set(want)):
        if have.get(name) != want.get(name):
            raise ValueError(f"{where}: parameter {name!r} is {have.get(name)} but the model has "
                             f"{want.get(name)} (None = absent)")


def check_frozen(config: ExperimentConfig, abstract_params) -> None:
    names = list(param_paths(abstract_params))
    for prefix in config.optim.frozen:
        if not any(n.startswith(prefix) for n in names):
            tops = sorted({n.split("/")[0] for n in names})
            raise ValueError(f"optim.frozen: {prefix!r} matches no parameter (top-level modules: {tops})")


def base_key(config: ExperimentConfig) -> jax.Array:
    return jax.random.key(config.train.seed, impl=config.train.rng_impl)


def _wrap_key(data, config: ExperimentConfig):
    return jax.random.wrap_key_data(data, impl=config.train.rng_impl)


def _batch_kwargs(config: ExperimentConfig) -> dict:
    return dict(voxel_size=config.model.voxel_size, num_rotation_bins=config.model.num_rotation_bins,
                data_config=config.data)


def init_state(config: ExperimentConfig, buffer: DemoBuffer, params=None) -> TrainState:
    """Fresh parameters (from the seed, or `params` if given) and optimizer state (call under jit)."""
    kind, module = MODEL_KINDS[config.kind], build_model(config)
    spec = data_lib.batch_spec(buffer, config.train.batch_size, augment_config=config.augment,
                               **_batch_kwargs(config))
    batch = jax.tree_util.tree_map(lambda s: jnp.zeros(s.shape, s.dtype), spec)
    batch = batch._replace(skill_bank=buffer.skill_bank)   # (learnable primitives start from it)
    args, _ = kind.inputs(batch, config)
    k_init, k_steps = jax.random.split(base_key(config))
    k_params, k_dropout = jax.random.split(k_init)
    if params is None:
        params = module.init({"params": k_params, "dropout": k_dropout}, *args,
                             deterministic=True)["params"]
    opt_state = build_optimizer(config).init(params)
    return TrainState(jnp.zeros((), jnp.int32), params, opt_state, jax.random.key_data(k_steps))


def compute_loss(params, batch: Batch, rng, config: ExperimentConfig, train: bool = True):
    """-> (total loss, metrics): per-arm per-head losses/accuracies ('right/translation_loss', ...),
    'bc' (the weighted BC sum over arms), each extra term '<name>_loss' (unweighted) and 'loss'."""
    kind, module = MODEL_KINDS[config.kind], build_model(config)
    args, targets = kind.inputs(batch, config)
    rngs = {"dropout": rng} if train else {}
    raw = module.apply({"params": params}, *args, deterministic=not train, rngs=rngs)
    q, extra = kind.outputs(raw, config)
    logged = {} if kind.metrics is None else kind.metrics(raw, config)
    w = config.loss
    weights = losses.LossWeights(w.translation, w.rotation, w.gripper, w.collision)
    if kind.bimanual:
        bc, metrics = losses.bimanual_losses(q, targets, weights)
    else:
        bc, per_arm = losses.arm_losses(q, targets, weights)
        metrics = {f"{config.arm}/{k}": v for k, v in per_arm.items() if k != "total"}
    metrics.pop("total", None)
    total = bc
    metrics["bc"] = bc
    for name, value in extra.items():
        if name not in field_types(LossConfig):
            raise ValueError(f"model kind {config.kind!r} returned the extra loss term {name!r}, which "
                             f"has no weight in LossConfig (fields: {sorted(field_types(LossConfig))})")
        metrics[f"{name}_loss"] = jnp.asarray(value, jnp.float32)
        total = total + getattr(w, name) * metrics[f"{name}_loss"]
    metrics["loss"] = total
    metrics.update(logged)
    return total, metrics


def loss_term_order(names) -> list[str]:
    """The loss terms among metric `names` in the order the NaN guard reports them: per arm (right,
    left) the four heads, then the extra terms (sorted), then 'bc' and 'loss'."""
    names = set(names)
    order = [f"{arm}/{h}_loss" for arm in config_lib.ARM_NAMES for h in HEADS]
    order += sorted(n for n in names if n.endswith("_loss") and "/" not in n)
    order += ["bc", "loss"]
    return [n for n in order if n in names]


def first_non_finite(metrics: Mapping[str, Any]) -> Optional[tuple[str, float]]:
    """(name, value) of the first non-finite loss term (then 'grad_norm'), or None if all are finite."""
    for name in loss_term_order(metrics) + [n for n in ("grad_norm",) if n in metrics]:
        value = float(np.asarray(metrics[name]))
        if not math.isfinite(value):
            return name, value
    return None


def _constrain_batch(batch: Batch, mesh: Optional[Mesh]) -> Batch:
    if mesh is None:
        return batch
    data, arm = NamedSharding(mesh, P("data")), NamedSharding(mesh, P(None, "data"))
    wsc = jax.lax.with_sharding_constraint
    return Batch(wsc(batch.obs, data), wsc(batch.action, arm), wsc(batch.task_id, data),
                 wsc(batch.index, data), batch.skill_bank)


def sample_batch(buffer: DemoBuffer, rng, config: ExperimentConfig, mesh: Optional[Mesh] = None,
                 augment: bool = True) -> Batch:
    """A training batch: (sample, augment) keys from `rng`; sharded along the batch if `mesh`."""
    k_sample, k_aug = jax.random.split(rng)
    idx = data_lib.sample_indices(k_sample, buffer, config.train.batch_size)
    if mesh is not None:
        idx = jax.lax.with_sharding_constraint(idx, NamedSharding(mesh, P("data")))
    aug = config.augment if augment else dataclasses.replace(config.augment, enabled=False)
    batch = data_lib.make_batch(buffer, idx, k_aug, augment_config=aug,
                                per_sample_voxelize=mesh is not None, **_batch_kwargs(config))
    return _constrain_batch(batch, mesh)


def global_norm(tree) -> jax.Array:
    """sqrt of the sum of squares of every leaf (float32)."""
    leaves = jax.tree_util.tree_leaves(tree)
    return jnp.sqrt(sum(jnp.sum(jnp.square(x.astype(jnp.float32))) for x in leaves))


def train_step(state: TrainState, buffer: DemoBuffer, config: ExperimentConfig,
               mesh: Optional[Mesh] = None):
    """One update -> (new state, metrics of this update incl. 'grad_norm')."""
    rng = jax.random.fold_in(_wrap_key(state.rng, config), state.step)
    k_batch, k_dropout = jax.random.split(rng)
    batch = sample_batch(buffer, k_batch, config, mesh)
    grad_fn = jax.value_and_grad(compute_loss, has_aux=True)
    (_, metrics), grads = grad_fn(state.params, batch, k_dropout, config)
    optimizer = build_optimizer(config)
    updates, opt_state = optimizer.update(grads, state.opt_state, state.params)
    params = optax.apply_updates(state.params, updates)
    metrics["grad_norm"] = global_norm(grads)
    return state.replace(step=state.step + 1, params=params, opt_state=opt_state), metrics


def train_steps(state: TrainState, buffer: DemoBuffer, config: ExperimentConfig,
                mesh: Optional[Mesh] = None):
    """`train.updates_per_call` updates with `lax.scan` -> (state, metrics stacked [N])."""
    body = lambda s, _: train_step(s, buffer, config, mesh)
    return jax.lax.scan(body, state, None, length=config.train.updates_per_call)


# ---- compiled functions, shared per (config, mesh, buffer layout) ---------------------------------
def compile_key(config: ExperimentConfig) -> ExperimentConfig:
    """The config with the fields that do not change the compiled update reset (RESUMABLE_FIELDS and
    data.tasks / data.max_episodes, which only select what goes into the buffer; init_from only to
    whether it is set, which the validation of transfer.freeze reads)."""
    t = config.train
    return config.replace(train=dataclasses.replace(t, num_steps=t.updates_per_call, log_every=1,
                                                    checkpoint_every=t.updates_per_call,
                                                    keep_checkpoints=1),
                          data=dataclasses.replace(config.data, tasks=(), max_episodes=0),
                          init_from="<set>" if config.init_from else "")


def _buffer_signature(buffer: DemoBuffer):
    leaves, treedef = jax.tree_util.tree_flatten(buffer)
    return treedef, tuple((x.shape, jnp.dtype(x.dtype).name) for x in leaves)


_UPDATE_FNS: dict = {}
_EVAL_FNS: dict = {}
_INIT_FNS: dict = {}


def update_fn(config: ExperimentConfig, mesh: Mesh, buffer: DemoBuffer):
    """The jitted `(state, buffer) -> (state, metrics [N])` for this config/mesh/buffer layout, shared
    by every `train` call in the process; it may be traced only once (chex.assert_max_traces), and
    the state argument is donated."""
    key = (compile_key(config), mesh, _buffer_signature(buffer))
    if key not in _UPDATE_FNS:
        def fn(state, buf):
            return train_steps(state, buf, config, mesh if mesh.size > 1 else None)
        # chex identifies a function by its definition site and name: name it after its key.
        fn.__name__ = f"train_steps_{len(_UPDATE_FNS)}_{abs(hash(key)):x}"
        replicated = NamedSharding(mesh, P())
        _UPDATE_FNS[key] = jax.jit(chex.assert_max_traces(fn, n=1), donate_argnums=0,
                                   out_shardings=(replicated, replicated))
    return _UPDATE_FNS[key]


def _init_fn(config: ExperimentConfig, mesh: Mesh, buffer: DemoBuffer):
    """Jitted `(buffer, params or None) -> TrainState`, replicated over the mesh."""
    key = (compile_key(config), mesh, _buffer_signature(buffer))
    if key not in _INIT_FNS:
        _INIT_FNS[key] = jax.jit(lambda buf, params: init_state(config, buf, params),
                                 out_shardings=NamedSharding(mesh, P()))
    return _INIT_FNS[key]


def create_state(config: ExperimentConfig, buffer: DemoBuffer, mesh: Optional[Mesh] = None,
                 params=None) -> TrainState:
    """A fresh `TrainState` (jitted init, replicated over `mesh`; default: `train.num_devices`)."""
    mesh = make_mesh(config.train.num_devices) if mesh is None else mesh
    if params is not None:
        params = jax.tree_util.tree_map(lambda x: jnp.asarray(x, jnp.float32), params)
    return _init_fn(config, mesh, buffer)(buffer, params)


def make_mesh(num_devices: int = 0) -> Mesh:
    """A 1-D 'data' mesh over the first `num_devices` local devices (0 = all)."""
    devices = jax.local_devices()
    if num_devices > len(devices):
        raise ValueError(f"train.num_devices={num_devices} but only {len(devices)} local devices exist")
    return Mesh(np.array(devices[:num_devices or len(devices)]), ("data",))


# ---------------------------------------------------------------------------------------------------
# Checkpoints
# ---------------------------------------------------------------------------------------------------
def checkpoint_manager(out_dir: str, keep: Optional[int] = 3, create: bool = True) -> ocp.CheckpointManager:
    """Orbax manager of `out_dir/checkpoints` (synchronous saves: a checkpoint is complete, and
    atomically renamed into place, when `save` returns; the state can then be donated). Only `save`
    deletes old checkpoints (beyond the newest `keep`)."""
    options = ocp.CheckpointManagerOptions(max_to_keep=keep, create=create,
                                           enable_async_checkpointing=False)
    return ocp.CheckpointManager(os.path.abspath(os.path.join(out_dir, CHECKPOINT_DIR)),
                                 options=options, item_handlers=ocp.StandardCheckpointHandler())


def latest_step(out_dir: str) -> Optional[int]:
    """The newest complete checkpoint step in `out_dir`, or None."""
    if not os.path.isdir(os.path.join(out_dir, CHECKPOINT_DIR)):
        return None
    with checkpoint_manager(out_dir, keep=None, create=False) as manager:
        return manager.latest_step()


def _path_str(path) -> str:
    return "/".join(str(getattr(k, "key", getattr(k, "idx", getattr(k, "name", k)))) for k in path)


def _check_param_shapes(manager: ocp.CheckpointManager, step: int, abstract_params, where: str):
    """Raises ValueError naming the first parameter whose presence or shape differs."""
    metadata = manager.item_metadata(step)
    tree = getattr(metadata, "tree", metadata)
    stored = tree["params"] if isinstance(tree, Mapping) and "params" in tree else None
    if stored is None:
        return
    have = {_path_str(p): tuple(m.shape) for p, m in jax.tree_util.tree_leaves_with_path(
        stored, is_leaf=lambda x: hasattr(x, "shape"))}
    want = param_paths(abstract_params)
    for name in sorted(set(have) | set(want)):
        if have.get(name) != want.get(name):
            raise ValueError(f"{where}: parameter {name!r} is {have.get(name)} in the checkpoint but "
                             f"{want.get(name)} for the config (None = absent)")


def restore_state(manager: ocp.CheckpointManager, step: int, abstract: TrainState,
                  where: str) -> TrainState:
    _check_param_shapes(manager, step, abstract.params, where)
    return manager.restore(step, args=ocp.args.StandardRestore(abstract))


def _abstract_state(config: ExperimentConfig, buffer_or_spec, mesh: Mesh) -> TrainState:
    replicated = NamedSharding(mesh, P())
    shapes = jax.eval_shape(lambda b: init_state(config, b), buffer_or_spec)
    return jax.tree_util.tree_map(
        lambda s: jax.ShapeDtypeStruct(s.shape, s.dtype, sharding=replicated), shapes)


def _dummy_buffer(config: ExperimentConfig) -> DemoBuffer:
    """A `DemoBuffer` of ShapeDtypeStructs (1 sample, 1 instruction, 8x8 images) for shape inference."""
    c, s = len(config.data.cameras), jax.ShapeDtypeStruct
    m = config.model
    k = _num_skills(config)
    skills = {} if not k else dict(skill_tokens=s((k, m.lang_len, m.lang_dim), jnp.float32),
                                   skill_mask=s((k, m.lang_len), jnp.bool_))
    return DemoBuffer(**skills,
        rgb=s((1, c, 8, 8, 3), jnp.uint8), depth=s((1, c, 8, 8), jnp.float16),
        camera_pos=s((1, c, 3), jnp.float32), camera_mat=s((1, c, 3, 3), jnp.float32),
        proprio=s((1, 2, 4), jnp.float32), action=s((1, 2, 9), jnp.float32),
        lang_index=s((1,), jnp.int32), task_id=s((1,), jnp.int32), episode=s((1,), jnp.int32),
        keyframe=s((1,), jnp.int32), lang_tokens=s((1, m.lang_len, m.lang_dim), jnp.float32),
        lang_mask=s((1, m.lang_len), jnp.bool_), task_start=s((1,), jnp.int32),
        task_count=s((1,), jnp.int32), cameras=tuple(config.data.cameras),
        fovy=(45.0,) * c, tasks=("task",), instructions=("instruction",))


def load_checkpoint(out_dir: str, config: Optional[ExperimentConfig] = None,
                    step: Optional[int] = None):
    """Loads trained parameters: -> (config, params).

    Args:
      out_dir: a training run directory (with config.json and checkpoints/).
      config: if given, it must match the stored config in `kind`, `arm` and every `model` field
        except EXECUTION_FIELDS (dtype, attention_impl); the returned config is then `config`.
      step: which checkpoint (default: the latest).

    Raises:
      FileNotFoundError if there is no config or checkpoint; ValueError naming the first mismatching
      config field, or the first parameter whose shape differs from what the config builds.
    """
    stored = read_config(out_dir)
    if config is not None:
        structural = [d for d in config_diff(stored, config, ignore=EXECUTION_FIELDS)
                      if d[0] in ("kind", "arm") or d[0].startswith("model.")
                      or (stored.kind == "anybimanual" and d[0].startswith("anybimanual."))]
        if structural:
            name, have, want = structural[0]
            raise ValueError(f"{out_dir}: the checkpoint's config has {name}={have!r} but the given "
                             f"config has {name}={want!r}")
    config = config or stored
    if not os.path.isdir(os.path.join(out_dir, CHECKPOINT_DIR)):
        raise FileNotFoundError(f"{out_dir}: no checkpoints directory")
    with checkpoint_manager(out_dir, keep=None, create=False) as manager:
        step = manager.latest_step() if step is None else step
        if step is None or step not in manager.all_steps():
            raise FileNotFoundError(f"{out_dir}: no checkpoint{'' if step is None else f' at step {step}'}"
                                    f" (have {list(manager.all_steps())})")
        mesh = make_mesh(1)
        abstract = _abstract_state(config, _dummy_buffer(config), mesh)
        state = restore_state(manager, step, abstract, out_dir)
    return config, state.params


def transferred_params(config: ExperimentConfig, buffer: DemoBuffer, run_dir: str,
                       mesh: Optional[Mesh] = None):
    """The initial parameters of `config`'s model with the unimanual PerAct of `run_dir` transferred
    in (transfer.py: copied / expanded with `transfer.expand`; new modules from the seed's init):
    -> (params, labels) with labels a tree of 'copied' | 'expanded' | 'new'.

    Everything is checked before anything is compiled: the kind (one of TRANSFER_KINDS), that
    `run_dir` is a training run of kind 'peract', that its `model` config equals this config's except
    EXECUTION_FIELDS and TRAINING_ONLY_FIELDS (ValueError naming the first differing field), and
    every parameter's shape against the transfer plan (naming the first mismatching parameter).
    """
    check_init_source(config, run_dir)
    where = f"--init-from {run_dir}"
    _, source_params = load_checkpoint(run_dir)
    mesh = make_mesh(config.train.num_devices) if mesh is None else mesh
    target = transfer_target(config)
    abstract = _abstract_state(config, buffer, mesh).params
    try:
        transfer_lib.plan(source_params, abstract, target)
    except ValueError as e:
        raise ValueError(f"{where}: {e}") from None
    fresh = create_state(config, buffer, mesh).params
    params = transfer_lib.load_unimanual(source_params, fresh, target, expand=config.transfer.expand)
    return params, transfer_lib.transfer_labels(abstract, target)


def check_init_source(config: ExperimentConfig, run_dir: str) -> ExperimentConfig:
    """Checks that `run_dir` is a unimanual PerAct run that `config` can be initialised from (kind,
    model sizes, a checkpoint exists); returns its config. Reads config.json and the checkpoint
    list only (cheap; nothing is loaded or compiled)."""
    if config.kind not in TRANSFER_KINDS:
        raise ValueError(f"--init-from: kind {config.kind!r} cannot be initialised from a unimanual "
                         f"PerAct run (kinds: {TRANSFER_KINDS})")
    where = f"--init-from {run_dir}"
    try:
        source = read_config(run_dir)
    except FileNotFoundError as e:
        raise FileNotFoundError(f"{where}: {e}") from None
    if source.kind != "peract":
        raise ValueError(f"{where}: a run of kind {source.kind!r}; transfer needs a unimanual 'peract' "
                         "run (python -m experiments.pretrain_unimanual)")
    ignore = EXECUTION_FIELDS + TRAINING_ONLY_FIELDS
    diff = [d for d in config_diff(source, config, ignore=ignore) if d[0].startswith("model.")]
    if diff:
        name, have, want = diff[0]
        raise ValueError(f"{where}: the unimanual run has {name}={have!r} but this config has "
                         f"{name}={want!r} (the transferred PerAct must have the same sizes; pretrain "
                         "with the same variant)")
    if latest_step(run_dir) is None:
        raise FileNotFoundError(f"{where}: the run has no checkpoint")
    return source


def transfer_report(labels) -> dict:
    """{'copied': [paths], 'expanded': [...], 'new': [...]} of a `transferred_params` labels tree."""
    out = {"copied": [], "expanded": [], "new": []}
    for path, label in jax.tree_util.tree_leaves_with_path(labels):
        out[label].append(_path_str(path))
    return out


# ---------------------------------------------------------------------------------------------------
# Metrics
# ---------------------------------------------------------------------------------------------------
class MetricsWriter:
    """Appends JSON records to `out_dir/metrics.jsonl` and prints one line per record."""

    def __init__(self, out_dir: str, resume_step: int, log_fn: Optional[Callable[[str], None]] = print):
        self.path = os.path.join(out_dir, METRICS_FILE)
        if os.path.exists(self.path):   # drop records after the checkpoint we resume from
            with open(self.path) as f:
                kept = [l for l in f if l.strip() and json.loads(l).get("step", 0) <= resume_step]
            fileio.atomic_write_text(self.path, "".join(kept))
        self.log_fn = log_fn

    def write(self, record: dict) -> None:
        with open(self.path, "a") as f:
            f.write(json.dumps(record) + "\n")
        if self.log_fn is not None:
            keys = ("loss", "bc", "skill_loss", "voxel_loss", "right/translation_acc",
                    "left/translation_acc", "grad_norm")
            parts = [f"{k} {record[k]:.4g}" for k in keys if k in record]
            self.log_fn(f"step {record['step']} | " + " | ".join(parts)
                        + f" | {record['steps_per_sec']:.2f} steps/s")


# ---------------------------------------------------------------------------------------------------
# train()
# ---------------------------------------------------------------------------------------------------
class TrainResult(NamedTuple):
    state: TrainState
    records: list           # the metrics records written by this call
    start_step: int         # the step this call started from (> 0 when resumed)


def _num_skills(config: ExperimentConfig) -> int:
    """K primitives the kind needs in the buffer's skill bank (0 = none)."""
    fn = MODEL_KINDS[config.kind].num_skills
    return 0 if fn is None else int(fn(config))


def skill_texts(config: ExperimentConfig) -> Optional[tuple[str, ...]]:
    """The texts of the skill bank the kind needs in its buffer (`build_buffer(skill_texts=...)`):
    the first K of `language.SKILL_TEXTS`, or None if the kind needs no skill bank."""
    k = _num_skills(config)
    return tuple(language.SKILL_TEXTS[:k]) if k else None


def check_setup(config: ExperimentConfig, buffer: DemoBuffer, mesh: Mesh) -> None:
    """Everything that can be checked before compiling (raises ValueError naming the problem)."""
    validate(config)
    data_lib.check_buffer(buffer, config.data, config.model.lang_dim, config.model.lang_len)
    k = _num_skills(config)
    if k and buffer.num_skills != k:
        raise ValueError(f"kind {config.kind!r} needs a buffer with a skill bank of {k} primitives "
                         f"(anybimanual.num_skills), the buffer has {buffer.num_skills}; build it with "
                         "data.build_buffer(..., skill_texts=train.skill_texts(config))")
    if config.train.batch_size % mesh.size:
        raise ValueError(f"train.batch_size ({config.train.batch_size}) must be divisible by the "
                         f"number of devices ({mesh.size})")


def _resume(config: ExperimentConfig, out_dir: str, manager, abstract: TrainState):
    """-> (state or None, step). Checks that an existing run's config matches."""
    if os.path.exists(os.path.join(out_dir, CONFIG_FILE)):
        diff = config_diff(read_config(out_dir), config, ignore=RESUMABLE_FIELDS)
        if diff:
            name, have, want = diff[0]
            raise ValueError(f"{out_dir} holds a run with {name}={have!r}, this config has "
                             f"{name}={want!r}; use another output directory (only "
                             f"{RESUMABLE_FIELDS} may change on resume)")
    step = manager.latest_step()
    if step is None:
        return None, 0
    if step > config.train.num_steps:
        raise ValueError(f"{out_dir}: the latest checkpoint is at step {step}, beyond "
                         f"train.num_steps={config.train.num_steps}")
    return restore_state(manager, step, abstract, out_dir), step


def _window_means(window: list[dict]) -> dict:
    return {k: float(np.mean([m[k] for m in window])) for k in window[0]}


def train(config: ExperimentConfig, buffer: DemoBuffer, out_dir: str, *, resume: bool = True,
          init_params=None, log_fn: Optional[Callable[[str], None]] = print,
          on_compiled: Optional[Callable[[], None]] = None) -> TrainResult:
    """Trains `config.kind` on the demo buffer; checkpoints, metrics and the config go to `out_dir`.

    Args:
      config: the experiment config. Groups: `model` (Q-network; `model.dtype` = compute precision),
        `data` (cameras, bounds), `augment` (SE(3) augmentation), `optim` (LAMB lr, weight decay,
        clipping), `loss` (term weights), `train` (batch size, steps, updates per jitted call, log /
        checkpoint intervals, checkpoints kept, seed, PRNG, devices).
      buffer: the on-device demo buffer (`data.build_buffer`) with `config.data.cameras` and language
        tokens of `model.lang_len` x `model.lang_dim`. It is replicated over the devices.
      out_dir: run directory; created if needed.
      resume: continue from the latest checkpoint in `out_dir` (its config must match this one except
        RESUMABLE_FIELDS); False with existing checkpoints raises.
      init_params: initial parameters (e.g. transferred from another model; float32, the model's
        tree) used instead of the seed's init when a run starts; ignored when resuming. Without
        them, a config with `init_from` starts from that unimanual PerAct run, transferred
        (`transferred_params`; the copied / expanded / new parameters listed in `transfer.json`).
      log_fn: receives one line per metrics record (None: silent).
      on_compiled: called once, when the first jitted call has returned (the update is compiled) or,
        with no steps left to train, before returning: e.g. to start compiling other functions that
        would otherwise compete with the update's tracing for the host.

    Returns:
      `TrainResult(state, records, start_step)`.

    Raises:
      ValueError: bad config, buffer/config mismatch, batch not divisible by the devices, an
        existing run with another config, `init_params` not matching the model, an `optim.frozen`
        prefix matching no parameter, or an `init_from` run of another kind or size (all before
        anything is compiled); FileNotFoundError for an `init_from` that is no training run.
      FloatingPointError: a non-finite loss term or gradient, naming the step (1-based count of
        updates) and the first non-finite term; the checkpoints written before stay intact.
    """
    mesh = make_mesh(config.train.num_devices)
    check_setup(config, buffer, mesh)
    if config.init_from and init_params is None and latest_step(out_dir) is None:
        check_init_source(config, config.init_from)      # before anything is written or compiled
    os.makedirs(out_dir, exist_ok=True)
    buffer = jax.device_put(buffer, NamedSharding(mesh, P()))
    t = config.train
    with checkpoint_manager(out_dir, t.keep_checkpoints) as manager:
        if not resume and manager.latest_step() is not None:
            raise ValueError(f"{out_dir} already has checkpoints (latest step {manager.latest_step()}) "
                             "and resume=False; use another output directory")
        abstract = _abstract_state(config, buffer, mesh)
        check_frozen(config, abstract.params)
        if init_params is not None:
            check_params(init_params, abstract.params, "init_params")
        state, start = _resume(config, out_dir, manager, abstract)
        if state is None and init_params is None and config.init_from:
            init_params, labels = transferred_params(config, buffer, config.init_from, mesh)
            report = transfer_report(labels)
            fileio.atomic_write_text(os.path.join(out_dir, TRANSFER_FILE), json.dumps(
                {"init_from": config.init_from, "expand": config.transfer.expand,
                 "freeze": config.transfer.freeze, **report}, indent=1) + "\n")
            if log_fn is not None:
                log_fn(f"initialised from {config.init_from}: " + ", ".join(
                    f"{len(v)} {k}" for k, v in report.items()) + f" parameters ({TRANSFER_FILE})")
        save_config(config, out_dir)
        writer = MetricsWriter(out_dir, start, log_fn)
        if state is None:
            state = create_state(config, buffer, mesh, init_params)
        update = update_fn(config, mesh, buffer)
        if log_fn is not None:
            log_fn(f"{config.kind}/{config.variant}: {peract.param_count(state.params):,} params, "
                   f"{buffer.num_samples} samples of {len(buffer.tasks)} tasks, {mesh.size} device(s), "
                   f"steps {start} -> {t.num_steps}")
        records, window, t0, t_window = [], [], time.perf_counter(), time.perf_counter()
        step = start
        while step < t.num_steps:
            state, metrics = update(state, buffer)
            metrics = jax.device_get(metrics)
            if step == start:
                if log_fn is not None:
                    log_fn(f"first call (compile + {t.updates_per_call} updates): "
                           f"{time.perf_counter() - t0:.1f} s")
                if on_compiled is not None:
                    on_compiled()
            for i in range(t.updates_per_call):
                m = {k: float(v[i]) for k, v in metrics.items()}
                bad = first_non_finite(m)
                if bad is not None:
                    raise FloatingPointError(
                        f"non-finite training loss at step {step + i + 1}: {bad[0]} = {bad[1]} (the last "
                        f"checkpoint, step {manager.latest_step()}, is intact)")
                window.append(m)
                if (step + i + 1) % t.log_every == 0 or step + i + 1 == t.num_steps:
                    now = time.perf_counter()
                    record = {"step": step + i + 1, "time": now - t0,
                              "steps_per_sec": len(window) / max(now - t_window, 1e-9),
                              **_window_means(window)}
                    record["samples_per_sec"] = record["steps_per_sec"] * t.batch_size
                    writer.write(record)
                    records.append(record)
                    window, t_window = [], now
            step += t.updates_per_call
            if step % t.checkpoint_every == 0 or step == t.num_steps:
                manager.save(step, args=ocp.args.StandardSave(state))
        manager.wait_until_finished()
    if start >= t.num_steps and on_compiled is not None:
        on_compiled()
    return TrainResult(state, records, start)


# ---------------------------------------------------------------------------------------------------
# Evaluation on the buffer (no augmentation, no dropout)
# ---------------------------------------------------------------------------------------------------
def _eval_batch(params, buffer: DemoBuffer, indices, config: ExperimentConfig):
    """Per-sample exact-match accuracies [A, B] of each head, A arms (1 for unimanual kinds)."""
    no_aug = dataclasses.replace(config.augment, enabled=False)
    batch = data_lib.make_batch(buffer, indices, jax.random.key(0, impl=config.train.rng_impl),
                                augment_config=no_aug, **_batch_kwargs(config))
    kind, module = MODEL_KINDS[config.kind], build_model(config)
    args, targets = kind.inputs(batch, config)
    q, _ = kind.outputs(module.apply({"params": params}, *args, deterministic=True), config)
    pred = peract.greedy_action(q)
    if not kind.bimanual:
        pred, targets = jax.tree_util.tree_map(lambda x: x[None], (pred, targets))
    return {
        "translation_acc": jnp.all(pred.translation_index == targets.translation_index, -1),
        "rotation_acc": jnp.mean(pred.rotation_bins == targets.rotation_bins, -1),
        "gripper_acc": pred.gripper_open == targets.gripper_open,
        "collision_acc": pred.ignore_collisions == targets.ignore_collisions,
    }


def evaluate(config: ExperimentConfig, params, buffer: DemoBuffer, batch_size: int = 0) -> dict:
    """Greedy-action accuracies over every sample of the buffer (no augmentation, no dropout).

    Returns {'<arm>/<head>_acc': mean over samples, '<head>_acc': mean over arms too}; the
    PerAct-LF follower is conditioned on the ground-truth leader action (as in training).
    """
    batch_size = batch_size or config.train.batch_size
    key = (compile_key(config), batch_size, _buffer_signature(buffer))
    if key not in _EVAL_FNS:
        _EVAL_FNS[key] = jax.jit(lambda p, b, i: _eval_batch(p, b, i, config))
    fn, n = _EVAL_FNS[key], buffer.num_samples
    totals: dict = {}
    for start in range(0, n, batch_size):
        idx = np.arange(start, start + batch_size)
        valid = idx < n
        out = jax.device_get(fn(params, buffer, jnp.asarray(np.minimum(idx, n - 1), jnp.int32)))
        for k, v in out.items():
            totals[k] = totals.get(k, 0.0) + (np.asarray(v, np.float64) * valid).sum(-1)
    arms = config_lib.ARM_NAMES if MODEL_KINDS[config.kind].bimanual else (config.arm,)
    result = {}
    for k, v in totals.items():
        for i, arm in enumerate(arms):
            result[f"{arm}/{k}"] = float(v[i] / n)
        result[k] = float(v.mean() / n)
    return result
