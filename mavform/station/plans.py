"""Plan and fleet files: the TOML formats users write, loaded and validated.

Two formats, both TOML, both validated on load with one-line errors that name the
file, the key and what is wrong (``box.toml: waypoint[3].speed: must be > 0 m/s, got
-0.25``); nothing is half-loaded.

**Plan file** (one leader's waypoints; ``examples/box.toml``)::

    [plan]                      # defaults for every waypoint
    name = "box"
    speed = 0.25                # m/s, cruise speed of each segment
    hold = 3.0                  # s, hold at each waypoint
    yaw = 0.0                   # deg, heading at each waypoint
    accel = 1.0                 # m/s^2, acceleration limit of the shaped reference
    yaw_rate = 45.0             # deg/s
    yaw_accel = 90.0            # deg/s^2
    pass = false                # fly through the waypoints between the first and last
    radius = 0.1                # m, blend radius of a waypoint flown through
    jerk = 4.0                  # m/s^3, jerk limit through waypoints flown through

    [[waypoint]]
    pos = [0.0, 0.0, -1.0]      # NED m (z down: heights are negative)
    # speed, hold, yaw, pass, radius: optional, override the defaults for this
    # waypoint; speed is the cruise speed of the segment that ends here. A waypoint
    # flown through (pass = true; never the first or the last, nor one with a hold of
    # its own under plan.pass) is blended within radius (examples/box-flythrough.toml).

    [geofence]                  # optional: setpoints are clamped into this box
    min = [-1.25, -1.25, -2.75]
    max = [2.25, 2.25, 0.0]

    [capture_volume]            # optional: where the MOCAP sees a body
    min = [-1.5, -1.5, -3.0]
    max = [2.5, 2.5, 0.0]

    [trajectory]                # optional: a continuous trajectory (examples/figure8.toml)
    csv = "figure8.csv"         # Crazyswarm's piecewise-polynomial CSV, relative to here
    origin = [0.5, 0.5, -1.0]   # NED m: where the file's (0, 0, 0) goes (default: the
                                # capture volume's centre, 1 m up)
    timescale = 1.0             # > 0; 2 flies it twice as slowly
    repeat = 1                  # laps
    # or a shape (examples/circle.toml, helix.toml):
    # shape = "circle"          # "circle", "figure8" or "helix"
    # center = [0.5, 0.5, -1.0] # NED m (the figure-8's crossing; the helix's start height)
    # radius = 0.5              # m, circle and helix
    # size = [0.6, 2.4]         # m, the figure-8's extent along x and y
    # speed = 0.5               # m/s peak path speed; or period = 8.0 (s per lap)
    # laps = 2
    # climb = 0.25              # m per lap, helix (> 0 climbs)
    # yaw = "fixed"             # "fixed" (plan.yaw), a number (deg), "current" (the
    #                           # heading at the plan's start), "path" (along the
    #                           # velocity); or yaw_target = [x, y, z]; at most plan.yaw_rate

With a ``[trajectory]``, the leader flies its waypoints (none needed), then to the
trajectory's start at rest (a hold of ``plan.hold``, 1 s by default there), then the
trajectory, and the plan ends where the trajectory ends. A plan spec ending in
``.csv`` (``mavform demo --plan figure8.csv``) is such a plan with the defaults.

**Fleet file** (who flies, who follows whom; ``examples/fleet-v5.toml``)::

    [fleet]
    name = "v5"
    plan = "box"                # leaders' plan: built-in name or file (relative to here)

    [separation]                # optional
    min_distance = 0.6          # m
    margin = 0.15               # m, added to min_distance by the separation filter

    [[vehicle]]
    name = "lead"
    system_id = 1               # MAVLink system id, 1..255
    body = 1                    # MOCAP rigid-body id
    role = "leader"
    start = [0.0, 0.0, -1.0]    # optional, NED m
    plan = "box"                # optional, leaders only: overrides fleet.plan

    [[vehicle]]
    name = "wing"
    system_id = 2
    body = 2
    role = "follower"
    follows = "lead"            # name of the vehicle it follows (chains allowed)
    offset = [-1.0, 0.0, 0.0]   # NED m from that vehicle
    offset_frame = "world"      # or "heading": rotates with the followed vehicle's yaw
    # or, instead of offset, keyframed slots (examples/fleet-v-to-line.toml):
    # slots = [[0.0, -1.0, 0.0, 0.0], [5.0, 0.0, 1.0, 0.0]]  # [t s of the leader's
    #                             # plan time (since its mission start, paused while
    #                             # it holds), dx, dy, dz m], smoothly interpolated

Angles are degrees in the files and radians in the loaded objects. Built-in plans
(:data:`BUILTIN_PLANS`: ``hover`` and ``box``, the definitions of ``PAPER.md``) are
resolved by name without a file.
"""

from __future__ import annotations

import difflib
import math
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

Vec3 = tuple[float, float, float]

AXES = ("x", "y", "z")


# --------------------------------------------------------------------------- boxes


def _as_vec3(v: Any, where: str) -> Vec3:
    try:
        t = tuple(float(x) for x in v)
    except (TypeError, ValueError):
        raise ValueError(f"{where}: must be 3 numbers (m), got {v!r}") from None
    if len(t) != 3:
        raise ValueError(f"{where}: must be 3 numbers (m), got {len(t)}")
    if not all(math.isfinite(x) for x in t):
        raise ValueError(f"{where}: must be finite, got {t}")
    return t  # type: ignore[return-value]


def _check_positive(x: Any, where: str, unit: str) -> None:
    if isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x) or x <= 0:
        raise ValueError(f"{where}: must be a finite number > 0 {unit}, got {x!r}")


def _check_nonneg(x: Any, where: str, unit: str) -> None:
    if isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x) or x < 0:
        raise ValueError(f"{where}: must be a finite number >= 0 {unit}, got {x!r}")




