"""The flight code, once: setpoint shaping, the paper's LQR (with integral action)
and its motor mixer, as numba-compatible functions over one-row records.

The simulator's firmware step (``sitl.fw.step``) runs them compiled at 1 kHz for every
vehicle; :class:`mavform.flight.shaping.ReferenceShaper`,
:class:`mavform.flight.control.LQRController` and :class:`~mavform.flight.control.Mixer`
are views over one row of the same records (:data:`SHAPER`: the shaper's state,
target ``sp_*``, MPC_* limits and output ``ref_*``; :data:`CTRL`: the gains ``K``
(4 x 15; 12 columns without integral action), the integrator, the output ``u``, the
mixer's constants and dither residuals, the motor commands ``mu``) and call the same
functions. Each takes ``(array, row, ...)`` and changes only that row. NED, FRD
body, SI, radians; motor commands are integers 0..200.
"""

from __future__ import annotations

import math

import numpy as np

from mavform.core import rotations

JIT = ("fill", "copy1", "copy2", "limit_xy_z", "shaper_reset", "shaper_move_to",
       "shaper_wants_climb", "shaper_target", "shaper_step", "approach", "ctrl_reset",
       "lqr_control", "integrate", "spin_squared", "mixer_commands", "lqr_step", "rate_control")

G = 9.81
#: Jerk feed-forward (:func:`shaper_target`): the last JERK_N differences of the
#: acceleration stream are taken, only between setpoints at most JERK_GAP s apart, and
#: the jerk is bounded by ``jerk_max`` (default JERK_MAX, m/s^3).
JERK_N = 5
JERK_GAP = 0.1
JERK_MAX = 10.0
V3 = ("f8", 3)

SHAPER = np.dtype([
    ("t_last", "f8"), ("p", V3), ("v", V3), ("a", V3), ("yaw", "f8"), ("yaw_rate", "f8"),
    ("sp_t", "f8"), ("has_sp_p", "i8"), ("sp_p", V3), ("sp_v", V3), ("sp_a", V3),
    ("has_sp_a", "i8"), ("n_dj", "i8"), ("dj", "f8", (JERK_N - 1, 3)), ("sp_j", V3),
    ("jerk_max", "f8"),
    ("has_sp_yaw", "i8"), ("sp_yaw", "f8"), ("sp_yaw_rate", "f8"),
    ("vel_xy", "f8"), ("vel_up", "f8"), ("vel_dn", "f8"), ("acc_xy", "f8"), ("acc_up", "f8"),
    ("acc_dn", "f8"), ("tilt_max", "f8"), ("yaw_rate_max", "f8"), ("gain", "f8"),
    ("period", "f8"),
    ("ref_pos", V3), ("ref_vel", V3), ("ref_acc", V3), ("ref_yaw", "f8"), ("ref_yaw_rate", "f8"),
    ("ref_jerk", V3),
], align=True)

CTRL = np.dtype([
    ("K", "f8", (4, 15)), ("has_int", "i8"), ("gate_axis", "i8"), ("gate_thr", "f8"),
    ("int_limit", "f8"), ("tilt_comp", "i8"), ("dt", "f8"),
    ("m", "f8"), ("g", "f8"), ("hover_thrust", "f8"), ("max_thrust", "f8"),
    ("rate_gain", V3),
    ("integ", V3), ("e_prev", V3), ("has_e_prev", "i8"), ("u", "f8", 4), ("saturated", "i8"),
    ("Mi", "f8", (4, 4)), ("s_lo", "f8"), ("s_hi", "f8"), ("alpha", "f8"), ("beta", "f8"),
    ("mu_lo", "i8"), ("mu_hi", "i8"), ("dither", "i8"), ("res", "f8", 4), ("mix_sat", "i8"),
    ("mu", "i8", 4),
], align=True)


# ---------------------------------------------------------- array helpers
# (element loops: numba compiles a slice assignment ``a[:] = b`` in seconds, these in
# milliseconds, and they run as fast)
def fill(a, v):
    """Every element of the 1-D array ``a`` set to ``v``."""
    for k in range(a.shape[0]):
        a[k] = v


def copy1(dst, src):
    """``dst[k] = src[k]`` for every element of the 1-D ``dst``."""
    for k in range(dst.shape[0]):
        dst[k] = src[k]


