"""The paper's quadrotor: parameters, equations of motion, trim and linearisation.

Frames and units follow ``PAPER.md``: NED world frame, SI units, ZYX Euler angles.
The 12-element state (Eq. 6) and the 4-element input are ordered as::

    x = [o1 o2 o3  yaw pitch roll  v1 v2 v3  w1 w2 w3]
    u = [tau1 tau2 tau3 thrust]

``o`` is the position (m), ``v`` the NED velocity (m/s), ``w`` the body angular
velocity (rad/s); ``tau`` are body torques (N m) and ``thrust`` is the total rotor
thrust (N) along the body -z axis.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields

import numpy as np

STATE_NAMES = ("o1", "o2", "o3", "yaw", "pitch", "roll", "v1", "v2", "v3", "w1", "w2", "w3")
INPUT_NAMES = ("tau1", "tau2", "tau3", "thrust")
INTEGRAL_NAMES = ("int_o1", "int_o2", "int_o3")

# Indices into the 12-state vector.
IX, IY, IZ, IYAW, IPITCH, IROLL, IVX, IVY, IVZ, IWX, IWY, IWZ = range(12)


def _check_finite(name: str, value) -> np.ndarray:
    arr = np.asarray(value, dtype=float)
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite, got {value!r}")
    return arr


@dataclass(frozen=True)
class QuadParams:
    """Physical constants of the paper's quadrotor (``PAPER.md``).

    Attributes
    ----------
    m : float
        Mass (kg).
    J1, J2, J3 : float
        Principal moments of inertia about body x, y, z (kg m^2).
    kF : float
        Rotor thrust coefficient (N s^2): thrust_i = kF * sigma_i^2.
    kM : float
        Rotor drag-torque coefficient (N m s^2).
    l : float
        Arm length, centre to rotor (m).
    alpha, beta : float
        Motor map of Eq. 13: sigma = alpha * mu + beta (rad/s).
    g : float
        Gravity (m/s^2), positive down in NED.
    mu_min, mu_max : int
        Integer motor command range.
    """

    m: float = 0.709
    J1: float = 0.0040
    J2: float = 0.0040
    J3: float = 0.0080
    kF: float = 7.49e-6
    kM: float = 1.309e-7
    l: float = 0.1725
    alpha: float = 3.8467
    beta: float = 100.5216
    g: float = 9.81
    mu_min: int = 0
    mu_max: int = 200

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if not isinstance(v, (int, float)) or not math.isfinite(v):
                raise ValueError(f"QuadParams.{f.name} must be a finite number, got {v!r}")
        for name in ("m", "J1", "J2", "J3", "kF", "kM", "l", "alpha", "g"):
            if getattr(self, name) <= 0:
                raise ValueError(f"QuadParams.{name} must be positive, got {getattr(self, name)!r}")
        if self.beta < 0:
            raise ValueError(f"QuadParams.beta must be >= 0, got {self.beta!r}")
        if not (0 <= self.mu_min < self.mu_max):
            raise ValueError(
                f"QuadParams.mu_min/mu_max must satisfy 0 <= mu_min < mu_max, "
                f"got {self.mu_min!r}, {self.mu_max!r}"
            )

    # --- derived quantities -------------------------------------------------
    @property
    def J(self) -> np.ndarray:
        """Inertia matrix, shape (3, 3), kg m^2."""
        return np.diag([self.J1, self.J2, self.J3])

    @property
    def mix(self) -> np.ndarray:
        """Eq. 4: ``u = mix @ s`` with ``s`` the squared spin rates, shape (4, 4)."""
        kF, kM, l = self.kF, self.kM, self.l
        return np.array(
            [
                [0.0, 0.0, -kF * l, kF * l],
                [kF * l, -kF * l, 0.0, 0.0],
                [-kM, -kM, kM, kM],
                [kF, kF, kF, kF],
            ]
        )

    @property
    def mix_inv(self) -> np.ndarray:
        """Inverse of :attr:`mix` (the paper's Eq. 12, whose transpose is a typo)."""
        return np.linalg.inv(self.mix)

    @property
    def sigma_min(self) -> float:
        """Spin rate at the lowest motor command (rad/s)."""
        return self.alpha * self.mu_min + self.beta

    @property
    def sigma_max(self) -> float:
        """Spin rate at the highest motor command (rad/s)."""
        return self.alpha * self.mu_max + self.beta

    @property
    def hover_thrust(self) -> float:
        """Total thrust that balances gravity (N)."""
        return self.m * self.g

    @property
    def hover_sigma(self) -> float:
        """Spin rate of each rotor in hover (rad/s)."""
        return math.sqrt(self.hover_thrust / (4.0 * self.kF))

    @property
    def max_thrust(self) -> float:
        """Total thrust at full motor command (N)."""
        return 4.0 * self.kF * self.sigma_max**2

    def with_(self, **changes) -> "QuadParams":
        """A copy with some fields changed (validated)."""
        d = asdict(self)
        unknown = set(changes) - set(d)
        if unknown:
            raise ValueError(f"QuadParams has no field(s) {sorted(unknown)}")
        d.update(changes)
        return QuadParams(**d)

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "QuadParams":
        unknown = set(d) - {f.name for f in fields(cls)}
        if unknown:
            raise ValueError(f"QuadParams has no field(s) {sorted(unknown)}")
        return cls(**d)


def rotation_zyx(yaw: float, pitch: float, roll: float) -> np.ndarray:
    """Body-to-NED rotation ``R = Rz(yaw) Ry(pitch) Rx(roll)``, shape (3, 3)."""
    cy, sy = math.cos(yaw), math.sin(yaw)
    cp, sp = math.cos(pitch), math.sin(pitch)
    cr, sr = math.cos(roll), math.sin(roll)
    return np.array(
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ]
    )


