"""Rigid-body quadrotor dynamics at 1 kHz: fixed-step RK4, exact motor lag, ground.

Two paths with the same physics:

* :class:`Quad` steps one vehicle on plain Python floats (numpy on tiny arrays
  costs ~10x more per step);
* :class:`QuadBatch` steps N vehicles as one numpy batch.

Inside, the attitude is a unit quaternion (body to NED, ``[w, x, y, z]``), so
the integration stays valid at any angle; :attr:`Quad.state` exposes the
12-element state of Eq. 6 with ZYX Euler angles. Motor spin rates follow the
commanded rates with a first-order lag, integrated exactly (the rigid body sees
the analytic spin rate at each RK4 stage). The ground is the plane z = 0 (NED,
so z > 0 is underground): a vehicle starts on it and cannot pass through it.
"""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np

from mavform.model import QuadParams


def quat_from_euler(yaw: float, pitch: float, roll: float) -> tuple[float, float, float, float]:
    """ZYX Euler angles (rad) to the body-to-NED quaternion ``(w, x, y, z)``."""
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    return (
        cr * cp * cy + sr * sp * sy,
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
    )


def euler_from_quat(w: float, x: float, y: float, z: float) -> tuple[float, float, float]:
    """Body-to-NED quaternion to ZYX ``(yaw, pitch, roll)`` (rad)."""
    yaw = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    sp = 2.0 * (w * y - x * z)
    pitch = math.asin(1.0 if sp > 1.0 else -1.0 if sp < -1.0 else sp)
    roll = math.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    return yaw, pitch, roll


