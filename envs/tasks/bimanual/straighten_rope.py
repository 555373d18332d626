"""`straighten_rope` (RLBench2 bimanual_straighten_rope): "straighten the rope". A sync task.

The rope is a chain of `num_segments` capsules (`rope0` .. `rope{N-1}`, each `segment_length` long),
each a free body, the end of one tied to the start of the next by a `connect` equality (a ball-socket
constraint). Not a kinematic chain of ball joints: MJX on CPU took 377 ms per step for 11 capsules on
ball joints alone (no contacts, batch 4) against 0.33 ms for 11 free capsules (2026-12-17), and 580 vs
27 ms for the whole scene against bimanual_sweep_to_dustpan's. Its segments collide with the table,
the floor and the grippers (fingers and hands), not with each other (MJX evaluates every allowed pair
at every substep; a rope lying on the table does not cross itself) nor with the arm links. When the
links had no contact with the table, random keyframes sank an arm into it and pressed segments through
the table top, where they stayed, the connects to the segments above stretched (2026-12-22, CPU, the
random-substep test's random policy: seed 26, 58 mm from keyframe 21 to the end; seed 21, 60 mm for
one keyframe); the links touch the table since 2026-12-24. Known, not fixed: a finger can still press
a segment through (seed 27: in keyframe 11, 58 mm stretched to the end; the arms' position servos
have no force limit).

The rope starts crumpled on the table in an S (its heading a sine of amplitude `wave` over one period,
the S or its mirror image at random): its end segments lie on the line between them, along y,
0.16-0.23 m apart. Two square target zones
(visual, on x/y slide joints) lie beyond the ends, the right arm's at -y, the left arm's at +y.

Success: the centre of each end segment (`rope0`, the right arm's, and `rope{N-1}`, the left arm's)
lies inside its zone (in xy) and low on the table (`max_height`): the rope straightened between them.
The grippers may still hold the ends.

Expert (4 keyframes, computed from the current state):
  0. both arms: above their end segments, open, top-down, fingers across the segment (the wrist yaw
     of the two equivalent ones nearest the arm's natural one), joint-space paths;
  1. both straight down to the segments and close: the ends are welded to the hands;
  2. both carry their end over a lifted path to `carry_height` above their zone's centre: the rope is
     pulled straight between the hands;
  3. both straight down to the table and open: the ends are laid in the zones.
"""
from __future__ import annotations

import math

import jax
import jax.numpy as jnp

from envs import controller as controller_lib
from envs import robot
from envs import scene as scene_lib
from envs.tasks import base

T = scene_lib.TABLE_HEIGHT
RIGHT, LEFT = robot.ARMS.index("right"), robot.ARMS.index("left")
# Segments collide with the table, the floor and the grippers only (robot.COLLISION_CLASSES: contype 0,
# so only their own mask counts; not OBJECT: not each other, not BODY_*: not the arm links).
_ROPE_CONTYPE = 0
_ROPE_CONAFFINITY = robot.TABLE | robot.GRIPPER_R | robot.GRIPPER_L | robot.FLOOR
_NATURAL_YAW = (math.pi / 2, -math.pi / 2)   # top-down yaw at which each arm's wrist sits mid-range


