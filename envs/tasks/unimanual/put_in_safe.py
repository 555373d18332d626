"""`put_in_safe`: "put the money away in the safe on the {bottom/middle/top} shelf" (RLBench
put_money_in_safe). Unimanual.

Scene: a safe (a fixture on placement joints, see _arm_frame) open at the front, of three shelves
stacked one above the other, and a bundle of money (`money`, a flat free box, graspable `object`)
lying on a low stand (a fixture, narrower than the bundle) beside the safe. Safe frame: origin at the
front face's bottom centre, x across, y into the safe; the carcass is boxes (floor, two side walls,
back, two shelf boards, top: all `furniture`). Like put_in_drawer's chest, the safe faces the acting
arm diagonally (its outward normal `facing` in the layout frame points back towards the arm and to
the arm's left), so the hand reaches into it with a horizontal approach; the stand is to the safe's
left (seen from the arm), level with its front, the bundle's long side along the safe's axis. (To the
safe's right, nearer the arm's base, the IK from the home pose did not find the low horizontal
pre-grasp pose in 4 of 6 episodes.)

Placement: the safe's front centre jitters in x, y and its yaw by +- `yaw_jitter`; the stand jitters
in the safe's frame (`stand_across`, `stand_out`), the bundle's yaw by +- `money_yaw` about the
safe's.

Variations (3): which shelf: 0 bottom, 1 middle, 2 top.

Success: the bundle's centre lies inside the named shelf (between the side walls, at least
`inside_depth` behind the front face and in front of the back, above that shelf's floor and below the
board above it, in the safe's frame) and no gripper holds it.

Expert (7 keyframes), with a horizontal approach along the safe's axis, the fingers across the bundle
(the finger axis horizontal); only the fingertips and the bundle go into the safe:
  0. pre-grasp `approach` behind the bundle's grasp point (TCP `grasp_from_rear` in front of its rear
     end) and `pre_lift` above it, gripper open;
  1. straight to the grasp point and close: weld;
  2. straight up by `lift`;
  3. straight back out along the safe's axis by `back` (the bundle's front end, beside the safe's side
     wall, then clears its front edge);
  4. carry it (lifted path) so that the bundle's centre is `standoff` in front of the named shelf,
     `clearance` above its floor, the bundle turned to the safe's axis;
  5. straight in: the bundle's centre `insert` behind the front face;
  6. straight down until the bundle's bottom is `drop` above the floor, and open.

The bottom shelf's floor and the stand's top lie 4 cm and 6 cm above the table: with 2 and 3 cm,
the wrist link, since it collides with the table (2026-12-24), dragged on it in the horizontal approach
and the expert succeeded in 27 of seeds 0-31 (31 of 32 when the link passed through the table).

Measured (MJX on CPU, 2026-12-18, expert, episodes spread over the 3 variations): right arm 22/22
(seeds 0-21), left arm 6/6 (seeds 0-5), each from keyframe 6 (the release) on; IK position residual
<= 1 mm in every keyframe; deepest overlap of two geoms 1.4 mm (a finger in the held bundle).
benchmarks/task_success has not been run on it yet.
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
SHELVES = ("bottom", "middle", "top")

# Safe geometry (safe frame, metres).
INNER_HALF_WIDTH = 0.1
DEPTH = 0.2             # front face to the back wall's inner face
WALL = 0.006            # half thickness of walls and boards
PLINTH = 0.04           # the lowest floor's height (4 cm: the hand's horizontal approach keeps the
                        # wrist link, a 4.5 cm capsule about the hand's axis, off the table)
GAP = 0.1               # clear height of one shelf
WOOD = 'rgba="0.3 0.32 0.35 1"'


def floor_z(level):
  """Height of a shelf's floor above the table (safe frame z)."""
  return PLINTH + level * (GAP + 2 * WALL)


FLOORS = np.array([floor_z(i) for i in range(3)], np.float32)   # bottom, middle, top shelf


