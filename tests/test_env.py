"""Env API, IK + keyframe controller, grasping, and bad-input errors (the `empty` task)."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from envs import cameras, controller, robot
from envs.tasks import base as task_base
from test_tasks_handover import _arm_geoms, _collide

B = 2


def _reset(empty_fns, seed=0):
  reset, _ = empty_fns
  return reset(jax.random.split(jax.random.key(seed), B))


def test_reset_and_step_shapes(empty_env, empty_fns):
  _, step = empty_fns
  state = _reset(empty_fns)
  h = w = 16
  c = len(cameras.CAMERA_NAMES)
  expected = {"rgb": (B, c, h, w, 3), "depth": (B, c, h, w), "points": (B, c, h, w, 3),
              "valid": (B, c, h, w), "segmentation": (B, c, h, w), "proprio": (B, 2, 4),
              "camera_pos": (B, c, 3), "camera_mat": (B, c, 3, 3)}
  assert {k: v.shape for k, v in state.obs.items()} == expected
  assert state.reward.shape == (B,) and state.done.shape == (B,)
  # Proprio at reset: gripper open, fingers open, t = 1.
  np.testing.assert_allclose(state.obs["proprio"][..., 0], 1.0)
  np.testing.assert_allclose(state.obs["proprio"][..., 1:3], robot.FINGER_MAX, atol=1e-4)
  np.testing.assert_allclose(state.obs["proprio"][..., 3], 1.0)
  # The batch's two envs place their cubes differently.
  assert not np.allclose(state.data.qpos[0], state.data.qpos[1])
  action = jnp.broadcast_to(_topdown_action([0.2, -0.15, 0.95], [0.2, 0.15, 0.95]), (B, 2, 9))
  out = step(state, action)
  assert jax.tree.map(jnp.shape, out.obs) == jax.tree.map(jnp.shape, state.obs)
  assert int(out.info["step"][0]) == 1
  np.testing.assert_allclose(out.obs["proprio"][..., 3], 1.0 - 2.0 / (empty_env.episode_length - 1),
                             atol=1e-6)


def _topdown_action(right_pos, left_pos, gripper=(1.0, 1.0), ignore=(0.0, 0.0)):
  quat = jnp.stack([task_base.top_down_quat(jnp.pi / 2), task_base.top_down_quat(-jnp.pi / 2)])
  return envs.make_action(jnp.array([right_pos, left_pos]), quat, jnp.array(gripper),
                          jnp.array(ignore))


def _random_reachable_targets(rng: np.random.Generator, n: int, index):
  """Targets from forward kinematics of random joint angles around the home posture, kept where the
  arms work: above the table, on the arm's own half of the table."""
  targets = []
  while len(targets) < n:
    pair = []
    for arm in range(2):
      while True:
        q = robot.HOME_Q + rng.uniform(-0.6, 0.6, 7)
        q = np.clip(q, robot.JOINT_LOWER + 0.1, robot.JOINT_UPPER - 0.1)
        pos, rot = robot.forward_kinematics(jnp.asarray(q), jnp.asarray(index.base_pos[arm]),
                                            jnp.asarray(index.base_rot[arm]))
        pos = np.asarray(pos)
        side = -1 if arm == 0 else 1
        if 0.85 < pos[2] < 1.2 and 0.08 < side * pos[1] < 0.35 and -0.05 < pos[0] < 0.5:
          pair.append(np.concatenate([pos, np.asarray(robot.mat_to_quat(rot))]))
          break
    targets.append(np.stack(pair))
  return np.stack(targets)   # [n, 2, 7]


def _rotation_angle(quat_a, quat_b):
  dot = np.abs(np.sum(quat_a * quat_b, axis=-1))
  return 2 * np.arccos(np.clip(dot, -1, 1))


