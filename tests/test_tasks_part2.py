"""Bimanual tasks of part 2 (issue 9): pick_plate, pick_laptop (pick_plate's expert on a hinged
laptop), bimanual_sweep_to_dustpan (the unimanual sweep with a dustpan the other arm holds).
put_in_fridge and take_out_tray have their own modules (tests/test_tasks_put_in_fridge.py,
tests/test_tasks_take_out_tray.py). Success
conditions on hand-set states, random
placement, and scripted-expert / no-op / random-keyframe episodes with physical plausibility checks.

Structure and helpers as tests/test_tasks_sync.py (its episode runner, hand-set states and expert-path
checks are reused): one module-scoped env per task (render=False, the task's own scene defaults) and
ONE jitted episode runner with a fixed batch of test_tasks_sync.BATCH (4), the policy picked by a
traced index and the keyframe budget traced, so each task compiles once. The fast tests run the
expert on 4 seeds (its planned paths checked for arm-arm / arm-table clearance and reach), the no-op
for 3 keyframes (it holds still: later keyframes change nothing) and the random policy for 6. The
32-seed expert bar and whole-budget no-op / random episodes are measured by benchmarks/task_success.py
(figures in the commit that registered the task), not here.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

import envs
from anybimanual_jax import evaluation
from envs import robot
from envs import scene as scene_lib
from test_tasks_sync import check_states as sync_check_states
from test_tasks_sync import (BATCH, FLOOR_IMPACT_TOL, _all_states, _hand_set, _info,
                             _quat_z, _Runner, check_expert_paths, closest_arm_approach)

TABLE = scene_lib.TABLE_HEIGHT
EXPERT, NOOP, RANDOM = 0, 1, 2
RESET_BATCH = 16           # initial states: the placement spread needs more seeds than an episode batch
assert RESET_BATCH % BATCH == 0
ARM_OVERLAP_TOL = 0.03     # random keyframes may drive the stiff arms into each other's soft contacts
# Per task: the bodies checked for plausibility and placement, the instruction, and what each arm
# (right, left) holds at the end of the expert's episode (None: nothing).
_DIRT = tuple(f"dirt{i}" for i in range(5))
TASKS = {"pick_plate": {"bodies": ("plate",), "instruction": "pick up the plate",
                        "expert_holds": (None, "plate")},
         "pick_laptop": {"bodies": ("laptop",), "instruction": "pick up the notebook",
                         "expert_holds": (None, "laptop")},
         # The dustpan's origin is on the table (its walls stand on it): checked separately.
         "bimanual_sweep_to_dustpan": {"bodies": ("broom", *_DIRT), "instruction": "sweep the dust to the pan",
                                       "expert_holds": ("broom", "dustpan")}}
TILT_TASKS = ("pick_plate", "pick_laptop")   # one arm tilts the slab for the other (PickPlate's expert)
LID_SHUT_TOL = 0.03        # pick_laptop: the lid's hinge angle (rad) in the expert's keyframe states


@pytest.fixture(scope="module", params=sorted(TASKS))
def runner(request):
  return _Runner(envs.load(request.param, render=False))


def _env(runner, name):
  if runner.env.name != name:
    pytest.skip(f"{name} only")
  return runner.env


# -------------------------------------------------------------------------------------------------
# Physical plausibility (CPU MuJoCo on the same model): test_tasks_sync.check_states for this
# module's task bodies.

def check_states(env, qpos, final_state, **kwargs):
  return sync_check_states(env, qpos, final_state, bodies=TASKS[env.name]["bodies"], **kwargs)


# -------------------------------------------------------------------------------------------------
# Static description.

def test_registered_with_reference_instructions():
  for name, spec in TASKS.items():
    assert name in envs.ALL_BIMANUAL_TASKS
    assert envs.REGISTRY[name].kind == "bimanual"
    assert envs.instructions(name) == (spec["instruction"],)
    assert envs.REGISTRY[name].num_expert_steps <= envs.REGISTRY[name].episode_length
  # The paper's groups name the bimanual tasks (the unimanual sweep_to_dustpan has the short name).
  for group, members in evaluation.GROUPS.items():
    for name in members:
      assert name not in envs.REGISTRY or envs.REGISTRY[name].kind == "bimanual", (group, name)
  assert "bimanual_sweep_to_dustpan" in evaluation.GROUPS["Long"]


def test_primitives_only(runner):
  types = set(runner.env.mj_model.geom_type.tolist())
  assert mujoco.mjtGeom.mjGEOM_CYLINDER not in types and mujoco.mjtGeom.mjGEOM_MESH not in types


def test_pick_plate_asks_for_the_solver_iterations_it_needs():
  """The pressing hand's contact needs 8 Newton iterations (Task.scene_defaults); an explicit scene
  override still wins."""
  assert envs.load("pick_plate", render=False).config.scene.solver_iterations == 8
  env = envs.load("pick_plate", render=False, scene={"solver_iterations": 5})
  assert env.config.scene.solver_iterations == 5


# -------------------------------------------------------------------------------------------------
# Success conditions on hand-set states.

def test_pick_plate_success_needs_height_and_a_grasp(runner):
  env = _env(runner, "pick_plate")
  task, bound = env.task, env.task.bound
  plate, slot = bound.free_qpos("plate"), bound.slot("plate")
  h = task.config["lift_height"]

  def ok(z, held=(-1, -1), tilt=0.0):
    quat = [np.cos(tilt / 2), np.sin(tilt / 2), 0.0, 0.0]
    return bool(task.success(_hand_set(env, {plate: [0.25, 0.0, z, *quat]}), _info(held)))

  high, low = TABLE + h + 0.02, TABLE + h - 0.02
  assert ok(high, (-1, slot)), "lifted by the left arm"
  assert ok(high, (-1, slot), tilt=0.4), "lifted, tilted"
  assert ok(high, (slot, -1)), "lifted by the right arm"
  assert ok(high, (slot, slot)), "lifted by both"
  assert not ok(high, (-1, -1)), "up there, held by nobody (flung up, or falling)"
  assert not ok(TABLE + h + 0.3, (-1, -1)), "flung high, held by nobody"
  assert not ok(low, (-1, slot)), "held, not high enough"
  assert not ok(task.rest_height(), (slot, slot)), "resting on its foot"
  assert not ok(TABLE + 0.036, (-1, slot), tilt=0.33), "tilted on the table (the expert's grasp state)"


def test_pick_laptop_success_needs_height_and_a_grasp(runner):
  """As pick_plate's: the laptop's base lifted `lift_height` (REFERENCE: table + 0.25) and held; an
  open lid does not matter."""
  env = _env(runner, "pick_laptop")
  task, bound = env.task, env.task.bound
  laptop, slot = bound.free_qpos("laptop"), bound.slot("laptop")
  hinge = bound.joint_qpos("laptop_hinge")
  h = task.config["lift_height"]
  assert h == pytest.approx(0.25)

  def ok(z, held=(-1, -1), tilt=0.0, lid=0.0):
    quat = [np.cos(tilt / 2), np.sin(tilt / 2), 0.0, 0.0]
    state = _hand_set(env, {laptop: [0.25, 0.0, z, *quat], hinge: lid})
    return bool(task.success(state, _info(held)))

  high, low = TABLE + h + 0.02, TABLE + h - 0.02
  assert ok(high, (-1, slot)), "lifted by the left arm"
  assert ok(high, (-1, slot), tilt=0.35), "lifted, tilted"
  assert ok(high, (slot, -1)), "lifted by the right arm"
  assert ok(high, (-1, slot), lid=1.0), "lifted, lid open"
  assert not ok(high, (-1, -1)), "up there, held by nobody (flung up, or falling)"
  assert not ok(TABLE + h + 0.3, (-1, -1)), "flung high, held by nobody"
  assert not ok(low, (-1, slot)), "held, not high enough"
  assert not ok(TABLE + 0.2, (-1, slot)), "held at pick_plate's height"
  assert not ok(task.rest_height(), (slot, slot)), "resting on its riser"
  assert not ok(TABLE + 0.031, (-1, slot), tilt=0.3), "tilted on the table (the expert's grasp state)"


def test_sweep_success_needs_all_dirt_in_the_pan_on_the_table(runner):
  """All dirt inside the pan's volume (over its floor, below its back wall's top) and the pan down on
  the table: whoever holds what does not matter."""
  env = _env(runner, "bimanual_sweep_to_dustpan")
  task, bound = env.task, env.task.bound
  pan_adr = bound.free_qpos("dustpan")
  dirt_adr = [bound.free_qpos(n) for n in _DIRT]
  r = task.config["dirt_radius"]
  pan_xy, yaw = np.array([0.22, 0.06]), np.pi / 2 + 0.1       # mouth towards -y, turned a little
  c, s = np.cos(yaw), np.sin(yaw)
  rot = np.array([[c, -s], [s, c]])
  inside = [(0.03, -0.08), (0.03, 0.08), (-0.04, 0.0), (0.0, 0.04), (0.045, -0.03)]   # pan frame

  def ok(pan_z=TABLE, moved=None, held=(-1, -1)):
    edits = {pan_adr: [*pan_xy, pan_z, *_quat_z(yaw)]}
    for i, adr in enumerate(dirt_adr):
      xy, z = pan_xy + rot @ np.asarray(inside[i]), TABLE + r
      if moved is not None and moved[0] == i:
        xy, z = pan_xy + rot @ np.asarray(moved[1][:2]), moved[1][2]
      edits[adr] = [*xy, z, 1.0, 0.0, 0.0, 0.0]
    return bool(task.success(_hand_set(env, edits), _info(held)))

  broom, pan = bound.slot("broom"), bound.slot("dustpan")
  assert ok(), "all five in the pan"
  assert ok(held=(broom, pan)), "all in, the arms still holding broom and pan"
  assert ok(moved=(2, (-0.055, 0.1, TABLE + r))), "one just inside the mouth's corner"
  assert not ok(moved=(2, (-0.07, 0.0, TABLE + r))), "one just outside the mouth"
  assert not ok(moved=(4, (0.0, 0.125, TABLE + r))), "one beyond a side wall"
  assert ok(moved=(3, (0.0, 0.04, TABLE + 0.035))), "one piled up (on the broom's head) in the pan"
  assert not ok(moved=(0, (0.0, 0.0, TABLE + 0.05))), "one above the pan's walls (in the air)"
  assert not ok(pan_z=TABLE + 0.03, held=(broom, pan)), "the pan held up over the dirt"


def test_sweep_pan_starts_away_from_the_dirt(runner):
  """The dustpan starts on the left arm's side, outside the reach of a sweep from where the dirt lies:
  the left arm must bring it (its target, drawn at reset, lies beyond the cluster along +y)."""
  env = _env(runner, "bimanual_sweep_to_dustpan")
  state = runner(NOOP, seed=11, num_steps=0)[0]
  bound = env.task.bound
  pan = np.asarray(state.data.xpos[:, bound.body("dustpan")])
  dirt = np.asarray(state.data.xpos[:, [bound.body(n) for n in _DIRT]])
  target = np.asarray(state.info["task"]["pan_xy"])
  assert (np.linalg.norm(pan[:, :2] - target, axis=-1) > 0.15).all()
  assert (pan[:, 1] > dirt[..., 1].max(axis=1)).all() and (target[:, 1] > dirt[..., 1].max(axis=1)).all()
  assert not np.asarray(jax.vmap(env.task.dirt_in_pan)(state.data)).any()


def test_pick_laptop_lid_rests_closed_on_the_base():
  """The closed lid lies on the base (no gap, no overlap), its hinge at the closed end of its range,
  and the laptop rests on its riser on the table."""
  env = envs.load("pick_laptop", render=False)
  m = env.mj_model
  d = mujoco.MjData(m)
  d.qpos[env.index.arm_qpos_adr.ravel()] = np.tile(robot.HOME_Q, 2)
  mujoco.mj_forward(m, d)
  jnt = m.joint("laptop_hinge")
  assert jnt.limited and jnt.range[0] == 0.0 and jnt.range[1] > 1.0
  assert d.qpos[jnt.qposadr[0]] == 0.0
  base, lid, foot = (d.geom(n) for n in ("laptop_base", "laptop_lid", "laptop_foot"))
  half = lambda g: m.geom(g.id).size
  np.testing.assert_allclose(lid.xpos[2] - half(lid)[2], base.xpos[2] + half(base)[2], atol=1e-6)
  np.testing.assert_allclose(lid.xpos[:2], base.xpos[:2], atol=1e-6)
  np.testing.assert_allclose(foot.xpos[2] - half(foot)[2], TABLE, atol=1e-6)
  hx, hy, hz = env.task.slab_half_size()
  np.testing.assert_allclose(lid.xpos[2] + half(lid)[2] - (base.xpos[2] - half(base)[2]), 2 * hz, atol=1e-6)
  np.testing.assert_allclose(d.body("laptop").xpos[2], env.task.rest_height(), atol=1e-6)


def test_needs_the_tilt(runner):
  """The left arm's pinch on the slab (plate, laptop) as it rests (untilted) would put its open lower
  finger below the table top: the other arm's tilt is what makes the grasp possible."""
  env = runner.env
  if env.name not in TILT_TASKS:
    pytest.skip("no tilt in this task")
  task = env.task
  m = env.mj_model
  d = mujoco.MjData(m)
  d.qpos[env.index.arm_qpos_adr.ravel()] = np.tile(robot.HOME_Q, 2)
  d.qpos[env.index.finger_qpos_adr.ravel()] = robot.FINGER_MAX      # open, as the expert comes in
  adr = task.bound.free_qpos(task.slab_body)
  d.qpos[adr:adr + 7] = [0.23, 0.0, task.rest_height(), *_quat_z(0.0)]
  mujoco.mj_forward(m, d)
  pos, rot = task.grasp_pose(mjx.put_data(m, d))
  q, pos_err, rot_err = robot.solve_ik(pos, robot.mat_to_quat(rot), jnp.asarray(robot.HOME_Q, jnp.float32),
                                       jnp.asarray(env.index.base_pos[1], jnp.float32),
                                       jnp.asarray(env.index.base_rot[1], jnp.float32))
  assert float(pos_err) < 0.005 and float(rot_err) < 0.05
  d.qpos[env.index.arm_qpos_adr[1]] = np.asarray(q)
  mujoco.mj_kinematics(m, d)
  table = m.geom("table").id
  fromto = np.zeros(6)
  lowest = min(mujoco.mj_geomDistance(m, d, m.geom(g).id, table, 0.05, fromto)
               for g in robot.arm_geoms("left").end_effector)
  assert lowest < -0.003, f"the untilted grasp clears the table by {lowest:.4f} m"


