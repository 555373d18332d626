"""AnyBimanual: shapes, aux outputs, losses against hand computations, gradients into the skill manager
and the visual aligner, the skill bank's collections, configs, parameter counts, and an overfit run of
each Table 2 ablation row on a fixed synthetic batch (optax Adam directly: the training pipeline's
model-kind registry does not exist yet).

Everything runs on the `tiny` config; paper sizes are only traced through `jax.eval_shape`. Compiled
functions are shared through module-level caches / session fixtures (2 CPU cores).
"""
import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
import flax.linen as nn
from flax import traverse_util

from anybimanual_jax import language
from anybimanual_jax.models import anybimanual as ab
from anybimanual_jax.models import config as config_lib
from anybimanual_jax.models import peract
from anybimanual_jax.models import skill_manager as sm
from anybimanual_jax.models import visual_aligner as va
from anybimanual_jax.training import losses

B = 4
K = 18
OFFICIAL_PARAMS = 70.7e6       # official AnyBimanual (DESIGN.md)
# The official module list counted by hand: PerAct2 66,180,794 + per-arm encoder cross-attention,
# 256-wide decoders / upsampler / dense0 and 154 language positions (+1,446,528) + skill manager
# (2,415,250 incl. GPT-2's unused 128-param token embedding, which we do not have) + visual
# aligner 689,152 = 70,731,724.
OFFICIAL_LAYOUT_PARAMS = 70_731_724 - 128


def _key(seed):
    return jax.random.key(seed, impl="rbg")  # 'rbg' initialisers compile faster on CPU


@pytest.fixture(scope="session")
def cfg():
    return ab.AnyBimanualConfig.tiny()


@pytest.fixture(scope="session")
def inputs(cfg):
    """A batch of 2 tasks x 2 keyframes: samples (0, 1) and (2, 3) share an instruction."""
    obs, bank = ab.example_inputs(cfg, B, rng=jax.random.PRNGKey(1))
    lang = obs.lang_tokens[jnp.array([0, 0, 1, 1])]
    mask = obs.lang_mask[jnp.array([0, 0, 1, 1])]
    return obs._replace(lang_tokens=lang, lang_mask=mask), bank


@pytest.fixture(scope="session")
def targets(cfg):
    k = jax.random.split(jax.random.PRNGKey(7), 4)
    lead, pc = (2, B), cfg.peract
    return config_lib.Action(
        translation_index=jax.random.randint(k[0], lead + (3,), 0, pc.voxel_size),
        rotation_bins=jax.random.randint(k[1], lead + (3,), 0, pc.num_rotation_bins),
        gripper_open=jax.random.randint(k[2], lead, 0, 2),
        ignore_collisions=jax.random.randint(k[3], lead, 0, 2))


@functools.lru_cache(maxsize=None)
def _init_fn(cfg):
    model = ab.AnyBimanual(cfg)
    return jax.jit(lambda key, obs, bank: model.init(key, obs, skill_bank=bank))


def _captures_aligner(module, method_name):
    return isinstance(module, va.VisualAligner) and method_name == "__call__"


@pytest.fixture(scope="session")
def full(cfg, inputs):
    """(model, variables, apply): apply returns ((QOutputs, aux), {'intermediates': aligner masks})."""
    obs, bank = inputs
    model = ab.AnyBimanual(cfg)
    variables = _init_fn(cfg)(_key(0), obs, bank)
    apply = jax.jit(functools.partial(model.apply, capture_intermediates=_captures_aligner,
                                      mutable=["intermediates"]))
    return model, variables, apply


@functools.lru_cache(maxsize=None)
def _train_step(cfg, lr=3e-3):
    """Jitted Adam step on BC + aux_loss -> (params, opt_state, loss, bc, aux, grads)."""
    model, opt = ab.AnyBimanual(cfg), optax.adam(lr)

    def loss_fn(params, constants, obs, targets, rng):
        out, aux = model.apply({"params": params, "constants": constants}, obs,
                               deterministic=False, rngs={"dropout": rng})
        bc = losses.bimanual_losses(out, targets)[0]
        return bc + aux["aux_loss"], (bc, aux)

    @jax.jit
    def step(params, opt_state, constants, obs, targets, rng):
        (loss, (bc, aux)), grads = jax.value_and_grad(loss_fn, has_aux=True)(
            params, constants, obs, targets, rng)
        updates, opt_state = opt.update(grads, opt_state, params)
        return optax.apply_updates(params, updates), opt_state, loss, bc, aux, grads

    return step, opt