def test_reset_keeps_kinematics_only_and_the_next_step_is_a_full_one(empty_env, empty_fns):
  """reset computes only kinematics (poses), not mjx.forward: its poses equal forward's, and the step
  after it is the same (up to rounding) as the step after a fully forwarded reset state."""
  from mujoco import mjx
  _, step = empty_fns
  state = _reset(empty_fns, seed=3)
  forwarded = jax.jit(jax.vmap(lambda d: mjx.forward(empty_env.mjx_model, d)))(state.data)
  for field in ("xpos", "xmat", "geom_xpos", "geom_xmat", "site_xpos", "site_xmat", "cam_xpos", "cam_xmat"):
    np.testing.assert_allclose(getattr(state.data, field), getattr(forwarded, field), atol=1e-5,
                               err_msg=field)
  action = jnp.broadcast_to(_topdown_action([0.25, -0.1, 0.9], [0.25, 0.1, 0.9]), (B, 2, 9))
  out, out_forwarded = step(state, action), step(state.replace(data=forwarded), action)
  # Equal up to float32 rounding (the two data differ in derived fields that mjx.step recomputes;
  # some reach it at the last bit, 2026-12-17: 1.2e-7 in qpos).
  np.testing.assert_allclose(out.data.qpos, out_forwarded.data.qpos, atol=1e-5)
  np.testing.assert_allclose(out.data.qvel, out_forwarded.data.qvel, atol=1e-3)


def test_controller_reaches_random_targets_without_nan(empty_fns, empty_env):
  """20 random reachable keyframes on a batch of 2: TCP within 1 cm and 5 degrees, never NaN."""
  _, step = empty_fns
  state = _reset(empty_fns, seed=1)
  rng = np.random.default_rng(0)
  n_steps = 20
  targets = _random_reachable_targets(rng, n_steps * B, empty_env.index).reshape(n_steps, B, 2, 7)
  pos_err, rot_err = [], []
  for k in range(n_steps):
    ignore = np.full((B, 2, 1), float(k % 2))   # alternate straight and lifted-waypoint paths
    action = np.concatenate([targets[k], np.ones((B, 2, 1)), ignore], axis=-1).astype(np.float32)
    state = step(state, jnp.asarray(action))
    assert not np.isnan(np.asarray(state.data.qpos)).any(), f"NaN in qpos after keyframe {k}"
    for name in ("rgb", "depth", "points"):
      assert np.isfinite(np.asarray(state.obs[name])).all(), f"non-finite obs {name} at keyframe {k}"
    tcp = np.asarray(state.data.site_xpos[:, empty_env.index.tcp_site])            # [B, 2, 3]
    tcp_rot = np.asarray(state.data.site_xmat[:, empty_env.index.tcp_site]).reshape(B, 2, 3, 3)
    tcp_quat = np.asarray(jax.vmap(jax.vmap(robot.mat_to_quat))(jnp.asarray(tcp_rot)))
    pos_err.append(np.linalg.norm(tcp - targets[k, ..., :3], axis=-1))
    rot_err.append(np.degrees(_rotation_angle(tcp_quat, targets[k, ..., 3:7])))
  pos_err, rot_err = np.concatenate(pos_err).ravel(), np.concatenate(rot_err).ravel()
  print(f"\nTCP position error over {pos_err.size} arm-keyframes (mm): median {1e3 * np.median(pos_err):.2f}"
        f", p90 {1e3 * np.percentile(pos_err, 90):.2f}, max {1e3 * pos_err.max():.2f}")
  print(f"TCP rotation error (deg): median {np.median(rot_err):.2f}, p90 "
        f"{np.percentile(rot_err, 90):.2f}, max {rot_err.max():.2f}")
  assert pos_err.max() < 0.01
  assert rot_err.max() < 5.0


