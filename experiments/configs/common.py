"""Shared pieces of the training configs: the size variants, loading `path.py:variant`, and typed
`--config.key=value` overrides.

A config file defines `get_config(variant) -> train.ExperimentConfig` for variant in VARIANTS (a file
may accept more, e.g. anybimanual.py's 'paper+official'):
  tiny   CPU tests: `PerActConfig.tiny()` (V=16), no dropout, batch 4, 300 steps, lr 4e-3 (overfits in 300 CPU steps);
  small  one GPU, minutes: `PerActConfig.small()` (V=48), batch 8, 10k steps;
  paper  the paper's sizes and schedule: V=100, 2048 x 512 latents, depth 6, batch 4, 100k steps,
         LAMB lr 5e-4, weight decay 1e-6 (AnyBimanual / PerAct2).
All variants use the six cameras, the PerAct scene bounds and the PerAct SE(3) augmentation (+-12.5%
translation, +-45 degrees yaw in 5-degree steps).

Sweeps: a config file may define `sweeps(variant) -> {sweep name: [override dict, ...]}` (each dict
maps dotted keys to `--config.key=value` text; one dict per run), and/or the older single-sweep
`sweep(variant) -> [override dict, ...]`, which counts as the one sweep named 'default' when there is
no `sweeps`. `load_sweeps('path.py:variant')` reads either.

Overrides name dotted fields of the config tree (`train.batch_size`, `model.dtype`, `augment.enabled`,
`data.cameras`, ...). Values are parsed by the field's type: ints, floats, bools (true/false/1/0),
strings, `none` for optional fields, comma-separated tuples (`data.cameras=front,overhead`) and dtype
names (`model.dtype=bfloat16`). An unknown key fails listing the allowed keys at that level; a bad
value fails naming the field (and the allowed values where there is a fixed set) -- before anything
is compiled.
"""
from __future__ import annotations

import dataclasses
import importlib.util
import os
import sys
import typing
from typing import Mapping, Sequence

from anybimanual_jax.models import config as config_lib
from anybimanual_jax.training import augment as augment_lib
from anybimanual_jax.training import data as data_lib
from anybimanual_jax.training import train as train_lib

VARIANTS = train_lib.VARIANTS
ExperimentConfig = train_lib.ExperimentConfig


def model_config(variant: str, **overrides) -> config_lib.PerActConfig:
    """The Q-network of a variant (tiny: no dropout, so that a few hundred CPU steps overfit)."""
    check_variant(variant)
    if variant == "tiny":
        return config_lib.PerActConfig.tiny(**{"dropout": 0.0, **overrides})
    return getattr(config_lib.PerActConfig, variant)(**overrides)


def train_config(variant: str, **overrides) -> train_lib.TrainConfig:
    check_variant(variant)
    base = {
        "tiny": dict(batch_size=4, num_steps=300, updates_per_call=10, log_every=10,
                     checkpoint_every=100, keep_checkpoints=2),
        "small": dict(batch_size=8, num_steps=10_000, updates_per_call=20, log_every=100,
                      checkpoint_every=1000, keep_checkpoints=3),
        "paper": dict(batch_size=4, num_steps=100_000, updates_per_call=10, log_every=100,
                      checkpoint_every=5000, keep_checkpoints=3),
    }[variant]
    return train_lib.TrainConfig(**{**base, **overrides})


def optim_config(variant: str, **overrides) -> train_lib.OptimConfig:
    check_variant(variant)
    lr = 4e-3 if variant == "tiny" else 5e-4
    return train_lib.OptimConfig(**{"learning_rate": lr, "weight_decay": 1e-6, **overrides})


def base_config(kind: str, variant: str, **fields) -> ExperimentConfig:
    """The shared config of `kind` at `variant`; `fields` replace top-level fields."""
    check_variant(variant)
    config = ExperimentConfig(
        kind=kind, variant=variant, model=model_config(variant), data=data_lib.DataConfig(),
        augment=augment_lib.AugmentConfig(), optim=optim_config(variant), loss=train_lib.LossConfig(),
        train=train_config(variant))
    return config.replace(**fields) if fields else config


def check_variant(variant: str) -> None:
    if variant not in VARIANTS:
        raise ValueError(f"unknown config variant {variant!r}; allowed: {VARIANTS}")


# ---------------------------------------------------------------------------------------------------
# Loading `path.py:variant`
# ---------------------------------------------------------------------------------------------------
def _load_module(spec: str, default_variant: str):
    """'path.py:variant' -> (the config file's module, variant)."""
    path, _, variant = spec.partition(":")
    variant = variant or default_variant
    if not os.path.isfile(path):
        raise ValueError(f"--config: no config file {path!r} (expected path.py[:variant], "
                         f"variant one of {VARIANTS})")
    name = "_config_" + os.path.splitext(os.path.basename(path))[0]
    module_spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(module_spec)
    sys.modules[name] = module
    module_spec.loader.exec_module(module)
    return module, variant


