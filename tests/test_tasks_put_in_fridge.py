"""put_in_fridge (issue 9, bimanual part 2): success condition on hand-set states, the fridge's door
(shut at reset, covering the opening, staying where it is left), random placement, and scripted-expert
/ no-op / random-keyframe episodes with physical plausibility checks.

Structure and helpers as tests/test_tasks_part2.py: test_tasks_sync's episode runner (ONE jitted runner,
batch test_tasks_sync.BATCH = 4, policy picked by a traced index), its hand-set states, physical checks
(check_states with this task's bodies) and expert-path checks are imported, not copied. The fast tests
run the expert on 4 seeds, the no-op for 3 keyframes and the random policy for 6; the 32-seed bar is
measured by benchmarks/task_success.py.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

import envs
from envs import robot
from envs import scene as scene_lib
from envs.tasks.bimanual import put_in_fridge as fridge_lib
from test_tasks_sync import check_states as sync_check_states
from test_tasks_sync import (BATCH, FLOOR_IMPACT_TOL, _all_states, _hand_set, _info, _Runner,
                             check_expert_paths, closest_arm_approach)

NAME = "put_in_fridge"
TABLE = scene_lib.TABLE_HEIGHT
EXPERT, NOOP, RANDOM = 0, 1, 2
RESET_BATCH = 16
assert RESET_BATCH % BATCH == 0
ARM_OVERLAP_TOL = 0.03     # random keyframes may drive the stiff arms into each other's soft contacts
BODIES = ("bottle", "fridge_handle")   # free / moving task bodies checked by check_states
OPEN_ANGLE = 1.2           # the expert's door ends at least this open (rad)


@pytest.fixture(scope="module")
def runner():
  return _Runner(envs.load(NAME, render=False))


def check_states(env, qpos, final_state, **kwargs):
  return sync_check_states(env, qpos, final_state, bodies=BODIES, **kwargs)


def _placement(env, xy, yaw):
  adr = [env.task.bound.joint_qpos(f"fridge_{j}") for j in ("x", "y", "yaw")]
  return {adr[0]: xy[0], adr[1]: xy[1], adr[2]: yaw}


# -------------------------------------------------------------------------------------------------
# Static description.

def test_registered_with_reference_instruction():
  assert NAME in envs.ALL_BIMANUAL_TASKS
  assert envs.REGISTRY[NAME].kind == "bimanual"
  assert envs.instructions(NAME) == ("put the bottle into the fridge",)
  assert envs.REGISTRY[NAME].num_expert_steps <= min(10, envs.REGISTRY[NAME].episode_length)


def test_primitives_only(runner):
  types = set(runner.env.mj_model.geom_type.tolist())
  assert mujoco.mjtGeom.mjGEOM_CYLINDER not in types and mujoco.mjtGeom.mjGEOM_MESH not in types


def test_door_shut_covers_the_opening_and_stays_where_it_is_left(runner):
  """At reset the door is shut (hinge 0, the lower end of its range) and covers the whole opening;
  the hinge has no spring: opened by hand, the door stays open while nothing touches it."""
  env = runner.env
  m = env.mj_model
  jnt = m.joint("fridge_hinge")
  assert jnt.limited and jnt.range[0] == 0.0 and jnt.range[1] > 1.6
  assert m.jnt_stiffness[jnt.id] == 0.0
  d = mujoco.MjData(m)
  d.qpos[env.index.arm_qpos_adr.ravel()] = np.tile(robot.HOME_Q, 2)
  d.ctrl[env.index.arm_ctrl.ravel()] = np.tile(robot.HOME_Q, 2)
  for adr, v in _placement(env, (0.42, 0.0), 0.1).items():
    d.qpos[adr] = v
  mujoco.mj_forward(m, d)
  assert d.qpos[jnt.qposadr[0]] == 0.0
  # The door, in the fridge frame: in front of the opening, spanning its width and height.
  R = d.body("fridge").xmat.reshape(3, 3)
  door = d.geom("fridge_door_geom")
  centre = R.T @ (door.xpos - d.body("fridge").xpos)
  half = m.geom("fridge_door_geom").size
  assert -0.03 < centre[0] + half[0] <= 0.0, "the door's inner face is just in front of the opening"
  w, floor, top = fridge_lib.INNER_HALF_WIDTH, fridge_lib.FLOOR, fridge_lib.FLOOR + fridge_lib.INNER_HEIGHT
  assert centre[1] - half[1] <= -w and centre[1] + half[1] >= w, "across the opening's width"
  assert centre[2] - half[2] <= floor and centre[2] + half[2] >= top, "over the opening's height"
  d.qpos[jnt.qposadr[0]] = 1.0
  mujoco.mj_forward(m, d)
  for _ in range(400):   # 2 s
    mujoco.mj_step(m, d)
  assert abs(d.qpos[jnt.qposadr[0]] - 1.0) < 0.01, d.qpos[jnt.qposadr[0]]


# -------------------------------------------------------------------------------------------------
# Success condition on hand-set states.

def test_success_needs_the_bottle_inside_and_both_grippers_empty(runner):
  env = runner.env
  task, bound = env.task, env.task.bound
  bottle = bound.free_qpos("bottle")
  slot_bottle, slot_handle = bound.slot("bottle"), bound.slot("fridge_handle")
  front, yaw = np.array([0.42, 0.02]), 0.1
  c, s = np.cos(yaw), np.sin(yaw)
  rest = TABLE + fridge_lib.FLOOR - fridge_lib.BOTTLE_BOTTOM      # bottle centre on the fridge floor

  def ok(local, held=(-1, -1), z=None, hinge=1.5, tilt=0.0):
    xy = front + np.array([c * local[0] - s * local[1], s * local[0] + c * local[1]])
    quat = [np.cos(tilt / 2), np.sin(tilt / 2), 0.0, 0.0]
    edits = {**_placement(env, front, yaw), bound.joint_qpos("fridge_hinge"): hinge,
             bottle: [xy[0], xy[1], rest if z is None else z, *quat]}
    return bool(task.success(_hand_set(env, edits), _info(held)))

  w, depth = fridge_lib.INNER_HALF_WIDTH, fridge_lib.INNER_DEPTH
  assert ok((0.08, 0.0)), "standing on the fridge floor, nobody holds anything"
  assert ok((0.03, w - 0.04)) and ok((depth - 0.03, -w + 0.04)), "near the inner corners"
  assert ok((0.08, 0.0), tilt=1.5), "fallen over, inside"
  assert ok((0.08, 0.0), hinge=0.0), "inside with the door shut again"
  assert not ok((0.08, 0.0), held=(-1, slot_bottle)), "inside, still held by the left gripper"
  assert not ok((0.08, 0.0), held=(slot_handle, -1)), "inside, the right gripper still on the door"
  assert not ok((0.08, 0.0), held=(slot_handle, slot_bottle)), "inside, both hold"
  assert not ok((-0.06, 0.0)), "just in front of the opening (on the door's side)"
  assert not ok((-0.06, 0.0), z=rest - fridge_lib.FLOOR), "on the table in front of the fridge"
  assert not ok((0.08, 0.0), z=TABLE + fridge_lib.OUTER_HEIGHT + 0.07), "standing on the fridge's top"
  assert not ok((depth + 0.06, 0.0), z=TABLE + 0.07), "behind the fridge"
  assert not ok((0.08, w + 0.06), z=TABLE + 0.07), "beside the fridge"
  assert not ok((-0.2, 0.2), z=TABLE + 0.07), "where it starts"


def test_initial_states_never_succeed_and_are_random(runner):
  """Reset states: no success whatever `held` says, the fridge and the bottle placed differently per
  seed, the bottle standing on the table, the door shut."""
  env = runner.env
  states = [runner(NOOP, seed=5 + i, num_steps=0)[0] for i in range(RESET_BATCH // BATCH)]
  state = jax.tree.map(lambda *x: jnp.concatenate(x), *states)
  slots = range(-1, len(env.index.graspable_names))
  for held in [(a, b) for a in slots for b in slots]:
    info = {**state.info, "held": jnp.broadcast_to(jnp.asarray(held, jnp.int32), (RESET_BATCH, 2))}
    assert not np.asarray(jax.vmap(env.task.success)(state.data, info)).any(), held
  bound = env.task.bound
  pos = np.asarray(state.data.xpos[:, [bound.body(n) for n in ("bottle", "fridge")]])
  assert np.ptp(pos[:, :, 0], axis=0).min() > 0.02 and np.ptp(pos[:, :, 1], axis=0).min() > 0.02
  yaw = np.asarray(state.data.qpos[:, bound.joint_qpos("fridge_yaw")])
  assert np.ptp(yaw) > 0.1
  np.testing.assert_allclose(pos[:, 0, 2], TABLE - fridge_lib.BOTTLE_BOTTOM, atol=1e-6)
  np.testing.assert_array_equal(np.asarray(state.data.qpos[:, bound.joint_qpos("fridge_hinge")]), 0.0)


# -------------------------------------------------------------------------------------------------
# Episodes.

def test_expert(runner):
  env = runner.env
  state, trace, success = runner(EXPERT, seed=0, num_steps=env.task.num_expert_steps)
  print(f"\n{env.name}: expert {success.mean():.0%} of {success.size} in {trace['after'].shape[0]} keyframes")
  assert success.mean() >= 0.95, f"expert succeeded on {success.mean():.0%}: {success}"
  assert not np.asarray(state.metrics["physics_diverged"]).any()
  check_states(env, _all_states(trace), state, on_table=True)
  closest = check_expert_paths(env, trace)
  print(f"closest approach of the arms along the expert's paths: {closest:.4f} m")
  np.testing.assert_array_equal(np.asarray(state.info["held"]), -1)
  hinge = np.asarray(state.data.qpos[:, env.task.bound.joint_qpos("fridge_hinge")])
  assert (hinge > OPEN_ANGLE).all(), f"door angles at the end: {hinge}"


def test_noop_never_succeeds_and_objects_rest(runner):
  env = runner.env
  state, trace, success = runner(NOOP, seed=2, num_steps=3)
  assert trace["after"].shape[0] == 3 and not success.any()
  check_states(env, _all_states(trace), state, on_table=True)
  arm = env.index.arm_qpos_adr.ravel()
  np.testing.assert_allclose(trace["after"][-1][:, arm],
                             np.broadcast_to(np.tile(robot.HOME_Q, 2), (BATCH, 14)), atol=0.02)
  adr = env.task.bound.free_qpos("bottle")
  moved = np.linalg.norm(trace["after"][-1][:, adr:adr + 3] - trace["before"][0][:, adr:adr + 3], axis=-1)
  assert moved.max() < 0.003, f"the bottle drifted {moved.max():.4f} m while nothing touched it"
  hinge = trace["after"][-1][:, env.task.bound.joint_qpos("fridge_hinge")]
  np.testing.assert_allclose(hinge, 0.0, atol=1e-3)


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
  check_states(env, states, state, arms_in_table=False, objects_calm=False, floor_tol=FLOOR_IMPACT_TOL)