def copy2(dst, src):
    """``dst[j, k] = src[j, k]`` for every element of the 2-D ``dst``."""
    for j in range(dst.shape[0]):
        for k in range(dst.shape[1]):
            dst[j, k] = src[j, k]


# ------------------------------------------------------------------------ shaping
def approach(e, vmax, amax, k):
    """Speed towards a target ``e`` away that stops on it: min(k e, sqrt(2 a e), vmax)."""
    ae = abs(e)
    v = k * ae
    b = math.sqrt(2.0 * amax * ae)
    if b < v:
        v = b
    if vmax < v:
        v = vmax
    return v if e >= 0.0 else -v


def limit_xy_z(x, y, z, xy_max, up, down):
    """A NED vector with its horizontal norm at most ``xy_max`` (scaled, direction
    kept) and its z within ``[-up, down]``."""
    n = math.sqrt(x * x + y * y)
    if n > xy_max:
        k = xy_max / n
        x *= k
        y *= k
    if z > down:
        z = down
    elif z < -up:
        z = -up
    return x, y, z


def shaper_reset(S, i, px, py, pz, vx, vy, vz, yaw):
    """Start the reference at the vehicle (position, velocity, heading) and hold there."""
    s = S[i]
    s.t_last = math.nan
    s.p[0], s.p[1], s.p[2] = px, py, pz
    s.v[0], s.v[1], s.v[2] = vx, vy, vz
    for k in range(3):
        s.a[k] = 0.0
        s.sp_p[k] = s.p[k]
        s.sp_v[k] = 0.0
        s.sp_a[k] = 0.0
        s.sp_j[k] = 0.0
    s.n_dj = 0
    s.has_sp_p = 1
    s.has_sp_a = 0
    s.yaw = yaw
    s.yaw_rate = 0.0
    s.has_sp_yaw = 1
    s.sp_yaw = yaw
    s.sp_yaw_rate = 0.0


def shaper_move_to(S, i, px, py, pz, vx, vy, vz, yaw, has_yaw):
    """Put the reference state at a position/velocity, keeping the target."""
    s = S[i]
    s.t_last = math.nan
    s.p[0], s.p[1], s.p[2] = px, py, pz
    s.v[0], s.v[1], s.v[2] = vx, vy, vz
    s.a[0] = s.a[1] = s.a[2] = 0.0
    if has_yaw:
        s.yaw = yaw
    s.yaw_rate = 0.0


def shaper_wants_climb(S, i, z, margin):
    """True when the target asks to rise above height ``z`` (NED, m)."""
    s = S[i]
    if s.has_sp_p:
        return s.sp_p[2] < z - margin
    return s.sp_v[2] < -0.05


def shaper_target(S, i, t, px, py, pz, vx, vy, vz, ax, ay, az, yaw, yaw_rate):
    """A new setpoint at ``t``: NaN position = velocity control; NaN velocity or
    acceleration components = no feed-forward; NaN yaw = keep the heading (or follow
    ``yaw_rate``, NaN = 0).

    A MAVLink setpoint has no jerk field, so the jerk fed forward (``sp_j``) comes
    from the stream: per axis, the difference quotient of this setpoint's acceleration
    and the last one's, limited by the last :data:`JERK_N` of them (minmod, the slope
    limiter of numerical schemes: the smallest in magnitude if all share a sign, else
    0), bounded by ``jerk_max``; 0 unless the setpoints carried accelerations and came
    at most :data:`JERK_GAP` apart. A smooth trajectory's stream (a leader's plan)
    passes with at most two periods of lag; a follower's filtered estimate of its
    leader, whose acceleration noise would come out as ~6 m/s^3 of jerk noise at
    50 Hz, mostly does not (differences of white noise change sign). Measured on the
    figure-8 at 1 m/s (ideal): the leader's RMS error 2.3 cm without, 0.42 cm with;
    a plain difference quotient passed the follower's noise to the motors (their lag
    turns attitude jitter into lost thrust: 6 mm of sag in hover)."""
    s = S[i]
    dtp = t - s.sp_t
    has_a = ax == ax and ay == ay and az == az
    if has_a and s.has_sp_a and 1e-4 < dtp <= JERK_GAP:
        a = (ax, ay, az)
        full = s.n_dj >= JERK_N - 1
        for k in range(3):
            d = (a[k] - s.sp_a[k]) / dtp
            lo = d
            for m in range(JERK_N - 1):
                e = s.dj[m, k]
                if not full or e * d <= 0.0:
                    lo = 0.0
                elif abs(e) < abs(lo):
                    lo = e
            s.sp_j[k] = lo
            for m in range(JERK_N - 2, 0, -1):
                s.dj[m, k] = s.dj[m - 1, k]
            s.dj[0, k] = d
        s.n_dj += 1
        j0, j1, j2 = s.sp_j[0], s.sp_j[1], s.sp_j[2]
        n = math.sqrt(j0 * j0 + j1 * j1 + j2 * j2)
        if n > s.jerk_max:
            k = s.jerk_max / n
            s.sp_j[0], s.sp_j[1], s.sp_j[2] = j0 * k, j1 * k, j2 * k
    else:
        fill(s.sp_j, 0.0)
        s.n_dj = 0
    s.has_sp_a = 1 if has_a else 0
    s.sp_t = t
    if px != px or py != py or pz != pz:
        s.has_sp_p = 0
    else:
        s.has_sp_p = 1
        s.sp_p[0], s.sp_p[1], s.sp_p[2] = px, py, pz
    v, a = (vx, vy, vz), (ax, ay, az)
    for k in range(3):
        s.sp_v[k] = 0.0 if v[k] != v[k] else v[k]
        s.sp_a[k] = 0.0 if a[k] != a[k] else a[k]
    if yaw != yaw:
        s.has_sp_yaw = 0
    else:
        s.has_sp_yaw = 1
        s.sp_yaw = yaw
    s.sp_yaw_rate = 0.0 if yaw_rate != yaw_rate else yaw_rate


