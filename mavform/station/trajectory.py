"""Trajectories: piecewise polynomials of time, evaluated with their exact derivatives.

A :class:`Trajectory` is position (NED m) and yaw (rad) as piecewise polynomials of
time (s): piece ``i`` lasts ``durations[i]`` and its coefficients ``coeffs[i]`` (4, K)
are in ascending powers of the time since the piece's start, for x, y, z and yaw.
It is the one representation of every continuous reference in mavform: Crazyswarm's
CSV files (:func:`parse_csv`, :func:`csv_text`), the parametric shapes of a plan
(:func:`shape_trajectory`: circle, figure-8, helix), minimum-snap trajectories
through waypoints (:func:`minsnap_trajectory`) and a plan's runs through waypoints
flown through (:func:`flythrough_trajectory`: blended corners, Ruckig's jerk-limited
speed profile). The leader's planner
(:class:`mavform.station.planning.WaypointPlanner`) and the preflight check evaluate it
through :meth:`Trajectory.at` / :meth:`Trajectory.sample` (one scipy
:class:`~scipy.interpolate.PPoly` and its derivatives), so the feed-forward velocity
and acceleration are the exact derivatives of the position; the CSV writer writes its
coefficients.

Functional core: no clock and no files; time is an argument, :func:`parse_csv` takes
a file's text and :func:`csv_text` returns one (the plan loader and ``mavform plan``
read and write the files).

**Crazyswarm's frame.** Crazyswarm's trajectories are in its world frame: x forward,
y left, z up (yaw counter-clockwise seen from above, from x towards y). mavform flies
NED as :mod:`mavform.core.frames` defines it: x north/forward, y east/right, z down
(yaw clockwise seen from above, from x towards y). The conversion is the "z-up" world
matrix of :data:`mavform.mocap.sources.AXES`, ``C = diag(1, -1, -1)`` (a half turn
about x: ``N = x, E = -y, D = -z``), applied to every position coefficient, and
``yaw_NED = -yaw_zup`` (the half turn about x reverses the sense of turning about
the vertical). ``C`` is its own inverse, so :func:`csv_text` applies the same conversion
back. A trajectory read from a file is then placed at ``origin`` (NED m): its (0, 0, 0)
goes there.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.interpolate import BPoly, PPoly

#: Crazyswarm's CSV columns: the piece's duration, then 8 coefficients per axis.
DEGREE = 7
AXES4 = ("x", "y", "z", "yaw")
CSV_COLUMNS = ("Duration",) + tuple(f"{a}^{k}" for a in AXES4 for k in range(DEGREE + 1))
#: Largest position jump (m) allowed between the end of a piece and the next one's start.
MAX_JUMP = 0.01


def _zup_matrix() -> np.ndarray:
    from mavform.mocap.sources import AXES

    return np.asarray(AXES["z-up"], dtype=float)


@dataclass(frozen=True)
class TrajectoryPoint:
    """The trajectory at one instant: ``pos``, ``vel``, ``acc`` (3,) NED (m, m/s, m/s^2),
    ``yaw`` (rad, unwrapped) and ``yaw_rate`` (rad/s)."""

    pos: tuple
    vel: tuple
    acc: tuple
    yaw: float
    yaw_rate: float


class Trajectory:
    """A piecewise-polynomial trajectory in NED.

    Parameters
    ----------
    durations : (m,) floats
        Duration of each piece (s), > 0.
    coeffs : (m, 4, K) floats
        Coefficients of x, y, z (m) and yaw (rad) of each piece, ascending powers of
        the time since the piece's start (s); K <= 8 (Crazyswarm's 7th order).
    source : str
        Where it came from, for messages (a file name, ``shape circle``).
    rows : (m,) ints, optional
        The CSV row (1-based, the header not counted) each piece came from; default
        1..m. A repeated trajectory's pieces keep their rows.
    """

    def __init__(self, durations: Sequence[float], coeffs, source: str = "<trajectory>",
                 rows: Sequence[int] | None = None):
        d = np.asarray(durations, dtype=float).reshape(-1)
        c = np.asarray(coeffs, dtype=float)
        if c.ndim != 3 or c.shape[0] != len(d) or c.shape[1] != 4 or not 1 <= c.shape[2] <= 8:
            raise ValueError(f"{source}: coefficients must be (pieces, 4, <=8), got {c.shape}")
        if len(d) == 0:
            raise ValueError(f"{source}: a trajectory needs at least one piece")
        if not (np.all(np.isfinite(d)) and np.all(d > 0)):
            raise ValueError(f"{source}: piece durations must be finite and > 0 s")
        if not np.all(np.isfinite(c)):
            raise ValueError(f"{source}: coefficients must be finite")
        if c.shape[2] < DEGREE + 1:
            c = np.concatenate([c, np.zeros((len(d), 4, DEGREE + 1 - c.shape[2]))], axis=2)
        self.durations = d
        self.coeffs = c
        self.source = source
        self.rows = np.arange(1, len(d) + 1) if rows is None else np.asarray(rows, dtype=int)
        #: What a piece is called in messages: ``row`` (of a CSV file) or ``piece``.
        self.unit = "row"
        #: The yaw is relative to the heading the vehicle has when its plan starts
        #: (a shape's ``yaw = "current"``); the planner adds that heading.
        self.relative_yaw = False
        self.breaks = np.concatenate([[0.0], np.cumsum(d)])
        self.duration = float(self.breaks[-1])
        # PPoly: c[k, i, axis] multiplies (t - breaks[i]) ** (K - 1 - k).
        self._pp = PPoly(np.transpose(c[:, :, ::-1], (2, 0, 1)), self.breaks, extrapolate=True)
        self._dpp = self._pp.derivative(1)
        self._ddpp = self._pp.derivative(2)

    # ------------------------------------------------------------------ evaluation

    def _clip(self, t):
        return np.clip(t, 0.0, self.duration)

    def at(self, t: float) -> TrajectoryPoint:
        """The trajectory at ``t`` (s since its start; held at its ends outside
        ``[0, duration]``: position and yaw of the end, velocity and acceleration 0)."""
        tc = min(max(float(t), 0.0), self.duration)
        p = self._pp(tc)
        if t < 0.0 or t > self.duration:
            v = a = np.zeros(4)
        else:
            v, a = self._dpp(tc), self._ddpp(tc)
        return TrajectoryPoint((float(p[0]), float(p[1]), float(p[2])),
                               (float(v[0]), float(v[1]), float(v[2])),
                               (float(a[0]), float(a[1]), float(a[2])), float(p[3]), float(v[3]))

    def sample(self, t) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Position-and-yaw, their first and second derivatives at times ``t`` (n,) s
        within ``[0, duration]``: three (n, 4) arrays (x, y, z, yaw)."""
        tc = self._clip(np.asarray(t, dtype=float))
        return self._pp(tc), self._dpp(tc), self._ddpp(tc)

    def piece_at(self, t: float) -> int:
        """Index of the piece flown at ``t`` (s)."""
        return int(np.clip(np.searchsorted(self.breaks, t, side="right") - 1, 0,
                           len(self.durations) - 1))

    def where(self, t: float) -> str:
        """``row R`` (or ``piece R``) of the piece at ``t`` (s), for messages."""
        return f"{self.unit} {int(self.rows[self.piece_at(t)])}"

    @property
    def start(self) -> TrajectoryPoint:
        return self.at(0.0)

    @property
    def end(self) -> TrajectoryPoint:
        return self.at(self.duration)

    # ------------------------------------------------------------------ transforms

    def transformed(self, origin: Sequence[float] = (0.0, 0.0, 0.0), timescale: float = 1.0,
                    repeat: int = 1) -> Trajectory:
        """This trajectory moved by ``origin`` (NED m), ``timescale`` times slower (> 0),
        flown ``repeat`` times in a row (>= 1; each lap must end where the next starts
        within :data:`MAX_JUMP`)."""
        if not (math.isfinite(timescale) and timescale > 0):
            raise ValueError(f"{self.source}: timescale must be > 0, got {timescale!r}")
        if isinstance(repeat, bool) or int(repeat) != repeat or repeat < 1:
            raise ValueError(f"{self.source}: repeat must be an integer >= 1, got {repeat!r}")
        repeat = int(repeat)
        c = self.coeffs.copy()
        c[:, :3, 0] += np.asarray(origin, dtype=float)
        c = c / timescale ** np.arange(DEGREE + 1)
        d = self.durations * timescale
        if repeat > 1:
            jump = float(np.linalg.norm(np.asarray(self.end.pos) - np.asarray(self.start.pos)))
            if jump > MAX_JUMP:
                raise ValueError(
                    f"{self.source}: repeat = {repeat}: the trajectory ends {jump * 100:.1f} cm "
                    f"from where it starts (> {MAX_JUMP * 100:g} cm), so laps do not join")
        out = Trajectory(np.tile(d, repeat), np.tile(c, (repeat, 1, 1)), self.source,
                         rows=np.tile(self.rows, repeat))
        out.unit, out.relative_yaw = self.unit, self.relative_yaw
        return out

    def jumps(self) -> np.ndarray:
        """Position jump (m) from the end of each piece to the start of the next, (m-1,)."""
        ends = np.einsum("iak,ik->ia", self.coeffs[:-1, :3, :],
                         self.durations[:-1, None] ** np.arange(DEGREE + 1))
        return np.linalg.norm(self.coeffs[1:, :3, 0] - ends, axis=1)