def test_diverged_physics_is_undone_and_ends_the_episode(empty_fns, empty_env):
  """A keyframe that blows the physics up (here: a cube launched at 100 km/s in env 0) is undone:
  env 0 keeps its state, is done and failed, and reports physics_diverged; env 1 steps normally."""
  _, step = empty_fns
  state = _reset(empty_fns)
  m = empty_env.mj_model
  cube_dof = int(m.jnt_dofadr[np.nonzero(m.jnt_type == 0)[0][0]])   # the first free joint
  qvel = state.data.qvel.at[0, cube_dof].set(1e5)
  state = state.replace(data=state.data.replace(qvel=qvel))
  assert not bool(state.metrics["physics_diverged"].any())
  action = jnp.broadcast_to(_topdown_action([0.2, -0.15, 0.95], [0.2, 0.15, 0.95]), (B, 2, 9))
  out = step(state, action)
  np.testing.assert_array_equal(out.metrics["physics_diverged"], [True, False])
  np.testing.assert_array_equal(out.done, [True, False])
  assert not bool(out.metrics["success"][0])
  np.testing.assert_array_equal(out.data.qpos[0], state.data.qpos[0])
  assert not np.allclose(out.data.qpos[1], state.data.qpos[1])
  for name, x in out.obs.items():
    assert np.isfinite(np.asarray(x, np.float32)).all(), name
  # It stays failed: the next keyframe (sound or not) cannot make the episode succeed.
  again = step(out, action)
  assert bool(again.metrics["physics_diverged"][0]) and bool(again.done[0])


def test_unreachable_target_reports_residual_not_nan(empty_fns):
  _, step = empty_fns
  state = _reset(empty_fns)
  far = _topdown_action([0.2, 1.5, 0.9], [0.2, -1.5, 0.9])   # 1 m beyond each arm's reach
  state = step(state, jnp.broadcast_to(far, (B, 2, 9)))
  assert np.isfinite(np.asarray(state.data.qpos)).all()
  assert (np.asarray(state.metrics["ik_pos_err"]) > 0.3).all()


def test_grasped_cube_follows_gripper_and_drops_on_release(empty_fns, empty_env):
  _, step = empty_fns
  state = _reset(empty_fns, seed=2)
  bound = empty_env.task.bound
  cube = bound.body("cube0")
  adr = bound.free_qpos("cube0")
  cube_pos = np.asarray(state.data.qpos[:, adr:adr + 3])                              # [B, 3]
  left_park = np.array([0.25, 0.2, 1.0])

  def act(right_pos, right_open, ignore):
    a = [_topdown_action(right_pos[b], left_park, gripper=(right_open, 1.0), ignore=(ignore, 1.0))
         for b in range(B)]
    return jnp.stack(a)

  state = step(state, act(cube_pos + [0, 0, 0.08], 1.0, 0.0))      # pre-grasp above the cube
  state = step(state, act(cube_pos, 1.0, 1.0))                     # straight down
  state = step(state, act(cube_pos, 0.0, 1.0))                     # close
  np.testing.assert_array_equal(state.info["held"][:, 0], bound.slot("cube0"))
  np.testing.assert_array_equal(state.info["held"][:, 1], -1)
  z_grasp = np.asarray(state.data.xpos[:, cube, 2])
  state = step(state, act(cube_pos + [0, 0, 0.10], 0.0, 1.0))      # lift 10 cm
  lifted = np.asarray(state.data.xpos[:, cube])
  np.testing.assert_allclose(lifted[:, 2] - z_grasp, 0.10, atol=0.01)
  np.testing.assert_allclose(lifted[:, :2], cube_pos[:, :2], atol=0.01)
  assert (np.asarray(state.obs["proprio"][:, 0, 0]) == 0).all()   # right gripper reported closed
  state = step(state, act(cube_pos + [0, 0, 0.10], 1.0, 1.0))      # open: release, the cube falls
  np.testing.assert_array_equal(state.info["held"][:, 0], -1)
  state = step(state, act(cube_pos + [0, 0, 0.15], 1.0, 1.0))      # move away, let it settle
  dropped = np.asarray(state.data.xpos[:, cube, 2])
  half = empty_env.task.config["cube_half_size"]
  np.testing.assert_allclose(dropped, envs.scene.TABLE_HEIGHT + half, atol=0.005)


def test_closing_on_air_grasps_nothing(empty_fns):
  _, step = empty_fns
  state = _reset(empty_fns)
  a = _topdown_action([0.3, -0.3, 1.0], [0.3, 0.3, 1.0], gripper=(0.0, 0.0))
  state = step(state, jnp.broadcast_to(a, (B, 2, 9)))
  np.testing.assert_array_equal(state.info["held"], -1)
  assert (np.asarray(state.obs["proprio"][..., 1:3]) < 0.002).all()   # fingers fully closed


