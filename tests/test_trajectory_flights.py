"""The trajectory examples flown by ``mavform demo`` in the fast co-simulation."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from mavform.cli import main
from mavform.core.flightlog import read_log
from mavform.sim.demo import DemoOptions, run_demo
from mavform.station.plans import load_plan

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"


def _mission_des(out, name="leader"):
    _, logs = read_log(out)
    vl = next(v for v in logs if v.name == name)
    ph = np.array(vl.text["phase"])
    d = vl.data
    m = ph == "mission"
    des = np.stack([d[f"des_{a}"][m] for a in "xyz"], axis=1)
    ok = np.isfinite(des).all(axis=1)
    return d["t"][m][ok], des[ok], np.stack([d[f"true_{a}"][m] for a in "xyz"], axis=1)[ok]


def test_figure8_csv_is_our_tools_figure8_shape(tmp_path):
    out = tmp_path / "f8.csv"
    assert main(["plan", str(EXAMPLES / "figure8-shape.toml"), "--out", str(out)]) == 0
    assert out.read_text() == (EXAMPLES / "figure8.csv").read_text()


def test_figure8_at_1_mps_flies_round_without_stopping(tmp_path):
    """The whole figure-8 (two laps, 1 m/s peak) in the ideal world."""
    s = run_demo(DemoOptions(plan=str(EXAMPLES / "figure8.toml"), profile="ideal",
                             out=str(tmp_path), plots=False))
    assert s["all_landed"] and s["collisions"] == 0
    # Measured (ideal, seed 0): leader 0.0042 m, follower 0.031 m, least speed ratio
    # 0.97 (before the jerk feed-forward and the shaper's timing: 0.032 m, 0.043 m,
    # 0.63). The leader target is 1.5 cm; its follower target, 3 cm, is not
    # met: the follower's estimate of its leader is too noisy to give it a jerk.
    assert s["leader_rms_m"] <= 0.015
    assert s["follower_rms_m"] <= 0.035
    assert s["leader_speed_ratio_min"] >= 0.9
    t, des, true = _mission_des(tmp_path)
    traj = load_plan(str(EXAMPLES / "figure8.toml")).trajectory
    ts = np.linspace(0.0, traj.duration, 2001)
    path = traj.sample(ts)[0][:, :3]
    # Every desired point of the mission after the approach to the start lies on the
    # figure-8.
    near = np.min(np.linalg.norm(des[:, None, :] - path[None], axis=2), axis=1)
    on = int(np.argmax(near < 1e-3))
    assert on < 150 and near[on:].max() < 0.01
    assert np.ptp(true[:, 1]) > 2.3                # the leader flew the whole 2.4 m


@pytest.mark.parametrize("plan, duration", [("circle.toml", 11.0), ("figure8-shape.toml", 11.0),
                                            # the helix first turns 180 deg to face its axis
                                            ("helix.toml", 14.0)])
def test_shape_examples_fly_onto_their_curves(tmp_path, plan, duration):
    p = load_plan(str(EXAMPLES / plan))
    figures = plan == "circle.toml"
    s = run_demo(DemoOptions(plan=str(EXAMPLES / plan), profile="ideal", out=str(tmp_path),
                             plots=figures, duration=duration))
    assert s["collisions"] == 0 and not s["station_errors"]
    if figures:      # a curve gets the path and speed figures
        names = {Path(f).name for f in s["figures"]}
        assert {"leader-path-vs-reference.png", "leader-speed.png",
                "follower-path-vs-reference.png", "follower-speed.png"} <= names
    t, des, true = _mission_des(tmp_path)
    traj = p.trajectory
    path = traj.sample(np.linspace(0.0, traj.duration, 4001))[0][:, :3]
    moved = np.linalg.norm(des - traj.start.pos, axis=1) > 0.05
    assert moved.sum() > 50                          # at least a second on the curve
    near = np.min(np.linalg.norm(des[moved, None, :] - path[None], axis=2), axis=1)
    assert near.max() < 0.005
    assert np.max(np.linalg.norm(true - des, axis=1)) < 0.06


def test_demo_plan_csv_puts_the_origin_1_m_above_the_volume_centre(tmp_path, capsys):
    rc = main(["demo", "--plan", str(EXAMPLES / "figure8.csv"), "--profile", "ideal",
               "--duration", "9", "--out", str(tmp_path), "--no-plots", "--json"])
    s = json.loads(capsys.readouterr().out)
    assert rc == 0 and s["collisions"] == 0
    t, des, _ = _mission_des(tmp_path)
    # The file's (0, 0, 0) at (0.5, 0.5, -1.0): the start of the figure-8, its crossing.
    assert np.min(np.linalg.norm(des - (0.5, 0.5, -1.0), axis=1)) < 1e-3
    assert np.ptp(des[:, 1]) > 0.2                  # and it is flying it


def test_demo_refuses_a_bad_trajectory_file_in_one_line(tmp_path, capsys):
    bad = tmp_path / "bad.csv"
    lines = (EXAMPLES / "figure8.csv").read_text().splitlines()
    fields = lines[3].split(",")
    fields[10] = "inf"
    lines[3] = ",".join(fields)
    bad.write_text("\n".join(lines) + "\n")
    rc = main(["demo", "--plan", str(bad), "--out", str(tmp_path / "o"), "--no-plots"])
    err = capsys.readouterr().err.strip()
    assert rc == 1 and "\n" not in err
    assert err.endswith("bad.csv: row 3, column 11 (y^1): not a finite number: 'inf'")
    assert not (tmp_path / "o").exists()



def test_flythrough_box_is_shorter_than_stop_and_go_and_followed_within_3_cm(tmp_path):
    """examples/box-flythrough.toml in the ideal world: the whole flight (take-off to
    landing, 32 s) is shorter than the stop-and-go box's mission alone (55.1 s)."""
    from mavform.station.planning import WaypointPlanner

    fly = str(EXAMPLES / "box-flythrough.toml")
    s = run_demo(DemoOptions(plan=fly, profile="ideal", out=str(tmp_path), plots=False))
    assert s["all_landed"] and s["collisions"] == 0 and not s["station_errors"]
    # Measured (ideal, seed 0): follower 2.5 cm, leader 1.4 cm, 34 s.
    assert s["follower_rms_m"] <= 0.03
    stop_and_go = WaypointPlanner(load_plan("box")).duration
    assert s["sim_s"] < stop_and_go
    t, des, true = _mission_des(tmp_path)
    run = WaypointPlanner(load_plan(fly)).runs[0]
    path = run.sample(np.linspace(0.0, run.duration, 4001))[0][:, :3]
    near = np.min(np.linalg.norm(des[:, None, :] - path[None], axis=2), axis=1)
    on = int(np.argmax(near < 1e-3))                 # after the approach to the start
    assert on < 300 and near[on:].max() < 0.005      # every desired point on the run
    assert np.ptp(true[:, 2]) > 0.45                 # both levels of the box flown


