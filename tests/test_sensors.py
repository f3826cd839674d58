import math

import numpy as np
import pytest

from mavform.core.model import QuadParams
from mavform.core.rotations import quat_from_euler, quat_mul
from sitl.api import VisionMeasurement
from sitl.dynamics import Quad
from sitl.sensors import Imu, MocapSystem, PositionSensor

P = QuadParams()
G = P.g


def hovering(pos=(0.5, 0.5, -1.0), yaw=0.0):
    q = Quad(P)
    q.set_hover(pos, yaw)
    return q


def angle_between(q1, q2):
    """Rotation vector (rad) taking q2 to q1, body frame: q1 = q2 * exp(r)."""
    w, x, y, z = quat_mul((q2[0], -q2[1], -q2[2], -q2[3]), q1)
    if w < 0:
        w, x, y, z = -w, -x, -y, -z
    n = math.sqrt(x * x + y * y + z * z)
    k = 2.0 * math.atan2(n, w) / n if n > 1e-15 else 2.0
    return np.array([k * x, k * y, k * z])


# ------------------------------------------------------------------------------ IMU
def test_imu_at_rest_reads_gravity_plus_bias_with_the_set_noise():
    quad = hovering()
    imu = Imu(np.random.default_rng(7), gyro_noise=0.004, accel_noise=0.03,
              gyro_bias=(0.002, -0.003, 0.001), accel_bias=(0.05, -0.04, 0.03))
    s = quad.params.hover_sigma
    n = 20000
    g = np.empty((n, 3))
    a = np.empty((n, 3))
    for k in range(n):
        g[k], a[k] = imu.sample(quad)
        quad.step([s] * 4)
    assert quad.specific_force == pytest.approx([0.0, 0.0, -G], abs=1e-9)
    se_g, se_a = 0.004 / math.sqrt(n), 0.03 / math.sqrt(n)
    assert np.abs(g.mean(0) - [0.002, -0.003, 0.001]).max() < 5 * se_g
    assert np.abs(a.mean(0) - [0.05, -0.04, 0.03 - G]).max() < 5 * se_a
    assert np.all(np.abs(g.std(0) / 0.004 - 1) < 0.1)
    assert np.all(np.abs(a.std(0) / 0.03 - 1) < 0.1)
    # The last sample is kept.
    assert imu.gyro == tuple(g[-1]) and imu.accel == tuple(a[-1])
    assert imu.count == n


def test_imu_reads_true_rates_and_specific_force_in_body_frame():
    quad = hovering()
    quad.omega = [0.3, -0.2, 0.1]
    quad.specific_force = [1.0, 2.0, -12.0]
    imu = Imu(np.random.default_rng(0), gyro_noise=0.0, accel_noise=0.0,
              gyro_bias=(0.0, 0.0, 0.0), accel_bias=(0.1, 0.0, 0.0))
    g, a = imu.sample(quad)
    assert g == pytest.approx((0.3, -0.2, 0.1), abs=1e-15)
    assert a == pytest.approx((1.1, 2.0, -12.0), abs=1e-15)


def test_imu_same_seed_same_samples_other_seed_differs():
    quad = hovering()

    def run(seed):
        imu = Imu(np.random.default_rng(seed))
        return [imu.sample(quad) for _ in range(5000)], imu.gyro_bias.tolist(), imu.accel_bias.tolist()

    a, b, c = run(3), run(3), run(4)
    assert a == b
    assert a[0] != c[0] and a[1] != c[1]


def test_imu_turn_on_biases_have_the_set_sigma():
    bg, ba = [], []
    for seed in range(400):
        imu = Imu(np.random.default_rng(seed), gyro_bias=0.003, accel_bias=0.05)
        bg.append(imu.gyro_bias)
        ba.append(imu.accel_bias)
    assert abs(np.std(bg) / 0.003 - 1) < 0.1
    assert abs(np.std(ba) / 0.05 - 1) < 0.1
    assert abs(np.mean(bg)) < 4 * 0.003 / math.sqrt(1200)


