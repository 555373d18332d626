"""`take_out_tray` (RLBench2 bimanual_take_tray_out_of_oven): "take tray out of oven". A long-horizon task.

Scene: an oven on the table between the arms (a fixture on placement joints, see _arm_frame), its
opening facing +x (towards the front camera). The oven is a box of furniture slabs (floor, top, back
wall, two side walls) around an inner volume `inner_half_size`; its door is hinged along the
opening's bottom edge (the hinge axis at the door's outer bottom edge on the table top, across the
opening; damped, no spring, limited to [0, `door_range` = pi/2]) and starts SHUT: at 0 it stands
upright `door_gap` in front of the opening and covers it. Its weight keeps it shut (its centre of
mass is inward of the hinge up to ~0.08 rad open); opened further it falls open onto its limit,
where it lies flat in front of the oven with its top face level with the oven's floor (a lowered
oven door). A handle fin (`oven_door_handle`, a graspable box body fixed to the door) stands on the
door's top edge at the right arm's side (`fin_y`), overhanging the oven's top slab.

The tray (one free, graspable body) stands on the oven's floor, wholly behind the shut door: a flat
base and two upright handle plates at its front corners (at +-`handle_y`, plates along x), their
fronts `front_gap` - 2 mm inside the opening, so that once the door is open each gripper takes one
from the front, fingers across the plate, with only its fingertips inside the oven.

The oven's slabs, door and fin collide with objects and grippers like furniture, and also with the
arms' links (as the table top does; other furniture does not): with links passing through its thin
walls, random keyframes shoved the tray 2-3 cm deep into them (2026-12-17). The floor slab reaches 3
cm into the table, so what is pushed into the floor is pushed back up, not through it. The scene runs
8 Newton iterations (`scene_defaults`, as lift_tray): with 3, a random keyframe launched the tray to
z = 3.3 m (test seed 3, 2026-12-17).

Placement: the oven's front centre jitters in x, y (`front_x`, `front_y`) and its yaw by +-
`yaw_jitter`; the tray jitters inside the oven (`tray_back`, `tray_y`, `tray_yaw`, oven frame).

Success (REFERENCE: "tray outside the oven volume, both grippers empty"): in the oven frame, the tray's
centre is at least `out_margin` in front of the opening (the default, the base's half length, puts its
whole base out of the inner volume); it rests low (its centre less than `rest_tolerance` above its
resting height on the oven floor / open door, and above the table top: not carried, not on the
floor); and neither gripper holds anything (info["held"] == -1 for both arms). Beyond REFERENCE, the
tray must have been carried: both grippers held it at once after some keyframe (task state
`carried`, latched by `update`), so a tray knocked out of the oven by a swinging arm does not count
(random keyframes did that in 1 of 8 test episodes, 2026-12-17). The door is not checked: a tray out
of the oven got past it.

Expert keyframes (from the current state; the left arm holds still until keyframe 6):
  0. right: open, `approach_height` back along the approach from the fin: fingers across the fin
     (along the hinge axis), the approach in the door's plane of swing, tilted `fin_pitch` out of the
     vertical towards +x (over the oven's top);
  1. right: onto the fin (TCP `fin_depth` past its centre) and close (the weld attaches the fin, i.e.
     the door, to the hand);
  2-4. right: swings the door open along its arc, the hand's pose turned about the hinge axis
     (_arm_frame.swing, as put_in_fridge), to the angles in `swing` (closed loop: from the angle
     reached);
  5. right: opens where it is: the door, past its balance, falls open onto its limit (in ~0.35 s);
  6. both: open, `pregrasp_back` back along the approach from their tray grasps: from the front,
     pitched `grasp_pitch` below level, fingers across the handle plates (along the oven's y), TCP
     `grasp_in` behind a plate's front and `grip_depth` below its top;
  7. both: into the grasps and close (both welds attach to the tray);
  8. lift the tray by `lift` and pull it half way out along the oven's +x axis;
  9. pull on until the tray's centre is `pull_to` in front of the opening (oven frame);
  10. lower it to `release_gap` above its resting height (over the open door);
  11. open both grippers (the welds release; the tray drops onto the door);
  12. both arms straight up by `retreat`.

Measured (CPU MJX, 2026-12-18): the expert under jit + scan over a vmapped env.step, every
keyframe's state replayed in C MuJoCo, 16/16 episodes succeed (demos.episode_keys seeds 0-15), all
after keyframe 11; the door is shut (0.000) until the swing, at 0.37 / 0.74 / 1.10 rad after
keyframes 2 / 3 / 4, 1.26 after the release and at its open limit (1.572) from keyframe 6 on; IK
position error at most 1 mm; the deepest overlap of any two geoms in a keyframe state 0.4 mm (a
right fingertip on a tray handle plate). With tests/test_tasks_part2.py's runner (seeds 0-3, 16
episodes): 16/16, every TCP within 0.6 mm of its keyframe target, the arms at least 21.9 mm apart
along the planned paths, the oven shoved at most 1.0 mm (m or rad) on its placement joints (1.6 mm
with two swing keyframes of 0.55 rad).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from envs import controller as controller_lib
from envs import robot
from envs import scene as scene_lib
from envs.tasks import base
from envs.tasks.unimanual import _arm_frame

T = scene_lib.TABLE_HEIGHT
OVEN_RGBA = 'rgba="0.25 0.25 0.28 1"'
DOOR_RGBA = 'rgba="0.35 0.35 0.4 1"'
TRAY_RGBA = 'rgba="0.75 0.75 0.78 1"'
HANDLE_RGBA = 'rgba="0.2 0.2 0.22 1"'
# The oven's slabs and door collide like furniture (with objects and grippers, not with the table)
# and also with the arms' links: a link swung through the oven would otherwise shove the tray into
# its walls (random keyframes wedged it 2-3 cm deep into the thin slabs, 2026-12-17).
OVEN_COLLISION = (f'contype="{robot.TABLE}" conaffinity="'
                  f'{robot.OBJECT | robot.GRIPPER_R | robot.GRIPPER_L | robot.BODY_R | robot.BODY_L}"')
SWING_STEPS = 3                  # the expert's door swing keyframes (len of config "swing")
DOOR_KEYFRAMES = SWING_STEPS + 3  # approach, take the fin, swing, let go: then the tray's keyframes
TRAY_KEYFRAMES = 7


@base.register
class TakeOutTray(base.Task):
  name = "take_out_tray"
  kind = "bimanual"
  num_expert_steps = DOOR_KEYFRAMES + TRAY_KEYFRAMES
  scene_defaults = {"solver_iterations": 8}

  @classmethod
  def default_config(cls):
    return {
        # oven (oven frame: origin on the table top under the opening's centre, x out of the opening)
        "inner_half_size": (0.10, 0.23, 0.07),   # inner volume (depth, width, height) half extents
        "wall": 0.015,                           # thickness of the door and of the floor above the table
        "side_wall": 0.03,                       # thickness of the top, back and side walls
        "floor_sink": 0.03,                      # the floor slab reaches this far into the table (so
                                                 # what is pressed into it is pushed back up)
        "placement_damping": 20000.0,            # the oven's placement joints (arms' links shove it)
        "door_gap": 0.003,                       # between the shut door's inner face and the opening
        "door_range": float(np.pi / 2),          # hinge range: 0 = shut (upright), + opens; flat at the limit
        "door_damping": 0.3,
        "fin_half_size": (0.02, 0.008, 0.02),    # the door's handle fin (door normal, across, up)
        "fin_y": -0.185,                         # its centre across the door (oven y; the right arm's side)
        "front_x": (0.25, 0.29), "front_y": (-0.03, 0.03), "yaw_jitter": 0.1,
        # tray (tray frame: origin at the base's centre)
        "base_half_size": (0.08, 0.125, 0.006),
        "handle_half_size": (0.05, 0.008, 0.018),
        "handle_y": 0.11,                        # handle plates at +-handle_y
        "handle_x": 0.032,                       # handle centres, tray frame x (fronts 2 mm past the base)
        "handle_lift": 0.003,                    # handle bottoms this far above the base's bottom
        "front_gap": 0.012,                      # tray base's front edge this far inside the opening
        "tray_back": (0.0, 0.015), "tray_y": (-0.01, 0.01), "tray_yaw": (-0.04, 0.04),
        # success
        "out_margin": 0.08,                      # tray centre this far in front of the opening
        "rest_tolerance": 0.03,
        # expert: the door
        "fin_pitch": 0.55,                       # approach tilted this far (rad) out of the vertical,
                                                 # towards +x, on the shut door (less as it opens)
        "fin_depth": 0.008,                      # TCP this far past the fin's centre along the approach
        "approach_height": 0.08,                 # back along the approach before taking the fin
        "swing": (0.37, 0.74, 1.1),              # door angles after the swing keyframes (in steps
                                                 # of 0.37: the straight joint paths between them
                                                 # stray from the arc, and in steps of 0.55 the
                                                 # door pulled the oven 1.5 mm aside)
        # expert: the tray
        "grasp_pitch": 0.8,                      # approach from the front, this far (rad) below level
        "grasp_in": 0.01,                        # TCP this far behind the handle's front ...
        "grip_depth": 0.014,                     # ... and this far below its top
        "pregrasp_back": 0.08,                   # back along the approach before the grasp
        "lift": 0.02,
        "pull_to": 0.1,
        "release_gap": 0.005,
        "retreat": 0.1,
    }

  def instructions(self):
    return ("take tray out of oven",)

  # ----- geometry
  def floor_top(self) -> float:
    """Height of the oven's floor (and of the open door's top face) above the table top."""
    return self.config["wall"]

  def rest_height(self) -> float:
    """World z of the tray's origin resting on the oven floor."""
    return T + self.floor_top() + self.config["base_half_size"][2]

  def door_length(self) -> float:
    """The door's height when shut: 2 mm over the oven's top."""
    c = self.config
    return c["wall"] + 2 * c["inner_half_size"][2] + c["side_wall"] + 0.002

  def _handle_local(self):
    """Handle centres in the tray frame, right (-y) then left (+y)."""
    c = self.config
    bz = c["base_half_size"][2]
    hz = c["handle_half_size"][2]
    z = -bz + c["handle_lift"] + hz
    return jnp.array([[c["handle_x"], -c["handle_y"], z], [c["handle_x"], c["handle_y"], z]])

  def assets(self):
    c = self.config
    ix, iy, iz = c["inner_half_size"]
    t = c["wall"]
    bx, by, bz = c["base_half_size"]
    hx, hy, hz = c["handle_half_size"]
    fx, fy, fz = c["fin_half_size"]
    if not (by + 0.01 < iy and c["handle_y"] + hy <= by and c["handle_x"] - hx >= -bx
            and c["handle_x"] + hx - bx - c["front_gap"] < 0.0 < c["door_gap"]
            and 2 * bx + c["front_gap"] + c["tray_back"][1] < 2 * ix):
      raise ValueError("take_out_tray: the tray does not fit the oven / its handles")
    w, sink = c["side_wall"], c["floor_sink"]
    ox = -ix                                   # inner volume's centre x (oven frame)
    oz = t + iz
    full_x, full_y = ix + w / 2, iy + w        # half extents of the floor / top slabs
    if not abs(c["fin_y"]) + fy < full_y:
      raise ValueError("take_out_tray: the door's fin is off the door")
    if len(c["swing"]) != SWING_STEPS:
      raise ValueError(f"take_out_tray: config swing needs {SWING_STEPS} angles, got {c['swing']}")
    slabs = [
        ("floor", (ox - w / 2, 0.0, (t - sink) / 2), (full_x, full_y, (t + sink) / 2)),
        ("top", (ox - w / 2, 0.0, t + 2 * iz + w / 2), (full_x, full_y, w / 2)),
        ("back", (-2 * ix - w / 2, 0.0, oz), (w / 2, full_y, iz)),
        ("side_r", (ox, -iy - w / 2, oz), (ix, w / 2, iz)),
        ("side_l", (ox, iy + w / 2, oz), (ix, w / 2, iz)),
    ]
    slab_xml = "\n".join(
        f'<geom name="oven_{n}" class="furniture" {OVEN_COLLISION} type="box" '
        f'pos="{p[0]:g} {p[1]:g} {p[2]:g}" size="{s[0]:g} {s[1]:g} {s[2]:g}" mass="5" {OVEN_RGBA}/>'
        for n, p, s in slabs)
    door_len = self.door_length()
    handles = "\n".join(
        f'<geom name="tray_handle_{n}" class="object" type="box" size="{hx:g} {hy:g} {hz:g}" '
        f'pos="{c["handle_x"]:g} {s * c["handle_y"]:g} {-bz + c["handle_lift"] + hz:g}" {HANDLE_RGBA}/>'
        for n, s in (("r", -1), ("l", 1)))
    tray_x = -c["front_gap"] - bx
    # The door's frame: origin on the hinge axis, at its outer bottom edge (so that, shut, its weight
    # keeps it shut against the limit, and, open, it falls flat onto its limit); shut, its x is the
    # oven's x and its z points up along the door.
    body = f"""
    <body name="oven" pos="0 0 {T}">
      {_arm_frame.placement_joints("oven", c["placement_damping"])}
      {slab_xml}
      <body name="oven_door" pos="{c['door_gap'] + t:g} 0 0">
        <joint name="oven_door_hinge" type="hinge" axis="0 1 0" range="0 {c['door_range']:.9g}"
               damping="{c['door_damping']:g}" armature="0.01"/>
        <geom name="oven_door_geom" class="furniture" {OVEN_COLLISION} type="box"
              pos="{-t / 2:g} 0 {door_len / 2:g}" size="{t / 2:g} {full_y:g} {door_len / 2:g}" mass="0.5"
              {DOOR_RGBA}/>
        <body name="oven_door_handle" pos="{-fx:g} {c['fin_y']:g} {door_len + fz:g}">
          <geom name="oven_door_fin" class="furniture" {OVEN_COLLISION} type="box"
                size="{fx:g} {fy:g} {fz:g}" mass="0.05" {HANDLE_RGBA}/>
        </body>
      </body>
    </body>
    <body name="tray" pos="{0.27 + tray_x:g} 0 {self.rest_height():g}">
      <freejoint/>
      <geom name="tray_base" class="object" type="box" size="{bx:g} {by:g} {bz:g}" {TRAY_RGBA}/>
      {handles}
    </body>"""
    return scene_lib.TaskAssets(worldbody=body, graspable=("tray", "oven_door_handle"))

  def bind(self, bound):
    super().bind(bound)
    self._oven = bound.body("oven")
    self._door = bound.body("oven_door")
    self._fin = bound.body("oven_door_handle")
    self._tray = bound.body("tray")
    self._tray_qpos = bound.free_qpos("tray")
    self._placement = _arm_frame.placement_qpos(bound, "oven")
    self._door_adr = bound.joint_qpos("oven_door_hinge")
    self._slot = bound.slot("tray")
    self._tcp = jnp.asarray(bound.index.tcp_site)

  # ---------------------------------------------------------------------------------------------
  def initialize(self, rng, qpos, variation):
    c = self.config
    k = jax.random.split(rng, 6)
    front = jnp.array([base.uniform(k[0], *c["front_x"]), base.uniform(k[1], *c["front_y"])])
    yaw = base.uniform(k[2], -c["yaw_jitter"], c["yaw_jitter"])
    qpos = _arm_frame.set_placement(qpos, self._placement, front, yaw)
    # The tray in the oven frame, then in the world.
    local = jnp.array([-c["front_gap"] - c["base_half_size"][0] - base.uniform(k[3], *c["tray_back"]),
                       base.uniform(k[4], *c["tray_y"])])
    tray_yaw = yaw + base.uniform(k[5], *c["tray_yaw"])
    cy, sy = jnp.cos(yaw), jnp.sin(yaw)
    xy = front + jnp.array([cy * local[0] - sy * local[1], sy * local[0] + cy * local[1]])
    pose = jnp.concatenate([xy, jnp.array([self.rest_height()]), base.yaw_quat(tray_yaw)])
    qpos = qpos.at[self._tray_qpos:self._tray_qpos + 7].set(pose)
    return qpos, {"carried": jnp.zeros((), bool)}

  def update(self, data, info):
    """Latches `carried`: both grippers have held the tray at once (after some keyframe)."""
    both = jnp.all(info["held"] == self._slot)
    return {"carried": info["task"]["carried"] | both}

  def door_angle(self, data) -> jax.Array:
    """The door's hinge angle: 0 shut, `door_range` open flat."""
    return data.qpos[self._door_adr]

  def tray_in_oven_frame(self, data) -> jax.Array:
    """The tray's centre in the oven frame [3] (origin on the table under the opening's centre)."""
    return data.xmat[self._oven].T @ (data.xpos[self._tray] - data.xpos[self._oven])

  def success(self, data, info):
    c = self.config
    local = self.tray_in_oven_frame(data)
    out = local[0] >= c["out_margin"]
    z = data.xpos[self._tray][2]
    low = (z > T) & (z < self.rest_height() + c["rest_tolerance"])
    empty = jnp.all(info["held"] == -1)
    return out & low & empty & info["task"]["carried"]

  # ---------------------------------------------------------------------------------------------
  def expert_action(self, data, info, k):
    c = self.config
    tcp = data.site_xpos[self._tcp]
    tcp_rot = data.site_xmat[self._tcp].reshape(2, 3, 3)
    hold_quat = jax.vmap(robot.mat_to_quat)(tcp_rot)
    oven_rot = data.xmat[self._oven].reshape(3, 3)
    ex, ey, ez = oven_rot[:, 0], oven_rot[:, 1], oven_rot[:, 2]

    # Right arm, the door: the fin taken with the fingers across it (along the hinge axis), the
    # approach in the plane of the door's swing, tilted out of the vertical by fin_pitch - angle;
    # then swung open along its arc about the hinge (closed loop: from the angle reached).
    angle = self.door_angle(data)
    tilt = c["fin_pitch"] - angle
    fin_approach = jnp.sin(tilt) * ex - jnp.cos(tilt) * ez
    fin_quat = _arm_frame.frame_quat(fin_approach, -ey)
    fin = data.xpos[self._fin] + c["fin_depth"] * fin_approach
    goal = jnp.asarray(c["swing"])[jnp.clip(k - 2, 0, SWING_STEPS - 1)]
    swung, swung_quat = _arm_frame.swing(data.xpos[self._door], _arm_frame.axis_rotation(ey, goal - angle),
                                         tcp[0], tcp_rot[0])

    # Both arms, the tray: from the front, pitched grasp_pitch below level, fingers across the
    # handle plates (along the oven's y).
    hz = c["handle_half_size"][2]
    tray, rot = data.xpos[self._tray], data.xmat[self._tray].reshape(3, 3)
    corner = jnp.array([c["handle_half_size"][0] - c["grasp_in"], 0.0, hz - c["grip_depth"]])
    grasp = tray[None] + (self._handle_local() + corner) @ rot.T                # [2, 3] world
    pitch = c["grasp_pitch"]
    approach = -jnp.cos(pitch) * ex - jnp.sin(pitch) * ez
    tray_quat = jnp.stack([_arm_frame.frame_quat(approach, -ey), _arm_frame.frame_quat(approach, ey)])
    pregrasp = grasp - c["pregrasp_back"] * approach
    # Carrying: move both TCPs by the tray's remaining displacement to its keyframe goal.
    j = k - DOOR_KEYFRAMES                       # the tray's keyframes, 0 .. TRAY_KEYFRAMES - 1
    local = self.tray_in_oven_frame(data)
    goal_x = jnp.where(j == 2, 0.5 * (local[0] + c["pull_to"]), c["pull_to"])
    goal_z = jnp.where(j <= 3, self.rest_height() + c["lift"], self.rest_height() + c["release_gap"])
    goal_pos = data.xpos[self._oven] + oven_rot @ jnp.array([goal_x, 0.0, 0.0])
    goal_pos = goal_pos.at[2].set(goal_z)
    carry = tcp + (goal_pos - tray)[None]

    last_swing = 1 + SWING_STEPS
    door_pos = jnp.select([k == 0, k == 1, k <= last_swing],
                          [fin - c["approach_height"] * fin_approach, fin, swung], tcp[0])
    door_quat = jnp.select([k <= 1, k <= last_swing], [fin_quat, swung_quat], hold_quat[0])
    early = j < 0                                # the door's keyframes: the left arm holds still
    pos_door = jnp.stack([door_pos, tcp[1]])
    quat_door = jnp.stack([door_quat, hold_quat[1]])
    pos_tray = jnp.select([j == 0, j == 1, j <= 4, j == 5], [pregrasp, grasp, carry, tcp],
                          tcp.at[:, 2].add(c["retreat"]))
    target = jnp.where(early, pos_door, pos_tray)
    quat = jnp.where(early, quat_door, tray_quat)
    grip_r = jnp.where((k == 0) | (k == last_swing + 1) | (j == 0) | (j >= 5), 1.0, 0.0)
    grip_l = jnp.where((j <= 0) | (j >= 5), 1.0, 0.0)
    ignore = jnp.ones(2)
    return controller_lib.make_action(target, quat, jnp.stack([grip_r, grip_l]), ignore)
