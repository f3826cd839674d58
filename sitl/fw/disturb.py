"""The random disturbances of the step: Dryden turbulence and rotor speed noise.

**Turbulence** (MIL-F-8785C's Dryden model, as in MIL-HDBK-1797): three shaping
filters driven by white noise give the gust velocity along the mean wind
(``u``), across it (``v``) and vertical (``w``), with one-sided power spectra

    Phi_u(w) = sigma_u^2 (2 L_u / (pi V)) / (1 + (L_u w / V)^2)
    Phi_v(w) = sigma_v^2 (L_v / (pi V)) (1 + 3 (L_v w / V)^2) / (1 + (L_v w / V)^2)^2

(``w`` like ``v``), ``V`` the speed at which the air moves past the vehicle (Taylor's
frozen turbulence). Each filter is a 2-state linear system discretised exactly
(:func:`sitl.disturbances.dryden_filter`: the transition matrix and the Cholesky
factor of the discrete noise covariance), so its variance is ``sigma^2`` at any step.
The gust, rotated from the mean wind's heading into NED, is ``AIRFRAME.turb``;
:mod:`sitl.fw.physics` adds it to the steady ``wind`` in the drag models.

**Rotor speed noise**: white noise on each motor's commanded speed (rad/s), which
the motor's lag filters, as ESC jitter and blade imperfections do.

Random numbers come from the vehicle's row of normals (``noise``, index ``IMU.ni``),
as the sensors' do (:mod:`sitl.fw.sense`).
"""

from __future__ import annotations

import numpy as np

JIT = ("_dryden", "turbulence", "motor_noise")

#: Normals one tick of these stages draws at most (turbulence 6, motors 4).
DRAWS = 10

TURB = np.dtype([
    ("on", "i8"), ("x", "f8", (3, 2)), ("phi", "f8", (3, 2, 2)), ("chol", "f8", (3, 2, 2)),
    ("h", "f8", (3, 2)), ("cos", "f8"), ("sin", "f8"), ("motor_noise", "f8"),
], align=True)


def _dryden(t, k, n0, n1):
    """Filter ``k``'s state one step on, driven by the normals ``n0 n1``; its output."""
    x0, x1 = t.x[k, 0], t.x[k, 1]
    y0 = t.phi[k, 0, 0] * x0 + t.phi[k, 0, 1] * x1 + t.chol[k, 0, 0] * n0
    y1 = t.phi[k, 1, 0] * x0 + t.phi[k, 1, 1] * x1 + t.chol[k, 1, 0] * n0 + t.chol[k, 1, 1] * n1
    t.x[k, 0], t.x[k, 1] = y0, y1
    return t.h[k, 0] * y0 + t.h[k, 1] * y1


def turbulence(T, A, I, NZ, i):
    """One step of the three Dryden filters into ``A[i].turb`` (NED, m/s)."""
    t = T[i]
    if not t.on:
        return
    n = NZ[i]
    j = I[i].ni
    gu = _dryden(t, 0, n[j], n[j + 1])
    gv = _dryden(t, 1, n[j + 2], n[j + 3])
    gw = _dryden(t, 2, n[j + 4], n[j + 5])
    I[i].ni = j + 6
    a = A[i]
    a.turb[0] = t.cos * gu - t.sin * gv
    a.turb[1] = t.sin * gu + t.cos * gv
    a.turb[2] = gw


def motor_noise(T, A, I, NZ, i, armed):
    """Each rotor's speed noise for this tick into ``A[i].sig_noise`` (0 when disarmed;
    without noise left at the 0 that :meth:`sitl.disturbances.Effects.apply` writes)."""
    a = A[i]
    s = T[i].motor_noise
    if s <= 0.0:
        return
    if not armed:
        for r in range(4):
            a.sig_noise[r] = 0.0
        return
    n = NZ[i]
    j = I[i].ni
    for r in range(4):
        a.sig_noise[r] = s * n[j + r]
    I[i].ni = j + 4
