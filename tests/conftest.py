"""Compile (or load from numba's cache) the simulator's firmware step and the flight
code once, before any test starts a process: the processes then load the cache in
well under a second instead of compiling in a test's time budget.

The suite runs on two pytest-xdist workers (pyproject's ``addopts``):

* tests marked ``realtime`` (real processes on wall-clock time: the simulator's UDP
  server, MAVSDK, the broker) all run on one worker, one at a time as before, while
  the fast co-simulation tests, which are CPU-bound, run on the other;
* tests marked ``exclusive`` too (a 1 kHz loop in wall time: the companion, the
  real-time loop) run with nothing beside them: every test holds a shared lock on
  one file while it runs (setup to teardown), an exclusive test an exclusive one.
"""

import fcntl
import os
import tempfile

import pytest

from sitl import fw


def pytest_sessionstart(session) -> None:
    fw.load()


def pytest_collection_modifyitems(config, items) -> None:
    for item in items:
        if item.get_closest_marker("realtime") or item.get_closest_marker("exclusive"):
            item.add_marker(pytest.mark.xdist_group("realtime"))


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_protocol(item, nextitem):
    run = os.environ.get("PYTEST_XDIST_TESTRUNUID")    # the same in every worker of a run
    if run is None:                                     # one process: nothing to share
        yield
        return
    with open(os.path.join(tempfile.gettempdir(), f"mavform-tests-{run}.lock"), "a") as f:
        alone = item.get_closest_marker("exclusive") is not None
        fcntl.flock(f, fcntl.LOCK_EX if alone else fcntl.LOCK_SH)
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)
