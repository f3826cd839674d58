"""Trajectories: exact derivatives, Crazyswarm's CSV (frame, round trip, bad files),
shapes, and the leader's planner flying them."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from mavform.station import trajectory as tj
from mavform.station.planning import WaypointPlanner, plan_problems
from mavform.station.plans import load_plan

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"


def _row(d, x=(), y=(), z=(), yaw=()):
    def pad(c):
        return list(c) + [0.0] * (8 - len(c))

    return [d, *pad(x), *pad(y), *pad(z), *pad(yaw)]


def _csv(rows, header=True):
    lines = [",".join(tj.CSV_COLUMNS)] if header else []
    lines += [",".join(str(v) for v in r) for r in rows]
    return "\n".join(lines) + "\n"


#: Two pieces in Crazyswarm's z-up frame: 1 m up, moving +x then +y (left), yawing left.
TWO = [_row(1.0, x=(0.0, 0.0, 3.0, -2.0), y=(0.0,), z=(1.0,), yaw=(0.0, 0.5)),
       _row(1.0, x=(1.0,), y=(0.0, 0.0, 3.0, -2.0), z=(1.0,), yaw=(0.5, 0.5))]


def test_csv_is_converted_from_z_up_to_ned():
    traj = tj.parse_csv(_csv(TWO), "two.csv")
    assert traj.duration == pytest.approx(2.0)
    end = traj.at(2.0)
    # x forward stays x; y left is -y (west); z up is -z; yaw to the left is negative.
    assert end.pos == pytest.approx((1.0, -1.0, -1.0))
    assert end.yaw == pytest.approx(-1.0)
    mid = traj.at(0.5)
    assert mid.vel == pytest.approx((1.5, 0.0, 0.0))
    assert traj.at(1.5).vel == pytest.approx((0.0, -1.5, 0.0))
    assert mid.yaw_rate == pytest.approx(-0.5)


def test_derivatives_are_exact():
    traj = tj.shape_trajectory(tj.Shape("figure8", (0.5, 0.5, -1.0), size=(0.6, 2.4)),
                               speed=1.0, laps=1, yaw="path", yaw_rate=2.0)
    t = np.linspace(0.0, traj.duration, 4001)
    p, v, a = traj.sample(t)
    h = 1e-5
    pp, _, _ = traj.sample(t[1:-1] + h)
    pm, _, _ = traj.sample(t[1:-1] - h)
    np.testing.assert_allclose((pp - pm)[:, :3] / (2 * h), v[1:-1, :3], atol=1e-6)
    _, vp, _ = traj.sample(t[1:-1] + h)
    _, vm, _ = traj.sample(t[1:-1] - h)
    np.testing.assert_allclose((vp - vm)[:, :3] / (2 * h), a[1:-1, :3], atol=1e-5)
    # The point evaluation is the same evaluator.
    q = traj.at(3.3)
    i = int(np.searchsorted(t, 3.3))
    assert q.pos == pytest.approx(tuple(traj.sample([3.3])[0][0, :3]))
    assert i > 0


def test_csv_round_trip_and_transform(tmp_path):
    traj = tj.parse_csv(_csv(TWO), "two.csv")
    back = tj.parse_csv(tj.csv_text(traj), "back.csv")
    np.testing.assert_array_equal(back.coeffs, traj.coeffs)
    np.testing.assert_array_equal(back.durations, traj.durations)
    slow = traj.transformed(origin=(0.5, 0.5, -1.0), timescale=2.0)
    assert slow.duration == pytest.approx(4.0)
    assert slow.at(1.0).pos == pytest.approx(np.add(traj.at(0.5).pos, (0.5, 0.5, -1.0)))
    assert slow.at(1.0).vel == pytest.approx(np.multiply(traj.at(0.5).vel, 0.5))
    with pytest.raises(ValueError, match="ends 141.4 cm from where it starts"):
        traj.transformed(repeat=2)


@pytest.mark.parametrize("edit, where", [
    (lambda r: r[1].pop(), r"bad.csv: row 2, column 33 \(yaw\^7\): 32 columns, expected 33"),
    (lambda r: r[0].__setitem__(5, "nan"), r"bad.csv: row 1, column 6 \(x\^4\): not a finite"),
    (lambda r: r[1].__setitem__(0, 0.0), r"bad.csv: row 2, column 1 \(Duration\): must be > 0"),
    (lambda r: r[1].__setitem__(1, 1.02),
     r"bad.csv: row 2, columns x\^0..z\^0: the position jumps 2.0 cm from the end of row 1"),
])
def test_bad_csv_is_one_line_naming_row_and_column(tmp_path, edit, where):
    rows = [list(r) for r in TWO]
    edit(rows)
    with pytest.raises(ValueError, match=where) as e:
        tj.parse_csv(_csv(rows), "bad.csv")
    assert "\n" not in str(e.value)


def test_planner_flies_a_csv_plan(tmp_path):
    (tmp_path / "two.csv").write_text(_csv(TWO))
    plan = load_plan(str(tmp_path / "two.csv"))
    traj = plan.trajectory
    # The default origin: the capture volume's centre, 1 m up.
    assert traj.start.pos == pytest.approx((0.5, 0.5, -2.0))
    wp = WaypointPlanner(plan, start=(0.5, 0.5, -1.0), start_yaw=0.0, t0=10.0)
    t1 = 10.0 + wp.trajectory_t
    before = wp.step(t1 - 1e-6)
    assert before.pos == pytest.approx(traj.start.pos, abs=1e-6) and before.hold
    sp = wp.step(t1 + 1.5)
    q = traj.at(1.5)
    assert sp.pos == pytest.approx(q.pos) and sp.vel == pytest.approx(q.vel)
    assert sp.acc == pytest.approx(q.acc) and sp.yaw == pytest.approx(q.yaw)
    assert not sp.done
    end = wp.step(10.0 + wp.duration + 1.0)
    assert end.done and end.pos == pytest.approx(traj.end.pos)


def test_plan_toml_csv_relative_with_origin_timescale_repeat(tmp_path):
    loop = [_row(1.0, x=(0.0, 0.0, 3.0, -2.0)), _row(1.0, x=(1.0, 0.0, -3.0, 2.0))]
    (tmp_path / "loop.csv").write_text(_csv(loop))
    (tmp_path / "p.toml").write_text(
        '[trajectory]\ncsv = "loop.csv"\norigin = [0.0, 0.0, -1.5]\ntimescale = 2\n'
        'repeat = 3\n')
    plan = load_plan(str(tmp_path / "p.toml"))
    assert plan.trajectory.duration == pytest.approx(12.0)
    assert plan.trajectory.at(6.0).pos == pytest.approx((1.0, 0.0, -1.5))
    assert plan.waypoints[-1].pos == pytest.approx((0.0, 0.0, -1.5))


@pytest.mark.parametrize("text, what", [
    ('[trajectory]\ncsv = "nope.csv"\n', "nope.csv: cannot read trajectory file"),
    ('[trajectory]\nshape = "circel"\ncenter = [0, 0, -1]\nspeed = 0.5\n',
     "trajectory.shape: must be one of circle, figure8, helix, got 'circel' (did you mean"),
    ('[trajectory]\nshape = "circle"\ncenter = [0, 0, -1]\n',
     "trajectory: give one of speed (m/s) and period (s)"),
    ('[trajectory]\nshape = "circle"\ncenter = [0, 0, -1]\nspeed = 0.5\nrepeat = 2\n',
     "trajectory.repeat: only with csv"),
    ('[trajectory]\ncsv = "x.csv"\ntimescale = 0\n', "trajectory.timescale: must be > 0"),
    ('[trajectory]\nshape = "circle"\ncenter = [0, 0, -1]\nradius = 0.2\nspeed = 0.5\n'
     'yaw = "path"\n', "p.toml: trajectory.yaw: yaw along the path turns at 143 deg/s at t="),
])
def test_bad_trajectory_table_is_one_line(tmp_path, text, what):
    (tmp_path / "x.csv").write_text(_csv(TWO))
    (tmp_path / "p.toml").write_text(text)
    with pytest.raises(ValueError) as e:
        load_plan(str(tmp_path / "p.toml"))
    assert what in str(e.value) and "\n" not in str(e.value)


@pytest.mark.parametrize("kind, kw", [("circle", {"radius": 0.5}),
                                      ("helix", {"radius": 0.5, "climb": 0.3}),
                                      ("figure8", {"size": (0.6, 2.4)})])
def test_shapes_start_and_stop_at_rest_and_cruise_at_speed(kind, kw):
    traj = tj.shape_trajectory(tj.Shape(kind, (0.5, 0.5, -1.0), **kw), speed=0.5, laps=2)
    t = np.linspace(0.0, traj.duration, 5001)
    _, v, a = traj.sample(t)
    speed = np.linalg.norm(v[:, :3], axis=1)
    assert speed[0] < 1e-9 and speed[-1] < 1e-9
    assert np.linalg.norm(a[0, :3]) < 1e-6           # no step in acceleration at the start
    assert speed.max() == pytest.approx(0.5, rel=1e-3)
    assert np.linalg.norm(np.subtract(traj.end.pos, traj.start.pos)) == pytest.approx(
        0.6 if kind == "helix" else 0.0, abs=1e-6)


def test_yaw_along_the_path_and_facing_a_point():
    circle = tj.Shape("circle", (0.0, 0.0, -1.0), radius=1.0)
    path = tj.shape_trajectory(circle, speed=0.5, laps=1, yaw="path")
    q = path.at(path.duration / 2)
    # The heading is the velocity's direction.
    assert math.atan2(q.vel[1], q.vel[0]) == pytest.approx(
        math.remainder(q.yaw, 2 * math.pi), abs=1e-3)
    face = tj.shape_trajectory(circle, speed=0.5, laps=1, yaw_target=(0.0, 0.0, -1.0))
    for s in (0.2, 0.5, 0.8):
        q = face.at(face.duration * s)
        want = math.atan2(-q.pos[1], -q.pos[0])
        assert math.remainder(q.yaw - want, 2 * math.pi) == pytest.approx(0.0, abs=1e-3)
    _, v, _ = path.sample(np.linspace(0, path.duration, 2001))
    assert v[0, 3] == pytest.approx(0.0, abs=1e-9) and v[-1, 3] == pytest.approx(0.0, abs=1e-9)
    assert np.abs(v[:, 3]).max() == pytest.approx(0.5, rel=1e-2)     # v / r (cubic pieces)
    with pytest.raises(ValueError, match="yaw along the path turns at 143 deg/s at t=.* above "
                                         "the yaw rate limit 45 deg/s"):
        tj.shape_trajectory(tj.Shape("circle", (0.0, 0.0, -1.0), radius=0.2), speed=0.5,
                            laps=1, yaw="path", yaw_rate=math.radians(45))


# ---------------------------------------------------------------------- feasibility


def test_infeasible_trajectories_are_refused_naming_row_and_time(tmp_path):
    from mavform.station.planning import trajectory_problems

    ok = tj.parse_csv(_csv(TWO), "two.csv")
    # TWO: 1.5 m/s peak, 6 m/s^2 at its start: beyond the station; 3 times slower it flies.
    assert trajectory_problems(ok.transformed(timescale=3.0)) == []
    msgs = trajectory_problems(ok)
    assert msgs[0].startswith("two.csv: row 1, t=0.50 s into the trajectory: horizontal speed "
                              "1.50 m/s > 1.00 m/s (MPC_XY_VEL_MAX)")
    steep = [_row(1.0, z=(1.0,)), _row(1.0, x=(0.0, 0.0, 4.0), z=(1.0,))]
    hard = tj.parse_csv(_csv(steep), "steep.csv").transformed(timescale=1.0)
    text = "\n".join(trajectory_problems(hard))
    assert "steep.csv: row 2, t=1.00 s into the trajectory: horizontal acceleration 8.00 " \
           "m/s^2 > 1.00 m/s^2 (MPC_ACC_HOR)" in text
    assert "tilt for the horizontal acceleration 39.20 deg > 35.00 deg (MPC_TILTMAX_AIR)" in text
    up = tj.parse_csv(_csv([_row(1.0, z=(1.0, 0.0, 15.0))]), "up.csv")
    assert any("thrust 28.23 N > 22.67 N" in m and "(the motors' maximum" in m
               for m in trajectory_problems(up))


def test_preflight_refuses_a_plan_before_anything_flies(tmp_path):
    from mavform.sim.demo import DemoOptions, run_demo
    from mavform.station.planning import preflight_check

    steep = [_row(1.0), _row(1.0, x=(0.0, 0.0, 4.0))]
    (tmp_path / "steep.csv").write_text(_csv(steep))
    plan = load_plan(str(tmp_path / "steep.csv"))
    assert "row 2" in preflight_check(plan, offsets=())[0]
    with pytest.raises(ValueError, match=r"preflight check failed: .*steep.csv: row 2, t="):
        run_demo(DemoOptions(plan=str(tmp_path / "steep.csv"), out=str(tmp_path / "o")))
    assert not (tmp_path / "o").exists()
    (tmp_path / "big.toml").write_text(
        '[trajectory]\nshape = "circle"\ncenter = [0.5, 0.5, -1.0]\nradius = 2.1\n'
        'speed = 0.5\n')
    big = load_plan(str(tmp_path / "big.toml"))
    assert any(m.startswith("leader leaves the capture volume at t=")
               for m in preflight_check(big, offsets=()))


# ---------------------------------------------------------------------- minimum snap


def test_minsnap_through_waypoints_writes_crazyswarm_csv(tmp_path, capsys):
    from mavform.cli import main

    (tmp_path / "w.toml").write_text(
        "[minsnap]\npoints = [[0, 0, 0], [0.5, 0.5, 0], [0, 1, -0.3], [0, 0, 0]]\n"
        "times = [0, 2, 4, 7]\nyaw = [0, 45, 90, 0]\n")
    out = tmp_path / "t.csv"
    assert main(["plan", "--minsnap", str(tmp_path / "w.toml"), "--out", str(out),
                 "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["pieces"] == 3 and summary["problems"] == []
    back = tj.parse_csv(out.read_text(), "t.csv")
    assert out.read_text().splitlines()[0] == ",".join(tj.CSV_COLUMNS)
    for t, p, y in ((0, (0, 0, 0), 0), (2, (0.5, 0.5, 0), 45), (4, (0, 1, -0.3), 90)):
        q = back.at(t)
        assert q.pos == pytest.approx(p, abs=1e-9) and q.yaw == pytest.approx(math.radians(y))
    assert back.at(0.0).vel == pytest.approx((0, 0, 0), abs=1e-9)
    assert back.at(7.0).vel == pytest.approx((0, 0, 0), abs=1e-9)
    # Continuous through the jerk at the joins; in the file, z is up (Crazyswarm's).
    _, v, a = back.sample([2 - 1e-7, 2 + 1e-7])
    assert np.abs(np.diff(a[:, :3], axis=0)).max() < 1e-4
    row3 = [float(x) for x in out.read_text().splitlines()[3].split(",")]
    assert row3[17] == pytest.approx(0.3)            # z^0 of the third piece: 0.3 m up


def test_minsnap_with_a_speed_and_bad_files(tmp_path, capsys):
    from mavform.cli import main

    (tmp_path / "w.toml").write_text("[minsnap]\npoints = [[0, 0, 0], [1, 0, 0], [1, 1, 0]]\n"
                                     "speed = 0.5\n")
    traj = load_minsnap_file(tmp_path / "w.toml")
    assert traj.duration == pytest.approx(4.0)
    (tmp_path / "b.toml").write_text("[minsnap]\npoints = [[0, 0, 0], [1, 0, 0]]\n"
                                     "times = [0, 0]\n")
    assert main(["plan", "--minsnap", str(tmp_path / "b.toml"), "--out",
                 str(tmp_path / "b.csv")]) == 1
    err = capsys.readouterr().err.strip()
    assert err.endswith("b.toml: minsnap.times[1]: must be > times[0] (0 s), got 0")
    assert "\n" not in err
    with pytest.raises(SystemExit):
        main(["plan", "--help"])
    assert "--minsnap WAYPOINTS.toml" in capsys.readouterr().out


def load_minsnap_file(path):
    from mavform.station.plans import load_minsnap

    return load_minsnap(path)


def test_yaw_current_keeps_the_heading_of_the_start(tmp_path):
    (tmp_path / "c.toml").write_text(
        '[trajectory]\nshape = "circle"\ncenter = [0.5, 0.5, -1.0]\nradius = 0.5\n'
        'speed = 0.5\nyaw = "current"\n')
    plan = load_plan(str(tmp_path / "c.toml"))
    wp = WaypointPlanner(plan, start=(1.0, 0.5, -1.0), start_yaw=1.0, t0=0.0)
    for t in np.linspace(0.0, wp.duration + 1.0, 57):
        sp = wp.step(float(t))
        assert sp.yaw == pytest.approx(1.0) and sp.yaw_rate == pytest.approx(0.0)
    fixed = WaypointPlanner(load_plan(str(EXAMPLES / "circle.toml")), start=(1.1, 0.5, -1.0),
                            start_yaw=1.0, t0=0.0)
    assert fixed.step(fixed.trajectory_t).yaw != pytest.approx(1.0)    # "path" turns



# ---------------------------------------------------------------------- fly-through waypoints

FLY = EXAMPLES / "box-flythrough.toml"


def _flythrough_run(plan):
    w = WaypointPlanner(plan)
    (run,) = w.runs
    return w, run


def test_flythrough_box_passes_its_corners_within_the_radius_and_never_stops():
    from mavform.flight.shaping import STATION_SHAPING
    from mavform.station.planning import trajectory_problems

    plan = load_plan(str(FLY))
    w, run = _flythrough_run(plan)
    assert w.duration < 0.5 * WaypointPlanner(load_plan("box")).duration   # 23.5 s vs 55.1 s
    t = np.linspace(0.0, run.duration, 20001)
    p, v, a = run.sample(t)
    speed = np.linalg.norm(v[:, :3], axis=1)
    inner = (t > 0.5) & (t < run.duration - 0.5)
    assert speed[inner].min() > 0.1                   # passed, not stopped at
    assert speed.max() <= plan.speed + 1e-9 and np.abs(speed[[0, -1]]).max() < 1e-9
    for i, wp in enumerate(plan.waypoints[1:-1], start=1):
        d = np.linalg.norm(p[:, :3] - wp.pos, axis=1)
        assert plan.radius / 4 < d.min() < plan.radius      # corner cut, within the radius
    # Continuous to the jerk, and the jerk within the plan's limit (exact derivatives).
    assert run.jumps().max() < 1e-12
    jerk = np.linalg.norm(run._pp.derivative(3)(t)[:, :3], axis=1)
    assert jerk.max() <= plan.jerk * (1 + 1e-6)
    assert np.abs(np.diff(a[:, :3], axis=0)).max() < plan.jerk * (t[1] - t[0]) * 1.01
    assert trajectory_problems(run) == []
    # Time-optimal on the straights: somewhere the speed, the acceleration and the jerk
    # each reach their limit (not a slow profile that merely fits).
    assert speed.max() > plan.speed * 0.999
    assert jerk.max() > plan.jerk * 0.99
    pts = [wp.pos for wp in plan.waypoints]
    fast = tj.flythrough_trajectory(pts, [0.5] * 8, [0.1] * 9, accel=1.0, jerk=4.0,
                                    limits=STATION_SHAPING)
    acc = np.linalg.norm(fast.sample(t * fast.duration / run.duration)[2][:, :3], axis=1)
    assert 0.99 < acc.max() <= 1.0 + 1e-9 and fast.duration < run.duration
    # The planner flies the run: exact position, velocity and acceleration.
    sp = w.step(0.0)
    for tau in (3.0, 7.7, 12.5):
        sp, q = w.step(tau), run.at(tau - w._segs[1].t)
        assert np.allclose(sp.pos, q.pos) and np.allclose(sp.vel, q.vel)
        assert np.allclose(sp.acc, q.acc) and not sp.hold


def test_flythrough_mixes_with_stops_and_turns_the_heading():
    from mavform.station.plans import Plan, Waypoint

    wps = (Waypoint((0.0, 0.0, -1.0)), Waypoint((1.0, 0.0, -1.0), through=True, yaw=0.5),
           Waypoint((1.0, 1.0, -1.0), hold=2.0), Waypoint((0.0, 1.0, -1.0), through=True),
           Waypoint((0.0, 0.0, -1.0), hold=0.0))
    plan = Plan(wps, speed=0.5, hold=0.0)
    w = WaypointPlanner(plan)
    assert len(w.runs) == 2
    ts = np.arange(0.0, w.duration, 0.01)
    sps = [w._eval(float(x)) for x in ts]
    holding = np.array([s.hold for s in sps])
    pos = np.array([s.pos for s in sps])
    stop = np.linalg.norm(pos - (1.0, 1.0, -1.0), axis=1) < 1e-9
    assert 1.95 < stop.sum() * 0.01 < 2.05 and holding[stop].all()    # the 2 s hold
    yaw = np.array([s.yaw for s in sps])
    assert abs(yaw.max() - 0.5) < 1e-6 and abs(yaw[-1]) < 1e-9
    assert max(abs(s.yaw_rate) for s in sps) <= plan.yaw_rate


@pytest.mark.parametrize("text, what", [
    ('[plan]\npass = true\nradius = 0.6\n', "p.toml: plan.radius (waypoint[1]): 0.6 m is more "
     "than half the 1.000 m segment to waypoint[0]"),
    ('[plan]\npass = true\n[[waypoint]]\npos = [2, 0, -1]\nradius = 0.7\n[[waypoint]]\n'
     'pos = [2, 1, -1]\n',
     "p.toml: waypoint[2].radius: 0.7 m is more than half the 1.000 m segment to waypoint[1]"),
    ('[plan]\n[[waypoint]]\npos = [2, 0, -1]\npass = true\n',
     "p.toml: waypoint[2].pass: the last waypoint is stopped at"),
    ('[plan]\npass = "yes"\n', "p.toml: plan.pass: must be true or false, got str 'yes'"),
    ('[plan]\n[[waypoint]]\npos = [2, 0, -1]\nradius = 0.1\n',
     "p.toml: waypoint[2].radius: only for a waypoint flown through"),
    ('[plan]\npass = true\nradius = -0.1\n', "p.toml: plan.radius: must be > 0 m"),
    ('[plan]\npass = true\njerk = 0\n', "p.toml: plan.jerk: must be > 0 m/s^3"),
    ('[plan]\n[[waypoint]]\npos = [2, 0, -1]\n[[waypoint]]\npos = [2, 1, -1]\npass = true\n'
     'hold = 1.0\n[[waypoint]]\npos = [3, 1, -1]\n',
     "p.toml: waypoint[3].hold: not with pass = true"),
    ('[plan]\npass = true\nyaw_rate = 5.0\n[[waypoint]]\npos = [2, 0, -1]\nyaw = 90.0\n',
     "p.toml: waypoint[2]: the heading turns 90 deg in"),
])
def test_bad_flythrough_plans_are_one_line_naming_the_key(tmp_path, text, what):
    wps = '[[waypoint]]\npos = [0, 0, -1]\n[[waypoint]]\npos = [1, 0, -1]\n'
    head, _, rest = text.partition("\n[[waypoint]]")
    body = head + "\n" + wps + ("[[waypoint]]" + rest if rest else "[[waypoint]]\npos = [1, 1, -1]\n")
    (tmp_path / "p.toml").write_text(body)
    try:                                   # the file's keys, as it is read
        msg = plan_problems(load_plan(str(tmp_path / "p.toml")))[0]
    except ValueError as e:                # its runs, in the preflight check
        msg = str(e)
    assert what in msg and "\n" not in msg


def test_mavform_plan_writes_the_flythrough_run_the_leader_flies(tmp_path, capsys):
    from mavform.cli import main

    out = tmp_path / "box.csv"
    assert main(["plan", str(FLY), "--out", str(out), "--origin", "0,0,0", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["problems"] == []
    back = tj.parse_csv(out.read_text())
    run = WaypointPlanner(load_plan(str(FLY))).runs[0]
    t = np.linspace(0.0, run.duration, 3001)
    assert back.duration == pytest.approx(run.duration)
    assert np.allclose(back.sample(t)[0], run.sample(t)[0], atol=1e-9)
    assert main(["plan", str(EXAMPLES / "box.toml"), "--out", str(out)]) == 2
    assert "no runs through waypoints (pass = true)" in capsys.readouterr().err
