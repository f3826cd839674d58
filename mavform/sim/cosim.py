"""Fast co-simulation: the simulator and the ground stations in one process, no waiting.

The simulated world (:mod:`sitl.world`) steps at 1 kHz as fast as the CPU allows;
its MAVLink leaves as encoded bytes and reaches each ground station's pymavlink
parser, the stations' bytes go back the same way, and MOCAP frames travel over
the in-process bus. Everything runs on the simulated clock, so a 60 s flight takes
a few seconds and gives the same result for the same seed.

The radio (``radio``, :mod:`mavform.sim.radio`): each vehicle's MAVLink passes one
:class:`~mavform.sim.radio.RadioLink` (latency, jitter, loss, a serial bandwidth
limit with its buffer), seeded from ``radio_seed`` and the vehicle's system id; none
by default (every datagram in the same tick).

Fault hooks (used by :mod:`mavform.sim.faults`): the per-vehicle link
(:attr:`CoSim.impair`: loss, delay, cut, in the radio's own queue), a station killed for good
(:meth:`CoSim.kill_station`) or hung for a while (:meth:`CoSim.hang_station`), the
bus stopped (:attr:`CoSim.bus_up`), a MOCAP frame filter, and a fleet commander
whose heartbeat is the stations' dead-man timer (``commander_period``). A station
that raises is recorded in :attr:`CoSim.station_errors` and stops, as its process
would; the others fly on.
"""

from __future__ import annotations

import contextlib
import gc
import math
import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from mavform.bus import (
    DEADLINE_EPS,
    CommandTracker,
    FleetCommand,
    FleetCommander,
    FleetHeartbeat,
    InProcessBus,
    Kind,
    VehicleState,
)
from mavform.core.frames import MocapFrame
from mavform.link import MemoryLink, setup_signing
from mavform.sim.radio import RadioConfig, RadioLink
from mavform.station.groundstation import GroundStation, StationConfig
from sitl.world import tick_before

#: MAVLink datagrams kept for a hung station (an OS socket buffer's worth).
HUNG_BUFFER = 2000
#: The ground stations' cycle, in ticks (50 Hz).
GS_EVERY = 20