# ------------------------------------------------------------------ Crazyswarm CSV


def parse_csv(text: str, source: str = "<csv>") -> Trajectory:
    """A trajectory from the text of a Crazyswarm piecewise-polynomial CSV file.

    ``Duration,x^0,...,x^7,y^0,...,y^7,z^0,...,z^7,yaw^0,...,yaw^7`` (the header line is
    optional), one row per piece, coefficients in ascending powers of the time since the
    piece's start, Crazyswarm's z-up frame (converted to NED: module doc). Rows are
    numbered from 1 after the header.

    Raises
    ------
    ValueError
        One line naming the file, the row and the column: a wrong number of columns, a
        field that is not a finite number, a duration <= 0, or a position jump of more
        than 1 cm between consecutive pieces.
    """
    lines = [(n, ln.strip()) for n, ln in enumerate(text.splitlines(), start=1)]
    lines = [(n, ln) for n, ln in lines if ln and not ln.startswith("#")]
    if not lines:
        raise ValueError(f"{source}: no trajectory pieces (an empty file)")
    ncol = len(CSV_COLUMNS)
    first = [f.strip() for f in lines[0][1].split(",")]
    if first and first[0].lower() == "duration":
        if len(first) != ncol:
            raise ValueError(f"{source}: header: {len(first)} columns, expected {ncol} "
                             f"(Duration, x^0..x^7, y^0..y^7, z^0..z^7, yaw^0..yaw^7)")
        lines = lines[1:]
    if not lines:
        raise ValueError(f"{source}: no trajectory pieces after the header")
    rows = np.empty((len(lines), ncol))
    for r, (_, ln) in enumerate(lines, start=1):
        fields = [f.strip() for f in ln.split(",")]
        if len(fields) != ncol:
            col = (f"column {ncol + 1} ({fields[ncol]!r})" if len(fields) > ncol
                   else f"column {len(fields) + 1} ({CSV_COLUMNS[len(fields)]})")
            raise ValueError(f"{source}: row {r}, {col}: {len(fields)} columns, expected {ncol} "
                             f"(Duration, x^0..x^7, y^0..y^7, z^0..z^7, yaw^0..yaw^7)")
        for c, f in enumerate(fields):
            try:
                x = float(f)
            except ValueError:
                x = math.nan
            if not math.isfinite(x):
                raise ValueError(f"{source}: row {r}, column {c + 1} ({CSV_COLUMNS[c]}): "
                                 f"not a finite number: {f!r}")
            rows[r - 1, c] = x
        if rows[r - 1, 0] <= 0:
            raise ValueError(f"{source}: row {r}, column 1 (Duration): must be > 0 s, "
                             f"got {fields[0]}")
    coeffs = rows[:, 1:].reshape(len(rows), 4, DEGREE + 1)
    C = _zup_matrix()
    coeffs[:, :3, :] = np.einsum("ab,ibk->iak", C, coeffs[:, :3, :])
    coeffs[:, 3, :] *= -1.0
    traj = Trajectory(rows[:, 0], coeffs, source)
    jumps = traj.jumps()
    if len(jumps) and jumps.max() > MAX_JUMP:
        r = int(np.argmax(jumps)) + 2
        raise ValueError(f"{source}: row {r}, columns x^0..z^0: the position jumps "
                         f"{jumps.max() * 100:.1f} cm from the end of row {r - 1} "
                         f"(> {MAX_JUMP * 100:g} cm)")
    return traj


