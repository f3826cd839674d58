"""Planners: the leader's shaped waypoint reference, the follower's filtered leader
track, and the safety filters every setpoint passes through.

All objects here are functional cores: no I/O, no clocks; time ``t`` (s) is passed
in. NED world frame, SI units, radians.

* :class:`WaypointPlanner` turns a :class:`~mavform.station.plans.Plan` into a reference that
  starts and ends every segment at rest (but for runs through waypoints flown through:
  a trajectory with blended corners), limited in speed and acceleration, with a
  continuous acceleration (a cosine-blended trapezoid: the speed ramps as
  ``v/2 (1 - cos(pi t / T))``). Position, velocity and acceleration are evaluated in
  closed form, so the feed-forward is exactly the derivative of the position. Yaw is
  shaped the same way, the shortest way round.
* :class:`FollowerPlanner` filters the leader's MOCAP track (constant-acceleration
  Kalman filter, innovation gate against single jumps, re-acquisition after a run of
  consistent outliers), predicts it to the setpoint time plus a known latency, and
  feeds the leader's velocity and acceleration forward. A leader unseen for longer
  than a timeout makes it hold its own place (``leader_lost``); it rejoins the slot at
  a bounded speed when the leader comes back. Keyframed slots run on one clock, the
  leader's plan time (its mission time, paused while it holds), which the station
  hands over from the leader's bus state (:meth:`FollowerPlanner.sync_slots`).
* :func:`follower_slot` is the one definition of a follower's slot: the leader's
  position plus the offset, in the world frame or in the leader's heading frame.
* :class:`SeparationFilter` keeps a setpoint out of a sphere around every other body.
  The output is a "carrot" that follows the desired setpoint; near another body the
  carrot's closing speed relative to that body is bent away progressively across an
  influence shell (never pushed back: nothing repulsive, so nothing to oscillate),
  and when the desired point lies beyond the body the carrot slides round the sphere
  to one side (latched per encounter, right by default, so two vehicles meeting
  head-on both turn right).
* :class:`Geofence` clamps setpoints into a box; :func:`preflight_check` and
  :func:`preflight_fleet` check a plan and its followers' offset paths against the
  geofence, the MOCAP capture volume and the separation before flight.
"""

from __future__ import annotations

import bisect
import dataclasses
import itertools
import math
import numbers
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from mavform.core import rotations
from mavform.flight.shaping import STATION_SHAPING
from mavform.station.plans import (
    DEFAULT_GEOFENCE,
    DEFAULT_MARGIN,
    DEFAULT_MIN_DISTANCE,
    OFFSET_FRAMES,
    Box,
    Fleet,
    Plan,
    Slots,
)

Vec3 = tuple[float, float, float]
ZERO3: Vec3 = (0.0, 0.0, 0.0)
TWO_PI = 2.0 * math.pi

__all__ = [
    "BarrierFilter",
    "Box",
    "FollowerPlanner",
    "Geofence",
    "PathSamples",
    "SeparationFilter",
    "Setpoint",
    "WaypointPlanner",
    "follower_slot",
    "preflight_check",
    "preflight_fleet",
    "trajectory_problems",
]


def follower_slot(leader_pos, offset, frame: str = "world", leader_yaw=0.0, t=None):
    """A follower's slot: its leader's position plus its offset (NED m).

    This is the one definition of "leader + offset" in mavform: the follower's planner,
    the preflight check of offset paths, the fleet's start positions and the analysis
    of formation errors all call it.

    Parameters
    ----------
    leader_pos : (3,) floats, or (K, 3) array
        The leader's position, NED (m); an array for K samples at once.
    offset : (3,) floats, or :class:`~mavform.station.plans.Slots`
        The slot relative to the leader (m). ``frame="world"``: NED (x north, y east,
        z down). ``frame="heading"``: the leader's heading frame (x forward, y right,
        z down), i.e. rotated about the vertical by the leader's yaw; ``(-1, 0, 0)``
        is 1 m behind the leader whichever way it faces. Keyframed slots are the
        offset at ``t``.
    frame : {"world", "heading"}
    leader_yaw : float, or (K,) array
        The leader's heading (rad, NED: 0 north, pi/2 east); used with
        ``frame="heading"`` only.
    t : float, or (K,) array, optional
        Keyframed slots: the leader's plan time (s since its mission start, paused
        while it holds: :meth:`FollowerPlanner.slot_time`); None: before the mission
        (the first keyframe's offset).

    Returns
    -------
    (3,) tuple of floats for a (3,) ``leader_pos`` and a scalar ``leader_yaw``, else a
    (K, 3) array.

    Examples
    --------
    A leader at the origin facing east (yaw 90 deg), the slot 1 m behind it:

    >>> follower_slot((0.0, 0.0, -1.0), (-1.0, 0.0, 0.0), "world", math.pi / 2)
    (-1.0, 0.0, -1.0)
    >>> [round(v, 9) + 0.0 for v in
    ...  follower_slot((0.0, 0.0, -1.0), (-1.0, 0.0, 0.0), "heading", math.pi / 2)]
    [0.0, -1.0, -1.0]
    """
    if frame not in OFFSET_FRAMES:
        raise ValueError(f"offset frame must be one of {OFFSET_FRAMES}, got {frame!r}")
    if isinstance(offset, Slots):
        if t is None:
            offset = offset.first
        else:
            off = offset.at(t)[0]
            if np.ndim(off) == 2:
                lp = np.asarray(leader_pos, dtype=float)
                if frame == "world":
                    return lp + off
                yaw = np.broadcast_to(np.asarray(leader_yaw, dtype=float), off[:, 0].shape)
                c, s = np.cos(yaw), np.sin(yaw)
                return lp + np.stack([c * off[:, 0] - s * off[:, 1],
                                      s * off[:, 0] + c * off[:, 1], off[:, 2]], axis=-1)
            offset = tuple(float(v) for v in off)
    ox, oy, oz = offset
    if isinstance(leader_pos, np.ndarray) or isinstance(leader_yaw, np.ndarray):
        lp = np.asarray(leader_pos, dtype=float)
        if frame == "world":
            return lp + np.asarray(offset, dtype=float)
        yaw = np.asarray(leader_yaw, dtype=float)
        c, s = np.cos(yaw), np.sin(yaw)
        d = np.stack([c * ox - s * oy, s * ox + c * oy, np.full_like(c, oz)], axis=-1)
        return lp + d
    if frame == "heading":
        c, s = math.cos(leader_yaw), math.sin(leader_yaw)
        ox, oy = c * ox - s * oy, s * ox + c * oy
    return (leader_pos[0] + ox, leader_pos[1] + oy, leader_pos[2] + oz)


def _vec3(v, name: str) -> Vec3:
    try:
        t = (float(v[0]), float(v[1]), float(v[2]))
        if len(v) != 3:
            raise IndexError
    except (TypeError, ValueError, IndexError):
        raise ValueError(f"{name} must be 3 numbers (m), got {v!r}") from None
    if not (math.isfinite(t[0]) and math.isfinite(t[1]) and math.isfinite(t[2])):
        raise ValueError(f"{name} must be finite, got {t}")
    return t


def _finite_pos(v) -> Vec3 | None:
    """``v`` as a 3-tuple if it is 3 finite numbers, else None (a bad measurement)."""
    try:
        t = (float(v[0]), float(v[1]), float(v[2]))
    except (TypeError, ValueError, IndexError):
        return None
    if math.isfinite(t[0]) and math.isfinite(t[1]) and math.isfinite(t[2]):
        return t
    return None


def _check_pos(x: float, name: str, unit: str, strict: bool = True) -> float:
    x = float(x)
    if not math.isfinite(x) or (x <= 0 if strict else x < 0):
        raise ValueError(f"{name} must be {'>' if strict else '>='} 0 {unit}, got {x!r}")
    return x


# --------------------------------------------------------------------------- setpoint


@dataclass(frozen=True, slots=True)
class Setpoint:
    """What a planner asks its vehicle to do at one instant.

    Attributes
    ----------
    pos : (3,) floats
        NED position (m).
    vel : (3,) floats
        Velocity feed-forward (m/s), the derivative of ``pos``.
    acc : (3,) floats
        Acceleration feed-forward (m/s^2).
    yaw : float
        Heading (rad), in [-pi, pi).
    yaw_rate : float
        Heading rate feed-forward (rad/s).
    done : bool
        The plan is finished (the setpoint holds its last waypoint).
    hold : bool
        Holding still (at a waypoint, or in place because the leader is lost).
    leader_lost : bool
        A follower's leader has not been seen for longer than the timeout.
    avoiding : bool
        The separation filter changed this setpoint.
    fenced : bool
        The geofence clamped this setpoint.
    """

    pos: Vec3
    vel: Vec3 = ZERO3
    acc: Vec3 = ZERO3
    yaw: float = 0.0
    yaw_rate: float = 0.0
    done: bool = False
    hold: bool = False
    leader_lost: bool = False
    avoiding: bool = False
    fenced: bool = False

    def replace(self, **changes) -> Setpoint:
        """A copy with some fields changed."""
        if type(self) is not Setpoint or not changes.keys() <= _SETPOINT_FIELDS:
            return dataclasses.replace(self, **changes)
        g = changes.get
        return Setpoint(g("pos", self.pos), g("vel", self.vel), g("acc", self.acc),
                        g("yaw", self.yaw), g("yaw_rate", self.yaw_rate), g("done", self.done),
                        g("hold", self.hold), g("leader_lost", self.leader_lost),
                        g("avoiding", self.avoiding), g("fenced", self.fenced))

    @property
    def flags(self) -> tuple[str, ...]:
        """Names of the flags that are set, e.g. ``("hold", "leader_lost")``."""
        return tuple(n for n in ("done", "hold", "leader_lost", "avoiding", "fenced")
                     if getattr(self, n))

    def is_finite(self) -> bool:
        vals = (*self.pos, *self.vel, *self.acc, self.yaw, self.yaw_rate)
        return all(math.isfinite(v) for v in vals)

    def to_reference(self):
        """The :class:`mavform.flight.control.Reference` the on-board controller tracks."""
        from mavform.flight.control import Reference  # local: control pulls in python-control

        return Reference(self.pos, self.vel, self.acc, self.yaw, self.yaw_rate)


_SETPOINT_FIELDS = frozenset(f.name for f in dataclasses.fields(Setpoint))


# --------------------------------------------------------------------------- shaping


