"""Transfer of a unimanual PerAct into AnyBimanual: the mapping and expansions, the baseline row
reproducing PerAct exactly, freezing, mismatched checkpoints, and that every loaded parameter is used.

Tiny configs only; the unimanual checkpoint is a freshly initialised PerAct params pytree (the
transfer works on pytrees, independent of the file format).
"""
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from flax import traverse_util

from anybimanual_jax.models import anybimanual as ab
from anybimanual_jax.models import config as config_lib
from anybimanual_jax.models import peract
from anybimanual_jax.training import losses
from anybimanual_jax.training import transfer

B = 2


def _key(seed):
    return jax.random.key(seed, impl="rbg")


def _flat(tree):
    return traverse_util.flatten_dict(tree)


@pytest.fixture(scope="session")
def cfg():
    return ab.AnyBimanualConfig.tiny()


@pytest.fixture(scope="session")
def inputs(cfg):
    return ab.example_inputs(cfg, B, rng=jax.random.PRNGKey(3))


@pytest.fixture(scope="session")
def unimanual(cfg, inputs):
    obs, _ = inputs
    low = cfg.peract.low_dim
    model = peract.PerAct(cfg.peract)
    return model, jax.jit(model.init)(_key(1), obs._replace(proprio=obs.proprio[:, :low]))["params"]


@pytest.fixture(scope="session")
def full_template(cfg, inputs):
    obs, bank = inputs
    model = ab.AnyBimanual(cfg)
    return jax.jit(lambda k, o, b: model.init(k, o, skill_bank=b))(_key(0), obs, bank)


def test_baseline_row_reproduces_peract(cfg, inputs, unimanual):
    """Without the modules, each arm is the unimanual PerAct on its own proprio, exactly."""
    obs, _ = inputs
    uni_model, uni = unimanual
    c = cfg.with_ablation("baseline")
    template = ab.abstract_variables(c)["params"]
    labels = _flat(transfer.transfer_labels(template, c))
    assert set(labels.values()) == {"copied"}
    params = transfer.load_unimanual(uni, template, c)
    model, low = ab.AnyBimanual(c), c.peract.low_dim

    @jax.jit
    def both(params, uni, obs):
        out, aux = model.apply({"params": params}, obs)
        right = uni_model.apply({"params": uni}, obs._replace(proprio=obs.proprio[:, :low]))
        left = uni_model.apply({"params": uni}, obs._replace(proprio=obs.proprio[:, low:]))
        return out, aux, peract.stack_arms(right, left)

    out, aux, ref = both(params, uni, obs)
    for x, y in zip(out, ref):
        np.testing.assert_allclose(x, y, rtol=1e-5, atol=1e-5)
    assert float(aux["aux_loss"]) == 0.0


