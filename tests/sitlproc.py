"""Start ``mavform sitl`` as a real process on free loopback ports, for end-to-end tests."""

from __future__ import annotations

import subprocess
import sys
import threading
import time
from contextlib import contextmanager

from procs import free_udp_block, spawn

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
    # Ready once it prints its banner (after loading the compiled kernel and binding
    # its ports, just before the real-time loop): a thread keeps reading stderr.
    lines: list[str] = []
    ready = threading.Event()

    def read_stderr():
        for ln in proc.stderr:
            lines.append(ln)
            if "mavform sitl" in ln:
                ready.set()
        ready.set()

    reader = threading.Thread(target=read_stderr, daemon=True)
    reader.start()
    try:
        ready.wait(60)
        time.sleep(0.05)
        if proc.poll() is not None:
            reader.join(5)
            raise RuntimeError(f"sitl exited: {''.join(lines)}")
        yield info
    finally:
        if proc.poll() is None:
            proc.terminate()
        try:
            proc.wait(10)          # its stdout is one JSON summary: no pipe fills up
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        out = proc.stdout.read()
        proc.stdout.close()
        reader.join(10)
        info["stdout"], info["stderr"] = out, "".join(lines)