@dataclass(frozen=True)
class Box:
    """An axis-aligned box in the NED world frame.

    Attributes
    ----------
    lo, hi : (3,) floats
        Lower and upper corner (m), ``lo[i] < hi[i]``. For z (down) ``lo`` is the
        ceiling (most negative) and ``hi`` the floor side.
    """

    lo: Vec3
    hi: Vec3

    def __post_init__(self) -> None:
        lo = _as_vec3(self.lo, "box.min")
        hi = _as_vec3(self.hi, "box.max")
        for i, a in enumerate(AXES):
            if not lo[i] < hi[i]:
                raise ValueError(f"box: min.{a} ({lo[i]:g}) must be < max.{a} ({hi[i]:g})")
        object.__setattr__(self, "lo", lo)
        object.__setattr__(self, "hi", hi)

    def contains(self, p: Sequence[float], margin: float = 0.0) -> bool:
        """True if ``p`` (m) is inside the box shrunk by ``margin`` (m) on every face."""
        return all(self.lo[i] + margin <= p[i] <= self.hi[i] - margin for i in range(3))

    def clamp(self, p: Sequence[float]) -> Vec3:
        """The point of the box nearest to ``p`` (m)."""
        return tuple(min(max(float(p[i]), self.lo[i]), self.hi[i]) for i in range(3))  # type: ignore[return-value]

    def inset(self, d: float, floor: bool = True) -> Box:
        """The box shrunk by ``d`` (m) on every face; ``floor=False`` keeps the z-max face."""
        hi_z = self.hi[2] - d if floor else self.hi[2]
        return Box(tuple(v + d for v in self.lo), (self.hi[0] - d, self.hi[1] - d, hi_z))

    def violations(self, p: Sequence[float], margin: float = 0.0) -> list[str]:
        """Which faces ``p`` is outside of, as text (``"x=-1.300 < -1.250"``)."""
        out = []
        for i, a in enumerate(AXES):
            if p[i] < self.lo[i] + margin:
                out.append(f"{a}={p[i]:.3f} < {self.lo[i] + margin:.3f}")
            elif p[i] > self.hi[i] - margin:
                out.append(f"{a}={p[i]:.3f} > {self.hi[i] - margin:.3f}")
        return out

    def to_dict(self) -> dict:
        return {"min": list(self.lo), "max": list(self.hi)}


#: The MOCAP capture volume of ``PAPER.md``: x, y in [-1.5, 2.5] m, z in [-3, 0] m.
CAPTURE_VOLUME = Box((-1.5, -1.5, -3.0), (2.5, 2.5, 0.0))
#: Default geofence: 0.25 m inside the capture volume on every face but the floor
#: (z = 0 stays reachable so a vehicle can land through setpoints).
DEFAULT_GEOFENCE = CAPTURE_VOLUME.inset(0.25, floor=False)
#: Default separation between any two vehicles (m) and the filter's extra margin (m).
DEFAULT_MIN_DISTANCE = 0.6
DEFAULT_MARGIN = 0.15


# --------------------------------------------------------------------------- plans


@dataclass(frozen=True)
class Waypoint:
    """One waypoint of a plan.

    Attributes
    ----------
    pos : (3,) floats
        NED position (m).
    speed : float or None
        Cruise speed (m/s) of the segment that ends here; None: the plan's default.
    hold : float or None
        Time to hold here after arriving (s); None: the plan's default.
    yaw : float or None
        Heading here (rad); None: the plan's default.
    through : bool or None
        Flown through, not stopped at (the file's ``pass``); None: the plan's default.
    radius : float or None
        Flown through: the corner is blended from ``radius`` (m) before the waypoint to
        ``radius`` after it, never further than that from it; None: the plan's default.
    """

    pos: Vec3
    speed: float | None = None
    hold: float | None = None
    yaw: float | None = None
    through: bool | None = None
    radius: float | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "pos", _as_vec3(self.pos, "waypoint.pos"))
        if self.through is not None and not isinstance(self.through, bool):
            raise ValueError(f"waypoint.pass: must be true or false, got {self.through!r}")
        if self.radius is not None:
            _check_positive(self.radius, "waypoint.radius", "m")
        if self.speed is not None:
            _check_positive(self.speed, "waypoint.speed", "m/s")
        if self.hold is not None:
            _check_nonneg(self.hold, "waypoint.hold", "s")
        if self.yaw is not None and not math.isfinite(self.yaw):
            raise ValueError(f"waypoint.yaw: must be finite, got {self.yaw!r}")


class _Limits:
    """``fence`` and ``volume`` of a plan or fleet with ``geofence`` and ``capture_volume``
    fields (None: the defaults)."""

    __slots__ = ()

    @property
    def fence(self) -> Box:
        """The geofence in force: its own, else :data:`DEFAULT_GEOFENCE`."""
        return self.geofence or DEFAULT_GEOFENCE

    @property
    def volume(self) -> Box:
        """The capture volume in force: its own, else :data:`CAPTURE_VOLUME`."""
        return self.capture_volume or CAPTURE_VOLUME