def test_non_unit_quaternion_is_normalised(empty_fns):
  _, step = empty_fns
  state = _reset(empty_fns)
  a = _topdown_action([0.2, -0.15, 0.95], [0.2, 0.15, 0.95], ignore=(1.0, 1.0))
  scaled = a.at[:, 3:7].multiply(jnp.array([[3.0], [0.2]]))
  out_a = step(state, jnp.broadcast_to(a, (B, 2, 9)))
  out_s = step(state, jnp.broadcast_to(scaled, (B, 2, 9)))
  np.testing.assert_allclose(out_a.data.qpos, out_s.data.qpos, atol=1e-5)
  zero = a.at[:, 3:7].set(0.0)   # a zero quaternion means the identity, not NaN
  out_z = step(state, jnp.broadcast_to(zero, (B, 2, 9)))
  assert np.isfinite(np.asarray(out_z.data.qpos)).all()


def test_setpoints_follow_the_planned_path_with_min_jerk_timing():
  """Set-points start at the first waypoint, reach the last after `move_substeps` and stay there,
  pass the path's middle halfway (min-jerk is symmetric) and never leave the path's segments."""
  waypoints = jnp.asarray([[[0.0] * 7, [0.0] * 6 + [1.0], [0.0] * 6 + [1.0], [1.0] + [0.0] * 5 + [1.0]],
                           [[0.5] * 7] * 4])                                     # [2 arms, 4, 7]
  n = 10
  at = lambda t: np.asarray(controller.setpoint(waypoints, jnp.float32(t), n))
  np.testing.assert_allclose(at(0), waypoints[:, 0], atol=1e-6)
  np.testing.assert_allclose(at(n), waypoints[:, -1], atol=1e-6)
  np.testing.assert_allclose(at(n + 5), waypoints[:, -1], atol=1e-6)
  np.testing.assert_allclose(at(n / 2)[0], [0.0] * 6 + [1.0], atol=1e-6)     # arc length 1 of 2
  np.testing.assert_allclose(at(3)[1], [0.5] * 7, atol=1e-6)                  # a path of one point
  q = np.stack([at(t)[0] for t in range(n + 1)])
  on_first = (q[:, 0] == 0) & np.all(q[:, 1:6] == 0)
  on_second = np.isclose(q[:, 6], 1.0) & np.all(q[:, 1:6] == 0)
  assert np.all(on_first | on_second)
  assert np.all(np.diff(q[:, 6]) >= 0) and np.all(np.diff(q[:, 0]) >= 0)


def test_wrong_action_shape_is_rejected(empty_env):
  state = jax.eval_shape(empty_env.reset, jax.random.key(0))
  with pytest.raises(ValueError, match=r"action must have shape \(2, 9\)"):
    jax.eval_shape(empty_env.step, state, jnp.zeros((2, 8)))
  with pytest.raises(ValueError, match="float"):
    jax.eval_shape(empty_env.step, state, jnp.zeros((2, 9), jnp.int32))


def test_unknown_task_lists_known_ones():
  with pytest.raises(ValueError, match=r"unknown task 'no_such_task'.*empty"):
    envs.load("no_such_task")
  with pytest.raises(ValueError, match=r"unknown field 'camra'"):
    envs.load("empty", camra={"height": 8})
  with pytest.raises(ValueError, match=r"envs.load.camera: unknown field 'hieght'"):
    envs.load("empty", camera={"hieght": 8})
  with pytest.raises(ValueError, match="unknown config keys"):
    envs.load("empty", task={"num_cube": 2})


def test_registry_names():
  assert isinstance(envs.ALL_BIMANUAL_TASKS, tuple)
  assert isinstance(envs.ALL_UNIMANUAL_TASKS, tuple)
  assert "empty" not in envs.ALL_BIMANUAL_TASKS and "empty" in envs.REGISTRY
  assert envs.instructions("empty") == ("do nothing",)


