"""Setpoint shaping: what PX4's position controller does to a setpoint.

:class:`ReferenceShaper` turns the setpoints a ground station streams (50 Hz; a 5 m
step or a smooth trajectory with feed-forward) into a reference the LQR can fly:

* between setpoints the setpoint is extrapolated with its own velocity and
  acceleration, so a 50 Hz trajectory becomes a continuous 1 kHz reference;
* the reference follows it through a velocity- and acceleration-limited law
  (square-root approach: it stops at the target without overshoot; horizontal
  acceleration also bounded by the tilt limit); a consistent setpoint (position,
  velocity and acceleration that agree) passes unchanged, feed-forward kept;
* yaw is rate-limited and goes the short way round.

The law is :mod:`mavform.flight.stages`'s (run compiled by the simulator's firmware,
which uses it as its position controller); ground stations use it to blend from
where a vehicle is onto a moving target without a jump. Limits are PX4's
MPC_XY_VEL_MAX, MPC_Z_VEL_MAX_UP/DN, MPC_ACC_HOR, MPC_ACC_UP_MAX/DOWN_MAX,
MPC_TILTMAX_AIR, MPC_YAWRAUTO_MAX.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from mavform.core import jit
from mavform.flight import stages as flight
from mavform.flight.control import Reference

_ZERO3 = (0.0, 0.0, 0.0)
_NAN3 = (math.nan, math.nan, math.nan)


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
    jerk: float = flight.JERK_MAX  # m/s^3: bound of the jerk fed forward

    @classmethod
    def from_params(cls, params) -> "ShapingLimits":
        return cls(
            vel_xy=params["MPC_XY_VEL_MAX"], vel_up=params["MPC_Z_VEL_MAX_UP"],
            vel_down=params["MPC_Z_VEL_MAX_DN"], acc_xy=params["MPC_ACC_HOR"],
            acc_up=params["MPC_ACC_UP_MAX"], acc_down=params["MPC_ACC_DOWN_MAX"],
            tilt_max=math.radians(params["MPC_TILTMAX_AIR"]),
            yaw_rate=math.radians(params["MPC_YAWRAUTO_MAX"]),
        )


#: :class:`ShapingLimits` field -> :data:`mavform.flight.stages.SHAPER` field.
_LIMITS = {"vel_xy": "vel_xy", "vel_up": "vel_up", "vel_down": "vel_dn", "acc_xy": "acc_xy",
           "acc_up": "acc_up", "acc_down": "acc_dn", "tilt_max": "tilt_max",
           "yaw_rate": "yaw_rate_max", "gain": "gain", "jerk": "jerk_max"}


#: The limits a ground station shapes its setpoints with (``StationConfig.shaping``):
#: what a leader's plan may ask of its vehicle (the preflight check's limits).
STATION_SHAPING = ShapingLimits(vel_xy=1.0, vel_up=0.7, vel_down=0.7, acc_xy=1.0)


class ReferenceShaper(jit.Row):
    """Shapes setpoints into a flyable reference at the control rate: call
    :meth:`set_target` whenever a setpoint arrives and :meth:`step` at every control
    step. A view over one :data:`mavform.flight.stages.SHAPER` row."""

    DTYPE = flight.SHAPER
    p = jit.field("p")
    v = jit.field("v")
    a = jit.field("a")
    yaw = jit.field("yaw")
    yaw_rate = jit.field("yaw_rate")

    def __init__(self, limits: ShapingLimits | None = None, period: float = 0.004,
                 array=None, row: int = 0):
        self._bind(array, row)
        #: The law runs at most every ``period`` s (250 Hz by default); between its
        #: updates the reference moves on with its own velocity and acceleration.
        self.period = float(period)
        self.limits = limits or ShapingLimits()
        jit.call(flight.shaper_reset, self._arg, self._i, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
        self.ref = Reference()
        self._refv = self._span("ref_pos", 14)  # ref_pos vel acc yaw yaw_rate jerk

    @property
    def limits(self) -> ShapingLimits:
        """The limits in force (a copy: assign a new one to change them)."""
        r = self.record
        return ShapingLimits(**{k: float(r[f]) for k, f in _LIMITS.items()})

    @limits.setter
    def limits(self, lim: ShapingLimits) -> None:
        r = self.record
        for k, f in _LIMITS.items():
            r[f] = getattr(lim, k)
        r["period"] = self.period

    def reset(self, pos, vel=(0.0, 0.0, 0.0), yaw: float = 0.0) -> None:
        """Start the reference at the vehicle's estimate and hold there."""
        jit.call(flight.shaper_reset, self._arg, self._i, *_f3(pos), *_f3(vel), float(yaw))

    def hold(self, t: float, pos=None, yaw: float | None = None) -> None:
        """Target a fixed point (default: where the reference is now)."""
        self.set_target(t, pos if pos is not None else self.p.tolist(), _ZERO3, _ZERO3,
                        self.yaw if yaw is None else yaw, 0.0)

    def set_target(self, t: float, pos=None, vel=None, acc=None, yaw=None, yaw_rate=None) -> None:
        """A new setpoint at time ``t``; NaN or None fields are not controlled.

        Position absent -> velocity control (the reference integrates); velocity or
        acceleration absent -> zero feed-forward; yaw absent -> keep the heading
        (or follow ``yaw_rate``).
        """
        p = _NAN3 if pos is None else _f3(pos)
        if any(math.isnan(v) for v in p):
            p = _NAN3
        jit.call(flight.shaper_target, self._arg, self._i, float(t), *p, *_f3(vel or _ZERO3),
                 *_f3(acc or _ZERO3), math.nan if yaw is None else float(yaw),
                 math.nan if yaw_rate is None else float(yaw_rate))

    def step(self, t: float, dt: float) -> Reference:
        """Advance the reference to ``t`` by ``dt`` (s) and return it."""
        jit.call(flight.shaper_step, self._arg, self._i, float(t), float(dt))
        v = self._refv.tolist()
        ref = self.ref
        ref.pos, ref.vel, ref.acc = (v[0], v[1], v[2]), (v[3], v[4], v[5]), (v[6], v[7], v[8])
        ref.yaw, ref.yaw_rate = v[9], v[10]
        ref.jerk = (v[11], v[12], v[13])
        return ref


def _f3(v) -> tuple[float, float, float]:
    a, b, c = v
    return (float(a), float(b), float(c))