def csv_text(traj: Trajectory) -> str:
    """The Crazyswarm CSV of ``traj`` (header and one row per piece, z-up frame: the
    inverse of :func:`parse_csv`)."""
    C = _zup_matrix()
    c = traj.coeffs.copy()
    c[:, :3, :] = np.einsum("ab,ibk->iak", C.T, c[:, :3, :])
    c[:, 3, :] *= -1.0
    out = [",".join(CSV_COLUMNS)]
    for d, row in zip(traj.durations, c.reshape(len(c), -1)):
        out.append(",".join(repr(float(x)) for x in (d, *row)))
    return "\n".join(out) + "\n"


# ------------------------------------------------------------------ fitting


def hermite(t: Sequence[float], derivs, orders: Sequence[int] = (4, 4, 4, 2)) -> Trajectory:
    """The piecewise polynomial through knots ``t`` (n,) s with the given derivatives
    at each knot: ``derivs`` (n, 4, r), ``derivs[k, axis, j]`` the j-th derivative of
    axis (x, y, z, yaw) at ``t[k]``, of which the first ``orders[axis]`` (<= 4) are
    matched: pieces of degree ``2 orders - 1`` <= 7 (scipy's
    :meth:`BPoly.from_derivatives`), continuous in the matched derivatives.
    """
    t = np.asarray(t, dtype=float)
    D = np.asarray(derivs, dtype=float)
    coeffs = np.zeros((len(t) - 1, 4, DEGREE + 1))
    for ax in range(4):
        bp = BPoly.from_derivatives(t, D[:, ax, :orders[ax]])
        pp = PPoly.from_bernstein_basis(bp)
        c = pp.c[::-1, :].T                        # (pieces, K) ascending
        coeffs[:, ax, :c.shape[1]] = c
    return Trajectory(np.diff(t), coeffs, "<hermite>")


# ------------------------------------------------------------------ shapes

SHAPES = ("circle", "figure8", "helix")
YAW_MODES = ("fixed", "current", "path")


def _ramp(x):
    """Smootherstep and its first three derivatives at ``x`` in [0, 1]."""
    x = np.clip(x, 0.0, 1.0)
    return (x ** 3 * (10 - 15 * x + 6 * x * x), 30 * x * x * (1 - x) ** 2,
            60 * x * (1 - x) * (1 - 2 * x), 60 * (1 - 6 * x + 6 * x * x))


