"""AnyBimanual in the training pipeline: unimanual pretraining (experiments.pretrain_unimanual) ->
`--init-from` transfer -> AnyBimanual training with the skill bank from the buffer and the aux losses
logged; bad `--init-from` runs fail before anything is compiled or written.

Compile budget (2 CPU cores): the pretraining run uses the compile-relevant config of
test_train.py's tiny PerAct run (arm=left, augmentation on; the same buffer layout), so the two
share one compiled update; one AnyBimanual update is compiled, for the run initialised from it.
Demo generation is stubbed (the stub copies the tiny real demos of conftest.py and records the call):
generate_demos.generate_task has its own tests, and compiling an expert rollout costs about a minute.
"""
import dataclasses
import json
import os
import shutil

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from flax import traverse_util

import conftest
from anybimanual_jax import language
from anybimanual_jax.training import train as train_lib
from anybimanual_jax.training import transfer
from experiments import generate_demos
from experiments import pretrain_unimanual
from experiments import train as train_cli
from experiments.configs import common
from test_data import fake_cache

# Hundreds of train steps of tiny models: run time, not compile time, dominates (tests/conftest.py).
pytestmark = pytest.mark.xla_optimized

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
CONFIGS = os.path.join(REPO, "experiments", "configs")
AB_CONFIG = os.path.join(CONFIGS, "anybimanual.py")
UNI_CONFIG = os.path.join(CONFIGS, "peract.py")
TASKS = ",".join(conftest.TINY_DEMO_TASKS)
AB_STEPS = 40


def _instructions(datasets):
    return sorted({e.instruction for eps, _ in datasets.values() for e in eps})


@pytest.fixture(scope="module")
def lang_dir(tiny_demos, tmp_path_factory):
    """A fake language cache with the tiny demos' instructions and the 18 skill templates."""
    root = tmp_path_factory.mktemp("lang")
    fake_cache(_instructions(tiny_demos) + list(language.SKILL_TEXTS)).save(
        language.cache_path(root, "minilm"))
    return str(root)


@pytest.fixture(scope="module")
def uni_run(tiny_demo_root, lang_dir, tmp_path_factory):
    """experiments.pretrain_unimanual on the tiny demos: one task on disk, the other 'generated'."""
    tmp = tmp_path_factory.mktemp("uni")
    data_dir, out = str(tmp / "data"), str(tmp / "run")
    first, second = conftest.TINY_DEMO_TASKS
    shutil.copytree(os.path.join(tiny_demo_root, first), os.path.join(data_dir, first))
    calls = []

    def fake_generate(task, episodes, out_dir, image_size, batch_size, seed_offset=0):
        calls.append((task, episodes, out_dir, image_size, batch_size))
        shutil.copytree(os.path.join(tiny_demo_root, task), os.path.join(out_dir, task))
        return {"episodes": episodes, "expert_success": 1.0, "tried": episodes}

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(generate_demos, "generate_task", fake_generate)
        result = pretrain_unimanual.main([
            "--config", UNI_CONFIG + ":tiny", "--tasks", TASKS, "--demos", "4", "--data", data_dir,
            "--image-size", "16", "--gen-batch-size", "8", "--lang", lang_dir, "--out", out,
            # arm=left: the compile-relevant config of test_train's PerAct run (one shared compile)
            "--config.arm=left", "--config.train.num_steps=20", "--config.train.checkpoint_every=10",
            "--config.train.keep_checkpoints=1"])
    return out, result, calls, data_dir


@pytest.fixture(scope="module")
def ab_run(uni_run, tiny_demo_root, lang_dir, tmp_path_factory):
    """experiments.train: tiny AnyBimanual (both modules) --init-from the pretraining run. The
    initial params that train() got from `transferred_params` are recorded (the real function)."""
    out = str(tmp_path_factory.mktemp("ab") / "run")
    recorded = []

    def recording(*args, **kwargs):
        recorded.append(real(*args, **kwargs))
        return recorded[-1]

    real = train_lib.transferred_params
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(train_lib, "transferred_params", recording)
        result = train_cli.main([
            "--config", AB_CONFIG + ":tiny", "--data", tiny_demo_root, "--tasks", TASKS, "--lang", lang_dir,
            "--out", out, "--init-from", uni_run[0], "--config.augment.enabled=false",
            f"--config.train.num_steps={AB_STEPS}", "--config.train.checkpoint_every=20"])
    assert len(recorded) == 1
    return out, result, recorded[0]


def _records(out_dir):
    with open(os.path.join(out_dir, train_lib.METRICS_FILE)) as f:
        return [json.loads(line) for line in f if line.strip()]


