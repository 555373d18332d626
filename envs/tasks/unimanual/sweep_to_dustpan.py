"""`sweep_to_dustpan`: "sweep dirt to the {tall/short} dustpan" (RLBench sweep_to_dustpan_of_size).

Unimanual. Scene, all on the table:
  * a broom (`broom`, free, graspable `object`): a flat head (a box, its long side along the body's y,
    the sweeping face normal to the body's x) and a vertical handle (capsule); it stands on its head;
  * `num_dirt` pieces of dirt (`dirt{i}`, small free spheres with rolling friction, `object`) in a
    cluster (a jittered dice pattern);
  * two dustpans (fixtures on placement joints, see _arm_frame), one on each side of the cluster, their
    open mouths facing it: a floor (visual: the dirt lies on the table inside it), a back wall and two
    low side walls. The TALL dustpan has a high back wall and an upright handle, the SHORT one a low
    back wall and a short handle; which side each stands on is random.

Placement: cluster centre, broom position and yaw, and each dustpan's distance and yaw jitter.

Variations (2): 0 tall, 1 short: the dustpan to sweep the dirt into.

Success: every piece of dirt lies inside the named dustpan's floor (in its frame) on the table.

Expert (7 keyframes, from the current poses like RLBench's waypoints):
  0. above the top of the handle, gripper open, top-down, wrist yaw chosen so that the hand ends at the
     arm's natural yaw once the broom is turned to sweep;
  1. straight down (TCP `grasp_below_top` under the handle's top) and close: weld;
  2. carry the broom (lifted path) to behind the cluster on the line from the cluster through the
     dustpan, its head across that line and `sweep_clearance` above the table; the hand's target
     follows from the broom's pose in the hand measured now;
  3-6. sweep straight towards the dustpan's centre in `_SWEEPS` (4) keyframes, each an equal share of the
     way left, up to `sweep_stop` before the centre. Every keyframe's move takes the same time, so the
     short moves keep the head slow: sweeping in two keyframes (0.12 m each) kicked dirt over the other
     pieces, past the head's ends and over the pan's low side walls (that expert: 81% / 88% on 16
     seeds per variation, 2026-12-17, CPU).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from envs import robot
from envs import scene as scene_lib
from envs.tasks import base
from envs.tasks.unimanual import _arm_frame

T = scene_lib.TABLE_HEIGHT
PANS = ("tall", "short")

# Broom (body frame: origin at the head's centre).
_HEAD_HALF = (0.016, 0.085, 0.012)
_HANDLE_TOP = 0.22            # above the head's centre
_HANDLE_RADIUS = 0.011
# Dustpan (frame: origin on the table at the floor's centre; the mouth faces -x).
_PAN_HALF = (0.06, 0.11)      # floor
_WALL = 0.005                 # half thickness
_SIDE_HEIGHT = 0.015
_BACK_HEIGHT = {"tall": 0.08, "short": 0.04}
_SWEEPS = 4                   # the expert's sweep keyframes
# Dirt cluster: a dice-5 pattern (layout frame, before jitter).
_DICE = ((0.0, 0.0), (0.02, 0.025), (0.02, -0.025), (-0.02, 0.025), (-0.02, -0.025))


@base.register
class SweepToDustpan(base.Task):
  name = "sweep_to_dustpan"
  kind = "unimanual"
  num_expert_steps = 3 + _SWEEPS

  @classmethod
  def default_config(cls):
    return {
        "acting_arm": None,            # see _arm_frame.acting_arm (None: the env's, else right)
        "num_dirt": 5,
        "dirt_radius": 0.009,
        "dirt_rolling_friction": 0.01,   # m: dirt rolls a few mm, not away across the table
        "dirt_jitter": 0.004,          # per piece, in x and y (pieces never start overlapping)
        "cluster_x": (0.17, 0.23),     # layout frame
        "cluster_y": (-0.1, -0.05),
        "pan_distance": (0.18, 0.21),  # cluster centre -> dustpan floor centre, along layout x
        "pan_offset_y": (-0.02, 0.02),
        "pan_yaw_jitter": 0.15,
        "broom_offset": ((-0.05, 0.05), (0.12, 0.15)),   # broom from the cluster centre (x, y)
        "broom_yaw": (-1.2, 1.2),
        "max_height": 0.03,            # success: dirt centre below table + this
        # expert
        "approach": 0.08,
        "grasp_below_top": 0.025,
        # Head bottom above the table while sweeping. The hand's target is then within 2 mm of a
        # voxel centre (z = 0.965 m; V = 100 over the scene bounds), so the policy's discretised
        # keyframe keeps the head ~9 mm up. At 0.005 the target sat 0.3 mm below a voxel boundary,
        # the discretised hand went 5 mm lower and the head dragged on the table (0.1 mm up): 30/32
        # on variation 0 (2026-12-21, see benchmarks/RESULTS.md).
        "sweep_clearance": 0.0095,
        "start_gap": 0.025,            # head face behind the rearmost dirt at the start
        "sweep_stop": 0.03,            # the head's centre stops this far before the pan's centre
    }

  def instructions(self):
    return tuple(f"sweep dirt to the {p} dustpan" for p in PANS)

  def dirt_names(self) -> tuple[str, ...]:
    return tuple(f"dirt{i}" for i in range(self.config["num_dirt"]))

  # ---------------------------------------------------------------------------------------------
  def assets(self):
    c = self.config
    if not 1 <= c["num_dirt"] <= len(_DICE):
      raise ValueError(f"sweep_to_dustpan: num_dirt must be in 1..{len(_DICE)}, got {c['num_dirt']}")
    px = _PAN_HALF[0]
    pan_rgba, handle_rgba = 'rgba="0.3 0.45 0.6 1"', 'rgba="0.2 0.2 0.22 1"'
    pans = []
    for p in PANS:
      back = _BACK_HEIGHT[p]
      if p == "tall":   # an upright handle rising from the back wall
        handle = (f'<geom name="dustpan_{p}_handle" class="visual" type="capsule" '
                  f'fromto="{px + _WALL:g} 0 {back:g} {px + 0.02:g} 0 0.26" size="0.01" {handle_rgba}/>')
      else:             # a short handle sticking out backwards
        handle = (f'<geom name="dustpan_{p}_handle" class="visual" type="capsule" '
                  f'fromto="{px + 2 * _WALL:g} 0 {back * 0.6:g} {px + 0.11:g} 0 {back * 0.8:g}" size="0.01" '
                  f'{handle_rgba}/>')
      pans.append(f"""
    <body name="dustpan_{p}" pos="0 0 {T}">
      {_arm_frame.placement_joints(f"dustpan_{p}")}
      {dustpan_geoms(f"dustpan_{p}", back, "furniture", (0.2, 0.2, 0.1), pan_rgba)}
      {handle}
    </body>""")
    body = broom_xml() + "".join(pans) + dirt_xml(self.dirt_names(), c)
    return scene_lib.TaskAssets(worldbody=body, graspable=("broom",))

  def bind(self, bound):
    super().bind(bound)
    self.frame = _arm_frame.arm_frame(self, bound)
    self._broom = bound.body("broom")
    self._broom_qpos = bound.free_qpos("broom")
    self._dirt = jnp.array([bound.body(n) for n in self.dirt_names()])
    self._dirt_qpos = [bound.free_qpos(n) for n in self.dirt_names()]
    self._pan_placement = [_arm_frame.placement_qpos(bound, f"dustpan_{p}") for p in PANS]
    self._pan = jnp.array([bound.body(f"dustpan_{p}") for p in PANS])
    self._tcp = int(bound.index.tcp_site[robot.ARMS.index(self.frame.arm)])

  # ---------------------------------------------------------------------------------------------
  def initialize(self, rng, qpos, variation):
    c = self.config
    k = jax.random.split(rng, 9)
    r = c["dirt_radius"]
    f = self.frame
    centre = jnp.array([base.uniform(k[0], *c["cluster_x"]), base.uniform(k[1], *c["cluster_y"])])
    n = c["num_dirt"]
    offsets = jnp.asarray(_DICE[:n]) + base.uniform(k[2], -c["dirt_jitter"], c["dirt_jitter"], (n, 2))
    for i, adr in enumerate(self._dirt_qpos):
      xyz = jnp.concatenate([centre + offsets[i], jnp.array([T + r])])
      qpos = qpos.at[adr:adr + 7].set(jnp.concatenate([f.xy(xyz), jnp.array([1.0, 0.0, 0.0, 0.0])]))
    # Dustpans: one on each side (layout +-x), mouths towards the cluster; which one where is random.
    side = jnp.where(jax.random.bernoulli(k[3]), 1.0, -1.0) * jnp.array([1.0, -1.0])
    dist = base.uniform(k[4], *c["pan_distance"], (2,))
    dy = base.uniform(k[5], *c["pan_offset_y"], (2,))
    yaw_jitter = base.uniform(k[6], -c["pan_yaw_jitter"], c["pan_yaw_jitter"], (2,))
    for i, adr in enumerate(self._pan_placement):
      xy = centre + jnp.array([side[i] * dist[i], dy[i]])
      yaw = jnp.where(side[i] > 0, 0.0, jnp.pi) + yaw_jitter[i]     # mouth (-x) towards the cluster
      qpos = _arm_frame.set_placement(qpos, adr, f.xy(xy), _arm_frame.wrap(f.yaw(yaw)))
    (bx0, bx1), (by0, by1) = c["broom_offset"]
    kb = jax.random.split(k[7], 3)
    broom = centre + jnp.array([base.uniform(kb[0], bx0, bx1), base.uniform(kb[1], by0, by1)])
    broom_yaw = f.yaw(base.uniform(kb[2], *c["broom_yaw"]))
    qpos = qpos.at[self._broom_qpos:self._broom_qpos + 7].set(jnp.concatenate([
        f.xy(broom), jnp.array([T + _HEAD_HALF[2]]), base.yaw_quat(broom_yaw)]))
    return qpos, {}

  def dirt_in_pan(self, data) -> jax.Array:
    """bool [2, num_dirt]: which dirt lies inside each dustpan's floor (tall, short), on the table."""
    pos = data.xpos[self._dirt]                                    # [n, 3]
    rot = data.xmat[self._pan].reshape(-1, 3, 3)                  # [2, 3, 3]
    local = jnp.einsum("pji,pnj->pni", rot, pos[None] - data.xpos[self._pan][:, None])
    inside = jnp.all(jnp.abs(local[..., :2]) <= jnp.asarray(_PAN_HALF), axis=-1)
    low = (pos[:, 2] > T) & (pos[:, 2] < T + self.config["max_height"])
    return inside & low[None]

  def success(self, data, info):
    return jnp.all(self.dirt_in_pan(data)[info["variation"]])

  # ---------------------------------------------------------------------------------------------
  def expert_action(self, data, info, k):
    v = info["variation"]
    pos, quat, grip, ignore = sweep_keyframe(
        data, k, self.config, broom=self._broom, dirt=self._dirt, pan_xy=data.xpos[self._pan[v]][:2],
        tcp_site=self._tcp, natural_yaw=self.frame.yaw(_arm_frame.NATURAL_YAW))
    return _arm_frame.arm_action(pos, quat, grip, ignore)


