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


#: Every parameter a simulated vehicle has, in PARAM_REQUEST_LIST order: names, types,
#: defaults and ranges as PX4 v1.15 defines them (the file is named per group: under
#: PX4-Autopilot's src/), except MAV_TYPE (2, as the quadrotor airframe file sets it)
#: and the ``MFM_*`` parameters, which are mavform's own. PX4 stores what PARAM_SET
#: sends without clamping (``mavlink/mavlink_parameters.cpp``); its modules constrain a
#: value where they use it. So does this store: :meth:`ParamStore.raw` is what was set
#: and what PARAM_VALUE reports, ``store[name]`` the value clamped to [min, max].
DEFINITIONS: tuple[ParamDef, ...] = (
    # modules/mavlink/mavlink_params.c
    _d("MAV_SYS_ID", INT32, 1, 1, 250, "MAVLink system id of this vehicle (reboot)"),
    _d("MAV_TYPE", INT32, 2, 0, 22, "MAV_TYPE: 2 = quadrotor (set by the airframe)"),
    _d("MAV_FWDEXTSP", INT32, 1, 0, 1, "Forward external setpoint messages"),
    # modules/navigator/mission_params.c, rtl_params.c, geofence_params.c
    _d("MIS_TAKEOFF_ALT", REAL32, 2.5, 0.0, 10000.0, "Takeoff altitude above home (m)"),
    _d("RTL_RETURN_ALT", REAL32, 60.0, 0.0, 150.0, "Return: climb to this height above home first (m)"),
    _d("RTL_DESCEND_ALT", REAL32, 30.0, 2.0, 100.0, "Return: descend to this height above home before landing (m)"),
    _d("RTL_LAND_DELAY", REAL32, 0.0, -1.0, 300.0, "Return: wait this long before landing (s); -1 = stay"),
    _d("NAV_ACC_RAD", REAL32, 10.0, 0.05, 200.0, "Mission: default acceptance radius (m)"),
    _d("GF_ACTION", INT32, 2, 0, 5, "Geofence action: 0 none, 1 warn, 2 hold, 3 return, 4 terminate, 5 land"),
    _d("GF_MAX_HOR_DIST", REAL32, 0.0, 0.0, 10000.0, "Geofence radius around home (m), 0 = off"),
    _d("GF_MAX_VER_DIST", REAL32, 0.0, 0.0, 10000.0, "Geofence height above home (m), 0 = off"),
    # modules/mc_pos_control/multicopter_*_params.c
    _d("MPC_XY_CRUISE", REAL32, 5.0, 3.0, 20.0, "Horizontal cruise speed in auto modes (m/s)"),
    _d("MPC_XY_VEL_MAX", REAL32, 12.0, 0.0, 20.0, "Horizontal velocity limit (m/s)"),
    _d("MPC_Z_VEL_MAX_UP", REAL32, 3.0, 0.5, 8.0, "Ascent velocity limit (m/s)"),
    _d("MPC_Z_VEL_MAX_DN", REAL32, 1.5, 0.5, 4.0, "Descent velocity limit (m/s)"),
    _d("MPC_ACC_HOR", REAL32, 3.0, 2.0, 15.0, "Horizontal acceleration limit in auto modes (m/s^2)"),
    _d("MPC_ACC_UP_MAX", REAL32, 4.0, 2.0, 15.0, "Upward acceleration limit (m/s^2)"),
    _d("MPC_ACC_DOWN_MAX", REAL32, 3.0, 2.0, 15.0, "Downward acceleration limit (m/s^2)"),
    _d("MPC_TILTMAX_AIR", REAL32, 45.0, 20.0, 89.0, "Maximum tilt in the air (deg)"),
    _d("MPC_YAWRAUTO_MAX", REAL32, 45.0, 5.0, 360.0, "Yaw rate limit in auto modes (deg/s)"),
    _d("MPC_LAND_SPEED", REAL32, 0.7, 0.6, 10.0, "Landing descent speed (m/s)"),
    _d("MPC_TKO_SPEED", REAL32, 1.5, 1.0, 5.0, "Takeoff climb speed (m/s)"),
    # modules/commander/commander_params.c
    _d("COM_OF_LOSS_T", REAL32, 1.0, 0.0, 60.0, "Offboard signal lost after this long (s)"),
    _d("COM_OBL_RC_ACT", INT32, 0, 0, 7, "Offboard loss action: 0 position, 1 altitude, 2 manual, "
                                          "3 return, 4 land, 5 hold, 6 terminate, 7 disarm"),
    _d("COM_FAIL_ACT_T", REAL32, 5.0, 0.0, 25.0, "Hold this long before a failsafe action (s)"),
    _d("COM_POS_FS_DELAY", INT32, 1, 1, 100, "Position checks failed this long before failsafes act (s)"),
    _d("COM_DISARM_PRFLT", REAL32, 10.0, -1.0, 1000.0, "Auto-disarm when armed without takeoff (s), <= 0 off"),
    _d("COM_DISARM_LAND", REAL32, 2.0, -1.0, 1000.0, "Auto-disarm after landing (s), <= 0 off"),
    _d("COM_LOW_BAT_ACT", INT32, 0, 0, 3, "Low-battery action: 0 warn, 1 return (deprecated), 2 land, "
                                           "3 return then land"),
    _d("COM_RC_IN_MODE", INT32, 3, 0, 4, "RC input: 0 RC, 1 joystick, 2 both, 3 first seen, 4 none"),
    _d("COM_RC_OVERRIDE", INT32, 1, 0, 3, "Sticks take over: bit 0 auto modes, bit 1 offboard"),
    _d("COM_RCL_EXCEPT", INT32, 0, 0, 31, "No RC-loss failsafe in: bit 0 mission, 1 hold, 2 offboard"),
    _d("NAV_DLL_ACT", INT32, 0, 0, 6, "GCS link loss action: 0 off, 1 hold, 2 return, 3 land, "
                                       "5 terminate, 6 disarm"),
    _d("NAV_RCL_ACT", INT32, 2, 1, 6, "RC loss action: 1 hold, 2 return, 3 land, 5 terminate, 6 disarm"),
    _d("COM_DL_LOSS_T", INT32, 10, 5, 300, "GCS link lost after this long (s)"),
    # lib/battery/battery_params_common.c, module.yaml
    _d("BAT_LOW_THR", REAL32, 0.15, 0.12, 0.4, "Low battery threshold (fraction)"),
    _d("BAT_CRIT_THR", REAL32, 0.07, 0.05, 0.1, "Critical battery threshold (fraction)"),
    _d("BAT_EMERGEN_THR", REAL32, 0.05, 0.03, 0.07, "Emergency battery threshold (fraction)"),
    _d("BAT1_CAPACITY", REAL32, -1.0, -1.0, 100000.0, "Battery capacity (mAh), -1 = from voltage"),
    # modules/ekf2/module.yaml
    _d("EKF2_EV_CTRL", INT32, 15, 0, 15, "External vision use: bit 0 hpos, 1 vpos, 2 vel, 3 yaw"),
    _d("EKF2_HGT_REF", INT32, 1, 0, 3, "Height reference: 0 baro, 1 GPS, 2 range, 3 vision (reboot)"),
    _d("EKF2_EV_DELAY", REAL32, 0.0, 0.0, 300.0, "Vision delay behind its time stamp (ms, reboot)"),
    _d("EKF2_EVP_NOISE", REAL32, 0.1, 0.01, 10.0, "Vision position noise floor (m)"),
    _d("EKF2_EVA_NOISE", REAL32, 0.1, 0.05, 10.0, "Vision angle noise floor (rad)"),
    _d("EKF2_EV_NOISE_MD", INT32, 0, 0, 1, "0 = the message's covariance (floored), 1 = EVP/EVA_NOISE"),
    _d("EKF2_EVP_GATE", REAL32, 5.0, 1.0, 20.0, "Vision position innovation gate (SD)"),
    _d("EKF2_NOAID_TOUT", INT32, 5000000, 500000, 10000000,
       "Local position valid this long without aiding (us)"),
    # mavform's own
    _d("MFM_CTRL_INT", INT32, 0, 0, 1, "mavform: LQR with integral action (1) or plain (0)"),
    _d("MFM_INT_GATE", REAL32, 0.25, 0.01, 5.0, "mavform: integrator gate on |z error| (m)"),
    _d("MFM_DITHER", INT32, 1, 0, 1, "mavform: error-diffusion rounding of motor commands"),
    _d("MFM_EXT_CTRL", INT32, 1, 0, 1, "mavform: accept SET_ACTUATOR_CONTROL_TARGET motors (non-PX4 >= 1.14)"),
    _d("MFM_EXT_TOUT", REAL32, 0.1, 0.01, 2.0, "mavform: actuator-control timeout before fallback (s)"),
)