@dataclass(frozen=True)
class Shape:
    """A parametric closed curve ``p(theta)`` (NED m), one lap per 2 pi of theta.

    Attributes
    ----------
    kind : {"circle", "figure8", "helix"}
    center : (3,) floats
        NED m: the circle's centre; the figure-8's crossing; the helix's first lap's
        centre (its start height).
    radius : float
        m (circle, helix).
    size : (2,) floats
        The figure-8's full extent along x and along y (m); its lobes lie along the
        longer one (a Lissajous curve 1:2).
    climb : float
        Helix: height gained per lap (m; > 0 climbs, i.e. z decreases).
    """

    kind: str
    center: tuple
    radius: float = 0.5
    size: tuple = (0.6, 2.4)
    climb: float = 0.0

    def derivs(self, th):
        """p and its first three derivatives with respect to theta at ``th`` (n,):
        four (n, 3) arrays."""
        th = np.asarray(th, dtype=float)
        s, c = np.sin(th), np.cos(th)
        z = np.zeros_like(th)
        cx, cy, cz = self.center
        if self.kind in ("circle", "helix"):
            r = self.radius
            k = self.climb / (2 * math.pi) if self.kind == "helix" else 0.0
            p = np.stack([cx + r * c, cy + r * s, cz - k * th], axis=1)
            d1 = np.stack([-r * s, r * c, z - k], axis=1)
            d2 = np.stack([-r * c, -r * s, z], axis=1)
            d3 = np.stack([r * s, -r * c, z], axis=1)
            return p, d1, d2, d3
        a, b = self.size[0] / 2, self.size[1] / 2
        s2, c2 = np.sin(2 * th), np.cos(2 * th)
        if b >= a:      # lobes along y: y = b sin(th), x = a sin(2 th)
            lx = (a * s2, 2 * a * c2, -4 * a * s2, -8 * a * c2)
            ly = (b * s, b * c, -b * s, -b * c)
        else:
            lx = (a * s, a * c, -a * s, -a * c)
            ly = (b * s2, 2 * b * c2, -4 * b * s2, -8 * b * c2)
        off = (cx, cy, cz)
        return tuple(np.stack([lx[j] + (off[0] if j == 0 else 0.0),
                               ly[j] + (off[1] if j == 0 else 0.0),
                               z + (off[2] if j == 0 else 0.0)], axis=1) for j in range(4))

    def peak_rate(self) -> float:
        """max |dp/dtheta| (m/rad) over a lap."""
        _, d1, _, _ = self.derivs(np.linspace(0, 2 * math.pi, 2001))
        return float(np.max(np.linalg.norm(d1, axis=1)))


def shape_trajectory(shape: Shape, *, speed: float | None = None, period: float | None = None,
                     laps: float = 1.0, accel: float = 1.0, yaw: float | str = 0.0,
                     yaw_target: Sequence[float] | None = None, yaw_rate: float = math.pi / 4,
                     knot: float = 0.5) -> Trajectory:
    """The trajectory of ``laps`` laps of ``shape``, from rest to rest.

    The phase theta(t) accelerates from rest to its cruise rate (``speed``: the peak
    path speed in m/s, or ``period``: s per lap at cruise), cruises and slows to rest,
    its rate ramping as a smootherstep over ``T = 3.75 v / accel`` (the tangential
    acceleration peaks at ``accel / 2``, m/s^2; the jerk stays continuous). The
    curve is fitted with 7th-order pieces every ``knot`` s through the exact position,
    velocity, acceleration and jerk (:func:`hermite`).

    Yaw (rad): ``yaw`` a number (a fixed heading), or ``"path"`` (along the curve's
    tangent, defined at rest too); ``yaw_target`` (NED m): facing that point (its
    horizontal position). The heading and its exact rate are fitted as cubic pieces; a
    heading that must turn faster than ``yaw_rate`` (rad/s) is refused (ValueError).
    """
    if shape.kind not in SHAPES:
        raise ValueError(f"shape must be one of {', '.join(SHAPES)}, got {shape.kind!r}")
    if (speed is None) == (period is None):
        raise ValueError("give one of speed (m/s) and period (s)")
    w = (speed / shape.peak_rate()) if speed is not None else 2 * math.pi / period
    vpeak = w * shape.peak_rate()
    Tr = max(3.75 * vpeak / accel, 0.5)
    total = 2 * math.pi * laps
    Tc = total / w - Tr
    if Tc < 0:
        # Too short to reach the cruise rate: a lower one, with no cruise.
        w = math.sqrt(total * accel / (3.75 * shape.peak_rate()))
        Tr, Tc = total / w, 0.0
    T = 2 * Tr + Tc
    n = max(int(math.ceil(T / knot)), 2)
    t = np.linspace(0.0, T, n + 1)
    # theta and its derivatives.
    th = np.zeros((4, len(t)))
    up = t < Tr
    down = t > Tr + Tc
    mid = ~(up | down)
    s0, s1, s2, s3 = _ramp(t / Tr)
    th[0, up] = w * Tr * _int_ramp(t[up] / Tr)
    th[1, up], th[2, up], th[3, up] = w * s0[up], w * s1[up] / Tr, w * s2[up] / Tr ** 2
    th[0, mid] = w * Tr / 2 + w * (t[mid] - Tr)
    th[1, mid] = w
    u = (T - t[down]) / Tr
    r0, r1, r2, _ = _ramp(u)
    th[0, down] = total - w * Tr * _int_ramp(u)
    th[1, down], th[2, down], th[3, down] = w * r0, -w * r1 / Tr, w * r2 / Tr ** 2
    p, d1, d2, d3 = shape.derivs(th[0])
    t1, t2, t3 = th[1][:, None], th[2][:, None], th[3][:, None]
    vel = d1 * t1
    acc = d2 * t1 ** 2 + d1 * t2
    jerk = d3 * t1 ** 3 + 3 * d2 * t1 * t2 + d1 * t3
    D = np.zeros((len(t), 4, 4))
    D[:, :3, 0], D[:, :3, 1], D[:, :3, 2], D[:, :3, 3] = p, vel, acc, jerk
    D[:, 3, :2] = _yaw_profile(t, p, d1, d2 * t1, vel, yaw, yaw_target, yaw_rate)
    traj = hermite(t, D)
    traj.source = f"shape {shape.kind}"
    traj.unit = "piece"
    return traj


