"""Episode videos and heatmap figures are written (atomically) with the right content."""
import os

import numpy as np
from PIL import Image

from anybimanual_jax import visualization


def test_tile_cameras_places_each_view():
  rgb = np.zeros((6, 4, 5, 3))
  for c in range(6):
    rgb[c] = 40 * c
  tiled = visualization.tile_cameras(rgb)
  assert tiled.shape == (8, 15, 3) and tiled.dtype == np.uint8
  assert tiled[0, 0, 0] == 0 and tiled[0, 5, 0] == 40 and tiled[4, 0, 0] == 120 and tiled[7, 14, 0] == 200


def test_camera_video_and_heatmap(tmp_path):
  frames = np.random.default_rng(0).uniform(0, 255, (3, 6, 8, 8, 3))
  gif = visualization.camera_video(frames, str(tmp_path / "ep.gif"))
  with Image.open(gif) as im:
    assert im.n_frames == 3 and im.size == (24, 16)
  assert visualization.video_keyframes(gif) == 3
  # A keyframe that changed nothing: GIF merges the identical frames, the duration keeps the count.
  still = visualization.camera_video(frames[[0, 0, 1, 2, 2]], str(tmp_path / "still.gif"))
  with Image.open(still) as im:
    assert im.n_frames == 3
  assert visualization.video_keyframes(still) == 5
  v = 8
  voxels = np.zeros((v, v, v, 10))
  voxels[2, 3, 4, -1] = 1
  voxels[2, 3, 4, 3:6] = 200
  logits = np.zeros((2, v, v, v))
  logits[0, 1, 1, 1] = 10
  png = visualization.heatmap_figure(voxels, logits, str(tmp_path / "heat.png"), top_k=5)
  assert os.path.getsize(png) > 1000
  assert not [f for f in os.listdir(tmp_path) if f.startswith(".tmp")]
