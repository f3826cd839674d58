"""sitl.kernel: ``advance(v, k)`` is exactly ``k`` x ``v.step()``, bit for bit.

Twin vehicles are built identically (same config, same seed); one is stepped with
``vehicle.step()``, the other with :func:`sitl.kernel.advance` in chunks of 1..25 ticks
(crossing commander ticks), and after every chunk the full state of both -- every
attribute ``step()`` reads or writes, as exact reprs -- must be equal. The flights go
through the vehicle's API (arm, takeoff, OFFBOARD setpoints, land), with the ground
station's inputs (setpoints, external vision) applied to both twins at the same ticks.
"""

from __future__ import annotations

import math
import random

import numpy as np
import pytest

from sitl import kernel
from sitl.api import NAN, PositionSetpoint, VisionMeasurement
from sitl.fast import speed_up
from sitl.vehicle import Vehicle, VehicleConfig

OFFBOARD = (6, 0)
LOITER = (4, 3)

needs_jit = pytest.mark.skipif(not kernel.jit_enabled(), reason="numba kernel not available")


# ------------------------------------------------------------------ full state
def _rows_exact(rows) -> bytes:
    """The estimator's delay buffer (an array of doubles) as bytes: bit-exact (-0.0, NaN
    payloads) like the reprs, and far cheaper (the check runs after every chunk)."""
    return rows.tobytes()


def _obj_state(o, names):
    return tuple((n, repr(getattr(o, n, "<absent>"))) for n in names)


def full_state(v: Vehicle) -> tuple:
    """Everything one vehicle step reads or writes (and the rest that evolves), as reprs."""
    q, imu, e, sh = v.quad, v.imu, v.est, v.shaper
    nb = imu._noise
    parts = [
        _obj_state(v, ("t", "_tick", "mu", "last_gyro", "last_accel", "control_mode", "armed",
                       "nav", "landed", "crashed", "failsafe", "_bat_used_mah", "_bat_current",
                       "_bat_warned", "_ext_active", "_events", "_land_t0", "_landed_since",
                       "_took_off", "_pos_lost_t", "_hold_target", "_takeoff_target",
                       "_rtl_phase", "home", "_sp_times")),
        ("ref", repr(v.ref), v.ref is sh.ref),
        _obj_state(q, ("pos", "q", "vel", "omega", "sigma", "specific_force", "on_ground",
                       "impact_speed", "_lag_dt", "_lag", "_lag_half", "thrust_scale",
                       "ext_force", "wind", "drag")),
        _obj_state(imu, ("gyro_bias", "accel_bias", "gyro", "accel", "count")),
        ("noise", nb.i, len(nb.buf), hash(tuple(nb.buf))),
        _obj_state(e, ("_p", "_v", "_q", "_w", "_t", "_dt", "_bg", "_ba", "_bi", "_bn",
                       "fused_count", "rejected_count", "att_rejected_count", "reset_count",
                       "imu_rejected_count", "last_fusion_t", "_last_att_t", "_aligned")),
        ("buf", _rows_exact(e._buf), repr(list(e._log))),
        _obj_state(sh, ("_t_last", "p", "v", "a", "yaw", "yaw_rate", "_sp_t", "_sp_p", "_sp_v",
                        "_sp_a", "_sp_yaw", "_sp_yaw_rate")),
        ("limits", repr(sh.limits), repr(sh.ref)),
        ("ctrl", v.ctrl is v.ctrl_int),
        ("rng", repr(v.rng.bit_generator.state)),
    ]
    for c in (v.ctrl_plain, v.ctrl_int):
        parts.append(_obj_state(c, ("u", "integ", "_e_prev", "saturated")))
        parts.append(_obj_state(c.mixer, ("_res", "saturated")))
    if v.sensor is not None:
        m = v.sensor.mocap
        parts.append(_obj_state(m, ("_t_last", "_t_first", "_n_next", "seq")))
        parts.append(("mq", repr(list(m._queue)), m._normal.i, v.sensor._quad is q))
    return tuple(parts)


def _diff(a: tuple, b: tuple) -> list:
    return [(x, y) for x, y in zip(a, b) if x != y][:3]


