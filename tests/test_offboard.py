"""Each offboard/ script flies its task against `mavform sitl` (real processes, UDP).

The scripts talk to the simulator's API link (MAVSDK, udpin); the test watches
the vehicles independently on the GCS link with pymavlink. The simulator runs at
--speed 3 (the scripts get --sim-speed 3 so their plans keep pace), except for the
companion, whose 1 kHz loop runs in wall time (speed 1).
"""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import threading
import time

import pytest

from mavform.testing.procs import Gcs, finish, python, stop
from mavform.testing.sitl import sitl

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))  # the repository

pytest.importorskip("mavsdk.asyncio")

pytestmark = pytest.mark.realtime       # wall-clock processes: one at a time (conftest)

OFFBOARD = os.path.join(ROOT, "offboard")
SPEED = 3.0


def script(name: str, *args: str) -> subprocess.Popen:
    return python(os.path.join(OFFBOARD, name), *args)


def ours(err: str, name: str) -> list[str]:
    """The script's own stderr lines (MAVSDK logs there too)."""
    return [ln for ln in err.splitlines() if ln.startswith(name)]


@pytest.mark.parametrize("name", ["takeoff_hover.py", "box_flight.py", "follow_leader.py",
                                  "mocap_forward.py", "companion_lqr.py"])
def test_help(name):
    p = subprocess.run([sys.executable, os.path.join(OFFBOARD, name), "--help"],
                       capture_output=True, text=True, timeout=30)
    assert p.returncode == 0 and ("--connect" in p.stdout or "--leader" in p.stdout)
    assert "--signing-key FILE" in p.stdout and "MAVLink 2 signing" in p.stdout


@pytest.mark.timeout(90)
def test_takeoff_hover_then_ctrl_c_lands():
    with sitl(1, speed=SPEED) as s:
        gcs = Gcs(s["gcs"])
        try:
            url = f"udpin://127.0.0.1:{s['api']}"
            rc, _, err = finish(script("takeoff_hover.py", "--connect", url, "--hover", "6",
                                       "--sim-speed", str(SPEED)), 60)
            assert rc == 0, err
            lines = ours(err, "takeoff_hover")
            assert any("landed and disarmed" in ln for ln in lines)
            worst = next(ln for ln in lines if "worst hover error" in ln)
            assert float(worst.split()[-2]) < 15.0            # cm (includes the end of the climb)
            assert gcs.visited(1, (0.5, -1.0, -1.0), 0.05) and gcs.armed(1) is False
            # The abort path: Ctrl-C while hovering lands the vehicle and exits 130.
            p = script("takeoff_hover.py", "--connect", url, "--hover", "600", "--sim-speed",
                       str(SPEED))
            gcs.wait(lambda: (gcs.last(1) or (0, 0, 0))[2] < -0.9, 40, "the second takeoff")
            time.sleep(1.0)
            p.send_signal(signal.SIGINT)
            rc, _, err = finish(p, 60)
            assert rc == 130, err
            assert any("aborting (interrupted)" in ln for ln in ours(err, "takeoff_hover"))
            assert any("landed and disarmed" in ln for ln in ours(err, "takeoff_hover"))
            assert gcs.armed(1) is False and abs(gcs.last(1)[2]) < 0.05
        finally:
            gcs.stop()


@pytest.mark.timeout(120)
def test_box_flight_visits_every_corner_and_lands():
    from mavform.station.plans import BOX_CORNERS

    with sitl(1, speed=SPEED) as s:
        gcs = Gcs(s["gcs"])
        try:
            rc, out, err = finish(script("box_flight.py", "--connect",
                                         f"udpin://127.0.0.1:{s['api']}", "--sim-speed",
                                         str(SPEED), "--json"), 100)
            assert rc == 0, err
            assert json.loads(out) == {"plan": "box", "waypoints": 9, "done": True}
            for corner in BOX_CORNERS:
                assert gcs.visited(1, corner, 0.05), corner
            assert gcs.armed(1) is False and abs(gcs.last(1)[2]) < 0.05
        finally:
            gcs.stop()


