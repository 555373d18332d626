"""`turn_tap`: "turn {left/right} tap" (RLBench turn_tap). Unimanual.

Scene: a tap fixture on the table (on placement joints, see _arm_frame): a base block with a riser and
spout, and two handles, left and right as seen from the acting arm. A handle is a T: a short post with a
cross bar on top; it turns about the vertical axis through its post (a hinge with a stop at 0 and
`max_angle`, damping and friction). At rest both bars lie across the fixture (along its lateral axis);
turning a tap means a quarter turn that makes its bar point front-back: the LEFT tap turns
counter-clockwise seen from above (+z), the RIGHT tap clockwise, both away from the middle. Each
handle (`tap_left_handle`, `tap_right_handle`) is a graspable body.

Placement: the fixture's centre jitters in x, y (`centre_x`, `centre_y`, layout frame) and its yaw by
+- `yaw_jitter` around facing the acting arm.

Variations (2): 0 left tap, 1 right tap.

Success: the named handle has turned by at least `turn_threshold` rad in its opening direction (its
hinge angle; the other tap is not checked, and turning it does not help) and a gripper holds it. The
hold is ours, not RLBench's (its condition is the joint angle alone): our arms are stiff position servos
without torque limits, and random keyframes that swing an arm through a handle knock it round, past the
threshold in 23% of episodes on the angle alone (32 seeds per tap, 2026-12-21); a stiffer hinge does
not stop that (frictionloss 3 / 6 / 10 N m: 6% / 3% / 3%, 64 episodes each).

Expert (4 keyframes, from the handle's current angle):
  0. above the bar's centre, gripper open, top-down, TCP x along the bar (fingers across it), wrist yaw
     of the two equivalent ones chosen so that the whole turn stays inside joint 7's range;
  1. straight down to the bar (TCP on the hinge axis) and close: the handle is welded to the hand;
  2. turn the hand about the vertical (the TCP stays on the axis) so that the tap is half way;
  3. turn on to `turn_to` (closed loop: from the angle reached).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from envs import robot
from envs import scene as scene_lib
from envs.tasks import base
from envs.tasks.unimanual import _arm_frame

T = scene_lib.TABLE_HEIGHT
TAPS = ("left", "right")
_DIRECTION = {"left": 1.0, "right": -1.0}   # turning sense about world +z (the same for both arms)

# Geometry (fixture frame: origin on the table under the base's centre, x to the acting arm's right,
# -y towards the arm).
_BASE_HALF = (0.15, 0.045, 0.03)
_TAP_X = 0.1                  # handles at -x (left) and +x (right)
_SPOUT_Z = 0.128              # the riser ends and the spout runs below the turning hand
_POST_TOP = 0.095             # above the table
_BAR_HALF = (0.045, 0.011, 0.01)   # cross bar (its long axis along the handle body's x)
_BAR_Z = _POST_TOP + _BAR_HALF[2]


@base.register
class TurnTap(base.Task):
  name = "turn_tap"
  kind = "unimanual"
  num_expert_steps = 4

  @classmethod
  def default_config(cls):
    return {
        "acting_arm": None,          # see _arm_frame.acting_arm (None: the env's, else right)
        "centre_x": (0.14, 0.26),    # layout frame
        "centre_y": (0.0, 0.08),
        "yaw_jitter": 0.2,
        "max_angle": 1.9,            # hinge range [0, max_angle] (rad)
        "turn_threshold": 1.3,       # success: the named tap turned this far
        "damping": 0.3,
        "frictionloss": 0.05,
        # expert
        "approach": 0.08,            # pre-grasp height above the bar
        "turn_to": 1.65,
        "wrist_margin": 0.8,         # grasp yaw: this much before the arm's natural yaw
    }

  def instructions(self):
    return tuple(f"turn {t} tap" for t in TAPS)

  # ---------------------------------------------------------------------------------------------
  def assets(self):
    c = self.config
    if not 0 < c["turn_threshold"] < c["turn_to"] <= c["max_angle"]:
      raise ValueError(f"turn_tap: need 0 < turn_threshold < turn_to <= max_angle, got "
                       f"{c['turn_threshold']}, {c['turn_to']}, {c['max_angle']}")
    bx, by, bz = _BASE_HALF
    chrome, dark = 'rgba="0.78 0.8 0.84 1"', 'rgba="0.3 0.32 0.36 1"'
    colour = {"left": 'rgba="0.85 0.2 0.2 1"', "right": 'rgba="0.2 0.35 0.85 1"'}
    handles = []
    for t in TAPS:
      x = -_TAP_X if t == "left" else _TAP_X
      axis = "0 0 1" if _DIRECTION[t] > 0 else "0 0 -1"
      handles.append(f"""
      <body name="tap_{t}_handle" pos="{x:g} 0 0">
        <joint name="tap_{t}_hinge" type="hinge" axis="{axis}" range="0 {c['max_angle']:g}"
               damping="{c['damping']:g}" frictionloss="{c['frictionloss']:g}" armature="0.02"/>
        <geom name="tap_{t}_post" class="visual" type="capsule" fromto="0 0 {2 * bz:g} 0 0 {_POST_TOP:g}"
              size="0.01" mass="0.02" {chrome}/>
        <geom name="tap_{t}_bar" class="furniture" type="box" pos="0 0 {_BAR_Z:g}"
              size="{_BAR_HALF[0]:g} {_BAR_HALF[1]:g} {_BAR_HALF[2]:g}" mass="0.05" {colour[t]}/>
      </body>""")
    body = f"""
    <body name="tap" pos="0 0 {T}">
      {_arm_frame.placement_joints("tap")}
      <geom name="tap_base" class="furniture" type="box" pos="0 0 {bz:g}" size="{bx:g} {by:g} {bz:g}"
            mass="5" {dark}/>
      <geom name="tap_riser" class="furniture" type="capsule" fromto="0 0.015 {2 * bz:g} 0 0.015 {_SPOUT_Z:g}"
            size="0.016" mass="0.3" {chrome}/>
      <geom name="tap_spout" class="visual" type="capsule" fromto="0 0.015 {_SPOUT_Z:g} 0 -0.1 {_SPOUT_Z:g}"
            size="0.013" mass="0.1" {chrome}/>
      {"".join(handles)}
    </body>"""
    return scene_lib.TaskAssets(worldbody=body, graspable=tuple(f"tap_{t}_handle" for t in TAPS))

  def bind(self, bound):
    super().bind(bound)
    self.frame = _arm_frame.arm_frame(self, bound)
    self._placement = _arm_frame.placement_qpos(bound, "tap")
    self._hinge_adr = jnp.array([bound.joint_qpos(f"tap_{t}_hinge") for t in TAPS])
    self._handle = jnp.array([bound.body(f"tap_{t}_handle") for t in TAPS])
    self._tcp = int(bound.index.tcp_site[robot.ARMS.index(self.frame.arm)])

  # ---------------------------------------------------------------------------------------------
  def initialize(self, rng, qpos, variation):
    c = self.config
    k_x, k_y, k_yaw = jax.random.split(rng, 3)
    centre = jnp.array([base.uniform(k_x, *c["centre_x"]), base.uniform(k_y, *c["centre_y"])])
    yaw = self.frame.yaw(base.uniform(k_yaw, -c["yaw_jitter"], c["yaw_jitter"]))
    qpos = _arm_frame.set_placement(qpos, self._placement, self.frame.xy(centre), _arm_frame.wrap(yaw))
    return qpos, {}

  def angles(self, data) -> jax.Array:
    """How far each tap (left, right) has turned in its opening direction [2] (rad)."""
    return data.qpos[self._hinge_adr]

  def success(self, data, info):
    v = info["variation"]
    return (self.angles(data)[v] >= self.config["turn_threshold"]) & jnp.any(info["held"] == v)

  # ---------------------------------------------------------------------------------------------
  def expert_action(self, data, info, k):
    c = self.config
    v = info["variation"]
    direction = jnp.array([_DIRECTION[t] for t in TAPS])[v]
    handle = data.xpos[self._handle[v]]
    bar_x = data.xmat[self._handle[v]].reshape(3, 3)[:, 0]
    bar_yaw = jnp.arctan2(bar_x[1], bar_x[0])
    # Of the two grasp yaws (bar_yaw, bar_yaw + pi), the one closest to "natural minus half the
    # turn" keeps joint 7 near the middle of its range over the whole turn.
    reference = self.frame.yaw(_arm_frame.NATURAL_YAW) - direction * c["wrist_margin"]
    grasp_yaw = _arm_frame.closest_equivalent_yaw(bar_yaw, reference)
    bar = handle + jnp.array([0.0, 0.0, _BAR_Z])
    angle = self.angles(data)[v]
    # Turning keyframes: the hand's current pose rotated about the vertical through the TCP.
    tcp = data.site_xpos[self._tcp]
    tcp_rot = data.site_xmat[self._tcp].reshape(3, 3)
    goal = jnp.where(k <= 2, 0.5 * c["turn_to"], c["turn_to"])
    turn_quat = robot.mat_to_quat(_arm_frame.rotz(direction * (goal - angle)) @ tcp_rot)
    down = base.top_down_quat(grasp_yaw)
    pos = jnp.stack([bar + jnp.array([0.0, 0.0, c["approach"]]), bar, tcp, tcp])[jnp.clip(k, 0, 3)]
    quat = jnp.where(k <= 1, down, turn_quat)
    grip = jnp.where(k == 0, 1.0, 0.0)
    ignore = jnp.where(k == 0, 0.0, 1.0)
    return _arm_frame.arm_action(pos, quat, grip, ignore)
