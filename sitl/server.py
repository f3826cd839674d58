"""Real-time shell of the simulator: the world on a wall clock, MAVLink over UDP.

Each vehicle ``i`` gets PX4's SITL ports (``PROTOCOL.md`` §6):

* API / offboard link: bound to ``127.0.0.1:14580+i``, sends to ``127.0.0.1:14540+i``
  (MAVSDK's ``udpin://0.0.0.0:14540``), and replies to whoever talks to it;
* GCS link: bound to ``127.0.0.1:18570+i``, sends to ``127.0.0.1:14550`` (QGC).

The loop steps the 1 kHz world until it has caught up with the (optionally sped
up) clock, sends what the autopilots produced, reads every datagram waiting, and
waits on the sockets until the next slice. Simulated time follows wall time on
absolute deadlines, so it does not drift.
"""

from __future__ import annotations

import gc
import select
import socket
import time
from dataclasses import dataclass
from typing import Callable

from mavform.link import API_PORT, api_port
from sitl.world import World


@dataclass
class Ports:
    """UDP port plan (PX4 defaults)."""

    host: str = "127.0.0.1"
    api_remote: int = API_PORT
    api_local: int = 14580
    gcs_remote: int = 14550
    gcs_local: int = 18570
    gcs: bool = True


class PortInUse(Exception):
    pass


class Server:
    """Runs a :class:`World` in real time (``speed`` x wall time) over UDP."""

    def __init__(self, world: World, ports: Ports | None = None, speed: float = 1.0,
                 on_frames: Callable | None = None, slice_s: float = 0.002):
        if not speed > 0:
            raise ValueError(f"speed must be > 0, got {speed!r}")
        self.world = world
        self.ports = ports or Ports()
        self.speed = float(speed)
        self.on_frames = on_frames
        self.slice = float(slice_s)
        self.socks: list[dict[str, socket.socket]] = []
        self.remote: list[dict[str, tuple]] = []
        self._sock_index: dict[socket.socket, tuple[int, str]] = {}
        self.stats = {"rx": 0, "tx": 0, "tx_errors": 0, "max_lag_s": 0.0}
        self._stop = False
        self._unix0, self._sim0 = time.time(), world.t
        self._open()

    def endpoints(self) -> list[str]:
        p = self.ports
        out = []
        for i, v in enumerate(self.world.vehicles):
            s = (f"vehicle {i} (sysid {v.sysid}): API udp {p.host}:{p.api_local + i} -> "
                 f"{p.host}:{api_port(i + 1, p.api_remote)}")
            if p.gcs:
                s += f", GCS udp {p.host}:{p.gcs_local + i} -> {p.host}:{p.gcs_remote}"
            out.append(s)
        return out

    def _bind(self, port: int) -> socket.socket:
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            s.bind((self.ports.host, port))
        except OSError as exc:
            s.close()
            self.close()
            raise PortInUse(f"cannot bind UDP {self.ports.host}:{port}: {exc.strerror}") from None
        s.setblocking(False)
        return s

    def _open(self) -> None:
        p = self.ports
        for i, _ in enumerate(self.world.vehicles):
            socks = {"api": self._bind(p.api_local + i)}
            remote = {"api": (p.host, api_port(i + 1, p.api_remote))}  # sysid i + 1
            if p.gcs:
                socks["gcs"] = self._bind(p.gcs_local + i)
                remote["gcs"] = (p.host, p.gcs_remote)
            self.socks.append(socks)
            self.remote.append(remote)
            for link, s in socks.items():
                self._sock_index[s] = (i, link)

    def close(self) -> None:
        for socks in self.socks:
            for s in socks.values():
                s.close()
        self.socks = []
        self._sock_index = {}

    def unix_time_of(self, t_sim: float) -> float:
        """UNIX time (s) at which simulated time ``t_sim`` is due on the wall clock."""
        return self._unix0 + (t_sim - self._sim0) / self.speed

    def stop(self) -> None:
        self._stop = True

    def _send(self) -> None:
        for i, link, data in self.world.take_outbox():
            sock = self.socks[i].get(link)
            if sock is None:
                continue  # a link with no socket (--no-gcs): its frames go nowhere
            try:
                sock.sendto(data, self.remote[i][link])
                self.stats["tx"] += 1
            except OSError:
                self.stats["tx_errors"] += 1  # nobody listening yet: like PX4, keep going

    def _receive(self, timeout: float) -> None:
        socks = list(self._sock_index)
        try:
            ready, _, _ = select.select(socks, [], [], max(timeout, 0.0))
        except (OSError, ValueError):
            return
        for s in ready:
            i, link = self._sock_index[s]
            while True:
                try:
                    data, addr = s.recvfrom(65535)
                except (BlockingIOError, InterruptedError):
                    break
                except OSError:
                    break
                self.stats["rx"] += 1
                self.world.deliver(i, link, data, addr)
                # Answer whoever talks to us -- with a valid MAVLink message: a stray
                # or malformed datagram must not redirect the vehicle's streams.
                aps = self.world.autopilots
                peer = aps[i].peer(link) if aps else addr
                if peer is not None:
                    self.remote[i][link] = peer

    def run(self, duration: float | None = None) -> None:
        """Run until ``duration`` simulated seconds have passed (or :meth:`stop`)."""
        world = self.world
        # Everything made before the loop (numba's compiled step, pymavlink, the world)
        # lives as long as the process: frozen, a full collection scans only what the
        # loop makes (~0.1 ms instead of ~130 ms, which stalled the 1 kHz clock: a
        # companion's motor commands then looked 0.1 s stale, MFM_EXT_TOUT).
        gc.freeze()
        try:
            self._run(world, duration)
        finally:
            gc.unfreeze()

    def _run(self, world, duration: float | None) -> None:
        t_wall0 = time.monotonic()
        t_sim0 = world.t
        self._unix0, self._sim0 = time.time(), t_sim0
        end = None if duration is None else t_sim0 + duration
        while not self._stop:
            now_sim = t_sim0 + (time.monotonic() - t_wall0) * self.speed
            if end is not None and now_sim >= end:
                now_sim = end
            steps = 0
            while world.t + 0.5 * world.dt < now_sim:
                world.step()
                steps += 1
                if steps % 20 == 0:
                    self._send()
            lag = now_sim - world.t
            if lag > self.stats["max_lag_s"]:
                self.stats["max_lag_s"] = lag
            if self.on_frames is not None:
                frames = world.take_frames()
                if frames:
                    self.on_frames(frames)
            else:
                world.frames.clear()
            self._send()
            if end is not None and world.t + 0.5 * world.dt >= end:
                break
            next_sim = world.t + world.dt * max(1, int(self.slice / world.dt))
            wait = (next_sim - t_sim0) / self.speed - (time.monotonic() - t_wall0)
            self._receive(wait)
        self._send()
