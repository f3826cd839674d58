"""The arithmetic of one vision fusion (:meth:`sitl.estimator.Estimator.fuse`),
compiled with numba: the same floats as the Python code, ~5x cheaper per frame.

:meth:`Estimator.fuse` keeps everything that decides *whether* and *how* a
measurement is used (input checks, the delayed-state look-up, re-acquisition,
resets, the log of corrections) and hands the common case to :func:`core`: a
measurement with a quaternion, while the position and the attitude are tracked
(no re-acquisition, no reset due). The core propagates the three gating
covariances (:meth:`AxisModel.prior`), gates the position innovation (it returns
``GATED`` when that fails, having changed nothing, so the Python code takes over),
gates the attitude innovation, and makes the corrections of the position and
attitude states, biases and covariances, transcribing the Python code operation
by operation (same order, same rounding: ``tests/test_estimator.py`` flies two
estimators, one through each, and compares every float).

Everything goes through one float64 array (:data:`NSLOTS` slots, named below):
inputs from ``IN_*``, outputs from ``OUT_*``. Without numba, or with
``MAVFORM_JIT=0``, :func:`load` returns None and ``fuse`` runs all in Python.
"""

from __future__ import annotations

import math
import os

import numpy as np

# ------------------------------------------------------------------ array slots
(T, TS, TSTATE, R0, R1, R2, MQ0, MQ1, MQ2, MQ3, HQ0, HQ1, HQ2, HQ3,
 P0, P1, P2, V0, V1, V2, Q0, Q1, Q2, Q3, BA0, BA1, BA2, BG0, BG1, BG2,
 PP, PTS, PT, TTS, PY, YTS,
 PQA, PQB, PR, PK0, PK1, PK2, TQA, TQB, TR, TK0, TK1, YQA, YQB, YR, YK0, YK1,
 GATE, GMIN, AGMIN) = (
    0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13,
    14, 15, 16, 17, 18, 19, 20, 21, 22, 23, 24, 25, 26, 27, 28, 29,
    30, 39, 40, 44, 45, 49,
    50, 51, 52, 53, 54, 55, 56, 57, 58, 59, 60, 61, 62, 63, 64, 65,
    66, 67, 68)
#: Outputs: status, then the new state (same layout as the inputs P0..YTS, shifted),
#: then the logged corrections.
CODE = 70
OUT = 72                 # OUT + (P0 - P0) .. OUT + (YTS - P0): p, v, q, ba, bg, P and ts
DP = OUT + 36            # dp, dv, dc, dq (4), cg (3)
NSLOTS = DP + 16

FUSED, GATED = 0.0, 1.0
ATT_OK = 71              # 1.0: the attitude part was fused, 0.0: rejected by its gate


# The helpers below transcribe sitl.estimator (AxisModel.prior/update, _qexp, _qmul,
# _rot_t) for numba, on array slots instead of lists: kept in step with them by
# tests/test_fusion.py, which compares the two fusions float for float.
def _prior3(F, o, tau, qa, qb, out):
    """``AxisModel.prior`` of a 3-state model stored at ``F[o:o+9]``, into ``out``."""
    p00, p01, p02 = F[o], F[o + 1], F[o + 2]
    p10, p11, p12 = F[o + 3], F[o + 4], F[o + 5]
    p20, p21, p22 = F[o + 6], F[o + 7], F[o + 8]
    if not tau > 0.0:
        for k in range(9):
            out[k] = F[o + k]
        return
    t2, t3 = tau * tau, tau * tau * tau
    t4, t5 = t2 * t2, t2 * t3
    q00 = qa * t3 / 3 + qb * t5 / 20
    q01 = qa * t2 / 2 + qb * t4 / 8
    q02 = -qb * t3 / 6
    q11 = qa * tau + qb * t3 / 3
    q12 = -qb * t2 / 2
    q22 = qb * tau
    f02 = -0.5 * tau * tau
    f12 = -tau
    fp00 = 0.0 + p00 + tau * p10 + f02 * p20
    fp01 = 0.0 + p01 + tau * p11 + f02 * p21
    fp02 = 0.0 + p02 + tau * p12 + f02 * p22
    fp10 = 0.0 + 0.0 * p00 + p10 + f12 * p20
    fp11 = 0.0 + 0.0 * p01 + p11 + f12 * p21
    fp12 = 0.0 + 0.0 * p02 + p12 + f12 * p22
    fp20 = 0.0 + 0.0 * p00 + 0.0 * p10 + p20
    fp21 = 0.0 + 0.0 * p01 + 0.0 * p11 + p21
    fp22 = 0.0 + 0.0 * p02 + 0.0 * p12 + p22
    out[0] = (0.0 + fp00 + fp01 * tau + fp02 * f02) + q00
    out[1] = (0.0 + fp00 * 0.0 + fp01 + fp02 * f12) + q01
    out[2] = (0.0 + fp00 * 0.0 + fp01 * 0.0 + fp02) + q02
    out[3] = (0.0 + fp10 + fp11 * tau + fp12 * f02) + q01
    out[4] = (0.0 + fp10 * 0.0 + fp11 + fp12 * f12) + q11
    out[5] = (0.0 + fp10 * 0.0 + fp11 * 0.0 + fp12) + q12
    out[6] = (0.0 + fp20 + fp21 * tau + fp22 * f02) + q02
    out[7] = (0.0 + fp20 * 0.0 + fp21 + fp22 * f12) + q12
    out[8] = (0.0 + fp20 * 0.0 + fp21 * 0.0 + fp22) + q22


