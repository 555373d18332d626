"""push_box, lift_ball, lift_tray (the sync tasks): success conditions on hand-set states, random
placement, and scripted-expert / no-op / random-keyframe episodes with physical plausibility checks.

Each task has one module-scoped env (render=False) and ONE jitted episode runner with a fixed batch of
2: the policy is picked by a traced index, the keyframe budget is traced too, and a while-loop stops
once every episode has succeeded, so each task compiles once. The fast tests run the expert on 2 seeds
(its planned joint paths are checked for arm-arm and arm-table clearance), the no-op for 3 keyframes
(it holds still: later keyframes change nothing) and the random policy for 6. The 32-seed expert bar
and whole-budget random episodes are measured by benchmarks/task_success.py.

push_box and lift_tray run with SceneConfig.solver_iterations = 8 (OVERRIDES): with the scene's default
of 3 Newton iterations the contacts between the stiff position-servoed hands and the pushed box do not
converge when they start and the box is launched (see push_box.py), and lift_tray's cube is now and
then thrown off the tray while the arms move (~5% of episodes).
"""
from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

import envs
from envs import controller as controller_lib
from envs import robot
from envs import rollout
from envs import scene as scene_lib

# MJX episodes: their run time outweighs the extra compile time of XLA's optimisations
# (tests/conftest.py).
pytestmark = pytest.mark.xla_optimized

TABLE = scene_lib.TABLE_HEIGHT
EXPERT, NOOP, RANDOM = 0, 1, 2
BATCH = 2
RESET_BATCH = 16   # initial states: the placement spread needs more seeds than an episode batch
assert RESET_BATCH % BATCH == 0
# 8 Newton iterations instead of the scene's default 3: push_box cannot work with 3 (the hands' contacts
# launch the box), lift_tray's cube is thrown off the tray in ~5% of episodes with 3 (see the report).
SOLVER_8 = {"scene": {"solver_iterations": 8}}
OVERRIDES = {"push_box": SOLVER_8, "lift_ball": {}, "lift_tray": SOLVER_8}


def test_tasks_ask_for_the_solver_iterations_they_need():
  """envs.load gives push_box and lift_tray their 8 iterations (Task.scene_defaults) by default, and
  an explicit scene override still wins."""
  for name, overrides in OVERRIDES.items():
    want = overrides.get("scene", {}).get("solver_iterations", envs.EnvConfig().scene.solver_iterations)
    assert envs.load(name, render=False).config.scene.solver_iterations == want, name
  assert envs.load("push_box", render=False, scene={"solver_iterations": 5}).config.scene.solver_iterations == 5
TASK_BODIES = {"push_box": ("box",), "lift_ball": ("ball",), "lift_tray": ("tray", "tray_item")}
PENETRATION_TOL = 0.01     # deepest overlap of two colliding geoms in a keyframe state (m)
# A body knocked off the table by random keyframes hits the floor at >= 3.8 m/s (free fall from the
# table top), i.e. it travels 19 mm in one 5 ms physics step: the step of first contact may overlap the
# floor that deep (discrete time, no continuous collision detection). Random episodes hold floor
# contacts to this bound (2026-12-17, CPU: lift_ball's ball was 13.3 mm in the floor after one).
FLOOR_IMPACT_TOL = float(np.sqrt(2 * 9.81 * scene_lib.TABLE_HEIGHT)) * scene_lib.SceneConfig().timestep
ARM_OVERLAP_TOL = 0.03     # random keyframes may drive the stiff arms into each other's soft contacts
RANDOM_TABLE_TOL = 0.02    # ... and an arm into the table's or a fixture's (test_tasks_handover's
                           # RANDOM_PENETRATION_TOL)
REACH_TOL = 0.015          # an expert keyframe's TCP ends this close to its target (not blocked)


# -------------------------------------------------------------------------------------------------
# One jitted episode runner per task.