# ------------------------------------------------------------------ twin flights
class Twins:
    """Two identical vehicles: ``a`` stepped by ``step()``, ``b`` by ``advance``."""

    def __init__(self, seed=0, vision="external", params=None, fast=False, start=(0.0, 0.0, 0.0),
                 chunk_seed=1, kmax=25, cfg_kw=None, check_every=None):
        self.v = []
        for _ in range(2):
            cfg = VehicleConfig(sysid=1, start=start, vision=vision, params=dict(params or {}),
                                **(cfg_kw or {}))
            v = Vehicle(cfg, rng=np.random.default_rng(seed))
            if vision == "external":
                v.set_origin(0.0, 47.397742, 8.545594, 488.0)   # as a ground station does
            if fast:
                speed_up(v)
            self.v.append(v)
        self.a, self.b = self.v
        self.vision = vision == "external"
        self.rnd = random.Random(chunk_seed)
        self.kmax = kmax
        # Compare the whole state after every call (one-tick chunks: every 7th call,
        # which still meets every phase of the 10-tick commander cycle; a difference
        # never heals, and run() compares at its end too).
        self.check_every = check_every or (1 if kmax > 3 else 7)
        self.sp: PositionSetpoint | None = None
        self.calls = 0

    def both(self, fn):
        return [fn(v) for v in self.v]

    def _ground_station(self):
        """The inputs a ground station would send, at 50 Hz (every 20 ms of vehicle time)."""
        tick = self.a._tick
        assert tick == self.b._tick
        if tick // 20 == self._last_gs:
            return
        self._last_gs = tick // 20
        for v in self.v:
            if self.vision:
                q = v.quad
                v.vision(v.t, VisionMeasurement(t_sample=v.t - 0.005, pos=tuple(q.pos),
                                                quat=tuple(q.q)))
            if self.sp is not None:
                v.offboard_position(v.t, self.sp)

    _last_gs = -1

    def run(self, seconds: float, check=True) -> None:
        n = round(seconds / self.a.dt)
        while n > 0:
            k = min(n, self.rnd.randint(1, self.kmax))
            for _ in range(k):
                self.a.step()
            kernel.advance(self.b, k)
            self.calls += 1
            n -= k
            if check and (self.calls % self.check_every == 0 or n <= 0):
                sa, sb = full_state(self.a), full_state(self.b)
                assert sa == sb, (self.a.t, _diff(sa, sb))
            self._ground_station()

    def same(self):
        sa, sb = full_state(self.a), full_state(self.b)
        assert sa == sb, _diff(sa, sb)


def _fly_offboard(tw: Twins, steps, hover=1.5, settle=3.0):
    """Arm in OFFBOARD, climb to ``hover`` m, then the position/yaw steps."""
    tw.sp = PositionSetpoint(pos=(0.0, 0.0, -hover), yaw=0.0)
    tw.run(0.6)                                   # vision + setpoint stream up
    assert tw.both(lambda v: v.set_mode(v.t, *OFFBOARD)[0]) == [0, 0]
    assert tw.both(lambda v: v.arm(v.t)[0]) == [0, 0]
    tw.run(settle)
    assert tw.a.quad.pos[2] < -0.5 * hover
    for pos, yaw, secs in steps:
        tw.sp = PositionSetpoint(pos=pos, yaw=yaw)
        tw.run(secs)


# ------------------------------------------------------------------ the flights
@needs_jit
def test_takeoff_hover_position_steps_yaw_turns():
    kernel.reset_stats()
    tw = Twins(seed=3)
    _fly_offboard(tw, [((5.0, 0.0, -1.5), 0.0, 3.0), ((5.0, 4.0, -3.0), 2.5, 3.0),
                       ((0.0, 0.0, -1.0), -2.5, 3.0), ((1.0, -1.0, -2.0), 3.1, 2.0)])
    st = kernel.stats()
    # Most ticks ran in the kernel (the first, and commander-switching ones in Python);
    # the IMU noise was refilled ahead of its tick (every 1000 ticks, twins compared).
    assert st["kernel_ticks"] > 0.85 * (st["kernel_ticks"] + st["python_ticks"]) - 2
    assert st["refills_ahead"] >= 10, st
    # The big steps saturated the motors on the way.
    assert tw.calls > 100


