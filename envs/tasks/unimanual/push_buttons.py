"""`push_buttons`: "push the {a} button[, then the {b} button[, then the {c} button]]" (RLBench
push_buttons). Unimanual.

Scene: three push buttons of distinct colours (red, green, blue) on the table in front of the acting
arm. A button is a dark housing - a base plate and a collar of four walls around a square hole - on
placement joints (see _arm_frame: heavily damped x/y slides and a yaw hinge, so a shove moves it by
millimetres), and a coloured cap inside the hole on a vertical slide joint with a preloaded spring: the
cap rests against its upper stop `_RECESS` below the rim, travels `travel` down when pushed and pops
back when released. All parts are `furniture`. The cap is recessed so that it takes the closed
fingertips (which fit into the hole) to press it; a palm or the side of a hand lands on the rim.

Placement: three slots in a row across the arm's view (layout x) at `slot_x`, the row at `row_y`
(layout frame); each button jitters by +- `jitter` in x and y and in yaw by +- `yaw_jitter`; which colour
sits in which slot is a random permutation per episode.

Variations (15): every ordered sequence of 1, 2 or 3 distinct colours (`SEQUENCES[v]`): first the 3
single buttons, then the 6 ordered pairs, then the 6 orderings of all three.

Task state (latched by `update` after every keyframe): `first[i]` = the keyframe (1-based step count)
at which button i was first seen pressed (cap more than `press_threshold` below its rest position),
-1 while it has not been. Presses that begin and end within one keyframe's motion are not seen.

Success: exactly the named buttons have been pressed (an unnamed button pressed FAILS the episode for
good, like press_buttons: otherwise pushing every button would solve every variation), each in its own
keyframe, in the named order (strictly increasing first-press keyframes).

Expert (2 keyframes per named button, 6 at most; from the buttons' current poses):
  2i.   above button i's cap (`approach` m), gripper closing, lifted joint path;
  2i+1. straight down to `press_depth` below the cap's rest top: the press is latched here.
After the last named button (never reached: the episode has succeeded) it lifts straight up.
"""
from __future__ import annotations

import itertools

import jax
import jax.numpy as jnp

from envs import robot
from envs import scene as scene_lib
from envs.tasks import base
from envs.tasks.unimanual import _arm_frame

T = scene_lib.TABLE_HEIGHT
COLOURS = ("red", "green", "blue")
SEQUENCES = tuple(s for n in (1, 2, 3) for s in itertools.permutations(range(len(COLOURS)), n))
MAX_SEQUENCE = 3

# Geometry (metres, heights above the table top): base plate, collar around a square hole, cap inside.
_OUTER = 0.04            # half width of plate and collar
_PLATE_TOP = 0.01
_RIM = 0.045             # collar top
_CAP_HALF_Z = 0.008
_RECESS = 0.003
_CAP_TOP = _RIM - _RECESS   # rest height of the cap top


def instruction(sequence) -> str:
  names = [COLOURS[i] for i in sequence]
  return "push the " + ", then the ".join(f"{n} button" for n in names)


