"""Faults and refusals of the simulator: bad CLI input, refusals over a real UDP link,
the offboard-loss failsafe, companion rate/motor control with its fallback, and a
fuzz of >= 10 000 hostile datagrams against a hovering vehicle.

The in-process tests use the :class:`test_world.Rig` (a :class:`sitl.world.World`
fed with pymavlink frames); all durations in them are simulated seconds.
"""

from __future__ import annotations

import json
import math
import socket
import struct
import subprocess
import sys
import time

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as M
from test_sitl_pymavlink import Link, Stream
from test_world import LAND, LOITER, OFFBOARD, Rig, vision_stream

from mavform.core.model import QuadParams
from mavform.testing.sitl import _free_block, sitl
from sitl.autopilot import ned_to_geodetic
from sitl.world import default_starts

pytestmark = pytest.mark.realtime       # wall-clock processes: one at a time (conftest)

NAN, INF = math.nan, math.inf
ACCEPTED, TEMP_REJECTED = 0, 1
PREARM = 268435456
SENSOR_VISION = 128
P = QuadParams()
HOVER_RATIO = P.hover_thrust / P.max_thrust  # normalised hover thrust
HOVER_MU = (P.hover_sigma - P.beta) / P.alpha  # motor command 0..200 at hover


# =================================================================== bad CLI input


