"""PerAct / PerAct2 / PerAct-LF: shapes, NaNs, dropout, bf16, parameter counts, configs, a train step.

Everything runs on the `tiny` config (V=16); the paper config is only traced through `jax.eval_shape`.
Compiled functions and initialised params are shared through session-scoped fixtures.
"""
import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from anybimanual_jax.models import config as config_lib
from anybimanual_jax.models import peract
from anybimanual_jax.models import peract2
from anybimanual_jax.training import losses

B = 2
PERACT2_REFERENCE_PARAMS = 66.2e6   # official PerAct2 paper config (DESIGN.md)


@pytest.fixture(scope="session")
def cfg():
    return config_lib.PerActConfig.tiny()


@pytest.fixture(scope="session")
def obs1(cfg):
    return config_lib.example_observation(cfg, B, num_arms=1)


@pytest.fixture(scope="session")
def obs2(cfg):
    return config_lib.example_observation(cfg, B, num_arms=2, rng=jax.random.PRNGKey(1))


def _key(seed):
    # 'rbg' keys: the threefry initialisers take ~4x longer to compile on CPU.
    return jax.random.key(seed, impl="rbg")


def _init(model, obs, seed=0):
    return jax.jit(model.init)(_key(seed), obs)["params"]


@pytest.fixture(scope="session")
def peract_model(cfg, obs1):
    model = peract.PerAct(cfg)
    return model, _init(model, obs1), jax.jit(model.apply, static_argnames="deterministic")


@pytest.fixture(scope="session")
def peract2_model(cfg, obs2):
    model = peract2.PerAct2(cfg)
    return model, _init(model, obs2), jax.jit(model.apply, static_argnames="deterministic")


@pytest.fixture(scope="session")
def lf_model(cfg, obs2):
    model = peract2.PerActLF(cfg)
    return model, _init(model, obs2), jax.jit(model.apply, static_argnames="deterministic")


def _expected_shapes(cfg, lead):
    v, nb = cfg.voxel_size, cfg.num_rotation_bins
    return config_lib.QOutputs(lead + (v, v, v), lead + (3, nb), lead + (2,), lead + (2,))


def _check_outputs(out, cfg, lead):
    for x, shape in zip(out, _expected_shapes(cfg, lead)):
        assert x.shape == shape and x.dtype == jnp.float32
        assert bool(jnp.isfinite(x).all())


def _random_action(cfg, seed, lead=(B,)):
    k = jax.random.split(jax.random.PRNGKey(seed), 4)
    return config_lib.Action(
        translation_index=jax.random.randint(k[0], lead + (3,), 0, cfg.voxel_size),
        rotation_bins=jax.random.randint(k[1], lead + (3,), 0, cfg.num_rotation_bins),
        gripper_open=jax.random.randint(k[2], lead, 0, 2),
        ignore_collisions=jax.random.randint(k[3], lead, 0, 2))


# ---- shapes -----------------------------------------------------------------------------------------
def test_peract_shapes(cfg, obs1, peract_model):
    model, params, apply = peract_model
    abstract = jax.eval_shape(model.apply, {"params": params}, obs1)
    assert tuple(x.shape for x in abstract) == _expected_shapes(cfg, (B,))
    _check_outputs(apply({"params": params}, obs1), cfg, (B,))


def test_peract2_shapes(cfg, obs2, peract2_model):
    model, params, apply = peract2_model
    abstract = jax.eval_shape(model.apply, {"params": params}, obs2)
    assert tuple(x.shape for x in abstract) == _expected_shapes(cfg, (2, B))
    out = apply({"params": params}, obs2)
    _check_outputs(out, cfg, (2, B))
    # the two arms have their own heads: outputs differ
    assert not np.allclose(out.rotation[0], out.rotation[1])
    assert params["latents"].shape == (cfg.num_latents, cfg.latent_dim)
    assert {"right_latents", "left_latents", "joint", "right_heads", "left_heads",
            "upsampler"} <= set(params)


