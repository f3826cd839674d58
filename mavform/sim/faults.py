"""Fault injection: what can go wrong in a MOCAP formation flight, on purpose and on time.

A fault is written ``KIND:key=value,key=value`` (``--inject``, repeatable, in
``mavform demo`` and, for the vehicle-side kinds, ``mavform sitl``; or a
``[faults] inject = [...]`` list in a fleet file). Every fault has ``at=S`` (its
onset, simulated seconds from the start; default 10) and most take ``for=S`` (its
duration; left out = for good)::

    mocap_drop:body=2,at=12,for=1.5      body 2 missing from the MOCAP frames
    mocap_drop:body=all,at=12            every body, for good
    mocap_freeze:body=1,at=12,for=2      body 1 reported with its last pose again and again
    mocap_jump:body=2,dx=0.5,at=12       body 2 reported 0.5 m off (dx, dy, dz in m)
    mocap_swap:a=1,b=2,at=12,for=3       bodies 1 and 2 reported under each other's ids
    mocap_leave:body=2,at=12,for=2       body 2 reported untracked, as outside the volume
    link_loss:vehicle=2,p=0.3,at=12,for=5   30 % of MAVLink datagrams lost (dir=both|up|down)
    link_delay:vehicle=2,delay=0.2,at=12,for=5   every datagram 0.2 s late
    link_cut:vehicle=2,at=12,for=3       no MAVLink at all (for good without ``for``)
    station_kill:station=follower,at=12  the ground station stops for good (SIGKILL)
    station_hang:station=follower,at=12,for=2   the ground station stops stepping
    bus_stop:at=12,for=2                 the bus carries nothing (MOCAP, states, fleet)
    commander_stop:at=12                 the fleet commander's heartbeat stops (dead-man)
    fleet:command=land_all,at=12         an operator's fleet command (land_all, hold_all, resume, kill_all)
    kill:station=follower,at=12          an operator's kill (motors off)
    motor_weak:vehicle=2,motor=1,scale=0.8,at=12   one motor gives 80 % of its thrust
    gust:vehicle=2,fx=1.5,at=12,for=2    an external force (N, NED) for 2 s
    mass:vehicle=2,scale=0.85,at=12      the mass changes mid-flight (alias payload_drop)
    battery:vehicle=1,remaining=0.06,at=12   the battery suddenly reads 6 %

``up`` is ground to vehicle, ``down`` vehicle to ground. Bodies and vehicles are
numbered as in the simulator (body i = system id i). :func:`parse_fault` raises a
``ValueError`` with one line for bad input; :class:`FaultInjector` applies the
faults to a :class:`mavform.sim.cosim.CoSim` (every kind) or to the world of
``mavform sitl`` (the vehicle-side kinds), and notes each in the flight log
(event kind ``fault``).
"""

from __future__ import annotations

import dataclasses
import math
import random
import tomllib
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mavform.sim.radio import RadioLink

DEFAULT_AT = 10.0


# --------------------------------------------------------------------- kinds
def _num(lo=-math.inf, hi=math.inf, lo_open=False):
    def conv(v: str, key: str) -> float:
        try:
            x = float(v)
        except ValueError:
            raise ValueError(f"{key}={v!r} is not a number") from None
        if not math.isfinite(x) or x < lo or x > hi or (lo_open and x <= lo):
            rng = f"{'(' if lo_open else '['}{lo:g}, {hi:g}]"
            raise ValueError(f"{key}={v!r} must be in {rng}")
        return x
    return conv


def _int_or_all(v: str, key: str):
    if v.lower() == "all":
        return "all"
    return _int(v, key, "an id (1, 2, ...) or 'all'")


def _int(v: str, key: str, expected: str = "an integer id") -> int:
    try:
        i = int(v)
    except ValueError:
        raise ValueError(f"{key}={v!r} must be {expected}") from None
    if i < 1:
        raise ValueError(f"{key}={v!r} must be >= 1")
    return i


