"""Parameter counts of every model config (PerAct, PerAct2, PerAct-LF, AnyBimanual x tiny/small/paper).

Shapes come from `jax.eval_shape` of the init, so no paper-size array is ever allocated (runs on CPU
in seconds). Usage: `python -m benchmarks.model_params [--breakdown] [--lang-dim 512]`.
"""
from __future__ import annotations

import argparse

from anybimanual_jax.models import anybimanual
from anybimanual_jax.models import config as config_lib
from anybimanual_jax.models import peract
from anybimanual_jax.models import peract2

# Official PyTorch counts of the paper configs (CLIP language, lang_dim 512; DESIGN.md / papers).
REFERENCE = {("PerAct", "paper"): 33.2e6, ("PerAct2", "paper"): 66.2e6}
# Official AnyBimanual (PerAct2-style backbone, CLIP 512, trilinear upsampling; DESIGN.md).
ANYBIMANUAL_REFERENCE = 70.7e6
MODELS = {"PerAct": (peract.PerAct, 1), "PerAct2": (peract2.PerAct2, 2),
          "PerAct-LF": (peract2.PerActLF, 2)}


def count(model_name: str, config: config_lib.PerActConfig, breakdown: bool = False):
    """Total parameters of `model_name` under `config` (and the per-top-level-module counts)."""
    cls, num_arms = MODELS[model_name]
    params = peract.abstract_params(cls(config), config_lib.observation_spec(config, 1, num_arms))
    parts = {k: peract.param_count(v) for k, v in params.items()} if breakdown else {}
    return peract.param_count(params), parts


def count_anybimanual(config: anybimanual.AnyBimanualConfig, breakdown: bool = False):
    """Total parameters of AnyBimanual under `config` (and the per-top-level-module counts); the
    fixed skill bank is a constant, not counted."""
    params = anybimanual.abstract_variables(config)["params"]
    parts = {k: peract.param_count(v) for k, v in params.items()} if breakdown else {}
    return peract.param_count(params), parts


def anybimanual_rows(lang_dim=None):
    """(name, variant, config, reference) rows: the default AnyBimanual (two PerAct copies) per
    variant, the paper-size ablation rows, and the official layout (peract2 backbone, official
    switches, trilinear upsampling, CLIP width 512) against the official count."""
    rows = []
    for variant in ("tiny", "small", "paper"):
        pc = getattr(config_lib.PerActConfig, variant)()
        if lang_dim:
            pc = pc.replace(lang_dim=lang_dim)
        config = getattr(anybimanual.AnyBimanualConfig, variant)(peract=pc)
        rows.append(("AnyBimanual", variant, config, None))
        if variant == "paper":
            for name in ("baseline", "skill_manager", "visual_aligner"):
                rows.append((f"AB-{name}", variant, config.with_ablation(name), None))
    official = config_lib.PerActConfig.paper(upsample="trilinear", lang_dim=512)
    rows.append(("AB-official", "paper",
                 anybimanual.AnyBimanualConfig.paper(peract=official, **anybimanual.OFFICIAL),
                 ANYBIMANUAL_REFERENCE))
    return rows


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--breakdown", action="store_true", help="per top-level module counts")
    parser.add_argument("--lang-dim", type=int, default=None,
                        help="language token width (default: the config's, 384 = MiniLM)")
    args = parser.parse_args(argv)
    print(f"{'model':10s} {'config':6s} {'params':>12s}  reference")
    for variant in ("tiny", "small", "paper"):
        config = getattr(config_lib.PerActConfig, variant)()
        if args.lang_dim:
            config = config.replace(lang_dim=args.lang_dim)
        for name in MODELS:
            total, parts = count(name, config, args.breakdown)
            ref = REFERENCE.get((name, variant))
            note = f"{ref / 1e6:.1f}M ({100 * (total / ref - 1):+.2f}%)" if ref else ""
            print(f"{name:10s} {variant:6s} {total:12,d}  {note}")
            for part, n in parts.items():
                print(f"{'':17s} {n:12,d}  {part}")
    print(f"\n{'model':18s} {'config':6s} {'params':>12s}  reference")
    for name, variant, config, ref in anybimanual_rows(args.lang_dim):
        total, parts = count_anybimanual(config, args.breakdown)
        note = f"{ref / 1e6:.1f}M ({100 * (total / ref - 1):+.2f}%)" if ref else ""
        print(f"{name:18s} {variant:6s} {total:12,d}  {note}")
        for part, n in parts.items():
            print(f"{'':25s} {n:12,d}  {part}")


if __name__ == "__main__":
    main()
