"""Faster, bit-identical versions of the 1 kHz hot spots of a simulated vehicle.

The plain classes (:class:`sitl.dynamics.Quad`, :class:`mavform.control.LQRController`,
:class:`mavform.control.Mixer`) are written to be read; these subclasses do exactly
the same floating-point operations, in the same order, with the function calls,
tuple packing and attribute look-ups of the inner loop removed:

* :class:`FastQuad` -- the RK4 step with its four derivative evaluations and the
  three motor-force evaluations written out inline, constants cached per airframe;
* :class:`FastLQRController` -- the controller step with the sparse gain product
  unrolled into straight-line code generated once for the gain matrix (exact float
  literals), the mixer's fast path and the saturation check inline.

Because the arithmetic is the same, the results are the same bit for bit (tested
against the plain classes in ``tests/test_parallel.py``), so :func:`speed_up` may
switch a live vehicle over at any moment. It swaps the classes of the vehicle's
own objects (so every reference to them -- MOCAP, ground-station truth -- stays
valid); anything the fast versions do not cover (a desaturating mixer, integral
action, ground contact) runs the plain code.
"""

from __future__ import annotations

import math

from mavform.control import LQRController, Mixer

from .dynamics import Quad

_sqrt = math.sqrt
_cos = math.cos
_sin = math.sin
_atan2 = math.atan2
_PI = math.pi
_TWO_PI = 2.0 * math.pi


