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
* **One source.** The arithmetic (prediction, look-ups, gating, fusion, resets) is
  :mod:`sitl.fw.estimate`, run compiled in the vehicle step; :class:`Estimator` is a
  view over one row of its record (tests, tools, the commander).

Frames and units: NED world, body FRD, SI units, radians; quaternions body-to-NED
``(w, x, y, z)``; times in seconds on the vehicle's clock (passed in, no clocks here).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import scipy.linalg

from mavform.core import jit, rotations
from sitl import fw
from sitl.api import VisionMeasurement
from sitl.fw import estimate as fest

G = 9.81
_isfinite = math.isfinite


def _number(name: str, v, lo: float | None = None, strict: bool = False) -> float:
    try:
        f = float(v)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number, got {v!r}") from None
    if not math.isfinite(f):
        raise ValueError(f"{name} must be finite, got {v!r}")
    if lo is not None and (f <= lo if strict else f < lo):
        raise ValueError(f"{name} must be {'>' if strict else '>='} {lo:g}, got {v!r}")
    return f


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


class Estimator(jit.Row):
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

    DTYPE = fest.EST
    MODULES = fw.MODULES
    fused_count = jit.field("fused", int)
    rejected_count = jit.field("rejected", int)
    att_rejected_count = jit.field("att_rejected", int)
    reset_count = jit.field("resets", int)
    imu_rejected_count = jit.field("imu_rejected", int)
    timeout = jit.field("timeout")
    noaid_timeout = jit.field("noaid_timeout")
    _bg = jit.field("bg")

    def __init__(self, timeout: float = 0.4, noaid_timeout: float = 5.0, gate: float = 5.0,
                 gate_min: float = 0.05,
                 att_gate_min: float = 0.02, pos_noise: float = 0.001,
                 att_noise: float = 0.003, yaw_noise: float = 0.003,
                 accel_noise: float = 0.02, accel_bias_walk: float = 0.01,
                 gyro_noise: float = 0.001, gyro_bias_walk: float = 3e-4,
                 meas_period: float = 0.02, max_delay: float = 0.3,
                 imu_rate_hz: float = 1000.0, delay_compensation: bool = True,
                 g: float = G, array=None, row: int = 0):
        cfg = {k: _number(k, v, 0.0, strict=True) for k, v in (
            ("timeout", timeout), ("noaid_timeout", noaid_timeout), ("gate", gate),
            ("pos_noise", pos_noise), ("att_noise", att_noise), ("yaw_noise", yaw_noise),
            ("accel_noise", accel_noise), ("accel_bias_walk", accel_bias_walk),
            ("gyro_noise", gyro_noise), ("gyro_bias_walk", gyro_bias_walk),
            ("meas_period", meas_period), ("imu_rate_hz", imu_rate_hz), ("g", g))}
        for k, v in (("gate_min", gate_min), ("att_gate_min", att_gate_min),
                     ("max_delay", max_delay)):
            cfg[k] = _number(k, v, 0.0)
        if (cfg["max_delay"] + 0.2) * cfg["imu_rate_hz"] + 16 > fest.NBUF:
            raise ValueError(f"max_delay {max_delay!r} s at {imu_rate_hz!r} Hz needs more than "
                             f"the {fest.NBUF} rows of the delay buffer")
        self.__dict__.update({k: v for k, v in cfg.items()
                              if k not in ("timeout", "noaid_timeout")})
        self.delay_compensation = bool(delay_compensation)
        self.pos_model = AxisModel("position", (self.accel_noise ** 2, self.accel_bias_walk ** 2),
                                   self.pos_noise ** 2, self.meas_period)
        self.tilt_model = AxisModel("angle", (self.gyro_noise ** 2, self.gyro_bias_walk ** 2),
                                    self.att_noise ** 2, self.meas_period)
        self.yaw_model = AxisModel("angle", (self.gyro_noise ** 2, self.gyro_bias_walk ** 2),
                                   self.yaw_noise ** 2, self.meas_period)
        self._bind(array, row)
        r = self.record
        self._a[self._i] = np.zeros((), fest.EST)
        i = self._i
        self._aligned = jit.cell(self._a, "aligned", i)
        self._lf = jit.cell(self._a, "last_fusion_t", i)
        self._noaid = jit.cell(self._a, "noaid_timeout", i)
        self._q = self._span("q", 4)
        r["q"] = (1.0, 0.0, 0.0, 0.0)
        for name in ("t", "last_fusion_t", "last_att_t", "reacq_until", "zp_t", "pts", "tts",
                     "yts"):
            r[name] = math.nan
        r["dt"] = 1.0 / self.imu_rate_hz
        pm, tm, ym = self.pos_model, self.tilt_model, self.yaw_model
        r["P"] = r["P_post"] = pm.P_post
        r["Pt"] = r["Pt_post"] = tm.P_post
        r["Py"] = r["Py_post"] = ym.P_post
        r["Kp"], r["Kt"], r["Ky"] = pm.K, tm.K, ym.K
        r["qp"], r["qt"], r["qy"] = pm.q, tm.q, ym.q
        r["rp"], r["rt"], r["ry"] = pm.r, tm.r, ym.r
        for k in ("timeout", "noaid_timeout", "gate", "gate_min", "att_gate_min", "max_delay",
                  "g"):
            r[k] = cfg[k]
        r["delay_comp"] = self.delay_compensation

    @classmethod
    def from_params(cls, params, **kwargs) -> Estimator:
        """An estimator configured from a :class:`sitl.params.ParamStore`
        (EKF2_NOAID_TOUT, EKF2_EVP_GATE); other arguments as keywords."""
        kw = {"noaid_timeout": params["EKF2_NOAID_TOUT"] * 1e-6, "gate": params["EKF2_EVP_GATE"]}
        kw.update(kwargs)
        return cls(**kw)

    # ------------------------------------------------------------------- views
    quat = jit.vector("q", "Attitude, body-to-NED unit quaternion (w, x, y, z).")
    pos = jit.vector("p", "Position, NED (m).")
    vel = jit.vector("v", "Velocity, NED (m/s).")
    rates = jit.vector("w", "Bias-corrected body rates of the last IMU sample, FRD (rad/s).")
    gyro_bias = jit.vector("bg", "Estimated gyro bias, body FRD (rad/s).")
    accel_bias = jit.vector("ba", "Estimated accelerometer bias, body FRD (m/s^2).")

    @property
    def euler(self) -> tuple[float, float, float]:
        """(yaw, pitch, roll), ZYX (rad)."""
        return rotations.euler_from_quat(self.quat)

    def _opt(self, name) -> float | None:
        v = float(self._a[name][self._i])
        return None if math.isnan(v) else v

    @property
    def t(self) -> float | None:
        """Time (s) of the last IMU sample, the time the state refers to."""
        return self._opt("t")

    @property
    def last_fusion_t(self) -> float | None:
        """Vehicle time (s) of the last fused measurement."""
        return self._opt("last_fusion_t")

    @property
    def last_reject_reason(self) -> str:
        """Why the last measurement (or its attitude) was rejected, '' if none yet."""
        return fest.REASONS[int(self._a["reason"][self._i])]

    @property
    def att_valid(self) -> bool:
        """The attitude has been aligned (from a vision quaternion or :meth:`reset`)
        and the state is finite."""
        return self._aligned[0] != 0 and math.isfinite(sum(self._q.tolist()))

    def pos_valid(self, t: float) -> bool:
        """True while a measurement was fused within :attr:`noaid_timeout` s of ``t`` (s)
        (EKF2_NOAID_TOUT: until then the estimate dead-reckons on the IMU)."""
        lf = self._lf[0]
        return lf == lf and t - lf <= self._noaid[0]

    def state12(self) -> list[float]:
        """``[o1 o2 o3 yaw pitch roll v1 v2 v3 w1 w2 w3]`` (Eq. 6): NED position (m),
        ZYX angles (rad), NED velocity (m/s), bias-corrected body rates (rad/s)."""
        return list(jit.call(fest.state12, self._arg, self._i))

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
        yaw = math.nan if yaw is None else _number("reset: yaw", yaw)
        t = math.nan if t is None else _number("reset: t", t)
        jit.call(fest.reset, self._arg, self._i, *p, yaw, *vv, t)

    # --------------------------------------------------------------- predict
    def predict(self, t: float, gyro: Sequence[float], accel: Sequence[float]) -> bool:
        """Propagate with one IMU sample taken at ``t`` (s): ``gyro`` body rates, FRD
        (rad/s, biased); ``accel`` specific force, FRD (m/s^2, biased; ``[0, 0, -g]``
        at rest). False when the sample was rejected (non-finite, or ``t`` not after
        the previous sample); the state is then unchanged."""
        try:
            gx, gy, gz = (float(v) for v in gyro)
            fx, fy, fz = (float(v) for v in accel)
        except (TypeError, ValueError):
            raise ValueError("predict: gyro and accel must each be 3 numbers") from None
        return bool(jit.call(fest.predict, self._arg, self._i, float(t), gx, gy, gz, fx, fy, fz))

    # ------------------------------------------------------------------ fuse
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
        t = _number("fuse: t", t)
        try:
            ts = float(meas.t_sample)
            zx, zy, zz = (float(v) for v in meas.pos)
            mq = meas.quat
            q = (1.0, 0.0, 0.0, 0.0) if mq is None else tuple(float(v) for v in mq)
        except (TypeError, ValueError, AttributeError):
            q = ()
        if len(q) != 4:
            r = self.record
            r["rejected"] += 1
            r["reason"] = fest.R_MALFORMED if q == () else fest.R_Q_NAN
            return False
        return bool(jit.call(fest.fuse, self._arg, self._i, t, ts, zx, zy, zz, mq is not None, *q))
