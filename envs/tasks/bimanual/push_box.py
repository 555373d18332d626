"""`push_box` (RLBench2 bimanual_push_box): "push the box to the red area". A sync task.

A large box (0.15 x 0.30 x 0.12 m) rests on the table between the two arms, at the back (small x); a
red target area (a thin visual plate, no collisions, on x/y/yaw joints so that each episode places it)
lies 0.27-0.33 m ahead of it along the box's heading. Both arms lower their closed grippers behind the
box, one behind each half of its back face, and push it together, side by side, into the area.

Success: the box's whole footprint (its four bottom corners) lies inside the red area, up to
`area_tolerance`, in the area's own frame; and the box is upright and resting on the table (not
tipped over, not lifted).

Expert keyframes (computed from the current box pose, like RLBench's waypoints):
  0. both grippers close and move, over lifted paths, 4 cm behind the box, low over the table, on the
     line `push_dir` from the box's start to the area's centre (kept in the task state);
  1. straight, slowly, up to the box (contact starts without an impact);
  2-5. straight pushes, each re-aimed from the box's current pose at the area's centre (the box
     drifts sideways a few cm per 10 cm pushed) and moving it 40%, 75%, 100%, 100% of the way left.
The hands push with their narrow side (the finger axis lies across the push direction), 2 * 0.12 m
apart: the two hands (0.19 m long) never touch.

Physics note: with the scene's default of 3 Newton iterations (SceneConfig.solver_iterations), the
contacts between the stiff, position-servoed hands and the box do not converge when they start, and
the box is launched (measured: ~0% expert success, boxes metres away); 8 iterations push it cleanly
(100% of 32 seeds). So the task's `scene_defaults` ask for 8, which `envs.load` applies unless the
caller sets scene={"solver_iterations": ...} itself; `bind` warns when a model has fewer.
"""
from __future__ import annotations

import warnings

import jax
import jax.numpy as jnp

from envs import controller as controller_lib
from envs import scene as scene_lib
from envs.tasks import base

T = scene_lib.TABLE_HEIGHT
MIN_SOLVER_ITERATIONS = 8


