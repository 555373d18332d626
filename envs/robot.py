"""Two Franka-Panda-like 7-DoF arms with parallel-jaw grippers, built from MJX-friendly primitives.

What lives here:
  * the published Panda kinematics (modified DH, Craig convention) and joint limits;
  * `arm_xml`: the MJCF body tree of one arm + gripper, from capsules, boxes and spheres;
  * `forward_kinematics` / `solve_ik`: a pure-JAX model of the same chain (no MJX call), used by the
    keyframe controller. Damped least squares with joint limits and a fixed iteration count.

Frames. Each arm's base frame has +x pointing towards the middle of the table. The tool-centre point
(TCP) sits between the fingertips, 0.1034 m beyond the flange, rotated -pi/4 about z, exactly like the
Panda hand; its +z is the approach direction and its y axis is the finger sliding axis.

Quaternions are wxyz (MuJoCo's convention) everywhere in `envs`.
"""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

# ---------------------------------------------------------------------------------------------
# Published Panda parameters (modified DH: a_{i-1}, d_i, alpha_{i-1}), metres / radians.
DH_A = (0.0, 0.0, 0.0, 0.0825, -0.0825, 0.0, 0.088)
DH_D = (0.333, 0.0, 0.316, 0.0, 0.384, 0.0, 0.0)
DH_ALPHA = (0.0, -np.pi / 2, np.pi / 2, np.pi / 2, -np.pi / 2, np.pi / 2, np.pi / 2)
FLANGE_D = 0.107
TCP_OFFSET = 0.1034  # flange -> between the fingertips, along the flange z axis
HAND_YAW = -np.pi / 4
JOINT_LOWER = np.array([-2.8973, -1.7628, -2.8973, -3.0718, -2.8973, -0.0175, -2.8973])
JOINT_UPPER = np.array([2.8973, 1.7628, 2.8973, -0.0698, 2.8973, 3.7525, 2.8973])
HOME_Q = np.array([0.0, -np.pi / 4, 0.0, -3 * np.pi / 4, 0.0, np.pi / 2, np.pi / 4])
# Folded and turned away from the table: every link but the base stays outside the workspace box
# (used for the idle arm of unimanual tasks).
PARK_Q = np.array([2.83, 0.5, 0.0, -2.6, 0.0, 1.5, np.pi / 4])
FINGER_MAX = 0.04  # each finger opens 0 .. 0.04 m
NUM_JOINTS = 7

ARMS = ("right", "left")  # arm axis order used everywhere: index 0 = right, 1 = left

# Collision classes (contype bits, conaffinity mask). Symmetric: a class collides with the classes in
# its mask. Arms never collide with themselves; the grippers touch the table, furniture and objects;
# hands, wrists and forearms touch objects, the table top and the other arm. `TABLE` is the bit of every
# table-like fixture (the table and tasks' furniture: what objects and grippers rest on or push against);
# `TABLE_TOP` is the table's own, which the arm links also touch (not furniture's: a task whose arm
# links must also touch its furniture says so in its own masks, as take_out_tray's oven). MJX evaluates
# every allowed pair at every substep, so the masks are kept as tight as the tasks allow.
TABLE, OBJECT, GRIPPER_R, GRIPPER_L, FLOOR, BODY_R, BODY_L, TABLE_TOP = 1, 2, 4, 8, 16, 32, 64, 128
COLLISION_CLASSES = {
    # name: (contype, conaffinity)
    "table": (TABLE | TABLE_TOP, OBJECT | GRIPPER_R | GRIPPER_L | BODY_R | BODY_L),
    "furniture": (TABLE, OBJECT | GRIPPER_R | GRIPPER_L),
    "floor": (FLOOR, OBJECT),
    "object": (OBJECT, TABLE | OBJECT | GRIPPER_R | GRIPPER_L | FLOOR | BODY_R | BODY_L),
    "visual": (0, 0),
    "right_finger": (GRIPPER_R, TABLE | OBJECT),
    "right_hand": (GRIPPER_R | BODY_R, TABLE | OBJECT | BODY_L),
    "right_link": (BODY_R, OBJECT | BODY_L | TABLE_TOP),
    "left_finger": (GRIPPER_L, TABLE | OBJECT),
    "left_hand": (GRIPPER_L | BODY_L, TABLE | OBJECT | BODY_R),
    "left_link": (BODY_L, OBJECT | BODY_R | TABLE_TOP),
}


