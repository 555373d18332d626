"""Tests for envs.cameras: ray-cast RGB-D cameras on a small hand-built scene."""
import jax
import jax.numpy as jnp
import mujoco
from mujoco import mjx
import numpy as np
import pytest

from anybimanual_jax import geometry
from envs import cameras

# Plane at z = 0 (with a material), a red box, a sphere, a capsule, a cylinder, an ellipsoid, a hidden
# helper box (group 3), a camera looking straight down, one looking sideways (-x) and one on a body
# that slides along x.
XML = """
<mujoco>
  <asset><material name="floor" rgba="0.5 0.6 0.7 1"/></asset>
  <worldbody>
    <geom name="floor" type="plane" size="2 2 0.1" material="floor" rgba="1 1 1 1"/>
    <geom name="box" type="box" pos="0.3 0 0.1" size="0.1 0.1 0.1" rgba="1 0 0 1"/>
    <geom name="sphere" type="sphere" pos="-0.3 0 0.1" size="0.1" rgba="0 1 0 1"/>
    <geom name="capsule" type="capsule" pos="0 0.3 0.05" size="0.05 0.1" euler="0 90 0" rgba="0 0 1 1"/>
    <geom name="cylinder" type="cylinder" pos="0 -0.3 0.05" size="0.05 0.05" rgba="1 1 0 1"/>
    <geom name="ellipsoid" type="ellipsoid" pos="-0.3 -0.3 0.05" size="0.08 0.05 0.05" rgba="0 1 1 1"/>
    <geom name="hidden" type="box" pos="0 0 0.5" size="0.05 0.05 0.05" rgba="1 1 1 1" group="3"/>
    <camera name="down" pos="0.3 0 2" fovy="45"/>
    <camera name="side" pos="2 0 0.1" xyaxes="0 1 0 0 0 1" fovy="30"/>
    <body name="cart" pos="0 0 1">
      <joint name="slide" type="slide" axis="1 0 0"/>
      <geom name="cart" type="sphere" size="0.02" group="3" mass="1"/>
      <camera name="mounted" pos="0 0 0" fovy="40"/>
    </body>
  </worldbody>
</mujoco>
"""
H, W = 24, 20
NAMES = ("down", "side", "mounted")
QPOS = (0.0, 0.3)
LIGHT = np.array(cameras.CameraConfig().light_dir) / np.linalg.norm(cameras.CameraConfig().light_dir)


def _gid(mj, name):
  return mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_GEOM, name)


@pytest.fixture(scope="session")
def scene():
  mj = mujoco.MjModel.from_xml_string(XML)
  datas = []
  for q in QPOS:
    d = mujoco.MjData(mj)
    d.qpos[0] = q
    mujoco.mj_forward(mj, d)
    datas.append(d)
  m = mjx.put_model(mj)
  batch = jax.tree.map(lambda *x: jnp.stack(x), *[mjx.put_data(mj, d) for d in datas])
  return mj, datas, m, batch


@pytest.fixture(scope="session")
def fast(scene):
  mj, _, m, batch = scene
  renderer = cameras.make_renderer(mj, cameras.CameraConfig(names=NAMES, height=H, width=W))
  render = jax.jit(lambda m, d: cameras.render_batch(renderer, m, d))
  out = jax.tree.map(np.asarray, render(m, batch))
  return renderer, render, out


def _world_dirs(renderer, data):
  """World-frame pixel rays [C, H, W, 3] (z-depth scaling) from the C MjData."""
  dirs = np.asarray(jax.vmap(lambda f: cameras.pixel_directions(H, W, f))(renderer.fovy))
  mats = data.cam_xmat[renderer.cam_ids].reshape(-1, 3, 3)
  return np.einsum("cij,chwj->chwi", mats, dirs), data.cam_xpos[renderer.cam_ids]


def test_output_shapes(fast):
  renderer, _, out = fast
  assert set(out) == {"rgb", "depth", "points", "valid", "geom_id"}
  for key, (shape, dtype) in renderer.output_shapes().items():
    assert out[key].shape == (len(QPOS),) + shape, key
    assert out[key].dtype == dtype, key
  assert out["rgb"].shape == (2, 3, H, W, 3)
  assert np.all(np.isfinite(out["rgb"])) and np.all(np.isfinite(out["points"]))
  assert out["rgb"].min() >= 0 and out["rgb"].max() <= 255


def test_matches_mujoco_mj_ray_everywhere(scene, fast):
  """Every pixel of every camera, for both batch entries, against MuJoCo's C ray caster."""
  mj, datas, _, _ = scene
  renderer, _, out = fast
  groups = np.array(renderer.config.geomgroup, np.uint8)
  for b, data in enumerate(datas):
    dirs, origins = _world_dirs(renderer, data)
    for c in range(len(NAMES)):
      for i in range(H):
        for j in range(W):
          gid = np.zeros(1, np.int32)
          dist = mujoco.mj_ray(mj, data, origins[c], dirs[c, i, j], groups, 1, -1, gid)
          assert out["geom_id"][b, c, i, j] == gid[0], (b, c, i, j)
          if gid[0] >= 0:
            assert abs(out["depth"][b, c, i, j] - dist) < 1e-3