class _Ramp:
    """Rest-to-rest move over a distance ``d`` >= 0 with speed <= ``vmax`` and
    acceleration <= ``amax``: a trapezoid whose ramps are half cosines.

    Ramp up over ``T = v pi / (2 amax)``: ``v(t) = v/2 (1 - cos(pi t/T))``, peak
    acceleration exactly ``amax``, jerk <= ``amax pi / T``; cruise at ``v``; ramp down
    symmetrically. A short move that cannot reach ``vmax`` uses
    ``v = sqrt(2 amax d / pi)`` (no cruise). Duration ``d / v + T``.
    """

    __slots__ = ("T", "d", "dur", "v", "w")

    def __init__(self, d: float, vmax: float, amax: float):
        self.d = d
        if d <= 0.0:
            self.v = self.T = self.dur = self.w = 0.0
            return
        T = vmax * math.pi / (2.0 * amax)
        v = vmax
        if d < v * T:
            v = math.sqrt(2.0 * amax * d / math.pi)
            T = v * math.pi / (2.0 * amax)
        self.v, self.T = v, T
        self.dur = d / v + T
        self.w = math.pi / T

    def _up(self, t: float) -> tuple[float, float, float]:
        v, w = self.v, self.w
        s, c = math.sin(w * t), math.cos(w * t)
        return 0.5 * v * (t - s / w), 0.5 * v * (1.0 - c), 0.5 * v * w * s

    def at(self, t: float) -> tuple[float, float, float]:
        """Distance (m), speed (m/s) and acceleration (m/s^2) at ``t`` (s) into the move."""
        if t <= 0.0 or self.dur <= 0.0:
            return 0.0, 0.0, 0.0
        if t >= self.dur:
            return self.d, 0.0, 0.0
        if t < self.T:
            return self._up(t)
        if t <= self.dur - self.T:
            return self.v * (0.5 * self.T + (t - self.T)), self.v, 0.0
        s, v, a = self._up(self.dur - t)
        return self.d - s, v, -a


class _Segment(NamedTuple):
    t: float            # start time of the move (s, plan time)
    p0: Vec3            # where the move starts (m)
    u: Vec3             # unit direction
    ramp: _Ramp
    yaw0: float         # heading at the start (rad, unwrapped)
    ysign: float        # +1 / -1: direction of the turn
    yramp: _Ramp
    move: float         # duration of the move (s): max of translation and turn
    hold: float         # hold after arriving (s)
    index: int          # waypoint index this segment ends at
    traj: object = None  # a run through waypoints: its Trajectory (then ramp, yramp unused)


class PathSamples(NamedTuple):
    """A reference sampled in time: ``t`` (n,) s, ``pos``/``vel``/``acc`` (n, 3) NED,
    ``yaw`` (n,) rad, ``yaw_rate`` (n,) rad/s."""

    t: np.ndarray
    pos: np.ndarray
    vel: np.ndarray
    acc: np.ndarray
    yaw: np.ndarray
    yaw_rate: np.ndarray


class WaypointPlanner:
    """The leader's shaped waypoint reference: ``step(t) -> Setpoint``.

    From ``start`` to each waypoint in turn, the reference moves along the straight
    segment with a rest-to-rest speed profile (speed <= the waypoint's speed,
    acceleration <= ``plan.accel``, continuous acceleration), arrives at rest, holds
    for the waypoint's hold time, and goes on. The heading turns concurrently the
    shortest way round under ``plan.yaw_rate`` and ``plan.yaw_accel``; a segment lasts
    as long as the slower of the two. Velocity and acceleration are the analytic
    derivatives of the position. Waypoints flown through (:meth:`Plan.passes
    <mavform.station.plans.Plan.passes>`) make a run from the stop before them to the
    stop after them, flown as one :class:`~mavform.station.trajectory.Trajectory`
    (:func:`~mavform.station.trajectory.flythrough_trajectory` under the plan's speeds,
    ``accel`` and ``jerk`` and ``limits``, default the station's
    :data:`~mavform.flight.shaping.STATION_SHAPING`; :attr:`runs`). A plan with a trajectory
    (:class:`~mavform.station.trajectory.Trajectory`) flies it after the last hold (its
    last waypoint is the trajectory's start): position, velocity, acceleration, yaw and
    yaw rate are the trajectory's and its exact derivatives (its yaw plus the start
    heading for a relative yaw, ``yaw = "current"``). After the last hold (or
    the trajectory's end) the setpoint stays there with ``done = True``.

    Parameters
    ----------
    plan : Plan
    start : (3,) floats, optional
        Where the reference starts (NED m), e.g. the vehicle's position after take-off;
        default the first waypoint.
    start_yaw : float, optional
        Heading at the start (rad); default the first waypoint's.
    t0 : float, optional
        Time (s) the plan starts; default the time of the first :meth:`step`. A caller
        that pauses the plan (a ground station's fleet hold) shifts it by the pause.

    Attributes
    ----------
    plan_t : float or None
        The plan time (s, ``t - t0`` >= 0) of the last :meth:`step`: the leader's
        mission time, which stands still while it is not stepped (a hold). It is the
        clock of its followers' keyframed slots (:meth:`FollowerPlanner.sync_slots`),
        the ``t`` of :meth:`sample`. None before the first step.
    """

    def __init__(self, plan: Plan, start: Sequence[float] | None = None,
                 start_yaw: float | None = None, t0: float | None = None, limits=None):
        if not isinstance(plan, Plan):
            raise ValueError(f"plan must be a Plan, got {type(plan).__name__}")
        self.plan = plan
        p = _vec3(start, "start") if start is not None else plan.waypoints[0].pos
        y = float(start_yaw) if start_yaw is not None else plan.yaw_of(0)
        if not math.isfinite(y):
            raise ValueError(f"start_yaw must be finite, got {start_yaw!r}")
        self.start = p
        self.t0 = None if t0 is None else float(t0)
        self.plan_t: float | None = None
        segs: list[_Segment] = []
        t = 0.0
        traj = plan.trajectory
        # A trajectory with a relative yaw ("current") keeps the heading of the start:
        # its start (the last waypoint, with no yaw of its own) turns back to it.
        relative = traj is not None and traj.relative_yaw
        self._yaw_shift = y if relative else 0.0
        last = len(plan.waypoints) - 1
        run: list[int] = []              # waypoints flown through since the last stop
        for i, wp in enumerate(plan.waypoints):
            q = wp.pos
            if plan.passes(i):
                run.append(i)
                continue
            want = self._yaw_shift if relative and i == last and wp.yaw is None \
                else plan.yaw_of(i)
            if run:
                traj, y = self._run(plan, p, y, run + [i], want, limits)
                segs.append(_Segment(t, p, ZERO3, _Ramp(0.0, 1.0, 1.0), y, 1.0,
                                     _Ramp(0.0, 1.0, 1.0), traj.duration, plan.hold_of(i), i,
                                     traj))
                t += traj.duration + plan.hold_of(i)
                p = q
                run = []
                continue
            dx, dy, dz = q[0] - p[0], q[1] - p[1], q[2] - p[2]
            d = math.sqrt(dx * dx + dy * dy + dz * dz)
            u = (dx / d, dy / d, dz / d) if d > 1e-12 else ZERO3
            ramp = _Ramp(d if d > 1e-12 else 0.0, plan.speed_of(i), plan.accel)
            dyaw = rotations.wrap_pi(want - y)
            yramp = _Ramp(abs(dyaw), plan.yaw_rate, plan.yaw_accel)
            move = max(ramp.dur, yramp.dur)
            hold = plan.hold_of(i)
            segs.append(_Segment(t, p, u, ramp, y, 1.0 if dyaw >= 0 else -1.0, yramp, move,
                                 hold, i))
            t += move + hold
            p = q
            y = y + dyaw
        self._segs = segs
        self._starts = [s.t for s in segs]
        #: The plan's trajectory (flown from the last waypoint on) and its start (s).
        self.trajectory = plan.trajectory
        self.trajectory_t = t
        if self.trajectory is not None:
            t += self.trajectory.duration
            end = self.trajectory.end
            p, y = end.pos, end.yaw + self._yaw_shift
        self.duration = t
        self._end = (p, y)

    @staticmethod
    def _run(plan: Plan, p: Vec3, y: float, idx: list[int], want: float, limits):
        """The trajectory from rest at ``p`` (heading ``y``, unwrapped) through the
        waypoints ``idx[:-1]`` (flown through) to rest at waypoint ``idx[-1]`` (heading
        ``want``), and its end heading (unwrapped)."""
        from mavform.station import trajectory as tj

        if limits is None:
            limits = STATION_SHAPING
        yaws = [y]
        for k, i in enumerate(idx):
            w = want if k == len(idx) - 1 else plan.yaw_of(i)
            yaws.append(yaws[-1] + rotations.wrap_pi(w - yaws[-1]))
        pts = [p] + [plan.waypoints[i].pos for i in idx]
        radii = [0.0] + [plan.radius_of(i) for i in idx]
        try:
            traj = tj.flythrough_trajectory(
                pts, [plan.speed_of(i) for i in idx], radii, accel=plan.accel,
                jerk=plan.jerk, yaws=yaws, yaw_rate=plan.yaw_rate, limits=limits,
                source=f"{plan.source}: waypoints {idx[0] - 1}..{idx[-1]} (flown through)")
        except tj.PointError as exc:
            raise tj.PointError(idx[exc.index - 1] if exc.index else idx[0] - 1,
                                str(exc)) from None
        return traj, yaws[-1]

    @property
    def runs(self) -> list:
        """The trajectories of the runs through waypoints flown through, in order."""
        return [s.traj for s in self._segs if s.traj is not None]

    def _eval(self, tau: float) -> Setpoint:
        if tau >= self.duration:
            p, y = self._end
            return Setpoint(p, yaw=rotations.wrap_pi(y), done=True, hold=True)
        tau = max(tau, 0.0)
        if self.trajectory is not None and tau >= self.trajectory_t:
            q = self.trajectory.at(tau - self.trajectory_t)
            return Setpoint(q.pos, q.vel, q.acc, rotations.wrap_pi(q.yaw + self._yaw_shift),
                            q.yaw_rate)
        k = bisect.bisect_right(self._starts, tau) - 1
        seg = self._segs[max(k, 0)]
        ts = tau - seg.t
        if seg.traj is not None:
            q = seg.traj.at(ts)
            return Setpoint(q.pos, q.vel, q.acc, rotations.wrap_pi(q.yaw), q.yaw_rate,
                            hold=ts >= seg.move)
        s, v, a = seg.ramp.at(ts)
        p0, u = seg.p0, seg.u
        ys, yv, _ = seg.yramp.at(ts)
        return Setpoint(
            pos=(p0[0] + u[0] * s, p0[1] + u[1] * s, p0[2] + u[2] * s),
            vel=(u[0] * v, u[1] * v, u[2] * v),
            acc=(u[0] * a, u[1] * a, u[2] * a),
            yaw=rotations.wrap_pi(seg.yaw0 + seg.ysign * ys),
            yaw_rate=seg.ysign * yv,
            hold=ts >= seg.move,
        )

    def step(self, t: float) -> Setpoint:
        """The reference at time ``t`` (s)."""
        if not math.isfinite(t):
            raise ValueError(f"t must be finite, got {t!r}")
        if self.t0 is None:
            self.t0 = float(t)
        self.plan_t = max(t - self.t0, 0.0)
        return self._eval(t - self.t0)

    def at(self, t: float) -> Setpoint:
        """The reference at time ``t`` (s) without moving the planner's clock
        (:attr:`plan_t`): e.g. ahead by the link's delay, for the setpoint that will
        be flown then. Before the first :meth:`step`, the start."""
        if not math.isfinite(t):
            raise ValueError(f"t must be finite, got {t!r}")
        return self._eval(0.0 if self.t0 is None else t - self.t0)

    def waypoint_index(self, t: float) -> int:
        """Index of the waypoint being flown to or held at time ``t`` (s); in a run
        through waypoints flown through, the stop it ends at."""
        tau = t - (self.t0 if self.t0 is not None else t)
        k = bisect.bisect_right(self._starts, tau) - 1
        return self._segs[min(max(k, 0), len(self._segs) - 1)].index

    def sample(self, dt: float = 0.02) -> PathSamples:
        """The whole reference sampled every ``dt`` (s), plan time from 0 to the end."""
        _check_pos(dt, "dt", "s")
        n = math.floor(self.duration / dt) + 1
        ts = np.arange(n) * dt
        if ts[-1] < self.duration:
            ts = np.append(ts, self.duration)
        out = [self._eval(float(t)) for t in ts]
        return PathSamples(
            t=ts,
            pos=np.array([s.pos for s in out]),
            vel=np.array([s.vel for s in out]),
            acc=np.array([s.acc for s in out]),
            yaw=np.array([s.yaw for s in out]),
            yaw_rate=np.array([s.yaw_rate for s in out]),
        )


