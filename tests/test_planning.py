"""Planners and safety filters, flown against a double-integrator vehicle model.

The vehicle model is the paper's LQR reduced to its position loops: with the
attitude loop taken as fast, x'' = g * pitch and the K of Eq. 10 give
a = kp (p_ref - p) + kd (v_ref - v) + a_ff with kp = g 0.7071/1.734 = 4.0 1/s^2,
kd = g 0.5916/1.734 = 3.35 1/s in x, y and kp = 2.7689/m = 3.91, kd = 2.8156/m = 3.97
in z (m = 0.709 kg).
"""

import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mavform.core.frames import MocapFrame, RigidBody
from mavform.core.rotations import wrap_pi
from mavform.station.planning import (
    FollowerPlanner,
    Geofence,
    SeparationFilter,
    Setpoint,
    WaypointPlanner,
    follower_slot,
    preflight_check,
    preflight_fleet,
)
from mavform.station.plans import (
    CAPTURE_VOLUME,
    DEFAULT_GEOFENCE,
    Plan,
    Waypoint,
    builtin_plan,
    load_fleet,
)

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"
G = 9.81
KP = (G * 0.7071 / 1.734, G * 0.7071 / 1.734, 2.7689 / 0.709)
KD = (G * 0.5916 / 1.734, G * 0.5916 / 1.734, 2.8156 / 0.709)
SIM_DT = 0.001
MOCAP_EVERY = 20          # 50 Hz
MOCAP_LATENCY = 0.010     # s
MOCAP_SIGMA = 0.0005      # m


class DoubleIntegrator:
    """Point-mass vehicle with the paper's position-loop gains tracking a Setpoint."""

    def __init__(self, pos):
        self.p = [float(x) for x in pos]
        self.v = [0.0, 0.0, 0.0]

    def step(self, sp: Setpoint, dt: float) -> None:
        for i in range(3):
            a = sp.acc[i] + KP[i] * (sp.pos[i] - self.p[i]) + KD[i] * (sp.vel[i] - self.v[i])
            self.p[i] += self.v[i] * dt + 0.5 * a * dt * dt
            self.v[i] += a * dt


# --------------------------------------------------------------------------- leader


def test_box_reference_is_shaped_and_its_feedforward_is_its_derivative():
    plan = builtin_plan("box")
    wp = WaypointPlanner(plan, t0=0.0)
    assert wp.duration == pytest.approx(52.0 + 8 * 0.25 * math.pi / 2.0)   # 55.14 s
    s = wp.sample(0.001)
    speed = np.linalg.norm(s.vel, axis=1)
    acc = np.linalg.norm(s.acc, axis=1)
    assert speed.max() == pytest.approx(0.25, abs=1e-9)
    assert acc.max() <= plan.accel + 1e-9 and acc.max() > 0.99 * plan.accel
    # Analytic feed-forward = the derivative of the position (and of the velocity).
    num_v = np.gradient(s.pos, s.t, axis=0)
    num_a = np.gradient(s.vel, s.t, axis=0)
    assert np.abs(num_v - s.vel).max() < 1e-4
    assert np.abs(num_a - s.acc)[1:-1].max() < 5e-3
    # Continuous position, velocity and acceleration (bounded jerk: amax * pi / T = 8 m/s^3).
    assert np.abs(np.diff(s.pos, axis=0)).max() <= 0.25 * 0.001 + 1e-12
    assert np.abs(np.diff(s.acc, axis=0)).max() / 0.001 < 8.0 + 1e-3
    # Each corner reached at rest and held for 3 s.
    for i, w in enumerate(plan.waypoints[:-1]):
        at = np.all(np.abs(s.pos - np.array(w.pos)) < 1e-9, axis=1) & (speed < 1e-12)
        held = at.sum() * 0.001
        assert held == pytest.approx(3.0, abs=0.01), i
    end = wp.step(wp.duration + 1.0)
    assert end.done and end.pos == (0.0, 0.0, -1.0) and end.vel == (0.0, 0.0, 0.0)
    assert not wp.step(0.0 + 10.0).done


def test_first_step_latches_the_start_time_and_the_start_is_shaped():
    plan = Plan((Waypoint((1.0, 0.0, -1.0), hold=0.0),), speed=0.5, accel=0.5)
    wp = WaypointPlanner(plan, start=(0.0, 0.0, -0.3))
    first = wp.step(100.0)
    assert first.pos == (0.0, 0.0, -0.3) and first.vel == (0.0, 0.0, 0.0)
    assert wp.step(100.02).pos == pytest.approx((0.0, 0.0, -0.3), abs=1e-3)   # no jump
    assert wp.step(100.0 + wp.duration).done


def test_short_segment_uses_a_lower_peak_speed():
    plan = Plan((Waypoint((0.05, 0.0, -1.0)),), speed=1.0, accel=0.5, hold=0.0)
    s = WaypointPlanner(plan, start=(0.0, 0.0, -1.0)).sample(0.001)
    vpk = np.linalg.norm(s.vel, axis=1).max()
    assert vpk == pytest.approx(math.sqrt(2 * 0.5 * 0.05 / math.pi), rel=1e-3)
    assert np.linalg.norm(s.acc, axis=1).max() <= 0.5 + 1e-9
    assert s.pos[-1] == pytest.approx([0.05, 0.0, -1.0])