@pytest.mark.timeout(120)
def test_follow_leader_two_vehicles():
    # Two MAVSDK instances in one asyncio loop on a shared 2-core machine: the offboard
    # timeout is kept at its 1 s of *wall* time (COM_OF_LOSS_T is simulated seconds).
    with sitl(2, speed=SPEED, extra=["--param", f"COM_OF_LOSS_T={SPEED:g}"]) as s:
        gcs = Gcs(s["gcs"])
        try:
            rc, out, err = finish(script(
                "follow_leader.py", "--leader", f"udpin://127.0.0.1:{s['api']}",
                "--follower", f"udpin://127.0.0.1:{s['api'] + 1}", "--leader-plan", "box",
                "--half", "--sim-speed", str(SPEED), "--json"), 100)
            assert rc == 0, err
            summary = json.loads(out)
            assert summary["samples"] > 100
            # Telemetry-follow at 20 Hz from one asyncio loop driving two MAVSDK instances:
            # measured here rms 0.08-0.15 m, p95 0.15-0.29 m over 4 runs (the code before
            # 2026-12-19 too: rms 0.149, p95 0.282), so the bounds leave that spread room.
            assert summary["rms_m"] < 0.2 and summary["p95_m"] < 0.35
            # The follower was in its slot behind each corner the leader visited.
            for corner in ((0.0, 0.0, -1.0), (1.0, 0.0, -1.0), (1.0, 1.0, -1.0), (0.0, 1.0, -1.0)):
                assert gcs.visited(1, corner, 0.05)
                assert gcs.visited(2, (corner[0] - 1.0, corner[1], corner[2]), 0.1)
            assert gcs.armed(1) is False and gcs.armed(2) is False
            assert not gcs.text_seen("Crash")
        finally:
            gcs.stop()


@pytest.mark.timeout(90)
def test_mocap_forward_gives_the_vehicle_its_position():
    """MOCAP frames on the bus (MQTT) -> the script -> VISION_POSITION_ESTIMATE: a
    vehicle with no other position source gets the pose; losing MOCAP is reported."""
    from mavform.bus import MqttBus
    from mavform.core.frames import MocapFrame, RigidBody
    from mavform.testing.broker import Broker

    pose = (0.5, -1.0, 0.0)     # where vehicle 0 really stands
    yaw = 0.3
    q = (math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2))
    # EKF2_NOAID_TOUT 1 s (PX4's default is 5 s): how long the vehicle dead-reckons.
    with Broker() as broker, sitl(1, speed=1.0, vision="external",
                                  extra=("--param", "EKF2_NOAID_TOUT=1000000")) as s:
        gcs = Gcs(s["gcs"])
        bus = MqttBus(broker.url, fleet="test")
        publishing = threading.Event()
        publishing.set()
        halt = threading.Event()

        def publish():
            k = 0
            t0 = time.monotonic()
            while not halt.is_set():
                k += 1
                if publishing.is_set():
                    bus.publish_frame(MocapFrame(k, time.time(), {1: RigidBody(1, pose, q),
                                                                  2: RigidBody(2, (9, 9, 0))}))
                time.sleep(max(0.0, t0 + k * 0.02 - time.monotonic()))

        pub = threading.Thread(target=publish, daemon=True)
        pub.start()
        p = script("mocap_forward.py", "--connect", f"udpin://127.0.0.1:{s['api']}",
                   "--source", "bus", "--bus", broker.url, "--fleet", "test", "--body", "1",
                   "--json")
        try:
            gcs.wait(lambda: gcs.pos.get(1), 20, "a local position from vision")
            time.sleep(1.0)
            x, y, z = gcs.last(1)
            assert math.dist((x, y, z), pose) < 0.01
            publishing.clear()                        # MOCAP lost
            t_lost = time.monotonic()
            time.sleep(1.8)
            ts = [t for t, _ in gcs.pos[1]]
            assert any(t > t_lost + 0.6 for t in ts)              # dead reckoning ...
            assert all(t < t_lost + 1.4 for t in ts)              # ... then invalid
            publishing.set()
            gcs.wait(lambda: gcs.pos[1][-1][0] > t_lost + 1.5, 10, "the position back")
            time.sleep(0.5)                           # the forwarder's 10 Hz watchdog reports it
            p.send_signal(signal.SIGINT)
            rc, out, err = finish(p, 30)
            assert rc == 130, err
            lines = ours(err, "mocap_forward")
            assert any("no valid pose of body 1" in ln for ln in lines)
            assert any("tracked again" in ln for ln in lines)
            summary = json.loads(out)
            assert summary["sent"] > 50 and summary["frames"] >= summary["sent"]
        finally:
            stop(p, kill=True)
            halt.set()
            pub.join(2)
            bus.close()
            gcs.stop()