@base.register
class PutInSafe(base.Task):
  name = "put_in_safe"
  kind = "unimanual"
  num_expert_steps = 7

  @classmethod
  def default_config(cls):
    return {
        "acting_arm": None,            # see _arm_frame.acting_arm (None: the env's, else right)
        "front_x": (0.27, 0.33),       # layout frame: the safe's front centre
        "front_y": (0.0, 0.06),
        "facing": -2.36,               # layout-frame yaw of the front's outward normal (-135 deg)
        "yaw_jitter": 0.2,
        "money_half": (0.035, 0.06, 0.0125),   # across, along (the safe's axis), thickness
        "stand_half": (0.02, 0.04, 0.03),     # its top 6 cm above the table (see PLINTH)
        "stand_across": (-0.27, -0.23),  # stand centre in the safe frame: along the front (-: the
        "stand_out": (-0.02, 0.02),      # arm's left) and out of it
        "money_yaw": 0.2,
        "inside_depth": 0.03,
        # expert
        "approach": 0.08,
        "pre_lift": 0.04,
        "grasp_from_rear": 0.02,
        "lift": 0.05,
        "back": 0.1,
        "standoff": 0.12,
        "clearance": 0.012,
        "insert": 0.08,
        "drop": 0.003,
    }

  def instructions(self):
    return tuple(f"put the money away in the safe on the {s} shelf" for s in SHELVES)

  # ---------------------------------------------------------------------------------------------
  def assets(self):
    c = self.config
    mx, my, mz = c["money_half"]
    sx, sy, sz = c["stand_half"]
    if not (sx < mx and sy < my):
      raise ValueError(f"put_in_safe: stand_half must be smaller than money_half across and along "
                       f"(the fingers pass beside the stand), got {c['stand_half']}, {c['money_half']}")
    if not 2 * mz + c["clearance"] < GAP:
      raise ValueError(f"put_in_safe: the bundle (money_half[2]={mz}) and clearance must fit a shelf {GAP}")
    w, d, top = INNER_HALF_WIDTH, DEPTH, floor_z(3)
    boards = "".join(
        f'<geom name="safe_board_{i}" class="furniture" type="box" pos="0 {d / 2:g} {floor_z(i) - WALL:g}" '
        f'size="{w:g} {d / 2:g} {WALL:g}" {WOOD}/>' for i in range(1, 4))
    safe = f"""
    <body name="safe" pos="0 0 {T}">
      {_arm_frame.placement_joints("safe")}
      <geom name="safe_floor" class="furniture" type="box" pos="0 {d / 2:g} {PLINTH / 2:g}"
            size="{w:g} {d / 2:g} {PLINTH / 2:g}" mass="5" {WOOD}/>
      <geom name="safe_left" class="furniture" type="box" pos="{-w - WALL:g} {d / 2:g} {top / 2:g}"
            size="{WALL:g} {d / 2:g} {top / 2:g}" mass="2" {WOOD}/>
      <geom name="safe_right" class="furniture" type="box" pos="{w + WALL:g} {d / 2:g} {top / 2:g}"
            size="{WALL:g} {d / 2:g} {top / 2:g}" mass="2" {WOOD}/>
      <geom name="safe_back" class="furniture" type="box" pos="0 {d + WALL:g} {top / 2:g}"
            size="{w + 2 * WALL:g} {WALL:g} {top / 2:g}" mass="2" {WOOD}/>
      {boards}
    </body>
    <body name="stand" pos="0 0 {T}">
      {_arm_frame.placement_joints("stand")}
      <geom name="stand_geom" class="furniture" type="box" pos="0 0 {sz:g}" size="{sx:g} {sy:g} {sz:g}"
            mass="0.5" rgba="0.45 0.45 0.48 1"/>
    </body>
    <body name="money" pos="0.2 -0.2 {T + 2 * sz + mz:g}">
      <freejoint/>
      <geom name="money_geom" class="object" type="box" size="{mx:g} {my:g} {mz:g}" density="300"
            rgba="0.45 0.7 0.4 1"/>
    </body>"""
    return scene_lib.TaskAssets(worldbody=safe, graspable=("money",))

  def bind(self, bound):
    super().bind(bound)
    self.frame = _arm_frame.arm_frame(self, bound)
    self._safe_placement = _arm_frame.placement_qpos(bound, "safe")
    self._stand_placement = _arm_frame.placement_qpos(bound, "stand")
    self._safe = bound.body("safe")
    self._money = bound.body("money")
    self._money_qpos = bound.free_qpos("money")
    self._money_slot = bound.slot("money")
    self._tcp = int(bound.index.tcp_site[robot.ARMS.index(self.frame.arm)])

  # ---------------------------------------------------------------------------------------------
  def initialize(self, rng, qpos, variation):
    c = self.config
    f = self.frame
    k = jax.random.split(rng, 6)
    qpos, front, yaw = _arm_frame.place_facing_fixture(qpos, f, self._safe_placement, k[:3], c)
    stand = _arm_frame.in_front_of(front, yaw, base.uniform(k[3], *c["stand_across"]),
                                   base.uniform(k[4], *c["stand_out"]))
    qpos = _arm_frame.set_placement(qpos, self._stand_placement, f.xy(stand), _arm_frame.wrap(f.yaw(yaw)))
    money_yaw = f.yaw(yaw + base.uniform(k[5], -c["money_yaw"], c["money_yaw"]))
    z = T + 2 * c["stand_half"][2] + c["money_half"][2]
    qpos = qpos.at[self._money_qpos:self._money_qpos + 7].set(jnp.concatenate([
        f.xy(stand), jnp.array([z]), base.yaw_quat(money_yaw)]))
    return qpos, {}

  def in_shelf(self, data) -> jax.Array:
    """bool [3]: the bundle's centre inside each shelf (bottom, middle, top)."""
    rot = data.xmat[self._safe].reshape(3, 3)
    local = rot.T @ (data.xpos[self._money] - data.xpos[self._safe])
    inside_x = jnp.abs(local[0]) <= INNER_HALF_WIDTH
    inside_y = (local[1] >= self.config["inside_depth"]) & (local[1] <= DEPTH)
    inside_z = (local[2] >= FLOORS) & (local[2] <= FLOORS + GAP)
    return inside_x & inside_y & inside_z

  def success(self, data, info):
    return self.in_shelf(data)[info["variation"]] & jnp.all(info["held"] != self._money_slot)

  # ---------------------------------------------------------------------------------------------
  def expert_action(self, data, info, k):
    c = self.config
    mx, my, mz = c["money_half"]
    tcp = data.site_xpos[self._tcp]
    tcp_rot = data.site_xmat[self._tcp].reshape(3, 3)
    tcp_quat = robot.mat_to_quat(tcp_rot)
    safe_rot = data.xmat[self._safe].reshape(3, 3)
    inward = safe_rot[:, 1]
    # Picking: approach along the bundle's own long axis, fingers across it.
    money = data.xpos[self._money]
    money_rot = data.xmat[self._money].reshape(3, 3)
    along = money_rot[:, 1] * jnp.sign(jnp.dot(money_rot[:, 1], inward) + 1e-9)
    grasp = money + (c["grasp_from_rear"] - my) * along
    grasp_quat = _arm_frame.frame_quat(along, jnp.array([-along[1], along[0], 0.0]))   # as put_in_drawer's
    pre = grasp - c["approach"] * along + jnp.array([0.0, 0.0, c["pre_lift"]])
    up = tcp + jnp.array([0.0, 0.0, c["lift"]])
    back = tcp - c["back"] * inward
    # Placing: the hand turned to the safe's axis; its target follows from where the bundle sits
    # in the hand now.
    carry_rot = _arm_frame.rotz(jnp.arctan2(inward[1], inward[0]) - jnp.arctan2(along[1], along[0]))
    carry_quat = robot.mat_to_quat(carry_rot @ tcp_rot)
    offset = carry_rot @ (tcp - money)
    level = floor_z(info["variation"])
    front = data.xpos[self._safe]

    def money_at(depth, height):
      return front + depth * inward + jnp.array([0.0, 0.0, level + height])

    entry = money_at(-c["standoff"], mz + c["clearance"]) + offset
    inside = money_at(c["insert"], mz + c["clearance"]) + tcp - money
    rest = tcp - jnp.array([0.0, 0.0, c["clearance"] - c["drop"]])
    kk = jnp.clip(k, 0, self.num_expert_steps - 1)
    pos = jnp.stack([pre, grasp, up, back, entry, inside, rest])[kk]
    quat = jnp.stack([grasp_quat, grasp_quat, tcp_quat, tcp_quat, carry_quat, tcp_quat, tcp_quat])[kk]
    grip = jnp.array([1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0])[kk]
    ignore = jnp.array([1.0, 1.0, 1.0, 1.0, 0.0, 1.0, 1.0])[kk]
    return _arm_frame.arm_action(pos, quat, grip, ignore)