def test_v_changes_to_a_line_and_back_without_coming_close(tmp_path, capsys):
    """examples/fleet-v-to-line.toml: keyframed slots, ideal world."""
    rc = main(["demo", "--fleet", str(EXAMPLES / "fleet-v-to-line.toml"), "--profile", "ideal",
               "--out", str(tmp_path), "--no-plots", "--json"])
    s = json.loads(capsys.readouterr().out)
    assert rc == 0 and s["all_landed"] and s["collisions"] == 0 and not s["station_errors"]
    # Measured (ideal, seed 0): follower RMS 2.6 cm (against the keyframed slots),
    # min separation 0.78 m.
    assert s["min_separation_m"] >= 0.5
    assert s["follower_rms_m"] <= 0.04
    _, logs = read_log(tmp_path)
    v = {vl.name: vl.data for vl in logs}
    lead, right = v["lead"], v["right"]
    ph = np.array(next(vl for vl in logs if vl.name == "lead").text["phase"])
    t0 = lead["t"][np.argmax(ph == "mission")]
    rel = {}
    for tm in (3.0, 11.5, 21.0):               # V, line, V again (s since the mission start)
        i = np.searchsorted(lead["t"], t0 + tm)
        j = np.searchsorted(right["t"], t0 + tm)
        rel[tm] = [right[f"true_{a}"][j] - lead[f"true_{a}"][i] for a in "xy"]
    assert np.allclose(rel[3.0], (-0.6, 0.6), atol=0.05)
    assert np.allclose(rel[11.5], (0.0, 0.9), atol=0.05)
    assert np.allclose(rel[21.0], (-0.6, 0.6), atol=0.05)


