import math

import numpy as np
import pytest

from mavform.core.model import QuadParams
from mavform.core.rotations import quat_from_euler
from mavform.flight.control import LQRController, Reference, design_gains
from sitl.api import VisionMeasurement
from sitl.dynamics import Quad
from sitl.estimator import Estimator
from sitl.params import ParamStore
from sitl.sensors import Imu, MocapSystem, PositionSensor

P = QuadParams()
G = P.g
HOVER = (0.5, 0.5, -1.0)
DT = 0.001


@pytest.fixture(scope="module")
def gains():
    return design_gains(P)


def fly(gains, seconds, ref=None, seed=1, latency=0.010, source="sensor",
        imu_kw=None, est_kw=None, blocked=None, start=HOVER):
    """The LQR flying a Quad on the *estimate*: Imu -> Estimator <- vision, at 1 kHz.

    Returns a dict with t (K,), true and estimated positions (K, 3) at the same
    instants, estimated biases (K, 3 each), and the objects.
    """
    rng = np.random.default_rng(seed)
    ctrl = LQRController(gains)
    quad = Quad(P)
    quad.set_hover(start)
    imu = Imu(rng, **(imu_kw or {}))
    est = Estimator(**(est_kw or {}))
    est.reset(start, 0.0)
    if source == "mocap":
        mocap = MocapSystem(rng, latency=latency)
        mocap.add_body(1, lambda: (quad.pos, quad.q))
    else:
        sensor = PositionSensor(rng, latency=latency)
    ref = ref if ref is not None else Reference(pos=HOVER)
    ref_fn = ref if callable(ref) else (lambda t: ref)
    n = round(seconds / DT)
    out = {k: np.empty((n, 3)) for k in ("true", "est", "bg", "ba")}
    out["t"] = np.empty(n)
    out["valid"] = np.empty(n, dtype=bool)
    sigma_of = ctrl.mixer.sigma_of
    for k in range(n):
        t = (k + 1) * DT
        est.predict(t, *imu.sample(quad))
        if source == "mocap":
            meas = [VisionMeasurement(f.t_capture, b.pos, b.quat)
                    for f in mocap.step(t) if (b := f.body(1)) is not None]
        else:
            meas = sensor.step(t, quad)
        for m in meas:
            if blocked is None or not blocked(t):
                est.fuse(t, m)
        out["t"][k] = t
        out["true"][k] = quad.pos
        out["est"][k] = est.pos
        out["bg"][k] = est.gyro_bias
        out["ba"][k] = est.accel_bias
        out["valid"][k] = est.pos_valid(t)
        quad.step(sigma_of(ctrl.step(est.state12(), ref_fn(t))), DT)
    out.update(obj=est, imu=imu, quad=quad)
    return out


def rms3(e):
    return float(np.sqrt((e ** 2).sum(axis=1).mean()))


# ------------------------------------------------------------------ the design
def test_gains_are_the_steady_state_kalman_solution():
    est = Estimator()
    for m in (est.pos_model, est.tilt_model, est.yaw_model):
        T = m.period
        F = np.array(m.phi(T))
        Q = np.array(m.qd(T))
        Pp = np.array(m.P_post)
        Pm = F @ Pp @ F.T + Q                         # prior one period later
        K = Pm[:, 0] / (Pm[0, 0] + m.r)
        assert np.allclose(K, m.K, rtol=1e-6)
        H = np.zeros(m.n)
        H[0] = 1
        assert np.allclose((np.eye(m.n) - np.outer(K, H)) @ Pm, Pp, rtol=1e-6, atol=1e-16)
        # The closed-form discretisation agrees with the matrix exponential (Van Loan).
        import scipy.linalg
        n = m.n
        A = np.zeros((n, n))
        A[0, 1] = 1.0 if n == 3 else -1.0
        if n == 3:
            A[1, 2] = -1.0
        Qc = np.zeros((n, n))
        Qc[n - 2, n - 2], Qc[n - 1, n - 1] = m.q
        M = scipy.linalg.expm(np.block([[-A, Qc], [np.zeros((n, n)), A.T]]) * T)
        Fd = M[n:, n:].T
        assert np.allclose(Fd, F)
        assert np.allclose(Fd @ M[:n, n:], Q, rtol=1e-9, atol=1e-18)
    # Stated time constants: position ~0.12 s, accel bias ~2 s, attitude ~0.4 s.
    tc = est.pos_model.time_constants
    assert 0.08 < tc[0] < 0.2 and 1.5 < tc[-1] < 3.0
    assert 0.2 < est.tilt_model.time_constants[0] < 0.8
    # Noisier vision -> smaller position gain; noisier IMU -> larger.
    assert Estimator(pos_noise=0.01).pos_model.K[0] < est.pos_model.K[0]
    assert Estimator(accel_noise=0.1).pos_model.K[0] > est.pos_model.K[0]