def test_imu_bias_random_walk_grows_as_sqrt_time():
    quad = hovering()
    walk_g, walk_a = 1e-3, 2e-2
    ends_g, ends_a = [], []
    for seed in range(150):
        imu = Imu(np.random.default_rng(seed), gyro_bias=(0, 0, 0), accel_bias=(0, 0, 0),
                  bias_walk=(walk_g, walk_a))
        for _ in range(1000):               # 1 s at 1 kHz
            imu.sample(quad)
        ends_g.append(imu.gyro_bias)
        ends_a.append(imu.accel_bias)
    # After 1 s, sigma = walk * sqrt(1 s); 450 values: 10 % is ~3 standard errors.
    assert abs(np.std(ends_g) / walk_g - 1) < 0.1
    assert abs(np.std(ends_a) / walk_a - 1) < 0.1
    # Without a walk the biases stay put.
    imu = Imu(np.random.default_rng(0))
    b0 = list(imu.gyro_bias)
    for _ in range(100):
        imu.sample(quad)
    assert imu.gyro_bias.tolist() == b0


@pytest.mark.parametrize("kw,field", [
    ({"gyro_noise": -1.0}, "gyro_noise"),
    ({"accel_noise": float("nan")}, "accel_noise"),
    ({"gyro_bias": (0.0, 0.0)}, "gyro_bias"),
    ({"accel_bias": -0.1}, "accel_bias"),
    ({"bias_walk": 0.1}, "bias_walk"),
    ({"rate_hz": 0.0}, "rate_hz"),
])
def test_imu_bad_config_names_the_field(kw, field):
    with pytest.raises(ValueError, match=field):
        Imu(np.random.default_rng(0), **kw)
    with pytest.raises(ValueError, match="rng"):
        Imu(42)


# ---------------------------------------------------------------------------- MOCAP
def static_body(pos=(0.5, 0.5, -1.0), quat=(1.0, 0.0, 0.0, 0.0)):
    return lambda: (pos, quat)


def run_mocap(mocap, seconds, t0=0.0, dt=0.001, each=None):
    frames = []
    for k in range(round(seconds / dt) + 1):
        t = t0 + k * dt
        if each is not None:
            each(t)
        frames.extend(mocap.step(t))
    return frames


def test_mocap_rate_latency_and_stamps():
    m = MocapSystem(np.random.default_rng(1))
    m.add_body(1, static_body())
    m.add_body(2, static_body((-0.5, 0.5, -1.0)))
    frames = run_mocap(m, 10.0)
    assert len(frames) == 500                      # 50 Hz over 10 s
    tc = np.array([f.t_capture for f in frames])
    tr = np.array([f.t_received for f in frames])
    assert np.allclose(np.diff(tc), 0.02, atol=1e-9)
    assert np.allclose(tr - tc, 0.010, atol=1e-9)  # released exactly latency later
    assert [f.seq for f in frames] == list(range(500))
    assert all(set(f.bodies) == {1, 2} for f in frames)
    # Another latency, another rate.
    m = MocapSystem(np.random.default_rng(1), rate_hz=100.0, latency=0.035)
    m.add_body(1, static_body())
    frames = run_mocap(m, 2.0)
    tc = np.array([f.t_capture for f in frames])
    tr = np.array([f.t_received for f in frames])
    assert len(frames) == 197                      # captures up to 1.965 s are out by 2 s
    assert np.allclose(tr - tc, 0.035, atol=1e-9)


def test_mocap_noise_has_the_set_sigma():
    q_true = quat_from_euler(0.7, 0.1, -0.2)
    m = MocapSystem(np.random.default_rng(2), pos_noise=0.0005, att_noise_deg=0.1)
    m.add_body(1, static_body((0.5, 0.5, -1.0), q_true))
    frames = run_mocap(m, 40.0)
    pos = np.array([f.bodies[1].pos for f in frames])
    err = pos - [0.5, 0.5, -1.0]
    assert np.abs(err.mean(0)).max() < 4 * 0.0005 / math.sqrt(len(frames))
    assert np.all(np.abs(err.std(0) / 0.0005 - 1) < 0.1)
    att = np.array([angle_between(f.bodies[1].quat, q_true) for f in frames])
    assert np.all(np.abs(att.std(0) / math.radians(0.1) - 1) < 0.1)
    assert all(f.bodies[1].is_valid() for f in frames)


