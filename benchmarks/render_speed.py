"""Camera rendering and voxelisation throughput (env-frames/s), on GPU or with a CPU fallback.

    python -m benchmarks.render_speed [--scene real|test|TASK] [--batch 1,4,16] [--height 128 --width 128]
        [--voxel-size 100] [--backend fast|mjx] [--repeats 5]

For each batch size B it times, after a compile call, best of ``--repeats``:
  * render:   ``envs.cameras`` six cameras for B envs (vmap over Data, shared Model);
  * voxelise: ``geometry.voxelize_cameras`` of those B point clouds into V^3 x 10 grids;
  * combined: render + voxelise in one jitted function (what evaluation runs every step).
and prints a Markdown table of env-frames/s (one env-frame = all six cameras of one env) and Mrays/s.

``--scene real`` uses ``envs.scene.build`` (the task-free scene: table, two arms, six cameras) when that
module is available and falls back to ``--scene test``: a stand-in with a floor, a table, two arms of
capsules and boxes on slide joints (wrist cameras on the hands) and a few objects. ``--scene TASK``
(a registered task name, e.g. ``empty``: the task-free scene plus three free cubes) times that task's
scene at its default pose. To time another scene, call ``run(mj_model, ...)`` with any MjModel that
has the six named cameras.
"""
from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
import mujoco
from mujoco import mjx

from anybimanual_jax import geometry
from envs import cameras


def test_scene() -> mujoco.MjModel:
  """A stand-in scene with the six cameras and ~30 primitive geoms (like the real scene)."""
  arms = []
  for side, y, sign in (("left", 0.52, -1), ("right", -0.52, 1)):
    links = "\n".join(
        f'<geom type="capsule" fromto="0 0 {0.75 + 0.12 * k} 0 {sign * 0.05 * k} {0.87 + 0.12 * k}" '
        f'size="0.045" rgba="0.9 0.9 0.9 1"/>' for k in range(6))
    arms.append(f"""
    <body name="{side}_base" pos="0.2 {y} 0">
      {links}
      <body name="{side}_hand" pos="0.1 {sign * 0.3} 1.1">
        <joint name="{side}_slide" type="slide" axis="1 0 0"/>
        <geom type="box" size="0.03 0.09 0.02" rgba="0.2 0.2 0.2 1" mass="0.5"/>
        <geom type="box" pos="0 0.04 -0.05" size="0.01 0.01 0.03" rgba="0.2 0.2 0.2 1"/>
        <geom type="box" pos="0 -0.04 -0.05" size="0.01 0.01 0.03" rgba="0.2 0.2 0.2 1"/>
        <camera name="wrist_{side}" pos="0.05 0 0.02" xyaxes="0 1 0 -1 0 0" fovy="60"/>
      </body>
    </body>""")
  objects = "\n".join(
      f'<geom type="{t}" pos="{x} {y} {z}" size="{s}" rgba="{c}"/>' for t, x, y, z, s, c in (
          ("box", 0.3, 0.1, 0.8, "0.03 0.03 0.03", "1 0 0 1"),
          ("box", 0.1, -0.15, 0.8, "0.03 0.03 0.03", "0 0 1 1"),
          ("sphere", 0.25, -0.05, 0.79, "0.04", "0 1 0 1"),
          ("capsule", 0.0, 0.2, 0.78, "0.02 0.08", "1 1 0 1"),
          ("ellipsoid", 0.4, -0.2, 0.78, "0.05 0.03 0.03", "0 1 1 1"),
          ("box", 0.45, 0.25, 0.85, "0.06 0.06 0.1", "0.6 0.3 0.1 1")))
  xml = f"""
<mujoco>
  <default><geom contype="0" conaffinity="0"/></default>
  <asset><material name="floor" rgba="0.35 0.37 0.4 1"/><material name="table" rgba="0.62 0.48 0.34 1"/></asset>
  <worldbody>
    <geom type="plane" size="3 3 0.1" material="floor"/>
    <geom type="box" pos="0.2 0 0.725" size="0.45 0.62 0.025" material="table"/>
    <camera name="front" pos="1.35 0 1.58" xyaxes="0 1 0 -0.6 0 0.8" fovy="45"/>
    <camera name="overhead" pos="0.2 0 2.15" fovy="45"/>
    <camera name="over_shoulder_left" pos="-0.25 0.55 1.55" xyaxes="-0.7 -0.7 0 0.4 -0.4 0.8" fovy="45"/>
    <camera name="over_shoulder_right" pos="-0.25 -0.55 1.55" xyaxes="0.7 -0.7 0 0.4 0.4 0.8" fovy="45"/>
    {"".join(arms)}
    {objects}
  </worldbody>
</mujoco>"""
  return mujoco.MjModel.from_xml_string(xml)