def _prior2(F, o, tau, qa, qb, out):
    """``AxisModel.prior`` of a 2-state model stored at ``F[o:o+4]``, into ``out``."""
    p00, p01, p10, p11 = F[o], F[o + 1], F[o + 2], F[o + 3]
    if not tau > 0.0:
        for k in range(4):
            out[k] = F[o + k]
        return
    t2, t3 = tau * tau, tau * tau * tau
    q00 = qa * tau + qb * t3 / 3
    q01 = -qb * t2 / 2
    q11 = qb * tau
    f01 = -tau
    fp00 = 0.0 + p00 + f01 * p10
    fp01 = 0.0 + p01 + f01 * p11
    fp10 = 0.0 + 0.0 * p00 + p10
    fp11 = 0.0 + 0.0 * p01 + p11
    out[0] = (0.0 + fp00 + fp01 * f01) + q00
    out[1] = (0.0 + fp00 * 0.0 + fp01) + q01
    out[2] = (0.0 + fp10 + fp11 * f01) + q01
    out[3] = (0.0 + fp10 * 0.0 + fp11) + q11


def _update3(P, k0, k1, k2, r, F, o):
    """``AxisModel.update`` (Joseph form, constant gain) of ``P`` (9) into ``F[o:o+9]``."""
    a00, a01, a02, a10, a11, a12, a20, a21, a22 = P[0], P[1], P[2], P[3], P[4], P[5], P[6], \
        P[7], P[8]
    s = P[0] + r
    F[o] = a00 - k0 * a00 - k0 * a00 + k0 * k0 * s
    F[o + 1] = a01 - k0 * a01 - k1 * a00 + k0 * k1 * s
    F[o + 2] = a02 - k0 * a02 - k2 * a00 + k0 * k2 * s
    F[o + 3] = a10 - k1 * a00 - k0 * a01 + k1 * k0 * s
    F[o + 4] = a11 - k1 * a01 - k1 * a01 + k1 * k1 * s
    F[o + 5] = a12 - k1 * a02 - k2 * a01 + k1 * k2 * s
    F[o + 6] = a20 - k2 * a00 - k0 * a02 + k2 * k0 * s
    F[o + 7] = a21 - k2 * a01 - k1 * a02 + k2 * k1 * s
    F[o + 8] = a22 - k2 * a02 - k2 * a02 + k2 * k2 * s


def _update2(P, k0, k1, r, F, o):
    a00, a01, a10, a11 = P[0], P[1], P[2], P[3]
    s = P[0] + r
    F[o] = a00 - k0 * a00 - k0 * a00 + k0 * k0 * s
    F[o + 1] = a01 - k0 * a01 - k1 * a00 + k0 * k1 * s
    F[o + 2] = a10 - k1 * a00 - k0 * a01 + k1 * k0 * s
    F[o + 3] = a11 - k1 * a01 - k1 * a01 + k1 * k1 * s


