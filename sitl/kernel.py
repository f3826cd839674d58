"""A numba-compiled 1 kHz vehicle tick: :func:`advance` = ``k`` x :meth:`Vehicle.step`.

Contract
--------
``advance(vehicle, k)`` leaves ``vehicle`` (a :class:`sitl.vehicle.Vehicle`) in exactly
the state ``for _ in range(k): vehicle.step()`` would -- bit for bit, on every piece of
state ``step()`` reads or writes: the vehicle's ``t``, ``_tick``, ``mu``, ``ref``,
``last_gyro``/``last_accel``, ``control_mode``, ``armed``; the airframe
(:class:`sitl.dynamics.Quad`: pos, q, vel, omega, sigma, specific_force, on_ground,
impact_speed); the IMU (biases, noise-block index, ``gyro``/``accel``, ``count``; the
same random numbers in the same order); the estimator's ``_p _v _q _w _t _dt`` and its
delay ring buffer ``_buf/_bi/_bn``; the reference shaper's state and reference; the
LQR controller's ``u``, ``integ``, ``_e_prev``, ``saturated`` and its mixer's dither
residuals and ``saturated`` flag.

The kernel is a scalar transcription of ``Vehicle.step`` (``Imu.sample`` ->
``Estimator.predict`` -> ``_control`` = ``ReferenceShaper.step`` + ``LQRController.step``
with ``Mixer.motor_commands`` -> ``Quad.step``) that performs the same floating-point
operations in the same order as the Python code (no fastmath, no reassociation;
``round`` is banker's rounding in both, Python's float ``%`` semantics, the same libm
for ``cos/sin/atan2/asin/tan``, and CPython 3.11's own ``math.hypot`` algorithm, which
is *not* libm's ``hypot``, re-implemented step for step).

What the kernel does
--------------------
* armed position control through the shaper in every navigation state ``_control``
  routes to ``shaper.step`` + ``ctrl.step`` (OFFBOARD position/velocity setpoints,
  POSCTL, LOITER, TAKEOFF, RTL), plain or with integral action, dithered or not,
  saturating or not (the mixer's desaturation included);
* armed on the ground and not asked to climb (reference held at the estimate, motors
  idle);
* disarmed (idle motors) and crashed vehicles: IMU, estimator and physics only,
  ground contact included;
* ``ext_force``, ``wind``, ``drag``, ``thrust_scale``, IMU bias random walk;
* the subclasses of :mod:`sitl.fast` (same arithmetic).

Commander ticks (``_tick % COMMANDER_EVERY == 0`` after the increment) end with the
commander, as ``Vehicle.step`` does: the kernel runs the tick (``Vehicle._step_sense``
and ``_step_act``), stops there and writes the state back, and Python runs
``_commander()`` and ``_battery()``; the next call starts from the state the commander
left. So a call never spans a mode change, and a commander tick costs no extra call.

What falls back to ``vehicle.step()`` (for that one tick)
---------------------------------------------------------
* a tick on which an on-board ``sensor`` (internal vision) captures or releases a
  measurement (the other ticks of such a vehicle run in the kernel);
* a tick whose IMU random walk's draw refills the noise block (the refill draws from
  the shared Generator, so it must happen exactly there, in Python). When the tick's
  first draw refills, the refill is made just before the tick (nothing draws from the
  Generator in between) and the tick runs in the kernel;
* OFFBOARD ticks with live actuator or rate setpoints, LAND and DESCEND;
* the first tick of a vehicle (estimator without a time, motor lag not cached);
* anything that would raise or is unusual: non-finite estimate/reference/commands,
  divisions by zero the Python code would trip on, unknown classes (or instance
  overrides of ``step``/``_control``), malformed state (wrong lengths/types).

A tick the kernel cannot finish is rolled back (the kernel commits a tick only at its
end) and stepped in Python, so the result never depends on where the kernel stopped.

numba is optional: it is imported on the first :func:`advance` call; without it, or
with the environment variable ``MAVFORM_JIT=0`` (read at that first call), ``advance``
simply calls ``vehicle.step()`` ``k`` times. :func:`jit_enabled` tells which.
"""

# The explicit comparisons below stand for Python's min()/max() on purpose: they keep the
# argument order (first of equal values wins; NaN and signed-zero behaviour) of the code
# they transcribe, which numba's min/max do not promise.
# ruff: noqa: PLR1730, FURB136

from __future__ import annotations

import math
import operator
import os
import struct
import weakref
from array import array

import numpy as np

from mavform.control import LQRController, Mixer, Reference
from mavform.shaping import ReferenceShaper

from .dynamics import Quad
from .estimator import Estimator
from .fast import FastLQRController, FastMixer, FastQuad
from .params import DEFINITIONS, REAL32, ParamStore
from .sensors import T_EPS, Imu, MocapSystem, PositionSensor, _Block
from .vehicle import COMMANDER_EVERY, Vehicle

__all__ = ["advance", "jit_enabled", "reset_stats", "stats"]

PI = math.pi
TWO_PI = 2.0 * math.pi
G_SHAPER = 9.81          # mavform.shaping.G
T27 = 134217729.0        # 2**27 + 1 (Veltkamp split), CPython's vector_norm

# ----------------------------------------------------------------------------- layout
# One buffer of 8-byte slots, viewed as float64 and int64. Regions: warm inputs (read
# only by the kernel), hot state (in and out), outputs, scratch, estimator-buffer rows.
(DT, EF0, EF1, EF2, WI0, WI1, WI2, DRAG, TS0, TS1, TS2, TS3, LAG, LAGH,
 GN, AN, WG, WA,
 EBG0, EBG1, EBG2, EBA0, EBA1, EBA2, EG,
 L_VXY, L_VUP, L_VDN, L_AXY, L_AUP, L_ADN, L_TILT, L_YR, L_GAIN, L_PERIOD,
 SP_T, SP_P0, SP_P1, SP_P2, SP_V0, SP_V1, SP_V2, SP_A0, SP_A1, SP_A2, SP_YAW, SP_YR,
 C_DT, C_THR, C_LIM, M_LO, M_HI,
 O_TACT, O_EXT, O_TRATES, O_TPOS, O_LOSS,
 S_THR, S_REL, S_TLAST) = range(60)
_N_WF = 60
(NRUN, NBUF, NOISE_LEN, HAS_SP_P, HAS_SP_YAW, HAS_INT, GATE, TILT, DITHER,
 IS_OFFB, HAS_ACT, HAS_RATES, HAS_SENS, ARMED, LANDED, CRASHED) = range(60, 76)
_N_WI = 16
_HOT = 76
(T, PX, PY, PZ, Q0, Q1, Q2, Q3, VX, VY, VZ, WX, WY, WZ, SG0, SG1, SG2, SG3, SF0, SF1, SF2,
 IMPACT,
 BG0, BG1, BG2, BA0, BA1, BA2,
 EP0, EP1, EP2, EV0, EV1, EV2, EQ0, EQ1, EQ2, EQ3, ET,
 SH_TL, SH_P0, SH_P1, SH_P2, SH_V0, SH_V1, SH_V2, SH_A0, SH_A1, SH_A2, SH_YAW, SH_YR,
 RF_A0, RF_A1, RF_A2, RF_YAW, RF_YR,
 IN0, IN1, IN2, EPR0, EPR1, EPR2, RES0, RES1, RES2, RES3, EW0, EW1, EW2) = range(76, 145)
_N_HF = 69
(TICK, NOISE_I, IMU_N, BI, BN, ON_GROUND, SH_HAS_TL, EPR_OK, C_SAT, ACT_FIRST) = range(145, 155)
_N_HI = 10
(GY0, GY1, GY2, AC0, AC1, AC2, EDT,
 RF_P0, RF_P1, RF_P2, RF_V0, RF_V1, RF_V2, U0, U1, U2, U3) = range(155, 172)
_N_OF = 17
(MU0, MU1, MU2, MU3, ARMED_OUT, MODE, M_SAT, F_POS, F_SHAPER, F_LAW, F_CTRL, F_INTEG, F_MIX,
 F_RESET, NDONE, REASON, NSENSE) = range(172, 189)
_N_OI = 17
XC = 189                 # scratch: the controller's error vector (15)
# scratch: the results of one tick's sensing part (_sense), made live by _commit_sense
(SC_T, SC_BG0, SC_BG1, SC_BG2, SC_BA0, SC_BA1, SC_BA2, SC_GY0, SC_GY1, SC_GY2,
 SC_AC0, SC_AC1, SC_AC2, SC_EP0, SC_EP1, SC_EP2, SC_EV0, SC_EV1, SC_EV2,
 SC_EQ0, SC_EQ1, SC_EQ2, SC_EQ3, SC_EW0, SC_EW1, SC_EW2, SC_EDT,
 SC_TICK, SC_NI, SC_BI, SC_BN) = range(204, 235)
MAX_RUN = COMMANDER_EVERY
_NSLOTS = 235

# Cold constants (per airframe / controller / mixer), a separate float64 array.
(QIM, QC1, QC2, QC3, QIJ1, QIJ2, QIJ3, QKFL, QKM, QKF, QG,
 VA, VB, CM, CG, CMUMIN, CMUMAX, CHOVER, MA, MBETA, MLO, MHI) = range(22)
MI = 22                  # mixer inverse, 4x4 row-major
KOFF = 38                # gain matrix, 4x15 row-major (zeros beyond 12 columns)
_NCOLD = KOFF + 60

# Why a run stopped (REASON).
R_DONE, R_SENSED, R_SENSOR, R_REFILL, R_PREDICT, R_CTRL, R_OFFB, R_NUMERIC, R_STATIC = range(9)

# Native formats (8-byte items only, so no padding): the fastest struct conversions; the
# buffer is read in place by the kernel on the same machine.
_IN = struct.Struct(f"@{_N_WF}d{_N_WI}q{_N_HF}d{_N_HI}q")
_OUT = struct.Struct(f"@{_N_HF}d{_N_HI}q{_N_OF}d{_N_OI}q")
_OUT_OFF = 8 * _HOT
assert _IN.size == 8 * (_HOT + _N_HF + _N_HI) and _OUT_OFF + _OUT.size == 8 * XC


