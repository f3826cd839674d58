"""The control-barrier filter (mavform.station.planning.BarrierFilter): closed form, and
the V of five pushed by a gust into its leader (opt-in StationConfig.barrier)."""

import math

import pytest

from mavform.station.planning import BarrierFilter, Setpoint


def approach(f, speed=0.5, x0=3.0, dt=0.02, until=2.0):
    """A body comes at constant ``speed`` along -x at a vehicle hovering at the origin."""
    own, sp = (0.0, 0.0, -1.0), Setpoint((0.0, 0.0, -1.0))
    rows = []
    for k in range(int(until / dt) + 1):
        t = k * dt
        q = (x0 - speed * t, 0.0, -1.0)
        rows.append((t, q, f.apply(t, sp, own, {7: q})))
    return own, sp, rows


def test_far_body_leaves_the_setpoint_alone():
    f = BarrierFilter(0.65, alpha=4.0)
    _, sp, rows = approach(f, until=1.0)       # the body stays beyond 2.5 m
    assert all(out is sp for _, _, out in rows) and not f.active


def test_barrier_condition_holds_for_a_body_approaching_at_constant_speed():
    """The modelled loop acceleration of the output meets the second-order barrier
    exactly when active: n.a = -(|v_rel|^2 + alpha dh/dt + alpha^2 h / 2) / rho."""
    R, alpha, speed = 0.65, 4.0, 0.5
    f = BarrierFilter(R, alpha=alpha, release=100.0)
    own, sp, rows = approach(f, speed=speed, until=4.8)
    active = 0
    for t, q, out in rows:
        if t < 1.0:                           # the tracker has the body's speed by now
            continue
        rho = q[0] - own[0]
        h = rho * rho - R * R
        hdot = -2.0 * rho * speed              # closing at ``speed``
        a_min = -(speed * speed + alpha * hdot + 0.5 * alpha * alpha * h) / rho
        # the position loop's model on the output setpoint (own at rest), along n = -x
        a = -(f.kp * (out.pos[0] - own[0]) + f.kd * out.vel[0])
        if a_min > 0.0:
            active += 1
            assert out.avoiding
            assert a == pytest.approx(a_min, rel=1e-3, abs=1e-3)
            # moved away from the body (along -x), never sideways or up
            assert out.pos[0] < 0.0 and out.pos[1] == pytest.approx(0.0, abs=1e-12)
        else:
            assert a >= a_min - 1e-9
    assert active > 10
    # The velocity feed-forward never asks to close faster than the first-order barrier.
    for t, q, out in rows[50:]:
        rho = q[0]
        v_req = speed - 0.5 * alpha * (rho * rho - R * R) / rho   # away from the body (-x)
        assert -out.vel[0] >= v_req - 1e-3


def test_leader_share_halves_and_bounds_the_shift_and_it_comes_back_smoothly():
    full, half = BarrierFilter(0.65), BarrierFilter(0.65, share=0.5, max_shift=0.3)
    own, sp = (0.0, 0.0, -1.0), Setpoint((0.0, 0.0, -1.0))
    for k in range(60):                       # a body parked 0.6 m away (inside R)
        t = 0.02 * k
        a = full.apply(t, sp, own, {1: (0.6, 0.0, -1.0)})
        b = half.apply(t, sp, own, {1: (0.6, 0.0, -1.0)})
    assert math.dist(b.pos, sp.pos) <= 0.3 + 1e-12
    # less modelled push-back acceleration (position shift and velocity ff)
    push = lambda o: -(full.kp * o.pos[0] + full.kd * o.vel[0])
    assert 0.0 < push(b) < push(a)
    # The body leaves: the shift goes back at the release speed, monotonically.
    prev = math.dist(b.pos, sp.pos)
    for k in range(60, 200):
        b = half.apply(0.02 * k, sp, own, {})
        d = math.dist(b.pos, sp.pos)
        assert d <= prev + 1e-12 and prev - d <= half.release * 0.02 + 1e-9
        prev = d
    assert b is sp and not half.active


def test_v_of_five_gust_into_the_leader_makes_no_contact(tmp_path):
    """lab seed 8: a 1.5 N, 2 s gust pushes vehicle 2 at the leader (a contact without
    the barrier filter)."""
    from mavform.sim.demo import DemoOptions, run_demo

    s = run_demo(DemoOptions(plan="box", vehicles=5, profile="lab", seed=8,
                             out=str(tmp_path / "v5"), plots=False, workers=1,
                             inject=["gust:vehicle=2,fx=1.5,at=12,for=2"],
                             station={"barrier": (0.65, 4.0)}))
    assert [c for c in s["crashes"] if "contact" in c["why"]] == []
    assert s["min_separation_m"] >= 0.6, s["min_separation_m"]