def _check_outputs(out, cfg, lead=(2, B)):
    v, nb = cfg.peract.voxel_size, cfg.peract.num_rotation_bins
    shapes = config_lib.QOutputs(lead + (v, v, v), lead + (3, nb), lead + (2,), lead + (2,))
    for x, shape in zip(out, shapes):
        assert x.shape == shape and x.dtype == jnp.float32
        assert bool(jnp.isfinite(x).all())


# ---- hand computations ----------------------------------------------------------------------------
def test_symmetric_kl_by_hand():
    # right: p = [1/2, 1/2]; left: p = [3/4, 1/4]
    x_r = jnp.zeros((1, 1, 2))
    x_l = jnp.array([[[np.log(3.0), 0.0]]])
    kl_lr = 0.75 * np.log(1.5) + 0.25 * np.log(0.5)      # 0.130812
    kl_rl = 0.5 * np.log(0.5 / 0.75) + 0.5 * np.log(2.0)  # 0.143841
    expected = -(kl_lr + kl_rl) / 2                        # -0.137327
    f = jax.jit(va.symmetric_kl_loss, static_argnums=2)
    np.testing.assert_allclose(f(x_r, x_l, 1.0), expected, rtol=1e-5)
    np.testing.assert_allclose(f(x_r, x_l, 1e-2), 1e-2 * expected, rtol=1e-5)
    # tokens and channels are summed, the batch averaged ('batchmean')
    two_tokens = f(jnp.tile(x_r, (3, 2, 1)), jnp.tile(x_l, (3, 2, 1)), 1.0)
    np.testing.assert_allclose(two_tokens, 2 * expected, rtol=1e-5)
    # log-probabilities are clamped to [-10, 10]: p_l = [1, ~e-50] -> log p_l = [0, -10]
    x_far = jnp.array([[[50.0, 0.0]]])
    p_far = np.array([1.0, np.exp(-10.0)])
    log_r = np.log([0.5, 0.5])
    kl1 = np.sum(p_far * (np.array([0.0, -10.0]) - log_r))
    kl2 = np.sum(0.5 * (log_r - np.array([0.0, -10.0])))
    np.testing.assert_allclose(f(x_r, x_far, 1.0), -(kl1 + kl2) / 2, rtol=1e-5)


def test_skill_losses_by_hand():
    # official: right s = [[3, 4], masked-out slot], left s = [[1, 0], [0, 2]]
    s_r = jnp.array([[[3.0, 4.0], [5.0, 5.0]]])
    s_l = jnp.array([[[1.0, 0.0], [0.0, 2.0]]])
    m_r, m_l = jnp.array([[True, False]]), jnp.array([[True, True]])
    loss, terms = jax.jit(sm.official_skill_loss)(s_r, s_l, m_r, m_l)
    right = 7.0 + 1e-4 * 5.0 + 0.01 * 5.0
    left = 3.0 + 1e-4 * np.sqrt(5.0) + 0.01 * 3.0
    np.testing.assert_allclose(loss, right + left, rtol=1e-6)
    np.testing.assert_allclose(terms["skill_l21"], 8.0, rtol=1e-6)
    # paper: ||w||_1 of both arms + lambda_eps * ||eps||_{2,1}
    out = lambda w, eps, mask: sm.SkillOutput(jnp.array(w), jnp.array(w), jnp.array(eps),
                                              jnp.array(eps), jnp.array(mask))
    r = out([[0.2, 0.8]], [[[3.0, 4.0], [1.0, 1.0]]], [[True, False]])
    l = out([[0.5, 0.5]], [[[0.0, 0.0], [0.0, 0.0]]], [[True, True]])
    loss, terms = sm.paper_skill_loss(r, l, 0.01)
    np.testing.assert_allclose([loss, terms["skill_l1"], terms["skill_l21"]], [2.05, 2.0, 5.0],
                               rtol=1e-6)


