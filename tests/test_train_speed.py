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