def real_scene() -> mujoco.MjModel | None:
  try:
    from envs import scene  # pylint: disable=import-outside-toplevel
  except ImportError:
    return None
  mj_model, _ = scene.build(scene.TaskAssets())
  return mj_model


def _best_time(fn, *args, repeats: int) -> float:
  jax.block_until_ready(fn(*args))  # compile + warm up
  best = float("inf")
  for _ in range(repeats):
    start = time.perf_counter()
    jax.block_until_ready(fn(*args))
    best = min(best, time.perf_counter() - start)
  return best


def run(mj_model: mujoco.MjModel, batch_sizes=(1, 4, 16), height: int = 128, width: int = 128,
        voxel_size: int = 100, backend: str = "fast", repeats: int = 5,
        bounds=geometry.SCENE_BOUNDS) -> list[dict]:
  """Times render / voxelise / combined for each batch size; returns one dict per batch size."""
  config = cameras.CameraConfig(height=height, width=width, backend=backend)
  renderer = cameras.make_renderer(mj_model, config)
  n_cams = len(config.names)
  mj_data = mujoco.MjData(mj_model)
  mujoco.mj_forward(mj_model, mj_data)
  m = mjx.put_model(mj_model)
  d = mjx.put_data(mj_model, mj_data)

  render = jax.jit(lambda m, d: cameras.render_batch(renderer, m, d))
  voxelise = jax.jit(lambda o: geometry.voxelize_cameras(o["points"], o["rgb"], o["valid"], bounds,
                                                         voxel_size))
  combined = jax.jit(lambda m, d: voxelise(render(m, d)))
  rows = []
  for b in batch_sizes:
    batch = jax.tree.map(lambda x: jnp.broadcast_to(x, (b,) + x.shape), d)
    t_render = _best_time(render, m, batch, repeats=repeats)
    obs = render(m, batch)
    t_vox = _best_time(voxelise, obs, repeats=repeats)
    t_all = _best_time(combined, m, batch, repeats=repeats)
    rows.append(dict(batch=b, render_fps=b / t_render, voxelise_fps=b / t_vox, combined_fps=b / t_all,
                     mrays=b * n_cams * height * width / t_render / 1e6,
                     valid_frac=float(jnp.mean(obs["valid"]))))
  return rows


def main(argv=None) -> None:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--scene", default="real", help="real, test, or a registered task name")
  parser.add_argument("--batch", default="1,4,16", help="comma-separated batch sizes")
  parser.add_argument("--height", type=int, default=128)
  parser.add_argument("--width", type=int, default=128)
  parser.add_argument("--voxel-size", type=int, default=100)
  parser.add_argument("--backend", default="fast", choices=("fast", "mjx"))
  parser.add_argument("--repeats", type=int, default=5)
  args = parser.parse_args(argv)

  if args.scene in ("real", "test"):
    mj_model = real_scene() if args.scene == "real" else None
    scene_name = "real (envs.scene)" if mj_model is not None else "test (stand-in)"
    if mj_model is None:
      mj_model = test_scene()
  else:
    import envs  # pylint: disable=import-outside-toplevel
    if args.scene not in envs.REGISTRY:
      parser.error(f"--scene: {args.scene!r} is neither real, test nor a registered task; "
                   f"tasks: {sorted(envs.REGISTRY)}")
    mj_model = envs.load(args.scene, render=False).mj_model
    scene_name = f"task {args.scene}"
  batches = tuple(int(b) for b in args.batch.split(","))
  rows = run(mj_model, batches, args.height, args.width, args.voxel_size, args.backend, args.repeats)
  dev = jax.devices()[0]
  print(f"device: {dev.platform} {dev.device_kind}; scene: {scene_name}, {mj_model.ngeom} geoms; "
        f"6 cameras {args.height}x{args.width}; V={args.voxel_size}; backend={args.backend}; "
        f"best of {args.repeats}\n")
  print("| envs | render env-frames/s | Mrays/s | voxelise env-frames/s | render+voxelise env-frames/s |")
  print("|---:|---:|---:|---:|---:|")
  for r in rows:
    print(f"| {r['batch']} | {r['render_fps']:.1f} | {r['mrays']:.1f} | {r['voxelise_fps']:.1f} | "
          f"{r['combined_fps']:.1f} |")


if __name__ == "__main__":
  main()
