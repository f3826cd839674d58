import json
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mavform.core.model import QuadParams, linearize
from mavform.flight.control import (
    PAPER_Q,
    PAPER_Q_INTEGRAL,
    PAPER_R,
    GainSet,
    IntegralConfig,
    LQRController,
    Mixer,
    Reference,
    design_gains,
    design_lqr,
)
from sitl.closedloop import fly
from sitl.dynamics import Quad

P = QuadParams()
HOVER = (0.5, 0.5, -1.0)

# The paper's Eq. 10, printed there x 1000.
PAPER_K = np.zeros((4, 12))
PAPER_K[0, [1, 5, 7, 9]] = [707.1, 1734.0, 591.6, 259.2]
PAPER_K[1, [0, 4, 6, 10]] = [-707.1, 1734.0, -591.6, 259.2]
PAPER_K[2, [3, 11]] = [182.6, 97.9]
PAPER_K[3, [2, 8]] = [-2768.9, -2815.6]
PAPER_K /= 1000.0


@pytest.fixture(scope="module")
def gains():
    return design_gains(P)


@pytest.fixture(scope="module")
def gains_i():
    return design_gains(P, integral=True)


def hovering_quad(params=P, pos=HOVER, yaw=0.0):
    q = Quad(params)
    q.set_hover(pos, yaw)
    return q


def test_k_equals_paper_eq10(gains):
    K = gains.K
    nz = PAPER_K != 0
    assert np.all(np.abs(K[nz] / PAPER_K[nz] - 1) < 0.005)
    assert np.abs(K[~nz]).max() < 1e-9


def test_integral_design_shape_and_paper_weights():
    g = design_gains(P, integral=True)
    assert g.K.shape == (4, 15)
    g_paper = design_gains(P, q=PAPER_Q + PAPER_Q_INTEGRAL, integral=True)
    # The paper's integral weights give an integral gain of sqrt(0.01/150).
    assert g_paper.K[3, 14] == pytest.approx(-math.sqrt(0.01 / 150), rel=0.01)


def test_hover_held_to_a_millimetre(gains):
    c = LQRController(gains)
    q = hovering_quad(pos=(0.6, 0.4, -1.1))
    r = fly(c, q, Reference(pos=HOVER), 10.0)
    settled = r["x"][r["t"] > 6.0, :3]
    err = np.linalg.norm(settled - HOVER, axis=1)
    assert err.max() < 1e-3


@pytest.mark.parametrize("axis,delta", [(0, 1.0), (1, 1.0), (2, -1.0), (3, math.pi)])
def test_steps_settle_within_5s_with_motors_in_range(gains, axis, delta):
    c = LQRController(gains)
    q = hovering_quad()
    target = list(HOVER) + [0.0]
    target[axis] += delta
    ref = Reference(pos=target[:3], yaw=target[3])
    r = fly(c, q, ref, 8.0)
    assert r["mu"].min() >= 0 and r["mu"].max() <= 200
    after = r["t"] >= 5.0
    x = r["x"][after]
    pos_err = np.abs(x[:, :3] - target[:3]).max()
    yaw_err = np.abs((x[:, 3] - target[3] + math.pi) % (2 * math.pi) - math.pi).max()
    assert pos_err < 0.05, pos_err
    assert yaw_err < math.radians(3), yaw_err


def test_flies_at_heading_180(gains):
    """The paper linearised at yaw 0 only; errors in the heading frame make any heading work."""
    c = LQRController(gains)
    q = hovering_quad(yaw=math.pi)
    ref = Reference(pos=(1.5, 1.0, -1.5), yaw=math.pi)
    r = fly(c, q, ref, 8.0)
    assert np.abs(r["x"][-1, :3] - [1.5, 1.0, -1.5]).max() < 0.01
    # The yaw error wraps: from +179 deg to -179 deg is a 2 deg turn, not 358.
    c = LQRController(gains)
    q = hovering_quad(yaw=math.radians(179))
    r = fly(c, q, Reference(pos=HOVER, yaw=math.radians(-179)), 3.0)
    yaw = r["x"][:, 3]
    assert np.all(np.abs(np.abs(yaw) - math.pi) < math.radians(1.5))


