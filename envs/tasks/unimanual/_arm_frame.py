"""Arm-relative layout of unimanual tasks (helpers shared by the files of this folder; no task here).

A unimanual task is written once, for the RIGHT arm (base at y < 0, looking towards +y): positions,
directions and yaws in the "layout frame" are those of the world when the right arm acts. For the
LEFT arm the whole layout is turned by a half turn about the vertical line midway between the two arm
bases (x = base x, y = 0), which maps the right arm's base pose exactly onto the left arm's. A half
turn is a rigid motion (a mirror in y is not), so hinge directions, "left"/"right" as seen from the
acting arm, and the arm's reach are all the same for both arms.

Which arm a task is laid out for: `acting_arm(task)` = the attribute `task.acting_arm` when the env
sets it, else the task config key "acting_arm" (None = "right"). Every task of this folder has that
config key, so `envs.load(name, acting_arm="left", task={"acting_arm": "left"})` builds the left-arm
version today (the env does not tell tasks its EnvConfig.acting_arm yet).

Placement. Static fixtures (cabinet, grill, tap, targets) hang on two horizontal slide joints and one
vertical hinge (`placement_joints`), set in `initialize` like push_box's target area: gravity acts
along none of them, and heavy damping keeps a shove from moving a fixture more than millimetres.
"""
from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import mujoco
import numpy as np

from envs import controller as controller_lib
from envs import robot
from envs.tasks import base

# Top-down yaw (layout frame, see base.top_down_quat) at which the right arm's wrist sits mid-range
# near the middle of the table (joint 7 ~ 0.8 rad); the yaw changes joint 7 one to one (opposite sign).
NATURAL_YAW = np.pi / 2


def acting_arm(task) -> str:
  """The arm the task lays its scene out for ("right" / "left")."""
  from_env = getattr(task, "acting_arm", None)
  from_config = task.config.get("acting_arm")
  for arm in (from_env, from_config):
    if arm is not None and arm not in robot.ARMS:
      raise ValueError(f"task {task.name!r}: acting_arm must be one of {robot.ARMS}, got {arm!r}")
  if from_env is not None and from_config is not None and from_env != from_config:
    raise ValueError(f"task {task.name!r}: config acting_arm={from_config!r} contradicts the env's "
                     f"acting arm {from_env!r}")
  return from_env or from_config or "right"


@dataclasses.dataclass(frozen=True)
class ArmFrame:
  """Maps the layout frame (right-arm world) to the world frame of the acting arm."""
  arm: str
  centre: tuple[float, float]   # world xy of the point midway between the two arm bases

  @property
  def flip(self) -> bool:
    return self.arm == "left"

  def xy(self, p):
    """Layout-frame xy (or xyz: z is kept) -> world."""
    p = jnp.asarray(p)
    if not self.flip:
      return p
    c = jnp.asarray(self.centre, p.dtype)
    return p.at[..., :2].set(2 * c - p[..., :2])

  def vec(self, v):
    """Layout-frame direction (xy or xyz) -> world."""
    v = jnp.asarray(v)
    return v.at[..., :2].multiply(-1.0) if self.flip else v

  def yaw(self, a):
    """Layout-frame yaw -> world yaw."""
    return a + jnp.pi if self.flip else a

  def to_layout_yaw(self, a):
    return a - jnp.pi if self.flip else a


def arm_frame(task, bound) -> ArmFrame:
  """The ArmFrame of a bound task; raises if the arm it is laid out for is removed from the scene."""
  arm = acting_arm(task)
  m = bound.model
  hand = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, f"{arm}_hand_geom")
  if hand >= 0 and m.geom_contype[hand] == 0 and m.geom_conaffinity[hand] == 0:
    raise ValueError(f"task {task.name!r} is laid out for the {arm} arm, but that arm is removed from "
                     f"the scene: pass task={{'acting_arm': ...}} matching EnvConfig.acting_arm")
  centre = np.asarray(bound.index.base_pos)[:, :2].mean(axis=0)
  return ArmFrame(arm, (float(centre[0]), float(centre[1])))


def wrap(angle):
  return jnp.mod(angle + jnp.pi, 2 * jnp.pi) - jnp.pi


def closest_equivalent_yaw(yaw, reference, period=jnp.pi):
  """yaw + n * period closest to `reference` (grasps with symmetric fingers repeat every pi)."""
  return reference + jnp.mod(yaw - reference + period / 2, period) - period / 2


def yaw_of(rot):
  """Yaw about world z of a frame's x axis (rot [3, 3], columns = axes)."""
  return jnp.arctan2(rot[1, 0], rot[0, 0])