def shaper_step(S, i, t, dt):
    """Advance the reference to ``t`` by ``dt`` (s) into ``ref_*``: the setpoint
    extrapolated with its own derivatives, approached through a velocity- and
    acceleration-limited law (at most every ``period`` s; between, the reference
    moves on with its own derivatives), yaw rate-limited the short way round."""
    s = S[i]
    last = s.t_last
    if last == last and t - last < s.period - 1e-9:
        h = t - last
        hh = 0.5 * h * h
        for k in range(3):
            s.ref_pos[k] = s.p[k] + s.v[k] * h + s.a[k] * hh
            s.ref_vel[k] = s.v[k] + s.a[k] * h
        return
    if last == last:
        dt = t - last
    s.t_last = t
    h = t - dt - s.sp_t      # the target at the start of the step, where the state is
    if h < -dt:
        h = -dt
    elif h > 0.5:
        h = 0.5          # don't extrapolate a stale setpoint far
    hh = 0.5 * h * h
    jh = h if h <= JERK_GAP else 0.0          # the jerk only across the stream's gaps
    j0, j1, j2 = (s.sp_j[0], s.sp_j[1], s.sp_j[2]) if jh == h else (0.0, 0.0, 0.0)
    ta0 = s.sp_a[0] + j0 * jh
    ta1 = s.sp_a[1] + j1 * jh
    ta2 = s.sp_a[2] + j2 * jh
    w0 = s.sp_v[0] + s.sp_a[0] * h + j0 * hh
    w1 = s.sp_v[1] + s.sp_a[1] * h + j1 * hh
    w2 = s.sp_v[2] + s.sp_a[2] * h + j2 * hh
    if s.has_sp_p:
        h3 = hh * h / 3.0
        ex = s.sp_p[0] + s.sp_v[0] * h + s.sp_a[0] * hh + j0 * h3 - s.p[0]
        ey = s.sp_p[1] + s.sp_v[1] * h + s.sp_a[1] * hh + j1 * h3 - s.p[1]
        ez = s.sp_p[2] + s.sp_v[2] * h + s.sp_a[2] * hh + j2 * h3 - s.p[2]
        exy = math.sqrt(ex * ex + ey * ey)
        if exy > 1e-9:
            k = approach(exy, s.vel_xy, s.acc_xy * 0.7, s.gain) / exy
            w0 += ex * k
            w1 += ey * k
        if ez > 0.0:
            w2 += approach(ez, s.vel_dn, s.acc_dn * 0.7, s.gain)
        else:
            w2 += approach(ez, s.vel_up, s.acc_up * 0.7, s.gain)
    w0, w1, w2 = limit_xy_z(w0, w1, w2, s.vel_xy, s.vel_up, s.vel_dn)
    kv = 8.0
    amax = G * math.tan(s.tilt_max)
    if s.acc_xy < amax:
        amax = s.acc_xy
    a0, a1, a2 = limit_xy_z(ta0 + kv * (w0 - s.v[0]), ta1 + kv * (w1 - s.v[1]),
                            ta2 + kv * (w2 - s.v[2]), amax, s.acc_up, s.acc_dn)
    hd = 0.5 * dt * dt
    acc = (a0, a1, a2)
    for k in range(3):
        s.p[k] += s.v[k] * dt + acc[k] * hd
        s.v[k] += acc[k] * dt
        s.a[k] = acc[k]
    ymax = s.yaw_rate_max
    if s.has_sp_yaw:
        e = rotations.wrap_pi(s.sp_yaw + s.sp_yaw_rate * h - s.yaw)
        r = approach(e, ymax, 4.0 * ymax, 3.0)
    else:
        r = s.sp_yaw_rate
        if r > ymax:
            r = ymax
        elif r < -ymax:
            r = -ymax
    s.yaw = rotations.wrap_pi(s.yaw + r * dt)
    s.yaw_rate = r
    for k in range(3):
        s.ref_pos[k] = s.p[k]
        s.ref_vel[k] = s.v[k]
        s.ref_acc[k] = s.a[k]
    s.ref_jerk[0], s.ref_jerk[1], s.ref_jerk[2] = j0, j1, j2
    s.ref_yaw = s.yaw
    s.ref_yaw_rate = r


