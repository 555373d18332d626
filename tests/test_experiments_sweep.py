"""experiments.sweep and experiments.reproduce: plans (dry runs, names, skips), the tables, and tiny
end-to-end runs on the CPU (slow)."""
import argparse
import json
import os
import shutil
import textwrap
import time

import pytest

from experiments import reproduce
from experiments import sweep

TASK = "handover_easy"
TINY = ["--set", "train.num_steps=4", "--set", "train.updates_per_call=2",
        "--set", "train.checkpoint_every=2", "--set", "train.log_every=2", "--set", "train.batch_size=2"]


def _config_file(tmp_path, body: str) -> str:
  path = tmp_path / "cfg.py"
  path.write_text(textwrap.dedent("""
      from experiments.configs import common

      def get_config(variant="small"):
          return common.base_config("peract2", variant)
      """) + textwrap.dedent(body))
  return str(path)


def test_sweep_plan_names_and_dry_run(tmp_path, capsys):
  cfg = _config_file(tmp_path, """
      def sweeps(variant="small"):
          return {"lr": [{"optim.learning_rate": "1e-3"}, {"optim.learning_rate": "2e-3"}],
                  "clash": [{"a.x": "1"}, {"b.x": "1"}]}
      """)
  out = str(tmp_path / "sw")
  listed = sweep.main(["--config", f"{cfg}:tiny", "--sweep", "lr", "--out", out, "--seeds", "0,1",
                       "--dry-run"])
  assert [r["name"] for r in listed] == ["00_learning_rate-1e-3_seed0", "00_learning_rate-1e-3_seed1",
                                         "01_learning_rate-2e-3_seed0", "01_learning_rate-2e-3_seed1"]
  assert all(r["state"] == "new" for r in listed) and not os.path.exists(out)
  assert "01_learning_rate-2e-3_seed1" in capsys.readouterr().out
  # Short names that collide fall back to the full dotted keys.
  specs = sweep.make_plan(sweep.load_sweep(f"{cfg}:tiny", "clash"), [0], out)
  assert [s.name for s in specs] == ["00_a.x-1_seed0", "01_b.x-1_seed0"]
  with pytest.raises(ValueError, match=r"--sweep 'nope'.*available: \['clash', 'lr'\]"):
    sweep.main(["--config", f"{cfg}:tiny", "--sweep", "nope", "--out", out, "--dry-run"])
  # Every run's overrides are checked before anything runs (naming the run and the key).
  with pytest.raises(ValueError, match=r"run 00_a.x-1_seed0: .*unknown config key 'a'"):
    sweep.main(["--config", f"{cfg}:tiny", "--sweep", "clash", "--out", out, "--dry-run"])


def test_sweep_single_sweep_convention(tmp_path):
  cfg = _config_file(tmp_path, """
      def sweep(variant="small"):
          return [{"optim.learning_rate": "1e-3"}]
      """)
  assert sweep.load_sweeps(f"{cfg}:tiny") == {"default": [{"optim.learning_rate": "1e-3"}]}


def test_evaluated_needs_every_task_the_run_trained_on(tmp_path):
  """An evaluation of a --tasks group (one device call's share) is not the run's evaluation."""
  import dataclasses
  from anybimanual_jax.training import train as train_lib
  from experiments.configs import common
  config = common.load_config(os.path.join(reproduce.CONFIG_DIR, "peract2.py:tiny"))
  config = dataclasses.replace(config, data=dataclasses.replace(
      config.data, tasks=("handover_easy", "lift_ball")))
  run = str(tmp_path / "run")
  train_lib.save_config(config, run)
  ev = tmp_path / "run" / "eval" / "step_4"
  ev.mkdir(parents=True)
  (ev / "results.json").write_text("[]")
  for tasks, episodes, want in ((["lift_ball"], 2, False), (["handover_easy", "lift_ball"], 3, False),
                                (["handover_easy", "lift_ball", "push_box"], 2, True)):
    (ev / "eval_info.json").write_text(json.dumps({"episodes": episodes, "tasks": tasks}))
    assert sweep.evaluated(run, 4, 2) is want, (tasks, episodes)