def _choice(*options):
    def conv(v: str, key: str) -> str:
        if v not in options:
            raise ValueError(f"{key}={v!r} must be one of {', '.join(options)}")
        return v
    return conv


def _station(v: str, key: str):
    if not v:
        raise ValueError(f"{key}= needs a station name (or a system id, or 'all')")
    return int(v) if v.isdigit() else v


def _text(v: str, key: str) -> str:
    return v


_T = _num(0.0)
_DUR = _num(0.0, lo_open=True)
_DIR = _choice("both", "up", "down")
_MOTOR = _choice("1", "2", "3", "4", "all")
_FLEET = _choice("land_all", "hold_all", "resume", "kill_all")


@dataclass(frozen=True)
class KindDef:
    """One fault kind: its keys (converter, default; ``...`` = required), where it
    applies ("cosim" and/or "sitl"), whether ``for`` is allowed/required, and a line of help."""

    keys: dict
    where: tuple = ("cosim", "sitl")
    duration: str = "optional"          # "optional", "required", "none"
    help: str = ""


KINDS: dict[str, KindDef] = {
    "mocap_drop": KindDef({"body": (_int_or_all, ...)}, help="body (or all) missing from frames"),
    "mocap_freeze": KindDef({"body": (_int_or_all, ...)}, help="body reported with a frozen pose"),
    "mocap_jump": KindDef({"body": (_int, ...), "dx": (_num(-20, 20), 0.0), "dy": (_num(-20, 20), 0.0),
                           "dz": (_num(-20, 20), 0.0)}, help="body reported off by (dx, dy, dz) m"),
    "mocap_swap": KindDef({"a": (_int, 1), "b": (_int, 2)}, help="two bodies under each other's ids"),
    "mocap_leave": KindDef({"body": (_int_or_all, ...)},
                           help="body reported untracked (stale pose), as outside the volume"),
    "link_loss": KindDef({"vehicle": (_int_or_all, ...), "p": (_num(0, 1), 0.3), "dir": (_DIR, "both")},
                         help="MAVLink datagrams lost with probability p"),
    "link_delay": KindDef({"vehicle": (_int_or_all, ...), "delay": (_num(0, 10), 0.1),
                           "dir": (_DIR, "both")}, help="MAVLink datagrams delayed (s)"),
    "link_cut": KindDef({"vehicle": (_int_or_all, ...), "dir": (_DIR, "both")}, help="no MAVLink"),
    "station_kill": KindDef({"station": (_station, ...)}, where=("cosim",), duration="none",
                            help="the ground station stops for good (SIGKILL)"),
    "station_hang": KindDef({"station": (_station, ...)}, where=("cosim",), duration="required",
                            help="the ground station stops stepping for a while"),
    "bus_stop": KindDef({}, where=("cosim",), help="the bus (broker) carries nothing"),
    "commander_stop": KindDef({}, where=("cosim",),
                              help="the fleet commander's heartbeat stops (dead-man timer)"),
    "fleet": KindDef({"command": (_FLEET, ...)}, where=("cosim",), duration="none",
                     help="an operator's fleet command on the bus"),
    "kill": KindDef({"station": (_station, ...)}, where=("cosim",), duration="none",
                    help="an operator's kill: motors off"),
    "motor_weak": KindDef({"vehicle": (_int_or_all, ...), "motor": (_MOTOR, "1"),
                           "scale": (_num(0, 2), 0.8)}, help="motor thrust x scale"),
    "gust": KindDef({"vehicle": (_int_or_all, ...), "fx": (_num(-50, 50), 0.0),
                     "fy": (_num(-50, 50), 0.0), "fz": (_num(-50, 50), 0.0)},
                    duration="required", help="an external force (N, NED)"),
    "mass": KindDef({"vehicle": (_int_or_all, ...), "scale": (_num(0.3, 3.0), 0.85),
                     "kg": (_num(0.05, 20.0), None)}, duration="none",
                    help="mass x scale (or = kg) from now on: a payload dropped or picked up"),
    "battery": KindDef({"vehicle": (_int_or_all, ...), "remaining": (_num(0, 1), 0.06)},
                       duration="none", help="the battery suddenly reads this fraction"),
}
ALIASES = {"payload_drop": "mass", "drop": "mocap_drop", "freeze": "mocap_freeze",
           "jump": "mocap_jump", "swap": "mocap_swap", "leave": "mocap_leave"}