def test_down_camera_analytic_depth_and_points(scene, fast):
  mj, datas, _, _ = scene
  renderer, _, out = fast
  dirs, origins = _world_dirs(renderer, datas[0])
  o, v = origins[0], dirs[0]  # "down" camera at (0.3, 0, 2)
  depth, pts, gid = out["depth"][0, 0], out["points"][0, 0], out["geom_id"][0, 0]

  # Box top (z = 0.2): the highest surface, so any ray crossing z = 0.2 inside the square hits it.
  at_top = o + (2.0 - 0.2) * v
  on_top = np.all(np.abs(at_top[..., :2] - [0.3, 0.0]) < 0.1 - 1e-4, -1)
  assert on_top.sum() >= 4
  np.testing.assert_allclose(depth[on_top], 1.8, atol=1e-3)
  assert np.all(gid[on_top] == _gid(mj, "box"))
  assert np.all(np.abs(pts[on_top][:, 2] - 0.2) < 1e-3)
  assert np.all(np.abs(pts[on_top][:, :2] - [0.3, 0.0]) <= 0.1 + 1e-3)

  # Floor: rays whose path below z = 0.25 stays clear of every object's (padded) footprint.
  centres = np.array([[0.3, 0], [-0.3, 0], [0, 0.3], [0, -0.3], [-0.3, -0.3]])
  half = np.array([[0.1, 0.1], [0.1, 0.1], [0.15, 0.05], [0.05, 0.05], [0.08, 0.05]]) + 0.01
  clear = np.ones((H, W), bool)
  for z in np.linspace(0, 0.25, 11):
    p = o + (2.0 - z) * v
    for c_, h_ in zip(centres, half):
      clear &= ~np.all(np.abs(p[..., :2] - c_) < h_, -1)
  assert clear.sum() > H * W // 2
  np.testing.assert_allclose(depth[clear], 2.0, atol=1e-3)
  np.testing.assert_allclose(pts[clear][:, 2], 0.0, atol=1e-3)
  assert np.all(gid[clear] == _gid(mj, "floor"))
  assert out["valid"][0, 0].all()


def test_points_consistent_with_depth(scene, fast):
  _, datas, _, _ = scene
  renderer, _, out = fast
  for b, data in enumerate(datas):
    for c, cid in enumerate(renderer.cam_ids):
      pts = geometry.depth_to_points(out["depth"][b, c], renderer.fovy[c], data.cam_xpos[cid],
                                     data.cam_xmat[cid].reshape(3, 3))
      valid = out["valid"][b, c]
      np.testing.assert_allclose(np.asarray(pts)[valid], out["points"][b, c][valid], atol=1e-5)


def test_side_camera_box_face_and_sky(scene, fast):
  mj, datas, _, _ = scene
  renderer, _, out = fast
  dirs, origins = _world_dirs(renderer, datas[0])
  o, v = origins[1], dirs[1]  # "side" camera at (2, 0, 0.1) looking along -x
  depth, gid, valid = out["depth"][0, 1], out["geom_id"][0, 1], out["valid"][0, 1]
  # Box face x = 0.4 (normal +x) at z-depth 1.6.
  at_face = o + 1.6 * v
  on_face = (np.abs(at_face[..., 1]) < 0.1 - 1e-3) & (np.abs(at_face[..., 2] - 0.1) < 0.1 - 1e-3)
  assert on_face.sum() >= 4
  np.testing.assert_allclose(depth[on_face], 1.6, atol=1e-3)
  assert np.all(gid[on_face] == _gid(mj, "box"))
  np.testing.assert_allclose(out["points"][0, 1][on_face][:, 0], 0.4, atol=1e-3)
  # Rays climbing faster than the box top (0.1 above the camera at 1.6 m) see only sky: invalid.
  sky = v[..., 2] > 0.1 / 1.6 + 1e-3
  assert sky.sum() >= W
  assert not valid[sky].any()
  assert np.all(depth[sky] == 0) and np.all(out["points"][0, 1][sky] == 0)
  assert np.all(gid[sky] == -1)
  assert np.all(out["rgb"][0, 1][sky] == 0)  # background
  # Shading of the +x face: ambient + diffuse * l_x.
  shade = 0.35 + 0.65 * LIGHT[0]
  np.testing.assert_allclose(out["rgb"][0, 1][on_face], np.tile([255 * shade, 0, 0], (on_face.sum(), 1)),
                             atol=0.05)


