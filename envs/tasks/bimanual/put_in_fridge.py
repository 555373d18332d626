"""`put_in_fridge` (RLBench2 bimanual_put_bottle_in_fridge): "put the bottle into the fridge". Long.

Scene: a small fridge stands at the table's far end (+x), its opening facing back towards the arms'
base line (-x): a carcass of boxes (floor, back, two sides, top; furniture) on placement joints (see
unimanual/_arm_frame), and a door in front of the opening on a vertical hinge at the fridge's right
(-y) front edge. The hinge is damped, limited to [0, `max_open`] (0 = shut, positive = swinging out
towards -x) and has no spring: the door stays where it is left. A handle fin (`fridge_handle`, a
graspable box body fixed to the door) stands on the door's top edge near its free (+y) end, so a
top-down gripper takes it with its fingers across the door's thickness. A bottle (`bottle`: a capsule
on a flat box foot, so it stands) waits on the table on the left arm's side.

Fridge frame: origin on the table at the centre of the opening's bottom edge, +x into the fridge, z up.

Placement: the fridge's opening centre jitters in x, y (`fridge_x`, `fridge_y`) and its yaw by
+- `fridge_yaw`; the bottle in x, y (`bottle_x`, `bottle_y`), upright.

Success (REFERENCE): the bottle's centre is inside the fridge's inner box (in the fridge frame) and
neither gripper holds anything (info["held"] == -1 for both arms).

Expert keyframes (computed from the current state):
  0. right: open, over a lifted path, `approach_height` above the handle fin, top-down, fingers across
     the door; left: open, over a lifted path, `pregrasp_back` behind its side grasp of the bottle
     (horizontal approach along the fridge's +x, fingers horizontal);
  1. right: down onto the fin and close (the weld attaches the fin, i.e. the door, to the hand);
     left: straight into the grasp and close;
  2-4. right: swings the door open along its arc, the hand's pose turned about the hinge axis, to
     the angles in `swing` (closed loop: from the angle reached); left: lifts the bottle straight up
     to the carry height, its foot `place_drop` above the fridge floor (2), then holds (until the
     door is open its sweep covers the space in front of the opening);
  5. left: in front of the opening (`preinsert` m out along the fridge's axis), at the carry height;
  6. left: straight in until the bottle's centre is `place_depth` inside, and opens: the bottle drops
     the last centimetre onto the fridge floor;
  7. left: straight back out; right: opens (the door stays open).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from envs import controller as controller_lib
from envs import robot
from envs import scene as scene_lib
from envs.tasks import base
from envs.tasks.unimanual import _arm_frame

T = scene_lib.TABLE_HEIGHT

# Fridge geometry (fridge frame, metres).
INNER_DEPTH = 0.17
INNER_HALF_WIDTH = 0.125
INNER_HEIGHT = 0.22
WALL = 0.015
FLOOR = 0.02                            # the floor slab's thickness: the inner box starts above it
OUTER_HEIGHT = FLOOR + INNER_HEIGHT + WALL
DOOR_THICKNESS = 0.016
DOOR_GAP = 0.003                        # between the door's inner face and the carcass' front
DOOR_HALF_WIDTH = INNER_HALF_WIDTH + WALL
HINGE = (-(DOOR_GAP + DOOR_THICKNESS / 2), -DOOR_HALF_WIDTH)   # hinge axis (x, y): door mid-thickness
HANDLE_HALF = (0.008, 0.03, 0.02)       # fin on the door's top edge (door x, y, z half extents)
HANDLE_Y = 2 * DOOR_HALF_WIDTH - 0.04   # fin centre from the hinge along the door
HANDLE_Z = OUTER_HEIGHT + HANDLE_HALF[2]
# Bottle (body frame: origin at its middle).
BOTTLE_RADIUS = 0.025
BOTTLE_HALF_LENGTH = 0.04               # the capsule's straight part
FOOT_HALF = (0.022, 0.022, 0.01)
BOTTLE_BOTTOM = -(BOTTLE_HALF_LENGTH + BOTTLE_RADIUS + 0.005)    # the foot's underside (body z)

WHITE = 'rgba="0.9 0.92 0.94 1"'
GREY = 'rgba="0.7 0.72 0.75 1"'


@base.register
class PutInFridge(base.Task):
  name = "put_in_fridge"
  kind = "bimanual"
  num_expert_steps = 8

  @classmethod
  def default_config(cls):
    return {
        "fridge_x": (0.41, 0.44),     # world xy of the opening's centre
        "fridge_y": (-0.03, 0.03),
        "fridge_yaw": 0.12,           # +- this about facing -x
        "bottle_x": (0.19, 0.26),
        "bottle_y": (0.18, 0.24),
        "max_open": 1.9,              # door hinge range [0, max_open] (rad)
        "door_damping": 1.0,
        # expert
        "approach_height": 0.08,      # right: above the fin before taking it
        "swing": (0.55, 1.1, 1.65),   # right: door angles after keyframes 2, 3, 4
        "grasp_height": 0.015,        # left: TCP this far above the bottle's centre
        "pregrasp_back": 0.1,         # left: this far behind the grasp along the approach
        "preinsert": 0.12,            # left: bottle centre this far out of the opening
        "place_depth": 0.08,          # left: bottle centre this far inside when it lets go
        "place_drop": 0.012,          # bottle's foot this far above the fridge floor when let go
    }

  def instructions(self):
    return ("put the bottle into the fridge",)

  # ---------------------------------------------------------------------------------------------
  def assets(self):
    c = self.config
    d, w, h, t = INNER_DEPTH, INNER_HALF_WIDTH, INNER_HEIGHT, WALL
    hx, hy = HINGE
    fx, fy, fz = HANDLE_HALF
    carcass = "\n".join(
        f'<geom name="fridge_{n}" class="furniture" type="box" pos="{p}" size="{s}" mass="2" {WHITE}/>'
        for n, p, s in (
            ("floor", f"{d / 2:g} 0 {FLOOR / 2:g}", f"{d / 2:g} {w + t:g} {FLOOR / 2:g}"),
            ("back", f"{d + t / 2:g} 0 {OUTER_HEIGHT / 2:g}", f"{t / 2:g} {w + t:g} {OUTER_HEIGHT / 2:g}"),
            ("side_r", f"{d / 2:g} {-(w + t / 2):g} {FLOOR + h / 2:g}", f"{d / 2:g} {t / 2:g} {h / 2:g}"),
            ("side_l", f"{d / 2:g} {w + t / 2:g} {FLOOR + h / 2:g}", f"{d / 2:g} {t / 2:g} {h / 2:g}"),
            ("top", f"{d / 2:g} 0 {FLOOR + h + t / 2:g}", f"{d / 2:g} {w + t:g} {t / 2:g}")))
    br, bl = BOTTLE_RADIUS, BOTTLE_HALF_LENGTH
    body = f"""
    <body name="fridge" pos="0 0 {T}">
      {_arm_frame.placement_joints("fridge")}
      {carcass}
      <body name="fridge_door" pos="{hx:g} {hy:g} 0">
        <joint name="fridge_hinge" type="hinge" axis="0 0 1" range="0 {c['max_open']:g}"
               damping="{c['door_damping']:g}" armature="0.02"/>
        <geom name="fridge_door_geom" class="furniture" type="box"
              pos="0 {DOOR_HALF_WIDTH:g} {OUTER_HEIGHT / 2:g}"
              size="{DOOR_THICKNESS / 2:g} {DOOR_HALF_WIDTH:g} {OUTER_HEIGHT / 2:g}" mass="0.5" {GREY}/>
        <body name="fridge_handle" pos="0 {HANDLE_Y:g} {HANDLE_Z:g}">
          <geom name="fridge_handle_geom" class="furniture" type="box" size="{fx:g} {fy:g} {fz:g}"
                mass="0.05" rgba="0.3 0.3 0.32 1"/>
        </body>
      </body>
    </body>
    <body name="bottle" pos="0.22 0.2 {T - BOTTLE_BOTTOM:g}">
      <freejoint/>
      <geom name="bottle_geom" class="object" type="capsule" fromto="0 0 {-bl:g} 0 0 {bl:g}"
            size="{br:g}" rgba="0.2 0.55 0.3 1"/>
      <geom name="bottle_foot" class="object" type="box" pos="0 0 {BOTTLE_BOTTOM + FOOT_HALF[2]:g}"
            size="{FOOT_HALF[0]:g} {FOOT_HALF[1]:g} {FOOT_HALF[2]:g}" rgba="0.2 0.5 0.28 1"/>
    </body>"""
    return scene_lib.TaskAssets(worldbody=body, graspable=("fridge_handle", "bottle"))

  def bind(self, bound):
    super().bind(bound)
    self._placement = _arm_frame.placement_qpos(bound, "fridge")
    self._hinge = bound.joint_qpos("fridge_hinge")
    self._fridge = bound.body("fridge")
    self._door = bound.body("fridge_door")
    self._handle = bound.body("fridge_handle")
    self._bottle = bound.body("bottle")
    self._bottle_qpos = bound.free_qpos("bottle")
    self._tcp = jnp.asarray(bound.index.tcp_site)

  # ---------------------------------------------------------------------------------------------
  def initialize(self, rng, qpos, variation):
    c = self.config
    k = jax.random.split(rng, 5)
    xy = jnp.array([base.uniform(k[0], *c["fridge_x"]), base.uniform(k[1], *c["fridge_y"])])
    yaw = base.uniform(k[2], -c["fridge_yaw"], c["fridge_yaw"])
    qpos = _arm_frame.set_placement(qpos, self._placement, xy, yaw)
    bottle = jnp.array([base.uniform(k[3], *c["bottle_x"]), base.uniform(k[4], *c["bottle_y"]),
                        T - BOTTLE_BOTTOM, 1.0, 0.0, 0.0, 0.0])
    qpos = qpos.at[self._bottle_qpos:self._bottle_qpos + 7].set(bottle)
    return qpos, {}

  def door_angle(self, data) -> jax.Array:
    return data.qpos[self._hinge]

  def bottle_local(self, data) -> jax.Array:
    """The bottle's centre in the fridge frame."""
    return data.xmat[self._fridge].reshape(3, 3).T @ (data.xpos[self._bottle] - data.xpos[self._fridge])

  def inside(self, data) -> jax.Array:
    p = self.bottle_local(data)
    return ((p[0] > 0.0) & (p[0] < INNER_DEPTH) & (jnp.abs(p[1]) < INNER_HALF_WIDTH)
            & (p[2] > FLOOR) & (p[2] < FLOOR + INNER_HEIGHT))

  def success(self, data, info):
    return self.inside(data) & jnp.all(info["held"] == -1)

  # ---------------------------------------------------------------------------------------------
  def expert_action(self, data, info, k):
    c = self.config
    tcp = data.site_xpos[self._tcp]
    tcp_rot = data.site_xmat[self._tcp].reshape(2, 3, 3)
    hold_quat = jax.vmap(robot.mat_to_quat)(tcp_rot)
    rot = data.xmat[self._fridge].reshape(3, 3)
    ex = rot[:, 0]                                   # into the fridge (horizontal)
    fridge_yaw = jnp.arctan2(ex[1], ex[0])

    # Right: the fin, top-down, fingers across the door (along its normal); then the swing.
    angle = self.door_angle(data)
    fin = data.xpos[self._handle]
    fin_quat = base.top_down_quat(fridge_yaw + angle + jnp.pi / 2)
    hinge = data.xpos[self._door]
    goal = jnp.asarray(c["swing"])[jnp.clip(k - 2, 0, 2)]
    swung, swung_quat = _arm_frame.swing(hinge, _arm_frame.rotz(goal - angle), tcp[0], tcp_rot[0])
    right_pos = jnp.select([k == 0, k == 1, k <= 4], [fin.at[2].add(c["approach_height"]), fin, swung],
                           tcp[0])
    right_quat = jnp.select([k <= 1, k <= 4], [fin_quat, swung_quat], hold_quat[0])

    # Left: side grasp of the bottle, approach along the fridge's +x, fingers horizontal.
    left_quat = _arm_frame.frame_quat(ex, jnp.array([-ex[1], ex[0], 0.0]))
    bottle = data.xpos[self._bottle]
    grasp = bottle.at[2].add(c["grasp_height"])
    front = data.xpos[self._fridge]                  # the opening's bottom centre
    carry_z = T + FLOOR - BOTTLE_BOTTOM + c["place_drop"] + c["grasp_height"]
    preinsert = (front - c["preinsert"] * ex).at[2].set(carry_z)
    place = (front + c["place_depth"] * ex).at[2].set(carry_z)
    lifted = tcp[1].at[2].set(carry_z)
    left_pos = jnp.select(
        [k == 0, k == 1, k == 2, k <= 4, k == 5, k == 6],
        [grasp - c["pregrasp_back"] * ex, grasp, lifted, tcp[1], preinsert, place], preinsert)

    grip = jnp.array([jnp.where((k == 0) | (k >= 7), 1.0, 0.0), jnp.where((k == 0) | (k >= 6), 1.0, 0.0)])
    ignore = jnp.array([jnp.where(k == 0, 0.0, 1.0), jnp.where(k == 0, 0.0, 1.0)])
    return controller_lib.make_action(jnp.stack([right_pos, left_pos]),
                                      jnp.stack([right_quat, left_quat]), grip, ignore)