def test_fk_matches_mujoco(empty_env):
  """The pure-JAX kinematic model equals MuJoCo's for random joint angles (both arms)."""
  import mujoco
  m, idx = empty_env.mj_model, empty_env.index
  d = mujoco.MjData(m)
  rng = np.random.default_rng(3)
  for _ in range(5):
    qs = rng.uniform(robot.JOINT_LOWER, robot.JOINT_UPPER, (2, 7))
    d.qpos[idx.arm_qpos_adr.ravel()] = qs.ravel()
    mujoco.mj_kinematics(m, d)
    for arm in range(2):
      pos, rot = robot.forward_kinematics(jnp.asarray(qs[arm]), jnp.asarray(idx.base_pos[arm]),
                                          jnp.asarray(idx.base_rot[arm]))
      np.testing.assert_allclose(pos, d.site_xpos[idx.tcp_site[arm]], atol=1e-5)
      np.testing.assert_allclose(rot, d.site_xmat[idx.tcp_site[arm]].reshape(3, 3), atol=1e-5)


def test_collision_classes_arms_touch_the_table_each_other_and_objects_not_themselves():
  """Issue 2's contacts (robot.COLLISION_CLASSES): each arm's forearm and wrist links, hand and fingers
  collide with the table; no two geoms of one arm collide; the links and hands of the two arms collide
  with each other; furniture (put_in_fridge's carcass and door) touches the grippers, not the links."""
  for name in ("empty", "put_in_fridge"):
    m = envs.load(name, render=False).mj_model
    table = m.geom("table").id
    furniture = [g for g in range(m.ngeom) if m.geom(g).name.startswith("fridge_")]
    assert (name == "empty") == (not furniture)
    arms = {arm: _arm_geoms(m, arm) for arm in robot.ARMS}
    for arm, geoms in arms.items():
      names = sorted(m.geom(g).name for g in geoms)
      want = {f"{arm}_link{j}_geom" for j in (5, 6, 7)} | {f"{arm}_hand_geom"}
      assert want <= set(names), names
      assert len([n for n in names if "finger" in n]) == 2, names
      for g in geoms:
        assert _collide(m, g, table), f"{m.geom(g).name} has no contact with the table"
      assert not any(_collide(m, a, b) for a in geoms for b in geoms if a < b), f"{arm} self-collides"
      for g in furniture:
        for a in geoms:
          is_link = "link" in m.geom(a).name
          assert _collide(m, a, g) != is_link, (m.geom(a).name, m.geom(g).name)
    bodies = lambda arm: [g for g in arms[arm] if "finger" not in m.geom(g).name]
    assert all(_collide(m, a, b) for a in bodies("right") for b in bodies("left"))


def test_a_body_deep_in_the_table_top_is_pushed_up():
  """A body driven or flung 30 mm into the table top (random keyframes do it: 33 mm measured) is pushed
  back up: the slab (scene.TABLE_THICKNESS) is thick enough that its top face stays the nearest one. In
  the former 5 cm slab a sphere's centre 30 mm deep was nearer the bottom face, so the contact pushed it
  down, to stay wedged in the table."""
  import mujoco
  from envs import scene
  m = envs.load("lift_ball", render=False).mj_model
  d = mujoco.MjData(m)
  ball = m.body("ball").id
  adr = m.jnt_qposadr[m.body_jntadr[ball]]
  d.qpos[adr:adr + 7] = [0.2, 0.0, scene.TABLE_HEIGHT - 0.03, 1.0, 0.0, 0.0, 0.0]
  mujoco.mj_forward(m, d)
  table = m.geom("table").id
  normals = [c.frame[:3] * (1.0 if c.geom1 == table else -1.0) for c in d.contact[:d.ncon]
             if table in (c.geom1, c.geom2) and m.geom_bodyid[c.geom1 + c.geom2 - table] == ball]
  assert normals, "the ball does not touch the table"
  for n in normals:   # the normal from the table towards the ball
    assert n[2] > 0.99, f"the table pushes the ball along {n}, not up"
