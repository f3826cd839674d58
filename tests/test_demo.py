"""The paper's experiment in the fast co-simulation: the figures we promise, measured."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

from mavform.core.flightlog import read_log
from mavform.sim.demo import DemoOptions, run_demo


@pytest.fixture(scope="module")
def box(tmp_path_factory):
    out = tmp_path_factory.mktemp("box")
    return run_demo(DemoOptions(plan="box", out=str(out), seed=3)), out


def test_box_formation_beats_the_paper(box):
    s, _ = box
    assert s["all_landed"] and s["collisions"] == 0
    assert set(s["stations"].values()) == {"done"}
    assert s["follower_rms_m"] <= 0.10          # the paper: 0.58 m standard deviation
    assert s["follower_std_m"] < s["paper_follower_std_m"] / 10
    assert s["leader_rms_m"] <= 0.05
    assert s["min_separation_m"] >= 0.6
    assert s["z_mean_error_m"] < 0.005


def test_demo_writes_log_and_figures(box):
    s, out = box
    manifest, logs = read_log(out)
    assert {v.name for v in logs} == {"leader", "follower"}
    follower = next(v for v in logs if v.name == "follower")
    assert len(follower) > 50 * 50                 # 50 Hz over the ~60 s flight
    phases = set(follower.text["phase"])
    assert {"arming", "takeoff", "mission", "landing", "done"} <= phases
    assert any("Landing detected" in e[2] for e in follower.events)
    for f in s["figures"]:
        data = open(f, "rb").read()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000


def test_hover_holds_to_centimetres(tmp_path):
    s = run_demo(DemoOptions(plan="hover", out=str(tmp_path), plots=False, seed=1))
    assert s["collisions"] == 0 and s["all_landed"]
    assert s["follower_rms_m"] <= 0.03          # the paper: 0.17 m standard deviation


def test_integral_action_removes_the_z_offset_of_a_heavy_follower(tmp_path):
    heavy = run_demo(DemoOptions(plan="hover", out=str(tmp_path / "plain"), plots=False,
                                 mass_error=0.10, duration=35.0))
    fixed = run_demo(DemoOptions(plan="hover", out=str(tmp_path / "int"), plots=False,
                                 mass_error=0.10, integral=True, duration=35.0))
    # The paper's open problem: a steady z offset with the plain LQR...
    assert heavy["z_mean_after_10s_m"] > 0.01
    # ...removed by integral action.
    assert fixed["z_mean_after_10s_m"] <= 0.005


def test_demo_cli_json_and_bad_input(tmp_path):
    r = subprocess.run([sys.executable, "-m", "mavform", "demo", "--plan", "hover", "--duration",
                        "12", "--no-plots", "--json", "--out", str(tmp_path)],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    d = json.loads(r.stdout)
    for k in ("follower_rms_m", "follower_std_m", "leader_rms_m", "z_mean_error_m",
              "min_separation_m", "collisions", "sim_s", "wall_s"):
        assert k in d
    for args, needle in ((["--plan", "nope.toml"], "nope.toml"),
                         (["--vehicles", "9"], "2 to 5"),
                         (["--duration", "-1"], "duration")):
        r = subprocess.run([sys.executable, "-m", "mavform", "demo", *args, "--out",
                            str(tmp_path / "bad")], capture_output=True, text=True, timeout=120)
        assert r.returncode != 0
        assert needle in r.stderr and "Traceback" not in r.stderr


def test_five_vehicles_in_a_v_fly_without_collision(tmp_path):
    s = run_demo(DemoOptions(vehicles=5, plan="box", duration=35.0, out=str(tmp_path),
                             plots=False, seed=2))
    assert s["vehicles"] == 5 and s["collisions"] == 0
    assert s["min_separation_m"] >= 0.6
    assert s["follower_rms_m"] <= 0.10


def test_a_chain_of_three_flies_through_its_ground_stations(tmp_path):
    """examples/fleet-chain3.toml: C follows B follows A, heading-frame offsets; each
    follower's error is against the vehicle it follows (measured 0.017 m RMS for B,
    0.027 m for C, seeds 2 and 5; neighbours 0.75 m apart at the closest)."""
    fleet = Path(__file__).resolve().parents[1] / "examples" / "fleet-chain3.toml"
    s = run_demo(DemoOptions(fleet=str(fleet), duration=35.0, out=str(tmp_path), plots=False,
                             seed=2))
    assert s["vehicles"] == 3 and s["collisions"] == 0 and s["failsafes"] == []
    assert s["station_errors"] == {} and s["min_separation_m"] >= 0.7
    per = json.loads((tmp_path / "results.json").read_text())["per_vehicle"]
    assert per["B"]["formation"]["rms_m"] <= 0.05 and per["C"]["formation"]["rms_m"] <= 0.06


def test_the_pair_flies_from_boot_as_stock_px4_rules_demand(tmp_path):
    """The paper's pair on MOCAP-only vehicles (--vision external), PX4's rules from boot:
    both boot in Hold, where arming is refused (no global position); the stations give
    the origin, switch to OFFBOARD, arm there, fly the box and land."""
    seen = {"boot": None, "refused": [], "armed_in": {}, "origin_before_arm": {}}

    def observe(sim):
        w = sim.world

        def hook(t):
            if seen["boot"] is None:
                seen["boot"] = [v.nav for v in w.vehicles]
                seen["refused"] = [""] * len(w.vehicles)
            for i, v in enumerate(w.vehicles):
                if v.origin is None and v.status().pos_valid:
                    # What a client arming in Hold would get now (PX4's canArm on Hold).
                    seen["refused"][i] = v.arming_check()
            for v in w.vehicles:
                if v.armed and v.sysid not in seen["armed_in"]:
                    seen["armed_in"][v.sysid] = v.nav
                    seen["origin_before_arm"][v.sysid] = v.origin is not None
        return hook

    s = run_demo(DemoOptions(plan="box", out=str(tmp_path), plots=False, workers=1),
                 observe=observe)
    assert seen["boot"] == ["LOITER", "LOITER"]
    assert seen["refused"] == ["No valid global position estimate"] * 2
    assert seen["armed_in"] == {1: "OFFBOARD", 2: "OFFBOARD"}
    assert seen["origin_before_arm"] == {1: True, 2: True}
    assert s["all_landed"] and s["stations"] == {"leader": "done", "follower": "done"}
    assert s["collisions"] == 0 and s["failsafes"] == []
    for name in ("leader", "follower"):
        ev = (tmp_path / f"{name}-events.csv").read_text()
        assert ev.index("global origin sent") < ev.index("preflight -> arming")
        assert "-> mission" in ev and "landing -> done" in ev


def test_many_seeds_report_a_median_and_a_band(tmp_path):
    r = subprocess.run([sys.executable, "-m", "mavform", "demo", "--plan", "hover", "--profile",
                        "lab", "--seeds", "3", "--duration", "10", "--no-plots", "--json",
                        "--out", str(tmp_path)], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    d = json.loads(r.stdout)
    assert [s["out"] for s in d["seeds"]] == [str(tmp_path / f"seed-{k}") for k in range(3)]
    rms = sorted(s["follower_rms_m"] for s in d["seeds"])
    assert len(set(rms)) == 3                           # each seed its own world
    b = d["summary"]["follower_rms_m"]
    assert b["median"] == rms[1] and rms[0] <= b["p5"] <= b["median"] <= b["p95"] <= rms[2]
    assert d["summary"]["profile"] == "lab" and d["summary"]["collisions"] == 0
    assert json.loads((tmp_path / "results.json").read_text())["summary"] == d["summary"]
    for k in range(3):
        assert (tmp_path / f"seed-{k}" / "manifest.json").exists()
    r = subprocess.run([sys.executable, "-m", "mavform", "demo", "--seeds", "0"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "--seeds must be >= 1" in r.stderr


def test_error_budget_switches_one_effect_on_at_a_time(tmp_path):
    from mavform.sim.demo import run_budget
    from sitl.disturbances import EFFECTS, load_profile

    res = run_budget(DemoOptions(plan="hover", profile="lab", duration=9.0, out=str(tmp_path),
                                 workers=1), seeds=1)
    names = [r["effect"] for r in res["rows"]]
    lab = load_profile("lab")
    assert names == ["none", *[e for e in EFFECTS if lab.has(e)], "all"]
    assert "wind and turbulence" in names and "drag" in names
    rms = {r["effect"]: r["follower_rms_m"]["median"] for r in res["rows"]}
    assert rms["wind and turbulence"] > rms["none"]          # the room's air moves it
    assert (tmp_path / "error-budget.png").stat().st_size > 10000
    assert json.loads((tmp_path / "budget.json").read_text())["rows"][0]["effect"] == "none"
    only = lab.only("drag")
    assert set(only.values) == {"airframe"} and only.params == lab.params