def collision_attrs(cls: str) -> str:
  contype, conaffinity = COLLISION_CLASSES[cls]
  return f'contype="{contype}" conaffinity="{conaffinity}"'


def _rotx_quat(angle: float) -> np.ndarray:
  return np.array([np.cos(angle / 2), np.sin(angle / 2), 0.0, 0.0])


def _fmt(v) -> str:
  return " ".join(f"{x:.6g}" for x in np.asarray(v, dtype=float).ravel())


@dataclasses.dataclass(frozen=True)
class ArmGeoms:
  """Names of the geoms of one arm that take part in contacts (used by scene.py to build pairs)."""
  fingers: tuple[str, str]
  hand: str
  wrist: tuple[str, ...]   # link 6/7 capsules
  forearm: str

  @property
  def end_effector(self) -> tuple[str, ...]:
    return (*self.fingers, self.hand, *self.wrist)

  @property
  def all(self) -> tuple[str, ...]:
    return (*self.end_effector, self.forearm)


def arm_geoms(arm: str) -> ArmGeoms:
  prefix = f"{arm}_"
  return ArmGeoms(
      fingers=(f"{prefix}finger_l_geom", f"{prefix}finger_r_geom"),
      hand=f"{prefix}hand_geom",
      wrist=(f"{prefix}link6_geom", f"{prefix}link7_geom"),
      forearm=f"{prefix}link5_geom",
  )


# Link capsules in each joint's body frame: (from, to, radius). Rough Panda silhouettes.
_LINK_CAPSULES = {
    1: ((0, 0, -0.19), (0, 0, -0.02), 0.06),
    2: ((0, 0, 0), (0, -0.19, 0), 0.06),
    3: ((0, 0, -0.12), (0.0825, 0, 0), 0.055),
    4: ((0, 0, 0), (-0.0825, 0.10, 0), 0.055),
    5: ((0, 0, -0.30), (0, 0, -0.05), 0.05),
    6: ((0, 0, 0), (0.088, 0, 0), 0.05),
    7: ((0, 0, -0.02), (0, 0, 0.06), 0.045),
}
_ARM_RGBA = "0.92 0.92 0.92 1"
_JOINT_RGBA = "0.25 0.25 0.27 1"


