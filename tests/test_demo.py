"""The paper's experiment in the fast co-simulation: the figures we promise, measured."""

import json
import subprocess
import sys

import pytest

from mavform.demo import DemoOptions, run_demo
from mavform.flightlog import read_log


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