def test_peract_lf_shapes_and_leader_conditioning(cfg, obs2, lf_model):
    model, params, apply = lf_model
    action_a, action_b = _random_action(cfg, 0), _random_action(cfg, 1)
    abstract = jax.eval_shape(model.apply, {"params": params}, obs2, action_a)
    assert tuple(x.shape for x in abstract) == _expected_shapes(cfg, (2, B))
    out_a = apply({"params": params}, obs2, action_a)
    out_b = apply({"params": params}, obs2, action_b)
    _check_outputs(out_a, cfg, (2, B))
    np.testing.assert_allclose(out_a.translation[0], out_b.translation[0])   # leader unaffected
    assert not np.allclose(out_a.rotation[1], out_b.rotation[1])             # follower conditioned
    # follower proprio = left proprio (low_dim) + the encoded leader action (8)
    assert params["follower"]["encoder"]["proprio"]["kernel"].shape[0] == (
        cfg.low_dim + config_lib.LEADER_ACTION_DIM)


def test_peract_lf_test_time_uses_greedy_leader(cfg, obs2, lf_model):
    _, params, apply = lf_model
    out = apply({"params": params}, obs2, None)
    _check_outputs(out, cfg, (2, B))
    greedy = peract.greedy_action(peract.select_arm(out, config_lib.RIGHT))
    explicit = apply({"params": params}, obs2, greedy)
    np.testing.assert_allclose(out.rotation, explicit.rotation, rtol=1e-5, atol=1e-5)


def test_encode_leader_action(cfg):
    action = config_lib.Action(jnp.array([[0, cfg.voxel_size - 1, 5]]), jnp.array([[0, 71, 36]]),
                               jnp.array([1]), jnp.array([0]))
    enc = peract2.encode_leader_action(action, cfg)
    expected = [-1, 1, 5 / 15 * 2 - 1, -1, 1, 36 / 71 * 2 - 1, 1, -1]
    np.testing.assert_allclose(enc[0], expected, rtol=1e-5, atol=1e-6)


def test_greedy_action():
    v = 3
    trans = jnp.zeros((2, v, v, v)).at[0, 2, 0, 1].set(5.0).at[1, 0, 1, 2].set(5.0)
    rot = jnp.zeros((2, 3, 4)).at[:, 0, 3].set(1.0).at[:, 1, 1].set(1.0).at[:, 2, 2].set(1.0)
    out = config_lib.QOutputs(trans, rot, jnp.array([[0.0, 1.0], [1.0, 0.0]]),
                              jnp.array([[1.0, 0.0], [0.0, 1.0]]))
    a = peract.greedy_action(out)
    np.testing.assert_array_equal(a.translation_index, [[2, 0, 1], [0, 1, 2]])
    np.testing.assert_array_equal(a.rotation_bins, [[3, 1, 2], [3, 1, 2]])
    np.testing.assert_array_equal(a.gripper_open, [1, 0])
    np.testing.assert_array_equal(a.ignore_collisions, [0, 1])


# ---- dropout, masking, precision -------------------------------------------------------------------
def test_dropout_deterministic_flag(cfg, obs1, peract_model):
    _, params, apply = peract_model
    v = {"params": params}
    det1, det2 = apply(v, obs1), apply(v, obs1, deterministic=True)
    np.testing.assert_array_equal(det1.translation, det2.translation)
    rng = lambda s: {"dropout": _key(s)}
    s1 = apply(v, obs1, deterministic=False, rngs=rng(1))
    s1b = apply(v, obs1, deterministic=False, rngs=rng(1))
    s2 = apply(v, obs1, deterministic=False, rngs=rng(2))
    np.testing.assert_array_equal(s1.translation, s1b.translation)
    assert not np.allclose(s1.translation, s2.translation)
    assert not np.allclose(s1.translation, det1.translation)