# --------------------------------------------------------------------------- follower


class _CAFilter:
    """Constant-acceleration Kalman filter, the three axes sharing one covariance.

    State ``X`` (3, 3): rows position (m), velocity (m/s), acceleration (m/s^2);
    columns x, y, z. Process noise: white jerk of spectral density ``q`` (m^2/s^5).
    Measurement: position with noise sigma ``r**0.5`` (m) per axis.
    """

    def __init__(self, q: float, r: float):
        self.q, self.r = q, r
        self._fq: dict = {}           # dt -> (F, F.T, Q) of predicted()
        self.X: np.ndarray | None = None
        self.P = np.zeros((3, 3))
        self.t = -math.inf

    def init(self, t: float, z: Vec3, v: Vec3 = ZERO3, sv: float = 0.5, sa: float = 1.0) -> None:
        self.X = np.array([z, v, ZERO3], dtype=float)
        self.P = np.diag([self.r, sv * sv, sa * sa])
        self.t = t

    def predicted(self, dt: float) -> tuple[np.ndarray, np.ndarray]:
        FQ = self._fq.get(dt)
        if FQ is None or FQ[3] != self.q:
            # The frame period repeats, so a handful of dt values (exact floats) cover a
            # flight: F and Q are made once per value (read-only, never modified).
            F = np.array([[1.0, dt, 0.5 * dt * dt], [0.0, 1.0, dt], [0.0, 0.0, 1.0]])
            d2, d3 = dt * dt, dt * dt * dt
            q = self.q     # q * Q elementwise, as ``self.q * np.array(Q)``
            a, b, c = q * (d2 * d2 / 8.0), q * (d3 / 6.0), q * (d2 / 2.0)
            Q = np.array([[q * (d3 * d2 / 20.0), a, b], [a, q * (d3 / 3.0), c], [b, c, q * dt]])
            F.setflags(write=False)
            Q.setflags(write=False)
            FQ = (F, F.T, Q, q)
            if len(self._fq) >= 64:
                self._fq.clear()
            self._fq[dt] = FQ
        F, FT, Q, _ = FQ
        return F @ self.X, F @ self.P @ FT + Q

    def update(self, t: float, X: np.ndarray, P: np.ndarray, z: np.ndarray,
               dz: np.ndarray | None = None) -> None:
        """``dz``: ``z - X[0]`` if the caller has it."""
        # X + outer(K, z - X[0]) and P - outer(K, P[0]) with K = P[:, 0] / (P00 + r):
        # elementwise, so the same floats in plain Python (fewer tiny-array calls).
        (x0, x1, x2), (y0, y1, y2), (w0, w1, w2) = X.tolist()
        (a00, a01, a02), (a10, a11, a12), (a20, a21, a22) = P.tolist()
        d0, d1, d2 = (z - X[0] if dz is None else dz).tolist()
        S = a00 + self.r
        k0, k1, k2 = a00 / S, a10 / S, a20 / S
        self.X = np.array([[x0 + k0 * d0, x1 + k0 * d1, x2 + k0 * d2],
                           [y0 + k1 * d0, y1 + k1 * d1, y2 + k1 * d2],
                           [w0 + k2 * d0, w1 + k2 * d1, w2 + k2 * d2]])
        self.P = np.array([[a00 - k0 * a00, a01 - k0 * a01, a02 - k0 * a02],
                           [a10 - k1 * a00, a11 - k1 * a01, a12 - k1 * a02],
                           [a20 - k2 * a00, a21 - k2 * a01, a22 - k2 * a02]])
        self.t = t


