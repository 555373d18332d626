"""experiments.quickstart: settings (fast) and the whole pipeline end to end at the smallest settings,
then a second run that skips every stage (slow).

Compile budget (2 CPU cores): the bimanual demos are conftest's tiny real demos (copied, so the demo
stage finds them and skips; it runs for real in the unimanual pretraining stage, which generates 2
push_buttons demos); one PerAct update, one AnyBimanual update and one evaluation rollout are compiled.
"""
import json
import os
import shutil
import time

import pytest

import conftest
from experiments import quickstart

TASK = "handover_easy"


def test_variants_and_flags():
  args = quickstart.parse_args([])
  assert args.variant == "tiny" and args.out == "runs/quickstart"
  assert args.tasks == ("press_buttons", "handover_easy") and args.uni_tasks == ("push_buttons",)
  small = quickstart.parse_args(["--variant", "small", "--episodes", "10", "--tasks", TASK])
  assert small.steps == 2000 and small.episodes == 10 and small.eval_batch == 10 and small.tasks == (TASK,)
  for bad in (["--tasks", "nope"], ["--uni-tasks", TASK], ["--steps", "0"], ["--set", "x"]):
    with pytest.raises(SystemExit):
      quickstart.parse_args(bad)
  config = os.path.join(quickstart.CONFIG_DIR, "anybimanual.py:tiny")
  overrides = quickstart.schedule_overrides(config, 4, 2, ["optim.learning_rate=1e-3"])
  assert overrides == ["--config.train.num_steps=4", "--config.train.updates_per_call=2",
                       "--config.train.checkpoint_every=4", "--config.train.log_every=1",
                       "--config.train.batch_size=2", "--config.optim.learning_rate=1e-3"]


@pytest.mark.slow
def test_quickstart_end_to_end_then_skips(tiny_demo_root, tmp_path):
  data, out = tmp_path / "demos", tmp_path / "qs"
  shutil.copytree(os.path.join(tiny_demo_root, TASK), data / TASK)
  argv = ["--out", str(out), "--data", str(data), "--tasks", TASK, "--demos", "2", "--uni-demos", "2",
          "--image-size", str(conftest.TINY_DEMO_IMAGE), "--pretrain-steps", "4", "--steps", "4",
          "--batch-size", "2", "--episodes", "1", "--max-steps", "1", "--videos", "0"]
  summary = quickstart.main(argv)
  status = {name: s["status"] for name, s in summary["stages"].items()}
  assert status.pop("demos (bimanual)").startswith("skipped")
  assert set(status.values()) == {"done"}, status
  run = out / "anybimanual"
  for path in (out / "pretrain" / "checkpoints" / "4", run / "checkpoints" / "4",
               run / "transfer.json", out / "demos_uni" / "push_buttons" / "manifest.json",
               out / "scene" / "cameras.png", out / "scene" / "voxels.png",
               run / "plots" / "training_curves.png", out / quickstart.SUMMARY_FILE):
    assert path.exists(), path
  results = run / "eval" / "step_4" / "results.json"
  assert summary["results"] == str(run / "eval" / "step_4" / "results.md")
  rows = {r["name"]: r for r in json.loads(results.read_text()) if r["kind"] == "task"}
  assert list(rows) == [TASK] and rows[TASK]["episodes"] == 1
  assert json.loads((out / quickstart.SUMMARY_FILE).read_text())["run"] == str(run)

  # Second run: every stage is found done, nothing is trained, evaluated or plotted again.
  stamps = {p: os.path.getmtime(p) for p in (run / "metrics.jsonl", out / "pretrain" / "metrics.jsonl",
                                             results, run / "plots" / "training_curves.png")}
  start = time.perf_counter()
  again = quickstart.main(argv)
  assert time.perf_counter() - start < 30
  assert all(s["status"].startswith("skipped") for s in again["stages"].values()), again["stages"]
  assert stamps == {p: os.path.getmtime(p) for p in stamps}
