"""The paper's LQR, with and without integral action, its mixer and the 1 kHz controller.

Design once, step cheaply: :func:`design_gains` solves the Riccati equation with
python-control; the step itself (a 4x12 or 4x15 matrix-vector product, a rotation
into the heading frame and the mixer) is :mod:`mavform.flight.stages`, the code the
simulator's firmware runs compiled and the companion-side process runs through
:class:`LQRController`.
"""

from __future__ import annotations

import functools
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np

from mavform.core import jit
from mavform.core.model import (
    INPUT_NAMES,
    INTEGRAL_NAMES,
    STATE_NAMES,
    QuadParams,
    hover_trim,
    linearize,
)
from mavform.flight import stages as flight

#: The paper's weights (Eq. 11).
PAPER_Q = (75.0, 75.0, 1150.0, 5.0, 8.0, 8.0, 15.0, 15.0, 600.0, 8.0, 8.0, 1.0)
PAPER_R = (150.0, 150.0, 150.0, 150.0)
#: The paper's weights on the three integral states (Sec. IV.B). With R = 150 they give
#: an integral gain of sqrt(0.01 / 150) = 0.008 N/(m s): a z-error time constant of about
#: 340 s, which is why the paper saw no effect. Kept to reproduce the paper.
PAPER_Q_INTEGRAL = (0.01, 0.01, 0.01)
#: Our integral weights: the integral pole at about 1 rad/s in z and 0.3 rad/s in x, y,
#: so a 10 % mass error is removed within a few seconds (see tests/test_control.py).
DEFAULT_Q_INTEGRAL = (100.0, 100.0, 1000.0)

GATE_AXES = {"x": 0, "y": 1, "z": 2, "norm": -1}


def _diag_weights(name: str, values, n: int) -> np.ndarray:
    arr = np.asarray(values, dtype=float)
    if arr.ndim == 2 and arr.shape != (n, n):
        raise ValueError(f"{name} must be {n}x{n}, got shape {arr.shape}")
    if arr.ndim != 2 and arr.shape != (n,):
        raise ValueError(f"{name} must have {n} diagonal weights, got {arr.size}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite, got {arr.tolist()}")
    if arr.ndim == 2 and not np.allclose(arr, arr.T):
        raise ValueError(f"{name} must be symmetric")
    return arr if arr.ndim == 2 else np.diag(arr)


def design_lqr(A, B, Q, R) -> np.ndarray:
    """Continuous-time LQR gain ``K`` (u = -K x) with python-control: ``A`` (n, n),
    ``B`` (n, m), ``Q`` (n, n) or its n diagonal weights (positive semi-definite),
    ``R`` (m, m) or m diagonal weights (positive definite). ValueError naming the
    offending field: wrong size, NaN, Q or R not definite, (A, B) not stabilisable."""
    A = np.asarray(A, dtype=float)
    B = np.asarray(B, dtype=float)
    if A.ndim != 2 or A.shape[0] != A.shape[1]:
        raise ValueError(f"A must be square, got shape {A.shape}")
    n = A.shape[0]
    if B.ndim != 2 or B.shape[0] != n:
        raise ValueError(f"B must have {n} rows, got shape {B.shape}")
    if not (np.all(np.isfinite(A)) and np.all(np.isfinite(B))):
        raise ValueError("A and B must be finite")
    m = B.shape[1]
    Qm = _diag_weights("Q", Q, n)
    Rm = _diag_weights("R", R, m)
    if np.min(np.linalg.eigvalsh(Qm)) < -1e-12 * max(1.0, np.abs(Qm).max()):
        raise ValueError("Q must be positive semi-definite")
    if np.min(np.linalg.eigvalsh(Rm)) <= 0:
        raise ValueError("R must be positive definite")
    # Stabilisability (PBH test on the unstable and marginal modes).
    for lam in np.linalg.eigvals(A):
        if lam.real >= -1e-9:
            M = np.hstack([A - lam * np.eye(n), B])
            if np.linalg.matrix_rank(M, tol=1e-9) < n:
                raise ValueError(f"(A, B) is not stabilisable: the mode at {lam:.3g} is "
                                 "uncontrollable")
    import control as ct  # python-control (and its scipy/matplotlib imports) only when designing

    try:
        K, _, _ = ct.lqr(A, B, Qm, Rm)
    except Exception as exc:  # python-control raises several types
        raise ValueError(f"LQR design failed: {exc}") from None
    return np.asarray(K)


