"""PerAct (unimanual): the single-arm Q-network pretrained on the unimanual tasks and later transferred
to both arms by AnyBimanual. `arm` picks which arm's proprio and action it learns (right by default).

    python -m experiments.train --config experiments/configs/peract.py:small --data data/demos_uni \
        --tasks all --out runs/peract_small [--config.arm=left]
"""
from experiments.configs import common


def get_config(variant: str = "small"):
    """variant: 'tiny' (CPU tests), 'small' (one GPU, minutes), 'paper' (the PerAct paper sizes)."""
    return common.base_config("peract", variant, arm="right")