class FastQuad(Quad):
    """:class:`Quad` with an inlined RK4 step (same results, ~40 % less time)."""

    def _fast_consts(self):
        p = self.params
        k = getattr(self, "_fk", None)
        if k is None or k[0] is not p or k[1] != self.drag:
            im = 1.0 / p.m
            k = self._fk = (
                p, self.drag, im,
                (p.J3 - p.J2) / p.J1, (p.J1 - p.J3) / p.J2, (p.J2 - p.J1) / p.J3,
                1.0 / p.J1, 1.0 / p.J2, 1.0 / p.J3,
                p.kF * p.l, p.kM, p.kF, p.g, self.drag * im,
            )
        return k

    def step(self, sigma_cmd, dt: float = 0.001) -> None:
        """Advance by ``dt`` (s) with commanded rotor spin rates ``sigma_cmd`` (rad/s, 4)."""
        if self._lag_dt != dt:
            self._lag_dt = dt
            self._lag = math.exp(-dt / self.motor_tau)
            self._lag_half = math.exp(-0.5 * dt / self.motor_tau)
        (_, drag, im, c1, c2, c3, iJ1, iJ2, iJ3, kFl, kM, kF, g, cd) = self._fast_consts()
        lag, lagh = self._lag, self._lag_half
        s0 = self.sigma
        a0, a1, a2, a3 = s0[0], s0[1], s0[2], s0[3]
        b0, b1, b2, b3 = sigma_cmd[0], sigma_cmd[1], sigma_cmd[2], sigma_cmd[3]
        ts0, ts1, ts2, ts3 = self.thrust_scale
        # Motor forces at the start, the half step and the end (Quad.forces, inline).
        r1, r2, r3, r4 = a0 * a0, a1 * a1, a2 * a2, a3 * a3
        f1, f2, f3, f4 = ts0 * r1, ts1 * r2, ts2 * r3, ts3 * r4
        u00, u01, u02, u03 = (kFl * (f4 - f3), kFl * (f1 - f2), kM * (r3 + r4 - r1 - r2),
                              kF * (f1 + f2 + f3 + f4))
        m0 = b0 + (a0 - b0) * lagh
        m1 = b1 + (a1 - b1) * lagh
        m2 = b2 + (a2 - b2) * lagh
        m3 = b3 + (a3 - b3) * lagh
        r1, r2, r3, r4 = m0 * m0, m1 * m1, m2 * m2, m3 * m3
        f1, f2, f3, f4 = ts0 * r1, ts1 * r2, ts2 * r3, ts3 * r4
        uh0, uh1, uh2, uh3 = (kFl * (f4 - f3), kFl * (f1 - f2), kM * (r3 + r4 - r1 - r2),
                              kF * (f1 + f2 + f3 + f4))
        e0 = b0 + (a0 - b0) * lag
        e1 = b1 + (a1 - b1) * lag
        e2 = b2 + (a2 - b2) * lag
        e3 = b3 + (a3 - b3) * lag
        r1, r2, r3, r4 = e0 * e0, e1 * e1, e2 * e2, e3 * e3
        f1, f2, f3, f4 = ts0 * r1, ts1 * r2, ts2 * r3, ts3 * r4
        u10, u11, u12, u13 = (kFl * (f4 - f3), kFl * (f1 - f2), kM * (r3 + r4 - r1 - r2),
                              kF * (f1 + f2 + f3 + f4))
        self.sigma = [e0, e1, e2, e3]

        ef, wi = self.ext_force, self.wind
        fx = (ef[0] + drag * wi[0]) * im
        fy = (ef[1] + drag * wi[1]) * im
        fz = (ef[2] + drag * wi[2]) * im + g
        px, py, pz = self.pos
        q0, q1, q2, q3 = self.q
        vx, vy, vz = self.vel
        wx, wy, wz = self.omega
        h = dt
        h2 = 0.5 * dt
        # Stage 1 (state, u0).
        a = -2.0 * u03 * im
        k1q0 = 0.5 * (-q1 * wx - q2 * wy - q3 * wz)
        k1q1 = 0.5 * (q0 * wx + q2 * wz - q3 * wy)
        k1q2 = 0.5 * (q0 * wy - q1 * wz + q3 * wx)
        k1q3 = 0.5 * (q0 * wz + q1 * wy - q2 * wx)
        k1vx = a * (q1 * q3 + q0 * q2) + fx - cd * vx
        k1vy = a * (q2 * q3 - q0 * q1) + fy - cd * vy
        k1vz = a * (0.5 - q1 * q1 - q2 * q2) + fz - cd * vz
        k1wx = u00 * iJ1 - c1 * wy * wz
        k1wy = u01 * iJ2 - c2 * wz * wx
        k1wz = u02 * iJ3 - c3 * wx * wy
        # Stage 2 (half step, uh).
        Q0, Q1, Q2, Q3 = q0 + h2 * k1q0, q1 + h2 * k1q1, q2 + h2 * k1q2, q3 + h2 * k1q3
        vx2, vy2, vz2 = vx + h2 * k1vx, vy + h2 * k1vy, vz + h2 * k1vz
        Wx, Wy, Wz = wx + h2 * k1wx, wy + h2 * k1wy, wz + h2 * k1wz
        a = -2.0 * uh3 * im
        k2q0 = 0.5 * (-Q1 * Wx - Q2 * Wy - Q3 * Wz)
        k2q1 = 0.5 * (Q0 * Wx + Q2 * Wz - Q3 * Wy)
        k2q2 = 0.5 * (Q0 * Wy - Q1 * Wz + Q3 * Wx)
        k2q3 = 0.5 * (Q0 * Wz + Q1 * Wy - Q2 * Wx)
        k2vx = a * (Q1 * Q3 + Q0 * Q2) + fx - cd * vx2
        k2vy = a * (Q2 * Q3 - Q0 * Q1) + fy - cd * vy2
        k2vz = a * (0.5 - Q1 * Q1 - Q2 * Q2) + fz - cd * vz2
        k2wx = uh0 * iJ1 - c1 * Wy * Wz
        k2wy = uh1 * iJ2 - c2 * Wz * Wx
        k2wz = uh2 * iJ3 - c3 * Wx * Wy
        # Stage 3 (half step, uh).
        Q0, Q1, Q2, Q3 = q0 + h2 * k2q0, q1 + h2 * k2q1, q2 + h2 * k2q2, q3 + h2 * k2q3
        vx3, vy3, vz3 = vx + h2 * k2vx, vy + h2 * k2vy, vz + h2 * k2vz
        Wx, Wy, Wz = wx + h2 * k2wx, wy + h2 * k2wy, wz + h2 * k2wz
        k3q0 = 0.5 * (-Q1 * Wx - Q2 * Wy - Q3 * Wz)
        k3q1 = 0.5 * (Q0 * Wx + Q2 * Wz - Q3 * Wy)
        k3q2 = 0.5 * (Q0 * Wy - Q1 * Wz + Q3 * Wx)
        k3q3 = 0.5 * (Q0 * Wz + Q1 * Wy - Q2 * Wx)
        k3vx = a * (Q1 * Q3 + Q0 * Q2) + fx - cd * vx3
        k3vy = a * (Q2 * Q3 - Q0 * Q1) + fy - cd * vy3
        k3vz = a * (0.5 - Q1 * Q1 - Q2 * Q2) + fz - cd * vz3
        k3wx = uh0 * iJ1 - c1 * Wy * Wz
        k3wy = uh1 * iJ2 - c2 * Wz * Wx
        k3wz = uh2 * iJ3 - c3 * Wx * Wy
        # Stage 4 (full step, u1).
        Q0, Q1, Q2, Q3 = q0 + h * k3q0, q1 + h * k3q1, q2 + h * k3q2, q3 + h * k3q3
        vx4, vy4, vz4 = vx + h * k3vx, vy + h * k3vy, vz + h * k3vz
        Wx, Wy, Wz = wx + h * k3wx, wy + h * k3wy, wz + h * k3wz
        a = -2.0 * u13 * im
        k4q0 = 0.5 * (-Q1 * Wx - Q2 * Wy - Q3 * Wz)
        k4q1 = 0.5 * (Q0 * Wx + Q2 * Wz - Q3 * Wy)
        k4q2 = 0.5 * (Q0 * Wy - Q1 * Wz + Q3 * Wx)
        k4q3 = 0.5 * (Q0 * Wz + Q1 * Wy - Q2 * Wx)
        k4vx = a * (Q1 * Q3 + Q0 * Q2) + fx - cd * vx4
        k4vy = a * (Q2 * Q3 - Q0 * Q1) + fy - cd * vy4
        k4vz = a * (0.5 - Q1 * Q1 - Q2 * Q2) + fz - cd * vz4
        k4wx = u10 * iJ1 - c1 * Wy * Wz
        k4wy = u11 * iJ2 - c2 * Wz * Wx
        k4wz = u12 * iJ3 - c3 * Wx * Wy
        h6 = dt / 6.0
        y3 = q0 + h6 * (k1q0 + 2.0 * (k2q0 + k3q0) + k4q0)
        y4 = q1 + h6 * (k1q1 + 2.0 * (k2q1 + k3q1) + k4q1)
        y5 = q2 + h6 * (k1q2 + 2.0 * (k2q2 + k3q2) + k4q2)
        y6 = q3 + h6 * (k1q3 + 2.0 * (k2q3 + k3q3) + k4q3)
        n = 1.0 / _sqrt(y3 * y3 + y4 * y4 + y5 * y5 + y6 * y6)
        pos = [px + h6 * (vx + 2.0 * (vx2 + vx3) + vx4),
               py + h6 * (vy + 2.0 * (vy2 + vy3) + vy4),
               pz + h6 * (vz + 2.0 * (vz2 + vz3) + vz4)]
        self.pos = pos
        q0, q1, q2, q3 = y3 * n, y4 * n, y5 * n, y6 * n
        self.q = [q0, q1, q2, q3]
        nvx = vx + h6 * (k1vx + 2.0 * (k2vx + k3vx) + k4vx)
        nvy = vy + h6 * (k1vy + 2.0 * (k2vy + k3vy) + k4vy)
        nvz = vz + h6 * (k1vz + 2.0 * (k2vz + k3vz) + k4vz)
        self.vel = [nvx, nvy, nvz]
        self.omega = [wx + h6 * (k1wx + 2.0 * (k2wx + k3wx) + k4wx),
                      wy + h6 * (k1wy + 2.0 * (k2wy + k3wy) + k4wy),
                      wz + h6 * (k1wz + 2.0 * (k2wz + k3wz) + k4wz)]
        if pos[2] >= 0.0:
            self._ground_contact(dt, vx, vy, vz)
        else:
            self.on_ground = False
            ax, ay, az = fx - cd * nvx, fy - cd * nvy, fz - g - cd * nvz
            self.specific_force = [
                (1 - 2 * (q2 * q2 + q3 * q3)) * ax + 2 * (q1 * q2 + q0 * q3) * ay
                + 2 * (q1 * q3 - q0 * q2) * az,
                2 * (q1 * q2 - q0 * q3) * ax + (1 - 2 * (q1 * q1 + q3 * q3)) * ay
                + 2 * (q2 * q3 + q0 * q1) * az,
                2 * (q1 * q3 + q0 * q2) * ax + 2 * (q2 * q3 - q0 * q1) * ay
                + (1 - 2 * (q1 * q1 + q2 * q2)) * az - u13 * im,
            ]


