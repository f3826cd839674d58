"""The pytest plugin for users (mavform.testing.plugin): docs/testing.md's example, a
user's own MAVSDK offboard script and its test, runs in a fresh temporary project and
passes; a failing test gets the simulator's output in its report."""

from __future__ import annotations

import importlib.metadata
import re
import tomllib
from pathlib import Path

import pytest

pytest_plugins = ("pytester",)
pytestmark = pytest.mark.realtime       # wall-clock processes: one at a time (conftest)

ROOT = Path(__file__).resolve().parent.parent
DOC = ROOT / "docs" / "testing.md"


def doc_files() -> dict[str, str]:
    """The code blocks of docs/testing.md that start with a ``# FILE.py`` line."""
    out = {}
    for block in re.findall(r"```python\n(.*?)```", DOC.read_text(), re.S):
        first, _, rest = block.partition("\n")
        m = re.fullmatch(r"# (\w+)\.py", first.strip())
        if m:
            out[m.group(1)] = rest
    return out


def plugin_args() -> list[str]:
    """``-p mavform.testing.plugin`` unless the installed mavform registers it already
    (its ``pytest11`` entry point, what ``pip install mavform`` users get)."""
    eps = importlib.metadata.entry_points(group="pytest11")
    return [] if any(ep.value == "mavform.testing.plugin" for ep in eps) else [
        "-p", "mavform.testing.plugin"]


def test_the_entry_point_is_declared():
    meta = tomllib.loads((ROOT / "pyproject.toml").read_text())
    assert meta["project"]["entry-points"]["pytest11"] == {"mavform": "mavform.testing.plugin"}


@pytest.mark.timeout(120)
def test_the_docs_example_passes_in_a_fresh_project(pytester):
    files = doc_files()
    assert set(files) == {"my_mission", "test_my_mission"}
    pytester.makepyfile(**files)
    res = pytester.runpytest_subprocess(*plugin_args(), "-p", "no:cacheprovider", timeout=110)
    assert res.ret == 0, res.stdout.str()[-3000:]
    res.assert_outcomes(passed=1)


@pytest.mark.timeout(60)
def test_a_failing_test_carries_the_simulators_output(pytester):
    """Also: options are checked, and the formation fixture's parts are up."""
    pytester.makepyfile(test_fails='''
import pytest

@pytest.mark.mavform(vehicles=2, vision="external")
def test_fails(mavform_sitl):
    assert [v.sysid for v in mavform_sitl.vehicles] == [1, 2]
    assert mavform_sitl.vehicles[1].api_port == mavform_sitl.vehicles[0].api_port + 1
    assert mavform_sitl.vehicles[0].pymavlink.startswith("udpin:127.0.0.1:")
    assert False, "on purpose"

@pytest.mark.mavform(vehicle=3)
def test_typo(mavform_sitl):
    pass

@pytest.mark.mavform(start=False)
def test_formation_parts(mavform_formation):
    f = mavform_formation
    assert f.broker.url.startswith("mqtt://127.0.0.1:") and f.broker.running
    assert len(f.sim.vehicles) == 2 and f.stations == {}
    assert "vision external" in f.sim.log()
''')
    res = pytester.runpytest_subprocess(*plugin_args(), "-p", "no:cacheprovider", timeout=50)
    out = res.stdout.str()
    res.assert_outcomes(passed=1, failed=1, errors=1)
    assert "on purpose" in out
    assert "mavform sitl output" in out and "mavform sitl: 2 vehicle(s), vision external" in out
    assert "unknown option(s) ['vehicle']" in out