class FollowerPlanner:
    """Setpoints for a follower: the filtered, predicted leader position plus an offset.

    Feed it every MOCAP sample of the leader's body with :meth:`update_leader` (capture
    time, position, yaw) and its own with :meth:`update_own`, and call :meth:`step` at
    the setpoint rate.

    The leader track goes through a constant-acceleration Kalman filter. A sample
    whose innovation exceeds ``gate + gate_sigma * sqrt(S)`` (a MOCAP "jump") is
    rejected; ``max_rejects`` consecutive rejected samples that agree with each other
    mean the leader really is there, and the filter restarts on them. The estimate is
    predicted to ``t + latency`` (capture-to-now is covered because updates carry
    capture times; ``latency`` is the further delay until the vehicle acts on the
    setpoint). With ``feedforward`` the leader's velocity (and with
    ``accel_feedforward`` its acceleration) is fed forward, which removes the lag of a
    position-only chase.

    A leader not seen (accepted) for longer than ``timeout`` makes the follower hold
    the place it was at (``hold`` and ``leader_lost`` set); it never chases the last
    point. When the leader is back (and at the first acquisition) the follower moves
    into its slot at ``rejoin_speed`` relative to the slot, so the setpoint never
    jumps.

    Parameters
    ----------
    offset : (3,) floats
        Desired position relative to the leader (m): NED, or in the leader's heading
        frame (x forward, y right, z down) with ``offset_frame="heading"``.
    offset_frame : {"world", "heading"}
    feedforward, accel_feedforward : bool
    raw : bool
        The paper's follower: every sample taken as it comes (no filter, no gate, no
        prediction, no feed-forward): the setpoint is the last leader sample + offset.
    latency : float
        Extra prediction horizon (s), >= 0.
    timeout : float
        Leader-lost timeout (s).
    yaw : float, optional
        Fixed heading (rad) of the follower; default None: the leader's heading.
    meas_sigma : float
        MOCAP position noise assumed by the filter (m).
    jerk_psd : float
        Process noise, white-jerk spectral density (m^2/s^5): higher tracks manoeuvres
        faster, lower smooths more.
    gate, gate_sigma : float
        Innovation gate: fixed part (m) and multiple of the predicted sigma.
    max_rejects : int
        Consecutive consistent rejected samples after which the filter restarts.
    rejoin_speed : float
        Speed (m/s) at which the setpoint moves into the slot.
    max_speed, max_accel : float
        Bounds on the fed-forward velocity (m/s) and acceleration (m/s^2).
    max_yaw_rate : float
        Bound on the leader's estimated yaw rate (rad/s).
    max_predict : float
        Longest extrapolation of the leader estimate (s).
    start : (3,) floats, optional
        Where to hold before anything is known (m).
    slots : Slots, optional
        Keyframed offsets at the leader's plan time (s since its mission start, paused
        while it holds: the clock :meth:`sync_slots` gives): the slot moves between
        keyframes and its rate is fed forward; ``offset`` is then ignored.
    slot_horizon : float
        Longest extrapolation (s) of the leader's plan time past its last state; the
        slot then stands still until the next (a leader gone quiet).
    """

    def __init__(self, offset: Sequence[float] = (-1.0, 0.0, 0.0), offset_frame: str = "world",
                 *, feedforward: bool = True, accel_feedforward: bool = True, raw: bool = False,
                 latency: float = 0.0, timeout: float = 0.5, yaw: float | None = None,
                 meas_sigma: float = 0.002, jerk_psd: float = 5.0, gate: float = 0.05,
                 gate_sigma: float = 5.0, max_rejects: int = 3, rejoin_speed: float = 0.5,
                 max_speed: float = 2.0, max_accel: float = 3.0, max_yaw_rate: float = math.pi / 2,
                 max_predict: float = 0.2, start: Sequence[float] | None = None,
                 slots: Slots | None = None, slot_horizon: float = 0.5):
        if slots is not None and not isinstance(slots, Slots):
            raise ValueError(f"slots must be Slots, got {type(slots).__name__}")
        #: Keyframed slots (then ``offset`` is their first).
        self.slots = slots
        self.slot_horizon = _check_pos(slot_horizon, "slot_horizon", "s", strict=False)
        # The slots' clock: (t, the leader's plan time at t, how far it may run on from
        # t (s): slot_horizon, 0 while the leader holds, inf for start_slots); and
        # whether a plan time was heard (start_slots then changes nothing).
        self._slot_clock: tuple[float, float, float] | None = None
        self._plan_heard = False
        self.offset = _vec3(offset if slots is None else slots.first, "offset")
        if offset_frame not in OFFSET_FRAMES:
            raise ValueError(f"offset_frame must be 'world' or 'heading', got {offset_frame!r}")
        self.offset_frame = offset_frame
        self.raw = bool(raw)
        self.feedforward = bool(feedforward) and not self.raw
        self.accel_feedforward = bool(accel_feedforward)
        self.latency = _check_pos(latency, "latency", "s", strict=False)
        self.timeout = _check_pos(timeout, "timeout", "s")
        if yaw is not None and not math.isfinite(yaw):
            raise ValueError(f"yaw must be finite or None, got {yaw!r}")
        self.fixed_yaw = None if yaw is None else float(yaw)
        self.gate = _check_pos(gate, "gate", "m", strict=False)
        self.gate_sigma = _check_pos(gate_sigma, "gate_sigma", "")
        if int(max_rejects) < 1:
            raise ValueError(f"max_rejects must be >= 1, got {max_rejects!r}")
        self.max_rejects = int(max_rejects)
        self.rejoin_speed = _check_pos(rejoin_speed, "rejoin_speed", "m/s")
        self.max_speed = _check_pos(max_speed, "max_speed", "m/s")
        self.max_accel = _check_pos(max_accel, "max_accel", "m/s^2")
        self.max_yaw_rate = _check_pos(max_yaw_rate, "max_yaw_rate", "rad/s")
        self.max_predict = _check_pos(max_predict, "max_predict", "s", strict=False)
        self.start = _vec3(start, "start") if start is not None else None
        self._kf = _CAFilter(_check_pos(jerk_psd, "jerk_psd", "m^2/s^5"),
                             _check_pos(meas_sigma, "meas_sigma", "m") ** 2)
        self._rejected: list[tuple[float, Vec3]] = []
        self._yaw: tuple[float, float, float] | None = None   # (t, yaw unwrapped, rate)
        self._yaw_rejects = 0
        self._own: tuple[float, Vec3, float | None] | None = None
        self._holding: tuple[Vec3, float] | None = None
        self._rejoin = True
        self._out: Vec3 | None = None
        self._t_out: float | None = None
        self._last_yaw = 0.0
        self.accepted = 0
        self.rejected = 0
        self.restarts = 0

    # ---- inputs

    def update_leader(self, t: float, pos: Sequence[float] | None,
                      yaw: float | None = None) -> bool:
        """Feed one MOCAP sample of the leader: capture time ``t`` (s), NED ``pos`` (m),
        heading ``yaw`` (rad, optional). Non-finite or missing samples, and samples not
        newer than the last accepted one, are ignored. Returns True if accepted."""
        z = _finite_pos(pos) if pos is not None else None
        if z is None or not math.isfinite(t):
            return False
        kf = self._kf
        if self.raw:
            if kf.X is not None and t <= kf.t:
                return False
            kf.init(t, z)                      # the last sample, standing still
            self.accepted += 1
            self._update_yaw(t, yaw, reset=True)
            return True
        if kf.X is None or t - kf.t > self.timeout:
            kf.init(t, z)
            self._rejected.clear()
            self.accepted += 1
            self._update_yaw(t, yaw, reset=True)
            return True
        dt = t - kf.t
        if dt <= 0.0:
            return False
        X, P = kf.predicted(dt)
        S = P.item(0) + kf.r
        zv = np.array(z)
        dz = zv - X[0]
        innov = math.sqrt(dz.dot(dz))      # np.linalg.norm(dz)
        if innov > self.gate + self.gate_sigma * math.sqrt(S):
            self.rejected += 1
            self._rejected.append((t, z))
            if len(self._rejected) >= self.max_rejects and self._consistent(self._rejected):
                (t1, z1), (t2, z2) = self._rejected[-2], self._rejected[-1]
                v = tuple((b - a) / (t2 - t1) for a, b in zip(z1, z2))
                sp = math.sqrt(sum(c * c for c in v))
                if sp > self.max_speed:
                    v = tuple(c * self.max_speed / sp for c in v)
                kf.init(t, z, v)  # type: ignore[arg-type]
                self._rejected.clear()
                self.restarts += 1
                self._rejoin = True
                self._update_yaw(t, yaw, reset=True)
                return True
            return False
        kf.update(t, X, P, zv, dz)
        self._rejected.clear()
        self.accepted += 1
        self._update_yaw(t, yaw)
        return True

    def _consistent(self, pts: list[tuple[float, Vec3]]) -> bool:
        pts = pts[-self.max_rejects:]
        for (t1, a), (t2, b) in itertools.pairwise(pts):
            d = math.sqrt(sum((y - x) ** 2 for x, y in zip(a, b)))
            if d > self.gate + self.max_speed * (t2 - t1):
                return False
        return True

    def _update_yaw(self, t: float, yaw: float | None, reset: bool = False) -> None:
        if yaw is None or not math.isfinite(yaw):
            return
        if self._yaw is None or reset:
            self._yaw = (t, float(yaw), 0.0)
            self._yaw_rejects = 0
            return
        t0, y0, w0 = self._yaw
        dt = t - t0
        if dt <= 0.0:
            return
        pred = y0 + w0 * dt
        r = rotations.wrap_pi(yaw - pred)
        if abs(r) > math.radians(30.0):
            self._yaw_rejects += 1
            if self._yaw_rejects >= self.max_rejects:
                self._yaw = (t, pred + r, 0.0)
                self._yaw_rejects = 0
            return
        self._yaw_rejects = 0
        alpha, beta = 0.5, 0.15
        w = w0 + beta * r / dt
        w = max(-self.max_yaw_rate, min(self.max_yaw_rate, w))
        self._yaw = (t, pred + alpha * r, w)

    def update_own(self, t: float, pos: Sequence[float] | None, yaw: float | None = None) -> None:
        """Feed the follower's own MOCAP pose (where it holds if the leader is lost)."""
        z = _finite_pos(pos) if pos is not None else None
        if z is None or not math.isfinite(t):
            return
        y = float(yaw) if yaw is not None and math.isfinite(yaw) else None
        self._own = (t, z, y)

    # ---- estimates

    def leader_lost(self, t: float) -> bool:
        """True if no leader sample was accepted within ``timeout`` before ``t``."""
        return self._kf.X is None or t - self._kf.t > self.timeout

    def leader_estimate(self, t: float) -> tuple[Vec3, Vec3, Vec3]:
        """Leader position (m), velocity (m/s), acceleration (m/s^2) predicted to ``t`` (s)."""
        X = self._kf.X
        if X is None:
            raise ValueError("no leader sample yet")
        tau = min(t - self._kf.t, self.max_predict)
        # X[0] + X[1] * tau + 0.5 * tau * tau * X[2] and X[1] + X[2] * tau, elementwise
        (p0, p1, p2), (v0, v1, v2), a = X.tolist()
        h = 0.5 * tau * tau
        a0, a1, a2 = a
        return ((p0 + v0 * tau + h * a0, p1 + v1 * tau + h * a1, p2 + v2 * tau + h * a2),
                (v0 + a0 * tau, v1 + a1 * tau, v2 + a2 * tau), (a0, a1, a2))

    def leader_yaw(self, t: float) -> tuple[float, float]:
        """Leader heading (rad, wrapped) and rate (rad/s) predicted to ``t``; (0, 0) if unknown."""
        if self._yaw is None:
            return 0.0, 0.0
        t0, y, w = self._yaw
        tau = min(max(t - t0, 0.0), self.max_predict)
        return rotations.wrap_pi(y + w * tau), w

    def target(self, t: float) -> Setpoint:
        """The slot setpoint at ``t`` (leader estimate + offset), ignoring loss and rejoin."""
        tp = t + self.latency
        p, v, a = self.leader_estimate(tp)
        psi, w = self.leader_yaw(tp)
        off, rate, sacc = self.slot_offset(tp)
        pos = follower_slot(p, off, self.offset_frame, psi)
        vx, vy, vz = v if self.feedforward else ZERO3
        ax, ay, az = a if (self.feedforward and self.accel_feedforward) else ZERO3
        if self.feedforward and self.slots is not None:
            # The slot moves: its rate (and acceleration), in the offset's frame.
            rx, ry, rz = follower_slot(ZERO3, rate, self.offset_frame, psi)
            vx, vy, vz = vx + rx, vy + ry, vz + rz
            if self.accel_feedforward:
                qx, qy, qz = follower_slot(ZERO3, sacc, self.offset_frame, psi)
                ax, ay, az = ax + qx, ay + qy, az + qz
        if self.offset_frame == "heading" and self.feedforward:
            # The slot turns with the leader: d/dt of the rotated offset (dx, dy).
            dx, dy, _ = follower_slot(ZERO3, off, "heading", psi)
            vx, vy = vx - w * dy, vy + w * dx
            if self.accel_feedforward:
                ax, ay = ax - w * w * dx, ay - w * w * dy
        vel = _clip_norm((vx, vy, vz), self.max_speed)
        acc = _clip_norm((ax, ay, az), self.max_accel)
        if self.fixed_yaw is not None:
            yaw, yaw_rate = rotations.wrap_pi(self.fixed_yaw), 0.0
        elif self._yaw is not None:
            yaw, yaw_rate = psi, (w if self.feedforward else 0.0)
        else:
            yaw, yaw_rate = self._own_yaw(), 0.0
        return Setpoint(pos, vel, acc, yaw, yaw_rate)

    def sync_slots(self, t: float, plan_t: float, running: bool = True) -> bool:
        """The leader's plan time ``plan_t`` (s, >= 0) at ``t`` (s: its state's time
        stamp), and whether its plan runs (it flies its mission) or stands still (it
        holds, lands, ...). From here the slots' clock (:meth:`slot_time`) runs on
        from ``plan_t`` for at most ``slot_horizon`` while the plan runs, and stands
        still while it does not. False (nothing changed) for a state older than the
        last one taken.

        Raises
        ------
        ValueError
            ``t`` not a finite number, ``plan_t`` not a finite number >= 0.
        """
        for x, what in ((t, "time"), (plan_t, "plan time")):
            if isinstance(x, bool) or not isinstance(x, numbers.Real) or not math.isfinite(x):
                raise ValueError(f"the leader's {what} must be a finite number (s), got {x!r}")
        if plan_t < 0.0:
            raise ValueError(f"the leader's plan time must be >= 0 s, got {plan_t!r}")
        if self._plan_heard and t < self._slot_clock[0]:  # type: ignore[index]
            return False
        self._slot_clock = (float(t), float(plan_t), self.slot_horizon if running else 0.0)
        self._plan_heard = True
        return True

    def start_slots(self, t: float) -> None:
        """Start the slots' clock at the leader's mission start ``t`` (s), to run on
        this clock from there: for a leader that publishes no plan time (the first
        call counts; nothing once :meth:`sync_slots` was called)."""
        if self._slot_clock is None and math.isfinite(t):
            self._slot_clock = (float(t), 0.0, math.inf)

    def slot_time(self, t: float) -> float | None:
        """The leader's plan time (s) the slots are at at ``t`` (s): its last plan
        time, run on by the time since its state (in ``[0, slot_horizon]``) while
        its plan runs; None before any (the slots at their first keyframe)."""
        c = self._slot_clock
        if c is None:
            return None
        return c[1] + min(max(t - c[0], 0.0), c[2])

    def slot_offset(self, t: float) -> tuple[Vec3, Vec3, Vec3]:
        """The offset (m), its rate (m/s) and acceleration (m/s^2) at ``t`` (s): fixed,
        or the keyframed slots at :meth:`slot_time` (at rest while the clock stands
        still; their first keyframe before it starts)."""
        if self.slots is None:
            return self.offset, ZERO3, ZERO3
        tau = self.slot_time(t)
        if tau is None:
            return self.slots.first, ZERO3, ZERO3
        o, r, q = self.slots.at(tau)
        t_ref, _, horizon = self._slot_clock  # type: ignore[misc]
        if not 0.0 <= t - t_ref < horizon:
            return tuple(o.tolist()), ZERO3, ZERO3
        return tuple(o.tolist()), tuple(r.tolist()), tuple(q.tolist())

    def _own_yaw(self) -> float:
        if self._own is not None and self._own[2] is not None:
            return rotations.wrap_pi(self._own[2])
        return self._last_yaw

    # ---- output

    def step(self, t: float) -> Setpoint:
        """The follower's setpoint at time ``t`` (s).

        Raises
        ------
        ValueError
            Before any leader sample, own pose or ``start`` is known (nowhere to hold).
        """
        if not math.isfinite(t):
            raise ValueError(f"t must be finite, got {t!r}")
        dt = 0.0 if self._t_out is None else min(max(t - self._t_out, 0.0), 0.1)
        self._t_out = t
        if self.leader_lost(t):
            if self._holding is None:
                if self._own is not None:
                    where = self._own[1]
                elif self._out is not None:
                    where = self._out
                elif self.start is not None:
                    where = self.start
                else:
                    raise ValueError(
                        "FollowerPlanner.step: no leader sample, own position or start yet")
                yaw = self._own_yaw()
                self._holding = (where, yaw)
            where, yaw = self._holding
            self._rejoin = True
            self._out = where
            self._last_yaw = yaw
            return Setpoint(where, yaw=yaw, hold=True, leader_lost=True)
        self._holding = None
        tgt = self.target(t)
        if self._rejoin:
            if self._out is None:
                self._out = self._own[1] if self._own is not None else (self.start or tgt.pos)
            o, p = self._out, tgt.pos
            g = (p[0] - o[0], p[1] - o[1], p[2] - o[2])
            dist = math.sqrt(g[0] * g[0] + g[1] * g[1] + g[2] * g[2])
            step = self.rejoin_speed * dt
            if dist > max(step, 1e-4):
                k = self.rejoin_speed / dist
                vel = tuple(tv + k * gi for tv, gi in zip(tgt.vel, g))
                tv = tgt.vel
                self._out = (o[0] + (tv[0] + k * g[0]) * dt, o[1] + (tv[1] + k * g[1]) * dt,
                             o[2] + (tv[2] + k * g[2]) * dt)
                self._last_yaw = tgt.yaw
                return tgt.replace(pos=self._out, vel=vel, acc=ZERO3)  # type: ignore[arg-type]
            self._rejoin = False
        self._out = tgt.pos
        self._last_yaw = tgt.yaw
        return tgt