def test_yaw_turns_the_shortest_way_rate_limited():
    plan = Plan((Waypoint((0, 0, -1), yaw=math.radians(-170)),), yaw_rate=math.radians(30),
                yaw_accel=math.radians(60), hold=0.0)
    wp = WaypointPlanner(plan, start_yaw=math.radians(170))
    s = wp.sample(0.001)
    # 20 deg through 180, not 340 deg back through 0.
    assert np.all(np.abs(np.cos(s.yaw) + 1.0) < 1.0 - math.cos(math.radians(10)) + 1e-9)
    assert np.all(s.yaw_rate >= -1e-12)
    assert np.abs(s.yaw_rate).max() <= math.radians(30) + 1e-9
    assert wrap_pi(s.yaw[-1] - math.radians(-170)) == pytest.approx(0.0, abs=1e-9)
    unwrapped = np.unwrap(s.yaw)
    assert np.abs(np.gradient(unwrapped, s.t) - s.yaw_rate).max() < 1e-3


# --------------------------------------------------------------------------- follower


def fly_follower(feedforward=True, offset=(-1.0, 0.0, 0.0), seed=1, dropouts=(), jumps=(),
                 **kw):
    """Leader flies the box (DI tracking its reference), follower DI tracks FollowerPlanner
    setpoints built from 50 Hz noisy, 10 ms late MOCAP samples of the leader."""
    rng = np.random.default_rng(seed)
    plan = builtin_plan("box")
    lp = WaypointPlanner(plan, t0=0.0)
    fp = FollowerPlanner(offset, feedforward=feedforward, **kw)
    p0 = plan.waypoints[0].pos
    lead = DoubleIntegrator(p0)
    fol = DoubleIntegrator([a + b for a, b in zip(p0, offset)])
    pending = []
    err = []
    lsp = fsp = None
    for k in range(int((lp.duration + 2.0) / SIM_DT)):
        t = k * SIM_DT
        if k % MOCAP_EVERY == 0:
            lsp = lp.step(t)
            if not any(a <= t < b for a, b in dropouts):
                z = [lead.p[i] + rng.normal(0.0, MOCAP_SIGMA) for i in range(3)]
                if any(abs(t - j) < 1e-9 for j in jumps):
                    z[0] += 0.3                                   # a MOCAP "jump"
                pending.append((t + MOCAP_LATENCY, t, z))
        while pending and pending[0][0] <= t + 1e-12:
            _, tc, z = pending.pop(0)
            fp.update_leader(tc, z, 0.0)
        if k % MOCAP_EVERY == 0:
            fp.update_own(t, fol.p, 0.0)
            fsp = fp.step(t)
        lead.step(lsp, SIM_DT)
        fol.step(fsp, SIM_DT)
        if t > 1.0:
            err.append([fol.p[i] - lead.p[i] - offset[i] for i in range(3)])
    e = np.linalg.norm(np.array(err), axis=1)
    return math.sqrt(float(np.mean(e * e))), float(e.max()), fp


def test_feedforward_cuts_the_box_follower_error_several_fold():
    rms_chase, max_chase, _ = fly_follower(feedforward=False)
    rms_ff, max_ff, _ = fly_follower(feedforward=True)
    print(f"follower RMS error on the box: position only {rms_chase:.4f} m "
          f"(max {max_chase:.3f}), with feed-forward {rms_ff:.4f} m (max {max_ff:.3f})")
    # PAPER.md's linear check: ~0.16 m chasing the position, ~0.04 m with velocity FF.
    assert 0.10 < rms_chase < 0.20
    assert rms_ff < 0.04
    assert rms_chase / rms_ff > 5.0
    rms_v, _, _ = fly_follower(feedforward=True, accel_feedforward=False)
    assert rms_ff < rms_v < 0.05          # velocity alone: close to PAPER.md's 0.04 m


def test_follower_rejects_jumps_and_rides_through_short_dropouts():
    clean, _, _ = fly_follower()
    rms, mx, fp = fly_follower(jumps=(5.0, 15.0, 30.0), dropouts=((10.0, 10.2), (20.0, 20.3)))
    assert fp.rejected == 3 and fp.restarts == 0
    assert rms < clean * 1.5 and mx < 0.05


def test_single_jump_does_not_move_the_setpoint():
    fp = FollowerPlanner((-1.0, 0.0, 0.0))
    for k in range(50):
        fp.update_leader(k * 0.02, (0.5, 0.5, -1.0), 0.0)
    before = fp.step(0.99).pos
    fp.update_leader(1.0, (0.9, 0.5, -1.0), 0.0)      # 0.4 m jump for one frame
    fp.update_leader(1.02, (0.5, 0.5, -1.0), 0.0)
    after = fp.step(1.03).pos
    assert math.dist(before, after) < 0.005
    assert after == pytest.approx((-0.5, 0.5, -1.0), abs=0.005)


def test_a_real_relocation_is_reacquired_and_rejoined_without_a_jump():
    fp = FollowerPlanner((-1.0, 0.0, 0.0), rejoin_speed=0.5)
    t = 0.0
    for _ in range(50):
        fp.update_leader(t, (0.0, 0.0, -1.0), 0.0)
        fp.step(t)
        t += 0.02
    outs = []
    for _ in range(200):                                # the leader is now 0.5 m away
        fp.update_leader(t, (0.5, 0.0, -1.0), 0.0)
        outs.append(fp.step(t).pos)
        t += 0.02
    assert fp.restarts == 1
    steps = np.linalg.norm(np.diff(np.array(outs), axis=0), axis=1)
    assert steps.max() <= 0.5 * 0.02 + 1e-3             # rejoin at <= 0.5 m/s
    assert outs[-1] == pytest.approx((-0.5, 0.0, -1.0), abs=1e-3)


