"""Keyframe controller: RLBench's "move arm, then gripper" for two arms at once, inside MJX.

One keyframe action per arm is 9 numbers: position xyz (3), quaternion wxyz (4), gripper_open (1),
ignore_collisions (1). The array for both arms is [2, 9] with index 0 = right arm, 1 = left arm.
Quaternions need not be unit: they are normalised (a zero quaternion means the identity).

`execute` does, for both arms together:
  1. plan: damped-least-squares IK (pure JAX, robot.solve_ik) for the target pose, and with
     ignore_collisions = 0 also for two lifted waypoints (up over the current pose, over the target),
     giving a joint-space path q0 -> [q_up -> q_over ->] q_target;
  2. move: `lax.scan` over `move_substeps` physics steps, the servo set-points following the path with a
     minimum-jerk time scaling, then `settle_substeps` steps holding the target;
  3. gripper: release grasps of arms that open, drive the fingers for `gripper_substeps`, then attach
     (weld) a graspable body to every arm that has just closed with the body between its fingers.
The IK residual of each arm is returned for `state.metrics`; unreachable targets are approached as
closely as IK gets and never produce NaN.
"""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from envs import robot
from envs import scene as scene_lib

ACTION_SIZE = 9
ACTION_SHAPE = (2, ACTION_SIZE)


@dataclasses.dataclass(frozen=True)
class ControllerConfig:
  move_substeps: int = 100
  settle_substeps: int = 10
  gripper_substeps: int = 30
  lift_height: float = 0.1        # metres above the higher of start/target for the waypoint path
  grasp_margin: float = 0.012     # TCP may be this far outside a body's geom and still grasp it
                                  # (default for bodies without TaskAssets.grasp_margins)
  ik: robot.IKConfig = robot.IKConfig()

  def validate(self) -> None:
    for f in ("move_substeps", "settle_substeps", "gripper_substeps"):
      if getattr(self, f) < 1:
        raise ValueError(f"ControllerConfig.{f} must be >= 1, got {getattr(self, f)}")
    if self.lift_height < 0:
      raise ValueError(f"ControllerConfig.lift_height must be >= 0, got {self.lift_height}")

  @property
  def substeps(self) -> int:
    return self.move_substeps + self.settle_substeps + self.gripper_substeps


def check_action(action) -> jax.Array:
  """Shape/dtype check at trace time; raises ValueError naming the field."""
  action = jnp.asarray(action)
  if action.shape != ACTION_SHAPE:
    raise ValueError(
        f"action must have shape {ACTION_SHAPE} (arms [right, left] x [x, y, z, qw, qx, qy, qz, "
        f"gripper_open, ignore_collisions]), got {action.shape}")
  if not jnp.issubdtype(action.dtype, jnp.floating):
    raise ValueError(f"action must be a float array, got dtype {action.dtype}")
  return action


def make_action(pos, quat, gripper_open, ignore_collisions) -> jax.Array:
  """Assemble a [2, 9] action from per-arm parts ([2,3], [2,4], [2], [2])."""
  return jnp.concatenate([jnp.asarray(pos, jnp.float32), jnp.asarray(quat, jnp.float32),
                          jnp.asarray(gripper_open, jnp.float32)[:, None],
                          jnp.asarray(ignore_collisions, jnp.float32)[:, None]], axis=-1)


def _min_jerk(s):
  return s * s * s * (10 - 15 * s + 6 * s * s)


def _path_point(waypoints: jax.Array, s: jax.Array) -> jax.Array:
  """Point at fraction s of the arc length along a piecewise-linear joint path [K, 7]."""
  seg = jnp.linalg.norm(jnp.diff(waypoints, axis=0), axis=-1)           # [K-1]
  cum = jnp.concatenate([jnp.zeros(1), jnp.cumsum(seg)])               # [K]
  total = cum[-1]
  t = s * total
  k = jnp.clip(jnp.searchsorted(cum, t, side="right") - 1, 0, waypoints.shape[0] - 2)
  frac = jnp.where(seg[k] > 1e-9, (t - cum[k]) / jnp.maximum(seg[k], 1e-9), 1.0)
  return waypoints[k] + jnp.clip(frac, 0.0, 1.0) * (waypoints[k + 1] - waypoints[k])


