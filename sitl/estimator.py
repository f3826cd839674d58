"""The vehicle's state estimate: a 1 kHz IMU strapdown fused with delayed external
vision (MOCAP) at ~50 Hz, like PX4's EKF2 with external vision, made small and fast.

Structure
---------
* **Prediction** (:meth:`Estimator.predict`, every IMU sample, plain floats): the
  attitude quaternion integrates the bias-corrected gyro; velocity and position
  integrate the bias-corrected specific force rotated to NED plus gravity
  (``a = R (f - b_a) + [0, 0, g]``; at rest the accelerometer reads
  ``[0, 0, -g]``). Each predicted position and attitude goes into a ring buffer.
* **Delayed-state correction** (:meth:`Estimator.fuse`): a measurement captured at
  ``t_sample`` (up to ``max_delay`` s ago) is compared with the *buffered* state at
  ``t_sample``. The correction computed there is carried to the current time
  exactly as re-running the prediction from ``t_sample`` would carry it (a
  velocity correction ``dv`` made ``tau`` s ago is now ``dv tau`` of position, a
  bias correction has acted on the velocity for ``tau`` s), and applied to the
  current state. Corrections are logged so that later look-ups into the buffer see
  the history as if it had been corrected (no double counting of one innovation by
  the next measurements while both are in flight).
* **Constant gains.** Each axis is a small linear error model, and its steady-state
  Kalman gain is solved once at construction (discrete Riccati equation at the
  measurement period ``meas_period``):

  - position, per NED axis: states (position, velocity, accel-bias error in NED),
    ``p' = v``, ``v' = -c + w_a``, ``c' = w_c``; measured: position.
  - attitude, per NED axis (x, y tilt; z yaw): states (angle, gyro-bias error),
    ``theta' = -c_g + w_g``, ``c_g' = w_cg``; measured: angle (the measured
    quaternion against the estimate, as a small NED rotation).

  The noise assumptions are the constructor arguments (defaults in parentheses):
  ``accel_noise`` (0.02 m/s^2/sqrt(Hz); ~20x the IMU's white noise, covering
  attitude error times thrust and unmodelled effects), ``accel_bias_walk``
  (0.01 m/s^3/sqrt(Hz)), ``pos_noise`` (0.001 m, 1 sigma of the vision position,
  twice the MOCAP's), ``gyro_noise`` (0.001 rad/s/sqrt(Hz)), ``gyro_bias_walk``
  (3e-4 rad/s^2/sqrt(Hz)), ``att_noise`` / ``yaw_noise`` (0.003 rad, 1 sigma of the
  vision tilt / heading). With these: position/velocity time constant ~0.12 s,
  accelerometer bias ~2 s, attitude ~0.4 s, gyro bias ~3.3 s.
  The biases are body-frame states; the NED corrections are rotated into the body
  frame (the position gains are isotropic, so this is exact for them).
* **Gating.** The covariance of each axis model is propagated and updated (Joseph
  form, with the constant gain) at the measurement rate only, to gate innovations:
  a position innovation beyond ``gate`` sigma (EKF2_EVP_GATE, default 5) on any
  axis, and beyond ``gate_min`` (default 0.05 m), rejects the whole measurement; an
  attitude innovation beyond ``gate`` sigma and ``att_gate_min`` (0.02 rad) rejects
  only its attitude part. The covariance grows while measurements are missing or
  rejected, so the gate widens during outages. (5 sigma alone is ~6 mm with MOCAP;
  the floor lets the filter ride through what the IMU cannot see, e.g. the
  simulator's touchdown, which stops the vehicle without an accelerometer impulse:
  at 0.5 m/s the innovation grows by 1 cm per measurement.)
* **Timeout and re-acquisition.** ``pos_valid(t)`` is True while a measurement was
  fused within ``noaid_timeout`` s (EKF2_NOAID_TOUT, default 5 s: the estimate
  dead-reckons on the IMU meanwhile). Fusion itself stops after ``timeout`` s
  without a measurement (0.4 s, as EKF2's), and the first measurement after that
  (or the first ever) *resets* the position (keeping the motion
  integrated since its capture) instead of being gated; for ``timeout`` s after
  such a reset, a measurement that fails the gate resets position and velocity
  (the velocity from the measured displacement since the previous measurement
  against the estimated one) instead of being rejected, so a velocity that went
  wrong during the outage cannot lock the filter out. Likewise an attitude that has
  not been fused for ``timeout`` s (or never) is reset from the next measured
  quaternion when it fails the gate. (Consequence: a persistent MOCAP jump or swap
  is rejected for ``timeout`` s and then accepted, as in PX4.)
* **Bad input** (NaN/inf, a non-unit quaternion, a time stamp from the future or
  older than the buffer) is rejected before anything changes.
* **Speed.** With numba, the arithmetic of the common case (position and attitude
  tracked, a quaternion given) runs compiled (:mod:`sitl.fusion`, the same floats);
  everything else, and everything without numba, runs in the Python below.

Frames and units: NED world, body FRD, SI units, radians; quaternions body-to-NED
``(w, x, y, z)``; times in seconds on the vehicle's clock (passed in, no clocks here).
"""

from __future__ import annotations

import math
import struct
from array import array
from collections import deque
from collections.abc import Sequence
from operator import mul

import numpy as np
import scipy.linalg

from . import fusion as _fusion
from .api import VisionMeasurement

G = 9.81
_isfinite = math.isfinite
#: The inputs and outputs of :func:`sitl.fusion.core` (native doubles).
_FIN = struct.Struct(f"@{_fusion.AGMIN + 1}d")
_FOUT = struct.Struct(f"@{_fusion.NSLOTS - _fusion.CODE}d")
#: One row of the delay buffer (native doubles).
_ROW = struct.Struct("@8d")


# ------------------------------------------------------------------ small helpers
def _qmul(a, b):
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    )


def _qexp(rx: float, ry: float, rz: float):
    a = math.sqrt(rx * rx + ry * ry + rz * rz)
    if a < 1e-12:
        return (1.0, 0.5 * rx, 0.5 * ry, 0.5 * rz)
    s = math.sin(0.5 * a) / a
    return (math.cos(0.5 * a), s * rx, s * ry, s * rz)


