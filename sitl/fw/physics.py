"""The airframe: motors with a first-order lag (integrated exactly), Eq. 4's forces
with per-motor thrust and torque factors and ground effect, rotor and parasitic drag
against the air, rigid-body dynamics by fixed-step RK4 on a unit quaternion, an
external force, and the floor.

Record :data:`AIRFRAME` (one row per vehicle): true state (``pos q vel omega
sigma``), what an accelerometer feels (``sf``), the rotors' total thrust (``thrust``,
N, at the end of the step), ground contact, disturbances (``ext_force``, steady
``wind`` and the turbulence ``turb`` of :mod:`sitl.fw.disturb`, ``thrust_scale``,
rotor speed noise ``sig_noise``, the battery's ``volt_scale``) and the true
parameters, with the per-vehicle scatter of a real airframe (``kf_scale km_scale
tau_scale com``). NED world, FRD body, quaternion body to NED (w, x, y, z), SI units.

Rotors of the paper's "+" frame (Eq. 4): 1 front (+x), 2 back, 3 right (+y), 4 left;
1 and 2 spin the other way from 3 and 4.

The effects, each off at zero (the ``ideal`` world):

* **Rotor drag (H-force)**, per rotor, ``H_i = -sigma_i diag(k_d, k_d, k_z) v_i`` with
  ``v_i`` the air-relative velocity of rotor ``i`` in the body frame (body velocity
  plus ``omega x r_i``); its moment ``r_i x H_i`` about the centre of mass (RotorPy's
  multirotor model, Folk et al. 2023; k_d = 1.2e-4, k_z = 2.3e-4 kg/rad give about
  0.23 / 0.45 N s/m at this airframe's hover speed).
* **Parasitic drag** ``F = -|v| diag(c_x, c_y, c_z) v`` on the body's air-relative
  velocity (RotorPy; ~1e-2 N/(m/s)^2 for a 0.7 kg frame).
* **Linear drag** ``-D (v - w)`` (``drag``, N s/m): the lumped model of earlier
  versions, kept for the closed-form tests.
* **Ground effect** per rotor, ``T/T_inf = 1 / (1 - (R / 4h)^2)`` (Cheeseman and
  Bennett 1955) with ``h`` the rotor's height over the floor (``gear_h`` when
  landed), capped at ``h = R/2`` (4/3) where the formula stops being a model.
* **Motor scatter**: ``kf_scale`` and ``km_scale`` per motor on k_F and k_M,
  ``tau_scale`` per motor on the time constant.
* **Battery**: the commanded speeds scale with ``volt_scale`` (pack voltage over the
  voltage the motor map was measured at; set by the commander at 100 Hz).
* **Centre-of-mass offset** ``com`` (body, m): the rotors' forces act about it.
* **Downwash** ``wash`` (NED, N): the jets of the vehicles above, from
  :func:`downwash` (a fleet-level function: it reads every vehicle's pose).
"""

from __future__ import annotations

import math

import numpy as np

from mavform.core import rotations

JIT = ("forces", "aero", "ground_factor", "deriv", "_axpy", "integrate", "contact")

V3 = ("f8", 3)
AIRFRAME = np.dtype([
    ("pos", V3), ("q", "f8", 4), ("vel", V3), ("omega", V3), ("sigma", "f8", 4),
    ("sf", V3), ("thrust", "f8"), ("on_ground", "i8"), ("impact_speed", "f8"),
    ("ext_force", V3), ("wind", V3), ("turb", V3), ("thrust_scale", "f8", 4),
    ("sig_noise", "f8", 4), ("volt_scale", "f8"),
    ("m", "f8"), ("J", V3), ("kF", "f8"), ("kM", "f8"), ("l", "f8"), ("g", "f8"),
    ("alpha", "f8"), ("beta", "f8"), ("motor_tau", "f8"), ("drag", "f8"),
    ("kf_scale", "f8", 4), ("km_scale", "f8", 4), ("tau_scale", "f8", 4), ("com", V3),
    ("aero_on", "i8"), ("k_d", "f8"), ("k_z", "f8"), ("c_d", V3),
    ("ground_on", "i8"), ("rotor_r", "f8"), ("gear_h", "f8"), ("ge", "f8", 4),
    ("lag_dt", "f8"), ("lag", "f8", 4), ("lag_half", "f8", 4),
    ("wash", V3), ("wash_on", "i8"),
], align=True)

