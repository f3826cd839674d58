"""The companion-side 1 kHz LQR (mavform.companion.controller, mavform companion) against `mavform sitl`.

Unit tests of the functional core first (prediction, time mapping, the rate form's
derivation, metrics), then end-to-end flights over UDP in real time: the companion
is a real process running its 1 kHz loop, the simulator another (speed 1), and the
test watches the vehicle independently on the simulator's GCS link. Assertions are
on behaviour (errors in m, modes, messages), never on timing.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import threading
import time

import pytest

from mavform.testing import procs
from mavform.testing.procs import Gcs, free_udp_port, python, stop
from mavform.testing.sitl import sitl

pytestmark = pytest.mark.exclusive      # a 1 kHz loop in wall time: nothing beside it (conftest)

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil

from mavform.companion.controller import (
    CompanionController,
    FlightMetrics,
    ReferenceManager,
    StatePredictor,
    TimeOffset,
    parse_position_target,
    rate_gains,
)
from mavform.core.rotations import euler_from_quat
from mavform.flight.control import GainSet, LQRController, Reference, design_gains

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))  # the repository

HOLD = (0.5, -1.0, -1.0)          # vehicle 0 starts at (0.5, -1, 0)


# ------------------------------------------------------------------ functional core
def test_time_offset_takes_the_least_delayed_sample_and_follows_drift():
    c = TimeOffset(creep=1e-3)
    assert c.update(10.003, 1.0) == pytest.approx(10.003)
    c.update(10.0115, 1.010)     # 1.5 ms delay
    c.update(10.0201, 1.020)     # 0.1 ms delay: the new minimum
    assert c.offset == pytest.approx(9.0001)
    assert c.to_local(1.030) == pytest.approx(10.0301)
    for k in range(1, 2001):     # the link gets 1 ms slower for good: followed by the creep
        c.update(10.0201 + 0.01 * k + 0.0011, 1.020 + 0.01 * k)
    assert c.offset == pytest.approx(9.0012, abs=2e-5)
    c.update(100.0, 1.0)         # the autopilot rebooted: reset
    assert c.offset == pytest.approx(99.0)


def test_predictor_constant_rates_and_imu_acceleration():
    p = StatePredictor("imu")
    assert not p.ready and p.age(0.0) == math.inf
    yaw = 0.3
    q = (math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2))
    assert p.on_odometry(5.0, 1.0, 1, 1, (1.0, 2.0, -1.0), q, (0.5, 0.0, -0.2), (0.0, 0.0, 0.4))
    assert p.ready and p.age(5.01) == pytest.approx(0.01)
    x = [0.0] * 12
    p.predict(5.01, x)
    assert x[0] == pytest.approx(1.005) and x[2] == pytest.approx(-1.002)
    assert x[3] == pytest.approx(0.3 + 0.004)          # yaw += r dt at level attitude
    assert x[11] == pytest.approx(0.4)
    # Level, 1 m/s^2 of extra upward specific force -> 1 m/s^2 up (NED -z).
    assert p.on_imu(5.0, 1.0, (0.0, 0.0, -9.81 - 1.0))
    p.predict(5.02, x)
    assert x[8] == pytest.approx(-0.2 - 0.02)
    assert x[2] == pytest.approx(-1.0 - 0.2 * 0.02 - 0.5 * 0.02 ** 2)
    # Never extrapolated further than max_predict.
    p.predict(9.0, x)
    assert x[0] == pytest.approx(1.0 + 0.5 * p.max_predict)
    # Body-frame velocity (child frame BODY_FRD = 12) is rotated to NED.
    p2 = StatePredictor("constant")
    q90 = (math.cos(math.pi / 4), 0.0, 0.0, math.sin(math.pi / 4))
    p2.on_odometry(0.0, 0.0, 1, 12, (0, 0, 0), q90, (1.0, 0.0, 0.0), (0, 0, 0))
    assert p2.vel == pytest.approx([0.0, 1.0, 0.0], abs=1e-12)
    # Unusable samples are refused, not used.
    assert not p2.on_odometry(0.0, 0.0, 14, 12, (0, 0, 0), q90, (0, 0, 0), (0, 0, 0))
    assert not p2.on_odometry(0.0, 0.0, 1, 1, (math.nan, 0, 0), q90, (0, 0, 0), (0, 0, 0))
    assert not p2.on_odometry(0.0, 0.0, 1, 1, (0, 0, 0), (2, 0, 0, 0), (0, 0, 0), (0, 0, 0))
    assert p2.rejected == 3
    assert euler_from_quat(q90) == pytest.approx((math.pi / 2, 0.0, 0.0))


def test_position_target_mask_and_reference_manager_bumpless_engage():
    pos, vel, acc, yaw, yaw_rate = parse_position_target(
        2552, (1.0, 2.0, -1.0, 9, 9, 9, 9, 9, 9, 0.5, 9.0))   # MAVSDK position + yaw
    assert pos == (1.0, 2.0, -1.0) and vel is None and acc is None
    assert yaw == 0.5 and math.isnan(yaw_rate)
    r = ReferenceManager()
    x = [0.2, 0.1, -1.0, 0.1] + [0.0] * 2 + [0.3, 0.0, 0.0] + [0.0] * 3
    assert r.set_target(0.0, (1.0, 0.1, -1.0), None, None, None, None)
    assert not r.set_target(0.1, (1.0, 0.1, -1.0), None, None, None, None)   # same echo
    ref = r.step(0.0, 0.001, x)           # not engaged: hold on the vehicle, zero velocity
    assert ref.pos == (0.2, 0.1, -1.0) and ref.vel == (0.0, 0.0, 0.0)
    r.engage(1.0, x)
    ref = r.step(1.001, 0.001, x)
    assert ref.pos[0] == pytest.approx(0.2, abs=1e-3)  # starts where the vehicle is
    for k in range(2, 8000):
        ref = r.step(1.0 + k * 0.001, 0.001, x)
    assert ref.pos == pytest.approx((1.0, 0.1, -1.0), abs=1e-3)
    assert r.target_pos == (1.0, 0.1, -1.0)


def test_rate_form_is_the_lqr_through_the_rate_loop_it_assumes():
    """tau = -K_w (w - w_cmd) with the rate command reproduces the LQR torques exactly,
    and the thrust is u4 / max_thrust for the model's default hover thrust."""
    g = design_gains()
    kr = rate_gains(g)
    assert kr == pytest.approx((0.2592, 0.2592, 0.0979), abs=2e-4)
    rates = CompanionController(g, "rates")
    lqr = LQRController(g)
    x = [0.7, 0.3, -1.2, 0.2, 0.05, -0.04, 0.3, -0.1, 0.05, 0.2, -0.3, 0.1]
    ref = Reference(pos=(0.5, 0.5, -1.0), yaw=0.1, yaw_rate=0.05)
    u = lqr.control(x, ref)
    rates.step(x, ref)
    for i in range(3):
        assert -kr[i] * (x[9 + i] - rates.rates[i]) == pytest.approx(u[i], rel=1e-9, abs=1e-12)
    p = g.params
    assert rates.thrust == pytest.approx(u[3] / p.max_thrust)
    motors = CompanionController(g, "motors")
    motors.step(x, ref)
    assert all(0.0 <= c <= 1.0 for c in motors.controls[:4]) and motors.controls[4:] == [0.0] * 4
    assert [round(c * 200) for c in motors.controls[:4]] == motors.mu
    # A gain set without a rate gain cannot give rates: one clear error.
    K = g.K.copy()
    K[2, 11] = 0.0
    with pytest.raises(ValueError, match=r"K\[2,11\]"):
        CompanionController(GainSet(K=K, Q=g.Q, R=g.R), "rates")