@contextlib.contextmanager
def quiet_gc(young: int = 200000):
    """The cyclic garbage collector, tamed for a run: what exists before it is frozen
    (not scanned again) and the youngest generation collects every ``young``
    allocations instead of 700. With 100 vehicles the default collector took ~7 %
    of the run (a full collection of the ~300 000 objects, ~100 ms); now ~0.7 %.
    Young collections are made rare: 200 000 net allocations is one per ~5 s of a
    100-vehicle flight (~20 ms each, 0.2 % of the run; ~40 ms when the estimators'
    delay buffers were lists of row tuples), which makes no cyclic garbage (a full
    collection after 4 s finds none). Restored afterwards (nothing is lost: frozen
    objects are collected later)."""
    old = gc.get_threshold()
    gc.freeze()
    gc.set_threshold(max(old[0], young), old[1], old[2])
    try:
        yield
    finally:
        gc.set_threshold(*old)
        gc.unfreeze()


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
        Per-station flight-log writer (:class:`mavform.core.flightlog.VehicleLogWriter`).
    bus : InProcessBus or None
    commander_period : float or None
        Run a :class:`~mavform.bus.FleetCommander` on the simulated clock: a fleet
        heartbeat every ``commander_period`` s (the stations' dead-man timer; give
        them a ``bus_timeout``). None: no commander.
    signing_key : bytes or None
        MAVLink 2 signing (32 bytes) on every station link and vehicle.
    radio : RadioConfig, its keywords (dict), or None
        The MAVLink radio of every station's vehicle (:mod:`mavform.sim.radio`), and the
        stations' clock offset; None or a perfect one: no radio.
    radio_seed : int
        Seed of the radio's draws (with each vehicle's system id).
    """

    #: Step the ticks on which only the vehicles move in runs (:meth:`quiet_ticks`,
    #: :meth:`sitl.world.World.step` with ``quiet``): the same results; False: tick by tick.
    quiet_runs = True

    def __init__(self, world, stations: list[StationConfig], log_factory: Callable | None = None,
                 bus=None, commander_period: float | None = None,
                 signing_key: bytes | None = None, radio=None, radio_seed: int = 0):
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
            if signing_key is not None:
                setup_signing(link, signing_key)
            log = log_factory(cfg.name) if log_factory else None
            gs = GroundStation(cfg, link.mav, log=log)
            vi = self.index_of_sysid[cfg.sysid]
            q = world.vehicles[vi].quad
            gs.truth = (lambda q=q: q.pos)
            self.links.append(link)
            self.stations.append(gs)
            self.station_vehicle.append(vi)
        # A station reads only its leader's state from the bus (GroundStation.bus_states):
        # a leader takes none, a follower its leader's (not O(N^2) deliveries).
        self.subs = [self._subscribe(gs.cfg.leader_name) for gs in self.stations]
        self._by_vehicle = {vi: k for k, vi in enumerate(self.station_vehicle)}
        self.trace = Trace()
        self.wall_s = 0.0
        if signing_key is not None:
            for ap in world.autopilots:
                ap.enable_signing(signing_key)
        # Fault hooks.
        self.impair: dict = {}                 # vehicle index -> RadioLink
        self.radio = RadioConfig.from_dict(radio)
        if self.radio is not None:
            self._radio_links(self.radio, radio_seed)
        self.dead: set[int] = set()            # station indices stopped for good
        self.hung_until: dict[int, float] = {}
        self._held: dict[int, list] = {}
        self.bus_up = True
        self.bus_dropped = 0
        self.frame_filter: Callable | None = None
        self.station_errors: dict[str, str] = {}
        self.trackers = [CommandTracker() for _ in self.stations]
        self.commander = None
        self.commander_alive = True
        if commander_period is not None:
            self.commander = FleetCommander(self.bus, issuer="cosim", period=commander_period,
                                            clock=lambda: self.world.t)
        self.on_fault: Callable[[float, str], None] | None = None

    def _radio_links(self, radio: RadioConfig, seed: int) -> None:
        """A radio link for every station's vehicle, and the stations' clocks offset."""
        for gs, vi in zip(self.stations, self.station_vehicle):
            gs.clock_offset = radio.clock_offset
            if not radio.perfect:
                self.impair[vi] = RadioLink.seeded(radio, seed, self.world.vehicles[vi].sysid)

    def radio_stats(self) -> dict:
        """Each radio link's counters (:meth:`RadioLink.stats`), by vehicle system id."""
        vs = self.world.vehicles
        return {vs[vi].sysid: imp.stats(self.world.t) for vi, imp in sorted(self.impair.items())}

    def _subscribe(self, leader: str | None):
        if leader is None:
            return self.bus.subscribe((Kind.FRAME, Kind.COMMAND, Kind.HEARTBEAT))
        return self.bus.subscribe((Kind.FRAME, Kind.STATE, Kind.COMMAND, Kind.HEARTBEAT),
                                  vehicle=leader)

    # ---------------------------------------------------------- fault hooks
    def station_index(self, name_or_sysid) -> int:
        """Index of the station called ``name`` (or flying system id ``sysid``)."""
        for k, gs in enumerate(self.stations):
            if gs.cfg.name == name_or_sysid or (isinstance(name_or_sysid, int)
                                                and gs.cfg.sysid == name_or_sysid):
                return k
        names = [gs.cfg.name for gs in self.stations]
        raise ValueError(f"no ground station {name_or_sysid!r} (have {names})")

    def kill_station(self, k: int) -> None:
        """Station ``k`` stops for good (SIGKILL): no more steps, MAVLink or bus."""
        if k in self.dead:
            return
        self.dead.add(k)
        self.hung_until.pop(k, None)
        self._held.pop(k, None)
        self.subs[k].close()
        log = self.stations[k].log
        if log is not None:       # what a killed process leaves: flushed rows only
            with contextlib.suppress(Exception):
                log.flush()

    def hang_station(self, k: int, until: float) -> None:
        """Station ``k`` stops stepping until ``until`` (s); its input piles up."""
        if k in self.dead:
            return
        self.hung_until[k] = max(until, self.hung_until.get(k, until))
        self._held.setdefault(k, [])

    def fleet_command(self, command: str, reason: str = "") -> bool:
        """Publish a fleet command (land_all, hold_all, resume) on the bus, now."""
        if self.commander is None:
            self.commander = FleetCommander(self.bus, issuer="cosim", period=0.2,
                                            clock=lambda: self.world.t)
            self.commander_alive = False     # commands only, no heartbeat
        if not self.bus_up:
            self.bus_dropped += 1
            return False
        self.commander.command(command, reason, t=self.world.t)
        return True

    def _alive(self, k: int) -> bool:
        return k not in self.dead and k not in self.hung_until

    def done(self) -> bool:
        """Every live station done (or aborted), every dead one's vehicle disarmed."""
        for k, gs in enumerate(self.stations):
            if k in self.dead:
                if self.world.vehicles[self.station_vehicle[k]].armed:
                    return False
            elif gs.phase not in ("done", "aborted"):
                return False
        return True

    def _station_error(self, k: int, exc: BaseException) -> None:
        import traceback

        name = self.stations[k].cfg.name
        self.station_errors[name] = "".join(traceback.format_exception_only(type(exc), exc)).strip()
        self.kill_station(k)

    def _to_station(self, k: int, t: float, data: bytes) -> None:
        if k in self.dead:
            return
        if k in self.hung_until:
            held = self._held[k]
            if len(held) < HUNG_BUFFER:
                held.append(data)
            return
        gs = self.stations[k]
        try:
            for msg in self.links[k].feed(data):
                gs.on_mavlink(t, msg)
        except Exception as exc:
            self._station_error(k, exc)

    def _route_world_output(self) -> None:
        t = self.world.t
        impair = self.impair
        for vi, link_name, data in self.world.take_outbox():
            if link_name != "api":
                continue
            k = self._by_vehicle.get(vi)
            if k is None:
                continue
            if impair:
                imp = impair.get(vi)
                if imp is not None and not imp.down(t, data):
                    continue
            self._to_station(k, t, data)

    def _route_station_output(self, k: int) -> None:
        sink = self.links[k]
        if not sink.pending:
            return
        vi = self.station_vehicle[k]
        imp = self.impair.get(vi) if self.impair else None
        t = self.world.t
        for data in sink.take():
            if imp is not None and not imp.up(t, data):
                continue
            self.world.deliver(vi, "api", data)

    def _route_delayed(self, t: float) -> None:
        for vi, imp in list(self.impair.items()):
            if not imp.pending:
                continue
            k = self._by_vehicle.get(vi)
            for data in imp.due_down(t):
                if k is not None:
                    self._to_station(k, t, data)
            for data in imp.due_up(t):
                self.world.deliver(vi, "api", data)

    def _resume(self, k: int, t: float) -> None:
        del self.hung_until[k]
        held = self._held.pop(k, [])
        for data in held:
            self._to_station(k, t, data)

    def run(self, duration: float, progress: Callable[[float], None] | None = None,
            stop_when_done: bool = True, hooks: Callable[[float], None] | None = None) -> None:
        """Fly for up to ``duration`` simulated seconds (or until every station is done)."""
        with quiet_gc():
            self._run(duration, progress, stop_when_done, hooks)

    def _run(self, duration, progress, stop_when_done, hooks) -> None:
        world = self.world
        wall0 = time.perf_counter()
        n_ticks = int(round(duration / world.dt))
        bus = self.bus
        pending_bus = True
        stations = list(enumerate(self.stations))
        links = self.links
        # Ticks on which nothing but the vehicles moves are stepped in runs
        # (World.step(quiet=k)); not with per-tick hooks or a bus with its own thread.
        runs = hooks is None and self.quiet_runs and isinstance(bus, InProcessBus)
        c = self.commander
        if c is not None and self.commander_alive and self.bus_up and c.due(world.t):
            # The first beat at the start (t = 0): its period then keeps it on the ticks
            # the stations run anyway (0.2 s: every 10th station cycle).
            c.step(world.t)
        tick = 0
        while tick < n_ticks:
            if runs and not pending_bus:
                q = self.quiet_ticks(n_ticks - tick - 1)
                tick += q + 1
                world.step(q)
            elif runs and not self.hung_until and self.quiet_ticks(
                    min(1, n_ticks - tick - 1)) == 1:
                # Only the stations' bus poll is due next tick: they poll at its time
                # (they read the bus alone) and the vehicles are stepped only if a
                # station wrote to its vehicle; otherwise the tick joins the next run.
                if self._poll_ahead((world.ticks + 1) * world.dt):
                    tick += 1
                    world.step()
                    for k in range(len(stations)):
                        if k not in self.dead:
                            self._route_station_output(k)
                pending_bus = False
                continue
            else:
                tick += 1
                world.step()
            t = world.t
            if hooks is not None:
                hooks(t)
                pending_bus = True
            if world.frames:
                frames = world.take_frames()
                if self.bus_up:
                    ff = self.frame_filter
                    for f in frames:
                        bus.publish_frame(f if ff is None else ff(f))
                else:
                    self.bus_dropped += len(frames)
                pending_bus = True
            c = self.commander
            if c is not None and self.commander_alive and self.bus_up and c.due(t):
                if c.step(t) is not None:
                    pending_bus = True
            if world.outbox:
                self._route_world_output()
            if self.impair:
                self._route_delayed(t)
            gs_cycle = world.ticks % GS_EVERY == 0
            if not (pending_bus or gs_cycle or self.hung_until):
                # No station runs this tick: only send on what they wrote (to MAVLink).
                for k, link in enumerate(links):
                    if link.pending and k not in self.dead:
                        self._route_station_output(k)
                continue
            for k, gs in stations:
                if k in self.dead:
                    continue
                if k in self.hung_until:
                    if t < self.hung_until[k]:
                        continue
                    self._resume(k, t)
                    if k in self.dead:
                        continue
                try:
                    if pending_bus:
                        for m in self.subs[k].poll(t):
                            self._dispatch(gs, t, m, k)
                    if gs_cycle:
                        gs.step(t)
                except Exception as exc:
                    self._station_error(k, exc)
                    continue
                self._route_station_output(k)
            pending_bus = False
            if gs_cycle and world.ticks % 100 == 0:
                for k, gs in stations:
                    if not self._alive(k):
                        continue
                    if not self.bus_up:
                        self.bus_dropped += 1
                        continue
                    bus.publish_state(gs.bus_state(t))
                pending_bus = True
            if gs_cycle:
                self._sample(t)
                if progress is not None and world.ticks % 1000 == 0:
                    progress(t)
                if stop_when_done and self.done():
                    break
        self.wall_s += time.perf_counter() - wall0

    def _poll_ahead(self, t: float) -> bool:
        """The bus poll of a tick on which nothing else is due (see :meth:`_run`), made
        before the vehicles are stepped to it: the same polls at the same time ``t``.
        True when a station has MAVLink to send (the tick must then be stepped)."""
        settle = getattr(self.world, "settle", None)
        if settle is not None:
            settle()            # a shard's owed barrier, which publishes held-back states
        out = False
        for k, gs in enumerate(self.stations):
            if k in self.dead:
                continue
            try:
                for m in self.subs[k].poll(t):
                    self._dispatch(gs, t, m, k)
            except Exception as exc:
                self._station_error(k, exc)
                continue
            if self.links[k].pending:
                out = True
        return out

    def quiet_ticks(self, limit: int) -> int:
        """How many of the next ticks (at most ``limit``) no ground station, bus
        message, fleet heartbeat or link fault needs: :meth:`World.quiet_ticks`
        narrowed to before the next station cycle (every 20 ms), heartbeat, hung
        station's resumption or datagram due out of a radio link."""
        if limit <= 0:
            return 0
        w = self.world
        q = w.quiet_ticks(limit)
        if q <= 0:
            return 0
        t0 = w.ticks + 1
        stop = min(t0 + q, -(-t0 // GS_EVERY) * GS_EVERY)
        dt = w.dt
        c = self.commander
        if c is not None and self.commander_alive and self.bus_up:
            nh = c._next_hb
            if nh is None:
                return 0
            # The first tick whose time (ticks * dt, as World.t) passes c.due(): exact,
            # so that no tick is stepped alone just before the heartbeat.
            th = tick_before(nh - DEADLINE_EPS, dt)
            while th * dt < nh - DEADLINE_EPS:
                th += 1
            stop = min(stop, th)
        for until in self.hung_until.values():
            stop = min(stop, tick_before(until, dt))
        if self.impair:
            due = min((imp.next_due() for imp in self.impair.values()), default=math.inf)
            stop = min(stop, tick_before(due, dt))
        return max(0, stop - t0)

    def _dispatch(self, gs: GroundStation, t: float, m, k: int = 0) -> None:
        if type(m) is MocapFrame or isinstance(m, MocapFrame):
            gs.on_frame(t, m)
        elif isinstance(m, VehicleState):
            if m.name != gs.cfg.name:
                gs.on_bus_state(m)
        elif isinstance(m, (FleetCommand, FleetHeartbeat)):
            # Each command once, from the command or the heartbeat's standing order.
            cmd = self.trackers[k].feed(m)
            if cmd is not None:
                gs.on_bus_command(t, str(cmd.command), cmd.seq)
            if isinstance(m, FleetHeartbeat):
                gs.on_bus_heartbeat(t)

    def _sample(self, t: float) -> None:
        tr = self.trace
        tr.t.append(t)
        tr.pos.append([list(v.quad.pos) for v in self.world.vehicles])
        tr.phases.append([gs.phase for gs in self.stations])
        tr.desired.append([list(gs.desired) if gs.desired is not None else [math.nan] * 3
                           for gs in self.stations])
