"""`put_in_drawer`: "put the item in the {top/middle/bottom} drawer" (RLBench put_item_in_drawer).
Unimanual.

Scene: a chest of three drawers (a fixture on placement joints, see _arm_frame) and an item (`item`, a
small free cube, graspable `object`) on the table beside it. The carcass is one solid box; each drawer
is a front plate, a tray behind it (floor, two side walls and a back wall, all `furniture`, so the item
lies in it and the carcass - also furniture - does not collide with it) and a vertical bar handle
(`drawer_{name}_handle`, a graspable capsule body fixed to the drawer) standing off the front; it
slides on a joint along the chest's outward normal, range [0, `max_open`]. A tray is `tray_length`
deep: once the drawer is out by more than that, the tray is clear of the carcass and open from above.
All drawers start CLOSED: the expert opens the named one first (as in RLBench), so the instruction,
not the scene, says which drawer to use. The chest faces the acting arm diagonally (its outward normal
`facing` in the layout frame points back towards the arm and to the arm's left) so that the hand reaches
the handles with a horizontal approach; the item stands to the chest's right (seen from the arm), far
enough (`item_across`) that the hand, going down to it and coming back up, clears both the carcass and
the open drawer beside it.

Placement: the chest's front centre jitters in x, y and its yaw by +- `yaw_jitter`; the item jitters
in the chest's frame (`item_across`, `item_out`) and in yaw.

Variations (3): which drawer: 0 top, 1 middle, 2 bottom.

Success: the item's centre lies inside the named drawer's tray (between its walls, above its floor and
below the walls' top, in the drawer's frame) and no gripper holds it. The item in another drawer, on
the table, or still held over the tray fails.

Expert (11 keyframes, from the current poses like RLBench's waypoints):
  0. pre-grasp `approach` in front of the named drawer's handle, gripper open, horizontal approach,
     fingers across the bar (straight joint path);
  1. straight to the bar (fingertips `grasp_depth` beyond its axis) and close: weld;
  2. pull straight out until the drawer is `pull_to` out;
  3. open the gripper where it is (releases the handle);
  4. back off straight out along the drawer's axis by `approach` (leaving the handle on a joint-space
     path shoved the drawer back in by ~8 cm in some episodes, the tray then no longer clear);
  5. straight up to `safe_height` above the table, in front of the drawers (the lifted path from the
     handle's height straight to the item swept the hand through the drawers' fronts);
  6. above the item (`item_approach`), top-down, the finger axis (the hand's long side) along the
     drawers' axis, wrist yaw = the item's yaw (mod 90 deg) closest to that (lifted joint path): the
     hand keeps its narrow side towards the chest and the open drawer while it goes down;
  7. straight down (TCP at the item's centre) and close: weld;
  8. straight up to `safe_height` with the item, the hand turning to the carrying yaw (the fingers
     parallel to the drawer's front, so the hand stays clear of the drawer above in the tray; near
     the arm's natural yaw, which the IK reaches up there where the grasp yaw failed in some episodes);
  9. carry it (lifted path) to `drop_approach` above the release pose;
  10. straight down to the release pose, `drop_depth` behind the front plate and `drop` above the
     floor, and open: the item drops in. (Going down in one lifted-path keyframe, the joint-space
     path near the arm's base swung the hand ~10 cm in towards the chest, into the handles above.)
After that (never reached: the episode has succeeded) the hand lifts straight up.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from envs import robot
from envs import scene as scene_lib
from envs.tasks import base
from envs.tasks.unimanual import _arm_frame
from envs.tasks.unimanual import _chest

T = scene_lib.TABLE_HEIGHT
DRAWERS = _chest.DRAWERS


@base.register
class PutInDrawer(base.Task):
  name = "put_in_drawer"
  kind = "unimanual"
  num_expert_steps = 11

  @classmethod
  def default_config(cls):
    return {
        "acting_arm": None,            # see _arm_frame.acting_arm (None: the env's, else right)
        "front_x": (0.27, 0.33),       # layout frame: chest front centre
        "front_y": (0.0, 0.06),
        "facing": -2.36,               # layout-frame yaw of the front's outward normal (-135 deg)
        "yaw_jitter": 0.2,
        "max_open": 0.2,
        "tray_length": 0.14,
        "drawer_damping": 5.0,
        "item_half": 0.02,
        "item_across": (0.27, 0.31),   # item centre in the chest frame: along the front (+: the
        "item_out": (0.06, 0.12),      # arm's right) and out of it
        "item_yaw": (-0.6, 0.6),
        # expert
        "approach": 0.1,
        "grasp_depth": 0.015,
        "pull_to": 0.19,
        "item_approach": 0.08,
        "safe_height": 0.4,            # TCP above the table between the drawer and the item
        "drop": 0.012,                 # item bottom above the tray floor when released
        "drop_depth": 0.045,           # item centre behind the front plate when released
        "drop_approach": 0.15,         # the last part of the way down into the tray, straight
    }

  def instructions(self):
    return tuple(f"put the item in the {d} drawer" for d in DRAWERS)

  # ---------------------------------------------------------------------------------------------
  def assets(self):
    c = self.config
    L = c["tray_length"]
    if not L + 2 * _chest.TRAY_WALL_HALF < c["pull_to"] <= c["max_open"]:
      raise ValueError(f"{self.name}: need tray_length + {2 * _chest.TRAY_WALL_HALF} < pull_to <= max_open (the "
                       f"open tray must clear the carcass), got {L}, {c['pull_to']}, {c['max_open']}")
    if L >= _chest.DEPTH:
      raise ValueError(f"{self.name}: tray_length must be < the chest depth {_chest.DEPTH}, got {L}")
    if not c["item_half"] <= c["drop_depth"] <= L - 2 * _chest.TRAY_WALL_HALF - c["item_half"]:
      raise ValueError(f"{self.name}: drop_depth must put the item inside the tray: item_half <= "
                       f"drop_depth <= tray_length - {2 * _chest.TRAY_WALL_HALF} - item_half, got {c['drop_depth']}")
    h = c["item_half"]
    body = _chest.chest_body(T, c["max_open"], c["drawer_damping"],
                             lambda name: _chest.tray_geoms(name, L)) + f"""
    <body name="item" pos="0.2 0.4 {T + h:g}">
      <freejoint/>
      <geom name="item_geom" class="object" type="box" size="{h:g} {h:g} {h:g}" density="500"
            rgba="0.9 0.75 0.2 1"/>
    </body>"""
    return scene_lib.TaskAssets(worldbody=body,
                                graspable=("item",) + _chest.HANDLES)

  def bind(self, bound):
    super().bind(bound)
    self.frame = _arm_frame.arm_frame(self, bound)
    self._placement = _arm_frame.placement_qpos(bound, "chest")
    self._slide_adr = jnp.array([bound.joint_qpos(j) for j in _chest.SLIDES])
    self._drawer = jnp.array([bound.body(f"drawer_{n}") for n in DRAWERS])
    self._handle = jnp.array([bound.body(b) for b in _chest.HANDLES])
    self._chest = bound.body("chest")
    self._item = bound.body("item")
    self._item_qpos = bound.free_qpos("item")
    self._item_slot = bound.slot("item")
    self._tcp = int(bound.index.tcp_site[robot.ARMS.index(self.frame.arm)])

  # ---------------------------------------------------------------------------------------------
  def initialize(self, rng, qpos, variation):
    c = self.config
    k = jax.random.split(rng, 6)
    qpos, front, yaw = _arm_frame.place_facing_fixture(qpos, self.frame, self._placement, k[:3], c)
    item = _arm_frame.in_front_of(front, yaw, base.uniform(k[3], *c["item_across"]),
                                  base.uniform(k[4], *c["item_out"]))
    item_yaw = yaw + base.uniform(k[5], *c["item_yaw"])
    qpos = qpos.at[self._item_qpos:self._item_qpos + 7].set(jnp.concatenate([
        self.frame.xy(item), jnp.array([T + c["item_half"]]), base.yaw_quat(self.frame.yaw(item_yaw))]))
    return qpos, {}

  def opening(self, data) -> jax.Array:
    """How far each drawer (top, middle, bottom) is out [3] (m)."""
    return data.qpos[self._slide_adr]

  def item_in_drawer(self, data) -> jax.Array:
    """bool [3]: the item's centre inside each drawer's tray (top, middle, bottom)."""
    return _chest.in_trays(data, self._drawer, data.xpos[self._item], self.config["tray_length"])

  def success(self, data, info):
    return self.item_in_drawer(data)[info["variation"]] & jnp.all(info["held"] != self._item_slot)

  # ---------------------------------------------------------------------------------------------
  def expert_action(self, data, info, k):
    c = self.config
    v = info["variation"]
    natural = self.frame.yaw(_arm_frame.NATURAL_YAW)
    tcp = data.site_xpos[self._tcp]
    tcp_rot = data.site_xmat[self._tcp].reshape(3, 3)
    tcp_quat = robot.mat_to_quat(tcp_rot)
    # Opening the drawer (0-4).
    handle = data.xpos[self._handle[v]]
    out = -data.xmat[self._chest].reshape(3, 3)[:, 1]
    approach = -out
    side = _arm_frame.frame_quat(approach, jnp.array([-approach[1], approach[0], 0.0]))
    to_go = c["pull_to"] - self.opening(data)[v]
    pre, grasp, pull = handle + c["approach"] * out, handle - c["grasp_depth"] * out, tcp + to_go * out
    # Picking the item (6-7).
    item = data.xpos[self._item]
    item_x = data.xmat[self._item].reshape(3, 3)[:, 0]
    item_yaw = jnp.arctan2(item_x[1], item_x[0])
    # The finger axis (the hand's long side) along the drawers' axis: the hand then keeps its narrow
    # side towards the chest and the open drawer beside the item while it goes down to it.
    along = _arm_frame.closest_equivalent_yaw(jnp.arctan2(out[1], out[0]) + jnp.pi / 2, natural)
    down = base.top_down_quat(_arm_frame.closest_equivalent_yaw(item_yaw, along, jnp.pi / 2))
    above = item + jnp.array([0.0, 0.0, c["item_approach"]])
    # Dropping it in (8-10): the hand turned so that its x (thin side) points along the drawer's axis.
    drawer = data.xpos[self._drawer[v]]
    drawer_rot = data.xmat[self._drawer[v]].reshape(3, 3)
    drop = drawer + drawer_rot @ jnp.array(
        [0.0, c["drop_depth"], _chest.TRAY_FLOOR_TOP + c["item_half"] + c["drop"]])
    hand_yaw = jnp.arctan2(tcp_rot[1, 0], tcp_rot[0, 0])
    want = _arm_frame.closest_equivalent_yaw(jnp.arctan2(out[1], out[0]), natural)
    rot = _arm_frame.rotz(_arm_frame.wrap(want - hand_yaw))
    carry, carry_quat = drop + rot @ (tcp - item), robot.mat_to_quat(rot @ tcp_rot)
    lift = tcp + jnp.array([0.0, 0.0, c["item_approach"]])

    over_drop = carry + jnp.array([0.0, 0.0, c["drop_approach"]])
    retreat = tcp + c["approach"] * out
    rise = tcp.at[2].set(T + c["safe_height"])

    kk = jnp.clip(k, 0, 11)
    pos = jnp.stack([pre, grasp, pull, tcp, retreat, rise, above, item, rise, over_drop, carry, lift])[kk]
    quat = jnp.stack([side, side, tcp_quat, tcp_quat, tcp_quat, tcp_quat, down, down, carry_quat,
                      carry_quat, carry_quat, tcp_quat])[kk]
    grip = jnp.array([1.0, 0.0, 0.0, 1.0, 1.0, 1.0, 1.0, 0.0, 0.0, 0.0, 1.0, 1.0])[kk]
    ignore = jnp.array([1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 0.0, 1.0, 1.0, 0.0, 1.0, 1.0])[kk]
    return _arm_frame.arm_action(pos, quat, grip, ignore)