def test_entropy_pooling_and_safe_norm():
    w = jnp.array([[0.5, 0.5, 0.0], [1.0, 0.0, 0.0], [2.0, 2.0, 0.0], [0.0, 0.0, 0.0]])
    np.testing.assert_allclose(sm.weight_entropy(w), [np.log(2), 0.0, np.log(2), 0.0], atol=1e-6)
    np.testing.assert_allclose(sm.weight_entropy(jnp.full((K,), 1 / K)), np.log(K), rtol=1e-6)
    x = jnp.arange(10.0).reshape(1, 10, 1)
    np.testing.assert_allclose(sm.pool_tokens(x, 4)[0, :, 0], [1.5, 5.5, 8.5])
    np.testing.assert_allclose(sm.pool_tokens(x, 5)[0, :, 0], [2.0, 7.0])
    g = jax.grad(lambda e: sm.l21_norm(e).sum())(jnp.zeros((1, 2, 3)))
    assert bool(jnp.isfinite(g).all()) and float(jnp.abs(g).max()) == 0.0
    np.testing.assert_allclose(sm.l21_norm(jnp.array([[[3.0, 4.0], [0.0, 1.0]]])), [6.0])


def test_mask_statistics_by_hand():
    m_r = jnp.array([[[1.0, 0.0], [2.0, 0.0]]])
    m_l = jnp.array([[[1.0, 1.0], [0.0, 3.0]]])
    stats = va.mask_statistics(m_r, m_l)
    np.testing.assert_allclose(stats["mean"], [0.75, 1.25])
    np.testing.assert_allclose(stats["active"], [0.5, 0.75])
    np.testing.assert_allclose(stats["cosine"], (1 / np.sqrt(2) + 0.0) / 2, rtol=1e-6)


def test_skill_bank_from_cache():
    rng = np.random.default_rng(0)
    texts = language.SKILL_TEXTS
    tokens = rng.normal(size=(len(texts) + 1, 77, 8)).astype(np.float32)
    mask = np.zeros((len(texts) + 1, 77), bool)
    mask[:, :5] = True
    cache = language.EmbeddingCache("test", 8, 77, ("extra text",) + texts, tokens, mask,
                                    np.zeros((len(texts) + 1, 8), np.float32))
    bank = sm.skill_bank_from_cache(cache)
    assert bank.tokens.shape == (K, 77, 8) and bank.mask.shape == (K, 77)
    np.testing.assert_array_equal(bank.tokens, tokens[1:])   # in SKILL_TEXTS order
    with pytest.raises(language.MissingTextError):
        sm.skill_bank_from_cache(cache, texts=("not a template",))


# ---- the model --------------------------------------------------------------------------------------
def test_shapes_and_aux(cfg, inputs, full):
    obs, bank = inputs
    _, variables, apply = full
    (out, aux), state = apply(variables, obs)
    _check_outputs(out, cfg)
    assert aux["skill_weights"].shape == (2, B, K)
    np.testing.assert_allclose(aux["skill_weights"].sum(-1), 1.0, rtol=1e-5)   # softmax
    assert aux["entropy"].shape == (2, B) and aux["compensation_norm"].shape == (2, B)
    assert bool((aux["entropy"] <= np.log(K) + 1e-5).all())
    np.testing.assert_allclose(aux["compensation_norm"], 0.0)    # zero-initialised epsilon head
    for name in ("skill_loss", "voxel_loss", "aux_loss", "skill_l1", "skill_l21"):
        assert aux[name].shape == () and bool(jnp.isfinite(aux[name])), name
    np.testing.assert_allclose(aux["aux_loss"], 1e-4 * aux["skill_loss"] + 1e-3 * aux["voxel_loss"],
                               rtol=1e-5)
    np.testing.assert_allclose(ab.auxiliary_loss(aux, cfg), aux["aux_loss"], rtol=1e-6)
    # the masks: voxel loss and statistics recomputed from the captured aligner output
    masks = state["intermediates"]["visual_aligner"]["__call__"][0]
    n, t = cfg.peract.num_voxel_tokens, cfg.peract.token_dim
    assert masks[0].shape == masks[1].shape == (B, n, t)
    assert bool((masks[0] >= 0).all()) and not np.allclose(masks[0], masks[1])
    np.testing.assert_allclose(aux["voxel_loss"], va.symmetric_kl_loss(*masks), rtol=1e-4)
    stats = va.mask_statistics(*masks)
    for k in stats:
        np.testing.assert_allclose(aux["mask_stats"][k], stats[k], rtol=1e-5)
    # the two arms see the same instruction but get their own weights and outputs
    assert not np.allclose(aux["skill_weights"][0], aux["skill_weights"][1])
    assert not np.allclose(out.rotation[0], out.rotation[1])