def test_initial_states_never_succeed_and_are_random(runner):
  """Reset states: no success whatever `held` says, placed differently per seed, resting on the
  table."""
  env = runner.env
  # RESET_BATCH reset states from the compiled runner (no keyframe run), BATCH per seed.
  states = [runner(NOOP, seed=5 + i, num_steps=0)[0] for i in range(RESET_BATCH // BATCH)]
  state = jax.tree.map(lambda *x: jnp.concatenate(x), *states)
  slots = range(-1, len(env.index.graspable_names))
  for held in [(a, b) for a in slots for b in slots]:
    info = {**state.info, "held": jnp.broadcast_to(jnp.asarray(held, jnp.int32), (RESET_BATCH, 2))}
    assert not np.asarray(jax.vmap(env.task.success)(state.data, info)).any(), held
  bodies = [env.task.bound.body(n) for n in TASKS[env.name]["bodies"]]
  pos = np.asarray(state.data.xpos[:, bodies])
  assert np.ptp(pos[:, :, 0], axis=0).min() > 0.02 and np.ptp(pos[:, :, 1], axis=0).min() > 0.02
  assert (pos[:, :, 2] > TABLE).all() and (pos[:, :, 2] < TABLE + 0.1).all()


# -------------------------------------------------------------------------------------------------
# Episodes.

def test_expert(runner):
  env = runner.env
  state, trace, success = runner(EXPERT, seed=0, num_steps=env.task.num_expert_steps)
  print(f"\n{env.name}: expert {success.mean():.0%} of {success.size}")
  assert success.mean() >= 0.95, f"expert succeeded on {success.mean():.0%}: {success}"
  assert not np.asarray(state.metrics["physics_diverged"]).any()
  check_states(env, _all_states(trace), state, on_table=True)
  closest = check_expert_paths(env, trace)
  print(f"closest approach of the arms along the expert's paths: {closest:.4f} m")
  held = np.asarray(state.info["held"])
  for arm, body in enumerate(TASKS[env.name]["expert_holds"]):   # pick: the right arm only tilted it
    np.testing.assert_array_equal(held[:, arm], -1 if body is None else env.task.bound.slot(body))
  if env.name == "pick_laptop":                       # the lid stays shut all along
    lid = np.abs(_all_states(trace)[:, env.task.bound.joint_qpos("laptop_hinge")])
    assert lid.max() < LID_SHUT_TOL, f"the lid opened by {lid.max():.3f} rad"
  if env.name == "bimanual_sweep_to_dustpan":         # the pan stands where the left arm set it down
    pan = np.asarray(state.data.xpos[:, env.task.bound.body("dustpan")])
    np.testing.assert_allclose(pan[:, :2], np.asarray(state.info["task"]["pan_xy"]), atol=0.01)
    assert (np.abs(pan[:, 2] - TABLE) < 0.005).all(), pan[:, 2]


def test_noop_never_succeeds_and_objects_rest(runner):
  env = runner.env
  state, trace, success = runner(NOOP, seed=2, num_steps=3)
  assert trace["after"].shape[0] == 3 and not success.any()
  check_states(env, _all_states(trace), state, on_table=True)
  arm = env.index.arm_qpos_adr.ravel()
  np.testing.assert_allclose(trace["after"][-1][:, arm],
                             np.broadcast_to(np.tile(robot.HOME_Q, 2), (BATCH, 14)), atol=0.02)
  spec = TASKS[env.name]
  for name in spec.get("free_bodies", spec["bodies"]):
    adr = env.task.bound.free_qpos(name)
    moved = np.linalg.norm(trace["after"][-1][:, adr:adr + 3] - trace["before"][0][:, adr:adr + 3], axis=-1)
    assert moved.max() < 0.003, f"{name} drifted {moved.max():.4f} m while nothing touched it"


def test_random_rarely_succeeds(runner):
  env = runner.env
  num_steps = 6
  state, trace, success = runner(RANDOM, seed=3, num_steps=num_steps)
  states = _all_states(trace)
  closest, where = closest_arm_approach(env, states)
  print(f"\n{env.name}: random {success.mean():.0%} of {success.size} in {num_steps} keyframes; closest "
        f"approach of the arms {closest:.4f} m")
  assert success.mean() < 0.05
  assert closest > -ARM_OVERLAP_TOL, f"the arms overlap by {-closest:.4f} m at {where}"
  # As test_tasks_sync: random keyframes may push forearms / wrists into the table (the arm links have
  # no contact with it) and launch objects with the unlimited-speed arm swings; not checked here.
  check_states(env, states, state, arms_in_table=False, objects_calm=False, floor_tol=FLOOR_IMPACT_TOL)