#: Durations a kind takes when ``for`` is left out (None = for good).
DEFAULT_FOR = {"station_hang": 2.0, "gust": 2.0}


@dataclass(frozen=True)
class FaultSpec:
    """A parsed fault: its kind, onset ``at`` and ``duration`` (s; None = for good),
    its parameters, and the text it was written as."""

    kind: str
    at: float
    duration: float | None
    params: dict = field(default_factory=dict)
    text: str = ""

    @property
    def end(self) -> float | None:
        return None if self.duration is None else self.at + self.duration

    def __str__(self) -> str:
        return self.text or self.kind


def parse_fault(text: str) -> FaultSpec:
    """Parse ``KIND:key=value,...``; ValueError with one line naming what is wrong."""
    if not isinstance(text, str) or not text.strip():
        raise ValueError("fault: empty; expected KIND:key=value,... "
                         f"(kinds: {', '.join(KINDS)})")
    text = text.strip()
    kind, _, rest = text.partition(":")
    kind = ALIASES.get(kind.strip().lower(), kind.strip().lower())
    where = f"fault {text!r}"
    if kind not in KINDS:
        import difflib

        near = difflib.get_close_matches(kind, list(KINDS) + list(ALIASES), n=1)
        hint = f" (did you mean {near[0]!r}?)" if near else f" (kinds: {', '.join(KINDS)})"
        raise ValueError(f"{where}: unknown kind {kind!r}{hint}")
    kd = KINDS[kind]
    raw: dict[str, str] = {}
    for item in (p.strip() for p in rest.split(",")) if rest.strip() else ():
        if not item:
            continue
        key, eq, value = item.partition("=")
        key = key.strip().lower()
        if not eq:
            raise ValueError(f"{where}: {item!r} is not key=value")
        if key in raw:
            raise ValueError(f"{where}: {key} given twice")
        raw[key] = value.strip()
    allowed = set(kd.keys) | {"at"} | ({"for"} if kd.duration != "none" else set())
    for key in raw:
        if key not in allowed:
            raise ValueError(f"{where}: unknown key {key!r} (keys of {kind}: "
                             f"{', '.join(sorted(allowed))})")
    try:
        at = _T(raw["at"], "at") if "at" in raw else DEFAULT_AT
        dur = _DUR(raw["for"], "for") if "for" in raw else DEFAULT_FOR.get(kind)
        if kd.duration == "required" and dur is None:
            raise ValueError("needs for=S (a duration in s)")
        params: dict[str, Any] = {}
        for key, (conv, default) in kd.keys.items():
            if key in raw:
                params[key] = conv(raw[key], key)
            elif default is ...:
                raise ValueError(f"needs {key}=...")
            else:
                params[key] = default
    except ValueError as exc:
        raise ValueError(f"{where}: {exc}") from None
    if kind == "mocap_jump" and not any(params[k] for k in ("dx", "dy", "dz")):
        params["dx"] = 0.5
    if kind == "mocap_swap" and params["a"] == params["b"]:
        raise ValueError(f"{where}: a and b must be two different bodies")
    if kind == "gust" and not any(params[k] for k in ("fx", "fy", "fz")):
        params["fx"] = 1.0
    return FaultSpec(kind, at, dur, params, text)


def parse_faults(items) -> list[FaultSpec]:
    """Parse several fault texts (an empty list for None)."""
    return [parse_fault(x) for x in (items or [])]