def _skill_manager_calls(fn):
    """[(module, args, output)] of the SkillManager calls made while running fn()."""
    calls = []

    def record(next_fun, args, kwargs, context):
        out = next_fun(*args, **kwargs)
        if isinstance(context.module, sm.SkillManager) and context.method_name == "__call__":
            calls.append((context.module.clone(parent=None), args, out))
        return out
    with nn.intercept_methods(record):
        result = fn()
    return calls, result


def test_shared_skill_manager_runs_both_arms_as_one_batch(cfg, inputs, full):
    """The shared manager sees both arms as one batch of 2B, right arm first; each half's outputs are
    the manager's on that arm's inputs alone. Per-arm managers run once each, on B samples."""
    obs, bank = inputs
    model, variables, _ = full
    assert cfg.shared_skill_manager
    calls, (_, aux) = _skill_manager_calls(lambda: model.apply(variables, obs))
    assert len(calls) == 1
    manager, args, both = calls[0]
    assert args[0].shape[0] == 2 * B and both.weights.shape == (2 * B, cfg.num_skills)
    params = {"params": variables["params"]["skill_manager"]}
    for arm in range(2):
        half = [x[arm * B:(arm + 1) * B] for x in args[:3]]
        alone = manager.apply(params, *half, *args[3:])
        np.testing.assert_allclose(alone.weights, aux["skill_weights"][arm], rtol=0, atol=1e-6)
        np.testing.assert_allclose(alone.tokens, both.tokens[arm * B:(arm + 1) * B], rtol=0,
                                   atol=1e-5)
    per_arm = dataclasses.replace(cfg, shared_skill_manager=False)
    calls, _ = _skill_manager_calls(lambda: jax.eval_shape(
        lambda o, b: ab.AnyBimanual(per_arm).init(_key(0), o, skill_bank=b), obs, bank))
    assert [(m.name, a[0].shape[0]) for m, a, _ in calls] == [("right_skill_manager", B),
                                                               ("left_skill_manager", B)]


def test_skill_bank_lives_in_constants(cfg, inputs, full):
    obs, bank = inputs
    model, variables, apply = full
    assert set(variables) == {"params", "constants"}
    const = variables["constants"]
    np.testing.assert_array_equal(const["skill_tokens"], bank.tokens)
    np.testing.assert_array_equal(const["skill_mask"], bank.mask)
    flat = traverse_util.flatten_dict(variables["params"])
    assert not any(x.shape == bank.tokens.shape for x in flat.values())   # not a param
    with pytest.raises(ValueError, match="skill bank"):
        jax.eval_shape(model.apply, {"params": variables["params"]}, obs)
    bad = sm.SkillBank(bank.tokens[:, :10], bank.mask[:, :10])
    with pytest.raises(ValueError, match="skill bank tokens"):
        jax.eval_shape(lambda o: model.init(jax.random.PRNGKey(0), o, skill_bank=bad), obs)


def test_apply_time_bank_replaces_fixed_primitives(cfg, inputs, full):
    obs, bank = inputs
    model, variables, apply = full
    (out, aux), _ = apply(variables, obs)
    other = sm.random_skill_bank(jax.random.PRNGKey(5), K, cfg.peract.lang_len, cfg.peract.lang_dim)
    out2, aux2 = jax.jit(model.apply)({"params": variables["params"]}, obs, other)   # positional
    assert not np.allclose(out.rotation, out2.rotation)
    assert not np.allclose(aux["skill_loss"], aux2["skill_loss"])