@pytest.mark.timeout(120)
@pytest.mark.exclusive      # the companion's 1 kHz loop
def test_companion_lqr_flies_then_lands_and_ctrl_c_lands():
    """MAVSDK takes off, hands the link to the 1 kHz companion (rates, speed 1: a real
    1 kHz loop), which holds, then lands. A second run is interrupted in phase 2."""
    with sitl(1, speed=1.0) as s:
        gcs = Gcs(s["gcs"])
        try:
            url = f"udpin://127.0.0.1:{s['api']}"
            rc, out, err = finish(script("companion_lqr.py", "--connect", url, "--duration", "6",
                                         "--json"), 80)
            assert rc == 0, err
            summary = json.loads(out)
            assert summary["output"] == "rates" and summary["engaged"]
            assert summary["exit"]["vehicle_mode"] == "LAND"
            assert summary["flight"]["hover"]["rms_m"] < 0.02
            assert any(m == "OFFBOARD" for _, m, _ in gcs.modes[1])
            assert any("landed and disarmed" in ln for ln in ours(err, "companion_lqr"))
            assert gcs.armed(1) is False and abs(gcs.last(1)[2]) < 0.05
            # Ctrl-C while the companion flies: it lands the vehicle, exit 130.
            n_off = sum(m == "OFFBOARD" for _, m, _ in gcs.modes[1])
            p = script("companion_lqr.py", "--connect", url, "--duration", "600",
                       "--output", "motors")
            gcs.wait(lambda: sum(m == "OFFBOARD" for _, m, _ in gcs.modes[1]) > n_off, 40,
                     "OFFBOARD (second run)")
            time.sleep(1.0)
            p.send_signal(signal.SIGINT)
            rc, _, err = finish(p, 60)
            assert rc == 130, err
            assert any("landed and disarmed" in ln for ln in ours(err, "companion_lqr"))
            assert gcs.armed(1) is False and abs(gcs.last(1)[2]) < 0.05
            assert not gcs.text_seen("Crash")
        finally:
            gcs.stop()


@pytest.mark.timeout(90)
@pytest.mark.parametrize("signed", [False, True], ids=["unsigned", "signed"])
def test_mocap_only_flight_through_the_forwarder(signed, tmp_path):
    """A MOCAP-only vehicle (no position of its own) flies on what mocap_forward.py
    sends it: the simulator publishes its MOCAP on the bus, the forwarder takes body 1
    to the vehicle over the GCS link, takeoff_hover.py flies over the API link. Signed:
    both scripts go through their signing relays (50 Hz vision, commands, telemetry)."""
    from mavform.testing.broker import Broker

    sign = ()
    if signed:
        (tmp_path / "k").write_bytes(KEY)
        sign = ("--signing-key", str(tmp_path / "k"))
    with Broker() as broker, sitl(1, speed=1.0, vision="external",
                                  extra=("--bus", broker.url, "--fleet-name", "fly", *sign)) as s:
        fwd = script("mocap_forward.py", "--connect", f"udpin://127.0.0.1:{s['gcs']}",
                     "--source", "bus", "--bus", broker.url, "--fleet", "fly", "--body", "1",
                     "--quiet", "--json", *sign)
        try:
            rc, _, err = finish(script("takeoff_hover.py", "--connect",
                                       f"udpin://127.0.0.1:{s['api']}", "--hover", "4",
                                       "--timeout", "10", *sign), 60)
            assert rc == 0, err
            worst = next(ln for ln in ours(err, "takeoff_hover") if "worst hover error" in ln)
            assert float(worst.split()[-2]) < 15.0
        finally:
            fwd.send_signal(signal.SIGINT)
            rc, out, ferr = finish(fwd, 30)
        assert rc == 130, ferr
        stats = json.loads(out)
        assert stats["sent"] > 200 and 40.0 < stats["rate_hz"] <= 51.0
    summary = json.loads(s["stdout"])
    v = summary["vehicles"][0]
    assert not summary["crashes"] and not v["armed"] and v["landed"]
    if signed:
        assert summary["signing_refused"] == [0]


def test_scripts_refuse_bad_input_with_one_line():
    p = subprocess.run([sys.executable, os.path.join(OFFBOARD, "mocap_forward.py"), "--source",
                        "vicon"], capture_output=True, text=True, timeout=30)
    assert p.returncode == 2 and "--source must be" in p.stderr
    p = subprocess.run([sys.executable, os.path.join(OFFBOARD, "box_flight.py"), "--plan",
                        "nosuchplan", "--timeout", "1"], capture_output=True, text=True,
                       timeout=30)
    assert p.returncode == 1
    assert [ln for ln in p.stderr.splitlines() if ln.startswith("box_flight")] == [
        ln for ln in p.stderr.splitlines() if "box_flight: error:" in ln]
    p = subprocess.run([sys.executable, os.path.join(OFFBOARD, "takeoff_hover.py"), "--connect",
                        "udpin://127.0.0.1:9", "--timeout", "1"], capture_output=True, text=True,
                       timeout=30)
    assert p.returncode == 1 and "no autopilot on udpin://127.0.0.1:9" in p.stderr