# ------------------------------------------------------------------------- control
def _gain_code(K) -> str:
    """Straight-line source of ``acc_i = sum_j K[i][j] * xc_j`` over the non-zeros,
    in the plain controller's order (``acc = 0.0; acc += k * x``)."""
    lines = []
    for i, row in enumerate(K):
        expr = "0.0"
        for j, k in enumerate(row):
            if k != 0.0:
                expr = f"({expr} + {float(k)!r} * x{j})"
        lines.append(f"    a{i} = {expr}")
    return "\n".join(lines)


_GAIN_CACHE: dict = {}


def _gain_fn(K):
    key = tuple(tuple(float(v) for v in row) for row in K)
    fn = _GAIN_CACHE.get(key)
    if fn is None:
        n = len(key[0])
        args = ", ".join(f"x{j}" for j in range(n))
        src = f"def gains({args}):\n{_gain_code(key)}\n    return a0, a1, a2, a3\n"
        ns: dict = {}
        exec(compile(src, "<mavform-lqr-gains>", "exec"), ns)  # noqa: S102 - generated from K
        fn = _GAIN_CACHE[key] = ns["gains"]
    return fn


class FastLQRController(LQRController):
    """:class:`LQRController` with an unrolled gain product and an inline mixer fast path
    (same results). Integral action and desaturation use the plain code."""

    def _fast_setup(self):
        fs = getattr(self, "_fs", None)
        if fs is None or fs[0] is not self._K or fs[5] is not self.params:
            p = self.params
            fs = self._fs = (self._K, _gain_fn(self._K), p.g, 0.2 * p.g, p.m, p)
        return fs

    def control(self, x, ref):
        if self.has_integral or type(x) is not list or len(x) != 12:
            return LQRController.control(self, x, ref)
        x0, x1, x2, x3, x4, x5, x6, x7, x8, x9, x10, x11 = x
        if not math.isfinite(x0 + x1 + x2 + x3 + x4 + x5 + x6 + x7 + x8 + x9 + x10 + x11):
            return LQRController.control(self, x, ref)
        px, py, pz = ref.pos
        vx, vy, vz = ref.vel
        ax, ay, az = ref.acc
        ryaw, ryr = ref.yaw, ref.yaw_rate
        if not math.isfinite(px + py + pz + vx + vy + vz + ax + ay + az + ryaw + ryr):
            ref.check()
        _, gains, g, gmin, m, _ = self._fast_setup()
        c, s = _cos(x3), _sin(x3)
        ex, ey, ez = x0 - px, x1 - py, x2 - pz
        evx, evy, evz = x6 - vx, x7 - vy, x8 - vz
        hx, hy = c * ex + s * ey, -s * ex + c * ey
        hvx, hvy = c * evx + s * evy, -s * evx + c * evy
        hax, hay = c * ax + s * ay, -s * ax + c * ay
        gz = g - az
        if gz < gmin:
            gz = gmin
        pitch_ff = _atan2(-hax, gz)
        roll_ff = _atan2(hay, _sqrt(hax * hax + gz * gz))
        thrust_ff = m * _sqrt(hax * hax + hay * hay + gz * gz)
        eyaw = (x3 - ryaw + _PI) % _TWO_PI - _PI
        a0, a1, a2, a3 = gains(hx, hy, ez, eyaw, x4 - pitch_ff, x5 - roll_ff, hvx, hvy, evz,
                               x9, x10, x11 - ryr)
        u3 = thrust_ff - a3
        if self.tilt_compensation:
            ct_ = _cos(x4) * _cos(x5)
            if ct_ < 0.5:
                ct_ = 0.5
            u3 /= ct_
        u = [0.0 - a0, 0.0 - a1, 0.0 - a2, u3]
        self.u = u
        return u

    def step(self, estimate, reference):
        u = self.control(estimate, reference)
        mx = self.mixer
        mu = mx.motor_commands(u)
        p = self.params
        lo, hi = p.mu_min, p.mu_max
        m0, m1, m2, m3 = mu
        self.saturated = (mx.saturated or m0 <= lo or m0 >= hi or m1 <= lo or m1 >= hi
                          or m2 <= lo or m2 >= hi or m3 <= lo or m3 >= hi)
        return mu


