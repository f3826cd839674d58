"""The airframe: motors with a first-order lag (integrated exactly), Eq. 4's forces
with per-motor thrust factors, rigid-body dynamics by fixed-step RK4 on a unit
quaternion, linear drag against the wind, an external force, and the floor.

Record :data:`AIRFRAME` (one row per vehicle): true state (``pos q vel omega
sigma``), what an accelerometer feels (``sf``), the rotors' total thrust (``thrust``,
N, at the end of the step), ground contact, disturbances
(``ext_force wind thrust_scale``) and the true parameters. NED world, FRD body,
quaternion body to NED (w, x, y, z), SI units.
"""

from __future__ import annotations

import math

import numpy as np

from mavform.core import rotations

JIT = ("forces", "deriv", "_axpy", "integrate", "contact")

V3 = ("f8", 3)
AIRFRAME = np.dtype([
    ("pos", V3), ("q", "f8", 4), ("vel", V3), ("omega", V3), ("sigma", "f8", 4),
    ("sf", V3), ("thrust", "f8"), ("on_ground", "i8"), ("impact_speed", "f8"),
    ("ext_force", V3), ("wind", V3), ("thrust_scale", "f8", 4),
    ("m", "f8"), ("J", V3), ("kF", "f8"), ("kM", "f8"), ("l", "f8"), ("g", "f8"),
    ("alpha", "f8"), ("beta", "f8"), ("motor_tau", "f8"), ("drag", "f8"),
    ("lag_dt", "f8"), ("lag", "f8"), ("lag_half", "f8"),
], align=True)


def forces(A, i, s0, s1, s2, s3):
    """(tau1, tau2, tau3, thrust) from spin rates (rad/s), Eq. 4 with thrust_scale."""
    a = A[i]
    ts = a.thrust_scale
    q0, q1, q2, q3 = s0 * s0, s1 * s1, s2 * s2, s3 * s3
    f1, f2, f3, f4 = ts[0] * q0, ts[1] * q1, ts[2] * q2, ts[3] * q3
    kfl = a.kF * a.l
    return (kfl * (f4 - f3), kfl * (f1 - f2), a.kM * (q2 + q3 - q0 - q1),
            a.kF * (f1 + f2 + f3 + f4))


def deriv(A, i, y, u, fx, fy, fz, cd):
    """d/dt of (q0 q1 q2 q3 vx vy vz wx wy wz) under (tau1, tau2, tau3, thrust) ``u``."""
    a = A[i]
    q0, q1, q2, q3, vx, vy, vz, wx, wy, wz = y
    J1, J2, J3 = a.J[0], a.J[1], a.J[2]
    k = -2.0 * u[3] / a.m
    return (0.5 * (-q1 * wx - q2 * wy - q3 * wz),
            0.5 * (q0 * wx + q2 * wz - q3 * wy),
            0.5 * (q0 * wy - q1 * wz + q3 * wx),
            0.5 * (q0 * wz + q1 * wy - q2 * wx),
            k * (q1 * q3 + q0 * q2) + fx - cd * vx,
            k * (q2 * q3 - q0 * q1) + fy - cd * vy,
            k * (0.5 - q1 * q1 - q2 * q2) + fz - cd * vz,
            u[0] / J1 - (J3 - J2) / J1 * wy * wz,
            u[1] / J2 - (J1 - J3) / J2 * wz * wx,
            u[2] / J3 - (J2 - J1) / J3 * wx * wy)


def _axpy(y, h, d):
    return (y[0] + h * d[0], y[1] + h * d[1], y[2] + h * d[2], y[3] + h * d[3],
            y[4] + h * d[4], y[5] + h * d[5], y[6] + h * d[6], y[7] + h * d[7],
            y[8] + h * d[8], y[9] + h * d[9])