@dataclass(frozen=True)
class Plan(_Limits):
    """A waypoint plan for one leader.

    Attributes
    ----------
    waypoints : tuple of Waypoint
        Visited in order (at least one).
    name : str
    speed : float
        Default cruise speed (m/s), > 0.
    hold : float
        Default hold at each waypoint (s), >= 0.
    yaw : float
        Default heading (rad).
    accel : float
        Acceleration limit of the shaped reference (m/s^2), > 0.
    yaw_rate, yaw_accel : float
        Yaw rate (rad/s) and yaw acceleration (rad/s^2) limits, > 0.
    geofence, capture_volume : Box or None
        None: the defaults (:data:`DEFAULT_GEOFENCE`, :data:`CAPTURE_VOLUME`).
    description : str
    source : str
        Where the plan came from (file path or ``<builtin:box>``), for messages.
    trajectory : mavform.station.trajectory.Trajectory or None
        Flown after the last waypoint (which is then its start), NED, plan time from
        the trajectory's start.
    through : bool
        Default of every waypoint but the first and the last (and one with a hold of
        its own): flown through, not stopped at (the file's ``plan.pass``).
    radius : float
        Default blend radius (m) of a waypoint flown through.
    jerk : float
        Jerk limit (m/s^3) of the speed profile through waypoints flown through.
    """

    waypoints: tuple[Waypoint, ...]
    name: str = "plan"
    speed: float = 0.25
    hold: float = 3.0
    yaw: float = 0.0
    accel: float = 1.0
    yaw_rate: float = math.radians(45.0)
    yaw_accel: float = math.radians(90.0)
    geofence: Box | None = None
    capture_volume: Box | None = None
    description: str = ""
    source: str = "<plan>"
    trajectory: Any = None
    through: bool = False
    radius: float = 0.1
    jerk: float = 4.0

    def __post_init__(self) -> None:
        if self.trajectory is not None:
            from mavform.station.trajectory import Trajectory

            if not isinstance(self.trajectory, Trajectory):
                raise ValueError(f"{self.source}: trajectory: expected a Trajectory, got "
                                 f"{type(self.trajectory).__name__}")
        wps = tuple(self.waypoints)
        if not wps:
            raise ValueError(f"{self.source}: waypoint: a plan needs at least one waypoint")
        for w in wps:
            if not isinstance(w, Waypoint):
                raise ValueError(f"{self.source}: waypoint: expected Waypoint, got {type(w).__name__}")
        object.__setattr__(self, "waypoints", wps)
        _check_positive(self.speed, f"{self.source}: plan.speed", "m/s")
        _check_nonneg(self.hold, f"{self.source}: plan.hold", "s")
        if not math.isfinite(self.yaw):
            raise ValueError(f"{self.source}: plan.yaw: must be finite, got {self.yaw!r}")
        _check_positive(self.accel, f"{self.source}: plan.accel", "m/s^2")
        _check_positive(self.yaw_rate, f"{self.source}: plan.yaw_rate", "rad/s")
        _check_positive(self.yaw_accel, f"{self.source}: plan.yaw_accel", "rad/s^2")
        _check_positive(self.radius, f"{self.source}: plan.radius", "m")
        _check_positive(self.jerk, f"{self.source}: plan.jerk", "m/s^3")
        self._check_through()

    def _check_through(self) -> None:
        wps, src = self.waypoints, self.source
        last = len(wps) - 1
        for i, w in enumerate(wps):
            if w.through and i in (0, last):
                which = "first" if i == 0 else "last"
                raise ValueError(f"{src}: waypoint[{i}].pass: the {which} waypoint is stopped at "
                                 f"(the plan {'starts' if i == 0 else 'ends'} there at rest)")
            if w.through and w.hold:
                raise ValueError(f"{src}: waypoint[{i}].hold: not with pass = true (a waypoint "
                                 f"flown through is not stopped at)")
            if w.radius is not None and not self.passes(i):
                raise ValueError(f"{src}: waypoint[{i}].radius: only for a waypoint flown "
                                 f"through (pass = true)")
            if not self.passes(i):
                continue
            r = self.radius_of(i)
            key = f"waypoint[{i}].radius" if w.radius is not None else f"plan.radius (waypoint[{i}])"
            for j in (i - 1, i + 1):
                d = math.dist(wps[j].pos, w.pos)
                if r > 0.5 * d + 1e-9:
                    raise ValueError(f"{src}: {key}: {r:g} m is more than half the {d:.3f} m "
                                     f"segment to waypoint[{j}] (corners would overlap)")

    def passes(self, i: int) -> bool:
        """Waypoint ``i`` is flown through, not stopped at (never the first or the last)."""
        if i <= 0 or i >= len(self.waypoints) - 1:
            return False
        w = self.waypoints[i]
        if w.through is not None:
            return w.through
        return self.through and w.hold is None

    def radius_of(self, i: int) -> float:
        """Blend radius (m) at waypoint ``i`` if it is flown through."""
        r = self.waypoints[i].radius
        return self.radius if r is None else r

    def speed_of(self, i: int) -> float:
        """Cruise speed (m/s) of the segment that ends at waypoint ``i``."""
        s = self.waypoints[i].speed
        return self.speed if s is None else s

    def hold_of(self, i: int) -> float:
        """Hold time (s) at waypoint ``i``."""
        h = self.waypoints[i].hold
        return self.hold if h is None else h

    def yaw_of(self, i: int) -> float:
        """Heading (rad) at waypoint ``i``."""
        y = self.waypoints[i].yaw
        return self.yaw if y is None else y


def _hover_plan() -> Plan:
    return Plan(
        waypoints=(Waypoint((0.5, 0.5, -1.0)),),
        name="hover",
        hold=30.0,
        description="PAPER.md hover plan: the leader holds (0.5, 0.5, -1.0) for 30 s.",
        source="<builtin:hover>",
    )


#: The box corners of PAPER.md, in the order flown, then back to the first.
BOX_CORNERS: tuple[Vec3, ...] = (
    (0.0, 0.0, -1.0), (1.0, 0.0, -1.0), (1.0, 1.0, -1.0), (0.0, 1.0, -1.0),
    (0.0, 1.0, -1.5), (1.0, 1.0, -1.5), (1.0, 0.0, -1.5), (0.0, 0.0, -1.5),
)


def _box_plan() -> Plan:
    wps = tuple(Waypoint(c) for c in BOX_CORNERS) + (Waypoint((0.0, 0.0, -1.0), hold=0.0),)
    return Plan(
        waypoints=wps,
        name="box",
        speed=0.25,
        hold=3.0,
        accel=1.0,
        description="PAPER.md standard flight plan: 8 box corners at 0.25 m/s, 3 s hold "
                    "each, back to (0, 0, -1).",
        source="<builtin:box>",
    )


#: Plans resolvable by name, without a file.
BUILTIN_PLANS = {"hover": _hover_plan, "box": _box_plan}


def builtin_plan(name: str) -> Plan:
    """A built-in plan by name (``"hover"``, ``"box"``)."""
    try:
        return BUILTIN_PLANS[name]()
    except KeyError:
        raise ValueError(
            f"unknown built-in plan {name!r}; built-ins: {', '.join(sorted(BUILTIN_PLANS))}"
        ) from None


def load_plan(spec: str | Path, base: str | Path | None = None) -> Plan:
    """Load a plan from a built-in name or a TOML file.

    Parameters
    ----------
    spec : str or Path
        A built-in name (``"hover"``, ``"box"``) or a path to a ``.toml`` plan file.
        A bare name that is a built-in resolves to the built-in; anything else is a path.
    base : str or Path, optional
        Directory relative paths are resolved against (the fleet file's directory).

    Raises
    ------
    ValueError
        Unknown name, unreadable file, bad TOML or invalid content; the message names
        the file and the key.
    """
    s = str(spec)
    if isinstance(spec, str) and s in BUILTIN_PLANS:
        return builtin_plan(s)
    path = Path(s)
    if base is not None and not path.is_absolute():
        path = Path(base) / path
    if not path.suffix and not path.exists():
        raise ValueError(
            f"{s}: not a built-in plan ({', '.join(sorted(BUILTIN_PLANS))}) and no such file"
        )
    if path.suffix.lower() == ".csv":
        return plan_from_dict({"plan": {"name": path.stem},
                               "trajectory": {"csv": path.name}},
                              source=str(path), base=path.parent)
    return plan_from_dict(_read_toml(path, "plan"), source=str(path), base=path.parent)


def trajectory_origin(volume: Box = CAPTURE_VOLUME) -> Vec3:
    """Where a trajectory file's (0, 0, 0) goes by default: the capture volume's
    horizontal centre, 1 m above its floor (NED m)."""
    return ((volume.lo[0] + volume.hi[0]) / 2, (volume.lo[1] + volume.hi[1]) / 2,
            volume.hi[2] - 1.0)