def read_fleet_faults(path) -> tuple[dict, list[str]]:
    """A fleet file's TOML without its ``[faults]`` table, and that table's ``inject`` list.

    ``[faults]`` holds ``inject = ["KIND:key=value,...", ...]``. Raises ValueError
    naming the file and the key.
    """
    path = Path(path)
    try:
        d = tomllib.loads(path.read_bytes().decode("utf-8"))
    except OSError as exc:
        raise ValueError(f"{path}: cannot read fleet file ({exc.strerror})") from None
    except UnicodeDecodeError:
        raise ValueError(f"{path}: not UTF-8 text") from None
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"{path}: not valid TOML ({exc})") from None
    faults = d.pop("faults", None)
    if faults is None:
        return d, []
    if not isinstance(faults, dict):
        raise ValueError(f"{path}: faults: must be a table ([faults])")
    extra = set(faults) - {"inject"}
    if extra:
        raise ValueError(f"{path}: faults.{min(extra)}: unknown key (allowed: inject)")
    inject = faults.get("inject", [])
    if not isinstance(inject, list) or not all(isinstance(x, str) for x in inject):
        raise ValueError(f"{path}: faults.inject: must be a list of strings "
                         "(\"KIND:key=value,...\")")
    for x in inject:
        try:
            parse_fault(x)
        except ValueError as exc:
            raise ValueError(f"{path}: faults.inject: {exc}") from None
    return d, list(inject)


def load_fleet_with_faults(path):
    """(Fleet, fault texts) from a fleet file that may have a ``[faults]`` table."""
    from mavform.station.plans import fleet_from_dict

    d, inject = read_fleet_faults(path)
    path = Path(path)
    return fleet_from_dict(d, source=str(path), base=path.parent), inject


# ---------------------------------------------------------- link impairment
#: The link faults act on the vehicle's radio link itself (:mod:`mavform.sim.radio`):
#: one queue per direction, whose loss, delay and cut the faults set; a link with no
#: radio (a perfect one) is made when the first link fault is planned.
LinkImpairment = RadioLink


def _dirs(d: str) -> tuple[str, ...]:
    return ("up", "down") if d == "both" else (d,)


# --------------------------------------------------------------- the injector
@dataclass(order=True)
class _Action:
    t: float
    seq: int
    fn: Callable = field(compare=False)
    text: str = field(compare=False)