def integral_model(A, B):
    """Augment (A, B) with the integrals of the three position errors (15 states)."""
    n, m = B.shape
    Aa = np.zeros((n + 3, n + 3))
    Aa[:n, :n] = A
    Aa[n, 0] = Aa[n + 1, 1] = Aa[n + 2, 2] = 1.0
    Ba = np.vstack([B, np.zeros((3, m))])
    return Aa, Ba


@dataclass
class GainSet:
    """A designed gain matrix with the weights and model it came from."""

    #: (4, 12), or (4, 15) with integral action; SI units, columns in the order of
    #: :data:`mavform.core.model.STATE_NAMES` (then :data:`~mavform.core.model.INTEGRAL_NAMES`).
    K: np.ndarray
    Q: tuple                  # the diagonal weights used
    R: tuple
    integral: bool = False
    params: QuadParams = field(default_factory=QuadParams)    # the model designed for
    name: str = "default"     # a free label (e.g. the vehicle it was tuned for)

    def __post_init__(self) -> None:
        self.K = np.asarray(self.K, dtype=float)
        n = 15 if self.integral else 12
        if self.K.shape != (4, n):
            raise ValueError(f"K must be 4x{n} for integral={self.integral}, "
                             f"got shape {self.K.shape}")
        if not np.all(np.isfinite(self.K)):
            raise ValueError("K must be finite")

    @property
    def state_names(self) -> tuple:
        return STATE_NAMES + (INTEGRAL_NAMES if self.integral else ())

    def to_dict(self) -> dict:
        return {
            "format": "mavform-gains/1",
            "name": self.name,
            "integral": self.integral,
            "states": list(self.state_names),
            "inputs": list(INPUT_NAMES),
            "K": self.K.tolist(),
            "Q": [float(q) for q in self.Q],
            "R": [float(r) for r in self.R],
            "params": self.params.to_dict(),
        }

    def save(self, path) -> None:
        """Write the gain file (JSON)."""
        Path(path).write_text(json.dumps(self.to_dict(), indent=2) + "\n")

    @classmethod
    def from_dict(cls, d: dict, source: str = "gain file") -> "GainSet":
        if not isinstance(d, dict):
            raise ValueError(f"{source}: expected a JSON object")
        for key in ("K", "integral"):
            if key not in d:
                raise ValueError(f"{source}: missing key '{key}'")
        integral = d["integral"]
        if not isinstance(integral, bool):
            raise ValueError(f"{source}: 'integral' must be true or false")
        try:
            K = np.asarray(d["K"], dtype=float)
        except (TypeError, ValueError):
            raise ValueError(f"{source}: 'K' must be a matrix of numbers") from None
        params = QuadParams.from_dict(d["params"]) if "params" in d else QuadParams()
        try:
            return cls(K=K, Q=tuple(float(q) for q in d.get("Q", ())),
                       R=tuple(float(r) for r in d.get("R", ())), integral=integral,
                       params=params, name=str(d.get("name", "default")))
        except ValueError as exc:
            raise ValueError(f"{source}: {exc}") from None

    @classmethod
    def load(cls, path) -> "GainSet":
        """Read a gain file written by :meth:`save` (or ``mavform gains --out``)."""
        path = Path(path)
        try:
            text = path.read_text()
        except OSError as exc:
            raise ValueError(f"{path}: cannot read gain file ({exc.strerror})") from None
        try:
            d = json.loads(text)
        except json.JSONDecodeError as exc:
            raise ValueError(f"{path}: not valid JSON (line {exc.lineno}: {exc.msg})") from None
        return cls.from_dict(d, source=str(path))