def plan_from_dict(d: Mapping[str, Any], source: str = "<plan>",
                   base: str | Path | None = None) -> Plan:
    """Build a :class:`Plan` from the parsed TOML of a plan file (see module doc).

    ``base``: the directory a ``[trajectory] csv`` path is relative to (the plan
    file's)."""
    if not isinstance(d, Mapping):
        raise ValueError(f"{source}: expected a table at the top level")
    _check_keys(d, ("plan", "waypoint", "geofence", "capture_volume", "trajectory"), "",
                source)
    head, kw = _head_table(d, "plan", ("name", "description", "speed", "hold", "yaw", "accel",
                                       "yaw_rate", "yaw_accel", "pass", "radius", "jerk"), source)
    if "pass" in head:
        kw["through"] = _boolean(head["pass"], "plan.pass", source)
    if "radius" in head:
        kw["radius"] = _positive(head["radius"], "plan.radius", source, "m")
    if "jerk" in head:
        kw["jerk"] = _positive(head["jerk"], "plan.jerk", source, "m/s^3")
    if "speed" in head:
        kw["speed"] = _positive(head["speed"], "plan.speed", source, "m/s")
    if "hold" in head:
        kw["hold"] = _nonneg(head["hold"], "plan.hold", source, "s")
    if "yaw" in head:
        kw["yaw"] = math.radians(_number(head["yaw"], "plan.yaw", source))
    if "accel" in head:
        kw["accel"] = _positive(head["accel"], "plan.accel", source, "m/s^2")
    if "yaw_rate" in head:
        kw["yaw_rate"] = math.radians(_positive(head["yaw_rate"], "plan.yaw_rate", source, "deg/s"))
    if "yaw_accel" in head:
        kw["yaw_accel"] = math.radians(
            _positive(head["yaw_accel"], "plan.yaw_accel", source, "deg/s^2"))
    wps = []
    for where, w in (_table_array(d, "waypoint", "plan", source)
                     if "waypoint" in d or "trajectory" not in d else ()):
        _check_keys(w, ("pos", "speed", "hold", "yaw", "pass", "radius"), where, source)
        if "pos" not in w:
            raise ValueError(f"{source}: {where}.pos: missing (NED position in m, [x, y, z])")
        wps.append(Waypoint(
            pos=_vec3(w["pos"], f"{where}.pos", source),
            speed=_positive(w["speed"], f"{where}.speed", source, "m/s") if "speed" in w else None,
            hold=_nonneg(w["hold"], f"{where}.hold", source, "s") if "hold" in w else None,
            yaw=math.radians(_number(w["yaw"], f"{where}.yaw", source)) if "yaw" in w else None,
            through=_boolean(w["pass"], f"{where}.pass", source) if "pass" in w else None,
            radius=(_positive(w["radius"], f"{where}.radius", source, "m") if "radius" in w
                    else None),
        ))
    kw["geofence"] = _box(d["geofence"], "geofence", source) if "geofence" in d else None
    kw["capture_volume"] = (
        _box(d["capture_volume"], "capture_volume", source) if "capture_volume" in d else None
    )
    if kw["geofence"] is not None and kw["capture_volume"] is not None:
        _check_fence_in_volume(kw["geofence"], kw["capture_volume"], source)
    if "trajectory" in d:
        probe = Plan(waypoints=(Waypoint((0.0, 0.0, 0.0)),), source=source, **kw)
        traj = _trajectory(d["trajectory"], probe, source, base)
        kw["trajectory"] = traj
        p0 = traj.start
        wps.append(Waypoint(p0.pos, hold=head.get("hold", 1.0),
                            yaw=None if traj.relative_yaw else p0.yaw))
    # The runs through waypoints flown through are built (and refused: a radius over
    # half a segment, a heading too fast) by the planner, in the preflight check
    # (mavform.station.planning.plan_problems): this module only reads the file.
    return Plan(waypoints=tuple(wps), source=source, **kw)


_TRAJECTORY_KEYS = ("csv", "origin", "timescale", "repeat", "shape", "center", "radius", "size",
                    "speed", "period", "laps", "climb", "yaw", "yaw_target")
_CSV_KEYS = ("csv", "origin", "timescale", "repeat")


