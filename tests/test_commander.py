"""The simulated commander follows PX4 v1.15's rules (docs/px4-compat.md).

Each test flies :class:`sitl.world.World` through its MAVLink face (pymavlink
frames in, telemetry out) and states one PX4 rule: the boot mode, arming checked
against the current mode, mode changes while disarmed and armed, the offboard-loss
failsafe with its Hold delay, Return's climb, parameter types and defaults.
"""

from __future__ import annotations

import math
import struct

import pytest
from pymavlink.dialects.v20 import common as M
from test_world import LOITER, OFFBOARD, PREARM, Rig, vision_stream

from sitl.commander.modes import NAV
from sitl.params import DEFINITIONS, EXTERNAL_VISION_PARAMS, ParamStore

NAN = math.nan
HOLD_MODE = (1, 4, 3)           # DO_SET_MODE p1..p3: custom, AUTO, LOITER
OFFBOARD_MODE = (1, 6, 0)
RTL_MODE = (1, 4, 5)
POSCTL_MODE = (1, 3, 0)
ORIGIN = M.MAVLink_set_gps_global_origin_message(1, 473977420, 85455940, 488000, 0)


def mocap_rig(**params) -> Rig:
    """One MOCAP-only vehicle with vision flowing and, unless told otherwise, the origin."""
    origin = params.pop("origin", True)
    r = Rig(vision="external", params=params)
    r.vision = vision_stream(r)
    r.run(0.6)
    if origin:
        r.send(ORIGIN)
        r.run(0.1)
    return r


def stream(r, target=None):
    """A 50 Hz position setpoint stream (``target[0]`` None: the vehicle's own position)."""
    box = [target]

    def hook(rr):
        if rr.w.ticks % 20 == 0 and box[0] is not False:
            x, y, z = box[0] if box[0] is not None else rr.v().est_state[0:3]
            rr.send(M.MAVLink_set_position_target_local_ned_message(
                0, 1, 1, M.MAV_FRAME_LOCAL_NED, 2552, x, y, z, 0, 0, 0, 0, 0, 0, 0, 0))

    r.hooks.append(hook)
    return box


def offboard_takeoff(r, z=-1.0):
    """The PX4 way on a MOCAP-only vehicle: stream, OFFBOARD, arm, climb in OFFBOARD."""
    x, y, _ = r.v().est_state[0:3]
    box = stream(r, (x, y, 0.0))
    r.run(0.3)
    assert r.cmd(176, *OFFBOARD_MODE) == 0
    assert r.cmd(400, 1) == 0
    box[0] = (x, y, z)
    assert r.run(8, until=lambda r: abs(r.v().quad.pos[2] - z) < 0.05)
    r.run(1.0)
    return box


def test_boots_in_hold():
    r = Rig()
    r.run(1.1)
    hb = r.take(typ="HEARTBEAT")[-1]
    assert hb.custom_mode == LOITER and not hb.base_mode & 128


@pytest.mark.parametrize("mode, armable, why", [
    (HOLD_MODE, False, "No valid global position estimate"),
    (POSCTL_MODE, False, "No manual control input"),
    (RTL_MODE, False, "Mode not suitable for arming"),
    (OFFBOARD_MODE, False, "No offboard signal"),
])
def test_arming_is_checked_against_the_current_mode(mode, armable, why):
    """Disarmed, every mode change is accepted (UserModeIntention::change); arming
    then checks the mode it is in (canArm), and SYS_STATUS's prearm bit says so."""
    r = mocap_rig(origin=False)
    assert r.cmd(176, *mode) == M.MAV_RESULT_ACCEPTED
    r.run(1.2)
    assert bool(r.take(typ="SYS_STATUS")[-1].onboard_control_sensors_health & PREARM) == armable
    assert r.cmd(400, 1) == M.MAV_RESULT_TEMPORARILY_REJECTED
    assert why in r.texts() and "Arming denied: Resolve system health failures first" in r.texts()
    assert not r.v().armed


def test_forced_arm_from_outside_is_still_checked():
    r = mocap_rig(origin=False)
    assert r.cmd(400, 1, 21196) == M.MAV_RESULT_TEMPORARILY_REJECTED
    assert not r.v().armed