# -------------------------------------------------------------------------------------------------
# The dustpan's geoms, the broom, the dirt and the sweeping arm's keyframes (shared with the bimanual
# sweep_to_dustpan).

def dustpan_geoms(prefix: str, back_height: float, geom_class: str, masses, rgba: str) -> str:
  """The geoms of a dustpan, in its body's frame (x from the mouth to the back wall): a thin floor (no
  contact) of half size _PAN_HALF, a back wall `back_height` high and two low side walls, all of class
  `geom_class`. `masses`: (floor, back wall, each side wall) in kg; a None floor mass leaves the
  floor's mass to MuJoCo's default density."""
  px, py = _PAN_HALF
  floor, back, side = masses
  floor_mass = "" if floor is None else f' mass="{floor:g}"'
  return f"""<geom name="{prefix}_floor" class="visual" type="box" pos="0 0 0.0008" size="{px:g} {py:g} 0.0008"{floor_mass} {rgba}/>
      <geom name="{prefix}_back" class="{geom_class}" type="box" pos="{px + _WALL:g} 0 {back_height / 2:g}"
            size="{_WALL:g} {py + 2 * _WALL:g} {back_height / 2:g}" mass="{back:g}" {rgba}/>
      <geom name="{prefix}_side_l" class="{geom_class}" type="box" pos="0 {py + _WALL:g} {_SIDE_HEIGHT / 2:g}"
            size="{px:g} {_WALL:g} {_SIDE_HEIGHT / 2:g}" mass="{side:g}" {rgba}/>
      <geom name="{prefix}_side_r" class="{geom_class}" type="box" pos="0 {-py - _WALL:g} {_SIDE_HEIGHT / 2:g}"
            size="{px:g} {_WALL:g} {_SIDE_HEIGHT / 2:g}" mass="{side:g}" {rgba}/>"""