def _trajectory(t: Any, plan: Plan, source: str, base: str | Path | None):
    """The :class:`~mavform.station.trajectory.Trajectory` of a ``[trajectory]`` table."""
    from mavform.station import trajectory as tj

    if not isinstance(t, Mapping):
        raise ValueError(f"{source}: trajectory: must be a table ([trajectory])")
    _check_keys(t, _TRAJECTORY_KEYS, "trajectory", source)
    if ("csv" in t) == ("shape" in t):
        raise ValueError(f"{source}: trajectory: give one of csv (a Crazyswarm file) and "
                         f"shape ({', '.join(tj.SHAPES)})")
    if "csv" in t:
        for key in t:
            if key not in _CSV_KEYS:
                raise ValueError(f"{source}: trajectory.{key}: not with csv (the file gives "
                                 f"the path and its yaw; keys: {', '.join(_CSV_KEYS)})")
        path = Path(_string(t["csv"], "trajectory.csv", source))
        if base is not None and not path.is_absolute():
            path = Path(base) / path
        try:
            text = path.read_text()
        except OSError as exc:
            raise ValueError(f"{path}: cannot read trajectory file ({exc.strerror})") from None
        except UnicodeDecodeError:
            raise ValueError(f"{path}: not UTF-8 text") from None
        raw = tj.parse_csv(text, source=str(path))
        origin = (_vec3(t["origin"], "trajectory.origin", source) if "origin" in t
                  else trajectory_origin(plan.volume))
        timescale = (_positive(t["timescale"], "trajectory.timescale", source, "")
                     if "timescale" in t else 1.0)
        repeat = _integer(t["repeat"], "trajectory.repeat", source) if "repeat" in t else 1
        if repeat < 1:
            raise ValueError(f"{source}: trajectory.repeat: must be >= 1 lap, got {repeat}")
        traj = raw.transformed(origin, timescale, repeat)
        traj.source = str(path)
        return traj
    for key in ("origin", "timescale", "repeat"):
        if key in t:
            raise ValueError(f"{source}: trajectory.{key}: only with csv (a shape has center "
                             f"and speed or period)")
    kind = _string(t["shape"], "trajectory.shape", source)
    if kind not in tj.SHAPES:
        near = difflib.get_close_matches(kind, tj.SHAPES, n=1)
        raise ValueError(f"{source}: trajectory.shape: must be one of {', '.join(tj.SHAPES)}, "
                         f"got {kind!r}" + (f" (did you mean '{near[0]}'?)" if near else ""))
    if "center" not in t:
        raise ValueError(f"{source}: trajectory.center: missing (NED m, [x, y, z])")
    kw: dict[str, Any] = {"center": _vec3(t["center"], "trajectory.center", source)}
    if kind in ("circle", "helix"):
        if "size" in t:
            raise ValueError(f"{source}: trajectory.size: a {kind} has a radius")
        kw["radius"] = _positive(t.get("radius", 0.5), "trajectory.radius", source, "m")
    else:
        if "radius" in t:
            raise ValueError(f"{source}: trajectory.radius: a figure8 has a size = [x, y]")
        sz = t.get("size", [0.6, 2.4])
        if not isinstance(sz, list) or len(sz) != 2:
            raise ValueError(f"{source}: trajectory.size: must be 2 numbers [x, y] (m), "
                             f"got {sz!r}")
        kw["size"] = tuple(_positive(v, f"trajectory.size[{i}]", source, "m")
                           for i, v in enumerate(sz))
    if "climb" in t:
        if kind != "helix":
            raise ValueError(f"{source}: trajectory.climb: only a helix climbs")
        kw["climb"] = _number(t["climb"], "trajectory.climb", source)
    if ("speed" in t) == ("period" in t):
        raise ValueError(f"{source}: trajectory: give one of speed (m/s) and period (s)")
    speed = _positive(t["speed"], "trajectory.speed", source, "m/s") if "speed" in t else None
    period = _positive(t["period"], "trajectory.period", source, "s") if "period" in t else None
    laps = _positive(t.get("laps", 1), "trajectory.laps", source, "")
    yaw: float | str = plan.yaw
    if "yaw" in t:
        y = t["yaw"]
        if isinstance(y, str):
            if y not in tj.YAW_MODES:
                raise ValueError(f"{source}: trajectory.yaw: must be \"fixed\", \"current\", "
                                 f"\"path\" or a heading in degrees, got {y!r}")
            yaw = {"path": "path", "current": 0.0}.get(y, plan.yaw)
        else:
            yaw = math.radians(_number(y, "trajectory.yaw", source))
    target = None
    if "yaw_target" in t:
        if "yaw" in t:
            raise ValueError(f"{source}: trajectory.yaw_target: not with trajectory.yaw")
        target = _vec3(t["yaw_target"], "trajectory.yaw_target", source)
    try:
        traj = tj.shape_trajectory(tj.Shape(kind, **kw), speed=speed, period=period,
                                   laps=laps, accel=plan.accel, yaw=yaw, yaw_target=target,
                                   yaw_rate=plan.yaw_rate)
    except ValueError as exc:
        key = "yaw_target" if target is not None else "yaw"
        raise ValueError(f"{source}: trajectory.{key}: {exc}") from None
    traj.source = f"{source}: trajectory ({kind})"
    traj.relative_yaw = t.get("yaw") == "current"
    return traj


def load_minsnap(path: str | Path):
    """The minimum-snap trajectory of a waypoints file (``mavform plan --minsnap``).

    ::

        [minsnap]
        points = [[0.0, 0.0, 0.0], [0.5, 0.5, 0.0], [0.0, 1.0, -0.3]]  # NED m, relative
                                    # to the trajectory's origin (z down: -0.3 is 30 cm up)
        speed = 0.5                 # m/s, mean speed: each leg's time is its length / speed
        # times = [0.0, 2.0, 4.0]   # s, or the time at each point (instead of speed)
        # yaw = [0.0, 45.0, 90.0]   # deg at each point, optional (default 0)

    The trajectory starts and ends at rest; pieces are 7th order, one per leg
    (:func:`mavform.station.trajectory.minsnap_trajectory`).

    Raises
    ------
    ValueError
        One line naming the file and the key.
    """
    from mavform.station import trajectory as tj

    path = Path(path)
    source = str(path)
    d = _read_toml(path, "waypoints")
    _check_keys(d, ("minsnap",), "", source)
    if "minsnap" not in d or not isinstance(d["minsnap"], Mapping):
        raise ValueError(f"{source}: minsnap: missing; the file needs a [minsnap] table with "
                         f"points and speed or times")
    m = d["minsnap"]
    _check_keys(m, ("points", "speed", "times", "yaw"), "minsnap", source)
    raw = m.get("points")
    if not isinstance(raw, list) or len(raw) < 2:
        raise ValueError(f"{source}: minsnap.points: must be at least 2 points [x, y, z] "
                         f"(NED m), got {raw!r}")
    pts = [_vec3(p, f"minsnap.points[{i}]", source) for i, p in enumerate(raw)]
    if ("speed" in m) == ("times" in m):
        raise ValueError(f"{source}: minsnap: give one of speed (m/s) and times (s)")
    if "speed" in m:
        speed = _positive(m["speed"], "minsnap.speed", source, "m/s")
        legs = [math.dist(a, b) for a, b in zip(pts, pts[1:])]
        for i, leg in enumerate(legs):
            if leg < 1e-6:
                raise ValueError(f"{source}: minsnap.points[{i + 1}]: the same point as "
                                 f"points[{i}]; with a speed, consecutive points must differ")
        times = [0.0]
        for leg in legs:
            times.append(times[-1] + leg / speed)
    else:
        raw_t = m["times"]
        if not isinstance(raw_t, list) or len(raw_t) != len(pts):
            raise ValueError(f"{source}: minsnap.times: must be {len(pts)} numbers (s), one "
                             f"per point, got {raw_t!r}")
        times = [_number(v, f"minsnap.times[{i}]", source) for i, v in enumerate(raw_t)]
        for i in range(1, len(times)):
            if not times[i] > times[i - 1]:
                raise ValueError(f"{source}: minsnap.times[{i}]: must be > times[{i - 1}] "
                                 f"({times[i - 1]:g} s), got {times[i]:g}")
    yaw = None
    if "yaw" in m:
        raw_y = m["yaw"]
        if not isinstance(raw_y, list) or len(raw_y) != len(pts):
            raise ValueError(f"{source}: minsnap.yaw: must be {len(pts)} numbers (deg), one "
                             f"per point, got {raw_y!r}")
        yaw = [math.radians(_number(v, f"minsnap.yaw[{i}]", source))
               for i, v in enumerate(raw_y)]
    traj = tj.minsnap_trajectory(pts, times, yaw)
    traj.source = source
    return traj


# --------------------------------------------------------------------------- fleets

ROLES = ("leader", "follower")
OFFSET_FRAMES = ("world", "heading")