def _qlog(q) -> tuple[float, float, float]:
    """Rotation vector (rad) of a unit quaternion, shortest way round."""
    w, x, y, z = q
    if w < 0.0:
        w, x, y, z = -w, -x, -y, -z
    n = math.sqrt(x * x + y * y + z * z)
    if n < 1e-12:
        return (2.0 * x, 2.0 * y, 2.0 * z)
    k = 2.0 * math.atan2(n, w) / n
    return (k * x, k * y, k * z)


def _qnorm(q):
    k = 1.0 / math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    return (q[0] * k, q[1] * k, q[2] * k, q[3] * k)


def _rot(q, v):
    """``R(q) v``: body vector ``v`` in NED."""
    w, x, y, z = q
    vx, vy, vz = v
    return (
        (1 - 2 * (y * y + z * z)) * vx + 2 * (x * y - w * z) * vy + 2 * (x * z + w * y) * vz,
        2 * (x * y + w * z) * vx + (1 - 2 * (x * x + z * z)) * vy + 2 * (y * z - w * x) * vz,
        2 * (x * z - w * y) * vx + 2 * (y * z + w * x) * vy + (1 - 2 * (x * x + y * y)) * vz,
    )


def _rot_t(q, v):
    """``R(q)^T v``: NED vector ``v`` in the body frame."""
    w, x, y, z = q
    return _rot((w, -x, -y, -z), v)


def _euler(q) -> tuple[float, float, float]:
    w, x, y, z = q
    yaw = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    sp = 2.0 * (w * y - x * z)
    pitch = math.asin(1.0 if sp > 1.0 else -1.0 if sp < -1.0 else sp)
    roll = math.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    return yaw, pitch, roll


def _quat_from_euler(yaw: float, pitch: float, roll: float):
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    return (cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy)


def _sandwich(F, P, Q):
    """``F P F^T + Q`` for small square lists of lists."""
    FP = [[sum(map(mul, row, col)) for col in zip(*P)] for row in F]
    return [[sum(map(mul, a, f)) + qv for f, qv in zip(F, qrow)] for a, qrow in zip(FP, Q)]


def _number(name: str, v, lo: float | None = None, strict: bool = False) -> float:
    try:
        f = float(v)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number, got {v!r}") from None
    if not math.isfinite(f):
        raise ValueError(f"{name} must be finite, got {v!r}")
    if lo is not None and (f < lo or (strict and f == lo)):
        raise ValueError(f"{name} must be {'>' if strict else '>='} {lo}, got {v!r}")
    return f


