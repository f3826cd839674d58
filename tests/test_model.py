import math

import numpy as np
import pytest

from mavform.core.model import (
    QuadParams,
    dynamics,
    hover_trim,
    linearize,
    numerical_jacobians,
    rotation_zyx,
)
from mavform.core.rotations import wrap_pi

P = QuadParams()


def test_paper_constants_and_consequences():
    assert (P.m, P.J1, P.J2, P.J3) == (0.709, 0.0040, 0.0040, 0.0080)
    assert (P.kF, P.kM, P.l, P.alpha, P.beta, P.g) == (7.49e-6, 1.309e-7, 0.1725, 3.8467, 100.5216, 9.81)
    assert (P.mu_min, P.mu_max) == (0, 200)
    # PAPER.md: hover ~482 rad/s (mu ~99), T/W ~3.3, max roll torque ~0.97 N m, yaw ~0.2 N m.
    assert P.hover_sigma == pytest.approx(482, abs=1)
    assert (P.hover_sigma - P.beta) / P.alpha == pytest.approx(99, abs=0.5)
    assert P.max_thrust / (P.m * P.g) == pytest.approx(3.3, abs=0.05)
    assert P.kF * P.l * (P.sigma_max**2 - P.sigma_min**2) == pytest.approx(0.97, abs=0.01)
    assert 2 * P.kM * (P.sigma_max**2 - P.sigma_min**2) == pytest.approx(0.2, abs=0.01)


@pytest.mark.parametrize("field,value", [("m", 0.0), ("m", -1.0), ("J1", 0.0), ("J3", -0.1),
                                         ("kF", 0.0), ("m", float("nan")), ("g", float("inf"))])
def test_bad_params_name_the_field(field, value):
    with pytest.raises(ValueError, match=field):
        QuadParams().with_(**{field: value})


def test_hover_has_zero_derivative_anywhere():
    for pos, yaw in [((0.5, 0.5, -1.0), 0.0), ((3.0, -2.0, -5.0), math.pi), ((0, 0, -1), -2.0)]:
        x_e, u_e = hover_trim(pos, yaw)
        assert np.abs(dynamics(x_e, u_e)).max() < 1e-12


def test_free_fall_matches_g():
    x_e, _ = hover_trim()
    dx = dynamics(x_e, [0, 0, 0, 0])
    assert dx[8] == pytest.approx(9.81)
    assert np.abs(np.delete(dx, 8)).max() == 0.0


def test_rotation_is_zyx_body_to_ned():
    R = rotation_zyx(math.pi / 2, 0, 0)
    assert R @ np.array([1, 0, 0]) == pytest.approx([0, 1, 0], abs=1e-12)
    R = rotation_zyx(0.3, -0.4, 0.5)
    assert R.T @ R == pytest.approx(np.eye(3), abs=1e-12)
    # pitch up (nose up) tilts the thrust (-z body) backwards: negative x acceleration.
    x = np.zeros(12)
    x[4] = 0.1
    assert dynamics(x, [0, 0, 0, P.m * P.g])[6] < 0


def test_linearisation_matches_paper_and_finite_differences():
    A, B = linearize()
    # PAPER.md Eq. 7, 8 at hover.
    assert A[6, 4] == pytest.approx(-9.81) and A[7, 5] == pytest.approx(9.81)
    assert A[3, 11] == A[4, 10] == A[5, 9] == 1.0
    assert B[8, 3] == pytest.approx(-1 / 0.709)
    assert B[9, 0] == pytest.approx(250) and B[11, 2] == pytest.approx(125)
    x_e, u_e = hover_trim()
    An, Bn = numerical_jacobians(P, x_e, u_e)
    assert np.abs(A - An).max() < 1e-6
    assert np.abs(B - Bn).max() < 1e-6
    # At another heading the analytic Jacobian still matches.
    x_e, u_e = hover_trim((1, 2, -3), yaw=2.5)
    A2, B2 = linearize(P, x_e, u_e)
    An, Bn = numerical_jacobians(P, x_e, u_e)
    assert np.abs(A2 - An).max() < 1e-6 and np.abs(B2 - Bn).max() < 1e-6


def test_dynamics_rejects_bad_shapes():
    with pytest.raises(ValueError, match="state"):
        dynamics(np.zeros(11), np.zeros(4))
    with pytest.raises(ValueError, match="input"):
        dynamics(np.zeros(12), np.zeros(3))
    with pytest.raises(ValueError, match="position"):
        hover_trim((0, float("nan"), -1))


def test_wrap_pi():
    assert wrap_pi(math.pi + 0.1) == pytest.approx(-math.pi + 0.1)
    assert wrap_pi(-3 * math.pi / 2) == pytest.approx(math.pi / 2)
