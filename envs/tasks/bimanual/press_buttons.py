"""`press_buttons`: "push the {a} and {b} button" (RLBench2 bimanual push buttons).

Scene: four push buttons of distinct colours (red, green, blue, yellow) on the table between the arms.
A button is a dark housing - a base plate and a collar of four walls around a square hole - standing on
two horizontal slide joints (x, y: its placement, in qpos; heavily damped, so a shove moves it a few
millimetres, and it neither tips nor falls), and a coloured square cap inside the hole on a vertical
slide joint with a preloaded spring: the cap rests against its upper stop a few millimetres below the
rim, travels `travel` metres down when pushed and pops back when released. All parts are `furniture`:
the grippers touch them, the table does not (so the housing needs no vertical support). The cap is
recessed so that it takes a fingertip (the closed fingers fit into the hole) to press it: the palm or the
side of a hand lands on the rim. This keeps random keyframes from pressing buttons by brushing them.

Placement: four slots along y (the line between the two arm bases) at -1.5, -0.5, 0.5, 1.5 x `spacing`,
each jittered in x and y; which colour sits in which slot is a random permutation per episode.

Variations (5): which two colours are named; `PAIRS[v]` (colour indices). The sixth pair (blue, yellow)
is left out, as the table has 5 variations.

Success: both named buttons have been pressed and no other button has. "Pressed" is latched in the task
state by `update`, which runs after every keyframe: a cap that is below `press_threshold` under its rest
height at the end of a keyframe counts as pressed for the rest of the episode. A press of a button that
was not named FAILS the episode for good (it is latched too). We chose this over ignoring wrong presses
because otherwise a policy that pushes every button solves every variation, and the instruction would
not matter. (Presses that begin and end inside one keyframe's motion are not seen: the state is checked
between keyframes, like every other success condition here.)

Expert (3 keyframes; both arms act): of the two named buttons, the right arm (base at y < 0) takes the
one with the smaller y and the left arm the other.
  0. both grippers above their caps (`approach` m), moving on lifted paths; grippers close;
  1. both push straight down to `press_depth` below the cap's rest top (success is reached here);
  2. both lift back up (only executed if the episode goes on).
"""
from __future__ import annotations

import itertools

import jax
import jax.numpy as jnp

from envs import controller as controller_lib
from envs import scene as scene_lib
from envs.tasks import base

COLOURS = ("red", "green", "blue", "yellow")
PAIRS = tuple(itertools.combinations(range(len(COLOURS)), 2))[:5]   # (r,g) (r,b) (r,y) (g,b) (g,y)

# Geometry (metres, heights above the table top). A button: a square base plate, a collar (four walls)
# around a square hole, and the cap inside the hole, its top `_RECESS` below the collar's rim at rest.
_OUTER = 0.04            # half width of plate and collar
_PLATE_TOP = 0.01
_RIM = 0.045             # collar top
_CAP_HALF_Z = 0.008
_RECESS = 0.003
_CAP_TOP = _RIM - _RECESS   # rest height of the cap top
_HOUSING_HALF = (_OUTER, _OUTER)   # footprint (for placement checks)