class Slots:
    """A follower's keyframed slot: offsets ``(dx, dy, dz)`` (m, in the follower's
    offset frame) at times ``t`` (s of the leader's plan time: since its mission
    start, paused while it holds; its bus state carries it to the follower), strictly
    increasing; between two keyframes the offset moves as a smootherstep (continuous
    to the acceleration: at rest at every keyframe), before the first and after the
    last it stays there.

    Parameters
    ----------
    rows : (n, 4) floats
        ``[t, dx, dy, dz]`` per keyframe, n >= 1.
    """

    __slots__ = ("t", "off")

    def __init__(self, rows):
        a = np.asarray(rows, dtype=float)
        if a.ndim != 2 or a.shape[1] != 4 or len(a) == 0:
            raise ValueError(f"slots: must be rows [t, dx, dy, dz], got shape {a.shape}")
        if not np.all(np.isfinite(a)):
            raise ValueError("slots: must be finite")
        if np.any(np.diff(a[:, 0]) <= 0):
            raise ValueError("slots: keyframe times must increase")
        self.t = a[:, 0].copy()
        self.off = a[:, 1:].copy()

    def __repr__(self) -> str:
        return f"Slots({np.column_stack([self.t, self.off]).tolist()})"

    @property
    def first(self) -> Vec3:
        """The offset before the first keyframe (m)."""
        return tuple(float(v) for v in self.off[0])  # type: ignore[return-value]

    def rows(self) -> list[list[float]]:
        return np.column_stack([self.t, self.off]).tolist()

    def at(self, t):
        """Offset (m), its rate (m/s) and its second derivative (m/s^2) at ``t`` (s, a
        scalar: three (3,) arrays; an (n,) array: three (n, 3) arrays)."""
        tt = np.atleast_1d(np.asarray(t, dtype=float))
        k = np.clip(np.searchsorted(self.t, tt, side="right") - 1, 0, max(len(self.t) - 2, 0))
        if len(self.t) == 1:
            z = np.zeros((len(tt), 3))
            out = (np.repeat(self.off, len(tt), axis=0), z, z.copy())
        else:
            T = self.t[k + 1] - self.t[k]
            x = np.clip((tt - self.t[k]) / T, 0.0, 1.0)
            s = x ** 3 * (10 - 15 * x + 6 * x * x)
            ds = 30 * x * x * (1 - x) ** 2 / T
            dds = 60 * x * (1 - x) * (1 - 2 * x) / T ** 2
            d = self.off[k + 1] - self.off[k]
            out = (self.off[k] + s[:, None] * d, ds[:, None] * d, dds[:, None] * d)
        if np.ndim(t) == 0:
            return tuple(o[0] for o in out)
        return out


@dataclass(frozen=True)
class VehicleSpec:
    """One vehicle of a fleet.

    Attributes
    ----------
    name : str
    system_id : int
        MAVLink system id (1..255).
    body : int
        MOCAP rigid-body id.
    role : str
        ``"leader"`` or ``"follower"``.
    follows : str or None
        Followers: the name of the vehicle followed (a leader or another follower).
    offset : (3,) floats or None
        Followers: desired position relative to the followed vehicle, NED (m).
    offset_frame : str
        ``"world"`` (offset fixed in NED) or ``"heading"`` (rotated by the followed
        vehicle's yaw: x forward, y right).
    slots : Slots or None
        Followers: a keyframed offset that changes with time (then ``offset`` is its
        first keyframe's, the slot before the mission).
    start : (3,) floats or None
        Where the vehicle starts (NED m), if known.
    plan : str or None
        Leaders: built-in plan name or plan file path, overriding the fleet's.
    """

    name: str
    system_id: int
    body: int
    role: str = "leader"
    follows: str | None = None
    offset: Vec3 | None = None
    offset_frame: str = "world"
    start: Vec3 | None = None
    plan: str | None = None
    slots: Slots | None = None

    @property
    def is_leader(self) -> bool:
        return self.role == "leader"


@dataclass(frozen=True)
class Fleet(_Limits):
    """A validated fleet: vehicles, who follows whom, limits.

    Attributes
    ----------
    vehicles : tuple of VehicleSpec
        In file order.
    plans : dict[str, Plan]
        The loaded plan of each leader that has one (by vehicle name).
    name, description : str
    geofence, capture_volume : Box or None
        None: the defaults.
    min_distance, margin : float
        Separation (m) between any two vehicles, and the filter's extra margin (m).
    origin : (lat deg, lon deg, alt m AMSL) or None
        Where the room's MOCAP origin is on the Earth (``[fleet] origin``): the
        stations give it to each MOCAP-only PX4 (SET_GPS_GLOBAL_ORIGIN) before
        arming. None: :data:`mavform.link.DEFAULT_ORIGIN`.
    source : str
    """

    vehicles: tuple[VehicleSpec, ...]
    plans: dict = field(default_factory=dict)
    name: str = "fleet"
    description: str = ""
    geofence: Box | None = None
    capture_volume: Box | None = None
    min_distance: float = DEFAULT_MIN_DISTANCE
    margin: float = DEFAULT_MARGIN
    origin: tuple | None = None
    source: str = "<fleet>"

    def __post_init__(self) -> None:
        validate_fleet(self.vehicles, self.source)

    def vehicle(self, name: str) -> VehicleSpec:
        """The vehicle called ``name``."""
        for v in self.vehicles:
            if v.name == name:
                return v
        raise KeyError(name)

    @property
    def leaders(self) -> tuple[VehicleSpec, ...]:
        return tuple(v for v in self.vehicles if v.is_leader)

    def root_of(self, name: str) -> VehicleSpec:
        """The leader at the top of ``name``'s chain."""
        v = self.vehicle(name)
        while not v.is_leader:
            v = self.vehicle(v.follows)  # type: ignore[arg-type]
        return v

    def order(self) -> tuple[VehicleSpec, ...]:
        """Vehicles with every leader before the vehicles that follow it."""
        done: list[VehicleSpec] = []
        names: set[str] = set()
        while len(done) < len(self.vehicles):
            for v in self.vehicles:
                if v.name not in names and (v.is_leader or v.follows in names):
                    done.append(v)
                    names.add(v.name)
        return tuple(done)