# ----------------------------------------------------------------- scalar helpers
def _hypot(x: float, y: float) -> float:
    """CPython 3.11 ``math.hypot(x, y)`` (``vector_norm`` in Modules/mathmodule.c)."""
    ax = abs(x)
    ay = abs(y)
    mx = 0.0
    if ax > mx:
        mx = ax
    if ay > mx:
        mx = ay
    if math.isinf(mx):
        return mx
    if math.isnan(ax) or math.isnan(ay):
        return math.nan
    if mx == 0.0:
        return mx
    max_e = math.frexp(mx)[1]
    csum = 1.0
    frac1 = 0.0
    frac2 = 0.0
    frac3 = 0.0
    if max_e >= -1023:
        scale = math.ldexp(1.0, -max_e)
        # element 0
        v = ax * scale
        t = v * T27
        hi = t - (t - v)
        lo = v - hi
        v = hi * hi
        old = csum
        csum += v
        frac1 += (old - csum) + v
        v = 2.0 * hi * lo
        old = csum
        csum += v
        frac2 += (old - csum) + v
        frac3 += lo * lo
        # element 1
        v = ay * scale
        t = v * T27
        hi = t - (t - v)
        lo = v - hi
        v = hi * hi
        old = csum
        csum += v
        frac1 += (old - csum) + v
        v = 2.0 * hi * lo
        old = csum
        csum += v
        frac2 += (old - csum) + v
        frac3 += lo * lo
        h = math.sqrt(csum - 1.0 + (frac1 + frac2 + frac3))
        v = h
        t = v * T27
        hi = t - (t - v)
        lo = v - hi
        v = -hi * hi
        old = csum
        csum += v
        frac1 += (old - csum) + v
        v = -2.0 * hi * lo
        old = csum
        csum += v
        frac2 += (old - csum) + v
        v = -lo * lo
        old = csum
        csum += v
        frac3 += (old - csum) + v
        v = csum - 1.0 + (frac1 + frac2 + frac3)
        return (h + v / (2.0 * h)) / scale
    # Subnormal maximum: divide by it instead of scaling.
    v = ax / mx
    v = v * v
    old = csum
    csum += v
    frac1 += (old - csum) + v
    v = ay / mx
    v = v * v
    old = csum
    csum += v
    frac1 += (old - csum) + v
    return mx * math.sqrt(csum - 1.0 + frac1)


def _approach(e: float, vmax: float, amax: float, k: float) -> float:
    """mavform.shaping._approach: min(k e, sqrt(2 a e), vmax) with Python's min order."""
    ae = abs(e)
    v = k * ae
    b = math.sqrt(2.0 * amax * ae)
    if b < v:
        v = b
    if vmax < v:
        v = vmax
    return v if e >= 0.0 else -v


def _motor(s, res, dither, ma, mbeta, mlo, mhi):
    """One motor of Mixer.motor_commands: (mu, residual, ok)."""
    if s > 0.0:
        want = (math.sqrt(s) - mbeta) / ma
    else:
        want = float(mlo)
    if dither:
        want += res
    if not math.isfinite(want):
        return 0, res, False          # Python's round() raises here
    if want >= 1e15:
        return mhi, 0.0, True         # round(want) > mu_max (checked < 1e15)
    if want <= -1e15:
        return mlo, 0.0, True
    mu = round(want)
    if mu < mlo:
        return mlo, 0.0, True
    if mu > mhi:
        return mhi, 0.0, True
    if dither:
        return mu, want - mu, True
    return mu, res, True


# ------------------------------------------------------------------------ one tick
def _sense(B, I, NZ):
    """The part of ``Vehicle.step`` before the commander (``_step_sense``: clock,
    ``Imu.sample``, ``Estimator.predict``, the sensor, the tick count), its results
    in the scratch slots ``SC_*`` (nothing live is changed)."""
    dt = B[DT]
    t = B[T] + dt
    if not math.isfinite(t):
        return R_NUMERIC
    tick = I[TICK] + 1
    if I[HAS_SENS] != 0 and (t < B[S_TLAST] or t >= B[S_THR] or not (B[S_REL] > t + T_EPS)):
        return R_SENSOR

    # ---------------------------------------------------------------- Imu.sample
    ni = I[NOISE_I]
    nlen = I[NOISE_LEN]
    wg = B[WG]
    wa = B[WA]
    walk = wg > 0.0 or wa > 0.0
    if ni + 6 > nlen or (walk and ni + 12 > nlen):
        return R_REFILL
    bg0 = B[BG0]
    bg1 = B[BG1]
    bg2 = B[BG2]
    ba0 = B[BA0]
    ba1 = B[BA1]
    ba2 = B[BA2]
    sg = B[GN]
    sa = B[AN]
    gx = B[WX] + bg0 + sg * NZ[ni]
    gy = B[WY] + bg1 + sg * NZ[ni + 1]
    gz = B[WZ] + bg2 + sg * NZ[ni + 2]
    fx = B[SF0] + ba0 + sa * NZ[ni + 3]
    fy = B[SF1] + ba1 + sa * NZ[ni + 4]
    fz = B[SF2] + ba2 + sa * NZ[ni + 5]
    ni += 6
    if walk:
        bg0 += wg * NZ[ni]
        bg1 += wg * NZ[ni + 1]
        bg2 += wg * NZ[ni + 2]
        ba0 += wa * NZ[ni + 3]
        ba1 += wa * NZ[ni + 4]
        ba2 += wa * NZ[ni + 5]
        ni += 6

    # ----------------------------------------------------------- Estimator.predict
    if not math.isfinite(t + gx + gy + gz + fx + fy + fz):
        return R_PREDICT
    ewx = gx - B[EBG0]
    ewy = gy - B[EBG1]
    ewz = gz - B[EBG2]
    edt = t - B[ET]
    if not (edt > 0.0):
        return R_PREDICT
    q0 = B[EQ0]
    q1 = B[EQ1]
    q2 = B[EQ2]
    q3 = B[EQ3]
    h = 0.5 * edt
    a0 = q0 - h * (q1 * ewx + q2 * ewy + q3 * ewz)
    a1 = q1 + h * (q0 * ewx + q2 * ewz - q3 * ewy)
    a2 = q2 + h * (q0 * ewy - q1 * ewz + q3 * ewx)
    a3 = q3 + h * (q0 * ewz + q1 * ewy - q2 * ewx)
    nn = a0 * a0 + a1 * a1 + a2 * a2 + a3 * a3
    if nn == 0.0:
        return R_NUMERIC
    kq = 1.0 / math.sqrt(nn)
    q0 = a0 * kq
    q1 = a1 * kq
    q2 = a2 * kq
    q3 = a3 * kq
    mfx = fx - B[EBA0]
    mfy = fy - B[EBA1]
    mfz = fz - B[EBA2]
    q22 = q2 * q2
    q33 = q3 * q3
    q11 = q1 * q1
    q12 = q1 * q2
    q03 = q0 * q3
    q13 = q1 * q3
    q02 = q0 * q2
    q23 = q2 * q3
    q01 = q0 * q1
    eax = (1.0 - 2.0 * (q22 + q33)) * mfx + 2.0 * (q12 - q03) * mfy + 2.0 * (q13 + q02) * mfz
    eay = 2.0 * (q12 + q03) * mfx + (1.0 - 2.0 * (q11 + q33)) * mfy + 2.0 * (q23 - q01) * mfz
    eaz = (2.0 * (q13 - q02) * mfx + 2.0 * (q23 + q01) * mfy
           + (1.0 - 2.0 * (q11 + q22)) * mfz + B[EG])
    ev0 = B[EV0]
    ev1 = B[EV1]
    ev2 = B[EV2]
    hdt = h * edt
    ep0 = B[EP0] + (ev0 * edt + eax * hdt)
    ep1 = B[EP1] + (ev1 * edt + eay * hdt)
    ep2 = B[EP2] + (ev2 * edt + eaz * hdt)
    ev0 = ev0 + eax * edt
    ev1 = ev1 + eay * edt
    ev2 = ev2 + eaz * edt
    nbuf = I[NBUF]
    bi = I[BI] + 1
    if bi == nbuf:
        bi = 0
    bn = I[BN]
    if bn < nbuf:
        bn += 1

    # ------------------------------------------------- results (scratch, not live)
    B[SC_T] = t
    I[SC_TICK] = tick
    I[SC_NI] = ni
    B[SC_BG0] = bg0
    B[SC_BG1] = bg1
    B[SC_BG2] = bg2
    B[SC_BA0] = ba0
    B[SC_BA1] = ba1
    B[SC_BA2] = ba2
    B[SC_GY0] = gx
    B[SC_GY1] = gy
    B[SC_GY2] = gz
    B[SC_AC0] = fx
    B[SC_AC1] = fy
    B[SC_AC2] = fz
    B[SC_EP0] = ep0
    B[SC_EP1] = ep1
    B[SC_EP2] = ep2
    B[SC_EV0] = ev0
    B[SC_EV1] = ev1
    B[SC_EV2] = ev2
    B[SC_EQ0] = q0
    B[SC_EQ1] = q1
    B[SC_EQ2] = q2
    B[SC_EQ3] = q3
    B[SC_EW0] = ewx
    B[SC_EW1] = ewy
    B[SC_EW2] = ewz
    B[SC_EDT] = edt
    I[SC_BI] = bi
    I[SC_BN] = bn
    return R_DONE