@base.register
class PushButtons(base.Task):
  name = "push_buttons"
  kind = "unimanual"
  num_expert_steps = 2 * MAX_SEQUENCE

  @classmethod
  def default_config(cls):
    return {
        "acting_arm": None,          # see _arm_frame.acting_arm (None: the env's, else right)
        "slot_x": (0.06, 0.2, 0.34),  # layout frame: the three slots along x
        "row_y": (-0.1, -0.02),      # the row's y (uniform, one per episode)
        "jitter": 0.015,             # +- per button, x and y
        "yaw_jitter": 0.3,
        "travel": 0.015,             # cap stroke
        "press_threshold": 0.01,     # how far down a cap must be to count as pressed
        "spring_stiffness": 150.0,   # N/m; preloaded by travel / 2 against the upper stop
        "cap_half": 0.026,           # a fingertip half a voxel (5 mm) off centre still lands on it
        "hole_half": 0.03,
        # expert
        "press_depth": 0.014,        # push the cap top this far below its rest height
        "approach": 0.06,            # pre-press height above the cap top
    }

  def instructions(self):
    return tuple(instruction(s) for s in SEQUENCES)

  # ---------------------------------------------------------------------------------------------
  def assets(self):
    c = self.config
    if not c["cap_half"] < c["hole_half"] < _OUTER:
      raise ValueError(f"push_buttons: need cap_half < hole_half < {_OUTER}, got {c['cap_half']}, "
                       f"{c['hole_half']}")
    max_travel = _CAP_TOP - 2 * _CAP_HALF_Z - _PLATE_TOP
    if not 0 < c["press_threshold"] < c["travel"] <= max_travel:
      raise ValueError(f"push_buttons: need 0 < press_threshold < travel <= {max_travel:g}, got "
                       f"{c['press_threshold']}, {c['travel']}")
    if len(c["slot_x"]) != len(COLOURS):
      raise ValueError(f"push_buttons: slot_x needs {len(COLOURS)} entries, got {c['slot_x']}")
    hole, wall = c["hole_half"], (_OUTER - c["hole_half"]) / 2
    wall_z, wall_hz = (_PLATE_TOP + _RIM) / 2, (_RIM - _PLATE_TOP) / 2
    dark = 'rgba="0.2 0.2 0.22 1"'
    bodies = []
    for col in COLOURS:
      walls = "".join(
          f'<geom name="button_{col}_wall{i}" class="furniture" type="box" pos="{px:g} {py:g} {wall_z:g}" '
          f'size="{sx:g} {sy:g} {wall_hz:g}" {dark}/>'
          for i, (px, py, sx, sy) in enumerate((
              (0, hole + wall, _OUTER, wall), (0, -hole - wall, _OUTER, wall),
              (hole + wall, 0, wall, hole), (-hole - wall, 0, wall, hole))))
      bodies.append(f"""
    <body name="button_{col}" pos="0 0 {T}">
      {_arm_frame.placement_joints(f"button_{col}")}
      <geom name="button_{col}_plate" class="furniture" type="box" pos="0 0 {_PLATE_TOP / 2:g}"
            size="{_OUTER:g} {_OUTER:g} {_PLATE_TOP / 2:g}" mass="0.5" {dark}/>{walls}
      <body name="button_{col}_cap" pos="0 0 {_CAP_TOP - _CAP_HALF_Z:g}">
        <joint name="button_{col}_press" type="slide" axis="0 0 1" range="{-c['travel']:g} 0"
               stiffness="{c['spring_stiffness']:g}" springref="{c['travel'] / 2:g}" damping="3"/>
        <geom name="button_{col}_cap_geom" class="furniture" type="box"
              size="{c['cap_half']:g} {c['cap_half']:g} {_CAP_HALF_Z:g}" mass="0.02" rgba="{base.NAMED_RGBA[col]}"/>
      </body>
    </body>""")
    return scene_lib.TaskAssets(worldbody="".join(bodies))

  def bind(self, bound):
    super().bind(bound)
    self.frame = _arm_frame.arm_frame(self, bound)
    self._placement = [_arm_frame.placement_qpos(bound, f"button_{c}") for c in COLOURS]
    self._press_adr = jnp.array([bound.joint_qpos(f"button_{c}_press") for c in COLOURS])
    self._button = jnp.array([bound.body(f"button_{c}") for c in COLOURS])
    self._tcp = int(bound.index.tcp_site[robot.ARMS.index(self.frame.arm)])

  # ---------------------------------------------------------------------------------------------
  def initialize(self, rng, qpos, variation):
    c = self.config
    n = len(COLOURS)
    k_perm, k_row, k_xy, k_yaw = jax.random.split(rng, 4)
    slot_of_colour = jax.random.permutation(k_perm, n)
    row = base.uniform(k_row, *c["row_y"])
    jitter = base.uniform(k_xy, -c["jitter"], c["jitter"], (n, 2))
    yaws = base.uniform(k_yaw, -c["yaw_jitter"], c["yaw_jitter"], (n,))
    for i, adr in enumerate(self._placement):
      xy = jnp.stack([jnp.asarray(c["slot_x"])[slot_of_colour[i]], row]) + jitter[i]
      qpos = _arm_frame.set_placement(qpos, adr, self.frame.xy(xy), _arm_frame.wrap(self.frame.yaw(yaws[i])))
    return qpos, {"first": -jnp.ones(n, jnp.int32)}

  def pressed_now(self, data) -> jax.Array:
    """bool [3]: which caps are pushed down past the threshold in this physics state."""
    return data.qpos[self._press_adr] < -self.config["press_threshold"]

  def update(self, data, info):
    first = info["task"]["first"]
    first = jnp.where((first < 0) & self.pressed_now(data), info["step"], first)
    return {**info["task"], "first": first.astype(jnp.int32)}

  @staticmethod
  def sequence(variation):
    """(colour indices [3] padded with -1, length) of the sequence `variation` names."""
    table = jnp.array([list(s) + [-1] * (MAX_SEQUENCE - len(s)) for s in SEQUENCES], jnp.int32)
    lengths = jnp.array([len(s) for s in SEQUENCES], jnp.int32)
    return table[variation], lengths[variation]

  def success(self, data, info):
    first = info["task"]["first"]
    seq, n = self.sequence(info["variation"])
    named = jnp.zeros(len(COLOURS), bool).at[jnp.where(seq >= 0, seq, len(COLOURS))].set(
        True, mode="drop")
    same_set = jnp.all((first >= 0) == named)
    times = first[jnp.maximum(seq, 0)]
    ordered = jnp.all((times[1:] > times[:-1]) | (jnp.arange(1, MAX_SEQUENCE) >= n))
    return same_set & ordered

  # ---------------------------------------------------------------------------------------------
  def expert_action(self, data, info, k):
    c = self.config
    seq, n = self.sequence(info["variation"])
    i = jnp.clip(k // 2, 0, n - 1)
    target = data.xpos[self._button[seq[i]]]
    cap_top = T + _CAP_TOP
    press = k % 2 == 1
    z = jnp.where(press, cap_top - c["press_depth"], cap_top + c["approach"])
    pos = target.at[2].set(z)
    quat = base.top_down_quat(self.frame.yaw(_arm_frame.NATURAL_YAW))
    ignore = jnp.where(press, 1.0, 0.0)
    # After the last named button: lift straight up from where the hand is.
    done = k >= 2 * n
    tcp = data.site_xpos[self._tcp]
    pos = jnp.where(done, tcp.at[2].set(cap_top + c["approach"]), pos)
    ignore = jnp.where(done, 1.0, ignore)
    return _arm_frame.arm_action(pos, quat, 0.0, ignore)
