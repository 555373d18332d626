"""The environment: State, reset/step (pure, unbatched; vmap for batches) and `load`.

    env = envs.load("empty")                          # or envs.load("push_box", camera={"height": 64})
    state = jax.jit(env.reset)(jax.random.key(0))     # one env; jax.vmap(env.reset)(keys) for a batch
    state = jax.jit(env.step)(state, action)          # action [2, 9]: see envs/controller.py

`State.obs` holds, for the six cameras in `cameras.CAMERA_NAMES` order: rgb [6,H,W,3] (0..255 floats),
depth [6,H,W] (metres, z-depth, 0 = no hit), points [6,H,W,3] (world frame), valid [6,H,W] (ray hit
something), segmentation [6,H,W] (geom id, -1 = none), camera_pos [6,3] and camera_mat [6,3,3] (camera
frames in the world, MuJoCo convention: looking along -z); and proprio [2,4] per arm (right, left):
[gripper_open, finger joint 1, finger joint 2 (0..0.04 m), t] with t = (1 - k/(L-1)) * 2 - 1 after k of
the episode's L keyframes.

`State.metrics`: success, the IK residuals ik_pos_err / ik_rot_err [2], and physics_diverged (sticky): a
keyframe whose physics blew up (non-finite or absurd joint positions/speeds, `physics_sound`) is undone
and ends the episode as a failure, so no NaN reaches observations, policies or losses.
"""
from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct
from mujoco import mjx

from envs import cameras
from envs import controller as controller_lib
from envs import robot
from envs import scene as scene_lib
from envs.tasks import base as task_base


@struct.dataclass
class State:
  data: mjx.Data
  obs: dict[str, jax.Array]
  reward: jax.Array
  done: jax.Array
  metrics: dict[str, jax.Array]
  info: dict[str, Any]


@dataclasses.dataclass(frozen=True)
class EnvConfig:
  scene: scene_lib.SceneConfig = scene_lib.SceneConfig()
  controller: controller_lib.ControllerConfig = controller_lib.ControllerConfig()
  camera: cameras.CameraConfig = cameras.CameraConfig()
  render: bool = True                 # False: obs has proprio only (physics benchmarks, fast rollouts)
  episode_length: int | None = None   # keyframe budget; None = the task's default (25)
  task: dict[str, Any] = dataclasses.field(default_factory=dict)   # the task's own config overrides
  # Unimanual tasks only: which arm acts; the other is parked (robot.PARK_Q) and its actions are
  # replaced by "stay parked". parked_arm "present" keeps it visible (as in the bimanual scene),
  # "removed" makes it invisible and collision-free.
  acting_arm: str = "right"
  parked_arm: str = "present"

  def validate(self) -> None:
    if self.acting_arm not in robot.ARMS:
      raise ValueError(f"EnvConfig.acting_arm must be one of {robot.ARMS}, got {self.acting_arm!r}")
    if self.parked_arm not in ("present", "removed"):
      raise ValueError(f"EnvConfig.parked_arm must be 'present' or 'removed', got {self.parked_arm!r}")


def _replace(obj, overrides: dict[str, Any], where: str):
  """dataclasses.replace with nested dicts and an error that lists the allowed fields."""
  fields = {f.name: f for f in dataclasses.fields(obj)}
  changes = {}
  for key, value in overrides.items():
    if key not in fields:
      raise ValueError(f"{where}: unknown field {key!r}; allowed: {sorted(fields)}")
    current = getattr(obj, key)
    if isinstance(value, dict) and dataclasses.is_dataclass(current):
      value = _replace(current, value, f"{where}.{key}")
    changes[key] = value
  return dataclasses.replace(obj, **changes)