def _commit_sense(B, I, E):
    """Make the scratch results of :func:`_sense` live (one estimator row more, written
    into the estimator's own ring buffer ``E``)."""
    t = B[SC_T]
    tick = I[SC_TICK]
    ni = I[SC_NI]
    bg0 = B[SC_BG0]
    bg1 = B[SC_BG1]
    bg2 = B[SC_BG2]
    ba0 = B[SC_BA0]
    ba1 = B[SC_BA1]
    ba2 = B[SC_BA2]
    gx = B[SC_GY0]
    gy = B[SC_GY1]
    gz = B[SC_GY2]
    fx = B[SC_AC0]
    fy = B[SC_AC1]
    fz = B[SC_AC2]
    ep0 = B[SC_EP0]
    ep1 = B[SC_EP1]
    ep2 = B[SC_EP2]
    ev0 = B[SC_EV0]
    ev1 = B[SC_EV1]
    ev2 = B[SC_EV2]
    q0 = B[SC_EQ0]
    q1 = B[SC_EQ1]
    q2 = B[SC_EQ2]
    q3 = B[SC_EQ3]
    ewx = B[SC_EW0]
    ewy = B[SC_EW1]
    ewz = B[SC_EW2]
    edt = B[SC_EDT]
    bi = I[SC_BI]
    bn = I[SC_BN]
    j = I[NSENSE]
    B[T] = t
    I[TICK] = tick
    I[NOISE_I] = ni
    I[IMU_N] = I[IMU_N] + 1
    B[BG0] = bg0
    B[BG1] = bg1
    B[BG2] = bg2
    B[BA0] = ba0
    B[BA1] = ba1
    B[BA2] = ba2
    B[GY0] = gx
    B[GY1] = gy
    B[GY2] = gz
    B[AC0] = fx
    B[AC1] = fy
    B[AC2] = fz
    B[EP0] = ep0
    B[EP1] = ep1
    B[EP2] = ep2
    B[EV0] = ev0
    B[EV1] = ev1
    B[EV2] = ev2
    B[EQ0] = q0
    B[EQ1] = q1
    B[EQ2] = q2
    B[EQ3] = q3
    B[EW0] = ewx
    B[EW1] = ewy
    B[EW2] = ewz
    B[ET] = t
    B[EDT] = edt
    r0 = 8 * I[BI]
    E[r0] = t
    E[r0 + 1] = ep0
    E[r0 + 2] = ep1
    E[r0 + 3] = ep2
    E[r0 + 4] = q0
    E[r0 + 5] = q1
    E[r0 + 6] = q2
    E[r0 + 7] = q3
    I[BI] = bi
    I[BN] = bn
    I[NSENSE] = j + 1