def load_sweeps(spec: str, default_variant: str = "small") -> dict:
    """The sweeps of a config file: `sweeps(variant)`, else {'default': sweep(variant)}, else {}."""
    module, variant = _load_module(spec, default_variant)
    path = spec.partition(":")[0]
    if hasattr(module, "sweeps"):
        out = module.sweeps(variant)
    elif hasattr(module, "sweep"):
        out = {"default": module.sweep(variant)}
    else:
        return {}
    if not isinstance(out, Mapping) or not all(
            isinstance(rows, (list, tuple)) and all(isinstance(r, Mapping) for r in rows)
            for rows in out.values()):
        raise ValueError(f"{path}: sweeps must be {{name: [override dict, ...]}}, got {out!r}")
    return {name: [dict(r) for r in rows] for name, rows in out.items()}


def load_config(spec: str, default_variant: str = "small") -> ExperimentConfig:
    """`experiments/configs/peract2.py:small` -> that file's `get_config('small')`."""
    module, variant = _load_module(spec, default_variant)
    path = spec.partition(":")[0]
    if not hasattr(module, "get_config"):
        raise ValueError(f"--config: {path} defines no get_config(variant)")
    config = module.get_config(variant)
    if not isinstance(config, ExperimentConfig):
        raise ValueError(f"--config: {path}:get_config must return a train.ExperimentConfig, got "
                         f"{type(config).__name__}")
    return config


# ---------------------------------------------------------------------------------------------------
# Overrides
# ---------------------------------------------------------------------------------------------------
_TRUE, _FALSE = ("true", "1", "yes", "on"), ("false", "0", "no", "off")


def parse_value(text: str, tp, where: str):
    """Parses a command-line string as a value of the annotated type `tp`."""
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin is typing.Union:
        if text.lower() in ("none", "null") and type(None) in args:
            return None
        inner = [a for a in args if a is not type(None)]
        return parse_value(text, inner[0], where)
    if origin is tuple:
        parts = [p.strip() for p in text.split(",") if p.strip()]
        return tuple(parse_value(p, args[0], f"{where}[{i}]") for i, p in enumerate(parts))
    try:
        if tp is bool:
            if text.lower() not in _TRUE + _FALSE:
                raise ValueError
            return text.lower() in _TRUE
        if tp is int:
            return int(text)
        if tp is float:
            return float(text)
    except ValueError:
        expected = {bool: "a bool (true/false)", int: "an int", float: "a number"}[tp]
        raise ValueError(f"{where} must be {expected}, got {text!r}") from None
    return text


def _convert(cls, name: str, text: str, where: str):
    """Command-line text -> the JSON-like value `config_from_dict` takes for this field."""
    tp = train_lib.field_types(cls)[name]
    if cls is config_lib.PerActConfig and name == "dtype":
        return text
    if cls is config_lib.PerActConfig and name == "attention_impl":
        return None if text.lower() in ("none", "null") else text
    value = train_lib.coerce(parse_value(text, tp, where), tp, where)
    return list(value) if isinstance(value, tuple) else value


def _set(tree: dict, cls, parts: Sequence[str], text: str, prefix: str) -> None:
    """Sets the dotted field `parts` in the nested dict `tree` of the dataclass `cls`."""
    name = parts[0]
    fields = train_lib.field_types(cls)
    where = prefix + name
    if name not in fields:
        group = prefix.rstrip(".") or "the config"
        raise ValueError(f"unknown config key {where!r}; allowed keys of {group}: {sorted(fields)}")
    tp = fields[name]
    if len(parts) == 1:
        if dataclasses.is_dataclass(tp):
            raise ValueError(f"config key {where!r} is a group; set one of its fields: "
                             f"{sorted(train_lib.field_types(tp))}")
        tree[name] = _convert(cls, name, text, where)
    else:
        if not dataclasses.is_dataclass(tp):
            raise ValueError(f"config key {where!r} is a value, not a group; cannot set "
                             f"{where + '.' + '.'.join(parts[1:])!r}")
        _set(tree[name], tp, parts[1:], text, where + ".")


def apply_overrides(config: ExperimentConfig, overrides) -> ExperimentConfig:
    """Applies `{'train.batch_size': '8', ...}` (or ['train.batch_size=8', ...]).

    Keys and value types are checked one by one (ValueError naming the key; an unknown key lists the
    allowed ones); the resulting config is validated once, after all overrides, so their order does
    not matter (e.g. `train.updates_per_call` and `train.num_steps` may change together)."""
    if not isinstance(overrides, Mapping):
        pairs = []
        for item in overrides:
            key, sep, text = item.partition("=")
            if not sep:
                raise ValueError(f"override {item!r} must look like key=value")
            pairs.append((key, text))
        overrides = dict(pairs)
    tree = train_lib.config_to_dict(config)
    shown = []
    for key, text in overrides.items():
        key = key.removeprefix("--config.").removeprefix("config.")
        shown.append(f"--config.{key}={text}")
        try:
            _set(tree, ExperimentConfig, key.split("."), str(text), "")
        except ValueError as e:
            raise ValueError(f"--config.{key}={text}: {e}") from None
    try:
        return train_lib.config_from_dict(tree)
    except ValueError as e:
        raise ValueError(f"{' '.join(shown)}: {e}") from None
