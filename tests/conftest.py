"""Compile (or load from numba's cache) the simulator's firmware step and the flight
code once, before any test starts a process: the processes then load the cache in
well under a second instead of compiling in a test's time budget."""

from sitl import fw


def pytest_sessionstart(session) -> None:
    fw.load()