def run_cli(*args, timeout=60):
    return subprocess.run(
        [sys.executable, "-m", "sitl", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        check=False,
    )


def assert_one_line_error(proc, *words):
    assert proc.returncode != 0
    assert "Traceback" not in proc.stderr, proc.stderr
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, proc.stderr
    assert "error" in lines[0]
    for w in words:
        assert w in lines[0], lines[0]
    assert proc.stdout == ""


@pytest.mark.parametrize(
    "args, words",
    [
        (["--vehicles", "0"], ["--vehicles"]),
        (["--speed", "-1"], ["--speed"]),
        (["--speed", "inf"], ["--speed"]),
        (["--param", "NOPE=1"], ["NOPE"]),
        (["--param", "MIS_TAKEOFF_ALT=nan"], ["MIS_TAKEOFF_ALT"]),
        (["--param", "MIS_TAKEOFF_ALT"], ["NAME=VALUE"]),
        (["--duration", "0"], ["--duration"]),
        (["--seed", "-3"], ["--seed"]),
        (["--api-port", "70000"], ["--api-port"]),
        (["--vehicles", "3", "--api-local-port", "65534"], ["--api-local-port"]),
        (["--gcs-port", "0"], ["--gcs-port"]),
        (["--vehicles", "41"], ["overlaps", "--api-local-port"]),  # 14540+40 = 14580
        (["--api-local-port", "18570"], ["overlaps"]),
    ],
)
def test_bad_flags_one_line_nonzero_exit(args, words):
    assert_one_line_error(
        run_cli(*args, "--duration", "1") if "--duration" not in args else run_cli(*args), *words
    )


def test_port_in_use_one_line():
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    try:
        port = s.getsockname()[1]
        free = _free_block(3)
        proc = run_cli(
            "--api-local-port",
            str(port),
            "--api-port",
            str(free),
            "--gcs-local-port",
            str(free + 1),
            "--gcs-port",
            str(free + 2),
            "--duration",
            "5",
        )
    finally:
        s.close()
    assert_one_line_error(proc, str(port), "in use")


@pytest.mark.parametrize("gcs", [True, False], ids=["gcs", "no-gcs"])
def test_duration_json_exits_by_itself_with_summary(gcs):
    base = _free_block(4)
    ports = ["--api-port", str(base), "--api-local-port", str(base + 2)]
    if gcs:
        ports += ["--gcs-local-port", str(_free_block(2)), "--gcs-port", str(_free_block(1))]
    else:
        ports += ["--no-gcs"]
    proc = run_cli("--duration", "2", "--json", "--speed", "4", "--vehicles", "2", *ports)
    assert proc.returncode == 0, proc.stderr
    assert "Traceback" not in proc.stderr
    summary = json.loads(proc.stdout)  # only JSON on stdout
    assert summary["sim_s"] == pytest.approx(2.0, abs=0.01)
    assert [v["sysid"] for v in summary["vehicles"]] == [1, 2]
    assert summary["crashes"] == []
    assert summary["udp"]["tx"] > 0 and summary["udp"]["tx_errors"] == 0
    assert all(v["landed"] and not v["armed"] for v in summary["vehicles"])


# ============================================== refusals and parameters over UDP


@pytest.mark.timeout(120)
def test_refusals_and_parameters_over_udp():
    start = default_starts(1)[0]
    with sitl(1, speed=1.0, vision="external") as s:
        g = Link(s["api"])
        try:
            g.latest("HEARTBEAT")
            ss = g.latest("SYS_STATUS")
            assert not ss.onboard_control_sensors_health & PREARM
            assert not ss.onboard_control_sensors_health & SENSOR_VISION
            # --- arm without a position: refused, and the reason is said.
            assert g.command(400, 1) == TEMP_REJECTED
            assert g.text_with("Arming denied")[1].startswith("Arming denied: Resolve system")
            assert g.text_with("position")[1] == "No valid local position estimate"
            # --- parameters: INT32 (bytewise) and REAL32 round trips.
            m, v = g.param_get("COM_OBL_RC_ACT")
            assert m.param_type == M.MAV_PARAM_TYPE_INT32 and v == 4   # the MOCAP airframe's
            m, v = g.param_set("COM_OBL_RC_ACT", 5, M.MAV_PARAM_TYPE_INT32)
            assert m.param_type == M.MAV_PARAM_TYPE_INT32 and v == 5
            assert g.param_get("COM_OBL_RC_ACT")[1] == 5
            m, v = g.param_set("MPC_XY_VEL_MAX", 1.25, M.MAV_PARAM_TYPE_REAL32)
            assert m.param_type == M.MAV_PARAM_TYPE_REAL32 and v == pytest.approx(1.25)
            assert g.param_get("MPC_XY_VEL_MAX")[1] == pytest.approx(1.25)
            assert g.param_get("MAV_SYS_ID")[1] == 1
            # out of range: stored as sent and echoed (PX4 does not clamp; MAVSDK checks)
            assert g.param_set("COM_OBL_RC_ACT", 99, M.MAV_PARAM_TYPE_INT32)[1] == 99
            assert g.param_set("COM_OBL_RC_ACT", 0, M.MAV_PARAM_TYPE_INT32)[1] == 0
            # --- PARAM_REQUEST_LIST: every parameter once, one consistent count.
            k = g.cursor()
            g.send(M.MAVLink_param_request_list_message(1, 1))
            end = time.monotonic() + 20
            pv = []
            while time.monotonic() < end:
                pv = [
                    m
                    for m in g.msgs[k:]
                    if m.get_type() == "PARAM_VALUE" and m.param_id != "_HASH_CHECK"
                ]
                if pv and len({m.param_index for m in pv}) >= pv[0].param_count:
                    break
                time.sleep(0.05)
            assert pv, "no PARAM_VALUE after PARAM_REQUEST_LIST"
            count = pv[0].param_count
            assert all(m.param_count == count for m in pv)
            by_index = {m.param_index: m.param_id for m in pv}
            assert sorted(by_index) == list(range(count)) and len(pv) == count
            assert len(set(by_index.values())) == count
            assert {
                "MIS_TAKEOFF_ALT",
                "COM_OF_LOSS_T",
                "COM_OBL_RC_ACT",
                "MAV_SYS_ID",
                "EKF2_EV_CTRL",
                "MFM_EXT_TOUT",
            } <= set(by_index.values())
            # --- MOCAP arrives (VISION_POSITION_ESTIMATE at 50 Hz, usec = 0) and the
            # origin: armable in Hold (which needs a global position).
            g.send(M.MAVLink_set_gps_global_origin_message(1, 473977420, 85455940, 488000, 0))
            g.wait("GPS_GLOBAL_ORIGIN", lambda m: m.latitude == 473977420, 5)
            vis = Stream(
                g,
                lambda: M.MAVLink_vision_position_estimate_message(0, *start, 0.0, 0.0, 0.0),
                0.02,
            )
            try:
                g.wait(
                    "SYS_STATUS",
                    lambda m: (
                        m.onboard_control_sensors_health & PREARM
                        and m.onboard_control_sensors_health & SENSOR_VISION
                    ),
                    10,
                )
                g.latest("LOCAL_POSITION_NED")
                # The same arm command again (a user retrying): now accepted.
                assert g.command(400, 1) == ACCEPTED
                g.wait("HEARTBEAT", lambda h: h.base_mode & 128)
                # --- offboard without a setpoint stream: refused with the reason.
                assert g.command(176, 1, 6, 0) == TEMP_REJECTED
                assert (g.text_with("Offboard")[1]
                        == "Switching to Offboard is currently not available")
                assert g.latest("HEARTBEAT").custom_mode != OFFBOARD
                assert g.command(400, 0) == ACCEPTED  # on the ground: disarm is fine
            finally:
                vis.stop()
        finally:
            g.close()
    assert "Traceback" not in s["stderr"]


# ========================================================= offboard-loss failsafe


def hover_offboard(rig, target, alt=1.5):
    rig.run(0.3)
    rig.arm_and_takeoff()
    tgt = [target]
    hook = rig.stream_position(0, tgt)
    rig.run(0.2)
    assert rig.cmd(176, 1, 6, 0) == ACCEPTED
    assert rig.run(6, until=lambda r: math.dist(r.v().quad.pos, target) < 0.02)
    rig.run(1.0)
    return hook


def param_set(rig, name, value):
    d = rig.v().params.definition(name)
    raw = struct.unpack("<f", struct.pack("<i", int(value)))[0] if d.type == "INT32" else value
    rig.send(M.MAVLink_param_set_message(1, 1, name.encode(), raw, 6 if d.type == "INT32" else 9))
    rig.run(0.02)
    pv = [m for m in rig.take(typ="PARAM_VALUE") if m.param_id == name]
    assert pv


def last_mode(rig, seconds=1.1):
    rig.run(seconds)
    return rig.take(typ="HEARTBEAT")[-1].custom_mode


def test_offboard_loss_holds_com_fail_act_t_then_lands_and_disarms():
    """PX4's failsafe framework: offboard loss after COM_OF_LOSS_T, Hold for
    COM_FAIL_ACT_T ("entering Hold for 5 seconds"), then COM_OBL_RC_ACT (4: Land)."""
    r = Rig(params={"MIS_TAKEOFF_ALT": 1.5, "COM_OBL_RC_ACT": 4})
    target = (0.8, -0.8, -1.5)
    hook = hover_offboard(r, target)
    assert last_mode(r) == OFFBOARD
    r.hooks.remove(hook)  # the ground station goes silent
    t_stop = r.t
    loss_t = r.v().params["COM_OF_LOSS_T"]
    assert r.run(loss_t + 0.5, until=lambda r: r.v().nav != "OFFBOARD")
    assert loss_t - 0.03 <= r.t - t_stop <= loss_t + 0.1  # last setpoint <= 20 ms before
    t_loss = r.t
    assert r.v().nav == "LOITER"
    assert any("no offboard signal, entering Hold for 5 seconds" in t for t in r.texts())
    assert last_mode(r) == LOITER
    # It holds where it was for COM_FAIL_ACT_T ...
    hold_t = r.v().params["COM_FAIL_ACT_T"]
    assert not r.run(hold_t - 2.0, until=lambda r: r.v().nav != "LOITER")
    assert math.dist(r.v().quad.pos, target) < 0.1
    # ... then lands and disarms.
    assert r.run(3.0, until=lambda r: r.v().nav == "LAND")
    assert hold_t <= r.t - t_loss <= hold_t + 0.1
    assert any("switching to Land" in t for t in r.texts())
    assert last_mode(r) == LAND
    assert r.run(15, until=lambda r: not r.v().armed)
    assert r.w.crashes == [] and r.v().quad.pos[2] == pytest.approx(0.0, abs=0.02)
    assert "Auto-disarmed after landing" in r.texts()


def test_offboard_loss_without_the_hold_delay_lands_at_once():
    r = Rig(params={"MIS_TAKEOFF_ALT": 1.5})
    param_set(r, "COM_OBL_RC_ACT", 4)
    param_set(r, "COM_FAIL_ACT_T", 0.0)
    assert r.v().params["COM_OBL_RC_ACT"] == 4
    hook = hover_offboard(r, (0.5, -1.0, -1.5))
    r.hooks.remove(hook)
    t_stop = r.t
    assert r.run(2.0, until=lambda r: r.v().nav != "OFFBOARD")
    assert r.v().nav == "LAND" and r.t - t_stop <= 1.1
    assert any("Failsafe activated: no offboard signal" in t for t in r.texts())
    assert r.run(10, until=lambda r: r.v().landed)
    assert r.w.crashes == []


def test_offboard_refused_without_setpoints_and_setpoints_ignored_outside_offboard():
    r = Rig(params={"MIS_TAKEOFF_ALT": 1.0})
    r.run(0.3)
    r.arm_and_takeoff()
    assert r.cmd(176, 1, 6, 0) == TEMP_REJECTED
    assert "Switching to Offboard is currently not available" in r.texts()
    # A setpoint far away while in LOITER is stored but not flown.
    r.run(1.0)
    here = tuple(r.v().quad.pos)
    r.send(
        M.MAVLink_set_position_target_local_ned_message(
            0, 1, 1, 1, 2552, 3.0, 3.0, -2.0, 0, 0, 0, 0, 0, 0, 0, 0
        )
    )
    r.run(1.0)
    assert r.v().nav == "LOITER" and math.dist(r.v().quad.pos, here) < 0.05


# ================================================= companion rates and motors


def test_attitude_target_rate_mode_keeps_vehicle_level_and_flying():
    r = Rig(params={"MIS_TAKEOFF_ALT": 1.5})
    r.run(0.3)
    r.arm_and_takeoff()
    r.run(0.5)

    def rates(rr):
        if rr.w.ticks % 10 == 0:  # 100 Hz, as a companion LQR would
            rr.send(
                M.MAVLink_set_attitude_target_message(
                    0, 1, 1, 128, [1, 0, 0, 0], 0.0, 0.0, 0.0, HOVER_RATIO
                )
            )

    r.hooks.append(rates)
    r.run(0.2)
    assert r.cmd(176, 1, 6, 0) == ACCEPTED
    p0 = list(r.v().quad.pos)
    tilt = 0.0
    for _ in range(20):
        r.run(0.1)
        v = r.v()
        assert v.nav == "OFFBOARD" and v.control_mode == "rates"
        _, pitch, roll = v.quad.euler
        tilt = max(tilt, abs(pitch), abs(roll))
    assert tilt < math.radians(3)
    v = r.v()
    assert v.armed and not v.landed and not v.crashed
    assert math.dist(v.quad.pos, p0) < 0.5  # open loop in position: roughly here
    assert v.quad.pos[2] < -1.0  # still flying


def test_actuator_control_applied_then_fallback_holds():
    r = Rig(params={"MIS_TAKEOFF_ALT": 1.5, "MFM_EXT_TOUT": 0.1})
    r.run(0.3)
    r.arm_and_takeoff()
    r.run(0.5)
    mu = [HOVER_MU / 200.0] * 4

    def motors(rr):
        if rr.w.ticks % 5 == 0:  # 200 Hz
            rr.send(M.MAVLink_set_actuator_control_target_message(0, 0, 1, 1, mu + [0.0] * 4))

    r.hooks.append(motors)
    r.run(0.3)
    v = r.v()
    assert v.nav == "LOITER" and v.control_mode == "position"  # not applied outside OFFBOARD
    # The motor stream is proof of life: OFFBOARD is accepted, and the motors are applied.
    assert r.cmd(176, 1, 6, 0) == ACCEPTED
    r.run(0.5)
    assert v.nav == "OFFBOARD" and v.control_mode == "actuators"
    assert v.mu == [round(HOVER_MU)] * 4
    mu[0] = mu[0] + 0.01  # one motor faster: applied as sent
    r.run(0.05)
    assert v.mu[0] == round(HOVER_MU + 2) and v.mu[1:] == [round(HOVER_MU)] * 3
    mu[0] = HOVER_MU / 200.0
    r.run(0.2)
    r.hooks.remove(motors)  # the companion dies
    t_stop = r.t
    assert r.run(0.5, until=lambda r: r.v().control_mode == "position")
    assert r.t - t_stop <= 0.15
    assert r.v().nav == "LOITER"
    assert any("External control lost" in t for t in r.texts())
    r.run(0.5)
    here = list(r.v().quad.pos)
    assert math.sqrt(sum(c * c for c in r.v().quad.vel)) < 0.2
    r.run(1.5)
    assert math.dist(r.v().quad.pos, here) < 0.1 and r.v().quad.pos[2] < -1.0
    assert not r.v().crashed


# ======================================================================== fuzz

FOREIGN = list(range(2, 256))


def float_slots(msg):
    """(field, index or None) for every float of ``msg`` (array elements included)."""
    out = []
    for name, ftype in zip(msg.fieldnames, msg.fieldtypes):
        if ftype != "float":
            continue
        v = getattr(msg, name)
        if isinstance(v, (list, tuple)):
            out += [(name, k) for k in range(len(v))]
        else:
            out.append((name, None))
    return out


def with_value(msg, slot, value):
    name, k = slot
    if k is None:
        setattr(msg, name, value)
    else:
        v = list(getattr(msg, name))
        v[k] = value
        setattr(msg, name, v)
    return msg


def random_message(rng, cls):
    """An instance of ``cls`` with random field values (targets, if any, foreign)."""
    lengths = dict(zip(cls.ordered_fieldnames, cls.array_lengths))
    args = []
    for name, ftype in zip(cls.fieldnames, cls.fieldtypes):
        n = lengths.get(name, 0)
        if ftype == "char":
            args.append(bytes(rng.integers(32, 127, max(n, 1)).tolist()))
            continue
        if ftype == "float" or ftype == "double":

            def one():
                return float(
                    rng.choice([NAN, INF, -INF, rng.normal() * 10.0 ** int(rng.integers(-3, 30))])
                )
        else:
            bits = int("".join(c for c in ftype if c.isdigit()))
            lo, hi = (
                (0, 2**bits - 1)
                if ftype.startswith("u")
                else (-(2 ** (bits - 1)), 2 ** (bits - 1) - 1)
            )

            def one(lo=lo, hi=hi):
                return (
                    int(rng.integers(lo, hi, endpoint=True, dtype=np.int64))
                    if hi < 2**63
                    else int(rng.integers(0, 2**63 - 1))
                )

        args.append([one() for _ in range(n)] if n else one())
        if name == "target_system":
            args[-1] = int(rng.choice(FOREIGN))
    return cls(*args)


class Fuzzer:
    """Hostile and broken datagrams for a vehicle hovering at ``hover``."""

    HANDLED_NO_TARGET = frozenset({0, 102, 111, 138, 331})  # no target field: not sent at random

    def __init__(self, rig, hover, seed=1):
        self.rig = rig
        self.rng = np.random.default_rng(seed)
        self.hover = hover
        self.enc = M.MAVLink(None, srcSystem=245, srcComponent=190)
        self.echo = M.MAVLink(None, srcSystem=1, srcComponent=1)  # our own ids
        self.other = M.MAVLink(None, srcSystem=77, srcComponent=1)  # another system
        origin = rig.v().status().origin
        self.lat, self.lon, self.alt = ned_to_geodetic(origin, *hover)
        self.classes = [c for mid, c in M.mavlink_map.items() if mid not in self.HANDLED_NO_TARGET]
        self.kinds = {}
        # First, every float field of every base message as NaN, +inf and -inf.
        self.exhaustive = [
            (b, k, value)
            for b, msg in enumerate(self.bases())
            for k in range(len(float_slots(msg)))
            for value in (NAN, INF, -INF)
        ]
        self.exhaustive.reverse()

    # -- base messages, addressed to vehicle 1 -------------------------------------
    def bases(self):
        x, y, z = self.hover
        q = self.rig.v().quad
        yaw, pitch, roll = q.euler
        qw = list(q.q)
        return [
            M.MAVLink_set_position_target_local_ned_message(
                0, 1, 1, 1, 2552, x, y, z, 0, 0, 0, 0, 0, 0, 0.0, 0
            ),
            M.MAVLink_set_position_target_local_ned_message(
                0, 1, 1, 1, 0, x, y, z, 0, 0, 0, 0, 0, 0, 0.0, 0
            ),
            M.MAVLink_set_position_target_local_ned_message(
                0, 1, 1, 8, 1479, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0
            ),
            M.MAVLink_set_position_target_global_int_message(
                0,
                1,
                1,
                5,
                2552,
                round(self.lat * 1e7),
                round(self.lon * 1e7),
                self.alt,
                0,
                0,
                0,
                0,
                0,
                0,
                0.0,
                0,
            ),
            M.MAVLink_set_attitude_target_message(0, 1, 1, 128, [1, 0, 0, 0], 0, 0, 0, HOVER_RATIO),
            M.MAVLink_vision_position_estimate_message(
                0, *q.pos, roll, pitch, yaw, [0.0001] * 21, 0
            ),
            M.MAVLink_odometry_message(
                0, 20, 12, *q.pos, qw, 0, 0, 0, 0, 0, 0, [NAN] * 21, [NAN] * 21, 0, 2, 100
            ),
            M.MAVLink_command_long_message(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0),  # armed: no-op
            M.MAVLink_command_long_message(1, 1, 400, 0, 0, 0, 0, 0, 0, 0, 0),  # disarm in air
            M.MAVLink_command_long_message(1, 1, 176, 0, 1, 6, 0, 0, 0, 0, 0),  # OFFBOARD again
            M.MAVLink_command_long_message(1, 1, 511, 0, 33, 20000, 0, 0, 0, 0, 0),
            M.MAVLink_command_long_message(1, 1, 512, 0, 148, 0, 0, 0, 0, 0, 0),
            M.MAVLink_command_long_message(1, 1, 192, 0, -1, 0, 0, NAN, NAN, NAN, NAN),
            M.MAVLink_command_int_message(1, 1, 0, 176, 0, 0, 1, 6, 0, 0, 0, 0, 0),
            M.MAVLink_param_set_message(1, 1, b"MPC_XY_VEL_MAX", 2.0, 9),
            M.MAVLink_param_set_message(1, 1, b"MIS_TAKEOFF_ALT", 1.5, 9),
        ]

    # -- hostile messages ------------------------------------------------------------
    def nonfinite(self):
        bases = self.bases()
        msg = bases[self.rng.integers(len(bases))]
        slots = float_slots(msg)
        slot = slots[self.rng.integers(len(slots))]
        return with_value(msg, slot, float(self.rng.choice([NAN, INF, -INF])))

    def absurd(self):
        x, y, z = self.hover
        big = float(self.rng.choice([1e4, -5e3, 1.5e3, 1e9, 3e38, -1e30]))
        k = int(self.rng.integers(9))
        if k == 0:
            return M.MAVLink_set_position_target_local_ned_message(
                0, 1, 1, 1, 2552, big, y, z, 0, 0, 0, 0, 0, 0, 0, 0
            )
        if k == 1:
            return M.MAVLink_set_position_target_local_ned_message(
                0, 1, 1, 1, 2552, x, y, big, 0, 0, 0, 0, 0, 0, 0, 0
            )
        if k == 2:
            return M.MAVLink_set_position_target_local_ned_message(
                0, 1, 1, 1, 0b110000111, 0, 0, 0, big, 0, 0, 0, 0, 0, 0, 0
            )  # velocity
        if k == 3:
            return M.MAVLink_set_position_target_local_ned_message(
                0, 1, 1, 1, 2552, x, y, z, 0, 0, 0, 0, 0, 0, big, 0
            )  # yaw
        if k == 4:
            return M.MAVLink_set_position_target_global_int_message(
                0,
                1,
                1,
                5,
                2552,
                int(self.rng.integers(-(2**31), 2**31 - 1)),
                int(self.rng.integers(-(2**31), 2**31 - 1)),
                big,
                0,
                0,
                0,
                0,
                0,
                0,
                0,
                0,
            )
        if k == 5:
            return M.MAVLink_vision_position_estimate_message(0, big, y, z, 0, 0, 0)
        if k == 6:
            return M.MAVLink_set_attitude_target_message(
                0, 1, 1, 128, [1, 0, 0, 0], big, 0, 0, HOVER_RATIO
            )
        if k == 7:
            return M.MAVLink_set_actuator_control_target_message(
                0,
                0,
                1,
                1,
                [float(self.rng.choice([1.5, -0.5, 1e9, NAN])), 0.5, 0.5, 0.5, 0, 0, 0, 0],
            )
        return M.MAVLink_command_long_message(
            1, 1, 22, 0, 0, 0, 0, 0, 0, 0, float(self.rng.choice([1e9, -1e9, 0.0]))
        )

    def foreign(self):
        """Perfectly valid, dangerous messages -- for some other vehicle."""
        ts = int(self.rng.choice(FOREIGN))
        k = int(self.rng.integers(8))
        if k == 0:
            return M.MAVLink_set_position_target_local_ned_message(
                0, ts, 1, 1, 2552, 20.0, -20.0, -10.0, 0, 0, 0, 0, 0, 0, 3.0, 0
            )
        if k == 1:
            cmd = [
                (21, [0] * 7),
                (400, [0, 21196, 0, 0, 0, 0, 0]),
                (20, [0] * 7),
                (22, [NAN] * 7),
                (176, [1, 4, 6, 0, 0, 0, 0]),
            ][int(self.rng.integers(5))]
            return M.MAVLink_command_long_message(ts, 1, cmd[0], 0, *cmd[1])
        if k == 2:
            return M.MAVLink_set_attitude_target_message(0, ts, 1, 128, [1, 0, 0, 0], 5, 5, 0, 0.0)
        if k == 3:
            return M.MAVLink_set_actuator_control_target_message(0, 0, ts, 1, [0.0] * 8)
        if k == 4:
            return M.MAVLink_param_set_message(ts, 1, b"MPC_XY_VEL_MAX", 0.1, 9)
        if k == 5:
            return M.MAVLink_set_mode_message(ts, 1, 6 << 16)
        if k == 6:
            # addressed to us, but from our own system/component id: an echo, ignored
            return ("echo", M.MAVLink_command_long_message(1, 1, 21, 0, 0, 0, 0, 0, 0, 0, 0))
        return M.MAVLink_command_long_message(1, 7, 21, 0, 0, 0, 0, 0, 0, 0, 0)  # other comp

    def frame(self, msg, enc=None):
        return msg.pack(enc or self.enc)

    def valid_frame(self):
        return self.frame(self.bases()[0])

    def datagram(self) -> bytes:
        rng = self.rng
        if self.exhaustive:
            b, k, value = self.exhaustive.pop()
            msg = self.bases()[b]
            self.kinds["every_field"] = self.kinds.get("every_field", 0) + 1
            return self.frame(with_value(msg, float_slots(msg)[k], value))
        kind = [
            "nonfinite",
            "absurd",
            "foreign",
            "badcrc",
            "truncated",
            "random",
            "unknown",
            "random_msg",
            "concat",
            "mavlink1",
        ][int(rng.integers(10))]
        self.kinds[kind] = self.kinds.get(kind, 0) + 1
        if kind == "nonfinite":
            return self.frame(self.nonfinite())
        if kind == "absurd":
            return self.frame(self.absurd())
        if kind == "foreign":
            m = self.foreign()
            if isinstance(m, tuple):
                return self.frame(m[1], self.echo)
            return self.frame(m, self.other if rng.random() < 0.5 else self.enc)
        if kind == "badcrc":
            b = bytearray(self.frame(self.nonfinite() if rng.random() < 0.3 else self.absurd()))
            i = int(rng.integers(1, len(b)))
            b[i] ^= int(rng.integers(1, 256))
            return bytes(b)
        if kind == "truncated":
            b = self.valid_frame() if rng.random() < 0.5 else self.frame(self.absurd())
            return b[: int(rng.integers(1, len(b)))]
        if kind == "random":
            n = int(rng.integers(0, 300))
            b = bytearray(rng.integers(0, 256, n, dtype=np.uint8).tobytes())
            if n and rng.random() < 0.5:
                b[0] = int(rng.choice([0xFD, 0xFE]))
            return bytes(b)
        if kind == "unknown":
            msgid = int(rng.choice([9999, 42424, 60000, 0xFFFFFF, 300, 12900]))
            payload = rng.integers(0, 256, int(rng.integers(1, 60)), dtype=np.uint8).tobytes()
            hdr = struct.pack(
                "<BBBBBBBHB",
                0xFD,
                len(payload),
                0,
                0,
                int(rng.integers(256)),
                245,
                190,
                msgid & 0xFFFF,
                msgid >> 16,
            )
            return hdr + payload + rng.integers(0, 256, 2, dtype=np.uint8).tobytes()
        if kind == "random_msg":
            cls = self.classes[int(rng.integers(len(self.classes)))]
            try:
                return self.frame(random_message(rng, cls))
            except (struct.error, ValueError, OverflowError, TypeError):  # cannot pack: skip
                return bytes(rng.integers(0, 256, 20, dtype=np.uint8).tobytes())
        if kind == "concat":
            parts = [
                self.valid_frame(),
                self.frame(self.nonfinite()),
                bytes(rng.integers(0, 256, int(rng.integers(1, 40)), dtype=np.uint8).tobytes()),
                self.frame(self.absurd()),
            ]
            rng.shuffle(parts)
            return b"".join(parts)
        # MAVLink 1 framing of a hostile message (PX4 accepts v1 too)
        enc1 = M.MAVLink(None, srcSystem=245, srcComponent=190)
        enc1.WIRE_PROTOCOL_VERSION = "1.0"
        try:
            return self.nonfinite().pack(enc1, force_mavlink1=True)
        except struct.error:  # message id > 255: no MAVLink 1 framing
            return self.frame(self.absurd())


@pytest.mark.parametrize("vision", ["internal", "external"])
def test_fuzz_10000_datagrams_while_hovering(vision):
    r = Rig(vision=vision, params={"MIS_TAKEOFF_ALT": 1.5})
    if vision == "external":
        vision_stream(r)
    hover = (0.6, -0.9, -1.5)
    hover_offboard(r, hover)
    v = r.v()
    params_before = {n: v.params[n] for n in v.params.names}
    fz = Fuzzer(r, hover)
    sent = [0]
    worst = [0.0, 0.0]  # hover error (true position), estimate error

    def fuzz(rr):
        for _ in range(3):
            rr.w.deliver(0, "api", fz.datagram(), ("127.0.0.1", 40000))
            sent[0] += 1
        x = v.est_state
        assert all(math.isfinite(c) for c in x), f"estimate became non-finite: {x}"
        worst[0] = max(worst[0], math.dist(v.quad.pos, hover))
        worst[1] = max(worst[1], math.dist(v.quad.pos, x[0:3]))

    r.hooks.append(fuzz)
    r.take()
    r.run(3.5)
    assert sent[0] >= 10_000
    r.hooks.remove(fuzz)
    r.run(0.5)
    ap = r.w.autopilots[0]
    st = ap.stats()
    assert worst[0] < 0.05, f"hover disturbed by {worst[0]:.3f} m"
    assert worst[1] < 0.03, f"estimate corrupted by {worst[1]:.3f} m"
    assert fz.exhaustive == [] and fz.kinds["every_field"] > 500
    assert st["handler_errors"] == 0, st["last_error"]
    assert v.nav == "OFFBOARD" and v.armed and not v.crashed and not v.failsafe
    assert v.status().pos_valid
    assert st["bad_frames"] > 1000 and st["unknown_ids"] > 100 and st["refusals"] > 500
    assert st["ignored"] > 100
    assert {n: v.params[n] for n in v.params.names} == params_before
    # Refusals were said (rate-limited), and the link still works normally.
    assert any("non-finite" in t for t in r.texts())
    assert any("1 km" in t for t in r.texts())
    assert r.cmd(512, 148) == ACCEPTED
    r.run(1.1)
    msgs = r.take()
    streams = {m.get_type() for m in msgs}
    assert {"HEARTBEAT", "LOCAL_POSITION_NED", "GLOBAL_POSITION_INT", "ATTITUDE"} <= streams
    # SET_MESSAGE_INTERVAL(GLOBAL_POSITION_INT, 20000 us) won; NaN/inf intervals did not
    assert 40 <= sum(m.get_type() == "GLOBAL_POSITION_INT" for m in msgs) <= 60
    assert r.cmd(511, 33, INF) == M.MAV_RESULT_DENIED
    assert ap.rate("api", 33) == pytest.approx(50.0)
    assert all(fz.kinds.get(k, 0) > 500 for k in ("nonfinite", "badcrc", "random", "foreign"))