def test_leader_lost_holds_own_place_never_the_last_point_then_rejoins():
    fp = FollowerPlanner((-1.0, 0.0, 0.0), timeout=0.3, rejoin_speed=0.5)
    t = 0.0
    for _ in range(100):                                 # leader flying +x at 0.5 m/s
        fp.update_leader(t, (0.5 * t, 0.0, -1.0), 0.0)
        fp.update_own(t, (0.5 * t - 1.02, 0.01, -1.0), 0.0)
        sp = fp.step(t)
        assert not sp.leader_lost
        t += 0.02
    own_at_loss = None
    lost = []
    for _ in range(100):                                 # 2 s without the leader
        fp.update_own(t, (0.5 * 2.0 - 1.02, 0.01, -1.0), 0.0)
        sp = fp.step(t)
        if sp.leader_lost and own_at_loss is None:
            own_at_loss = sp.pos
        lost.append(sp)
        t += 0.02
    held = [s for s in lost if s.leader_lost]
    assert held and all(s.hold and s.vel == (0.0, 0.0, 0.0) for s in held)
    assert all(s.pos == held[0].pos for s in held)              # it stays put
    assert held[0].pos == pytest.approx((0.5 * 2.0 - 1.02, 0.01, -1.0))   # its own place
    # Before the timeout the estimate coasts; it never runs on after the leader.
    assert max(s.pos[0] for s in lost) < 0.5 * 2.0 - 1.0 + 0.5 * 0.3 + 0.01
    # The leader comes back 1 m further on: the setpoint rejoins at <= 0.5 m/s.
    outs = []
    for _ in range(250):
        fp.update_leader(t, (2.0, 0.0, -1.0), 0.0)
        sp = fp.step(t)
        assert not sp.leader_lost
        outs.append(sp.pos)
        t += 0.02
    steps = np.linalg.norm(np.diff(np.array([held[-1].pos] + outs), axis=0), axis=1)
    assert steps.max() <= 0.5 * 0.02 + 1e-6
    assert outs[-1] == pytest.approx((1.0, 0.0, -1.0), abs=1e-3)


def test_follower_needs_somewhere_to_hold():
    with pytest.raises(ValueError, match="no leader sample, own position or start"):
        FollowerPlanner().step(0.0)
    sp = FollowerPlanner(start=(0.0, 1.0, -1.0)).step(0.0)
    assert sp.leader_lost and sp.pos == (0.0, 1.0, -1.0)


def test_prediction_covers_capture_latency_and_the_extra_latency():
    v = (0.4, -0.2, 0.1)
    fp = FollowerPlanner((0.0, 0.0, 0.0), latency=0.05)
    for k in range(100):
        tc = k * 0.02
        fp.update_leader(tc, tuple(vi * tc for vi in v), 0.0)
    t_now = 99 * 0.02 + 0.012                           # frame captured 12 ms ago
    sp = fp.step(t_now)
    assert sp.pos == pytest.approx(tuple(vi * (t_now + 0.05) for vi in v), abs=1e-3)
    assert sp.vel == pytest.approx(v, abs=1e-3)
    assert sp.acc == pytest.approx((0.0, 0.0, 0.0), abs=1e-2)


def test_heading_offset_rotates_with_the_leader_and_feeds_the_rotation_forward():
    fp = FollowerPlanner((-1.0, 0.0, 0.0), "heading")
    w = math.radians(20)
    for k in range(200):                                # leader turning on the spot
        tc = k * 0.02
        fp.update_leader(tc, (0.5, 0.5, -1.0), wrap_pi(math.pi / 2 + w * tc))
    t = 199 * 0.02
    yaw = math.pi / 2 + w * t
    sp = fp.step(t)
    assert sp.pos == pytest.approx((0.5 - math.cos(yaw), 0.5 - math.sin(yaw), -1.0), abs=5e-3)
    assert sp.yaw_rate == pytest.approx(w, abs=1e-3)
    # The velocity feed-forward is the derivative of the slot position.
    assert sp.vel == pytest.approx((w * math.sin(yaw), -w * math.cos(yaw), 0.0), abs=5e-3)
    fp2 = FollowerPlanner((-1.0, 0.0, 0.0), "heading")
    fp2.update_leader(0.0, (0.0, 0.0, -1.0), math.pi / 2)     # facing east
    assert fp2.step(0.0).pos == pytest.approx((0.0, -1.0, -1.0))