def _episodes(env, rng, mode, num_steps):
  """BATCH episodes (episode b of variation b mod the task's variations), like rollout.rollout: episodes that succeeded
  stay frozen. Returns the final state and, per keyframe t, the qpos before it [T, B, nq], its action
  [T, B, 2, 9], whether the episode was still running [T, B] and the qpos after it [T, B, nq]."""
  k_reset, k_policy = jax.random.split(rng)
  variations = jnp.arange(BATCH, dtype=jnp.int32) % env.task.num_variations
  state = jax.vmap(env.reset)(jax.random.split(k_reset, BATCH), variations)
  policies = [rollout.expert_policy, rollout.noop_policy, rollout.random_policy]

  def policy(s, key):
    return jax.lax.switch(mode, [functools.partial(p, env) for p in policies], s, key)

  length, nq = env.episode_length, state.data.qpos.shape[-1]
  trace = {"before": jnp.zeros((length, BATCH, nq)), "after": jnp.zeros((length, BATCH, nq)),
           "action": jnp.zeros((length, BATCH, 2, 9)), "running": jnp.zeros((length, BATCH), bool)}

  def cond(carry):
    t, state, _ = carry
    return (t < num_steps) & ~jnp.all(state.metrics["success"])

  def body(carry):
    t, state, trace = carry
    keys = jax.random.split(jax.random.fold_in(k_policy, t), BATCH)
    action = jax.vmap(policy)(state, keys)
    new = jax.vmap(env.step)(state, action)
    done = state.metrics["success"]
    new = jax.tree.map(
        lambda a, b: jnp.where(done.reshape(done.shape + (1,) * (a.ndim - 1)), a, b), state, new)
    trace = {"before": trace["before"].at[t].set(state.data.qpos),
             "after": trace["after"].at[t].set(new.data.qpos),
             "action": trace["action"].at[t].set(action), "running": trace["running"].at[t].set(~done)}
    return t + 1, new, trace

  t, state, trace = jax.lax.while_loop(cond, body, (jnp.zeros((), jnp.int32), state, trace))
  return state, trace, t


@dataclasses.dataclass
class _Runner:
  env: envs.Env

  def __post_init__(self):
    self._run = jax.jit(functools.partial(_episodes, self.env))

  def __call__(self, mode, seed, num_steps=None):
    num_steps = self.env.episode_length if num_steps is None else num_steps
    state, trace, t = self._run(jax.random.key(seed), jnp.int32(mode), jnp.int32(num_steps))
    trace = {k: np.asarray(v[:int(t)]) for k, v in trace.items()}
    return state, trace, np.asarray(state.metrics["success"])


@pytest.fixture(scope="module", params=sorted(OVERRIDES))
def runner(request):
  return _Runner(envs.load(request.param, render=False, **OVERRIDES[request.param]))


# -------------------------------------------------------------------------------------------------
# Physical plausibility (CPU MuJoCo on the same model).

def _arm_geoms(m, arm):
  return [g for g in range(m.ngeom) if m.body(m.geom_bodyid[g]).name.startswith(f"{arm}_")
          and (m.geom_contype[g] or m.geom_conaffinity[g])]


def _arm_pairs(m):
  """(right, left) geom pairs that collide: hands, wrists, forearms (fingers touch no arm)."""
  pairs = [(a, b) for a in _arm_geoms(m, "right") for b in _arm_geoms(m, "left")
           if (m.geom_contype[a] & m.geom_conaffinity[b]) or (m.geom_contype[b] & m.geom_conaffinity[a])]
  assert len(pairs) >= 16, "hands, wrists and forearms of the two arms should collide"
  return pairs


