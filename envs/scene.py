"""Scene assembly: table, floor, six cameras, two arms and a task's objects, compiled to MuJoCo/MJX.

Layout (world frame, metres). The table top is at z = 0.75; the workspace of the policies is the PerAct
scene box [-0.3, -0.5, 0.6] .. [0.7, 0.5, 1.6]. The two arms stand on the table's long sides and face each
other across it: the right arm at y < 0 looking towards +y, the left arm at y > 0 looking towards -y.
Seen from the front camera (at +x, looking back at the table) the right arm is on the image's left.

A task contributes a worldbody fragment (`TaskAssets.worldbody`) that uses the default classes
`object` (free or jointed bodies that collide with everything), `furniture` (static/articulated parts
that collide like the table, except with the arm links: robot.COLLISION_CLASSES) and `visual` (no
collision, e.g. target zones), and names the bodies that grippers may grasp. The scene adds, for
every (arm, graspable body), a weld equality that starts inactive; the controller switches it on when
a closing gripper holds that body.
"""
from __future__ import annotations

import dataclasses

import mujoco
import numpy as np

from envs import robot

TABLE_HEIGHT = 0.75
# The table top is a slab this thick (m). A body that a random keyframe drives or flings into a thin
# slab past its mid-plane gets its contact normal flipped and is pushed down, to stay wedged in it
# (2026-12-25: bimanual_sweep_to_dustpan's dustpan 33 mm deep in the former 5 cm slab); in a slab
# thicker than any such penetration (tens of mm) every contact pushes up.
TABLE_THICKNESS = 0.2


@dataclasses.dataclass(frozen=True)
class TaskAssets:
  """What a task adds to the scene."""
  worldbody: str = ""
  graspable: tuple[str, ...] = ()   # body names the grippers can attach
  assets: str = ""                  # extra <asset> content (materials)
  equality: str = ""                # extra <equality> content (e.g. connects between free bodies)
  # Per graspable body: how far (m) the TCP may be outside the body's geoms when the gripper closes
  # and still attach it. None = the controller's default (ControllerConfig.grasp_margin) for all.
  grasp_margins: tuple[float, ...] | None = None


@dataclasses.dataclass(frozen=True)
class SceneConfig:
  timestep: float = 0.005
  solver_iterations: int = 3
  ls_iterations: int = 6
  arm_base_x: float = 0.2
  arm_base_y: float = 0.52          # |y| of each arm's base
  table_size: tuple[float, float] = (0.45, 0.62)   # half extents in x, y (centred at x = 0.2)
  camera_fovy: float = 45.0
  arm_kp: float = 1000.0            # joint position servo stiffness (N m / rad)
  arm_kv: float = 40.0              # and damping (N m s / rad)
  hidden_arm: str | None = None     # "right" / "left": that arm is invisible and collision-free

  def validate(self) -> None:
    if self.hidden_arm not in (None, *robot.ARMS):
      raise ValueError(f"SceneConfig.hidden_arm must be None or one of {robot.ARMS}, "
                       f"got {self.hidden_arm!r}")
    if self.timestep <= 0:
      raise ValueError(f"SceneConfig.timestep must be > 0, got {self.timestep}")
    for field in ("solver_iterations", "ls_iterations"):
      if getattr(self, field) < 1:
        raise ValueError(f"SceneConfig.{field} must be >= 1, got {getattr(self, field)}")


def _look_at_xyaxes(pos, target, up=(0.0, 0.0, 1.0)) -> str:
  """MJCF `xyaxes` of a camera at `pos` looking at `target` (MuJoCo cameras look along their -z)."""
  f = np.asarray(target, float) - np.asarray(pos, float)
  f /= np.linalg.norm(f)
  x = np.cross(f, up)
  if np.linalg.norm(x) < 1e-6:
    x = np.cross(f, (1.0, 0.0, 0.0))
  x /= np.linalg.norm(x)
  y = np.cross(x, f)
  return " ".join(f"{v:.6g}" for v in (*x, *y))