# ---------------------------------------------------------------------------------------------------
@pytest.mark.slow
def test_pretrain_generates_missing_demos_and_trains(uni_run, tiny_demo_root):
    out, result, calls, data_dir = uni_run
    first, second = conftest.TINY_DEMO_TASKS
    assert calls == [(second, 4, data_dir, 16, 4)]          # only the task without demos
    config = train_lib.read_config(out)
    assert config.kind == "peract" and config.data.tasks == conftest.TINY_DEMO_TASKS
    assert config.data.max_episodes == 4
    assert train_lib.latest_step(out) == 20 and int(result.state.step) == 20
    records = _records(out)
    assert [r["step"] for r in records] == [10, 20]
    assert all(np.isfinite(v) for r in records for v in r.values())
    # A second call finds every task's demos and generates nothing (and resumes the finished run).
    calls.clear()
    assert pretrain_unimanual.ensure_demos(list(conftest.TINY_DEMO_TASKS), data_dir, 4, 16, 8,
                                           log=lambda _: None) == {}


def test_ensure_demos_with_workers_hands_the_missing_tasks_to_processes(tmp_path, tiny_demo_root,
                                                                         monkeypatch):
    """workers > 1: the missing tasks go to generate_demos.run_workers in one call with the generation
    settings, and a task still short of demos afterwards is an error naming it (run_workers itself is
    tested in test_demos.py)."""
    first, second = conftest.TINY_DEMO_TASKS
    calls = []

    def fake_run_workers(tasks, task_args, workers):   # writes only the first task's demos
        calls.append((list(tasks), list(task_args), workers))
        shutil.copytree(os.path.join(tiny_demo_root, first), tmp_path / first)

    monkeypatch.setattr(generate_demos, "run_workers", fake_run_workers)
    with pytest.raises(RuntimeError, match=f"{second}: the expert produced only 0 of 4 demos"):
        pretrain_unimanual.ensure_demos([first, second], str(tmp_path), 4, 16, 8, seed_offset=3,
                                        log=lambda _: None, workers=2)
    assert calls == [([first, second], ["--episodes", "4", "--out", str(tmp_path), "--image-size",
                                        "16", "--batch-size", "4", "--seed-offset", "3"], 2)]
    shutil.copytree(os.path.join(tiny_demo_root, second), tmp_path / second)
    calls.clear()
    assert pretrain_unimanual.ensure_demos([first, second], str(tmp_path), 4, 16, 8,
                                           log=lambda _: None, workers=2) == {}
    assert calls == []


def test_pretrain_rejects_other_kinds_and_unknown_tasks(tmp_path):
    with pytest.raises(ValueError, match="kind 'anybimanual'; unimanual pretraining trains kind 'peract'"):
        pretrain_unimanual.main(["--config", AB_CONFIG + ":tiny", "--out", str(tmp_path / "o")])
    with pytest.raises(ValueError, match=r"unknown tasks \['open_fridge'\]"):
        pretrain_unimanual.main(["--config", UNI_CONFIG + ":tiny", "--tasks", "open_fridge",
                                 "--out", str(tmp_path / "o")])
    assert not os.path.exists(tmp_path / "o")


@pytest.mark.slow
def test_anybimanual_trains_from_the_unimanual_run(ab_run, uni_run):
    out, result, _ = ab_run
    records = _records(out)
    assert [r["step"] for r in records] == list(range(10, AB_STEPS + 1, 10))
    for r in records:     # the aux losses are separate, finite metrics
        for key in ("skill_loss", "voxel_loss", "skill_entropy", "aux_loss", "mask_mean", "bc", "loss"):
            assert np.isfinite(r[key]), (key, r)
    first, last = records[0], records[-1]
    print("\nAnyBimanual from the unimanual run, loss per 10 steps:", [round(r["loss"], 3) for r in records])
    assert last["loss"] < 0.8 * first["loss"], f"loss {first['loss']:.3f} -> {last['loss']:.3f}"
    assert last["skill_loss"] > 0 and last["voxel_loss"] != 0
    config = train_lib.read_config(out)
    assert config.kind == "anybimanual" and config.init_from == uni_run[0]
    w = config.loss
    for r in records:     # loss = bc + lambda_skill * L_skill + lambda_voxel * L_voxel (window means)
        np.testing.assert_allclose(r["loss"], r["bc"] + w.skill * r["skill_loss"] + w.voxel * r["voxel_loss"],
                                   rtol=1e-4, atol=1e-4)
    report = json.load(open(os.path.join(out, train_lib.TRANSFER_FILE)))
    assert report["init_from"] == uni_run[0] and report["copied"] and report["expanded"] and report["new"]
    assert any(p.startswith("visual_aligner/") for p in report["new"])
    assert any(p.startswith("skill_manager/") for p in report["new"])