class FastMixer(Mixer):
    """:class:`Mixer` with the fast path's four motors written out (same results)."""

    def motor_commands(self, u):
        Mi = self._Mi
        t1, t2, t3, T = u[0], u[1], u[2], u[3]
        r0, r1, r2, r3 = Mi
        s0 = r0[0] * t1 + r0[1] * t2 + r0[2] * t3 + r0[3] * T
        s1 = r1[0] * t1 + r1[1] * t2 + r1[2] * t3 + r1[3] * T
        s2 = r2[0] * t1 + r2[1] * t2 + r2[2] * t3 + r2[3] * T
        s3 = r3[0] * t1 + r3[1] * t2 + r3[2] * t3 + r3[3] * T
        slo, shi = self._lo, self._hi
        if not (slo <= min(s0, s1, s2, s3) and max(s0, s1, s2, s3) <= shi):
            return Mixer.motor_commands(self, u)
        self.saturated = False
        p = self.p
        a, beta, lo, hi = p.alpha, p.beta, p.mu_min, p.mu_max
        res = self._res
        if not self.dither:
            return Mixer.motor_commands(self, u)
        # Dithered rounding of the four motors (Mixer.motor_commands, unrolled).
        w0 = ((_sqrt(s0) - beta) / a if s0 > 0.0 else float(lo)) + res[0]
        w1 = ((_sqrt(s1) - beta) / a if s1 > 0.0 else float(lo)) + res[1]
        w2 = ((_sqrt(s2) - beta) / a if s2 > 0.0 else float(lo)) + res[2]
        w3 = ((_sqrt(s3) - beta) / a if s3 > 0.0 else float(lo)) + res[3]
        n0, n1, n2, n3 = round(w0), round(w1), round(w2), round(w3)
        if lo <= n0 <= hi and lo <= n1 <= hi and lo <= n2 <= hi and lo <= n3 <= hi:
            self._res = [w0 - n0, w1 - n1, w2 - n2, w3 - n3]
            return [n0, n1, n2, n3]
        out = []
        for i, want, mu in ((0, w0, n0), (1, w1, n1), (2, w2, n2), (3, w3, n3)):
            if mu < lo:
                mu, res[i] = lo, 0.0
            elif mu > hi:
                mu, res[i] = hi, 0.0
            else:
                res[i] = want - mu
            out.append(mu)
        return out


def speed_up(vehicle) -> None:
    """Switch a :class:`sitl.vehicle.Vehicle` to the fast classes (bit-identical; safe
    at any time, idempotent). Objects of unexpected types are left alone."""
    q = vehicle.quad
    if type(q) is Quad:
        q.__class__ = FastQuad
    for name in ("ctrl_plain", "ctrl_int"):
        c = getattr(vehicle, name, None)
        if type(c) is LQRController:
            c.__class__ = FastLQRController
        if c is not None and type(getattr(c, "mixer", None)) is Mixer:
            c.mixer.__class__ = FastMixer


def speed_up_world(world) -> None:
    """:func:`speed_up` every vehicle of a :class:`sitl.world.World`, and step them
    with :func:`sitl.kernel.advance` (the same results; compiled when numba is there)."""
    for v in world.vehicles:
        speed_up(v)
    world.use_kernel = True
    from .kernel import jit_enabled

    jit_enabled()      # compile or load it now (before a parallel run forks its workers)
