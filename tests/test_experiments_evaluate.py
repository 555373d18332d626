"""experiments.evaluate: a tiny trained PerAct2 evaluated in the simulator (results, episodes, GIF,
heatmap, introspection arrays), and the clear errors raised before anything is compiled."""
import dataclasses
import json
import os
import shutil

import jax
import numpy as np
import pytest
from PIL import Image

from anybimanual_jax import evaluation
from anybimanual_jax import visualization
from experiments import evaluate
from experiments import train as train_cli

TASK = "handover_easy"   # one variation: every instruction is in the demos' language cache
TRAIN_OVERRIDES = ["--config.train.num_steps=4", "--config.train.updates_per_call=2",
                   "--config.train.checkpoint_every=2", "--config.train.log_every=2",
                   "--config.train.batch_size=2"]


@pytest.fixture(scope="module")
def tiny_run(tiny_demo_root, tmp_path_factory):
  """(run dir, lang dir): a tiny PerAct2 trained for 4 steps on the tiny demos (checkpoints 2, 4)."""
  base = tmp_path_factory.mktemp("eval_run")
  run, lang = str(base / "run"), str(base / "lang")
  train_cli.main(["--config", "experiments/configs/peract2.py:tiny", "--data", tiny_demo_root,
                  "--tasks", TASK, "--lang", lang, "--out", run] + TRAIN_OVERRIDES)
  return run, lang


def test_evaluate_cli_writes_tables_videos_and_figures(tiny_run, tiny_demo_root, tmp_path):
  run, lang = tiny_run
  out = str(tmp_path / "eval")
  result = evaluate.main(["--run", run, "--episodes", "2", "--batch", "2", "--max-steps", "2",
                          "--videos", "2", "--data", tiny_demo_root, "--lang", lang, "--out", out])
  assert result["info"]["step"] == 4 and result["info"]["tasks"] == [TASK]
  for name in ("results.md", "results.csv", "results.json", "episodes.jsonl", "eval_info.json"):
    assert os.path.isfile(os.path.join(out, name)), name
  episodes = [json.loads(l) for l in open(os.path.join(out, "episodes.jsonl"))]
  assert [e["seed"] for e in episodes] == list(evaluation.evaluation_seeds(2))
  assert all(e["task"] == TASK and 1 <= e["steps"] <= 2 for e in episodes)
  rows = {r["name"]: r for r in json.load(open(os.path.join(out, "results.json")))}
  assert rows[TASK]["episodes"] == 2 and rows[TASK]["ci_high"] > rows[TASK]["ci_low"]
  assert "Average" in rows and "Long" in rows
  for e in episodes:   # --videos = --batch: the one (recorded) batch gives the table and the GIFs
    gif = os.path.join(out, "videos", f"{TASK}_seed{e['seed']}.gif")
    assert visualization.video_keyframes(gif) == e["steps"] + 1
    with Image.open(gif) as im:
      assert im.size == (3 * 16, 2 * 16)   # six 16 x 16 cameras, 2 x 3 tiles
  assert os.path.getsize(os.path.join(out, "figures", f"{TASK}_heatmap.png")) > 1000
  with np.load(os.path.join(out, "introspection", f"{TASK}.npz")) as z:
    assert z["seeds"].tolist() == [e["seed"] for e in episodes]
    assert z["steps"].tolist() == [e["steps"] for e in episodes]
    assert z["translation_index"].shape == (3, 2, 2, 3)   # T + 1 frames, 2 arms, 2 episodes, xyz
    assert "skill_weights" not in z.files                 # PerAct2 has no skill manager
  # The same episodes through the rollouts compiled ahead of time in a thread pool (no recording).
  pooled = evaluate.main(["--run", run, "--episodes", "2", "--batch", "2", "--max-steps", "2",
                          "--compile-workers", "2", "--data", tiny_demo_root, "--lang", lang,
                          "--out", str(tmp_path / "pooled")])
  assert pooled["info"]["compile_seconds"] > 0 and not pooled["info"]["compiled_ahead"]
  assert [(r.seed, r.steps, r.success) for r in pooled["records"]] == [
      (e["seed"], e["steps"], e["success"]) for e in episodes]


