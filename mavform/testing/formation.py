"""A whole formation as real processes: an MQTT broker, ``mavform sitl`` (MOCAP-only
vehicles publishing their MOCAP on the bus) and one ``mavform leader`` / ``follower``
station per vehicle, as the README's multi-process recipe runs them (the plugin's
``mavform_formation`` fixture)::

    from mavform.testing import formation

    with formation(plan="hover", duration=20, log="flight") as f:
        results = f.wait(120)             # {station: (exit code, its --json summary)}
"""

from __future__ import annotations

import json
import subprocess
import sys
from contextlib import contextmanager
from pathlib import Path

from mavform.testing.broker import Broker
from mavform.testing.procs import spawn
from mavform.testing.sitl import Sitl, sitl

#: Floor start positions (NED m) of the leader and its follower 1 m behind.
STARTS = ((0.5, 0.5), (-0.5, 0.5))


class Formation:
    """A running formation: ``sim`` (:class:`~mavform.testing.sitl.Sitl`), ``broker``,
    ``stations`` ({name: process}), ``log_dir`` (the stations' flight log, for
    ``mavform analyze``)."""

    def __init__(self, sim: Sitl, broker: Broker, log_dir: Path):
        self.sim, self.broker, self.log_dir = sim, broker, log_dir
        self.stations: dict[str, subprocess.Popen] = {}
        self.results: dict[str, tuple[int, dict | None]] = {}
        self._err: dict[str, str] = {}

    def start_station(self, role: str, name: str, sysid: int, *args: str) -> subprocess.Popen:
        """Start ``mavform ROLE`` as station ``name`` flying vehicle ``sysid``."""
        port = self.sim.vehicles[sysid - 1].api_port
        cmd = [sys.executable, "-m", "mavform", role, "--name", name, "--sysid", str(sysid),
               "--connect", f"udpin://127.0.0.1:{port}", "--bus", self.broker.url,
               "--log", str(self.log_dir), "--quiet", "--json", *args]
        self.stations[name] = p = spawn(cmd)
        return p

    def wait(self, timeout: float = 120.0) -> dict[str, tuple[int, dict | None]]:
        """Wait for every station to end (killing those still running after ``timeout``
        s); ``{name: (exit code, --json summary or None)}``."""
        import time

        end = time.monotonic() + timeout
        for name, p in self.stations.items():
            if name in self.results:
                continue
            try:
                out, err = p.communicate(timeout=max(0.1, end - time.monotonic()))
            except subprocess.TimeoutExpired:
                p.kill()
                out, err = p.communicate()
            self._err[name] = err
            try:
                summary = json.loads(out) if out.strip() else None
            except ValueError:
                summary = None
            self.results[name] = (p.returncode, summary)
        return dict(self.results)

    def log(self) -> str:
        """The simulator's and the stations' stderr (what they printed so far)."""
        parts = [f"--- mavform sitl\n{self.sim.log()}"]
        parts += [f"--- station {n}\n{e}" for n, e in self._err.items()]
        return "\n".join(parts)

    def stop(self) -> None:
        for name, p in self.stations.items():
            if p.poll() is None:
                p.terminate()
        self.wait(10)


@contextmanager
def formation(plan: str = "hover", duration: float | None = None, log="mavform-logs",
              profile: str | None = None, offset=(-1.0, 0.0, 0.0), station_args=(),
              start: bool = True):
    """The paper's pair (leader body 1 on ``plan``, follower body 2 at ``offset``) as
    processes over UDP and MQTT, in real time; yields a :class:`Formation`.

    ``duration`` bounds the leader's flight (it lands after it, and its follower with
    it); ``log`` is the flight-log folder; ``station_args`` go to both stations;
    ``start=False`` starts no station (call :meth:`Formation.start_station`).
    Everything is stopped after the block.
    """
    log = Path(log)
    with Broker() as broker:
        extra = ["--bus", broker.url, "--no-gcs", *(f"--start={x},{y}" for x, y in STARTS)]
        with sitl(2, vision="external", extra=extra, profile=profile) as sim:
            f = Formation(sim, broker, log)
            try:
                if start:
                    lead = ["--plan", plan] + (["--duration", str(duration)] if duration else [])
                    f.start_station("leader", "leader", 1, *lead, *station_args)
                    f.start_station("follower", "follower", 2, "--offset",
                                    ",".join(str(float(c)) for c in offset), *station_args)
                yield f
            finally:
                f.stop()