def _clip_norm(v: Vec3, vmax: float) -> Vec3:
    n = math.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])
    if n > vmax:
        k = vmax / n
        return (v[0] * k, v[1] * k, v[2] * k)
    return v


# --------------------------------------------------------------------------- separation


class SeparationFilter:
    """Keep a setpoint at least ``min_distance + margin`` from every other body.

    The output is a carrot ``c`` that follows the desired setpoint ``d``: when nothing
    is near, ``c = d`` (position, velocity and acceleration pass unchanged). Otherwise
    the carrot moves with velocity ``u = v_d + gain (d - c)`` (the correction bounded
    by ``max_speed``), and for each other body that the carrot approaches within the
    influence shell (``R`` to ``R + max(influence, horizon * closing speed)``), ``u``'s
    velocity *relative to that body* is bent: the closing component is scaled down
    (not at all at the shell's outer edge, to zero on the sphere of radius ``R``), so
    the carrot slows its approach smoothly and nothing ever pushes it back (nothing
    repulsive, so nothing to oscillate). If the desired point lies beyond the body
    (the straight line to it runs through the body), the removed closing speed is
    turned into sliding round the sphere, so the carrot goes round instead of
    stopping (no dead-lock); if it lies short of the body, the carrot just settles on
    the sphere's point nearest to it. Head-on, where there is no tangential
    direction, the slide goes to the encounter's side: chosen once per encounter,
    from the geometry if the relative motion already passes clearly to one side (more
    than ``side_band`` of the closing speed), else ``side`` ("right" of the line of
    sight, so two vehicles meeting head-on both turn right and pass), kept as a
    world-frame direction until the body has been out of the shell for
    ``release_time``. Closing speeds below ``deadband`` are left alone (MOCAP noise,
    formation neighbours). Finally the carrot is projected out of every sphere (the
    other body may move onto it), so the output is never inside: ``|c - q| >= R``,
    and it moves at most ``~2 max(max_speed, |v_d|) dt`` plus the other body's
    displacement per call.

    Parameters
    ----------
    min_distance, margin : float
        Separation (m) and the extra margin (m) for tracking error: ``R`` = their sum.
    influence : float
        Least width (m) of the shell outside ``R`` where the approach is bent.
    horizon : float
        The shell is at least ``horizon`` times the closing speed wide (s), so a fast
        approach is bent earlier and the vehicle has time to follow.
    max_speed : float
        Bound (m/s) on the carrot's catch-up and sliding speed.
    gain : float
        Catch-up rate (1/s) of the carrot towards the desired point.
    deadband : float
        Closing speeds (m/s) below this are left alone (MOCAP noise); the bending fades
        in between ``deadband`` and twice it.
    side : {"right", "left"}
    side_band : float
        Ratio of lateral to approach speed above which the side follows the geometry.
    release_time : float
        Time (s) after an encounter before its side is forgotten.
    """

    def __init__(self, min_distance: float = DEFAULT_MIN_DISTANCE, margin: float = DEFAULT_MARGIN,
                 *, influence: float = 0.25, horizon: float = 0.4, max_speed: float = 1.0,
                 gain: float = 4.0, deadband: float = 0.1,
                 side: str = "right", side_band: float = 0.25, release_time: float = 1.0):
        self.min_distance = _check_pos(min_distance, "min_distance", "m")
        self.margin = _check_pos(margin, "margin", "m", strict=False)
        self.influence = _check_pos(influence, "influence", "m")
        self.horizon = _check_pos(horizon, "horizon", "s", strict=False)
        self.max_speed = _check_pos(max_speed, "max_speed", "m/s")
        self.gain = _check_pos(gain, "gain", "1/s")
        self.deadband = _check_pos(deadband, "deadband", "m/s")
        if side not in ("right", "left"):
            raise ValueError(f"side must be 'right' or 'left', got {side!r}")
        self.side = side
        self.side_band = _check_pos(side_band, "side_band", "", strict=False)
        self.release_time = _check_pos(release_time, "release_time", "s", strict=False)
        self.reset()

    @property
    def radius(self) -> float:
        """The keep-out radius ``R = min_distance + margin`` (m)."""
        return self.min_distance + self.margin

    def reset(self) -> None:
        """Forget the carrot, the encounters and the velocity estimates."""
        self._c: list[float] | None = None
        self._t: float | None = None
        self._sides: dict = {}
        self._far_since: dict = {}
        self._trk: dict = {}          # key -> (t, position estimate, velocity estimate)
        self.active = False
        self.bending = 0.0

    def apply(self, t: float, sp: Setpoint, own_pos: Sequence[float] | None = None,
              others: Sequence[Sequence[float]] | Sequence[float] = (),
              others_vel: Sequence[Sequence[float]] | None = None) -> Setpoint:
        """The filtered setpoint at time ``t`` (s).

        Parameters
        ----------
        sp : Setpoint
            The desired setpoint.
        own_pos : (3,) floats, optional
            The vehicle's position (m); the carrot starts there on the first call.
        others : (3,) or (k, 3) floats, or mapping key -> (3,)
            Positions (m) of the other bodies (non-finite rows are ignored). With a
            mapping (e.g. by rigid-body id) each body keeps its encounter side and
            velocity estimate even when others come and go.
        others_vel : (k, 3) floats, or mapping key -> (3,), optional
            Their velocities (m/s); default (and for keys a mapping leaves out)
            estimated from successive positions with an alpha-beta tracker.
        """
        keys, qs = _keyed_rows(others, "others")
        vqs = self._velocities(t, keys, qs, others_vel)
        if self._sides:
            for key in list(self._sides):
                if key not in keys:
                    self._release_side(key, t)
        R = self.min_distance + self.margin          # self.radius
        d = sp.pos
        vd = sp.vel
        c, dt = self._carrot(t, d, own_pos, keys, qs, R)
        # Catch-up velocity towards the desired point.
        g = [d[0] - c[0], d[1] - c[1], d[2] - c[2]]
        gain = self.gain
        corr = [gain * g[0], gain * g[1], gain * g[2]]
        n = math.sqrt(corr[0] * corr[0] + corr[1] * corr[1] + corr[2] * corr[2])
        if n > self.max_speed:
            corr = [x * self.max_speed / n for x in corr]
        u = [vd[0] + corr[0], vd[1] + corr[1], vd[2] + corr[2]]
        bent = False
        keep = 1.0
        order = sorted(range(len(qs)), key=lambda j: _dist(c, qs[j])) if len(qs) > 1 else \
            range(len(qs))
        far = R + max(self.influence, self.horizon * self.max_speed * 2.0)
        for j in order:
            bend = self._go_round(t, keys[j], qs[j], vqs[j], c, d, u, R, far)
            if bend is not None:
                u, f = bend
                bent = True
                keep = min(keep, 1.0 - f)
        return self._advance(sp, c, u, g, dt, keys, qs, R, bent, keep)

    def _release_side(self, key, t: float) -> None:
        """Forget the encounter side of ``key`` once it has been away ``release_time``."""
        since = self._far_since.setdefault(key, t)
        if t - since >= self.release_time:
            del self._sides[key]
            del self._far_since[key]

    def _carrot(self, t: float, d, own_pos, keys: list, qs: list[Vec3], R: float):
        """``(carrot, dt)``: the carrot pushed out of every body, and the time since the
        last call (0 when the carrot (re)starts: at ``own_pos`` near bodies, else at the
        desired point ``d``; after a gap of more than 0.5 s or a step back in time)."""
        dt = 0.0 if self._t is None else t - self._t
        if self._c is None or not (0.0 <= dt <= 0.5):
            start = _finite_pos(own_pos) if own_pos is not None else None
            self._c = list(start if start is not None and qs else d)
            dt = 0.0
        self._t = t
        return self._push(self._c, keys, qs, R), dt

    def _go_round(self, t: float, key, q, vq, c: list[float], d, u: list[float], R: float,
                  far: float):
        """``(u, f)``: the carrot's velocity ``u`` bent around the body ``key`` at ``q``
        (velocity ``vq``), with ``f`` the fraction of the approach removed; None when
        the body is too far or not approached."""
        r = [c[0] - q[0], c[1] - q[1], c[2] - q[2]]
        rho = math.sqrt(r[0] * r[0] + r[1] * r[1] + r[2] * r[2])
        if rho >= far:
            if key in self._sides:
                self._release_side(key, t)
            return None
        self._far_since.pop(key, None)
        e_in = [-r[0] / rho, -r[1] / rho, -r[2] / rho]    # unit, towards the other
        vrel = [u[0] - vq[0], u[1] - vq[1], u[2] - vq[2]]
        # closing speed (m/s); sum()'s order, from 0.0
        appr = 0.0 + vrel[0] * e_in[0] + vrel[1] * e_in[1] + vrel[2] * e_in[2]
        if appr <= 1e-9:
            return None
        shell = max(self.influence, self.horizon * appr)
        if rho >= R + shell:
            return None
        k = min(max((rho - R) / shell, 0.0), 1.0)
        # Fraction of the approach to remove: 0 at the shell's edge, 1 on the
        # sphere; faded in over closing speeds of [db, 2 db] so MOCAP noise on a
        # body at the edge of the shell does not disturb the setpoint.
        f = (1.0 - k) * min(max((appr - self.deadband) / self.deadband, 0.0), 1.0)
        if f <= 0.0:
            return None
        vt = [vrel[i] - appr * e_in[i] for i in range(3)]
        nt = self._slide_direction(key, e_in, vt, appr)
        # Going round (the removed approach speed turned into sliding) only when
        # the desired point lies beyond the body; a desired point between the
        # carrot and the body is only approached (the carrot settles on the
        # sphere's point nearest to it, without sliding past it).
        proj = sum((d[i] - c[i]) * e_in[i] for i in range(3))
        b = f * min(max(2.0 * proj / rho - 1.0, 0.0), 1.0)
        tdir = [vt[i] + b * appr * nt[i] for i in range(3)]
        tn = math.sqrt(sum(x * x for x in tdir))
        vt_mag = math.sqrt(sum(x * x for x in vt))
        speed2 = sum(x * x for x in vrel)
        a_new = (1.0 - f) * appr
        t_mag = vt_mag + b * (math.sqrt(max(speed2 - a_new * a_new, 0.0)) - vt_mag)
        if tn < 1e-12:
            tdir, tn = nt, math.sqrt(sum(x * x for x in nt)) or 1.0
        vnew = [a_new * e_in[i] + t_mag * tdir[i] / tn for i in range(3)]
        return [vq[i] + vnew[i] for i in range(3)], f

    def _slide_direction(self, key, e_in: list[float], vt: list[float],
                         appr: float) -> list[float]:
        """The direction to slide round body ``key``: its latched side (latched here on
        the first encounter), made perpendicular to the line of sight ``e_in``."""
        # The side vector: horizontal, to the right of the line of sight.
        h = math.hypot(e_in[0], e_in[1])
        if h > 1e-6:
            right = [-e_in[1] / h, e_in[0] / h, 0.0]
        else:
            right = [0.0, 1.0, 0.0]
        if key not in self._sides:
            # Latch the side as a world-frame horizontal direction, so the slide
            # keeps going round the same way even from the far side of the body.
            lat = sum(vt[i] * right[i] for i in range(3))
            if abs(lat) > self.side_band * appr:
                sgn = 1.0 if lat > 0 else -1.0
            else:
                sgn = 1.0 if self.side == "right" else -1.0
            self._sides[key] = [sgn * right[0], sgn * right[1], 0.0]
        nt = list(self._sides[key])
        ne = sum(nt[i] * e_in[i] for i in range(3))
        return [nt[i] - ne * e_in[i] for i in range(3)]

    def _advance(self, sp: Setpoint, c: list[float], u: list[float], g: list[float],
                 dt: float, keys: list, qs: list[Vec3], R: float, bent: bool,
                 keep: float) -> Setpoint:
        """Move the carrot by ``u`` (capped) for ``dt`` and return the setpoint: ``sp``
        itself once the carrot is back on a free desired point, else the carrot."""
        d = sp.pos
        vd = sp.vel
        # (sums of squares: ``sum`` adds them to 0.0, which changes nothing)
        vmax = max(self.max_speed, math.sqrt(vd[0] * vd[0] + vd[1] * vd[1] + vd[2] * vd[2]))
        un = math.sqrt(u[0] * u[0] + u[1] * u[1] + u[2] * u[2])
        if un > vmax:
            u = [x * vmax / un for x in u]
        self.bending = 1.0 - keep
        if not bent and all(_dist(d, q) >= R for q in qs) and \
                math.sqrt(g[0] * g[0] + g[1] * g[1] + g[2] * g[2]) <= max(vmax * dt, 1e-6) + 1e-9:
            self._c = list(d)
            self.active = False
            # sp.replace(avoiding=False); a frozen setpoint that already says so is that copy
            return sp if sp.avoiding is False and type(sp) is Setpoint else \
                sp.replace(avoiding=False)
        c = [c[i] + u[i] * dt for i in range(3)]
        c = self._push(c, keys, qs, R)
        self._c = c
        self.active = True
        return sp.replace(pos=(c[0], c[1], c[2]), vel=(u[0], u[1], u[2]),
                          acc=tuple(a * keep for a in sp.acc), avoiding=True)

    def _push(self, c: Sequence[float], keys: list, qs: list[Vec3], R: float) -> list[float]:
        if len(qs) == 1:
            # one body: the loop below, in the common case that nothing moves
            q = qs[0]
            r0, r1, r2 = c[0] - q[0], c[1] - q[1], c[2] - q[2]
            if not math.sqrt(r0 * r0 + r1 * r1 + r2 * r2) < R:
                return list(c)
        c = list(c)
        for _ in range(4):
            moved = False
            for j, q in enumerate(qs):
                r = [c[0] - q[0], c[1] - q[1], c[2] - q[2]]
                rho = math.sqrt(r[0] * r[0] + r[1] * r[1] + r[2] * r[2])
                if rho < R:
                    if rho < 1e-9:
                        sgn = 1.0 if self.side == "right" else -1.0
                        r, rho = list(self._sides.get(keys[j], [0.0, sgn, 0.0])), 1.0
                    k = R * (1.0 + 1e-12) / rho
                    c = [q[i] + r[i] * k for i in range(3)]
                    moved = True
            if not moved:
                break
        return c

    def _velocities(self, t: float, keys: list, qs: list[Vec3], given) -> list[list[float]]:
        out = _track_all(self._trk, t, keys, qs)
        if given is None:
            return out
        gkeys, vs = _keyed_rows(given, "others_vel")
        if isinstance(given, Mapping):
            lut = dict(zip(gkeys, vs))
            return [list(lut[k]) if k in lut else v for k, v in zip(keys, out)]
        if len(vs) != len(qs):
            raise ValueError(f"others_vel must have {len(qs)} rows, got {len(vs)}")
        return [list(v) for v in vs]