def _int_ramp(x):
    """Integral of the smootherstep from 0 to ``x``."""
    return x ** 4 * (2.5 - 3 * x + x * x)


def _yaw_profile(t, p, tangent, dtangent, vel, yaw, target, rate):
    """(n, 2): heading (rad, unwrapped) and its exact rate (rad/s) at times ``t``.

    ``tangent`` and ``dtangent`` (n, 3): the curve's tangent and its time derivative;
    ``vel`` (n, 3) the velocity. Raises ValueError if the heading must turn faster than
    ``rate`` (rad/s)."""
    n = len(t)
    if target is None and not isinstance(yaw, str):
        return np.stack([np.full(n, float(yaw)), np.zeros(n)], axis=1)
    if target is not None:
        x, y = target[0] - p[:, 0], target[1] - p[:, 1]
        dx, dy = -vel[:, 0], -vel[:, 1]
        what = f"facing ({target[0]:g}, {target[1]:g}, {target[2]:g})"
    else:
        x, y, dx, dy = tangent[:, 0], tangent[:, 1], dtangent[:, 0], dtangent[:, 1]
        what = "along the path"
    r2 = x * x + y * y
    if np.any(r2 < 1e-6):
        k = int(np.argmax(r2 < 1e-6))
        raise ValueError(f"yaw {what}: undefined at t={t[k]:.2f} s (the heading's direction "
                         f"vanishes)")
    psi = np.unwrap(np.arctan2(y, x))
    dpsi = (x * dy - y * dx) / r2
    k = int(np.argmax(np.abs(dpsi)))
    if abs(dpsi[k]) > rate * (1 + 1e-6):
        raise ValueError(f"yaw {what} turns at {math.degrees(abs(dpsi[k])):.0f} deg/s at "
                         f"t={t[k]:.2f} s, above the yaw rate limit "
                         f"{math.degrees(rate):.0f} deg/s (plan.yaw_rate): fly slower or raise "
                         f"it")
    return np.stack([psi, dpsi], axis=1)


# ------------------------------------------------------------------ minimum snap


def minsnap_trajectory(points: Sequence[Sequence[float]], times: Sequence[float],
                       yaw: Sequence[float] | None = None) -> Trajectory:
    """The minimum-snap trajectory (7th order, continuous to the jerk) through
    ``points`` (n, 3) NED m at ``times`` (n,) s, from rest to rest
    (the ``minsnap-trajectories`` package, Bry & Roy's closed form). ``yaw`` (n,) rad,
    optional, is planned the same way (default 0)."""
    import minsnap_trajectories as ms

    P = np.asarray(points, dtype=float)
    tt = np.asarray(times, dtype=float)
    if P.ndim != 2 or P.shape[1] != 3 or len(P) < 2:
        raise ValueError(f"minsnap: need at least 2 points of 3 numbers, got shape {P.shape}")
    if len(tt) != len(P) or not np.all(np.diff(tt) > 0):
        raise ValueError("minsnap: times must be one per point and strictly increasing")
    Y = np.zeros(len(P)) if yaw is None else np.asarray(yaw, dtype=float)
    X = np.concatenate([P, Y[:, None]], axis=1)
    refs = [ms.Waypoint(float(tt[i] - tt[0]), X[i]) for i in range(len(P))]
    tr = ms.generate_trajectory(refs, degree=DEGREE, idx_minimized_orders=4,
                                num_continuous_orders=4)
    # tr.coefficients[i, k, axis]: ascending powers of the time since the piece's start.
    out = Trajectory(tr.durations, np.transpose(tr.coefficients, (0, 2, 1)), "<minsnap>")
    out.unit = "piece"
    return out