def test_flight_metrics_segments_and_settling():
    m = FlightMetrics(capacity_s=60, rate_hz=50, control_hz=1000, settle_tol=0.05)
    a, b = (0.0, 0.0, -1.0), (1.0, 0.0, -1.0)
    x = [0.0] * 12
    for k in range(10000):
        t = k * 0.001
        target = a if t < 5.0 else b
        x[0] = 0.01 if t < 5.0 else 1.0 - math.exp(-(t - 5.0) / 0.5)
        x[2] = -1.0
        m.record(t, x, target)
    s = m.summary()
    seg0, seg1 = s["segments"]
    assert seg0["rms_m"] == pytest.approx(0.01) and seg0["settle_s"] == 0.0
    assert seg1["size_m"] == 1.0
    assert seg1["settle_s"] == pytest.approx(0.5 * math.log(20), abs=0.03)
    assert s["hover"] is seg0


# ----------------------------------------------------------------------- end to end
def companion(port: int, *args: str) -> subprocess.Popen:
    """The companion against a real-time sitl. A shared CI machine can stall either
    process for ~100 ms (the default --state-timeout), so these flights allow 0.3 s;
    the timeout still ends the flight when the state stream really stops (tested)."""
    if "--state-timeout" not in args:
        args = ("--state-timeout", "0.3", *args)
    return python("-m", "mavform", "companion", "--connect", f"udpin://127.0.0.1:{port}", *args)