# ---------------------------------------------------------------------- control
def ctrl_reset(C, i):
    """Clear the integrator and the dither residuals (arming, mode change)."""
    c = C[i]
    fill(c.integ, 0.0)
    fill(c.e_prev, 0.0)
    c.has_e_prev = 0
    fill(c.res, 0.0)
    fill(c.u, 0.0)
    c.u[3] = c.hover_thrust
    c.saturated = 0


def integrate(C, i, ex, ey, ez):
    """The paper's gated trapezoidal integrator: reset outside the gate, held while
    the motors saturate (anti-windup), bounded by ``int_limit``."""
    c = C[i]
    ga = c.gate_axis
    if ga < 0:
        gate_err = math.sqrt(ex * ex + ey * ey + ez * ez)
    elif ga == 0:
        gate_err = abs(ex)
    elif ga == 1:
        gate_err = abs(ey)
    else:
        gate_err = abs(ez)
    if gate_err >= c.gate_thr:
        c.integ[0] = c.integ[1] = c.integ[2] = 0.0
        c.e_prev[0], c.e_prev[1], c.e_prev[2] = ex, ey, ez
        c.has_e_prev = 1
        return
    if c.has_e_prev:
        p0, p1, p2 = c.e_prev[0], c.e_prev[1], c.e_prev[2]
    else:
        p0, p1, p2 = ex, ey, ez
    c.e_prev[0], c.e_prev[1], c.e_prev[2] = ex, ey, ez
    c.has_e_prev = 1
    if c.saturated:
        return
    h = 0.5 * c.dt
    lim = c.int_limit
    for k, e, p in ((0, ex, p0), (1, ey, p1), (2, ez, p2)):
        v = c.integ[k] + h * (e + p)
        c.integ[k] = lim if v > lim else (-lim if v < -lim else v)