def _act(B, I, C):
    """The part of ``Vehicle.step`` after the commander (``_step_act``: ``_control``,
    the motors, ``Quad.step``) on the clock and estimate in the scratch slots; commits
    the airframe, controller and shaper state only when it returns ``R_DONE``."""
    dt = B[DT]
    t = B[SC_T]
    ep0 = B[SC_EP0]
    ep1 = B[SC_EP1]
    ep2 = B[SC_EP2]
    ev0 = B[SC_EV0]
    ev1 = B[SC_EV1]
    ev2 = B[SC_EV2]
    q0 = B[SC_EQ0]
    q1 = B[SC_EQ1]
    q2 = B[SC_EQ2]
    q3 = B[SC_EQ3]
    ewx = B[SC_EW0]
    ewy = B[SC_EW1]
    ewz = B[SC_EW2]
    # state12()
    yaw = math.atan2(2.0 * (q0 * q3 + q1 * q2), 1.0 - 2.0 * (q2 * q2 + q3 * q3))
    sp = 2.0 * (q0 * q2 - q1 * q3)
    pitch = math.asin(1.0 if sp > 1.0 else -1.0 if sp < -1.0 else sp)
    roll = math.atan2(2.0 * (q0 * q1 + q2 * q3), 1.0 - 2.0 * (q1 * q1 + q2 * q2))

    # -------------------------------------------------------------------- _control
    armed = I[ARMED_OUT]
    mode = I[MODE]
    m0 = 0
    m1 = 0
    m2 = 0
    m3 = 0
    f_pos = 0
    f_shaper = 0
    f_law = 0
    f_ctrl = 0
    f_integ = 0
    f_mix = 0
    f_reset = 0
    sh_has = I[SH_HAS_TL]
    sh_tl = B[SH_TL]
    shp0 = B[SH_P0]
    shp1 = B[SH_P1]
    shp2 = B[SH_P2]
    shv0 = B[SH_V0]
    shv1 = B[SH_V1]
    shv2 = B[SH_V2]
    sha0 = B[SH_A0]
    sha1 = B[SH_A1]
    sha2 = B[SH_A2]
    shyaw = B[SH_YAW]
    shyr = B[SH_YR]
    rfp0 = B[RF_P0]
    rfp1 = B[RF_P1]
    rfp2 = B[RF_P2]
    rfv0 = B[RF_V0]
    rfv1 = B[RF_V1]
    rfv2 = B[RF_V2]
    rfa0 = B[RF_A0]
    rfa1 = B[RF_A1]
    rfa2 = B[RF_A2]
    rfyaw = B[RF_YAW]
    rfyr = B[RF_YR]
    u0 = B[U0]
    u1 = B[U1]
    u2 = B[U2]
    u3 = B[U3]
    in0 = B[IN0]
    in1 = B[IN1]
    in2 = B[IN2]
    epr_ok = I[EPR_OK]
    epr0 = B[EPR0]
    epr1 = B[EPR1]
    epr2 = B[EPR2]
    csat = I[C_SAT]
    res0 = B[RES0]
    res1 = B[RES1]
    res2 = B[RES2]
    res3 = B[RES3]
    msat = I[M_SAT]
    if I[CRASHED] != 0:
        armed = 0
    elif armed == 0:
        mode = 0
    else:
        if I[IS_OFFB] != 0:
            if I[HAS_ACT] != 0 and t - B[O_TACT] <= B[O_EXT]:
                return R_OFFB
            if I[HAS_RATES] != 0 and B[O_TRATES] >= B[O_TPOS] and t - B[O_TRATES] <= B[O_LOSS]:
                return R_OFFB
        mode = 1
        f_pos = 1
        vdn = B[L_VDN]
        if I[HAS_SP_P] != 0:
            climb = B[SP_P2] < ep2 - 0.05
        else:
            climb = B[SP_V2] < -0.05
        if I[LANDED] != 0 and not climb:
            # shaper.move_to(x[0:3], yaw=x[3]); ctrl.reset(); motors idle.
            sh_has = 0
            sh_tl = 0.0
            shp0 = ep0
            shp1 = ep1
            shp2 = ep2
            shv0 = 0.0
            shv1 = 0.0
            shv2 = 0.0
            sha0 = 0.0
            sha1 = 0.0
            sha2 = 0.0
            shyaw = yaw
            shyr = 0.0
            f_law = 1
            in0 = 0.0
            in1 = 0.0
            in2 = 0.0
            epr_ok = 0
            epr0 = 0.0
            epr1 = 0.0
            epr2 = 0.0
            res0 = 0.0
            res1 = 0.0
            res2 = 0.0
            res3 = 0.0
            u0 = 0.0
            u1 = 0.0
            u2 = 0.0
            u3 = C[CHOVER]
            csat = 0
            f_reset = 1
        else:
            # ---------------------------------------------- ReferenceShaper.step
            f_shaper = 1
            if sh_has != 0 and t - sh_tl < B[L_PERIOD] - 1e-9:
                he = t - sh_tl
                hh = 0.5 * he * he
                rfp0 = shp0 + shv0 * he + sha0 * hh
                rfp1 = shp1 + shv1 * he + sha1 * hh
                rfp2 = shp2 + shv2 * he + sha2 * hh
                rfv0 = shv0 + sha0 * he
                rfv1 = shv1 + sha1 * he
                rfv2 = shv2 + sha2 * he
            else:
                f_law = 1
                sdt = dt
                if sh_has != 0:
                    sdt = t - sh_tl
                sh_tl = t
                sh_has = 1
                vxy = B[L_VXY]
                vup = B[L_VUP]
                axy = B[L_AXY]
                aup = B[L_AUP]
                adn = B[L_ADN]
                gain = B[L_GAIN]
                hs = t - sdt - B[SP_T]
                if hs < 0.0:
                    hs = 0.0
                elif hs > 0.5:
                    hs = 0.5
                sv0 = B[SP_V0]
                sv1 = B[SP_V1]
                sv2 = B[SP_V2]
                sa0 = B[SP_A0]
                sa1 = B[SP_A1]
                sa2 = B[SP_A2]
                w0 = sv0 + sa0 * hs
                w1 = sv1 + sa1 * hs
                w2 = sv2 + sa2 * hs
                if I[HAS_SP_P] != 0:
                    tp0 = B[SP_P0] + sv0 * hs + 0.5 * sa0 * hs * hs
                    tp1 = B[SP_P1] + sv1 * hs + 0.5 * sa1 * hs * hs
                    tp2 = B[SP_P2] + sv2 * hs + 0.5 * sa2 * hs * hs
                    ex = tp0 - shp0
                    ey = tp1 - shp1
                    ez = tp2 - shp2
                    exy = _hypot(ex, ey)
                    if exy > 1e-9:
                        s = _approach(exy, vxy, axy * 0.7, gain) / exy
                        cx = ex * s
                        cy = ey * s
                    else:
                        cx = 0.0
                        cy = 0.0
                    if ez > 0.0:
                        cz = _approach(ez, vdn, adn * 0.7, gain)
                    else:
                        cz = _approach(ez, vup, aup * 0.7, gain)
                    w0 = w0 + cx
                    w1 = w1 + cy
                    w2 = w2 + cz
                wxy = _hypot(w0, w1)
                if wxy > vxy:
                    if wxy == 0.0:
                        return R_NUMERIC
                    k = vxy / wxy
                    w0 *= k
                    w1 *= k
                if w2 > vdn:
                    w2 = vdn
                elif w2 < -vup:
                    w2 = -vup
                acc0 = sa0 + 8.0 * (w0 - shv0)
                acc1 = sa1 + 8.0 * (w1 - shv1)
                acc2 = sa2 + 8.0 * (w2 - shv2)
                amax_xy = axy
                tt = G_SHAPER * math.tan(B[L_TILT])
                if tt < amax_xy:
                    amax_xy = tt
                axy_ = _hypot(acc0, acc1)
                if axy_ > amax_xy:
                    if axy_ == 0.0:
                        return R_NUMERIC
                    k = amax_xy / axy_
                    acc0 *= k
                    acc1 *= k
                if acc2 > adn:
                    acc2 = adn
                elif acc2 < -aup:
                    acc2 = -aup
                shp0 += shv0 * sdt + 0.5 * acc0 * sdt * sdt
                shp1 += shv1 * sdt + 0.5 * acc1 * sdt * sdt
                shp2 += shv2 * sdt + 0.5 * acc2 * sdt * sdt
                shv0 += acc0 * sdt
                shv1 += acc1 * sdt
                shv2 += acc2 * sdt
                sha0 = acc0
                sha1 = acc1
                sha2 = acc2
                yr = B[L_YR]
                if I[HAS_SP_YAW] != 0:
                    target = B[SP_YAW] + B[SP_YR] * hs
                    e = (target - shyaw + PI) % TWO_PI - PI
                    r = _approach(e, yr, 4.0 * yr, 3.0)
                else:
                    r = yr
                    if B[SP_YR] < r:
                        r = B[SP_YR]
                    if r > -yr:
                        pass
                    else:
                        r = -yr
                shyaw = (shyaw + r * sdt + PI) % TWO_PI - PI
                shyr = r
                rfp0 = shp0
                rfp1 = shp1
                rfp2 = shp2
                rfv0 = shv0
                rfv1 = shv1
                rfv2 = shv2
                rfa0 = acc0
                rfa1 = acc1
                rfa2 = acc2
                rfyaw = shyaw
                rfyr = r

            # ---------------------------------------------- LQRController.control
            xs = (0.0 + ep0 + ep1 + ep2 + yaw + pitch + roll + ev0 + ev1 + ev2
                  + ewx + ewy + ewz)
            if not math.isfinite(xs):
                return R_CTRL
            rs = (rfp0 + rfp1 + rfp2 + rfv0 + rfv1 + rfv2 + rfa0 + rfa1 + rfa2
                  + rfyaw + rfyr)
            if not math.isfinite(rs):
                return R_CTRL
            f_ctrl = 1
            cg = C[CG]
            c_ = math.cos(yaw)
            s_ = math.sin(yaw)
            ex = ep0 - rfp0
            ey = ep1 - rfp1
            ez = ep2 - rfp2
            evx = ev0 - rfv0
            evy = ev1 - rfv1
            evz = ev2 - rfv2
            hx = c_ * ex + s_ * ey
            hy = -s_ * ex + c_ * ey
            hvx = c_ * evx + s_ * evy
            hvy = -s_ * evx + c_ * evy
            hax = c_ * rfa0 + s_ * rfa1
            hay = -s_ * rfa0 + c_ * rfa1
            gzz = cg - rfa2
            if gzz < 0.2 * cg:
                gzz = 0.2 * cg
            pitch_ff = math.atan2(-hax, gzz)
            roll_ff = math.atan2(hay, math.sqrt(hax * hax + gzz * gzz))
            thrust_ff = C[CM] * math.sqrt(hax * hax + hay * hay + gzz * gzz)
            eyaw = (yaw - rfyaw + PI) % TWO_PI - PI
            B[XC] = hx
            B[XC + 1] = hy
            B[XC + 2] = ez
            B[XC + 3] = eyaw
            B[XC + 4] = pitch - pitch_ff
            B[XC + 5] = roll - roll_ff
            B[XC + 6] = hvx
            B[XC + 7] = hvy
            B[XC + 8] = evz
            B[XC + 9] = ewx
            B[XC + 10] = ewy
            B[XC + 11] = ewz - rfyr
            nk = 12
            if I[HAS_INT] != 0:
                # LQRController._integrate
                f_integ = 1
                gate = I[GATE]
                if gate < 0:
                    gerr = math.sqrt(ex * ex + ey * ey + ez * ez)
                elif gate == 0:
                    gerr = abs(ex)
                elif gate == 1:
                    gerr = abs(ey)
                else:
                    gerr = abs(ez)
                if gerr >= B[C_THR]:
                    in0 = 0.0
                    in1 = 0.0
                    in2 = 0.0
                    epr_ok = 1
                    epr0 = ex
                    epr1 = ey
                    epr2 = ez
                else:
                    if epr_ok != 0:
                        pv0 = epr0
                        pv1 = epr1
                        pv2 = epr2
                    else:
                        pv0 = ex
                        pv1 = ey
                        pv2 = ez
                    epr_ok = 1
                    epr0 = ex
                    epr1 = ey
                    epr2 = ez
                    if csat == 0:
                        hi_ = 0.5 * B[C_DT]
                        lim = B[C_LIM]
                        v = in0 + hi_ * (ex + pv0)
                        in0 = lim if v > lim else -lim if v < -lim else v
                        v = in1 + hi_ * (ey + pv1)
                        in1 = lim if v > lim else -lim if v < -lim else v
                        v = in2 + hi_ * (ez + pv2)
                        in2 = lim if v > lim else -lim if v < -lim else v
                B[XC + 12] = c_ * in0 + s_ * in1
                B[XC + 13] = -s_ * in0 + c_ * in1
                B[XC + 14] = in2
                nk = 15
            acc = 0.0
            for jj in range(nk):
                kk = C[KOFF + jj]
                if kk != 0.0:
                    acc += kk * B[XC + jj]
            u0 = 0.0 - acc
            acc = 0.0
            for jj in range(nk):
                kk = C[KOFF + 15 + jj]
                if kk != 0.0:
                    acc += kk * B[XC + jj]
            u1 = 0.0 - acc
            acc = 0.0
            for jj in range(nk):
                kk = C[KOFF + 30 + jj]
                if kk != 0.0:
                    acc += kk * B[XC + jj]
            u2 = 0.0 - acc
            acc = 0.0
            for jj in range(nk):
                kk = C[KOFF + 45 + jj]
                if kk != 0.0:
                    acc += kk * B[XC + jj]
            u3 = thrust_ff - acc
            if I[TILT] != 0:
                ct = math.cos(pitch) * math.cos(roll)
                if ct < 0.5:
                    ct = 0.5
                u3 /= ct

            # ---------------------------------------------- Mixer.motor_commands
            if not math.isfinite(u0 + u1 + u2 + u3):
                return R_CTRL
            f_mix = 1
            slo = B[M_LO]
            shi = B[M_HI]
            ss0 = C[MI] * u0 + C[MI + 1] * u1 + C[MI + 2] * u2 + C[MI + 3] * u3
            ss1 = C[MI + 4] * u0 + C[MI + 5] * u1 + C[MI + 6] * u2 + C[MI + 7] * u3
            ss2 = C[MI + 8] * u0 + C[MI + 9] * u1 + C[MI + 10] * u2 + C[MI + 11] * u3
            ss3 = C[MI + 12] * u0 + C[MI + 13] * u1 + C[MI + 14] * u2 + C[MI + 15] * u3
            mn = ss0
            if ss1 < mn:
                mn = ss1
            if ss2 < mn:
                mn = ss2
            if ss3 < mn:
                mn = ss3
            mxx = ss0
            if ss1 > mxx:
                mxx = ss1
            if ss2 > mxx:
                mxx = ss2
            if ss3 > mxx:
                mxx = ss3
            if slo <= mn and mxx <= shi:
                msat = 0
            else:
                # Mixer.spin_squared
                rp0 = C[MI] * u0 + C[MI + 1] * u1
                rp1 = C[MI + 4] * u0 + C[MI + 5] * u1
                rp2 = C[MI + 8] * u0 + C[MI + 9] * u1
                rp3 = C[MI + 12] * u0 + C[MI + 13] * u1
                yw0 = C[MI + 2] * u2
                yw1 = C[MI + 6] * u2
                yw2 = C[MI + 10] * u2
                yw3 = C[MI + 14] * u2
                sat = 0
                b = C[MI + 3] * u3
                if b < slo:
                    b = slo
                    sat = 1
                elif b > shi:
                    b = shi
                    sat = 1
                dmax = rp0
                if rp1 > dmax:
                    dmax = rp1
                if rp2 > dmax:
                    dmax = rp2
                if rp3 > dmax:
                    dmax = rp3
                dmin = rp0
                if rp1 < dmin:
                    dmin = rp1
                if rp2 < dmin:
                    dmin = rp2
                if rp3 < dmin:
                    dmin = rp3
                if dmax - dmin > shi - slo:
                    k = (shi - slo) / (dmax - dmin)
                    rp0 = k * rp0
                    rp1 = k * rp1
                    rp2 = k * rp2
                    rp3 = k * rp3
                    dmax = dmax * k
                    dmin = dmin * k
                    sat = 1
                if b + dmax > shi:
                    b = shi - dmax
                    sat = 1
                elif b + dmin < slo:
                    b = slo - dmin
                    sat = 1
                ky = 1.0
                for ii in range(4):
                    if ii == 0:
                        rpi = rp0
                        ywi = yw0
                    elif ii == 1:
                        rpi = rp1
                        ywi = yw1
                    elif ii == 2:
                        rpi = rp2
                        ywi = yw2
                    else:
                        rpi = rp3
                        ywi = yw3
                    si = b + rpi
                    if ywi > 0.0 and si + ywi > shi:
                        cand = (shi - si) / ywi
                        if cand < ky:
                            ky = cand
                    elif ywi < 0.0 and si + ywi < slo:
                        cand = (slo - si) / ywi
                        if cand < ky:
                            ky = cand
                if ky < 1.0:
                    sat = 1
                    if 0.0 > ky:
                        ky = 0.0
                msat = sat
                ss0 = b + rp0 + ky * yw0
                ss1 = b + rp1 + ky * yw1
                ss2 = b + rp2 + ky * yw2
                ss3 = b + rp3 + ky * yw3
            dith = I[DITHER] != 0
            ma = C[MA]
            mbeta = C[MBETA]
            mlo = int(C[MLO])
            mhi = int(C[MHI])
            m0, res0, ok0 = _motor(ss0, res0, dith, ma, mbeta, mlo, mhi)
            m1, res1, ok1 = _motor(ss1, res1, dith, ma, mbeta, mlo, mhi)
            m2, res2, ok2 = _motor(ss2, res2, dith, ma, mbeta, mlo, mhi)
            m3, res3, ok3 = _motor(ss3, res3, dith, ma, mbeta, mlo, mhi)
            if not (ok0 and ok1 and ok2 and ok3):
                return R_CTRL
            clo = C[CMUMIN]
            chi = C[CMUMAX]
            csat = 1 if (msat != 0 or m0 <= clo or m0 >= chi or m1 <= clo or m1 >= chi
                         or m2 <= clo or m2 >= chi or m3 <= clo or m3 >= chi) else 0

    # ------------------------------------------------------------------ Quad.step
    if armed != 0:
        va = C[VA]
        vb = C[VB]
        b0 = va * m0 + vb
        b1 = va * m1 + vb
        b2 = va * m2 + vb
        b3 = va * m3 + vb
    else:
        b0 = 0.0
        b1 = 0.0
        b2 = 0.0
        b3 = 0.0
    im = C[QIM]
    c1 = C[QC1]
    c2 = C[QC2]
    c3 = C[QC3]
    iJ1 = C[QIJ1]
    iJ2 = C[QIJ2]
    iJ3 = C[QIJ3]
    kFl = C[QKFL]
    kM = C[QKM]
    kF = C[QKF]
    g = C[QG]
    lag = B[LAG]
    lagh = B[LAGH]
    s0 = B[SG0]
    s1 = B[SG1]
    s2 = B[SG2]
    s3 = B[SG3]
    ts0 = B[TS0]
    ts1 = B[TS1]
    ts2 = B[TS2]
    ts3 = B[TS3]
    r1 = s0 * s0
    r2 = s1 * s1
    r3 = s2 * s2
    r4 = s3 * s3
    f1 = ts0 * r1
    f2 = ts1 * r2
    f3 = ts2 * r3
    f4 = ts3 * r4
    u00 = kFl * (f4 - f3)
    u01 = kFl * (f1 - f2)
    u02 = kM * (r3 + r4 - r1 - r2)
    u03 = kF * (f1 + f2 + f3 + f4)
    n0 = b0 + (s0 - b0) * lagh
    n1 = b1 + (s1 - b1) * lagh
    n2 = b2 + (s2 - b2) * lagh
    n3 = b3 + (s3 - b3) * lagh
    r1 = n0 * n0
    r2 = n1 * n1
    r3 = n2 * n2
    r4 = n3 * n3
    f1 = ts0 * r1
    f2 = ts1 * r2
    f3 = ts2 * r3
    f4 = ts3 * r4
    uh0 = kFl * (f4 - f3)
    uh1 = kFl * (f1 - f2)
    uh2 = kM * (r3 + r4 - r1 - r2)
    uh3 = kF * (f1 + f2 + f3 + f4)
    e0 = b0 + (s0 - b0) * lag
    e1 = b1 + (s1 - b1) * lag
    e2 = b2 + (s2 - b2) * lag
    e3 = b3 + (s3 - b3) * lag
    r1 = e0 * e0
    r2 = e1 * e1
    r3 = e2 * e2
    r4 = e3 * e3
    f1 = ts0 * r1
    f2 = ts1 * r2
    f3 = ts2 * r3
    f4 = ts3 * r4
    u10 = kFl * (f4 - f3)
    u11 = kFl * (f1 - f2)
    u12 = kM * (r3 + r4 - r1 - r2)
    u13 = kF * (f1 + f2 + f3 + f4)
    drag = B[DRAG]
    ffx = (B[EF0] + drag * B[WI0]) * im
    ffy = (B[EF1] + drag * B[WI1]) * im
    ffz = (B[EF2] + drag * B[WI2]) * im + g
    cd = drag * im
    px = B[PX]
    py = B[PY]
    pz = B[PZ]
    p0 = B[Q0]
    p1 = B[Q1]
    p2 = B[Q2]
    p3 = B[Q3]
    vx = B[VX]
    vy = B[VY]
    vz = B[VZ]
    wx = B[WX]
    wy = B[WY]
    wz = B[WZ]
    hq = dt
    h2 = 0.5 * dt
    a = -2.0 * u03 * im
    k1q0 = 0.5 * (-p1 * wx - p2 * wy - p3 * wz)
    k1q1 = 0.5 * (p0 * wx + p2 * wz - p3 * wy)
    k1q2 = 0.5 * (p0 * wy - p1 * wz + p3 * wx)
    k1q3 = 0.5 * (p0 * wz + p1 * wy - p2 * wx)
    k1vx = a * (p1 * p3 + p0 * p2) + ffx - cd * vx
    k1vy = a * (p2 * p3 - p0 * p1) + ffy - cd * vy
    k1vz = a * (0.5 - p1 * p1 - p2 * p2) + ffz - cd * vz
    k1wx = u00 * iJ1 - c1 * wy * wz
    k1wy = u01 * iJ2 - c2 * wz * wx
    k1wz = u02 * iJ3 - c3 * wx * wy
    P0 = p0 + h2 * k1q0
    P1 = p1 + h2 * k1q1
    P2 = p2 + h2 * k1q2
    P3 = p3 + h2 * k1q3
    vx2 = vx + h2 * k1vx
    vy2 = vy + h2 * k1vy
    vz2 = vz + h2 * k1vz
    Wx = wx + h2 * k1wx
    Wy = wy + h2 * k1wy
    Wz = wz + h2 * k1wz
    a = -2.0 * uh3 * im
    k2q0 = 0.5 * (-P1 * Wx - P2 * Wy - P3 * Wz)
    k2q1 = 0.5 * (P0 * Wx + P2 * Wz - P3 * Wy)
    k2q2 = 0.5 * (P0 * Wy - P1 * Wz + P3 * Wx)
    k2q3 = 0.5 * (P0 * Wz + P1 * Wy - P2 * Wx)
    k2vx = a * (P1 * P3 + P0 * P2) + ffx - cd * vx2
    k2vy = a * (P2 * P3 - P0 * P1) + ffy - cd * vy2
    k2vz = a * (0.5 - P1 * P1 - P2 * P2) + ffz - cd * vz2
    k2wx = uh0 * iJ1 - c1 * Wy * Wz
    k2wy = uh1 * iJ2 - c2 * Wz * Wx
    k2wz = uh2 * iJ3 - c3 * Wx * Wy
    P0 = p0 + h2 * k2q0
    P1 = p1 + h2 * k2q1
    P2 = p2 + h2 * k2q2
    P3 = p3 + h2 * k2q3
    vx3 = vx + h2 * k2vx
    vy3 = vy + h2 * k2vy
    vz3 = vz + h2 * k2vz
    Wx = wx + h2 * k2wx
    Wy = wy + h2 * k2wy
    Wz = wz + h2 * k2wz
    k3q0 = 0.5 * (-P1 * Wx - P2 * Wy - P3 * Wz)
    k3q1 = 0.5 * (P0 * Wx + P2 * Wz - P3 * Wy)
    k3q2 = 0.5 * (P0 * Wy - P1 * Wz + P3 * Wx)
    k3q3 = 0.5 * (P0 * Wz + P1 * Wy - P2 * Wx)
    k3vx = a * (P1 * P3 + P0 * P2) + ffx - cd * vx3
    k3vy = a * (P2 * P3 - P0 * P1) + ffy - cd * vy3
    k3vz = a * (0.5 - P1 * P1 - P2 * P2) + ffz - cd * vz3
    k3wx = uh0 * iJ1 - c1 * Wy * Wz
    k3wy = uh1 * iJ2 - c2 * Wz * Wx
    k3wz = uh2 * iJ3 - c3 * Wx * Wy
    P0 = p0 + hq * k3q0
    P1 = p1 + hq * k3q1
    P2 = p2 + hq * k3q2
    P3 = p3 + hq * k3q3
    vx4 = vx + hq * k3vx
    vy4 = vy + hq * k3vy
    vz4 = vz + hq * k3vz
    Wx = wx + hq * k3wx
    Wy = wy + hq * k3wy
    Wz = wz + hq * k3wz
    a = -2.0 * u13 * im
    k4q0 = 0.5 * (-P1 * Wx - P2 * Wy - P3 * Wz)
    k4q1 = 0.5 * (P0 * Wx + P2 * Wz - P3 * Wy)
    k4q2 = 0.5 * (P0 * Wy - P1 * Wz + P3 * Wx)
    k4q3 = 0.5 * (P0 * Wz + P1 * Wy - P2 * Wx)
    k4vx = a * (P1 * P3 + P0 * P2) + ffx - cd * vx4
    k4vy = a * (P2 * P3 - P0 * P1) + ffy - cd * vy4
    k4vz = a * (0.5 - P1 * P1 - P2 * P2) + ffz - cd * vz4
    k4wx = u10 * iJ1 - c1 * Wy * Wz
    k4wy = u11 * iJ2 - c2 * Wz * Wx
    k4wz = u12 * iJ3 - c3 * Wx * Wy
    h6 = dt / 6.0
    y3 = p0 + h6 * (k1q0 + 2.0 * (k2q0 + k3q0) + k4q0)
    y4 = p1 + h6 * (k1q1 + 2.0 * (k2q1 + k3q1) + k4q1)
    y5 = p2 + h6 * (k1q2 + 2.0 * (k2q2 + k3q2) + k4q2)
    y6 = p3 + h6 * (k1q3 + 2.0 * (k2q3 + k3q3) + k4q3)
    nq = y3 * y3 + y4 * y4 + y5 * y5 + y6 * y6
    if nq == 0.0:
        return R_NUMERIC
    nq = 1.0 / math.sqrt(nq)
    npx = px + h6 * (vx + 2.0 * (vx2 + vx3) + vx4)
    npy = py + h6 * (vy + 2.0 * (vy2 + vy3) + vy4)
    npz = pz + h6 * (vz + 2.0 * (vz2 + vz3) + vz4)
    p0 = y3 * nq
    p1 = y4 * nq
    p2 = y5 * nq
    p3 = y6 * nq
    nvx = vx + h6 * (k1vx + 2.0 * (k2vx + k3vx) + k4vx)
    nvy = vy + h6 * (k1vy + 2.0 * (k2vy + k3vy) + k4vy)
    nvz = vz + h6 * (k1vz + 2.0 * (k2vz + k3vz) + k4vz)
    nwx = wx + h6 * (k1wx + 2.0 * (k2wx + k3wx) + k4wx)
    nwy = wy + h6 * (k1wy + 2.0 * (k2wy + k3wy) + k4wy)
    nwz = wz + h6 * (k1wz + 2.0 * (k2wz + k3wz) + k4wz)
    on_ground = I[ON_GROUND]
    impact = B[IMPACT]
    if npz >= 0.0:
        # Quad._ground_contact(dt, vx, vy, vz) with the start-of-step velocity.
        if nvz > 0.0 and on_ground == 0:
            impact = nvz
        npz = 0.0
        gyaw = math.atan2(2.0 * (p0 * p3 + p1 * p2), 1.0 - 2.0 * (p2 * p2 + p3 * p3))
        cy = math.cos(gyaw / 2)
        sy = math.sin(gyaw / 2)
        zero = 0.0
        cp = math.cos(zero / 2)
        spp = math.sin(zero / 2)
        cr = math.cos(zero / 2)
        sr = math.sin(zero / 2)
        p0 = cr * cp * cy + sr * spp * sy
        p1 = sr * cp * cy - cr * spp * sy
        p2 = cr * spp * cy + sr * cp * sy
        p3 = cr * cp * sy - sr * spp * cy
        nvx = 0.0
        nvy = 0.0
        nvz = 0.0
        nwx = 0.0
        nwy = 0.0
        nwz = 0.0
        on_ground = 1
        cc = math.cos(gyaw)
        sc = math.sin(gyaw)
        gax = -vx / dt
        gay = -vy / dt
        gaz = -vz / dt - g
        sf0 = cc * gax + sc * gay
        sf1 = -sc * gax + cc * gay
        sf2 = gaz
    else:
        on_ground = 0
        sax = ffx - cd * nvx
        say = ffy - cd * nvy
        saz = ffz - g - cd * nvz
        sf0 = ((1 - 2 * (p2 * p2 + p3 * p3)) * sax + 2 * (p1 * p2 + p0 * p3) * say
               + 2 * (p1 * p3 - p0 * p2) * saz)
        sf1 = (2 * (p1 * p2 - p0 * p3) * sax + (1 - 2 * (p1 * p1 + p3 * p3)) * say
               + 2 * (p2 * p3 + p0 * p1) * saz)
        sf2 = (2 * (p1 * p3 + p0 * p2) * sax + 2 * (p2 * p3 - p0 * p1) * say
               + (1 - 2 * (p1 * p1 + p2 * p2)) * saz - u13 * im)

    # ------------------------------------------------------------------- commit
    I[MU0] = m0
    I[MU1] = m1
    I[MU2] = m2
    I[MU3] = m3
    I[ARMED_OUT] = armed
    I[MODE] = mode
    I[F_POS] |= f_pos
    I[F_SHAPER] |= f_shaper
    I[F_LAW] |= f_law
    I[F_CTRL] |= f_ctrl
    I[F_INTEG] |= f_integ
    I[F_MIX] |= f_mix
    I[F_RESET] |= f_reset
    I[SH_HAS_TL] = sh_has
    B[SH_TL] = sh_tl
    B[SH_P0] = shp0
    B[SH_P1] = shp1
    B[SH_P2] = shp2
    B[SH_V0] = shv0
    B[SH_V1] = shv1
    B[SH_V2] = shv2
    B[SH_A0] = sha0
    B[SH_A1] = sha1
    B[SH_A2] = sha2
    B[SH_YAW] = shyaw
    B[SH_YR] = shyr
    B[RF_P0] = rfp0
    B[RF_P1] = rfp1
    B[RF_P2] = rfp2
    B[RF_V0] = rfv0
    B[RF_V1] = rfv1
    B[RF_V2] = rfv2
    B[RF_A0] = rfa0
    B[RF_A1] = rfa1
    B[RF_A2] = rfa2
    B[RF_YAW] = rfyaw
    B[RF_YR] = rfyr
    B[U0] = u0
    B[U1] = u1
    B[U2] = u2
    B[U3] = u3
    B[IN0] = in0
    B[IN1] = in1
    B[IN2] = in2
    I[EPR_OK] = epr_ok
    B[EPR0] = epr0
    B[EPR1] = epr1
    B[EPR2] = epr2
    I[C_SAT] = csat
    B[RES0] = res0
    B[RES1] = res1
    B[RES2] = res2
    B[RES3] = res3
    I[M_SAT] = msat
    B[PX] = npx
    B[PY] = npy
    B[PZ] = npz
    B[Q0] = p0
    B[Q1] = p1
    B[Q2] = p2
    B[Q3] = p3
    B[VX] = nvx
    B[VY] = nvy
    B[VZ] = nvz
    B[WX] = nwx
    B[WY] = nwy
    B[WZ] = nwz
    B[SG0] = e0
    B[SG1] = e1
    B[SG2] = e2
    B[SG3] = e3
    B[SF0] = sf0
    B[SF1] = sf1
    B[SF2] = sf2
    B[IMPACT] = impact
    I[ON_GROUND] = on_ground
    return R_DONE