def test_colours_and_lambert(scene, fast):
  mj, datas, _, _ = scene
  _, _, out = fast
  rgb, gid, pts = out["rgb"][0, 0], out["geom_id"][0, 0], out["points"][0, 0]
  up = 0.35 + 0.65 * LIGHT[2]
  red = gid == _gid(mj, "box")  # seen from above: only the top face (normal +z)
  assert red.any()
  np.testing.assert_allclose(rgb[red], np.tile([255 * up, 0, 0], (red.sum(), 1)), atol=0.05)
  floor = gid == _gid(mj, "floor")  # material colour wins over the geom's rgba
  np.testing.assert_allclose(rgb[floor], np.tile(255 * up * np.array([0.5, 0.6, 0.7]),
                                                 (floor.sum(), 1)), atol=0.05)
  # Sphere: Lambert with the radial normal.
  ball = gid == _gid(mj, "sphere")
  assert ball.sum() >= 2
  n = (pts[ball] - [-0.3, 0, 0.1]) / 0.1
  np.testing.assert_allclose(np.linalg.norm(n, axis=-1), 1.0, atol=1e-2)
  np.testing.assert_allclose(rgb[ball][:, 1], 255 * (0.35 + 0.65 * np.maximum(n @ LIGHT, 0)), atol=1.0)
  # Capsule: radial from its axis (along world x after euler="0 90 0").
  cap = gid == _gid(mj, "capsule")
  assert cap.sum() >= 2
  p = pts[cap] - [0, 0.3, 0.05]
  p[:, 0] -= np.clip(p[:, 0], -0.1, 0.1)
  n = p / np.linalg.norm(p, axis=-1, keepdims=True)
  np.testing.assert_allclose(rgb[cap][:, 2], 255 * (0.35 + 0.65 * np.maximum(n @ LIGHT, 0)), atol=1.0)


def test_hidden_groups_not_drawn(scene, fast):
  mj, _, _, _ = scene
  _, _, out = fast
  assert not np.isin(out["geom_id"], [_gid(mj, "hidden"), _gid(mj, "cart")]).any()


def test_mounted_camera_moves_with_body(scene, fast):
  mj, datas, _, _ = scene
  _, _, out = fast
  depth, gid = out["depth"][:, 2], out["geom_id"][:, 2]
  assert not np.array_equal(out["rgb"][0, 2], out["rgb"][1, 2])
  centre = (slice(H // 2 - 1, H // 2 + 1), slice(W // 2 - 1, W // 2 + 1))
  # qpos 0: camera at (0, 0, 1) above bare floor; qpos 0.3: above the box top (z = 0.2).
  np.testing.assert_allclose(depth[0][centre], 1.0, atol=1e-3)
  np.testing.assert_allclose(depth[1][centre], 0.8, atol=1e-3)
  assert np.all(gid[1][centre] == _gid(mj, "box"))


def test_alpha_zero_hides_geom_at_run_time(scene, fast):
  mj, _, m, batch = scene
  _, render, out = fast
  rgba = np.array(mj.geom_rgba)
  rgba[_gid(mj, "box"), 3] = 0
  hidden = jax.tree.map(np.asarray, render(m.replace(geom_rgba=jnp.asarray(rgba)), batch))
  assert (out["geom_id"] == _gid(mj, "box")).any()
  assert not (hidden["geom_id"] == _gid(mj, "box")).any()


def test_mjx_backend_agrees_off_cylinders(scene, fast):
  """backend='mjx' (mjx.ray) gives the same hits, except that mjx.ray cannot see cylinders."""
  mj, _, m, batch = scene
  renderer, _, out = fast
  ref = cameras.make_renderer(mj, cameras.CameraConfig(names=NAMES, height=H, width=W, backend="mjx"))
  got = jax.tree.map(np.asarray, jax.jit(lambda m, d: cameras.render_batch(ref, m, d))(m, batch))
  same = (out["geom_id"] != _gid(mj, "cylinder")) & (got["geom_id"] != _gid(mj, "cylinder"))
  assert (~same).any()  # the cylinder is in view
  np.testing.assert_array_equal(got["geom_id"][same], out["geom_id"][same])
  np.testing.assert_allclose(got["depth"][same], out["depth"][same], atol=1e-4)
  np.testing.assert_allclose(got["rgb"][same], out["rgb"][same], atol=1e-2)


def test_config_and_model_errors(scene):
  mj, _, _, _ = scene
  with pytest.raises(ValueError, match="names.*'nope'"):
    cameras.make_renderer(mj, cameras.CameraConfig(names=("down", "nope")))
  with pytest.raises(ValueError, match="height"):
    cameras.CameraConfig(height=0)
  with pytest.raises(ValueError, match="backend"):
    cameras.CameraConfig(backend="opengl")
  with pytest.raises(ValueError, match="geomgroup"):
    cameras.CameraConfig(geomgroup=(1, 1))
  no_mat = mujoco.MjModel.from_xml_string(
      '<mujoco><worldbody><geom type="sphere" size="1"/><camera name="c"/></worldbody></mujoco>')
  with pytest.raises(ValueError, match="material"):
    cameras.make_renderer(no_mat, cameras.CameraConfig(names=("c",), backend="mjx"))