@base.register
class PressButtons(base.Task):
  name = "press_buttons"
  kind = "bimanual"
  num_expert_steps = 3

  @classmethod
  def default_config(cls):
    return {
        "spacing": 0.15,          # y distance between neighbouring slots
        "jitter_y": 0.015,        # +- per button
        "x_range": (0.02, 0.36),  # button x, uniform per button
        "travel": 0.015,          # cap stroke
        "press_threshold": 0.01,  # how far down a cap must be to count as pressed
        "press_depth": 0.014,     # expert: push the cap top this far below its rest height
        "approach": 0.06,         # expert: height of the pre-press pose above the cap top
        "spring_stiffness": 150.0,   # N/m; preloaded by `travel` / 2 against the upper stop
        "cap_half": 0.026,        # half width of the square cap (a fingertip 5 mm = half a voxel off
        "hole_half": 0.03,        #   centre still lands on it); half width of the hole in the collar
    }

  def instructions(self):
    return tuple(f"push the {COLOURS[a]} and {COLOURS[b]} button" for a, b in PAIRS)

  # ---------------------------------------------------------------------------------------------
  def assets(self):
    cfg = self.config
    if not cfg["cap_half"] < cfg["hole_half"] < _OUTER:
      raise ValueError(f"press_buttons: need cap_half < hole_half < {_OUTER}, got {cfg['cap_half']}, "
                       f"{cfg['hole_half']}")
    max_travel = _CAP_TOP - 2 * _CAP_HALF_Z - _PLATE_TOP   # the cap stops above the base plate
    if not 0 < cfg["press_threshold"] < cfg["travel"] <= max_travel:
      raise ValueError(f"press_buttons: need 0 < press_threshold < travel <= {max_travel:g}, got "
                       f"{cfg['press_threshold']}, {cfg['travel']}")
    hole, wall = cfg["hole_half"], (_OUTER - cfg["hole_half"]) / 2
    wall_z, wall_hz = (_PLATE_TOP + _RIM) / 2, (_RIM - _PLATE_TOP) / 2
    dark = 'rgba="0.2 0.2 0.22 1"'
    bodies = []
    for c in COLOURS:
      walls = "".join(
          f'<geom name="button_{c}_wall{i}" class="furniture" type="box" pos="{px:g} {py:g} {wall_z:g}" '
          f'size="{sx:g} {sy:g} {wall_hz:g}" {dark}/>'
          for i, (px, py, sx, sy) in enumerate((
              (0, hole + wall, _OUTER, wall), (0, -hole - wall, _OUTER, wall),
              (hole + wall, 0, wall, hole), (-hole - wall, 0, wall, hole))))
      bodies.append(
          f'<body name="button_{c}" pos="0 0 {scene_lib.TABLE_HEIGHT}">'
          f'<joint name="button_{c}_x" type="slide" axis="1 0 0" damping="3000" armature="1"/>'
          f'<joint name="button_{c}_y" type="slide" axis="0 1 0" damping="3000" armature="1"/>'
          f'<geom name="button_{c}_plate" class="furniture" type="box" pos="0 0 {_PLATE_TOP / 2:g}" '
          f'size="{_OUTER} {_OUTER} {_PLATE_TOP / 2:g}" {dark}/>{walls}'
          f'<body name="button_{c}_cap" pos="0 0 {_CAP_TOP - _CAP_HALF_Z:g}">'
          f'<joint name="button_{c}_press" type="slide" axis="0 0 1" range="{-cfg["travel"]} 0" '
          f'stiffness="{cfg["spring_stiffness"]}" springref="{cfg["travel"] / 2}" damping="3"/>'
          f'<geom name="button_{c}_cap_geom" class="furniture" type="box" '
          f'size="{cfg["cap_half"]} {cfg["cap_half"]} {_CAP_HALF_Z}" rgba="{base.NAMED_RGBA[c]}"/>'
          f'</body></body>')
    return scene_lib.TaskAssets(worldbody="\n".join(bodies))

  def bind(self, bound):
    super().bind(bound)
    self._xy_adr = [(bound.joint_qpos(f"button_{c}_x"), bound.joint_qpos(f"button_{c}_y"))
                    for c in COLOURS]
    self._press_adr = jnp.array([bound.joint_qpos(f"button_{c}_press") for c in COLOURS])
    self._base_body = jnp.array([bound.body(f"button_{c}") for c in COLOURS])

  # ---------------------------------------------------------------------------------------------
  def initialize(self, rng, qpos, variation):
    cfg = self.config
    n = len(COLOURS)
    k_perm, k_x, k_y = jax.random.split(rng, 3)
    slot_y = (jnp.arange(n) - (n - 1) / 2) * cfg["spacing"]
    slot_of_colour = jax.random.permutation(k_perm, n)
    ys = slot_y[slot_of_colour] + base.uniform(k_y, -cfg["jitter_y"], cfg["jitter_y"], (n,))
    xs = base.uniform(k_x, cfg["x_range"][0], cfg["x_range"][1], (n,))
    for i, (ax, ay) in enumerate(self._xy_adr):
      qpos = qpos.at[ax].set(xs[i]).at[ay].set(ys[i])
    return qpos, {"pressed": jnp.zeros(n, bool)}

  def pressed_now(self, data) -> jax.Array:
    """bool [4]: which caps are pushed down past the threshold in this physics state."""
    return data.qpos[self._press_adr] < -self.config["press_threshold"]

  def update(self, data, info):
    return {**info["task"], "pressed": info["task"]["pressed"] | self.pressed_now(data)}

  def named(self, variation) -> jax.Array:
    """bool [4]: the buttons the instruction of `variation` names."""
    pairs = jnp.array(PAIRS)[variation]
    return jnp.zeros(len(COLOURS), bool).at[pairs].set(True)

  def success(self, data, info):
    pressed, named = info["task"]["pressed"], self.named(info["variation"])
    return jnp.all(pressed == named)

  # ---------------------------------------------------------------------------------------------
  def expert_action(self, data, info, k):
    cfg = self.config
    a, b = jnp.array(PAIRS)[info["variation"]]
    xy = data.xpos[self._base_body, :2]                                # [4, 2]
    swap = xy[a, 1] > xy[b, 1]                                         # right arm gets the smaller y
    right, left = jnp.where(swap, b, a), jnp.where(swap, a, b)
    targets = xy[jnp.array([right, left])]                             # [2, 2]
    cap_top = scene_lib.TABLE_HEIGHT + _CAP_TOP
    heights = jnp.array([cap_top + cfg["approach"], cap_top - cfg["press_depth"],
                         cap_top + cfg["approach"]])
    z = heights[jnp.clip(k, 0, 2)]
    pos = jnp.concatenate([targets, jnp.full((2, 1), z)], axis=-1)
    quat = jnp.stack([base.top_down_quat(jnp.pi / 2), base.top_down_quat(-jnp.pi / 2)])
    ignore = jnp.where(k == 0, 0.0, 1.0)                               # lifted path, then straight
    return controller_lib.make_action(pos, quat, jnp.zeros(2), jnp.full(2, ignore))
