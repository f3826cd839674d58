"""The vehicle's estimator: a 1 kHz IMU strapdown fused with delayed external vision,
with constant gains and delayed-state correction (see :mod:`sitl.estimator` for the
model, the gains and the rules; this is their arithmetic, once).

Record :data:`EST` (one row per vehicle): the state, the delay ring buffer ``buf``
(``NBUF`` rows of t, position, quaternion), the correction log ``log`` (``NLOG``
rows), the three axis models' covariances, and the constants. Times in seconds
on the vehicle's clock; NaN stands for "none".
"""

from __future__ import annotations

import math

import numpy as np

from mavform.core import rotations
from mavform.flight import stages as flight

JIT = ("predict", "state12", "reset", "_store", "corrected", "lookup", "prior3", "prior2",
       "update", "reset_model", "_later", "log_correction", "_reject", "gate_position",
       "gate_attitude", "correct_attitude", "fuse")

NBUF = 516            # ceil((0.3 s max delay + 0.2 s) * 1 kHz) + 16
NLOG = 64             # corrections still reachable by a look-up (0.35 s at up to ~180 Hz)
#: Log row: ts, T, dp(3), dv(3), dc(3), dq(4), cg(3), has_dq, has_cg.
L_TS, L_T, L_DP, L_DV, L_DC, L_DQ, L_CG, L_HQ, L_HC = 0, 1, 2, 5, 8, 11, 15, 18, 19

#: Why a measurement (or its attitude part) was rejected (``reason``).
REASONS = ("", "malformed measurement", "t_sample not finite", "position not finite",
           "quaternion not finite", "quaternion not unit", "t_sample in the future",
           "measurement older than max_delay", "position innovation beyond the gate",
           "attitude innovation beyond the gate")
(R_NONE, R_MALFORMED, R_TS_NAN, R_POS_NAN, R_Q_NAN, R_Q_UNIT, R_FUTURE, R_OLD, R_POS_GATE,
 R_ATT_GATE) = range(10)

V3 = ("f8", 3)
EST = np.dtype([
    ("p", V3), ("v", V3), ("q", "f8", 4), ("bg", V3), ("ba", V3), ("w", V3),
    ("t", "f8"), ("dt", "f8"), ("aligned", "i8"),
    ("fused", "i8"), ("rejected", "i8"), ("att_rejected", "i8"), ("resets", "i8"),
    ("imu_rejected", "i8"), ("reason", "i8"),
    ("last_fusion_t", "f8"), ("last_att_t", "f8"), ("reacq_until", "f8"),
    ("zp_t", "f8"), ("zp", V3),
    ("buf", "f8", (NBUF, 8)), ("bi", "i8"), ("bn", "i8"),
    ("log", "f8", (NLOG, 20)), ("log_head", "i8"), ("log_n", "i8"),
    ("P", "f8", (3, 3)), ("pts", "f8"), ("Pt", "f8", (2, 2)), ("tts", "f8"),
    ("Py", "f8", (2, 2)), ("yts", "f8"),
    ("P_post", "f8", (3, 3)), ("Pt_post", "f8", (2, 2)), ("Py_post", "f8", (2, 2)),
    ("Kp", V3), ("Kt", "f8", 2), ("Ky", "f8", 2), ("qp", "f8", 2), ("qt", "f8", 2),
    ("qy", "f8", 2), ("rp", "f8"), ("rt", "f8"), ("ry", "f8"),
    ("gate", "f8"), ("gate_min", "f8"), ("att_gate_min", "f8"), ("timeout", "f8"),
    ("noaid_timeout", "f8"), ("max_delay", "f8"), ("delay_comp", "i8"), ("g", "f8"),
], align=True)


# --------------------------------------------------------------------- views
def state12(E, i):
    """``(o1 o2 o3 yaw pitch roll v1 v2 v3 w1 w2 w3)`` of Eq. 6 from the estimate."""
    e = E[i]
    yaw, pitch, roll = rotations.euler_from_quat((e.q[0], e.q[1], e.q[2], e.q[3]))
    return (e.p[0], e.p[1], e.p[2], yaw, pitch, roll, e.v[0], e.v[1], e.v[2],
            e.w[0], e.w[1], e.w[2])