def finish(proc: subprocess.Popen, timeout: float = 60.0) -> tuple[int, str, str]:
    return procs.finish(proc, timeout, what="companion")


@contextlib.contextmanager
def sitl_gcs(*args, **kw):
    """``(sitl, Gcs on its GCS link)``: a simulator (``sitl(*args, **kw)``) and a
    ground-station listener, stopped at the end."""
    with sitl(*args, **kw) as s:
        gcs = Gcs(s["gcs"])
        try:
            yield s, gcs
        finally:
            gcs.stop()


def dist(a, b) -> float:
    return math.dist(a, b)


@pytest.mark.timeout(90)
def at_hold(gcs) -> float | None:
    """When the vehicle, in OFFBOARD, first came within 5 cm of HOLD (the end of the
    takeoff: the companion engages there)."""
    t_off = gcs.t_mode("OFFBOARD")
    if t_off is None:
        return None
    return next((t for t, p in gcs.pos.get(1, []) if t >= t_off and dist(p, HOLD) < 0.05), None)


@pytest.mark.parametrize("output,reference", [("motors", "echo"), ("rates", "cli")])
def test_companion_hover_then_step(output, reference):
    """Take off, engage, hover ~9 s within 2 cm, step 1 m in x that settles within 5 s
    (5 cm band), exit into HOLD with the vehicle still holding the new point.

    The reference: ``cli``, the companion's own --hold/--step; ``echo``, what a ground
    station sends the autopilot (SET_POSITION_TARGET_LOCAL_NED on the GCS link) and the
    autopilot echoes to the companion as POSITION_TARGET_LOCAL_NED."""
    step_at, duration = 10.0, 17.5
    target2 = (HOLD[0] + 1.0, HOLD[1], HOLD[2])
    with sitl_gcs(1, speed=1.0) as (s, gcs):
        if reference == "cli":
            ref_args = ["--hold", ",".join(map(str, HOLD)), "--step", "1,0,0",
                        "--step-at", str(step_at)]
        else:
            ref_args = ["--takeoff-alt", str(-HOLD[2])]
        proc = companion(s["api"], "--output", output, "--takeoff", *ref_args,
                         "--duration", str(duration), "--on-exit", "hold", "--json")
        if reference == "echo":
            t_off = gcs.wait(lambda: at_hold(gcs), 30, "OFFBOARD at the hold point")
            time.sleep(max(0.0, t_off + step_at - 0.5 - time.monotonic()))
            while proc.poll() is None:      # the ground station's setpoint stream
                gcs.m.mav.set_position_target_local_ned_send(
                    0, 1, 1, 1, 2552, *target2, 0, 0, 0, 0, 0, 0, 0.0, 0.0)
                time.sleep(0.1)
        rc, out, err = finish(proc)
        assert rc == 0, err
        t_exit = time.monotonic()
        summary = json.loads(out)
        # The companion's own figures.
        assert summary["output"] == output and summary["engaged"]
        assert summary["exit"] == {"reason": "duration reached", "code": 0,
                                   "vehicle_mode": "HOLD"}
        hover, step = summary["flight"]["segments"]
        assert dist(hover["target"], HOLD) < 0.02 and hover["rms_m"] < 0.02
        assert step["target"] == list(target2)
        assert step["size_m"] == pytest.approx(1.0, abs=0.02)
        assert step["settle_s"] is not None and step["settle_s"] < 5.0
        assert summary["link"]["state_source"] == "odometry"
        assert summary["loop"]["ticks"] > 0 and summary["link"]["sent"] > 0
        # The same, seen from the ground station's link (the companion engages at
        # the hold point: the climb to it is PX4's, in OFFBOARD too).
        t_off = at_hold(gcs)
        assert t_off is not None
        pts = gcs.pos[1]
        t_move = next(t for t, p in pts if t > t_off and abs(p[0] - HOLD[0]) > 0.03)
        hov = gcs.window(t_off + 1.5, t_move - 0.05)
        assert len(hov) > 250          # > 5 s at 50 Hz
        assert max(dist(p, HOLD) for p in hov) < 0.02
        t_hold = gcs.wait(lambda: gcs.t_mode("LOITER", after=t_off), 5, "HOLD")
        settled = gcs.window(t_move + 5.0, t_hold)
        assert settled and max(dist(p, target2) for p in settled) < 0.05
        # Back on its own controller, the vehicle keeps holding the new point.
        time.sleep(max(0.0, t_exit + 1.5 - time.monotonic()))
        after = gcs.window(t_exit, t_exit + 1.5)
        assert after and max(dist(p, target2) for p in after) < 0.05
        assert gcs.modes[1][-1][1:] == ("LOITER", True)
        assert not gcs.text_seen("Crash")


