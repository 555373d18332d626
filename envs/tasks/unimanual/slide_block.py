"""`slide_block`: "slide the block to {colour} target" (RLBench slide_block_to_color_target). Unimanual.

Scene: a cube (`block`, free, `object`, NOT graspable: it has to be slid) on the table and four square
target areas (visual plates on placement joints, see _arm_frame) of distinct colours around it, one in
each direction (away from the arm, towards it, to its left, to its right) at `target_distance`. Which
colour lies in which direction is a random permutation per episode; the block's position and yaw, the
layout's yaw and each target's distance jitter.

Variations (4): which colour: red, green, blue, yellow.

Success: the block's centre lies within `success_half` of the named target's centre (in the target's
frame; the plate's half size is `target_half`), and the block rests on the table. The block on another
target, or pushed only part of the way, does not count.

Expert (6 keyframes, re-aimed from the block's current pose each time, like push_box):
  0. closed gripper, lifted path, down to just behind the block (`approach_gap`) on the line from the
     target through the block, fingertips `push_height` above the table, TCP x along the push;
  1. straight push so that the block's centre would travel `first_push` of the way to the target;
  2. re-approach (lifted path) behind the block on the line from where it got to;
  3. straight push onto the target's centre;
  4., 5. once more (a correction; usually the episode has succeeded after 3; when the block is within
     `settled` of the centre the hand holds still instead).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from envs import robot
from envs import scene as scene_lib
from envs.tasks import base
from envs.tasks.unimanual import _arm_frame

T = scene_lib.TABLE_HEIGHT
COLOURS = ("red", "green", "blue", "yellow")
_DIRECTIONS = ((1.0, 0.0), (0.0, 1.0), (-1.0, 0.0), (0.0, -1.0))   # layout frame, before the yaw
_FINGER_HALF = 0.01       # closed fingers' half thickness along the TCP x axis


@base.register
class SlideBlock(base.Task):
  name = "slide_block"
  kind = "unimanual"
  num_expert_steps = 6

  @classmethod
  def default_config(cls):
    return {
        "acting_arm": None,            # see _arm_frame.acting_arm (None: the env's, else right)
        "block_half": 0.025,           # half width
        "block_half_height": 0.02,     # lower than wide: fingers pushing high cannot tip it
        "block_density": 1000.0,
        "block_x": (0.16, 0.24),       # layout frame
        "block_y": (-0.11, -0.06),
        "block_yaw": (-0.4, 0.4),
        "layout_yaw": (-0.3, 0.3),
        "target_distance": (0.14, 0.16),   # block centre -> target centre
        "target_half": 0.05,
        "success_half": 0.04,
        # expert
        "push_height": 0.012,          # fingertips above the table (above the colliders' round
                                       # bottoms, so that they cannot wedge under the block)
        "approach_gap": 0.025,
        "first_push": 0.6,             # fraction of the way the first push goes
        "settled": 0.01,               # the correction (4, 5) holds still when this close
    }

  def instructions(self):
    return tuple(f"slide the block to {c} target" for c in COLOURS)

  # ---------------------------------------------------------------------------------------------
  def assets(self):
    c = self.config
    h, hz, th = c["block_half"], c["block_half_height"], c["target_half"]
    if not 0 < c["success_half"] <= th:
      raise ValueError(f"slide_block: need 0 < success_half <= target_half, got {c['success_half']}, {th}")
    targets = "".join(f"""
    <body name="target_{col}" pos="0 0 {T + 0.0005}">
      {_arm_frame.placement_joints(f"target_{col}", damping=10.0)}
      <geom name="target_{col}_geom" class="visual" type="box" size="{th:g} {th:g} 0.0005" mass="0.1"
            rgba="{base.NAMED_RGBA[col]}"/>
    </body>""" for col in COLOURS)
    # The block is drawn as a box, but collides through four vertical capsules in its corners (their
    # envelope is the box, faces touched along two lines): MJX's box-box contacts (3.17) launched a
    # pushed box now and then, which box-capsule contacts do not.
    rc = min(h, hz) / 2
    cx, cz = h - rc, hz - rc
    corners = "".join(
        f'<geom name="block_collider{i}" class="object" type="capsule" fromto="{sx * cx:g} {sy * cx:g} '
        f'{-cz:g} {sx * cx:g} {sy * cx:g} {cz:g}" size="{rc:g}" rgba="1 1 1 0"/>'
        for i, (sx, sy) in enumerate(((1, 1), (1, -1), (-1, 1), (-1, -1))))
    mass = c["block_density"] * 8 * h * h * hz
    body = f"""
    <body name="block" pos="0.2 -0.1 {T + hz:g}">
      <freejoint/>
      <inertial pos="0 0 0" mass="{mass:g}" diaginertia="{mass * (h * h + hz * hz) / 3:g} {mass * (h * h + hz * hz) / 3:g} {mass * 2 * h * h / 3:g}"/>
      <geom name="block_geom" class="visual" type="box" size="{h:g} {h:g} {hz:g}" rgba="0.9 0.9 0.9 1"/>
      {corners}
    </body>{targets}"""
    return scene_lib.TaskAssets(worldbody=body)

  def bind(self, bound):
    super().bind(bound)
    self.frame = _arm_frame.arm_frame(self, bound)
    self._block = bound.body("block")
    self._block_qpos = bound.free_qpos("block")
    self._target_placement = [_arm_frame.placement_qpos(bound, f"target_{c}") for c in COLOURS]
    self._target_geom = jnp.array([bound.geom(f"target_{c}_geom") for c in COLOURS])
    self._tcp = int(bound.index.tcp_site[robot.ARMS.index(self.frame.arm)])

  # ---------------------------------------------------------------------------------------------
  def initialize(self, rng, qpos, variation):
    c = self.config
    k = jax.random.split(rng, 6)
    block = jnp.array([base.uniform(k[0], *c["block_x"]), base.uniform(k[1], *c["block_y"])])
    layout_yaw = base.uniform(k[2], *c["layout_yaw"])
    block_yaw = base.uniform(k[3], *c["block_yaw"])
    qpos = qpos.at[self._block_qpos:self._block_qpos + 7].set(jnp.concatenate([
        self.frame.xy(block), jnp.array([T + c["block_half_height"]]),
        base.yaw_quat(self.frame.yaw(block_yaw))]))
    slot = jax.random.permutation(k[4], len(COLOURS))          # direction of each colour
    dist = base.uniform(k[5], *c["target_distance"], (len(COLOURS),))
    rot = _arm_frame.rotz(layout_yaw)[:2, :2]
    dirs = jnp.asarray(_DIRECTIONS) @ rot.T
    for i, adr in enumerate(self._target_placement):
      xy = block + dist[i] * dirs[slot[i]]
      qpos = _arm_frame.set_placement(qpos, adr, self.frame.xy(xy),
                                      _arm_frame.wrap(self.frame.yaw(layout_yaw)))
    return qpos, {}

  def block_in_target(self, data) -> jax.Array:
    """bool [4]: the block's centre within `success_half` of each target's centre, resting."""
    c = self.config
    pos = data.xpos[self._block]
    inside = _arm_frame.inside_areas(data, pos, self._target_geom, c["success_half"])
    resting = jnp.abs(pos[2] - (T + c["block_half_height"])) < 0.01
    return inside & resting

  def success(self, data, info):
    return self.block_in_target(data)[info["variation"]]

  # ---------------------------------------------------------------------------------------------
  def expert_action(self, data, info, k):
    c = self.config
    h = c["block_half"]
    block = data.xpos[self._block]
    rot = data.xmat[self._block].reshape(3, 3)
    goal = data.geom_xpos[self._target_geom[info["variation"]]][:2]
    to_goal = goal - block[:2]
    dist = jnp.linalg.norm(to_goal)
    u = to_goal / jnp.maximum(dist, 1e-6)
    # The block's extent behind its centre along the push (a corner when it is turned).
    support = h * (jnp.abs(u @ rot[:2, 0]) + jnp.abs(u @ rot[:2, 1]))
    behind = support + _FINGER_HALF
    # Even keyframes: (re-)approach behind the block on the line from the target through it, over a
    # lifted path; odd ones: push straight along that line, the first time part of the way.
    approach = k % 2 == 0
    fraction = jnp.where(k == 1, c["first_push"], 1.0)
    depth = jnp.where(approach, -(behind + c["approach_gap"]), fraction * dist - behind)
    xy = block[:2] + depth * u
    pos = jnp.concatenate([xy, jnp.array([T + c["push_height"]])])
    yaw = _arm_frame.closest_equivalent_yaw(jnp.arctan2(u[1], u[0]), self.frame.yaw(_arm_frame.NATURAL_YAW))
    quat = base.top_down_quat(yaw)
    ignore = jnp.where(approach, 0.0, 1.0)
    # The correction is skipped (the hand holds still) when the block is on the target already.
    hold = (k >= 4) & (dist < c["settled"])
    pos = jnp.where(hold, data.site_xpos[self._tcp], pos)
    quat = jnp.where(hold, robot.mat_to_quat(data.site_xmat[self._tcp].reshape(3, 3)), quat)
    ignore = jnp.where(hold, 1.0, ignore)
    return _arm_frame.arm_action(pos, quat, 0.0, ignore)
