"""RLBench's 20 variation colours, shared by the 20-colour unimanual tasks (close_jar, screw_bulb, insert_peg, ...).

A task that colours objects per episode lists the geoms it recolours (`coloured_geoms`) and puts their
rgba into its task state ("geom_rgba"); `Env.render_model` draws them so (per env under vmap).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

PALETTE = (("red", (1.0, 0.0, 0.0)), ("maroon", (0.5, 0.0, 0.0)), ("lime", (0.0, 1.0, 0.0)),
           ("green", (0.0, 0.5, 0.0)), ("blue", (0.0, 0.0, 1.0)), ("navy", (0.0, 0.0, 0.5)),
           ("yellow", (1.0, 1.0, 0.0)), ("cyan", (0.0, 1.0, 1.0)), ("magenta", (1.0, 0.0, 1.0)),
           ("silver", (0.75, 0.75, 0.75)), ("gray", (0.5, 0.5, 0.5)), ("orange", (1.0, 0.5, 0.0)),
           ("olive", (0.5, 0.5, 0.0)), ("purple", (0.5, 0.0, 0.5)), ("teal", (0.0, 0.5, 0.5)),
           ("azure", (0.0, 0.5, 1.0)), ("violet", (0.5, 0.0, 1.0)), ("rose", (1.0, 0.0, 0.5)),
           ("black", (0.0, 0.0, 0.0)), ("white", (1.0, 1.0, 1.0)))
COLOURS = tuple(name for name, _ in PALETTE)
RGBA = np.array([(*rgb, 1.0) for _, rgb in PALETTE], np.float32)


def named_and_other(rng, variation, count: int = 2):
  """Colour indices [count] for `count` objects: one (at a random index) of the variation's colour,
  the others each of a random other colour (they may repeat among themselves)."""
  k_named, k_other = jax.random.split(rng)
  named = jax.random.randint(k_named, (), 0, count)
  other = (variation + jax.random.randint(k_other, (count,), 1, len(COLOURS))) % len(COLOURS)
  return jnp.where(jnp.arange(count) == named, variation, other)


def index_of_colour(colours, colour) -> tuple[jax.Array, jax.Array]:
  """(index of the object of that colour, whether there is one)."""
  match = colours == colour
  return jnp.argmax(match), jnp.any(match)
