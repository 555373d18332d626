"""AnyBimanual: a unimanual PerAct transferred to both arms with the skill manager and the visual
aligner (kind 'anybimanual'; models/anybimanual.py).

    python -m experiments.train --config experiments/configs/anybimanual.py:small --data data/demos \
        --tasks all --out runs/anybimanual_small --init-from runs/uni [--freeze-backbone]
    ... --config experiments/configs/anybimanual.py:paper+official    (the official code's switches)
    ... --config.anybimanual.backbone=peract2 --config.loss.skill=1e-3 --config.anybimanual.num_skills=12

Variants: 'tiny' (CPU tests), 'small' (one GPU, minutes), 'paper' (the paper's sizes: PerAct V=100
backbone, skill transformer 12 x 4 heads x 128); each optionally '+official'. The backbone (`model`)
is the unimanual PerAct of the same variant (experiments/configs/peract.py), which is what
`--init-from` loads. Defaults (this project's reading of the paper): backbone 'peract' (two PerAct
copies), fixed primitives, a compensation epsilon, softmax weights, the official L_skill on the
projected skill tokens, L_voxel on the masks with lambda_voxel = 1e-3 (`loss.voxel`), lambda_skill =
1e-4 (`loss.skill`). '+official' = `anybimanual.OFFICIAL` (PerAct2-style backbone, no compensation,
L_voxel on the masked tokens with the inner 1e-2) and lambda_voxel = 1e-2, as the official code.
The backbone 'peract2' needs an even `model.num_latents` (true of every variant).

`sweeps(variant)`: named grids of overrides ('ablation': the paper's Table 2 rows; 'lambda_skill',
'lambda_voxel', 'num_skills').
"""
import dataclasses

from anybimanual_jax.models import anybimanual as anybimanual_lib
from anybimanual_jax.training import train as train_lib
from experiments.configs import common

# Skill-transformer sizes per variant (as AnyBimanualConfig.tiny/small/paper).
_SKILL_SIZES = {
    "tiny": dict(skill_depth=1, skill_heads=2, skill_width=16, skill_dropout=0.0),
    "small": dict(skill_depth=4, skill_heads=4, skill_width=64),
    "paper": dict(skill_depth=12, skill_heads=4, skill_width=128),
}
PRESETS = ("official",)


def get_config(variant: str = "small"):
    """variant: 'tiny' | 'small' | 'paper', optionally with '+official' (e.g. 'paper+official')."""
    size, *presets = variant.split("+")
    common.check_variant(size)
    unknown = [p for p in presets if p not in PRESETS]
    if unknown:
        raise ValueError(f"unknown preset(s) {unknown} in variant {variant!r}; allowed: {PRESETS}")
    options = train_lib.AnyBimanualOptions(**_SKILL_SIZES[size])
    scaling = options.voxel_loss_scaling
    if "official" in presets:
        options = dataclasses.replace(options, **anybimanual_lib.OFFICIAL)
        scaling = "official"
    config = common.base_config("anybimanual", size, anybimanual=options)
    loss = dataclasses.replace(config.loss, skill=1e-4,
                               voxel=anybimanual_lib.DEFAULT_LAMBDA_VOXEL[scaling])
    return config.replace(loss=loss)


def ablation_rows():
    """The paper's Table 2 rows as overrides (the model's ablation switches)."""
    rows = {}
    for name, (sm, va) in anybimanual_lib.ABLATIONS.items():
        rows[name] = {"anybimanual.use_skill_manager": str(sm).lower(),
                      "anybimanual.use_visual_aligner": str(va).lower()}
    return rows


def sweeps(variant: str = "small"):
    """{sweep name: [override dict, ...]} (values as `--config.key=value` text)."""
    del variant   # the same grids at every size
    ablation = ablation_rows()
    return {
        "ablation": [ablation[name] for name in ("full", "skill_manager", "visual_aligner", "baseline")],
        "lambda_skill": [{"loss.skill": v} for v in ("0", "1e-5", "1e-4", "1e-3")],
        "lambda_voxel": [{"loss.voxel": v} for v in ("0", "1e-4", "1e-3", "1e-2")],
        "num_skills": [{"anybimanual.num_skills": v} for v in ("6", "12", "18")],
    }


def sweep(variant: str = "small"):
    """The 'ablation' sweep (the single-sweep convention: `sweeps(variant)['ablation']`)."""
    return sweeps(variant)["ablation"]
