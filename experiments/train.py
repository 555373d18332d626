"""Train a policy on the demo dataset.

    python -m experiments.train --config experiments/configs/peract2.py:small --data data/demos \
        --tasks all --out runs/x [--lang data/lang] [--config.train.batch_size=8 --config.model.dtype=bfloat16]

  --config   a config file and variant (`path.py:tiny|small|paper`); `--config.<key>=<value>` overrides
             any field (dotted; typed; an unknown key or a bad value fails before anything is compiled,
             listing the allowed keys/values).
  --data     the demo root (`<data>/<task>/manifest.json`, written by experiments.generate_demos).
  --tasks    `all` (every task directory under --data) or a comma-separated list; default: the config's
             `data.tasks` (empty = all).
  --lang     language embedding cache directory (`<lang>/<encoder>.npz`); if the cache is missing it is
             built on the CPU with the text encoder from the instructions in the demo manifests and the
             18 skill templates.
  --out      the run directory (config.json, checkpoints/, metrics.jsonl); an existing run with the same
             config resumes from its latest checkpoint.
  --eval     after training, report the greedy-action accuracies on the training keyframes.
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


def parse_args(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter,
                                     epilog="\n".join(__doc__.splitlines()[1:]))
    parser.add_argument("--config", required=True, help="path.py:variant (tiny, small, paper)")
    parser.add_argument("--data", default="data/demos", help="demo root directory")
    parser.add_argument("--tasks", default=None, help="'all' or comma-separated task names")
    parser.add_argument("--lang", default=language.DEFAULT_CACHE_DIR, help="language cache directory")
    parser.add_argument("--encoder", default="minilm", help="text encoder of the language cache")
    parser.add_argument("--out", required=True, help="run directory")
    parser.add_argument("--eval", action="store_true", help="evaluate on the training keyframes at the end")
    args, rest = parser.parse_known_args(argv)
    overrides = []
    for item in rest:
        if not item.startswith("--config."):
            parser.error(f"unrecognized argument {item!r} (overrides look like --config.train.batch_size=8)")
        if "=" not in item:
            parser.error(f"override {item!r} needs a value: {item}=VALUE")
        overrides.append(item[len("--config."):])
    return args, overrides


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


def load_language(lang_dir: str, encoder: str, data_dir: str, tasks, width: int, max_len: int):
    """The embedding cache at `lang_dir`, built on the CPU if it does not exist yet."""
    path = language.cache_path(lang_dir, encoder)
    if not path.exists():
        texts = manifest_instructions(data_dir, tasks) + list(language.SKILL_TEXTS)
        print(f"building the language cache {path} ({len(texts)} texts, {encoder} on CPU)")
        with jax.default_device(jax.devices("cpu")[0]):
            cache = language.EmbeddingCache.build(language.load_encoder(encoder), texts)
        cache.save(path)
    cache = language.EmbeddingCache.load(path)
    if (cache.width, cache.max_len) != (width, max_len):
        raise ValueError(f"language cache {path} has tokens {cache.max_len} x {cache.width} but the "
                         f"config has model.lang_len={max_len}, model.lang_dim={width}")
    return cache


def main(argv=None):
    args, overrides = parse_args(argv)
    config = common.apply_overrides(common.load_config(args.config), overrides)
    tasks = select_tasks(args.tasks, config.data.tasks, args.data)
    config = config.replace(data=dataclasses.replace(config.data, tasks=tuple(tasks)))
    cache = load_language(args.lang, args.encoder, args.data, tasks, config.model.lang_dim,
                          config.model.lang_len)
    start = time.perf_counter()
    limit = config.data.max_episodes or None
    datasets = {t: demos.load_task(os.path.join(args.data, t), max_episodes=limit) for t in tasks}
    buffer = data_lib.build_buffer(datasets, cache, cameras=config.data.cameras)
    print(f"demo buffer: {json.dumps(buffer.describe())} ({time.perf_counter() - start:.1f} s)")
    result = train_lib.train(config, buffer, args.out)
    if args.eval:
        metrics = train_lib.evaluate(config, result.state.params, buffer)
        print("training-keyframe accuracies: " + json.dumps({k: round(v, 4) for k, v in metrics.items()}))
    return result


if __name__ == "__main__":
    try:
        main()
    except (ValueError, FileNotFoundError, KeyError) as e:
        sys.exit(f"error: {e}")
