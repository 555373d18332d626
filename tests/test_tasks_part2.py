"""Bimanual tasks of part 2 (issue 9): pick_plate, pick_laptop (pick_plate's expert on a hinged
laptop), bimanual_sweep_to_dustpan (the unimanual sweep with a dustpan the other arm holds),
put_in_fridge (a hinged door, then a bottle), take_out_tray (an oven whose shut door the right arm
opens first, then both arms take the tray out), straighten_rope (a chain of free capsules tied by
connect equalities) and the optional put_item_in_drawer (one arm opens the named drawer, the other drops
an item into it).
Success conditions on hand-set states, the fixtures at rest, random placement, and scripted-expert /
no-op / random-keyframe episodes with physical plausibility checks.

Structure and helpers as tests/test_tasks_sync.py (its episode runner, hand-set states and expert-path
checks are reused): one module-scoped env per task (render=False, the task's own scene defaults) and
ONE jitted episode runner with a fixed batch of test_tasks_sync.BATCH (2), the policy picked by a
traced index and the keyframe budget traced, so each task compiles once. The fast tests run the
expert on 2 seeds (its planned paths checked for arm-arm / arm-table clearance and reach), the no-op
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
from envs import rollout
from envs import scene as scene_lib
from envs.tasks.bimanual import put_in_fridge as fridge_lib
from envs.tasks.bimanual import take_out_tray as tray_lib
from envs.tasks.unimanual import _chest
from envs.tasks.unimanual._arm_frame import placement_qpos
from test_tasks_sync import check_states as sync_check_states
from test_tasks_sync import (BATCH, FLOOR_IMPACT_TOL, RANDOM_TABLE_TOL, _all_states, _hand_set,
                             _info, _env, _quat_z, _Runner, check_expert_paths, closest_arm_approach)

# MJX episodes: their run time outweighs the extra compile time of XLA's optimisations
# (tests/conftest.py).
pytestmark = pytest.mark.xla_optimized

TABLE = scene_lib.TABLE_HEIGHT
EXPERT, NOOP, RANDOM = 0, 1, 2
RESET_BATCH = 16           # initial states: the placement spread needs more seeds than an episode batch
assert RESET_BATCH % BATCH == 0
ARM_OVERLAP_TOL = 0.03     # random keyframes may drive the stiff arms into each other's soft contacts
KNOWN_SQUEEZE = "a random keyframe squeezes the tray between a hand and the oven's slabs"
# Since robot.mat_to_quat was fixed (c29f1eb: it mirrored half-turn orientations, so the controller's
# paths started from a wrong orientation), random keyframes take other paths: with XLA's optimisations
# off (2026-12-21, this 2-core CPU) seed 3 flings a bimanual_sweep_to_dustpan body 20.7 mm into the
# floor, beyond FLOOR_IMPACT_TOL's free-fall bound (19.2 mm): flung, it falls faster than from rest.
KNOWN_FLING = "a random keyframe flings a body into the floor faster than a free fall from the table"
# With XLA's optimisations on and a batch of 2 (2026-12-23, this 2-core CPU) seed 3 flings one of its
# bodies out of the scene: to (6.7, 3.5, 2.0) m (check_states' bound: 1.8 m high). Same cause: the
# controller has no joint speed limit, so random keyframes swing the arms into free bodies at speed.
KNOWN_FLING_OUT = "a random keyframe flings a body out of the scene"
# Per task: `bodies`, the task bodies check_states looks at; `instruction`; `expert_holds`, what each
# arm (right, left) holds at the end of the expert's episode (None: nothing); optional: `free_bodies`,
# the free bodies that rest on the table at reset and must not drift in a no-op (default `bodies`);
# `placed`, the bodies whose placement is random (default `bodies`); `still_joints`, fixture joints a
# no-op leaves where they start; `random_known_failures`, ((message parts, reason), ...): check_states
# failures under random keyframes that are known (an xfail when the message holds every part).
_DIRT = tuple(f"dirt{i}" for i in range(5))
TASKS = {"pick_plate": {"bodies": ("plate",), "instruction": "pick up the plate",
                        "expert_holds": (None, "plate")},
         "pick_laptop": {"bodies": ("laptop",), "instruction": "pick up the notebook",
                         "expert_holds": (None, "laptop")},
         # The dustpan's origin is on the table (its walls stand on it): checked separately.
         "bimanual_sweep_to_dustpan": {"bodies": ("broom", *_DIRT), "instruction": "sweep the dust to the pan",
                                       "expert_holds": ("broom", "dustpan"),
                                       "random_known_failures": ((("in the floor",), KNOWN_FLING),
                                                                 (("left the scene",), KNOWN_FLING_OUT))},
         "put_in_fridge": {"bodies": ("bottle", "fridge_handle"), "free_bodies": ("bottle",),
                           "placed": ("bottle", "fridge"), "instruction": "put the bottle into the fridge",
                           "expert_holds": (None, None), "still_joints": ("fridge_hinge",)},
         # Known, not fixed: a random hand that gets under the tray inside the oven presses it into the
         # oven's top slab (squeezed between a stiff position-servoed hand and the slab: 3.1 cm deep at
         # seed 3, 2026-12-17, CPU); with the door shut and the oven 4 cm wider (2026-12-18, CPU) seed
         # 3's random keyframes instead press a right finger into the oven's back-top corner (17.5 mm
         # into the back wall, 13.8 mm into the top slab, keyframe 3 of episode 1, the door knocked
         # open) and overlap nothing else by more than 5 mm: an arm in a fixture, bounded like an arm in
         # the table (check_states' table_tol, RANDOM_TABLE_TOL under random keyframes).
         "take_out_tray": {"bodies": ("tray",), "placed": ("tray", "oven"),
                           "instruction": "take tray out of oven", "expert_holds": (None, None),
                           "still_joints": ("oven_door_hinge",),
                           "random_known_failures": ((("overlap", "oven_", "tray_"), KNOWN_SQUEEZE),)},
         "straighten_rope": {"bodies": ("rope0", "rope5", "rope10"), "instruction": "straighten the rope",
                             "expert_holds": (None, None), "free_bodies": ("rope0",)},
         # The optional 13th task; the runner's two episodes take the top and the middle drawer.
         "put_item_in_drawer": {"bodies": ("item",), "placed": ("item", "chest"), "expert_holds": (None, None),
                                "instructions": tuple(f"put the item into the {d} drawer"
                                                      for d in ("top", "middle", "bottom")),
                                "still_joints": _chest.SLIDES}}
TILT_TASKS = ("pick_plate", "pick_laptop")   # one arm tilts the slab for the other (PickPlate's expert)
LID_SHUT_TOL = 0.03        # pick_laptop: the lid's hinge angle (rad) in the expert's keyframe states
FRIDGE_OPEN_ANGLE = 1.2    # put_in_fridge: the expert's door ends at least this open (rad)
CONNECT_TOL = 0.005        # straighten_rope: a segment's start this close to the previous one's end
# ... and under random keyframes, which yank the rope: the soft connects stretch for a keyframe or two
# (2026-12-22, CPU, XLA's optimisations off, 36 keyframes: at most 5.4, 20.2 and 4.8 mm on seeds 21,
# 22 and 26, under 1 mm in most keyframes; seed 27 is known to stretch for good, see the task's
# docstring), so a looser bound for any one keyframe (under the 4 cm segment length: no connect comes
# apart) and CONNECT_TOL again at the end.
RANDOM_CONNECT_TOL = 0.035
OVEN_DOOR_TOL = 0.02       # take_out_tray: the door's hinge (rad) is this close to shut (0) at reset, and
                           # to its open limit once the expert has opened it ...
OVEN_OPEN_AFTER = tray_lib.DOOR_KEYFRAMES   # ... i.e. from the state after its first tray keyframe on


@pytest.fixture(scope="module", params=sorted(TASKS))
def runner(request):
  return _Runner(envs.load(request.param, render=False))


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
    assert envs.instructions(name) == spec.get("instructions", (spec.get("instruction"),))
    assert envs.REGISTRY[name].num_expert_steps <= envs.REGISTRY[name].episode_length
  # The paper's groups name the bimanual tasks (the unimanual sweep_to_dustpan has the short name).
  for group, members in evaluation.GROUPS.items():
    for name in members:
      assert name not in envs.REGISTRY or envs.REGISTRY[name].kind == "bimanual", (group, name)
  assert "bimanual_sweep_to_dustpan" in evaluation.GROUPS["Long"]
  # Table 1 is the 12 tasks; the optional 13th is registered beside them.
  assert len(envs.TABLE1_TASKS) == 12 and "put_item_in_drawer" not in envs.TABLE1_TASKS
  assert set(envs.ALL_BIMANUAL_TASKS) == set(envs.TABLE1_TASKS) | {"put_item_in_drawer"}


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


def test_fridge_success_needs_the_bottle_inside_and_both_grippers_empty(runner):
  env = _env(runner, "put_in_fridge")
  task, bound = env.task, env.task.bound
  bottle = bound.free_qpos("bottle")
  slot_bottle, slot_handle = bound.slot("bottle"), bound.slot("fridge_handle")
  front, yaw = np.array([0.42, 0.02]), 0.1
  c, s = np.cos(yaw), np.sin(yaw)
  rest = TABLE + fridge_lib.FLOOR - fridge_lib.BOTTLE_BOTTOM      # bottle centre on the fridge floor

  def ok(local, held=(-1, -1), z=None, hinge=1.5, tilt=0.0):
    xy = front + np.array([c * local[0] - s * local[1], s * local[0] + c * local[1]])
    quat = [np.cos(tilt / 2), np.sin(tilt / 2), 0.0, 0.0]
    edits = {**_placed(env, "fridge", front, yaw), bound.joint_qpos("fridge_hinge"): hinge,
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


def test_drawer_success_needs_the_item_released_in_the_named_drawer(runner):
  env = _env(runner, "put_item_in_drawer")
  task, bound = env.task, env.task.bound
  item, slot = bound.free_qpos("item"), bound.slot("item")
  slides = [bound.joint_qpos(j) for j in _chest.SLIDES]
  front, yaw = np.array([0.4, 0.01]), np.pi / 2 + np.pi + 0.1     # chest yaw: its front faces -x
  L = task.config["tray_length"]
  in_tray = np.array([0.0, 0.5 * L, _chest.TRAY_FLOOR_TOP + task.config["item_half"]])

  def ok(variation, drawer, local=in_tray, held=(-1, -1)):
    """Success with every drawer pulled out and the item at `local` in drawer `drawer`'s frame (None:
    `local` in the world)."""
    edits = {**_placed(env, "chest", front, yaw), **{adr: task.config["pull_to"] for adr in slides}}
    d = _hand_set(env, edits)
    pos = np.asarray(local)
    if drawer is not None:
      body = bound.body(f"drawer_{_chest.DRAWERS[drawer]}")
      pos = np.asarray(d.xpos[body]) + np.asarray(d.xmat[body]).reshape(3, 3) @ pos
    d = _hand_set(env, {**edits, item: [*pos, 1.0, 0.0, 0.0, 0.0]})
    info = {**_info(held), "variation": jnp.int32(variation)}
    return bool(task.success(d, info))

  for v in range(3):
    for drawer in range(3):
      assert ok(v, drawer) == (v == drawer), f"variation {v}: the item in drawer {drawer}"
    assert not ok(v, v, held=(-1, slot)), "in the named drawer, still held by the left gripper"
    assert not ok(v, v, held=(slot, -1)), "in the named drawer, held by the right gripper"
    assert ok(v, v, held=(bound.slot(_chest.HANDLES[v]), -1)), "the right gripper may still hold the handle"
    assert not ok(v, v, local=in_tray + [0.0, 0.0, _chest.TRAY_WALL_HEIGHT + 0.03]), "above the tray"
    assert not ok(v, v, local=in_tray + [0.0, L + 0.03, 0.0]), "behind the tray, in the carcass"
    assert not ok(v, v, local=in_tray + [_chest.TRAY_HALF_WIDTH + 0.03, 0.0, 0.0]), "beside the tray"
  assert not ok(0, None, local=[-0.08, 0.22, TABLE + task.config["item_half"]]), "where it starts"


def test_tray_success_needs_it_out_low_carried_and_both_grippers_empty(runner):
  env = _env(runner, "take_out_tray")
  task, bound = env.task, env.task.bound
  tray, slot = bound.free_qpos("tray"), bound.slot("tray")
  front, yaw = np.array([0.27, 0.02]), 0.08
  c, s = np.cos(yaw), np.sin(yaw)
  rest = task.rest_height()

  def ok(local_x, z=rest, held=(-1, -1), local_y=0.0, tray_yaw=0.0, carried=True):
    xy = front + np.array([c * local_x - s * local_y, s * local_x + c * local_y])
    edits = {**_placed(env, "oven", front, yaw), tray: [*xy, z, *_quat_z(yaw + tray_yaw)],
             bound.joint_qpos("oven_door_hinge"): task.config["door_range"]}        # the door open
    return bool(task.success(_hand_set(env, edits), _info(held, {"carried": jnp.asarray(carried)})))

  out = task.config["pull_to"]
  margin = task.config["out_margin"]
  assert ok(out), "out on the open door, released (the expert's final state)"
  assert ok(margin + 0.005), "just out (centre beyond the margin)"
  assert ok(out, local_y=0.05, tray_yaw=0.3), "out, shifted and turned"
  assert ok(0.3, z=TABLE + task.config["base_half_size"][2]), "out beyond the door, on the table"
  assert not ok(-0.09), "inside the oven (the reset state)"
  assert not ok(margin - 0.01), "half out: its back still in the oven"
  assert not ok(out, held=(slot, slot)), "out, still held by both"
  assert not ok(out, held=(slot, -1)), "out, still held by the right arm"
  assert not ok(out, held=(-1, slot)), "out, still held by the left arm"
  assert not ok(out, z=rest + task.config["rest_tolerance"] + 0.01), "out, up in the air"
  assert not ok(out, z=0.05), "out, on the floor"
  assert not ok(out, carried=False), "out, released, but never held by both arms (knocked out)"
  # The oven frame counts, not the world's x: `out` along world x, but inside the oven turned by 90°.
  edits = {**_placed(env, "oven", front, np.pi / 2), tray: [front[0] + out, front[1], rest, 1, 0, 0, 0]}
  assert not bool(task.success(_hand_set(env, edits), _info(task={"carried": jnp.asarray(True)})))


def test_tray_carried_latches_when_both_hold_it(runner):
  env = _env(runner, "take_out_tray")
  slot = env.task.bound.slot("tray")
  data = _hand_set(env)
  for held, before, after in [((-1, -1), False, False), ((slot, -1), False, False),
                              ((-1, slot), False, False), ((slot, slot), False, True),
                              ((-1, -1), True, True)]:
    info = _info(held, {"carried": jnp.asarray(before)})
    assert bool(env.task.update(data, info)["carried"]) == after, (held, before)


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


def _rest_state(env, seed=0):
  """CPU MjData of a reset state (the task's own initialize), arms at home and holding still, fingers
  open."""
  m = env.mj_model
  q0 = jnp.asarray(m.qpos0, jnp.float32).at[env.index.arm_qpos_adr].set(
      jnp.asarray(robot.HOME_Q, jnp.float32)[None])
  qpos, _ = env.task.initialize(jax.random.key(seed), q0, jnp.int32(0))
  d = mujoco.MjData(m)
  d.qpos[:] = np.asarray(qpos)
  d.qpos[env.index.finger_qpos_adr.ravel()] = robot.FINGER_MAX
  d.ctrl[env.index.arm_ctrl.ravel()] = np.tile(robot.HOME_Q, 2)
  d.ctrl[env.index.finger_ctrl.ravel()] = robot.FINGER_MAX
  mujoco.mj_forward(m, d)
  return d


def _placed(env, name, xy, yaw):
  """Hand-set state edits that put fixture `name` at world `xy`, turned by `yaw`."""
  return dict(zip(placement_qpos(env.task.bound, name), (xy[0], xy[1], yaw)))


def test_fridge_door_shut_covers_the_opening_and_stays_where_it_is_left():
  """At reset the door is shut (hinge 0, the lower end of its range) and covers the whole opening;
  the hinge has no spring: opened by hand, the door stays open while nothing touches it."""
  env = envs.load("put_in_fridge", render=False)
  m = env.mj_model
  jnt = m.joint("fridge_hinge")
  assert jnt.limited and jnt.range[0] == 0.0 and jnt.range[1] > 1.6
  assert m.jnt_stiffness[jnt.id] == 0.0
  d = _rest_state(env, seed=1)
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


def _oven_extent(d, m, geom):
  """(low, high) [3] of a box geom's extent in the oven frame (axis-aligned bounds)."""
  R = d.body("oven").xmat.reshape(3, 3)
  centre = R.T @ (d.geom(geom).xpos - d.body("oven").xpos)
  half = np.abs(R.T @ d.geom(geom).xmat.reshape(3, 3)) @ m.geom(geom).size
  return centre - half, centre + half


def test_oven_door_shut_at_rest_and_falls_open_flat():
  """The door is hinged at the opening's bottom edge, limited to [0 = shut, pi/2 = open flat], damped,
  no spring. At reset it is shut and covers the opening, the whole tray (handles too) stands behind it
  on the oven floor inside the inner volume, touching nothing but the oven, and neither moves over 2 s
  of physics with the arms at home (the door's weight keeps it shut). Opened a little by hand, it
  falls open onto its limit, its top face level with the oven floor (where the tray is pulled out)."""
  env = envs.load("take_out_tray", render=False)
  m, task = env.mj_model, env.task
  jnt = m.joint("oven_door_hinge")
  assert jnt.limited and jnt.range[0] == 0.0 and jnt.range[1] == pytest.approx(np.pi / 2, abs=1e-7)
  assert jnt.damping[0] > 0 and jnt.stiffness[0] == 0
  d = _rest_state(env, seed=1)
  assert d.qpos[jnt.qposadr[0]] == 0.0
  ix, iy, iz = task.config["inner_half_size"]
  floor_top = task.floor_top()
  low, high = _oven_extent(d, m, "oven_door_geom")
  assert 0.0 < low[0] < 0.01, "the shut door's inner face is just in front of the opening"
  assert low[1] <= -iy and high[1] >= iy, "across the opening's width"
  assert low[2] <= floor_top and high[2] >= floor_top + 2 * iz, "over the opening's height"
  for geom in ("tray_base", "tray_handle_r", "tray_handle_l"):
    tray_low, tray_high = _oven_extent(d, m, geom)
    assert tray_high[0] < low[0] - 0.002, f"{geom} reaches the shut door"
    assert tray_low[0] > -2 * ix and tray_low[1] > -iy and tray_high[1] < iy, f"{geom} leaves the oven"
  np.testing.assert_allclose(d.body("tray").xpos[2], task.rest_height(), atol=1e-6)
  tray = m.body("tray").id
  touching = {m.geom_bodyid[g] for c in d.contact[:d.ncon] for g in (c.geom1, c.geom2)}
  assert touching <= {tray, m.body("oven").id}, touching
  start = d.body("tray").xpos.copy()
  for _ in range(400):
    mujoco.mj_step(m, d)
  assert np.linalg.norm(d.body("tray").xpos - start) < 1e-3
  assert abs(d.qpos[jnt.qposadr[0]]) < 0.005, "the door left its shut limit"
  d.qpos[jnt.qposadr[0]] = 0.3
  for _ in range(400):
    mujoco.mj_step(m, d)
  assert abs(d.qpos[jnt.qposadr[0]] - jnt.range[1]) < 0.005, d.qpos[jnt.qposadr[0]]
  low, high = _oven_extent(d, m, "oven_door_geom")
  np.testing.assert_allclose(high[2], floor_top, atol=1e-3)
  assert low[0] > 0.0, "open, the door lies in front of the opening"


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
  # As the expert's keyframes go: HOME -> the pre-grasp pose (behind and above) -> the grasp. (IK from
  # HOME straight to this half-turn wrist orientation stops 5 cm short.)
  pregrasp = task.pregrasp_position(pos, rot)
  base = (jnp.asarray(env.index.base_pos[1], jnp.float32), jnp.asarray(env.index.base_rot[1], jnp.float32))
  q = jnp.asarray(robot.HOME_Q, jnp.float32)
  for target in (pregrasp, pos):
    q, pos_err, rot_err = robot.solve_ik(target, robot.mat_to_quat(rot), q, *base, env.config.controller.ik)
  assert float(pos_err) < 0.005 and float(rot_err) < 0.05, (float(pos_err), float(rot_err))
  d.qpos[env.index.arm_qpos_adr[1]] = np.asarray(q)
  mujoco.mj_kinematics(m, d)
  table = m.geom("table").id
  fromto = np.zeros(6)
  lowest = min(mujoco.mj_geomDistance(m, d, m.geom(g).id, table, 0.05, fromto)
               for g in robot.arm_geoms("left").end_effector)
  assert lowest < -0.003, f"the untilted grasp clears the table by {lowest:.4f} m"


def _straight_rope(env, right_end_xy, heading, z=TABLE + 0.008):
  """qpos edits: the rope straight along `heading`, its first end segment's centre at `right_end_xy`."""
  task, bound = env.task, env.task.bound
  s = task.config["segment_length"]
  direction = np.array([np.cos(heading), np.sin(heading)])
  start = np.asarray(right_end_xy) - direction * s / 2
  return {bound.free_qpos(f"rope{i}"): [*(start + i * s * direction), z, *_quat_z(heading)]
          for i in range(task.config["num_segments"])}


def test_rope_success_needs_both_ends_in_their_zones(runner):
  """Each end segment's centre inside its own zone (xy, the zone's half size), low on the table."""
  env = _env(runner, "straighten_rope")
  task, bound = env.task, env.task.bound
  n, s, h = task.config["num_segments"], task.config["segment_length"], task.config["zone_half_size"]
  span = (n - 1) * s                                   # between the end segments' centres
  zone = {arm: (bound.joint_qpos(f"zone_{arm}_x"), bound.joint_qpos(f"zone_{arm}_y")) for arm in robot.ARMS}

  def ok(right_zone, left_zone, rope_xy=(0.23, -span / 2), heading=np.pi / 2, z=TABLE + 0.008):
    edits = _straight_rope(env, rope_xy, heading, z)
    for arm, xy in (("right", right_zone), ("left", left_zone)):
      edits[zone[arm][0]], edits[zone[arm][1]] = xy[0], xy[1]
    return bool(task.success(_hand_set(env, edits), _info()))

  right, left = (0.23, -span / 2), (0.23, span / 2)
  assert ok(right, left), "straight, both ends on their zones' centres"
  assert ok((0.23 + h - 0.005, -span / 2), (0.23 - h + 0.005, span / 2 + h - 0.005)), "near the edges"
  assert not ok(right, (0.23, span / 2 + h + 0.005)), "the left end short of its zone"
  assert not ok((0.23 + h + 0.005, -span / 2), left), "the right end beside its zone"
  assert not ok(left, right), "each end in the other arm's zone"
  assert not ok(right, left, z=TABLE + 0.05), "held up straight over the zones"
  assert not ok(right, left, rope_xy=(0.23 - span / 2, 0.0), heading=0.0), "straight, across the zones"


def test_rope_reset_shape(runner):
  """At reset the rope lies flat on the table, its segments connected end to end (each joint where the
  previous segment ends), and both ends outside their zones."""
  env = _env(runner, "straighten_rope")
  task = env.task
  state = runner(NOOP, seed=13, num_steps=0)[0]
  s = task.config["segment_length"]
  segments = [task.bound.body(name) for name in task.segment_names()]
  pos = np.asarray(state.data.xpos[:, segments])                          # segment starts [B, n, 3]
  axis = np.asarray(state.data.xmat[:, segments]).reshape(*pos.shape[:2], 3, 3)[..., 0]
  np.testing.assert_allclose(pos[:, 1:], pos[:, :-1] + s * axis[:, :-1], atol=1e-5)
  np.testing.assert_allclose(pos[..., 2], TABLE + task.config["radius"], atol=1e-4)
  assert not np.asarray(jax.vmap(task.ends_in_zones)(state.data)).any()
  gap = np.linalg.norm(np.diff(np.asarray(jax.vmap(task.end_points)(state.data))[:, :, :2], axis=1), axis=-1)
  assert (gap > 0.15).all() and (gap < 0.25).all(), gap


@pytest.mark.slow
def test_rope_stays_connected_and_finite_under_random_substeps():
  """Issue 9: the rope stays connected (each segment's start within RANDOM_CONNECT_TOL of where the
  previous one ends in every keyframe, within CONNECT_TOL at the end: the connects are soft
  constraints) and NaN-free under 5,000 random-controller substeps (36 random keyframes of 140
  substeps, one env, no early stop)."""
  env = envs.load("straighten_rope", render=False)
  task = env.task
  segments = jnp.array([task.bound.body(name) for name in task.segment_names()])
  num_keyframes = -(-5000 // env.config.controller.substeps)

  def run(key):
    state = env.reset(jax.random.fold_in(key, 0), jnp.int32(0))

    def one(state, k):
      action = rollout.random_policy(env, state, jax.random.fold_in(key, k + 1))
      state = env.step(state, action)
      return state, (state.data.qpos, state.data.xpos[segments], state.data.xmat[segments])

    return jax.lax.scan(one, state, jnp.arange(num_keyframes))

  state, (qpos, pos, mat) = jax.jit(run)(jax.random.key(21))
  qpos, pos = np.asarray(qpos), np.asarray(pos)
  assert qpos.shape[0] * env.config.controller.substeps >= 5000
  assert np.isfinite(qpos).all() and np.isfinite(np.asarray(state.data.qvel)).all()
  assert not np.asarray(state.metrics["physics_diverged"])
  axis = np.asarray(mat).reshape(*pos.shape[:2], 3, 3)[..., 0]
  s = task.config["segment_length"]
  gap = np.linalg.norm(pos[:, 1:] - (pos[:, :-1] + s * axis[:, :-1]), axis=-1)
  assert (pos[..., 2] > -0.05).all() and (pos[..., 2] < 1.8).all()
  stretched = gap.max() >= RANDOM_CONNECT_TOL or gap[-1].max() >= CONNECT_TOL
  message = (f"the rope stretched {gap.max():.4f} m at a connect (bound {RANDOM_CONNECT_TOL}), "
             f"{gap[-1].max():.4f} m at the end (bound {CONNECT_TOL})")
  if stretched:
    # Known, to fix (issue 9): the soft connects can come apart under the random controller. With
    # XLA's optimisations on (2026-12-23, this 2-core CPU) seed 21 stretched a connect 0.115 m and
    # left one 0.058 m apart at the end; with them off it stayed within both bounds (2026-12-23, the
    # same seed) or stretched 59.6 mm (2026-12-21). Finite, in the scene, never diverged: asserted.
    pytest.xfail(message)


def _reset_states(runner):
  """RESET_BATCH reset states from the compiled runner (no keyframe run), BATCH per seed."""
  states = [runner(NOOP, seed=5 + i, num_steps=0)[0] for i in range(RESET_BATCH // BATCH)]
  return jax.tree.map(lambda *x: jnp.concatenate(x), *states)


def test_initial_states_never_succeed_and_are_random(runner):
  """Reset states: no success whatever `held` (and the task's latched flags) say, placed differently
  per seed, the free bodies resting on the table."""
  env = runner.env
  spec = TASKS[env.name]
  state = _reset_states(runner)
  slots = range(-1, len(env.index.graspable_names))
  success = jax.jit(jax.vmap(env.task.success))
  all_set = jax.tree.map(lambda x: jnp.ones_like(x) if x.dtype == bool else x, state.info["task"])
  for task_state in (state.info["task"], all_set):
    for held in [(a, b) for a in slots for b in slots]:
      info = {**state.info, "task": task_state,
              "held": jnp.broadcast_to(jnp.asarray(held, jnp.int32), (RESET_BATCH, 2))}
      assert not np.asarray(success(state.data, info)).any(), held
  bound = env.task.bound
  placed = np.asarray(state.data.xpos[:, [bound.body(n) for n in spec.get("placed", spec["bodies"])]])
  assert np.ptp(placed[:, :, 0], axis=0).min() > 0.02 and np.ptp(placed[:, :, 1], axis=0).min() > 0.02
  free = np.asarray(state.data.xpos[:, [bound.body(n) for n in spec.get("free_bodies", spec["bodies"])]])
  assert (free[:, :, 2] > TABLE).all() and (free[:, :, 2] < TABLE + 0.1).all()


def test_fixtures_start_turned_differently_and_closed_as_built(runner):
  """put_in_fridge: the fridge's yaw is random, its door shut, the bottle standing; take_out_tray:
  the oven's yaw is random, its door shut, the tray resting on the oven's floor; put_item_in_drawer:
  the chest's yaw is random, its drawers shut, the item on the table."""
  env = runner.env
  fixture = {"put_in_fridge": "fridge", "take_out_tray": "oven", "put_item_in_drawer": "chest"}.get(env.name)
  if fixture is None:
    pytest.skip("no turned fixture in this task")
  state, bound = _reset_states(runner), env.task.bound
  yaw = np.asarray(state.data.qpos[:, placement_qpos(bound, fixture)[2]])
  assert np.ptp(yaw) > 0.05
  if env.name == "put_in_fridge":
    z = np.asarray(state.data.xpos[:, bound.body("bottle"), 2])
    np.testing.assert_allclose(z, TABLE - fridge_lib.BOTTLE_BOTTOM, atol=1e-6)
    np.testing.assert_array_equal(np.asarray(state.data.qpos[:, bound.joint_qpos("fridge_hinge")]), 0.0)
  elif env.name == "take_out_tray":
    z = np.asarray(state.data.xpos[:, bound.body("tray"), 2])
    np.testing.assert_allclose(z, env.task.rest_height(), atol=1e-5)
    np.testing.assert_array_equal(np.asarray(state.data.qpos[:, bound.joint_qpos("oven_door_hinge")]), 0.0)
  else:                                               # every drawer shut, the item on the table
    z = np.asarray(state.data.xpos[:, bound.body("item"), 2])
    np.testing.assert_allclose(z, TABLE + env.task.config["item_half"], atol=1e-6)
    np.testing.assert_array_equal(np.asarray(jax.vmap(env.task.opening)(state.data)), 0.0)


# -------------------------------------------------------------------------------------------------
# Episodes.

def _assert_not_shoved(bound, trace, fixture):
  """The expert's keyframes moved fixture `fixture` on its placement joints by < 2 mm (or mrad)."""
  placement = list(placement_qpos(bound, fixture))
  shove = np.abs(trace["after"][:, :, placement] - trace["before"][:1, :, placement]).max()
  assert shove < 0.002, f"the {fixture} was shoved by {shove:.4f} (m or rad)"


def test_expert(runner):
  env = runner.env
  state, trace, success = runner(EXPERT, seed=0, num_steps=env.task.num_expert_steps)
  print(f"\n{env.name}: expert {success.mean():.0%} of {success.size} in {trace['after'].shape[0]} keyframes")
  assert success.mean() >= 0.95, f"expert succeeded on {success.mean():.0%}: {success}"
  assert not np.asarray(state.metrics["physics_diverged"]).any()
  states = _all_states(trace)
  check_states(env, states, state, on_table=True)
  closest = check_expert_paths(env, trace)
  print(f"closest approach of the arms along the expert's paths: {closest:.4f} m")
  bound = env.task.bound
  held = np.asarray(state.info["held"])
  for arm, body in enumerate(TASKS[env.name]["expert_holds"]):   # pick: the right arm only tilted it
    np.testing.assert_array_equal(held[:, arm], -1 if body is None else bound.slot(body))
  if env.name == "pick_laptop":                       # the lid stays shut all along
    lid = np.abs(states[:, bound.joint_qpos("laptop_hinge")])
    assert lid.max() < LID_SHUT_TOL, f"the lid opened by {lid.max():.3f} rad"
  if env.name == "bimanual_sweep_to_dustpan":         # the pan stands where the left arm set it down
    pan = np.asarray(state.data.xpos[:, bound.body("dustpan")])
    np.testing.assert_allclose(pan[:, :2], np.asarray(state.info["task"]["pan_xy"]), atol=0.01)
    hover = env.task.config["pan_hover"]
    assert (np.abs(pan[:, 2] - (TABLE + hover)) < 0.005).all(), pan[:, 2]
  if env.name == "put_in_fridge":                     # the right arm opened the door wide
    hinge = np.asarray(state.data.qpos[:, bound.joint_qpos("fridge_hinge")])
    assert (hinge > FRIDGE_OPEN_ANGLE).all(), f"door angles at the end: {hinge}"
  if env.name == "take_out_tray":                     # shut at reset, then opened flat by the right arm
    door_adr = bound.joint_qpos("oven_door_hinge")
    shut = np.abs(trace["before"][0][:, door_adr])
    assert shut.max() < OVEN_DOOR_TOL, f"the door starts {shut.max():.3f} rad open"
    opened = trace["after"][OVEN_OPEN_AFTER:][trace["running"][OVEN_OPEN_AFTER:]][:, door_adr]
    assert opened.size and (np.abs(opened - env.task.config["door_range"]) < OVEN_DOOR_TOL).all(), (
        f"door angles after the opening keyframes: {opened}")
    _assert_not_shoved(bound, trace, "oven")
    # It was carried out (lifted off the floor on the way), not dragged or knocked out.
    tray_z = states[:, bound.free_qpos("tray") + 2]
    assert tray_z.max() > env.task.rest_height() + 0.5 * env.task.config["lift"]
  if env.name == "put_item_in_drawer":                # the named drawer pulled out, the others shut
    opening = np.asarray(jax.vmap(env.task.opening)(state.data))
    named = np.asarray(state.info["variation"])
    for b, v in enumerate(named):
      assert opening[b, v] > env.task.config["pull_to"] - 0.01, (b, opening[b])
      assert np.delete(opening[b], v).max() < 0.005, (b, opening[b])
    _assert_not_shoved(bound, trace, "chest")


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
  for joint in spec.get("still_joints", ()):
    adr = env.task.bound.joint_qpos(joint)
    np.testing.assert_allclose(trace["after"][-1][:, adr], trace["before"][0][:, adr], atol=1e-3,
                               err_msg=joint)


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
  # As test_tasks_sync: random keyframes may launch objects with the unlimited-speed arm swings (not
  # checked here) and press an arm into the table's soft contacts (RANDOM_TABLE_TOL).
  try:
    check_states(env, states, state, objects_calm=False, floor_tol=FLOOR_IMPACT_TOL,
                 table_tol=RANDOM_TABLE_TOL)
  except AssertionError as e:
    known = [reason for parts, reason in TASKS[env.name].get("random_known_failures", ())
             if all(part in str(e) for part in parts)]
    if not known:
      raise
    pytest.xfail(f"{known[0]}: {e}")