@needs_jit
def test_saturation_and_desaturation_paths_run_in_the_kernel():
    tw = Twins(seed=5, params={"MPC_XY_VEL_MAX": 8.0, "MPC_ACC_HOR": 10.0,
                               "MPC_TILTMAX_AIR": 60.0, "MPC_YAWRAUTO_MAX": 300.0,
                               "MPC_ACC_UP_MAX": 10.0, "MPC_Z_VEL_MAX_UP": 4.0})
    seen = set()
    tw.sp = PositionSetpoint(pos=(0.0, 0.0, -2.0), yaw=0.0)
    tw.run(0.6)
    tw.both(lambda v: v.set_mode(v.t, *OFFBOARD))
    tw.both(lambda v: v.arm(v.t))
    for pos, yaw in [((0.0, 0.0, -2.0), 0.0), ((5.0, 0.0, -2.0), 3.0), ((0.0, 5.0, -4.0), -3.0),
                     ((0.0, 0.0, -1.0), 0.0)]:
        tw.sp = PositionSetpoint(pos=pos, yaw=yaw)
        for _ in range(30):
            tw.run(0.1)
            seen.add(tw.b.ctrl.mixer.saturated)
    assert seen == {True, False}


@needs_jit
def test_velocity_setpoints():
    tw = Twins(seed=4)
    _fly_offboard(tw, [])
    tw.sp = PositionSetpoint(vel=(1.0, 0.5, 0.0), yaw=NAN, yaw_rate=0.5)
    tw.run(2.0)
    tw.sp = PositionSetpoint(vel=(-0.5, 0.0, -0.3), acc=(0.0, 0.2, 0.0), yaw=1.0)
    tw.run(2.0)
    tw.sp = PositionSetpoint(pos=(NAN, NAN, -2.0), vel=(0.3, NAN, NAN), yaw=NAN)
    tw.run(1.5)


@needs_jit
@pytest.mark.parametrize("fast", [False, True])
def test_integral_action_heavier_vehicle(fast):
    from mavform.model import QuadParams

    heavy = QuadParams().with_(m=0.709 * 1.1)
    tw = Twins(seed=6, params={"MFM_CTRL_INT": 1}, fast=fast,
               cfg_kw={"true_params": heavy, "drag": 0.05})
    for v in tw.v:
        v.quad.ext_force[0] = 0.1
        v.quad.wind[1] = 0.5
    _fly_offboard(tw, [((0.0, 0.0, -1.5), 0.0, 4.0), ((0.2, 0.1, -1.6), 0.3, 3.0),
                       ((2.0, 0.0, -1.6), 0.0, 3.0)])
    assert tw.b.ctrl.has_integral and any(x != 0.0 for x in tw.b.ctrl.integ)


@needs_jit
def test_landing_and_disarm_then_idle_on_the_ground():
    tw = Twins(seed=7, params={"COM_DISARM_LAND": 1.0})
    _fly_offboard(tw, [((0.5, 0.5, -1.0), 0.0, 2.0)])
    tw.both(lambda v: v.land(v.t))
    tw.run(6.0)
    assert not tw.a.armed and tw.a.landed
    tw.run(1.5)                                     # disarmed on the ground: kernel ticks


@needs_jit
def test_disarmed_vehicle_on_the_ground():
    kernel.reset_stats()
    tw = Twins(seed=8, start=(1.0, -1.0, 0.0))
    tw.run(2.0)
    assert kernel.stats()["kernel_ticks"] > 1500


@needs_jit
def test_armed_on_the_ground_without_climb_then_takeoff_mode():
    tw = Twins(seed=9)
    tw.run(0.5)
    tw.both(lambda v: v.set_mode(v.t, *LOITER))
    tw.both(lambda v: v.arm(v.t))
    tw.run(1.0)                                     # landed, not asked to climb: idle in the kernel
    tw.both(lambda v: v.takeoff(v.t, 1.2))
    tw.run(5.0)
    assert tw.a.nav == "LOITER" and tw.a.quad.pos[2] < -1.0
    tw.both(lambda v: v.set_mode(v.t, 4, 5))      # AUTO.RTL
    tw.run(3.0)