def test_sweep_tables_from_results(tmp_path, monkeypatch):
  """collect() reads each run's evaluation and averages seeds per grid point."""
  specs = sweep.make_plan([{"optim.learning_rate": "1e-3"}], [0, 1], str(tmp_path))
  for spec, rate in zip(specs, (0.5, 1.0)):
    ev = os.path.join(spec.dir, "eval", "step_4")
    os.makedirs(ev)
    json.dump({"episodes": 2}, open(os.path.join(ev, "eval_info.json"), "w"))
    json.dump([{"name": TASK, "kind": "task", "success": rate},
               {"name": "Long", "kind": "group", "success": rate},
               {"name": "Average", "kind": "average", "success": rate}],
              open(os.path.join(ev, "results.json"), "w"))
  monkeypatch.setattr(sweep, "trained_step", lambda d: (4, 4))   # (stub configs, not full ones)
  rows = sweep.collect(specs, str(tmp_path), episodes=2)
  assert [r["average"] for r in rows] == [0.5, 1.0]
  data = json.load(open(tmp_path / "results.json"))
  assert data["points"][0]["mean"] == 0.75 and data["points"][0]["std"] == 0.25
  md = (tmp_path / "results.md").read_text()
  assert "| 00_learning_rate-1e-3_seed1 | 1 | 4 | 100.0 | 100.0 | 100.0 |" in md
  assert "75.0 ± 25.0" in md


@pytest.mark.slow
def test_sweep_two_points_end_to_end_and_resume(tiny_demo_root, tmp_path):
  cfg = _config_file(tmp_path, """
      def sweeps(variant="small"):
          return {"lr": [{"optim.learning_rate": "1e-3"}, {"optim.learning_rate": "4e-3"}]}
      """)
  out = str(tmp_path / "sw")
  argv = ["--config", f"{cfg}:tiny", "--sweep", "lr", "--data", tiny_demo_root, "--out", out,
          "--tasks", TASK, "--lang", str(tmp_path / "lang"), "--episodes", "1", "--batch", "1",
          "--max-steps", "1", "--image-size", "16"] + TINY
  rows = sweep.main(argv)
  assert [r["step"] for r in rows] == [4, 4] and all(r["average"] is not None for r in rows)
  assert all(set(r["success"]) == {TASK} for r in rows)
  for name in ("results.md", "results.csv", "results.json", "sweep.json"):
    assert os.path.isfile(os.path.join(out, name))
  lrs = [json.load(open(os.path.join(out, r["name"], "config.json")))["optim"]["learning_rate"]
         for r in rows]
  assert lrs == [1e-3, 4e-3]
  # Resume: everything is done, so nothing is trained or evaluated again.
  metrics = [os.path.getmtime(os.path.join(out, r["name"], "metrics.jsonl")) for r in rows]
  start = time.perf_counter()
  again = sweep.main(argv)
  assert time.perf_counter() - start < 20
  assert [r["average"] for r in again] == [r["average"] for r in rows]
  assert metrics == [os.path.getmtime(os.path.join(out, r["name"], "metrics.jsonl")) for r in rows]
  listed = sweep.main(argv + ["--dry-run"])
  assert [r["state"] for r in listed] == ["evaluated", "evaluated"]


# ---------------------------------------------------------------------------------------------------
# reproduce
def test_reproduce_plan_and_skips(tmp_path, capsys, monkeypatch):
  monkeypatch.setattr(reproduce, "pretraining_available", lambda: False)
  out = reproduce.main(["--table", "1", "--variant", "tiny", "--out", str(tmp_path / "t1"),
                        "--tasks", TASK, "--dry-run"])
  entries = out["entries"]
  assert [(e["row"].id, e["demos"]) for e in entries] == [
      ("peract2", 2), ("peract_lf", 2), ("peract2_pretrained", 2), ("peract_anybimanual", 2),
      ("peract_lf_anybimanual", 2)]
  skips = {e["row"].id: e["skip"] for e in entries}
  assert skips["peract2"] is None and skips["peract_lf"] is None
  assert "pretrain_unimanual.py" in skips["peract2_pretrained"]
  monkeypatch.setattr(reproduce, "pretraining_available", lambda: True)
  entries = reproduce.plan(1, "tiny", (20, 100), None, {}, str(tmp_path))
  lf = [e for e in entries if e["row"].id == "peract_lf_anybimanual"]
  assert len(lf) == 2 and "anybimanual.backbone" in lf[0]["skip"]
  assert len(reproduce.plan(2, "small", (100,), None, {}, str(tmp_path))) == 5
  with pytest.raises(ValueError, match="--rows"):
    reproduce.plan(1, "tiny", (2,), ["nope"], {}, str(tmp_path))


