"""Compile (or load from numba's cache) the simulator's firmware step and the flight
code once, before any test starts a process: the processes then load the cache in
well under a second instead of compiling in a test's time budget.

The suite runs on two pytest-xdist workers (pyproject's ``addopts``). Tests marked
``realtime`` (real processes on wall-clock time: the simulator's UDP server, MAVSDK,
the broker, the companion's 1 kHz loop) all run on one worker, one at a time as
before, so no two of them compete for the CPU; the fast co-simulation tests, which
are CPU-bound, fill the other worker."""

import pytest

from sitl import fw


def pytest_sessionstart(session) -> None:
    fw.load()


def pytest_collection_modifyitems(config, items) -> None:
    for item in items:
        if item.get_closest_marker("realtime") is not None:
            item.add_marker(pytest.mark.xdist_group("realtime"))
