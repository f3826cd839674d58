import math

import numpy as np
import pytest

from mavform.core.model import QuadParams, dynamics
from mavform.core.rotations import euler_from_quat, quat_from_euler
from sitl.dynamics import Quad
from sitl.fw.physics import AIRFRAME

P = QuadParams()


def test_hover_stays_put_and_free_fall_matches_g():
    q = Quad(P)
    q.set_hover((0.5, 0.5, -1.0))
    s = P.hover_sigma
    for _ in range(1000):
        q.step([s] * 4)
    assert np.abs(np.array(q.state) - [0.5, 0.5, -1, 0, 0, 0, 0, 0, 0, 0, 0, 0]).max() < 1e-9
    q = Quad(P, motor_tau=1e-6)
    q.set_hover((0, 0, -10.0))
    q.sigma = [0.0] * 4
    for _ in range(1000):
        q.step([0.0] * 4)
    assert q.vel[2] == pytest.approx(9.81, rel=1e-9)
    assert q.pos[2] == pytest.approx(-10 + 0.5 * 9.81, rel=1e-6)


def test_rk4_matches_the_model_equations():
    """One RK4 step of the quaternion integrator agrees with Eq. 1-5 (Euler form)."""
    q = Quad(P, motor_tau=1e-9)
    x0 = [0.1, -0.2, -1.0, 0.3, 0.2, -0.1, 0.5, -0.3, 0.2, 0.4, -0.6, 0.2]
    q.set_state(x0)
    sig = [450.0, 500.0, 470.0, 520.0]
    q.sigma = list(sig)
    u = P.mix @ np.square(sig)
    h = 1e-4
    q.step(sig, h)
    x1 = np.array(x0) + h * dynamics(np.array(x0) + 0.5 * h * dynamics(x0, u), u)
    assert np.abs(np.array(q.state) - x1).max() < 1e-8


def test_motor_lag_is_exact_first_order():
    q = Quad(P, motor_tau=0.02)
    q.set_hover((0, 0, -5))
    q.sigma = [0.0] * 4
    for _ in range(20):
        q.step([800.0] * 4)
    assert q.sigma[0] == pytest.approx(800 * (1 - math.exp(-1)), rel=1e-12)


def test_linear_drag_gives_terminal_velocity():
    q = Quad(P, drag=0.5)
    q.set_hover((0, 0, -100))
    q.ext_force = [1.0, 0.0, 0.0]
    s = P.hover_sigma
    for _ in range(20000):
        q.step([s] * 4)
    assert q.vel[0] == pytest.approx(1.0 / 0.5, rel=1e-3)


def test_ground_plane_holds_vehicles_and_records_impact():
    q = Quad(P)  # starts on the ground
    assert q.on_ground
    for _ in range(500):
        q.step([P.beta] * 4)  # idle: thrust far below weight
    assert q.pos[2] == 0.0 and q.vel.tolist() == [0.0, 0.0, 0.0]
    q.set_hover((0, 0, -0.5))
    q.sigma = [0.0] * 4
    for _ in range(2000):
        q.step([0.0] * 4)
        assert q.pos[2] <= 0.0
    assert q.on_ground
    assert q.impact_speed == pytest.approx(math.sqrt(2 * 9.81 * 0.5), rel=0.02)


def test_attitude_valid_through_a_flip():
    q = Quad(P)
    q.set_hover((0, 0, -50))
    q.omega = [2 * math.pi, 0.0, 0.0]  # one roll revolution per second, torque-free
    s = P.hover_sigma
    rolls = []
    for _ in range(1000):
        q.step([s] * 4)
        assert abs(sum(v * v for v in q.q) - 1.0) < 1e-12
        rolls.append(q.state[5])
    assert all(math.isfinite(r) for r in rolls)
    # After one full revolution the vehicle is level again.
    yaw, pitch, roll = q.euler
    assert abs(roll) < 1e-6 and abs(pitch) < 1e-6


def test_euler_quaternion_round_trip():
    rng = np.random.default_rng(1)
    for _ in range(200):
        e = (rng.uniform(-math.pi, math.pi), rng.uniform(-1.5, 1.5), rng.uniform(-math.pi, math.pi))
        assert euler_from_quat(quat_from_euler(*e)) == pytest.approx(e, abs=1e-9)


def test_rows_of_one_fleet_array_fly_as_standalone_quads():
    """Quads living in rows of one airframe array (as a fleet's) step exactly as
    standalone ones, and each step changes only its own row."""
    rng = np.random.default_rng(7)
    n = 5
    singles = [Quad(P) for _ in range(n)]
    arr = np.zeros(n, AIRFRAME)
    rows = [Quad(P, array=arr, row=i) for i in range(n)]
    for i in range(n):
        x0 = np.concatenate([rng.uniform(-2, 2, 3) - [0, 0, 3], rng.uniform(-0.3, 0.3, 3),
                             rng.uniform(-1, 1, 6)])
        singles[i].set_state(x0)
        rows[i].set_state(x0)
    for _ in range(1000):
        cmd = rng.uniform(300, 700, (n, 4))
        for i in range(n):
            before = arr.copy()
            singles[i].step(cmd[i].tolist())
            rows[i].step(cmd[i].tolist())
            others = [j for j in range(n) if j != i]
            assert arr[others].tobytes() == before[others].tobytes()
    for i in range(n):
        assert singles[i].state == rows[i].state
        assert singles[i].sigma.tolist() == rows[i].sigma.tolist()
    assert arr["pos"].shape == (n, 3)


def test_bad_construction():
    with pytest.raises(ValueError, match="motor_tau"):
        Quad(P, motor_tau=0)
    with pytest.raises(ValueError, match="below the ground"):
        Quad(P, position=(0, 0, 1))
    with pytest.raises(ValueError, match="state"):
        Quad(P).set_state([0] * 11)