def test_tracked_covariance_settles_on_the_steady_state():
    est = Estimator()
    est.reset(HOVER, 0.0, t=0.0)
    t = 0.0
    for k in range(1, 2001):
        t = k * DT
        est.predict(t, (0.0, 0.0, 0.0), (0.0, 0.0, -G))
        if k % 20 == 0:
            assert est.fuse(t, VisionMeasurement(t - 0.01, HOVER, (1.0, 0.0, 0.0, 0.0)))
    assert np.allclose(est.record["P"], est.pos_model.P_post, rtol=1e-3)


# ----------------------------------------------------------------- prediction
def test_predict_integrates_gyro_and_specific_force():
    est = Estimator()
    est.reset((0.0, 0.0, -1.0), 0.0)
    # At rest the accelerometer reads -g in FRD: nothing moves.
    for k in range(1001):
        est.predict(k * DT, (0.0, 0.0, 0.0), (0.0, 0.0, -G))
    assert est.pos == pytest.approx((0.0, 0.0, -1.0), abs=1e-12)
    assert est.vel == pytest.approx((0.0, 0.0, 0.0), abs=1e-12)
    # Yaw at 0.5 rad/s for 1 s.
    for k in range(1, 1001):
        est.predict(1.0 + k * DT, (0.0, 0.0, 0.5), (0.0, 0.0, -G))
    assert est.euler[0] == pytest.approx(0.5, abs=1e-6)
    yaw = est.euler[0]
    # 0.2 m/s^2 forward (body x) at that heading for 1 s: v = 0.2, p = 0.1 along it.
    for k in range(1, 1001):
        est.predict(2.0 + k * DT, (0.0, 0.0, 0.0), (0.2, 0.0, -G))
    assert est.vel == pytest.approx((0.2 * math.cos(yaw), 0.2 * math.sin(yaw), 0.0), abs=1e-9)
    assert est.pos == pytest.approx((0.1 * math.cos(yaw), 0.1 * math.sin(yaw), -1.0), abs=1e-6)
    # Free fall: the accelerometer reads zero.
    est.reset((0.0, 0.0, -10.0), 0.0)
    for k in range(1, 1001):
        est.predict(3.0 + k * DT, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
    assert est.vel[2] == pytest.approx(G, rel=1e-9)
    assert est.pos[2] == pytest.approx(-10 + 0.5 * G, rel=1e-6)


def test_predict_uses_bias_corrected_rates_in_state12():
    est = Estimator()
    est.reset((1.0, 2.0, -3.0), 0.7, vel=(0.1, 0.2, 0.3))
    est.record["bg"] = [0.01, 0.02, 0.03]
    est.predict(0.0, (0.11, 0.22, 0.33), (0.0, 0.0, -G))
    x = est.state12()
    assert len(x) == 12
    assert x[0:3] == pytest.approx([1.0, 2.0, -3.0])
    assert x[3:6] == pytest.approx([0.7, 0.0, 0.0])
    assert x[6:9] == pytest.approx([0.1, 0.2, 0.3])
    assert x[9:12] == pytest.approx([0.1, 0.2, 0.3])


def test_predict_rejects_bad_samples_and_keeps_the_state():
    est = Estimator()
    est.reset(HOVER, 0.0)
    est.predict(0.0, (0.0, 0.0, 0.0), (0.0, 0.0, -G))
    est.predict(0.001, (0.1, 0.0, 0.0), (0.1, 0.0, -G))
    before = est.state12(), est.t
    for t, g, a in [(0.002, (float("nan"), 0, 0), (0, 0, -G)),
                    (0.002, (0, 0, 0), (0, float("inf"), -G)),
                    (float("nan"), (0, 0, 0), (0, 0, -G)),
                    (0.001, (0, 0, 0), (0, 0, -G)),        # time not advancing
                    (0.0005, (0, 0, 0), (0, 0, -G))]:      # going backwards
        assert est.predict(t, g, a) is False
        assert (est.state12(), est.t) == before
    assert est.imu_rejected_count == 5
    with pytest.raises(ValueError, match="gyro and accel"):
        est.predict(0.003, (0.0, 0.0), (0.0, 0.0, -G))


# --------------------------------------------------------------------- flights
def test_a_hover_on_the_estimate(gains):
    """MOCAP -> estimator -> LQR: mm estimate, hover held within 1 cm."""
    r = fly(gains, 20.0, source="mocap")
    after = r["t"] > 6.0                    # turn-on biases learnt (time constants ~2 s)
    err = r["est"] - r["true"]
    assert rms3(err[after]) < 0.005
    assert np.abs(err[after]).max() < 0.005
    assert np.abs(r["true"][after] - HOVER).max() < 0.01
    assert r["valid"][r["t"] > 0.05].all()
    est = r["obj"]
    assert est.rejected_count == 0 and est.fused_count > 990


def test_b_one_metre_step_is_tracked(gains):
    def ref(t):
        return Reference(pos=HOVER if t < 4.0 else (HOVER[0] + 1.0, HOVER[1], HOVER[2]))

    r = fly(gains, 10.0, ref=ref, seed=2)
    move = (r["t"] > 4.0) & (r["t"] < 8.0)
    err = r["est"] - r["true"]
    assert np.abs(err[move]).max() < 0.02
    # It really moved, and it arrived.
    x = r["true"][:, 0]
    assert np.abs(np.diff(x[move])).max() / DT > 0.5       # > 0.5 m/s on the way
    assert x[-1] == pytest.approx(HOVER[0] + 1.0, abs=0.01)
    assert r["obj"].rejected_count == 0


def constant_velocity(compensate, latency=0.05, v=(1.0, 0.5, -0.2), seconds=8.0):
    """A vehicle coasting at constant velocity (hover thrust, no drag)."""
    rng = np.random.default_rng(3)
    quad = Quad(P)
    quad.set_hover((0.0, 0.0, -2.0))
    quad.vel = list(v)
    s = P.hover_sigma
    imu = Imu(rng)
    sensor = PositionSensor(rng, latency=latency)
    est = Estimator(delay_compensation=compensate)
    est.reset((0.0, 0.0, -2.0), 0.0)                  # velocity unknown (0) at start
    errs = []
    for k in range(1, int(seconds / DT) + 1):
        t = k * DT
        est.predict(t, *imu.sample(quad))
        for m in sensor.step(t, quad):
            est.fuse(t, m)
        if t > 3.0:
            errs.append(np.subtract(est.pos, quad.pos))
        quad.step([s] * 4, DT)
    return rms3(np.array(errs)), est


def test_c_delay_compensation_removes_the_latency_lag():
    with_comp, est = constant_velocity(True)
    without, _ = constant_velocity(False)
    speed = math.hypot(1.0, 0.5, -0.2)
    assert with_comp < 0.002
    # Applied as if current, the estimate lags by about speed * latency.
    assert without == pytest.approx(speed * 0.05, rel=0.2)
    assert without > 20 * with_comp
    assert est.rejected_count == 0


def test_d_biases_are_estimated(gains):
    bg = (0.01, -0.008, 0.006)
    ba = (0.15, -0.1, 0.2)
    r = fly(gains, 10.0, seed=4, imu_kw={"gyro_bias": bg, "accel_bias": ba})
    k = len(r["t"]) - 1                              # t = 10 s
    assert np.all(np.abs(r["bg"][k] / bg - 1) < 0.3)
    assert np.all(np.abs(r["ba"][k] / ba - 1) < 0.3)
    # ... and they started from zero.
    assert np.all(np.abs(r["bg"][0]) < 0.002) and np.all(np.abs(r["ba"][0]) < 0.02)


def test_e_vision_loss_times_out_drifts_and_reacquires(gains):
    lost = (8.0, 10.0)
    r = fly(gains, 12.0, seed=5, blocked=lambda t: lost[0] <= t < lost[1])
    t, valid, est = r["t"], r["valid"], r["obj"]
    err = np.abs(r["est"] - r["true"]).max(axis=1)
    assert valid[(t > 1.0) & (t < 8.0)].all()
    # Dead reckoning: pos_valid stays True for EKF2_NOAID_TOUT (5 s) after the last
    # fused measurement, longer than this 2 s loss (EKF2 keeps its local position).
    assert valid[(t > 8.3) & (t < 10.0)].all()
    # IMU-only meanwhile: the error is not corrected, but stays small (biases learnt).
    before = err[(t > 7.0) & (t < 8.0)].max()
    during = err[(t > 9.5) & (t < 10.0)].max()
    assert during > before and during < 0.05
    # The first measurement after the loss (> 0.4 s: EKF2 had stopped fusing)
    # re-acquires with a position reset.
    assert err[(t > 10.05) & (t < 10.1)].max() < 0.003
    assert err[t > 10.1].max() < 0.005
    assert est.rejected_count == 0 and est.reset_count == 2    # the start and the loss


def test_e_imu_only_drift_follows_the_uncorrected_bias():
    """Without vision, a 0.1 m/s^2 accelerometer bias drifts the estimate by b t^2 / 2."""
    quad = Quad(P)
    quad.set_hover(HOVER)
    imu = Imu(np.random.default_rng(0), gyro_noise=0.0, accel_noise=0.0,
              gyro_bias=(0.0, 0.0, 0.0), accel_bias=(0.1, 0.0, 0.0))
    est = Estimator()
    est.reset(HOVER, 0.0, t=0.0)
    for k in range(1001):
        est.predict(k * DT, *imu.sample(quad))
    assert est.pos[0] - HOVER[0] == pytest.approx(0.5 * 0.1 * 1.0 ** 2, rel=1e-3)
    assert est.vel[0] == pytest.approx(0.1, rel=1e-3)
    assert est.pos_valid(5.0) and not est.pos_valid(5.01)     # EKF2_NOAID_TOUT


def test_e_reacquisition_also_recovers_a_wrong_velocity():
    """Vision (re)appears while the estimate believes in a wrong velocity (3 m/s off):
    the first measurement resets the position, the next (failing the gate) the
    velocity, instead of the filter locking itself out."""
    rng = np.random.default_rng(9)
    v = (2.5, -1.5, 0.3)
    quad = Quad(P)
    quad.set_hover((0.0, 0.0, -3.0))
    quad.vel = list(v)
    s = P.hover_sigma
    imu = Imu(rng)
    sensor = PositionSensor(rng, latency=0.02)
    est = Estimator()
    est.reset((0.0, 0.0, -3.0), 0.0)             # believes it is standing still
    errs = []
    for k in range(1, 1001):
        t = k * DT
        est.predict(t, *imu.sample(quad))
        for m in sensor.step(t, quad):
            assert est.fuse(t, m)
        errs.append((t, np.abs(np.subtract(est.pos, quad.pos)).max(),
                     np.abs(np.subtract(est.vel, quad.vel)).max()))
        quad.step([s] * 4, DT)
    errs = np.array(errs)
    assert est.reset_count == 2 and est.rejected_count == 0
    late = errs[:, 0] > 0.1                      # from the third measurement on
    assert errs[late, 1].max() < 0.005
    assert errs[late, 2].max() < 0.1 and errs[-1, 2] < 0.02


def test_f_garbage_is_rejected_and_leaves_the_estimate_unchanged(gains):
    r = fly(gains, 2.0, seed=6)
    est = r["obj"]
    t = r["t"][-1]
    q = (1.0, 0.0, 0.0, 0.0)
    p = tuple(r["true"][-1])
    nan, inf = float("nan"), float("inf")
    bad = [
        VisionMeasurement(t - 0.01, (nan, p[1], p[2]), q),
        VisionMeasurement(t - 0.01, (p[0], inf, p[2]), q),
        VisionMeasurement(t - 0.01, (p[0] + 100.0, p[1], p[2]), q),   # a 100 m jump
        VisionMeasurement(t - 0.01, (p[0], p[1], p[2] - 0.3), q),     # a 30 cm one
        VisionMeasurement(t - 0.01, p, (nan, 0.0, 0.0, 0.0)),
        VisionMeasurement(t - 0.01, p, (0.9, 0.0, 0.0, 0.0)),           # not unit
        VisionMeasurement(nan, p, q),
        VisionMeasurement(t + 0.5, p, q),                               # from the future
        VisionMeasurement(t - 1.0, p, q),                               # older than 300 ms
        VisionMeasurement(t - 0.01, (1.0, 2.0), q),                     # malformed
    ]
    snapshot = (est.state12(), est.quat, est.gyro_bias, est.accel_bias, est.last_fusion_t,
                est.fused_count)
    for m in bad:
        assert est.fuse(t, m) is False
        assert (est.state12(), est.quat, est.gyro_bias, est.accel_bias, est.last_fusion_t,
                est.fused_count) == snapshot, est.last_reject_reason
    assert est.rejected_count == len(bad)
    # A good one after the garbage is fused.
    assert est.fuse(t, VisionMeasurement(t - 0.01, p, q)) is True
    with pytest.raises(ValueError, match="t"):
        est.fuse(nan, VisionMeasurement(t - 0.01, p, q))


# --------------------------------------------------------- gating and attitude
def test_mocap_jump_is_gated_then_reacquired_after_the_timeout():
    """A 0.3 m MOCAP jump is rejected while the estimate is valid; after 0.4 s (EKF2's vision
    timeout) the next measurement re-acquires (the estimator cannot know which is right)."""
    rng = np.random.default_rng(7)
    quad = Quad(P)
    quad.set_hover(HOVER)
    s = P.hover_sigma
    mocap = MocapSystem(rng)
    mocap.add_body(1, lambda: (quad.pos, quad.q))
    mocap.add_body(2, lambda: ((-0.5, 0.5, -1.0), (1.0, 0.0, 0.0, 0.0)))
    imu = Imu(rng)
    est = Estimator()
    est.reset(HOVER, 0.0)
    log = []
    for k in range(1, 3001):
        t = k * DT
        if k == 1000:
            mocap.jump(1, (0.3, 0.0, 0.0))
        est.predict(t, *imu.sample(quad))
        for f in mocap.step(t):
            b = f.body(1)
            ok = est.fuse(t, VisionMeasurement(f.t_capture, b.pos, b.quat))
            log.append((f.t_capture, ok, est.pos[0] - quad.pos[0], est.pos_valid(t)))
        quad.step([s] * 4, DT)
    log = np.array(log)
    tc, ok, ex = log[:, 0], log[:, 1].astype(bool), log[:, 2]
    jumped = tc > 1.0
    assert ok[~jumped].all()
    # Rejected for 0.4 s (EKF2's vision timeout), then reset to the jumped position.
    rej = ~ok & jumped
    assert 18 <= rej.sum() <= 21 and est.rejected_count == rej.sum()
    assert np.abs(ex[rej]).max() < 0.005                      # estimate kept meanwhile
    assert ex[tc > 1.5] == pytest.approx(0.3, abs=0.005)      # re-acquired
    # A swap of two bodies 1 m apart is gated as well.
    mocap.swap(1, 2)
    n_rej = est.rejected_count
    for k in range(3001, 3101):
        t = k * DT
        est.predict(t, *imu.sample(quad))
        for f in mocap.step(t):
            b = f.body(1)
            assert not est.fuse(t, VisionMeasurement(f.t_capture, b.pos, b.quat))
        quad.step([s] * 4, DT)
    assert est.rejected_count > n_rej


def test_attitude_converges_to_the_measured_yaw_and_gates_a_bad_quaternion():
    rng = np.random.default_rng(8)
    quad = Quad(P, yaw=0.3)
    quad.set_hover(HOVER, yaw=0.3)
    s = P.hover_sigma
    sensor = PositionSensor(rng)
    imu = Imu(rng)
    est = Estimator()
    est.reset(HOVER, 0.3 + 0.015)                     # 15 mrad heading error (within gate)
    for k in range(1, 4001):
        t = k * DT
        est.predict(t, *imu.sample(quad))
        for m in sensor.step(t, quad):
            est.fuse(t, m)
        quad.step([s] * 4, DT)
    assert abs(est.euler[0] - 0.3) < 0.002
    assert est.att_rejected_count == 0
    # One measurement whose attitude is 90 deg off: attitude part rejected, position used.
    t += DT
    est.predict(t, *imu.sample(quad))
    q_bad = quat_from_euler(0.3 + math.pi / 2, 0.0, 0.0)
    q_before, n = est.quat, est.fused_count
    assert est.fuse(t, VisionMeasurement(t - 0.01, tuple(quad.pos), q_bad)) is True
    assert est.att_rejected_count == 1 and est.fused_count == n + 1
    assert abs(est.euler[0] - 0.3) < 0.002
    assert max(abs(a - b) for a, b in zip(est.quat, q_before)) < 1e-3


def test_first_measurement_aligns_an_unaligned_attitude():
    est = Estimator()
    assert not est.att_valid and not est.pos_valid(0.0)
    q_true = quat_from_euler(2.0, 0.05, -0.03)
    est.predict(0.0, (0.0, 0.0, 0.0), (0.0, 0.0, -G))
    est.predict(0.02, (0.0, 0.0, 0.0), (0.0, 0.0, -G))
    assert est.fuse(0.02, VisionMeasurement(0.01, (1.0, 2.0, -1.0), q_true))
    assert est.att_valid and est.pos_valid(0.02)
    assert est.euler == pytest.approx((2.0, 0.05, -0.03), abs=1e-9)
    assert est.pos == pytest.approx((1.0, 2.0, -1.0), abs=1e-9)


# ----------------------------------------------------------------- configuration
def test_timeout_is_configurable_and_read_from_params():
    est = Estimator(noaid_timeout=1.0)
    est.reset(HOVER, 0.0, t=0.0)
    assert est.pos_valid(0.99) and not est.pos_valid(1.01)
    est.noaid_timeout = 0.3
    assert not est.pos_valid(0.5)
    ps = ParamStore({"EKF2_NOAID_TOUT": 2000000, "EKF2_EVP_GATE": 3.0})   # us
    e2 = Estimator.from_params(ps)
    assert e2.noaid_timeout == 2.0 and e2.gate == 3.0 and e2.timeout == 0.4


@pytest.mark.parametrize("kw,field", [
    ({"timeout": 0.0}, "timeout"),
    ({"gate": -1.0}, "gate"),
    ({"pos_noise": float("nan")}, "pos_noise"),
    ({"accel_noise": 0.0}, "accel_noise"),
    ({"gyro_bias_walk": "x"}, "gyro_bias_walk"),
    ({"meas_period": -0.02}, "meas_period"),
])
def test_bad_config_names_the_field(kw, field):
    with pytest.raises(ValueError, match=field):
        Estimator(**kw)


def test_reset_validates_and_sets_the_pose():
    est = Estimator()
    with pytest.raises(ValueError, match="pos"):
        est.reset((0.0, float("nan"), 0.0), 0.0)
    with pytest.raises(ValueError, match="yaw"):
        est.reset((0.0, 0.0, 0.0), float("inf"))
    est.reset((1.0, 2.0, -3.0), 1.2)
    assert est.pos == (1.0, 2.0, -3.0) and est.euler[0] == pytest.approx(1.2)
    assert est.att_valid and not est.pos_valid(0.0)