def _tick(B, I, C, NZ, E, act_only):
    """One ``Vehicle.step`` on the state in ``B`` (``act_only``: only its part after the
    commander, whose part before has run); commits only when it returns ``R_DONE``, or,
    on a commander tick, the part before the commander when it returns ``R_SENSED``."""
    if act_only != 0:
        # The clock and the estimate as packed (the sensing and the commander have run).
        B[SC_T] = B[T]
        B[SC_EP0] = B[EP0]
        B[SC_EP1] = B[EP1]
        B[SC_EP2] = B[EP2]
        B[SC_EV0] = B[EV0]
        B[SC_EV1] = B[EV1]
        B[SC_EV2] = B[EV2]
        B[SC_EQ0] = B[EQ0]
        B[SC_EQ1] = B[EQ1]
        B[SC_EQ2] = B[EQ2]
        B[SC_EQ3] = B[EQ3]
        B[SC_EW0] = B[EW0]
        B[SC_EW1] = B[EW1]
        B[SC_EW2] = B[EW2]
        return _act(B, I, C)
    r = _sense(B, I, NZ)
    if r != R_DONE:
        return r
    r = _act(B, I, C)
    if r != R_DONE:
        return r
    _commit_sense(B, I, E)
    if I[SC_TICK] % MAX_RUN == 0:
        return R_SENSED           # done, and the commander is due (in Python)
    return R_DONE


