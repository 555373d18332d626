"""Train a policy on the demo dataset.

    python -m experiments.train --config experiments/configs/peract2.py:small --data data/demos \
        --tasks all --out runs/x [--lang data/lang] [--config.train.batch_size=8 --config.model.dtype=bfloat16]
    python -m experiments.train --config experiments/configs/anybimanual.py:small --data data/demos \
        --tasks all --out runs/ab --init-from runs/uni [--freeze-backbone]

  --config   a config file and variant (`path.py:tiny|small|paper`); `--config.<key>=<value>` overrides
             any field (dotted; typed; an unknown key or a bad value fails before anything is compiled,
             listing the allowed keys/values).
  --data     the demo root (`<data>/<task>/manifest.json`, written by experiments.generate_demos).
  --tasks    `all` (every task directory under --data) or a comma-separated list; default: the config's
             `data.tasks` (empty = all).
  --lang     language embedding cache directory (`<lang>/<encoder>.npz`); a missing cache is built on
             the CPU with the text encoder from the instructions in the demo manifests and the 18 skill
             templates; a cache that lacks some the run needs is extended (only those are encoded).
  --out      the run directory (config.json, checkpoints/, metrics.jsonl); an existing run with the same
             config resumes from its latest checkpoint.
  --eval     after training, report the greedy-action accuracies on the training keyframes.
  --init-from  a unimanual PerAct run (experiments.pretrain_unimanual) whose latest checkpoint
             initialises an 'anybimanual' or 'peract2' model when the run starts (= --config.init_from;
             the kind and model sizes are checked before anything is compiled; transfer.json in --out
             lists every parameter as copied / expanded / new).
  --freeze-backbone  with --init-from: the transferred parameters get no updates
             (= --config.transfer.freeze=loaded; 'copied' freezes only the unchanged copies).
A kind with a skill bank (anybimanual) gets the first anybimanual.num_skills skill templates'
embeddings from the language cache, once, into the on-device buffer.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time

import jax

from anybimanual_jax import language
from anybimanual_jax.training import data as data_lib
from anybimanual_jax.training import train as train_lib
from envs import demos
from experiments.configs import common


def add_arguments(parser: argparse.ArgumentParser, data_default: str = "data/demos",
                  transfer: bool = True) -> None:
    """The flags of this CLI (shared with experiments.pretrain_unimanual)."""
    parser.add_argument("--config", required=True, help="path.py:variant (tiny, small, paper)")
    parser.add_argument("--data", default=data_default, help="demo root directory")
    parser.add_argument("--tasks", default=None, help="'all' or comma-separated task names")
    parser.add_argument("--lang", default=language.DEFAULT_CACHE_DIR, help="language cache directory")
    parser.add_argument("--encoder", default="minilm", help="text encoder of the language cache")
    parser.add_argument("--out", required=True, help="run directory")
    parser.add_argument("--eval", action="store_true", help="evaluate on the training keyframes at the end")
    if transfer:
        parser.add_argument("--init-from", default=None, metavar="RUN_DIR",
                            help="initialise from this unimanual PerAct run (anybimanual, peract2)")
        parser.add_argument("--freeze-backbone", action="store_true",
                            help="with --init-from: freeze the transferred parameters")


def split_overrides(parser: argparse.ArgumentParser, rest) -> list[str]:
    """The `--config.key=value` items of the unparsed arguments (anything else is an error)."""
    overrides = []
    for item in rest:
        if not item.startswith("--config."):
            parser.error(f"unrecognized argument {item!r} (overrides look like --config.train.batch_size=8)")
        if "=" not in item:
            parser.error(f"override {item!r} needs a value: {item}=VALUE")
        overrides.append(item[len("--config."):])
    return overrides


def parse_args(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter,
                                     epilog="\n".join(__doc__.splitlines()[1:]))
    add_arguments(parser)
    args, rest = parser.parse_known_args(argv)
    return args, split_overrides(parser, rest)


def available_tasks(data_dir: str) -> list[str]:
    if not os.path.isdir(data_dir):
        raise FileNotFoundError(f"--data {data_dir!r} is not a directory (generate demos with "
                                "`python -m experiments.generate_demos --out DIR`)")
    return sorted(d for d in os.listdir(data_dir)
                  if os.path.isfile(os.path.join(data_dir, d, demos.MANIFEST)))


def select_tasks(spec, config_tasks, data_dir: str) -> list[str]:
    """--tasks (or the config's data.tasks) -> task names present under data_dir."""
    found = available_tasks(data_dir)
    if spec is None:
        wanted = list(config_tasks)
    elif spec == "all":
        wanted = []
    else:
        wanted = [t.strip() for t in spec.split(",") if t.strip()]
    if not wanted:
        if not found:
            raise FileNotFoundError(f"--data {data_dir!r} holds no task directories with a "
                                    f"{demos.MANIFEST}")
        return found
    missing = [t for t in wanted if t not in found]
    if missing:
        raise ValueError(f"--tasks: no demos for {missing} under {data_dir!r}; available: {found}")
    return wanted


def manifest_instructions(data_dir: str, tasks) -> list[str]:
    texts = []
    for task in tasks:
        manifest = demos.read_manifest(os.path.join(data_dir, task))
        texts += [e["instruction"] for e in manifest["episodes"]]
    return list(dict.fromkeys(texts))


def load_language(lang_dir: str, encoder: str, data_dir: str, tasks, width: int, max_len: int,
                  skill_texts=()):
    """The embedding cache at `lang_dir`, with every instruction of `tasks`' demos and `skill_texts`.

    A missing cache is built on the CPU (with all 18 skill templates, for any later kind); a cache that
    lacks some of the texts (e.g. one written by unimanual pretraining, then bimanual training) is
    extended: only the missing texts are encoded, the cached ones are kept, and it is rewritten
    atomically. Extending needs the cache's own encoder (checked)."""
    path = language.cache_path(lang_dir, encoder)
    wanted = manifest_instructions(data_dir, tasks) + list(skill_texts or ())
    if not path.exists():
        texts = list(dict.fromkeys(wanted + list(language.SKILL_TEXTS)))
        print(f"building the language cache {path} ({len(texts)} texts, {encoder} on CPU)")
        with jax.default_device(jax.devices("cpu")[0]):
            cache = language.EmbeddingCache.build(language.load_encoder(encoder), texts)
        cache = dataclasses.replace(cache, path=cache.save(path))
    else:
        cache = language.EmbeddingCache.load(path)
        missing = [t for t in dict.fromkeys(wanted) if t not in set(cache.texts)]
        if missing:
            print(f"extending the language cache {path} ({len(missing)} new texts, "
                  f"{len(cache.texts) + len(missing)} in all, {encoder} on CPU)")
            with jax.default_device(jax.devices("cpu")[0]):
                cache = cache.extended(language.load_encoder(encoder), missing)
            cache = dataclasses.replace(cache, path=cache.save(path))
    if (cache.width, cache.max_len) != (width, max_len):
        raise ValueError(f"language cache {path} has tokens {cache.max_len} x {cache.width} but the "
                         f"config has model.lang_len={max_len}, model.lang_dim={width}")
    return cache


def make_config(spec: str, overrides, init_from=None, freeze_backbone: bool = False):
    """The config of `path.py:variant` with the overrides, `--init-from` and `--freeze-backbone`
    applied (validated; nothing is read but the config file)."""
    config = common.apply_overrides(common.load_config(spec), overrides)
    if init_from is not None:
        config = config.replace(init_from=init_from)
    if freeze_backbone:
        if not config.init_from:
            raise ValueError("--freeze-backbone freezes transferred weights: it needs --init-from RUN_DIR")
        config = config.replace(transfer=dataclasses.replace(config.transfer, freeze="loaded"))
    return config


def load_buffer(config, data_dir: str, tasks, lang_dir: str, encoder: str):
    """The on-device demo buffer of `tasks` under `data_dir` (with the kind's skill bank)."""
    cache = load_language(lang_dir, encoder, data_dir, tasks, config.model.lang_dim,
                          config.model.lang_len, skill_texts=train_lib.skill_texts(config))
    start = time.perf_counter()
    limit = config.data.max_episodes or None
    datasets = {t: demos.load_task(os.path.join(data_dir, t), max_episodes=limit) for t in tasks}
    buffer = data_lib.build_buffer(datasets, cache, cameras=config.data.cameras,
                                   skill_texts=train_lib.skill_texts(config))
    print(f"demo buffer: {json.dumps(buffer.describe())} ({time.perf_counter() - start:.1f} s)")
    return buffer


def run(config, args, on_compiled=None):
    """Selects the tasks, builds the buffer, trains (and evaluates with --eval) -> TrainResult.
    `on_compiled`: passed to `training.train.train` (called once the update has compiled)."""
    tasks = select_tasks(args.tasks, config.data.tasks, args.data)
    config = config.replace(data=dataclasses.replace(config.data, tasks=tuple(tasks)))
    if config.init_from and train_lib.latest_step(args.out) is None:
        train_lib.check_init_source(config, config.init_from)      # fail before loading any data
    buffer = load_buffer(config, args.data, tasks, args.lang, args.encoder)
    result = train_lib.train(config, buffer, args.out, on_compiled=on_compiled)
    if args.eval:
        metrics = train_lib.evaluate(config, result.state.params, buffer)
        print("training-keyframe accuracies: " + json.dumps({k: round(v, 4) for k, v in metrics.items()}))
    return result


def main(argv=None, on_compiled=None):
    args, overrides = parse_args(argv)
    config = make_config(args.config, overrides, args.init_from, args.freeze_backbone)
    return run(config, args, on_compiled)


if __name__ == "__main__":
    try:
        main()
    except (ValueError, FileNotFoundError, KeyError) as e:
        sys.exit(f"error: {e}")
