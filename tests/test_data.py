"""Demo buffer, multi-task sampler and batch construction.

Most tests use a synthetic dataset in the on-disk demo format (cameras 2 m above the table looking
straight down, so every pixel's world point is known in closed form); one slow test checks real demos.
"""
import math
from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from anybimanual_jax import geometry
from anybimanual_jax import language
from anybimanual_jax.training import augment
from anybimanual_jax.training import data

CAMS = data.CAMERA_NAMES
SIZE = 8
FOVY = 60.0
V, NB = 16, 72


def synthetic_datasets(keyframes=((2, 3, 2), (3, 2, 3)), size=SIZE, seed=0):
    """{task: (episodes, manifest)}; task t, episode e has keyframes[t][e] keyframes. Camera c sits at
    (0.2 + 0.02 c, 0, 2) looking down (-z); depth 1.25 (the table, z = 0.75) with a raised square
    (depth 1.0 - 0.05 t) in the top-left quarter; one pixel of the last camera has no hit."""
    rng = np.random.default_rng(seed)
    out = {}
    for t, task_keyframes in enumerate(keyframes):
        episodes = []
        for e, T in enumerate(task_keyframes):
            depth = np.full((T + 1, 6, size, size), 1.25, np.float32)
            depth[:, :, : size // 2, : size // 2] = 1.0 - 0.05 * t
            depth[:, 5, 0, 0] = 0.0
            pos = np.tile(np.array([0.2, 0.0, 2.0], np.float32), (T + 1, 6, 1))
            pos[:, :, 0] += 0.02 * np.arange(6)
            actions = np.zeros((T, 2, 9), np.float32)
            actions[..., :3] = rng.uniform([-0.2, -0.4, 0.8], [0.6, 0.4, 1.2], (T, 2, 3))
            actions[..., 3:7] = geometry.normalize_quaternion(rng.normal(size=(T, 2, 4)))
            actions[..., 7:9] = rng.integers(0, 2, (T, 2, 2))
            arrays = dict(
                rgb=rng.integers(0, 256, (T + 1, 6, size, size, 3)).astype(np.uint8),
                depth=depth.astype(np.float16), camera_pos=pos,
                camera_mat=np.tile(np.eye(3, dtype=np.float32), (T + 1, 6, 1, 1)),
                proprio=rng.uniform(-1, 1, (T + 1, 2, 4)).astype(np.float32), actions=actions)
            episodes.append(SimpleNamespace(arrays=arrays, instruction=f"do task {t} way {e % 2}",
                                            variation=e % 2))
        manifest = {"task": f"task{t}", "camera": {"names": list(CAMS), "height": size, "width": size,
                                                   "fovy": [FOVY] * 6}}
        out[f"task{t}"] = (episodes, manifest)
    return out


def fake_cache(texts, width=384, max_len=77, seed=0):
    """An EmbeddingCache of random token embeddings (no text encoder needed)."""
    rng = np.random.default_rng(seed)
    n = len(texts)
    mask = np.arange(max_len)[None, :] < (np.arange(n)[:, None] % 5 + 3)
    tokens = rng.normal(size=(n, max_len, width)).astype(np.float32) * mask[..., None]
    return language.EmbeddingCache("fake", width, max_len, tuple(texts), tokens, mask,
                                   rng.normal(size=(n, width)).astype(np.float32))


def instructions(datasets):
    return sorted({e.instruction for eps, _ in datasets.values() for e in eps})


@pytest.fixture(scope="module")
def datasets():
    return synthetic_datasets()


@pytest.fixture(scope="module")
def cache(datasets):
    return fake_cache(instructions(datasets) + ["unused text"])


@pytest.fixture(scope="module")
def buffer(datasets, cache):
    return data.build_buffer(datasets, cache)


@pytest.fixture(scope="module")
def batch_fns():
    """Jitted make_batch without / with augmentation (V = 16)."""
    cfg = data.DataConfig()
    def make(aug):
        return jax.jit(lambda buf, idx, rng: data.make_batch(
            buf, idx, rng, voxel_size=V, num_rotation_bins=NB, data_config=cfg, augment_config=aug))
    return make(augment.AugmentConfig(enabled=False)), make(augment.AugmentConfig())


def test_buffer_layout(buffer, datasets, cache):
    n = sum(ep.arrays["actions"].shape[0] for eps, _ in datasets.values() for ep in eps)
    assert buffer.num_samples == n == 15
    assert buffer.rgb.shape == (n, 6, SIZE, SIZE, 3) and buffer.rgb.dtype == jnp.uint8
    assert buffer.depth.shape == (n, 6, SIZE, SIZE) and buffer.depth.dtype == jnp.float16
    assert buffer.camera_mat.shape == (n, 6, 3, 3) and buffer.proprio.shape == (n, 2, 4)
    assert buffer.action.shape == (n, 2, 9) and buffer.lang_tokens.shape == (4, 77, 384)
    assert buffer.tasks == ("task0", "task1") and buffer.fovy == (FOVY,) * 6
    np.testing.assert_array_equal(buffer.task_start, [0, 7])
    np.testing.assert_array_equal(buffer.task_count, [7, 8])
    # Row r = (task, episode, keyframe k): observation frame k and action k of that episode.
    for r in range(n):
        t, e, k = int(buffer.task_id[r]), int(buffer.episode[r]), int(buffer.keyframe[r])
        ep = datasets[f"task{t}"][0][e]
        np.testing.assert_array_equal(buffer.rgb[r], ep.arrays["rgb"][k])
        np.testing.assert_array_equal(buffer.proprio[r], ep.arrays["proprio"][k])
        np.testing.assert_array_equal(buffer.action[r], ep.arrays["actions"][k])
        assert buffer.instructions[int(buffer.lang_index[r])] == ep.instruction
    tokens, mask, _ = cache.lookup(list(buffer.instructions))
    np.testing.assert_array_equal(buffer.lang_tokens, tokens)
    np.testing.assert_array_equal(buffer.lang_mask, mask)
    assert buffer.describe()["tasks"] == {"task0": 7, "task1": 8}


def test_camera_subset_and_episode_limit(datasets, cache):
    buf = data.build_buffer(datasets, cache, cameras=("wrist_right", "front"), max_episodes=1)
    assert buf.cameras == ("wrist_right", "front") and buf.rgb.shape[1] == 2
    ep = datasets["task0"][0][0]
    np.testing.assert_array_equal(buf.rgb[0, 0], ep.arrays["rgb"][0, 5])
    np.testing.assert_array_equal(buf.depth[0, 1], ep.arrays["depth"][0, 0])
    np.testing.assert_array_equal(buf.task_count, [2, 3])


def test_missing_instruction_is_named(datasets):
    cache = fake_cache(instructions(datasets)[1:])
    with pytest.raises(language.MissingTextError, match="do task 0 way 0"):
        data.build_buffer(datasets, cache)


def _variant(datasets, change):
    out = {k: (list(eps), dict(m, camera=dict(m["camera"]))) for k, (eps, m) in datasets.items()}
    change(out)
    return out


def _bad_actions(d):
    ep = d["task1"][0][0]
    arrays = dict(ep.arrays, actions=ep.arrays["actions"][..., :7])
    d["task1"][0][0] = SimpleNamespace(arrays=arrays, instruction=ep.instruction)


@pytest.mark.parametrize("change, kwargs, match", [
    (lambda d: None, dict(cameras=("front", "nose")), r"cameras \['nose'\] are not in the demos"),
    (lambda d: d["task1"][1]["camera"].update(fovy=[45.0] * 6), {}, "same camera setup"),
    (lambda d: d["task1"][0].clear(), {}, "task 'task1' has no episodes"),
    (_bad_actions, {}, r"task 'task1' episode 0: expected actions \[T, 2, 9\]"),
    (lambda d: d["task0"][0].__setitem__(0, SimpleNamespace(arrays={}, instruction="x")), {},
     "missing arrays"),
    (lambda d: d.clear(), {}, "no tasks given"),
])
def test_bad_datasets(datasets, cache, change, kwargs, match):
    with pytest.raises(ValueError, match=match):
        data.build_buffer(_variant(datasets, change), cache, **kwargs)


def test_sampler_is_uniform_over_tasks_then_keyframes(cache):
    unbalanced = synthetic_datasets(keyframes=((2,), (3, 3, 3, 3, 3)))
    buf = data.build_buffer(unbalanced, cache)
    idx = np.asarray(jax.jit(lambda k: data.sample_indices(k, buf, 20000))(jax.random.key(0)))
    task = np.asarray(buf.task_id)[idx]
    assert abs(task.mean() - 0.5) < 0.02              # tasks equally likely (2 vs 15 samples)
    counts = np.bincount(idx, minlength=buf.num_samples)
    np.testing.assert_allclose(counts[:2] / (task == 0).sum(), 1 / 2, atol=0.03)
    np.testing.assert_allclose(counts[2:] / (task == 1).sum(), 1 / 15, atol=0.01)


def test_batch_targets_and_inputs(buffer, batch_fns):
    idx = jnp.array([0, 3, 8, 14], jnp.int32)
    batch = jax.device_get(batch_fns[0](buffer, idx, jax.random.key(0)))
    action = np.asarray(buffer.action)[np.asarray(idx)]                    # [B, 2, 9]
    bounds = geometry.SCENE_BOUNDS
    want_index = np.asarray(geometry.point_to_voxel_index(action[..., :3], bounds, V))
    want_bins = np.asarray(geometry.quaternion_to_discrete_euler(action[..., 3:7], 5))
    np.testing.assert_array_equal(batch.action.translation_index, want_index.swapaxes(0, 1))
    np.testing.assert_array_equal(batch.action.rotation_bins, want_bins.swapaxes(0, 1))
    np.testing.assert_array_equal(batch.action.gripper_open, action[..., 7].T.astype(int))
    np.testing.assert_array_equal(batch.action.ignore_collisions, action[..., 8].T.astype(int))
    assert batch.action.translation_index.shape == (2, 4, 3)          # arm axis first, 0 = right
    proprio = np.asarray(buffer.proprio)[np.asarray(idx)]
    np.testing.assert_array_equal(batch.obs.proprio, np.concatenate([proprio[:, 0], proprio[:, 1]], -1))
    rows = np.asarray(buffer.lang_index)[np.asarray(idx)]
    np.testing.assert_array_equal(batch.obs.lang_tokens, np.asarray(buffer.lang_tokens)[rows])
    np.testing.assert_array_equal(batch.obs.lang_mask, np.asarray(buffer.lang_mask)[rows])
    np.testing.assert_array_equal(batch.task_id, np.asarray(buffer.task_id)[np.asarray(idx)])
    # The voxel grid holds the table (z = 0.75) and the raised square (z = 1.0 for task 0, 1.05 for
    # task 1); every occupied voxel's mean z is one of these.
    occ = batch.obs.voxels[..., 9] > 0
    z = batch.obs.voxels[..., 2][occ]
    assert occ.sum() > 0
    assert np.all(np.min(np.abs(z[:, None] - np.array([0.75, 1.0, 1.05])[None]), axis=1) < 1e-3)
    # Independent pinhole check of one pixel: camera 0 of row 0, pixel (row 0, col 7).
    h = math.tan(math.radians(FOVY) / 2)
    x = 0.2 + (2 * (7 + 0.5) / SIZE - 1) * h * 1.25
    y = (1 - 2 * 0.5 / SIZE) * h * 1.25
    ijk = np.asarray(geometry.point_to_voxel_index(np.array([x, y, 0.75]), bounds, V))
    assert batch.obs.voxels[0, ijk[0], ijk[1], ijk[2], 9] == 1.0
    np.testing.assert_allclose(batch.obs.voxels[0, ijk[0], ijk[1], ijk[2], 2], 0.75, atol=1e-3)


def test_augmented_batch(buffer, batch_fns):
    idx = jnp.arange(8, dtype=jnp.int32) % buffer.num_samples
    plain = jax.device_get(batch_fns[0](buffer, idx, jax.random.key(1)))
    aug = jax.device_get(batch_fns[1](buffer, idx, jax.random.key(1)))
    spec = data.batch_spec(buffer, 8, voxel_size=V, num_rotation_bins=NB, data_config=data.DataConfig(),
                           augment_config=augment.AugmentConfig())
    for got, want in zip(jax.tree_util.tree_leaves(aug), jax.tree_util.tree_leaves(spec)):
        assert got.shape == want.shape and got.dtype == want.dtype
    assert np.all((aug.action.translation_index >= 0) & (aug.action.translation_index < V))
    assert np.any(aug.action.translation_index != plain.action.translation_index)
    assert np.any(aug.obs.voxels[..., 9] != plain.obs.voxels[..., 9])
    np.testing.assert_array_equal(aug.action.gripper_open, plain.action.gripper_open)
    np.testing.assert_array_equal(aug.obs.proprio, plain.obs.proprio)
    assert bool(np.isfinite(aug.obs.voxels).all())


def test_per_sample_voxelize_is_identical(buffer, batch_fns):
    idx = jnp.array([1, 5, 9, 13], jnp.int32)
    per_sample = jax.jit(lambda buf, i, rng: data.make_batch(
        buf, i, rng, voxel_size=V, num_rotation_bins=NB, data_config=data.DataConfig(),
        augment_config=augment.AugmentConfig(enabled=False), per_sample_voxelize=True))
    a = per_sample(buffer, idx, jax.random.key(0))
    b = batch_fns[0](buffer, idx, jax.random.key(0))
    np.testing.assert_allclose(a.obs.voxels, b.obs.voxels, atol=1e-6)


def test_check_buffer(buffer):
    data.check_buffer(buffer, data.DataConfig(), 384, 77)
    with pytest.raises(ValueError, match="differ from data.cameras"):
        data.check_buffer(buffer, data.DataConfig(cameras=("front",)), 384, 77)
    with pytest.raises(ValueError, match="model.lang_len=77, model.lang_dim=512"):
        data.check_buffer(buffer, data.DataConfig(), 512, 77)


@pytest.mark.parametrize("kwargs, match", [
    (dict(cameras=()), "at least one camera"),
    (dict(cameras=("front", "left_eye")), r"unknown cameras \['left_eye'\]"),
    (dict(cameras=("front", "front")), "duplicates"),
    (dict(bounds=(0, 0, 0, 1, 1)), "6 finite numbers"),
    (dict(bounds=(0, 0, 0, 1, -1, 1)), "min < max"),
    (dict(max_episodes=-1), "max_episodes must be an int >= 0"),
])
def test_bad_data_config(kwargs, match):
    with pytest.raises(ValueError, match=match):
        data.DataConfig(**kwargs)


@pytest.mark.slow
def test_real_demos_point_cloud(tiny_demos):
    """Real demos: depth -> world points puts the table top at z = 0.75 and the targets in bounds."""
    cache = fake_cache(sorted({e.instruction for eps, _ in tiny_demos.values() for e in eps}))
    buf = data.build_buffer(tiny_demos, cache)
    assert buf.tasks == tuple(tiny_demos) and buf.num_samples == sum(
        e.num_keyframes for eps, _ in tiny_demos.values() for e in eps)
    cam = buf.cameras.index("overhead")
    points, valid = jax.jit(jax.vmap(lambda d, p, m: data.sample_points(d, p, m, buf.fovy)))(
        buf.depth.astype(jnp.float32), buf.camera_pos, buf.camera_mat)
    z = np.asarray(points[:, cam, ..., 2])[np.asarray(valid[:, cam])]
    assert np.mean(np.abs(z - 0.75) < 0.01) > 0.3, "the overhead camera should mostly see the table"
    inside = np.asarray(geometry.points_in_bounds(buf.action[..., :3], geometry.SCENE_BOUNDS))
    assert inside.all()