#: What a MOCAP-only vehicle needs set, as a PX4 airframe file for it would
#: (``mavform sitl --vision external`` applies and prints them; docs/real-drone.md
#: tells a lab to set exactly these): vision as the height reference, its latency,
#: a landing when the ground station stops streaming (after COM_FAIL_ACT_T in Hold),
#: no RC, and a return that stays inside a room.
EXTERNAL_VISION_PARAMS: dict[str, float] = {
    "EKF2_HGT_REF": 3,          # vision
    "EKF2_EV_DELAY": 10.0,      # ms: MOCAP capture -> station (measure: mavform analyze)
    "COM_OBL_RC_ACT": 4,        # offboard loss: land
    "COM_RC_IN_MODE": 4,        # no RC: no RC-loss failsafe, no stick arming
    "RTL_RETURN_ALT": 1.5,      # m above home: a MOCAP room's ceiling
    "RTL_DESCEND_ALT": 2.0,     # m (PX4's minimum)
}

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
        self._raw: dict[str, float] = dict(self._values)
        #: The values in force as read (int for INT32): one dict lookup per read, the
        #: commander reads ~40 a cycle.
        self._typed: dict = {d.name: self._as_type(d, d.default) for d in DEFINITIONS}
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

    @staticmethod
    def _as_type(d, v: float):
        return int(v) if d.type == INT32 else v

    def __getitem__(self, name: str):
        return self._typed[name]

    def __len__(self) -> int:
        return len(DEFINITIONS)

    def raw(self, name: str):
        """The value as set (PARAM_VALUE reports it; PX4 does not clamp)."""
        v = self._raw[name]
        return int(v) if _BY_NAME[name].type == INT32 else v

    def set(self, name: str, value: float) -> float:
        """Set ``name`` to ``value``; returns the value in force (clamped to its range,
        as the module using it would). :meth:`raw` keeps the value as given.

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
        old_raw = self._raw[name]
        self._raw[name] = v
        v = min(max(v, d.min), d.max)
        old = self._values[name]
        self._values[name] = v
        self._typed[name] = self._as_type(d, v)
        if v != old or self._raw[name] != old_raw:
            for cb in self._callbacks:
                cb(name, v)
        return self[name]

    def on_change(self, callback: Callable[[str, float], None]) -> None:
        self._callbacks.append(callback)
