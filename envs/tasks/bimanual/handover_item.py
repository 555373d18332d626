"""`handover_item`: "hand over the {colour} item" (RLBench2 bimanual handover item).

Scene: five elongated boxes (`item_red`, `item_green`, `item_blue`, `item_yellow`, `item_purple`;
2 * half_size = 0.24 x 0.04 x 0.04 m, free joints, class `object`, graspable) lying on the right arm's
half of the table (y < 0), long axes roughly along y (towards the other arm), side by side in five slots
along x; each item is jittered in x, y and yaw, and the colour of each slot is a random permutation.

The items are dense (1.2 kg): with the scene's few solver iterations, light items (0.15 kg at the
default density) squeezed between a servoed hand and the table or each other by random keyframes made
MJX blow up (NaN in 7 of 10 random episodes); 4x the mass left 1 in 10, 8x none.

Roles: the RIGHT arm gives, the LEFT arm receives (as in RLBench2's handover tasks).

Variations (5): which colour is to be handed over.

Success (physics state + grasp state): the named item is held by the left (receiving) gripper and not
by the right one (`info["held"]` = [right, left] slot or -1), and its centre is at least `min_height`
above the table. Holding the item with both grippers, with the giver only, or not at all does not count;
nor does handing over an item of another colour.

Expert (5 keyframes; both arms act):
  0. right: above the giver's end of the named item (the end with the smaller y), gripper open, yaw
     along the item; left: to a waiting pose beside the hand-over point (y > 0), gripper open;
  1. right: straight down to the grasp point (TCP at the item's centre height) and close: weld;
  2. right: carry the item (lifted path) so that its centre is at the hand-over point
     (`handover_xz`, y = 0) with its long axis along y, the giver's end at -y; the TCP target follows from
     the item's pose in the hand measured now (like RLBench waypoints relative to the grasped object);
  3. left: straight to the receiver's end of the item (the other end, `grasp_offset` from the centre) and
     close: both grippers hold the item (two welds on one body while the arms stand still);
  4. right opens (release) and stays; the left holds: success.
"""
from __future__ import annotations

from typing import ClassVar

import jax
import jax.numpy as jnp

from envs import controller as controller_lib
from envs import robot
from envs import scene as scene_lib
from envs.tasks import base



def _wrap(angle):
  return jnp.mod(angle + jnp.pi, 2 * jnp.pi) - jnp.pi


def _rotz(angle):
  c, s = jnp.cos(angle), jnp.sin(angle)
  return jnp.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


