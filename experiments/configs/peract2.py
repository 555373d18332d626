"""PerAct2 (bimanual baseline): one network for both arms (shared encoder, split latents, per-arm heads).

    python -m experiments.train --config experiments/configs/peract2.py:small --data data/demos \
        --tasks all --out runs/peract2_small
"""
from experiments.configs import common


def get_config(variant: str = "small"):
    """variant: 'tiny' (CPU tests), 'small' (one GPU, minutes), 'paper' (the PerAct2 paper sizes)."""
    return common.base_config("peract2", variant)


def sweeps(variant: str = "small"):
    """{sweep name: override sets} (for `--config.key=value` launchers): 'lr_precision', a
    learning-rate x precision grid. ("PerAct2 + pretraining" is this config with
    `--init-from RUN_DIR`, a unimanual PerAct run.)"""
    del variant
    return {
        "lr_precision": [{"optim.learning_rate": str(lr), "model.dtype": dtype}
                         for lr in (2.5e-4, 5e-4, 1e-3) for dtype in ("float32", "bfloat16")],
    }


def sweep(variant: str = "small"):
    """The 'lr_precision' sweep (the single-sweep convention)."""
    return sweeps(variant)["lr_precision"]
