"""PerAct-LF (leader-follower): a right-arm leader PerAct and a left-arm follower PerAct conditioned on
the leader's action (ground truth in training, the leader's greedy action at test time).

    python -m experiments.train --config experiments/configs/peract_lf.py:small --data data/demos \
        --tasks all --out runs/peract_lf_small
"""
from experiments.configs import common


def get_config(variant: str = "small"):
    """variant: 'tiny' (CPU tests), 'small' (one GPU, minutes), 'paper' (the paper sizes)."""
    return common.base_config("peract_lf", variant)