def validate_fleet(vehicles: Sequence[VehicleSpec], source: str = "<fleet>") -> None:
    """Raise ValueError (naming the vehicle and key) unless the fleet is consistent.

    Unique names, system ids and bodies; roles valid; followers name an existing
    vehicle and have an offset; no cycles (every chain ends at a leader); at least one
    leader (several independent leaders are allowed).
    """
    if not vehicles:
        raise ValueError(f"{source}: vehicle: a fleet needs at least one [[vehicle]]")
    seen: dict[str, dict[Any, str]] = {"name": {}, "system_id": {}, "body": {}}
    for i, v in enumerate(vehicles):
        where = f"vehicle[{i}]"
        for key in ("name", "system_id", "body"):
            val = getattr(v, key)
            if val in seen[key]:
                raise ValueError(
                    f"{source}: {where}.{key}: {val!r} already used by vehicle "
                    f"'{seen[key][val]}'")
            seen[key][val] = v.name
        if v.role not in ROLES:
            raise ValueError(f"{source}: {where}.role: must be 'leader' or 'follower', got {v.role!r}")
        if v.offset_frame not in OFFSET_FRAMES:
            raise ValueError(
                f"{source}: {where}.offset_frame: must be 'world' or 'heading', got {v.offset_frame!r}")
        if v.is_leader:
            for key in ("follows", "offset"):
                if getattr(v, key) is not None:
                    raise ValueError(
                        f"{source}: {where}.{key}: leader '{v.name}' cannot have '{key}' "
                        f"(make it role = \"follower\")")
        else:
            if v.follows is None:
                raise ValueError(f"{source}: {where}.follows: missing for follower '{v.name}'")
            if v.offset is None:
                raise ValueError(f"{source}: {where}.offset: missing for follower '{v.name}'")
            if v.plan is not None:
                raise ValueError(f"{source}: {where}.plan: follower '{v.name}' cannot have a plan")
    names = seen["name"]
    for i, v in enumerate(vehicles):
        if not v.is_leader and v.follows not in names:
            raise ValueError(
                f"{source}: vehicle[{i}].follows: '{v.follows}' is not a vehicle of this fleet"
                f" (vehicles: {', '.join(names)})")
        if v.follows == v.name:
            raise ValueError(f"{source}: vehicle[{i}].follows: '{v.name}' cannot follow itself")
    by_name = {v.name: v for v in vehicles}
    for i, v in enumerate(vehicles):
        chain = [v.name]
        w = v
        while not w.is_leader:
            w = by_name[w.follows]  # type: ignore[index]
            if w.name in chain:
                cyc = " -> ".join(chain[chain.index(w.name):] + [w.name])
                raise ValueError(f"{source}: vehicle[{i}].follows: cycle {cyc} has no leader")
            chain.append(w.name)
    if not any(v.is_leader for v in vehicles):  # pragma: no cover - caught as a cycle
        raise ValueError(f"{source}: vehicle: no vehicle has role = \"leader\"")


def load_fleet(path: str | Path) -> Fleet:
    """Load and validate a fleet file; leaders' plans are loaded too.

    Plan references are built-in names or paths relative to the fleet file.

    Raises
    ------
    ValueError
        Naming the file and the key (``fleet.toml: vehicle[2].follows: 'x' is not a
        vehicle of this fleet``).
    """
    path = Path(path)
    return fleet_from_dict(_read_toml(path, "fleet"), source=str(path), base=path.parent)


def fleet_from_dict(d: Mapping[str, Any], source: str = "<fleet>",
                    base: str | Path | None = None) -> Fleet:
    """Build a :class:`Fleet` from the parsed TOML of a fleet file (see module doc)."""
    if not isinstance(d, Mapping):
        raise ValueError(f"{source}: expected a table at the top level")
    _check_keys(d, ("fleet", "vehicle", "separation", "geofence", "capture_volume"), "", source)
    head, kw = _head_table(d, "fleet", ("name", "description", "plan", "origin"), source)
    fleet_plan = _string(head["plan"], "fleet.plan", source) if "plan" in head else None
    if "origin" in head:
        from mavform.link import check_origin

        try:
            kw["origin"] = check_origin(head["origin"])
        except ValueError as exc:
            raise ValueError(f"{source}: fleet.origin: {exc}") from None
    sep = d.get("separation", {})
    if not isinstance(sep, Mapping):
        raise ValueError(f"{source}: separation: must be a table ([separation])")
    _check_keys(sep, ("min_distance", "margin"), "separation", source)
    if "min_distance" in sep:
        kw["min_distance"] = _positive(sep["min_distance"], "separation.min_distance", source, "m")
    if "margin" in sep:
        kw["margin"] = _nonneg(sep["margin"], "separation.margin", source, "m")
    kw["geofence"] = _box(d["geofence"], "geofence", source) if "geofence" in d else None
    kw["capture_volume"] = (
        _box(d["capture_volume"], "capture_volume", source) if "capture_volume" in d else None)
    if kw["geofence"] is not None and kw["capture_volume"] is not None:
        _check_fence_in_volume(kw["geofence"], kw["capture_volume"], source)
    vehicles = []
    for where, v in _table_array(d, "vehicle", "fleet", source):
        _check_keys(v, ("name", "system_id", "body", "role", "follows", "offset", "offset_frame",
                        "start", "plan", "slots"), where, source)
        for key in ("name", "system_id", "body", "role"):
            if key not in v:
                raise ValueError(f"{source}: {where}.{key}: missing")
        name = _string(v["name"], f"{where}.name", source)
        if not name or not all(c.isalnum() or c in "-_" for c in name):
            raise ValueError(
                f"{source}: {where}.name: must be letters, digits, '-' or '_', got {name!r}")
        sysid = _integer(v["system_id"], f"{where}.system_id", source)
        if not 1 <= sysid <= 255:
            raise ValueError(f"{source}: {where}.system_id: must be in 1..255, got {sysid}")
        body = _integer(v["body"], f"{where}.body", source)
        if body < 0:
            raise ValueError(f"{source}: {where}.body: must be >= 0, got {body}")
        role = _string(v["role"], f"{where}.role", source)
        slots = None
        if "slots" in v:
            if role != "follower":
                raise ValueError(f"{source}: {where}.slots: only a follower has slots")
            if "offset" in v:
                raise ValueError(f"{source}: {where}.offset: not with slots (the slots give "
                                 f"the offset; the first one is the slot before the mission)")
            slots = _slots(v["slots"], f"{where}.slots", source)
        vehicles.append(VehicleSpec(
            name=name, system_id=sysid, body=body, role=role,
            follows=_string(v["follows"], f"{where}.follows", source) if "follows" in v else None,
            offset=(_vec3(v["offset"], f"{where}.offset", source) if "offset" in v
                    else slots.first if slots is not None else None),
            slots=slots,
            offset_frame=(_string(v["offset_frame"], f"{where}.offset_frame", source)
                          if "offset_frame" in v else "world"),
            start=_vec3(v["start"], f"{where}.start", source) if "start" in v else None,
            plan=_string(v["plan"], f"{where}.plan", source) if "plan" in v else None,
        ))
    validate_fleet(vehicles, source)
    plans: dict[str, Plan] = {}
    for i, v in enumerate(vehicles):
        if not v.is_leader:
            continue
        ref = v.plan or fleet_plan
        if ref is None:
            continue
        key = f"vehicle[{i}].plan" if v.plan else "fleet.plan"
        try:
            plans[v.name] = load_plan(ref, base=base)
        except ValueError as exc:
            raise ValueError(f"{source}: {key}: {exc}") from None
    return Fleet(vehicles=tuple(vehicles), plans=plans, source=source, **kw)