def test_variant_switches(inputs):
    """Sparse weights, learnable primitives, no compensation, per-arm skill managers, the paper
    skill loss, the official voxel loss and the peract2 backbone: one compile."""
    obs, bank = inputs
    cfg = ab.AnyBimanualConfig.tiny(weights="sparse", primitives="learnable", compensation=False,
                                    shared_skill_manager=False, skill_loss="paper",
                                    voxel_loss_scaling="official", voxel_loss_input="masked_tokens",
                                    backbone="peract2")
    model = ab.AnyBimanual(cfg)

    @jax.jit
    def init_apply(key, obs, bank):
        variables = model.init(key, obs, skill_bank=bank)
        return variables, model.apply(variables, obs)

    variables, (out, aux) = init_apply(_key(0), obs, bank)
    _check_outputs(out, cfg)
    params = variables["params"]
    assert {"backbone", "right_skill_manager", "left_skill_manager", "visual_aligner",
            "skill_primitives"} == set(params)
    assert set(variables["constants"]) == {"skill_mask"}
    np.testing.assert_array_equal(params["skill_primitives"], bank.tokens)
    assert "compensation" not in params["right_skill_manager"]
    w = aux["skill_weights"]
    assert bool((w >= 0).all()) and not np.allclose(w.sum(-1), 1.0)
    np.testing.assert_allclose(aux["skill_loss"], jnp.abs(w).sum(-1).mean(-1).sum(), rtol=1e-5)
    np.testing.assert_allclose(aux["skill_l21"], 0.0)
    assert cfg.voxel_loss_weight == 1e-2 and cfg.voxel_loss_scale == 1e-2
    np.testing.assert_allclose(aux["aux_loss"], 1e-4 * aux["skill_loss"] + 1e-2 * aux["voxel_loss"],
                               rtol=1e-5)
    # an apply-time bank supplies only the mask: the tokens are the param
    same = jax.eval_shape(lambda v, o, s: model.apply({"params": v["params"]}, o, s), variables, obs,
                          sm.SkillBank(jnp.zeros_like(bank.tokens), bank.mask))
    assert same[1]["skill_weights"].shape == (2, B, K)


def test_ablation_rows_shapes(cfg):
    t, lang, n = cfg.peract.token_dim, cfg.peract.lang_len, cfg.peract.num_voxel_tokens
    configs = ab.ablation_configs(cfg)
    assert list(configs) == ["baseline", "skill_manager", "visual_aligner", "full"]
    for name, c in configs.items():
        assert c.ablation == name
        params = ab.abstract_variables(c)["params"]
        sm_on, va_on = ab.ABLATIONS[name]
        assert ("skill_manager" in params) == sm_on and ("visual_aligner" in params) == va_on
        arm = params["right_arm"]
        width = t * (2 if va_on else 1)
        assert arm["pos_encoding"].shape == (lang * (2 if sm_on else 1) + n, t)
        assert arm["perceiver"]["cross_attn"]["to_kv"]["kernel"].shape[0] == width
        assert arm["decoder_attn"]["to_out"]["kernel"].shape[1] == width
        assert arm["encoder"]["proprio"]["kernel"].shape[0] == cfg.peract.low_dim


def test_gradients_reach_both_modules(cfg, inputs, targets, full):
    obs, _ = inputs
    _, variables, _ = full
    step, opt = _train_step(cfg)
    params = variables["params"]
    out = step(params, opt.init(params), variables["constants"], obs, targets, _key(1))
    loss, grads = out[2], out[5]
    assert np.isfinite(float(loss))
    for module in ("skill_manager", "visual_aligner"):
        flat = traverse_util.flatten_dict(grads[module])
        for path, g in flat.items():
            assert bool(jnp.isfinite(g).all()), (module, path)
            assert float(jnp.abs(g).max()) > 0, (module, path)
    # dropout is on in training: another key, another loss
    loss2 = step(params, opt.init(params), variables["constants"], obs, targets, _key(2))[2]
    assert float(loss) != float(loss2)