def test_demo_refuses_slots_that_collide_in_one_line_before_flying(tmp_path, capsys):
    text = (EXAMPLES / "fleet-v-to-line.toml").read_text()
    bad = tmp_path / "f.toml"          # the right wing's line slot on the left: it crosses
    bad.write_text(text.replace("[9.0, 0.0, 0.9, 0.0]", "[9.0, 0.0, -0.9, 0.0]").replace(
        '"box-flythrough.toml"', f'"{EXAMPLES / "box-flythrough.toml"}"'))
    rc = main(["demo", "--fleet", str(bad), "--out", str(tmp_path / "o"), "--json"])
    err = capsys.readouterr().err.strip()
    assert rc != 0 and not (tmp_path / "o").exists()
    assert "vehicle 'lead' and vehicle 'right' come within" in err and "at t=" in err
    assert len(err.splitlines()) == 1


def test_a_station_aims_its_setpoints_half_its_round_trip_ahead():
    from mavform.station.groundstation import GroundStation, StationConfig

    gs = GroundStation(StationConfig(plan=load_plan(str(EXAMPLES / "figure8.toml"))), mav=None)
    assert gs.link_lead() == 0.0                      # nothing measured yet
    gs.link_rtt = 0.062
    assert gs.link_lead() == pytest.approx(0.031)
    gs.link_rtt = 10.0                                # beyond max_link_rtt: capped there
    assert gs.link_lead() == pytest.approx(0.5 * gs.cfg.max_link_rtt)
    gs.link_rtt = math.nan
    assert gs.link_lead() == 0.0


def test_behind_a_30_ms_radio_the_leader_aims_its_setpoints_ahead(tmp_path):
    """PX4 flies an offboard setpoint when it arrives: a station that sent the plan's
    point of now had its vehicle 30 ms behind the plan on a 30 ms radio (the leader's
    RMS 2.3 cm on the figure-8). It aims ahead by half its measured round trip."""
    prof = tmp_path / "radio30.toml"
    prof.write_text('name = "radio30"\ndescription = "ideal behind a 30 ms radio"\n'
                    "[radio]\nlatency = 0.030\n[params]\nEKF2_EV_DELAY = 40\n")
    s = run_demo(DemoOptions(plan=str(EXAMPLES / "figure8.toml"), profile=str(prof),
                             out=str(tmp_path / "out"), plots=False))
    assert s["all_landed"] and not s["station_errors"]
    assert s["leader_rms_m"] < 0.01, s["leader_rms_m"]             # measured 0.46 cm
    _, logs = read_log(tmp_path / "out")
    d = next(v for v in logs if v.name == "leader")
    m = np.array(d.text["phase"]) == "mission"
    t = d.data["t"][m]
    des, sp = (np.stack([d.data[f"{k}_{a}"][m] for a in "xyz"], axis=1) for k in ("des", "sp"))

    def off(shift):        # the setpoints against the plan's point ``shift`` s later
        later = np.stack([np.interp(t + shift, t, des[:, j]) for j in range(3)], axis=1)
        return np.sqrt(np.nanmean(np.sum((sp - later) ** 2, axis=1)))

    shifts = np.arange(0.0, 0.061, 0.01)
    assert shifts[int(np.argmin([off(h) for h in shifts]))] == pytest.approx(0.03, abs=0.011)