def check_states(env, qpos, final_state, on_table=False, objects_calm=True, floor_tol=PENETRATION_TOL,
                 bodies=None, table_tol=PENETRATION_TOL):
  """Keyframe states [N, nq]: finite, task bodies above the floor (on or above the table if `on_table`),
  no two colliding geoms (but arm-arm, arm-table and arm-fixture) overlapping by more than
  PENETRATION_TOL (contacts with the floor: `floor_tol`), no arm geom deeper than `table_tol` in the
  table or in a fixture (the geoms that collide like the table, robot.TABLE: slabs on damped placement
  joints, into which a stiff position-servoed arm presses as into the table), nothing fast at the end
  (only the arms if not `objects_calm`). `bodies`: the task bodies' names (default TASK_BODIES)."""
  assert np.isfinite(qpos).all(), "NaN/inf in qpos"
  qvel = np.asarray(final_state.data.qvel)
  assert np.isfinite(qvel).all(), "NaN/inf in qvel"
  m = env.mj_model
  d = mujoco.MjData(m)
  arms = set(_arm_geoms(m, "right") + _arm_geoms(m, "left"))
  table = m.geom("table").id
  bodies = [m.body(n).id for n in (TASK_BODIES[env.name] if bodies is None else bodies)]
  fromto = np.zeros(6)
  floor = m.geom("floor").id
  fixtures = {g for g in range(m.ngeom) if m.geom_contype[g] & robot.TABLE and g != table}
  worst, where, worst_table, worst_floor = 0.0, None, 0.0, 0.0
  worst_fixture, where_fixture = 0.0, None
  for q in qpos:
    d.qpos[:] = q
    mujoco.mj_forward(m, d)
    for c in d.contact[:d.ncon]:
      if (c.geom1 in arms or c.geom1 == table) and (c.geom2 in arms or c.geom2 == table):
        continue   # arm-arm: closest_arm_approach; arm-table: worst_table below
      if {c.geom1, c.geom2} & arms and {c.geom1, c.geom2} & fixtures:
        if c.dist < worst_fixture:
          worst_fixture, where_fixture = c.dist, (m.geom(c.geom1).name, m.geom(c.geom2).name)
        continue
      if floor in (c.geom1, c.geom2):
        worst_floor = min(worst_floor, c.dist)
      elif c.dist < worst:
        worst, where = c.dist, (m.geom(c.geom1).name, m.geom(c.geom2).name)
    for g in arms:
      worst_table = min(worst_table, mujoco.mj_geomDistance(m, d, g, table, 0.05, fromto))
    pos = d.xpos[bodies]
    # Knocked off the table is allowed (random keyframes do it; the ball then rolls on across the
    # floor, 7 m in one episode): not through the floor, not flying.
    assert (pos[:, 2] > -0.05).all() and (pos[:, 2] < 1.8).all(), f"a task body left the scene: {pos}"
    if on_table:
      assert (np.abs(pos[:, 0] - 0.2) < 0.45).all() and (np.abs(pos[:, 1]) < 0.62).all(), (
          f"a task body left the table: {pos}")
      assert (pos[:, 2] > TABLE).all() and (pos[:, 2] < TABLE + 0.6).all(), f"task body at {pos}"
  assert worst > -PENETRATION_TOL, f"geoms overlap by {-worst:.4f} m at {where}"
  assert worst_floor > -floor_tol, f"a geom is {-worst_floor:.4f} m in the floor"
  assert worst_table > -table_tol, f"an arm reaches {-worst_table:.4f} m into the table"
  assert worst_fixture > -table_tol, f"an arm presses {-worst_fixture:.4f} m into a fixture at {where_fixture}"
  if not objects_calm:
    qvel = qvel[..., env.index.arm_dof_adr.ravel()]
  assert np.abs(qvel).max() < 20.0, f"something moves at {np.abs(qvel).max():.1f} (m|rad)/s"


def closest_arm_approach(env, qpos):
  """Smallest signed distance (m) between the two arms' colliding geoms over states [N, nq]."""
  m = env.mj_model
  d = mujoco.MjData(m)
  fromto = np.zeros(6)
  closest, where = np.inf, None
  for q in qpos:
    d.qpos[:] = q
    mujoco.mj_kinematics(m, d)
    for a, b in _arm_pairs(m):
      dist = mujoco.mj_geomDistance(m, d, a, b, 0.3, fromto)
      if dist < closest:
        closest, where = dist, (m.geom(a).name, m.geom(b).name)
  return closest, where