def test_follower_slot_in_the_world_and_in_the_leaders_heading_frame():
    """A leader at (2, 3, -1) facing east (yaw 90 deg), the slot 1 m behind it."""
    lp, east = (2.0, 3.0, -1.0), math.pi / 2
    # World frame: 1 m south of the leader (-x), whatever its heading.
    assert follower_slot(lp, (-1.0, 0.0, 0.0)) == (1.0, 3.0, -1.0)
    assert follower_slot(lp, (-1.0, 0.0, 0.0), "world", east) == (1.0, 3.0, -1.0)
    # Heading frame: 1 m behind an east-facing leader is 1 m west (-y).
    assert follower_slot(lp, (-1.0, 0.0, 0.0), "heading", east) == pytest.approx((2.0, 2.0, -1.0))
    # 1 m to its right (+y in its frame) is 1 m south; z is never rotated.
    assert follower_slot(lp, (0.0, 1.0, 0.5), "heading", east) == pytest.approx((1.0, 3.0, -0.5))
    assert follower_slot(lp, (-1.0, 0.0, 0.0), "heading", 0.0) == (1.0, 3.0, -1.0)
    # Arrays: K samples at once, the same numbers.
    P = np.array([lp, (0.0, 0.0, -2.0)])
    yaw = np.array([east, math.pi])
    np.testing.assert_allclose(follower_slot(P, (-1.0, 0.0, 0.0), "heading", yaw),
                               [[2.0, 2.0, -1.0], [1.0, 0.0, -2.0]], atol=1e-12)
    np.testing.assert_allclose(follower_slot(P, (-1.0, 0.0, 0.0), "world", yaw),
                               [[1.0, 3.0, -1.0], [-1.0, 0.0, -2.0]])
    with pytest.raises(ValueError, match="offset frame"):
        follower_slot(lp, (-1.0, 0.0, 0.0), "body")


# --------------------------------------------------------------------------- separation

coord = st.floats(-3.0, 3.0, allow_nan=False)
vec = st.tuples(coord, coord, coord)


@settings(max_examples=300, deadline=None)
@given(st.lists(st.tuples(vec, vec, vec, st.tuples(coord, coord, coord)), min_size=1,
                max_size=12),
       st.floats(0.2, 1.0), st.floats(0.0, 0.3))
def test_separation_output_is_never_inside_the_sphere(seq, dmin, margin):
    f = SeparationFilter(dmin, margin)
    R = dmin + margin
    for k, (own, other, want, vel) in enumerate(seq):
        sp = f.apply(0.02 * k, Setpoint(want, vel), own, other)
        assert math.dist(sp.pos, other) >= R - 1e-9
        assert sp.is_finite()


@settings(max_examples=100, deadline=None)
@given(st.lists(st.tuples(st.tuples(*[st.floats(-0.03, 0.03)] * 3),
                          st.tuples(*[st.floats(-0.02, 0.02)] * 3)), min_size=5, max_size=60),
       vec, vec)
def test_separation_output_moves_at_a_bounded_rate(walk, d0, q0):
    """Desired point and other body random-walk: the output never jumps."""
    f = SeparationFilter(max_speed=1.0)
    d, q = np.array(d0), np.array(q0)
    prev = f.apply(0.0, Setpoint(tuple(d)), tuple(d), tuple(q)).pos
    dt = 0.02
    for k, (dd, dq) in enumerate(walk, start=1):
        d, q = d + dd, q + dq
        vd = tuple(np.array(dd) / dt)
        out = f.apply(k * dt, Setpoint(tuple(d), vd), prev, tuple(q)).pos
        bound = 2.0 * max(1.0, float(np.linalg.norm(vd))) * dt + float(np.linalg.norm(dq))
        assert math.dist(out, prev) <= bound + 1e-9
        assert math.dist(out, q) >= f.radius - 1e-9
        prev = out


def test_separation_passes_through_when_nothing_is_near():
    f = SeparationFilter()
    sp = Setpoint((0.0, 0.0, -1.0), (0.2, 0.0, 0.0), (0.1, 0.0, 0.0), 0.3, 0.1)
    for k in range(10):
        out = f.apply(0.02 * k, sp, sp.pos, (3.0, 0.0, -1.0))
        assert out == sp
    assert f.apply(0.3, sp, sp.pos, []) == sp


def lateral_sign_changes(x, band=0.005):
    s = np.sign(x[np.abs(x) > band])
    return int(np.sum(s[1:] != s[:-1]))


def head_on(speed=0.5, yoff=0.0, length=3.0, seed=2):
    """Two DI vehicles swap places along x, each filtering its setpoint against the other."""
    rng = np.random.default_rng(seed)
    pa, pb = (0.0, yoff, -1.0), (length, -yoff, -1.0)
    mk = lambda a, b: WaypointPlanner(Plan((Waypoint(b, hold=2.0),), speed=speed, accel=1.0),
                                      start=a, t0=0.0)
    plan_a, plan_b = mk(pa, pb), mk(pb, pa)
    fa, fb = SeparationFilter(0.6), SeparationFilter(0.6)
    va, vb = DoubleIntegrator(pa), DoubleIntegrator(pb)
    dmin, lat_a, lat_b, sps = 9.0, [], [], []
    for k in range(int((plan_a.duration + 2.0) / SIM_DT)):
        t = k * SIM_DT
        if k % MOCAP_EVERY == 0:
            ma = [x + rng.normal(0, MOCAP_SIGMA) for x in va.p]
            mb = [x + rng.normal(0, MOCAP_SIGMA) for x in vb.p]
            da, db = plan_a.step(t), plan_b.step(t)
            sa, sb = fa.apply(t, da, ma, mb), fb.apply(t, db, mb, ma)
            lat_a.append(sa.pos[1] - da.pos[1])
            lat_b.append(sb.pos[1] - db.pos[1])
            sps.append((sa, sb))
        va.step(sa, SIM_DT)
        vb.step(sb, SIM_DT)
        dmin = min(dmin, math.dist(va.p, vb.p))
    return dmin, np.array(lat_a), np.array(lat_b), va.p, vb.p, sps