#: Rotor hub positions (body FRD, in arm lengths), rotors 1..4.
ROTOR_X = (1.0, -1.0, 0.0, 0.0)
ROTOR_Y = (0.0, 0.0, 1.0, -1.0)
#: Ground effect's cap: the factor at h = R/2.
GE_MAX = 1.0 / (1.0 - 0.25)


def forces(A, i, s0, s1, s2, s3):
    """(tau1, tau2, tau3, thrust) from spin rates (rad/s): Eq. 4 with each motor's
    thrust factors (``thrust_scale kf_scale ge``), torque factor (``km_scale``), and
    the thrust's moment about an offset centre of mass."""
    a = A[i]
    ts, kf, ge, km = a.thrust_scale, a.kf_scale, a.ge, a.km_scale
    q0, q1, q2, q3 = s0 * s0, s1 * s1, s2 * s2, s3 * s3
    f1 = ts[0] * kf[0] * ge[0] * q0
    f2 = ts[1] * kf[1] * ge[1] * q1
    f3 = ts[2] * kf[2] * ge[2] * q2
    f4 = ts[3] * kf[3] * ge[3] * q3
    kfl = a.kF * a.l
    thrust = a.kF * (f1 + f2 + f3 + f4)
    return (kfl * (f4 - f3) + thrust * a.com[1], kfl * (f1 - f2) - thrust * a.com[0],
            a.kM * (km[2] * q2 + km[3] * q3 - km[0] * q0 - km[1] * q1), thrust)


def aero(A, i, y, s0, s1, s2, s3, ax, ay, az):
    """Rotor drag and parasitic drag, body frame: ``(Fx, Fy, Fz, Mx, My, Mz)`` (N, N m)
    on the state ``y`` (see :func:`deriv`) with rotor speeds ``s0..s3`` in the air
    moving at ``(ax, ay, az)`` (NED, m/s)."""
    a = A[i]
    q = (y[0], y[1], y[2], y[3])
    vb = rotations.rotate_inv(q, (y[4] - ax, y[5] - ay, y[6] - az))
    wx, wy, wz = y[7], y[8], y[9]
    sp = math.sqrt(vb[0] * vb[0] + vb[1] * vb[1] + vb[2] * vb[2])
    fx = -sp * a.c_d[0] * vb[0]
    fy = -sp * a.c_d[1] * vb[1]
    fz = -sp * a.c_d[2] * vb[2]
    mx = my = mz = 0.0
    kd, kz, sg = a.k_d, a.k_z, (s0, s1, s2, s3)
    for r in range(4):
        rx = ROTOR_X[r] * a.l - a.com[0]
        ry = ROTOR_Y[r] * a.l - a.com[1]
        rz = -a.com[2]
        hx = -sg[r] * kd * (vb[0] + wy * rz - wz * ry)
        hy = -sg[r] * kd * (vb[1] + wz * rx - wx * rz)
        hz = -sg[r] * kz * (vb[2] + wx * ry - wy * rx)
        fx += hx
        fy += hy
        fz += hz
        mx += ry * hz - rz * hy
        my += rz * hx - rx * hz
        mz += rx * hy - ry * hx
    return fx, fy, fz, mx, my, mz


def ground_factor(A, i):
    """Each rotor's ground-effect thrust factor into ``ge`` (left at the 1 that
    :meth:`sitl.disturbances.Effects.apply` writes without ground effect)."""
    a = A[i]
    if not a.ground_on:
        return
    q = (a.q[0], a.q[1], a.q[2], a.q[3])
    for r in range(4):
        p = rotations.rotate(q, (ROTOR_X[r] * a.l - a.com[0], ROTOR_Y[r] * a.l - a.com[1],
                                 -a.com[2]))
        h = a.gear_h - a.pos[2] - p[2]
        x = a.rotor_r / (4.0 * h) if h > 0.5 * a.rotor_r else 0.5
        a.ge[r] = 1.0 / (1.0 - x * x)