@pytest.mark.timeout(60)
def test_killed_companion_vehicle_falls_back_and_holds():
    with sitl_gcs(1, speed=1.0) as (s, gcs):
        proc = companion(s["api"], "--takeoff", "--hold", ",".join(map(str, HOLD)))
        try:
            t_off = gcs.wait(lambda: at_hold(gcs), 30, "OFFBOARD at the hold point")
            time.sleep(1.5)
            assert proc.poll() is None
            proc.send_signal(signal.SIGKILL)      # no chance to say goodbye
            t_kill = time.monotonic()
        finally:
            stop(proc, kill=True)
        gcs.wait(lambda: gcs.text_seen("External control lost"), 3, "fallback STATUSTEXT")
        gcs.wait(lambda: gcs.t_mode("LOITER", after=t_kill), 3, "HOLD after the kill")
        time.sleep(2.5)
        held = gcs.window(t_kill, t_kill + 2.5)
        assert len(held) > 80 and max(dist(p, HOLD) for p in held) < 0.1
        assert gcs.armed(1) is True and not gcs.text_seen("Crash")
        assert t_off < t_kill


@pytest.mark.timeout(60)
def test_state_stream_stopping_in_flight_stops_commands_and_holds():
    """ODOMETRY stops on the companion's link mid-flight: the companion stops its
    commands at once, asks for HOLD and exits with one line; the vehicle holds."""
    with sitl_gcs(1, speed=1.0) as (s, gcs):
        proc = companion(s["api"], "--takeoff", "--hold", ",".join(map(str, HOLD)),
                         "--on-exit", "hold", "--quiet")
        gcs.wait(lambda: at_hold(gcs), 30, "OFFBOARD at the hold point")
        time.sleep(1.5)
        # Another client on the vehicle's API link turns ODOMETRY off there.
        other = mavutil.mavlink_connection(f"udpout:127.0.0.1:{s['api_local']}",
                                           source_system=246, source_component=190,
                                           dialect="common")
        other.mav.command_long_send(1, 1, 511, 0, 331, -1, 0, 0, 0, 0, 0)
        t_cut = time.monotonic()
        rc, out, err = finish(proc, 20)
        other.close()
        assert rc == 1
        lines = err.strip().splitlines()
        assert len(lines) == 1 and "state stream stopped" in lines[0], err
        gcs.wait(lambda: gcs.t_mode("LOITER", after=t_cut), 3, "HOLD")
        time.sleep(2.0)
        held = gcs.window(t_cut, t_cut + 2.0)
        assert held and max(dist(p, HOLD) for p in held) < 0.1
        assert not gcs.text_seen("Crash")