def setpoint(waypoints: jax.Array, t: jax.Array, move_substeps: int) -> jax.Array:
  """The arms' joint set-points [A, 7] at physics substep t of a keyframe: along the planned paths
  `waypoints` [A, K, 7] with min-jerk timing over `move_substeps`, held at the end after that."""
  s = _min_jerk(jnp.minimum(t / move_substeps, 1.0))
  return jax.vmap(_path_point, in_axes=(0, None))(waypoints, s)


def plan_arm(q0, target_pos, target_quat, ignore_collisions, base_pos, base_rot,
             config: ControllerConfig):
  """Joint waypoints [4, 7] for one arm and the IK residual (position m, rotation rad)."""
  pos0, rot0 = robot.forward_kinematics(q0, base_pos, base_rot)
  quat0 = robot.mat_to_quat(rot0)
  z_lift = jnp.maximum(pos0[2], target_pos[2]) + config.lift_height
  up = pos0.at[2].set(z_lift)
  over = target_pos.at[2].set(z_lift)
  q_up, _, _ = robot.solve_ik(up, quat0, q0, base_pos, base_rot, config.ik)
  q_over, _, _ = robot.solve_ik(over, target_quat, q_up, base_pos, base_rot, config.ik)
  straight = ignore_collisions > 0.5
  seed = jnp.where(straight, q0, q_over)
  q_t, pos_err, rot_err = robot.solve_ik(target_pos, target_quat, seed, base_pos, base_rot, config.ik)
  q_up = jnp.where(straight, q0, q_up)
  q_over = jnp.where(straight, q0, q_over)
  return jnp.stack([q0, q_up, q_over, q_t]), pos_err, rot_err


# ---------------------------------------------------------------------------------------------
# Grasping: a weld equality per (arm, graspable body), switched on by the controller.

@dataclasses.dataclass(frozen=True)
class GraspGeoms:
  """Static table of the geoms of graspable bodies: which body slot each belongs to, type, size."""
  geom: np.ndarray    # [NG]
  slot: np.ndarray    # [NG] index into SceneIndex.graspable_body
  type: np.ndarray    # [NG] mjtGeom
  size: np.ndarray    # [NG, 3]
  margin: np.ndarray  # [NG] how far outside the geom the TCP may be


def grasp_geoms(m: mujoco.MjModel, index: scene_lib.SceneIndex, default_margin: float) -> GraspGeoms:
  geoms, slots = [], []
  for slot, body in enumerate(index.graspable_body):
    for g in np.nonzero(m.geom_bodyid == body)[0]:
      if m.geom_contype[g] or m.geom_conaffinity[g]:   # only geoms that physically exist
        geoms.append(g)
        slots.append(slot)
  geoms, slots = np.array(geoms, dtype=np.int32), np.array(slots, dtype=np.int32)
  margins = (np.full(len(index.graspable_names), default_margin) if index.grasp_margins is None
             else index.grasp_margins)
  return GraspGeoms(geom=geoms, slot=slots, type=np.array(m.geom_type[geoms]),
                    size=np.array(m.geom_size[geoms]), margin=np.asarray(margins, float)[slots])


