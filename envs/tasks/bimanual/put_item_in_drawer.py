"""`put_item_in_drawer` (PerAct2 bimanual_put_item_in_drawer, REFERENCE's optional 13th task): "put the
item into the {top/middle/bottom} drawer". Long. Not one of Table 1's 12 tasks (`in_table1 = False`).

Scene: the chest of three drawers of the unimanual drawer tasks (unimanual/_chest: a solid carcass,
each drawer a front plate, an open-topped tray behind it and a vertical bar handle; all drawers start
CLOSED) stands at the table's far end (+x) on placement joints, its front facing back towards the arms'
base line (-x), so that a drawer slides out along -x between the two arms. An item (`item`, a small
free cube) waits on the table on the left arm's side. The right arm opens the named drawer (a
horizontal approach along +x, fingers across the bar); the left arm picks the item and drops it into
the open tray from above.

Placement: the chest's front centre jitters in x, y (`front_x`, `front_y`) and its facing by
+- `yaw_jitter`; the item in x, y (`item_x`, `item_y`) and yaw (`item_yaw`).

Variations (3): which drawer: 0 top, 1 middle, 2 bottom.

Success (unimanual/put_in_drawer's): the item's centre inside the named drawer's tray and no gripper
holds it. In another drawer, on the table, or still held over the tray fails.

Expert keyframes (computed from the current state):
  0. right: `approach` in front of the named drawer's handle, open, horizontal approach along the
     chest's depth, fingers across the bar (straight joint path); left: `item_approach` above the item,
     top-down, wrist yaw = the item's yaw (mod 90 deg) closest to the left arm's natural yaw (lifted
     path);
  1. right: straight to the bar (fingertips `grasp_depth` beyond its axis) and close (weld); left:
     straight down (TCP at the item's centre) and close (weld);
  2. right: pulls straight out until the drawer is `pull_to` out (the tray is then clear of the
     carcass, open from above); left: straight up to `safe_height` above the table with the item;
  3. right: opens where it is (releases the handle); left: holds;
  4. right: backs off straight out by `approach`; left: holds;
  5. left: (lifted path) `drop_approach` above the release pose, the hand turned so that its thin
     side points along the drawer's axis; right: holds;
  6. left: straight down to the release pose, `drop_depth` behind the front plate and `drop` above the
     tray floor, and opens: the item drops in; right: holds;
After that (never reached: the episode has succeeded) the left hand goes straight back up.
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
from envs.tasks.unimanual import _chest
from envs.tasks.unimanual import put_in_drawer

T = scene_lib.TABLE_HEIGHT
DRAWERS = _chest.DRAWERS
# The left arm's top-down yaw of a relaxed wrist: the right arm's (_arm_frame.NATURAL_YAW) turned by
# the half turn that maps the right arm's base pose onto the left's.
LEFT_NATURAL_YAW = _arm_frame.NATURAL_YAW - np.pi


@base.register
class PutItemInDrawer(put_in_drawer.PutInDrawer):
  """put_in_drawer's chest, item, scene and success (its `assets`, `bind`, `success`); its own layout
  (the chest facing the arms' base line), instructions (PerAct2's) and two-arm expert."""
  name = "put_item_in_drawer"
  kind = "bimanual"
  num_expert_steps = 7
  in_table1 = False

  @classmethod
  def default_config(cls):
    return {
        "front_x": (0.38, 0.42),       # world xy of the chest front's centre
        "front_y": (-0.04, 0.02),
        "facing": np.pi,               # world yaw of the front's outward normal (-x)
        "yaw_jitter": 0.15,
        "max_open": 0.2,
        "tray_length": 0.14,
        "drawer_damping": 5.0,
        "item_half": 0.02,
        "item_x": (-0.12, -0.04),
        "item_y": (0.19, 0.26),
        "item_yaw": (-0.6, 0.6),
        # expert
        "approach": 0.1,
        "grasp_depth": 0.015,
        "pull_to": 0.19,
        "item_approach": 0.08,
        "safe_height": 0.3,            # left: TCP above the table while carrying the item
        "drop": 0.012,                 # item bottom above the tray floor when released
        "drop_depth": 0.06,            # item centre behind the front plate when released
        "drop_approach": 0.15,         # the last part of the way down into the tray, straight
    }

  def instructions(self):
    return tuple(f"put the item into the {d} drawer" for d in DRAWERS)

  def bind(self, bound):
    super().bind(bound)
    self._tcps = jnp.asarray(bound.index.tcp_site)   # both arms' (put_in_drawer's `_tcp`: the acting one)

  # ---------------------------------------------------------------------------------------------
  def initialize(self, rng, qpos, variation):
    c = self.config
    k = jax.random.split(rng, 6)
    front = jnp.array([base.uniform(k[0], *c["front_x"]), base.uniform(k[1], *c["front_y"])])
    facing = c["facing"] + base.uniform(k[2], -c["yaw_jitter"], c["yaw_jitter"])
    qpos = _arm_frame.set_placement(qpos, self._placement, front, _arm_frame.wrap(facing + jnp.pi / 2))
    item = jnp.array([base.uniform(k[3], *c["item_x"]), base.uniform(k[4], *c["item_y"]), T + c["item_half"]])
    item_quat = base.yaw_quat(base.uniform(k[5], *c["item_yaw"]))
    qpos = qpos.at[self._item_qpos:self._item_qpos + 7].set(jnp.concatenate([item, item_quat]))
    return qpos, {}

  # ---------------------------------------------------------------------------------------------
  def expert_action(self, data, info, k):
    c = self.config
    v = info["variation"]
    tcp = data.site_xpos[self._tcps]
    tcp_rot = data.site_xmat[self._tcps].reshape(2, 3, 3)
    tcp_quat = jax.vmap(robot.mat_to_quat)(tcp_rot)
    out = -data.xmat[self._chest].reshape(3, 3)[:, 1]    # the chest's outward normal (horizontal)

    # Right: opens the drawer (0-2), lets go (3) and backs off (4).
    handle = data.xpos[self._handle[v]]
    side = _arm_frame.frame_quat(-out, jnp.array([out[1], -out[0], 0.0]))
    to_go = c["pull_to"] - self.opening(data)[v]
    right_pos = jnp.stack([handle + c["approach"] * out, handle - c["grasp_depth"] * out,
                           tcp[0] + to_go * out, tcp[0], tcp[0] + c["approach"] * out])[jnp.clip(k, 0, 4)]
    right_pos = jnp.where(k <= 4, right_pos, tcp[0])
    right_quat = jnp.where(k <= 1, side, tcp_quat[0])

    # Left: picks the item (0-2), carries it over the open tray (5) and drops it in (6).
    item = data.xpos[self._item]
    item_x = data.xmat[self._item].reshape(3, 3)[:, 0]
    item_yaw = jnp.arctan2(item_x[1], item_x[0])
    down = base.top_down_quat(_arm_frame.closest_equivalent_yaw(item_yaw, LEFT_NATURAL_YAW, jnp.pi / 2))
    drawer = data.xpos[self._drawer[v]]
    drawer_rot = data.xmat[self._drawer[v]].reshape(3, 3)
    drop = drawer + drawer_rot @ jnp.array(
        [0.0, c["drop_depth"], _chest.TRAY_FLOOR_TOP + c["item_half"] + c["drop"]])
    want = _arm_frame.closest_equivalent_yaw(jnp.arctan2(out[1], out[0]), LEFT_NATURAL_YAW)
    turn = _arm_frame.rotz(_arm_frame.wrap(want - _arm_frame.yaw_of(tcp_rot[1])))
    release, release_quat = drop + turn @ (tcp[1] - item), robot.mat_to_quat(turn @ tcp_rot[1])
    left_pos = jnp.stack([
        item.at[2].add(c["item_approach"]), item, tcp[1].at[2].set(T + c["safe_height"]), tcp[1], tcp[1],
        release.at[2].add(c["drop_approach"]), release,
        tcp[1].at[2].add(c["drop_approach"])])[jnp.clip(k, 0, 7)]
    left_quat = jnp.where(k <= 1, down, jnp.where((k == 5) | (k == 6), release_quat, tcp_quat[1]))

    grip = jnp.array([jnp.where((k == 0) | (k >= 3), 1.0, 0.0), jnp.where((k == 0) | (k >= 6), 1.0, 0.0)])
    ignore = jnp.array([1.0, jnp.where((k == 0) | (k == 5), 0.0, 1.0)])
    return controller_lib.make_action(jnp.stack([right_pos, left_pos]),
                                      jnp.stack([right_quat, left_quat]), grip, ignore)