def broom_xml() -> str:
  """MJCF of the free `broom` body (placed by `initialize`)."""
  hx, hy, hz = _HEAD_HALF
  return f"""
    <body name="broom" pos="0.2 0.1 {T + hz:g}">
      <freejoint/>
      <geom name="broom_head" class="object" type="box" size="{hx:g} {hy:g} {hz:g}" density="1500"
            rgba="0.85 0.7 0.25 1"/>
      <geom name="broom_handle" class="object" type="capsule" fromto="0 0 {hz:g} 0 0 {_HANDLE_TOP:g}"
            size="{_HANDLE_RADIUS:g}" density="300" rgba="0.5 0.3 0.15 1"/>
    </body>"""


def dirt_xml(names, config) -> str:
  """MJCF of the free dirt spheres `names` (placed by `initialize`); config: dirt_radius,
  dirt_rolling_friction."""
  r = config["dirt_radius"]
  return "".join(f"""
    <body name="{n}" pos="{0.1 + 0.03 * i:g} 0.3 {T + r:g}">
      <freejoint/>
      <geom name="{n}_geom" class="object" type="sphere" size="{r:g}" condim="6" friction="0.8 0.02 {config['dirt_rolling_friction']:g}"
            density="800" rgba="0.45 0.33 0.2 1"/>
    </body>""" for i, n in enumerate(names))