def _run(B, C, NZ, E):
    """Run up to ``I[NRUN]`` ticks on ``B`` (the first one from its commander on when
    ``I[ACT_FIRST]``); ``I[NDONE]`` ticks done, ``I[NSENSE]`` sensing parts (estimator
    rows, written into ``E``: the estimator's delay ring buffer, flat, 8 doubles per
    row), ``I[REASON]`` why it stopped (R_DONE: all of them; R_SENSED: the next tick
    is a commander tick sensed up to the commander)."""
    I = B.view(np.int64)
    I[MODE] = -1
    I[ARMED_OUT] = I[ARMED]
    I[M_SAT] = 0
    I[F_POS] = 0
    I[F_SHAPER] = 0
    I[F_LAW] = 0
    I[F_CTRL] = 0
    I[F_INTEG] = 0
    I[F_MIX] = 0
    I[F_RESET] = 0
    I[NDONE] = 0
    I[NSENSE] = 0
    # Limits the Python code would trip over (sqrt of a negative, a division by zero).
    if not (B[L_VXY] >= 0.0 and B[L_AXY] >= 0.0 and B[L_AUP] >= 0.0 and B[L_ADN] >= 0.0
            and B[L_YR] >= 0.0 and B[M_HI] >= B[M_LO] and C[MA] != 0.0
            and C[MHI] < 1e15 and C[MLO] > -1e15):
        I[REASON] = R_STATIC
        return
    n = I[NRUN]
    if n > MAX_RUN:
        n = MAX_RUN
    done = 0
    reason = R_DONE
    act = I[ACT_FIRST]
    for j in range(n):
        reason = _tick(B, I, C, NZ, E, act)
        if reason == R_SENSED:
            done += 1
            break
        if reason != R_DONE:
            break
        act = 0
        done += 1
    I[NDONE] = done
    I[REASON] = reason


# ------------------------------------------------------------------ numba loading
_KERNEL = None           # None: not tried yet; False: disabled/unavailable; else the jitted _run
_LOAD_INFO: dict = {}
_STATS = [0, 0, 0, 0]    # kernel ticks, vehicle.step() ticks, kernel calls, refills ahead


def _load():
    global _KERNEL
    if _KERNEL is not None:
        return _KERNEL
    if os.environ.get("MAVFORM_JIT", "1").strip() == "0":
        _KERNEL = False
        _LOAD_INFO["reason"] = "MAVFORM_JIT=0"
        return _KERNEL
    if _COMPILED:
        _KERNEL = _COMPILED[0]
        return _KERNEL
    try:
        import numba
    except ImportError:
        _KERNEL = False
        _LOAD_INFO["reason"] = "numba not installed"
        return _KERNEL
    _KERNEL = _compile(numba)
    return _KERNEL


_COMPILED: list = []


def _compile(numba):
    """Jit the helpers and the kernel (cache=True: compiled once, then loaded)."""
    global _hypot, _approach, _motor, _sense, _commit_sense, _act, _tick
    import time

    t0 = time.perf_counter()
    opts = {"cache": True, "error_model": "numpy", "nogil": True}
    py = (_hypot, _approach, _motor, _sense, _commit_sense, _act, _tick)
    try:
        _hypot = numba.njit(**opts)(py[0])
        _approach = numba.njit(**opts)(py[1])
        _motor = numba.njit(**opts)(py[2])
        _sense = numba.njit(**opts)(py[3])
        _commit_sense = numba.njit(**opts)(py[4])
        _act = numba.njit(**opts)(py[5])
        _tick = numba.njit(**opts)(py[6])
        run = numba.njit(**opts)(_run)
        B = np.frombuffer(bytearray(8 * _NSLOTS), dtype=np.float64)
        run(B, np.zeros(_NCOLD), np.zeros(6), np.zeros(8))   # compile (or load the cache)
    except Exception as exc:  # noqa: BLE001 - any numba failure: run in Python
        _hypot, _approach, _motor, _sense, _commit_sense, _act, _tick = py
        _LOAD_INFO["reason"] = f"numba failed: {type(exc).__name__}: {exc}"
        return False
    from . import fusion

    fusion.load()             # the vision fusion's core too, before any fork
    _LOAD_INFO.update(reason="", numba=numba.__version__, load_s=time.perf_counter() - t0)
    _COMPILED.append(run)
    return run