@functools.lru_cache(maxsize=None)
def _planner(env):
  """jit: (arm q [N, 2, 7], action [N, 2, 9]) -> joint waypoints [N, 2, 4, 7] of the controller."""
  cfg = env.controller.config
  base_pos, base_rot = jnp.asarray(env.index.base_pos), jnp.asarray(env.index.base_rot)

  def plan(q, action):
    quat = robot.normalize_quat(action[:, 3:7])
    return jax.vmap(controller_lib.plan_arm, in_axes=(0, 0, 0, 0, 0, 0, None))(
        q, action[:, :3], quat, action[:, 8], base_pos, base_rot, cfg)[0]
  return jax.jit(jax.vmap(plan))


def planned_path_states(env, trace, samples=16):
  """qpos [N, nq] along the controller's planned joint paths of every executed keyframe: the arms
  where the servos are sent (min-jerk timing), every other joint as before the keyframe."""
  run = trace["running"].reshape(-1)
  before = trace["before"].reshape(-1, env.mj_model.nq)[run]
  action = trace["action"].reshape(-1, 2, 9)[run]
  adr = env.index.arm_qpos_adr
  waypoints = _planner(env)(jnp.asarray(before[:, adr]), jnp.asarray(action))        # [N, 2, 4, 7]
  n = env.config.controller.move_substeps
  t = jnp.linspace(0.0, n, samples, dtype=jnp.float32)
  path = jax.vmap(lambda w: jax.vmap(lambda ti: controller_lib.setpoint(w, ti, n))(t))(waypoints)
  path = np.asarray(path)                                                             # [N, S, 2, 7]
  states = np.repeat(before[:, None], samples, axis=1)
  states[:, :, adr] = path
  return states.reshape(-1, env.mj_model.nq)


def check_expert_paths(env, trace):
  """The expert never relies on passing an arm through the other arm or the table: along its planned
  paths the two arms keep clear of each other and no arm geom is in the table (a few mm of finger
  contact allowed); and every keyframe ends with both TCPs at their targets (nothing blocked them)."""
  states = planned_path_states(env, trace)
  closest, where = closest_arm_approach(env, states)
  assert closest > 0.0, f"the expert's planned paths bring the arms {closest:.4f} m together at {where}"
  m = env.mj_model
  d = mujoco.MjData(m)
  table = m.geom("table").id
  arms = _arm_geoms(m, "right") + _arm_geoms(m, "left")
  fromto = np.zeros(6)
  for q in states:
    d.qpos[:] = q
    mujoco.mj_kinematics(m, d)
    dist = min(mujoco.mj_geomDistance(m, d, g, table, 0.05, fromto) for g in arms)
    assert dist > -0.003, f"an arm's planned path goes {-dist:.4f} m into the table"
  # Reach: TCP after each executed keyframe vs its target.
  run = trace["running"]
  after = trace["after"][run]
  target = trace["action"][run][:, :, :3]
  for q, goal in zip(after, target):
    d.qpos[:] = q
    mujoco.mj_kinematics(m, d)
    err = np.linalg.norm(d.site_xpos[env.index.tcp_site] - goal, axis=-1)
    assert (err < REACH_TOL).all(), f"a TCP ended {err.max():.4f} m from its keyframe target"
  return closest


def _all_states(trace):
  return np.concatenate([trace["before"][:1], trace["after"]]).reshape(-1, trace["after"].shape[-1])


# -------------------------------------------------------------------------------------------------
# Static description.

def test_registered_with_reference_instructions():
  expected = {"push_box": ("push the box to the red area",), "lift_ball": ("lift the ball",),
              "lift_tray": ("lift the tray",)}
  for name, instruction in expected.items():
    assert name in envs.ALL_BIMANUAL_TASKS
    assert envs.REGISTRY[name].kind == "bimanual"
    assert envs.instructions(name) == instruction
    assert envs.REGISTRY[name].num_expert_steps <= envs.REGISTRY[name].episode_length


def test_primitives_only(runner):
  """Boxes, spheres and capsules: no cylinders (MJX has no cylinder-box collision; rays skip them)."""
  m = runner.env.mj_model
  assert mujoco.mjtGeom.mjGEOM_CYLINDER not in set(m.geom_type.tolist())
  assert mujoco.mjtGeom.mjGEOM_MESH not in set(m.geom_type.tolist())