def deriv(A, i, y, u, sg, fx, fy, fz, cd, air):
    """d/dt of (q0 q1 q2 q3 vx vy vz wx wy wz) under (tau1, tau2, tau3, thrust) ``u``
    of the rotor speeds ``sg``, the NED acceleration ``(fx, fy, fz)`` of gravity and
    the constant forces, linear drag ``cd`` (1/s) and, when the airframe has it, the
    aerodynamic drag (:func:`aero`) in the air moving at ``air``."""
    a = A[i]
    q0, q1, q2, q3, vx, vy, vz, wx, wy, wz = y
    J1, J2, J3 = a.J[0], a.J[1], a.J[2]
    m0, m1, m2 = u[0], u[1], u[2]
    if a.aero_on:
        d = aero(A, i, y, sg[0], sg[1], sg[2], sg[3], air[0], air[1], air[2])
        im = 1.0 / a.m
        g = rotations.rotate((q0, q1, q2, q3), (d[0] * im, d[1] * im, d[2] * im))
        fx, fy, fz = fx + g[0], fy + g[1], fz + g[2]
        m0, m1, m2 = m0 + d[3], m1 + d[4], m2 + d[5]
    k = -2.0 * u[3] / a.m
    return (0.5 * (-q1 * wx - q2 * wy - q3 * wz),
            0.5 * (q0 * wx + q2 * wz - q3 * wy),
            0.5 * (q0 * wy - q1 * wz + q3 * wx),
            0.5 * (q0 * wz + q1 * wy - q2 * wx),
            k * (q1 * q3 + q0 * q2) + fx - cd * vx,
            k * (q2 * q3 - q0 * q1) + fy - cd * vy,
            k * (0.5 - q1 * q1 - q2 * q2) + fz - cd * vz,
            m0 / J1 - (J3 - J2) / J1 * wy * wz,
            m1 / J2 - (J1 - J3) / J2 * wz * wx,
            m2 / J3 - (J2 - J1) / J3 * wx * wy)


def _axpy(y, h, d):
    return (y[0] + h * d[0], y[1] + h * d[1], y[2] + h * d[2], y[3] + h * d[3],
            y[4] + h * d[4], y[5] + h * d[5], y[6] + h * d[6], y[7] + h * d[7],
            y[8] + h * d[8], y[9] + h * d[9])


def integrate(A, i, c0, c1, c2, c3, dt):
    """Advance the airframe by ``dt`` (s) with commanded spin rates (rad/s, scaled by
    the battery's ``volt_scale``, plus the rotor speed noise ``sig_noise``): each
    motor's lag exact at the RK4 stages, RK4 on attitude, velocity and rates, the
    position by Simpson's rule on the stage velocities; then the floor
    (:func:`contact`) or the accelerometer's specific force."""
    a = A[i]
    if a.lag_dt != dt:
        a.lag_dt = dt
        for r in range(4):
            tau = a.motor_tau * a.tau_scale[r]
            a.lag[r] = math.exp(-dt / tau)
            a.lag_half[r] = math.exp(-0.5 * dt / tau)
    vs, sn = a.volt_scale, a.sig_noise
    c0, c1 = max(c0 * vs + sn[0], 0.0), max(c1 * vs + sn[1], 0.0)
    c2, c3 = max(c2 * vs + sn[2], 0.0), max(c3 * vs + sn[3], 0.0)
    ground_factor(A, i)
    sg = a.sigma
    lag, lh = a.lag, a.lag_half
    s0 = (sg[0], sg[1], sg[2], sg[3])
    sh = (c0 + (sg[0] - c0) * lh[0], c1 + (sg[1] - c1) * lh[1],
          c2 + (sg[2] - c2) * lh[2], c3 + (sg[3] - c3) * lh[3])
    s1 = (c0 + (sg[0] - c0) * lag[0], c1 + (sg[1] - c1) * lag[1],
          c2 + (sg[2] - c2) * lag[2], c3 + (sg[3] - c3) * lag[3])
    u0 = forces(A, i, s0[0], s0[1], s0[2], s0[3])
    uh = forces(A, i, sh[0], sh[1], sh[2], sh[3])
    u1 = forces(A, i, s1[0], s1[1], s1[2], s1[3])
    sg[0], sg[1], sg[2], sg[3] = s1
    a.thrust = u1[3]
    im = 1.0 / a.m
    air = (a.wind[0] + a.turb[0], a.wind[1] + a.turb[1], a.wind[2] + a.turb[2])
    fx = (a.ext_force[0] + a.wash[0] + a.drag * air[0]) * im
    fy = (a.ext_force[1] + a.wash[1] + a.drag * air[1]) * im
    fz = (a.ext_force[2] + a.wash[2] + a.drag * air[2]) * im + a.g
    cd = a.drag * im
    y = (a.q[0], a.q[1], a.q[2], a.q[3], a.vel[0], a.vel[1], a.vel[2],
         a.omega[0], a.omega[1], a.omega[2])
    h2 = 0.5 * dt
    k1 = deriv(A, i, y, u0, s0, fx, fy, fz, cd, air)
    y2 = _axpy(y, h2, k1)
    k2 = deriv(A, i, y2, uh, sh, fx, fy, fz, cd, air)
    y3 = _axpy(y, h2, k2)
    k3 = deriv(A, i, y3, uh, sh, fx, fy, fz, cd, air)
    y4 = _axpy(y, dt, k3)
    k4 = deriv(A, i, y4, u1, s1, fx, fy, fz, cd, air)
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
    sx, sy, sz = f[0], f[1], f[2] - u1[3] * im
    if a.aero_on:
        yn = (qn[0], qn[1], qn[2], qn[3], a.vel[0], a.vel[1], a.vel[2],
              a.omega[0], a.omega[1], a.omega[2])
        d = aero(A, i, yn, s1[0], s1[1], s1[2], s1[3], air[0], air[1], air[2])
        sx, sy, sz = sx + d[0] * im, sy + d[1] * im, sz + d[2] * im
    a.sf[0], a.sf[1], a.sf[2] = sx, sy, sz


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