def euler_rate_matrix(pitch: float, roll: float) -> np.ndarray:
    """``N`` of Eq. 2: ``[yaw' pitch' roll'] = N @ w`` for ZYX angles, shape (3, 3)."""
    cp, tp = math.cos(pitch), math.tan(pitch)
    cr, sr = math.cos(roll), math.sin(roll)
    return np.array(
        [
            [0.0, sr / cp, cr / cp],
            [0.0, cr, -sr],
            [1.0, sr * tp, cr * tp],
        ]
    )


def dynamics(x, u, p: QuadParams = QuadParams()) -> np.ndarray:
    """Nonlinear equations of motion (Eq. 1, 2, 5): ``x' = f(x, u)``.

    Parameters
    ----------
    x : array_like, shape (12,)
        State in the order of Eq. 6.
    u : array_like, shape (4,)
        ``[tau1, tau2, tau3, thrust]`` in N m and N.
    p : QuadParams

    Returns
    -------
    ndarray, shape (12,)
        Time derivative of the state.
    """
    x = np.asarray(x, dtype=float)
    u = np.asarray(u, dtype=float)
    if x.shape != (12,):
        raise ValueError(f"state must have shape (12,), got {x.shape}")
    if u.shape != (4,):
        raise ValueError(f"input must have shape (4,), got {u.shape}")
    yaw, pitch, roll = x[3:6]
    v = x[6:9]
    w = x[9:12]
    R = rotation_zyx(yaw, pitch, roll)
    acc = np.array([0.0, 0.0, p.g]) + R @ np.array([0.0, 0.0, -u[3] / p.m])
    Jd = np.array([p.J1, p.J2, p.J3])
    wdot = (u[:3] - np.cross(w, Jd * w)) / Jd
    dx = np.empty(12)
    dx[0:3] = v
    dx[3:6] = euler_rate_matrix(pitch, roll) @ w
    dx[6:9] = acc
    dx[9:12] = wdot
    return dx


def hover_trim(position=(0.5, 0.5, -1.0), yaw: float = 0.0, p: QuadParams = QuadParams()):
    """Equilibrium (x_e, u_e) for hover at ``position`` (NED, m) and heading ``yaw`` (rad).

    Returns
    -------
    x_e : ndarray, shape (12,)
    u_e : ndarray, shape (4,), ``[0, 0, 0, m g]``
    """
    pos = _check_finite("position", position)
    if pos.shape != (3,):
        raise ValueError(f"position must have 3 elements, got shape {pos.shape}")
    _check_finite("yaw", yaw)
    x_e = np.zeros(12)
    x_e[0:3] = pos
    x_e[IYAW] = yaw
    u_e = np.array([0.0, 0.0, 0.0, p.hover_thrust])
    return x_e, u_e


def linearize(p: QuadParams = QuadParams(), x_e=None, u_e=None):
    """Jacobians ``A = df/dx`` (12x12) and ``B = df/du`` (12x4) at an operating point.

    By default the point is the paper's hover at ``o = [0.5, 0.5, -1]`` with yaw 0
    (Eq. 7, 8). The Jacobian is analytic for hover points and computed by central
    differences elsewhere, so any trim can be linearised.
    """
    if x_e is None or u_e is None:
        x0, u0 = hover_trim(p=p)
        x_e = x0 if x_e is None else x_e
        u_e = u0 if u_e is None else u_e
    x_e = _check_finite("x_e", x_e)
    u_e = _check_finite("u_e", u_e)
    at_hover = (
        abs(x_e[IPITCH]) < 1e-12
        and abs(x_e[IROLL]) < 1e-12
        and np.allclose(x_e[6:12], 0.0)
        and np.allclose(u_e[:3], 0.0)
    )
    if at_hover:
        T = u_e[3]
        A = np.zeros((12, 12))
        B = np.zeros((12, 4))
        A[0, 6] = A[1, 7] = A[2, 8] = 1.0
        A[IYAW, IWZ] = 1.0
        A[IPITCH, IWY] = 1.0
        A[IROLL, IWX] = 1.0
        # dv/d(angles) of R(yaw, pitch, roll) [0 0 -T/m] at pitch = roll = 0.
        cy, sy = math.cos(x_e[IYAW]), math.sin(x_e[IYAW])
        a = T / p.m
        A[IVX, IPITCH] = -a * cy
        A[IVX, IROLL] = -a * sy
        A[IVY, IPITCH] = -a * sy
        A[IVY, IROLL] = a * cy
        # d(thrust direction)/d(yaw) vanishes at level attitude.
        B[IVZ, 3] = -1.0 / p.m
        B[IWX, 0] = 1.0 / p.J1
        B[IWY, 1] = 1.0 / p.J2
        B[IWZ, 2] = 1.0 / p.J3
        return A, B
    return numerical_jacobians(p, x_e, u_e)


def numerical_jacobians(p: QuadParams, x_e, u_e, eps: float = 1e-6):
    """Central-difference Jacobians of :func:`dynamics`, shapes (12, 12) and (12, 4)."""
    x_e = np.asarray(x_e, dtype=float)
    u_e = np.asarray(u_e, dtype=float)
    A = np.zeros((12, 12))
    B = np.zeros((12, 4))
    for i in range(12):
        d = np.zeros(12)
        d[i] = eps
        A[:, i] = (dynamics(x_e + d, u_e, p) - dynamics(x_e - d, u_e, p)) / (2 * eps)
    for i in range(4):
        d = np.zeros(4)
        d[i] = eps
        B[:, i] = (dynamics(x_e, u_e + d, p) - dynamics(x_e, u_e - d, p)) / (2 * eps)
    return A, B