def jit_enabled() -> bool:
    """True when :func:`advance` runs the compiled kernel (numba present and
    ``MAVFORM_JIT`` not ``0``); compiles or loads it on the first call."""
    return bool(_load())


def loaded() -> bool:
    """True once :func:`jit_enabled` has decided (compiled, loaded or turned off)."""
    return _KERNEL is not None


def stats() -> dict:
    """Counters since import (or :func:`reset_stats`): ``kernel_ticks`` stepped by the
    kernel, ``python_ticks`` stepped by ``vehicle.step()``, ``kernel_calls``,
    ``refills_ahead`` (IMU noise refills made just before a tick, which then ran in the
    kernel); and the load information (``load_s`` first compile or cache load, or why
    it is off)."""
    return {"kernel_ticks": _STATS[0], "python_ticks": _STATS[1], "kernel_calls": _STATS[2],
            "refills_ahead": _STATS[3], **_LOAD_INFO}


def reset_stats() -> None:
    """Zero the counters of :func:`stats`."""
    _STATS[0] = _STATS[1] = _STATS[2] = _STATS[3] = 0


# -------------------------------------------------------------- per-vehicle packing
_QUADS = (Quad, FastQuad)
_CTRLS = (LQRController, FastLQRController)
_MIXERS = (Mixer, FastMixer)
_CLASS_OK: dict = {}


def _vehicle_class_ok(cls) -> bool:
    ok = _CLASS_OK.get(cls)
    if ok is None:
        ok = _CLASS_OK[cls] = issubclass(cls, Vehicle) and all(
            getattr(cls, name) is getattr(Vehicle, name)
            for name in ("step", "_step_sense", "_step_act", "_control", "est_state"))
    return ok


class _Pack:
    """Kernel-side buffers of one vehicle."""

    __slots__ = ("B", "C", "__weakref__", "c", "e", "imu", "key", "mc", "mem", "mx", "nb",
                 "noise", "noise_src", "objs", "q", "ref", "ring", "ring_src", "sens", "sh", "tc",
                 "tmx", "tq", "tv", "vref")

    def __init__(self, vehicle):
        self.vref = weakref.ref(vehicle)
        self.objs = None
        self.mem = bytearray(8 * _NSLOTS)
        self.B = np.frombuffer(self.mem, dtype=np.float64)
        self.ring_src = None       # the estimator's ring buffer (an array of doubles) ...
        self.ring = None           # ... and the kernel's view of it
        self.key = None
        self.C = np.zeros(_NCOLD)
        self.noise_src = None
        self.noise = np.zeros(0)


_PACKS: dict = {}
_ZERO3 = (0.0, 0.0, 0.0)
#: The parameters read per call are REAL32 (ParamStore returns their stored value).
_REAL_PARAMS = {d.name for d in DEFINITIONS if d.type == REAL32} >= {
    "MFM_EXT_TOUT", "COM_OF_LOSS_T", "MPC_Z_VEL_MAX_DN"}


def _pack_for(v) -> _Pack:
    pk = _PACKS.get(id(v))
    if pk is None or pk.vref() is not v:
        pk = _PACKS[id(v)] = _Pack(v)
        weakref.finalize(v, _PACKS.pop, id(v), None)
    return pk


def _cold(pk: _Pack, v, q, c, mx) -> None:
    """(Re)build the constants of the airframe, controller and mixer."""
    p = q.params
    C = np.zeros(_NCOLD)
    C[QIM] = 1.0 / p.m
    C[QC1] = (p.J3 - p.J2) / p.J1
    C[QC2] = (p.J1 - p.J3) / p.J2
    C[QC3] = (p.J2 - p.J1) / p.J3
    C[QIJ1] = 1.0 / p.J1
    C[QIJ2] = 1.0 / p.J2
    C[QIJ3] = 1.0 / p.J3
    C[QKFL] = p.kF * p.l
    C[QKM] = p.kM
    C[QKF] = p.kF
    C[QG] = p.g
    C[VA] = v.model.alpha
    C[VB] = v.model.beta
    cp = c.params
    C[CM] = cp.m
    C[CG] = cp.g
    C[CMUMIN] = cp.mu_min
    C[CMUMAX] = cp.mu_max
    C[CHOVER] = cp.hover_thrust
    mp = mx.p
    C[MA] = mp.alpha
    C[MBETA] = mp.beta
    C[MLO] = mp.mu_min
    C[MHI] = mp.mu_max
    Mi = mx._Mi
    for i in range(4):
        for j in range(4):
            C[MI + 4 * i + j] = Mi[i][j]
    if type(c) is FastLQRController and not c.has_integral:
        rows = [[(j, k) for j, k in enumerate(row) if k != 0.0] for row in c._K]
    else:
        rows = c._Ksparse
    if len(rows) != 4:
        raise ValueError("gain matrix must have 4 rows")
    for i, row in enumerate(rows):
        for j, k in row:
            if not 0 <= j < 15:
                raise ValueError("gain column out of range")
            C[KOFF + 15 * i + j] = k
    pk.C = C


def _validate(pk: _Pack, v) -> bool:
    """Check the classes of ``v`` and its parts (the kernel transcribes exactly these)
    and remember the objects, so later calls only compare identities."""
    pk.objs = None
    ok = _CLASS_OK.get(type(v))
    if ok is None:
        ok = _vehicle_class_ok(type(v))
    if not ok:
        return False
    q = v.quad
    imu = v.imu
    e = v.est
    sh = v.shaper
    c = v.ctrl
    sens = v.sensor
    if type(q) not in _QUADS or type(c) not in _CTRLS:
        return False
    mx = c.mixer
    nb = imu._noise
    ref = sh.ref
    if (type(imu) is not Imu or type(e) is not Estimator or type(sh) is not ReferenceShaper
            or type(mx) not in _MIXERS or type(nb) is not _Block or type(ref) is not Reference):
        return False
    mc = None
    if sens is not None:
        mc = getattr(sens, "mocap", None)
        if type(sens) is not PositionSensor or type(mc) is not MocapSystem:
            return False
    pk.tv = type(v)
    pk.q = q
    pk.tq = type(q)
    pk.imu = imu
    pk.e = e
    pk.sh = sh
    pk.c = c
    pk.tc = type(c)
    pk.mx = mx
    pk.tmx = type(mx)
    pk.nb = nb
    pk.ref = ref
    pk.sens = sens
    pk.mc = mc
    pk.objs = True
    return True