def _inside_distance(p_local, gtype, size):
  """Signed-ish distance from a local point to a primitive (<= 0 inside); large for other types."""
  box = jnp.linalg.norm(jnp.maximum(jnp.abs(p_local) - size, 0.0))
  sphere = jnp.linalg.norm(p_local) - size[0]
  axial = jnp.clip(p_local[2], -size[1], size[1])
  capsule = jnp.linalg.norm(p_local - jnp.array([0.0, 0.0, 1.0]) * axial) - size[0]
  radial = jnp.linalg.norm(p_local[:2]) - size[0]
  cylinder = jnp.maximum(jnp.maximum(radial, jnp.abs(p_local[2]) - size[1]), 0.0)
  ellipsoid = (jnp.linalg.norm(p_local / jnp.maximum(size, 1e-6)) - 1.0) * jnp.min(size)
  G = mujoco.mjtGeom
  types = [int(t) for t in (G.mjGEOM_BOX, G.mjGEOM_SPHERE, G.mjGEOM_CAPSULE, G.mjGEOM_CYLINDER,
                            G.mjGEOM_ELLIPSOID)]
  return jnp.select(
      [gtype == t for t in types],
      [box, sphere, capsule, cylinder, ellipsoid], 1e3)


def grasp_candidate(d: mjx.Data, tcp_pos: jax.Array, table: GraspGeoms) -> jax.Array:
  """Graspable body slot whose geom contains the TCP (within that body's margin), or -1."""
  if table.geom.size == 0:
    return jnp.array(-1, jnp.int32)
  xpos, xmat = d.geom_xpos[table.geom], d.geom_xmat[table.geom]
  local = jnp.einsum("gji,gj->gi", xmat, tcp_pos[None] - xpos)
  dist = jax.vmap(_inside_distance)(local, jnp.asarray(table.type), jnp.asarray(table.size))
  excess = dist - jnp.asarray(table.margin, dist.dtype)
  best = jnp.argmin(excess)
  return jnp.where(excess[best] <= 0, jnp.asarray(table.slot)[best], -1).astype(jnp.int32)


def weld_pose(d: mjx.Data, hand_body, obj_body) -> jax.Array:
  """The first 10 eq_data entries of a weld holding `obj_body` at its current pose in the hand frame.

  MJX's weld layout: [anchor on body2 (3), anchor on body1 (3), relpose quat (4), torquescale, ...].
  body1 = hand, body2 = object; anchor on the object = its origin, expressed in the hand frame on body1.
  """
  rel_pos = d.xmat[hand_body].T @ (d.xpos[obj_body] - d.xpos[hand_body])
  rel_quat = robot.quat_mul(robot.quat_conj(d.xquat[hand_body]), d.xquat[obj_body])
  return jnp.concatenate([jnp.zeros(3), rel_pos, rel_quat])


# ---------------------------------------------------------------------------------------------

