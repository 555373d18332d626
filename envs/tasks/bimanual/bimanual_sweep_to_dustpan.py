"""`bimanual_sweep_to_dustpan` (RLBench2 bimanual_sweep_to_dustpan): "sweep the dust to the pan".
A long-horizon task. Registered under RLBench2's own name: `sweep_to_dustpan` is the unimanual
pretraining task (RLBench sweep_to_dustpan_of_size), whose broom, dirt and sweeping motion this task
reuses (envs/tasks/unimanual/sweep_to_dustpan.py).

Scene, all on the table:
  * the broom (`broom`, free, graspable) standing on its head on the right arm's side (y < 0);
  * `num_dirt` pieces of dirt (small free spheres) in a jittered dice cluster in front of the right arm;
  * a dustpan (`dustpan`, free, graspable) on the left arm's side (y > 0), away from the dirt: a floor
    (visual: dirt lies on the table inside it), a back wall, two low side walls and a horizontal
    handle sticking out of the back wall. Its walls rest on the table.

One arm holds the dustpan, the other sweeps (REFERENCE / issue 9):
  * the LEFT arm takes the dustpan's handle from above and sets the pan down next to the cluster, its
    mouth facing the dirt (pan centre `pan_distance` beyond the cluster centre along +y), hovering
    `pan_hover` above the table (its walls must not drag on it); it then holds it there;
  * the RIGHT arm grasps the broom, carries it behind the cluster and sweeps the dirt along +y into the
    pan (the unimanual expert's motion, `sweep_keyframe`).

Success: every piece of dirt lies inside the dustpan's volume (in the pan's frame: over its floor and
below the top of its back wall; a piece pushed up onto the broom's head in the pan counts, as in
RLBench's volume detector), and the pan stands on or just above the table (`max_pan_height`): dirt
under a pan held up in the air is not in it. (With the unimanual task's "low on the table", 3 cm, one
of 16 expert episodes failed so, 2026-12-17.)

Expert (7 keyframes, computed from the current state; the pan's target pose is drawn at reset):
  0. right: above the broom's handle, open (lifted path); left: above the pan's handle, open, top-down,
     fingers across the handle (lifted path);
  1. both straight down and close: the broom and the pan are welded to the hands;
  2. right: carries the broom behind the cluster (lifted path); left: carries the pan to its target
     (lifted path; the hand's target follows from the pan's pose in the hand measured now);
  3-6. right: sweeps towards the pan's centre in 4 slow keyframes; left: holds still.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from envs import controller as controller_lib
from envs import robot
from envs import scene as scene_lib
from envs.tasks import base
from envs.tasks.unimanual import _arm_frame
from envs.tasks.unimanual import sweep_to_dustpan as unimanual_sweep

T = scene_lib.TABLE_HEIGHT
RIGHT, LEFT = robot.ARMS.index("right"), robot.ARMS.index("left")
_PAN_HALF = unimanual_sweep._PAN_HALF      # floor (pan frame: x from the mouth to the back wall)
_WALL = unimanual_sweep._WALL
_SIDE_HEIGHT = unimanual_sweep._SIDE_HEIGHT
_BACK_HEIGHT = 0.04
_HANDLE = (0.13, 0.03)                     # handle: from the back wall to x = px + this[0], at z = this[1]
_HANDLE_RADIUS = 0.01
_DICE = unimanual_sweep._DICE


@base.register
class BimanualSweepToDustpan(base.Task):
  name = "bimanual_sweep_to_dustpan"
  kind = "bimanual"
  num_expert_steps = 3 + unimanual_sweep._SWEEPS

  @classmethod
  def default_config(cls):
    sweep = unimanual_sweep.SweepToDustpan.default_config()
    return {
        # dirt and broom (world frame)
        **{key: sweep[key] for key in ("num_dirt", "dirt_radius", "dirt_rolling_friction",
                                       "dirt_jitter", "broom_yaw")},
        "cluster_x": (0.18, 0.25),
        "cluster_y": (-0.13, -0.08),
        "broom_offset": ((0.14, 0.17), (-0.06, 0.0)),    # broom from the cluster centre (x, y)
        # dustpan: start (world) and target (from the cluster centre)
        "pan_start_x": (0.43, 0.49),
        "pan_start_y": (0.08, 0.14),
        "pan_start_yaw": 0.25,         # jitter about pi/2 (mouth towards -y)
        "pan_distance": (0.17, 0.20),  # target: pan centre beyond the cluster centre along +y
        "pan_offset_x": (-0.02, 0.02),
        "pan_yaw_jitter": 0.15,
        # The held pan's walls this far above the table. At 0.002 the left hand's hold sat on a voxel
        # boundary (z = 0.770 m) and the discretised hold pressed the pan into the table or lifted it
        # 5 mm; at 0.007 the hold is within 2 mm of a voxel centre (0.785 m).
        "pan_hover": 0.007,
        "max_height": _BACK_HEIGHT,    # success: dirt centres below the top of the pan's back wall
        "max_pan_height": 0.02,        # success: the pan's origin below table + this
        # expert (the sweeping arm's keys as the unimanual task's)
        **{key: sweep[key] for key in ("approach", "grasp_below_top", "sweep_clearance", "start_gap",
                                       "sweep_stop")},
        "handle_grasp": 0.03,          # left: TCP this far along the handle from the back wall
    }

  def instructions(self):
    return ("sweep the dust to the pan",)

  def dirt_names(self) -> tuple[str, ...]:
    return tuple(f"dirt{i}" for i in range(self.config["num_dirt"]))

  # ---------------------------------------------------------------------------------------------
  def assets(self):
    c = self.config
    if not 1 <= c["num_dirt"] <= len(_DICE):
      raise ValueError(f"{self.name}: num_dirt must be in 1..{len(_DICE)}, got {c['num_dirt']}")
    px, py = _PAN_HALF
    rgba, handle_rgba = 'rgba="0.3 0.45 0.6 1"', 'rgba="0.2 0.2 0.22 1"'
    h1, hz = px + _HANDLE[0], _HANDLE[1]
    pan = f"""
    <body name="dustpan" pos="0.3 0.3 {T}">
      <freejoint/>
      {unimanual_sweep.dustpan_geoms("dustpan", _BACK_HEIGHT, "object", (None, 0.1, 0.05), rgba)}
      <geom name="dustpan_handle" class="object" type="capsule" fromto="{px + 2 * _WALL:g} 0 {hz:g} {h1:g} 0 {hz:g}"
            size="{_HANDLE_RADIUS:g}" mass="0.05" {handle_rgba}/>
    </body>"""
    body = unimanual_sweep.broom_xml() + pan + unimanual_sweep.dirt_xml(self.dirt_names(), c)
    return scene_lib.TaskAssets(worldbody=body, graspable=("broom", "dustpan"))

  def bind(self, bound):
    super().bind(bound)
    self._broom = bound.body("broom")
    self._broom_qpos = bound.free_qpos("broom")
    self._dirt = jnp.array([bound.body(n) for n in self.dirt_names()])
    self._dirt_qpos = [bound.free_qpos(n) for n in self.dirt_names()]
    self._pan = bound.body("dustpan")
    self._pan_qpos = bound.free_qpos("dustpan")
    self._tcp = bound.index.tcp_site

  # ---------------------------------------------------------------------------------------------
  def initialize(self, rng, qpos, variation):
    c = self.config
    k = jax.random.split(rng, 12)
    r = c["dirt_radius"]
    centre = jnp.array([base.uniform(k[0], *c["cluster_x"]), base.uniform(k[1], *c["cluster_y"])])
    n = c["num_dirt"]
    offsets = jnp.asarray(_DICE[:n]) + base.uniform(k[2], -c["dirt_jitter"], c["dirt_jitter"], (n, 2))
    unit = jnp.array([1.0, 0.0, 0.0, 0.0])
    for i, adr in enumerate(self._dirt_qpos):
      qpos = qpos.at[adr:adr + 7].set(jnp.concatenate([centre + offsets[i], jnp.array([T + r]), unit]))
    (bx0, bx1), (by0, by1) = c["broom_offset"]
    broom = centre + jnp.array([base.uniform(k[3], bx0, bx1), base.uniform(k[4], by0, by1)])
    qpos = qpos.at[self._broom_qpos:self._broom_qpos + 7].set(jnp.concatenate([
        broom, jnp.array([T + unimanual_sweep._HEAD_HALF[2]]),
        base.yaw_quat(base.uniform(k[5], *c["broom_yaw"]))]))
    pan = jnp.array([base.uniform(k[6], *c["pan_start_x"]), base.uniform(k[7], *c["pan_start_y"])])
    pan_yaw = jnp.pi / 2 + base.uniform(k[8], -c["pan_start_yaw"], c["pan_start_yaw"])
    qpos = qpos.at[self._pan_qpos:self._pan_qpos + 7].set(jnp.concatenate([
        pan, jnp.array([T]), base.yaw_quat(pan_yaw)]))
    target = centre + jnp.array([base.uniform(k[9], *c["pan_offset_x"]),
                                 base.uniform(k[10], *c["pan_distance"])])
    target_yaw = jnp.pi / 2 + base.uniform(k[11], -c["pan_yaw_jitter"], c["pan_yaw_jitter"])
    return qpos, {"pan_xy": target, "pan_yaw": target_yaw}

  def dirt_in_pan(self, data) -> jax.Array:
    """bool [num_dirt]: which dirt lies inside the dustpan's volume (over its floor, below
    `max_height` above the table)."""
    pos = data.xpos[self._dirt]                                    # [n, 3]
    rot = data.xmat[self._pan].reshape(3, 3)
    local = (pos - data.xpos[self._pan]) @ rot
    inside = jnp.all(jnp.abs(local[:, :2]) <= jnp.asarray(_PAN_HALF), axis=-1)
    low = (pos[:, 2] > T) & (pos[:, 2] < T + self.config["max_height"])
    return inside & low

  def success(self, data, info):
    pan_down = data.xpos[self._pan][2] < T + self.config["max_pan_height"]
    return jnp.all(self.dirt_in_pan(data)) & pan_down

  # ---------------------------------------------------------------------------------------------
  def _pan_keyframe(self, data, info, k):
    """The left arm's keyframe: take the pan's handle, set the pan down at its target, hold it."""
    c = self.config
    task = info["task"]
    tcp = data.site_xpos[self._tcp[LEFT]]
    tcp_rot = data.site_xmat[self._tcp[LEFT]].reshape(3, 3)
    pan_pos = data.xpos[self._pan]
    pan_rot = data.xmat[self._pan].reshape(3, 3)
    pan_x = pan_rot[:, 0]
    pan_yaw = jnp.arctan2(pan_x[1], pan_x[0])
    px = _PAN_HALF[0]
    grasp = pan_pos + pan_rot @ jnp.array([px + 2 * _WALL + c["handle_grasp"], 0.0, _HANDLE[1]])
    # Top-down, TCP x along the handle (fingers across it): of the two equivalent yaws the one nearest
    # the left arm's natural yaw after the carry's turn.
    delta = _arm_frame.wrap(task["pan_yaw"] - pan_yaw)
    natural = _arm_frame.NATURAL_YAW + jnp.pi                    # the left arm's (layout turned)
    grasp_yaw = _arm_frame.closest_equivalent_yaw(pan_yaw, natural - delta)
    down = base.top_down_quat(grasp_yaw)
    # Carry: the pan's origin to the target (hovering), turned by delta about the vertical.
    target = jnp.concatenate([task["pan_xy"], jnp.array([T + c["pan_hover"]])])
    rot = _arm_frame.rotz(delta)
    carry_pos = target + rot @ (tcp - pan_pos)
    carry_quat = robot.mat_to_quat(rot @ tcp_rot)
    hold_quat = robot.mat_to_quat(tcp_rot)
    pos = jnp.select([k == 0, k == 1, k == 2], [grasp.at[2].add(c["approach"]), grasp, carry_pos], tcp)
    quat = jnp.where(k <= 1, down, jnp.where(k == 2, carry_quat, hold_quat))
    return pos, quat, jnp.where(k == 0, 1.0, 0.0), jnp.where((k == 0) | (k == 2), 0.0, 1.0)

  def expert_action(self, data, info, k):
    # The sweep runs towards the pan's target until the pan is there, then towards where it is.
    pan_xy = jnp.where(k <= 2, info["task"]["pan_xy"], data.xpos[self._pan][:2])
    right = unimanual_sweep.sweep_keyframe(
        data, k, self.config, broom=self._broom, dirt=self._dirt, pan_xy=pan_xy,
        tcp_site=int(self._tcp[RIGHT]), natural_yaw=_arm_frame.NATURAL_YAW)
    left = self._pan_keyframe(data, info, k)
    per_arm = {RIGHT: right, LEFT: left}
    return controller_lib.make_action(*(jnp.stack([per_arm[0][i], per_arm[1][i]]) for i in range(4)))