@pytest.mark.timeout(60)
def test_ctrl_c_puts_the_vehicle_in_hold():
    with sitl_gcs(1, speed=1.0) as (s, gcs):
        proc = companion(s["api"], "--output", "rates", "--takeoff", "--hold",
                         ",".join(map(str, HOLD)), "--on-exit", "hold", "--json")
        t_off = gcs.wait(lambda: at_hold(gcs), 30, "OFFBOARD at the hold point")
        time.sleep(1.0)
        proc.send_signal(signal.SIGINT)
        rc, out, err = finish(proc, 20)
        assert rc == 130, err
        assert json.loads(out)["exit"]["vehicle_mode"] == "HOLD"
        assert "interrupted (vehicle put in HOLD)" in err
        t_hold = gcs.wait(lambda: gcs.t_mode("LOITER", after=t_off), 3, "HOLD")
        time.sleep(1.5)
        held = gcs.window(t_hold, t_hold + 1.5)
        assert held and max(dist(p, HOLD) for p in held) < 0.05
        assert not gcs.text_seen("External control lost")   # handed over, not lost


@pytest.mark.timeout(60)
def test_follow_a_vehicle_on_the_bus_then_fleet_land_all():
    """The formation path for stock PX4: the reference is another vehicle's state on
    the bus (+ offset), the output body rates; a fleet land_all lands the vehicle."""
    from mavform.bus import FleetCommand, MqttBus, VehicleState
    from mavform.testing.broker import Broker

    lead_a, lead_b = (1.5, -1.0, -1.0), (1.5, -0.5, -1.0)
    offset = (-1.0, 0.0, 0.0)
    slot_a = tuple(a + b for a, b in zip(lead_a, offset))
    slot_b = tuple(a + b for a, b in zip(lead_b, offset))
    with Broker() as broker, sitl_gcs(1, speed=1.0) as (s, gcs):
        bus = MqttBus(broker.url, fleet="lab")
        where = {"p": lead_a}
        halt = threading.Event()

        def leader():
            while not halt.is_set():
                bus.publish_state(VehicleState("lead", 9, time.time(), where["p"]))
                time.sleep(0.05)

        th = threading.Thread(target=leader, daemon=True)
        th.start()
        try:
            proc = companion(s["api"], "--output", "rates", "--takeoff", "--bus", broker.url,
                             "--fleet", "lab", "--follow", "lead", "--offset=-1,0,0",
                             "--publish", "wing", "--json")
            seen = []
            sub = bus.subscribe("state", callback=seen.append, vehicle="wing")
            t_off = gcs.wait(lambda: at_hold(gcs), 30, "OFFBOARD at the hold point")
            gcs.wait(lambda: gcs.last(1) and dist(gcs.last(1), slot_a) < 0.03, 8, "slot a")
            where["p"] = lead_b
            t_move = time.monotonic()
            gcs.wait(lambda: dist(gcs.last(1), slot_b) < 0.03, 8, "slot b")
            time.sleep(1.0)
            held = gcs.window(time.monotonic() - 1.0, time.monotonic())
            assert max(dist(p, slot_b) for p in held) < 0.03
            bus.publish_command(FleetCommand("land_all", time.time(), 1, "test", "operator"))
            rc, out, err = finish(proc, 40)
            assert rc == 0, err
            summary = json.loads(out)
            assert summary["exit"]["reason"].startswith("fleet command land_all")
            assert summary["exit"]["vehicle_mode"] == "LAND"
            gcs.wait(lambda: gcs.armed(1) is False, 15, "landed and disarmed")
            assert seen and seen[-1].name == "wing" and t_off < t_move
            sub.close()
        finally:
            halt.set()
            th.join(2)
            bus.close()