@dataclasses.dataclass(frozen=True)
class Controller:
  """Executes keyframe actions on an MJX model. Static configuration only: a pytree-free closure."""
  index: scene_lib.SceneIndex
  grasp_table: GraspGeoms
  config: ControllerConfig

  def arm_q(self, d: mjx.Data) -> jax.Array:
    return d.qpos[self.index.arm_qpos_adr]                                    # [2, 7]

  def finger_q(self, d: mjx.Data) -> jax.Array:
    return jnp.clip(d.qpos[self.index.finger_qpos_adr], 0.0, robot.FINGER_MAX)  # [2, 2]

  def tcp_pose(self, d: mjx.Data):
    return d.site_xpos[self.index.tcp_site], d.site_xmat[self.index.tcp_site]   # [2,3], [2,3,3]

  def plan(self, d: mjx.Data, action: jax.Array):
    quat = robot.normalize_quat(action[:, 3:7])
    return jax.vmap(plan_arm, in_axes=(0, 0, 0, 0, 0, 0, None))(
        self.arm_q(d), action[:, :3], quat, action[:, 8],
        jnp.asarray(self.index.base_pos), jnp.asarray(self.index.base_rot), self.config)

  def execute(self, m: mjx.Model, d: mjx.Data, eq_data: jax.Array, held: jax.Array,
              action: jax.Array):
    """Runs one keyframe.

    Returns (data, eq_data, held, ik_pos_err [2], ik_rot_err [2], trace) where trace holds, for every
    physics substep, the arms' joint velocities "qvel" [S, 2, 7] and the commanded gripper state
    "gripper_open" [S, 2] (for keyframe discovery on dense trajectories; unused outputs are dropped
    by XLA when the caller ignores them).
    """
    cfg, idx = self.config, self.index
    waypoints, pos_err, rot_err = self.plan(d, action)                       # [2, 4, 7]
    m = m.replace(eq_data=eq_data)
    n_move, n_arm = cfg.move_substeps, cfg.move_substeps + cfg.settle_substeps

    # Gripper: opening releases first; closing attaches after the fingers have closed (below).
    gripper_open = action[:, 7] > 0.5
    was_open = d.ctrl[idx.finger_ctrl[:, 0]] > 0.5 * robot.FINGER_MAX
    released = jnp.where(gripper_open & (held >= 0), -1, held)
    finger_before = d.ctrl[idx.finger_ctrl]
    finger_after = jnp.broadcast_to(gripper_open[:, None] * robot.FINGER_MAX, (2, 2))
    active_before, active_after = self._eq_active(d, held), self._eq_active(d, released)

    def substep(d, t):
      # One scan (one traced mjx.step) for the whole keyframe: arm phase, then gripper phase.
      q = setpoint(waypoints, t, n_move)
      gripper_phase = t > n_arm
      ctrl = d.ctrl.at[idx.arm_ctrl].set(q)
      ctrl = ctrl.at[idx.finger_ctrl].set(jnp.where(gripper_phase, finger_after, finger_before))
      d = d.replace(ctrl=ctrl, eq_active=jnp.where(gripper_phase, active_after, active_before))
      d = mjx.step(m, d)
      open_now = d.ctrl[idx.finger_ctrl[:, 0]] > 0.5 * robot.FINGER_MAX
      return d, {"qvel": d.qvel[idx.arm_dof_adr], "gripper_open": open_now}

    d, trace = jax.lax.scan(substep, d, jnp.arange(1, cfg.substeps + 1, dtype=jnp.float32))
    held = released

    closing = was_open & ~gripper_open & (held < 0)
    tcp_pos, _ = self.tcp_pose(d)
    cand = jax.vmap(lambda p: grasp_candidate(d, p, self.grasp_table))(tcp_pos)
    new_held = jnp.where(closing, cand, held)
    eq_data = self._attach(d, eq_data, held, new_held)
    d = d.replace(eq_active=self._eq_active(d, new_held))
    return d, eq_data, new_held, pos_err, rot_err, trace

  def _eq_active(self, d: mjx.Data, held: jax.Array) -> jax.Array:
    """eq_active with exactly the welds of the held bodies switched on."""
    idx = self.index
    if idx.weld_eq.size == 0:
      return d.eq_active
    slots = jnp.arange(idx.weld_eq.shape[1])
    active = held[:, None] == slots[None, :]                                  # [2, G]
    return d.eq_active.at[idx.weld_eq.reshape(-1)].set(active.reshape(-1))

  def _attach(self, d: mjx.Data, eq_data: jax.Array, held, new_held) -> jax.Array:
    """Writes the current hand->object pose into the welds of newly grasped bodies."""
    idx = self.index
    if idx.weld_eq.size == 0:
      return eq_data
    for arm in range(2):
      slot = jnp.maximum(new_held[arm], 0)
      eq = jnp.asarray(idx.weld_eq[arm])[slot]
      row = eq_data[eq].at[:10].set(weld_pose(d, idx.hand_body[arm], jnp.asarray(idx.graspable_body)[slot]))
      new = (new_held[arm] >= 0) & (new_held[arm] != held[arm])
      eq_data = eq_data.at[eq].set(jnp.where(new, row, eq_data[eq]))
    return eq_data
