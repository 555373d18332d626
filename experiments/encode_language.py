"""Encodes every task instruction and the 18 skill templates once, on CPU, into the language cache.

    python -m experiments.encode_language --out data/lang [--encoder minilm] [--path DIR] [--dtype float32]

writes ``<out>/<encoder>.npz`` and ``<out>/<encoder>.json`` (see ``anybimanual_jax.language.EmbeddingCache``);
training and evaluation then only load arrays.

Texts, in this order, duplicates dropped:
1. the instructions of all variations of every registered bimanual task, then unimanual task, read from
   ``envs`` (``envs.ALL_BIMANUAL_TASKS``, ``envs.ALL_UNIMANUAL_TASKS``, ``envs.instructions(name)``) when
   that registry exists;
2. for every RLBench2 task the registry does not provide, the built-in instructions below
   (REFERENCE.md; the variation words of press_buttons and handover_item are our choice);
3. ``language.SKILL_TEXTS``: the 18 unimanual templates with their canonical fill.
"""
from __future__ import annotations

import argparse
import importlib
import time
import warnings

from anybimanual_jax import language

_PRESS_BUTTON_PAIRS = (("red", "blue"), ("green", "yellow"), ("blue", "green"), ("yellow", "red"),
                       ("red", "green"))
_HANDOVER_COLOURS = ("red", "green", "blue", "yellow", "purple")

# RLBench2 instructions of REFERENCE.md, all variations; used for tasks the env registry does not list.
FALLBACK_BIMANUAL_INSTRUCTIONS: dict[str, tuple[str, ...]] = {
    "pick_laptop": ("pick up the notebook",),
    "pick_plate": ("pick up the plate",),
    "straighten_rope": ("straighten the rope",),
    "lift_ball": ("lift the ball",),
    "lift_tray": ("lift the tray",),
    "push_box": ("push the box to the red area",),
    "put_in_fridge": ("put the bottle into the fridge",),
    "press_buttons": tuple(f"push the {a} and {b} button" for a, b in _PRESS_BUTTON_PAIRS),
    "handover_item": tuple(f"hand over the {c} item" for c in _HANDOVER_COLOURS),
    "bimanual_sweep_to_dustpan": ("sweep the dust to the pan",),
    "take_out_tray": ("take tray out of oven",),
    "handover_easy": ("hand over the item",),
    "put_item_in_drawer": tuple(f"put the item into the {d} drawer" for d in ("top", "middle", "bottom")),
}


def registry_instructions() -> dict[str, tuple[str, ...]] | None:
    """{task: instructions} from the env registry, or None where ``envs`` has no registry yet.

    An ``envs`` that imports but fails while listing instructions raises: a broken registry is a bug.
    """
    try:
        envs = importlib.import_module("envs")
    except ImportError as err:
        warnings.warn(f"cannot import envs ({err}); using the built-in instructions")
        return None
    names = [getattr(envs, attr, None) for attr in ("ALL_BIMANUAL_TASKS", "ALL_UNIMANUAL_TASKS")]
    if not hasattr(envs, "instructions") or all(n is None for n in names):
        return None
    out = {}
    for task in [t for group in names if group for t in group]:
        texts = tuple(envs.instructions(task))
        if not texts or not all(isinstance(t, str) and t for t in texts):
            raise ValueError(f"envs.instructions({task!r}) must be a non-empty list of strings, got {texts!r}")
        out[task] = texts
    return out


def task_instructions() -> dict[str, tuple[str, ...]]:
    """{task: instructions of all its variations}: the registry's, plus built-ins for RLBench2 tasks it lacks."""
    tasks = dict(registry_instructions() or {})
    for task, texts in FALLBACK_BIMANUAL_INSTRUCTIONS.items():
        tasks.setdefault(task, texts)
    return tasks


def all_texts() -> tuple[str, ...]:
    """Every text the cache must hold: task instructions, then the 18 skill texts; unique, in order."""
    texts = [t for group in task_instructions().values() for t in group]
    return tuple(dict.fromkeys(texts + list(language.SKILL_TEXTS)))


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description="Encode instructions and skill templates into a cache.")
    parser.add_argument("--out", default=language.DEFAULT_CACHE_DIR, help="output directory")
    parser.add_argument("--encoder", default="minilm", choices=language.encoder_names())
    parser.add_argument("--path", default=None, help="local weights directory for the encoder")
    parser.add_argument("--dtype", default="float32", choices=("float32", "float16"),
                        help="storage dtype of the token embeddings (pooled stays float32)")
    args = parser.parse_args(argv)

    texts = all_texts()
    start = time.perf_counter()
    encoder = language.load_encoder(args.encoder, path=args.path)
    cache = language.EmbeddingCache.build(encoder, texts, dtype=args.dtype)
    path = cache.save(language.cache_path(args.out, args.encoder))
    print(f"{path}: {len(cache.texts)} texts x {cache.max_len} tokens x {cache.width} ({cache.encoder_id}), "
          f"{time.perf_counter() - start:.1f} s")


if __name__ == "__main__":
    main()