def arm_base_pose(arm: str, config: SceneConfig):
  """World pose (pos, quat wxyz) of an arm's base: both face the table's centre line y = 0."""
  sign = -1.0 if arm == "right" else 1.0
  pos = np.array([config.arm_base_x, sign * config.arm_base_y, TABLE_HEIGHT])
  yaw = -sign * np.pi / 2   # right: +90 deg (x -> +y); left: -90 deg
  quat = np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])
  return pos, quat


def scene_xml(task: TaskAssets, config: SceneConfig = SceneConfig()) -> str:
  config.validate()
  c = robot.collision_attrs
  tx, ty = config.table_size
  cams = {
      "front": ((1.35, 0.0, 1.58), (0.2, 0.0, 0.78)),
      "overhead": ((0.2, 0.0, 2.15), (0.2001, 0.0, 0.75)),
      "over_shoulder_left": ((-0.25, 0.55, 1.55), (0.3, 0.0, 0.76)),
      "over_shoulder_right": ((-0.25, -0.55, 1.55), (0.3, 0.0, 0.76)),
  }
  cam_xml = "\n".join(
      f'<camera name="{n}" pos="{" ".join(map(str, p))}" xyaxes="{_look_at_xyaxes(p, t)}" '
      f'fovy="{config.camera_fovy}"/>' for n, (p, t) in cams.items())
  arms_body, arms_act = [], []
  for arm in robot.ARMS:
    pos, quat = arm_base_pose(arm, config)
    body, act = robot.arm_xml(arm, pos, quat, wrist_camera=f"wrist_{arm}", kp=config.arm_kp,
                              kv=config.arm_kv, hidden=arm == config.hidden_arm)
    arms_body.append(body)
    arms_act.append(act)
  welds = "\n".join(
      f'<weld name="grasp_{arm}_{b}" body1="{arm}_hand" body2="{b}" active="false" solref="0.02 1"/>'
      for arm in robot.ARMS for b in task.graspable)
  return f"""
<mujoco model="anybimanual_scene">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{config.timestep}" iterations="{config.solver_iterations}"
          ls_iterations="{config.ls_iterations}" integrator="implicitfast" cone="pyramidal">
    <flag eulerdamp="disable"/>
  </option>
  <default>
    <geom friction="0.8 0.02 0.001" solref="0.01 1" solimp="0.9 0.95 0.001"/>
    <default class="object"><geom {c("object")} density="400"/></default>
    <default class="furniture"><geom {c("furniture")}/></default>
    <default class="visual"><geom {c("visual")}/></default>
  </default>
  <asset>
    <material name="default" rgba="0.8 0.8 0.8 1"/>
    <material name="table" rgba="0.62 0.48 0.34 1"/>
    <material name="floor" rgba="0.35 0.37 0.4 1"/>
    {task.assets}
  </asset>
  <worldbody>
    <geom name="floor" type="plane" size="3 3 0.1" material="floor" {c("floor")}/>
    <geom name="table" type="box" pos="0.2 0 {TABLE_HEIGHT - TABLE_THICKNESS / 2}"
          size="{tx} {ty} {TABLE_THICKNESS / 2}"
          material="table" {c("table")}/>
    {cam_xml}
    {"".join(arms_body)}
    {task.worldbody}
  </worldbody>
  <equality>
    {welds}
    {task.equality}
  </equality>
  <actuator>
    {"".join(arms_act)}
  </actuator>
</mujoco>
"""


