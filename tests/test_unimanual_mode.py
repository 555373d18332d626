"""Unimanual mode of the scene: one arm acts, the other is parked (present or removed)."""
import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

import envs
from anybimanual_jax import geometry
from envs import robot
from envs.tasks import base as task_base
from envs.tasks import empty


class _UnimanualCubes(empty.Empty):
  """The `empty` scene as a unimanual task (not registered: built directly)."""
  name = "unimanual_cubes_test"
  kind = "unimanual"


@pytest.fixture(scope="module")
def removed_env():
  config = envs.env.make_config(camera={"height": 12, "width": 12}, parked_arm="removed",
                                acting_arm="right")
  return envs.Env(_UnimanualCubes(), config)


def test_parked_arm_stays_parked_and_is_invisible(removed_env):
  env = removed_env
  reset, step = jax.jit(env.reset), jax.jit(env.step)
  state = reset(jax.random.key(0))
  left_q = np.asarray(state.data.qpos[env.index.arm_qpos_adr[1]])
  np.testing.assert_allclose(left_q, robot.PARK_Q, atol=1e-5)
  quat = jnp.stack([task_base.top_down_quat(jnp.pi / 2)] * 2)
  # The action asks the parked (left) arm to come to the table: it is replaced by "stay parked".
  action = envs.make_action(jnp.array([[0.2, -0.15, 0.95], [0.2, 0.1, 0.9]]), quat, jnp.ones(2),
                            jnp.ones(2))
  state = step(state, action)
  tcp = np.asarray(state.data.site_xpos[env.index.tcp_site])
  np.testing.assert_allclose(tcp[0], [0.2, -0.15, 0.95], atol=0.01)
  np.testing.assert_allclose(state.data.qpos[env.index.arm_qpos_adr[1]], robot.PARK_Q, atol=0.02)
  left_geoms = [g for g in range(env.mj_model.ngeom)
                if env.mj_model.body(env.mj_model.geom_bodyid[g]).name.startswith("left_")]
  seg = np.asarray(state.obs["segmentation"])
  assert not np.isin(seg, left_geoms).any(), "the removed arm is visible"
  assert (env.mj_model.geom_contype[left_geoms] == 0).all()
  assert (env.mj_model.geom_conaffinity[left_geoms] == 0).all()
  right_geoms = [g for g in range(env.mj_model.ngeom)
                 if env.mj_model.body(env.mj_model.geom_bodyid[g]).name.startswith("right_")]
  assert np.isin(seg, right_geoms).any(), "the acting arm should be visible"


@pytest.mark.parametrize("arm", [0, 1])
def test_park_pose_is_outside_the_workspace(arm):
  """With parked_arm='present' the idle arm is in the scene but out of the voxelised workspace."""
  m, idx = envs.scene.build(envs.scene.TaskAssets())
  d = mujoco.MjData(m)
  d.qpos[idx.arm_qpos_adr[arm]] = robot.PARK_Q
  mujoco.mj_kinematics(m, d)
  prefix = robot.ARMS[arm] + "_"
  names = [m.geom(g).name for g in range(m.ngeom)]
  centres = np.array([d.geom_xpos[g] for g, n in enumerate(names)
                      if n.startswith(prefix) and n not in (f"{prefix}base_geom", f"{prefix}link1_geom")])
  inside = np.asarray(geometry.points_in_bounds(jnp.asarray(centres)))
  assert not inside.any(), f"parked {robot.ARMS[arm]} arm has geoms inside the workspace"


def test_bad_unimanual_config():
  with pytest.raises(ValueError, match="acting_arm must be one of"):
    envs.Env(_UnimanualCubes(), envs.env.make_config(acting_arm="middle", render=False))
  with pytest.raises(ValueError, match="parked_arm must be 'present' or 'removed'"):
    envs.Env(_UnimanualCubes(), envs.env.make_config(parked_arm="gone", render=False))