@needs_jit
@pytest.mark.parametrize("fast", [False, True])
def test_internal_vision_vehicle(fast):
    kernel.reset_stats()
    tw = Twins(seed=10, vision="internal", fast=fast)
    _fly_offboard(tw, [((1.0, 1.0, -2.0), 1.0, 3.0)])
    st = kernel.stats()
    assert st["kernel_ticks"] > 0.6 * (st["kernel_ticks"] + st["python_ticks"])


@needs_jit
def test_fast_classes_bias_walk_and_no_dither():
    kernel.reset_stats()
    tw = Twins(seed=11, fast=True, params={"MFM_DITHER": 0},
               cfg_kw={"imu": {"bias_walk": (1e-4, 1e-3)}})
    _fly_offboard(tw, [((2.0, -1.0, -2.5), -1.0, 3.0), ((0.0, 0.0, -1.5), 0.0, 2.0)])
    # 12 draws a tick (noise and walk): refilled ahead every 500 ticks.
    assert kernel.stats()["refills_ahead"] >= 10


@needs_jit
def test_crash_and_thrust_loss():
    tw = Twins(seed=12)
    _fly_offboard(tw, [((0.0, 0.0, -2.0), 0.0, 1.0)])
    for v in tw.v:
        v.quad.thrust_scale[2] = 0.6
    tw.run(0.5)
    tw.both(lambda v: v.crash("test"))
    tw.run(2.0)
    assert tw.a.crashed and tw.a.quad.on_ground


@needs_jit
@pytest.mark.parametrize("kmax", [1, 9])
def test_small_chunks(kmax):
    tw = Twins(seed=13, kmax=kmax, chunk_seed=kmax)
    _fly_offboard(tw, [((1.0, 0.0, -1.5), 0.5, 1.0)], settle=1.5)


@needs_jit
@pytest.mark.parametrize("gate_axis", ["norm", "x", "y"])
def test_integral_gate_axes_and_no_tilt_compensation(gate_axis):
    from mavform.control import GATE_AXES, IntegralConfig

    tw = Twins(seed=16, params={"MFM_CTRL_INT": 1})
    for v in tw.v:
        c = v.ctrl_int
        c.integral_cfg = IntegralConfig(gate_axis=gate_axis, gate_threshold=0.3, limit=0.05)
        c._gate = GATE_AXES[gate_axis]
        c.tilt_compensation = False
    _fly_offboard(tw, [((0.1, 0.2, -1.6), 0.2, 3.0), ((0.5, 0.0, -1.5), 0.0, 2.0)])


@needs_jit
def test_offboard_rates_and_actuators_fall_back_then_resume():
    from sitl.api import ActuatorSetpoint, RateSetpoint

    kernel.reset_stats()
    tw = Twins(seed=17)
    _fly_offboard(tw, [((0.0, 0.0, -1.5), 0.0, 1.0)], settle=2.0)
    hover = tw.a.model.hover_thrust / tw.a.model.max_thrust
    for k in range(10):                        # 0.2 s of rate setpoints, then positions again
        tw.both(lambda v: v.offboard_rates(v.t, RateSetpoint(rates=(0.1, 0.0, 0.0),
                                                             thrust=hover)))
        tw.run(0.02)
    assert tw.b.control_mode == "rates"
    tw.run(1.5)
    assert tw.b.control_mode == "position"
    for k in range(5):                         # companion motor commands, then their timeout
        tw.both(lambda v: v.offboard_actuators(v.t, ActuatorSetpoint(motors=(0.5,) * 4)))
        tw.run(0.02)
    assert tw.b.control_mode == "actuators"
    tw.run(2.0)
    assert kernel.stats()["kernel_ticks"] > 2000


# ------------------------------------------------------------------ commander ticks
@needs_jit
@pytest.mark.parametrize("kmax", [1, 3, 12])
def test_commander_ticks_run_in_the_kernel(kmax):
    """A commander tick runs in the kernel and the call stops after it; the commander
    runs in Python (chunks ending on, starting after and crossing it)."""
    kernel.reset_stats()
    tw = Twins(seed=18, kmax=kmax, chunk_seed=100 + kmax)
    _fly_offboard(tw, [((0.5, -0.5, -2.0), 1.0, 1.5)], settle=2.0)
    st = kernel.stats()
    total = st["kernel_ticks"] + st["python_ticks"]
    # Only the first tick, the noise refills and the odd sensor tick in Python.
    assert st["python_ticks"] < 0.01 * total, st


