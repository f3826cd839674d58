"""External vision: VISION_POSITION_ESTIMATE, ODOMETRY, ATT_POS_MOCAP, SET_GPS_GLOBAL_ORIGIN."""

from __future__ import annotations

import math
from math import isfinite as _isfinite

from pymavlink.dialects.v20 import common as _M

from mavform.core import rotations
from sitl.api import NAN, Result, Severity, VisionMeasurement
from sitl.autopilot.fields import _NAN3, MAX_POSITION, MAX_YAW
from sitl.autopilot.receiver import _Link


def _var_ok(v: float) -> float:
    """A variance as given if finite and >= 0, else NaN (unknown)."""
    return v if _isfinite(v) and v >= 0.0 else NAN


class Vision:
    """Position and attitude from outside the vehicle (a part of
    :class:`sitl.autopilot.Autopilot`)."""

    def _h_set_gps_global_origin(self, t, L, m):
        """SET_GPS_GLOBAL_ORIGIN (48): ``mavlink_receiver.cpp`` passes it to EKF2 as a
        VEHICLE_CMD_SET_GPS_GLOBAL_ORIGIN; EKF2 takes it unless it fuses a GPS (its own
        origin then stands). No ACK exists: the reply is GPS_GLOBAL_ORIGIN, once."""
        if m.target_system != self.sysid:
            self.ignored += 1
            return
        fn = getattr(self.vehicle, "set_origin", None)
        if fn is None:
            self.ignored += 1
            return
        lat, lon, alt = m.latitude / 1e7, m.longitude / 1e7, m.altitude / 1000.0
        result, reason = self._call(fn, t, lat, lon, alt)
        if result != Result.ACCEPTED:
            self._refuse(t, "origin", reason or "Global origin ignored", Severity.WARNING)
            return
        self._st = None
        msg = self._b_gps_global_origin(t)
        if msg is not None:
            self._emit_all(msg)

    def _t_sample(self, t: float, L: _Link, usec: int) -> float:
        """When a vision sample was taken, on the vehicle's clock: ``mavlink_receiver.cpp``
        stamps it ``timesync.sync_stamp(usec)`` (the arrival time until timesync with
        this link's peer has converged), and EKF2 puts it EKF2_EV_DELAY earlier
        (``estimator_interface.cpp`` ``setExtVisionData``)."""
        ts = min(L.timesync.stamp(usec, t), t)
        return ts - self._param("EKF2_EV_DELAY", 0.0) / 1000.0

    @staticmethod
    def _variances(cov, naive: bool = False) -> tuple[tuple, tuple]:
        if naive or len(cov) < 21 or cov[0] != cov[0]:
            return _NAN3, _NAN3
        ok = _var_ok
        return (ok(cov[0]), ok(cov[6]), ok(cov[11])), (ok(cov[15]), ok(cov[18]), ok(cov[20]))

    def _check_vision_pos(self, t, name, x, y, z) -> bool:
        if not (_isfinite(x) and _isfinite(y) and _isfinite(z)):
            self._refuse(t, "ev_nonfinite", f"{name}: non-finite position ignored")
            return False
        if max(abs(x), abs(y), abs(z)) > MAX_POSITION:
            self._refuse(t, "ev_absurd", f"{name}: position more than 1 km from origin ignored")
            return False
        return True

    def _h_vision_position_estimate(self, t, L, m):
        x, y, z = m.x, m.y, m.z
        if not (
            _isfinite(x) and _isfinite(y) and _isfinite(z)
            and abs(x) <= MAX_POSITION and abs(y) <= MAX_POSITION and abs(z) <= MAX_POSITION
        ):
            # refused (and said why) there
            self._check_vision_pos(t, "VISION_POSITION_ESTIMATE", x, y, z)
            return
        r, p, yw = m.roll, m.pitch, m.yaw
        quat = None
        if (
            _isfinite(r)
            and _isfinite(p)
            and _isfinite(yw)
            and abs(r) < MAX_YAW
            and abs(p) < MAX_YAW
            and abs(yw) < MAX_YAW
        ):
            quat = rotations.quat_from_euler(yw, p, r)
        pv, av = self._variances(m.covariance)
        self._to_vehicle(
            self.vehicle.vision,
            t,
            VisionMeasurement(
                self._t_sample(t, L, m.usec), (x, y, z), quat, pv, av, int(m.reset_counter)
            ),
        )

    def _h_odometry(self, t, L, m):
        est = m.estimator_type
        if est == _M.MAV_ESTIMATOR_TYPE_MOCAP:
            self._refuse(
                t,
                "odom_mocap",
                "ODOMETRY estimator_type MOCAP(6): PX4 would not fuse it; "
                "send VISION(2)/VIO(3) in frame 20 or 1",
                Severity.WARNING,
                once=True,
            )
            return
        if est not in (0, 1, 2, 3):
            self._refuse(t, "odom_est", f"ODOMETRY: estimator_type {est} unsupported")
            return
        frame = m.frame_id
        if frame not in (_M.MAV_FRAME_LOCAL_NED, _M.MAV_FRAME_LOCAL_FRD):
            self._refuse(
                t,
                f"odom_frame_{frame}",
                f"ODOMETRY frame_id {frame}: PX4 would not fuse the "
                "position; use LOCAL_FRD(20) or LOCAL_NED(1)",
                Severity.WARNING,
                once=True,
            )
            return
        x, y, z = m.x, m.y, m.z
        if not self._check_vision_pos(t, "ODOMETRY", x, y, z):
            return
        q = m.q
        quat = None
        if all(_isfinite(v) for v in q):
            nq = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
            if 0.5 < nq < 2.0:
                quat = (q[0] / nq, q[1] / nq, q[2] / nq, q[3] / nq)
        pv, av = self._variances(m.pose_covariance, naive=est == _M.MAV_ESTIMATOR_TYPE_NAIVE)
        if quat is None:
            av = _NAN3
        self._to_vehicle(
            self.vehicle.vision,
            t,
            VisionMeasurement(
                t_sample=self._t_sample(t, L, m.time_usec),
                pos=(x, y, z),
                quat=quat,
                pos_var=pv,
                att_var=av,
                reset_counter=int(m.reset_counter),
            ),
        )

    def _h_att_pos_mocap(self, t, L, m):
        self._refuse(
            t,
            "att_pos_mocap",
            "ATT_POS_MOCAP: PX4 would not fuse it (mocap odometry); send VISION_POSITION_ESTIMATE",
            Severity.WARNING,
            once=True,
        )
