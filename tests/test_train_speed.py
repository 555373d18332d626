"""benchmarks/train_speed.py's runs: configurations in their own subprocesses; with --compile-together
their compiles overlap and their timed steps do not."""
import json

import pytest

from benchmarks import train_speed


def test_variants_must_match_the_kinds():
  with pytest.raises(SystemExit):
    train_speed.main(["--kind", "peract2,anybimanual", "--variant", "tiny,tiny,tiny"])


@pytest.mark.slow
def test_compile_together_times_one_configuration_at_a_time(tmp_path):
  out = tmp_path / "pair.json"
  train_speed.main(["--kind", "peract2,anybimanual", "--variant", "tiny", "--batch", "2",
                    "--precision", "float32", "--steps", "2", "--warmup", "0", "--compile-together",
                    "--out", str(out)])
  results = json.loads(out.read_text())
  assert [(r["kind"], r["variant"], r["batch"]) for r in results] == [
      ("peract2", "tiny", 2), ("anybimanual", "tiny", 2)], results
  first, second = results
  assert all(r["step_s"] > 0 and r["params"] > 0 for r in results)
  assert first["params"] != second["params"]            # two models, not one twice
  # Both compiled before either was timed; the second timed after the first finished.
  assert max(r["compiled_at"] for r in results) <= first["timed_from"]
  assert first["timed_to"] <= second["timed_from"]


def test_devices_flag_is_checked(capsys):
  for bad, message in (("0", "counts must be >= 1"), ("x", "comma-separated device counts"),
                       ("64", "devices exist")):
    with pytest.raises(SystemExit):
      train_speed.main(["--kind", "peract2", "--variant", "tiny", "--devices", bad])
    assert message in capsys.readouterr().err


def test_scaling_table_efficiency_is_against_the_fewest_devices():
  """Efficiency = samples/s / (N / N_min x samples/s on N_min devices), per configuration and batch
  per device; a failed run is listed, not used."""
  row = dict(kind="peract2", variant="paper", precision="bfloat16", peak_bytes=None, final_loss=1.0)
  results = [dict(row, batch=4, devices=1, samples_per_s=40.0),
             dict(row, batch=8, devices=2, samples_per_s=72.0),      # 72 / 80 = 90%
             dict(row, batch=32, devices=8, samples_per_s=240.0),    # 240 / 320 = 75%
             dict(row, batch=16, devices=4, error="RESOURCE_EXHAUSTED")]
  lines = train_speed._scaling_table(results).splitlines()[2:]
  assert [l.split("|")[8].strip() for l in lines[:3]] == ["100%", "90%", "75%"]
  assert "failed: RESOURCE_EXHAUSTED" in lines[3]