@base.register
class HandoverItem(base.Task):
  name = "handover_item"
  kind = "bimanual"
  num_expert_steps = 5
  colours: ClassVar[tuple[str, ...]] = ("red", "green", "blue", "yellow", "purple")

  @classmethod
  def default_config(cls):
    return {
        "half_size": (0.12, 0.02, 0.02),   # item box half extents (long axis = item x)
        "density": 3200.0,                 # kg/m^3: 1.2 kg items (see the module docstring)
        "shape": "box",
        "items_collide": True,
        "slot_spacing": 0.11,              # x distance between neighbouring items
        "slot_x_centre": 0.2,
        "jitter_x": 0.01,
        "y_range": (-0.19, -0.13),         # item centre y (right arm's side)
        "yaw_jitter": 0.12,                # rad around pi/2 (long axis along y)
        "min_height": 0.2,                 # success: item centre this far above the table
        "grasp_offset": 0.08,              # grasp points: this far from the centre along the axis
        "approach": 0.1,                   # expert: pre-grasp height above the grasp point
        "handover_xz": (0.25, 1.05),       # expert: item centre at the hand-over (x, z), y = 0
        "wait_offset": (0.12, 0.06),       # expert: receiver waits this far beyond (y) / above (z)
                                           # its grasp point while the giver brings the item
    }

  def instructions(self):
    return tuple(f"hand over the {c} item" for c in self.colours)

  def item_names(self) -> tuple[str, ...]:
    return tuple(f"item_{c}" for c in self.colours)

  def target_slot(self, variation) -> jax.Array:
    """Graspable slot (= item index) of the item the instruction of `variation` names."""
    return jnp.asarray(variation, jnp.int32)

  # ---------------------------------------------------------------------------------------------
  def assets(self):
    cfg = self.config
    hx, hy, hz = cfg["half_size"]
    if cfg["shape"] == "box":
      shape = f'type="box" size="{hx} {hy} {hz}"'
    elif cfg["shape"] == "capsule":   # radius hz, the same overall length along the item x axis
      shape = f'type="capsule" size="{hz}" fromto="{hz - hx} 0 0 {hx - hz} 0 0"'
    else:
      raise ValueError(f"{self.name}: shape must be 'box' or 'capsule', got {cfg['shape']!r}")
    collide = ""
    if not cfg["items_collide"]:
      c, a = robot.COLLISION_CLASSES["object"]
      collide = f'contype="{c}" conaffinity="{a & ~robot.OBJECT}"'
    bodies = "\n".join(
        f'<body name="{n}" pos="{0.1 * i} -0.2 {scene_lib.TABLE_HEIGHT + hz}"><freejoint/>'
        f'<geom name="{n}_geom" class="object" {shape} {collide} '
        f'density="{cfg["density"]}" rgba="{base.NAMED_RGBA[c]}"/>'
        f'</body>' for i, (n, c) in enumerate(zip(self.item_names(), self.colours)))
    return scene_lib.TaskAssets(worldbody=bodies, graspable=self.item_names())

  def bind(self, bound):
    super().bind(bound)
    self._qpos_adr = [bound.free_qpos(n) for n in self.item_names()]
    self._item_body = jnp.array([bound.body(n) for n in self.item_names()])

  # ---------------------------------------------------------------------------------------------
  def place(self, rng):
    """Item centres xy [N, 2] and yaws [N]."""
    cfg = self.config
    n = len(self.colours)
    k_perm, k_x, k_y, k_yaw = jax.random.split(rng, 4)
    slot_x = cfg["slot_x_centre"] + (jnp.arange(n) - (n - 1) / 2) * cfg["slot_spacing"]
    xs = slot_x[jax.random.permutation(k_perm, n)] + base.uniform(
        k_x, -cfg["jitter_x"], cfg["jitter_x"], (n,))
    ys = base.uniform(k_y, cfg["y_range"][0], cfg["y_range"][1], (n,))
    yaws = jnp.pi / 2 + base.uniform(k_yaw, -cfg["yaw_jitter"], cfg["yaw_jitter"], (n,))
    return jnp.stack([xs, ys], -1), yaws

  def initialize(self, rng, qpos, variation):
    xy, yaws = self.place(rng)
    z = scene_lib.TABLE_HEIGHT + self.config["half_size"][2]
    for i, adr in enumerate(self._qpos_adr):
      pose = jnp.concatenate([xy[i], jnp.array([z]), base.yaw_quat(yaws[i])])
      qpos = qpos.at[adr:adr + 7].set(pose)
    return qpos, {}

  def success(self, data, info):
    slot = self.target_slot(info["variation"])
    held = info["held"]
    z = data.xpos[self._item_body[slot], 2]
    return ((held[1] == slot) & (held[0] != slot)
            & (z >= scene_lib.TABLE_HEIGHT + self.config["min_height"]))

  # ---------------------------------------------------------------------------------------------
  def _item_frame(self, data, slot):
    """Centre [3], long axis [3] (world), yaw of the long axis."""
    body = self._item_body[slot]
    centre, axis = data.xpos[body], data.xmat[body][:, 0]
    return centre, axis, jnp.arctan2(axis[1], axis[0])

  def expert_action(self, data, info, k):
    cfg = self.config
    slot = self.target_slot(info["variation"])
    centre, axis, yaw = self._item_frame(data, slot)
    # The two grasp points along the long axis; the giver (right) takes the one with the smaller y.
    sign = jnp.where(axis[1] >= 0, 1.0, -1.0)               # +axis points towards +y
    giver_pt = centre - sign * cfg["grasp_offset"] * axis
    taker_pt = centre + sign * cfg["grasp_offset"] * axis
    # Top-down grasps across the item: TCP x along the item axis. Right arm yaw near +pi/2, left near
    # -pi/2 (their natural wrist angles, facing each other).
    axis_yaw_up = yaw + jnp.where(sign > 0, 0.0, jnp.pi)       # direction of the +y-pointing axis
    right_yaw, left_yaw = axis_yaw_up, axis_yaw_up - jnp.pi
    tcp_pos, tcp_mat = data.site_xpos[self.bound.index.tcp_site], data.site_xmat[
        self.bound.index.tcp_site].reshape(2, 3, 3)
    hold_quat = jax.vmap(robot.mat_to_quat)(tcp_mat)         # current TCP orientations [2, 4]

    # Hand-over pose of the giver: rotate the (item, TCP) pair about z so that the item's +y-pointing
    # axis is along +y, and move the item centre to the hand-over point.
    hx, hz = cfg["handover_xz"]
    delta = _wrap(jnp.pi / 2 - axis_yaw_up)
    rot = _rotz(delta)
    item_goal = jnp.array([hx, 0.0, hz])
    giver_goal = item_goal + rot @ (tcp_pos[0] - centre)
    giver_quat = robot.mat_to_quat(rot @ tcp_mat[0])
    # Where the receiver's grasp point will be after the hand-over move (for its waiting pose).
    taker_goal = item_goal + jnp.array([0.0, cfg["grasp_offset"], 0.0])
    wait = taker_goal + jnp.array([0.0, cfg["wait_offset"][0], cfg["wait_offset"][1]])
    up = jnp.array([0.0, 0.0, cfg["approach"]])
    q_right, q_left = base.top_down_quat(right_yaw), base.top_down_quat(-jnp.pi / 2)

    def act(right_pos, right_quat, right_open, left_pos, left_quat, left_open, ignore):
      return controller_lib.make_action(
          jnp.stack([right_pos, left_pos]), jnp.stack([right_quat, left_quat]),
          jnp.array([right_open, left_open]), jnp.asarray(ignore, jnp.float32))

    keyframes = [
        act(giver_pt + up, q_right, 1.0, wait, q_left, 1.0, jnp.array([0.0, 0.0])),
        act(giver_pt, q_right, 0.0, wait, q_left, 1.0, jnp.array([1.0, 1.0])),
        act(giver_goal, giver_quat, 0.0, wait, q_left, 1.0, jnp.array([0.0, 1.0])),
        act(tcp_pos[0], hold_quat[0], 0.0, taker_pt, base.top_down_quat(left_yaw), 0.0,
            jnp.array([1.0, 1.0])),
        act(tcp_pos[0], hold_quat[0], 1.0, tcp_pos[1], hold_quat[1], 0.0, jnp.array([1.0, 1.0])),
    ]
    return jnp.stack(keyframes)[jnp.clip(k, 0, len(keyframes) - 1)]
