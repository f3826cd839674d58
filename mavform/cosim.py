"""Fast co-simulation: the simulator and the ground stations in one process, no waiting.

The simulated world (:mod:`sitl.world`) steps at 1 kHz as fast as the CPU allows;
its MAVLink leaves as encoded bytes and reaches each ground station's pymavlink
parser, the stations' bytes go back the same way, and MOCAP frames travel over
the in-process bus. Everything runs on the simulated clock, so a 60 s flight takes
a few seconds and gives the same result for the same seed.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from .bus import InProcessBus, Kind, VehicleState
from .groundstation import GroundStation, StationConfig
from .link import MemoryLink


@dataclass
class Trace:
    """True positions of every vehicle and each station's state, sampled at 50 Hz."""

    t: list = field(default_factory=list)
    pos: list = field(default_factory=list)       # per sample: (N, 3)
    phases: list = field(default_factory=list)    # per sample: N phase names
    desired: list = field(default_factory=list)   # per sample: N desired points (or NaN)

    def arrays(self):
        return (np.array(self.t), np.array(self.pos), self.phases,
                np.array(self.desired, dtype=float))


class CoSim:
    """World + ground stations + in-process bus, stepped on one simulated clock.

    Parameters
    ----------
    world : sitl.world.World
        Built with ``mavlink=True``; vehicle ``i`` is flown by the station whose
        ``sysid`` matches.
    stations : list of StationConfig
    log_factory : callable ``name -> log`` or None
        Per-station flight-log writer (:class:`mavform.flightlog.VehicleLogWriter`).
    bus : InProcessBus or None
    """

    def __init__(self, world, stations: list[StationConfig], log_factory: Callable | None = None,
                 bus=None):
        self.world = world
        self.bus = bus or InProcessBus()
        self.links: list[MemoryLink] = []
        self.stations: list[GroundStation] = []
        self.index_of_sysid = {v.sysid: i for i, v in enumerate(world.vehicles)}
        self.station_vehicle: list[int] = []
        for cfg in stations:
            if cfg.sysid not in self.index_of_sysid:
                raise ValueError(f"station {cfg.name}: no simulated vehicle with sysid {cfg.sysid}")
            link = MemoryLink()
            log = log_factory(cfg.name) if log_factory else None
            gs = GroundStation(cfg, link.mav, log=log)
            vi = self.index_of_sysid[cfg.sysid]
            q = world.vehicles[vi].quad
            gs.truth = (lambda q=q: q.pos)
            self.links.append(link)
            self.stations.append(gs)
            self.station_vehicle.append(vi)
        self.subs = [self.bus.subscribe((Kind.FRAME, Kind.STATE, Kind.COMMAND, Kind.HEARTBEAT))
                     for _ in self.stations]
        self._by_vehicle = {vi: k for k, vi in enumerate(self.station_vehicle)}
        self.trace = Trace()
        self.wall_s = 0.0

    def done(self) -> bool:
        return all(gs.phase in ("done", "aborted") for gs in self.stations)

    def _route_world_output(self) -> None:
        t = self.world.t
        for vi, link_name, data in self.world.take_outbox():
            if link_name != "api":
                continue
            k = self._by_vehicle.get(vi)
            if k is None:
                continue
            gs = self.stations[k]
            for msg in self.links[k].feed(data):
                gs.on_mavlink(t, msg)

    def _route_station_output(self, k: int) -> None:
        sink = self.links[k]
        if not sink.pending:
            return
        vi = self.station_vehicle[k]
        for data in sink.take():
            self.world.deliver(vi, "api", data)

    def run(self, duration: float, progress: Callable[[float], None] | None = None,
            stop_when_done: bool = True, hooks: Callable[[float], None] | None = None) -> None:
        """Fly for up to ``duration`` simulated seconds (or until every station is done)."""
        world = self.world
        wall0 = time.perf_counter()
        n_ticks = int(round(duration / world.dt))
        bus = self.bus
        pending_bus = True
        stations = list(enumerate(self.stations))
        for tick in range(n_ticks):
            world.step()
            t = world.t
            if hooks is not None:
                hooks(t)
                pending_bus = True
            if world.frames:
                for f in world.take_frames():
                    bus.publish_frame(f)
                pending_bus = True
            if world.outbox:
                self._route_world_output()
            gs_cycle = world.ticks % 20 == 0
            for k, gs in stations:
                if pending_bus:
                    for m in self.subs[k].poll(t):
                        self._dispatch(gs, t, m)
                if gs_cycle:
                    gs.step(t)
                self._route_station_output(k)
            pending_bus = False
            if gs_cycle and world.ticks % 100 == 0:
                for gs in self.stations:
                    s = gs.state_summary()
                    bus.publish_state(VehicleState(
                        name=s["name"], sysid=s["sysid"], t=t, pos=tuple(s["pos"]),
                        vel=(0.0, 0.0, 0.0), yaw=s["yaw"] if math.isfinite(s["yaw"]) else 0.0,
                        armed=s["armed"], mode=s["mode"], phase=s["phase"],
                        failsafe=s["failsafe"]))
                pending_bus = True
            if gs_cycle:
                self._sample(t)
                if progress is not None and world.ticks % 1000 == 0:
                    progress(t)
                if stop_when_done and self.done():
                    break
        self.wall_s += time.perf_counter() - wall0

    def _dispatch(self, gs: GroundStation, t: float, m) -> None:
        from .bus import FleetCommand, FleetHeartbeat
        from .frames import MocapFrame

        if isinstance(m, MocapFrame):
            gs.on_frame(t, m)
        elif isinstance(m, VehicleState):
            if m.name != gs.cfg.name:
                gs.on_bus_state(m)
        elif isinstance(m, FleetCommand):
            gs.on_bus_command(t, str(m.command), m.seq)
        elif isinstance(m, FleetHeartbeat):
            gs.on_bus_heartbeat(t)

    def _sample(self, t: float) -> None:
        tr = self.trace
        tr.t.append(t)
        tr.pos.append([list(v.quad.pos) for v in self.world.vehicles])
        tr.phases.append([gs.phase for gs in self.stations])
        tr.desired.append([list(gs.desired) if gs.desired is not None else [math.nan] * 3
                           for gs in self.stations])