def _stamp(old, ts):
    """``AxisModel`` time stamp after an update at ``ts`` (NaN: none yet)."""
    if math.isnan(old) or ts > old:
        return ts
    return old


def _qexp(rx, ry, rz):
    a = math.sqrt(rx * rx + ry * ry + rz * rz)
    if a < 1e-12:
        return 1.0, 0.5 * rx, 0.5 * ry, 0.5 * rz
    s = math.sin(0.5 * a) / a
    return math.cos(0.5 * a), s * rx, s * ry, s * rz


def _qmul(aw, ax, ay, az, bw, bx, by, bz):
    return (aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw)


def _rot_t(w, x, y, z, vx, vy, vz):
    """``R(q)^T v`` as ``estimator._rot_t`` (``_rot`` of the conjugate)."""
    x, y, z = -x, -y, -z
    return ((1 - 2 * (y * y + z * z)) * vx + 2 * (x * y - w * z) * vy + 2 * (x * z + w * y) * vz,
            2 * (x * y + w * z) * vx + (1 - 2 * (x * x + z * z)) * vy + 2 * (y * z - w * x) * vz,
            2 * (x * z - w * y) * vx + 2 * (y * z + w * x) * vy + (1 - 2 * (x * x + y * y)) * vz)


def core(F):
    """One fusion's arithmetic on the slots of ``F`` (see the module docstring)."""
    ts, t_state = F[TS], F[TSTATE]
    r0, r1, r2 = F[R0], F[R1], F[R2]
    Pp = np.empty(9)
    _prior3(F, PP, ts - F[PTS], F[PQA], F[PQB], Pp)
    gate = F[GATE]
    lim = gate * gate * (Pp[0] + F[PR])
    gm = F[GMIN] * F[GMIN]
    if gm > lim:
        lim = gm
    m = r0 * r0
    if r1 * r1 > m:
        m = r1 * r1
    if r2 * r2 > m:
        m = r2 * r2
    if m > lim:
        F[CODE] = GATED
        return
    # Attitude innovation: the small NED rotation from the estimate to the measurement.
    w, x, y, z = _qmul(F[MQ0], F[MQ1], F[MQ2], F[MQ3], F[HQ0], -F[HQ1], -F[HQ2], -F[HQ3])
    if w < 0.0:
        w, x, y, z = -w, -x, -y, -z
    n = math.sqrt(x * x + y * y + z * z)
    if n < 1e-12:
        e0, e1, e2 = 2.0 * x, 2.0 * y, 2.0 * z
    else:
        k = 2.0 * math.atan2(n, w) / n
        e0, e1, e2 = k * x, k * y, k * z
    Pt = np.empty(4)
    Py = np.empty(4)
    _prior2(F, PT, ts - F[TTS], F[TQA], F[TQB], Pt)
    _prior2(F, PY, ts - F[YTS], F[YQA], F[YQB], Py)
    g2 = gate * gate
    amin2 = F[AGMIN] * F[AGMIN]
    lt = g2 * (Pt[0] + F[TR])
    if amin2 > lt:
        lt = amin2
    ly = g2 * (Py[0] + F[YR])
    if amin2 > ly:
        ly = amin2
    ok = e0 * e0 <= lt and e1 * e1 <= lt and e2 * e2 <= ly
    # Position: corrections at ts, carried to now.
    k0, k1, k2 = F[PK0], F[PK1], F[PK2]
    dp0, dp1, dp2 = k0 * r0, k0 * r1, k0 * r2
    dv0, dv1, dv2 = k1 * r0, k1 * r1, k1 * r2
    dc0, dc1, dc2 = k2 * r0, k2 * r1, k2 * r2
    o = OUT - P0
    _update3(Pp, k0, k1, k2, F[PR], F, o + PP)
    F[o + PTS] = _stamp(F[PTS], ts)
    tau = t_state - ts
    hh = 0.5 * tau * tau
    F[o + P0] = F[P0] + (dp0 + dv0 * tau - dc0 * hh)
    F[o + V0] = F[V0] + (dv0 - dc0 * tau)
    F[o + P1] = F[P1] + (dp1 + dv1 * tau - dc1 * hh)
    F[o + V1] = F[V1] + (dv1 - dc1 * tau)
    F[o + P2] = F[P2] + (dp2 + dv2 * tau - dc2 * hh)
    F[o + V2] = F[V2] + (dv2 - dc2 * tau)
    qw, qx, qy, qz = F[Q0], F[Q1], F[Q2], F[Q3]
    ba0, ba1, ba2 = F[BA0], F[BA1], F[BA2]
    if dc0 != 0.0 or dc1 != 0.0 or dc2 != 0.0:
        db0, db1, db2 = _rot_t(qw, qx, qy, qz, dc0, dc1, dc2)
        ba0 += db0
        ba1 += db1
        ba2 += db2
    F[o + BA0], F[o + BA1], F[o + BA2] = ba0, ba1, ba2
    bg0, bg1, bg2 = F[BG0], F[BG1], F[BG2]
    nw, nx, ny, nz = qw, qx, qy, qz
    for k in range(4):
        F[o + PT + k] = F[PT + k]
        F[o + PY + k] = F[PY + k]
    F[o + TTS] = F[TTS]
    F[o + YTS] = F[YTS]
    F[DP], F[DP + 1], F[DP + 2] = dp0, dp1, dp2
    F[DP + 3], F[DP + 4], F[DP + 5] = dv0, dv1, dv2
    F[DP + 6], F[DP + 7], F[DP + 8] = dc0, dc1, dc2
    if ok:
        kt0, kt1 = F[TK0], F[TK1]
        ky0, ky1 = F[YK0], F[YK1]
        th0, th1, th2 = kt0 * e0, kt0 * e1, ky0 * e2
        cg0, cg1, cg2 = kt1 * e0, kt1 * e1, ky1 * e2
        _update2(Pt, kt0, kt1, F[TR], F, o + PT)
        F[o + TTS] = _stamp(F[TTS], ts)
        _update2(Py, ky0, ky1, F[YR], F, o + PY)
        F[o + YTS] = _stamp(F[YTS], ts)
        F[DP + 9], F[DP + 10], F[DP + 11], F[DP + 12] = _qexp(th0, th1, th2)
        a0, a1, a2, a3 = _qexp(th0 - cg0 * tau, th1 - cg1 * tau, th2 - cg2 * tau)
        m0, m1, m2, m3 = _qmul(a0, a1, a2, a3, qw, qx, qy, qz)
        kn = 1.0 / math.sqrt(m0 * m0 + m1 * m1 + m2 * m2 + m3 * m3)
        nw, nx, ny, nz = m0 * kn, m1 * kn, m2 * kn, m3 * kn
        db0, db1, db2 = _rot_t(qw, qx, qy, qz, cg0, cg1, cg2)
        bg0 += db0
        bg1 += db1
        bg2 += db2
        F[DP + 13], F[DP + 14], F[DP + 15] = cg0, cg1, cg2
    F[o + Q0], F[o + Q1], F[o + Q2], F[o + Q3] = nw, nx, ny, nz
    F[o + BG0], F[o + BG1], F[o + BG2] = bg0, bg1, bg2
    F[ATT_OK] = 1.0 if ok else 0.0
    F[CODE] = FUSED


_CORE = None             # None: not tried; False: off; else the compiled core


def load():
    """The compiled :func:`core` (compiled once, then loaded from numba's cache), or
    None without numba or with ``MAVFORM_JIT=0``."""
    global _CORE, _prior3, _prior2, _update3, _update2, _stamp, _qexp, _qmul, _rot_t
    if _CORE is None:
        _CORE = False
        if os.environ.get("MAVFORM_JIT", "1").strip() != "0":
            try:
                import numba
            except ImportError:
                numba = None
            if numba is not None:
                py = (_prior3, _prior2, _update3, _update2, _stamp, _qexp, _qmul, _rot_t)
                opts = {"cache": True, "error_model": "numpy", "nogil": True}
                try:
                    (_prior3, _prior2, _update3, _update2, _stamp, _qexp, _qmul,
                     _rot_t) = (numba.njit(**opts)(f) for f in py)
                    c = numba.njit(**opts)(core)
                    c(np.zeros(NSLOTS))          # compile (or load from the cache)
                    _CORE = c
                except Exception:  # noqa: BLE001 - any numba failure: fuse in Python
                    (_prior3, _prior2, _update3, _update2, _stamp, _qexp, _qmul,
                     _rot_t) = py
                    _CORE = False
    return _CORE or None
