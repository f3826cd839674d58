"""Telemetry streams: PX4's rate profiles, the schedule, MESSAGE_INTERVAL, every builder."""

from __future__ import annotations

import math
from math import isfinite as _isfinite
from typing import Any

from pymavlink.dialects.v20 import common as _M

from mavform.core import rotations
from mavform.core.px4modes import custom_mode
from sitl.api import NAN, MainMode, Result, VehicleStatus
from sitl.autopilot.fields import _INT32_MAX, _i, _pct
from sitl.autopilot.identity import (
    _F_ARMED,
    _F_AUTO,
    _F_CUSTOM,
    _F_GUIDED,
    _F_MANUAL,
    _F_STABILIZE,
    FLIGHT_SW_VERSION,
    MAV_AUTOPILOT_PX4,
    MAV_TYPE_QUADROTOR,
    PX4_CAPABILITIES,
)
from sitl.autopilot.receiver import _Link
from sitl.geo import EARTH_RADIUS
from sitl.timesync import ns

HEARTBEAT = 0
SYS_STATUS = 1
GPS_RAW_INT = 24
ATTITUDE = 30
ATTITUDE_QUATERNION = 31
LOCAL_POSITION_NED = 32
GLOBAL_POSITION_INT = 33
SERVO_OUTPUT_RAW = 36
VFR_HUD = 74
POSITION_TARGET_LOCAL_NED = 85
HIGHRES_IMU = 105
TIMESYNC = 111
BATTERY_STATUS = 147
AUTOPILOT_VERSION = 148
HOME_POSITION = 242
EXTENDED_SYS_STATE = 245
ODOMETRY = 331
GPS_GLOBAL_ORIGIN = 49

#: Streams start (and re-start after SET_MESSAGE_INTERVAL) on this time grid (s), so
#: that the 100/50/10/5/1 Hz ones are due together, on the vehicle's 10 ms commander
#: ticks (PX4's mavlink module quantises them to its own loop in the same way).
STREAM_GRID = 0.010


def _on_grid(t: float) -> float:
    """``t`` (s) rounded up to the next multiple of :data:`STREAM_GRID`."""
    return math.ceil(t / STREAM_GRID - 1e-6) * STREAM_GRID


#: PX4 ``configure_streams_to_default`` MAVLINK_MODE_ONBOARD (v1.16), Hz.
#: GPS_RAW_INT is "unlimited" in PX4 (sent on every GPS update); 10 Hz here.
ONBOARD_RATES: dict[int, float] = {
    HEARTBEAT: 1.0,
    SYS_STATUS: 5.0,
    EXTENDED_SYS_STATE: 5.0,
    ATTITUDE: 100.0,
    ATTITUDE_QUATERNION: 50.0,
    LOCAL_POSITION_NED: 30.0,
    GLOBAL_POSITION_INT: 50.0,
    HOME_POSITION: 0.5,
    BATTERY_STATUS: 0.5,
    ODOMETRY: 30.0,
    POSITION_TARGET_LOCAL_NED: 10.0,
    HIGHRES_IMU: 50.0,
    GPS_RAW_INT: 10.0,
    TIMESYNC: 10.0,
    VFR_HUD: 10.0,
    SERVO_OUTPUT_RAW: 10.0,
    GPS_GLOBAL_ORIGIN: 1.0,
}

#: MAVLINK_MODE_NORMAL (v1.16) with the SITL ``px4-rc.mavlink`` overrides on the
#: GCS link (50 Hz POSITION_TARGET_LOCAL_NED, LOCAL_POSITION_NED,
#: GLOBAL_POSITION_INT, ATTITUDE, ATTITUDE_QUATERNION, SERVO_OUTPUT_RAW), Hz.
NORMAL_RATES: dict[int, float] = {
    HEARTBEAT: 1.0,
    SYS_STATUS: 1.0,
    EXTENDED_SYS_STATE: 1.0,
    ATTITUDE: 50.0,
    ATTITUDE_QUATERNION: 50.0,
    LOCAL_POSITION_NED: 50.0,
    GLOBAL_POSITION_INT: 50.0,
    HOME_POSITION: 0.5,
    BATTERY_STATUS: 0.5,
    POSITION_TARGET_LOCAL_NED: 50.0,
    GPS_RAW_INT: 5.0,
    VFR_HUD: 4.0,
    SERVO_OUTPUT_RAW: 50.0,
    GPS_GLOBAL_ORIGIN: 1.0,
}