# --------------------------------------------------------------------- reset
def reset(E, i, px, py, pz, yaw, vx, vy, vz, t):
    """Position, heading (NaN: keep; the tilt is kept) and velocity set; ``t`` (NaN:
    none) counts as a fusion; biases kept, history cleared, covariances steady."""
    e = E[i]
    if yaw == yaw:
        _, pitch, roll = rotations.euler_from_quat((e.q[0], e.q[1], e.q[2], e.q[3]))
        q = rotations.quat_from_euler(yaw, pitch, roll)
        e.q[0], e.q[1], e.q[2], e.q[3] = q
    if t == t:
        e.last_fusion_t = t
        e.last_att_t = t
    e.p[0], e.p[1], e.p[2] = px, py, pz
    e.v[0], e.v[1], e.v[2] = vx, vy, vz
    e.aligned = 1
    e.reacq_until = e.zp_t = math.nan
    e.bi = e.bn = e.log_head = e.log_n = 0
    flight.copy2(e.P, e.P_post)
    flight.copy2(e.Pt, e.Pt_post)
    flight.copy2(e.Py, e.Py_post)
    e.pts = e.tts = e.yts = t if t == t else e.t


# ------------------------------------------------------------------- predict
def predict(E, i, t, gx, gy, gz, fx, fy, fz):
    """Propagate with one IMU sample at ``t``: attitude by the bias-corrected gyro,
    velocity and position by the specific force in NED plus gravity; the state goes
    into the delay buffer. False (nothing changed) for a non-finite sample or a time
    not after the last one."""
    e = E[i]
    if not math.isfinite(t + gx + gy + gz + fx + fy + fz):
        e.imu_rejected += 1
        return False
    wx, wy, wz = gx - e.bg[0], gy - e.bg[1], gz - e.bg[2]
    tp = e.t
    q0, q1, q2, q3 = e.q[0], e.q[1], e.q[2], e.q[3]
    if tp == tp:
        dt = t - tp
        if dt <= 0.0:
            e.imu_rejected += 1
            return False
        e.dt = dt
        h = 0.5 * dt
        q0, q1, q2, q3 = rotations.quat_normalize((
            q0 - h * (q1 * wx + q2 * wy + q3 * wz), q1 + h * (q0 * wx + q2 * wz - q3 * wy),
            q2 + h * (q0 * wy - q1 * wz + q3 * wx), q3 + h * (q0 * wz + q1 * wy - q2 * wx)))
        e.q[0], e.q[1], e.q[2], e.q[3] = q0, q1, q2, q3
        a = rotations.rotate((q0, q1, q2, q3), (fx - e.ba[0], fy - e.ba[1], fz - e.ba[2]))
        hdt = h * dt
        for k in range(3):
            ak = a[k] + e.g if k == 2 else a[k]
            e.p[k] += e.v[k] * dt + ak * hdt
            e.v[k] += ak * dt
    e.t = t
    e.w[0], e.w[1], e.w[2] = wx, wy, wz
    b = e.bi
    _store(e, e.buf[b])
    b += 1
    e.bi = 0 if b == NBUF else b
    if e.bn < NBUF:
        e.bn += 1
    return True


# --------------------------------------------------------------- the history
def _store(e, row):
    """The state (t, position, attitude) into a buffer row."""
    row[0] = e.t
    row[1], row[2], row[3] = e.p[0], e.p[1], e.p[2]
    row[4], row[5], row[6], row[7] = e.q[0], e.q[1], e.q[2], e.q[3]


def corrected(E, i, row):
    """A buffer row with the logged corrections made after it was recorded applied:
    ``(px, py, pz, (qw, qx, qy, qz))``."""
    e = E[i]
    ti = row[0]
    px, py, pz = row[1], row[2], row[3]
    q = (row[4], row[5], row[6], row[7])
    for j in range(e.log_n):
        c = e.log[(e.log_head + j) % NLOG]
        if c[L_T] <= ti or not c[L_TS] <= ti:
            continue
        s = ti - c[L_TS]
        hs = 0.5 * s * s
        px += c[L_DP] + c[L_DV] * s - c[L_DC] * hs
        py += c[L_DP + 1] + c[L_DV + 1] * s - c[L_DC + 1] * hs
        pz += c[L_DP + 2] + c[L_DV + 2] * s - c[L_DC + 2] * hs
        if c[L_HQ] != 0.0:
            q = rotations.quat_mul((c[L_DQ], c[L_DQ + 1], c[L_DQ + 2], c[L_DQ + 3]), q)
            if c[L_HC] != 0.0:
                q = rotations.quat_mul(rotations.quat_exp(-c[L_CG] * s, -c[L_CG + 1] * s,
                                                          -c[L_CG + 2] * s), q)
    return px, py, pz, q