def lqr_control(C, i, x, rp, rv, ra, ryaw, ryr, rj):
    """``u = u_e - K x_c`` into ``u`` (torques N m, thrust N): errors in the heading
    frame, yaw error wrapped, attitude and thrust trim from the acceleration
    feed-forward, body-rate references from the jerk (the derivative of that trim
    attitude, mapped through the ZYX Euler-rate relation), thrust divided by the tilt.
    ``x`` is the 12-state estimate (Eq. 6).

    Without the rate references the LQR's rate damping (w1, w2 columns) brakes every
    change of the trim attitude: on a curve at 1 m/s it was most of the leader's 2 cm."""
    c = C[i]
    g = c.g
    yaw = x[3]
    cy, sy = math.cos(yaw), math.sin(yaw)
    ex, ey, ez = x[0] - rp[0], x[1] - rp[1], x[2] - rp[2]
    evx, evy, evz = x[6] - rv[0], x[7] - rv[1], x[8] - rv[2]
    hax, hay = cy * ra[0] + sy * ra[1], -sy * ra[0] + cy * ra[1]
    gz = g - ra[2]
    if gz < 0.2 * g:
        gz = 0.2 * g          # never ask for a downward thrust
    pitch_ff = math.atan2(-hax, gz)
    rr = hax * hax + gz * gz
    r = math.sqrt(rr)
    roll_ff = math.atan2(hay, r)
    thrust_ff = c.m * math.sqrt(rr + hay * hay)
    # d/dt of the heading-frame acceleration (the frame turns at the yaw rate) and of
    # the trim angles.
    hjx = cy * rj[0] + sy * rj[1] + ryr * hay
    hjy = -sy * rj[0] + cy * rj[1] - ryr * hax
    gzd = 0.0 if gz == 0.2 * g else -rj[2]
    pitch_d = (hax * gzd - hjx * gz) / rr
    roll_d = (hjy * r - hay * (hax * hjx + gz * gzd) / r) / (rr + hay * hay)
    sp_, cp_ = math.sin(pitch_ff), math.cos(pitch_ff)
    sr_, cr_ = math.sin(roll_ff), math.cos(roll_ff)
    w1 = roll_d - sp_ * ryr
    w2 = cr_ * pitch_d + sr_ * cp_ * ryr
    w3 = -sr_ * pitch_d + cr_ * cp_ * ryr
    xc = (cy * ex + sy * ey, -sy * ex + cy * ey, ez, rotations.wrap_pi(yaw - ryaw),
          x[4] - pitch_ff, x[5] - roll_ff, cy * evx + sy * evy, -sy * evx + cy * evy, evz,
          x[9] - w1, x[10] - w2, x[11] - w3, 0.0, 0.0, 0.0)
    n = 12
    if c.has_int:
        integrate(C, i, ex, ey, ez)
        n = 15
        ix, iy, iz = c.integ[0], c.integ[1], c.integ[2]
        xc = xc[:12] + (cy * ix + sy * iy, -sy * ix + cy * iy, iz)
    for r in range(4):
        acc = 0.0
        for j in range(n):
            k = c.K[r, j]
            if k != 0.0:
                acc += k * xc[j]
        c.u[r] = -acc
    if c.tilt_comp:
        # The vertical force m (g - a_z) + u_z, whatever the actual tilt: the thrust
        # along the body axis divided by cos(roll) cos(pitch). (The trim m |g - a| is
        # already that division at the feed-forward's own tilt: adding it and then
        # dividing again would climb in every turn.)
        ct = math.cos(x[4]) * math.cos(x[5])
        if ct < 0.5:
            ct = 0.5
        c.u[3] = (c.u[3] + c.m * gz) / ct
    else:
        c.u[3] += thrust_ff


def spin_squared(C, i, t1, t2, t3, T):
    """Squared spin rates for (torques, thrust) after desaturation: roll/pitch torque
    kept first (thrust moved, then the torque scaled), yaw second. Returns the four
    values and sets ``mix_sat``."""
    c = C[i]
    M = c.Mi
    lo, hi = c.s_lo, c.s_hi
    rp0 = M[0, 0] * t1 + M[0, 1] * t2
    rp1 = M[1, 0] * t1 + M[1, 1] * t2
    rp2 = M[2, 0] * t1 + M[2, 1] * t2
    rp3 = M[3, 0] * t1 + M[3, 1] * t2
    sat = 0
    b = M[0, 3] * T
    if b < lo:
        b, sat = lo, 1
    elif b > hi:
        b, sat = hi, 1
    dmax = max(max(rp0, rp1), max(rp2, rp3))
    dmin = min(min(rp0, rp1), min(rp2, rp3))
    if dmax - dmin > hi - lo:
        k = (hi - lo) / (dmax - dmin)
        rp0, rp1, rp2, rp3 = k * rp0, k * rp1, k * rp2, k * rp3
        dmax, dmin = dmax * k, dmin * k
        sat = 1
    if b + dmax > hi:
        b, sat = hi - dmax, 1
    elif b + dmin < lo:
        b, sat = lo - dmin, 1
    rp = (rp0, rp1, rp2, rp3)
    ky = 1.0
    for m in range(4):
        s = b + rp[m]
        y = M[m, 2] * t3
        if y > 0.0 and s + y > hi:
            ky = min(ky, (hi - s) / y)
        elif y < 0.0 and s + y < lo:
            ky = min(ky, (lo - s) / y)
    if ky < 1.0:
        sat = 1
        ky = max(ky, 0.0)
    c.mix_sat = sat
    return (b + rp0 + ky * M[0, 2] * t3, b + rp1 + ky * M[1, 2] * t3,
            b + rp2 + ky * M[2, 2] * t3, b + rp3 + ky * M[3, 2] * t3)


