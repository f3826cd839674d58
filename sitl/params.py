"""Vehicle parameters: PX4's names where PX4 has one, typed as PX4 types them.

A :class:`ParamStore` is kept per vehicle for the run. MAVLink carries every value
in a float field; INT32 values travel *bytewise* (the int's four bytes read as a
float32), as PX4 and MAVSDK do (see :func:`encode_value` / :func:`decode_value`).
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass
from typing import Callable

REAL32 = "REAL32"
INT32 = "INT32"

#: MAV_PARAM_TYPE values.
MAV_PARAM_TYPE = {INT32: 6, REAL32: 9}


@dataclass(frozen=True)
class ParamDef:
    name: str
    type: str
    default: float
    min: float
    max: float
    description: str


def _d(name, type_, default, lo, hi, desc):
    return ParamDef(name, type_, default, lo, hi, desc)


#: Every parameter a simulated vehicle has, in PARAM_REQUEST_LIST order.
DEFINITIONS: tuple[ParamDef, ...] = (
    _d("MAV_SYS_ID", INT32, 1, 1, 250, "MAVLink system id of this vehicle"),
    _d("MAV_TYPE", INT32, 2, 0, 30, "MAV_TYPE: 2 = quadrotor"),
    _d("MAV_FWDEXTSP", INT32, 1, 0, 1, "Accept external setpoints (SET_POSITION_TARGET_*)"),
    _d("MIS_TAKEOFF_ALT", REAL32, 2.5, 0.0, 80.0, "Takeoff altitude above home (m)"),
    _d("RTL_RETURN_ALT", REAL32, 60.0, 0.0, 150.0, "Return altitude (m); clamped to the geofence indoors"),
    _d("MPC_XY_CRUISE", REAL32, 5.0, 0.5, 20.0, "Horizontal cruise speed in auto modes (m/s)"),
    _d("MPC_XY_VEL_MAX", REAL32, 2.0, 0.1, 20.0, "Horizontal velocity limit of the position controller (m/s)"),
    _d("MPC_Z_VEL_MAX_UP", REAL32, 1.0, 0.1, 8.0, "Ascent velocity limit (m/s)"),
    _d("MPC_Z_VEL_MAX_DN", REAL32, 1.0, 0.1, 4.0, "Descent velocity limit (m/s)"),
    _d("MPC_ACC_HOR", REAL32, 2.0, 0.2, 15.0, "Horizontal acceleration limit (m/s^2)"),
    _d("MPC_ACC_UP_MAX", REAL32, 2.0, 0.2, 15.0, "Upward acceleration limit (m/s^2)"),
    _d("MPC_ACC_DOWN_MAX", REAL32, 2.0, 0.2, 15.0, "Downward acceleration limit (m/s^2)"),
    _d("MPC_TILTMAX_AIR", REAL32, 35.0, 5.0, 89.0, "Maximum tilt in the air (deg)"),
    _d("MPC_YAWRAUTO_MAX", REAL32, 60.0, 5.0, 360.0, "Yaw rate limit of setpoint shaping (deg/s)"),
    _d("MPC_LAND_SPEED", REAL32, 0.5, 0.1, 2.0, "Landing descent speed (m/s)"),
    _d("MPC_TKO_SPEED", REAL32, 1.0, 0.2, 5.0, "Takeoff climb speed (m/s)"),
    _d("COM_OF_LOSS_T", REAL32, 1.0, 0.0, 60.0, "Offboard signal loss timeout (s)"),
    _d("COM_OBL_RC_ACT", INT32, 0, 0, 7, "Offboard loss action: 0 position(hold), 1 altitude, 2 manual, "
                                          "3 return, 4 land, 5 hold, 6 terminate, 7 disarm"),
    _d("COM_FAIL_HOLD_T", REAL32, 5.0, 0.0, 60.0, "Hold this long after a failsafe before landing (s)"),
    _d("COM_POS_FS_DELAY", REAL32, 1.0, 0.1, 10.0, "Hold on the IMU this long after position loss (s)"),
    _d("COM_DISARM_PRFLT", REAL32, 10.0, -1.0, 20.0, "Auto-disarm when armed without takeoff (s)"),
    _d("COM_DISARM_LAND", REAL32, 2.0, -1.0, 20.0, "Auto-disarm after landing (s)"),
    _d("COM_LOW_BAT_ACT", INT32, 3, 0, 3, "Low-battery action: 0 warn, 2 land, 3 return then land"),
    _d("BAT_LOW_THR", REAL32, 0.15, 0.12, 0.5, "Low battery threshold (fraction)"),
    _d("BAT_CRIT_THR", REAL32, 0.07, 0.05, 0.5, "Critical battery threshold (fraction)"),
    _d("BAT_CAPACITY", REAL32, 2200.0, 100.0, 100000.0, "Battery capacity (mAh)"),
    _d("GF_ACTION", INT32, 2, 0, 5, "Geofence action: 0 none, 1 warn, 2 hold, 3 return, 4 terminate, 5 land"),
    _d("GF_MAX_HOR_DIST", REAL32, 0.0, 0.0, 10000.0, "Geofence radius from home (m), 0 = off"),
    _d("GF_MAX_VER_DIST", REAL32, 0.0, 0.0, 10000.0, "Geofence height above home (m), 0 = off"),
    _d("EKF2_EV_CTRL", INT32, 15, 0, 15, "External vision use: bit 0 hpos, 1 vpos, 2 vel, 3 yaw"),
    _d("EKF2_HGT_REF", INT32, 3, 0, 3, "Height reference: 0 baro, 1 GPS, 2 range, 3 vision"),
    _d("EKF2_EV_DELAY", REAL32, 10.0, 0.0, 300.0, "Vision measurement delay relative to the IMU (ms)"),
    _d("EKF2_EVP_NOISE", REAL32, 0.1, 0.01, 10.0, "Minimum vision position noise (m)"),
    _d("EKF2_EVA_NOISE", REAL32, 0.1, 0.05, 0.5, "Minimum vision angle noise (rad)"),
    _d("EKF2_EV_NOISE_MD", INT32, 0, 0, 1, "0 = use the message's covariance, 1 = use EVP/EVA_NOISE"),
    _d("EKF2_EVP_GATE", REAL32, 5.0, 1.0, 20.0, "Vision position innovation gate (SD)"),
    _d("EKF2_EV_TOUT", REAL32, 0.3, 0.05, 5.0, "Vision timeout: local position invalid after (s)"),
    _d("MFM_CTRL_INT", INT32, 0, 0, 1, "mavform: LQR with integral action (1) or plain (0)"),
    _d("MFM_INT_GATE", REAL32, 0.25, 0.01, 5.0, "mavform: integrator gate on |z error| (m)"),
    _d("MFM_DITHER", INT32, 1, 0, 1, "mavform: error-diffusion rounding of motor commands"),
    _d("MFM_EXT_CTRL", INT32, 1, 0, 1, "mavform: accept SET_ACTUATOR_CONTROL_TARGET motors (non-PX4 >= 1.14)"),
    _d("MFM_EXT_TOUT", REAL32, 0.1, 0.01, 2.0, "mavform: actuator-control timeout before fallback (s)"),
)

_BY_NAME = {d.name: d for d in DEFINITIONS}


def encode_value(value: float, type_: str) -> float:
    """The float to put in PARAM_VALUE.param_value (bytewise for INT32)."""
    if type_ == INT32:
        return struct.unpack("<f", struct.pack("<i", int(value)))[0]
    return float(value)


def decode_value(raw: float, type_: str) -> float:
    """The value carried by a PARAM_SET float field (bytewise for INT32)."""
    if type_ == INT32:
        return float(struct.unpack("<i", struct.pack("<f", raw))[0])
    return float(raw)


class ParamStore:
    """Typed parameters of one vehicle, with change callbacks.

    Values are read with ``store["NAME"]`` (int for INT32, float for REAL32).
    """

    def __init__(self, overrides: dict | None = None):
        self._values: dict[str, float] = {d.name: d.default for d in DEFINITIONS}
        self._callbacks: list[Callable[[str, float], None]] = []
        for k, v in (overrides or {}).items():
            self.set(k, v)

    @property
    def names(self) -> list[str]:
        return [d.name for d in DEFINITIONS]

    def definition(self, name: str) -> ParamDef | None:
        return _BY_NAME.get(name)

    def index(self, name: str) -> int:
        return self.names.index(name)

    def __contains__(self, name: str) -> bool:
        return name in _BY_NAME

    def __getitem__(self, name: str):
        d = _BY_NAME[name]
        v = self._values[name]
        return int(v) if d.type == INT32 else v

    def __len__(self) -> int:
        return len(DEFINITIONS)

    def set(self, name: str, value: float) -> float:
        """Set ``name`` to ``value`` (clamped to its range); returns the value kept.

        Raises ValueError for an unknown name or a non-finite value.
        """
        d = _BY_NAME.get(name)
        if d is None:
            raise ValueError(f"unknown parameter {name!r}")
        try:
            v = float(value)
        except (TypeError, ValueError):
            raise ValueError(f"parameter {name}: not a number: {value!r}") from None
        if not math.isfinite(v):
            raise ValueError(f"parameter {name}: value must be finite, got {value!r}")
        if d.type == INT32:
            v = float(int(round(v)))
        v = min(max(v, d.min), d.max)
        old = self._values[name]
        self._values[name] = v
        if v != old:
            for cb in self._callbacks:
                cb(name, v)
        return self[name]

    def on_change(self, callback: Callable[[str, float], None]) -> None:
        self._callbacks.append(callback)
