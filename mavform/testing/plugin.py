"""The pytest plugin (entry point ``pytest11``: ``pip install mavform`` is enough):
mavform's simulator as fixtures for your own tests.

``mavform_sitl``
    ``mavform sitl`` on free loopback ports; yields a :class:`~mavform.testing.sitl.Sitl`
    whose ``vehicles[i].mavsdk`` / ``.pymavlink`` are the URLs to connect to.
``mavform_formation``
    An MQTT broker, ``mavform sitl`` (MOCAP-only vehicles) and the leader and follower
    ground stations; yields a :class:`~mavform.testing.formation.Formation`.

Options by marker (or ``indirect`` parametrization with a dict)::

    @pytest.mark.mavform(vehicles=2, vision="external", speed=4, profile="lab")
    def test_mine(mavform_sitl): ...

When a test fails, the simulator's (and the stations') output is attached to its
report, as a section of the failure.
"""

from __future__ import annotations

import pytest

from mavform.testing.formation import formation
from mavform.testing.sitl import sitl

SITL = {"vehicles": 1, "vision": "internal", "speed": 1.0, "profile": None, "duration": None,
        "extra": ()}
FORMATION = {"plan": "hover", "duration": None, "profile": None, "offset": (-1.0, 0.0, 0.0),
             "station_args": (), "start": True}

_LOGS = pytest.StashKey[list]()


def pytest_configure(config) -> None:
    config.addinivalue_line(
        "markers", "mavform(**options): options of the mavform_sitl fixture (vehicles, vision, "
                   "speed, profile, duration, extra) or mavform_formation (plan, duration, "
                   "profile, offset, station_args, start)")


def _options(request, defaults: dict) -> dict:
    opts = dict(defaults)
    for m in reversed(list(request.node.iter_markers("mavform"))):
        opts.update(m.kwargs)
    opts.update(getattr(request, "param", None) or {})
    unknown = sorted(set(opts) - set(defaults))
    if unknown:
        raise pytest.UsageError(f"{request.fixturename}: unknown option(s) {unknown}; "
                                f"known: {sorted(defaults)}")
    return opts


def _attach(request, title: str, get_log) -> None:
    request.node.stash.setdefault(_LOGS, []).append((title, get_log))


@pytest.fixture
def mavform_sitl(request):
    """``mavform sitl`` with N vehicles on free loopback ports (see the module docstring)."""
    o = _options(request, SITL)
    with sitl(int(o["vehicles"]), speed=float(o["speed"]), vision=o["vision"], extra=o["extra"],
              duration=o["duration"], profile=o["profile"]) as sim:
        _attach(request, "mavform sitl output", sim.log)
        yield sim


@pytest.fixture
def mavform_formation(request, tmp_path):
    """Broker + ``mavform sitl`` + leader and follower stations (module docstring); the
    stations' flight log is in ``tmp_path / "flight"``."""
    o = _options(request, FORMATION)
    with formation(log=tmp_path / "flight", **o) as f:
        _attach(request, "mavform formation output", f.log)
        yield f


@pytest.hookimpl(wrapper=True)
def pytest_runtest_makereport(item, call):
    rep = yield
    if rep.failed:
        for title, get_log in item.stash.get(_LOGS, []):
            try:
                text = get_log()
            except Exception as exc:               # never hide the failure itself
                text = f"(could not read the log: {exc})"
            rep.sections.append((title, text[-20000:]))
    return rep
