"""`handover_easy`: "hand over the item" (RLBench2 bimanual handover item easy).

One elongated box (`item`, 0.24 x 0.04 x 0.04 m, free joint, class `object`, graspable) on the right
arm's half of the table, placed more freely than in `handover_item` (x, y and yaw around the y axis).
One variation. Roles, success and the scripted expert are those of `handover_item` (this task subclasses
it): the right arm picks the item up at its -y end and brings it to the hand-over point, the left arm
grasps the other end, the right arm lets go; success = held by the left gripper only, centre at least
`min_height` above the table.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from envs.tasks import base
from envs.tasks.bimanual import handover_item


@base.register
class HandoverEasy(handover_item.HandoverItem):
  name = "handover_easy"
  colours = ("orange",)

  @classmethod
  def default_config(cls):
    return {**super().default_config(),
            "x_range": (0.0, 0.4),
            "y_range": (-0.22, -0.12),
            "yaw_jitter": 0.3}

  def instructions(self):
    return ("hand over the item",)

  def item_names(self):
    return ("item",)

  def target_slot(self, variation):
    return jnp.zeros((), jnp.int32)

  def place(self, rng):
    cfg = self.config
    k_x, k_y, k_yaw = jax.random.split(rng, 3)
    xy = jnp.stack([base.uniform(k_x, *cfg["x_range"]), base.uniform(k_y, *cfg["y_range"])])
    yaw = jnp.pi / 2 + base.uniform(k_yaw, -cfg["yaw_jitter"], cfg["yaw_jitter"])
    return xy[None], yaw[None]