class FaultInjector:
    """Applies :class:`FaultSpec` s at their times.

    Parameters
    ----------
    specs : list of FaultSpec or str
    world : sitl.world.World
    sim : mavform.sim.cosim.CoSim or None
        The co-simulation (every kind); None for ``mavform sitl`` (vehicle-side kinds).
    seed : int
        Seed of the link-loss draws.

    Call :meth:`step` with the simulated time as often as the world steps (it is
    cheap when nothing is due); in the co-simulation pass it as ``hooks``. Applied
    faults are kept in :attr:`applied` as ``(t, text)`` and written to every live
    station's log (kind ``fault``).
    """

    def __init__(self, specs, world, sim=None, seed: int = 0,
                 say: Callable[[float, str], None] | None = None):
        self.specs = [s if isinstance(s, FaultSpec) else parse_fault(s) for s in specs]
        self.world = world
        self.sim = sim
        self.say = say
        self.rng = random.Random(seed)
        self.impair: dict[int, LinkImpairment] = sim.impair if sim is not None else {}
        self.applied: list[tuple[float, str]] = []
        self._leaving: dict[int, int] = {}
        self._stale: dict[int, tuple] = {}
        self._actions: list[_Action] = []
        self._seq = 0
        self._index = {v.sysid: i for i, v in enumerate(world.vehicles)}
        for spec in self.specs:
            self._plan(spec)
        self._actions.sort()
        self.next_t = self._actions[0].t if self._actions else math.inf
        if sim is not None and any(s.kind == "mocap_leave" for s in self.specs):
            sim.frame_filter = self.filter_frame

    # -- planning ------------------------------------------------------------------
    def _at(self, t: float, fn: Callable, text: str) -> None:
        self._actions.append(_Action(t, self._seq, fn, text))
        self._seq += 1

    def _bodies(self, spec: FaultSpec, key: str = "body") -> list[int]:
        have = self.world.mocap.body_ids
        b = spec.params[key]
        if b == "all":
            return list(have)
        if b not in have:
            raise ValueError(f"fault {spec}: {key}={b}: no such rigid body (have {have})")
        return [b]

    def _vehicles(self, spec: FaultSpec) -> list[int]:
        v = spec.params["vehicle"]
        if v == "all":
            return list(range(len(self.world.vehicles)))
        if v not in self._index:
            raise ValueError(f"fault {spec}: vehicle={v}: no vehicle with that system id "
                             f"(have {sorted(self._index)})")
        return [self._index[v]]

    def _stations(self, spec: FaultSpec) -> list[int]:
        s = spec.params["station"]
        sim = self.sim
        if s == "all":
            return list(range(len(sim.stations)))
        try:
            return [sim.station_index(s)]
        except ValueError as exc:
            raise ValueError(f"fault {spec}: {exc}") from None

    def _imp(self, vi: int) -> LinkImpairment:
        imp = self.impair.get(vi)
        if imp is None:
            imp = self.impair[vi] = LinkImpairment(random.Random(self.rng.random()))
        return imp

    def _plan(self, spec: FaultSpec) -> None:
        kd = KINDS[spec.kind]
        if self.sim is None and "sitl" not in kd.where:
            raise ValueError(f"fault {spec}: {spec.kind} is a ground-side fault; use it in "
                             "mavform demo (with real processes: stop or kill that process)")
        k, p, at, end = spec.kind, spec.params, spec.at, spec.end
        w = self.world
        mocap = w.mocap
        until = f" for {spec.duration:g} s" if spec.duration else (
            " for good" if kd.duration != "none" else "")
        if k == "mocap_drop":
            for b in self._bodies(spec):
                self._at(at, lambda b=b: mocap.drop(b, until=end), f"MOCAP body {b} dropped{until}")
        elif k == "mocap_freeze":
            for b in self._bodies(spec):
                self._at(at, lambda b=b: mocap.freeze(b, until=end), f"MOCAP body {b} frozen{until}")
        elif k == "mocap_jump":
            b = self._bodies(spec)[0]
            o = (p["dx"], p["dy"], p["dz"])
            self._at(at, lambda: mocap.jump(b, o), f"MOCAP body {b} jumps by {o} m{until}")
            if end is not None:
                self._at(end, lambda: mocap.jump(b, tuple(-v for v in o)), f"MOCAP body {b} back")
        elif k == "mocap_swap":
            a, b = self._bodies(spec, "a")[0], self._bodies(spec, "b")[0]
            self._at(at, lambda: mocap.swap(a, b), f"MOCAP bodies {a} and {b} swapped{until}")
            if end is not None:
                self._at(end, lambda: mocap.swap(a, b), f"MOCAP bodies {a} and {b} unswapped")
        elif k == "mocap_leave":
            for b in self._bodies(spec):
                self._at(at, lambda b=b: self._leave(b, +1),
                         f"MOCAP body {b} out of the capture volume{until}")
                if end is not None:
                    self._at(end, lambda b=b: self._leave(b, -1), f"MOCAP body {b} back in the volume")
        elif k in ("link_loss", "link_delay", "link_cut"):
            for vi in self._vehicles(spec):
                sysid = w.vehicles[vi].sysid
                dirs = _dirs(p["dir"])
                what = (f"{p['p'] * 100:.0f} % loss" if k == "link_loss" else
                        f"{p['delay']:g} s delay" if k == "link_delay" else "cut")
                dtext = "" if p["dir"] == "both" else f" ({p['dir']})"
                self._at(at, lambda vi=vi, dirs=dirs: self._link(vi, k, p, dirs, +1),
                         f"MAVLink of vehicle {sysid}{dtext}: {what}{until}")
                if end is not None:
                    self._at(end, lambda vi=vi, dirs=dirs: self._link(vi, k, p, dirs, -1),
                             f"MAVLink of vehicle {sysid}{dtext}: {what} over")
        elif k == "station_kill":
            for s in self._stations(spec):
                name = self.sim.stations[s].cfg.name
                self._at(at, lambda s=s: self.sim.kill_station(s), f"ground station {name} killed")
        elif k == "station_hang":
            for s in self._stations(spec):
                name = self.sim.stations[s].cfg.name
                self._at(at, lambda s=s: self.sim.hang_station(s, end),
                         f"ground station {name} hung{until}")
        elif k == "bus_stop":
            self._at(at, lambda: setattr(self.sim, "bus_up", False), f"bus stopped{until}")
            if end is not None:
                self._at(end, lambda: setattr(self.sim, "bus_up", True), "bus back")
        elif k == "commander_stop":
            if self.sim.commander is None:
                raise ValueError(f"fault {spec}: no fleet commander runs (the demo runs one "
                                 "unless --no-deadman)")
            self._at(at, lambda: setattr(self.sim, "commander_alive", False),
                     f"fleet commander silent{until}")
            if end is not None:
                self._at(end, lambda: setattr(self.sim, "commander_alive", True),
                         "fleet commander back")
        elif k == "fleet":
            cmd = p["command"]
            self._at(at, lambda: self.sim.fleet_command(cmd, "operator (injected)"),
                     f"operator: fleet command {cmd}")
        elif k == "kill":
            for s in self._stations(spec):
                gs = self.sim.stations[s]
                self._at(at, lambda gs=gs: gs.kill("operator (injected)", t=self.world.t),
                         f"operator: kill {gs.cfg.name}")
        elif k == "motor_weak":
            motors = [0, 1, 2, 3] if p["motor"] == "all" else [int(p["motor"]) - 1]
            for vi in self._vehicles(spec):
                q = w.vehicles[vi].quad
                sysid = w.vehicles[vi].sysid
                mtext = "every motor" if p["motor"] == "all" else f"motor {p['motor']}"

                def weak(q=q, s=p["scale"]):
                    for m in motors:
                        q.thrust_scale[m] = s

                def healthy(q=q):
                    for m in motors:
                        q.thrust_scale[m] = 1.0
                self._at(at, weak, f"vehicle {sysid}: {mtext} at {p['scale'] * 100:.0f} % thrust{until}")
                if end is not None:
                    self._at(end, healthy, f"vehicle {sysid}: {mtext} healthy again")
        elif k == "gust":
            f = (p["fx"], p["fy"], p["fz"])
            for vi in self._vehicles(spec):
                q = w.vehicles[vi].quad
                sysid = w.vehicles[vi].sysid
                self._at(at, lambda q=q: self._force(q, f, +1),
                         f"vehicle {sysid}: gust of {f} N{until}")
                self._at(end, lambda q=q: self._force(q, f, -1), f"vehicle {sysid}: gust over")
        elif k == "mass":
            for vi in self._vehicles(spec):
                q = w.vehicles[vi].quad
                sysid = w.vehicles[vi].sysid
                m0 = q.params.m
                m1 = p["kg"] if p["kg"] is not None else m0 * p["scale"]
                self._at(at, lambda q=q, m1=m1: setattr(q, "params", q.params.with_(m=m1)),
                         f"vehicle {sysid}: mass {m0:.3f} -> {m1:.3f} kg")
        elif k == "battery":
            for vi in self._vehicles(spec):
                v = w.vehicles[vi]
                self._at(at, lambda v=v: v.set_battery(p["remaining"]),
                         f"vehicle {v.sysid}: battery suddenly at {p['remaining'] * 100:.0f} %")
        else:  # pragma: no cover - KINDS and this list agree
            raise ValueError(f"fault {spec}: kind {k} not implemented")

    # -- effects -------------------------------------------------------------------
    def _link(self, vi: int, kind: str, p: dict, dirs, sign: int) -> None:
        imp = self._imp(vi)
        for d in dirs:
            if kind == "link_loss":
                imp.loss[d] = p["p"] if sign > 0 else 0.0
            elif kind == "link_delay":
                imp.delay[d] = p["delay"] if sign > 0 else 0.0
            else:
                imp.cut[d] = max(imp.cut[d] + sign, 0)

    @staticmethod
    def _force(q, f, sign: int) -> None:
        q.ext_force = [q.ext_force[i] + sign * f[i] for i in range(3)]

    def _leave(self, b: int, sign: int) -> None:
        n = self._leaving.get(b, 0) + sign
        if n > 0:
            self._leaving[b] = n
        else:
            self._leaving.pop(b, None)
            self._stale.pop(b, None)

    def filter_frame(self, frame):
        """The frame as the MOCAP system reports it with the ``mocap_leave`` faults on:
        a body out of the volume is untracked, with its last tracked (stale) pose."""
        if not self._leaving:
            return frame
        from mavform.core.frames import RigidBody

        bodies = dict(frame.bodies)
        for b in self._leaving:
            rb = bodies.get(b)
            if rb is None:
                continue
            st = self._stale.get(b)
            if st is None:
                st = self._stale[b] = (rb.pos, rb.quat)
            bodies[b] = RigidBody(b, st[0], st[1], False)
        return dataclasses.replace(frame, bodies=bodies)

    # -- stepping ------------------------------------------------------------------
    def step(self, t: float) -> None:
        """Apply every action due by ``t`` (s)."""
        if t + 1e-9 < self.next_t:
            return
        acts = self._actions
        while acts and acts[0].t <= t + 1e-9:
            a = acts.pop(0)
            a.fn()
            self._note(t, a.text)
        self.next_t = acts[0].t if acts else math.inf

    def _note(self, t: float, text: str) -> None:
        self.applied.append((t, text))
        if self.say is not None:
            self.say(t, text)
        sim = self.sim
        if sim is None:
            return
        for k, gs in enumerate(sim.stations):
            if k in sim.dead:
                continue
            gs.events.append((t, "fault", text))
            if gs.log is not None:
                gs.log.event(t, "fault", text)

    # -- mavform sitl ------------------------------------------------------------------
    def attach(self, world) -> None:
        """Hook into a real-time world (``mavform sitl``): faults at ``world.t``, and the
        link faults on every link of the vehicle (incoming in :meth:`World.deliver`,
        outgoing in :meth:`World.take_outbox`)."""
        step0, deliver0, take0 = world.step, world.deliver, world.take_outbox
        impair = self.impair
        ready: list = []         # delayed outgoing datagrams now due (not filtered again)

        def step():
            step0()
            t = world.t
            if t + 1e-9 >= self.next_t:
                self.step(t)
            if impair:
                for vi, imp in impair.items():
                    if imp.pending:
                        for link, data, sender in imp.due_up(t):
                            deliver0(vi, link, data, sender)
                        ready.extend(imp.due_down(t))

        def deliver(index, link, data, sender=None):
            imp = impair.get(index)
            if imp is not None and not imp.up(world.t, (link, data, sender)):
                return
            deliver0(index, link, data, sender)

        def take_outbox():
            out = take0()
            if not impair:
                return out
            t = world.t
            keep = []
            for item in out:
                imp = impair.get(item[0])
                if imp is None or imp.down(t, item):
                    keep.append(item)
            if ready:
                keep.extend(ready)
                ready.clear()
            return keep

        world.step, world.deliver, world.take_outbox = step, deliver, take_outbox