def test_rollouts_compiled_ahead_must_match_the_run(tiny_run):
  """Rollouts compiled ahead (from a config, before training) serve only the evaluation they were
  compiled for: the same program-relevant config, batch, keyframe budget, image size and tasks."""
  from anybimanual_jax.training import train as train_lib
  run, _ = tiny_run
  config = train_lib.read_config(run)
  compiled = evaluate.CompiledRollouts(evaluate.eval_signature(config), (2, 2, (16, 16)), {})
  with pytest.raises(ValueError, match=r"no rollouts compiled ahead for tasks \['handover_easy'\]"):
    evaluate.bind(compiled, config, None, {}, [TASK], 2, 2, (16, 16))
  with pytest.raises(ValueError, match=r"\(batch, max_steps, image size\) \(2, 2, \(16, 16\)\)"):
    evaluate.bind(compiled, config, None, {}, [TASK], 4, 2, (16, 16))
  other = config.replace(data=dataclasses.replace(config.data, bounds=(-1, -1, 0, 1, 1, 2)))
  with pytest.raises(ValueError, match="another config"):
    evaluate.bind(compiled, other, None, {}, [TASK], 2, 2, (16, 16))
  # The training schedule and data are not part of the program.
  trained_longer = config.replace(train=dataclasses.replace(config.train, num_steps=98),
                                  data=dataclasses.replace(config.data, max_episodes=1))
  assert evaluate.eval_signature(trained_longer) == compiled.signature
  shapes = evaluate.init_params(config, abstract=True)
  assert all(isinstance(x, jax.ShapeDtypeStruct) for x in jax.tree_util.tree_leaves(shapes))


def _no_compile(monkeypatch):
  """Makes any env construction (the first compile-bound step) fail the test."""
  def fail(*a, **k):
    raise AssertionError("an env was built before the run was checked")
  monkeypatch.setattr(evaluate, "make_env", fail)


def test_evaluation_cut_short_resumes_after_its_last_finished_task(tiny_run, tiny_demo_root,
                                                                   tmp_path, monkeypatch):
  """Each task's episodes are saved as it ends (OUT/tasks/<task>.json); a rerun with the same settings
  reuses them without building or running the task again, and a complete evaluation keeps them (an
  evaluation of more tasks into the same folder reuses them)."""
  run, lang = tiny_run
  out = str(tmp_path / "eval")
  argv = ["--run", run, "--episodes", "2", "--batch", "2", "--max-steps", "2",
          "--data", tiny_demo_root, "--lang", lang, "--out", out]

  def interrupted(*args, **kwargs):
    raise KeyboardInterrupt
  with monkeypatch.context() as m:
    m.setattr(evaluation, "write_results", interrupted)   # cut short after the last task
    with pytest.raises(KeyboardInterrupt):
      evaluate.main(argv)
  assert not os.path.exists(os.path.join(out, evaluate.RESULTS_FILE))
  with open(os.path.join(out, evaluate.TASKS_DIR, f"{TASK}.json")) as f:
    saved = json.load(f)
  assert [r["seed"] for r in saved["records"]] == list(evaluation.evaluation_seeds(2))
  assert saved["settings"]["episodes"] == 2 and saved["settings"]["image_size"] == [16, 16]

  tasks_dir = os.path.join(out, evaluate.TASKS_DIR)
  shutil.copytree(tasks_dir, tmp_path / "saved")
  # Other settings (3 episodes): the saved task is not reused, so its env is built again.
  with monkeypatch.context() as m:
    _no_compile(m)
    with pytest.raises(AssertionError, match="env was built"):
      evaluate.main([a if a != "2" else "3" for a in argv[:4]] + argv[4:])
  # A temporary or unreadable file beside it is ignored.
  with open(os.path.join(tasks_dir, f".{TASK}.json.1.ab.tmp"), "w") as f:
    f.write('{"task": ')
  assert list(evaluate.finished_tasks(out, saved["settings"])) == [TASK]
  assert evaluate.finished_tasks(out, {**saved["settings"], "step": 2}) == {}
  assert saved["settings"]["run"] == os.path.abspath(run)   # --out may name any folder

  def not_again(*args, **kwargs):
    raise AssertionError("a finished task was run again")
  with monkeypatch.context() as m:
    _no_compile(m)
    m.setattr(evaluation, "evaluate_task", not_again)
    result = evaluate.main(argv)
  assert [r._asdict() for r in result["records"]] == saved["records"]
  with open(os.path.join(out, evaluate.RESULTS_FILE)) as f:
    rows = {r["name"]: r for r in json.load(f)}
  assert rows[TASK]["episodes"] == 2
  assert list(evaluate.finished_tasks(out, saved["settings"])) == [TASK]