#: Growth of the downwash jet's 1/e radius per metre below the rotors (see
#: :func:`downwash`).
WASH_SPREAD = 0.1


def downwash(A) -> None:
    """The downwash of every vehicle on the vehicles below it, into ``wash`` (N, NED)
    of the rows with ``wash_on`` (numpy over the fleet; not compiled, as it couples
    vehicles: :class:`sitl.world.World` calls it at every MOCAP capture, from the
    poses and thrusts of that instant, and holds it to the next).

    gym-pybullet-drones' Gaussian-jet form (``BaseAviary._downwash``: a force down on
    the lower vehicle, ``alpha(dz) exp(-r^2 / (2 beta(dz)^2))``, alpha falling as
    ``1 / dz^2``), with its coefficients, fitted there on a Crazyflie, replaced by
    momentum theory for any airframe: the upper vehicle's jet carries its thrust
    ``T`` as momentum flux, spread as a round jet with a Gaussian profile of 1/e
    radius ``b = l + R + WASH_SPREAD dz`` (it leaves over the rotors' footprint, arm
    plus rotor radius, and widens downstream), so its momentum flux density is
    ``T / (pi b^2) exp(-r^2 / b^2)``; the lower vehicle's four rotor discs (area
    ``A = 4 pi R^2``) stop what falls on them:

        F = min(T, T A / (pi b^2)) exp(-r^2 / b^2),  dz > 0 below, r horizontal.

    ``WASH_SPREAD`` = 0.1 is a round turbulent jet's spreading rate; with it the
    formula gives a Crazyflie (l = 46 mm, R = 23 mm, 34 g) 27, 22, 18 and 15 % of its
    weight 0.2, 0.3, 0.4 and 0.5 m below another, where Neural-Swarm measured about
    29, 24, 18 and 12 % (Shi et al. 2020, Fig. 3). For this airframe: 29 % of the
    weight (2.0 N) 1 m below, 18 % 2 m below."""
    on = A["wash_on"] != 0
    if not on.any():
        return
    pos = A["pos"]
    low = np.nonzero(on)[0]
    dz = pos[low, 2][:, None] - pos[None, :, 2]              # (lower, upper): > 0 below
    r2 = (pos[low, 0][:, None] - pos[None, :, 0]) ** 2 + \
        (pos[low, 1][:, None] - pos[None, :, 1]) ** 2
    thrust = A["thrust"][None, :]
    b = (A["l"] + A["rotor_r"])[None, :] + WASH_SPREAD * np.maximum(dz, 0.0)
    area = 4.0 * math.pi * A["rotor_r"][low][:, None] ** 2
    f = np.minimum(thrust, thrust * area / (math.pi * b * b)) * np.exp(-r2 / (b * b))
    f[dz <= 0.0] = 0.0                                       # itself, and those level or below
    A["wash"][low, 2] = f.sum(axis=1)