def test_offboard_arming_sequence_without_origin():
    """Setpoints first, OFFBOARD, then arm: the offboard signal is all OFFBOARD needs,
    so a MOCAP-only vehicle flies without an origin (but Hold stays unavailable)."""
    r = mocap_rig(origin=False)
    offboard_takeoff(r)
    assert r.v().nav == "OFFBOARD" and r.v().armed
    # Armed, a mode that cannot run is refused: Hold needs the global position.
    assert r.cmd(176, *HOLD_MODE) == M.MAV_RESULT_TEMPORARILY_REJECTED
    assert "Switching to Hold is currently not available" in r.texts()
    assert r.v().nav == "OFFBOARD"


def test_offboard_loss_holds_com_fail_act_t_then_lands():
    """COM_OBL_RC_ACT 4 (the MOCAP airframe's Land): Hold for COM_FAIL_ACT_T (5 s), then Land."""
    r = mocap_rig()
    box = offboard_takeoff(r)
    assert r.v().params["COM_OBL_RC_ACT"] == 4
    box[0] = False                    # the ground station stops streaming
    t0 = r.t
    assert r.run(2.0, until=lambda r: r.v().nav == "LOITER")
    assert r.t - t0 == pytest.approx(r.v().params["COM_OF_LOSS_T"], abs=0.05)
    assert any("entering Hold for 5 seconds" in t for t in r.texts())
    assert r.run(6.0, until=lambda r: r.v().nav == "LAND")
    assert r.t - t0 == pytest.approx(1.0 + 5.0, abs=0.05)
    assert r.run(10, until=lambda r: not r.v().armed)
    assert r.w.crashes == []


def test_offboard_loss_default_action_is_position_mode():
    """PX4's default COM_OBL_RC_ACT 0 (Position), after the Hold delay."""
    r = mocap_rig(COM_OBL_RC_ACT=0)
    box = offboard_takeoff(r)
    box[0] = False
    assert r.run(8.0, until=lambda r: r.v().nav == "POSCTL")
    hold = r.v().quad.pos
    r.run(2.0)
    assert math.dist(r.v().quad.pos, hold) < 0.05


def test_return_climbs_to_rtl_return_alt_first():
    r = mocap_rig(RTL_RETURN_ALT=2.0, RTL_DESCEND_ALT=2.0)
    offboard_takeoff(r, z=-1.0)
    box = r.hooks[-1]
    x0, y0, _ = r.v().home
    r.hooks.remove(box)
    assert r.cmd(176, *RTL_MODE) == 0
    zmin = [0.0]

    def track(rr):
        zmin[0] = min(zmin[0], rr.v().quad.pos[2])

    r.hooks.append(track)
    assert r.run(15, until=lambda r: r.v().nav == "LAND")
    assert zmin[0] == pytest.approx(-2.0, abs=0.1)
    assert math.hypot(r.v().quad.pos[0] - x0, r.v().quad.pos[1] - y0) < 0.15