def _hand_set(env, edits=None):
  """mjx.Data of a state set by hand: arms at home, objects where the model puts them, then `edits`
  ({qpos address: values}); positions from mj_forward."""
  m = env.mj_model
  d = mujoco.MjData(m)
  d.qpos[env.index.arm_qpos_adr.ravel()] = np.tile(robot.HOME_Q, 2)
  for adr, value in (edits or {}).items():
    d.qpos[adr:adr + np.size(value)] = value
  mujoco.mj_forward(m, d)
  return mjx.put_data(m, d)


def _info(held=(-1, -1), task=None):
  return {"held": jnp.asarray(held, jnp.int32), "variation": jnp.int32(0), "task": task or {}}


def _quat_z(yaw):
  return [np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)]


def _env(runner, name):
  if runner.env.name != name:
    pytest.skip(f"{name} only")
  return runner.env


# -------------------------------------------------------------------------------------------------
# Success conditions on hand-set states.

def test_push_box_success_needs_footprint_inside_area(runner):
  env = _env(runner, "push_box")
  task, bound = env.task, env.task.bound
  box = bound.free_qpos("box")
  ax, ay, ayaw = (bound.joint_qpos(f"target_area_{j}") for j in ("x", "y", "yaw"))
  area_half = np.asarray(task.config["area_half_size"]) + task.config["area_tolerance"]
  hx, hy, hz = task.config["box_half_size"]
  area, yaw = np.array([0.37, 0.02]), 0.15
  c, s = np.cos(yaw), np.sin(yaw)

  def ok(local_xy, z=TABLE + hz, rel_yaw=0.0, quat=None):
    xy = area + np.array([c * local_xy[0] - s * local_xy[1], s * local_xy[0] + c * local_xy[1]])
    quat = _quat_z(yaw + rel_yaw) if quat is None else quat
    edits = {ax: area[0], ay: area[1], ayaw: yaw, box: [xy[0], xy[1], z, *quat]}
    return bool(task.success(_hand_set(env, edits), _info()))

  assert ok((0.0, 0.0)), "box centred in the area"
  room = area_half - np.array([hx, hy])            # how far the centre may move (area frame)
  assert ok((room[0] - 0.003, 0.0)) and ok((0.0, -room[1] + 0.003)), "footprint just inside"
  assert not ok((room[0] + 0.005, 0.0)), "front edge just out of the area (area frame)"
  assert not ok((-room[0] - 0.005, 0.0)), "back edge just out"
  assert not ok((0.0, room[1] + 0.005)), "a side just out"
  assert not ok((-0.3, 0.0)), "where the box starts: well behind the area"
  # The footprint's own yaw counts: centred, turned 0.3 rad it still fits, 0.6 rad it does not.
  assert ok((0.0, 0.0), rel_yaw=0.3)
  assert not ok((0.0, 0.0), rel_yaw=0.6)
  assert not ok((0.0, 0.0), z=TABLE + hz + 0.1), "box held in the air over the area"
  on_side = [np.cos(np.pi / 4), np.sin(np.pi / 4), 0.0, 0.0]   # rolled 90 degrees about x
  assert not ok((0.0, 0.0), z=TABLE + hy, quat=on_side), "box tipped over"


def _arms_at(env, poses):
  """{qpos address: joint angles} putting both TCPs at poses ([2, 3] positions, [2, 4] quats)."""
  pos, quat = poses
  edits = {}
  for arm in range(2):
    q, pos_err, rot_err = robot.solve_ik(jnp.asarray(pos[arm]), jnp.asarray(quat[arm]),
                                         jnp.asarray(robot.HOME_Q, jnp.float32),
                                         jnp.asarray(env.index.base_pos[arm], jnp.float32),
                                         jnp.asarray(env.index.base_rot[arm], jnp.float32))
    assert float(pos_err) < 0.005 and float(rot_err) < 0.05
    for adr, value in zip(env.index.arm_qpos_adr[arm], np.asarray(q)):
      edits[int(adr)] = value
  return edits