def design_gains(params: QuadParams = QuadParams(), q: Sequence[float] | None = None,
                 r: Sequence[float] | None = None, integral: bool = False,
                 name: str = "default") -> GainSet:
    """Design the paper's LQR (or its 15-state integral variant) about hover: ``q``, 12
    (15 with ``integral``) diagonal weights, default the paper's Q (extended by
    :data:`DEFAULT_Q_INTEGRAL`); ``r``, 4, default the paper's R."""
    q = tuple(float(v) for v in (PAPER_Q + (DEFAULT_Q_INTEGRAL if integral else ())
                                 if q is None else q))
    r = tuple(float(v) for v in (PAPER_R if r is None else r))
    K = _design_cached(params, q, r, integral).copy()
    return GainSet(K=K, Q=q, R=r, integral=integral, params=params, name=name)


@functools.lru_cache(maxsize=64)
def _design_cached(params: QuadParams, q: tuple, r: tuple, integral: bool) -> np.ndarray:
    """The Riccati solution for one (model, weights) pair; N vehicles design once."""
    x_e, u_e = hover_trim(p=params)
    A, B = linearize(params, x_e, u_e)
    if integral:
        A, B = integral_model(A, B)
    K = design_lqr(A, B, q, r)
    K[np.abs(K) < 1e-10 * np.abs(K).max()] = 0.0  # Riccati round-off on structural zeros
    K.setflags(write=False)
    return K


class Mixer(jit.Row):
    """Torques and thrust to integer motor commands, and back.

    ``u -> s = mix^-1 u`` (squared spin rates), ``sigma = sqrt(s)``,
    ``mu = round((sigma - beta) / alpha)`` clamped to ``[mu_min, mu_max]`` (Eq. 12, 13);
    saturated, roll/pitch torque is kept first, yaw second
    (:func:`mavform.flight.stages.spin_squared`).

    One integer count of all four motors is ~0.11 N of thrust, which the paper's
    z gain (2.77 N/m) turns into a +-2 cm dead band in height. With ``dither``
    (default) the rounding residual of each motor is carried to the next step
    (first-order error diffusion): at 1 kHz, behind a 20 ms motor lag, the mean
    spin rate is then the requested one and the dead band vanishes. ``dither=False``
    rounds each step on its own, as the paper did. A view over one
    :data:`mavform.flight.stages.CTRL` row (shared with its :class:`LQRController`).
    """

    DTYPE = flight.CTRL
    saturated = jit.field("mix_sat", bool)

    def __init__(self, params: QuadParams = QuadParams(), dither: bool = True,
                 array=None, row: int = 0):
        self._bind(array, row)
        self.p = params
        r = self.record
        r["Mi"] = np.asarray(params.mix_inv, dtype=float)
        r["s_lo"], r["s_hi"] = params.sigma_min ** 2, params.sigma_max ** 2
        r["alpha"], r["beta"] = params.alpha, params.beta
        r["mu_lo"], r["mu_hi"] = params.mu_min, params.mu_max
        r["dither"] = bool(dither)
        r["res"] = 0.0
        r["mix_sat"] = 0

    def spin_squared(self, u: Sequence[float]) -> list[float]:
        """Squared spin rates ``s`` (rad^2/s^2) for ``u`` after desaturation."""
        return [float(v) for v in jit.call(flight.spin_squared, self._arg, self._i, *_floats(u, 4))]

    def motor_commands(self, u: Sequence[float]) -> list[int]:
        """Integer motor commands ``mu`` in ``[mu_min, mu_max]`` for ``u``."""
        jit.call(flight.mixer_commands, self._arg, self._i, *_floats(u, 4))
        return self._a["mu"][self._i].tolist()

    def sigma_of(self, mu: Sequence[float]) -> list[float]:
        """Inverse map for the simulator: motor command -> spin rate (rad/s)."""
        a, b = self.p.alpha, self.p.beta
        return [a * m + b for m in mu]

    def u_of(self, mu: Sequence[float]) -> np.ndarray:
        """Torques and thrust produced by motor commands ``mu`` (at steady spin)."""
        s = np.array(self.sigma_of(mu)) ** 2
        return self.p.mix @ s