@pytest.mark.parametrize("expand", ["duplicate", "zero"])
def test_full_transfer_values(cfg, unimanual, full_template, expand):
    _, uni = unimanual
    template = full_template["params"]
    params = transfer.load_unimanual(uni, template, cfg, expand=expand)
    src, out, tmpl = _flat(uni), _flat(params), _flat(template)
    labels = _flat(transfer.transfer_labels(template, cfg))
    assert jax.tree_util.tree_structure(params) == jax.tree_util.tree_structure(template)
    pc = cfg.peract
    lang, t = pc.lang_len, pc.token_dim
    second = (lambda x: x) if expand == "duplicate" else jnp.zeros_like
    for arm in ("right_arm", "left_arm"):
        for path, label in labels.items():
            if path[0] not in (arm, "skill_manager", "visual_aligner"):
                continue
            if label == "new":
                np.testing.assert_array_equal(out[path], tmpl[path])
                assert path[0] != arm
            elif label == "copied":
                np.testing.assert_array_equal(out[path], src[path[1:]])
        get = lambda *p: out[(arm,) + p]
        pos = src[("pos_encoding",)]
        np.testing.assert_array_equal(get("pos_encoding"),
                                      np.concatenate([pos[:lang], pos[:lang], pos[lang:]]))
        kv = src[("perceiver", "cross_attn", "to_kv", "kernel")]
        np.testing.assert_array_equal(get("perceiver", "cross_attn", "to_kv", "kernel"),
                                      np.concatenate([kv, second(kv)]))
        scale = src[("perceiver", "cross_attn", "norm_context", "scale")]
        np.testing.assert_array_equal(get("perceiver", "cross_attn", "norm_context", "scale"),
                                      np.concatenate([scale, scale]))   # LayerNorm: always duplicated
        q = src[("decoder_attn", "to_q", "kernel")]
        np.testing.assert_array_equal(get("decoder_attn", "to_q", "kernel"),
                                      np.concatenate([q, second(q)]))
        o = src[("decoder_attn", "to_out", "kernel")]
        np.testing.assert_array_equal(get("decoder_attn", "to_out", "kernel"),
                                      np.concatenate([o, o], axis=1))   # outputs: always duplicated
        up = src[("upsampler", "up", "kernel")]
        np.testing.assert_array_equal(get("upsampler", "up", "kernel"),
                                      np.concatenate([up, second(up)], axis=3))
        assert get("heads", "dense0", "kernel").shape[0] == src[("heads", "dense0", "kernel")].shape[0] + 4 * t
    counts = {k: sum(v == k for v in labels.values()) for k in ("copied", "expanded", "new")}
    assert counts["expanded"] == 2 * 11   # pos, norm_context x2, to_kv, norm x2, to_q, to_out x2, up, dense0


@pytest.mark.parametrize("expand", ["duplicate", "zero"])
def test_dense0_rows_follow_the_pooled_features(cfg, unimanual, full_template, expand):
    """dense0's rows for the decoded grid are mapped per channel: with 'zero' the wide head computes
    exactly the unimanual head whatever the new channels hold; with 'duplicate' and equal halves it
    adds the grid contribution once more."""
    _, uni = unimanual
    params = transfer.load_unimanual(uni, full_template["params"], cfg, expand=expand)
    pc = cfg.peract
    k_narrow = np.asarray(uni["heads"]["dense0"]["kernel"])
    k_wide = np.asarray(params["right_arm"]["heads"]["dense0"]["kernel"])
    rng = np.random.default_rng(0)
    n, t = pc.patches_per_side, pc.token_dim
    grid = rng.normal(size=(1, n, n, n, t)).astype(np.float32)
    other = rng.normal(size=grid.shape).astype(np.float32) if expand == "zero" else grid
    stem = rng.normal(size=(1, 4 * pc.stem_dim)).astype(np.float32)
    u = rng.normal(size=(1, 4 * pc.final_dim)).astype(np.float32)
    pooled = lambda g: np.asarray(peract.pooled_features(jnp.asarray(g), 0.01))
    narrow = np.concatenate([stem, pooled(grid), u], axis=1)
    wide = np.concatenate([stem, pooled(np.concatenate([grid, other], axis=-1)), u], axis=1)
    expected = narrow @ k_narrow
    if expand == "duplicate":
        rows = slice(4 * pc.stem_dim, 4 * pc.stem_dim + 4 * t)
        expected = expected + pooled(grid) @ k_narrow[rows]
    np.testing.assert_allclose(wide @ k_wide, expected, rtol=1e-4, atol=1e-4)