def arm_xml(arm: str, base_pos, base_quat, wrist_camera: str | None = None,
            kp: float = 1000.0, kv: float = 40.0, hidden: bool = False) -> tuple[str, str]:
  """MJCF of one arm: returns (worldbody fragment, actuator fragment).

  Joints are named `{prefix}joint1..7`, fingers `{prefix}finger_l` / `{prefix}finger_r`; the hand body
  is `{prefix}hand` and carries a site `{prefix}tcp` at the tool-centre point, with prefix = f"{arm}_".
  All arm bodies have gravity compensation (like a torque-controlled Panda), so the position servos
  only fight inertia. `hidden` makes the arm invisible (alpha 0) and collision-free: "removed" from
  the scene while keeping the model's layout (joints, actuators) the same.
  """
  if arm not in ARMS:
    raise ValueError(f"arm must be one of {ARMS}, got {arm!r}")
  prefix = f"{arm}_"
  visual = collision_attrs("visual")
  attrs = (lambda cls: visual) if hidden else collision_attrs
  arm_rgba = "0 0 0 0" if hidden else _ARM_RGBA
  joint_rgba = "0 0 0 0" if hidden else _JOINT_RGBA
  lines = [f'<body name="{prefix}base" pos="{_fmt(base_pos)}" quat="{_fmt(base_quat)}">',
           f'<geom name="{prefix}base_geom" type="capsule" fromto="0 0 0 0 0 0.14" size="0.07" '
           f'rgba="{joint_rgba}" {visual}/>']
  parent_close = ["</body>"]
  for i in range(NUM_JOINTS):
    pos = np.array([DH_A[i], 0.0, 0.0])
    pos = pos + _rotx(DH_ALPHA[i]) @ np.array([0.0, 0.0, DH_D[i]])
    quat = _rotx_quat(DH_ALPHA[i])
    j = i + 1
    lo, hi = JOINT_LOWER[i], JOINT_UPPER[i]
    frm, to, rad = _LINK_CAPSULES[j]
    # links 1-4 stay near the base, outside the workspace: visual only
    coll = visual if j < 5 else attrs(f"{arm}_link")
    name = f"{prefix}link{j}_geom"
    lines.append(f'<body name="{prefix}link{j}" pos="{_fmt(pos)}" quat="{_fmt(quat)}" gravcomp="1">')
    lines.append(f'<joint name="{prefix}joint{j}" type="hinge" axis="0 0 1" range="{lo} {hi}" '
                 f'damping="2" armature="0.1"/>')
    lines.append(f'<geom name="{name}" type="capsule" fromto="{_fmt(frm)} {_fmt(to)}" size="{rad}" '
                 f'rgba="{arm_rgba if j % 2 else joint_rgba}" mass="{1.0 if j < 6 else 0.5}" {coll}/>')
    parent_close.append("</body>")
  # Hand: flange frame, rotated about z like the Panda hand. Gripper z = approach, y = finger axis.
  hand_quat = np.array([np.cos(HAND_YAW / 2), 0, 0, np.sin(HAND_YAW / 2)])
  lines.append(f'<body name="{prefix}hand" pos="0 0 {FLANGE_D}" quat="{_fmt(hand_quat)}" gravcomp="1">')
  lines.append(f'<geom name="{prefix}hand_geom" type="box" pos="0 0 0.03" size="0.025 0.095 0.028" '
               f'rgba="{arm_rgba}" mass="0.6" {attrs(f"{arm}_hand")}/>')
  lines.append(f'<site name="{prefix}tcp" pos="0 0 {TCP_OFFSET}" size="0.005" rgba="1 0 0 0"/>')
  if wrist_camera:
    # Looks along the approach axis (+z of the hand), from just behind the palm, like RLBench's.
    lines.append(f'<camera name="{wrist_camera}" pos="-0.05 0 0.02" xyaxes="0 -1 0 -1 0 0" fovy="60"/>')
  for side, sign in (("l", 1.0), ("r", -1.0)):
    lines.append(f'<body name="{prefix}finger_{side}" pos="0 0 0.0584" gravcomp="1">')
    lines.append(f'<joint name="{prefix}finger_{side}" type="slide" axis="0 {sign:g} 0" '
                 f'range="0 {FINGER_MAX}" damping="5" armature="0.05"/>')
    lines.append(f'<geom name="{prefix}finger_{side}_geom" type="box" pos="0 {0.008 * sign:g} 0.0225" '
                 f'size="0.01 0.008 0.0225" rgba="{joint_rgba}" mass="0.05" friction="1.5 0.02 0.001" '
                 f'{attrs(f"{arm}_finger")}/>')
    lines.append("</body>")
  lines.append("</body>")  # hand
  lines.extend(parent_close[::-1])
  body = "\n".join(lines)
  acts = [f'<position name="{prefix}act{j}" joint="{prefix}joint{j}" kp="{kp}" kv="{kv}" '
          f'ctrlrange="{JOINT_LOWER[j-1]} {JOINT_UPPER[j-1]}"/>' for j in range(1, NUM_JOINTS + 1)]
  acts += [f'<position name="{prefix}act_finger_{s}" joint="{prefix}finger_{s}" kp="300" kv="10" '
           f'ctrlrange="0 {FINGER_MAX}" forcerange="-40 40"/>' for s in ("l", "r")]
  return body, "\n".join(acts)