class Env:
  """One MJX environment of a task. Static after construction; `reset` and `step` are pure."""

  def __init__(self, task: task_base.Task, config: EnvConfig = EnvConfig()):
    config.validate()
    config.controller.validate()
    self.task, self.config = task, config
    # Unimanual tasks: index of the parked arm (None for bimanual tasks).
    self.parked = (1 - robot.ARMS.index(config.acting_arm)) if task.kind == "unimanual" else None
    scene_config = config.scene
    if self.parked is not None and config.parked_arm == "removed":
      scene_config = dataclasses.replace(scene_config, hidden_arm=robot.ARMS[self.parked])
    self.mj_model, self.index = scene_lib.build(task.assets(), scene_config)
    self.mjx_model = mjx.put_model(self.mj_model)
    task.bind(task_base.Bound(self.mj_model, self.index))
    grasp_table = controller_lib.grasp_geoms(self.mj_model, self.index, config.controller.grasp_margin)
    self.controller = controller_lib.Controller(self.index, grasp_table, config.controller)
    self.renderer = cameras.make_renderer(self.mj_model, config.camera) if config.render else None
    self.episode_length = config.episode_length or task.episode_length
    if self.episode_length < 1:
      raise ValueError(f"episode_length must be >= 1, got {self.episode_length}")
    self._park_action = None
    if self.parked is not None:
      p = self.parked
      pos, rot = robot.forward_kinematics(jnp.asarray(robot.PARK_Q), jnp.asarray(self.index.base_pos[p]),
                                          jnp.asarray(self.index.base_rot[p]))
      self._park_action = jnp.concatenate([pos, robot.mat_to_quat(rot), jnp.ones(2)])   # open, straight

  @property
  def acting_arm(self) -> int | None:
    """Index of the acting arm of a unimanual task (None for bimanual tasks)."""
    return None if self.parked is None else 1 - self.parked

  @property
  def name(self) -> str:
    return self.task.name

  @property
  def num_variations(self) -> int:
    return self.task.num_variations

  def instruction(self, variation: int) -> str:
    return self.task.instructions()[int(variation)]

  # ---------------------------------------------------------------------------------------------
  def reset(self, rng: jax.Array, variation: jax.Array | int | None = None) -> State:
    """New episode. `variation` None samples one uniformly (from rng)."""
    rng, rng_var, rng_task = jax.random.split(rng, 3)
    if variation is None:
      variation = jax.random.randint(rng_var, (), 0, self.num_variations)
    variation = jnp.asarray(variation, jnp.int32)
    m, idx = self.mjx_model, self.index
    d = mjx.make_data(m)
    qpos = jnp.asarray(self.mj_model.qpos0, jnp.float32)
    qpos = qpos.at[idx.arm_qpos_adr].set(jnp.asarray(robot.HOME_Q, jnp.float32)[None])
    qpos = qpos.at[idx.finger_qpos_adr].set(robot.FINGER_MAX)
    qpos, task_state = self.task.initialize(rng_task, qpos, variation)
    arm_q = jnp.stack([jnp.asarray(robot.HOME_Q, jnp.float32)] * 2)
    if self.parked is not None:
      arm_q = arm_q.at[self.parked].set(jnp.asarray(robot.PARK_Q, jnp.float32))
      qpos = qpos.at[idx.arm_qpos_adr[self.parked]].set(arm_q[self.parked])
    ctrl = d.ctrl.at[idx.arm_ctrl].set(arm_q)
    ctrl = ctrl.at[idx.finger_ctrl].set(robot.FINGER_MAX)
    # Kinematics only (poses of bodies, geoms, sites and cameras): everything reset's observation,
    # the experts and the success checks read. The next mjx.step runs the full forward pass itself
    # from (qpos, qvel, ctrl, qacc_warmstart), so the trajectory is the one after mjx.forward (up to
    # float32 rounding); the XLA compile of a batched reset drops from ~40 s to ~10 s on 2 CPU cores.
    d = mjx.camlight(m, mjx.com_pos(m, mjx.kinematics(m, d.replace(qpos=qpos, ctrl=ctrl))))
    info = {
        "rng": rng,
        "step": jnp.zeros((), jnp.int32),
        "variation": variation,
        "eq_data": m.eq_data,
        "held": -jnp.ones(2, jnp.int32),
        "gripper_open": jnp.ones(2, jnp.float32),
        "task": task_state,
    }
    metrics = {"success": jnp.zeros((), bool), "ik_pos_err": jnp.zeros(2), "ik_rot_err": jnp.zeros(2),
               "physics_diverged": jnp.zeros((), bool)}
    return State(data=d, obs=self._observe(d, info), reward=jnp.zeros(()), done=jnp.zeros((), bool),
                 metrics=metrics, info=info)

  def step(self, state: State, action: jax.Array) -> State:
    """Execute one keyframe action [2, 9] for both arms (move arms, then grippers)."""
    return self.step_with_trace(state, action)[0]

  def step_with_trace(self, state: State, action: jax.Array):
    """`step`, also returning the per-substep trace of the controller (see Controller.execute)."""
    action = controller_lib.check_action(action)
    action = jnp.nan_to_num(action.astype(jnp.float32))
    if self.parked is not None:
      action = action.at[self.parked].set(self._park_action)
    d, eq_data, held, pos_err, rot_err, trace = self.controller.execute(
        self.mjx_model, state.data, state.info["eq_data"], state.info["held"], action)
    # A keyframe whose physics diverged is undone: the episode keeps its last sound state and ends
    # as a failure (metrics["physics_diverged"]); nothing non-finite reaches observations or policies.
    diverged = ~physics_sound(d)
    ever_diverged = state.metrics["physics_diverged"] | diverged
    keep_old = lambda new, old: jnp.where(diverged, old, new)
    d = jax.tree.map(keep_old, d, state.data)
    eq_data, held = keep_old(eq_data, state.info["eq_data"]), keep_old(held, state.info["held"])
    info = {**state.info, "step": state.info["step"] + 1, "eq_data": eq_data, "held": held,
            "gripper_open": (action[:, 7] > 0.5).astype(jnp.float32)}
    info["task"] = self.task.update(d, info)
    success = self.task.success(d, info) & ~ever_diverged
    done = success | ever_diverged | (info["step"] >= self.episode_length)
    metrics = {"success": success, "ik_pos_err": pos_err, "ik_rot_err": rot_err,
               "physics_diverged": ever_diverged}
    state = State(data=d, obs=self._observe(d, info), reward=success.astype(jnp.float32), done=done,
                  metrics=metrics, info=info)
    return state, trace

  def expert_action(self, state: State) -> jax.Array:
    return self.task.expert_action(state.data, state.info, state.info["step"])

  # ---------------------------------------------------------------------------------------------
  def proprio(self, d: mjx.Data, info: dict) -> jax.Array:
    fingers = self.controller.finger_q(d)                                     # [2, 2]
    length = self.episode_length
    t = (1.0 - info["step"] / max(length - 1, 1)) * 2.0 - 1.0
    t = jnp.broadcast_to(t, (2, 1)).astype(jnp.float32)
    return jnp.concatenate([info["gripper_open"][:, None], fingers, t], axis=-1)

  def render_model(self, info: dict) -> mjx.Model:
    """The model the cameras see: the scene's, with the episode's colours of the task's recoloured
    geoms (task state "geom_rgba" [K, 4] for the geom ids `task.coloured_geoms`) where it has them."""
    m = self.mjx_model
    if "geom_rgba" not in info["task"]:
      return m
    return m.replace(geom_rgba=m.geom_rgba.at[jnp.asarray(self.task.coloured_geoms)].set(
        info["task"]["geom_rgba"]))

  def _observe(self, d: mjx.Data, info: dict) -> dict[str, jax.Array]:
    obs = {"proprio": self.proprio(d, info)}
    if self.renderer is not None:
      img = self.renderer(self.render_model(info), d)
      cam = self.renderer.cam_ids
      obs.update(rgb=img["rgb"], depth=img["depth"], points=img["points"], valid=img["valid"],
                 segmentation=img["geom_id"], camera_pos=d.cam_xpos[cam],
                 camera_mat=d.cam_xmat[cam].reshape(-1, 3, 3))
    return obs