# ------------------------------------------------------------------ fly-through waypoints

#: Jerk limit (m/s^3) of a fly-through run when the plan gives none: PX4's MPC_JERK_AUTO.
DEFAULT_JERK = 4.0
#: Blend radius (m) at a fly-through waypoint when the plan gives none.
DEFAULT_RADIUS = 0.1


class PointError(ValueError):
    """A problem at one point of a fly-through run: ``index`` is the point's index."""

    def __init__(self, index: int, message: str):
        super().__init__(message)
        self.index = index

    def line(self, source: str) -> str:
        """The one-line refusal, naming the plan file and the waypoint."""
        return f"{source}: waypoint[{self.index}]: {self}"


def _blend_unit(uin: np.ndarray, uout: np.ndarray) -> tuple[float, float, float]:
    """The corner blend of unit radius at unit speed between directions ``uin`` and
    ``uout``: ``(k, a1, j1)``, its duration ``2 k`` (s) and its peak acceleration and
    jerk. ``k`` is the least in [0.5, 7/6] whose speed never exceeds 1 (the blend is
    then as short as the speed limit allows, and it stays within the radius of the
    corner: :func:`_blend_coeffs`). A blend of radius R at speed v lasts ``2 k R / v``
    and peaks at ``a1 v^2 / R`` and ``j1 v^3 / R^2`` (it scales). It depends on the
    angle between the legs only."""
    cos = float(np.clip(np.dot(uin, uout), -1.0, 1.0))
    return _blend_unit_angle(round(math.acos(cos), 9))


@functools.lru_cache(maxsize=256)
def _blend_unit_angle(theta: float) -> tuple[float, float, float]:
    uin = np.array([1.0, 0.0, 0.0])
    uout = np.array([math.cos(theta), math.sin(theta), 0.0])

    def peaks(k, n=161):
        c = _blend_coeffs(uin, uout, 1.0, 1.0, k)[:2]
        ts = np.linspace(0.0, 2.0 * k, n)
        out = []
        for order in (1, 2, 3):
            d = np.stack([np.polyval(np.polyder(c[a, ::-1], order), ts) for a in range(2)], 1)
            out.append(float(np.linalg.norm(d, axis=1).max()))
        return out

    lo, hi = 0.5, 7.0 / 6.0
    if peaks(lo)[0] > 1.0 + 1e-9:
        for _ in range(24):
            mid = 0.5 * (lo + hi)
            if peaks(mid)[0] > 1.0 + 1e-9:
                lo = mid
            else:
                hi = mid
        k = hi
    else:
        k = lo
    _, a1, j1 = peaks(k, 4001)
    return k, a1 * 1.0001, j1 * 1.0001


def _blend_coeffs(uin, uout, R: float, v: float, k: float) -> np.ndarray:
    """(3, 8) ascending coefficients of the 7th-order corner blend relative to the
    corner: from ``-R uin`` at velocity ``v uin`` to ``R uout`` at ``v uout``, both with
    zero acceleration and jerk, in ``T = 2 k R / v`` s. Its Bezier control points are
    ``-R uin + (j v T / 7) uin`` (j = 0..3) and their mirror images on the way out, so
    with ``k <= 7/6`` they lie on the two legs within R of the corner and the blend
    within the triangle they span: never further than R from the corner."""
    T = 2.0 * k * R / v
    out = np.zeros((3, DEGREE + 1))
    for a in range(3):
        bp = BPoly.from_derivatives([0.0, T], [[-R * uin[a], v * uin[a], 0.0, 0.0],
                                               [R * uout[a], v * uout[a], 0.0, 0.0]])
        pp = PPoly.from_bernstein_basis(bp)
        out[a, :] = pp.c[::-1, 0]
    return out


def _dir_limit(u: np.ndarray, xy: float, up: float, down: float) -> float:
    """The largest magnitude along unit direction ``u`` (NED) whose horizontal part is
    <= ``xy`` and vertical part <= ``up`` (upward, -z) or ``down`` (+z)."""
    h = math.hypot(u[0], u[1])
    out = math.inf if h < 1e-12 else xy / h
    w = u[2]
    if abs(w) > 1e-12:
        out = min(out, (down if w > 0 else up) / abs(w))
    return out


def _reach(v0: float, d: float, amax: float, jmax: float) -> float:
    """The highest speed (m/s) reachable from ``v0`` over ``d`` (m) with acceleration
    <= ``amax`` and jerk <= ``jmax``, starting and ending with zero acceleration."""

    def dist(v1):
        dv = v1 - v0
        t = dv / amax + amax / jmax if dv >= amax * amax / jmax else 2.0 * math.sqrt(dv / jmax)
        return 0.5 * (v0 + v1) * t

    lo, hi = v0, v0 + 1.0
    while dist(hi) < d:
        hi *= 2.0
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        if dist(mid) <= d:
            lo = mid
        else:
            hi = mid
    return lo