# --------------------------------------------------------------- axis error models
class AxisModel:
    """One axis of the estimator's error model, its steady-state gain and a
    covariance kept for gating.

    ``kind`` "position": states (p, v, c), ``p' = v, v' = -c + w_a, c' = w_c``,
    with ``q = (accel noise PSD, bias-walk PSD)``. ``kind`` "angle": states
    (theta, c_g), ``theta' = -c_g + w_g, c_g' = w_cg``. The measurement is state 0
    with variance ``r``; the gain ``K`` is the steady-state Kalman gain for
    measurements every ``period`` s.

    Attributes
    ----------
    K : tuple of floats, shape (n,)
    P_post : list of lists, steady-state posterior covariance (n, n)
    P : list of lists, tracked covariance (n, n), at time :attr:`ts`
    """

    def __init__(self, kind: str, q: tuple[float, float], r: float, period: float):
        if kind not in ("position", "angle"):
            raise ValueError(f"kind must be 'position' or 'angle', got {kind!r}")
        self.kind = kind
        self.n = 3 if kind == "position" else 2
        self.q = (float(q[0]), float(q[1]))
        self.r = float(r)
        self.period = float(period)
        Phi = np.array(self.phi(self.period))
        Qd = np.array(self.qd(self.period))
        H = np.zeros((1, self.n))
        H[0, 0] = 1.0
        try:
            Pm = scipy.linalg.solve_discrete_are(Phi.T, H.T, Qd, np.array([[self.r]]))
        except (np.linalg.LinAlgError, ValueError) as exc:  # pragma: no cover
            raise ValueError(f"estimator gain design failed for the {kind} model: {exc}") from None
        S = Pm[0, 0] + self.r
        K = Pm[:, 0] / S
        Pp = (np.eye(self.n) - np.outer(K, H[0])) @ Pm
        self.K = tuple(float(k) for k in K)
        self.P_post = [[float(v) for v in row] for row in 0.5 * (Pp + Pp.T)]
        self.innovation_sd = math.sqrt(S)
        cl = (np.eye(self.n) - np.outer(K, H[0])) @ Phi
        mags = np.abs(np.linalg.eigvals(cl))
        #: Closed-loop time constants of the error dynamics (s), sorted.
        self.time_constants = tuple(sorted(float(-self.period / math.log(m)) for m in mags))
        self.P = [row[:] for row in self.P_post]
        self.ts: float | None = None

    # Transition and process noise over tau seconds, closed form.
    def phi(self, tau: float) -> list[list[float]]:
        if self.n == 3:
            return [[1.0, tau, -0.5 * tau * tau], [0.0, 1.0, -tau], [0.0, 0.0, 1.0]]
        return [[1.0, -tau], [0.0, 1.0]]

    def qd(self, tau: float) -> list[list[float]]:
        qa, qb = self.q
        t2, t3 = tau * tau, tau * tau * tau
        if self.n == 3:
            t4, t5 = t2 * t2, t2 * t3
            return [
                [qa * t3 / 3 + qb * t5 / 20, qa * t2 / 2 + qb * t4 / 8, -qb * t3 / 6],
                [qa * t2 / 2 + qb * t4 / 8, qa * tau + qb * t3 / 3, -qb * t2 / 2],
                [-qb * t3 / 6, -qb * t2 / 2, qb * tau],
            ]
        return [[qa * tau + qb * t3 / 3, -qb * t2 / 2], [-qb * t2 / 2, qb * tau]]

    def prior(self, ts: float) -> list[list[float]]:
        """Covariance propagated from :attr:`ts` to ``ts`` (no change if earlier)."""
        P = self.P
        if self.ts is None:
            return [P[0][:], P[1][:], P[2][:]] if self.n == 3 else [P[0][:], P[1][:]]
        tau = ts - self.ts
        if tau <= 0.0:
            return [P[0][:], P[1][:], P[2][:]] if self.n == 3 else [P[0][:], P[1][:]]
        # ``_sandwich(self.phi(tau), P, self.qd(tau))`` unrolled: the same products and
        # sums in the same order (``sum`` starts from 0.0), so the same floats.
        # sitl.fusion._prior3/_prior2 (and _update3/_update2 for update()) transcribe
        # this for the compiled fusion: change both (tests/test_fusion.py compares them).
        qa, qb = self.q
        t2, t3 = tau * tau, tau * tau * tau
        if self.n == 3:
            t4, t5 = t2 * t2, t2 * t3
            q00 = qa * t3 / 3 + qb * t5 / 20
            q01 = qa * t2 / 2 + qb * t4 / 8
            q02 = -qb * t3 / 6
            q11 = qa * tau + qb * t3 / 3
            q12 = -qb * t2 / 2
            q22 = qb * tau
            f02 = -0.5 * tau * tau
            f12 = -tau
            (p00, p01, p02), (p10, p11, p12), (p20, p21, p22) = P
            fp00 = 0.0 + p00 + tau * p10 + f02 * p20
            fp01 = 0.0 + p01 + tau * p11 + f02 * p21
            fp02 = 0.0 + p02 + tau * p12 + f02 * p22
            fp10 = 0.0 + 0.0 * p00 + p10 + f12 * p20
            fp11 = 0.0 + 0.0 * p01 + p11 + f12 * p21
            fp12 = 0.0 + 0.0 * p02 + p12 + f12 * p22
            fp20 = 0.0 + 0.0 * p00 + 0.0 * p10 + p20
            fp21 = 0.0 + 0.0 * p01 + 0.0 * p11 + p21
            fp22 = 0.0 + 0.0 * p02 + 0.0 * p12 + p22
            return [
                [(0.0 + fp00 + fp01 * tau + fp02 * f02) + q00,
                 (0.0 + fp00 * 0.0 + fp01 + fp02 * f12) + q01,
                 (0.0 + fp00 * 0.0 + fp01 * 0.0 + fp02) + q02],
                [(0.0 + fp10 + fp11 * tau + fp12 * f02) + q01,
                 (0.0 + fp10 * 0.0 + fp11 + fp12 * f12) + q11,
                 (0.0 + fp10 * 0.0 + fp11 * 0.0 + fp12) + q12],
                [(0.0 + fp20 + fp21 * tau + fp22 * f02) + q02,
                 (0.0 + fp20 * 0.0 + fp21 + fp22 * f12) + q12,
                 (0.0 + fp20 * 0.0 + fp21 * 0.0 + fp22) + q22],
            ]
        q00 = qa * tau + qb * t3 / 3
        q01 = -qb * t2 / 2
        q11 = qb * tau
        f01 = -tau
        (p00, p01), (p10, p11) = P
        fp00 = 0.0 + p00 + f01 * p10
        fp01 = 0.0 + p01 + f01 * p11
        fp10 = 0.0 + 0.0 * p00 + p10
        fp11 = 0.0 + 0.0 * p01 + p11
        return [[(0.0 + fp00 + fp01 * f01) + q00, (0.0 + fp00 * 0.0 + fp01) + q01],
                [(0.0 + fp10 + fp11 * f01) + q01, (0.0 + fp10 * 0.0 + fp11) + q11]]

    def innovation_var(self, P_prior) -> float:
        return P_prior[0][0] + self.r

    def update(self, P_prior, ts: float) -> None:
        """Joseph-form update with the constant gain: ``(I-KH) P (I-KH)^T + K r K^T``."""
        # H selects state 0, so the Joseph form reduces to
        # P+_ij = P_ij - K_i P_0j - K_j P_0i + K_i K_j (P_00 + r).
        P = P_prior
        s = P[0][0] + self.r
        if self.n == 3:
            k0, k1, k2 = self.K
            (a00, a01, a02), (a10, a11, a12), (a20, a21, a22) = P
            self.P = [
                [a00 - k0 * a00 - k0 * a00 + k0 * k0 * s, a01 - k0 * a01 - k1 * a00 + k0 * k1 * s,
                 a02 - k0 * a02 - k2 * a00 + k0 * k2 * s],
                [a10 - k1 * a00 - k0 * a01 + k1 * k0 * s, a11 - k1 * a01 - k1 * a01 + k1 * k1 * s,
                 a12 - k1 * a02 - k2 * a01 + k1 * k2 * s],
                [a20 - k2 * a00 - k0 * a02 + k2 * k0 * s, a21 - k2 * a01 - k1 * a02 + k2 * k1 * s,
                 a22 - k2 * a02 - k2 * a02 + k2 * k2 * s],
            ]
        else:
            k0, k1 = self.K
            (a00, a01), (a10, a11) = P
            self.P = [
                [a00 - k0 * a00 - k0 * a00 + k0 * k0 * s, a01 - k0 * a01 - k1 * a00 + k0 * k1 * s],
                [a10 - k1 * a00 - k0 * a01 + k1 * k0 * s, a11 - k1 * a01 - k1 * a01 + k1 * k1 * s],
            ]
        if self.ts is None or ts > self.ts:
            self.ts = ts

    def reset(self, P_prior, ts: float, rate_var: float | None = None) -> None:
        """State 0 set from a measurement (variance ``r``); optionally state 1 too."""
        n = self.n
        P = [row[:] for row in P_prior]
        for i in range(n):
            P[0][i] = P[i][0] = 0.0
        P[0][0] = self.r
        if rate_var is not None:
            for i in range(n):
                P[1][i] = P[i][1] = 0.0
            P[1][1] = rate_var
        self.P = P
        self._stamp(ts)

    def _stamp(self, ts: float) -> None:
        if self.ts is None or ts > self.ts:
            self.ts = ts


