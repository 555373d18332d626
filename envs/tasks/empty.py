"""`empty`: the two arms, the table and a few free cubes. For smoke tests and speed benchmarks."""
from __future__ import annotations

import jax
import jax.numpy as jnp

from envs import scene as scene_lib
from envs.tasks import base

_COLOURS = ("0.85 0.2 0.2 1", "0.2 0.7 0.25 1", "0.2 0.35 0.85 1", "0.9 0.8 0.2 1",
            "0.7 0.3 0.8 1", "0.2 0.8 0.8 1")


@base.register
class Empty(base.Task):
  name = "empty"
  kind = "debug"

  @classmethod
  def default_config(cls):
    return {"num_cubes": 3, "cube_half_size": 0.02}

  def instructions(self):
    return ("do nothing",)

  def _cubes(self):
    return tuple(f"cube{i}" for i in range(self.config["num_cubes"]))

  def assets(self):
    h = self.config["cube_half_size"]
    bodies = "\n".join(
        f'<body name="{n}" pos="{0.1 + 0.1 * i} 0 {scene_lib.TABLE_HEIGHT + h}"><freejoint/>'
        f'<geom name="{n}_geom" class="object" type="box" size="{h} {h} {h}" '
        f'rgba="{_COLOURS[i % len(_COLOURS)]}"/></body>' for i, n in enumerate(self._cubes()))
    return scene_lib.TaskAssets(worldbody=bodies, graspable=self._cubes())

  def bind(self, bound):
    super().bind(bound)
    self._qpos_adr = [bound.free_qpos(n) for n in self._cubes()]

  def initialize(self, rng, qpos, variation):
    h = self.config["cube_half_size"]
    n = len(self._qpos_adr)
    # Cubes on a jittered row across the table, so that they never start inside each other.
    keys = jax.random.split(rng, 3)
    xs = jax.random.uniform(keys[0], (n,), minval=0.05, maxval=0.4)
    ys = jnp.linspace(-0.2, 0.2, n) + jax.random.uniform(keys[1], (n,), minval=-0.04, maxval=0.04)
    yaws = jax.random.uniform(keys[2], (n,), minval=-jnp.pi, maxval=jnp.pi)
    for i, adr in enumerate(self._qpos_adr):
      pose = jnp.concatenate([jnp.array([xs[i], ys[i], scene_lib.TABLE_HEIGHT + h]),
                              base.yaw_quat(yaws[i])])
      qpos = qpos.at[adr:adr + 7].set(pose)
    return qpos, {}

  def success(self, data, info):
    return jnp.zeros((), bool)