class BarrierFilter:
    """A control-barrier-function (CBF) safety filter with authority over the vehicle.

    :class:`SeparationFilter` only shapes where the setpoint goes; with the position
    loop's stiffness of ~4 m/s^2 per m (2.84 N/m on 0.709 kg) a push of a gust moves the
    vehicle half a metre whatever the setpoint's approach. This filter acts on the
    *measured* state of every pair: own position ``p`` and velocity ``v`` (an
    alpha-beta tracker on the MOCAP positions), the other's ``q`` and ``w``, with

        h = |p - q|^2 - R^2,   dh/dt = 2 (p - q).(v - w).

    It enforces the second-order barrier (the position loop is a double integrator):
    ``psi = dh/dt + alpha h >= 0`` and ``dpsi/dt + alpha psi >= 0``, i.e. along the
    unit vector ``n`` from the other to this vehicle the relative acceleration must be
    at least

        a_min = -(|v - w|^2 + alpha dh/dt + alpha^2 h / 2) / |p - q|

    (the other's acceleration taken as zero). The acceleration the position loop will
    command from the unmodified setpoint is modelled as
    ``a_nom = kp n.(s - p) + kd n.(v_s - v) + n.a_s``; the filter takes ``share`` of
    the deficit ``a_min - a_nom`` and realizes it by moving the setpoint position
    ``(share (a_min - a_nom) / kp)`` along ``n``: the restoring force the loop needs.
    The velocity feed-forward's component along ``n`` is raised, by ``share`` of the
    shortfall, to the first-order barrier's ``n.w - alpha h / (2 |p - q|)``, so the
    feed-forward never asks to close faster than the barrier allows.

    Both stations of a pair run it: a follower with ``share = 1``; the leader gives way
    with a smaller share and its shift bounded by ``max_shift``. The shift rises at
    once (safety) and falls back at most at ``release`` m/s with no velocity
    feed-forward of its own, so the vehicle returns as a damped step, not a swing.

    Far from every body (``a_nom`` above ``a_min``, the usual case: at 1 m and at rest
    ``a_min`` is about -5.5 m/s^2 with the defaults) the setpoint passes unchanged.

    Parameters
    ----------
    radius : float
        The barrier's radius ``R`` (m).
    alpha : float
        Barrier rate (1/s), both orders.
    share : float
        Fraction (0, 1] of the acceleration deficit this vehicle takes.
    max_shift : float
        Bound on the setpoint's displacement (m).
    kp, kd : float
        The position loop's quasi-static stiffness (m/s^2 per m) and damping
        (m/s^2 per m/s).
    release : float
        Speed (m/s) at which a shift no longer needed is taken back.
    """

    def __init__(self, radius: float = DEFAULT_MIN_DISTANCE + DEFAULT_MARGIN, *,
                 alpha: float = 5.0, share: float = 1.0, max_shift: float = 1.0,
                 kp: float = 4.0, kd: float = 3.35, release: float = 0.5):
        self.radius = _check_pos(radius, "radius", "m")
        self.alpha = _check_pos(alpha, "alpha", "1/s")
        self.share = _check_pos(share, "share", "")
        if self.share > 1.0:
            raise ValueError(f"share must be in (0, 1], got {share!r}")
        self.max_shift = _check_pos(max_shift, "max_shift", "m", strict=False)
        self.kp = _check_pos(kp, "kp", "1/s^2")
        self.kd = _check_pos(kd, "kd", "1/s", strict=False)
        self.release = _check_pos(release, "release", "m/s")
        self.reset()

    def reset(self) -> None:
        """Forget the shift and the velocity estimates."""
        self._trk: dict = {}
        self._t: float | None = None
        self.shift = [0.0, 0.0, 0.0]
        self.active = False

    def apply(self, t: float, sp: Setpoint, own_pos: Sequence[float] | None,
              others=()) -> Setpoint:
        """The setpoint at ``t`` (s) moved out of the barrier of every other body.

        ``others``: (3,), (k, 3) floats or a mapping key -> (3,), as for
        :meth:`SeparationFilter.apply`. Without a finite ``own_pos`` the shift is
        released as if nothing were near."""
        keys, qs = _keyed_rows(others, "others")
        p = _finite_pos(own_pos) if own_pos is not None else None
        dt = 0.0 if self._t is None else min(max(t - self._t, 0.0), 0.1)
        self._t = t
        if p is None:
            return self._release(sp, [0.0, 0.0, 0.0], dt, [0.0, 0.0, 0.0])
        vs = _track_all(self._trk, t, ["own", *keys], [p, *qs])
        v = vs[0]
        dv = [0.0, 0.0, 0.0]
        rows = []
        R2 = self.radius * self.radius
        a = self.alpha
        for q, w in zip(qs, vs[1:]):
            r = [p[0] - q[0], p[1] - q[1], p[2] - q[2]]
            rho = math.sqrt(r[0] * r[0] + r[1] * r[1] + r[2] * r[2])
            if rho < 1e-6:
                continue
            n = [x / rho for x in r]
            vrel = [v[i] - w[i] for i in range(3)]
            h = rho * rho - R2
            hdot = 2.0 * (r[0] * vrel[0] + r[1] * vrel[1] + r[2] * vrel[2])
            a_min = -(sum(x * x for x in vrel) + a * hdot + 0.5 * a * a * h) / rho
            # The velocity feed-forward along n, at least the first-order barrier's.
            vs_n = sum((sp.vel[i] + dv[i]) * n[i] for i in range(3))
            v_req = sum(w[i] * n[i] for i in range(3)) - 0.5 * a * h / rho
            if vs_n < v_req:
                k = self.share * (v_req - vs_n)
                dv = [dv[i] + k * n[i] for i in range(3)]
            rows.append((n, a_min))
        return self._release(sp, self._project(sp, p, v, dv, rows), dt, dv)

    def _project(self, sp: Setpoint, p: Vec3, v, dv: list[float], rows: list) -> list[float]:
        """The shift of the setpoint that meets every barrier ``(n, a_min)``: cyclic
        projections onto their half-spaces (exact for one, and for orthogonal ones),
        times ``share``."""
        want = [0.0, 0.0, 0.0]
        for _ in range(3 if len(rows) > 1 else 1):
            moved = False
            for n, a_min in rows:
                s_n = sum((sp.pos[i] + want[i] - p[i]) * n[i] for i in range(3))
                vs_n = sum((sp.vel[i] + dv[i] - v[i]) * n[i] for i in range(3))
                a_nom = self.kp * s_n + self.kd * vs_n + sum(sp.acc[i] * n[i] for i in range(3))
                if a_min > a_nom + 1e-9:
                    k = (a_min - a_nom) / self.kp
                    want = [want[i] + k * n[i] for i in range(3)]
                    moved = True
            if not moved:
                break
        return [x * self.share for x in want]

    def _release(self, sp: Setpoint, want: list[float], dt: float,
                 dv: list[float]) -> Setpoint:
        """Bound the shift, take it back at ``release`` m/s, and apply it to ``sp``."""
        m = math.sqrt(sum(x * x for x in want))
        if m > self.max_shift:
            want = [x * self.max_shift / m for x in want]
            m = self.max_shift
        cur = self.shift
        if m < math.sqrt(sum(x * x for x in cur)):
            g = [want[i] - cur[i] for i in range(3)]
            gn = math.sqrt(sum(x * x for x in g))
            step = self.release * dt
            if gn > step:
                want = [cur[i] + g[i] * step / gn for i in range(3)]
        self.shift = want
        if not any(want) and not any(dv):
            self.active = False
            return sp
        self.active = True
        pos = tuple(sp.pos[i] + want[i] for i in range(3))
        vel = tuple(sp.vel[i] + dv[i] for i in range(3))
        return sp.replace(pos=pos, vel=vel, avoiding=True)