@pytest.mark.parametrize("speed,yoff", [(0.5, 0.0), (0.5, 0.2), (1.0, 0.0), (0.25, 0.0)])
def test_head_on_swap_keeps_separation_and_never_oscillates(speed, yoff):
    dmin, lat_a, lat_b, pa, pb, sps = head_on(speed, yoff)
    print(f"head-on swap at {speed} m/s, lateral offset {yoff} m: min separation {dmin:.3f} m")
    assert dmin >= 0.6
    # Each swerves to one side only, out and back: no sign change of the lateral command.
    assert lateral_sign_changes(lat_a) == 0 and lateral_sign_changes(lat_b) == 0
    # Both turn right (A flies +x so right is +y; B flies -x so right is -y).
    assert lat_a.max() > 0.2 and lat_b.min() < -0.2
    assert lat_a.min() > -0.005 and lat_b.max() < 0.005
    # They really swapped, and arrived.
    assert pa == pytest.approx([3.0, -yoff, -1.0], abs=0.01)
    assert pb == pytest.approx([0.0, yoff, -1.0], abs=0.01)
    # Continuous, bounded-rate setpoints.
    for i in (0, 1):
        pos = np.array([s[i].pos for s in sps])
        assert np.linalg.norm(np.diff(pos, axis=0), axis=1).max() < 2.2 * max(1.0, speed) * 0.02


def test_flying_through_a_hovering_vehicle_goes_round_it():
    """The paper's obstacle test: one hovers, the other's plan runs straight through it."""
    hover = (1.5, 0.0, -1.0)
    plan = WaypointPlanner(Plan((Waypoint((3.0, 0.0, -1.0), hold=1.0),), speed=0.5),
                           start=(0.0, 0.0, -1.0), t0=0.0)
    f = SeparationFilter()
    v, h = DoubleIntegrator((0.0, 0.0, -1.0)), DoubleIntegrator(hover)
    hold = Setpoint(hover)
    dmin, lat = 9.0, []
    for k in range(int((plan.duration + 3.0) / SIM_DT)):
        t = k * SIM_DT
        if k % MOCAP_EVERY == 0:
            d = plan.step(t)
            sp = f.apply(t, d, v.p, h.p)
            lat.append(sp.pos[1])
        v.step(sp, SIM_DT)
        h.step(hold, SIM_DT)
        dmin = min(dmin, math.dist(v.p, h.p))
    assert dmin >= 0.6
    assert lateral_sign_changes(np.array(lat)) == 0 and max(lat) > 0.3
    assert v.p == pytest.approx([3.0, 0.0, -1.0], abs=0.01)


def test_desired_point_on_the_far_side_slides_round_consistently():
    """A setpoint step to the far side of a hovering body: the straight line runs through it."""
    f = SeparationFilter()
    v = DoubleIntegrator((0.0, 0.0, -1.0))
    other = (1.0, 0.0, -1.0)
    goal = Setpoint((2.0, 0.0, -1.0))
    dmin, lat = 9.0, []
    for k in range(int(8.0 / SIM_DT)):
        t = k * SIM_DT
        if k % MOCAP_EVERY == 0:
            sp = f.apply(t, goal, v.p, other)
            lat.append(sp.pos[1])
        v.step(sp, SIM_DT)
        dmin = min(dmin, math.dist(v.p, other))
    assert dmin >= 0.6
    assert lateral_sign_changes(np.array(lat)) == 0 and max(lat) > 0.3   # round the right
    assert v.p == pytest.approx([2.0, 0.0, -1.0], abs=0.01)


def test_follower_at_one_metre_is_left_alone():
    f = SeparationFilter()
    rng = np.random.default_rng(0)
    for k in range(200):
        t = 0.02 * k
        lead = (0.25 * t + rng.normal(0, MOCAP_SIGMA), 0.0, -1.0)
        d = Setpoint((0.25 * t - 1.0, 0.0, -1.0), (0.25, 0.0, 0.0), (0.0, 0.0, 0.0))
        assert f.apply(t, d, d.pos, lead) == d


# --------------------------------------------------------------------------- geofence


def test_geofence_clamps_and_reports():
    g = Geofence(DEFAULT_GEOFENCE)
    inside = Setpoint((0.0, 0.0, -1.0), (0.5, 0.0, 0.0))
    assert g.apply(inside) is inside and g.breaches == 0
    out = g.apply(Setpoint((-2.0, 3.0, -1.0), (-0.5, 0.4, 0.1), (-1.0, 1.0, 0.0)))
    assert out.pos == (-1.25, 2.25, -1.0) and out.fenced
    assert out.vel == (0.0, 0.0, 0.1) and out.acc == (0.0, 0.0, 0.0)
    assert g.breaches == 1 and "x=-2.000 < -1.250" in g.last_breach
    assert g.breach((0, 0, -3.0)) == "z=-3.000 < -2.750"
    assert g.breach((0, 0, -1.0)) is None


# --------------------------------------------------------------------------- preflight