@dataclasses.dataclass(frozen=True)
class SceneIndex:
  """Static ids and addresses of the compiled scene, as numpy arrays (usable inside jit)."""
  arm_qpos_adr: np.ndarray      # [2, 7] qpos address of each arm joint
  arm_dof_adr: np.ndarray       # [2, 7]
  finger_qpos_adr: np.ndarray   # [2, 2]
  arm_ctrl: np.ndarray          # [2, 7] actuator ids of the joints
  finger_ctrl: np.ndarray       # [2, 2]
  hand_body: np.ndarray         # [2]
  tcp_site: np.ndarray          # [2]
  base_pos: np.ndarray          # [2, 3]
  base_rot: np.ndarray          # [2, 3, 3]
  graspable_body: np.ndarray    # [G]
  graspable_names: tuple[str, ...]
  grasp_margins: np.ndarray | None  # [G] or None (controller default)
  weld_eq: np.ndarray           # [2, G] equality id of (arm, graspable body)


def _id(m: mujoco.MjModel, objtype, name: str) -> int:
  i = mujoco.mj_name2id(m, objtype, name)
  if i < 0:
    raise KeyError(f"scene has no {objtype.name.lower()} named {name!r}")
  return i


def index_scene(m: mujoco.MjModel, task: TaskAssets, config: SceneConfig) -> SceneIndex:
  J, B, S, A, E = (mujoco.mjtObj.mjOBJ_JOINT, mujoco.mjtObj.mjOBJ_BODY, mujoco.mjtObj.mjOBJ_SITE,
                   mujoco.mjtObj.mjOBJ_ACTUATOR, mujoco.mjtObj.mjOBJ_EQUALITY)
  joints = [[_id(m, J, f"{a}_joint{j}") for j in range(1, 8)] for a in robot.ARMS]
  fingers = [[_id(m, J, f"{a}_finger_{s}") for s in "lr"] for a in robot.ARMS]
  bases = [arm_base_pose(a, config) for a in robot.ARMS]
  base_rot = []
  for _, q in bases:
    mat = np.zeros(9)
    mujoco.mju_quat2Mat(mat, q)
    base_rot.append(mat.reshape(3, 3))
  graspable = [_id(m, B, b) for b in task.graspable]
  if task.grasp_margins is not None and len(task.grasp_margins) != len(task.graspable):
    raise ValueError(f"TaskAssets.grasp_margins must have one entry per graspable body "
                     f"({len(task.graspable)}), got {len(task.grasp_margins)}")
  welds = [[_id(m, E, f"grasp_{a}_{b}") for b in task.graspable] for a in robot.ARMS]
  return SceneIndex(
      arm_qpos_adr=m.jnt_qposadr[np.array(joints)],
      arm_dof_adr=m.jnt_dofadr[np.array(joints)],
      finger_qpos_adr=m.jnt_qposadr[np.array(fingers)],
      arm_ctrl=np.array([[_id(m, A, f"{a}_act{j}") for j in range(1, 8)] for a in robot.ARMS]),
      finger_ctrl=np.array([[_id(m, A, f"{a}_act_finger_{s}") for s in "lr"] for a in robot.ARMS]),
      hand_body=np.array([_id(m, B, f"{a}_hand") for a in robot.ARMS]),
      tcp_site=np.array([_id(m, S, f"{a}_tcp") for a in robot.ARMS]),
      base_pos=np.stack([p for p, _ in bases]),
      base_rot=np.stack(base_rot),
      graspable_body=np.array(graspable, dtype=np.int32).reshape(-1),
      graspable_names=tuple(task.graspable),
      grasp_margins=None if task.grasp_margins is None else np.asarray(task.grasp_margins, float),
      weld_eq=np.array(welds, dtype=np.int32).reshape(2, len(graspable)),
  )


def build(task: TaskAssets, config: SceneConfig = SceneConfig()):
  """Compile the scene. Returns (mujoco.MjModel, SceneIndex)."""
  xml = scene_xml(task, config)
  try:
    m = mujoco.MjModel.from_xml_string(xml)
  except ValueError as e:
    raise ValueError(f"scene failed to compile (task assets?): {e}") from e
  return m, index_scene(m, task, config)