def test_evaluate_missing_or_incomplete_checkpoint(tiny_run, tmp_path, monkeypatch):
  run, lang = tiny_run
  _no_compile(monkeypatch)
  common = ["--tasks", TASK, "--episodes", "1", "--lang", lang]
  with pytest.raises(FileNotFoundError, match="not a directory"):
    evaluate.main(["--run", str(tmp_path / "nope")] + common)
  bare = tmp_path / "bare"
  bare.mkdir()
  with pytest.raises(FileNotFoundError, match="config.json"):
    evaluate.main(["--run", str(bare)] + common)
  shutil.copy(os.path.join(run, "config.json"), bare / "config.json")
  with pytest.raises(FileNotFoundError, match="no checkpoints directory"):
    evaluate.main(["--run", str(bare)] + common)
  with pytest.raises(FileNotFoundError, match="no checkpoint at step 3"):
    evaluate.main(["--run", run, "--step", "3"] + common)
  broken = tmp_path / "broken"
  shutil.copytree(run, broken)
  os.remove(broken / "checkpoints" / "4" / "_CHECKPOINT_METADATA")
  with pytest.raises(ValueError, match=r"checkpoints/4: incomplete checkpoint"):
    evaluate.main(["--run", str(broken)] + common)
  # The older checkpoint is still usable: the checks pass, and the (patched) env build is reached.
  with pytest.raises(AssertionError, match="env was built"):
    evaluate.main(["--run", str(broken), "--step", "2"] + common)


def test_evaluate_config_mismatch(tiny_run, tmp_path, monkeypatch):
  run, lang = tiny_run
  _no_compile(monkeypatch)
  common = ["--tasks", TASK, "--episodes", "1", "--lang", lang]
  edited = tmp_path / "edited"
  shutil.copytree(run, edited)
  cfg = json.load(open(edited / "config.json"))
  cfg["model"]["stem_dim"] = 2 * cfg["model"]["stem_dim"]
  json.dump(cfg, open(edited / "config.json", "w"))
  with pytest.raises(ValueError, match=r"does not match .*config.json.*parameter"):
    evaluate.main(["--run", str(edited)] + common)
  with pytest.raises(ValueError, match=r"config.json has kind='peract2' but the given config has "
                                       r"kind='peract_lf'"):
    evaluate.main(["--run", run, "--config", "experiments/configs/peract_lf.py:tiny"] + common)
  with pytest.raises(ValueError, match="--tasks"):
    evaluate.main(["--run", run, "--tasks", "open_drawer", "--lang", lang])


def _kind_params(config, obs, bank=None):
  import jax
  from anybimanual_jax.training import train as train_lib
  module = train_lib.build_model(config)
  args = evaluate._test_inputs(obs, config, bank)
  return module.init(jax.random.key(0), *args, deterministic=True)["params"]


def test_test_time_inputs_per_kind():
  """Teacher-forced actions become None (PerAct-LF predicts its leader); a unimanual PerAct sees its
  arm's proprio at its slot of the [right | left] layout that the kind slices."""
  from anybimanual_jax.models import config as config_lib
  from experiments.configs import common
  lf = common.load_config("experiments/configs/peract_lf.py:tiny")
  obs = config_lib.example_observation(lf.model, 2, num_arms=2)
  args = evaluate._test_inputs(obs, lf)
  assert len(args) == 2 and args[1] is None
  uni = common.load_config("experiments/configs/peract.py:tiny").replace(arm="left")
  one_arm = obs._replace(proprio=obs.proprio[:, 4:])
  (seen,) = evaluate._test_inputs(one_arm, uni)
  np.testing.assert_array_equal(seen.proprio, one_arm.proprio)


def test_anybimanual_predict_and_introspect():
  """The kind-generic predict / introspect on a tiny AnyBimanual: skill weights per arm and the
  visual aligner's masks are captured (no training, no simulator)."""
  import jax
  from anybimanual_jax.models import config as config_lib
  from anybimanual_jax.models import skill_manager
  from anybimanual_jax.training import train as train_lib
  from experiments.configs import common
  if "anybimanual" not in train_lib.MODEL_KINDS:
    pytest.skip("the 'anybimanual' training kind is not registered in this checkout")
  config = common.load_config("experiments/configs/anybimanual.py:tiny")
  k = config.anybimanual.num_skills
  m = config.model
  bank = skill_manager.random_skill_bank(jax.random.key(1), k, m.lang_len, m.lang_dim)
  obs = config_lib.example_observation(m, 2, num_arms=2)
  params = _kind_params(config, obs, bank)
  q = jax.jit(evaluate.make_predict(config, bank))(params, obs)
  v = m.voxel_size
  assert q.translation.shape == (2, 2, v, v, v)
  q2, aux, masks = jax.jit(evaluate.make_introspect(config, bank))(params, obs)
  np.testing.assert_allclose(q2.translation, q.translation, rtol=1e-5, atol=1e-5)
  assert aux["skill_weights"].shape == (2, 2, k) and aux["entropy"].shape == (2, 2)
  assert masks.shape == (2, 2, m.num_voxel_tokens, m.token_dim)
  no_aligner = config.replace(anybimanual=dataclasses.replace(config.anybimanual,
                                                              use_visual_aligner=False))
  _, _, none = jax.jit(evaluate.make_introspect(no_aligner, bank))(
      _kind_params(no_aligner, obs, bank), obs)
  assert none is None