@pytest.mark.slow
@pytest.mark.parametrize("row", list(ab.ABLATIONS))
def test_overfit_fixed_batch(cfg, inputs, targets, row):
    """Each Table 2 row cuts BC + aux loss to 10% (the acceptance asks for 50%) within 300 Adam
    steps on a fixed batch of 2 tasks x 2 keyframes."""
    obs, bank = inputs
    c = cfg.with_ablation(row)
    variables = _init_fn(c)(_key(0), obs, bank)
    params, constants = variables["params"], variables.get("constants", {})
    step, opt = _train_step(c)
    opt_state, history = opt.init(params), []
    for i in range(300):
        params, opt_state, loss, bc, aux, _ = step(params, opt_state, constants, obs, targets,
                                                   jax.random.fold_in(_key(1), i))
        loss = float(loss)
        assert np.isfinite(loss), f"{row}: loss not finite at step {i}"
        history.append(loss)
        if loss <= 0.1 * history[0]:
            break
    print(f"\n{row}: loss {history[0]:.2f} -> {history[-1]:.2f} in {len(history)} steps")
    assert history[-1] <= 0.1 * history[0], (row, history[0], history[-1])


# ---- configs and sizes ------------------------------------------------------------------------------
@pytest.mark.parametrize("changes, field", [
    (dict(backbone="rvt"), "backbone"),
    (dict(primitives="frozen"), "primitives"),
    (dict(weights="sparsemax"), "weights"),
    (dict(skill_loss="l1"), "skill_loss"),
    (dict(voxel_loss_scaling="none"), "voxel_loss_scaling"),
    (dict(voxel_loss_input="tokens"), "voxel_loss_input"),
    (dict(num_skills=0), "num_skills"),
    (dict(skill_depth=1.5), "skill_depth"),
    (dict(skill_width=18, skill_heads=4), "skill_width"),
    (dict(lambda_skill=-1.0), "lambda_skill"),
    (dict(lambda_voxel="big"), "lambda_voxel"),
    (dict(skill_dropout=1.0), "skill_dropout"),
    (dict(aligner_hidden=0), "aligner_hidden"),
    (dict(use_skill_manager="yes"), "use_skill_manager"),
    (dict(peract=None), "peract"),
])
def test_bad_config_raises(changes, field):
    with pytest.raises(ValueError, match=field):
        ab.AnyBimanualConfig.tiny(**changes)


def test_unknown_ablation_raises():
    with pytest.raises(ValueError, match="ablation"):
        ab.AnyBimanualConfig.tiny().with_ablation("half")


def test_config_variants_and_defaults():
    p = ab.AnyBimanualConfig.paper()
    assert (p.num_skills, p.skill_depth, p.skill_heads, p.skill_width, p.pool) == (18, 12, 4, 128, 16)
    assert (p.lambda_skill, p.voxel_loss_weight, p.primitives) == (1e-4, 1e-3, "fixed")
    assert (p.lang_len, p.input_width) == (154, 256)
    assert p.peract == config_lib.PerActConfig.paper()
    for name in ("tiny", "small", "paper"):
        c = getattr(ab.AnyBimanualConfig, name)()
        assert c.skill_width % c.skill_heads == 0 and c.ablation == "full"
    o = ab.AnyBimanualConfig.paper(**ab.OFFICIAL)
    assert (o.voxel_loss_weight, o.voxel_loss_scale, o.compensation) == (1e-2, 1e-2, False)
    assert ab.AnyBimanualConfig.paper(lambda_voxel=0.5).voxel_loss_weight == 0.5


def test_bf16_keeps_float32_params(cfg):
    c = cfg.replace(peract=cfg.peract.replace(dtype=jnp.bfloat16))
    variables = ab.abstract_variables(c)
    assert {x.dtype for x in jax.tree_util.tree_leaves(variables["params"])} == {
        jnp.dtype(jnp.float32)}
    ref = ab.abstract_variables(cfg)
    assert jax.tree_util.tree_structure(variables) == jax.tree_util.tree_structure(ref)


def test_paper_parameter_counts():
    default = peract.param_count(ab.abstract_variables(ab.AnyBimanualConfig.paper())["params"])
    layout = config_lib.PerActConfig.paper(upsample="trilinear", lang_dim=512)
    official = ab.AnyBimanualConfig.paper(peract=layout, **ab.OFFICIAL)
    n_official = peract.param_count(ab.abstract_variables(official)["params"])
    print(f"\npaper AnyBimanual {default:,} (two PerActs, MiniLM 384); official layout "
          f"{n_official:,} (reference 70.7M)")
    assert n_official == OFFICIAL_LAYOUT_PARAMS
    assert abs(n_official / OFFICIAL_PARAMS - 1) < 0.005
    assert abs(default / OFFICIAL_PARAMS - 1) < 0.05
