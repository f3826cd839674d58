"""Start ``mavform sitl`` as a real process on free loopback ports, for end-to-end tests."""

from __future__ import annotations

import os
import random
import socket
import subprocess
import sys
import time
from contextlib import contextmanager


def _free_block(n: int) -> int:
    """A base port such that base..base+n-1 are free for UDP on 127.0.0.1."""
    for _ in range(200):
        base = random.randrange(20000, 60000 - n)
        socks = []
        try:
            for i in range(n):
                s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                socks.append(s)
                s.bind(("127.0.0.1", base + i))
            return base
        except OSError:
            continue
        finally:
            for s in socks:
                s.close()
    raise RuntimeError("no free UDP port block")


@contextmanager
def sitl(n: int = 1, speed: float = 1.0, vision: str = "internal", extra=(), duration=None):
    """Yield a dict with ``api`` (the port vehicle i sends to is api + i) and the process."""
    api = _free_block(n)
    local = _free_block(n)
    gcs_local = _free_block(n)
    gcs = _free_block(1)
    cmd = [sys.executable, "-m", "sitl", "--vehicles", str(n), "--speed", str(speed),
           "--vision", vision, "--api-port", str(api), "--api-local-port", str(local),
           "--gcs-port", str(gcs), "--gcs-local-port", str(gcs_local), "--json", *extra]
    if duration:
        cmd += ["--duration", str(duration)]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "PYTHONUNBUFFERED": "1"})
    info = {"api": api, "api_local": local, "gcs": gcs, "proc": proc}
    try:
        time.sleep(0.3)
        if proc.poll() is not None:
            raise RuntimeError(f"sitl exited: {proc.stderr.read()}")
        yield info
    finally:
        if proc.poll() is None:
            proc.terminate()
            try:
                proc.wait(10)
            except subprocess.TimeoutExpired:
                proc.kill()
        out, err = proc.communicate()
        info["stdout"], info["stderr"] = out, err
