"""Setpoint shaping: what PX4's position controller does to a setpoint.

The on-board LQR tracks a reference (position, velocity, acceleration, yaw). A
ground station streams setpoints at 50 Hz; they may jump (a 5 m step) or be a
smooth trajectory with feed-forward. :class:`ReferenceShaper` turns either into
a reference the vehicle can fly:

* between setpoints the setpoint is extrapolated with its own velocity and
  acceleration, so a 50 Hz trajectory becomes a continuous 1 kHz reference;
* the reference follows the (extrapolated) setpoint through a velocity- and
  acceleration-limited law (square-root approach, so it stops at the target
  without overshoot), with the horizontal acceleration also bounded by the tilt
  limit; a consistent setpoint (position, velocity and acceleration that agree)
  is passed through unchanged, so feed-forward keeps its value;
* yaw is rate-limited and goes the short way round.

The simulator's vehicles use it as their position controller; ground stations
use it to blend from where a vehicle is onto a moving target (the follower
joining its formation slot) without a jump.

Limits are PX4's parameters: MPC_XY_VEL_MAX, MPC_Z_VEL_MAX_UP/DN, MPC_ACC_HOR,
MPC_ACC_UP_MAX/DOWN_MAX, MPC_TILTMAX_AIR, MPC_YAWRAUTO_MAX.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from .control import Reference

_ZERO3 = (0.0, 0.0, 0.0)


def _floats3(v) -> bool:
    return type(v[0]) is float and type(v[1]) is float and type(v[2]) is float


def _feed_forward(v) -> tuple[float, float, float]:
    """A velocity or acceleration setpoint as three floats, NaN (not controlled) or
    absent as 0."""
    if v is None:
        return _ZERO3
    if type(v) is tuple and len(v) == 3 and _floats3(v):
        a, b, c = v
        return (0.0 if a != a else a, 0.0 if b != b else b, 0.0 if c != c else c)
    nan = math.isnan
    return tuple(0.0 if nan(x) else float(x) for x in (v or (0, 0, 0)))

G = 9.81


@dataclass
class ShapingLimits:
    """Limits of the reference (SI units)."""

    vel_xy: float = 2.0       # m/s
    vel_up: float = 1.0       # m/s
    vel_down: float = 1.0     # m/s
    acc_xy: float = 2.0       # m/s^2
    acc_up: float = 2.0       # m/s^2
    acc_down: float = 2.0     # m/s^2
    tilt_max: float = math.radians(35.0)  # rad
    yaw_rate: float = math.radians(60.0)  # rad/s
    gain: float = 1.5         # 1/s: linear region of the approach law

    @classmethod
    def from_params(cls, params) -> "ShapingLimits":
        return cls(
            vel_xy=params["MPC_XY_VEL_MAX"], vel_up=params["MPC_Z_VEL_MAX_UP"],
            vel_down=params["MPC_Z_VEL_MAX_DN"], acc_xy=params["MPC_ACC_HOR"],
            acc_up=params["MPC_ACC_UP_MAX"], acc_down=params["MPC_ACC_DOWN_MAX"],
            tilt_max=math.radians(params["MPC_TILTMAX_AIR"]),
            yaw_rate=math.radians(params["MPC_YAWRAUTO_MAX"]),
        )


def _approach(e: float, vmax: float, amax: float, k: float) -> float:
    """Speed towards a target ``e`` away that stops on it: min(k e, sqrt(2 a e), vmax)."""
    ae = abs(e)
    v = min(k * ae, math.sqrt(2.0 * amax * ae), vmax)
    return v if e >= 0.0 else -v


class ReferenceShaper:
    """Shapes setpoints into a flyable reference at the control rate.

    Call :meth:`set_target` whenever a setpoint arrives (any field may be NaN =
    not controlled) and :meth:`step` at every control step.
    """

    def __init__(self, limits: ShapingLimits | None = None, period: float = 0.004):
        self.limits = limits or ShapingLimits()
        #: The law runs at most every ``period`` s (250 Hz by default); between its
        #: updates the reference moves on with its own velocity and acceleration.
        self.period = float(period)
        self._t_last: float | None = None
        self.p = [0.0, 0.0, 0.0]
        self.v = [0.0, 0.0, 0.0]
        self.a = [0.0, 0.0, 0.0]
        self.yaw = 0.0
        self.yaw_rate = 0.0
        self._sp_t = 0.0
        self._sp_p = None      # None: no position target (velocity control)
        self._sp_v = (0.0, 0.0, 0.0)
        self._sp_a = (0.0, 0.0, 0.0)
        self._sp_yaw = None
        self._sp_yaw_rate = 0.0
        self.ref = Reference()

    def reset(self, pos, vel=(0.0, 0.0, 0.0), yaw: float = 0.0) -> None:
        """Start the reference at the vehicle's estimate and hold there."""
        self._t_last = None
        self.p = [float(v) for v in pos]
        self.v = [float(v) for v in vel]
        self.a = [0.0, 0.0, 0.0]
        self.yaw = float(yaw)
        self.yaw_rate = 0.0
        self._sp_p = tuple(self.p)
        self._sp_v = (0.0, 0.0, 0.0)
        self._sp_a = (0.0, 0.0, 0.0)
        self._sp_yaw = self.yaw
        self._sp_yaw_rate = 0.0

    def move_to(self, pos, vel=(0.0, 0.0, 0.0), yaw: float | None = None) -> None:
        """Put the reference state at ``pos``/``vel`` (e.g. the estimate), keeping the target."""
        self._t_last = None
        self.p = [float(v) for v in pos]
        self.v = [float(v) for v in vel]
        self.a = [0.0, 0.0, 0.0]
        if yaw is not None:
            self.yaw = float(yaw)
        self.yaw_rate = 0.0

    def wants_climb(self, z: float, margin: float = 0.05) -> bool:
        """True when the target asks to rise above height ``z`` (NED, m)."""
        if self._sp_p is not None:
            return self._sp_p[2] < z - margin
        return self._sp_v[2] < -0.05

    def hold(self, t: float, pos=None, yaw: float | None = None) -> None:
        """Target a fixed point (default: where the reference is now)."""
        self.set_target(t, pos if pos is not None else self.p, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0),
                        self.yaw if yaw is None else yaw, 0.0)

    def set_target(self, t: float, pos=None, vel=None, acc=None, yaw=None, yaw_rate=None) -> None:
        """A new setpoint at time ``t``; NaN or None fields are not controlled.

        Position absent -> velocity control (the reference integrates); velocity or
        acceleration absent -> zero feed-forward; yaw absent -> keep the heading
        (or follow ``yaw_rate``).
        """
        nan = math.isnan
        self._sp_t = t
        if type(pos) is tuple and len(pos) == 3 and _floats3(pos):
            # (the common case, 100 times a second per vehicle: three floats)
            self._sp_p = None if pos[0] != pos[0] or pos[1] != pos[1] or pos[2] != pos[2] \
                else pos
        elif pos is not None and not any(nan(v) for v in pos):
            self._sp_p = (float(pos[0]), float(pos[1]), float(pos[2]))
        else:
            self._sp_p = None
        self._sp_v = _feed_forward(vel)
        self._sp_a = _feed_forward(acc)
        self._sp_yaw = None if (yaw is None or nan(yaw)) else float(yaw)
        self._sp_yaw_rate = 0.0 if (yaw_rate is None or nan(yaw_rate)) else float(yaw_rate)

    def step(self, t: float, dt: float) -> Reference:
        """Advance the reference to ``t`` by ``dt`` (s) and return it."""
        last = self._t_last
        if last is not None and t - last < self.period - 1e-9:
            # Between law updates: extrapolate with the reference's own derivatives.
            h = t - last
            p, v, a = self.p, self.v, self.a
            hh = 0.5 * h * h
            ref = self.ref
            ref.pos = (p[0] + v[0] * h + a[0] * hh, p[1] + v[1] * h + a[1] * hh,
                       p[2] + v[2] * h + a[2] * hh)
            ref.vel = (v[0] + a[0] * h, v[1] + a[1] * h, v[2] + a[2] * h)
            return ref
        if last is not None:
            dt = t - last
        self._t_last = t
        L = self.limits
        # The law acts over [t - dt, t]: compare the state with the target at the start.
        h = t - dt - self._sp_t
        if h < 0.0:
            h = 0.0
        elif h > 0.5:
            h = 0.5  # don't extrapolate a stale setpoint far
        sv, sa = self._sp_v, self._sp_a
        # Setpoint extrapolated to now.
        tv = [sv[0] + sa[0] * h, sv[1] + sa[1] * h, sv[2] + sa[2] * h]
        p, v = self.p, self.v
        if self._sp_p is not None:
            sp = self._sp_p
            tp = [sp[0] + sv[0] * h + 0.5 * sa[0] * h * h, sp[1] + sv[1] * h + 0.5 * sa[1] * h * h,
                  sp[2] + sv[2] * h + 0.5 * sa[2] * h * h]
            ex, ey, ez = tp[0] - p[0], tp[1] - p[1], tp[2] - p[2]
            exy = math.hypot(ex, ey)
            # Horizontal: approach along the error direction.
            if exy > 1e-9:
                s = _approach(exy, L.vel_xy, L.acc_xy * 0.7, L.gain) / exy
                cx, cy = ex * s, ey * s
            else:
                cx = cy = 0.0
            cz = _approach(ez, L.vel_down if ez > 0 else L.vel_up,
                           (L.acc_down if ez > 0 else L.acc_up) * 0.7, L.gain)
            want = [tv[0] + cx, tv[1] + cy, tv[2] + cz]
        else:
            want = tv
        # Velocity limits on the wanted velocity.
        wxy = math.hypot(want[0], want[1])
        if wxy > L.vel_xy:
            k = L.vel_xy / wxy
            want[0] *= k
            want[1] *= k
        if want[2] > L.vel_down:
            want[2] = L.vel_down
        elif want[2] < -L.vel_up:
            want[2] = -L.vel_up
        # Acceleration: feed-forward plus a fast velocity loop, limited.
        kv = 8.0
        acc = [sa[0] + kv * (want[0] - v[0]), sa[1] + kv * (want[1] - v[1]),
               sa[2] + kv * (want[2] - v[2])]
        amax_xy = min(L.acc_xy, G * math.tan(L.tilt_max))
        axy = math.hypot(acc[0], acc[1])
        if axy > amax_xy:
            k = amax_xy / axy
            acc[0] *= k
            acc[1] *= k
        if acc[2] > L.acc_down:
            acc[2] = L.acc_down
        elif acc[2] < -L.acc_up:
            acc[2] = -L.acc_up
        a0, a1, a2 = acc
        p[0] += v[0] * dt + 0.5 * a0 * dt * dt
        p[1] += v[1] * dt + 0.5 * a1 * dt * dt
        p[2] += v[2] * dt + 0.5 * a2 * dt * dt
        v[0] += a0 * dt
        v[1] += a1 * dt
        v[2] += a2 * dt
        self.a = acc
        # Yaw: rate-limited, shortest way round.
        if self._sp_yaw is not None:
            target = self._sp_yaw + self._sp_yaw_rate * h
            e = (target - self.yaw + math.pi) % (2.0 * math.pi) - math.pi
            r = _approach(e, L.yaw_rate, 4.0 * L.yaw_rate, 3.0)
        else:
            r = max(-L.yaw_rate, min(L.yaw_rate, self._sp_yaw_rate))
        self.yaw = (self.yaw + r * dt + math.pi) % (2.0 * math.pi) - math.pi
        self.yaw_rate = r
        ref = self.ref
        ref.pos = (p[0], p[1], p[2])
        ref.vel = (v[0], v[1], v[2])
        ref.acc = (acc[0], acc[1], acc[2])
        ref.yaw = self.yaw
        ref.yaw_rate = r
        return ref
