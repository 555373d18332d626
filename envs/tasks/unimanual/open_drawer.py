"""`open_drawer`: "open the {top/middle/bottom} drawer" (RLBench open_drawer). Unimanual.

Scene: a chest of three drawers on the table (a fixture on placement joints, see _arm_frame). The
carcass is one solid box; each drawer is a front plate (with a visual tray behind it) on a slide joint
along the chest's outward normal, range [0, `max_open`], lightly damped, and carries a vertical bar
handle (a capsule standing off the front on two posts) that the gripper grasps: `drawer_{name}_handle`
is a graspable body fixed to its drawer. The chest faces the acting arm diagonally (its front normal
points back towards the arm and to the arm's left, `facing` in the layout frame): the gripper then
reaches the handles with a horizontal approach the arm's IK takes easily (straight ahead of the base
is awkward for a Panda's wrist).

Placement: the chest's front centre jitters in x, y (`front_x`, `front_y`) and its yaw by +- `yaw_jitter`.

Variations (3): which drawer to open: 0 top, 1 middle, 2 bottom.

Success: the named drawer is out by at least `open_threshold` (its slide joint; the other drawers are
not checked, like RLBench; opening a wrong drawer leaves the named one closed and fails) and a gripper
holds its handle. The hold is ours, not RLBench's (its condition is the joint alone): random keyframes
of our stiff, torque-unlimited arms knock a lightly damped drawer out to its stop, 25% of episodes on
the joint alone (32 seeds per drawer, 2026-12-21), none of them holding a handle (48 episodes
inspected). turn_tap has the same rule for the same reason.

Expert (3 keyframes, like RLBench's waypoints, from the handle's current pose):
  0. pre-grasp `approach` m in front of the handle, gripper open, horizontal approach along the drawer's
     inward direction, fingers across the bar (straight joint path);
  1. straight to the bar (fingertips `grasp_depth` beyond its axis) and close: the handle is welded to
     the hand;
  2. pull straight out along the drawer's axis until the drawer is `pull_to` out.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from envs import robot
from envs import scene as scene_lib
from envs.tasks import base
from envs.tasks.unimanual import _arm_frame
from envs.tasks.unimanual import _chest

T = scene_lib.TABLE_HEIGHT
DRAWERS = _chest.DRAWERS


@base.register
class OpenDrawer(base.Task):
  name = "open_drawer"
  kind = "unimanual"
  num_expert_steps = 3

  @classmethod
  def default_config(cls):
    return {
        "acting_arm": None,            # see _arm_frame.acting_arm (None: the env's, else right)
        "front_x": (0.27, 0.33),       # layout frame: chest front centre
        "front_y": (0.0, 0.06),
        "facing": -2.36,               # layout-frame yaw of the front's outward normal (-135 deg)
        "yaw_jitter": 0.2,
        "max_open": 0.2,               # drawer travel
        "open_threshold": 0.12,        # success: the named drawer out by this much
        "drawer_damping": 5.0,
        # expert
        "approach": 0.1,               # pre-grasp distance in front of the handle
        "grasp_depth": 0.015,          # TCP (fingertips) this far beyond the bar's axis: the bar
                                       # sits well inside the fingers while the drawer lags
        "pull_to": 0.17,               # pull the drawer out to this
    }

  def instructions(self):
    return tuple(f"open the {d} drawer" for d in DRAWERS)

  # ---------------------------------------------------------------------------------------------
  def assets(self):
    c = self.config
    if not 0 < c["open_threshold"] < c["pull_to"] <= c["max_open"]:
      raise ValueError(f"open_drawer: need 0 < open_threshold < pull_to <= max_open, got "
                       f"{c['open_threshold']}, {c['pull_to']}, {c['max_open']}")
    fx, _, fz = _chest.FRONT_HALF
    wood = _chest.WOOD

    def tray(name):   # visual only: nothing goes into these drawers
      return f"""
        <geom name="drawer_{name}_bottom" class="visual" type="box" pos="0 {0.11:g} {-fz + 0.005:g}"
              size="{fx - 0.01:g} 0.11 0.005" mass="0.1" {wood}/>
        <geom name="drawer_{name}_side_l" class="visual" type="box" pos="{-fx + 0.006:g} 0.11 {-0.01:g}"
              size="0.006 0.11 {fz - 0.01:g}" mass="0.05" {wood}/>
        <geom name="drawer_{name}_side_r" class="visual" type="box" pos="{fx - 0.006:g} 0.11 {-0.01:g}"
              size="0.006 0.11 {fz - 0.01:g}" mass="0.05" {wood}/>"""

    body = _chest.chest_body(T, c["max_open"], c["drawer_damping"], tray)
    return scene_lib.TaskAssets(worldbody=body, graspable=_chest.HANDLES)

  def bind(self, bound):
    super().bind(bound)
    self.frame = _arm_frame.arm_frame(self, bound)
    self._placement = _arm_frame.placement_qpos(bound, "chest")
    self._slide_adr = jnp.array([bound.joint_qpos(j) for j in _chest.SLIDES])
    self._handle = jnp.array([bound.body(b) for b in _chest.HANDLES])
    self._chest = bound.body("chest")
    self._tcp = int(bound.index.tcp_site[robot.ARMS.index(self.frame.arm)])

  # ---------------------------------------------------------------------------------------------
  def initialize(self, rng, qpos, variation):
    c = self.config
    k_x, k_y, k_yaw = jax.random.split(rng, 3)
    front = jnp.array([base.uniform(k_x, *c["front_x"]), base.uniform(k_y, *c["front_y"])])
    facing = c["facing"] + base.uniform(k_yaw, -c["yaw_jitter"], c["yaw_jitter"])
    # The chest frame's -y is the front's outward normal: chest yaw = facing + pi/2.
    yaw = self.frame.yaw(facing + jnp.pi / 2)
    qpos = _arm_frame.set_placement(qpos, self._placement, self.frame.xy(front), _arm_frame.wrap(yaw))
    return qpos, {}

  def opening(self, data) -> jax.Array:
    """How far each drawer (top, middle, bottom) is out [3] (m)."""
    return data.qpos[self._slide_adr]

  def success(self, data, info):
    v = info["variation"]
    return (self.opening(data)[v] >= self.config["open_threshold"]) & jnp.any(info["held"] == v)

  # ---------------------------------------------------------------------------------------------
  def expert_action(self, data, info, k):
    c = self.config
    v = info["variation"]
    handle = data.xpos[self._handle[v]]
    rot = data.xmat[self._chest].reshape(3, 3)
    out = -rot[:, 1]                                   # the drawers' outward direction (horizontal)
    # Fingers across the bar, the finger axis a quarter turn to the left of the approach (the wrist
    # pose this arm's IK reaches from home everywhere in front of the chest; the other sign is not).
    approach = -out
    quat = _arm_frame.frame_quat(approach, jnp.array([-approach[1], approach[0], 0.0]))
    # The pull moves the TCP from where it holds the handle now (the weld keeps that offset).
    tcp = data.site_xpos[self._tcp]
    tcp_quat = robot.mat_to_quat(data.site_xmat[self._tcp].reshape(3, 3))
    to_go = c["pull_to"] - self.opening(data)[v]
    grasp = handle - c["grasp_depth"] * out
    targets = jnp.stack([handle + c["approach"] * out, grasp, tcp + to_go * out])
    pos = targets[jnp.clip(k, 0, 2)]
    quat = jnp.where(k >= 2, tcp_quat, quat)
    grip = jnp.where(k == 0, 1.0, 0.0)
    return _arm_frame.arm_action(pos, quat, grip, 1.0)