def inside_areas(data, pos, area_geoms, half):
  """bool [N]: `pos` (world xyz) lies within `half` of each area geom's centre, in the geom's own
  x / y (flat square target areas on the table)."""
  rot = data.geom_xmat[area_geoms].reshape(-1, 3, 3)
  local = jnp.einsum("tji,tj->ti", rot, pos[None] - data.geom_xpos[area_geoms])[:, :2]
  return jnp.all(jnp.abs(local) <= half, axis=-1)


def rotz(angle):
  c, s = jnp.cos(angle), jnp.sin(angle)
  return jnp.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def axis_rotation(axis, angle):
  """Rotation matrix by `angle` about the unit vector `axis` (Rodrigues)."""
  k = jnp.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]])
  return jnp.eye(3) + jnp.sin(angle) * k + (1.0 - jnp.cos(angle)) * k @ k


def swing(pivot, turn, pos, rot):
  """A hand holding a hinged part (a door's handle) carried along the part's arc: its pose (pos [3],
  rot [3, 3]) turned by the rotation `turn` about a hinge through `pivot`. Returns (pos, quat)."""
  return pivot + turn @ (pos - pivot), robot.mat_to_quat(turn @ rot)


def frame_quat(approach, finger):
  """Gripper orientation (wxyz) with TCP z along `approach` and the finger axis (TCP y) along
  `finger` (made orthogonal to the approach)."""
  z = approach / jnp.linalg.norm(approach)
  y = finger - z * jnp.dot(finger, z)
  y = y / jnp.linalg.norm(y)
  x = jnp.cross(y, z)
  return robot.mat_to_quat(jnp.stack([x, y, z], axis=1))


def level(axis):
  """The rotation (about a horizontal axis) taking the unit vector `axis` onto the vertical."""
  up = jnp.array([0.0, 0.0, 1.0])
  v = jnp.cross(axis, up)
  c = jnp.dot(axis, up)
  k = jnp.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])
  return jnp.eye(3) + k + k @ k / jnp.maximum(1.0 + c, 1e-3)   # (a cup upside down: no NaN)


def arm_action(pos, quat, gripper_open, ignore_collisions):
  """A unimanual expert's keyframe as an env action: the same one for both arms (the env keeps the
  other arm parked)."""
  return controller_lib.make_action(jnp.stack([pos, pos]), jnp.stack([quat, quat]),
                                    jnp.full(2, gripper_open), jnp.full(2, ignore_collisions))


def hold_still_unless(present, pos, quat, gripper_open, tcp_pos, tcp_quat):
  """(pos, quat, gripper_open) of a keyframe, or, where `present` is False (the instruction names an
  object this episode lacks: the expert of another episode's instruction), the hand's current pose
  with the gripper open."""
  return (jnp.where(present, pos, tcp_pos), jnp.where(present, quat, tcp_quat),
          jnp.where(present, gripper_open, 1.0))


def placement_joints(name: str, damping: float = 3000.0) -> str:
  """MJCF of the x/y slide and yaw hinge joints of a fixture body named `name`."""
  return (f'<joint name="{name}_x" type="slide" axis="1 0 0" damping="{damping:g}" armature="1"/>'
          f'<joint name="{name}_y" type="slide" axis="0 1 0" damping="{damping:g}" armature="1"/>'
          f'<joint name="{name}_yaw" type="hinge" axis="0 0 1" damping="{damping:g}" armature="1"/>')


def placement_qpos(bound, name: str) -> tuple[int, int, int]:
  return tuple(bound.joint_qpos(f"{name}_{j}") for j in ("x", "y", "yaw"))


def set_placement(qpos, adr, xy, yaw):
  """Writes a fixture's world xy and yaw into qpos (the body's XML position is the origin)."""
  return qpos.at[adr[0]].set(xy[0]).at[adr[1]].set(xy[1]).at[adr[2]].set(yaw)


def place_facing_fixture(qpos, frame, adr, keys, config):
  """Places a fixture that faces the arm (put_in_drawer's chest, put_in_safe's safe; its frame's -y
  is its outward normal) with placement joints `adr`: front centre uniform in config "front_x" x
  "front_y" (layout frame), facing direction config "facing" +- "yaw_jitter". keys: 3 PRNG keys.
  Returns (qpos, front xy, yaw of the fixture frame), both in the layout frame."""
  front = jnp.array([base.uniform(keys[0], *config["front_x"]), base.uniform(keys[1], *config["front_y"])])
  facing = config["facing"] + base.uniform(keys[2], -config["yaw_jitter"], config["yaw_jitter"])
  yaw = facing + jnp.pi / 2
  return set_placement(qpos, adr, frame.xy(front), wrap(frame.yaw(yaw))), front, yaw


def in_front_of(front, yaw, across, out):
  """Layout xy `across` along a facing fixture's front and `out` in front of it (see
  place_facing_fixture)."""
  return front + rotz(yaw)[:2, :2] @ jnp.array([across, -out])