def _track(trk: dict, t: float, key, q: Sequence[float]) -> list[float]:
    """One alpha-beta tracker step for body ``key`` at ``q`` (m), time ``t`` (s), in
    ``trk``: smooths the MOCAP noise with little lag. Returns the velocity (m/s)."""
    old = trk.get(key)
    if old is None or not (0.0 < t - old[0] <= 0.5):
        qh, vh = list(q), [0.0, 0.0, 0.0]
    else:
        dt = t - old[0]
        (q0, q1, q2), (v0, v1, v2) = old[1], old[2]
        r0 = q[0] - (q0 + v0 * dt)
        r1 = q[1] - (q1 + v1 * dt)
        r2 = q[2] - (q2 + v2 * dt)
        qh = [q0 + (v0 * dt + 0.7 * r0), q1 + (v1 * dt + 0.7 * r1),
              q2 + (v2 * dt + 0.7 * r2)]
        vh = [v0 + 0.38 * r0 / dt, v1 + 0.38 * r1 / dt, v2 + 0.38 * r2 / dt]
    trk[key] = (t, qh, vh)
    return vh


def _track_all(trk: dict, t: float, keys: list, qs: list) -> list[list[float]]:
    """:func:`_track` for every body; bodies not seen this call are forgotten."""
    old = dict(trk)
    trk.clear()
    out = []
    for key, q in zip(keys, qs):
        if key in old:
            trk[key] = old[key]
        out.append(_track(trk, t, key, q))
    return out


def _keyed_rows(x, name: str) -> tuple[list, list[Vec3]]:
    if type(x) is dict:
        # As the Mapping branch below; a 3-tuple of floats is its own _finite_pos.
        keys, rows = [], []
        for k, v in x.items():
            if type(v) is tuple and len(v) == 3:
                a, b, c = v
                if type(a) is float and type(b) is float and type(c) is float:
                    if math.isfinite(a) and math.isfinite(b) and math.isfinite(c):
                        keys.append(k)
                        rows.append(v)
                    continue
            p = _finite_pos(v)
            if p is not None:
                keys.append(k)
                rows.append(p)
        return keys, rows
    if isinstance(x, Mapping):
        keys, rows = [], []
        for k, v in x.items():
            p = _finite_pos(v)
            if p is not None:
                keys.append(k)
                rows.append(p)
        return keys, rows
    if x is None:
        return [], []
    a = np.asarray(x, dtype=float)
    if a.size == 0:
        return [], []
    if a.ndim == 1:
        a = a.reshape(1, -1)
    if a.ndim != 2 or a.shape[1] != 3:
        raise ValueError(f"{name} must be (3,), (k, 3) or a mapping, got shape {a.shape}")
    keys, rows = [], []
    for i, r in enumerate(a.tolist()):
        if all(math.isfinite(v) for v in r):
            keys.append(i)
            rows.append(tuple(r))
    return keys, rows


def _dist(a: Sequence[float], b: Sequence[float]) -> float:
    return math.sqrt((a[0] - b[0]) ** 2 + (a[1] - b[1]) ** 2 + (a[2] - b[2]) ** 2)


# --------------------------------------------------------------------------- geofence


class Geofence:
    """Clamp setpoints into a box and count breaches.

    A clamped setpoint keeps the in-box part of its feed-forward: on each clamped
    axis the velocity and acceleration components that point out of the box are
    zeroed. ``fenced`` is set on it.

    Parameters
    ----------
    box : Box
        The fence (NED m); default :data:`mavform.station.plans.DEFAULT_GEOFENCE`.
    """

    def __init__(self, box: Box = DEFAULT_GEOFENCE):
        if not isinstance(box, Box):
            raise ValueError(f"box must be a Box, got {type(box).__name__}")
        self.box = box
        self.breaches = 0
        self.last_breach: str | None = None

    def contains(self, pos: Sequence[float], margin: float = 0.0) -> bool:
        return self.box.contains(pos, margin)

    def breach(self, pos: Sequence[float]) -> str | None:
        """Text naming the faces ``pos`` is outside of, or None inside."""
        v = self.box.violations(pos)
        return ", ".join(v) if v else None

    def apply(self, sp: Setpoint) -> Setpoint:
        """``sp`` clamped into the box (unchanged if inside)."""
        lo, hi = self.box.lo, self.box.hi
        p = sp.pos
        if lo[0] <= p[0] <= hi[0] and lo[1] <= p[1] <= hi[1] and lo[2] <= p[2] <= hi[2]:
            return sp
        p = list(p)
        v = list(sp.vel)
        a = list(sp.acc)
        hit = False
        for i in range(3):
            if p[i] < lo[i]:
                p[i] = lo[i]
                v[i] = max(v[i], 0.0)
                a[i] = max(a[i], 0.0)
                hit = True
            elif p[i] > hi[i]:
                p[i] = hi[i]
                v[i] = min(v[i], 0.0)
                a[i] = min(a[i], 0.0)
                hit = True
        if not hit:
            return sp
        self.breaches += 1
        self.last_breach = self.breach(sp.pos)
        return sp.replace(pos=tuple(p), vel=tuple(v), acc=tuple(a), fenced=True)


# --------------------------------------------------------------------------- preflight


def _path_problems(label: str, t: np.ndarray, P: np.ndarray, box: Box, what: str,
                   margin: float) -> list[str]:
    lo = np.asarray(box.lo) + margin
    hi = np.asarray(box.hi) - margin
    out_lo = P < lo
    out_hi = P > hi
    bad = np.any(out_lo | out_hi, axis=1)
    if not np.any(bad):
        return []
    k = int(np.argmax(bad))
    worst = []
    for i, a in enumerate("xyz"):
        if np.any(out_lo[:, i]):
            worst.append(f"{a} down to {P[:, i].min():.3f} < {lo[i]:.3f}")
        if np.any(out_hi[:, i]):
            worst.append(f"{a} up to {P[:, i].max():.3f} > {hi[i]:.3f}")
    frac = float(np.mean(bad))
    msg = (f"{label} leaves the {what} at t={t[k]:.2f} s at "
           f"({P[k, 0]:.3f}, {P[k, 1]:.3f}, {P[k, 2]:.3f}): {'; '.join(worst)} "
           f"({100 * frac:.0f} % of the flight outside)")
    return [msg]


def _norm_offsets(offsets, frame: str) -> list[tuple[str, Vec3, str]]:
    if offsets is None or (not isinstance(offsets, Mapping) and len(offsets) == 0):
        return []
    if isinstance(offsets, Mapping):
        out = []
        for name, o in offsets.items():
            if isinstance(o, tuple) and len(o) == 2 and isinstance(o[1], str):
                out.append((str(name), _vec3(o[0], f"offset of {name}"), o[1]))
            else:
                out.append((str(name), _vec3(o, f"offset of {name}"), frame))
        return out
    a = np.asarray(offsets, dtype=float)
    if a.ndim == 1:
        a = a.reshape(1, -1)
    if a.ndim != 2 or a.shape[1] != 3:
        raise ValueError(f"offsets must be (3,), (k, 3) or a mapping, got shape {a.shape}")
    return [(f"follower {i + 1}", _vec3(r, "offset"), frame) for i, r in enumerate(a.tolist())]


def trajectory_problems(traj, limits=None, model=None, dt: float = 0.01) -> list[str]:
    """What a vehicle cannot fly of trajectory ``traj``: one line per kind of problem,
    at its worst, naming the piece (the CSV row) and the time; empty if none.

    Checked every ``dt`` (s) and at every piece's ends, against ``limits``
    (:class:`~mavform.flight.shaping.ShapingLimits`, default the ground station's
    :data:`~mavform.flight.shaping.STATION_SHAPING`: its shaper would cut
    anything beyond them) and the airframe ``model``
    (:class:`~mavform.core.model.QuadParams`, default the paper's):

    * horizontal speed <= ``vel_xy`` (MPC_XY_VEL_MAX), climb <= ``vel_up``
      (MPC_Z_VEL_MAX_UP), descent <= ``vel_down`` (MPC_Z_VEL_MAX_DN);
    * horizontal acceleration <= ``acc_xy`` (MPC_ACC_HOR), and the tilt it needs,
      ``atan(|a_xy| / (g - a_z))``, <= ``tilt_max`` (MPC_TILTMAX_AIR); upward
      acceleration <= ``acc_up`` (MPC_ACC_UP_MAX), downward <= ``acc_down``
      (MPC_ACC_DOWN_MAX);
    * the thrust it needs, ``m |a - g e_z|`` (N, NED), within the motors' range
      ``4 kF sigma^2`` at the lowest and highest motor command.
    """
    from mavform.core.model import QuadParams

    lim = limits or STATION_SHAPING
    mdl = model or QuadParams()
    t = np.union1d(np.arange(0.0, traj.duration, dt), traj.breaks)
    _, v, a = traj.sample(t)
    g = mdl.g
    vxy = np.hypot(v[:, 0], v[:, 1])
    axy = np.hypot(a[:, 0], a[:, 1])
    tilt = np.arctan2(axy, g - a[:, 2])
    thrust = mdl.m * np.sqrt(axy ** 2 + (g - a[:, 2]) ** 2)
    t_lo = 4.0 * mdl.kF * mdl.sigma_min ** 2
    t_hi = mdl.max_thrust
    checks = (
        (vxy, lim.vel_xy, "horizontal speed", "m/s", "MPC_XY_VEL_MAX"),
        (-v[:, 2], lim.vel_up, "climb rate", "m/s", "MPC_Z_VEL_MAX_UP"),
        (v[:, 2], lim.vel_down, "descent rate", "m/s", "MPC_Z_VEL_MAX_DN"),
        (axy, lim.acc_xy, "horizontal acceleration", "m/s^2", "MPC_ACC_HOR"),
        (np.degrees(tilt), math.degrees(lim.tilt_max), "tilt for the horizontal acceleration",
         "deg", "MPC_TILTMAX_AIR"),
        (-a[:, 2], lim.acc_up, "upward acceleration", "m/s^2", "MPC_ACC_UP_MAX"),
        (a[:, 2], lim.acc_down, "downward acceleration", "m/s^2", "MPC_ACC_DOWN_MAX"),
        (thrust, t_hi, "thrust", "N", "the motors' maximum at full command"),
        (-thrust, -t_lo, "thrust (low)", "N", "the motors' minimum"),
    )
    out = []
    for val, top, what, unit, name in checks:
        over = val - top
        k = int(np.argmax(over))
        if over[k] > 1e-6 * max(abs(top), 1.0):
            x, y = (abs(val[k]), abs(top)) if what != "thrust (low)" else (-val[k], -top)
            rel = "<" if what == "thrust (low)" else ">"
            out.append(f"{traj.source}: {traj.where(t[k])}, t={t[k]:.2f} s into the trajectory: "
                       f"{what.replace(' (low)', '')} {x:.2f} {unit} {rel} {y:.2f} {unit} "
                       f"({name}); the vehicle cannot fly it (slow it down: timescale)")
    return out