#: PX4's MAVLINK_MODE_MINIMAL (the streams of it this SITL has), Hz: enough for
#: MAVSDK/QGC to connect and show health, for large co-simulations.
MINIMAL_RATES: dict[int, float] = {
    HEARTBEAT: 1.0,
    SYS_STATUS: 0.1,
    EXTENDED_SYS_STATE: 0.1,
    ATTITUDE: 10.0,
    GLOBAL_POSITION_INT: 5.0,
    GPS_RAW_INT: 0.5,
    HOME_POSITION: 0.1,
    VFR_HUD: 1.0,
}

PROFILES = {"onboard": ONBOARD_RATES, "normal": NORMAL_RATES, "minimal": MINIMAL_RATES}

#: Stream message id -> the Autopilot method that builds it.
_BUILDER_NAMES = {
    HEARTBEAT: "_b_heartbeat",
    SYS_STATUS: "_b_sys_status",
    EXTENDED_SYS_STATE: "_b_extended_sys_state",
    ATTITUDE: "_b_attitude",
    ATTITUDE_QUATERNION: "_b_attitude_quaternion",
    LOCAL_POSITION_NED: "_b_local_position_ned",
    GLOBAL_POSITION_INT: "_b_global_position_int",
    HOME_POSITION: "_b_home_position",
    BATTERY_STATUS: "_b_battery_status",
    ODOMETRY: "_b_odometry",
    POSITION_TARGET_LOCAL_NED: "_b_position_target_local_ned",
    HIGHRES_IMU: "_b_highres_imu",
    GPS_RAW_INT: "_b_gps_raw_int",
    TIMESYNC: "_b_timesync",
    VFR_HUD: "_b_vfr_hud",
    SERVO_OUTPUT_RAW: "_b_servo_output_raw",
    AUTOPILOT_VERSION: "_b_autopilot_version",
    GPS_GLOBAL_ORIGIN: "_b_gps_global_origin",
}

_NAN21 = (NAN,) * 21
_MAG_NED = (0.21, 0.015, 0.43)  # gauss, a plausible Zurich field for HIGHRES_IMU