def _segment(v, n: int, act: bool) -> int:
    """Run up to ``n`` (<= MAX_RUN) ticks of ``v`` in the kernel; with ``act``, the first
    of them from its commander on (its sensing part and the commander have run).

    Returns ``2 * done + sensed``: ``done`` ticks done; ``sensed`` (1) when the next tick
    is a commander tick whose part before the commander has run (the commander is due,
    then that tick's rest); otherwise, when ``done < n``, the next tick (or its rest)
    must be stepped in Python. -1 when the kernel cannot step this vehicle now.
    """
    pk = _PACKS.get(id(v))
    if pk is None or pk.vref() is not v:
        pk = _pack_for(v)
    q = v.quad
    imu = v.imu
    e = v.est
    sh = v.shaper
    c = v.ctrl
    sens = v.sensor
    # The same objects of the same classes as validated (cheap identity checks).
    if (pk.objs is None or type(v) is not pk.tv or q is not pk.q or type(q) is not pk.tq
            or imu is not pk.imu or e is not pk.e or sh is not pk.sh or c is not pk.c
            or type(c) is not pk.tc or sens is not pk.sens):
        if not _validate(pk, v):
            return -1
    mx = c.mixer
    nb = imu._noise
    ref = sh.ref
    if (mx is not pk.mx or type(mx) is not pk.tmx or nb is not pk.nb or ref is not pk.ref
            or type(imu) is not Imu or type(e) is not Estimator
            or type(sh) is not ReferenceShaper or type(nb) is not _Block
            or type(ref) is not Reference):
        if not _validate(pk, v):
            return -1
        mx = pk.mx
    d = v.__dict__
    if "step" in d or "_control" in d or "_step_sense" in d or "_step_act" in d \
            or "step" in q.__dict__:
        return -1
    if e._t is None or q._lag_dt != v.dt:
        return 0
    armed = v.armed
    crashed = v.crashed
    posctl = armed and not crashed
    nav = v.nav
    if posctl and (nav == "LAND" or nav == "DESCEND"):
        return -1
    if sens is None:
        has_sens = False
        s_thr = s_rel = s_tl = 0.0
    else:
        mc = pk.mc
        if sens.mocap is not mc or type(mc) is not MocapSystem or type(sens) is not PositionSensor:
            if not _validate(pk, v):
                return -1
            mc = pk.mc
        if mc._t_first is None:
            return 0
        has_sens = True
        s_thr = mc._t_first + mc._n_next * mc.period - T_EPS
        qq = mc._queue
        s_rel = qq[0][0] if qq else math.inf
        s_tl = mc._t_last - T_EPS if mc._t_last is not None else -math.inf
    key = (q.params, v.model, c._Ksparse, c._K, c.params, mx._Mi, mx.p)
    if pk.key != key:
        try:
            _cold(pk, v, q, c, mx)
        except (TypeError, ValueError, IndexError, AttributeError):
            pk.key = None
            return -1
        pk.key = key
    buf = nb._arr            # the numbers as drawn (a float64 array) ...
    if buf is None:
        buf = nb._list       # ... or as set (a list)
    if buf is not pk.noise_src:
        if type(buf) is np.ndarray and buf.dtype == np.float64 and buf.ndim == 1:
            pk.noise = buf
        else:
            pk.noise = np.array(buf, dtype=np.float64)
        pk.noise_src = buf
    noise = pk.noise
    L = sh.limits
    if posctl:
        params = v.params
        # REAL32 parameters: ParamStore.__getitem__ returns the stored value itself.
        pv = params._values if _REAL_PARAMS and type(params) is ParamStore else params
        vdn_obj = pv["MPC_Z_VEL_MAX_DN"]
        if nav == "OFFBOARD":
            is_offb = True
            has_act = v._sp_act is not None
            has_rates = v._sp_rates is not None
            ext = pv["MFM_EXT_TOUT"] if has_act else 0.0
            loss = pv["COM_OF_LOSS_T"] if has_rates else 0.0
        else:
            is_offb = has_act = has_rates = False
            ext = loss = 0.0
    else:
        vdn_obj = L.vel_down
        is_offb = has_act = has_rates = False
        ext = loss = 0.0
    spp = sh._sp_p
    has_p = spp is not None
    if not has_p:
        spp = _ZERO3
    spy = sh._sp_yaw
    has_y = spy is not None
    if not has_y:
        spy = 0.0
    icfg = c.integral_cfg
    epr = c._e_prev
    epr_ok = epr is not None
    if not epr_ok:
        epr = _ZERO3
    sh_tl = sh._t_last
    sh_has = sh_tl is not None
    if not sh_has:
        sh_tl = 0.0
    mem = pk.mem
    try:
        _IN.pack_into(
            mem, 0,
            v.dt, *q.ext_force, *q.wind, q.drag, *q.thrust_scale, q._lag, q._lag_half,
            imu.gyro_noise, imu.accel_noise, *imu._walk,
            *e._bg, *e._ba, e.g,
            L.vel_xy, L.vel_up, vdn_obj, L.acc_xy, L.acc_up, L.acc_down, L.tilt_max,
            L.yaw_rate, L.gain, sh.period,
            sh._sp_t, *spp, *sh._sp_v, *sh._sp_a, spy, sh._sp_yaw_rate,
            c.dt, icfg.gate_threshold, icfg.limit, mx._lo, mx._hi,
            v._t_act, ext, v._t_rates, v._t_pos, loss,
            s_thr, s_rel, s_tl,
            n, e._nbuf, len(noise), has_p, has_y, c.has_integral, c._gate,
            c.tilt_compensation, mx.dither, is_offb, has_act, has_rates, has_sens,
            armed, v.landed, crashed,
            v.t, *q.pos, *q.q, *q.vel, *q.omega, *q.sigma, *q.specific_force, q.impact_speed,
            *imu.gyro_bias, *imu.accel_bias,
            *e._p, *e._v, *e._q, e._t,
            sh_tl, *sh.p, *sh.v, *sh.a, sh.yaw, sh.yaw_rate,
            *ref.acc, ref.yaw, ref.yaw_rate,
            *c.integ, *epr, *mx._res, *e._w,
            v._tick, nb.i, imu.count, e._bi, e._bn, q.on_ground, sh_has, epr_ok, c.saturated,
            act)
    except (struct.error, TypeError, IndexError, AttributeError):
        return -1
    ring = e._buf
    if ring is not pk.ring_src:
        if type(ring) is not array or ring.typecode != "d":
            return -1
        pk.ring = np.frombuffer(ring, dtype=np.float64)
        pk.ring_src = ring
    if len(ring) != 8 * e._nbuf or len(buf) != len(noise):
        return -1

    _KERNEL(pk.B, pk.C, noise, pk.ring)
    _STATS[2] += 1

    (t, px, py, pz, q0, q1, q2, q3, vx, vy, vz, wx, wy, wz, s0, s1, s2, s3, f0, f1, f2, imp,
     bg0, bg1, bg2, ba0, ba1, ba2,
     ep0, ep1, ep2, ev0, ev1, ev2, eq0, eq1, eq2, eq3, et,
     shtl, shp0, shp1, shp2, shv0, shv1, shv2, sha0, sha1, sha2, shyaw, shyr,
     ra0, ra1, ra2, ryaw, ryr,
     in0, in1, in2, epr0, epr1, epr2, res0, res1, res2, res3, ew0, ew1, ew2,
     tick, ni, count, bi, bn, on_ground, shhas, eprok, csat, _,
     gy0, gy1, gy2, ac0, ac1, ac2, edt,
     rp0, rp1, rp2, rv0, rv1, rv2, u0, u1, u2, u3,
     m0, m1, m2, m3, armed_out, mode, msat, f_pos, f_shaper, f_law, f_ctrl, f_integ, f_mix,
     f_reset, done, reason, nsense) = _OUT.unpack_from(mem, _OUT_OFF)
    if reason == R_STATIC:
        return -1
    _STATS[0] += done
    if nsense:
        # ---- the sensing parts: clock, IMU, estimator (and the sensor's clock)
        v.t = t
        v._tick = tick
        gyro = (gy0, gy1, gy2)
        accel = (ac0, ac1, ac2)
        v.last_gyro = imu.gyro = gyro
        v.last_accel = imu.accel = accel
        nb.i = ni
        imu.count = count
        wk = imu._walk
        if wk[0] > 0.0 or wk[1] > 0.0:
            b = imu.gyro_bias
            b[0], b[1], b[2] = bg0, bg1, bg2
            b = imu.accel_bias
            b[0], b[1], b[2] = ba0, ba1, ba2
        p = e._p
        p[0], p[1], p[2] = ep0, ep1, ep2
        p = e._v
        p[0], p[1], p[2] = ev0, ev1, ev2
        e._q = (eq0, eq1, eq2, eq3)
        e._w = (ew0, ew1, ew2)
        e._t = et
        e._dt = edt
        e._bi = bi             # (the kernel wrote the rows into e._buf itself)
        e._bn = bn
        if has_sens:
            # Nothing was due: only its clock and pose source moved.
            sens._quad = q
            sens.mocap._t_last = t
    if done:
        # ---- the parts after the commander: control, motors, airframe
        v.mu = [m0, m1, m2, m3]
        if not armed_out:
            v.armed = False
        if mode == 0:
            v.control_mode = "idle"
        elif mode == 1:
            v.control_mode = "position"
        if f_pos:
            L.vel_down = vdn_obj
        if f_law:
            sh._t_last = shtl if shhas else None
            p = sh.p
            p[0], p[1], p[2] = shp0, shp1, shp2
            p = sh.v
            p[0], p[1], p[2] = shv0, shv1, shv2
            sh.a = [sha0, sha1, sha2]
            sh.yaw = shyaw
            sh.yaw_rate = shyr
        if f_shaper:
            ref.pos = (rp0, rp1, rp2)
            ref.vel = (rv0, rv1, rv2)
            ref.acc = (ra0, ra1, ra2)
            ref.yaw = ryaw
            ref.yaw_rate = ryr
            v.ref = ref
        if f_reset:
            mx._res = [res0, res1, res2, res3]
            c.integ = [in0, in1, in2]
            c._e_prev = (epr0, epr1, epr2) if eprok else None
            c.u = [u0, u1, u2, u3]
            c.saturated = bool(csat)
        if f_ctrl:
            c.u = [u0, u1, u2, u3]
            if type(c) is FastLQRController and not c.has_integral:
                c._fast_setup()
        if f_integ:
            c.integ = [in0, in1, in2]
            c._e_prev = (epr0, epr1, epr2) if eprok else None
        if f_mix:
            r = mx._res
            r[0], r[1], r[2], r[3] = res0, res1, res2, res3
            mx.saturated = bool(msat)
            c.saturated = bool(csat)
        q.pos = [px, py, pz]
        q.q = [q0, q1, q2, q3]
        q.vel = [vx, vy, vz]
        q.omega = [wx, wy, wz]
        q.sigma = [s0, s1, s2, s3]
        q.specific_force = [f0, f1, f2]
        q.on_ground = bool(on_ground)
        q.impact_speed = imp
    return 2 * done + (reason == R_SENSED)


def _refill_ahead(v) -> bool:
    """Refill the IMU's noise block when the next tick's first draw would: that draw is
    the first thing the tick takes from the vehicle's Generator (the clock moves, then
    ``Imu.measure`` takes 6 numbers), so refilling just before it draws the same numbers
    in the same order, and the tick can then run in the kernel instead of in Python.
    True when it refilled."""
    imu = v.imu
    if type(imu) is not Imu:
        return False
    nb = imu._noise
    if type(nb) is not _Block or nb.i + 6 <= len(nb) or nb.size < 6:
        return False
    nb.refill()
    _STATS[3] += 1
    return True


# ----------------------------------------------------------------------- public API
def advance(vehicle: Vehicle, k: int) -> None:
    """Advance ``vehicle`` by ``k`` control periods: exactly ``k`` calls of
    ``vehicle.step()``, with the eligible ticks run by the compiled kernel.

    Parameters
    ----------
    vehicle : sitl.vehicle.Vehicle
        Any vehicle; what the kernel does not cover is stepped in Python.
    k : int
        Number of control periods (1 ms ticks); ``k <= 0`` does nothing.

    Notes
    -----
    Commander ticks, ticks with an on-board sensor measurement due, a refill of the
    IMU noise inside a tick and everything the kernel does not cover run
    ``vehicle.step()``; see the module docstring. :func:`stats` counts both kinds of ticks.
    """
    k = operator.index(k)
    kern = _KERNEL if _KERNEL is not None else _load()
    if not kern:
        _STATS[1] += max(k, 0)
        for _ in range(k):
            vehicle.step()
        return
    while k > 0:
        n = k if k < MAX_RUN else MAX_RUN
        r = _segment(vehicle, n, False)
        if r < 0:
            # Not in the kernel now: whole ticks up to and including the next commander
            # tick, in Python.
            while k > 0:
                vehicle.step()
                _STATS[1] += 1
                k -= 1
                tick = vehicle._tick
                if type(tick) is not int or tick % COMMANDER_EVERY == 0:
                    break
            continue
        done = r >> 1
        k -= done
        if r & 1:
            # The kernel stopped after a commander tick: its commander, in Python.
            vehicle._commander()
            vehicle._battery(vehicle.dt * COMMANDER_EVERY)
        elif done < n:
            if _refill_ahead(vehicle):
                continue                 # the same tick, now in the kernel
            _STATS[1] += 1
            vehicle.step()
            k -= 1