# Joint speeds (m/s or rad/s) and positions (m or rad) beyond these mean the simulation is blowing up:
# the scene is 2 m across, the arms move at most ~10 rad/s and a thrown object at most ~50 m/s.
DIVERGED_SPEED = 100.0
DIVERGED_POSITION = 100.0


def physics_sound(d: mjx.Data) -> jax.Array:
  """True unless the physics state is non-finite or absurd (see DIVERGED_SPEED/POSITION)."""
  return (jnp.all(jnp.abs(d.qpos) < DIVERGED_POSITION) & jnp.all(jnp.abs(d.qvel) < DIVERGED_SPEED))


def make_config(**overrides: Any) -> EnvConfig:
  return _replace(EnvConfig(), overrides, "envs.load")


def load(name: str, **overrides: Any) -> Env:
  """Build the env of a registered task. Overrides are EnvConfig fields; nested ones as dicts. The
  task's `scene_defaults` (SceneConfig fields it needs) apply where `overrides["scene"]` is silent.

  Example: `load("push_box", camera={"height": 64, "width": 64}, controller={"move_substeps": 60})`.
  """
  if name not in task_base.REGISTRY:
    raise ValueError(f"unknown task {name!r}; known tasks: {sorted(task_base.REGISTRY)}")
  task_cls = task_base.REGISTRY[name]
  if task_cls.scene_defaults:
    overrides = {**overrides, "scene": {**task_cls.scene_defaults, **dict(overrides.get("scene") or {})}}
  config = make_config(**overrides)
  return Env(task_cls(**config.task), config)