def integrate(A, i, c0, c1, c2, c3, dt):
    """Advance the airframe by ``dt`` (s) with commanded spin rates (rad/s): the motor
    lag exact at the RK4 stages, RK4 on attitude, velocity and rates, the position by
    Simpson's rule on the stage velocities; then the floor (:func:`contact`) or the
    accelerometer's specific force."""
    a = A[i]
    if a.lag_dt != dt:
        a.lag_dt = dt
        a.lag = math.exp(-dt / a.motor_tau)
        a.lag_half = math.exp(-0.5 * dt / a.motor_tau)
    sg = a.sigma
    lag, lh = a.lag, a.lag_half
    u0 = forces(A, i, sg[0], sg[1], sg[2], sg[3])
    uh = forces(A, i, c0 + (sg[0] - c0) * lh, c1 + (sg[1] - c1) * lh,
                c2 + (sg[2] - c2) * lh, c3 + (sg[3] - c3) * lh)
    e0, e1, e2, e3 = (c0 + (sg[0] - c0) * lag, c1 + (sg[1] - c1) * lag,
                      c2 + (sg[2] - c2) * lag, c3 + (sg[3] - c3) * lag)
    u1 = forces(A, i, e0, e1, e2, e3)
    sg[0], sg[1], sg[2], sg[3] = e0, e1, e2, e3
    a.thrust = u1[3]
    im = 1.0 / a.m
    fx = (a.ext_force[0] + a.drag * a.wind[0]) * im
    fy = (a.ext_force[1] + a.drag * a.wind[1]) * im
    fz = (a.ext_force[2] + a.drag * a.wind[2]) * im + a.g
    cd = a.drag * im
    y = (a.q[0], a.q[1], a.q[2], a.q[3], a.vel[0], a.vel[1], a.vel[2],
         a.omega[0], a.omega[1], a.omega[2])
    h2 = 0.5 * dt
    k1 = deriv(A, i, y, u0, fx, fy, fz, cd)
    y2 = _axpy(y, h2, k1)
    k2 = deriv(A, i, y2, uh, fx, fy, fz, cd)
    y3 = _axpy(y, h2, k2)
    k3 = deriv(A, i, y3, uh, fx, fy, fz, cd)
    y4 = _axpy(y, dt, k3)
    k4 = deriv(A, i, y4, u1, fx, fy, fz, cd)
    h6 = dt / 6.0
    v0x, v0y, v0z = y[4], y[5], y[6]
    for k in range(3):
        a.pos[k] += h6 * (y[4 + k] + 2.0 * (y2[4 + k] + y3[4 + k]) + y4[4 + k])
    n = (y[0] + h6 * (k1[0] + 2.0 * (k2[0] + k3[0]) + k4[0]),
         y[1] + h6 * (k1[1] + 2.0 * (k2[1] + k3[1]) + k4[1]),
         y[2] + h6 * (k1[2] + 2.0 * (k2[2] + k3[2]) + k4[2]),
         y[3] + h6 * (k1[3] + 2.0 * (k2[3] + k3[3]) + k4[3]))
    qn = rotations.quat_normalize(n)
    a.q[0], a.q[1], a.q[2], a.q[3] = qn
    for k in range(3):
        a.vel[k] = y[4 + k] + h6 * (k1[4 + k] + 2.0 * (k2[4 + k] + k3[4 + k]) + k4[4 + k])
        a.omega[k] = y[7 + k] + h6 * (k1[7 + k] + 2.0 * (k2[7 + k] + k3[7 + k]) + k4[7 + k])
    if a.pos[2] >= 0.0:
        contact(A, i, dt, v0x, v0y, v0z)
        return
    a.on_ground = 0
    f = rotations.rotate_inv(qn, (fx - cd * a.vel[0], fy - cd * a.vel[1],
                                  fz - a.g - cd * a.vel[2]))
    a.sf[0], a.sf[1], a.sf[2] = f[0], f[1], f[2] - u1[3] * im


def contact(A, i, dt, vx, vy, vz):
    """The floor z = 0 stops the vehicle within the step (``v`` was its velocity at the
    start of it): level, no sliding, heading kept; the accelerometer feels that
    deceleration on top of the normal force; a landing's downward speed is kept as
    ``impact_speed``."""
    a = A[i]
    if a.vel[2] > 0.0 and not a.on_ground:
        a.impact_speed = a.vel[2]
    a.pos[2] = 0.0
    yaw = rotations.yaw_from_quat((a.q[0], a.q[1], a.q[2], a.q[3]))
    q = rotations.quat_from_euler(yaw, 0.0, 0.0)
    a.q[0], a.q[1], a.q[2], a.q[3] = q
    for k in range(3):
        a.vel[k] = 0.0
        a.omega[k] = 0.0
    a.on_ground = 1
    c, s = math.cos(yaw), math.sin(yaw)
    ax, ay = -vx / dt, -vy / dt
    a.sf[0] = c * ax + s * ay
    a.sf[1] = -s * ax + c * ay
    a.sf[2] = -vz / dt - a.g