def test_reproduce_demo_workers_reach_both_demo_generators(tmp_path, monkeypatch):
  """--demo-workers goes to generate_demos (bimanual demos) and to pretrain_unimanual (its demos)."""
  from experiments import generate_demos
  from experiments import pretrain_unimanual
  seen = {}
  monkeypatch.setattr(generate_demos, "main", lambda argv: seen.setdefault("bimanual", argv))
  monkeypatch.setattr(pretrain_unimanual, "main", lambda argv: seen.setdefault("pretrain", argv))
  args = reproduce.parse_args(["--table", "1", "--variant", "tiny", "--out", str(tmp_path),
                               "--demo-workers", "3"])
  reproduce.stage_demos(str(tmp_path / "demos"), [TASK], 2, 16, "bimanual", 8, args.demo_workers)
  reproduce.stage_pretrain(args, "tiny", {})
  for argv, flag in ((seen["bimanual"], "--workers"), (seen["pretrain"], "--demo-workers")):
    assert argv[argv.index(flag) + 1] == "3"
  with pytest.raises(SystemExit):
    reproduce.parse_args(["--table", "1", "--out", str(tmp_path), "--demo-workers", "0"])


def test_reproduce_compiles_ahead_only_the_tasks_left_to_evaluate(tmp_path, monkeypatch):
  """A row whose evaluation was cut short (tasks saved under eval/step_N/tasks/) compiles ahead only
  the tasks it did not finish, and nothing when it finished them all."""
  from experiments import evaluate
  entry = reproduce.plan(1, "tiny", (2,), ["peract2"], {}, str(tmp_path))[0]
  args = argparse.Namespace(batch=2, episodes=2, videos=0, max_steps=2, image_size=16,
                            compile_workers=2, out=str(tmp_path))
  monkeypatch.setattr(reproduce.sweep_lib, "trained_step", lambda run: (4, 4))
  monkeypatch.setattr(evaluate, "task_language", lambda tasks, config, lang: ({}, None))
  compiled = []
  monkeypatch.setattr(evaluate, "compile_rollouts",
                      lambda config, tasks, *a: compiled.append(list(tasks)) or "rollouts")
  settings = evaluate.eval_settings(entry["dir"], 4, 2, 2, 2, (16, 16), 0)
  out_dir = reproduce.sweep_lib.eval_dir(entry["dir"], 4)
  evaluate.save_task(out_dir, "press_buttons", settings, [], 1.0, None)
  tasks = ["handover_easy", "press_buttons"]
  assert reproduce.compile_ahead(args, entry, "tiny", {}, None, tasks, None) == "rollouts"
  evaluate.save_task(out_dir, "handover_easy", {**settings, "episodes": 3}, [], 1.0, None)
  assert reproduce.compile_ahead(args, entry, "tiny", {}, None, tasks, None) == "rollouts"
  evaluate.save_task(out_dir, "handover_easy", settings, [], 1.0, None)
  assert reproduce.compile_ahead(args, entry, "tiny", {}, None, tasks, None) is None
  assert compiled == [["handover_easy"], ["handover_easy"]]


def test_reproduce_table_layout_with_paper_numbers(tmp_path):
  """Ours beside the paper's (REFERENCE.md) averages; rows without a paper number show '—'."""
  entries = reproduce.plan(1, "tiny", (100,), ["peract2", "peract_lf"], {}, str(tmp_path))
  result = {"step": 4, "rows": [
      {"name": TASK, "kind": "task", "success": 0.25, "ci_low": 0.1, "ci_high": 0.5, "episodes": 4},
      {"name": "Long", "kind": "group", "success": 0.25},
      {"name": "Average", "kind": "average", "success": 0.25}]}
  entries[0].update(result=result, status="done")
  entries[1].update(status="failed: ValueError: x")
  rows = reproduce.table_rows(entries)
  path = reproduce.write_table(str(tmp_path), 1, "tiny", rows, [TASK], 4)
  md = open(path).read()
  assert "| PerAct2 | 100 | 25.0 | 25.0 | 14.67 |" in md
  assert "| PerAct-LF | 100 | — | — | — |" in md
  assert "PerAct-LF (100 demos): failed: ValueError: x" in md
  assert json.load(open(tmp_path / "table1.json"))["rows"][0]["paper_average"] == 14.67
  rows2 = reproduce.table_rows([dict(e, row=r) for e, r in zip(entries, reproduce.TABLE2[:1])])
  md2 = open(reproduce.write_table(str(tmp_path), 2, "tiny", rows2, [TASK], 4)).read()
  assert "| method | demos | Long | Generalized | Sync | avg (ours) | avg (paper) |" in md2
  assert "| PerAct2 | 100 | 25.0 | — | — | 25.0 | 14.67 |" in md2


