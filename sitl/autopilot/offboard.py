"""Offboard setpoints: SET_POSITION_TARGET_*, SET_ATTITUDE_TARGET, SET_ACTUATOR_CONTROL_TARGET."""

from __future__ import annotations

import math
from math import isfinite as _isfinite

from pymavlink.dialects.v20 import common as _M

from mavform.core import rotations
from sitl.api import NAN, ActuatorSetpoint, PositionSetpoint, RateSetpoint
from sitl.autopilot.fields import _NAN3, MAX_ACCEL, MAX_POSITION, MAX_RATE, MAX_SPEED, MAX_YAW
from sitl.geo import geodetic_to_ne as _geodetic_to_ne

#: SET_POSITION_TARGET_* fields and their type_mask bits (a set bit: field ignored).
_SP_FIELDS = ((1, "x"), (2, "y"), (4, "z"), (8, "vx"), (16, "vy"), (32, "vz"), (64, "afx"),
              (128, "afy"), (256, "afz"), (1024, "yaw"), (2048, "yaw_rate"))


def _used_fields(m, tm: int, fields) -> tuple:
    """The values of ``fields`` (bit, name) that ``type_mask`` ``tm`` does not mask."""
    return tuple(getattr(m, name) for bit, name in fields if not tm & bit)


class Offboard:
    """Setpoints from an offboard computer (a part of :class:`sitl.autopilot.Autopilot`)."""

    def _takes_setpoint(self, m) -> bool:
        """A SET_POSITION_TARGET_* or SET_ATTITUDE_TARGET is taken when PX4 would forward
        it (MAV_FWDEXTSP = 1) and it is addressed to this vehicle."""
        return self._param("MAV_FWDEXTSP", 1) == 1 and self._for_us(m)

    def _h_set_position_target_local_ned(self, t, L, m):
        if not self._takes_setpoint(m):
            return
        tm = m.type_mask
        frame = m.coordinate_frame
        name = "SET_POSITION_TARGET_LOCAL_NED"
        if frame == _M.MAV_FRAME_LOCAL_NED:
            pos = (NAN if tm & 1 else m.x, NAN if tm & 2 else m.y, NAN if tm & 4 else m.z)
            vel = (NAN if tm & 8 else m.vx, NAN if tm & 16 else m.vy, NAN if tm & 32 else m.vz)
            acc = (
                NAN if tm & 64 else m.afx,
                NAN if tm & 128 else m.afy,
                NAN if tm & 256 else m.afz,
            )
            raw = (pos, vel, acc)
            rotate = None
        elif frame == _M.MAV_FRAME_BODY_NED:
            vel = _NAN3 if tm & 0x38 else (m.vx, m.vy, m.vz)
            acc = _NAN3 if tm & 0x1C0 else (m.afx, m.afy, m.afz)
            raw = (_NAN3, vel, acc)
            rotate = True
        else:
            self._refuse(t, "sp_frame", f"{name} coordinate frame {frame} unsupported")
            return
        yaw = NAN if tm & 1024 else m.yaw
        yaw_rate = NAN if tm & 2048 else m.yaw_rate
        checked = self._check_sp(
            t, name, tm, raw, yaw, yaw_rate, unmasked=self._unmasked_local(tm, frame, m)
        )
        if checked is None:
            return
        pos, vel, acc, yaw, yaw_rate = checked
        if rotate:
            st = self._status()
            q = st.quat
            if not st.att_valid or not all(_isfinite(v) for v in q):
                self._refuse(t, "sp_noatt", f"{name}: BODY_NED needs a valid attitude")
                return
            if vel[0] == vel[0]:
                yw = rotations.yaw_from_quat(q)
                c, s = math.cos(yw), math.sin(yw)
                vel = (c * vel[0] - s * vel[1], s * vel[0] + c * vel[1], vel[2])
            if acc[0] == acc[0]:
                acc = rotations.rotate(q, acc)
        self._to_vehicle(self.vehicle.offboard_position, t,
                         PositionSetpoint(pos=pos, vel=vel, acc=acc, yaw=yaw, yaw_rate=yaw_rate))

    @staticmethod
    def _unmasked_local(tm, frame, m) -> tuple:
        """The raw fields the type_mask says are used (to check they are finite)."""
        if frame == _M.MAV_FRAME_LOCAL_NED and not tm & 0xDFF:
            # nothing masked (the usual full setpoint): all eleven fields, in order
            return (m.x, m.y, m.z, m.vx, m.vy, m.vz, m.afx, m.afy, m.afz, m.yaw, m.yaw_rate)
        if frame == _M.MAV_FRAME_LOCAL_NED:
            return _used_fields(m, tm, _SP_FIELDS)
        # Body frames: a vector is used unless all three of its bits are set.
        vals = []
        if not tm & 0x38:
            vals += (m.vx, m.vy, m.vz)
        if not tm & 0x1C0:
            vals += (m.afx, m.afy, m.afz)
        return tuple(vals) + _used_fields(m, tm, _SP_FIELDS[9:])

    def _check_sp(self, t, name, tm, raw, yaw, yaw_rate, unmasked) -> tuple | None:
        """PX4's validity rules plus absurd-value guards; None = refused."""
        for v in unmasked:
            if not _isfinite(v):
                self._refuse(t, "sp_nonfinite", f"{name}: non-finite value in a used field")
                return None
        pos, vel, acc = raw
        has_pos = pos[0] == pos[0] or pos[1] == pos[1] or pos[2] == pos[2]
        has_vel = vel[0] == vel[0] or vel[1] == vel[1] or vel[2] == vel[2]
        has_acc = acc[0] == acc[0] or acc[1] == acc[1] or acc[2] == acc[2]
        if has_acc and tm & 512:
            self._refuse(t, "sp_force", f"{name} force not supported")
            return None
        if not (has_pos or has_vel or has_acc):
            self._refuse(t, "sp_invalid", f"{name} invalid: no position, velocity or acceleration")
            return None
        if has_pos:
            p0, p1, p2 = pos      # (a NaN, an unused axis, compares False)
            if abs(p0) > MAX_POSITION or abs(p1) > MAX_POSITION or abs(p2) > MAX_POSITION:
                self._refuse(t, "sp_pos", f"{name}: position more than 1 km from origin refused")
                return None
        if has_vel and math.fsum([v * v for v in vel if v == v]) > MAX_SPEED * MAX_SPEED:
            self._refuse(t, "sp_speed", f"{name}: speed above {MAX_SPEED:.0f} m/s refused")
            return None
        if has_acc and math.fsum([v * v for v in acc if v == v]) > MAX_ACCEL * MAX_ACCEL:
            self._refuse(t, "sp_acc", f"{name}: acceleration above {MAX_ACCEL:.0f} m/s^2 refused")
            return None
        if yaw == yaw:
            if abs(yaw) > MAX_YAW:
                self._refuse(t, "sp_yaw", f"{name}: yaw {yaw:.3g} rad refused")
                return None
            yaw = rotations.wrap_pi(yaw)
        if yaw_rate == yaw_rate and abs(yaw_rate) > MAX_RATE:
            self._refuse(t, "sp_yawrate", f"{name}: yaw rate above {MAX_RATE:.0f} rad/s refused")
            return None
        return pos, vel, acc, yaw, yaw_rate

    def _h_set_position_target_global_int(self, t, L, m):
        if not self._takes_setpoint(m):
            return
        name = "SET_POSITION_TARGET_GLOBAL_INT"
        tm = m.type_mask
        pos = _NAN3
        if not tm & 7:
            frame = m.coordinate_frame
            if frame not in (_M.MAV_FRAME_GLOBAL_INT, _M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT):
                self._refuse(t, "sp_frame", f"{name} invalid coordinate frame {frame}")
                return
            st = self._status()
            if not st.pos_valid:
                return  # PX4: needs a global reference
            if not _isfinite(m.alt):
                self._refuse(t, "sp_nonfinite", f"{name}: non-finite value in a used field")
                return
            n, e = _geodetic_to_ne(st.origin, m.lat_int / 1e7, m.lon_int / 1e7)
            d = (st.origin[2] - m.alt) if frame == _M.MAV_FRAME_GLOBAL_INT else (st.home[2] - m.alt)
            pos = (n, e, d)
        vel = (NAN if tm & 8 else m.vx, NAN if tm & 16 else m.vy, NAN if tm & 32 else m.vz)
        acc = (NAN if tm & 64 else m.afx, NAN if tm & 128 else m.afy, NAN if tm & 256 else m.afz)
        unmasked = _used_fields(m, tm, _SP_FIELDS[3:]) + (() if tm & 7 else (m.alt,))
        yaw = NAN if tm & 1024 else m.yaw
        yaw_rate = NAN if tm & 2048 else m.yaw_rate
        checked = self._check_sp(t, name, tm, (pos, vel, acc), yaw, yaw_rate, unmasked)
        if checked is None:
            return
        pos, vel, acc, yaw, yaw_rate = checked
        self._to_vehicle(self.vehicle.offboard_position, t,
                         PositionSetpoint(pos=pos, vel=vel, acc=acc, yaw=yaw, yaw_rate=yaw_rate))

    def _h_set_attitude_target(self, t, L, m):
        if not self._takes_setpoint(m):
            return
        tm = m.type_mask
        attitude = not tm & 128
        body_rates = not tm & 1 and not tm & 2
        if attitude:
            self._refuse(
                t,
                "att_mode",
                "SET_ATTITUDE_TARGET: attitude setpoints unsupported in this "
                "SITL; send body rates + thrust (type_mask 128)",
            )
            return
        if not body_rates:
            return  # PX4 publishes nothing
        r = m.body_roll_rate
        p = m.body_pitch_rate
        y = 0.0 if tm & 4 else m.body_yaw_rate
        thr = 0.0 if tm & 64 else m.thrust
        if not (_isfinite(r) and _isfinite(p) and _isfinite(y) and _isfinite(thr)):
            self._refuse(t, "att_nonfinite", "SET_ATTITUDE_TARGET: non-finite rate or thrust")
            return
        if max(abs(r), abs(p), abs(y)) > MAX_RATE:
            self._refuse(
                t,
                "att_absurd",
                f"SET_ATTITUDE_TARGET: body rate above {MAX_RATE:.0f} rad/s refused",
            )
            return
        if not -0.01 <= thr <= 1.01:
            self._refuse(t, "att_absurd", "SET_ATTITUDE_TARGET: thrust must be in [0, 1]")
            return
        thr = 0.0 if thr < 0.0 else min(thr, 1.0)
        self._to_vehicle(self.vehicle.offboard_rates, t, RateSetpoint(rates=(r, p, y), thrust=thr))

    def _h_set_actuator_control_target(self, t, L, m):
        if self._param("MFM_EXT_CTRL", 0) != 1:
            return  # PX4 >= 1.14 has no handler for message 139
        if not self._for_us(m):
            return
        if m.group_mlx != 0:
            self._refuse(
                t,
                "act_group",
                f"SET_ACTUATOR_CONTROL_TARGET: group {m.group_mlx} unsupported "
                "(group 0 = motors 1-4)",
            )
            return
        c = m.controls[:4]
        out = []
        for v in c:
            if not _isfinite(v) or not -1e-6 <= v <= 1.0 + 1e-6:
                self._refuse(
                    t,
                    "act_range",
                    "SET_ACTUATOR_CONTROL_TARGET: motor commands must be finite and in [0, 1]",
                )
                return
            out.append(0.0 if v < 0.0 else 1.0 if v > 1.0 else float(v))
        self._to_vehicle(self.vehicle.offboard_actuators, t, ActuatorSetpoint(motors=tuple(out)))