# --------------------------------------------------------------------------- helpers


def _read_toml(path: Path, what: str) -> dict:
    try:
        text = path.read_bytes()
    except OSError as exc:
        raise ValueError(f"{path}: cannot read {what} file ({exc.strerror})") from None
    try:
        return tomllib.loads(text.decode("utf-8"))
    except UnicodeDecodeError:
        raise ValueError(f"{path}: not UTF-8 text") from None
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"{path}: not valid TOML ({exc})") from None


def _head_table(d: Mapping, key: str, allowed: Sequence[str],
                source: str) -> tuple[Mapping, dict[str, Any]]:
    """The optional head table ``[key]`` of a file (checked against ``allowed``) and the
    keyword arguments of its ``name`` and ``description``."""
    head = d.get(key, {})
    if not isinstance(head, Mapping):
        raise ValueError(f"{source}: {key}: must be a table ([{key}])")
    _check_keys(head, allowed, key, source)
    kw: dict[str, Any] = {}
    for k in ("name", "description"):
        if k in head:
            kw[k] = _string(head[k], f"{key}.{k}", source)
    return head, kw


def _table_array(d: Mapping, key: str, owner: str, source: str) -> list[tuple[str, Mapping]]:
    """The required, non-empty array of tables ``[[key]]`` as ``(where, table)`` pairs,
    ``where`` being ``key[i]`` for error messages."""
    if key not in d:
        raise ValueError(f"{source}: {key}: missing; a {owner} needs at least one [[{key}]]")
    raw = d[key]
    if not isinstance(raw, list) or not raw:
        raise ValueError(f"{source}: {key}: must be a non-empty array of tables ([[{key}]])")
    out = []
    for i, t in enumerate(raw):
        where = f"{key}[{i}]"
        if not isinstance(t, Mapping):
            raise ValueError(f"{source}: {where}: must be a table")
        out.append((where, t))
    return out


def _check_keys(table: Mapping, allowed: Sequence[str], where: str, source: str) -> None:
    for key in table:
        if key not in allowed:
            near = difflib.get_close_matches(str(key), allowed, n=1)
            hint = f" (did you mean '{near[0]}'?)" if near else f" (allowed: {', '.join(allowed)})"
            name = f"{where}.{key}" if where else str(key)
            raise ValueError(f"{source}: {name}: unknown key{hint}")


def _number(v: Any, where: str, source: str) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise ValueError(f"{source}: {where}: must be a number, got {type(v).__name__} {v!r}")
    x = float(v)
    if not math.isfinite(x):
        raise ValueError(f"{source}: {where}: must be finite, got {v!r}")
    return x


def _integer(v: Any, where: str, source: str) -> int:
    if isinstance(v, bool) or not isinstance(v, int):
        raise ValueError(f"{source}: {where}: must be an integer, got {type(v).__name__} {v!r}")
    return int(v)


def _positive(v: Any, where: str, source: str, unit: str) -> float:
    x = _number(v, where, source)
    if x <= 0:
        raise ValueError(f"{source}: {where}: must be > 0 {unit}, got {v!r}")
    return x


def _nonneg(v: Any, where: str, source: str, unit: str) -> float:
    x = _number(v, where, source)
    if x < 0:
        raise ValueError(f"{source}: {where}: must be >= 0 {unit}, got {v!r}")
    return x


def _slots(v: Any, where: str, source: str) -> Slots:
    if not isinstance(v, list) or not v:
        raise ValueError(f"{source}: {where}: must be a list of keyframes [[t, dx, dy, dz], ...] "
                         f"(s since the leader's mission start, NED m), got {v!r}")
    rows = []
    for i, r in enumerate(v):
        if not isinstance(r, list) or len(r) != 4:
            raise ValueError(f"{source}: {where}[{i}]: must be 4 numbers [t, dx, dy, dz] "
                             f"(s, m), got {r!r}")
        rows.append([_number(x, f"{where}[{i}][{j}]", source) for j, x in enumerate(r)])
        if rows[-1][0] < 0:
            raise ValueError(f"{source}: {where}[{i}][0]: t must be >= 0 s, got {r[0]!r}")
        if i and not rows[-1][0] > rows[-2][0]:
            raise ValueError(f"{source}: {where}[{i}][0]: t must be > the previous keyframe's "
                             f"({rows[-2][0]:g} s), got {r[0]!r}")
    return Slots(rows)


def _boolean(v: Any, where: str, source: str) -> bool:
    if not isinstance(v, bool):
        raise ValueError(f"{source}: {where}: must be true or false, got {type(v).__name__} {v!r}")
    return v


def _string(v: Any, where: str, source: str) -> str:
    if not isinstance(v, str):
        raise ValueError(f"{source}: {where}: must be a string, got {type(v).__name__} {v!r}")
    return v


def _vec3(v: Any, where: str, source: str) -> Vec3:
    if not isinstance(v, list) or len(v) != 3:
        raise ValueError(f"{source}: {where}: must be 3 numbers [x, y, z] (NED m), got {v!r}")
    return tuple(_number(x, f"{where}[{i}]", source) for i, x in enumerate(v))  # type: ignore[return-value]


def _box(v: Any, where: str, source: str) -> Box:
    if not isinstance(v, Mapping):
        raise ValueError(f"{source}: {where}: must be a table with min and max")
    _check_keys(v, ("min", "max"), where, source)
    for key in ("min", "max"):
        if key not in v:
            raise ValueError(f"{source}: {where}.{key}: missing (NED m, [x, y, z])")
    lo = _vec3(v["min"], f"{where}.min", source)
    hi = _vec3(v["max"], f"{where}.max", source)
    for i, a in enumerate(AXES):
        if not lo[i] < hi[i]:
            raise ValueError(f"{source}: {where}: min.{a} ({lo[i]:g}) must be < max.{a} ({hi[i]:g})")
    return Box(lo, hi)


def _check_fence_in_volume(fence: Box, volume: Box, source: str) -> None:
    for i, a in enumerate(AXES):
        if fence.lo[i] < volume.lo[i] or fence.hi[i] > volume.hi[i]:
            raise ValueError(
                f"{source}: geofence: {a} range [{fence.lo[i]:g}, {fence.hi[i]:g}] reaches outside "
                f"the capture_volume [{volume.lo[i]:g}, {volume.hi[i]:g}]")
