"""The vehicle's state estimate: a 1 kHz IMU strapdown fused with delayed external
vision (MOCAP) at ~50 Hz, like PX4's EKF2 with external vision, made small and fast.

* **Prediction** (:meth:`Estimator.predict`, every IMU sample): the attitude
  quaternion integrates the bias-corrected gyro; velocity and position integrate
  the bias-corrected specific force rotated to NED plus gravity
  (``a = R (f - b_a) + [0, 0, g]``). Each predicted position and attitude goes
  into a ring buffer.
* **Delayed-state correction** (:meth:`Estimator.fuse`): a measurement captured at
  ``t_sample`` (up to ``max_delay`` s ago) is compared with the *buffered* state at
  ``t_sample``; the correction is carried to now exactly as re-running the
  prediction from ``t_sample`` would carry it (a velocity correction ``dv`` made
  ``tau`` s ago is now ``dv tau`` of position, a bias correction has acted on the
  velocity for ``tau`` s). Corrections are logged so that later look-ups into the
  buffer see the corrected history (no innovation counted twice while in flight).
* **Constant gains**: each axis is a small linear error model whose steady-state
  Kalman gain is solved once (discrete Riccati at ``meas_period``). Position, per
  NED axis: (position, velocity, accel-bias error), ``p' = v, v' = -c + w_a,
  c' = w_c``; attitude, per NED axis (x, y tilt; z yaw): (angle, gyro-bias error),
  ``theta' = -c_g + w_g, c_g' = w_cg``; each measures its state 0. With the
  default noises: position/velocity time constant ~0.12 s, accelerometer bias ~2 s,
  attitude ~0.4 s, gyro bias ~3.3 s. The biases are body-frame states; the NED
  corrections are rotated into the body (exact for the isotropic position gains).
* **Gating**: each model's covariance is propagated and updated (Joseph form, the
  constant gain) at the measurement rate, to gate innovations: a position one
  beyond ``gate`` sigma (EKF2_EVP_GATE) on any axis and beyond ``gate_min`` rejects
  the whole measurement; an attitude one beyond ``gate`` sigma and ``att_gate_min``
  only its attitude part. The covariance grows during outages, so the gate widens.
  (5 sigma alone is ~6 mm with MOCAP; the floor lets the filter ride through what
  the IMU cannot see, e.g. the simulator's touchdown, which stops the vehicle
  without an accelerometer impulse.)
* **Timeout and re-acquisition**: ``pos_valid(t)`` holds while a measurement was
  fused within ``noaid_timeout`` s (EKF2_NOAID_TOUT; the estimate dead-reckons
  meanwhile). Fusion stops after ``timeout`` s without a measurement (0.4 s, as
  EKF2's), and the next (or the first ever) *resets* the position instead of being
  gated; for ``timeout`` s after such a reset a measurement failing the gate resets
  position and velocity (from the measured displacement since the previous one)
  instead of being rejected, so a velocity that went wrong in the outage cannot
  lock the filter out. An attitude not fused for ``timeout`` s (or never) is reset
  from the next measured quaternion that fails the gate. (So a persistent MOCAP jump
  or swap is rejected for ``timeout`` s and then accepted, as in PX4.)
* **Bad input** (NaN/inf, a non-unit quaternion, a time stamp from the future or
  older than the buffer) is rejected before anything changes.

The arithmetic is :mod:`sitl.fw.estimate`, run compiled in the vehicle step;
:class:`Estimator` is a view over one row of its record. NED world, body FRD, SI,
radians; quaternions body-to-NED ``(w, x, y, z)``; times in s on the vehicle's clock.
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
from sitl.sensors import number, vec3

G = 9.81


class AxisModel:
    """One axis of the error model (``kind`` "position" or "angle", see the module
    docstring; ``q`` = (noise PSD, bias-walk PSD), ``r`` the variance of state 0's
    measurement): its steady-state Kalman gain ``K`` for measurements every
    ``period`` s and posterior covariance ``P_post`` (n, n)."""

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
        cl = (np.eye(self.n) - np.outer(K, H[0])) @ Phi
        mags = np.abs(np.linalg.eigvals(cl))
        #: Closed-loop time constants of the error dynamics (s), sorted.
        self.time_constants = tuple(sorted(float(-self.period / math.log(m)) for m in mags))

    def phi(self, tau: float) -> list[list[float]]:
        """The transition over ``tau`` s."""
        if self.n == 3:
            return [[1.0, tau, -0.5 * tau * tau], [0.0, 1.0, -tau], [0.0, 0.0, 1.0]]
        return [[1.0, -tau], [0.0, 1.0]]

    def qd(self, tau: float) -> np.ndarray:
        """The process noise over ``tau`` s: the step's own closed form
        (:func:`sitl.fw.estimate.prior3` / ``prior2`` of a zero covariance)."""
        prior = fest.prior3 if self.n == 3 else fest.prior2
        return prior(np.zeros((self.n, self.n)), 0.0, float(tau), self.q[0], self.q[1])


class Estimator(jit.Row):
    """IMU strapdown + delayed vision, constant gains (see the module docstring).

    ``timeout`` (s, default 0.4): EKF2 stops fusing external vision after 2 x
    EV_MAX_INTERVAL (200 ms) without data (``ekf2/EKF/aid_sources/external_vision/
    ev_control.cpp``) and the next measurement resets the position. ``noaid_timeout``
    (s): EKF2_NOAID_TOUT (``Ekf::updateHorizontalDeadReckoningStatus``). ``gate``
    (sigma), ``gate_min`` (m), ``att_gate_min`` (rad): the innovation gates.

    The assumed noises: ``pos_noise`` (m; twice the MOCAP's), ``att_noise`` /
    ``yaw_noise`` (rad), 1 sigma of the vision tilt / heading; ``accel_noise``
    (m/s^2/sqrt(Hz); ~20x the IMU's white noise, covering attitude error times thrust
    and unmodelled effects), ``accel_bias_walk`` (m/s^3/sqrt(Hz)), ``gyro_noise``
    (rad/s/sqrt(Hz)), ``gyro_bias_walk`` (rad/s^2/sqrt(Hz)). ``meas_period`` (s): the
    vision period the gains are designed for; ``max_delay`` (s): the oldest
    measurement accepted (EKF2_EV_DELAY's range); ``imu_rate_hz`` sizes the ring
    buffer; ``delay_compensation=False`` compares measurements with the current
    state, as if they were not delayed.

    ``timeout`` and ``noaid_timeout`` may be changed at run time. Counters:
    ``fused_count`` (resets included), ``rejected_count`` (whole),
    ``att_rejected_count`` (attitude part), ``reset_count`` (position resets),
    ``imu_rejected_count``.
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

    def __init__(self, timeout: float = 0.4, noaid_timeout: float = 5.0, gate: float = 5.0,
                 gate_min: float = 0.05,
                 att_gate_min: float = 0.02, pos_noise: float = 0.001,
                 att_noise: float = 0.003, yaw_noise: float = 0.003,
                 accel_noise: float = 0.02, accel_bias_walk: float = 0.01,
                 gyro_noise: float = 0.001, gyro_bias_walk: float = 3e-4,
                 meas_period: float = 0.02, max_delay: float = 0.3,
                 imu_rate_hz: float = 1000.0, delay_compensation: bool = True,
                 g: float = G, array=None, row: int = 0):
        cfg = {k: number(k, v, 0.0, strict=True) for k, v in (
            ("timeout", timeout), ("noaid_timeout", noaid_timeout), ("gate", gate),
            ("pos_noise", pos_noise), ("att_noise", att_noise), ("yaw_noise", yaw_noise),
            ("accel_noise", accel_noise), ("accel_bias_walk", accel_bias_walk),
            ("gyro_noise", gyro_noise), ("gyro_bias_walk", gyro_bias_walk),
            ("meas_period", meas_period), ("imu_rate_hz", imu_rate_hz), ("g", g))}
        for k, v in (("gate_min", gate_min), ("att_gate_min", att_gate_min),
                     ("max_delay", max_delay)):
            cfg[k] = number(k, v, 0.0)
        if (cfg["max_delay"] + 0.2) * cfg["imu_rate_hz"] + 16 > fest.NBUF:
            raise ValueError(f"max_delay {max_delay!r} s at {imu_rate_hz!r} Hz needs more than "
                             f"the {fest.NBUF} rows of the delay buffer")
        self.__dict__.update({k: v for k, v in cfg.items()
                              if k not in ("timeout", "noaid_timeout")})
        self.delay_compensation = bool(delay_compensation)
        gyro_q = (self.gyro_noise ** 2, self.gyro_bias_walk ** 2)
        self.pos_model = AxisModel("position", (self.accel_noise ** 2, self.accel_bias_walk ** 2),
                                   self.pos_noise ** 2, self.meas_period)
        self.tilt_model = AxisModel("angle", gyro_q, self.att_noise ** 2, self.meas_period)
        self.yaw_model = AxisModel("angle", gyro_q, self.yaw_noise ** 2, self.meas_period)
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
        for m, P, x in ((self.pos_model, "P", "p"), (self.tilt_model, "Pt", "t"),
                        (self.yaw_model, "Py", "y")):
            r[P] = r[P + "_post"] = m.P_post
            r["K" + x], r["q" + x], r["r" + x] = m.K, m.q, m.r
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

    def _optional(name, doc):                                 # noqa: N805
        def get(self) -> float | None:
            v = float(self._a[name][self._i])
            return None if math.isnan(v) else v
        return property(get, doc=doc)

    t = _optional("t", "Time (s) of the last IMU sample, the time the state refers to.")
    last_fusion_t = _optional("last_fusion_t", "Vehicle time (s) of the last fused measurement.")
    del _optional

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

    def reset(self, pos: Sequence[float], yaw: float | None = None,
              vel: Sequence[float] = (0.0, 0.0, 0.0), t: float | None = None) -> None:
        """Set the position (NED, m), heading (rad; tilt kept; None = keep) and
        velocity (NED, m/s, default zero). Biases are kept; the delay buffer is
        cleared. With ``t`` (s) the reset counts as a fusion at ``t`` for
        :meth:`pos_valid`; otherwise the next measurement re-acquires (resets the
        position to itself). Marks the attitude aligned."""
        p, vv = vec3("reset: pos", pos), vec3("reset: vel", vel)
        yaw = math.nan if yaw is None else number("reset: yaw", yaw)
        t = math.nan if t is None else number("reset: t", t)
        jit.call(fest.reset, self._arg, self._i, *p, yaw, *vv, t)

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

    def fuse(self, t: float, meas: VisionMeasurement) -> bool:
        """Fuse one vision measurement at vehicle time ``t`` (s): ``meas.t_sample`` when
        it was captured (s, same clock, <= ``t``), ``meas.pos`` NED (m), ``meas.quat``
        body-to-NED or None. True when (at least its position) was fused or used for a
        reset; False when rejected (:attr:`last_reject_reason`), the estimate unchanged."""
        t = number("fuse: t", t)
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