def _floats(v, n: int) -> list[float]:
    out = [float(x) for x in v]
    if len(out) != n:
        raise ValueError(f"expected {n} numbers, got {len(out)}")
    return out


@dataclass
class IntegralConfig:
    """The paper's gated trapezoidal integrator, made configurable: it runs while the
    error on ``gate_axis`` ("x", "y", "z" as the paper, or "norm": 3-D) is below
    ``gate_threshold`` (m; the paper 0.25 m on z) and is reset to zero outside; each
    integral state is bounded by ``limit`` (m s), a second guard against wind-up."""

    gate_axis: str = "z"
    gate_threshold: float = 0.25
    limit: float = 1.0

    def __post_init__(self) -> None:
        if self.gate_axis not in GATE_AXES:
            raise ValueError(f"gate_axis must be one of {sorted(GATE_AXES)}, got {self.gate_axis!r}")
        if not (math.isfinite(self.gate_threshold) and self.gate_threshold > 0):
            raise ValueError(f"gate_threshold must be > 0 m, got {self.gate_threshold!r}")
        if not (math.isfinite(self.limit) and self.limit > 0):
            raise ValueError(f"limit must be > 0, got {self.limit!r}")


class Reference:
    """What the controller tracks: NED position (m), velocity (m/s), acceleration
    (m/s^2) and jerk (m/s^3) feed-forward, yaw (rad) and yaw rate (rad/s)."""

    __slots__ = ("pos", "vel", "acc", "yaw", "yaw_rate", "jerk")
    _VECTORS = ("pos", "vel", "acc", "jerk")

    def __init__(self, pos=(0.0, 0.0, 0.0), vel=(0.0, 0.0, 0.0), acc=(0.0, 0.0, 0.0),
                 yaw=0.0, yaw_rate=0.0, jerk=(0.0, 0.0, 0.0)):
        self.pos = (float(pos[0]), float(pos[1]), float(pos[2]))
        self.vel = (float(vel[0]), float(vel[1]), float(vel[2]))
        self.acc = (float(acc[0]), float(acc[1]), float(acc[2]))
        self.yaw = float(yaw)
        self.yaw_rate = float(yaw_rate)
        self.jerk = (float(jerk[0]), float(jerk[1]), float(jerk[2]))

    def check(self) -> None:
        """Raise ValueError naming the first non-finite field."""
        for name in self.__slots__:
            v = getattr(self, name)
            if not all(math.isfinite(x) for x in (v if name in self._VECTORS else (v,))):
                raise ValueError(f"reference.{name} must be finite, got {v}")

    def __repr__(self) -> str:
        return (f"Reference(pos={self.pos}, vel={self.vel}, acc={self.acc}, "
                f"yaw={self.yaw:.3f}, yaw_rate={self.yaw_rate:.3f})")