def plan_problems(plan: Plan, limits=None, model=None) -> list[str]:
    """What the vehicle could not fly in ``plan``: its runs through waypoints flown
    through (a corner radius over half a segment, a heading that turns too fast: one
    line naming the file and the waypoint) and its trajectories against the limits
    (:func:`trajectory_problems`). Part of every preflight check."""
    trajs = [] if plan.trajectory is None else [plan.trajectory]
    if any(plan.passes(i) for i in range(len(plan.waypoints))):
        from mavform.station.trajectory import PointError

        try:
            trajs = WaypointPlanner(plan, limits=limits).runs + trajs
        except PointError as exc:
            return [exc.line(plan.source)]
    return [m for tr in trajs for m in trajectory_problems(tr, limits, model)]


def preflight_check(plan: Plan, offsets=((-1.0, 0.0, 0.0),), capture_volume: Box | None = None,
                    geofence: Box | None = None, *, start: Sequence[float] | None = None,
                    offset_frame: str = "world", min_distance: float = DEFAULT_MIN_DISTANCE,
                    margin: float = 0.0, dt: float = 0.02, limits=None,
                    model=None) -> list[str]:
    """Problems with flying ``plan`` with followers at ``offsets``; empty if none.

    Checks every waypoint against the geofence and capture volume, then the leader's
    shaped reference and each follower's offset path (the leader's reference plus the
    offset, rotated by the leader's yaw for ``offset_frame="heading"``), sampled every
    ``dt`` along the whole flight, against the capture volume and the geofence (both
    shrunk by ``margin``), and the distance between every pair of vehicles against
    ``min_distance``. A plan's trajectory is flown in that path, and checked against
    the vehicle's limits too (:func:`trajectory_problems` with ``limits`` and ``model``).

    Parameters
    ----------
    plan : Plan
    offsets : (3,), (k, 3) or mapping name -> (3,) or name -> ((3,), frame)
        Follower offsets from the leader (m); ``None`` or ``()`` for the leader only.
    capture_volume, geofence : Box, optional
        Default: the plan's, else the defaults of :mod:`mavform.station.plans`.
    start : (3,) floats, optional
        The leader's start (m), as for :class:`WaypointPlanner`.
    min_distance, margin : float
        m.
    dt : float
        Sampling step (s).

    Returns
    -------
    list of str
        One line per problem, naming the vehicle, when and where.
    """
    vol = capture_volume or plan.volume
    fence = geofence or plan.fence
    problems: list[str] = plan_problems(plan, limits, model)
    for i, wp in enumerate(plan.waypoints):
        for box, what in ((fence, "geofence"), (vol, "capture volume")):
            v = box.violations(wp.pos)
            if v:
                problems.append(f"{plan.source}: waypoint[{i}] {wp.pos} is outside the {what}: "
                                f"{', '.join(v)}")
    path = WaypointPlanner(plan, start=start).sample(dt)
    paths = [("leader", path.pos)]
    paths += [(f"{name} (offset {o}, {fr})", follower_slot(path.pos, o, fr, path.yaw))
              for name, o, fr in _norm_offsets(offsets, offset_frame)]
    problems += _paths_check(path.t, paths, vol, fence, min_distance, margin)
    return problems


def _paths_check(t: np.ndarray, paths: list[tuple[str, np.ndarray]], vol: Box, fence: Box,
                 min_distance: float, margin: float) -> list[str]:
    problems: list[str] = []
    for label, P in paths:
        problems += _path_problems(label, t, P, vol, "capture volume", margin)
        problems += _path_problems(label, t, P, fence, "geofence", margin)
    for a in range(len(paths)):
        for b in range(a + 1, len(paths)):
            dist = np.linalg.norm(paths[a][1] - paths[b][1], axis=1)
            k = int(np.argmin(dist))
            if dist[k] < min_distance:
                problems.append(
                    f"{paths[a][0]} and {paths[b][0]} come within {dist[k]:.3f} m "
                    f"(< {min_distance:.3f} m) at t={t[k]:.2f} s")
    return problems


#: Tracking lag (s) the fleet preflight gives a leader behind its reference, and each
#: follower behind the vehicle it follows (its filter and loop, ~0.06-0.1 s measured in
#: the demo's ideal world, plus up to one bus state period, 0.1 s, by which the clock of
#: keyframed slots, the leader's plan time in its bus state, can be late: at the
#: mission's start, and at the start and end of a hold).
LEADER_LAG = 0.1
FOLLOWER_LAG = 0.2


def preflight_fleet(fleet: Fleet, plan: Plan | None = None, dt: float = 0.02, limits=None,
                    model=None, lag: tuple[float, float] = (LEADER_LAG, FOLLOWER_LAG)
                    ) -> list[str]:
    """:func:`preflight_check` for a whole fleet: chains, heading offsets and every pair.

    Each leader flies its plan (``plan`` overrides every leader's) from its start; each
    follower's path is the path of the vehicle it follows plus its slot
    (:func:`follower_slot`: a fixed offset, or keyframed slots at the leader's plan time,
    the ``t`` of :meth:`WaypointPlanner.sample`; a chain's at its root's), sampled every ``dt`` over the whole flight. Every path is
    checked against the fleet's capture volume and geofence, and every pair of
    vehicles against the fleet's ``min_distance``, both on their references and with
    each vehicle's tracking lag (``lag``: a leader's behind its reference, and each
    follower's behind the vehicle it follows, s; the pair's worst of on-reference and
    lagging); start positions too; and each leader's trajectory against the vehicle's
    limits (:func:`trajectory_problems`).
    """
    vol, fence = fleet.volume, fleet.fence
    problems: list[str] = []
    samples: dict[str, PathSamples] = {}
    delay: dict[str, float] = {}
    for v in fleet.order():
        if v.is_leader:
            p = plan or fleet.plans.get(v.name)
            if p is None:
                problems.append(f"{fleet.source}: vehicle '{v.name}': leader has no plan")
                continue
            problems += plan_problems(p, limits, model)
            for i, wp in enumerate(p.waypoints):
                viol = fence.violations(wp.pos)
                if viol:
                    problems.append(f"{p.source}: waypoint[{i}] {wp.pos} is outside the "
                                    f"geofence: {', '.join(viol)}")
            samples[v.name] = WaypointPlanner(p, start=v.start).sample(dt)
            delay[v.name] = lag[0]
        else:
            up = samples.get(v.follows)  # type: ignore[arg-type]
            if up is None:
                continue
            off = v.slots if v.slots is not None else v.offset
            pos = follower_slot(up.pos, off, v.offset_frame, up.yaw, t=up.t)  # type: ignore[arg-type]
            samples[v.name] = up._replace(pos=pos)
            delay[v.name] = delay[v.follows] + lag[1]  # type: ignore[index]
    if not samples:
        return problems
    n = max(len(s.t) for s in samples.values())
    t = next(s.t for s in samples.values() if len(s.t) == n)
    paths, lagged = [], []
    for name, s in samples.items():
        P = s.pos
        if len(P) < n:
            P = np.vstack([P, np.repeat(P[-1:], n - len(P), axis=0)])
        paths.append((f"vehicle '{name}'", P))
        L = np.stack([np.interp(t - delay[name], t, P[:, i]) for i in range(3)], axis=1)
        lagged.append((f"vehicle '{name}'", L))
    problems += _paths_check(t, paths, vol, fence, fleet.min_distance, 0.0)
    if not problems:
        problems += _lag_check(t, paths, lagged, vol, fleet.min_distance)
    starts = [(v.name, v.start) for v in fleet.vehicles if v.start is not None]
    for name, s in starts:
        viol = fence.violations(s)
        if viol:
            problems.append(f"vehicle '{name}': start {s} is outside the geofence: {', '.join(viol)}")
    for i in range(len(starts)):
        for j in range(i + 1, len(starts)):
            dist = _dist(starts[i][1], starts[j][1])
            if dist < fleet.min_distance:
                problems.append(f"vehicles '{starts[i][0]}' and '{starts[j][0]}' start "
                                f"{dist:.3f} m apart (< {fleet.min_distance:.3f} m)")
    return problems


def _lag_check(t, paths, lagged, vol: Box, min_distance: float) -> list[str]:
    """Separation and capture volume with tracking lag: every vehicle lagging, and one
    of each pair lagging while the other is on its reference."""
    out = []
    for label, P in lagged:
        out += [m.replace(" leaves", " lagging its reference leaves")
                for m in _path_problems(label, t, P, vol, "capture volume", 0.0)]
    for a in range(len(paths)):
        for b in range(a + 1, len(paths)):
            worst = None
            for (pa, la), (pb, lb) in itertools.product(
                    ((paths[a][1], "on"), (lagged[a][1], "lagging")),
                    ((paths[b][1], "on"), (lagged[b][1], "lagging"))):
                d = np.linalg.norm(pa - pb, axis=1)
                k = int(np.argmin(d))
                if worst is None or d[k] < worst[0]:
                    worst = (d[k], k, la, lb)
            if worst[0] < min_distance:
                d, k, la, lb = worst
                out.append(f"{paths[a][0]} and {paths[b][0]} come within {d:.3f} m "
                           f"(< {min_distance:.3f} m) at t={t[k]:.2f} s with tracking lag "
                           f"({paths[a][0].split()[1]} {la} its reference, "
                           f"{paths[b][0].split()[1]} {lb})")
    return out
