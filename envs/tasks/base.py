"""The task interface and the task registry.

A task is one file under envs/tasks/{bimanual,unimanual}/ (or envs/tasks/ for utility tasks) holding a
`Task` subclass decorated with `@register`. It declares its objects (`assets`), its variations and their
instructions, how an episode starts (`initialize`), when it is solved (`success`), and a scripted expert
(`expert_action`: the k-th keyframe action, computed from the current state like RLBench's waypoints).

All state-dependent methods are pure JAX on one (unbatched) env; they run inside jit/vmap.
"""
from __future__ import annotations

import dataclasses
from typing import Any, ClassVar

import jax
import jax.numpy as jnp
import mujoco
from mujoco import mjx

from envs import scene as scene_lib

REGISTRY: dict[str, type["Task"]] = {}
KINDS = ("bimanual", "unimanual", "debug")

# MJCF rgba of the named colours of the tasks with a few colours (targets, buttons, items, blocks).
NAMED_RGBA = {"red": "0.85 0.15 0.15 1", "green": "0.2 0.7 0.25 1", "blue": "0.2 0.35 0.85 1",
              "yellow": "0.92 0.8 0.15 1", "purple": "0.6 0.3 0.8 1", "orange": "0.95 0.5 0.1 1"}


def register(cls: type["Task"]) -> type["Task"]:
  """Class decorator adding a task to the registry under `cls.name`."""
  if cls.kind not in KINDS:
    raise ValueError(f"{cls.__name__}.kind must be one of {KINDS}, got {cls.kind!r}")
  if cls.name in REGISTRY and REGISTRY[cls.name] is not cls:
    raise ValueError(f"task name {cls.name!r} registered twice ({REGISTRY[cls.name].__name__}, "
                     f"{cls.__name__})")
  REGISTRY[cls.name] = cls
  return cls


@dataclasses.dataclass(frozen=True)
class Bound:
  """Static ids of the compiled scene, resolved once by `Task.bind` (numpy / Python values)."""
  model: mujoco.MjModel
  index: scene_lib.SceneIndex

  def body(self, name: str) -> int:
    return scene_lib._id(self.model, mujoco.mjtObj.mjOBJ_BODY, name)

  def geom(self, name: str) -> int:
    return scene_lib._id(self.model, mujoco.mjtObj.mjOBJ_GEOM, name)

  def joint_qpos(self, name: str) -> int:
    return int(self.model.jnt_qposadr[scene_lib._id(self.model, mujoco.mjtObj.mjOBJ_JOINT, name)])

  def free_qpos(self, body_name: str) -> int:
    """qpos address of the free joint of a body (7 numbers: xyz, quat wxyz)."""
    body = self.body(body_name)
    jnt = self.model.body_jntadr[body]
    if jnt < 0 or self.model.jnt_type[jnt] != mujoco.mjtJoint.mjJNT_FREE:
      raise ValueError(f"body {body_name!r} has no free joint")
    return int(self.model.jnt_qposadr[jnt])

  def slot(self, body_name: str) -> int:
    """Index of a graspable body in `SceneIndex.graspable_names` (what `info['held']` holds)."""
    return self.index.graspable_names.index(body_name)


class Task:
  """Base class. Subclasses set the class variables and implement the methods below."""
  name: ClassVar[str] = ""
  kind: ClassVar[str] = "bimanual"
  episode_length: ClassVar[int] = 25      # keyframe budget of an episode
  num_expert_steps: ClassVar[int] = 0     # keyframes of the scripted expert
  in_table1: ClassVar[bool] = True        # (bimanual) one of the 12 tasks of the paper's Table 1
  # SceneConfig fields this task needs other than the scene's defaults (e.g. more solver iterations
  # for stiff pushing contacts); `envs.load` applies them unless the caller overrides the same field.
  scene_defaults: ClassVar[dict[str, Any]] = {}

  def __init__(self, **config: Any):
    defaults = self.default_config()
    unknown = sorted(set(config) - set(defaults))
    if unknown:
      raise ValueError(f"task {self.name!r}: unknown config keys {unknown}; known: {sorted(defaults)}")
    self.config = {**defaults, **config}
    self.bound: Bound | None = None

  # ----- static description
  @classmethod
  def default_config(cls) -> dict[str, Any]:
    return {}

  def instructions(self) -> tuple[str, ...]:
    """One natural-language instruction per variation (index = variation)."""
    raise NotImplementedError

  @property
  def num_variations(self) -> int:
    return len(self.instructions())

  def assets(self) -> scene_lib.TaskAssets:
    raise NotImplementedError

  def bind(self, bound: Bound) -> None:
    """Called once after the scene compiled: resolve body / joint ids here."""
    self.bound = bound

  # ----- pure JAX, one env
  def initialize(self, rng: jax.Array, qpos: jax.Array, variation: jax.Array):
    """Place the objects. Returns (qpos [nq], task_state: dict of arrays)."""
    raise NotImplementedError

  def update(self, data: mjx.Data, info: dict) -> dict:
    """New task state after a keyframe (e.g. latch 'button was pressed'); default: unchanged."""
    return info["task"]

  def success(self, data: mjx.Data, info: dict) -> jax.Array:
    """Bool scalar from the physics state (info has 'task', 'held', 'variation')."""
    raise NotImplementedError

  def expert_action(self, data: mjx.Data, info: dict, k: jax.Array) -> jax.Array:
    """The expert's k-th keyframe action [2, 9] (k = 0 .. num_expert_steps - 1)."""
    raise NotImplementedError(f"task {self.name!r} has no scripted expert")


def uniform(rng, low, high, shape=()):
  return jax.random.uniform(rng, shape, minval=jnp.asarray(low), maxval=jnp.asarray(high))


def yaw_quat(yaw: jax.Array) -> jax.Array:
  """Quaternion wxyz of a rotation by `yaw` about world z."""
  return jnp.array([jnp.cos(yaw / 2), 0.0, 0.0, jnp.sin(yaw / 2)])


def top_down_quat(yaw: jax.Array) -> jax.Array:
  """Gripper orientation pointing straight down (approach -z), TCP x axis along (cos yaw, sin yaw, 0).

  The fingers then slide along (sin yaw, -cos yaw, 0); yaw and yaw + pi give the same grasp. The
  rotation is a half turn about the horizontal axis (cos(yaw/2), sin(yaw/2), 0).
  """
  return jnp.array([0.0, jnp.cos(yaw / 2), jnp.sin(yaw / 2), 0.0])