def test_lift_ball_success_needs_height_and_both_grippers_around_it(runner):
  env = _env(runner, "lift_ball")
  task, bound = env.task, env.task.bound
  ball, slot = bound.free_qpos("ball"), bound.slot("ball")
  r, h = task.config["radius"], task.config["lift_height"]

  def ok(z, held, grasped=True):
    centre = np.array([0.42, 0.0, z])
    edits = {ball: [*centre, 1, 0, 0, 0]}
    if grasped:   # both TCPs at the expert's grasps around the ball; else the arms at home
      edits.update(_arms_at(env, task.grasp_poses(jnp.asarray(centre, jnp.float32))[:2]))
    return bool(task.success(_hand_set(env, edits), _info(held)))

  high, low = TABLE + r + h + 0.02, TABLE + r + h - 0.02
  assert ok(high, (slot, slot)), "lifted, held by both grippers, between them"
  assert not ok(high, (slot, -1)), "held by the right gripper only"
  assert not ok(high, (-1, slot)), "held by the left gripper only"
  assert not ok(high, (-1, -1)), "up there, grippers around it, but held by nobody"
  assert not ok(low, (slot, slot)), "held by both but not high enough"
  assert not ok(TABLE + r, (slot, slot)), "held by both, on the table"
  assert not ok(high, (slot, slot), grasped=False), "'held' by both but not between the grippers"


def test_lift_tray_success_needs_tray_item_height_and_both_grippers(runner):
  env = _env(runner, "lift_tray")
  task, bound = env.task, env.task.bound
  tray, item, slot = bound.free_qpos("tray"), bound.free_qpos("tray_item"), bound.slot("tray")
  bz = task.config["base_half_size"][2]
  ch = task.config["cube_half_size"]
  h = task.config["lift_height"]
  yaw = 0.2
  c, s = np.cos(yaw), np.sin(yaw)

  def ok(held, lift_tray=h + 0.02, lift_item=None, item_local=(0.03, -0.02)):
    lift_item = lift_tray if lift_item is None else lift_item
    centre = np.array([0.25, 0.0])
    xy = centre + np.array([c * item_local[0] - s * item_local[1], s * item_local[0] + c * item_local[1]])
    edits = {tray: [*centre, TABLE + bz + lift_tray, *_quat_z(yaw)],
             item: [*xy, TABLE + 2 * bz + ch + lift_item, *_quat_z(yaw)]}
    return bool(task.success(_hand_set(env, edits), _info(held)))

  both = (slot, slot)
  assert ok(both), "tray and item lifted, tray held by both grippers"
  assert not ok((slot, -1)), "held by the right gripper only"
  assert not ok((-1, slot)), "held by the left gripper only"
  assert not ok((-1, -1)), "held by nobody"
  assert not ok(both, lift_tray=h - 0.02), "not high enough"
  assert not ok(both, lift_tray=0.0), "on the table"
  assert not ok(both, lift_item=0.0, item_local=(0.3, 0.0)), "the item stayed on the table"
  assert not ok(both, item_local=(0.0, 0.3)), "the item is up there but not on the tray"
  assert not ok(both, item_local=(0.15, 0.0)), "off the tray's side (tray frame)"