@pytest.mark.slow
def test_transferred_weights_equal_the_unimanual_ones(ab_run, uni_run, tiny_demo_root, lang_dir):
    """The params the run started from hold the unimanual weights wherever the transfer plan copies
    them, and their duplicates where it widens them; the buffer holds the cached skill bank."""
    out, _, (params, labels) = ab_run
    config = train_lib.read_config(out)
    buffer = train_cli.load_buffer(config, tiny_demo_root, list(conftest.TINY_DEMO_TASKS), lang_dir,
                                   "minilm")
    cache = language.EmbeddingCache.load(language.cache_path(lang_dir, "minilm"))
    np.testing.assert_array_equal(buffer.skill_tokens, cache.lookup(list(language.SKILL_TEXTS))[0])
    _, uni = train_lib.load_checkpoint(uni_run[0])
    target = train_lib.transfer_target(config)
    mapping = transfer.plan(uni, params, target)
    flat, src = traverse_util.flatten_dict(params), traverse_util.flatten_dict(uni)
    kinds = {}
    for path, (s_path, kind, axis) in mapping.items():
        kinds[kind] = kinds.get(kind, 0) + 1
        if kind == "copy":
            np.testing.assert_array_equal(flat[path], src[s_path], err_msg="/".join(path))
        elif kind in ("duplicate", "input"):     # expand='duplicate': both halves are the source
            for half in np.split(np.asarray(flat[path]), 2, axis=axis):
                np.testing.assert_array_equal(half, src[s_path], err_msg="/".join(path))
    assert kinds["copy"] > 20 and kinds["new"] > 5 and kinds.get("input", 0) >= 2
    flat_labels = traverse_util.flatten_dict(labels)
    assert {flat_labels[p] for p, (_, k, _) in mapping.items() if k == "copy"} == {"copied"}
    # Both arms start as the same unimanual network.
    for path in flat:
        if path[0] == "right_arm":
            np.testing.assert_array_equal(flat[path], flat[("left_arm",) + path[1:]])


def test_freeze_backbone_zeroes_the_transferred_updates():
    """transfer.freeze='loaded' (--freeze-backbone): the kind's optimizer gives the copied and
    expanded leaves zero updates, the new modules real ones (eager, on the tiny params)."""
    config = common.apply_overrides(common.load_config(AB_CONFIG + ":tiny"),
                                    ["init_from=runs/uni", "transfer.freeze=loaded"])
    abstract = jax.eval_shape(lambda b: train_lib.init_state(config, b),
                              train_lib._dummy_buffer(config)).params
    params = jax.tree_util.tree_map(lambda s: jnp.ones(s.shape, s.dtype), abstract)
    tx = train_lib.MODEL_KINDS[config.kind].optimizer(optax.sgd(1.0), config)   # build_optimizer's hook
    updates, _ = tx.update(jax.tree_util.tree_map(jnp.ones_like, params), tx.init(params), params)
    labels = traverse_util.flatten_dict(transfer.transfer_labels(abstract, train_lib.transfer_target(config)))
    flat = traverse_util.flatten_dict(updates)
    for path, label in labels.items():
        moved = bool(np.any(np.asarray(flat[path]) != 0))
        assert moved == (label == "new"), ("/".join(path), label)
    # PerAct2 + pretraining: the same hook, PerAct2's mapping (only 'joint' is new).
    p2 = common.apply_overrides(common.load_config(os.path.join(CONFIGS, "peract2.py") + ":tiny"),
                                ["init_from=runs/uni", "transfer.freeze=loaded"])
    abstract = jax.eval_shape(lambda b: train_lib.init_state(p2, b), train_lib._dummy_buffer(p2)).params
    labels = traverse_util.flatten_dict(transfer.transfer_labels(abstract, p2.model))
    assert {p[0] for p, label in labels.items() if label == "new"} == {"joint"}
    assert [p for p, label in labels.items() if label == "expanded"] == [("encoder", "proprio", "kernel")]


def _fake_run(root, config):
    os.makedirs(root, exist_ok=True)
    train_lib.save_config(config, root)
    return root


@pytest.mark.parametrize("case", ["missing", "not_peract", "other_size", "no_checkpoint", "kind",
                                  "freeze_alone"])