class Quad:
    """One quadrotor, plain floats.

    Parameters
    ----------
    params : QuadParams
        The *true* airframe (the controller may believe in another).
    motor_tau : float
        Motor time constant (s), default 0.02.
    drag : float
        Linear drag coefficient (N s/m) on the NED velocity relative to the air.
    position : 3 floats
        Start position (NED, m); z = 0 is on the ground.
    yaw : float
        Start heading (rad).

    Attributes
    ----------
    pos, vel : list of 3 floats (NED, m and m/s)
    q : list of 4 floats, body-to-NED quaternion (w, x, y, z)
    omega : list of 3 floats, body rates (rad/s)
    sigma : list of 4 floats, rotor spin rates (rad/s)
    thrust_scale : list of 4 floats, per-motor thrust factor (1.0 = healthy)
    ext_force : list of 3 floats, extra NED force (N), e.g. wind
    wind : list of 3 floats, air velocity (NED, m/s) for the drag term
    on_ground : bool
    impact_speed : float, downward speed (m/s) at the last touchdown
    specific_force : list of 3 floats, what an accelerometer feels (body FRD,
        m/s^2): non-gravitational force over mass; [0, 0, -g] at rest
    """

    def __init__(self, params: QuadParams = QuadParams(), motor_tau: float = 0.02,
                 drag: float = 0.0, position: Sequence[float] = (0.0, 0.0, 0.0),
                 yaw: float = 0.0):
        if not (math.isfinite(motor_tau) and motor_tau > 0):
            raise ValueError(f"motor_tau must be > 0 s, got {motor_tau!r}")
        if not (math.isfinite(drag) and drag >= 0):
            raise ValueError(f"drag must be >= 0 N s/m, got {drag!r}")
        self.params = params
        self.motor_tau = float(motor_tau)
        self.drag = float(drag)
        self.pos = [float(v) for v in position]
        if self.pos[2] > 0.0:
            raise ValueError(f"start position is below the ground (z = {self.pos[2]} > 0)")
        self.vel = [0.0, 0.0, 0.0]
        self.q = list(quat_from_euler(yaw, 0.0, 0.0))
        self.omega = [0.0, 0.0, 0.0]
        self.sigma = [0.0, 0.0, 0.0, 0.0]
        self.thrust_scale = [1.0, 1.0, 1.0, 1.0]
        self.ext_force = [0.0, 0.0, 0.0]
        self.wind = [0.0, 0.0, 0.0]
        self.on_ground = self.pos[2] >= 0.0
        self.impact_speed = 0.0
        self.specific_force = [0.0, 0.0, -params.g]
        self._lag_dt = None
        self._lag = 0.0

    # -- views ----------------------------------------------------------------
    @property
    def euler(self) -> tuple[float, float, float]:
        """(yaw, pitch, roll) in rad."""
        return euler_from_quat(*self.q)

    @property
    def state(self) -> list[float]:
        """The 12-element state of Eq. 6."""
        yaw, pitch, roll = euler_from_quat(*self.q)
        return [*self.pos, yaw, pitch, roll, *self.vel, *self.omega]

    def set_state(self, x: Sequence[float]) -> None:
        """Set position, attitude, velocity and rates from a 12-element state."""
        x = [float(v) for v in x]
        if len(x) != 12 or not all(math.isfinite(v) for v in x):
            raise ValueError("state must be 12 finite numbers")
        self.pos = x[0:3]
        self.q = list(quat_from_euler(x[3], x[4], x[5]))
        self.vel = x[6:9]
        self.omega = x[9:12]
        self.on_ground = self.pos[2] >= 0.0 and self.vel[2] >= 0.0

    def set_hover(self, position: Sequence[float], yaw: float = 0.0) -> None:
        """Put the vehicle in hover at ``position`` with rotors at hover speed."""
        self.set_state([*position, yaw, 0, 0, 0, 0, 0, 0, 0, 0])
        s = self.params.hover_sigma
        self.sigma = [s, s, s, s]
        self.on_ground = False

    def forces(self, sigma: Sequence[float]) -> tuple[float, float, float, float]:
        """(tau1, tau2, tau3, thrust) from spin rates, Eq. 4 with thrust_scale."""
        p = self.params
        ts = self.thrust_scale
        s1 = sigma[0] * sigma[0]
        s2 = sigma[1] * sigma[1]
        s3 = sigma[2] * sigma[2]
        s4 = sigma[3] * sigma[3]
        f1, f2, f3, f4 = ts[0] * s1, ts[1] * s2, ts[2] * s3, ts[3] * s4
        kFl = p.kF * p.l
        return (kFl * (f4 - f3), kFl * (f1 - f2), p.kM * (s3 + s4 - s1 - s2),
                p.kF * (f1 + f2 + f3 + f4))

    # -- stepping ---------------------------------------------------------------
    def step(self, sigma_cmd: Sequence[float], dt: float = 0.001) -> None:
        """Advance by ``dt`` (s) with commanded rotor spin rates ``sigma_cmd`` (rad/s, 4)."""
        if self._lag_dt != dt:
            self._lag_dt = dt
            self._lag = math.exp(-dt / self.motor_tau)
            self._lag_half = math.exp(-0.5 * dt / self.motor_tau)
        s0 = self.sigma
        lag, lagh = self._lag, self._lag_half
        s_half = [c + (s - c) * lagh for s, c in zip(s0, sigma_cmd)]
        s_end = [c + (s - c) * lag for s, c in zip(s0, sigma_cmd)]
        u0 = self.forces(s0)
        uh = self.forces(s_half)
        u1 = self.forces(s_end)
        self.sigma = s_end

        p = self.params
        g = p.g
        im = 1.0 / p.m
        c1 = (p.J3 - p.J2) / p.J1
        c2 = (p.J1 - p.J3) / p.J2
        c3 = (p.J2 - p.J1) / p.J3
        iJ1, iJ2, iJ3 = 1.0 / p.J1, 1.0 / p.J2, 1.0 / p.J3
        fx = (self.ext_force[0] + self.drag * self.wind[0]) * im
        fy = (self.ext_force[1] + self.drag * self.wind[1]) * im
        fz = (self.ext_force[2] + self.drag * self.wind[2]) * im + g
        cd = self.drag * im

        def f(q0, q1, q2, q3, vx, vy, vz, wx, wy, wz, u):
            a = -2.0 * u[3] * im
            return (
                0.5 * (-q1 * wx - q2 * wy - q3 * wz),
                0.5 * (q0 * wx + q2 * wz - q3 * wy),
                0.5 * (q0 * wy - q1 * wz + q3 * wx),
                0.5 * (q0 * wz + q1 * wy - q2 * wx),
                a * (q1 * q3 + q0 * q2) + fx - cd * vx,
                a * (q2 * q3 - q0 * q1) + fy - cd * vy,
                a * (0.5 - q1 * q1 - q2 * q2) + fz - cd * vz,
                u[0] * iJ1 - c1 * wy * wz,
                u[1] * iJ2 - c2 * wz * wx,
                u[2] * iJ3 - c3 * wx * wy,
            )

        px, py, pz = self.pos
        q0, q1, q2, q3 = self.q
        vx, vy, vz = self.vel
        wx, wy, wz = self.omega
        h = dt
        h2 = 0.5 * dt
        a1, b1, c1_, d1, e1, f1, g1, h1, i1, j1 = f(q0, q1, q2, q3, vx, vy, vz, wx, wy, wz, u0)
        vx2, vy2, vz2 = vx + h2 * e1, vy + h2 * f1, vz + h2 * g1
        a2, b2, c2_, d2, e2, f2, g2, h2_, i2, j2 = f(
            q0 + h2 * a1, q1 + h2 * b1, q2 + h2 * c1_, q3 + h2 * d1, vx2, vy2, vz2,
            wx + h2 * h1, wy + h2 * i1, wz + h2 * j1, uh)
        vx3, vy3, vz3 = vx + h2 * e2, vy + h2 * f2, vz + h2 * g2
        a3, b3, c3_, d3, e3, f3, g3, h3, i3, j3 = f(
            q0 + h2 * a2, q1 + h2 * b2, q2 + h2 * c2_, q3 + h2 * d2, vx3, vy3, vz3,
            wx + h2 * h2_, wy + h2 * i2, wz + h2 * j2, uh)
        vx4, vy4, vz4 = vx + h * e3, vy + h * f3, vz + h * g3
        a4, b4, c4_, d4, e4, f4, g4, h4, i4, j4 = f(
            q0 + h * a3, q1 + h * b3, q2 + h * c3_, q3 + h * d3, vx4, vy4, vz4,
            wx + h * h3, wy + h * i3, wz + h * j3, u1)
        h6 = dt / 6.0
        y = [
            px + h6 * (vx + 2.0 * (vx2 + vx3) + vx4),
            py + h6 * (vy + 2.0 * (vy2 + vy3) + vy4),
            pz + h6 * (vz + 2.0 * (vz2 + vz3) + vz4),
            q0 + h6 * (a1 + 2.0 * (a2 + a3) + a4),
            q1 + h6 * (b1 + 2.0 * (b2 + b3) + b4),
            q2 + h6 * (c1_ + 2.0 * (c2_ + c3_) + c4_),
            q3 + h6 * (d1 + 2.0 * (d2 + d3) + d4),
            vx + h6 * (e1 + 2.0 * (e2 + e3) + e4),
            vy + h6 * (f1 + 2.0 * (f2 + f3) + f4),
            vz + h6 * (g1 + 2.0 * (g2 + g3) + g4),
            wx + h6 * (h1 + 2.0 * (h2_ + h3) + h4),
            wy + h6 * (i1 + 2.0 * (i2 + i3) + i4),
            wz + h6 * (j1 + 2.0 * (j2 + j3) + j4),
        ]
        n = 1.0 / math.sqrt(y[3] * y[3] + y[4] * y[4] + y[5] * y[5] + y[6] * y[6])
        self.pos = y[0:3]
        self.q = [y[3] * n, y[4] * n, y[5] * n, y[6] * n]
        self.vel = y[7:10]
        self.omega = y[10:13]
        if self.pos[2] >= 0.0:
            self._ground_contact(dt, vx, vy, vz)
        else:
            self.on_ground = False
            # Accelerometer: (thrust + drag + external) / m, in the body frame.
            q0, q1, q2, q3 = self.q
            vx, vy, vz = self.vel
            ax, ay, az = fx - cd * vx, fy - cd * vy, fz - g - cd * vz
            r00, r01, r02 = 1 - 2 * (q2 * q2 + q3 * q3), 2 * (q1 * q2 - q0 * q3), 2 * (q1 * q3 + q0 * q2)
            r10, r11, r12 = 2 * (q1 * q2 + q0 * q3), 1 - 2 * (q1 * q1 + q3 * q3), 2 * (q2 * q3 - q0 * q1)
            r20, r21, r22 = 2 * (q1 * q3 - q0 * q2), 2 * (q2 * q3 + q0 * q1), 1 - 2 * (q1 * q1 + q2 * q2)
            self.specific_force = [
                r00 * ax + r10 * ay + r20 * az,
                r01 * ax + r11 * ay + r21 * az,
                r02 * ax + r12 * ay + r22 * az - u1[3] * im,
            ]

    def _ground_contact(self, dt: float, vx: float, vy: float, vz: float) -> None:
        """Floor contact; (vx, vy, vz) is the velocity at the start of the step."""
        if self.vel[2] > 0.0:
            if not self.on_ground:
                self.impact_speed = self.vel[2]
        # The floor stops the vehicle within this step: the accelerometer feels that
        # deceleration (-v/dt) on top of the normal force that cancels gravity.
        self.pos[2] = 0.0
        # Resting on the ground: no sliding, no tipping, no sinking; keep the heading.
        yaw = euler_from_quat(*self.q)[0]
        self.q = list(quat_from_euler(yaw, 0.0, 0.0))
        self.vel = [0.0, 0.0, 0.0]
        self.omega = [0.0, 0.0, 0.0]
        self.on_ground = True
        c, s = math.cos(yaw), math.sin(yaw)
        ax, ay, az = -vx / dt, -vy / dt, -vz / dt - self.params.g
        self.specific_force = [c * ax + s * ay, -s * ax + c * ay, az]