class LQRController(jit.Row):
    """The on-board controller: ``step(estimate, reference) -> motor commands``.

    Errors are expressed in the heading frame (rotated by the current yaw), so
    the gains designed at yaw = 0 hold at any heading; the yaw error is wrapped
    to [-pi, pi). Acceleration feed-forward sets the attitude and thrust trim;
    with ``tilt_compensation`` the thrust is divided by cos(roll) cos(pitch) so
    height holds while the vehicle leans (:func:`mavform.flight.stages.lqr_control`).

    ``gains`` 4x12, or 4x15 with the integrator of ``integral``; ``params`` the model
    the controller believes in (mass for the thrust trim, mixer; default the gain
    set's); ``dt`` the step period (s); ``dither`` see :class:`Mixer`; ``array``,
    ``row`` the :data:`mavform.flight.stages.CTRL` row to live in (default its own).
    """

    DTYPE = flight.CTRL
    saturated = jit.field("saturated", bool)

    def __init__(self, gains: GainSet, params: QuadParams | None = None, dt: float = 0.001,
                 integral: IntegralConfig | None = None, tilt_compensation: bool = True,
                 dither: bool = True, array=None, row: int = 0):
        if not (math.isfinite(dt) and dt > 0):
            raise ValueError(f"dt must be > 0 s, got {dt!r}")
        self._bind(array, row)
        self.params = params or gains.params
        self.dt = float(dt)
        self.mixer = Mixer(self.params, dither=dither, array=self._a, row=self._i)
        self.integral_cfg = integral or IntegralConfig()
        self.configure(gains)
        self._mu = self._span("mu", 4)
        self._u = self._span("u", 4)
        p = self.params
        r = self.record
        r["tilt_comp"] = bool(tilt_compensation)
        r["dt"] = self.dt
        r["m"], r["g"] = p.m, p.g
        r["hover_thrust"], r["max_thrust"] = p.hover_thrust, p.max_thrust
        self.reset()

    def configure(self, gains: GainSet, integral: IntegralConfig | None = None) -> None:
        """Fly ``gains`` (and the integrator's gate) from the next step on."""
        self.gains = gains
        if integral is not None:
            self.integral_cfg = integral
        r = self.record
        K = np.zeros((4, 15))
        K[:, :gains.K.shape[1]] = gains.K
        r["K"] = K
        r["has_int"] = bool(gains.integral)
        r["gate_axis"] = GATE_AXES[self.integral_cfg.gate_axis]
        r["gate_thr"] = self.integral_cfg.gate_threshold
        r["int_limit"] = self.integral_cfg.limit
        r["rate_gain"] = (gains.K[0, 9], gains.K[1, 10], gains.K[2, 11])

    def reset(self) -> None:
        """Clear the integrator (on arming, mode change or reference jump)."""
        jit.call(flight.ctrl_reset, self._arg, self._i)

    @property
    def u(self) -> list[float]:
        """The last torques and thrust (N m, N)."""
        return self._u.tolist()

    @property
    def thrust(self) -> float:
        """The last thrust command (N)."""
        return self._u[3]

    @property
    def integ(self) -> list[float]:
        """The integral states (m s), world frame."""
        return self._a["integ"][self._i].tolist()

    def _args(self, x, ref):
        if type(x) is np.ndarray:
            x = x.tolist()
        if len(x) != 12:
            raise ValueError(f"estimate must have 12 elements, got {len(x)}")
        x = tuple(float(v) for v in x)
        if not math.isfinite(sum(x)):
            bad = [i for i, v in enumerate(x) if not math.isfinite(v)]
            raise ValueError(f"estimate.{STATE_NAMES[bad[0]] if bad else '?'} must be finite")
        ref.check()
        return (self._arg, self._i, x, ref.pos, ref.vel, ref.acc, ref.yaw, ref.yaw_rate,
                ref.jerk)

    def control(self, x: Sequence[float], ref: Reference) -> list[float]:
        """Torques and thrust ``u = u_e - K x_c`` (before the mixer), list of 4."""
        jit.call(flight.lqr_control, *self._args(x, ref))
        return self.u

    def step(self, estimate: Sequence[float], reference: Reference) -> list[int]:
        """One control step: integer motor commands (4, in ``[mu_min, mu_max]``)."""
        jit.call(flight.lqr_step, *self._args(estimate, reference))
        return self._mu.tolist()