def _rotx(a: float) -> np.ndarray:
  c, s = np.cos(a), np.sin(a)
  return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


# ---------------------------------------------------------------------------------------------
# Pure-JAX kinematics of the same chain.

def _rotz_j(a):
  c, s = jnp.cos(a), jnp.sin(a)
  z, o = jnp.zeros_like(a), jnp.ones_like(a)
  return jnp.stack([jnp.stack([c, -s, z]), jnp.stack([s, c, z]), jnp.stack([z, z, o])])


_DH_TRANSLATION = np.stack([np.array([DH_A[i], 0, 0]) + _rotx(DH_ALPHA[i]) @ np.array([0, 0, DH_D[i]])
                            for i in range(NUM_JOINTS)])
_DH_ROTATION = np.stack([_rotx(DH_ALPHA[i]) for i in range(NUM_JOINTS)])
_HAND_ROT = np.array([[np.cos(HAND_YAW), -np.sin(HAND_YAW), 0],
                      [np.sin(HAND_YAW), np.cos(HAND_YAW), 0], [0, 0, 1.0]])


def quat_to_mat(q: jax.Array) -> jax.Array:
  """Unit quaternion wxyz -> rotation matrix."""
  w, x, y, z = q[0], q[1], q[2], q[3]
  return jnp.array([
      [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
      [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
      [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
  ])


def mat_to_quat(r: jax.Array) -> jax.Array:
  """Rotation matrix [3, 3] -> unit quaternion wxyz with w >= 0, branch-free.

  The largest of |w|, |x|, |y|, |z| is the pivot (Shepperd's method) and the other components come
  from the matrix's off-diagonal sums and differences divided by it, so every rotation converts
  accurately. (Taking each component's magnitude from the diagonal and its sign from an off-diagonal
  difference is wrong near half turns, where those differences are rounding noise: the left arm's
  home TCP is such a rotation, and the no-op's target flipped with the compiler's rounding.)
  """
  m00, m01, m02 = r[0, 0], r[0, 1], r[0, 2]
  m10, m11, m12 = r[1, 0], r[1, 1], r[1, 2]
  m20, m21, m22 = r[2, 0], r[2, 1], r[2, 2]
  diag = jnp.array([1 + m00 + m11 + m22, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22,
                    1 - m00 - m11 + m22])   # 4 (w^2, x^2, y^2, z^2)
  candidates = jnp.array([[diag[0], m21 - m12, m02 - m20, m10 - m01],   # each 4 * pivot * q
                          [m21 - m12, diag[1], m01 + m10, m02 + m20],
                          [m02 - m20, m01 + m10, diag[2], m12 + m21],
                          [m10 - m01, m02 + m20, m12 + m21, diag[3]]])
  return normalize_quat(candidates[jnp.argmax(diag)])


def quat_conj(q: jax.Array) -> jax.Array:
  return q * jnp.array([1.0, -1.0, -1.0, -1.0])


def quat_mul(a: jax.Array, b: jax.Array) -> jax.Array:
  w1, x1, y1, z1 = a
  w2, x2, y2, z2 = b
  return jnp.array([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                    w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2, w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2])


def normalize_quat(q: jax.Array) -> jax.Array:
  """Unit norm, w >= 0; a (near-)zero quaternion becomes the identity instead of NaN."""
  n = jnp.linalg.norm(q, axis=-1, keepdims=True)
  ident = jnp.zeros_like(q).at[..., 0].set(1.0)
  q = jnp.where(n > 1e-8, q / jnp.maximum(n, 1e-8), ident)
  return jnp.where(q[..., :1] < 0, -q, q)


def _chain(q: jax.Array, base_pos: jax.Array, base_rot: jax.Array):
  """Joint origins [7,3], joint axes [7,3], TCP position [3] and rotation [3,3], world frame."""
  pos, rot = base_pos, base_rot
  origins, axes = [], []
  for i in range(NUM_JOINTS):
    pos = pos + rot @ _DH_TRANSLATION[i]
    rot = rot @ _DH_ROTATION[i]
    origins.append(pos)
    axes.append(rot[:, 2])
    rot = rot @ _rotz_j(q[i])
  rot = rot @ _HAND_ROT
  pos = pos + rot @ jnp.array([0.0, 0.0, FLANGE_D + TCP_OFFSET])
  return jnp.stack(origins), jnp.stack(axes), pos, rot


def forward_kinematics(q: jax.Array, base_pos: jax.Array, base_rot: jax.Array):
  """Joint angles [7] -> (TCP position [3], TCP rotation matrix [3,3]) in the world frame."""
  _, _, pos, rot = _chain(q, base_pos, base_rot)
  return pos, rot


def _rotation_error(rot_target: jax.Array, rot: jax.Array) -> jax.Array:
  """Axis-angle vector (world frame) that rotates `rot` onto `rot_target` (robust near pi)."""
  q = mat_to_quat(rot_target @ rot.T)
  v = q[1:]
  s = jnp.linalg.norm(v)
  angle = 2 * jnp.arctan2(s, q[0])
  return jnp.where(s > 1e-9, v / jnp.maximum(s, 1e-9) * angle, 2 * v)


@dataclasses.dataclass(frozen=True)
class IKConfig:
  iterations: int = 24
  damping: float = 0.05         # lambda of damped least squares (in metres / radians)
  rotation_weight: float = 0.3  # metres per radian: how much orientation counts against position
  max_step: float = 0.35        # clip each iteration's joint update (radians)
  posture_gain: float = 0.02    # null-space pull towards the seed posture


def solve_ik(target_pos, target_quat, q_seed, base_pos, base_rot, config: IKConfig = IKConfig()):
  """Damped-least-squares IK with joint limits. Returns (q [7], position error m, rotation error rad).

  Unreachable targets converge to the closest pose the iterations find; the residual is returned,
  never NaN (the damping keeps the solve well-posed at singularities).
  """
  target_rot = quat_to_mat(normalize_quat(target_quat))
  weights = jnp.array([1.0, 1.0, 1.0] + [config.rotation_weight] * 3)
  lower, upper = jnp.asarray(JOINT_LOWER), jnp.asarray(JOINT_UPPER)

  def body(q, _):
    origins, axes, pos, rot = _chain(q, base_pos, base_rot)
    err = jnp.concatenate([target_pos - pos, _rotation_error(target_rot, rot)]) * weights
    # Geometric Jacobian of a revolute chain: linear z_i x (p - o_i), angular z_i.
    jac = jnp.concatenate([jnp.cross(axes, pos - origins).T, axes.T]) * weights[:, None]
    jjt = jac @ jac.T + config.damping ** 2 * jnp.eye(6)
    dq = jac.T @ jnp.linalg.solve(jjt, err)
    # Null-space posture term keeps the elbow near the seed configuration.
    null = jnp.eye(NUM_JOINTS) - jac.T @ jnp.linalg.solve(jjt, jac)
    dq = dq + config.posture_gain * null @ (q_seed - q)
    dq = jnp.clip(dq, -config.max_step, config.max_step)
    return jnp.clip(q + dq, lower, upper), None

  q, _ = jax.lax.scan(body, jnp.clip(q_seed, lower, upper), None, length=config.iterations)
  pos, rot = forward_kinematics(q, base_pos, base_rot)
  pos_err = jnp.linalg.norm(target_pos - pos)
  rot_err = jnp.linalg.norm(_rotation_error(target_rot, rot))
  return q, pos_err, rot_err