def test_box_with_the_papers_offset_passes_the_preflight_check():
    plan = builtin_plan("box")
    assert preflight_check(plan, (-1.0, 0.0, 0.0), CAPTURE_VOLUME, DEFAULT_GEOFENCE) == []
    # Why: the follower's x is the box's x in {0, 1} minus 1 m, i.e. in [-1, 0],
    # 0.5 m inside the volume's x >= -1.5 and 0.25 m inside the fence's x >= -1.25.
    s = WaypointPlanner(plan).sample(0.02)
    fx = s.pos[:, 0] - 1.0
    assert fx.min() == pytest.approx(-1.0) and fx.max() == pytest.approx(0.0)
    assert fx.min() - CAPTURE_VOLUME.lo[0] == pytest.approx(0.5)
    # The same check fails, naming the follower and the face, once the offset is too long.
    probs = preflight_check(plan, {"wing": (-1.4, 0.0, 0.0)})
    assert len(probs) == 1
    assert "wing" in probs[0] and "geofence" in probs[0] and "x down to -1.400 < -1.250" in probs[0]
    probs = preflight_check(plan, {"wing": (-1.6, 0.0, 0.0)})
    assert any("capture volume" in p and "x down to -1.600 < -1.500" in p for p in probs)


def test_preflight_finds_close_followers_and_bad_waypoints():
    plan = builtin_plan("box")
    probs = preflight_check(plan, [(-0.4, 0.0, 0.0)])
    assert len(probs) == 1 and "come within 0.400 m" in probs[0]
    probs = preflight_check(plan, [(-0.58, -0.58, 0.0), (-0.58, -0.3, 0.0)])
    assert any("follower 1" in p and "follower 2" in p and "0.280" in p for p in probs)
    out = Plan((Waypoint((0.0, 0.0, -1.0)), Waypoint((2.4, 0.0, -1.0))))
    probs = preflight_check(out, ())
    assert any("waypoint[1]" in p and "geofence" in p for p in probs)
    assert any("leader leaves the geofence" in p for p in probs)
    assert not any("capture volume" in p for p in probs)           # 2.4 < 2.5


def test_preflight_follows_a_heading_offset_round_a_turn():
    turn = Plan((Waypoint((0.5, 0.5, -1.0)), Waypoint((0.5, 0.5, -1.0), yaw=math.pi)), hold=1.0)
    assert preflight_check(turn, (-1.0, 0.0, 0.0)) == []
    # Facing south the follower is 1 m north of the leader (x = 1.5): fine; with 2 m it
    # would be at x = 2.5, beyond the fence.
    probs = preflight_check(turn, (-2.0, 0.0, 0.0), offset_frame="heading")
    assert any("x up to 2.500 > 2.250" in p for p in probs)
    assert not any("x up" in p for p in preflight_check(turn, (-2.0, 0.0, 0.0)))


@pytest.mark.parametrize("name", ["fleet-v5.toml", "fleet-chain3.toml"])
def test_shipped_fleets_pass_preflight(name):
    assert preflight_fleet(load_fleet(EXAMPLES / name)) == []


def test_preflight_fleet_catches_a_chain_that_leaves_the_volume(tmp_path):
    p = tmp_path / "f.toml"
    p.write_text('[fleet]\nplan = "box"\n'
                 '[[vehicle]]\nname = "a"\nsystem_id = 1\nbody = 1\nrole = "leader"\n'
                 '[[vehicle]]\nname = "b"\nsystem_id = 2\nbody = 2\nrole = "follower"\n'
                 'follows = "a"\noffset = [-1.0, 0.0, 0.0]\n'
                 '[[vehicle]]\nname = "c"\nsystem_id = 3\nbody = 3\nrole = "follower"\n'
                 'follows = "b"\noffset = [-1.0, 0.0, 0.0]\n')
    probs = preflight_fleet(load_fleet(p))
    assert any("vehicle 'c' leaves the capture volume" in q and "-2.000" in q for q in probs)
    assert not any("vehicle 'b'" in q for q in probs)


# --------------------------------------------------------------------------- keyframed slots

V_LINE = EXAMPLES / "fleet-v-to-line.toml"


def _slots_fleet(tmp_path, left, right, plan="hover", lead_start="[0.5, 0.5, -1.0]"):
    p = tmp_path / "f.toml"
    p.write_text(f'[fleet]\nplan = "{plan}"\n'
                 f'[[vehicle]]\nname = "lead"\nsystem_id = 1\nbody = 1\nrole = "leader"\n'
                 f'start = {lead_start}\n'
                 f'[[vehicle]]\nname = "left"\nsystem_id = 2\nbody = 2\nrole = "follower"\n'
                 f'follows = "lead"\nslots = {left}\n'
                 f'[[vehicle]]\nname = "right"\nsystem_id = 3\nbody = 3\nrole = "follower"\n'
                 f'follows = "lead"\nslots = {right}\n')
    return load_fleet(p)