def mixer_commands(C, i, t1, t2, t3, T):
    """Integer motor commands in [mu_lo, mu_hi] for (torques, thrust) into ``mu``
    (Eq. 12, 13), with first-order error diffusion of the rounding when ``dither``."""
    c = C[i]
    M = c.Mi
    s0 = M[0, 0] * t1 + M[0, 1] * t2 + M[0, 2] * t3 + M[0, 3] * T
    s1 = M[1, 0] * t1 + M[1, 1] * t2 + M[1, 2] * t3 + M[1, 3] * T
    s2 = M[2, 0] * t1 + M[2, 1] * t2 + M[2, 2] * t3 + M[2, 3] * T
    s3 = M[3, 0] * t1 + M[3, 1] * t2 + M[3, 2] * t3 + M[3, 3] * T
    if c.s_lo <= min(min(s0, s1), min(s2, s3)) and max(max(s0, s1), max(s2, s3)) <= c.s_hi:
        c.mix_sat = 0
    else:
        s0, s1, s2, s3 = spin_squared(C, i, t1, t2, t3, T)
    lo, hi = c.mu_lo, c.mu_hi
    for m, s in ((0, s0), (1, s1), (2, s2), (3, s3)):
        want = (math.sqrt(s) - c.beta) / c.alpha if s > 0.0 else float(lo)
        if c.dither:
            want += c.res[m]
        if not (want > lo - 0.5):          # below the range, or not a number
            c.mu[m] = lo
            c.res[m] = 0.0
        elif want >= hi + 0.5:
            c.mu[m] = hi
            c.res[m] = 0.0
        else:
            mu = round(want)
            if mu < lo:
                mu = lo
                c.res[m] = 0.0
            elif mu > hi:
                mu = hi
                c.res[m] = 0.0
            elif c.dither:
                c.res[m] = want - mu
            c.mu[m] = mu


def lqr_step(C, i, x, rp, rv, ra, ryaw, ryr, rj):
    """One control step: LQR, then the mixer; motor commands in ``mu``."""
    lqr_control(C, i, x, rp, rv, ra, ryaw, ryr, rj)
    c = C[i]
    mixer_commands(C, i, c.u[0], c.u[1], c.u[2], c.u[3])
    sat = c.mix_sat
    for m in range(4):
        if c.mu[m] <= c.mu_lo or c.mu[m] >= c.mu_hi:
            sat = 1
    c.saturated = sat


def rate_control(C, i, x, wx, wy, wz, thrust):
    """Body-rate setpoints (rad/s) and normalised thrust (0..1) flown by the LQR's own
    rate gains; motor commands in ``mu``."""
    c = C[i]
    kr = c.rate_gain
    th = thrust
    if th < 0.0:
        th = 0.0
    elif th > 1.0:
        th = 1.0
    mixer_commands(C, i, -kr[0] * (x[9] - wx), -kr[1] * (x[10] - wy), -kr[2] * (x[11] - wz),
                   th * c.max_thrust)


def warm_up():
    """Call every function once (compiled or loaded from the cache now)."""
    sh, kc = np.zeros(1, SHAPER), np.zeros(1, CTRL)
    shaper_reset(sh, 0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    shaper_move_to(sh, 0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, True)
    shaper_target(sh, 0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    shaper_wants_climb(sh, 0, 0.0, 0.05)
    shaper_step(sh, 0, 0.001, 0.001)
    x = (0.0,) * 12
    z = (0.0, 0.0, 0.0)
    ctrl_reset(kc, 0)
    lqr_control(kc, 0, x, z, z, z, 0.0, 0.0, z)
    lqr_step(kc, 0, x, z, z, z, 0.0, 0.0, z)
    mixer_commands(kc, 0, 0.0, 0.0, 0.0, 1.0)
    spin_squared(kc, 0, 0.0, 0.0, 0.0, 1.0)
    rate_control(kc, 0, x, 0.0, 0.0, 0.0, 0.5)