def test_peract2_backbone_mapping(cfg, unimanual):
    _, uni = unimanual
    c = cfg.replace(backbone="peract2")
    template = ab.abstract_variables(c)["params"]
    params = transfer.load_unimanual(uni, template, c)    # new leaves stay abstract here
    bb, src = params["backbone"], uni
    np.testing.assert_array_equal(bb["latents"], src["perceiver"]["latents"])
    for arm in ("right", "left"):
        kv = src["perceiver"]["cross_attn"]["to_kv"]["kernel"]
        np.testing.assert_array_equal(bb[f"{arm}_cross_attn"]["to_kv"]["kernel"],
                                      np.concatenate([kv, kv]))
        np.testing.assert_array_equal(bb[f"{arm}_latents"]["cross_ff"]["proj_in"]["kernel"],
                                      src["perceiver"]["cross_ff"]["proj_in"]["kernel"])
        np.testing.assert_array_equal(
            bb[f"{arm}_latents"]["layers"]["layer_0"]["attn"]["to_q"]["kernel"],
            src["perceiver"]["layers"]["layer_0"]["attn"]["to_q"]["kernel"])
        np.testing.assert_array_equal(bb[f"{arm}_heads"]["out"]["kernel"],
                                      src["heads"]["out"]["kernel"])
    prop = src["encoder"]["proprio"]["kernel"]            # [low_dim, s] -> [2 low_dim, s]
    np.testing.assert_array_equal(bb["encoder"]["proprio"]["kernel"], np.concatenate([prop, prop]))
    assert isinstance(bb["joint"]["attn"]["to_q"]["kernel"], jax.ShapeDtypeStruct)   # new
    labels = _flat(transfer.transfer_labels(template, c))
    assert {v for p, v in labels.items() if p[:2] == ("backbone", "joint")} == {"new"}


def test_peract2_from_unimanual(cfg, unimanual):
    """"PerAct2 + pretraining": a PerActConfig target maps a PerAct onto PerAct2 (shared encoder
    cross-attention <- the PerAct one; per-arm stacks, decoders and heads <- PerAct's; joint new)."""
    from anybimanual_jax.models import peract2
    _, uni = unimanual
    pc = cfg.peract
    template = peract.abstract_params(peract2.PerAct2(pc), config_lib.observation_spec(pc, 1, num_arms=2))
    for expand in ("duplicate", "zero"):
        params = transfer.load_unimanual(uni, template, pc, expand=expand)
        assert set(params) == set(template)
        np.testing.assert_array_equal(params["cross_attn"]["to_kv"]["kernel"],
                                      uni["perceiver"]["cross_attn"]["to_kv"]["kernel"])
        np.testing.assert_array_equal(params["latents"], uni["perceiver"]["latents"])
        np.testing.assert_array_equal(params["pos_encoding"], uni["pos_encoding"])
        for arm in ("right", "left"):
            np.testing.assert_array_equal(params[f"{arm}_latents"]["cross_ff"]["proj_in"]["kernel"],
                                          uni["perceiver"]["cross_ff"]["proj_in"]["kernel"])
            np.testing.assert_array_equal(params[f"{arm}_decoder_attn"]["to_q"]["kernel"],
                                          uni["decoder_attn"]["to_q"]["kernel"])
            np.testing.assert_array_equal(params[f"{arm}_heads"]["dense0"]["kernel"],
                                          uni["heads"]["dense0"]["kernel"])
        prop = np.asarray(uni["encoder"]["proprio"]["kernel"])
        second = prop if expand == "duplicate" else np.zeros_like(prop)
        np.testing.assert_array_equal(params["encoder"]["proprio"]["kernel"], np.concatenate([prop, second]))
        assert isinstance(params["joint"]["attn"]["to_q"]["kernel"], jax.ShapeDtypeStruct)   # new
    labels = _flat(transfer.transfer_labels(template, pc))
    assert {p[0] for p, v in labels.items() if v == "new"} == {"joint"}
    assert [p for p, v in labels.items() if v == "expanded"] == [("encoder", "proprio", "kernel")]
    other = config_lib.PerActConfig.tiny(final_dim=16)
    big = peract.abstract_params(peract2.PerAct2(other), config_lib.observation_spec(other, 1, num_arms=2))
    with pytest.raises(ValueError, match=r"unimanual checkpoint parameter \S+ has shape .*PerActConfig"):
        transfer.load_unimanual(uni, big, other)


@pytest.mark.parametrize("other, path, shapes", [
    (dict(voxel_size=20), "pos_encoding", r"\(202, 16\).*\(218, 16\)"),     # other V: 125 tokens
    (dict(stem_dim=16), "encoder/patchify/bias", r"\(16,\).*\(8,\)"),      # other width
    (dict(lang_dim=512), "lang_proj/kernel", r"\(512, 16\).*\(384, 16\)"),  # other text encoder
])
def test_mismatched_checkpoint_names_the_parameter(cfg, other, path, shapes):
    pc = config_lib.PerActConfig.tiny(**other)
    src = peract.abstract_params(peract.PerAct(pc), config_lib.observation_spec(pc, 1))
    template = ab.abstract_variables(cfg)["params"]
    with pytest.raises(ValueError, match=f"parameter {path} has shape {shapes}"):
        transfer.load_unimanual(src, template, cfg)