def lookup(E, i, ts, strict):
    """Position and attitude at ``ts`` from the buffer, as corrected since,
    interpolated between rows: ``(found, px, py, pz, q)``; clamped to the oldest
    row (not found when ``strict`` and older); not found when the buffer is empty."""
    e = E[i]
    n = e.bn
    if n == 0:
        return False, 0.0, 0.0, 0.0, (1.0, 0.0, 0.0, 0.0)
    buf = e.buf
    newest = (e.bi - 1) % NBUF
    tn = buf[newest, 0]
    if ts >= tn:
        px, py, pz, q = corrected(E, i, buf[newest])
        return True, px, py, pz, q
    k = int((tn - ts) / e.dt) if e.dt > 0.0 else 0
    k = min(max(k, 0), n - 1)
    while k < n - 1 and buf[(newest - k) % NBUF, 0] > ts:
        k += 1
    while k > 0 and buf[(newest - k + 1) % NBUF, 0] <= ts:
        k -= 1
    ra = buf[(newest - k) % NBUF]
    if ra[0] > ts and strict:
        return False, 0.0, 0.0, 0.0, (1.0, 0.0, 0.0, 0.0)
    if ra[0] >= ts or k == 0:
        px, py, pz, q = corrected(E, i, ra)
        return True, px, py, pz, q
    rb = buf[(newest - k + 1) % NBUF]
    ax, ay, az, qa = corrected(E, i, ra)
    bx, by, bz, qb = corrected(E, i, rb)
    f = (ts - ra[0]) / (rb[0] - ra[0])
    g = 1.0 - f
    if qa[0] * qb[0] + qa[1] * qb[1] + qa[2] * qb[2] + qa[3] * qb[3] < 0.0:
        qb = (-qb[0], -qb[1], -qb[2], -qb[3])
    q = rotations.quat_normalize((g * qa[0] + f * qb[0], g * qa[1] + f * qb[1],
                                  g * qa[2] + f * qb[2], g * qa[3] + f * qb[3]))
    return True, g * ax + f * bx, g * ay + f * by, g * az + f * bz, q


# ------------------------------------------------------- the axis error models
def prior3(P, pts, ts, qa, qb):
    """The position model's covariance ``Phi P Phi^T + Qd`` propagated from ``pts`` to
    ``ts`` (unchanged when not later), states (p, v, c), ``p' = v, v' = -c``:
    ``Phi = [[1, tau, -tau^2/2], [0, 1, -tau], [0, 0, 1]]``."""
    out = np.empty((3, 3))
    flight.copy2(out, P)
    if pts != pts or ts - pts <= 0.0:
        return out
    tau = ts - pts
    f02 = -0.5 * tau * tau
    t2, t3 = tau * tau, tau * tau * tau
    t4, t5 = t2 * t2, t2 * t3
    fp = np.empty((3, 3))                # Phi P
    for j in range(3):
        fp[0, j] = P[0, j] + tau * P[1, j] + f02 * P[2, j]
        fp[1, j] = P[1, j] - tau * P[2, j]
        fp[2, j] = P[2, j]
    for r in range(3):                   # (Phi P) Phi^T
        out[r, 0] = fp[r, 0] + fp[r, 1] * tau + fp[r, 2] * f02
        out[r, 1] = fp[r, 1] - fp[r, 2] * tau
        out[r, 2] = fp[r, 2]
    q01 = qa * t2 / 2 + qb * t4 / 8
    q02 = -qb * t3 / 6
    q12 = -qb * t2 / 2
    out[0, 0] += qa * t3 / 3 + qb * t5 / 20
    out[1, 1] += qa * tau + qb * t3 / 3
    out[2, 2] += qb * tau
    out[0, 1] += q01
    out[1, 0] += q01
    out[0, 2] += q02
    out[2, 0] += q02
    out[1, 2] += q12
    out[2, 1] += q12
    return out