def test_mass_error_plain_lqr_leaves_z_offset_integral_removes_it(gains, gains_i):
    heavy = P.with_(m=P.m * 1.10)
    c = LQRController(gains, params=P)
    r = fly(c, hovering_quad(heavy), Reference(pos=HOVER), 15.0)
    z_plain = abs(r["x"][r["t"] > 10.0, 2].mean() - HOVER[2])
    assert z_plain > 0.01
    c = LQRController(gains_i, params=P)
    r = fly(c, hovering_quad(heavy), Reference(pos=HOVER), 15.0)
    z_int = np.abs(r["x"][r["t"] > 10.0, 2] - HOVER[2]).max()
    assert z_int < 0.002, z_int


def test_large_step_with_saturation_does_not_diverge(gains):
    c = LQRController(gains)
    q = hovering_quad()
    target = (3.5, 3.5, -4.0)
    r = fly(c, q, Reference(pos=target), 15.0)
    assert (r["mu"] == 200).any() or (r["mu"] == 0).any()  # it did saturate
    assert np.abs(r["x"][:, 4:6]).max() < math.radians(80)
    assert np.abs(r["x"][-1, :3] - target).max() < 0.02


def test_integrator_gate_and_anti_windup(gains_i):
    c = LQRController(gains_i, integral=IntegralConfig(gate_axis="z", gate_threshold=0.25))
    x = [0.5, 0.5, -1.1, 0, 0, 0, 0, 0, 0, 0, 0, 0]
    for _ in range(100):
        c.step(x, Reference(pos=HOVER))
    assert c.integ[2] == pytest.approx(-0.1 * 0.1, rel=1e-6)  # 100 ms of a -0.1 m error
    x[2] = -1.3  # |z error| 0.3 >= 0.25: reset
    c.step(x, Reference(pos=HOVER))
    assert c.integ == [0.0, 0.0, 0.0]
    # Saturated: the integral is held.
    c = LQRController(gains_i)
    x = [0.5, 0.5, -0.9, 0, 0, 0, 0, 0, 0, 0, 0, 0]
    c.step(x, Reference(pos=HOVER))
    c.saturated = True
    before = list(c.integ)
    c.control(x, Reference(pos=HOVER))
    assert c.integ == before
    with pytest.raises(ValueError, match="gate_axis"):
        IntegralConfig(gate_axis="w")
    with pytest.raises(ValueError, match="gate_threshold"):
        IntegralConfig(gate_threshold=0)


def test_mixer_inverts_eq4_and_clamps():
    m = Mixer(P, dither=False)
    u = [0.05, -0.03, 0.01, 7.0]
    s = m.spin_squared(u)
    assert P.mix @ np.array(s) == pytest.approx(u, rel=1e-9)
    mu = m.motor_commands(u)
    assert all(isinstance(v, int) for v in mu)
    assert m.u_of(mu) == pytest.approx(u, abs=0.05)
    assert m.motor_commands([0, 0, 0, 1000.0]) == [200] * 4
    assert m.motor_commands([0, 0, 0, 0.0]) == [0] * 4
    assert m.sigma_of([0, 200]) == pytest.approx([P.beta, P.alpha * 200 + P.beta])
    # Saturated roll request keeps the torque's sign and the thrust near hover.
    mu = m.motor_commands([5.0, 0.0, 0.0, P.m * P.g])
    tau = m.u_of(mu)
    assert tau[0] > 0.9 and m.saturated


def test_dither_removes_quantisation_bias():
    m = Mixer(P, dither=True)
    u = [0.0, 0.0, 0.0, P.m * P.g]
    want = (P.hover_sigma - P.beta) / P.alpha
    mus = [m.motor_commands(u)[0] for _ in range(1000)]
    assert np.mean(mus) == pytest.approx(want, abs=0.002)
    assert Mixer(P, dither=False).motor_commands(u)[0] == round(want)


def test_bad_inputs_name_the_field(gains):
    c = LQRController(gains)
    x = [0.5, 0.5, -1, 0, 0, 0, 0, 0, 0, 0, 0, 0]
    bad = list(x)
    bad[7] = float("nan")
    with pytest.raises(ValueError, match="v2"):
        c.step(bad, Reference(pos=HOVER))
    with pytest.raises(ValueError, match="reference.vel"):
        c.step(x, Reference(pos=HOVER, vel=(0, float("inf"), 0)))
    with pytest.raises(ValueError, match="reference.yaw"):
        c.step(x, Reference(pos=HOVER, yaw=float("nan")))
    with pytest.raises(ValueError, match="12 elements"):
        c.step(x[:11], Reference(pos=HOVER))