def test_reproduce_table_only_gathers_existing_evaluations(tmp_path):
  """--table-only: the table from run directories gathered into one --out (no checkpoints), the
  latest step evaluated with --episodes; nothing is trained or evaluated."""
  out = tmp_path / "t1"
  rows = [{"name": TASK, "kind": "task", "success": 0.5, "ci_low": 0.2, "ci_high": 0.8, "episodes": 4},
          {"name": "Average", "kind": "average", "success": 0.5}]
  for step, episodes, success in ((2, 4, 0.25), (4, 4, 0.5), (6, 2, 1.0)):
    d = out / "runs" / "peract2_2demos" / "eval" / f"step_{step}"
    d.mkdir(parents=True)
    (d / "eval_info.json").write_text(json.dumps({"episodes": episodes}))
    (d / "results.json").write_text(json.dumps(
        [dict(r, success=success) for r in rows]))
  result = reproduce.main(["--table", "1", "--variant", "tiny", "--out", str(out), "--tasks", TASK,
                           "--rows", "peract2,peract_lf", "--episodes", "4", "--table-only"])
  by_row = {r["row"]: r for r in result["rows"]}
  assert by_row["peract2"]["step"] == 4 and by_row["peract2"]["average"] == 0.5
  assert by_row["peract_lf"]["status"] == "not evaluated (4 episodes)"
  md = (out / "table1.md").read_text()
  assert "| PerAct2 | 2 | 50.0 | 50.0 | — |" in md
  assert not (out / "demos").exists()


@pytest.mark.slow
def test_reproduce_tiny_table1_end_to_end(tiny_demo_root, tmp_path):
  """demos (resumed from the fixture's) -> unimanual pretraining -> AnyBimanual transferred from it ->
  evaluation -> table1.md; the row without a model skipped with its reason. (The PerAct2 rows run
  the same train/evaluate stage without --init-from; see the sweep test.)"""
  out = tmp_path / "t1"
  for sub in ("demos", "demos_uni"):   # the kind 'peract' pretrains its arm on bimanual demos here
    shutil.copytree(os.path.join(tiny_demo_root, TASK), out / sub / TASK)
  result = reproduce.main(["--table", "1", "--variant", "tiny", "--out", str(out), "--tasks", TASK,
                           "--uni-tasks", TASK, "--rows", "peract_anybimanual,peract_lf_anybimanual",
                           "--episodes", "1", "--batch", "1", "--max-steps", "1",
                           "--compile-workers", "2"])
  rows = {r["row"]: r for r in result["rows"]}
  assert rows["peract_anybimanual"]["status"] == "done", rows["peract_anybimanual"]["status"]
  # --compile-workers > 1: the evaluation rollouts compiled (from the config) while the row trained.
  info = json.load(open(out / "runs" / "peract_anybimanual_2demos" / "eval" / "step_4" / "eval_info.json"))
  assert info["compiled_ahead"]
  assert rows["peract_anybimanual"]["step"] == 4
  assert 0.0 <= rows["peract_anybimanual"]["average"] <= 1.0
  assert rows["peract_lf_anybimanual"]["status"].startswith("skipped")
  md = (out / "table1.md").read_text()
  assert "| PerAct + AnyBimanual | 2 |" in md and "PerAct-LF + AnyBimanual (2 demos): skipped" in md
  run = out / "runs" / "peract_anybimanual_2demos"
  cfg = json.load(open(run / "config.json"))
  assert cfg["kind"] == "anybimanual" and cfg["data"]["max_episodes"] == 2
  assert cfg["data"]["tasks"] == [TASK] and cfg["init_from"] == str(out / "pretrain")
  assert (run / "transfer.json").is_file()
  assert json.load(open(out / "pretrain" / "config.json"))["kind"] == "peract"


def test_sweep_per_device_scheduling(tmp_path):
  """--devices per-run: one subprocess per run, never two on one device at a time."""
  import sys
  specs = sweep.make_plan([{"x.a": str(i)} for i in range(3)], [0], str(tmp_path))
  script = ("import os, time; d = os.environ['CUDA_VISIBLE_DEVICES']; "
            "open(os.path.join(%r, 'busy_' + d), 'x'); time.sleep(0.3); "
            "os.remove(os.path.join(%r, 'busy_' + d)); print('device', d)") % ((str(tmp_path),) * 2)
  codes = sweep.run_per_device(None, specs, [], 2, poll_s=0.05,
                               command=lambda argv, spec: [sys.executable, "-c", script])
  assert codes == {s.name: 0 for s in specs}   # 'busy_<d>' exists already -> the child would fail
  devices = [open(os.path.join(s.dir, "sweep.log")).read().split()[-1] for s in specs]
  assert sorted(set(devices)) <= ["0", "1"] and len(set(devices)) == 2