# ------------------------------------------------------------------ MAVLink 2 signing
KEY = bytes(range(7, 39))


@pytest.mark.timeout(120)
def test_takeoff_hover_signed_and_refused_without_the_key(tmp_path):
    """``--signing-key``: MAVSDK flies a vehicle that requires signing through the
    in-process relay; without the key the script stops with one line in bounded time."""
    key = tmp_path / "lab.key"
    key.write_bytes(KEY)
    with sitl(1, speed=SPEED, extra=("--signing-key", str(key))) as s:
        gcs = Gcs(s["gcs"])
        try:
            url = f"udpin://127.0.0.1:{s['api']}"
            rc, _, err = finish(script("takeoff_hover.py", "--connect", url, "--hover", "3",
                                       "--sim-speed", str(SPEED), "--signing-key", str(key)), 60)
            assert rc == 0, err
            lines = ours(err, "takeoff_hover")
            assert any("signing through the in-process relay" in ln for ln in lines)
            assert any("landed and disarmed" in ln for ln in lines)
            assert not any("signing relay: refused" in ln for ln in lines), lines
            assert gcs.was_armed(1) and gcs.armed(1) is False
            assert gcs.visited(1, (0.5, -1.0, -1.0), 0.1)
            # Without the key: connected (signed telemetry is readable), but the vehicle
            # drops every unsigned command: one line naming --signing-key, nothing armed.
            n_modes = len(gcs.modes[1])
            t0 = time.monotonic()
            rc, _, err = finish(script("takeoff_hover.py", "--connect", url, "--timeout", "5"),
                                40)
            assert rc == 1 and time.monotonic() - t0 < 30, err
            errors = [ln for ln in ours(err, "takeoff_hover") if "error:" in ln]
            assert len(errors) == 1 and "--signing-key" in errors[0], err
            assert not any(a for _, _, a in gcs.modes[1][n_modes:])
        finally:
            gcs.stop()
    assert json.loads(s["stdout"])["signing_refused"][0] > 0      # the unsigned run's frames


@pytest.mark.timeout(60)
def test_signed_script_with_another_key_says_why(tmp_path):
    key, other = tmp_path / "k", tmp_path / "other"
    key.write_bytes(KEY)
    other.write_bytes(bytes(32))
    with sitl(1, speed=1.0, extra=("--signing-key", str(key), "--no-gcs")) as s:
        rc, _, err = finish(script("takeoff_hover.py", "--connect",
                                   f"udpin://127.0.0.1:{s['api']}", "--timeout", "2",
                                   "--signing-key", str(other)), 30)
    assert rc == 1
    (line,) = [ln for ln in ours(err, "takeoff_hover") if "error:" in ln]
    assert "no autopilot" in line and "bad signature" in line, err
    p = subprocess.run([sys.executable, os.path.join(OFFBOARD, "box_flight.py"),
                        "--signing-key", str(tmp_path / "missing"), "--timeout", "1"],
                       capture_output=True, text=True, timeout=30, check=False)
    assert p.returncode == 1
    assert [ln for ln in p.stderr.splitlines() if ln.startswith("box_flight")] == [
        next(ln for ln in p.stderr.splitlines() if "box_flight: error: --signing-key" in ln)]


@pytest.mark.timeout(90)
@pytest.mark.exclusive      # the companion's 1 kHz loop
def test_companion_lqr_signed_hands_the_link_over(tmp_path, output="rates"):
    """Phase 1 through the signing relay (MAVSDK), then the relay stops and the
    companion opens the same port and signs itself: signed SET_ATTITUDE_TARGET (MAVLink
    2), OFFBOARD accepted. (Signed actuator setpoints: tests/test_signing.py.)"""
    key = tmp_path / "k"
    key.write_bytes(KEY)
    with sitl(1, speed=1.0, extra=("--signing-key", str(key))) as s:
        rc, out, err = finish(script("companion_lqr.py", "--connect",
                                     f"udpin://127.0.0.1:{s['api']}", "--duration", "3",
                                     "--output", output, "--json", "--signing-key", str(key)),
                              80)
        assert rc == 0, err
        summary = json.loads(out)
        assert summary["engaged"] and summary["exit"]["vehicle_mode"] == "LAND"
        assert any("landed and disarmed" in ln for ln in ours(err, "companion_lqr"))
    assert json.loads(s["stdout"])["signing_refused"] == [0]
