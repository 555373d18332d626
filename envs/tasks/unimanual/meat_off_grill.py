"""`meat_off_grill`: "take the {chicken/steak} off the grill" (RLBench meat_off_grill). Unimanual.

Scene: a grill on the table (a fixture on placement joints, see _arm_frame): a block whose top is the
grate, a low rim around the grate (so a shove does not push the meat over the edge: it has to be
lifted), and an open hood at the back. On the grate lie two pieces of meat, both free, graspable
`object`s: `chicken` (a capsule, a drumstick) and `steak` (a flat box), long axes front-back, in two
slots left and right whose assignment is random per episode, each jittered in position and yaw.

The grate is 0.34 m wide: an open finger reaches 56 mm (40 mm opening + 16 mm finger) out of the meat's
centre, a meat lies up to 85 mm out of the grate's centre, and the rim's inner face is 158 mm out. With a
0.30 m grate (until 2026-12-21) an outer finger could come down on the rim: the hand stopped 4 mm high,
the closing fingers shoved the chicken against the rim and sank 10 mm into it.

Placement: the grill's centre jitters in x, y (`centre_x`, `centre_y`, layout frame) and its yaw by
+- `yaw_jitter` around facing the acting arm.

Variations (2): 0 chicken, 1 steak.

Success: the named meat is off the grill: lying on the table top (its centre below table +
`max_height` and above the table top), held by no gripper now, and taken off by one (a gripper has held
it during the episode: task state `lifted`, per meat). Taking the other piece off does not count. The
"taken by a gripper" part is ours: without it random keyframes knock a meat off the grate onto the
table in 11% of episodes (32 seeds per meat, 2026-12-21).

Expert (4 keyframes, from the meat's current pose):
  0. above the meat, gripper open, top-down, TCP x along the meat (fingers across it), lifted path;
  1. straight down (TCP `grasp_depth` below the meat's centre) and close: weld;
  2. carry it (lifted path, over the rim) so that its centre is `drop_height` above the table
     `drop_distance` in front of the grill (towards the arm), the hand's pose relative to the meat
     measured now (like RLBench's waypoints relative to a grasped object);
  3. open: the meat drops onto the table.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from envs import robot
from envs import scene as scene_lib
from envs.tasks import base
from envs.tasks.unimanual import _arm_frame

T = scene_lib.TABLE_HEIGHT
MEATS = ("chicken", "steak")

# Grill geometry (grill frame: origin on the table under the grate's centre, x across, -y to the arm).
_GRILL_HALF = (0.17, 0.11)   # wide enough that an open finger never lands on the rim (below)
_GRATE = 0.08            # grate height above the table
_RIM = 0.025             # rim height above the grate
_WALL = 0.006            # rim half thickness
_CHICKEN = (0.02, 0.035)           # capsule radius, half length of the axis
_STEAK = (0.05, 0.032, 0.012)      # box half extents (long axis x)
_SLOT_X = 0.07
_HALF_HEIGHT = {"chicken": _CHICKEN[0], "steak": _STEAK[2]}


@base.register
class MeatOffGrill(base.Task):
  name = "meat_off_grill"
  kind = "unimanual"
  num_expert_steps = 4

  @classmethod
  def default_config(cls):
    return {
        "acting_arm": None,          # see _arm_frame.acting_arm (None: the env's, else right)
        "centre_x": (0.14, 0.26),    # layout frame
        "centre_y": (0.04, 0.1),
        "yaw_jitter": 0.2,
        "slot_jitter": 0.015,        # meat position jitter on the grate (m)
        "meat_yaw_jitter": 0.25,
        "max_height": 0.05,          # success: meat centre below table + this
        # expert
        "approach": 0.1,
        "grasp_depth": 0.004,        # TCP this far below the meat's centre
        "drop_distance": 0.13,       # in front of the grill's front edge
        "drop_height": 0.012,        # meat bottom above the table when released
    }

  def instructions(self):
    return tuple(f"take the {m} off the grill" for m in MEATS)

  # ---------------------------------------------------------------------------------------------
  def assets(self):
    gx, gy = _GRILL_HALF
    rim_z, rim_hz = _GRATE + _RIM / 2, _RIM / 2
    body_rgba, grate_rgba = 'rgba="0.18 0.18 0.2 1"', 'rgba="0.35 0.35 0.37 1"'
    rims = "".join(
        f'<geom name="grill_rim{i}" class="furniture" type="box" pos="{px:g} {py:g} {rim_z:g}" '
        f'size="{sx:g} {sy:g} {rim_hz:g}" {body_rgba}/>'
        for i, (px, py, sx, sy) in enumerate((
            (0, -gy + _WALL, gx, _WALL), (0, gy - _WALL, gx, _WALL),
            (-gx + _WALL, 0, _WALL, gy - 2 * _WALL), (gx - _WALL, 0, _WALL, gy - 2 * _WALL))))
    bars = "".join(
        f'<geom name="grill_bar{i}" class="visual" type="box" pos="{x:g} 0 {_GRATE - 0.002:g}" '
        f'size="0.004 {gy - 2 * _WALL:g} 0.0025" {grate_rgba}/>'
        for i, x in enumerate(np.linspace(-gx + 0.03, gx - 0.03, 9)))
    r, h = _CHICKEN
    sx, sy, sz = _STEAK
    body = f"""
    <body name="grill" pos="0 0 {T}">
      {_arm_frame.placement_joints("grill")}
      <geom name="grill_block" class="furniture" type="box" pos="0 0 {_GRATE / 2:g}"
            size="{gx:g} {gy:g} {_GRATE / 2:g}" mass="10" {body_rgba}/>
      {rims}{bars}
      <geom name="grill_hood" class="furniture" type="box" pos="0 {gy + 0.012:g} {_GRATE + 0.09:g}"
            size="{gx:g} 0.012 0.09" mass="2" {body_rgba}/>
    </body>
    <body name="chicken" pos="0.1 0 {T + 0.3}">
      <freejoint/>
      <geom name="chicken_geom" class="object" type="capsule" fromto="{-h:g} 0 0 {h:g} 0 0" size="{r:g}"
            rgba="0.82 0.55 0.3 1"/>
    </body>
    <body name="steak" pos="0.3 0 {T + 0.3}">
      <freejoint/>
      <geom name="steak_geom" class="object" type="box" size="{sx:g} {sy:g} {sz:g}" rgba="0.55 0.16 0.12 1"/>
    </body>"""
    return scene_lib.TaskAssets(worldbody=body, graspable=MEATS)

  def bind(self, bound):
    super().bind(bound)
    self.frame = _arm_frame.arm_frame(self, bound)
    self._placement = _arm_frame.placement_qpos(bound, "grill")
    self._meat_qpos = [bound.free_qpos(m) for m in MEATS]
    self._meat = jnp.array([bound.body(m) for m in MEATS])
    self._grill = bound.body("grill")
    self._tcp = int(bound.index.tcp_site[robot.ARMS.index(self.frame.arm)])

  # ---------------------------------------------------------------------------------------------
  def initialize(self, rng, qpos, variation):
    c = self.config
    k = jax.random.split(rng, 7)
    centre = jnp.array([base.uniform(k[0], *c["centre_x"]), base.uniform(k[1], *c["centre_y"])])
    yaw_layout = base.uniform(k[2], -c["yaw_jitter"], c["yaw_jitter"])
    centre_w, yaw = self.frame.xy(centre), self.frame.yaw(yaw_layout)
    qpos = _arm_frame.set_placement(qpos, self._placement, centre_w, _arm_frame.wrap(yaw))
    rot = _arm_frame.rotz(yaw)[:2, :2]
    slot_x = jnp.where(jax.random.bernoulli(k[3]), 1.0, -1.0) * jnp.array([_SLOT_X, -_SLOT_X])
    jitter = base.uniform(k[4], -c["slot_jitter"], c["slot_jitter"], (2, 2))
    meat_yaw = yaw + jnp.pi / 2 + base.uniform(k[5], -c["meat_yaw_jitter"], c["meat_yaw_jitter"], (2,))
    for i, m in enumerate(MEATS):
      local = jnp.array([slot_x[i], 0.0]) + jitter[i]
      xy = centre_w + rot @ local
      pose = jnp.concatenate([xy, jnp.array([T + _GRATE + _HALF_HEIGHT[m]]), base.yaw_quat(meat_yaw[i])])
      qpos = qpos.at[self._meat_qpos[i]:self._meat_qpos[i] + 7].set(pose)
    return qpos, {"lifted": jnp.zeros(len(MEATS), bool)}

  def update(self, data, info):
    held_now = jnp.any(info["held"][:, None] == jnp.arange(len(MEATS))[None, :], axis=0)
    return {**info["task"], "lifted": info["task"]["lifted"] | held_now}

  def success(self, data, info):
    v = info["variation"]
    z = data.xpos[self._meat[v], 2]
    on_table = (z > T) & (z < T + self.config["max_height"])
    return on_table & jnp.all(info["held"] != v) & info["task"]["lifted"][v]

  # ---------------------------------------------------------------------------------------------
  def expert_action(self, data, info, k):
    c = self.config
    v = info["variation"]
    meat = data.xpos[self._meat[v]]
    meat_x = data.xmat[self._meat[v]].reshape(3, 3)[:, 0]
    yaw = _arm_frame.closest_equivalent_yaw(jnp.arctan2(meat_x[1], meat_x[0]),
                                            self.frame.yaw(_arm_frame.NATURAL_YAW))
    down = base.top_down_quat(yaw)
    grasp = meat - jnp.array([0.0, 0.0, c["grasp_depth"]])
    # Drop point: straight out of the grill's front edge from where the meat lies now.
    grill_rot = data.xmat[self._grill].reshape(3, 3)
    front = -grill_rot[:, 1]
    grill_centre = data.xpos[self._grill]
    depth_now = jnp.dot(meat - grill_centre, front)
    half = jnp.array([_HALF_HEIGHT[m] for m in MEATS])[v]
    drop = meat + (_GRILL_HALF[1] + c["drop_distance"] - depth_now) * front
    drop = drop.at[2].set(T + half + c["drop_height"])
    tcp = data.site_xpos[self._tcp]
    tcp_quat = robot.mat_to_quat(data.site_xmat[self._tcp].reshape(3, 3))
    carry = drop + (tcp - meat)
    pos = jnp.stack([grasp + jnp.array([0.0, 0.0, c["approach"]]), grasp, carry, tcp])[jnp.clip(k, 0, 3)]
    quat = jnp.where(k <= 1, down, tcp_quat)
    grip = jnp.where((k == 0) | (k >= 3), 1.0, 0.0)
    ignore = jnp.where((k == 0) | (k == 2), 0.0, 1.0)
    return _arm_frame.arm_action(pos, quat, grip, ignore)