class QuadBatch:
    """N quadrotors stepped as one numpy batch; same physics as :class:`Quad`.

    The per-vehicle parameters may differ (mass, inertia) through ``params``,
    a list of N :class:`QuadParams` (or one for all).

    Attributes
    ----------
    y : ndarray, shape (N, 13)
        ``[px py pz qw qx qy qz vx vy vz wx wy wz]`` per vehicle.
    sigma : ndarray, shape (N, 4)
        Rotor spin rates (rad/s).
    """

    def __init__(self, n: int, params: QuadParams | Sequence[QuadParams] = QuadParams(),
                 motor_tau: float = 0.02, drag: float = 0.0, positions=None):
        if n < 1:
            raise ValueError(f"need at least one vehicle, got n={n}")
        plist = [params] * n if isinstance(params, QuadParams) else list(params)
        if len(plist) != n:
            raise ValueError(f"params must be one QuadParams or {n} of them")
        if not (math.isfinite(motor_tau) and motor_tau > 0):
            raise ValueError(f"motor_tau must be > 0 s, got {motor_tau!r}")
        self.n = n
        self.params = plist
        self.motor_tau = float(motor_tau)
        self.drag = float(drag)
        col = lambda attr: np.array([getattr(p, attr) for p in plist], dtype=float)  # noqa: E731
        self.m = col("m")
        self.g = col("g")
        self.J = np.stack([col("J1"), col("J2"), col("J3")], axis=1)
        self.kF = col("kF")
        self.kM = col("kM")
        self.l = col("l")
        self.y = np.zeros((n, 13))
        self.y[:, 3] = 1.0
        if positions is not None:
            self.y[:, 0:3] = np.asarray(positions, dtype=float).reshape(n, 3)
        self.sigma = np.zeros((n, 4))
        self.thrust_scale = np.ones((n, 4))
        self.ext_force = np.zeros((n, 3))
        self.on_ground = self.y[:, 2] >= 0.0
        self._lag_dt = None

    @property
    def states(self) -> np.ndarray:
        """The 12-element states of Eq. 6, shape (N, 12)."""
        y = self.y
        w, x, yq, z = y[:, 3], y[:, 4], y[:, 5], y[:, 6]
        out = np.empty((self.n, 12))
        out[:, 0:3] = y[:, 0:3]
        out[:, 3] = np.arctan2(2.0 * (w * z + x * yq), 1.0 - 2.0 * (yq * yq + z * z))
        out[:, 4] = np.arcsin(np.clip(2.0 * (w * yq - x * z), -1.0, 1.0))
        out[:, 5] = np.arctan2(2.0 * (w * x + yq * z), 1.0 - 2.0 * (x * x + yq * yq))
        out[:, 6:12] = y[:, 7:13]
        return out

    def set_states(self, x12: np.ndarray) -> None:
        """Set all vehicles from (N, 12) states."""
        x12 = np.asarray(x12, dtype=float).reshape(self.n, 12)
        for i in range(self.n):
            self.y[i, 0:3] = x12[i, 0:3]
            self.y[i, 3:7] = quat_from_euler(*x12[i, 3:6])
            self.y[i, 7:13] = x12[i, 6:12]
        self.on_ground = (self.y[:, 2] >= 0.0) & (self.y[:, 9] >= 0.0)

    def _forces(self, sig: np.ndarray) -> np.ndarray:
        s = sig * sig
        f = s * self.thrust_scale
        kFl = self.kF * self.l
        u = np.empty((self.n, 4))
        u[:, 0] = kFl * (f[:, 3] - f[:, 2])
        u[:, 1] = kFl * (f[:, 0] - f[:, 1])
        u[:, 2] = self.kM * (s[:, 2] + s[:, 3] - s[:, 0] - s[:, 1])
        u[:, 3] = self.kF * f.sum(axis=1)
        return u

    def _deriv(self, y: np.ndarray, u: np.ndarray) -> np.ndarray:
        q0, q1, q2, q3 = y[:, 3], y[:, 4], y[:, 5], y[:, 6]
        vx, vy, vz = y[:, 7], y[:, 8], y[:, 9]
        wx, wy, wz = y[:, 10], y[:, 11], y[:, 12]
        J1, J2, J3 = self.J[:, 0], self.J[:, 1], self.J[:, 2]
        im = 1.0 / self.m
        a = -u[:, 3] * im
        cd = self.drag * im
        d = np.empty_like(y)
        d[:, 0:3] = y[:, 7:10]
        d[:, 3] = 0.5 * (-q1 * wx - q2 * wy - q3 * wz)
        d[:, 4] = 0.5 * (q0 * wx + q2 * wz - q3 * wy)
        d[:, 5] = 0.5 * (q0 * wy - q1 * wz + q3 * wx)
        d[:, 6] = 0.5 * (q0 * wz + q1 * wy - q2 * wx)
        f = self.ext_force
        d[:, 7] = a * 2.0 * (q1 * q3 + q0 * q2) + f[:, 0] * im - cd * vx
        d[:, 8] = a * 2.0 * (q2 * q3 - q0 * q1) + f[:, 1] * im - cd * vy
        d[:, 9] = a * (1.0 - 2.0 * (q1 * q1 + q2 * q2)) + self.g + f[:, 2] * im - cd * vz
        d[:, 10] = (u[:, 0] - (J3 - J2) * wy * wz) / J1
        d[:, 11] = (u[:, 1] - (J1 - J3) * wz * wx) / J2
        d[:, 12] = (u[:, 2] - (J2 - J1) * wx * wy) / J3
        return d

    def step(self, sigma_cmd: np.ndarray, dt: float = 0.001) -> None:
        """Advance all vehicles by ``dt`` with commanded spin rates, shape (N, 4)."""
        if self._lag_dt != dt:
            self._lag_dt = dt
            self._lag = math.exp(-dt / self.motor_tau)
            self._lag_half = math.exp(-0.5 * dt / self.motor_tau)
        c = np.asarray(sigma_cmd, dtype=float)
        s0 = self.sigma
        s_half = c + (s0 - c) * self._lag_half
        s_end = c + (s0 - c) * self._lag
        u0, uh, u1 = self._forces(s0), self._forces(s_half), self._forces(s_end)
        self.sigma = s_end
        y = self.y
        h = dt
        k1 = self._deriv(y, u0)
        k2 = self._deriv(y + 0.5 * h * k1, uh)
        k3 = self._deriv(y + 0.5 * h * k2, uh)
        k4 = self._deriv(y + h * k3, u1)
        y = y + (h / 6.0) * (k1 + 2.0 * (k2 + k3) + k4)
        y[:, 3:7] /= np.sqrt((y[:, 3:7] ** 2).sum(axis=1))[:, None]
        below = y[:, 2] >= 0.0
        if below.any():
            idx = np.nonzero(below)[0]
            for i in idx:
                w, x, yq, z = y[i, 3:7]
                yaw = math.atan2(2.0 * (w * z + x * yq), 1.0 - 2.0 * (yq * yq + z * z))
                y[i, 2] = 0.0
                y[i, 3:7] = quat_from_euler(yaw, 0.0, 0.0)
                y[i, 7:13] = 0.0
        self.on_ground = below
        self.y = y
