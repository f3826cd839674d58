"""Start ``mavform sitl`` as a real process on free loopback ports, for end-to-end tests."""

from __future__ import annotations

import sys
import time
from contextlib import contextmanager

from procs import free_udp_block, spawn, stop

_free_block = free_udp_block      # the old name (tests/test_sitl_faults.py, benchmarks/)


@contextmanager
def sitl(n: int = 1, speed: float = 1.0, vision: str = "internal", extra=(), duration=None):
    """Yield a dict with ``api`` (the port vehicle i sends to is api + i) and the process.

    After the block, ``stdout`` and ``stderr`` hold the simulator's output (its
    ``--json`` summary on stdout).
    """
    api = free_udp_block(n)
    local = free_udp_block(n)
    gcs_local = free_udp_block(n)
    gcs = free_udp_block(1)
    cmd = [sys.executable, "-m", "sitl", "--vehicles", str(n), "--speed", str(speed),
           "--vision", vision, "--api-port", str(api), "--api-local-port", str(local),
           "--gcs-port", str(gcs), "--gcs-local-port", str(gcs_local), "--json", *extra]
    if duration:
        cmd += ["--duration", str(duration)]
    proc = spawn(cmd)
    info = {"api": api, "api_local": local, "gcs": gcs, "proc": proc}
    try:
        time.sleep(0.3)
        if proc.poll() is not None:
            raise RuntimeError(f"sitl exited: {proc.stderr.read()}")
        yield info
    finally:
        (info["stdout"], info["stderr"]), = stop(proc)
