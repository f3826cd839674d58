"""Numbers at the MAVLink boundary: rounding and clamping into wire fields, absurd-input bounds."""

from __future__ import annotations

import math
from math import isfinite as _isfinite

from sitl.api import NAN

_INT32_MAX = 2147483647

# Limits beyond which an input is refused as absurd (not a PX4 rule; a SITL guard).
MAX_POSITION = 1000.0  # m, any local NED component
MAX_SPEED = 50.0  # m/s, norm
MAX_ACCEL = 100.0  # m/s^2, norm
MAX_RATE = 35.0  # rad/s (~2000 deg/s), body rate or yaw rate
MAX_YAW = 1000.0  # rad; finite yaws are wrapped, beyond this they are refused

_NAN3 = (NAN, NAN, NAN)


def _i(x: float, default: int, lo: int, hi: int) -> int:
    """Round a float into an integer field, NaN -> default, clamped to [lo, hi]."""
    if x != x or x in (math.inf, -math.inf):
        return default
    v = round(x)
    return lo if v < lo else min(v, hi)


def _pct(frac: float) -> int:
    """Fraction -> MAVLink battery percent (PX4 rounds up), -1 = unknown."""
    if not _isfinite(frac):
        return -1
    return _i(math.ceil(frac * 100.0), -1, 0, 100)


_F32_MAX = 3.4028234663852886e38
_INT_LIMITS = {
    "uint8_t": (0, 255),
    "int8_t": (-128, 127),
    "uint16_t": (0, 65535),
    "int16_t": (-32768, 32767),
    "uint32_t": (0, 2**32 - 1),
    "int32_t": (-(2**31), 2**31 - 1),
    "uint64_t": (0, 2**64 - 1),
    "int64_t": (-(2**63), 2**63 - 1),
}


def _clamp_fields(msg) -> None:
    """Bring every field of ``msg`` into its wire type's range (float32 or intN)."""
    for name, ftype in zip(msg.fieldnames, msg.fieldtypes):
        v = getattr(msg, name)
        if ftype == "float":

            def f(x):
                return x if not _isfinite(x) else max(-_F32_MAX, min(_F32_MAX, x))
        elif ftype in _INT_LIMITS:
            lo, hi = _INT_LIMITS[ftype]

            def f(x, lo=lo, hi=hi):
                return min(hi, max(lo, int(x))) if _isfinite(float(x)) else 0
        else:
            continue
        setattr(msg, name, [f(x) for x in v] if isinstance(v, (list, tuple)) else f(v))