def test_param_defaults_and_types_over_mavlink():
    """Every parameter read over MAVLink has PX4 v1.15's type and default (MAV_TYPE is the
    quadrotor airframe's 2); INT32 travels bytewise."""
    px4 = {   # name: (type, default), from PX4's parameter files (docs/px4-compat.md)
        "MPC_XY_VEL_MAX": ("REAL32", 12.0), "MPC_Z_VEL_MAX_UP": ("REAL32", 3.0),
        "MPC_Z_VEL_MAX_DN": ("REAL32", 1.5), "MPC_TILTMAX_AIR": ("REAL32", 45.0),
        "MPC_ACC_HOR": ("REAL32", 3.0), "MPC_ACC_UP_MAX": ("REAL32", 4.0),
        "MPC_LAND_SPEED": ("REAL32", 0.7), "MPC_TKO_SPEED": ("REAL32", 1.5),
        "MPC_YAWRAUTO_MAX": ("REAL32", 45.0), "COM_LOW_BAT_ACT": ("INT32", 0),
        "NAV_DLL_ACT": ("INT32", 0), "NAV_RCL_ACT": ("INT32", 2), "COM_RC_OVERRIDE": ("INT32", 1),
        "COM_RCL_EXCEPT": ("INT32", 0), "COM_RC_IN_MODE": ("INT32", 3),
        "EKF2_NOAID_TOUT": ("INT32", 5000000), "BAT1_CAPACITY": ("REAL32", -1.0),
        "EKF2_EV_DELAY": ("REAL32", 0.0), "EKF2_HGT_REF": ("INT32", 1),
        "EKF2_EV_CTRL": ("INT32", 15), "COM_POS_FS_DELAY": ("INT32", 1),
        "COM_FAIL_ACT_T": ("REAL32", 5.0), "COM_OBL_RC_ACT": ("INT32", 0),
        "COM_OF_LOSS_T": ("REAL32", 1.0), "MIS_TAKEOFF_ALT": ("REAL32", 2.5),
        "RTL_RETURN_ALT": ("REAL32", 60.0), "GF_ACTION": ("INT32", 2), "MAV_TYPE": ("INT32", 2),
    }
    r = Rig()
    r.send(M.MAVLink_param_request_list_message(1, 1))
    r.run(0.5)
    got = {}
    for m in r.take(typ="PARAM_VALUE"):
        if m.param_id == "_HASH_CHECK":
            continue
        if m.param_type == M.MAV_PARAM_TYPE_INT32:
            got[m.param_id] = ("INT32", struct.unpack("<i", struct.pack("<f", m.param_value))[0])
        else:
            assert m.param_type == M.MAV_PARAM_TYPE_REAL32, m.param_id
            got[m.param_id] = ("REAL32", m.param_value)
    assert len(got) == len(DEFINITIONS)
    for name, (typ, default) in px4.items():
        assert got[name][0] == typ, name
        assert got[name][1] == pytest.approx(default), name
    for gone in ("EKF2_EV_TOUT", "COM_FAIL_HOLD_T", "BAT_CAPACITY"):
        assert gone not in got


def test_external_vision_airframe_values():
    r = Rig(vision="external")
    for name, value in EXTERNAL_VISION_PARAMS.items():
        assert r.v().params[name] == value
    assert Rig().v().params["EKF2_HGT_REF"] == 1      # PX4 SITL's GPS: the default


def test_param_store_keeps_what_was_set_and_uses_it_clamped():
    ps = ParamStore()
    assert ps.set("MPC_TILTMAX_AIR", 95.0) == 89.0
    assert ps.raw("MPC_TILTMAX_AIR") == 95.0 and ps["MPC_TILTMAX_AIR"] == 89.0


def test_mode_table_matches_px4_requirements():
    """mode_requirements.cpp, multicopter: Hold and Return need a global position,
    Takeoff a local one, Offboard the signal; Return, Land, Descend, Termination
    prevent arming."""
    assert NAV["LOITER"].global_position and NAV["RTL"].global_position and NAV["RTL"].home
    assert NAV["TAKEOFF"].position and not NAV["TAKEOFF"].global_position
    assert NAV["OFFBOARD"].offboard and not NAV["OFFBOARD"].position
    assert [n for n, s in NAV.items() if s.prevent_arming] == ["LAND", "RTL", "DESCEND",
                                                              "TERMINATION"]
    assert (NAV["DESCEND"].main, NAV["DESCEND"].sub) == (NAV["LAND"].main, NAV["LAND"].sub)
    assert OFFBOARD == NAV["OFFBOARD"].main << 16