def test_dropout_on_attention_probs(cfg, obs1, peract_model):
    _, params, _ = peract_model
    model = peract.PerAct(cfg.replace(dropout_on_attention_probs=True))
    apply = jax.jit(model.apply, static_argnames="deterministic")
    rng = lambda s: {"dropout": _key(s)}
    s1 = apply({"params": params}, obs1, deterministic=False, rngs=rng(1))
    s2 = apply({"params": params}, obs1, deterministic=False, rngs=rng(2))
    _check_outputs(s1, cfg, (B,))
    assert not np.allclose(s1.translation, s2.translation)


def test_language_padding_is_masked(cfg, obs1, peract_model):
    _, params, apply = peract_model
    noisy = obs1.lang_tokens + 10.0 * (~obs1.lang_mask)[..., None]   # change padding tokens only
    out = apply({"params": params}, obs1)
    out_noisy = apply({"params": params}, obs1._replace(lang_tokens=noisy))
    np.testing.assert_allclose(out.translation, out_noisy.translation, rtol=1e-4, atol=1e-4)
    real = obs1.lang_tokens + 10.0 * obs1.lang_mask[..., None]
    assert not np.allclose(out.translation, apply({"params": params},
                                                  obs1._replace(lang_tokens=real)).translation)


def test_bf16_compute_keeps_float32_params(cfg, obs2, peract2_model):
    _, params, apply = peract2_model
    model = peract2.PerAct2(cfg.replace(dtype=jnp.bfloat16))
    abstract = peract.abstract_params(model, obs2)
    dtypes = {x.dtype for x in jax.tree_util.tree_leaves(abstract)}
    assert dtypes == {jnp.dtype(jnp.float32)}
    assert jax.tree_util.tree_structure(abstract) == jax.tree_util.tree_structure(params)
    out = jax.jit(model.apply)({"params": params}, obs2)
    _check_outputs(out, cfg, (2, B))
    ref = apply({"params": params}, obs2)
    corr = np.corrcoef(np.ravel(out.translation), np.ravel(ref.translation))[0, 1]
    assert corr > 0.95


# ---- layers ------------------------------------------------------------------------------------------
def test_patch_unembed_is_a_transposed_conv():
    x = np.random.default_rng(0).normal(size=(2, 3, 2, 3, 5)).astype(np.float32)
    params = {"kernel": np.random.default_rng(1).normal(size=(2, 2, 2, 5, 4)).astype(np.float32),
              "bias": np.random.default_rng(2).normal(size=(4,)).astype(np.float32)}
    conv_t = nn.ConvTranspose(4, (2, 2, 2), strides=(2, 2, 2), padding="VALID")
    flipped = {"kernel": params["kernel"][::-1, ::-1, ::-1], "bias": params["bias"]}

    @jax.jit
    def both(params, flipped, x):
        return (peract.PatchUnembed(4, 2).apply({"params": params}, x),
                conv_t.apply({"params": flipped}, x))

    y, y_ref = both(params, flipped, x)
    np.testing.assert_allclose(y, y_ref, rtol=1e-5, atol=1e-5)
    # y[2n + i] = x[n] @ kernel[i] + bias
    np.testing.assert_allclose(y[1, 3, 1, 4], x[1, 1, 0, 2] @ params["kernel"][1, 1, 0]
                               + params["bias"], rtol=1e-5, atol=1e-5)


def test_spatial_softmax_finds_peaks():
    x = jnp.zeros((1, 5, 4, 3, 2)).at[0, 4, 0, 1, 0].set(1.0).at[0, 0, 3, 2, 1].set(1.0)
    kp = peract.spatial_softmax_3d(x, 0.01).reshape(2, 3)
    np.testing.assert_allclose(kp, [[1.0, -1.0, 0.0], [-1.0, 1.0, 1.0]], atol=1e-3)