def prior2(P, pts, ts, qa, qb):
    """An angle model's covariance propagated to ``ts``: states (theta, c_g),
    ``theta' = -c_g``."""
    out = np.empty((2, 2))
    flight.copy2(out, P)
    if pts != pts or ts - pts <= 0.0:
        return out
    tau = ts - pts
    t2, t3 = tau * tau, tau * tau * tau
    fp00 = P[0, 0] - tau * P[1, 0]
    fp01 = P[0, 1] - tau * P[1, 1]
    out[0, 0] = fp00 - fp01 * tau + qa * tau + qb * t3 / 3
    out[0, 1] = fp01 - qb * t2 / 2
    out[1, 0] = P[1, 0] - tau * P[1, 1] - qb * t2 / 2
    out[1, 1] = P[1, 1] + qb * tau
    return out


def update(P, Pp, K, r):
    """Joseph-form update with the constant gain ``K``, measuring state 0 (variance
    ``r``): ``P_ij = Pp_ij - K_i Pp_0j - K_j Pp_0i + K_i K_j (Pp_00 + r)``, into ``P``."""
    s = Pp[0, 0] + r
    n = P.shape[0]
    for a in range(n):
        for b in range(n):
            P[a, b] = Pp[a, b] - K[a] * Pp[0, b] - K[b] * Pp[0, a] + K[a] * K[b] * s


def reset_model(P, Pp, r, rate_var):
    """State 0 set from a measurement (variance ``r``); state 1 too when ``rate_var``
    is not NaN."""
    n = P.shape[0]
    flight.copy2(P, Pp)
    for k in range(n):
        P[0, k] = 0.0
        P[k, 0] = 0.0
    P[0, 0] = r
    if rate_var == rate_var:
        for k in range(n):
            P[1, k] = 0.0
            P[k, 1] = 0.0
        P[1, 1] = rate_var


def _later(old, ts):
    return ts if (old != old or ts > old) else old


def log_correction(E, i, ts, t_state, dp, dv, dc, has_dq, dq, has_cg, cg):
    """Log the correction made at ``ts`` for later look-ups, make the newest buffer row
    the corrected state, and drop the log rows no look-up can reach any more."""
    e = E[i]
    if e.delay_comp and t_state - ts > 0.0:
        if e.log_n == NLOG:                 # full: the oldest goes first
            e.log_head = (e.log_head + 1) % NLOG
            e.log_n -= 1
        c = e.log[(e.log_head + e.log_n) % NLOG]
        c[L_TS] = ts
        c[L_T] = t_state
        for k in range(3):
            c[L_DP + k] = dp[k]
            c[L_DV + k] = dv[k]
            c[L_DC + k] = dc[k]
            c[L_CG + k] = cg[k]
        for k in range(4):
            c[L_DQ + k] = dq[k]
        c[L_HQ] = 1.0 if has_dq else 0.0
        c[L_HC] = 1.0 if has_cg else 0.0
        e.log_n += 1
    if e.bn and e.t == e.t:
        _store(e, e.buf[(e.bi - 1) % NBUF])
    oldest = t_state - e.max_delay - 0.05
    while e.log_n and e.log[e.log_head, L_T] < oldest:
        e.log_head = (e.log_head + 1) % NLOG
        e.log_n -= 1


# ---------------------------------------------------------------------- fuse
def _reject(e, why):
    e.rejected += 1
    e.reason = why
    return False