def sweep_keyframe(data, k, c, *, broom, dirt, pan_xy, tcp_site, natural_yaw):
  """The sweeping arm's k-th keyframe (pos [3], quat [4], gripper_open, ignore_collisions), k = 0 ..
  2 + _SWEEPS (the module docstring's expert): grasp the broom, carry it behind the dirt, sweep the
  dirt towards `pan_xy` (the dustpan floor's centre). `c` holds the config keys of SweepToDustpan;
  `broom`, `dirt` (array) are body ids, `tcp_site` the arm's TCP site, `natural_yaw` the world
  top-down yaw at which the hand should end once the broom is turned to sweep."""
  dirt_xy = data.xpos[dirt][:, :2]
  centroid = dirt_xy.mean(axis=0)
  d = pan_xy - centroid
  u = d / jnp.maximum(jnp.linalg.norm(d), 1e-6)           # sweep direction: dirt -> pan
  broom_pos = data.xpos[broom]
  broom_rot = data.xmat[broom].reshape(3, 3)
  broom_yaw = jnp.arctan2(broom_rot[1, 0], broom_rot[0, 0])
  sweep_yaw = jnp.arctan2(u[1], u[0])
  # Turn the broom (its head is symmetric) by the smaller of the two equivalent angles.
  delta = _arm_frame.wrap(2 * (sweep_yaw - broom_yaw)) / 2
  tcp = data.site_xpos[tcp_site]
  tcp_rot = data.site_xmat[tcp_site].reshape(3, 3)
  # Grasp: the hand's yaw after turning the broom by `delta` is the arm's natural one.
  top = broom_pos + broom_rot[:, 2] * _HANDLE_TOP
  grasp = top - jnp.array([0.0, 0.0, c["grasp_below_top"]])
  down = base.top_down_quat(natural_yaw - delta)
  # Sweep start: the head's face `start_gap` behind the rearmost dirt, centred on the line.
  along = (dirt_xy - centroid) @ u
  back = jnp.min(along) - c["dirt_radius"] - _HEAD_HALF[0] - c["start_gap"]
  head_z = T + c["sweep_clearance"] + _HEAD_HALF[2]
  start = jnp.concatenate([centroid + back * u, jnp.array([head_z])])
  rot = _arm_frame.rotz(delta)
  carry_pos = start + rot @ (tcp - broom_pos)
  carry_quat = robot.mat_to_quat(rot @ tcp_rot)
  # Sweeping: translate the hand (orientation kept) so the head moves along the line, in
  # `_SWEEPS` equal shares of the remaining way (a keyframe's move takes a fixed time, so shorter
  # moves are slower: a fast head kicks dirt over the others, off its ends and out of the pan).
  # Once sweeping, the line runs from the head to the pan's centre (the dirt's centroid nears the
  # pan's centre and stops giving a direction). The head stops short of the centre: dirt in a row
  # in front of it must not be squeezed against the back wall.
  to_pan = pan_xy - broom_pos[:2]
  u_head = to_pan / jnp.maximum(jnp.linalg.norm(to_pan), 1e-6)
  end = jnp.concatenate([pan_xy - c["sweep_stop"] * u_head, jnp.array([head_z])])
  left = jnp.maximum(2 + _SWEEPS - k, 0) + 1          # sweep keyframes left, this one included
  head_goal = broom_pos + (end - broom_pos) / left
  sweep_pos = tcp + (head_goal - broom_pos).at[2].set(head_z - broom_pos[2])
  tcp_quat = robot.mat_to_quat(tcp_rot)
  kk = jnp.clip(k, 0, 3)
  pos = jnp.stack([grasp + jnp.array([0.0, 0.0, c["approach"]]), grasp, carry_pos, sweep_pos])[kk]
  quat = jnp.stack([down, down, carry_quat, tcp_quat])[kk]
  grip = jnp.where(k == 0, 1.0, 0.0)
  ignore = jnp.where((k == 0) | (k == 2), 0.0, 1.0)
  return pos, quat, grip, ignore