def test_bad_init_from_fails_before_anything_runs(case, tmp_path):
    tiny_uni = common.load_config(UNI_CONFIG + ":tiny")
    config, extra = AB_CONFIG + ":tiny", []
    if case == "missing":
        src, match, err = str(tmp_path / "nothing"), "no config", FileNotFoundError
    elif case == "not_peract":
        src = _fake_run(str(tmp_path / "p2"), common.load_config(os.path.join(CONFIGS, "peract2.py") + ":tiny"))
        match, err = "a run of kind 'peract2'; transfer needs a unimanual 'peract' run", ValueError
    elif case == "other_size":
        src = _fake_run(str(tmp_path / "big"), tiny_uni.replace(model=tiny_uni.model.replace(final_dim=16)))
        match, err = "the unimanual run has model.final_dim=16 but this config has model.final_dim=8", ValueError
    elif case == "no_checkpoint":
        src, match, err = _fake_run(str(tmp_path / "empty"), tiny_uni), "the run has no checkpoint", FileNotFoundError
    elif case == "kind":
        config, src = os.path.join(CONFIGS, "peract_lf.py") + ":tiny", str(tmp_path / "any")
        match, err = r"init_from \(--init-from\) initialises kinds \('anybimanual', 'peract2'\)", ValueError
    else:
        src, extra = None, ["--freeze-backbone"]
        match, err = "--freeze-backbone freezes transferred weights: it needs --init-from", ValueError
    data_dir = tmp_path / "demos"          # task directories with a manifest: enough to select them
    for task in conftest.TINY_DEMO_TASKS:
        os.makedirs(data_dir / task)
        (data_dir / task / "manifest.json").write_text("{}")
    args = ["--config", config, "--data", str(data_dir), "--tasks", TASKS, "--out", str(tmp_path / "out")]
    args += ([] if src is None else ["--init-from", src]) + extra
    with pytest.raises(err, match=match):
        train_cli.main(args)
    assert not os.path.exists(tmp_path / "out")


def test_anybimanual_needs_the_skill_bank(tmp_path):
    config = common.load_config(AB_CONFIG + ":tiny")
    buffer = train_lib._dummy_buffer(config).replace(skill_tokens=None, skill_mask=None)   # no bank
    with pytest.raises(ValueError, match="needs a buffer with a skill bank of 18 primitives"):
        train_lib.train(config, buffer, str(tmp_path / "out"), log_fn=None)
    few = common.apply_overrides(config, ["anybimanual.num_skills=12"])
    assert train_lib.skill_texts(few) == language.SKILL_TEXTS[:12]
    with pytest.raises(ValueError, match="anybimanual.num_skills must be <= 18"):
        common.apply_overrides(config, ["anybimanual.num_skills=19"])
    assert not os.path.exists(tmp_path / "out")


def test_anybimanual_config_file():
    tiny = common.load_config(AB_CONFIG + ":tiny")
    model = train_lib.anybimanual_config(tiny)
    assert model.peract == tiny.model and model.lambda_skill == tiny.loss.skill == 1e-4
    assert model.voxel_loss_weight == tiny.loss.voxel == 1e-3 and model.ablation == "full"
    official = common.load_config(AB_CONFIG + ":paper+official")
    m = train_lib.anybimanual_config(official)
    assert (m.backbone, m.compensation, m.voxel_loss_scaling, m.voxel_loss_weight) == ("peract2", False, "official", 1e-2)
    with pytest.raises(ValueError, match=r"unknown preset\(s\) \['fast'\]"):
        common.load_config(AB_CONFIG + ":tiny+fast")
    # The experiment's options mirror AnyBimanualConfig (less the fields held elsewhere).
    from anybimanual_jax.models import anybimanual as ab
    mirrored = {f.name for f in dataclasses.fields(train_lib.AnyBimanualOptions)}
    assert mirrored == {f.name for f in dataclasses.fields(ab.AnyBimanualConfig)} - set(train_lib._ANYBIMANUAL_ELSEWHERE)
    # Sweeps: named grids; the ablation rows are the model's four switch settings.
    sweeps = common.load_sweeps(AB_CONFIG + ":small")
    assert set(sweeps) == {"ablation", "lambda_skill", "lambda_voxel", "num_skills"}
    rows = [train_lib.anybimanual_config(common.apply_overrides(tiny, r)).ablation for r in sweeps["ablation"]]
    assert rows == ["full", "skill_manager", "visual_aligner", "baseline"]
    for name, grid in sweeps.items():
        for overrides in grid:
            common.apply_overrides(tiny, overrides)           # every row is a valid config
    assert common.load_sweeps(os.path.join(CONFIGS, "peract2.py") + ":small")["lr_precision"]
    assert common.load_sweeps(UNI_CONFIG + ":small") == {}
    with pytest.raises(ValueError, match="anybimanual.skill_loss must be one of"):
        common.apply_overrides(tiny, ["anybimanual.skill_loss=l2"])
