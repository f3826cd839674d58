import math

import numpy as np
import pytest

from mavform.core.model import QuadParams
from mavform.flight.control import LQRController, design_gains
from mavform.flight.shaping import ReferenceShaper, ShapingLimits
from sitl.dynamics import Quad

DT = 0.001


def run(shaper, seconds, t0=0.0):
    out = []
    for k in range(int(seconds / DT)):
        r = shaper.step(t0 + (k + 1) * DT, DT)
        out.append((*r.pos, *r.vel, *r.acc, r.yaw))
    return np.array(out)


def test_jump_is_flown_within_limits_and_reached_without_overshoot():
    lim = ShapingLimits(vel_xy=2.0, acc_xy=2.0)
    s = ReferenceShaper(lim)
    s.reset((0, 0, -1))
    s.set_target(0.0, (5, 0, -1.5), None, None, math.pi, None)
    r = run(s, 8.0)
    speed_xy = np.hypot(r[:, 3], r[:, 4])
    assert speed_xy.max() <= 2.0 + 1e-9
    assert np.hypot(r[:, 6], r[:, 7]).max() <= 2.0 + 1e-9
    assert r[:, 0].max() < 5.0 + 0.01            # no overshoot
    assert r[-1, :3] == pytest.approx([5, 0, -1.5], abs=1e-3)
    assert abs(abs(r[-1, 9]) - math.pi) < 1e-3
    # Continuous: no step in position larger than vmax * dt.
    assert np.abs(np.diff(r[:, 0])).max() <= 2.0 * DT + 1e-9


def test_consistent_trajectory_passes_through_unchanged():
    """A setpoint stream whose position, velocity and acceleration agree is not delayed."""
    s = ReferenceShaper()
    w = 0.5
    s.reset((1.0, 0.0, -1.0), (0.0, 0.5, 0.0))
    errs = []
    for k in range(5000):
        t = k * DT
        if k % 20 == 0:  # 50 Hz setpoints
            s.set_target(t, (math.cos(w * t), math.sin(w * t), -1.0),
                         (-w * math.sin(w * t), w * math.cos(w * t), 0.0),
                         (-w * w * math.cos(w * t), -w * w * math.sin(w * t), 0.0), 0.0, None)
        r = s.step(t + DT, DT)
        tt = t + DT
        errs.append(math.hypot(r.pos[0] - math.cos(w * tt), r.pos[1] - math.sin(w * tt)))
    assert max(errs) < 1e-3


def test_velocity_control_and_yaw_short_way():
    s = ReferenceShaper(ShapingLimits(vel_down=1.0, yaw_rate=math.radians(60)))
    s.reset((0, 0, -2), yaw=math.radians(170))
    s.set_target(0.0, None, (0, 0, 1.0), None, math.radians(-170), None)
    r = run(s, 2.0)
    assert r[-1, 5] == pytest.approx(1.0, abs=1e-4)
    yaw = np.degrees(r[:, 9])
    # From +170 to -170 through 180: |yaw| never drops below 170.
    assert np.all(np.abs(yaw) >= 170 - 1e-6)


def test_lqr_flies_a_shaped_5m_jump_with_180_yaw():
    p = QuadParams()
    c = LQRController(design_gains(p))
    q = Quad(p)
    q.set_hover((0, 0, -1))
    s = ReferenceShaper()
    s.reset((0, 0, -1))
    s.set_target(0.0, (5, 0, -1.5), None, None, math.pi, None)
    worst_tilt = 0.0
    for k in range(8000):
        ref = s.step((k + 1) * DT, DT)
        mu = c.step(q.state, ref)
        q.step(c.mixer.sigma_of(mu))
        worst_tilt = max(worst_tilt, abs(q.state[4]), abs(q.state[5]))
    assert np.abs(np.array(q.state[:3]) - [5, 0, -1.5]).max() < 0.01
    assert worst_tilt < math.radians(35)


def station_circle(w: float, steps: int):
    """A ground station shaping a 1 m circle at ``w`` rad/s at its own 50 Hz (set the
    target, then step 20 ms): yields (t, the shaped reference)."""
    s = ReferenceShaper()
    s.reset((1.0, 0.0, -1.0), (0.0, w, 0.0))
    for k in range(1, steps):
        t = k * 0.02
        c, sn = math.cos(w * t), math.sin(w * t)
        s.set_target(t, (c, sn, -1.0), (-w * sn, w * c, 0.0), (-w * w * c, -w * w * sn, 0.0),
                     0.0, None)
        yield t, s.step(t, 0.02)


def test_a_station_rate_stream_passes_on_time():
    """A consistent trajectory shaped at the station's 50 Hz comes out at the station's
    time, not one cycle early or late (the target is taken at the start of the step,
    where the state is)."""
    w = 0.8
    errs = [math.hypot(r.pos[0] - math.cos(w * t), r.pos[1] - math.sin(w * t))
            for t, r in station_circle(w, 500)]
    # Measured 0.38 mm at 0.8 m/s; with the target taken at the step's end it was
    # 16 mm: the reference one cycle (v dt) ahead.
    assert max(errs[50:]) < 1e-3, max(errs[50:])


def test_the_jerk_of_a_smooth_stream_is_fed_forward_and_noise_is_not():
    """MAVLink setpoints carry no jerk: the shaper takes it from the acceleration
    stream, limited (minmod over the last differences) so that a smooth trajectory's
    jerk passes and a filtered estimate's white acceleration noise does not."""
    w = 1.0
    err, jerks = [], []
    for t, r in station_circle(w, 800):
        if t > 0.2:
            true = np.array([w ** 3 * math.sin(w * t), -w ** 3 * math.cos(w * t), 0.0])
            err.append(np.linalg.norm(np.array(r.jerk) - true))
            jerks.append(np.linalg.norm(true))
    # The limiter takes the smallest of the last five differences: up to four periods
    # (0.08 s) of lag where the jerk grows, 8 % of it on a 1 rad/s curve.
    assert np.median(err) < 0.08 * np.median(jerks) and np.percentile(err, 90) < 0.1
    rng = np.random.default_rng(1)
    s = ReferenceShaper()
    s.reset((0.0, 0.0, -1.0))
    noisy = []
    for k in range(1, 3000):
        t = k * 0.02
        s.set_target(t, (0.0, 0.0, -1.0), (0.0, 0.0, 0.0), tuple(rng.normal(0.0, 0.07, 3)),
                     0.0, None)
        noisy.append(np.array(s.step(t, 0.02).jerk))
    raw = 0.07 * math.sqrt(2) / 0.02                     # 4.9 m/s^3: the plain difference
    rms = float(np.sqrt(np.mean(np.square(noisy))))
    assert rms < 0.1 * raw, rms