def test_keyframed_slots_move_smoothly_in_the_offsets_frame():
    from mavform.station.plans import Slots

    s = Slots([[0.0, -1.0, 0.0, 0.0], [2.0, -1.0, 0.0, 0.0], [6.0, 0.0, 1.0, 0.0]])
    t = np.linspace(-1.0, 8.0, 9001)
    off, rate, acc = s.at(t)
    assert np.allclose(off[t <= 2.0], (-1.0, 0.0, 0.0)) and np.allclose(off[t >= 6.0], (0, 1, 0))
    h = t[1] - t[0]
    assert np.allclose(np.gradient(off, h, axis=0)[1:-1], rate[1:-1], atol=1e-4)   # its rate
    assert np.allclose(np.gradient(rate, h, axis=0)[1:-1], acc[1:-1], atol=1e-3)
    assert np.abs(np.diff(rate, axis=0)).max() < 1e-3          # C1: no jump in the rate
    assert abs(np.linalg.norm(rate, axis=1).max() - 1.875 * math.sqrt(2) / 4) < 1e-3
    # The one slot function: at a time, in the world and in the heading frame.
    assert follower_slot((1.0, 1.0, -1.0), s, "world", 0.0, t=4.0) == (0.5, 1.5, -1.0)
    x, y, z = follower_slot((0.0, 0.0, -1.0), s, "heading", math.pi / 2, t=6.0)
    assert (round(x, 9), round(y, 9), z) == (-1.0, 0.0, -1.0)
    P = follower_slot(np.zeros((3, 3)), s, "world", np.zeros(3), t=np.array([0.0, 4.0, 9.0]))
    assert np.allclose(P, [(-1, 0, 0), (-0.5, 0.5, 0), (0, 1, 0)])
    assert follower_slot((0.0, 0.0, -1.0), s) == (-1.0, 0.0, -1.0)     # before the mission


def test_follower_flies_its_slots_from_the_leaders_mission_start_with_their_rate():
    from mavform.station.plans import Slots

    s = Slots([[0.0, -1.0, 0.0, 0.0], [1.0, -1.0, 0.0, 0.0], [3.0, -1.0, 1.0, 0.0]])
    f = FollowerPlanner(slots=s, latency=0.0)
    for k in range(300):                                  # a leader hovering at the origin
        f.update_leader(k * 0.02, (0.0, 0.0, -1.0), 0.0)
    assert f.target(5.0).pos == pytest.approx((-1.0, 0.0, -1.0), abs=1e-6)  # not started
    f.start_slots(4.0)
    f.start_slots(4.5)                                    # the first start counts
    sp = f.target(6.0)                                    # 2 s in: half way, at full rate
    assert sp.pos == pytest.approx((-1.0, 0.5, -1.0), abs=1e-3)
    assert sp.vel[1] == pytest.approx(1.875 / 2, abs=1e-3)
    assert f.target(8.0).pos == pytest.approx((-1.0, 1.0, -1.0), abs=1e-3)


def test_preflight_refuses_slots_that_cross_naming_the_pair_and_the_time(tmp_path):
    fleet = load_fleet(V_LINE)
    assert preflight_fleet(fleet) == []
    # The right wing swings across in front of the leader: within 0.6 m at t = 5 s.
    bad = _slots_fleet(tmp_path, "[[0.0, -0.9, -0.9, 0.0]]",
                       "[[0.0, 0.0, 0.9, 0.0], [3.0, 0.0, 0.9, 0.0], [7.0, 0.0, -0.9, 0.0]]")
    (msg,) = preflight_fleet(bad)
    assert "vehicle 'lead' and vehicle 'right' come within 0.000 m" in msg and "\n" not in msg
    assert "at t=5.00 s" in msg
    # With tracking lag: the right wing moves into the left's place as the left moves
    # out, 0.7 m apart on their references; with one lagging (0.2 s) they are not.
    near = _slots_fleet(tmp_path, "[[2.0, -1.0, 0.0, 0.0], [4.0, -1.0, -0.7, 0.0]]",
                        "[[2.0, -1.0, 0.7, 0.0], [4.0, -1.0, 0.0, 0.0]]")
    assert preflight_fleet(near, lag=(0.0, 0.0)) == []
    (msg,) = preflight_fleet(near)
    assert msg.startswith("vehicle 'left' and vehicle 'right' come within 0.5") and \
        "with tracking lag" in msg and "t=3." in msg


# --------------------------------------------------------------------------- fleets


def _yaw_quat(yaw):
    return (math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2))


def fly_fleet(fleet, plan=None, seconds=None, seed=3):
    """A fleet's planners as its ground stations run them, without the stations: the
    leader's WaypointPlanner, each follower's FollowerPlanner fed the MOCAP of the
    vehicle it follows (a leader or a follower: chains) and its own. Every vehicle a DI
    that holds its setpoint's heading; MOCAP frames of all bodies at 50 Hz, 10 ms late.
    Returns the vehicles, the least distance between two, each follower's largest
    distance from its slot (after 2 s) and the setpoint flags seen."""
    rng = np.random.default_rng(seed)
    lead = fleet.leaders[0]
    plan = plan or fleet.plans[lead.name]
    planners = {v.name: (WaypointPlanner(plan, start=v.start, t0=0.0) if v.is_leader else
                         FollowerPlanner(v.offset, v.offset_frame, start=v.start))
                for v in fleet.vehicles}
    veh = {v.name: DoubleIntegrator(v.start) for v in fleet.vehicles}
    yaw = {v.name: plan.yaw_of(0) for v in fleet.vehicles}
    body = {v.name: v.body for v in fleet.vehicles}
    duration = seconds or WaypointPlanner(plan).duration + 2.0
    dt = 0.002
    every = int(0.02 / dt)
    pending, sps, dmin, err = [], {}, 9.0, {v.name: [] for v in fleet.vehicles if not v.is_leader}
    flags = set()
    seq = 0
    for k in range(int(duration / dt)):
        t = k * dt
        if k % every == 0:
            bodies = {body[n]: RigidBody(body[n], tuple(x + rng.normal(0, MOCAP_SIGMA)
                                                        for x in d.p), _yaw_quat(yaw[n]))
                      for n, d in veh.items()}
            pending.append(MocapFrame(seq, t, bodies, t + MOCAP_LATENCY))
            seq += 1
        while pending and pending[0].t_received <= t + 1e-12:
            f = pending.pop(0)
            for v in fleet.vehicles:
                if not v.is_leader:
                    up, own = f.body(body[v.follows]), f.body(v.body)
                    planners[v.name].update_leader(f.t_capture, up.pos, up.yaw)
                    planners[v.name].update_own(f.t_capture, own.pos, own.yaw)
        if k % every == 0:
            sps = {n: pl.step(t) for n, pl in planners.items()}
            yaw.update({n: sp.yaw for n, sp in sps.items()})
            if t > 0.1:             # followers hold until the first frame arrives
                for sp in sps.values():
                    flags.update(sp.flags)
        for n, d in veh.items():
            d.step(sps[n], dt)
        ps = list(veh.values())
        for i in range(len(ps)):
            for j in range(i + 1, len(ps)):
                dmin = min(dmin, math.dist(ps[i].p, ps[j].p))
        if t > 2.0:
            for v in fleet.vehicles:
                if not v.is_leader:
                    slot = follower_slot(veh[v.follows].p, v.offset, v.offset_frame, yaw[v.follows])
                    err[v.name].append(math.dist(veh[v.name].p, slot))
    return veh, dmin, {n: max(e) for n, e in err.items()}, flags