def gate_position(E, i, t, ts, z, h, r, Pp):
    """The position gate (EKF2_EVP_GATE sigma, at least ``gate_min``): ``(ok, vel_reset,
    dv, dtr)``. Soon after a reset a measurement beyond the gate resets the velocity
    too (the measured displacement since the previous one minus the estimated one,
    over the time ``dtr``) instead of being rejected."""
    e = E[i]
    zero = (0.0, 0.0, 0.0)
    lim = max(e.gate * e.gate * (Pp[0, 0] + e.rp), e.gate_min * e.gate_min)
    if max(max(r[0] * r[0], r[1] * r[1]), r[2] * r[2]) <= lim:
        return True, False, zero, 0.0
    ru, zt = e.reacq_until, e.zp_t
    if not (ru == ru and t <= ru and zt == zt and ts - zt > 1e-3):
        return False, False, zero, 0.0
    ok, px, py, pz, _q = lookup(E, i, zt, True)
    if not ok:
        return False, False, zero, 0.0
    dtr = ts - zt
    return True, True, (((z[0] - e.zp[0]) - (h[0] - px)) / dtr,
                        ((z[1] - e.zp[1]) - (h[1] - py)) / dtr,
                        ((z[2] - e.zp[2]) - (h[2] - pz)) / dtr), dtr


def gate_attitude(E, i, t, mq, hq, Pt, Py, reacquire):
    """The attitude gate on the small NED rotation from the buffered attitude to the
    measured one: ``(fuse it, as a reset, the rotation)``; an attitude not fused for
    ``timeout`` s (or never) is reset instead of rejected."""
    e = E[i]
    ea = rotations.quat_log(rotations.quat_mul(mq, (hq[0], -hq[1], -hq[2], -hq[3])))
    la = e.last_att_t
    stale = (not e.aligned) or la != la or t - la > e.timeout
    g2 = e.gate * e.gate
    amin2 = e.att_gate_min * e.att_gate_min
    lt = max(g2 * (Pt[0, 0] + e.rt), amin2)
    ly = max(g2 * (Py[0, 0] + e.ry), amin2)
    if ea[0] * ea[0] <= lt and ea[1] * ea[1] <= lt and ea[2] * ea[2] <= ly:
        return True, False, ea
    if stale or reacquire:
        return True, True, ea
    e.att_rejected += 1
    e.reason = R_ATT_GATE
    return False, False, ea


def correct_attitude(E, i, t, ts, tau, ea, att_reset, Pt, Py, q_now):
    """Apply an attitude innovation ``ea`` made at ``ts`` (``tau`` s ago): a reset, or the
    constant-gain correction of angle and gyro bias carried to now. Returns the
    correction for the log: ``(dq, has_cg, cg)``."""
    e = E[i]
    cg = (0.0, 0.0, 0.0)
    has_cg = False
    if att_reset:
        dq = rotations.quat_exp(ea[0], ea[1], ea[2])
        reset_model(e.Pt, Pt, e.rt, math.nan)
        reset_model(e.Py, Py, e.ry, math.nan)
        qn = rotations.quat_normalize(rotations.quat_mul(dq, q_now))
    else:
        kt0, kt1 = e.Kt[0], e.Kt[1]
        ky0, ky1 = e.Ky[0], e.Ky[1]
        d0, d1, d2 = kt0 * ea[0], kt0 * ea[1], ky0 * ea[2]
        cg = (kt1 * ea[0], kt1 * ea[1], ky1 * ea[2])
        has_cg = True
        update(e.Pt, Pt, e.Kt, e.rt)
        update(e.Py, Py, e.Ky, e.ry)
        dq = rotations.quat_exp(d0, d1, d2)
        now = rotations.quat_exp(d0 - cg[0] * tau, d1 - cg[1] * tau, d2 - cg[2] * tau)
        qn = rotations.quat_normalize(rotations.quat_mul(now, q_now))
        db = rotations.rotate_inv(q_now, cg)
        for k in range(3):
            e.bg[k] += db[k]
    e.tts = _later(e.tts, ts)
    e.yts = _later(e.yts, ts)
    e.q[0], e.q[1], e.q[2], e.q[3] = qn
    e.aligned = 1
    e.last_att_t = t
    return dq, has_cg, cg