def test_mocap_body_outside_the_volume_is_not_tracked():
    m = MocapSystem(np.random.default_rng(3))
    m.add_body(1, static_body((3.0, 0.0, -1.0)))      # x beyond 2.5 m
    m.add_body(2, static_body((0.0, 0.0, -3.5)))      # above the 3 m ceiling
    pos = [2.4, 0.0, -1.0]
    m.add_body(3, lambda: (pos, (1.0, 0.0, 0.0, 0.0)))
    frames = run_mocap(m, 1.0, each=lambda t: pos.__setitem__(0, 2.4 if t < 0.5 else 2.6))
    for f in frames:
        for bid in (1, 2):
            b = f.bodies[bid]
            assert not b.tracked and f.body(bid) is None
            assert all(math.isnan(v) for v in b.pos)  # never tracked: no stale pose
    inside = [f.bodies[3] for f in frames if f.t_capture < 0.5]
    outside = [f.bodies[3] for f in frames if f.t_capture > 0.5]
    assert inside and outside
    assert all(b.tracked for b in inside)
    assert all(not b.tracked for b in outside)
    assert all(b.pos == inside[-1].pos for b in outside)   # stale: the last tracked pose
    # No volume: tracked anywhere.
    m = MocapSystem(np.random.default_rng(3), volume=None)
    m.add_body(1, static_body((30.0, 0.0, -1.0)))
    assert all(f.bodies[1].tracked for f in run_mocap(m, 0.2))


def test_mocap_dropout_probability_is_honoured():
    m = MocapSystem(np.random.default_rng(4), dropout=0.3)
    m.add_body(1, static_body())
    m.add_body(2, static_body((0.0, 0.0, -1.0)))
    frames = run_mocap(m, 30.0)
    lost = [not f.bodies[i].tracked for f in frames for i in (1, 2)]
    n = len(lost)
    assert n == 3000
    sd = math.sqrt(0.3 * 0.7 / n)
    assert abs(np.mean(lost) - 0.3) < 4 * sd
    m0 = MocapSystem(np.random.default_rng(4))
    m0.add_body(1, static_body())
    assert all(f.bodies[1].tracked for f in run_mocap(m0, 5.0))


def test_mocap_same_seed_same_frames():
    def frames(seed):
        m = MocapSystem(np.random.default_rng(seed), dropout=0.1)
        m.add_body(1, static_body())
        return [(f.t_capture, f.bodies[1]) for f in run_mocap(m, 1.0)]

    assert frames(5) == frames(5)
    assert frames(5) != frames(6)


def moving_pair():
    """Two bodies moving at 1 m/s in x; returns (mocap, clock dict)."""
    clock = {"t": 0.0}
    m = MocapSystem(np.random.default_rng(8), volume=None)
    m.add_body(1, lambda: ((clock["t"], 0.0, -1.0), (1.0, 0.0, 0.0, 0.0)))
    m.add_body(2, lambda: ((clock["t"] - 1.0, 0.0, -1.0), (1.0, 0.0, 0.0, 0.0)))
    return m, clock


def step_to(m, clock, t_end, dt=0.001):
    out = []
    while clock["t"] < t_end - 1e-9:
        clock["t"] = round(clock["t"] + dt, 9)
        out.extend(m.step(clock["t"]))
    return out


