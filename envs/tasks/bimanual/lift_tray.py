"""`lift_tray` (RLBench2 bimanual_lift_tray): "lift the tray". A sync task.

A tray lies on the table between the arms: a flat base with low rims along its long sides and one
handle at each end (a wall across the tray, the right arm's at -y, the left arm's at +y), all boxes.
A small cube stands on it. Both grippers take the handles from above (the fingers close across the
handle's thickness) and lift the tray together, level, with the cube riding on it.

Success: the tray and the cube are at least `lift_height` above their resting heights, the cube is
still on the tray (over its base, in the tray's frame), and both grippers hold the tray.

Expert keyframes:
  0. both arms, straight from home (a joint-space path, clear of the tray: the lifted path would
     swing the hands into each other), 10 cm above their handles, open, fingers across the handle;
  1. straight down: TCP at the middle of the handle's grip height;
  2. close both grippers (the welds attach);
  3. lift both by half the lift distance, straight up;
  4. lift the rest.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from envs import controller as controller_lib
from envs import scene as scene_lib
from envs.tasks import base

T = scene_lib.TABLE_HEIGHT


@base.register
class LiftTray(base.Task):
  name = "lift_tray"
  kind = "bimanual"
  num_expert_steps = 5
  scene_defaults = {"solver_iterations": 8}   # the tray's cube needs them (see tests/test_tasks_sync.py)

  @classmethod
  def default_config(cls):
    return {
        "base_half_size": (0.10, 0.15, 0.008),   # tray base (x, y, z)
        "handle_half_size": (0.06, 0.01, 0.03),  # a wall at each end (+-y)
        "rim_half_size": (0.005, 0.012),         # low side rims: half thickness, half height
        "cube_half_size": 0.02,
        "tray_x": (0.18, 0.32), "tray_y": (-0.04, 0.04), "tray_yaw": (-0.2, 0.2),
        "cube_jitter": 0.03,                     # cube's xy offset from the tray centre
        "lift_height": 0.12,                     # success: tray and cube this much above rest
        # expert
        "grip_depth": 0.025,                     # TCP this far below the handle's top edge
        "pregrasp_height": 0.1,
        "lift": 0.2,
    }

  def instructions(self):
    return ("lift the tray",)

  def _handle_local(self):
    """Handle centres in the tray frame (origin at the base's centre), right (-y) then left (+y)."""
    bx, by, bz = self.config["base_half_size"]
    hx, hy, hz = self.config["handle_half_size"]
    return jnp.array([[0.0, -(by + hy), hz - bz], [0.0, by + hy, hz - bz]])

  def assets(self):
    c = self.config
    bx, by, bz = c["base_half_size"]
    hx, hy, hz = c["handle_half_size"]
    rt, rh = c["rim_half_size"]
    h = c["cube_half_size"]
    handles = "\n".join(
        f'<geom name="tray_handle_{n}" class="object" type="box" size="{hx} {hy} {hz}" '
        f'pos="0 {s * (by + hy)} {hz - bz}" rgba="0.35 0.3 0.25 1"/>' for n, s in (("r", -1), ("l", 1)))
    rims = "\n".join(
        f'<geom class="object" type="box" size="{rt} {by} {rh}" pos="{s * (bx - rt)} 0 {bz + rh}" '
        f'rgba="0.55 0.5 0.42 1"/>' for s in (-1, 1))
    body = f"""
    <body name="tray" pos="0.25 0 {T + bz}">
      <freejoint/>
      <geom name="tray_base" class="object" type="box" size="{bx} {by} {bz}" rgba="0.55 0.5 0.42 1"/>
      {rims}
      {handles}
    </body>
    <body name="tray_item" pos="0.25 0 {T + 2 * bz + h}">
      <freejoint/>
      <geom name="tray_item_geom" class="object" type="box" size="{h} {h} {h}" rgba="0.2 0.6 0.3 1"/>
    </body>"""
    return scene_lib.TaskAssets(worldbody=body, graspable=("tray",))

  def bind(self, bound):
    super().bind(bound)
    self._tray = bound.body("tray")
    self._item = bound.body("tray_item")
    self._tray_qpos = bound.free_qpos("tray")
    self._item_qpos = bound.free_qpos("tray_item")
    self._slot = bound.slot("tray")

  # ---------------------------------------------------------------------------------------------
  def initialize(self, rng, qpos, variation):
    c = self.config
    bz = c["base_half_size"][2]
    k = jax.random.split(rng, 4)
    centre = jnp.array([base.uniform(k[0], *c["tray_x"]), base.uniform(k[1], *c["tray_y"])])
    yaw = base.uniform(k[2], *c["tray_yaw"])
    quat = base.yaw_quat(yaw)
    qpos = qpos.at[self._tray_qpos:self._tray_qpos + 7].set(
        jnp.concatenate([centre, jnp.array([T + bz]), quat]))
    j = c["cube_jitter"]
    off = jax.random.uniform(k[3], (2,), minval=-j, maxval=j)
    cy, sy = jnp.cos(yaw), jnp.sin(yaw)
    item_xy = centre + jnp.array([cy * off[0] - sy * off[1], sy * off[0] + cy * off[1]])
    item = jnp.concatenate([item_xy, jnp.array([T + 2 * bz + c["cube_half_size"]]), quat])
    qpos = qpos.at[self._item_qpos:self._item_qpos + 7].set(item)
    return qpos, {}

  def success(self, data, info):
    c = self.config
    bx, by, bz = c["base_half_size"]
    tray, item = data.xpos[self._tray], data.xpos[self._item]
    tray_up = tray[2] >= T + bz + c["lift_height"]
    item_up = item[2] >= T + 2 * bz + c["cube_half_size"] + c["lift_height"]
    local = data.xmat[self._tray].T @ (item - tray)
    on_tray = (jnp.abs(local[0]) <= bx) & (jnp.abs(local[1]) <= by) & (local[2] > 0)
    held = jnp.all(info["held"] == self._slot)
    return tray_up & item_up & on_tray & held

  # ---------------------------------------------------------------------------------------------
  def expert_action(self, data, info, k):
    c = self.config
    hz = c["handle_half_size"][2]
    tray, rot = data.xpos[self._tray], data.xmat[self._tray]
    handles = tray[None] + self._handle_local() @ rot.T                     # [2, 3] world
    grasp = handles.at[:, 2].add(hz - c["grip_depth"])
    # Fingers across the handle (along the tray's y axis): TCP x axis along the tray's x axis, the
    # half turn that keeps each wrist near its home yaw.
    yaw = jnp.arctan2(rot[1, 0], rot[0, 0])
    quat = jnp.stack([base.top_down_quat(yaw), base.top_down_quat(yaw + jnp.pi)])
    tcp = data.site_xpos[jnp.asarray(self.bound.index.tcp_site)]
    rest_z = T + 2 * hz - c["grip_depth"]                                  # grasp height at rest
    lifted = tcp.at[:, 2].set(rest_z + jnp.where(k == 3, 0.5, 1.0) * c["lift"])
    target = jnp.select([k == 0, k <= 2], [grasp.at[:, 2].add(c["pregrasp_height"]), grasp], lifted)
    grip = jnp.full(2, jnp.where(k <= 1, 1.0, 0.0))
    # Every move is a straight joint path (ignore_collisions = 1), the first one too: the lifted path
    # (up, over, down) turns the wrists above the tray and swings the two hands into each other.
    ignore = jnp.ones(2)
    return controller_lib.make_action(target, quat, grip, ignore)