def test_upsample_and_padding_variants(cfg, obs1):
    variant = cfg.replace(upsample="trilinear", conv_padding="replicate")
    model = peract.PerAct(variant)
    abstract = peract.abstract_params(model, obs1)
    assert "up_conv0" in abstract["upsampler"] and "up" not in abstract["upsampler"]
    init_apply = jax.jit(lambda key, obs: model.apply(model.init(key, obs), obs))  # one compile
    _check_outputs(init_apply(_key(0), obs1), cfg, (B,))


class _WideTokenWrapper(nn.Module):
    """What the AnyBimanual wrapper needs: PerAct's parts with 2x-wide tokens and 2x language."""
    config: config_lib.PerActConfig

    @nn.compact
    def __call__(self, obs):
        c = self.config
        net = peract.PerAct(c, lang_len=2 * c.lang_len, name="peract")
        enc = net.encode_voxels(obs.voxels, obs.proprio)
        lang = net.embed_language(obs.lang_tokens)
        lang2 = jnp.concatenate([lang, lang], axis=1)
        narrow = net.add_positions(jnp.concatenate([lang2, enc.tokens], axis=1))
        seq = jnp.concatenate([narrow, jnp.concatenate([lang2, 2 * enc.tokens], 1)], axis=-1)
        latents = net.perceive(seq)
        return net.decode(seq, latents, enc, num_lang=lang2.shape[1])


def test_perceiver_parts_accept_wide_tokens(cfg, obs1):
    model = _WideTokenWrapper(cfg)
    abstract = peract.abstract_params(model, obs1)["peract"]
    assert abstract["pos_encoding"].shape == (2 * cfg.lang_len + cfg.num_voxel_tokens, cfg.token_dim)
    assert abstract["decoder_attn"]["to_out"]["kernel"].shape[1] == 2 * cfg.token_dim
    assert abstract["perceiver"]["cross_attn"]["to_kv"]["kernel"].shape[0] == 2 * cfg.token_dim
    out = jax.eval_shape(lambda p: model.apply({"params": p}, obs1), {"peract": abstract})
    assert tuple(x.shape for x in out) == _expected_shapes(cfg, (B,))


# ---- parameter counts ---------------------------------------------------------------------------------
def test_paper_parameter_counts():
    cfg = config_lib.PerActConfig.paper()
    spec1 = config_lib.observation_spec(cfg, 1, num_arms=1)
    spec2 = config_lib.observation_spec(cfg, 1, num_arms=2)
    n_peract = peract.param_count(peract.abstract_params(peract.PerAct(cfg), spec1))
    n_peract2 = peract.param_count(peract.abstract_params(peract2.PerAct2(cfg), spec2))
    print(f"\npaper PerAct {n_peract:,}  PerAct2 {n_peract2:,} (reference 66.2M, "
          f"{100 * (n_peract2 / PERACT2_REFERENCE_PARAMS - 1):+.2f}%)")
    assert abs(n_peract2 / PERACT2_REFERENCE_PARAMS - 1) < 0.05
    assert abs(n_peract / 33.2e6 - 1) < 0.05   # PerAct paper: 33.2M


def test_reference_layout_parameter_counts_are_exact():
    """With the official layout (conv k5 / trilinear / conv k5 upsampling, CLIP lang_dim 512) the
    counts are the official code's, worked out by hand per module: 66,180,794 and 33,240,669."""
    cfg = config_lib.PerActConfig.paper(upsample="trilinear", lang_dim=512)
    spec1 = config_lib.observation_spec(cfg, 1, num_arms=1)
    spec2 = config_lib.observation_spec(cfg, 1, num_arms=2)
    assert peract.param_count(peract.abstract_params(peract2.PerAct2(cfg), spec2)) == 66_180_794
    assert peract.param_count(peract.abstract_params(peract.PerAct(cfg), spec1)) == 33_240_669


