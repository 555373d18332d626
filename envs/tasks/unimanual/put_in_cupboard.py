"""`put_in_cupboard`: "put the {grocery} in the cupboard" (RLBench put_groceries_in_cupboard).
Unimanual.

Scene: a cupboard (a fixture on placement joints, see _arm_frame) on the far half, open at the front
and facing the acting arm's base; its compartment sits on a solid base block `BASE` above the table,
like a wall cupboard over a counter, so a grocery carried in passes above the others. Cupboard frame:
origin at the front face's bottom centre, x across, y into the cupboard (all boxes, `furniture`).
Nine groceries (free boxes of their own sizes and colours, graspable `object`s: GROCERIES) stand
upright in a 3 x 3 grid on the near half, in a random order. Their heights differ by at most 2 cm:
the hand's body, 4.5 cm above the fingertips and 19 cm long along the finger axis, then passes over
the neighbours of the grocery it grasps.

Placement: the cupboard's front centre jitters in x, y and its facing by +- `yaw_jitter`; which
grocery stands in which grid cell is a random permutation, each jitters by +- `cell_jitter` and its
yaw by +- `grocery_yaw` (the finger axis, a grocery's local y, along the layout x).

Variations (9): which grocery, GROCERIES[v].

Success: the named grocery's centre lies inside the compartment (between the side walls, at least
`inside_depth` behind the front face and in front of the back, above the floor and below the top, in
the cupboard frame) and no gripper holds it.

Expert (5 keyframes), top-down, the fingers across the grocery's narrow side:
  0. `approach` above the grasp point (TCP `grasp_depth` below the grocery's top), gripper open, at
     the wrist yaw of the two equivalent ones nearest the natural one;
  1. straight down and close: weld;
  2. carry it (lifted path) to `standoff` in front of the compartment, its bottom `clearance` above
     the floor (the hand keeps its orientation; the target follows from where the grocery sits in the
     hand now);
  3. straight in: the grocery's centre `insert` behind the front face;
  4. straight down until its bottom is `drop` above the floor, and open (repeated once released,
     this keyframe holds the hand still).

Layout notes: top-down IK from the home pose misses closer than about 0.27 m in front of the arm's
base at these heights (mapped for 0.19-0.27 m), so the grid's near row is 0.3 m from it (a layout
with the near row 0.25 m from the base failed 1 of 18 episodes there); the cupboard faces the base nearly head-on, so
its front corner stays clear of the hand over the far row's outer cell (turned more, it blocked the
hand in 3 of 45 episodes).

Measured (MJX on CPU, 2026-12-18, jit + scan over vmap'd env.step, 6 keyframes, the 9 variations in
turn): right arm 27/27 (seeds 36-62), left arm 18/18 (seeds 9-26), success from keyframe 4 on; IK
position residual <= 1 mm in every keyframe; deepest overlap of two geoms 1.2 mm. In 5 of the 27
right-arm and 2 of the 18 left-arm episodes the arm knocked a neighbour of the grasped grocery 3-10
cm aside while carrying it away; not fixed. benchmarks/task_success has not been run on it yet.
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
# name: (half sizes (x, y = the narrow side the fingers close across, z), rgba)
GROCERIES = {
    "crackers": ((0.04, 0.016, 0.05), "0.85 0.35 0.2 1"),
    "chocolate jello": ((0.024, 0.014, 0.04), "0.42 0.26 0.16 1"),
    "strawberry jello": ((0.024, 0.014, 0.04), "0.92 0.42 0.55 1"),
    "soup": ((0.02, 0.02, 0.045), "0.8 0.1 0.12 1"),
    "tuna": ((0.026, 0.026, 0.04), "0.5 0.7 0.9 1"),
    "spam": ((0.028, 0.016, 0.042), "0.25 0.35 0.75 1"),
    "coffee": ((0.025, 0.025, 0.048), "0.15 0.15 0.15 1"),
    "mustard": ((0.022, 0.015, 0.05), "0.95 0.85 0.1 1"),
    "sugar": ((0.03, 0.016, 0.046), "0.95 0.95 0.95 1"),
}
NAMES = tuple(GROCERIES)
BODIES = tuple("grocery_" + n.replace(" ", "_") for n in NAMES)
HALF = np.array([GROCERIES[n][0] for n in NAMES], np.float32)   # [9, 3]

# Cupboard geometry (metres, cupboard frame).
INNER_HALF_WIDTH = 0.15
DEPTH = 0.2             # front face to the back wall's inner face
WALL = 0.006            # half thickness of walls and boards
BASE = 0.12             # the compartment's floor above the table
GAP = 0.34              # the compartment's clear height
WOOD = 'rgba="0.55 0.42 0.3 1"'


@base.register
class PutInCupboard(base.Task):
  name = "put_in_cupboard"
  kind = "unimanual"
  num_expert_steps = 5

  @classmethod
  def default_config(cls):
    return {
        "acting_arm": None,            # see _arm_frame.acting_arm (None: the env's, else right)
        "front_x": (0.26, 0.32),       # layout frame: the cupboard's front centre
        "front_y": (0.07, 0.1),
        "facing": -1.62,               # layout-frame yaw of the front's outward normal (about towards the base)
        "yaw_jitter": 0.1,
        "grid_x": (0.06, 0.19, 0.32),  # layout frame: the grid's columns and rows
        "grid_y": (-0.22, -0.13, -0.045),
        "cell_jitter": 0.008,
        "grocery_yaw": 0.2,
        "inside_depth": 0.04,
        # expert
        "approach": 0.08,
        "grasp_depth": 0.02,
        "standoff": 0.12,
        "clearance": 0.015,
        "insert": 0.1,
        "drop": 0.004,
    }

  def instructions(self):
    return tuple(f"put the {n} in the cupboard" for n in NAMES)

  # ---------------------------------------------------------------------------------------------
  def assets(self):
    c = self.config
    if len(c["grid_x"]) * len(c["grid_y"]) != len(NAMES):
      raise ValueError(f"put_in_cupboard: grid_x x grid_y must have {len(NAMES)} cells, got "
                       f"{len(c['grid_x'])} x {len(c['grid_y'])}")
    w, d, top = INNER_HALF_WIDTH, DEPTH, BASE + GAP
    cupboard = f"""
    <body name="cupboard" pos="0 0 {T}">
      {_arm_frame.placement_joints("cupboard")}
      <geom name="cupboard_base" class="furniture" type="box" pos="0 {d / 2:g} {BASE / 2:g}"
            size="{w + 2 * WALL:g} {d / 2:g} {BASE / 2:g}" mass="5" {WOOD}/>
      <geom name="cupboard_left" class="furniture" type="box" pos="{-w - WALL:g} {d / 2:g} {(BASE + top) / 2:g}"
            size="{WALL:g} {d / 2:g} {GAP / 2:g}" mass="2" {WOOD}/>
      <geom name="cupboard_right" class="furniture" type="box" pos="{w + WALL:g} {d / 2:g} {(BASE + top) / 2:g}"
            size="{WALL:g} {d / 2:g} {GAP / 2:g}" mass="2" {WOOD}/>
      <geom name="cupboard_back" class="furniture" type="box" pos="0 {d + WALL:g} {(top + WALL) / 2:g}"
            size="{w + 2 * WALL:g} {WALL:g} {(top + WALL) / 2:g}" mass="2" {WOOD}/>
      <geom name="cupboard_top" class="furniture" type="box" pos="0 {d / 2:g} {top + WALL:g}"
            size="{w + 2 * WALL:g} {d / 2:g} {WALL:g}" mass="2" {WOOD}/>
    </body>"""
    groceries = "".join(f"""
    <body name="{body}" pos="{0.1 * i:g} -0.6 {T + half[2]:g}">
      <freejoint/>
      <geom name="{body}_geom" class="object" type="box" size="{half[0]:g} {half[1]:g} {half[2]:g}"
            density="300" rgba="{GROCERIES[name][1]}"/>
    </body>""" for i, (name, body, half) in enumerate(zip(NAMES, BODIES, HALF)))
    return scene_lib.TaskAssets(worldbody=cupboard + groceries, graspable=BODIES)

  def bind(self, bound):
    super().bind(bound)
    self.frame = _arm_frame.arm_frame(self, bound)
    self._placement = _arm_frame.placement_qpos(bound, "cupboard")
    self._cupboard = bound.body("cupboard")
    self._grocery = jnp.asarray([bound.body(b) for b in BODIES])
    self._grocery_qpos = [bound.free_qpos(b) for b in BODIES]
    self._slot = jnp.asarray([bound.slot(b) for b in BODIES])
    self._tcp = int(bound.index.tcp_site[robot.ARMS.index(self.frame.arm)])

  # ---------------------------------------------------------------------------------------------
  def initialize(self, rng, qpos, variation):
    c = self.config
    f = self.frame
    k = jax.random.split(rng, 6)
    qpos, _, _ = _arm_frame.place_facing_fixture(qpos, f, self._placement, k[:3], c)
    cells = jnp.stack(jnp.meshgrid(jnp.asarray(c["grid_x"]), jnp.asarray(c["grid_y"])), -1).reshape(-1, 2)
    cells = jax.random.permutation(k[3], cells)
    cells = cells + base.uniform(k[4], -c["cell_jitter"], c["cell_jitter"], cells.shape)
    yaws = jnp.pi / 2 + base.uniform(k[5], -c["grocery_yaw"], c["grocery_yaw"], (len(NAMES),))
    for i, adr in enumerate(self._grocery_qpos):
      pose = jnp.concatenate([f.xy(cells[i]), jnp.array([T + HALF[i, 2]]), base.yaw_quat(f.yaw(yaws[i]))])
      qpos = qpos.at[adr:adr + 7].set(pose)
    return qpos, {}

  def in_cupboard(self, data) -> jax.Array:
    """bool [9]: each grocery's centre inside the compartment."""
    rot = data.xmat[self._cupboard].reshape(3, 3)
    local = (data.xpos[self._grocery] - data.xpos[self._cupboard]) @ rot
    inside_x = jnp.abs(local[:, 0]) <= INNER_HALF_WIDTH
    inside_y = (local[:, 1] >= self.config["inside_depth"]) & (local[:, 1] <= DEPTH)
    inside_z = (local[:, 2] >= BASE) & (local[:, 2] <= BASE + GAP)
    return inside_x & inside_y & inside_z

  def success(self, data, info):
    v = info["variation"]
    return self.in_cupboard(data)[v] & jnp.all(info["held"] != self._slot[v])

  # ---------------------------------------------------------------------------------------------
  def expert_action(self, data, info, k):
    c = self.config
    v = info["variation"]
    half = jnp.asarray(HALF)[v]
    tcp = data.site_xpos[self._tcp]
    tcp_quat = robot.mat_to_quat(data.site_xmat[self._tcp].reshape(3, 3))
    grocery = data.xpos[self._grocery[v]]
    grocery_yaw = _arm_frame.yaw_of(data.xmat[self._grocery[v]].reshape(3, 3))
    # The fingers (the TCP's y, (sin yaw, -cos yaw)) along the grocery's local y.
    grasp_yaw = _arm_frame.closest_equivalent_yaw(grocery_yaw, self.frame.yaw(_arm_frame.NATURAL_YAW))
    down = base.top_down_quat(grasp_yaw)
    grasp = grocery + jnp.array([0.0, 0.0, half[2] - c["grasp_depth"]])
    inward = data.xmat[self._cupboard].reshape(3, 3)[:, 1]
    front = data.xpos[self._cupboard]
    in_hand = tcp - grocery

    def grocery_at(depth, lift):
      return front + depth * inward + jnp.array([0.0, 0.0, BASE + lift + half[2]])

    entry = grocery_at(-c["standoff"], c["clearance"]) + in_hand
    inside = grocery_at(c["insert"], c["clearance"]) + in_hand
    held = jnp.any(info["held"] == self._slot[v])
    rest = jnp.where(held, tcp - jnp.array([0.0, 0.0, c["clearance"] - c["drop"]]), tcp)   # released: stay
    kk = jnp.clip(k, 0, self.num_expert_steps - 1)
    pos = jnp.stack([grasp + jnp.array([0.0, 0.0, c["approach"]]), grasp, entry, inside, rest])[kk]
    quat = jnp.stack([down, down, tcp_quat, tcp_quat, tcp_quat])[kk]
    grip = jnp.array([1.0, 0.0, 0.0, 0.0, 1.0])[kk]
    ignore = jnp.array([0.0, 1.0, 0.0, 1.0, 1.0])[kk]
    return _arm_frame.arm_action(pos, quat, grip, ignore)