def test_chain_of_three_flies_the_box_in_formation():
    fleet = load_fleet(EXAMPLES / "fleet-chain3.toml")
    veh, dmin, err, flags = fly_fleet(fleet)
    assert dmin > 0.75
    assert err["B"] < 0.05 and err["C"] < 0.05
    assert "leader_lost" not in flags
    assert veh["A"].p == pytest.approx([0.0, 0.0, -1.0], abs=0.01)
    assert veh["C"].p == pytest.approx([-1.1, 0.0, -1.0], abs=0.02)


def test_a_heading_chain_turns_with_its_leader():
    """A turns on the spot to face east: B keeps (-0.55, 0.6) in A's heading frame, C
    (-0.55, -0.6) in B's (B flies A's heading), so C ends 1.1 m west of A."""
    fleet = load_fleet(EXAMPLES / "fleet-chain3.toml")
    turn = Plan((Waypoint((0.0, 0.0, -1.0)), Waypoint((0.0, 0.0, -1.0), yaw=math.pi / 2)),
                hold=3.0)
    veh, dmin, err, flags = fly_fleet(fleet, turn)
    # The slots swing at up to 0.64 m/s (45 deg/s at 0.81 m) and the followers estimate
    # the heading from MOCAP: measured 0.17 m (B) and 0.19 m (C) behind at worst.
    assert dmin > 0.7 and "leader_lost" not in flags
    assert err["B"] < 0.25 and err["C"] < 0.25
    assert veh["B"].p == pytest.approx([-0.6, -0.55, -1.0], abs=0.02)
    assert veh["C"].p == pytest.approx([0.0, -1.1, -1.0], abs=0.02)


def test_v5_flies_the_box_in_formation():
    fleet = load_fleet(EXAMPLES / "fleet-v5.toml")
    veh, dmin, err, flags = fly_fleet(fleet)
    assert dmin > 0.75
    assert max(err.values()) < 0.03
    assert "leader_lost" not in flags
    assert all(veh[v.name].p == pytest.approx([v.offset[0], v.offset[1], -1.0], abs=0.02)
               for v in fleet.vehicles if not v.is_leader)


def test_the_papers_follower_takes_the_last_sample_as_it_comes():
    """raw=True: no filter, no gate, no prediction, no feed-forward (the paper's planner)."""
    f = FollowerPlanner(offset=(-1.0, 0.0, 0.0), raw=True, rejoin_speed=100.0, latency=0.1)
    for k in range(10):
        f.update_leader(0.02 * k, (0.01 * k, 0.0, -1.0), 0.0)
    sp = f.step(0.2)
    sp = f.step(0.22)
    assert sp.pos == pytest.approx((0.09 - 1.0, 0.0, -1.0))
    assert sp.vel == (0.0, 0.0, 0.0) and sp.acc == (0.0, 0.0, 0.0)
    assert f.update_leader(0.22, (0.5, 0.0, -1.0))              # a 0.41 m jump: taken
    assert f.step(0.24).pos == pytest.approx((-0.5, 0.0, -1.0))
    assert not f.update_leader(0.22, (0.6, 0.0, -1.0))          # not newer: ignored
    g = FollowerPlanner(offset=(-1.0, 0.0, 0.0))
    for k in range(10):
        g.update_leader(0.02 * k, (0.01 * k, 0.0, -1.0), 0.0)
    assert not g.update_leader(0.22, (0.5, 0.0, -1.0))          # the filter gates it


def test_station_follower_mode_is_checked():
    from mavform.station.groundstation import StationConfig

    assert StationConfig(role="follower", follower_mode="paper").follower_mode == "paper"
    with pytest.raises(ValueError, match="follower_mode must be one of filtered, paper"):
        StationConfig(role="follower", follower_mode="raw")
    assert StationConfig(role="follower", barrier=[0.65, 4]).barrier == (0.65, 4.0)
    for bad in ([1.0], (0.0, 4.0), ("a", 1), (0.6, float("nan"))):
        with pytest.raises(ValueError, match="barrier must be"):
            StationConfig(role="follower", barrier=bad)