def fuse(E, i, t, ts, zx, zy, zz, has_q, m0, m1, m2, m3):
    """Fuse one vision measurement captured at ``ts`` (position NED m; a body-to-NED
    quaternion when ``has_q``) at vehicle time ``t``: gated against the buffered
    state at ``ts`` (position: whole measurement; attitude: its part), or a reset
    after an outage; the correction carried to now. True when fused."""
    e = E[i]
    if not math.isfinite(ts):
        return _reject(e, R_TS_NAN)
    if not (math.isfinite(zx) and math.isfinite(zy) and math.isfinite(zz)):
        return _reject(e, R_POS_NAN)
    if has_q:
        if not (math.isfinite(m0) and math.isfinite(m1) and math.isfinite(m2)
                and math.isfinite(m3)):
            return _reject(e, R_Q_NAN)
        n2 = m0 * m0 + m1 * m1 + m2 * m2 + m3 * m3
        if abs(n2 - 1.0) > 2e-3:
            return _reject(e, R_Q_UNIT)
        m0, m1, m2, m3 = rotations.quat_normalize((m0, m1, m2, m3))
    if ts > t + 1e-6:
        return _reject(e, R_FUTURE)
    if t - ts > e.max_delay + 1e-9:
        return _reject(e, R_OLD)
    t_state = e.t if e.t == e.t else t
    if not e.delay_comp:
        ts = t_state
    ts = min(ts, t_state)
    found, hx, hy, hz, hq = lookup(E, i, ts, False)
    if not found:
        hx, hy, hz = e.p[0], e.p[1], e.p[2]
        hq = (e.q[0], e.q[1], e.q[2], e.q[3])
    r = (zx - hx, zy - hy, zz - hz)
    lf = e.last_fusion_t
    reacquire = lf != lf or t - lf > e.timeout
    Pp = prior3(e.P, e.pts, ts, e.qp[0], e.qp[1])
    vel_reset = False
    dv = (0.0, 0.0, 0.0)
    dtr = 0.0
    if not reacquire:
        ok, vel_reset, dv, dtr = gate_position(E, i, t, ts, (zx, zy, zz), (hx, hy, hz), r, Pp)
        if not ok:
            return _reject(e, R_POS_GATE)
    Pt = prior2(e.Pt, e.tts, ts, e.qt[0], e.qt[1])
    Py = prior2(e.Py, e.yts, ts, e.qy[0], e.qy[1])
    att, att_reset, ea = False, False, (0.0, 0.0, 0.0)
    if has_q:
        att, att_reset, ea = gate_attitude(E, i, t, (m0, m1, m2, m3), hq, Pt, Py, reacquire)
    if reacquire or vel_reset:
        dp = r
        if vel_reset:
            reset_model(e.P, Pp, e.rp, 2.0 * e.rp / (dtr * dtr))
        else:
            dv = (0.0, 0.0, 0.0)
            reset_model(e.P, Pp, e.rp, math.nan)
            e.reacq_until = t + e.timeout
        e.pts = _later(e.pts, ts)
        dc = (0.0, 0.0, 0.0)
        e.resets += 1
    else:
        k0, k1, k2 = e.Kp[0], e.Kp[1], e.Kp[2]
        dp = (k0 * r[0], k0 * r[1], k0 * r[2])
        dv = (k1 * r[0], k1 * r[1], k1 * r[2])
        dc = (k2 * r[0], k2 * r[1], k2 * r[2])
        update(e.P, Pp, e.Kp, e.rp)
        e.pts = _later(e.pts, ts)
    tau = t_state - ts
    hh = 0.5 * tau * tau
    for k in range(3):
        e.p[k] += dp[k] + dv[k] * tau - dc[k] * hh
        e.v[k] += dv[k] - dc[k] * tau
    q_now = (e.q[0], e.q[1], e.q[2], e.q[3])
    if dc[0] != 0.0 or dc[1] != 0.0 or dc[2] != 0.0:
        db = rotations.rotate_inv(q_now, dc)
        for k in range(3):
            e.ba[k] += db[k]
    dq = (1.0, 0.0, 0.0, 0.0)
    cg = (0.0, 0.0, 0.0)
    has_cg = False
    if att:
        dq, has_cg, cg = correct_attitude(E, i, t, ts, tau, ea, att_reset, Pt, Py, q_now)
    log_correction(E, i, ts, t_state, dp, dv, dc, att, dq, has_cg, cg)
    e.zp_t = ts
    e.zp[0], e.zp[1], e.zp[2] = zx, zy, zz
    e.fused += 1
    e.last_fusion_t = t
    return True