def test_design_validation():
    A, B = linearize()
    with pytest.raises(ValueError, match="Q must have 12"):
        design_lqr(A, B, [1.0] * 11, PAPER_R)
    with pytest.raises(ValueError, match="R must have 4"):
        design_lqr(A, B, PAPER_Q, [1.0] * 3)
    with pytest.raises(ValueError, match="Q must be positive semi-definite"):
        design_lqr(A, B, [-1.0] + list(PAPER_Q[1:]), PAPER_R)
    with pytest.raises(ValueError, match="R must be positive definite"):
        design_lqr(A, B, PAPER_Q, [150, 150, 150, 0])
    B2 = B.copy()
    B2[:, 2] = 0.0  # no yaw torque: yaw is uncontrollable
    with pytest.raises(ValueError, match="stabilisable"):
        design_lqr(A, B2, PAPER_Q, PAPER_R)
    with pytest.raises(ValueError, match="Q must have 15"):
        design_gains(P, q=PAPER_Q, integral=True)


def test_gain_file_round_trip_and_errors(tmp_path, gains_i):
    f = tmp_path / "follower.json"
    gains_i.save(f)
    g = GainSet.load(f)
    assert g.integral and np.array_equal(g.K, gains_i.K) and g.Q == gains_i.Q
    d = json.loads(f.read_text())
    d["K"] = d["K"][:3]
    f.write_text(json.dumps(d))
    with pytest.raises(ValueError, match=r"follower.json.*4x15"):
        GainSet.load(f)
    f.write_text("{not json")
    with pytest.raises(ValueError, match="not valid JSON"):
        GainSet.load(f)
    with pytest.raises(ValueError, match="cannot read"):
        GainSet.load(tmp_path / "missing.json")


@settings(max_examples=200, deadline=None)
@given(
    st.lists(st.floats(-5, 5), min_size=12, max_size=12),
    st.lists(st.floats(-10, 10), min_size=3, max_size=3),
    st.floats(-10, 10),
)
def test_commands_always_integers_in_range(x, pos, yaw):
    c = LQRController(design_gains(P))
    mu = c.step(x, Reference(pos=pos, yaw=yaw))
    assert all(isinstance(m, int) and 0 <= m <= 200 for m in mu)


def test_a_steady_acceleration_holds_height_and_its_jerk_sets_the_body_rates(gains):
    """At the trim of a steady horizontal acceleration the vertical force is the weight
    (the trim thrust m |g - a| is not divided by the tilt a second time: that climbed
    in every turn), and the jerk's body rates are the rates the controller expects:
    flying them takes no correcting torque."""
    c = LQRController(gains)
    a, j = 1.5, 0.8                                   # m/s^2 north, m/s^3 north
    pitch = math.atan2(-a, P.g)
    x = [*HOVER, 0.0, pitch, 0.0, 0.3, 0.0, 0.0, 0.0, 0.0, 0.0]
    ref = Reference(pos=HOVER, vel=(0.3, 0.0, 0.0), acc=(a, 0.0, 0.0))
    u = c.control(x, ref)
    assert u[3] * math.cos(pitch) == pytest.approx(P.m * P.g, rel=1e-9)
    assert u[:3] == pytest.approx([0.0, 0.0, 0.0], abs=1e-12)
    # d/dt atan2(-a, g) = -j g / (a^2 + g^2): the pitch rate (body y) of the trim.
    w2 = -j * P.g / (a * a + P.g * P.g)
    ref.jerk = (j, 0.0, 0.0)
    x[10] = w2
    assert c.control(x, ref)[:3] == pytest.approx([0.0, 0.0, 0.0], abs=1e-12)
    x[10] = 0.0                                       # not turning yet: torque to pitch
    t2 = c.control(x, ref)[1]
    assert t2 == pytest.approx(-gains.K[1, 10] * (0.0 - w2), rel=1e-9) and t2 < 0.0