def _run_cli(*args: str, timeout: float = 30) -> tuple[int, str, str]:
    p = subprocess.run([sys.executable, "-m", "mavform", "companion", *args], capture_output=True,
                       text=True, timeout=timeout, cwd=ROOT)
    return p.returncode, p.stdout, p.stderr


def test_bad_gain_files_one_line_nonzero(tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"K": [[0.0] * 12] * 3, "integral": False}))
    rc, out, err = _run_cli("--gains", str(bad), "--connect", "udpin://127.0.0.1:9")
    assert rc != 0 and out == ""
    assert len(err.strip().splitlines()) == 1 and "must be 4x12" in err
    plain = tmp_path / "plain.json"
    design_gains().save(plain)
    rc, _, err = _run_cli("--gains", str(plain), "--integral")
    assert rc != 0 and len(err.strip().splitlines()) == 1 and "4x15" in err
    (tmp_path / "junk.json").write_text("{not json")
    rc, _, err = _run_cli("--gains", str(tmp_path / "junk.json"))
    assert rc != 0 and len(err.strip().splitlines()) == 1 and "not valid JSON" in err
    rc, _, err = _run_cli("--hold", "0,0,1")
    assert rc == 2 and "--hold z must be negative" in err


def test_missing_state_streams_one_line_nonzero():
    """An autopilot that answers (HEARTBEAT, COMMAND_ACK ACCEPTED) but streams no state
    (no estimator): one line naming what is missing, non-zero exit, nothing armed."""
    port = free_udp_port()
    proc = companion(port, "--takeoff", "--hold", "0,0,-1", "--stream-timeout", "0.5", "--quiet")
    fake = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=1,
                                      source_component=1, dialect="common")
    commands = []
    try:
        t_end = time.monotonic() + 20
        next_hb = 0.0
        while proc.poll() is None and time.monotonic() < t_end:
            if time.monotonic() >= next_hb:
                next_hb = time.monotonic() + 0.2
                fake.mav.heartbeat_send(2, 12, 81, 196608, 3)
            msg = fake.recv_match(blocking=True, timeout=0.02)
            if msg is not None and msg.get_type() == "COMMAND_LONG":
                commands.append(msg.command)
                fake.mav.command_ack_send(msg.command, 0, 0, 0, msg.get_srcSystem(),
                                          msg.get_srcComponent())
        rc, out, err = finish(proc, 5)
    finally:
        fake.close()
    assert rc == 1 and out == ""
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "no state stream" in lines[0], err
    assert "ODOMETRY" in lines[0] and "LOCAL_POSITION_NED" in lines[0]
    assert 511 in commands and 400 not in commands     # asked for streams, never armed


def test_unreachable_autopilot_one_line_nonzero():
    port = free_udp_port()
    for url in (f"udpin://127.0.0.1:{port}", f"udpout://127.0.0.1:{port}"):
        rc, out, err = _run_cli("--connect", url, "--connect-timeout", "1", "--quiet", "--takeoff")
        assert rc == 1 and out == ""
        lines = err.strip().splitlines()
        assert len(lines) == 1 and "no autopilot heartbeat" in lines[0] and url in lines[0]