class Streams:
    """The telemetry a link streams (a part of :class:`sitl.autopilot.Autopilot`)."""

    def rate(self, link: str, msgid: int) -> float:
        """Current rate (Hz) of stream ``msgid`` on ``link``; 0 = off."""
        e = self._links[link].sched.get(msgid)
        return 0.0 if e is None else 1.0 / e[1]

    def set_rate(self, link: str, msgid: int, hz: float | None) -> None:
        """Set a stream rate (Hz); ``None`` restores the link default, 0 stops it."""
        L = self._links[link]
        if hz is None:
            hz = L.defaults.get(msgid, 0.0)
        self._set_interval(L, msgid, 0.0 if hz <= 0 else 1.0 / hz)

    def _status(self) -> VehicleStatus:
        st = self._st
        if st is None:
            st = self._st = self.vehicle.status()
        return st

    def _run_streams(self, t: float) -> None:
        cache: dict[int, Any] = {}
        builders = self._builders
        nxt_min = math.inf
        teps = t + 1e-9
        for L in self._linklist:
            if L.next_due > teps:
                nxt_min = min(nxt_min, L.next_due)
                continue
            link_min = math.inf
            for mid, e in L.sched.items():
                due = e[0]
                if due is None:
                    due = e[0] = _on_grid(t)
                if due <= teps:
                    msg = cache.get(mid, cache)
                    if msg is cache:
                        b = builders.get(mid)
                        msg = None
                        if b is not None:
                            try:
                                msg = b(self, t)
                            except Exception as exc:
                                self._error(exc)
                        cache[mid] = msg
                    if msg is not None:
                        self._emit(L, msg)
                    due += e[1]
                    if due <= teps:
                        due = t + e[1]
                    e[0] = due
                link_min = min(link_min, due)
            if L.param_next is not None:
                if L.param_due <= teps:
                    self._param_stream(L, t)
                if L.param_next is not None and L.param_due < link_min:
                    link_min = L.param_due
            L.next_due = link_min
            nxt_min = min(nxt_min, link_min)
        self._next_due = nxt_min

    def _set_interval(self, L: _Link, msgid: int, interval: float) -> None:
        if interval <= 0:
            L.sched.pop(msgid, None)
        else:
            e = L.sched.get(msgid)
            if e is None:
                L.sched[msgid] = [None, interval]
            else:
                e[1] = interval
                if e[0] is not None and e[0] > self._last_t + interval:
                    e[0] = _on_grid(self._last_t + interval)
        L.next_due = -math.inf
        self._next_due = -math.inf

    def _cmd_set_message_interval(self, L, p) -> int:
        mid = _i(p[0], -1, -1, 0xFFFFFF)
        for extra in (p[2], p[3], p[6]):
            if _isfinite(extra) and int(extra + 0.5) != 0:
                return Result.FAILED  # PX4: param3/4 and response target unsupported
        if mid == HEARTBEAT or mid <= 0 or mid not in _M.mavlink_map:
            return Result.FAILED
        iv = p[1]
        if iv in (math.inf, -math.inf):
            return Result.DENIED  # an infinite interval is not a rate (NaN = default, below)
        if iv < -0.00001:
            self._set_interval(L, mid, 0.0)
        elif iv > 0.00001:
            self._set_interval(L, mid, max(iv, 1.0) * 1e-6)
        else:  # 0 or NaN: default rate
            hz = L.defaults.get(mid, 0.0)
            self._set_interval(L, mid, 0.0 if hz <= 0 else 1.0 / hz)
        return Result.ACCEPTED

    def _cmd_get_message_interval(self, L, p, src, comp, cmd) -> None:
        """ACK, then MESSAGE_INTERVAL: the stream's interval (us), -1 if off, 0 if unknown."""
        mid = _i(p[0], -1, -1, 0xFFFFFF)
        e = L.sched.get(mid)
        if mid in self._builders or mid in L.defaults:
            interval = -1 if e is None else round(e[1] * 1e6)
        else:
            interval = 0
        self._ack(L, cmd, Result.ACCEPTED, src, comp)
        if 0 <= mid <= 0xFFFF:
            self._emit(L, _M.MAVLink_message_interval_message(mid, interval))

    # ------------------------------------------------------------------ builders
    # Each returns a pymavlink message or None (nothing to report now).

    def _armable(self, st: VehicleStatus) -> bool:
        """PREARM_CHECK health: ``status.armable`` if the vehicle reports it, else
        ``vehicle.arming_check()`` ('' = armable) if it has one, else a heuristic."""
        a = getattr(st, "armable", None)
        if a is not None:
            return bool(a)
        check = getattr(self.vehicle, "arming_check", None)
        if check is not None:
            try:
                return not check()
            except Exception as exc:
                self._error(exc)
                return False
        if not (st.sensors_healthy and st.att_valid) or st.crashed:
            return False
        return bool(st.pos_valid) or st.main_mode in (
            MainMode.MANUAL,
            MainMode.STABILIZED,
            MainMode.ACRO,
            MainMode.ALTCTL,
        )

    def _b_heartbeat(self, t: float):
        st = self._status()
        main, sub = int(st.main_mode), int(st.sub_mode)
        base = _F_CUSTOM
        if st.armed:
            base |= _F_ARMED
        if main == MainMode.AUTO:
            base |= _F_AUTO | _F_GUIDED | _F_STABILIZE
        elif main in (MainMode.MANUAL, MainMode.ALTCTL, MainMode.POSCTL, MainMode.STABILIZED):
            base |= _F_MANUAL | _F_STABILIZE
        elif main == MainMode.ACRO:
            base |= _F_MANUAL
        elif main == MainMode.OFFBOARD:
            base |= _F_STABILIZE
        return _M.MAVLink_heartbeat_message(
            MAV_TYPE_QUADROTOR,
            MAV_AUTOPILOT_PX4,
            base,
            custom_mode(main, sub),
            _i(float(st.system_status), 0, 0, 8),
            3,
        )

    def _b_sys_status(self, t: float):
        st = self._status()
        S = _M
        sensors = (
            S.MAV_SYS_STATUS_SENSOR_3D_GYRO
            | S.MAV_SYS_STATUS_SENSOR_3D_ACCEL
            | S.MAV_SYS_STATUS_SENSOR_3D_MAG
            | S.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
        )
        # The position source PX4 reports: its GPS (MAVSDK's is_global_position_ok), or
        # external vision (is_local_position_ok only: no global-position bit exists).
        pos = S.MAV_SYS_STATUS_SENSOR_GPS if st.gps else S.MAV_SYS_STATUS_SENSOR_VISION_POSITION
        control = (
            S.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
            | S.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
            | S.MAV_SYS_STATUS_SENSOR_YAW_POSITION
            | S.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
            | S.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
            | S.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
        )
        other = (
            S.MAV_SYS_STATUS_AHRS | S.MAV_SYS_STATUS_SENSOR_BATTERY | S.MAV_SYS_STATUS_PREARM_CHECK
        )
        ext = S.MAV_SYS_STATUS_EXTENSION_USED
        present = sensors | pos | control | other | ext
        enabled = sensors | pos | other | ext | (control if st.armed else 0)
        health = ext | control
        if st.sensors_healthy:
            health |= sensors
        if st.att_valid:
            health |= S.MAV_SYS_STATUS_AHRS
        if st.pos_valid:
            health |= pos
        rem = float(st.battery_remaining)
        if rem != rem or rem > self._param("BAT_CRIT_THR", 0.07):
            health |= S.MAV_SYS_STATUS_SENSOR_BATTERY
        if self._armable(st):
            health |= S.MAV_SYS_STATUS_PREARM_CHECK
        return _M.MAVLink_sys_status_message(
            present,
            enabled,
            health,
            0,
            _i(float(st.battery_voltage) * 1000.0, 65535, 0, 65534),
            _i(float(st.battery_current) * 100.0, -1, -1, 32767),
            _pct(rem),
            0,
            min(self.bad_frames, 65535),
            0,
            0,
            0,
            0,
            0,
            0,
            0,
        )

    def _b_extended_sys_state(self, t: float):
        st = self._status()
        return _M.MAVLink_extended_sys_state_message(0, _i(float(st.landed_state), 0, 0, 4))

    def _b_attitude(self, t: float):
        st = self._status()
        if not st.att_valid:
            return None
        yaw, pitch, roll = st.euler
        p, q, r = st.rates
        return _M.MAVLink_attitude_message(int(t * 1000.0) & 0xFFFFFFFF, roll, pitch, yaw, p, q, r)

    def _b_attitude_quaternion(self, t: float):
        st = self._status()
        if not st.att_valid:
            return None
        w, x, y, z = st.quat
        p, q, r = st.rates
        return _M.MAVLink_attitude_quaternion_message(
            int(t * 1000.0) & 0xFFFFFFFF, w, x, y, z, p, q, r, (0.0, 0.0, 0.0, 0.0)
        )

    def _b_local_position_ned(self, t: float):
        st = self._st
        if st is None and self._local is not None:
            valid, (x, y, z), (vx, vy, vz) = self._local()
            if not valid:
                return None
        else:
            st = self._status()
            if not st.pos_valid:
                return None
            x, y, z = st.pos
            vx, vy, vz = st.vel
        return _M.MAVLink_local_position_ned_message(
            int(t * 1000.0) & 0xFFFFFFFF, x, y, z, vx, vy, vz
        )

    def _geo(self, st: VehicleStatus, n: float, e: float, d: float) -> tuple[int, int, int]:
        """Local NED -> (lat 1e7 deg, lon 1e7 deg, alt mm AMSL), flat earth, clamped."""
        g = self._geo_cache
        if g is None or g[0] != st.origin:
            lat0, lon0, alt0 = st.origin
            klat = math.degrees(1.0 / EARTH_RADIUS) * 1e7
            klon = math.degrees(1.0 / (EARTH_RADIUS * math.cos(math.radians(lat0)))) * 1e7
            g = self._geo_cache = (st.origin, lat0 * 1e7, lon0 * 1e7, alt0 * 1000.0, klat, klon)
        _, lat0, lon0, alt0, klat, klon = g
        try:
            lat = round(lat0 + n * klat)
            lon = round(lon0 + e * klon)
            alt = round(alt0 - d * 1000.0)
        except (ValueError, OverflowError):  # NaN/inf in the status
            return (
                _i(lat0 + n * klat, 0, -900000000, 900000000),
                _i(lon0 + e * klon, 0, -1800000000, 1800000000),
                _i(alt0 - d * 1000.0, 0, -_INT32_MAX, _INT32_MAX),
            )
        if not (
            -900000000 <= lat <= 900000000
            and -1800000000 <= lon <= 1800000000
            and -_INT32_MAX <= alt <= _INT32_MAX
        ):
            return (
                min(max(lat, -900000000), 900000000),
                min(max(lon, -1800000000), 1800000000),
                min(max(alt, -_INT32_MAX), _INT32_MAX),
            )
        return lat, lon, alt

    def _b_global_position_int(self, t: float):
        # PX4 sends it only with a valid global position: an origin (GPS, or
        # SET_GPS_GLOBAL_ORIGIN for external vision) and a valid local one.
        st = self._status()
        if not st.pos_valid or st.origin is None:
            return None
        n, e, d = st.pos
        lat, lon, alt = self._geo(st, n, e, d)
        vx, vy, vz = st.vel
        try:
            rel = round((st.home[2] - d) * 1000.0)
            ivx, ivy, ivz = round(vx * 100.0), round(vy * 100.0), round(vz * 100.0)
        except (ValueError, OverflowError):
            rel, ivx, ivy, ivz = 0, 0, 0, 0
        if not (-32768 <= ivx <= 32767 and -32768 <= ivy <= 32767 and -32768 <= ivz <= 32767):
            ivx, ivy, ivz = (min(max(v, -32768), 32767) for v in (ivx, ivy, ivz))
        rel = min(max(rel, -_INT32_MAX), _INT32_MAX)
        hdg = 65535
        if st.att_valid:
            hdg = _i(math.degrees(st.euler[0]) % 360.0 * 100.0, 65535, 0, 35999)
        return _M.MAVLink_global_position_int_message(
            int(t * 1000.0) & 0xFFFFFFFF, lat, lon, alt, rel, ivx, ivy, ivz, hdg
        )

    def _b_home_position(self, t: float):
        # streams/HOME_POSITION.hpp: only while home_position.valid_hpos, i.e. once home
        # has a global position (needs the origin).
        st = self._status()
        if not st.pos_valid or st.origin is None:
            return None
        hn, he, hd = st.home
        lat, lon, alt = self._geo(st, hn, he, hd)
        return _M.MAVLink_home_position_message(
            lat, lon, alt, hn, he, hd, (1.0, 0.0, 0.0, 0.0), 0.0, 0.0, 0.0, int(t * 1e6)
        )

    def _b_battery_status(self, t: float):
        st = self._status()
        rem = float(st.battery_remaining)
        if rem != rem:
            charge = 0
        elif rem <= self._param("BAT_CRIT_THR", 0.07):
            charge = _M.MAV_BATTERY_CHARGE_STATE_CRITICAL
        elif rem <= self._param("BAT_LOW_THR", 0.15):
            charge = _M.MAV_BATTERY_CHARGE_STATE_LOW
        else:
            charge = _M.MAV_BATTERY_CHARGE_STATE_OK
        volts = [_i(float(st.battery_voltage) * 1000.0, 65535, 0, 65534)] + [65535] * 9
        return _M.MAVLink_battery_status_message(
            0,
            _M.MAV_BATTERY_FUNCTION_ALL,
            _M.MAV_BATTERY_TYPE_LIPO,
            32767,
            volts,
            _i(float(st.battery_current) * 100.0, -1, -1, 32767),
            _i(float(st.battery_consumed_mah), -1, -1, _INT32_MAX),
            -1,
            _pct(rem),
            0,
            charge,
            (0, 0, 0, 0),
            0,
            0,
        )

    def _b_odometry(self, t: float):
        st = self._status()
        if not st.pos_valid or not st.att_valid:
            return None
        x, y, z = st.pos
        vx, vy, vz = st.vel
        p, q, r = st.rates
        # PX4: EKF2 odometry, velocity in LOCAL_NED, unknown covariances NaN.
        return _M.MAVLink_odometry_message(
            int(t * 1e6),
            _M.MAV_FRAME_LOCAL_NED,
            _M.MAV_FRAME_LOCAL_NED,
            x,
            y,
            z,
            st.quat,
            vx,
            vy,
            vz,
            p,
            q,
            r,
            _NAN21,
            _NAN21,
            0,
            _M.MAV_ESTIMATOR_TYPE_AUTOPILOT,
            0,
        )

    def _b_gps_global_origin(self, t: float):
        st = self._status()
        if st.origin is None:
            return None
        lat, lon, alt = self._geo(st, 0.0, 0.0, 0.0)
        return _M.MAVLink_gps_global_origin_message(lat, lon, alt, int(t * 1e6))

    def _b_position_target_local_ned(self, t: float):
        st = self._status()
        sp = st.target
        vals = (*sp.pos, *sp.vel, *sp.acc, sp.yaw, sp.yaw_rate)
        mask = 0
        for bit, v in zip((1, 2, 4, 8, 16, 32, 64, 128, 256, 1024, 2048), vals):
            if v != v:
                mask |= bit
        if mask & 0x1FF == 0x1FF:
            return None  # nothing tracked
        return _M.MAVLink_position_target_local_ned_message(
            int(t * 1000.0) & 0xFFFFFFFF, _M.MAV_FRAME_LOCAL_NED, mask, *vals
        )

    def _b_highres_imu(self, t: float):
        st = self._status()
        ax, ay, az = st.accel
        gx, gy, gz = st.gyro
        mx, my, mz = rotations.rotate_inv(st.quat, _MAG_NED) if st.att_valid else _MAG_NED
        alt0 = st.origin[2] if st.origin is not None else 0.0
        alt = alt0 - st.pos[2] if st.pos_valid else alt0
        h = alt if -1000.0 < alt < 40000.0 else 0.0
        press = 1013.25 * (1.0 - 2.25577e-5 * h) ** 5.25588
        return _M.MAVLink_highres_imu_message(
            int(t * 1e6), ax, ay, az, gx, gy, gz, mx, my, mz, press, 0.0, alt, 25.0, 0x1FFF, 0
        )

    def _b_gps_raw_int(self, t: float):
        st = self._status()
        if not st.gps:
            return None       # no GPS receiver: PX4 publishes no GPS_RAW_INT
        if not st.pos_valid or st.origin is None:
            return _M.MAVLink_gps_raw_int_message(
                int(t * 1e6),
                _M.GPS_FIX_TYPE_NO_FIX,
                0,
                0,
                0,
                65535,
                65535,
                65535,
                65535,
                0,
                0,
                0,
                0,
                0,
                0,
                0,
            )
        n, e, d = st.pos
        lat, lon, ialt = self._geo(st, n, e, d)
        vn, ve, _ = st.vel
        gs = math.hypot(vn, ve)
        cog = (
            _i(math.degrees(math.atan2(ve, vn)) % 360.0 * 100.0, 65535, 0, 35999)
            if gs > 0.1
            else 65535
        )
        return _M.MAVLink_gps_raw_int_message(
            int(t * 1e6),
            _M.GPS_FIX_TYPE_3D_FIX,
            lat,
            lon,
            ialt,
            80,
            120,
            _i(gs * 100.0, 65535, 0, 65534),
            cog,
            12,
            ialt,
            300,
            500,
            100,
            0,
            0,
        )

    def _b_timesync(self, t: float):
        return _M.MAVLink_timesync_message(0, ns(t))

    def _b_vfr_hud(self, t: float):
        st = self._status()
        vn, ve, vd = st.vel
        gs = math.hypot(vn, ve)
        hdg = _i(math.degrees(st.euler[0]) % 360.0, 0, 0, 359)
        m = st.motors
        thr = _i(sum(m) / (2.0 * len(m)) if m else 0.0, 0, 0, 100)
        alt = (st.origin[2] if st.origin is not None else 0.0) - st.pos[2]
        return _M.MAVLink_vfr_hud_message(gs, gs, hdg, thr, alt, -vd)

    def _b_servo_output_raw(self, t: float):
        st = self._status()
        pwm = [_i(1000.0 + 5.0 * float(v), 0, 0, 65535) if st.armed else 900 for v in st.motors[:8]]
        pwm += [0] * (8 - len(pwm))
        return _M.MAVLink_servo_output_raw_message(int(t * 1e6) & 0xFFFFFFFF, 0, *pwm)

    def _b_autopilot_version(self, t: float):
        uid = (0x4D46 << 48) | (0x5349 << 32) | self.sysid  # "MFSI" + sysid: non-zero
        return _M.MAVLink_autopilot_version_message(
            PX4_CAPABILITIES,
            FLIGHT_SW_VERSION,
            FLIGHT_SW_VERSION,
            0,
            0,
            list(b"mavform\0"),
            [0] * 8,
            [0] * 8,
            0,
            0,
            uid,
            [0] * 18,
        )
