"""The simulated world: N vehicles, their MAVLink faces, MOCAP, contacts, one clock.

:class:`World` advances everything by one 1 ms tick with :meth:`World.step`; it
never sleeps and never touches a socket. Shells decide how time passes: the
real-time UDP server (:mod:`sitl.server`) steps it against a wall clock, the fast
co-simulation steps it as fast as the CPU allows. MAVLink leaves through
:attr:`World.outbox` and enters through :meth:`World.deliver`, as bytes, so every
message is encoded and decoded by pymavlink in both cases.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from mavform.core.frames import MocapFrame
from sitl.api import Severity
from sitl.autopilot import Autopilot
from sitl.commander.vehicle import Vehicle, VehicleConfig, step_vehicles
from sitl.fw.physics import downwash
from sitl.fw.state import Fleet
from sitl.sensors import PAPER_VOLUME, MocapImperfections, MocapSystem

#: Rotor-disc radius of the paper's airframe class (8" props on 0.1725 m arms), m.
VEHICLE_RADIUS = 0.1725 + 0.1016
#: Touchdown speed above which a ground contact is a crash (m/s).
HARD_IMPACT = 3.0
#: Margin (s) below an event time within which a tick counts as the event's own.
QUIET_EPS = 2e-9


def tick_before(t_event: float, dt: float) -> int:
    """The first tick ``T`` (``T * dt`` s) that an event due at ``t_event`` (s) may act
    on, rounded early: every tick before it is certainly quiet for that event."""
    if t_event == math.inf:
        return 1 << 62
    if not math.isfinite(t_event):
        return -(1 << 62)
    return math.ceil((t_event - QUIET_EPS) / dt)


#: Above this many vehicles the pair checks are screened with numpy first.
NUMPY_PAIRS = 12


def pair_candidates(af, iu, min_separation: float, lim: float) -> list[tuple[int, int]]:
    """The vehicle pairs ``(i, j)``, ``i < j``, in loop order, that may lower
    ``min_separation`` (m) or touch (closer than ``lim`` m), screened with numpy from
    the fleet's airframe rows ``af`` (``iu = numpy.triu_indices(n, 1)``); the caller
    decides each exactly."""
    from scipy.spatial.distance import pdist

    i_, j_ = iu
    # pdist: the distances of the pairs in triu_indices order (a screen only: the
    # caller recomputes each candidate's distance exactly).
    da = pdist(af["pos"])
    og = af["on_ground"] != 0
    if og.any():
        air = ~(og[i_] & og[j_])
        if not air.any():
            return []
        da = np.where(air, da, np.inf)
    thr = max(min(float(da.min()), min_separation), lim) * (1.0 + 1e-9) + 1e-12
    idx = np.nonzero(da <= thr)[0]
    return list(zip(i_[idx].tolist(), j_[idx].tolist()))




def default_starts(n: int) -> list[tuple[float, float, float]]:
    """Start positions on the floor: a row along y, 1.2 m apart, inside the volume."""
    cols = 4
    return [(0.5 - 1.2 * (i // cols), -1.0 + 1.2 * (i % cols), 0.0) for i in range(n)]


@dataclass
class MocapConfig:
    """The simulated MOCAP system (PAPER.md defaults)."""

    rate_hz: float = 50.0
    pos_noise: float = 0.0005
    att_noise_deg: float = 0.1
    latency: float = 0.010
    dropout: float = 0.0
    volume: tuple = PAPER_VOLUME
    #: Latency jitter, a drifting bias, burst occlusions, rigid-body jumps.
    imperfections: MocapImperfections = field(default_factory=MocapImperfections)


@dataclass
class WorldConfig:
    """A world of ``n`` vehicles.

    ``vehicles`` may give a :class:`VehicleConfig` per vehicle; missing ones get
    ``sysid = i + 1`` and a start from :func:`default_starts`.
    """

    n: int = 1
    seed: int = 0
    vision: str = "internal"
    vehicles: list = field(default_factory=list)
    mocap: MocapConfig = field(default_factory=MocapConfig)
    mavlink: bool = True
    links: tuple = ("api", "gcs")     # MAVLink links per vehicle (the co-simulation needs "api")
    telemetry_every: int = 2          # poll autopilots every N ms
    contact_radius: float = VEHICLE_RADIUS


class World:
    """Vehicles, MOCAP and contacts on one simulated clock (1 kHz)."""

    dt = 0.001

    def __init__(self, cfg: WorldConfig):
        if cfg.n < 1:
            raise ValueError(f"need at least one vehicle, got {cfg.n}")
        if len(cfg.vehicles) > cfg.n:
            raise ValueError(f"{len(cfg.vehicles)} vehicle configs for {cfg.n} vehicles")
        self.cfg = cfg
        self.rng = np.random.default_rng(cfg.seed)
        starts = default_starts(cfg.n)
        #: Every vehicle's state, one row each (views: ``fleet.af["pos"]`` is (n, 3)).
        self.fleet = Fleet(cfg.n)
        self.vehicles: list[Vehicle] = []
        for i in range(cfg.n):
            vc = cfg.vehicles[i] if i < len(cfg.vehicles) else VehicleConfig(
                sysid=i + 1, start=starts[i], vision=cfg.vision)
            sub = np.random.default_rng([cfg.seed, i + 1])
            self.vehicles.append(Vehicle(vc, rng=sub, dt=self.dt, fleet=self.fleet, row=i))
        self.rows = np.arange(cfg.n, dtype=np.int64)
        ids = [v.sysid for v in self.vehicles]
        if len(set(ids)) != len(ids):
            raise ValueError(f"system ids must be unique, got {ids}")
        m = cfg.mocap
        self.mocap = MocapSystem(np.random.default_rng([cfg.seed, 0]), rate_hz=m.rate_hz,
                                 pos_noise=m.pos_noise, att_noise_deg=m.att_noise_deg,
                                 latency=m.latency, dropout=m.dropout, volume=m.volume,
                                 t0=0.0,     # frames on the clock's own grid: 0, 20, 40 ms...
                                 imperfections=m.imperfections)
        for i, v in enumerate(self.vehicles):
            self.mocap.add_body(i + 1, (lambda q=v.quad: (q.pos, q.q)))
        self.autopilots = [Autopilot(v, links=tuple(cfg.links)) for v in self.vehicles] \
            if cfg.mavlink else []
        self.outbox: list[tuple[int, str, bytes]] = []
        self.frames: list[MocapFrame] = []
        self.t = 0.0
        self.ticks = 0
        self.crashes: list[tuple[float, int, str]] = []
        self.events: list[tuple[float, int, int, str]] = []   # t, sysid, severity, text
        self.min_separation = math.inf
        self._contact_every = 10
        self._iu = None
        self._wash = bool((self.fleet.af["wash_on"] != 0).any())

    # ----------------------------------------------------------------- links
    def deliver(self, index: int, link: str, data: bytes, sender=None) -> None:
        """Bytes arriving at vehicle ``index`` on ``link`` ("api" or "gcs")."""
        if self.autopilots:
            self.autopilots[index].receive(self.t, link, data, sender)

    def take_outbox(self) -> list[tuple[int, str, bytes]]:
        out, self.outbox = self.outbox, []
        return out

    def take_frames(self) -> list[MocapFrame]:
        """MOCAP frames released since the last call (captured ``latency`` earlier)."""
        out, self.frames = self.frames, []
        return out

    # ------------------------------------------------------------------ step
    def step(self, quiet: int = 0) -> None:
        """Advance the world by 1 ms; with ``quiet = k``, by ``k`` ticks that
        :meth:`quiet_ticks` counted and then that 1 ms (the same as ``k + 1`` calls,
        with the vehicles stepped ``k + 1`` ticks at once)."""
        k = quiet + 1
        self.ticks += k
        self.t = self.ticks * self.dt
        step_vehicles(self.vehicles, k, self.rows)
        m = self.mocap
        if self.t >= m.next_event() - QUIET_EPS:      # else its step would do nothing
            if m.schedule(self.t):
                m.capture_frame(self.t)
                self.capture_coupling()
            frames = m.release(self.t)
            if frames:
                self.frames.extend(frames)
        if self.ticks % self._contact_every == 0:
            self._contacts()
        if self.autopilots and self.ticks % self.cfg.telemetry_every == 0:
            self.poll_links()

    def capture_coupling(self) -> None:
        """What couples vehicles through the air, from the poses of a MOCAP capture
        instant (the parallel shards have every vehicle's pose then): the downwash
        (:func:`sitl.fw.physics.downwash`), held until the next capture."""
        if self._wash:
            downwash(self.fleet.af)

    def quiet_ticks(self, limit: int) -> int:
        """How many of the next ticks (at most ``limit``) :meth:`step` would spend on the
        vehicles alone: no MOCAP capture or release, no contact check, no autopilot
        poll with anything to send (:meth:`Autopilot.poll_due`). ``step(quiet=k)``
        may step those at once: the same result, but for the time stamp an empty
        poll would have left (used only to re-phase a stream whose interval is set)."""
        t0 = self.ticks + 1
        stop = t0 + limit
        ce = self._contact_every
        stop = min(stop, -(-t0 // ce) * ce)
        dt = self.dt
        stop = min(stop, tick_before(self.mocap.next_event(), dt))
        if self.autopilots and stop > t0:
            te = self.cfg.telemetry_every
            due = min(ap.poll_due() for ap in self.autopilots)
            # The first poll tick (a multiple of telemetry_every) at or after it.
            stop = min(stop, -(-max(t0, tick_before(due, dt)) // te) * te)
        return max(0, stop - t0)

    def poll_links(self) -> None:
        t = self.t
        for i, ap in enumerate(self.autopilots):
            if t >= ap.poll_due():       # else the poll would send nothing
                for link, data in ap.poll(t):
                    self.outbox.append((i, link, data))

    def run(self, duration: float) -> None:
        """Step for ``duration`` seconds (MAVLink output accumulates in the outbox)."""
        for _ in range(int(round(duration / self.dt))):
            self.step()

    def _contacts(self) -> None:
        vs = self.vehicles
        af = self.fleet.af
        imp = af["impact_speed"]
        if imp.any():                       # a touchdown since the last call (rare)
            og = af["on_ground"] != 0
            for i in np.nonzero(og & (imp > HARD_IMPACT))[0].tolist():
                if not vs[i].crashed:
                    self._crash(vs[i], f"hard ground impact at {imp[i]:.1f} m/s")
            imp[og] = 0.0
        n = len(vs)
        if n < 2:
            return
        lim = 2.0 * self.cfg.contact_radius
        if n > NUMPY_PAIRS:
            if self._iu is None or len(self._iu[0]) != n * (n - 1) // 2:
                self._iu = np.triu_indices(n, 1)
            pairs = pair_candidates(af, self._iu, self.min_separation, lim)
        else:
            pairs = ((i, j) for i in range(n) for j in range(i + 1, n))
        self.check_pairs(pairs, lim)

    def check_pairs(self, pairs, lim: float) -> int:
        """Decide the vehicle pairs ``(i, j)`` exactly, in order: the minimum separation
        (while either is airborne) and contacts (closer than ``lim`` m: both crash).
        Returns how many pairs were in contact."""
        vs = self.vehicles
        contacts = 0
        for i, j in pairs:
            pi = vs[i].quad.pos
            pj = vs[j].quad.pos
            d = math.sqrt((pi[0] - pj[0]) ** 2 + (pi[1] - pj[1]) ** 2 + (pi[2] - pj[2]) ** 2)
            airborne = not (vs[i].quad.on_ground and vs[j].quad.on_ground)
            if airborne and d < self.min_separation:
                self.min_separation = d
            if d < lim and airborne and not (vs[i].crashed and vs[j].crashed):
                contacts += 1
                why = f"contact between vehicles {vs[i].sysid} and {vs[j].sysid} ({d:.2f} m)"
                self._crash(vs[i], why)
                self._crash(vs[j], why)
        return contacts

    def _crash(self, v: Vehicle, why: str) -> None:
        if v.crashed:
            return
        v.crash(why)
        self.crashes.append((self.t, v.sysid, why))
        self.events.append((self.t, v.sysid, int(Severity.EMERGENCY), f"Crash: {why}"))

    # --------------------------------------------------------------- summary
    def summary(self) -> dict:
        """What happened, for the exit summary and tests."""
        return {
            "sim_s": self.t,
            "vehicles": [
                {"sysid": v.sysid, "armed": v.armed, "mode": v.nav, "landed": v.landed,
                 "crashed": v.crashed, "pos": [round(c, 3) for c in v.quad.pos],
                 "battery": round(v.battery_remaining, 3)}
                for v in self.vehicles
            ],
            "crashes": [{"t": round(t, 3), "sysid": s, "why": w} for t, s, w in self.crashes],
            "min_separation_m": None if math.isinf(self.min_separation) else self.min_separation,
        }