def test_mocap_freeze_repeats_the_last_pose_until_released():
    m, clock = moving_pair()
    before = step_to(m, clock, 1.0)
    m.freeze(1, until=2.0)
    frozen = [f for f in step_to(m, clock, 3.0) if f.t_capture < 2.0 - 1e-9]
    after = [f for f in step_to(m, clock, 4.0) if f.t_capture > 2.0]
    poses = {f.bodies[1].pos for f in frozen}
    assert len(poses) == 1 and all(f.bodies[1].tracked for f in frozen)
    # The frozen pose is the last report before the freeze (captured at 0.981 s).
    assert before[-1].t_capture == pytest.approx(0.981)
    assert next(iter(poses)) == before[-1].bodies[1].pos
    # Body 2 keeps moving meanwhile; body 1 moves again after `until`.
    assert len({f.bodies[2].pos for f in frozen}) == len(frozen)
    assert all(abs(f.bodies[1].pos[0] - f.t_capture) < 0.003 for f in after)
    # until=None: for good.
    m.freeze(2)
    later = step_to(m, clock, 6.0)
    assert len({f.bodies[2].pos for f in later if f.t_capture > 4.0}) == 1


def test_mocap_drop_omits_the_body():
    m, clock = moving_pair()
    step_to(m, clock, 1.0)
    m.drop(2, until=1.5)
    fr = step_to(m, clock, 2.0)
    during = [f for f in fr if f.t_capture < 1.5 - 1e-9]
    after = [f for f in fr if f.t_capture >= 1.5]
    assert during and all(2 not in f.bodies and 1 in f.bodies for f in during)
    assert after and all(2 in f.bodies and f.bodies[2].tracked for f in after)
    m.drop(1)
    assert all(1 not in f.bodies for f in step_to(m, clock, 5.0)[2:])


def test_mocap_jump_offsets_the_reported_position():
    m, clock = moving_pair()
    step_to(m, clock, 1.0)
    m.jump(1, (0.0, 0.3, -0.2))
    fr = step_to(m, clock, 2.0)[1:]            # frames captured after the jump
    for f in fr:
        b = f.bodies[1]
        assert b.pos[0] == pytest.approx(f.t_capture, abs=0.003)
        assert b.pos[1] == pytest.approx(0.3, abs=0.003)
        assert b.pos[2] == pytest.approx(-1.2, abs=0.003)
        assert f.bodies[2].pos[1] == pytest.approx(0.0, abs=0.003)   # only body 1
    m.jump(1, (0.0, -0.3, 0.2))               # cumulative: back to truth
    fr = step_to(m, clock, 3.0)[1:]
    assert all(abs(f.bodies[1].pos[1]) < 0.003 for f in fr)


def test_mocap_swap_exchanges_ids_and_swaps_back():
    m, clock = moving_pair()
    step_to(m, clock, 1.0)
    m.swap(1, 2)
    fr = step_to(m, clock, 2.0)[1:]
    for f in fr:
        assert f.bodies[1].pos[0] == pytest.approx(f.t_capture - 1.0, abs=0.003)
        assert f.bodies[2].pos[0] == pytest.approx(f.t_capture, abs=0.003)
        assert f.bodies[1].id == 1 and f.bodies[2].id == 2
    m.swap(2, 1)
    fr = step_to(m, clock, 3.0)[1:]
    assert all(f.bodies[1].pos[0] == pytest.approx(f.t_capture, abs=0.003) for f in fr)
    # clear() removes every fault at once.
    m.swap(1, 2)
    m.jump(1, (1.0, 0.0, 0.0))
    m.drop(2)
    m.clear()
    fr = step_to(m, clock, 4.0)[1:]
    assert all(f.bodies[1].pos[0] == pytest.approx(f.t_capture, abs=0.003) for f in fr)
    assert all(f.bodies[2].pos[0] == pytest.approx(f.t_capture - 1, abs=0.003) for f in fr)


def test_mocap_faults_are_applied_at_capture_not_to_frames_in_flight():
    m = MocapSystem(np.random.default_rng(0), latency=0.05)
    m.add_body(1, static_body())
    run_mocap(m, 0.1)                  # captures at 0.06, 0.08, 0.10 s are in flight
    m.drop(1)
    fr = run_mocap(m, 0.2, t0=0.101)
    assert [f.t_capture for f in fr[:3]] == pytest.approx([0.06, 0.08, 0.10])
    assert all(1 in f.bodies for f in fr[:3])
    assert len(fr) > 5 and not any(1 in f.bodies for f in fr[3:])


