"""`pick_plate` (RLBench2 bimanual_pick_plate): "pick up the plate". A long-horizon task.

A thin square plate (a 0.20 x 0.20 x 0.008 m box) lies on the table on its foot (a smaller box under
its centre, part of the same body, like a plate's foot ring), so its rim is only 2.2 cm above the
table: too low for a gripper to get a finger under it, and too thin and wide to take from above.
One arm must tilt the plate for the other to grasp it:

  * the RIGHT arm (y < 0) presses the plate's near (-y) edge down with its closed gripper; the plate
    tips over the edge of its foot until the near edge touches the table, and its far (+y) edge rises
    to ~6 cm above the table;
  * the LEFT arm then pinches the raised far edge (approach pitched 54 degrees down towards -y, one
    finger above the plate and one below it; the weld attaches on closing), the right arm lets go,
    and the left arm lifts the plate.
Without the tilt the left hand's lower finger (and the hand) would have to go below the table top.

Success: the plate's centre is at least `lift_height` above the table top (REFERENCE: "plate above a
height"; RLBench2's LiftedCondition) and a gripper holds it (info["held"] has the plate's slot for
either arm, RLBench's grasped object): a plate flung up, or falling, by other contacts is not picked
up. Without the grasp condition random keyframes "succeeded" in 25% of the parked version's test
episodes (2026-12-13).

The scene runs 8 Newton iterations (`scene_defaults`): the right hand presses the plate's edge with
its stiff position servo, and with the scene's default of 3 that contact does not converge: now and
then the plate is launched or the physics diverges (2 of 8 expert episodes failed so, 2026-12-17, CPU).

Expert keyframes (computed from the current state; the press point is fixed at reset):
  0. right: closed, over a lifted path, `approach_height` above the press point (`press_inset` inside
     the near edge); left: waits (two lifted paths across the table at once would cross);
  1. right: straight down to the press height (below the plate's top: it pushes the edge down);
     left: open, over a lifted path, `pregrasp_back` behind its grasp point along the approach, raised;
  2. left: straight into the grasp on the tilted far edge (TCP `grasp_inset` inside the edge, at
     mid-thickness) and close: the weld attaches; the right keeps pressing;
  3. right: straight back (-y) and up, off the plate; the left holds;
  4. left: straight up by `lift`.

The class is written for any "tilt the slab, pinch its raised edge" task: a subclass changes the
assets and the slab's dimensions and keeps the expert (pick_laptop.py is one).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from envs import controller as controller_lib
from envs import robot
from envs import scene as scene_lib
from envs.tasks import base

T = scene_lib.TABLE_HEIGHT


@base.register
class PickPlate(base.Task):
  name = "pick_plate"
  kind = "bimanual"
  num_expert_steps = 5
  slab_body = "plate"          # the body that is tilted, grasped and lifted
  # The pressing hand's contact needs them (see the module docstring; as push_box's box).
  scene_defaults = {"solver_iterations": 8}

  @classmethod
  def default_config(cls):
    return {
        "plate_half_size": (0.10, 0.10, 0.004),
        "foot_half_size": (0.035, 0.035, 0.011),
        "x": (0.18, 0.28), "y": (-0.03, 0.03), "yaw": (-0.25, 0.25),
        "lift_height": 0.15,        # success: plate centre this far above the table top
        # expert
        "press_inset": 0.025,       # press point: this far inside the near edge
        "press_z": 0.012,           # TCP height above the table while pressing (below the plate top)
        "approach_height": 0.07,    # right: above the press point before pressing
        "grasp_inset": 0.02,        # left: TCP this far inside the far edge
        "grasp_pitch": 0.95,        # left: approach pitched this far (rad) below horizontal
        "pregrasp_back": 0.12,      # left: waits this far behind the grasp along the approach ...
        "pregrasp_up": 0.04,        # ... and this much higher
        "retreat": (0.12, 0.12),    # right: lets go, moving this far back (-y) and up
        "lift": 0.18,               # left: lifts the slab by this much (0.22 left the pitched left
                                    # hand's IK 3-4 cm short at some placements, 2026-12-17)
        "grasp_margin": 0.015,
    }

  def instructions(self):
    return ("pick up the plate",)

  # ----- geometry of the slab (overridden by subclasses)
  def slab_half_size(self):
    """Half extents of the grasped slab, centred on the body origin (body frame)."""
    return self.config["plate_half_size"]

  def rest_height(self):
    """z of the body origin at rest."""
    return T + 2 * self.config["foot_half_size"][2] + self.config["plate_half_size"][2]

  def assets(self):
    c = self.config
    px, py, pz = c["plate_half_size"]
    fx, fy, fz = c["foot_half_size"]
    body = f"""
    <body name="plate" pos="0.23 0 {self.rest_height()}">
      <freejoint/>
      <geom name="plate_geom" class="object" type="box" size="{px} {py} {pz}" rgba="0.9 0.9 0.85 1"/>
      <geom name="plate_foot" class="object" type="box" size="{fx} {fy} {fz}" pos="0 0 {-pz - fz}"
            rgba="0.8 0.8 0.75 1"/>
    </body>"""
    return scene_lib.TaskAssets(worldbody=body, graspable=("plate",),
                                grasp_margins=(c["grasp_margin"],))

  def bind(self, bound):
    super().bind(bound)
    self._body = bound.body(self.slab_body)
    self._qpos = bound.free_qpos(self.slab_body)
    self._slot = bound.slot(self.slab_body)

  # ---------------------------------------------------------------------------------------------
  def place(self, rng):
    """(centre xy [2], yaw) of the slab."""
    c = self.config
    k = jax.random.split(rng, 3)
    xy = jnp.array([base.uniform(k[0], *c["x"]), base.uniform(k[1], *c["y"])])
    return xy, base.uniform(k[2], *c["yaw"])

  def initialize(self, rng, qpos, variation):
    xy, yaw = self.place(rng)
    pose = jnp.concatenate([xy, jnp.array([self.rest_height()]), base.yaw_quat(yaw)])
    qpos = qpos.at[self._qpos:self._qpos + 7].set(pose)
    return qpos, self._press_state(xy, yaw)

  def _press_state(self, xy, yaw):
    """The press point (xy) and the slab's yaw at reset, kept for the expert."""
    hy = self.slab_half_size()[1]
    ey = jnp.array([-jnp.sin(yaw), jnp.cos(yaw)])
    return {"press_xy": xy - (hy - self.config["press_inset"]) * ey, "yaw": yaw}

  def lifted(self, data) -> jax.Array:
    return data.xpos[self._body][2] >= T + self.config["lift_height"]

  def success(self, data, info):
    return self.lifted(data) & jnp.any(info["held"] == self._slot)

  # ---------------------------------------------------------------------------------------------
  def grasp_pose(self, data):
    """Left TCP pose (pos [3], rotation [3, 3]) pinching the slab's far (+y) edge as it lies now."""
    c = self.config
    hy = self.slab_half_size()[1]
    pos, rot = data.xpos[self._body], data.xmat[self._body]
    point = pos + rot @ jnp.array([0.0, hy - c["grasp_inset"], 0.0])
    ex = rot[:, 0].at[2].set(0.0)
    ex = ex / jnp.maximum(jnp.linalg.norm(ex), 1e-6)          # the slab's heading (horizontal)
    ey = jnp.array([-ex[1], ex[0], 0.0])
    ez = jnp.array([0.0, 0.0, 1.0])
    s, co = jnp.sin(c["grasp_pitch"]), jnp.cos(c["grasp_pitch"])
    approach = -co * ey - s * ez                               # towards -y, down
    fingers = s * ey - co * ez                                 # finger axis: across the slab
    # TCP x = fingers x approach = -ex: the left wrist's natural turn for this pose.
    return point, jnp.stack([-ex, fingers, approach], axis=1)

  def pregrasp_position(self, grasp_pos, grasp_rot):
    """Where the left TCP waits before the grasp: `pregrasp_back` behind it along the approach
    (the rotation's z axis) and `pregrasp_up` higher."""
    c = self.config
    return grasp_pos - c["pregrasp_back"] * grasp_rot[:, 2] + jnp.array([0.0, 0.0, c["pregrasp_up"]])

  def expert_action(self, data, info, k):
    c = self.config
    task = info["task"]
    tcp = data.site_xpos[jnp.asarray(self.bound.index.tcp_site)]
    tcp_mat = data.site_xmat[jnp.asarray(self.bound.index.tcp_site)].reshape(2, 3, 3)
    hold_quat = jax.vmap(robot.mat_to_quat)(tcp_mat)

    # Right: press point, closed gripper, fingers along the slab's x axis.
    press = jnp.concatenate([task["press_xy"], jnp.array([T + c["press_z"]])])
    right_quat = base.top_down_quat(task["yaw"] + jnp.pi / 2)
    # Letting go: back (away from the slab, whose near edge rises under the hand as the left arm
    # lifts) and up.
    back = jnp.array([jnp.sin(task["yaw"]), -jnp.cos(task["yaw"]), 0.0])
    retreat = press + c["retreat"][0] * back + jnp.array([0.0, 0.0, c["retreat"][1]])
    right_pos = jnp.select(
        [k == 0, k <= 2, k == 3],
        [press.at[2].add(c["approach_height"]), press, retreat],
        tcp[0])
    right_quat = jnp.where(k <= 3, right_quat, hold_quat[0])

    # Left: pinch the raised far edge.
    grasp, grasp_rot = self.grasp_pose(data)
    pregrasp = self.pregrasp_position(grasp, grasp_rot)
    # It waits at home during keyframe 0 (two lifted paths across the table at once would cross).
    left_pos = jnp.select([k == 0, k == 1, k == 2, k == 3], [tcp[1], pregrasp, grasp, tcp[1]],
                          tcp[1] + jnp.array([0.0, 0.0, c["lift"]]))
    left_quat = jnp.where((k >= 1) & (k <= 2), robot.mat_to_quat(grasp_rot), hold_quat[1])

    grip = jnp.array([0.0, jnp.where(k <= 1, 1.0, 0.0)])
    ignore = jnp.array([jnp.where(k == 0, 0.0, 1.0), jnp.where(k == 1, 0.0, 1.0)])
    return controller_lib.make_action(jnp.stack([right_pos, left_pos]),
                                      jnp.stack([right_quat, left_quat]), grip, ignore)