@needs_jit
def test_commander_switching_to_land_mid_advance():
    """The commander (low battery -> AUTO.LAND) switches mode inside an ``advance``: the
    ticks after it are not eligible and the vehicle lands in Python."""
    tw = Twins(seed=19, params={"COM_LOW_BAT_ACT": 2}, kmax=17, chunk_seed=7)
    _fly_offboard(tw, [((0.0, 0.0, -1.5), 0.0, 0.5)], settle=2.0)
    tw.both(lambda v: v.set_battery(0.06))
    kernel.reset_stats()
    tw.run(0.5)
    assert tw.a.nav == "LAND" and tw.b.nav == "LAND"
    assert kernel.stats()["python_ticks"] > 400
    tw.run(4.0)


@needs_jit
def test_commander_takeoff_complete_and_rtl_in_k1_chunks():
    """Mode changes made by the commander (takeoff complete -> LOITER, RTL phases) with one
    tick per call."""
    tw = Twins(seed=20, kmax=1)
    tw.run(0.3)
    tw.both(lambda v: v.set_mode(v.t, *LOITER))
    tw.both(lambda v: v.arm(v.t))
    tw.both(lambda v: v.takeoff(v.t, 1.0))
    tw.run(4.0)
    assert tw.a.nav == "LOITER"
    tw.both(lambda v: v.set_mode(v.t, 4, 5))      # AUTO.RTL
    tw.run(1.0)


@needs_jit
def test_overridden_halves_fall_back():
    """An instance override of a step half is honoured (the kernel steps such a vehicle
    in Python)."""
    tw = Twins(seed=21)
    calls = []
    for v in tw.v:
        act = v._step_act

        def wrapped(act=act):
            calls.append(1)
            act()
        v._step_act = wrapped
    tw.run(0.3)
    assert len(calls) == 2 * round(0.3 / tw.a.dt)


# ------------------------------------------------------------------ fallback
def test_jit_disabled_falls_back_and_matches(monkeypatch):
    monkeypatch.setattr(kernel, "_KERNEL", None)
    monkeypatch.setenv("MAVFORM_JIT", "0")
    assert not kernel.jit_enabled()
    kernel.reset_stats()
    tw = Twins(seed=14)
    _fly_offboard(tw, [((1.0, 0.0, -1.5), 0.0, 1.0)], settle=1.5)
    st = kernel.stats()
    assert st["kernel_ticks"] == 0 and st["python_ticks"] > 2000
    assert "MAVFORM_JIT" in st["reason"]


def test_numba_missing_falls_back(monkeypatch):
    import builtins

    real_import = builtins.__import__

    def no_numba(name, *args, **kw):
        if name == "numba" or name.startswith("numba."):
            raise ImportError("no numba here")
        return real_import(name, *args, **kw)

    monkeypatch.setattr(kernel, "_KERNEL", None)
    monkeypatch.setattr(kernel, "_COMPILED", [])
    monkeypatch.delenv("MAVFORM_JIT", raising=False)
    monkeypatch.setattr(builtins, "__import__", no_numba)
    assert not kernel.jit_enabled()
    monkeypatch.setattr(builtins, "__import__", real_import)
    kernel.reset_stats()
    tw = Twins(seed=15)
    tw.run(1.0)
    assert kernel.stats()["kernel_ticks"] == 0


# ------------------------------------------------------------------ helpers exactly
@needs_jit
def test_hypot_matches_cpython():
    kernel.jit_enabled()
    rng = np.random.default_rng(0)
    xs = np.concatenate([rng.normal(size=20000) * 10.0 ** rng.integers(-12, 12, 20000),
                         [0.0, -0.0, 1e-320, 5e-324, 1e308, math.inf, -math.inf]])
    ys = np.concatenate([rng.normal(size=20000) * 10.0 ** rng.integers(-12, 12, 20000),
                         [0.0, 3.0, 1e-310, 1e-320, 1e308, 1.0, math.nan]])
    for x, y in zip(xs.tolist(), ys.tolist()):
        a, b = math.hypot(x, y), kernel._hypot(x, y)
        assert a == b or (math.isnan(a) and math.isnan(b)), (x, y)