@base.register
class StraightenRope(base.Task):
  name = "straighten_rope"
  kind = "bimanual"
  num_expert_steps = 4

  @classmethod
  def default_config(cls):
    return {
        "num_segments": 11,
        "segment_length": 0.04,
        "radius": 0.008,
        "density": 1500.0,
        "joint_damping": 0.004,        # the segments' free joints: damped, with armature (the light
        "joint_armature": 0.0002,      # capsules' tiny inertia is unstable at the 5 ms step without)
        "centre_x": (0.20, 0.26), "centre_y": (-0.02, 0.02),
        "chord_yaw": 0.15,             # jitter of the ends' axis about y
        "wave": (1.3, 1.6),            # amplitude (rad) of the S's heading wave
        "zone_half_size": 0.03,
        "zone_y": (0.16, 0.18),        # |y| of each zone's centre from the rope's centre
        "zone_x": (-0.03, 0.03),       # and x
        "max_height": 0.03,            # success: end segment centres below table + this
        # expert
        "approach": 0.08,
        "grasp_above": 0.005,          # TCP this far above the end segment's axis (inside the capsule)
        "carry_height": 0.05,          # end segment centre above the table at the end of the carry
                                       # (above max_height: carried, not yet laid down)
    }

  def instructions(self):
    return ("straighten the rope",)

  def segment_names(self) -> tuple[str, ...]:
    return tuple(f"rope{i}" for i in range(self.config["num_segments"]))

  # ---------------------------------------------------------------------------------------------
  def assets(self):
    c = self.config
    n, s, r = c["num_segments"], c["segment_length"], c["radius"]
    if n < 3:
      raise ValueError(f"straighten_rope: num_segments must be >= 3, got {n}")
    geom = (f'type="capsule" fromto="0 0 0 {s:g} 0 0" size="{r:g}" density="{c["density"]:g}" '
            f'contype="{_ROPE_CONTYPE}" conaffinity="{_ROPE_CONAFFINITY}" condim="3"')
    rgba = ('rgba="0.85 0.25 0.2 1"', 'rgba="0.9 0.75 0.3 1"')
    # Straight along x in the model (the connects' anchors are computed there); `initialize` lays it out.
    xml = "".join(f"""
    <body name="rope{i}" pos="{0.2 + i * s:g} -0.2 {T + r:g}">
      <joint type="free" damping="{c["joint_damping"]:g}" armature="{c["joint_armature"]:g}"/>
      <geom name="rope{i}_geom" {geom} {rgba[0] if i in (0, n - 1) else rgba[1]}/>
    </body>""" for i in range(n))   # the ends are red
    connects = "".join(f'\n    <connect name="rope{i}_{i + 1}" body1="rope{i}" body2="rope{i + 1}" '
                       f'anchor="{s:g} 0 0"/>' for i in range(n - 1))
    h = c["zone_half_size"]
    zones = "".join(f"""
    <body name="zone_{arm}" pos="0 0 {T + 0.0005:g}">
      <joint name="zone_{arm}_x" type="slide" axis="1 0 0" damping="10"/>
      <joint name="zone_{arm}_y" type="slide" axis="0 1 0" damping="10"/>
      <geom name="zone_{arm}_geom" class="visual" type="box" size="{h:g} {h:g} 0.0005" mass="0.01"
            rgba="0.2 0.7 0.3 1"/>
    </body>""" for arm in robot.ARMS)
    return scene_lib.TaskAssets(worldbody=xml + zones, graspable=("rope0", f"rope{n - 1}"), equality=connects)

  def bind(self, bound):
    super().bind(bound)
    names = self.segment_names()
    self._ends = jnp.array([bound.body(names[0]), bound.body(names[-1])])     # right, left
    self._free = [bound.free_qpos(name) for name in names]
    self._zone_qpos = [(bound.joint_qpos(f"zone_{a}_x"), bound.joint_qpos(f"zone_{a}_y")) for a in robot.ARMS]
    self._zone = jnp.array([bound.body(f"zone_{a}") for a in robot.ARMS])
    self._tcp = bound.index.tcp_site

  # ---------------------------------------------------------------------------------------------
  def initialize(self, rng, qpos, variation):
    c = self.config
    n, s = c["num_segments"], c["segment_length"]
    k = jax.random.split(rng, 8)
    centre = jnp.array([base.uniform(k[0], *c["centre_x"]), base.uniform(k[1], *c["centre_y"])])
    amplitude = base.uniform(k[2], *c["wave"]) * jnp.where(jax.random.bernoulli(k[3]), 1.0, -1.0)
    chord = jnp.pi / 2 + base.uniform(k[4], -c["chord_yaw"], c["chord_yaw"])
    # One period of a sine in the heading: an S whose end segments lie along the chord.
    headings = chord + amplitude * jnp.sin(2 * jnp.pi * jnp.arange(n) / (n - 1))
    steps = s * jnp.stack([jnp.cos(headings), jnp.sin(headings)], axis=-1)
    points = jnp.concatenate([jnp.zeros((1, 2)), jnp.cumsum(steps, axis=0)])   # joint points [n+1, 2]
    points = points + centre - (points[0] + points[-1]) / 2
    for i, adr in enumerate(self._free):     # segment i from joint point i along heading i
      qpos = qpos.at[adr:adr + 7].set(jnp.concatenate([
          points[i], jnp.array([T + c["radius"]]), base.yaw_quat(headings[i])]))
    zone_y = base.uniform(k[5], *c["zone_y"], (2,)) * jnp.array([-1.0, 1.0])   # right at -y
    zone_x = base.uniform(k[6], *c["zone_x"], (2,))
    for arm, (ax, ay) in enumerate(self._zone_qpos):
      qpos = qpos.at[ax].set(centre[0] + zone_x[arm]).at[ay].set(centre[1] + zone_y[arm])
    return qpos, {}

  def end_points(self, data) -> jax.Array:
    """Centres of the two end segments [2, 3] (right's `rope0`, left's last)."""
    half = jnp.array([self.config["segment_length"] / 2, 0.0, 0.0])
    return data.xpos[self._ends] + jnp.einsum("eij,j->ei", data.xmat[self._ends].reshape(2, 3, 3), half)

  def ends_in_zones(self, data) -> jax.Array:
    """bool [2]: each end's centre inside its zone (xy) and low on the table."""
    ends = self.end_points(data)
    inside = jnp.all(jnp.abs(ends[:, :2] - data.xpos[self._zone][:, :2]) <= self.config["zone_half_size"],
                     axis=-1)
    return inside & (ends[:, 2] < T + self.config["max_height"])

  def success(self, data, info):
    return jnp.all(self.ends_in_zones(data))

  # ---------------------------------------------------------------------------------------------
  def expert_action(self, data, info, k):
    c = self.config
    ends = self.end_points(data)
    axis = data.xmat[self._ends].reshape(2, 3, 3)[:, :, 0]
    seg_yaw = jnp.arctan2(axis[:, 1], axis[:, 0])
    # Top-down, TCP x along the segment (fingers across it), the yaw nearest the arm's natural one.
    natural = jnp.asarray(_NATURAL_YAW)
    yaw = natural + jnp.mod(seg_yaw - natural + jnp.pi / 2, jnp.pi) - jnp.pi / 2
    down = jax.vmap(base.top_down_quat)(yaw)
    tcp_rot = data.site_xmat[self._tcp].reshape(2, 3, 3)
    hold = jax.vmap(robot.mat_to_quat)(tcp_rot)
    tcp = data.site_xpos[self._tcp]
    # The hands carry the ends; the TCP keeps its offset from the end's centre (the weld).
    zone = data.xpos[self._zone]
    offset = tcp - ends
    above_zone = zone.at[:, 2].set(T + c["carry_height"]) + offset
    on_table = zone.at[:, 2].set(T + c["radius"]) + offset
    lift = jnp.array([0.0, 0.0, c["approach"]])
    grasp = ends.at[:, 2].add(c["grasp_above"])
    pos = jnp.select([k == 0, k == 1, k == 2], [grasp + lift, grasp, above_zone], on_table)
    quat = jnp.where(k <= 1, down, hold)
    grip = jnp.full(2, jnp.where((k == 0) | (k == 3), 1.0, 0.0))
    ignore = jnp.full(2, jnp.where(k == 2, 0.0, 1.0))
    return controller_lib.make_action(pos, quat, grip, ignore)