def test_initial_states_never_succeed_and_are_random(runner):
  """Reset states: no success whatever `held` says, objects placed differently per seed, resting on
  the table."""
  env = runner.env
  # RESET_BATCH reset states from the compiled runner (no keyframe run), BATCH per seed.
  states = [runner(NOOP, seed=5 + i, num_steps=0)[0] for i in range(RESET_BATCH // BATCH)]
  state = jax.tree.map(lambda *x: jnp.concatenate(x), *states)
  slots = range(-1, len(env.index.graspable_names))
  success = jax.jit(jax.vmap(env.task.success))
  for held in [(a, b) for a in slots for b in slots]:
    info = {**state.info, "held": jnp.broadcast_to(jnp.asarray(held, jnp.int32), (RESET_BATCH, 2))}
    assert not np.asarray(success(state.data, info)).any(), held
  bodies = [env.task.bound.body(n) for n in TASK_BODIES[env.name]]
  pos = np.asarray(state.data.xpos[:, bodies])                                        # [B, n, 3]
  assert np.ptp(pos[:, :, 0], axis=0).min() > 0.02 and np.ptp(pos[:, :, 1], axis=0).min() > 0.02
  assert (pos[:, :, 2] > TABLE).all() and (pos[:, :, 2] < TABLE + 0.25).all()
  if env.name == "push_box":
    area = np.asarray(state.data.geom_xpos[:, env.task.bound.geom("target_area_geom")])
    assert np.ptp(area[:, 0]) > 0.02 and np.ptp(area[:, 1]) > 0.02
    ahead = np.linalg.norm(area[:, :2] - pos[:, 0, :2], axis=-1)
    assert (ahead > 0.25).all() and (area[:, 0] > pos[:, 0, 0]).all(), "box starts behind the area"


# -------------------------------------------------------------------------------------------------
# Episodes.

def test_expert(runner):
  env = runner.env
  state, trace, success = runner(EXPERT, seed=0, num_steps=env.task.num_expert_steps)
  print(f"\n{env.name}: expert {success.mean():.0%} of {success.size} in {trace['after'].shape[0]} "
        f"keyframes")
  assert success.mean() >= 0.95, f"expert succeeded on {success.mean():.0%}: {success}"
  check_states(env, _all_states(trace), state, on_table=True)
  closest = check_expert_paths(env, trace)
  print(f"closest approach of the arms along the expert's paths: {closest:.4f} m")
  held = np.asarray(state.info["held"])
  if env.name == "push_box":
    np.testing.assert_array_equal(held, -1)                 # pushing, not grasping
  else:
    np.testing.assert_array_equal(held, env.task.bound.index.graspable_names.index(
        "ball" if env.name == "lift_ball" else "tray"))


def test_noop_never_succeeds_and_objects_rest(runner):
  env = runner.env
  state, trace, success = runner(NOOP, seed=2, num_steps=3)
  assert trace["after"].shape[0] == 3 and not success.any()
  check_states(env, _all_states(trace), state, on_table=True)
  # Nothing moves: the arms stay at home, the objects where they were placed (no rolling, sliding).
  arm = env.index.arm_qpos_adr.ravel()
  np.testing.assert_allclose(trace["after"][-1][:, arm], np.broadcast_to(np.tile(robot.HOME_Q, 2),
                             (BATCH, 14)), atol=0.02)
  m = env.mj_model
  for name in TASK_BODIES[env.name]:
    adr = env.task.bound.free_qpos(name)
    moved = np.linalg.norm(trace["after"][-1][:, adr:adr + 3] - trace["before"][0][:, adr:adr + 3], axis=-1)
    assert moved.max() < 0.003, f"{name} drifted {moved.max():.4f} m while nothing touched it"
  del m


def _random(runner, num_steps, seed):
  env = runner.env
  state, trace, success = runner(RANDOM, seed=seed, num_steps=num_steps)
  states = _all_states(trace)
  closest, where = closest_arm_approach(env, states)
  print(f"\n{env.name}: random {success.mean():.0%} of {success.size} in {num_steps} keyframes; closest "
        f"approach of the arms {closest:.4f} m")
  assert success.mean() < 0.05
  assert closest > -ARM_OVERLAP_TOL, f"the arms overlap by {-closest:.4f} m at {where}"
  # The arms, which the controller swings with no joint speed limit, launch objects (a free body still
  # at 40-45 (m|rad)/s at the end, 2026-12-13, CPU): not checked here. Driven into the table with the
  # full servo force, an arm's soft contacts with it give more than in the expert's keyframes.
  check_states(env, states, state, objects_calm=False, floor_tol=FLOOR_IMPACT_TOL,
               table_tol=RANDOM_TABLE_TOL)


def test_random_rarely_succeeds(runner):
  _random(runner, num_steps=6, seed=3)


# The 32-seeds-per-variation expert bar and whole-budget no-op / random episodes are measured by
# benchmarks/task_success.py (figures in benchmarks/RESULTS.md), not here.
