"""``mavform sitl`` as a real process on free loopback ports (for mavform's tests, the
pytest plugin's ``mavform_sitl`` fixture and anyone's own tests)::

    from mavform.testing import sitl

    with sitl(2, vision="external") as sim:
        url = sim.vehicles[0].mavsdk          # "udpin://127.0.0.1:PORT"
        ...
    print(sim.stderr)                         # what the simulator printed
"""

from __future__ import annotations

import subprocess
import sys
import threading
import time
from contextlib import contextmanager
from dataclasses import dataclass

from mavform.testing.procs import free_udp_block, spawn

_free_block = free_udp_block      # the old name (tests/test_sitl_faults.py, benchmarks/)


@dataclass(frozen=True)
class Vehicle:
    """How to reach one simulated vehicle: its API link sends to ``api_port`` on
    127.0.0.1 (as PX4 SITL's sends to 14540 + i), so a client listens there."""

    sysid: int
    api_port: int

    @property
    def mavsdk(self) -> str:
        """MAVSDK's URL (``Mavsdk.add_any_connection``, ``System.connect(system_address=)``)."""
        return f"udpin://127.0.0.1:{self.api_port}"

    @property
    def pymavlink(self) -> str:
        """pymavlink's (``mavutil.mavlink_connection``)."""
        return f"udpin:127.0.0.1:{self.api_port}"


class Sitl:
    """A running simulator. ``vehicles`` (:class:`Vehicle`, system ids 1..N), the base
    ports (``api``: vehicle i sends to ``api + i``; ``api_local``; ``gcs``: the GCS link
    sends there), ``proc``; :meth:`log` is what it printed so far (stderr), and after
    it stopped ``stdout`` (its ``--json`` summary) and ``stderr``. Also readable as a
    dict (``sim["api"]``)."""

    def __init__(self, n: int, api: int, api_local: int, gcs: int, proc: subprocess.Popen):
        self.n, self.api, self.api_local, self.gcs, self.proc = n, api, api_local, gcs, proc
        self.vehicles = [Vehicle(i + 1, api + i) for i in range(n)]
        self.stdout: str | None = None
        self.stderr: str | None = None
        self._lines: list[str] = []

    def __getitem__(self, key: str):
        return getattr(self, key)

    def log(self) -> str:
        """The simulator's stderr so far (all of it once stopped)."""
        return self.stderr if self.stderr is not None else "".join(self._lines)


def sitl_command(n: int, api: int, api_local: int, gcs: int, gcs_local: int,
                 speed: float = 1.0, vision: str = "internal", profile: str | None = None,
                 duration: float | None = None, extra=()) -> list[str]:
    """The ``python -m sitl`` command line of :func:`sitl`."""
    cmd = [sys.executable, "-m", "sitl", "--vehicles", str(n), "--speed", str(speed),
           "--vision", vision, "--api-port", str(api), "--api-local-port", str(api_local),
           "--gcs-port", str(gcs), "--gcs-local-port", str(gcs_local), "--json"]
    if profile:
        cmd += ["--profile", profile]
    if duration:
        cmd += ["--duration", str(duration)]
    return cmd + list(extra)


@contextmanager
def sitl(n: int = 1, speed: float = 1.0, vision: str = "internal", extra=(), duration=None,
         profile: str | None = None, ready_timeout: float = 60.0):
    """Run ``mavform sitl`` with ``n`` vehicles on free loopback ports; yield a :class:`Sitl`.

    Parameters
    ----------
    n : int
        Vehicles (system ids 1..n).
    speed : float
        Simulated seconds per wall second (PX4_SIM_SPEED_FACTOR).
    vision : {"internal", "external"}
        The vehicles' position source: their own sensor, or only the vision messages
        they receive (MOCAP-only PX4; a ground station must send them).
    extra : sequence of str
        Further ``mavform sitl`` options (e.g. ``["--bus", url]``).
    duration : float, optional
        Simulated seconds before it stops on its own.
    profile : str, optional
        A world profile (``--profile``: ideal, lab, paper, outdoor or a file).
    ready_timeout : float
        Seconds to wait for it to be up (its firmware step compiles on a first run).

    The simulator is stopped (SIGTERM, then SIGKILL) after the block; its output is
    then in ``stdout`` / ``stderr``. Raises RuntimeError if it exits while starting.
    """
    api = free_udp_block(n)
    local = free_udp_block(n)
    gcs_local = free_udp_block(n)
    gcs = free_udp_block(1)
    proc = spawn(sitl_command(n, api, local, gcs, gcs_local, speed=speed, vision=vision,
                              profile=profile, duration=duration, extra=extra))
    sim = Sitl(n, api, local, gcs, proc)
    # Ready once it prints its banner (after loading the compiled kernel and binding
    # its ports, just before the real-time loop): a thread keeps reading stderr.
    lines = sim._lines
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
        ready.wait(ready_timeout)
        time.sleep(0.05)
        if proc.poll() is not None:
            reader.join(5)
            raise RuntimeError(f"sitl exited: {''.join(lines)}")
        yield sim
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
        sim.stdout, sim.stderr = out, "".join(lines)