def test_mission_protocol_and_mission_start_over_pymavlink():
    """Upload (MISSION_COUNT, the vehicle asks item by item with MISSION_REQUEST_INT,
    a wrong seq is asked again, MISSION_ACK ACCEPTED), MISSION_START (DENIED without a
    mission), the flight with MISSION_ITEM_REACHED per item, and the download."""
    r = Rig()                                   # PX4 SITL's GPS: a global position
    r.run(0.6)
    assert r.cmd(300, 0, 0) == M.MAV_RESULT_DENIED
    assert "Mission start denied! No valid mission" in r.texts()
    lat0, lon0 = 47.397742, 8.545594
    pts = [(1.5, -1.0), (1.5, 0.5)]             # local north, east of the origin
    k = 1.0 / 111195.0
    r.send(M.MAVLink_mission_count_message(1, 1, len(pts), 0))
    r.run(0.02)
    (req,) = r.take(typ="MISSION_REQUEST_INT")
    assert req.seq == 0
    for seq in (1, 0, 1):                       # seq 1 first: not the one asked for
        n, e = pts[seq]
        r.send(M.MAVLink_mission_item_int_message(
            1, 1, seq, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, 16, 0, 1, 0.5, 0.1, 0, NAN,
            round((lat0 + n * k) * 1e7),
            round((lon0 + e * k / math.cos(math.radians(lat0))) * 1e7), 1.2, 0))
        r.run(0.02)
        msgs = r.take()
        if seq == 1 and not any(m.get_type() == "MISSION_ACK" for m in msgs):
            assert [m.seq for m in msgs if m.get_type() == "MISSION_REQUEST_INT"] == [0]
    (ack,) = [m for m in msgs if m.get_type() == "MISSION_ACK"]
    assert ack.type == M.MAV_MISSION_ACCEPTED
    assert r.cmd(400, 1) == 0
    assert r.cmd(300, 0, 0) == 0
    assert r.v().nav == "MISSION"
    assert r.run(20, until=lambda r: r.v().mission_progress[1] == 1)
    reached = [m.seq for m in r.take(typ="MISSION_ITEM_REACHED")]
    assert reached == [0, 1]
    assert math.dist(r.v().quad.pos, (1.5, 0.5, -1.2)) < 0.15
    # Download: the same two items.
    r.send(M.MAVLink_mission_request_list_message(1, 1, 0))
    r.run(0.02)
    (cnt,) = r.take(typ="MISSION_COUNT")
    assert cnt.count == 2
    r.send(M.MAVLink_mission_request_int_message(1, 1, 1, 0))
    r.run(0.02)
    (it,) = r.take(typ="MISSION_ITEM_INT")
    assert it.seq == 1 and it.command == 16 and it.z == pytest.approx(1.2)


def test_offboard_setpoint_step_is_flown_at_px4s_limits_not_smoothed():
    """PX4 flies an offboard position step at its MPC_* limits (defaults: 12 m/s,
    3 m/s^2, 45 deg): a 3 m step is a hard step, far faster than the 0.5-1 m/s a
    station's own shaping would fly; with MPC_XY_VEL_MAX = 1 the reference stays at
    1 m/s (the vehicle overshoots it a little)."""
    peaks = []
    for vmax in (None, 1.0):
        r = mocap_rig(**({} if vmax is None else {"MPC_XY_VEL_MAX": vmax}))
        box = offboard_takeoff(r, z=-1.0)
        x0, y0, _ = r.v().quad.pos
        box[0] = (x0 + 3.0, y0, -1.0)
        peak = [0.0]

        def track(rr):
            peak[0] = max(peak[0], math.hypot(rr.v().quad.vel[0], rr.v().quad.vel[1]))

        r.hooks.append(track)
        assert r.run(8, until=lambda r: abs(r.v().quad.pos[0] - (x0 + 3.0)) < 0.05)
        peaks.append(peak[0])
    assert peaks[0] > 2.5 and peaks[1] < 1.3, peaks     # (measured 2.96 and 1.20 m/s)


def test_failsafe_table_names_real_parameters_and_actions():
    """Every row of the failsafe table names parameters the vehicle has and actions the
    commander can take (a navigation state, TERMINATE, DISARM, WARN, NONE)."""
    from sitl.commander.failsafes import FAILSAFES, VERBS
    from sitl.commander.modes import NAV
    from sitl.params import DEFINITIONS

    actions = set(NAV) | {"TERMINATE", "DISARM", "WARN", "NONE"}
    names = {d.name for d in DEFINITIONS}
    for fs in FAILSAFES:
        assert fs.param is None or fs.param in names, fs.param
        assert fs.delay is None or fs.delay in names, fs.delay
        assert {fs.default, *fs.actions.values()} <= actions, fs.name
        if fs.announce:
            assert {a for a in fs.actions.values() if a not in ("NONE", "WARN")} <= set(VERBS)