def test_wrong_kind_of_checkpoint_raises(cfg, unimanual):
    _, uni = unimanual
    template = ab.abstract_variables(cfg)["params"]
    missing = {k: v for k, v in uni.items() if k != "heads"}
    with pytest.raises(ValueError, match="no parameter heads/"):
        transfer.load_unimanual(missing, template, cfg)
    extra = {**uni, "follower": {"kernel": jnp.zeros(3)}}
    with pytest.raises(ValueError, match="follower/kernel is not used"):
        transfer.load_unimanual(extra, template, cfg)
    with pytest.raises(ValueError, match="expand"):
        transfer.load_unimanual(uni, template, cfg, expand="mean")


def test_freezing(cfg, unimanual, full_template):
    _, uni = unimanual
    params = transfer.load_unimanual(uni, full_template["params"], cfg)
    labels = _flat(transfer.transfer_labels(params, cfg))
    masks = {f: _flat(transfer.trainable_mask(params, cfg, f)) for f in ("none", "loaded", "copied")}
    assert all(masks["none"].values())
    for path, label in labels.items():
        assert masks["loaded"][path] == (label == "new"), path
        assert masks["copied"][path] == (label != "copied"), path
        if path[0] in ("skill_manager", "visual_aligner"):
            assert masks["loaded"][path]
    with pytest.raises(ValueError, match="freeze"):
        transfer.trainable_mask(params, cfg, "all")
    # frozen leaves get zero updates (also under weight decay) and no optimizer state
    tx = transfer.freeze_optimizer(optax.adamw(1e-3, weight_decay=0.1), params, cfg, "loaded")
    state = tx.init(params)
    grads = jax.tree_util.tree_map(jnp.ones_like, params)
    updates, _ = tx.update(grads, state, params)
    for path, u in _flat(updates).items():
        moved = float(jnp.abs(u).max()) > 0
        assert moved == masks["loaded"][path], path
    n_state = sum(x.size for x in jax.tree_util.tree_leaves(state))
    n_trainable = sum(x.size for p, x in _flat(params).items() if masks["loaded"][p])
    assert n_state < 2 * n_trainable + 100 < 2 * peract.param_count(params)


def test_every_loaded_parameter_is_used(cfg, inputs, unimanual, full_template):
    """The reverse check: every parameter loaded from the checkpoint (copied or expanded) gets a
    gradient from the training loss, i.e. takes part in the forward pass. (The translation conv's
    bias cannot: the voxel softmax is invariant to a constant shift.)"""
    obs, _ = inputs
    _, uni = unimanual
    params = transfer.load_unimanual(uni, full_template["params"], cfg)
    model = ab.AnyBimanual(cfg)
    k = jax.random.split(jax.random.PRNGKey(9), 4)
    targets = config_lib.Action(jax.random.randint(k[0], (2, B, 3), 0, cfg.peract.voxel_size),
                                jax.random.randint(k[1], (2, B, 3), 0, 72),
                                jax.random.randint(k[2], (2, B), 0, 2),
                                jax.random.randint(k[3], (2, B), 0, 2))

    @jax.jit
    def grad(params, constants, obs):
        def loss(p):
            out, aux = model.apply({"params": p, "constants": constants}, obs)
            return losses.bimanual_losses(out, targets)[0] + aux["aux_loss"]
        return jax.grad(loss)(params)

    grads = _flat(grad(params, full_template["constants"], obs))
    labels = _flat(transfer.transfer_labels(params, cfg))
    unused = [p for p, label in labels.items()
              if label != "new" and p[-3:] != ("translation", "conv", "bias")
              and not float(jnp.abs(grads[p]).max()) > 0]
    assert not unused, unused
    assert all(bool(jnp.isfinite(g).all()) for g in grads.values())
