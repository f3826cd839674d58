"""Compile (or load from numba's cache) the simulator's firmware step and the flight
code once, before any test starts a process: the processes then load the cache in
well under a second instead of compiling in a test's time budget.

The suite runs on two pytest-xdist workers (pyproject's ``addopts``):

* tests marked ``realtime`` (real processes on wall-clock time: the simulator's UDP
  server, MAVSDK, the broker) all run on one worker, one at a time as before;
* the others, the fast co-simulation's CPU-bound flights, run beside them at a lower
  CPU priority (nice 10): when a real-time test's processes want the CPU they get it,
  as if they ran alone. Where the priority cannot be raised back (not root), nothing
  is niced and a real-time test runs with nothing beside it instead;
* tests marked ``exclusive`` (a 1 kHz loop in wall time: the companion, the
  real-time loop) always run with nothing beside them.

"With nothing beside it" is a file lock: every test holds it shared while it runs
(setup to teardown), a test that must run alone holds it exclusive.
"""

import fcntl
import os
import tempfile

import pytest

from sitl import fw

NICE = 10


def pytest_sessionstart(session) -> None:
    fw.load()


def pytest_collection_modifyitems(config, items) -> None:
    for item in items:
        if item.get_closest_marker("realtime") or item.get_closest_marker("exclusive"):
            item.add_marker(pytest.mark.xdist_group("realtime"))


def _renice_ok() -> bool:
    return hasattr(os, "setpriority") and os.geteuid() == 0


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_protocol(item, nextitem):
    run = os.environ.get("PYTEST_XDIST_TESTRUNUID")    # the same in every worker of a run
    if run is None:                                     # one process: nothing to share
        yield
        return
    realtime = item.get_closest_marker("realtime") is not None
    exclusive = item.get_closest_marker("exclusive") is not None
    renice = _renice_ok()
    if renice:
        os.setpriority(os.PRIO_PROCESS, 0, 0 if realtime or exclusive else NICE)
    alone = exclusive or (realtime and not renice)
    with open(os.path.join(tempfile.gettempdir(), f"mavform-tests-{run}.lock"), "a") as f:
        fcntl.flock(f, fcntl.LOCK_EX if alone else fcntl.LOCK_SH)
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)