def test_mocap_bad_input_is_refused_with_the_field_named():
    with pytest.raises(ValueError, match="rate_hz"):
        MocapSystem(np.random.default_rng(0), rate_hz=0)
    with pytest.raises(ValueError, match="dropout"):
        MocapSystem(np.random.default_rng(0), dropout=1.5)
    with pytest.raises(ValueError, match="volume"):
        MocapSystem(np.random.default_rng(0), volume=((0, 1), (1, 0), (0, 1)))
    with pytest.raises(ValueError, match="latency"):
        MocapSystem(np.random.default_rng(0), latency=-0.01)
    m = MocapSystem(np.random.default_rng(0))
    m.add_body(1, static_body())
    with pytest.raises(ValueError, match="already"):
        m.add_body(1, static_body())
    with pytest.raises(ValueError, match="body_id"):
        m.add_body(0, static_body())
    with pytest.raises(ValueError, match="pose_fn"):
        m.add_body(2, None)
    for fault in (m.freeze, m.drop):
        with pytest.raises(ValueError, match="body_id"):
            fault(9)
    with pytest.raises(ValueError, match="offset"):
        m.jump(1, (0.0, float("nan"), 0.0))
    with pytest.raises(ValueError, match="until"):
        m.drop(1, until=float("inf"))
    with pytest.raises(ValueError, match="two different"):
        m.swap(1, 1)
    m.step(1.0)
    with pytest.raises(ValueError, match="backwards"):
        m.step(0.5)
    with pytest.raises(ValueError, match="finite"):
        m.step(float("nan"))


# ------------------------------------------------------------------ PositionSensor
def test_position_sensor_gives_delayed_noisy_vision_measurements():
    quad = hovering((0.3, -0.2, -1.5), yaw=0.4)
    sens = PositionSensor(np.random.default_rng(9), latency=0.02)
    out = []
    for k in range(1, 5001):
        t = k * 0.001
        for m in sens.step(t, quad):
            assert isinstance(m, VisionMeasurement)
            out.append((t, m))
    assert len(out) == 249                        # 50 Hz, 20 ms latency, 5 s
    assert all(abs(t - m.t_sample - 0.02) < 1e-9 for t, m in out)
    pos = np.array([m.pos for _, m in out])
    assert np.all(np.abs(pos.std(0) / 0.0005 - 1) < 0.15)
    assert np.abs(pos.mean(0) - quad.pos).max() < 1e-4
    assert all(angle_between(m.quat, quad.q).max() < math.radians(0.5) for _, m in out)
    assert out[0][1].pos_var == pytest.approx((0.0005 ** 2,) * 3)
    assert out[0][1].att_var == pytest.approx((math.radians(0.1) ** 2,) * 3)


def test_position_sensor_samples_the_pose_at_capture_time():
    quad = hovering((0.0, 0.0, -1.0))
    quad.vel = [1.0, 0.0, 0.0]
    s = quad.params.hover_sigma
    sens = PositionSensor(np.random.default_rng(1), pos_noise=0.0, att_noise_deg=0.0,
                          latency=0.05)
    truth = {}
    got = []
    for k in range(1, 1001):
        t = k * 0.001
        truth[round(t, 6)] = quad.pos[0]
        got.extend(sens.step(t, quad))
        quad.step([s] * 4)
    assert got
    for m in got:
        assert m.pos[0] == pytest.approx(truth[round(m.t_sample, 6)], abs=1e-12)


def test_position_sensor_dropout_and_faults_pass_through():
    quad = hovering()
    sens = PositionSensor(np.random.default_rng(2), dropout=0.5)
    n = sum(len(sens.step(k * 0.001, quad)) for k in range(1, 10001))
    assert abs(n / 500 - 0.5) < 0.1
    sens = PositionSensor(np.random.default_rng(2))
    sens.drop()
    assert sum(len(sens.step(k * 0.001, quad)) for k in range(1, 1001)) == 0