def _straight(v0: float, v1: float, d: float, vmax: float, amax: float, jmax: float):
    """The time-optimal jerk-limited speed profile (Ruckig) over distance ``d`` from
    ``v0`` to ``v1`` (zero acceleration at both ends): a list of (duration, s, v, a, j)
    cubic phases, or None if it would go backwards."""
    import ruckig

    r = ruckig.Ruckig(1)
    inp = ruckig.InputParameter(1)
    inp.current_position, inp.current_velocity, inp.current_acceleration = [0.0], [v0], [0.0]
    inp.target_position, inp.target_velocity, inp.target_acceleration = [d], [v1], [0.0]
    inp.max_velocity, inp.max_acceleration, inp.max_jerk = [vmax], [amax], [jmax]
    traj = ruckig.Trajectory(1)
    res = r.calculate(inp, traj)
    if res not in (ruckig.Result.Working, ruckig.Result.Finished):
        raise ValueError(f"fly-through: Ruckig could not plan a {d:.3f} m straight ({res})")
    prof = traj.profiles[0][0]
    phases = [(float(dt), prof.p[i], prof.v[i], prof.a[i], prof.j[i])
              for i, dt in enumerate(prof.t) if dt > 1e-12]
    for dt, _, v, a, j in phases:
        ts = np.linspace(0.0, dt, 9)
        if np.min(v + a * ts + 0.5 * j * ts * ts) < -1e-9:
            return None
    return phases


def flythrough_trajectory(points, speeds, radii, *, accel: float, jerk: float = DEFAULT_JERK,
                          yaws=None, yaw_rate: float = math.pi / 4, limits=None,
                          source: str = "<fly-through>") -> Trajectory:
    """The trajectory from rest at ``points[0]`` through ``points[1:-1]`` to rest at
    ``points[-1]`` (NED m, (n, 3), n >= 2), its corners blended.

    Each leg is straight; at an inner point the corner is cut by a 7th-order blend that
    leaves the incoming leg ``radii[i]`` (m) before the point and joins the outgoing one
    ``radii[i]`` after it, never further than ``radii[i]`` from the point, continuous in
    position, velocity, acceleration and jerk. It is flown at the highest constant
    speed its peak acceleration (``accel``) and jerk (``jerk``) allow, at most the speed
    of both legs. Along each straight the speed profile is Ruckig's time-optimal one
    under the leg's speed (``speeds[i]``, m/s, the leg to point i+1), ``accel`` (m/s^2)
    and ``jerk`` (m/s^3), from the speed of one corner to the next's (lowered where a
    straight is too short to reach it). ``limits`` (a
    :class:`~mavform.flight.shaping.ShapingLimits`, optional) caps the speed and
    acceleration of each direction further (horizontal and vertical parts). Straights
    are cubic pieces and blends 7th-order ones, so the velocity and acceleration of the
    result are exact.

    ``yaws`` (n,) rad, optional (default 0): the heading at each point (reached at the
    middle of its blend), turning between points as a cubic with zero rate at both
    ends; a turn faster than ``yaw_rate`` (rad/s) raises :class:`PointError`.

    Raises
    ------
    PointError
        Naming the point: a leg of zero length, a blend radius larger than half of a
        leg, a heading that turns too fast.
    """
    P = np.asarray(points, dtype=float)
    n = len(P)
    if P.ndim != 2 or P.shape[1] != 3 or n < 2:
        raise ValueError(f"{source}: fly-through needs at least 2 points of 3 numbers")
    speeds = np.asarray(speeds, dtype=float)
    radii = np.asarray(radii, dtype=float)
    lim = limits
    xy_v, up_v, dn_v = ((lim.vel_xy, lim.vel_up, lim.vel_down) if lim is not None
                        else (math.inf,) * 3)
    xy_a, up_a, dn_a = ((lim.acc_xy, lim.acc_up, lim.acc_down) if lim is not None
                        else (math.inf,) * 3)
    a_any = min(accel, xy_a, up_a, dn_a)      # a blend's acceleration turns: any direction
    legs = np.diff(P, axis=0)
    L = np.linalg.norm(legs, axis=1)
    for i, d in enumerate(L):
        if d < 1e-9:
            raise PointError(i + 1, f"point {i + 1} is the same as point {i}")
    U = legs / L[:, None]
    R = np.zeros(n)
    R[1:-1] = radii[1:-1]
    for i in range(1, n - 1):
        for leg in (i - 1, i):
            if R[i] > 0.5 * L[leg] + 1e-9:
                raise PointError(i, f"radius {R[i]:g} m is more than half the {L[leg]:.3f} m "
                                    f"segment from point {leg} to point {leg + 1}")
    vleg = np.array([min(speeds[i], _dir_limit(U[i], xy_v, up_v, dn_v)) for i in range(n - 1)])
    aleg = np.array([min(accel, _dir_limit(U[i], xy_a, up_a, dn_a)) for i in range(n - 1)])
    vc = np.zeros(n)                      # speed through each corner (0 at the ends)
    blends = [None] * n
    for i in range(1, n - 1):
        k, a1, j1 = _blend_unit(U[i - 1], U[i])
        v = min(vleg[i - 1], vleg[i])
        if a1 > 1e-9:
            v = min(v, math.sqrt(a_any * R[i] / a1), (jerk * R[i] ** 2 / j1) ** (1.0 / 3.0))
        vc[i] = v
        blends[i] = k
    dstr = L - R[:-1] - R[1:]             # length of each straight
    for _ in range(50):
        for i in range(n - 1):            # forward and backward passes: reachable speeds
            vc[i + 1] = min(vc[i + 1], _reach(vc[i], max(dstr[i], 0.0), aleg[i], jerk))
        for i in range(n - 2, -1, -1):
            vc[i] = min(vc[i], _reach(vc[i + 1], max(dstr[i], 0.0), aleg[i], jerk))
        profiles = []
        for i in range(n - 1):
            if dstr[i] < 1e-9:
                profiles.append([])
                continue
            ph = _straight(vc[i], vc[i + 1], dstr[i], vleg[i], aleg[i], jerk)
            if ph is None:                # numerically just out of reach: a little slower
                j = i if vc[i] > vc[i + 1] else i + 1
                vc[j] *= 0.95
                break
            profiles.append(ph)
        else:
            break
    else:  # pragma: no cover - the passes converge
        raise ValueError(f"{source}: fly-through: no speed profile found")
    durations, coeffs, knots = [], [], [0.0]
    t = 0.0
    for i in range(n - 1):
        if i > 0 and vc[i] > 0:           # the blend at point i
            k = blends[i]
            c = _blend_coeffs(U[i - 1], U[i], R[i], vc[i], k)
            c[:, 0] += P[i]
            T = 2.0 * k * R[i] / vc[i]
            durations.append(T)
            coeffs.append(c)
            knots.append(t + 0.5 * T)
            t += T
        elif i > 0:
            knots.append(t)
        p0 = P[i] + R[i] * U[i]
        for dt, s, v, a, j in profiles[i]:
            c = np.zeros((3, DEGREE + 1))
            c[:, 0] = p0 + U[i] * s
            c[:, 1], c[:, 2], c[:, 3] = U[i] * v, U[i] * a / 2.0, U[i] * j / 6.0
            durations.append(dt)
            coeffs.append(c)
            t += dt
    knots.append(t)
    C = np.zeros((len(durations), 4, DEGREE + 1))
    C[:, :3, :] = np.asarray(coeffs)
    pos = Trajectory(durations, C, source)
    Y = np.zeros(n) if yaws is None else np.asarray(yaws, dtype=float)
    if np.all(Y == Y[0]):
        pos.coeffs[:, 3, 0] = Y[0]
        out = Trajectory(pos.durations, pos.coeffs, source)
    else:
        out = _with_yaw(pos, np.asarray(knots), Y, yaw_rate)
    out.unit = "piece"
    return out