class Estimator:
    """IMU strapdown + delayed vision, constant gains (see the module docstring).

    Parameters
    ----------
    timeout : float
        Vision fusion timeout (s), default 0.4: EKF2 stops fusing external vision
        after 2 x EV_MAX_INTERVAL (200 ms) without data
        (``ekf2/EKF/aid_sources/external_vision/ev_control.cpp``), and the next
        measurement resets the position.
    noaid_timeout : float
        EKF2_NOAID_TOUT (s), default 5: ``pos_valid`` goes False this long after the
        last fused measurement (``Ekf::updateHorizontalDeadReckoningStatus``); until
        then the estimate dead-reckons on the IMU.
    gate : float
        Innovation gate (standard deviations), EKF2_EVP_GATE.
    gate_min : float
        Smallest position gate (m), whatever the covariance says.
    att_gate_min : float
        Smallest attitude gate (rad).
    pos_noise : float
        Assumed vision position noise, 1 sigma per axis (m).
    att_noise, yaw_noise : float
        Assumed vision tilt and heading noise, 1 sigma (rad).
    accel_noise : float
        Acceleration process noise density (m/s^2/sqrt(Hz)).
    accel_bias_walk : float
        Accelerometer bias random walk (m/s^3/sqrt(Hz)).
    gyro_noise : float
        Gyro noise density (rad/s/sqrt(Hz)).
    gyro_bias_walk : float
        Gyro bias random walk (rad/s^2/sqrt(Hz)).
    meas_period : float
        Vision period the gains are designed for (s), default 0.02 (50 Hz).
    max_delay : float
        Oldest measurement accepted (s after capture), default 0.3 (EKF2_EV_DELAY's range).
    imu_rate_hz : float
        IMU rate (Hz) used to size the ring buffer, default 1000.
    delay_compensation : bool
        Compare measurements with the buffered state at ``t_sample`` (default); False
        compares them with the current state, as if they were not delayed.
    g : float
        Gravity (m/s^2).

    Attributes
    ----------
    timeout, noaid_timeout : float
        May be changed at run time (e.g. on an EKF2_NOAID_TOUT change).
    fused_count, rejected_count, att_rejected_count, reset_count, imu_rejected_count : int
        Measurements fused (resets included) / rejected whole / attitude part
        rejected; position resets; IMU samples rejected.
    last_reject_reason : str
        Why the last measurement (or its attitude) was rejected, '' if none yet.
    last_fusion_t : float or None
        Vehicle time (s) of the last fused measurement.
    """

    def __init__(self, timeout: float = 0.4, noaid_timeout: float = 5.0, gate: float = 5.0,
                 gate_min: float = 0.05,
                 att_gate_min: float = 0.02, pos_noise: float = 0.001,
                 att_noise: float = 0.003, yaw_noise: float = 0.003,
                 accel_noise: float = 0.02, accel_bias_walk: float = 0.01,
                 gyro_noise: float = 0.001, gyro_bias_walk: float = 3e-4,
                 meas_period: float = 0.02, max_delay: float = 0.3,
                 imu_rate_hz: float = 1000.0, delay_compensation: bool = True,
                 g: float = G):
        self.timeout = _number("timeout", timeout, 0.0, strict=True)
        self.noaid_timeout = _number("noaid_timeout", noaid_timeout, 0.0, strict=True)
        self.gate = _number("gate", gate, 0.0, strict=True)
        self.gate_min = _number("gate_min", gate_min, 0.0)
        self.att_gate_min = _number("att_gate_min", att_gate_min, 0.0)
        self.pos_noise = _number("pos_noise", pos_noise, 0.0, strict=True)
        self.att_noise = _number("att_noise", att_noise, 0.0, strict=True)
        self.yaw_noise = _number("yaw_noise", yaw_noise, 0.0, strict=True)
        self.accel_noise = _number("accel_noise", accel_noise, 0.0, strict=True)
        self.accel_bias_walk = _number("accel_bias_walk", accel_bias_walk, 0.0, strict=True)
        self.gyro_noise = _number("gyro_noise", gyro_noise, 0.0, strict=True)
        self.gyro_bias_walk = _number("gyro_bias_walk", gyro_bias_walk, 0.0, strict=True)
        self.meas_period = _number("meas_period", meas_period, 0.0, strict=True)
        self.max_delay = _number("max_delay", max_delay, 0.0)
        self.imu_rate_hz = _number("imu_rate_hz", imu_rate_hz, 0.0, strict=True)
        self.delay_compensation = bool(delay_compensation)
        self.g = _number("g", g, 0.0, strict=True)

        self.pos_model = AxisModel("position", (self.accel_noise ** 2, self.accel_bias_walk ** 2),
                                   self.pos_noise ** 2, self.meas_period)
        self.tilt_model = AxisModel("angle", (self.gyro_noise ** 2, self.gyro_bias_walk ** 2),
                                    self.att_noise ** 2, self.meas_period)
        self.yaw_model = AxisModel("angle", (self.gyro_noise ** 2, self.gyro_bias_walk ** 2),
                                   self.yaw_noise ** 2, self.meas_period)

        self._nbuf = math.ceil((self.max_delay + 0.2) * self.imu_rate_hz) + 16
        self._q = (1.0, 0.0, 0.0, 0.0)
        self._p = [0.0, 0.0, 0.0]
        self._v = [0.0, 0.0, 0.0]
        self._bg = [0.0, 0.0, 0.0]
        self._ba = [0.0, 0.0, 0.0]
        self._w = (0.0, 0.0, 0.0)
        self._t: float | None = None
        self._dt = 1.0 / self.imu_rate_hz
        self._aligned = False
        self.fused_count = 0
        self.rejected_count = 0
        self.att_rejected_count = 0
        self.reset_count = 0
        self.imu_rejected_count = 0
        self.last_reject_reason = ""
        self.last_fusion_t: float | None = None
        self._last_att_t: float | None = None
        self._reacq_until: float | None = None
        self._z_prev: tuple | None = None
        self._farr = np.zeros(_fusion.NSLOTS)      # sitl.fusion.core's slots
        self._clear_history()

    @classmethod
    def from_params(cls, params, **kwargs) -> Estimator:
        """An estimator configured from a :class:`sitl.params.ParamStore`
        (EKF2_NOAID_TOUT, EKF2_EVP_GATE); other arguments as keywords."""
        kw = {"noaid_timeout": params["EKF2_NOAID_TOUT"] * 1e-6, "gate": params["EKF2_EVP_GATE"]}
        kw.update(kwargs)
        return cls(**kw)

    def _clear_history(self) -> None:
        # The delay ring buffer: ``_nbuf`` rows (t, px, py, pz, qw, qx, qy, qz), flat, in a
        # double array the compiled vehicle step writes in place (sitl.kernel).
        self._buf: array = array("d", bytes(64 * self._nbuf))
        self._bi = 0
        self._bn = 0
        self._log: deque = deque()

    # ------------------------------------------------------------------- views
    @property
    def quat(self) -> tuple[float, float, float, float]:
        """Attitude, body-to-NED unit quaternion (w, x, y, z)."""
        return self._q

    @property
    def pos(self) -> tuple[float, float, float]:
        """Position, NED (m)."""
        return (self._p[0], self._p[1], self._p[2])

    @property
    def vel(self) -> tuple[float, float, float]:
        """Velocity, NED (m/s)."""
        return (self._v[0], self._v[1], self._v[2])

    @property
    def rates(self) -> tuple[float, float, float]:
        """Bias-corrected body rates of the last IMU sample, FRD (rad/s)."""
        return self._w

    @property
    def gyro_bias(self) -> tuple[float, float, float]:
        """Estimated gyro bias, body FRD (rad/s)."""
        return tuple(self._bg)

    @property
    def accel_bias(self) -> tuple[float, float, float]:
        """Estimated accelerometer bias, body FRD (m/s^2)."""
        return tuple(self._ba)

    @property
    def euler(self) -> tuple[float, float, float]:
        """(yaw, pitch, roll), ZYX (rad)."""
        return _euler(self._q)

    @property
    def t(self) -> float | None:
        """Time (s) of the last IMU sample, the time the state refers to."""
        return self._t

    @property
    def att_valid(self) -> bool:
        """The attitude has been aligned (from a vision quaternion or :meth:`reset`)
        and the state is finite."""
        return self._aligned and all(math.isfinite(v) for v in self._q)

    def pos_valid(self, t: float) -> bool:
        """True while a measurement was fused within :attr:`noaid_timeout` s of ``t`` (s)."""
        lf = self.last_fusion_t
        return lf is not None and t - lf <= self.noaid_timeout

    def state12(self) -> list[float]:
        """``[o1 o2 o3 yaw pitch roll v1 v2 v3 w1 w2 w3]`` (Eq. 6): NED position (m),
        ZYX angles (rad), NED velocity (m/s), bias-corrected body rates (rad/s)."""
        w, x, y, z = self._q
        yaw = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
        sp = 2.0 * (w * y - x * z)
        pitch = math.asin(1.0 if sp > 1.0 else -1.0 if sp < -1.0 else sp)
        roll = math.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
        p, v, r = self._p, self._v, self._w
        return [p[0], p[1], p[2], yaw, pitch, roll, v[0], v[1], v[2], r[0], r[1], r[2]]

    # ----------------------------------------------------------------- reset
    def reset(self, pos: Sequence[float], yaw: float | None = None,
              vel: Sequence[float] = (0.0, 0.0, 0.0), t: float | None = None) -> None:
        """Set the position (NED, m), heading (rad; tilt kept; None = keep) and
        velocity (NED, m/s, default zero). Biases are kept; the delay buffer is
        cleared. With ``t`` (s) the reset counts as a fusion at ``t`` for
        :meth:`pos_valid`; otherwise the next measurement re-acquires (resets the
        position to itself). Marks the attitude aligned."""
        try:
            p = [float(v) for v in pos]
            vv = [float(v) for v in vel]
        except (TypeError, ValueError):
            raise ValueError(f"reset: pos and vel must be 3 numbers, got {pos!r}, {vel!r}") from None
        if len(p) != 3 or not all(math.isfinite(v) for v in p):
            raise ValueError(f"reset: pos must be 3 finite numbers, got {pos!r}")
        if len(vv) != 3 or not all(math.isfinite(v) for v in vv):
            raise ValueError(f"reset: vel must be 3 finite numbers, got {vel!r}")
        if yaw is not None:
            yaw = _number("reset: yaw", yaw)
            _, pitch, roll = _euler(self._q)
            self._q = _quat_from_euler(yaw, pitch, roll)
        if t is not None:
            t = _number("reset: t", t)
            self.last_fusion_t = t
            self._last_att_t = t
        self._p = p
        self._v = vv
        self._aligned = True
        self._reacq_until = None
        self._z_prev = None
        self._clear_history()
        for m in (self.pos_model, self.tilt_model, self.yaw_model):
            m.P = [row[:] for row in m.P_post]
            m.ts = t if t is not None else self._t

    # --------------------------------------------------------------- predict
    def predict(self, t: float, gyro: Sequence[float], accel: Sequence[float]) -> bool:
        """Propagate with one IMU sample taken at ``t`` (s).

        Parameters
        ----------
        t : float
            Sample time (s); the step is ``t`` minus the previous sample's time.
        gyro : 3 floats
            Body rates, FRD (rad/s), biased.
        accel : 3 floats
            Specific force, FRD (m/s^2), biased; ``[0, 0, -g]`` at rest.

        Returns
        -------
        bool
            False when the sample was rejected (non-finite, or ``t`` not after the
            previous sample); the state is then unchanged.
        """
        try:
            gx, gy, gz = gyro
            fx, fy, fz = accel
        except (TypeError, ValueError):
            raise ValueError("predict: gyro and accel must each be 3 numbers") from None
        if not math.isfinite(t + gx + gy + gz + fx + fy + fz):
            self.imu_rejected_count += 1
            return False
        bg = self._bg
        wx, wy, wz = gx - bg[0], gy - bg[1], gz - bg[2]
        tp = self._t
        q0, q1, q2, q3 = self._q
        p = self._p
        if tp is not None:
            dt = t - tp
            if dt <= 0.0:
                self.imu_rejected_count += 1
                return False
            self._dt = dt
            h = 0.5 * dt
            a0 = q0 - h * (q1 * wx + q2 * wy + q3 * wz)
            a1 = q1 + h * (q0 * wx + q2 * wz - q3 * wy)
            a2 = q2 + h * (q0 * wy - q1 * wz + q3 * wx)
            a3 = q3 + h * (q0 * wz + q1 * wy - q2 * wx)
            k = 1.0 / math.sqrt(a0 * a0 + a1 * a1 + a2 * a2 + a3 * a3)
            q0, q1, q2, q3 = a0 * k, a1 * k, a2 * k, a3 * k
            self._q = (q0, q1, q2, q3)
            ba = self._ba
            fx -= ba[0]
            fy -= ba[1]
            fz -= ba[2]
            q22, q33, q11 = q2 * q2, q3 * q3, q1 * q1
            q12, q03, q13, q02, q23, q01 = q1 * q2, q0 * q3, q1 * q3, q0 * q2, q2 * q3, q0 * q1
            ax = (1.0 - 2.0 * (q22 + q33)) * fx + 2.0 * (q12 - q03) * fy + 2.0 * (q13 + q02) * fz
            ay = 2.0 * (q12 + q03) * fx + (1.0 - 2.0 * (q11 + q33)) * fy + 2.0 * (q23 - q01) * fz
            az = (2.0 * (q13 - q02) * fx + 2.0 * (q23 + q01) * fy
                  + (1.0 - 2.0 * (q11 + q22)) * fz + self.g)
            v = self._v
            hdt = h * dt
            p[0] += v[0] * dt + ax * hdt
            p[1] += v[1] * dt + ay * hdt
            p[2] += v[2] * dt + az * hdt
            v[0] += ax * dt
            v[1] += ay * dt
            v[2] += az * dt
        self._t = t
        self._w = (wx, wy, wz)
        i = self._bi
        _ROW.pack_into(self._buf, 64 * i, t, p[0], p[1], p[2], q0, q1, q2, q3)
        i += 1
        self._bi = 0 if i == self._nbuf else i
        if self._bn < self._nbuf:
            self._bn += 1
        return True

    # ------------------------------------------------------------------ fuse
    def _log_after(self, ti: float) -> list:
        """The logged corrections made after ``ti`` (their ``T`` > ``ti``), oldest first.

        The log is appended in time order, and each entry's ``T`` is the estimator's
        time when it was made, which never decreases (IMU samples only move forward;
        a reset clears the log). So the entries with ``T <= ti``, which no look-up
        at ``ti`` applies, are a prefix of the log and are not visited."""
        rel = []
        for c in reversed(self._log):
            if c[1] <= ti:
                break
            rel.append(c)
        rel.reverse()
        return rel

    def _corrected(self, e):
        """A buffer entry with the corrections logged after it was recorded applied:
        ``((px, py, pz), q)``."""
        ti = e[0]
        px, py, pz = e[1], e[2], e[3]
        q = (e[4], e[5], e[6], e[7])
        for c in self._log_after(ti):
            tsk, Tk, dp, dv, dc, dq, cg = c
            if tsk <= ti < Tk:
                s = ti - tsk
                hs = 0.5 * s * s
                px += dp[0] + dv[0] * s - dc[0] * hs
                py += dp[1] + dv[1] * s - dc[1] * hs
                pz += dp[2] + dv[2] * s - dc[2] * hs
                if dq is not None:
                    q = _qmul(dq, q)
                    if cg is not None:
                        q = _qmul(_qexp(-cg[0] * s, -cg[1] * s, -cg[2] * s), q)
        return (px, py, pz), q

    def _lookup(self, ts: float, strict: bool = False):
        """Position and attitude at ``ts`` (s) from the buffer, as corrected since;
        clamped to the oldest entry (``strict``: None when older than the buffer);
        None when the buffer is empty."""
        n = self._bn
        if n == 0:
            return None
        N = self._nbuf
        buf = self._buf               # row i: buf[8 i : 8 i + 8]; buf[8 i] is its time
        newest = (self._bi - 1) % N
        tn = buf[8 * newest]
        if ts >= tn:
            return self._corrected(_ROW.unpack_from(buf, 64 * newest))
        k = int((tn - ts) / self._dt) if self._dt > 0 else 0
        k = min(max(k, 0), n - 1)
        # k = steps back from the newest to the last entry at or before ts.
        while k < n - 1 and buf[8 * ((newest - k) % N)] > ts:
            k += 1
        while k > 0 and buf[8 * ((newest - k + 1) % N)] <= ts:
            k -= 1
        a = _ROW.unpack_from(buf, 64 * ((newest - k) % N))
        if a[0] > ts and strict:
            return None
        if a[0] >= ts or k == 0:
            return self._corrected(a)     # exact hit, or older than the buffer
        b = _ROW.unpack_from(buf, 64 * ((newest - k + 1) % N))
        ta, tb = a[0], b[0]
        f = (ts - ta) / (tb - ta)
        # self._corrected(a) and self._corrected(b) in one pass over the log (each
        # accumulates its own corrections in the log's order, as _corrected does).
        ax, ay, az = a[1], a[2], a[3]
        bx, by, bz = b[1], b[2], b[3]
        qa = (a[4], a[5], a[6], a[7])
        qb = (b[4], b[5], b[6], b[7])
        for c in self._log_after(ta):
            tsk = c[0]
            if tsk > tb:
                continue
            Tk = c[1]
            if not ta < Tk:
                continue
            tsk, Tk, dp, dv, dc, dq, cg = c
            if tsk <= ta:       # and ta < Tk
                s = ta - tsk
                hs = 0.5 * s * s
                ax += dp[0] + dv[0] * s - dc[0] * hs
                ay += dp[1] + dv[1] * s - dc[1] * hs
                az += dp[2] + dv[2] * s - dc[2] * hs
                if dq is not None:
                    qa = _qmul(dq, qa)
                    if cg is not None:
                        qa = _qmul(_qexp(-cg[0] * s, -cg[1] * s, -cg[2] * s), qa)
            if tb < Tk:         # and tsk <= tb
                s = tb - tsk
                hs = 0.5 * s * s
                bx += dp[0] + dv[0] * s - dc[0] * hs
                by += dp[1] + dv[1] * s - dc[1] * hs
                bz += dp[2] + dv[2] * s - dc[2] * hs
                if dq is not None:
                    qb = _qmul(dq, qb)
                    if cg is not None:
                        qb = _qmul(_qexp(-cg[0] * s, -cg[1] * s, -cg[2] * s), qb)
        g = 1.0 - f
        a0, a1, a2, a3 = qa
        b0, b1, b2, b3 = qb
        if a0 * b0 + a1 * b1 + a2 * b2 + a3 * b3 < 0.0:
            b0, b1, b2, b3 = -b0, -b1, -b2, -b3
        w, x, y, z = g * a0 + f * b0, g * a1 + f * b1, g * a2 + f * b2, g * a3 + f * b3
        kq = 1.0 / math.sqrt(w * w + x * x + y * y + z * z)
        return (g * ax + f * bx, g * ay + f * by, g * az + f * bz), (w * kq, x * kq, y * kq, z * kq)

    def _reject(self, why: str) -> bool:
        self.rejected_count += 1
        self.last_reject_reason = why
        return False

    #: Fuse the common case with :func:`sitl.fusion.core` when numba is there (the same
    #: results; False: always in Python).
    compiled_fusion = True
    #: How many fusions the compiled core made.
    compiled_count = 0

    def _fuse_compiled(self, core, t, ts, t_state, r, mq, hq) -> bool:
        """The common case of :meth:`fuse` (tracked position and attitude, a
        quaternion) through :func:`sitl.fusion.core`: the same floats as the Python
        code below. False, with nothing changed, when the position gate fails."""
        pm, tm, ym = self.pos_model, self.tilt_model, self.yaw_model
        P, Pt, Py = pm.P, tm.P, ym.P
        p, v, q, ba, bg = self._p, self._v, self._q, self._ba, self._bg
        nan = math.nan
        _FIN.pack_into(
            self._farr, 0, t, ts, t_state, r[0], r[1], r[2], mq[0], mq[1], mq[2], mq[3],
            hq[0], hq[1], hq[2], hq[3], p[0], p[1], p[2], v[0], v[1], v[2],
            q[0], q[1], q[2], q[3], ba[0], ba[1], ba[2], bg[0], bg[1], bg[2],
            *P[0], *P[1], *P[2], nan if pm.ts is None else pm.ts,
            *Pt[0], *Pt[1], nan if tm.ts is None else tm.ts,
            *Py[0], *Py[1], nan if ym.ts is None else ym.ts,
            pm.q[0], pm.q[1], pm.r, *pm.K, tm.q[0], tm.q[1], tm.r, *tm.K,
            ym.q[0], ym.q[1], ym.r, *ym.K, self.gate, self.gate_min, self.att_gate_min)
        core(self._farr)
        (code, att_ok, p0, p1, p2, v0, v1, v2, q0, q1, q2, q3, a0, a1, a2, g0, g1, g2,
         c00, c01, c02, c10, c11, c12, c20, c21, c22, pts,
         t00, t01, t10, t11, tts, y00, y01, y10, y11, yts,
         dp0, dp1, dp2, dv0, dv1, dv2, dc0, dc1, dc2, dq0, dq1, dq2, dq3,
         cg0, cg1, cg2) = _FOUT.unpack_from(self._farr, 8 * _fusion.CODE)
        if code != _fusion.FUSED:
            return False
        self.compiled_count += 1
        p[0], p[1], p[2] = p0, p1, p2
        v[0], v[1], v[2] = v0, v1, v2
        ba[0], ba[1], ba[2] = a0, a1, a2
        pm.P = [[c00, c01, c02], [c10, c11, c12], [c20, c21, c22]]
        pm.ts = pts
        dq = cg = None
        if att_ok:
            self._q = (q0, q1, q2, q3)
            bg[0], bg[1], bg[2] = g0, g1, g2
            tm.P = [[t00, t01], [t10, t11]]
            tm.ts = tts
            ym.P = [[y00, y01], [y10, y11]]
            ym.ts = yts
            dq = (dq0, dq1, dq2, dq3)
            cg = (cg0, cg1, cg2)
            self._aligned = True
            self._last_att_t = t
        else:
            self.att_rejected_count += 1
            self.last_reject_reason = "attitude innovation beyond the gate"
        self._log_correction(ts, t_state, (dp0, dp1, dp2), (dv0, dv1, dv2), (dc0, dc1, dc2),
                             dq, cg)
        return True

    def _log_correction(self, ts, t_state, dp, dv, dc, dq, cg) -> None:
        """Log the correction made at ``ts`` for later look-ups into the buffer, make the
        newest entry (recorded at ``t_state``, before this correction) the corrected
        state, and drop the log entries no look-up can reach any more."""
        if self.delay_compensation and t_state - ts > 0.0:
            self._log.append((ts, t_state, dp, dv, dc, dq, cg))
        if self._bn and self._t is not None:
            qn, pn = self._q, self._p
            _ROW.pack_into(self._buf, 64 * ((self._bi - 1) % self._nbuf), self._t,
                           pn[0], pn[1], pn[2], *qn)
        oldest = t_state - self.max_delay - 0.05
        log = self._log
        while log and log[0][1] < oldest:
            log.popleft()

    def fuse(self, t: float, meas: VisionMeasurement) -> bool:
        """Fuse one vision measurement at vehicle time ``t`` (s).

        ``meas.t_sample`` is when it was captured (s, same clock, <= ``t``);
        ``meas.pos`` NED (m); ``meas.quat`` body-to-NED (w, x, y, z) or None.

        Returns
        -------
        bool
            True when (at least its position) was fused or used for a reset; False
            when rejected (see :attr:`last_reject_reason`), the estimate unchanged.
        """
        if type(t) is not float or not _isfinite(t):
            t = _number("fuse: t", t)
        # Plain floats pass as they are; anything else goes through float() (as before).
        try:
            ts = meas.t_sample
            if type(ts) is not float:
                ts = float(ts)
            zx, zy, zz = meas.pos
            if type(zx) is not float or type(zy) is not float or type(zz) is not float:
                zx, zy, zz = float(zx), float(zy), float(zz)
            mq = meas.quat
            if mq is not None:
                if type(mq) is tuple and len(mq) == 4:
                    q0, q1, q2, q3 = mq
                    if (type(q0) is not float or type(q1) is not float or type(q2) is not float
                            or type(q3) is not float):
                        mq = (float(q0), float(q1), float(q2), float(q3))
                else:
                    mq = tuple(float(v) for v in mq)
        except (TypeError, ValueError, AttributeError):
            return self._reject("malformed measurement")
        if not _isfinite(ts):
            return self._reject("t_sample not finite")
        if not (_isfinite(zx) and _isfinite(zy) and _isfinite(zz)):
            return self._reject("position not finite")
        if mq is not None:
            if len(mq) != 4:
                return self._reject("quaternion not finite")
            q0, q1, q2, q3 = mq
            if not (_isfinite(q0) and _isfinite(q1) and _isfinite(q2) and _isfinite(q3)):
                return self._reject("quaternion not finite")
            n2 = q0 * q0 + q1 * q1 + q2 * q2 + q3 * q3
            if abs(n2 - 1.0) > 2e-3:
                return self._reject("quaternion not unit")
            k = 1.0 / math.sqrt(n2)          # _qnorm(mq)
            mq = (q0 * k, q1 * k, q2 * k, q3 * k)
        if ts > t + 1e-6:
            return self._reject("t_sample in the future")
        if t - ts > self.max_delay + 1e-9:
            return self._reject("measurement older than max_delay")

        t_state = self._t if self._t is not None else t
        if not self.delay_compensation:
            ts = t_state
        ts = min(ts, t_state)
        hist = self._lookup(ts)
        if hist is None:
            hp, hq = tuple(self._p), self._q
        else:
            hp, hq = hist
        r = (zx - hp[0], zy - hp[1], zz - hp[2])

        lf = self.last_fusion_t
        reacquire = lf is None or t - lf > self.timeout
        if mq is not None and not reacquire and self.compiled_fusion:
            la = self._last_att_t
            if self._aligned and la is not None and t - la <= self.timeout:
                core = _fusion.load()
                if core is not None and self._fuse_compiled(core, t, ts, t_state, r, mq, hq):
                    self._z_prev = (ts, (zx, zy, zz))
                    self.fused_count += 1
                    self.last_fusion_t = t
                    return True
                # The position gate failed: decided below, in Python (nothing changed).

        pm = self.pos_model
        P_prior = pm.prior(ts)
        vel_reset = False
        if not reacquire:
            lim = self.gate * self.gate * pm.innovation_var(P_prior)
            lim = max(lim, self.gate_min * self.gate_min)
            if max(r[0] * r[0], r[1] * r[1], r[2] * r[2]) > lim:
                ru, zp = self._reacq_until, self._z_prev
                prev = None
                if ru is not None and t <= ru and zp is not None and ts - zp[0] > 1e-3:
                    prev = self._lookup(zp[0], strict=True)
                if prev is None:
                    return self._reject("position innovation beyond the gate")
                # Soon after a reset: the velocity is off. Measured displacement since
                # the previous measurement minus the estimated one, over the time.
                vel_reset = True
                dtr = ts - zp[0]
                pp = prev[0]
                dv = tuple(((z - zq) - (h - hq)) / dtr
                           for z, zq, h, hq in zip((zx, zy, zz), zp[1], hp, pp))

        # Attitude innovation (NED small rotation taking the estimate to the measurement).
        att = None
        att_reset = False
        if mq is not None:
            e = _qlog(_qmul(mq, (hq[0], -hq[1], -hq[2], -hq[3])))
            Pt, Py = self.tilt_model.prior(ts), self.yaw_model.prior(ts)
            la = self._last_att_t
            stale = (not self._aligned) or la is None or t - la > self.timeout
            g2 = self.gate * self.gate
            amin2 = self.att_gate_min * self.att_gate_min
            lt = max(g2 * self.tilt_model.innovation_var(Pt), amin2)
            ly = max(g2 * self.yaw_model.innovation_var(Py), amin2)
            ok = e[0] * e[0] <= lt and e[1] * e[1] <= lt and e[2] * e[2] <= ly
            if ok:
                att = (e, Pt, Py)
            elif stale or reacquire:
                att = (e, Pt, Py)
                att_reset = True
            else:
                self.att_rejected_count += 1
                self.last_reject_reason = "attitude innovation beyond the gate"

        # ---- corrections at ts (error-state estimates), then carried to now.
        if reacquire or vel_reset:
            dp = r
            if vel_reset:
                pm.reset(P_prior, ts, rate_var=2.0 * pm.r / (dtr * dtr))
            else:
                dv = (0.0, 0.0, 0.0)
                pm.reset(P_prior, ts)
                self._reacq_until = t + self.timeout
            dc = (0.0, 0.0, 0.0)
            self.reset_count += 1
        else:
            k0, k1, k2 = pm.K
            dp = (k0 * r[0], k0 * r[1], k0 * r[2])
            dv = (k1 * r[0], k1 * r[1], k1 * r[2])
            dc = (k2 * r[0], k2 * r[1], k2 * r[2])
            pm.update(P_prior, ts)

        tau = t_state - ts
        hh = 0.5 * tau * tau
        p, v = self._p, self._v
        p[0] += dp[0] + dv[0] * tau - dc[0] * hh
        v[0] += dv[0] - dc[0] * tau
        p[1] += dp[1] + dv[1] * tau - dc[1] * hh
        v[1] += dv[1] - dc[1] * tau
        p[2] += dp[2] + dv[2] * tau - dc[2] * hh
        v[2] += dv[2] - dc[2] * tau
        q_now = self._q
        if dc[0] or dc[1] or dc[2]:
            db = _rot_t(q_now, dc)
            ba = self._ba
            ba[0] += db[0]
            ba[1] += db[1]
            ba[2] += db[2]

        dq = cg = None
        if att is not None:
            e, Pt, Py = att
            if att_reset:
                dq = _qexp(*e)
                self.tilt_model.reset(Pt, ts)
                self.yaw_model.reset(Py, ts)
                self._q = _qnorm(_qmul(dq, q_now))
            else:
                kt0, kt1 = self.tilt_model.K
                ky0, ky1 = self.yaw_model.K
                dth = (kt0 * e[0], kt0 * e[1], ky0 * e[2])
                cg = (kt1 * e[0], kt1 * e[1], ky1 * e[2])
                self.tilt_model.update(Pt, ts)
                self.yaw_model.update(Py, ts)
                dq = _qexp(*dth)
                now = _qexp(dth[0] - cg[0] * tau, dth[1] - cg[1] * tau, dth[2] - cg[2] * tau)
                self._q = _qnorm(_qmul(now, q_now))
                db = _rot_t(q_now, cg)
                bg = self._bg
                bg[0] += db[0]
                bg[1] += db[1]
                bg[2] += db[2]
            self._aligned = True
            self._last_att_t = t

        self._log_correction(ts, t_state, dp, dv, dc, dq, cg)
        self._z_prev = (ts, (zx, zy, zz))
        self.fused_count += 1
        self.last_fusion_t = t
        return True