# ---- configs ------------------------------------------------------------------------------------------
@pytest.mark.parametrize("changes, field", [
    (dict(voxel_size=18), "voxel_size"),
    (dict(patch_size=0), "patch_size"),
    (dict(num_latents=0), "num_latents"),
    (dict(depth=-1), "depth"),
    (dict(latent_dim=32.5), "latent_dim"),
    (dict(dropout=1.0), "dropout"),
    (dict(upsample="nearest"), "upsample"),
    (dict(conv_padding="reflect"), "conv_padding"),
    (dict(attention_impl="flash"), "attention_impl"),
    (dict(attention_impl="cudnn"), "attention_impl"),   # cudnn needs bf16/fp16
    (dict(dtype=jnp.int8), "dtype"),
    (dict(in_channels=7), "in_channels"),               # rgb normalisation needs 10 channels
])
def test_bad_config_raises(changes, field):
    with pytest.raises(ValueError, match=field):
        config_lib.PerActConfig.tiny(**changes)


def test_peract2_needs_even_latents(obs2):
    model = peract2.PerAct2(config_lib.PerActConfig.tiny(num_latents=7))
    with pytest.raises(ValueError, match="num_latents"):
        peract.abstract_params(model, obs2)


def test_config_variants():
    for name in ("tiny", "small", "paper"):
        c = getattr(config_lib.PerActConfig, name)()
        assert c.voxel_size % c.patch_size == 0 and c.token_dim == 2 * c.stem_dim
    p = config_lib.PerActConfig.paper()
    assert (p.voxel_size, p.num_latents, p.latent_dim, p.depth, p.num_voxel_tokens) == (
        100, 2048, 512, 6, 8000)
    assert config_lib.PerActConfig.tiny(lang_dim=512).lang_dim == 512


# ---- training sanity -----------------------------------------------------------------------------------
def test_adam_steps_reduce_loss(cfg, obs2, peract2_model):
    model, params, _ = peract2_model
    targets = _random_action(cfg, 3, lead=(2, B))
    opt = optax.adam(3e-3)

    def loss_fn(p, rng):
        out = model.apply({"params": p}, obs2, deterministic=False, rngs={"dropout": rng})
        return losses.bimanual_losses(out, targets)[0]

    @jax.jit
    def step(p, state, rng):
        loss, grads = jax.value_and_grad(loss_fn)(p, rng)
        updates, state = opt.update(grads, state, p)
        return optax.apply_updates(p, updates), state, loss

    state, history = opt.init(params), []
    for i in range(6):
        params, state, loss = step(params, state, _key(i))
        assert np.isfinite(float(loss)), f"loss not finite at step {i}"
        history.append(float(loss))
    assert history[-1] < history[0] - 0.5, history


def test_packed_keys_equal_masked_attention():
    """The cuDNN path (valid keys packed first + key lengths) equals masked attention."""
    from anybimanual_jax.models import perceiver
    rng = np.random.default_rng(0)
    q, key, val = (rng.normal(size=(2, s, 2, 8)).astype(np.float32) for s in (5, 7, 7))
    mask = jnp.array([[1, 0, 1, 1, 0, 1, 1], [0, 0, 1, 1, 1, 1, 1]], bool)

    @jax.jit
    def run(q, key, val, mask):
        ref = perceiver.attend(q, key, val, mask, implementation="xla")
        packed = perceiver.attend(q, key, val, mask, implementation="xla", pack_keys=True)
        dense = jnp.einsum("btnh,bsnh->bnts", q, key) / np.sqrt(8)
        probs = jax.nn.softmax(jnp.where(mask[:, None, None], dense, -1e30), axis=-1)
        return ref, packed, jnp.einsum("bnts,bsnh->btnh", probs, val)

    ref, packed, by_hand = run(q, key, val, mask)
    np.testing.assert_allclose(packed, ref, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(ref, by_hand, rtol=1e-5, atol=1e-5)