@base.register
class PushBox(base.Task):
  name = "push_box"
  kind = "bimanual"
  num_expert_steps = 6
  scene_defaults = {"solver_iterations": MIN_SOLVER_ITERATIONS}

  @classmethod
  def default_config(cls):
    return {
        "box_half_size": (0.075, 0.15, 0.06),
        "box_density": 200.0,
        # A slippery box (priority: its friction wins over the table's 0.8), so that hands pushing
        # ~0.1 m above the table slide it instead of tipping it (tipping needs mu * h > half depth).
        "box_friction": 0.4,
        "box_x": (0.0, 0.1), "box_y": (-0.05, 0.05), "box_yaw": (-0.15, 0.15),
        # The area: its centre this far ahead of the box (+x) and to the side; its own yaw.
        "area_half_size": (0.12, 0.19),
        "area_distance": (0.27, 0.31), "area_lateral": (-0.015, 0.015), "area_yaw": (-0.05, 0.05),
        "area_tolerance": 0.01,   # the footprint may stick out of the area by this much
        # expert
        "push_height": 0.025,     # TCP above the table while pushing
        "hand_offset": 0.12,      # each TCP this far to the side of the push line
        "hand_front": 0.025,      # half thickness of the hand along the push direction
        "approach_gap": 0.04,     # free space between hand and box before the push
        "push_fractions": (0.4, 0.75, 1.0, 1.0),   # of the remaining distance, keyframes 2, 3, ...
        "max_steer": 0.1,         # rad: how far a push may turn from the start->area line
        "steer_horizon": 0.2,     # m: steer as if the area were at least this far ahead
    }

  def instructions(self):
    return ("push the box to the red area",)

  def assets(self):
    c = self.config
    hx, hy, hz = c["box_half_size"]
    ax, ay = c["area_half_size"]
    body = f"""
    <body name="box" pos="0.05 0 {T + hz}">
      <freejoint/>
      <geom name="box_geom" class="object" type="box" size="{hx} {hy} {hz}"
            density="{c['box_density']}" friction="{c['box_friction']} 0.02 0.001" priority="1"
            rgba="0.3 0.45 0.75 1"/>
    </body>
    <body name="target_area" pos="0 0 {T + 0.0005}">
      <joint name="target_area_x" type="slide" axis="1 0 0" damping="10"/>
      <joint name="target_area_y" type="slide" axis="0 1 0" damping="10"/>
      <joint name="target_area_yaw" type="hinge" axis="0 0 1" damping="10"/>
      <geom name="target_area_geom" class="visual" type="box" size="{ax} {ay} 0.0005"
            rgba="0.85 0.1 0.1 1"/>
    </body>"""
    return scene_lib.TaskAssets(worldbody=body, graspable=())

  def bind(self, bound):
    super().bind(bound)
    if bound.model.opt.iterations < MIN_SOLVER_ITERATIONS:
      warnings.warn(
          f"push_box needs SceneConfig.solver_iterations >= {MIN_SOLVER_ITERATIONS} (got "
          f"{bound.model.opt.iterations}): with fewer Newton iterations the pushed box is launched; "
          f"load it with scene={{'solver_iterations': {MIN_SOLVER_ITERATIONS}}}", stacklevel=2)
    self._box = bound.body("box")
    self._box_qpos = bound.free_qpos("box")
    self._area_geom = bound.geom("target_area_geom")
    self._area_qpos = [bound.joint_qpos(f"target_area_{j}") for j in ("x", "y", "yaw")]

  # ---------------------------------------------------------------------------------------------
  def initialize(self, rng, qpos, variation):
    c = self.config
    k = jax.random.split(rng, 6)
    box = jnp.array([base.uniform(k[0], *c["box_x"]), base.uniform(k[1], *c["box_y"])])
    yaw = base.uniform(k[2], *c["box_yaw"])
    qpos = qpos.at[self._box_qpos:self._box_qpos + 7].set(
        jnp.concatenate([box, jnp.array([T + c["box_half_size"][2]]), base.yaw_quat(yaw)]))
    # Straight ahead (+x): the pushes then slide the box along the world x axis, the direction in which
    # the table's pyramidal friction cones do not pull it sideways.
    area = box + jnp.array([base.uniform(k[3], *c["area_distance"]), base.uniform(k[4], *c["area_lateral"])])
    area_yaw = base.uniform(k[5], *c["area_yaw"])
    # The area hangs on x/y/yaw joints (no collisions, gravity acts along none of them): it stays.
    for adr, value in zip(self._area_qpos, (area[0], area[1], area_yaw)):
      qpos = qpos.at[adr].set(value)
    # The expert pushes along one fixed line, from the box's start towards the area's centre.
    to_area = area - box
    return qpos, {"push_dir": to_area / jnp.linalg.norm(to_area)}

  def footprint_in_area(self, data) -> jax.Array:
    """[4, 2] bottom corners of the box in the area's frame (x, y)."""
    hx, hy, _ = self.config["box_half_size"]
    corners = jnp.array([[hx, hy, 0.0], [hx, -hy, 0.0], [-hx, hy, 0.0], [-hx, -hy, 0.0]])
    world = data.xpos[self._box][None] + corners @ data.xmat[self._box].T
    area_rot = data.geom_xmat[self._area_geom]
    return ((world - data.geom_xpos[self._area_geom][None]) @ area_rot)[:, :2]

  def success(self, data, info):
    c = self.config
    limit = jnp.asarray(c["area_half_size"]) + c["area_tolerance"]
    inside = jnp.all(jnp.abs(self.footprint_in_area(data)) <= limit)
    upright = data.xmat[self._box][2, 2] > 0.95
    resting = jnp.abs(data.xpos[self._box][2] - (T + c["box_half_size"][2])) < 0.02
    return inside & upright & resting

  # ---------------------------------------------------------------------------------------------
  def expert_action(self, data, info, k):
    c = self.config
    box = data.xpos[self._box]
    rot = data.xmat[self._box]
    goal = data.geom_xpos[self._area_geom][:2]
    # Push direction: before the push the fixed line from the box's start to the area's centre; then
    # re-aimed at the area's centre from wherever the box is (the box drifts sideways a few cm per 10
    # cm pushed), turned at most `max_steer` away from that line.
    u0 = info["task"]["push_dir"]
    to_goal = goal - box[:2]
    along, across = u0 @ to_goal, u0[0] * to_goal[1] - u0[1] * to_goal[0]
    steer = jnp.arctan2(across, jnp.maximum(along, c["steer_horizon"]))
    steer = jnp.where(k >= 2, jnp.clip(steer, -c["max_steer"], c["max_steer"]), 0.0)
    cs, sn = jnp.cos(steer), jnp.sin(steer)
    u = jnp.array([cs * u0[0] - sn * u0[1], sn * u0[0] + cs * u0[1]])
    v = jnp.array([-u[1], u[0]])                                # to the push's left
    dist = jnp.maximum(to_goal @ u, 0.0)                        # still to go along it
    half = jnp.asarray(c["box_half_size"])
    ex, ey = rot[:2, 0], rot[:2, 1]
    # How far the box reaches behind its centre along u: all of it (to stay clear before the push),
    # and the face the hands rest against once it is square to the push.
    support = half[0] * jnp.abs(u @ ex) + half[1] * jnp.abs(u @ ey)
    face = jnp.where(jnp.abs(u @ ex) >= jnp.abs(u @ ey), half[0], half[1])
    fraction = jnp.asarray(c["push_fractions"])[jnp.clip(k - 2, 0, len(c["push_fractions"]) - 1)]
    depth = jnp.select(
        [k == 0, k == 1],
        [-(support + c["hand_front"] + c["approach_gap"]), -(support + c["hand_front"] + 0.003)],
        fraction * dist - face - c["hand_front"])
    lateral = jnp.array([-c["hand_offset"], c["hand_offset"]])  # right arm on the right half
    xy = box[:2][None] + depth * u[None] + lateral[:, None] * v[None]          # [2, 2]
    pos = jnp.concatenate([xy, jnp.full((2, 1), T + c["push_height"])], axis=-1)
    # TCP x axis along the push: the fingers (and the long side of the hand) lie across it.
    yaw = jnp.arctan2(u[1], u[0])
    quat = jnp.stack([base.top_down_quat(yaw), base.top_down_quat(yaw)])
    grip = jnp.zeros(2)
    ignore = jnp.full(2, jnp.where(k == 0, 0.0, 1.0))
    return controller_lib.make_action(pos, quat, grip, ignore)