def _with_yaw(pos: Trajectory, knots: np.ndarray, Y: np.ndarray, rate: float) -> Trajectory:
    """``pos`` with its heading turning from ``Y[i]`` at ``knots[i]`` to ``Y[i+1]`` at the
    next knot as a cubic with zero end rates (pieces split at the knots)."""
    for i in range(len(Y) - 1):
        dt = knots[i + 1] - knots[i]
        need = 1.5 * abs(Y[i + 1] - Y[i]) / dt if dt > 0 else (math.inf if Y[i + 1] != Y[i]
                                                                else 0.0)
        if need > rate * (1 + 1e-9):
            raise PointError(i + 1, f"the heading turns {math.degrees(abs(Y[i + 1] - Y[i])):.0f}"
                                    f" deg in {dt:.2f} s from the previous point: "
                                    f"{math.degrees(need):.0f} deg/s > the yaw rate limit "
                                    f"{math.degrees(rate):.0f} deg/s (plan.yaw_rate)")
    breaks = np.union1d(pos.breaks, knots)
    breaks = breaks[np.concatenate([[True], np.diff(breaks) > 1e-9])]
    starts = breaks[:-1]
    C = np.zeros((len(starts), 4, DEGREE + 1))
    fact = np.array([math.factorial(k) for k in range(DEGREE + 1)], dtype=float)
    for k in range(DEGREE + 1):
        C[:, :3, k] = pos._pp.derivative(k)(starts)[:, :3] / fact[k] if k else pos._pp(starts)[:, :3]
    idx = np.clip(np.searchsorted(knots, starts, side="right") - 1, 0, len(Y) - 2)
    for r, (t0, i) in enumerate(zip(starts, idx)):
        T = knots[i + 1] - knots[i]
        dy = Y[i + 1] - Y[i]
        # psi(tau) = Y[i] + dy (3 x^2 - 2 x^3), x = tau / T; re-centred at t0.
        x0 = (t0 - knots[i]) / T
        c = np.polynomial.polynomial.Polynomial([0.0, 0.0, 3.0, -2.0])
        shifted = c(np.polynomial.polynomial.Polynomial([x0, 1.0 / T]))
        co = dy * shifted.coef
        C[r, 3, :len(co)] = co
        C[r, 3, 0] += Y[i]
    return Trajectory(np.diff(breaks), C, pos.source)