@pytest.mark.timeout(30)
def test_refusals_before_anything_moves():
    """MFM_EXT_CTRL = 0 (like stock PX4 >= 1.14): motors refused before arming; and
    --offboard on a disarmed vehicle is refused."""
    with sitl_gcs(1, speed=1.0, extra=("--param", "MFM_EXT_CTRL=0")) as (s, gcs):
        p = companion(s["api"], "--takeoff", "--hold", "0.5,-1,-1", "--quiet")
        rc, out, err = finish(p, 20)
        assert rc == 1 and "MFM_EXT_CTRL = 0" in err and len(err.strip().splitlines()) == 1
        # --offboard on a vehicle still on the ground: refused, nothing switched.
        p = companion(s["api"], "--output", "rates", "--offboard", "--hold", "0.5,-1,-1",
                      "--quiet")
        rc, out, err = finish(p, 20)
        assert rc == 1 and "not armed" in err and len(err.strip().splitlines()) == 1
        time.sleep(1.2)
        assert gcs.modes.get(1) and not gcs.was_armed(1)
        assert "OFFBOARD" not in {m for _, m, _ in gcs.modes[1]}


# ------------------------------------------------------------------ real-time defaults
def _fifo_permitted(prefix=()) -> bool:
    probe = "import os; os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))"
    return subprocess.run([*prefix, sys.executable, "-c", probe],
                          capture_output=True).returncode == 0


#: Runs a command without CAP_SYS_NICE (so without SCHED_FIFO), even as root.
NO_SYS_NICE = ("setpriv", "--inh-caps=-sys_nice", "--bounding-set=-sys_nice")


@pytest.mark.timeout(60)
def test_companion_takes_real_time_when_permitted_and_says_what_it_got():
    """By default the 1 kHz loop runs SCHED_FIFO 50 pinned to the last CPU when the OS
    permits it, else under normal scheduling; it says which, once, in one line; read
    back from outside while the loop runs. --no-rt turns it off."""
    from mavform.core.rt import default_cpu

    runs = []                                     # (command prefix, extra flags, expected)
    if _fifo_permitted():
        cpu = default_cpu()
        runs.append(((), (), (os.SCHED_FIFO, "real time: SCHED_FIFO 50"
                                             + (f" on CPU {cpu}" if cpu is not None else ""),
                              {cpu} if cpu is not None else None)))
        runs.append(((), ("--no-rt",), (os.SCHED_OTHER,
                                        "real time: off (--no-rt), normal scheduling", None)))
    unprivileged = ()
    if _fifo_permitted() and shutil.which("setpriv") and not _fifo_permitted(NO_SYS_NICE):
        unprivileged = NO_SYS_NICE
    if not _fifo_permitted(unprivileged):
        runs.append((unprivileged, (), (os.SCHED_OTHER,
                                        "real time: not permitted (EPERM), normal scheduling",
                                        None)))
    all_cpus = os.sched_getaffinity(0)
    with sitl(len(runs), speed=1.0) as s:            # one vehicle per run, all at once
        started = []
        for i, (prefix, flags, _) in enumerate(runs):
            started.append(procs.spawn([
                *prefix, sys.executable, "-m", "mavform", "companion", "--connect",
                f"udpin://127.0.0.1:{s['api'] + i}", "--output", "rates", "--hold",
                "0.5,-1,-1", "--duration", "1", "--keep-streams", "--state-timeout", "2",
                *flags]))
        for proc, (_, _, (policy, line, cpus)) in zip(started, runs):
            said, got = [], None
            for text in proc.stderr:                 # up to the loop's first tick
                said.append(text)
                if "real time:" in text:
                    got = (os.sched_getscheduler(proc.pid), os.sched_getaffinity(proc.pid))
                    break
            rc, _, err = finish(proc, 30)
            err = "".join(said) + err
            assert rc == 0, err
            assert [t.strip() for t in err.splitlines() if "real time:" in t] == \
                [f"mavform companion: {line}"], err
            assert got == (policy, cpus if cpus is not None else all_cpus), (got, err)
