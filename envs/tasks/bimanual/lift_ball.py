"""`lift_ball` (RLBench2 bimanual_lift_ball): "lift the ball". A sync task.

A large, light ball rests on the table in front of the two arms. Both grippers take it from opposite
sides (the right arm from -y, the left from +y), each pointing at the ball's centre from 50 degrees
above its equator, and lift it together.

Grasping: a weld attaches when a closing gripper's TCP lies inside the ball inflated by the ball's
grasp margin (TaskAssets.grasp_margins). The expert puts each TCP `grasp_gap` outside the surface, so
the fingers close on air just over the ball and nothing pushes it before the welds hold (a sphere on a
table rolls away from the lightest touch); the margin (2 cm) accepts that gap. Both welds hold one body
while the arms move in sync.

Success: the ball's centre is at least `lift_height` above its resting height, both grippers hold it
(info["held"] has the ball's slot for both arms), and it is held *between* them: the segment from one
TCP to the other passes through the ball, its centre projecting onto the middle 60% of the segment
(two grasps side by side on its top would not do).

Expert keyframes:
  0. both arms, over lifted paths, to pre-grasp poses 8 cm back along their approach axes, open;
  1. straight in to the grasp poses;
  2. close both grippers (the welds attach);
  3. lift both by half the lift distance, straight up;
  4. lift the rest.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from envs import controller as controller_lib
from envs import robot
from envs import scene as scene_lib
from envs.tasks import base

T = scene_lib.TABLE_HEIGHT


def tilted_quat(yaw, tilt):
  """Gripper orientation: `base.top_down_quat(yaw)`, then turned by `tilt` about its finger axis.

  The approach axis (TCP z) tilts from straight down towards the TCP x axis (cos yaw, sin yaw, 0);
  the fingers keep sliding along (sin yaw, -cos yaw, 0). Composed from quaternions (never from a
  rotation matrix), so it is exact for every yaw.
  """
  turn = jnp.array([jnp.cos(tilt / 2), 0.0, jnp.sin(tilt / 2), 0.0])
  return robot.quat_mul(base.top_down_quat(yaw), turn)


@base.register
class LiftBall(base.Task):
  name = "lift_ball"
  kind = "bimanual"
  num_expert_steps = 5

  @classmethod
  def default_config(cls):
    return {
        "radius": 0.1,
        "density": 100.0,            # a light ball (0.42 kg)
        "ball_x": (0.38, 0.46), "ball_y": (-0.05, 0.05),
        "grasp_margin": 0.02,        # TCP may be this far outside the ball when closing
        "lift_height": 0.15,         # success: ball centre this much above its resting height
        # expert
        "grasp_elevation": 0.87,     # rad (50 deg) above the equator, on each side
        "grasp_gap": 0.005,          # TCP this far outside the surface at the grasp
        "pregrasp_distance": 0.08,   # back off along the approach axis before going in
        "lift": 0.22,                # how far the expert lifts
    }

  def instructions(self):
    return ("lift the ball",)

  def assets(self):
    c = self.config
    body = f"""
    <body name="ball" pos="0.42 0 {T + c['radius']}">
      <freejoint/>
      <geom name="ball_geom" class="object" type="sphere" size="{c['radius']}" density="{c['density']}"
            rgba="0.85 0.45 0.15 1"/>
    </body>"""
    return scene_lib.TaskAssets(worldbody=body, graspable=("ball",),
                                grasp_margins=(c["grasp_margin"],))

  def bind(self, bound):
    super().bind(bound)
    self._ball = bound.body("ball")
    self._ball_qpos = bound.free_qpos("ball")
    self._slot = bound.slot("ball")

  # ---------------------------------------------------------------------------------------------
  def initialize(self, rng, qpos, variation):
    c = self.config
    kx, ky = jax.random.split(rng)
    pos = jnp.array([base.uniform(kx, *c["ball_x"]), base.uniform(ky, *c["ball_y"]), T + c["radius"]])
    qpos = qpos.at[self._ball_qpos:self._ball_qpos + 7].set(
        jnp.concatenate([pos, jnp.array([1.0, 0.0, 0.0, 0.0])]))
    return qpos, {}

  def success(self, data, info):
    c = self.config
    ball = data.xpos[self._ball]
    lifted = ball[2] >= T + c["radius"] + c["lift_height"]
    held = jnp.all(info["held"] == self._slot)
    tcp = data.site_xpos[jnp.asarray(self.bound.index.tcp_site)]
    span = tcp[1] - tcp[0]
    t = (ball - tcp[0]) @ span / jnp.maximum(span @ span, 1e-9)
    off_line = jnp.linalg.norm(ball - tcp[0] - t * span)
    between = (t >= 0.2) & (t <= 0.8) & (off_line < c["radius"])
    return lifted & held & between

  # ---------------------------------------------------------------------------------------------
  def grasp_poses(self, centre):
    """TCP positions [2, 3] and orientations [2, 4] of the two grasps of a ball at `centre`."""
    c = self.config
    el = c["grasp_elevation"]
    side = jnp.array([-1.0, 1.0])                     # right arm on the -y side, left on +y
    dist = c["radius"] + c["grasp_gap"]
    offset = jnp.stack([jnp.zeros(2), side * jnp.cos(el), jnp.full(2, jnp.sin(el))], -1)   # [2, 3]
    pos = centre[None] + dist * offset
    # TCP x axis towards the ball (yaw +-pi/2), tilted so that the approach axis points at its centre.
    quat = jnp.stack([tilted_quat(jnp.pi / 2, jnp.pi / 2 - el), tilted_quat(-jnp.pi / 2, jnp.pi / 2 - el)])
    return pos, quat, -offset

  def expert_action(self, data, info, k):
    c = self.config
    ball = data.xpos[self._ball]
    pos, quat, approach = self.grasp_poses(ball)
    # Keyframes 0-2 aim at the ball where it lies; 3-4 lift from the current TCP poses.
    tcp = data.site_xpos[jnp.asarray(self.bound.index.tcp_site)]
    lift = jnp.where(k == 3, 0.5, 1.0) * c["lift"]
    start_z = T + c["radius"] + (c["radius"] + c["grasp_gap"]) * jnp.sin(c["grasp_elevation"])
    lifted = tcp.at[:, 2].set(start_z + lift)
    target = jnp.select([k == 0, k <= 2], [pos - c["pregrasp_distance"] * approach, pos], lifted)
    grip = jnp.full(2, jnp.where(k <= 1, 1.0, 0.0))
    ignore = jnp.full(2, jnp.where(k == 0, 0.0, 1.0))
    return controller_lib.make_action(target, quat, grip, ignore)
