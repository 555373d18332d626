"""`place_wine`: "stack the wine bottle to the {left/middle/right} of the rack" (RLBench
place_wine_at_rack_location). Unimanual.

Scene: a wine rack (a fixture on placement joints, see _arm_frame) on the far side of the table: a
base plate carrying three slots side by side along the layout frame's x, each a V-shaped cradle of two
boxes tilted by +-`cradle_angle` about the slot's axis (along the layout y, pointing away from the arm),
narrower than the bottle (the fingers, closed on the bottle, stay outside it; the hand's long side,
across the slots, stays above them), so a bottle lying in it touches both faces and centres itself
(faces, not edges: MJX 3.17's capsule-box collider gives a face two contact points along the capsule,
an edge one); and a bottle
(`bottle`, free, graspable `object`: a body capsule, `bottle_radius` x `bottle_half_length` along its
body x, and a thinner neck capsule beyond one end) lying on the near side of the table.

Placement: the rack jitters in x, y and yaw; the bottle in x, y and yaw about the layout y, its neck
pointing away from the arm or towards it at random.

Variations (3): which slot, as seen from the acting arm: 0 left, 1 middle, 2 right.

Success: the bottle lies in the named slot: its origin (the body capsule's centre) within
`centre_tol` of the slot's axis sideways, within `along_tol` of the slot's centre along it and within
`height_tol` of the resting height, its axis within `align_tol` rad of the slot's axis (either way
round; so also horizontal), and no gripper holds it.

Expert (6 keyframes, from the current poses like RLBench's waypoints):
  0. `approach` above the bottle's centre, gripper open, top-down, fingers across the bottle (wrist
     yaw = the bottle's yaw mod pi, closest to the natural one; lifted path);
  1. straight down (TCP `grasp_depth` below the bottle's axis) and close: weld;
  2. carry it (lifted path) to `hover` above its place in the named slot, turned about the vertical
     (of the two turns that align it with the slot, the one leaving the wrist nearest its natural yaw);
     the hand's target follows from where the bottle sits in the hand now;
  3. straight down: the bottle's axis `drop` above its resting height (re-aimed from the pose now);
  4. open: released, it settles in the cradle;
  5. the hand straight up by `approach`.

Measured (MJX on CPU, 2026-12-18, 40 episodes of 3 variations (seeds 0-4, 8 each) with the right arm
acting, 16 (seeds 0-1) with the left): success in 56/56, each from keyframe 4 (the release) on; in the
right-arm episodes the bottle came to rest within 0.1 mm of the named slot's axis sideways and of its
resting height, 1.5-2.3 mm from the slot's centre along it, its axis within 0.1 deg of the slot's;
deepest overlap of two geoms in any keyframe 0.7 mm (a finger in the held bottle); the rack moved by
< 0.02 mm. benchmarks/task_success has not been run on it yet.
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
SLOTS = ("left", "middle", "right")
_WOOD = 'rgba="0.5 0.33 0.2 1"'


@base.register
class PlaceWine(base.Task):
  name = "place_wine"
  kind = "unimanual"
  num_expert_steps = 6

  @classmethod
  def default_config(cls):
    return {
        "acting_arm": None,            # see _arm_frame.acting_arm (None: the env's, else right)
        "bottle_radius": 0.03,
        "bottle_half_length": 0.07,    # of the body capsule's segment (the capsule: 0.2 m long)
        "neck_radius": 0.011,
        "neck_length": 0.04,
        "bottle_density": 600.0,
        "bottle_x": (0.12, 0.28),      # layout frame
        "bottle_y": (-0.22, -0.17),
        "bottle_yaw": (-0.3, 0.3),   # about the layout y
        "rack_x": (0.17, 0.23),        # the middle slot's axis
        "rack_y": (0.05, 0.09),
        "rack_yaw": (-0.1, 0.1),
        "slot_spacing": 0.11,
        "slot_height": 0.06,           # a resting bottle's axis above the table
        "slot_half_length": 0.06,      # the cradle boxes' half length along the slot
        "cradle_angle": 0.6,           # rad, the cradle faces' tilt from the horizontal
        "cradle_face": 0.009,          # half width of a cradle face (across the slot)
        "cradle_thickness": 0.004,     # half thickness
        "centre_tol": 0.015,
        "along_tol": 0.05,
        "height_tol": 0.01,
        "align_tol": 0.2,              # rad
        # expert
        "approach": 0.08,
        "grasp_depth": 0.008,
        "hover": 0.06,
        "drop": 0.004,
    }

  def instructions(self):
    return tuple(f"stack the wine bottle to the {s} of the rack" for s in SLOTS)

  # ---------------------------------------------------------------------------------------------
  def slot_x(self):
    """Slot axes' x in the rack's frame (left, middle, right as seen from the acting arm)."""
    return self.config["slot_spacing"] * np.array([-1.0, 0.0, 1.0])

  def assets(self):
    c = self.config
    r, hl, th = c["bottle_radius"], c["bottle_half_length"], c["cradle_angle"]
    a, t, sl, h = c["cradle_face"], c["cradle_thickness"], c["slot_half_length"], c["slot_height"]
    # The contact points of a resting bottle: r sin(th) either side of the axis, r cos(th) below it.
    cx, cz = r * np.sin(th), h - r * np.cos(th)
    if not cx + a * np.cos(th) + 2 * t * np.sin(th) < r:
      raise ValueError("place_wine: the cradle must stay under the bottle (clear of the fingers): need "
                       "r sin(cradle_angle) + cradle_face cos(cradle_angle) + 2 cradle_thickness "
                       f"sin(cradle_angle) < bottle_radius, got {cx + a * np.cos(th) + 2 * t * np.sin(th):.4f}")
    if not 0 < cx - a * np.cos(th):
      raise ValueError("place_wine: the two faces of a cradle overlap: need cradle_face < r tan(angle)")
    low = cz - a * np.sin(th) - 2 * t * np.cos(th)     # the cradle's lowest point
    plate_half = 0.5 * low - 0.001
    if plate_half <= 0.002:
      raise ValueError(f"place_wine: slot_height {h} leaves no room for the rack's base plate")
    span = c["slot_spacing"] + 0.05
    cradles = []
    for i, x in enumerate(self.slot_x()):
      for side, s in (("l", -1.0), ("r", 1.0)):
        # Box frame: x along the face (rising outwards), z = the face's normal (up and inwards).
        normal = np.array([-s * np.sin(th), 0.0, np.cos(th)])
        centre = np.array([x + s * cx, 0.0, cz]) - t * normal
        cradles.append(
            f'<geom name="rack_slot{i}_{side}" class="furniture" type="box" pos="{centre[0]:.6g} 0 '
            f'{centre[2]:.6g}" euler="0 {-s * th:.6g} 0" size="{a:g} {sl:g} {t:g}" mass="0.2" {_WOOD}/>')
    nr, nl = c["neck_radius"], c["neck_length"]
    body = f"""
    <body name="rack" pos="0 0 {T}">
      {_arm_frame.placement_joints("rack")}
      <geom name="rack_plate" class="furniture" type="box" pos="0 0 {plate_half:g}"
            size="{span:g} {sl + 0.005:g} {plate_half:g}" mass="2" {_WOOD}/>
      {"".join(cradles)}
    </body>
    <body name="bottle" pos="0.2 -0.2 {T + r:g}">
      <freejoint/>
      <geom name="bottle_geom" class="object" type="capsule" fromto="{-hl:g} 0 0 {hl:g} 0 0" size="{r:g}"
            density="{c['bottle_density']:g}" rgba="0.12 0.3 0.15 1"/>
      <geom name="bottle_neck" class="object" type="capsule" fromto="{hl + r - 0.01:g} 0 0 {hl + r + nl:g} 0 0"
            size="{nr:g}" density="{c['bottle_density']:g}" rgba="0.12 0.3 0.15 1"/>
    </body>"""
    return scene_lib.TaskAssets(worldbody=body, graspable=("bottle",))

  def bind(self, bound):
    super().bind(bound)
    self.frame = _arm_frame.arm_frame(self, bound)
    self._rack = bound.body("rack")
    self._rack_placement = _arm_frame.placement_qpos(bound, "rack")
    self._bottle = bound.body("bottle")
    self._bottle_qpos = bound.free_qpos("bottle")
    self._bottle_slot = bound.slot("bottle")
    self._tcp = int(bound.index.tcp_site[robot.ARMS.index(self.frame.arm)])

  # ---------------------------------------------------------------------------------------------
  def initialize(self, rng, qpos, variation):
    c = self.config
    f = self.frame
    k = jax.random.split(rng, 7)
    rack = jnp.array([base.uniform(k[0], *c["rack_x"]), base.uniform(k[1], *c["rack_y"])])
    rack_yaw = base.uniform(k[2], *c["rack_yaw"])
    qpos = _arm_frame.set_placement(qpos, self._rack_placement, f.xy(rack), _arm_frame.wrap(f.yaw(rack_yaw)))
    bottle = jnp.array([base.uniform(k[3], *c["bottle_x"]), base.uniform(k[4], *c["bottle_y"])])
    neck_away = jax.random.bernoulli(k[5])
    yaw = jnp.pi / 2 + base.uniform(k[6], *c["bottle_yaw"]) + jnp.where(neck_away, 0.0, jnp.pi)
    qpos = qpos.at[self._bottle_qpos:self._bottle_qpos + 7].set(jnp.concatenate([
        f.xy(bottle), jnp.array([T + c["bottle_radius"]]), base.yaw_quat(_arm_frame.wrap(f.yaw(yaw)))]))
    return qpos, {}

  def slots(self, data):
    """World xyz [3, 3] of the slots' resting points (a resting bottle's origin), and the slots'
    axis direction [3] (the rack's y)."""
    rot = data.xmat[self._rack].reshape(3, 3)
    local = jnp.stack([jnp.asarray(self.slot_x()), jnp.zeros(3), jnp.full(3, self.config["slot_height"])], 1)
    return data.xpos[self._rack] + local @ rot.T, rot[:, 1]

  def bottle_in_slot(self, data) -> jax.Array:
    """bool [3]: the bottle lies in each slot (held or not)."""
    c = self.config
    points, along = self.slots(data)
    across = jnp.array([along[1], -along[0], 0.0])
    pos = data.xpos[self._bottle]
    axis = data.xmat[self._bottle].reshape(3, 3)[:, 0]
    off = pos[None] - points
    sideways = jnp.abs(off @ across) <= c["centre_tol"]
    lengthwise = jnp.abs(off @ along) <= c["along_tol"]
    height = jnp.abs(off[:, 2]) <= c["height_tol"]
    aligned = jnp.abs(axis @ along) >= jnp.cos(c["align_tol"])
    return sideways & lengthwise & height & aligned

  def success(self, data, info):
    held = jnp.any(info["held"] == self._bottle_slot)
    return self.bottle_in_slot(data)[info["variation"]] & ~held

  # ---------------------------------------------------------------------------------------------
  def expert_action(self, data, info, k):
    c = self.config
    natural = self.frame.yaw(_arm_frame.NATURAL_YAW)
    tcp = data.site_xpos[self._tcp]
    tcp_rot = data.site_xmat[self._tcp].reshape(3, 3)
    tcp_quat = robot.mat_to_quat(tcp_rot)
    bottle = data.xpos[self._bottle]
    bottle_yaw = _arm_frame.yaw_of(data.xmat[self._bottle].reshape(3, 3))
    # Grasp: top-down, the TCP's x along the bottle (the fingers across it).
    down = base.top_down_quat(_arm_frame.closest_equivalent_yaw(bottle_yaw, natural))
    grasp = bottle - jnp.array([0.0, 0.0, c["grasp_depth"]])
    # Place: the bottle's axis along the named slot's; of the two turns that do it, the one leaving
    # the hand's yaw closest to the natural one.
    points, along = self.slots(data)
    turn = _arm_frame.wrap(jnp.arctan2(along[1], along[0]) - bottle_yaw)
    alt = _arm_frame.wrap(turn + jnp.pi)
    hand_yaw = _arm_frame.yaw_of(tcp_rot)
    cost = lambda d: jnp.abs(_arm_frame.wrap(hand_yaw + d - natural))
    turn = jnp.where(cost(alt) < cost(turn), alt, turn)
    rot = _arm_frame.rotz(turn)
    place = points[info["variation"]] + jnp.array([0.0, 0.0, c["drop"]]) + rot @ (tcp - bottle)
    place_quat = robot.mat_to_quat(rot @ tcp_rot)
    up = jnp.array([0.0, 0.0, c["approach"]])

    kk = jnp.clip(k, 0, self.num_expert_steps - 1)
    pos = jnp.stack([grasp + up, grasp, place + jnp.array([0.0, 0.0, c["hover"]]), place, tcp, tcp + up])[kk]
    quat = jnp.stack([down, down, place_quat, place_quat, tcp_quat, tcp_quat])[kk]
    grip = jnp.array([1.0, 0.0, 0.0, 0.0, 1.0, 1.0])[kk]
    ignore = jnp.array([0.0, 1.0, 0.0, 1.0, 1.0, 1.0])[kk]
    return _arm_frame.arm_action(pos, quat, grip, ignore)
