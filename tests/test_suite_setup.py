"""The test suite's own set-up (tests/conftest.py)."""
import conftest


def _read_by_xdist(nodeid: str, group: str) -> bool:
  """pytest-xdist (--dist loadgroup) takes a test's group from '<node id>@<group>' only when the '@'
  comes after the last ']'; otherwise it schedules the test on its own, and tests that share a
  compiled function compile it on both workers at once."""
  tagged = f"{nodeid}@{group}"
  return tagged.rfind("@") > tagged.rfind("]")


def test_xdist_groups_are_read_by_xdist(request):
  assert not _read_by_xdist("t.py::test_a[turn_tap]", "t[turn_tap]")     # the check can fail
  assert _read_by_xdist("t.py::test_a[turn_tap]", conftest.xdist_group("t", "turn_tap"))
  assert conftest.xdist_group("t") == "t"
  for item in request.session.items:       # every collected test (all of them in a full run)
    groups = [mark.args[0] for mark in item.iter_markers("xdist_group")]
    assert groups, f"{item.nodeid} has no xdist group"
    assert all(_read_by_xdist(item.nodeid, g) for g in groups), f"{item.nodeid}: groups {groups}"
