"""sitl.world: the in-process simulation of N vehicles on one 1 kHz clock.

Every test drives the vehicles through their MAVLink face (pymavlink frames into
:meth:`World.deliver`, telemetry parsed from :attr:`World.outbox`) and checks the
*true* state kept by the world. Time is the world's simulated clock: all the
"after 2 s" statements below are about simulated seconds, never wall time.
"""

from __future__ import annotations

import math

import pytest
from pymavlink.dialects.v20 import common as M

from sitl.commander.vehicle import VehicleConfig
from sitl.world import HARD_IMPACT, World, WorldConfig, default_starts

NAN = math.nan
OFFBOARD = 6 << 16
LOITER = (4 << 16) | (3 << 24)
LAND = (4 << 16) | (6 << 24)
ON_GROUND, IN_AIR, LANDING = 1, 2, 4
SENSOR_VISION = 128  # MAV_SYS_STATUS_SENSOR_VISION_POSITION
PREARM = 268435456  # MAV_SYS_STATUS_PREARM_CHECK


class Rig:
    """A World with a pymavlink ground station on each vehicle's API link.

    ``hooks`` are called after every 1 ms step (``hook(rig)``): the ground-station
    loops of a test (setpoint streams, vision). Received messages are kept per
    vehicle with the simulated time they were taken out of the outbox.
    """

    def __init__(self, n=1, seed=0, vision="internal", params=None, starts=None):
        starts = starts or default_starts(n)
        vcs = [
            VehicleConfig(sysid=i + 1, start=starts[i], vision=vision, params=dict(params or {}))
            for i in range(n)
        ]
        self.w = World(WorldConfig(n=n, seed=seed, vision=vision, vehicles=vcs))
        self.enc = M.MAVLink(None, srcSystem=245, srcComponent=190)
        self.parsers = []
        for _ in range(n):
            p = M.MAVLink(None)
            p.robust_parsing = True
            self.parsers.append(p)
        self.inbox: list[list] = [[] for _ in range(n)]  # (t, msg), not yet taken
        self.log: list[list] = [[] for _ in range(n)]  # everything, (t, msg)
        self.hooks: list = []

    @property
    def t(self) -> float:
        return self.w.t

    def v(self, i=0):
        return self.w.vehicles[i]

    def send(self, msg, i=0):
        self.w.deliver(i, "api", msg.pack(self.enc), ("127.0.0.1", 14540 + i))

    def _collect(self):
        t = self.w.t
        for i, link, data in self.w.take_outbox():
            if link != "api":
                continue
            for m in self.parsers[i].parse_buffer(data) or []:
                self.inbox[i].append((t, m))
                self.log[i].append((t, m))

    def run(self, seconds: float, until=None) -> bool:
        """Step ``seconds``; with ``until(rig)``, stop early (True) once it holds."""
        n = round(seconds / self.w.dt)
        for k in range(n):
            self.w.step()
            for h in self.hooks:
                h(self)
            if k % 10 == 9:
                self._collect()
                if until is not None and until(self):
                    return True
        self._collect()
        return until is None or bool(until(self))

    def take(self, i=0, typ=None) -> list:
        out, self.inbox[i] = self.inbox[i], []
        return [m for _, m in out if typ is None or m.get_type() == typ]

    def texts(self, i=0) -> list[str]:
        """STATUSTEXT texts, MAVLink 2 chunks (the same non-zero id) joined."""
        out, chunks = [], {}
        for _, m in self.log[i]:
            if m.get_type() != "STATUSTEXT":
                continue
            if m.id == 0:
                out.append(m.text)
            elif m.id in chunks:
                out[chunks[m.id]] += m.text
            else:
                chunks[m.id] = len(out)
                out.append(m.text)
        return out

    def cmd(self, command, *p, i=0):
        p = list(p) + [0.0] * (7 - len(p))
        self.send(M.MAVLink_command_long_message(i + 1, 1, command, 0, *p), i)
        self.run(0.02)
        acks = [a for a in self.take(i, "COMMAND_ACK") if a.command == command]
        assert acks, f"no COMMAND_ACK for {command}"
        return acks[-1].result

    def arm_and_takeoff(self, i=0):
        """MAVSDK's way (arm in Hold, AUTO.TAKEOFF): a MOCAP-only vehicle first gets an
        origin, as a ground station gives it, since Hold needs a global position."""
        if self.v(i).origin is None:
            self.send(M.MAVLink_set_gps_global_origin_message(i + 1, 473977420, 85455940,
                                                              488000, 0), i)
            self.run(0.02)
        assert self.cmd(400, 1, i=i) == 0
        assert self.cmd(22, *[NAN] * 7, i=i) == 0
        alt = self.v(i).params["MIS_TAKEOFF_ALT"]
        assert self.run(10, until=lambda r: r.v(i).nav == "LOITER"), "takeoff did not complete"
        assert self.v(i).quad.pos[2] == pytest.approx(-alt, abs=0.15)

    def stream_position(self, i, target, every_ms=20, yaw=0.0):
        """A SET_POSITION_TARGET_LOCAL_NED stream (position + yaw) to ``target[0]``."""

        def hook(r):
            if r.w.ticks % every_ms == 0 and target[0] is not None:
                x, y, z = target[0]
                r.send(
                    M.MAVLink_set_position_target_local_ned_message(
                        0, i + 1, 1, M.MAV_FRAME_LOCAL_NED, 2552, x, y, z, 0, 0, 0, 0, 0, 0, yaw, 0
                    ),
                    i,
                )

        self.hooks.append(hook)
        return hook


def true_track(rig, seconds, every=10):
    out = []
    for _ in range(round(seconds * 1000 / every)):
        rig.run(every / 1000)
        out.extend(tuple(v.quad.state) for v in rig.w.vehicles)
    return out


# ----------------------------------------------------------------- determinism


def scripted_flight(seed: int):
    """Two vehicles: arm, take off, offboard to a new point, land; true states + MOCAP."""
    r = Rig(n=2, seed=seed, params={"MIS_TAKEOFF_ALT": 1.0})
    track = true_track(r, 0.3)
    for i in range(2):
        assert r.cmd(400, 1, i=i) == 0
        assert r.cmd(22, *[NAN] * 7, i=i) == 0
    track += true_track(r, 2.5)
    targets = []
    for i, v in enumerate(r.w.vehicles):
        x, y, _ = v.cfg.start
        targets.append([(x + 0.4, y + 0.2, -1.3)])
        r.stream_position(i, targets[i])
    track += true_track(r, 0.2)
    for i in range(2):
        assert r.cmd(176, 1, 6, 0, i=i) == 0
    track += true_track(r, 2.0)
    r.hooks.clear()
    for i in range(2):
        assert r.cmd(21, 0, 0, 0, NAN, i=i) == 0
    track += true_track(r, 1.0)
    frames = [
        (f.seq, f.t_capture, tuple((k, b.pos, b.quat) for k, b in sorted(f.bodies.items())))
        for f in r.w.take_frames()
    ]
    assert len(frames) > 200  # 50 Hz MOCAP over 6 s
    return track, frames, r.w.summary()


def test_same_seed_bit_identical_different_seed_differs():
    a, fa, sa = scripted_flight(7)
    b, fb, sb = scripted_flight(7)
    c, fc, _ = scripted_flight(8)
    assert len(a) == len(b) > 1000
    assert a == b, "same seed: true trajectories must be bit-identical"
    assert fa == fb and sa == sb
    assert a != c, "a different seed must change the noise, hence the trajectory"
    assert fa != fc
    # ... but only by noise: both flights did the same thing.
    assert max(abs(p - q) for sa_, sc in zip(a, c) for p, q in zip(sa_[:3], sc[:3])) < 0.3
    # The flight really happened (a scripted flight that does nothing proves nothing).
    assert min(s[2] for s in a) < -1.0


# -------------------------------------------------------------------- contacts


def test_vehicle_vehicle_contact_crashes_both():
    r = Rig(n=2, params={"MIS_TAKEOFF_ALT": 1.0})
    r.run(0.3)
    for i in range(2):
        r.arm_and_takeoff(i)
    r.run(0.5)
    # Flying 1.2 m apart is no contact.
    s = r.w.summary()
    assert s["crashes"] == [] and s["min_separation_m"] == pytest.approx(1.2, abs=0.05)
    meet = [(0.5, -0.4, -1.0)]
    for i in range(2):
        r.stream_position(i, meet)
    r.run(0.2)
    for i in range(2):
        assert r.cmd(176, 1, 6, 0, i=i) == 0
    assert r.run(6, until=lambda r: r.w.crashes), "the vehicles never touched"
    r.run(2.0)
    s = r.w.summary()
    assert {c["sysid"] for c in s["crashes"]} == {1, 2}
    assert all("contact between vehicles 1 and 2" in c["why"] for c in s["crashes"])
    assert [v["crashed"] for v in s["vehicles"]] == [True, True]
    for i in range(2):
        v = r.v(i)
        assert v.crashed and not v.armed
        texts = [
            m
            for _, m in r.log[i]
            if m.get_type() == "STATUSTEXT" and m.text.startswith("Crash: contact")
        ]
        assert texts and texts[0].severity == M.MAV_SEVERITY_EMERGENCY
        # The flight is over: it fell to the floor, motors off, and it refuses to re-arm.
        assert v.quad.pos[2] == pytest.approx(0.0, abs=0.05)
        assert v.mu == [0, 0, 0, 0]
        assert r.cmd(400, 1, i=i) == M.MAV_RESULT_TEMPORARILY_REJECTED
    assert s["min_separation_m"] < 2 * 0.2741


def test_hard_ground_impact_is_a_crash():
    r = Rig(params={"MIS_TAKEOFF_ALT": 3.0})
    r.run(0.3)
    r.arm_and_takeoff()
    assert r.cmd(400, 0, 21196) == 0  # kill: motors cut at 3 m
    assert r.run(3, until=lambda r: r.w.crashes)
    r.run(0.2)
    (crash,) = r.w.summary()["crashes"]
    assert crash["sysid"] == 1 and "hard ground impact" in crash["why"]
    speed = float(crash["why"].split(" at ")[1].split()[0])
    assert speed > HARD_IMPACT  # ~7.7 m/s from 3 m
    assert any(t.startswith("Crash: hard ground impact") for t in r.texts())
    assert r.v().crashed and r.w.summary()["vehicles"][0]["crashed"]


# ----------------------------------------------- landing, auto-disarm (COM_DISARM_*)


def landed_states(rig, i=0):
    return [m.landed_state for m in rig.take(i, "EXTENDED_SYS_STATE")]


def test_armed_on_ground_without_takeoff_disarms_after_com_disarm_prflt():
    r = Rig()
    r.run(0.5)
    assert r.cmd(400, 1) == 0
    t_arm = r.t
    r.run(9.5)
    assert r.v().armed, "disarmed before COM_DISARM_PRFLT (10 s)"
    assert set(landed_states(r)) == {ON_GROUND}
    assert r.run(1.0, until=lambda r: not r.v().armed)
    assert 9.9 <= r.t - t_arm <= 10.3
    assert "Auto-disarmed: no takeoff" in r.texts()
    r.run(1.1)
    hb = r.take(typ="HEARTBEAT")[-1]
    assert not hb.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED
    assert not r.v().crashed


def test_landing_detected_then_disarm_after_com_disarm_land():
    r = Rig(params={"MIS_TAKEOFF_ALT": 1.0})
    r.run(0.3)
    r.arm_and_takeoff()
    r.take()
    assert r.cmd(21, 0, 0, 0, NAN) == 0
    assert r.run(8, until=lambda r: r.v().landed), "no landing detected"
    t_land = r.t
    r.run(0.5)
    states = landed_states(r)
    assert LANDING in states and states[-1] == ON_GROUND
    assert "Landing detected" in r.texts()
    assert r.v().armed
    assert r.run(3, until=lambda r: not r.v().armed)
    assert 1.9 <= r.t - t_land <= 2.3
    assert "Auto-disarmed after landing" in r.texts()
    assert r.w.crashes == [] and r.v().quad.pos[2] == pytest.approx(0.0, abs=0.02)


# ------------------------------------------------------- vision timeout failsafe


def vision_stream(rig, i=0, every_ms=20):
    """A ground station sending the true pose as VISION_POSITION_ESTIMATE (usec = 0)."""
    on = [True]

    def hook(r):
        if on[0] and r.w.ticks % every_ms == 0:
            q = r.v(i).quad
            yaw, pitch, roll = q.euler
            r.send(M.MAVLink_vision_position_estimate_message(0, *q.pos, roll, pitch, yaw), i)

    rig.hooks.append(hook)
    return on


def test_mocap_only_vehicle_needs_an_origin_to_arm_in_hold():
    """PX4 boots in Hold, which needs a global position: on vision alone, arming is
    refused (prearm bit clear) until SET_GPS_GLOBAL_ORIGIN; then GPS_GLOBAL_ORIGIN
    comes back and Hold is armable."""
    r = Rig(vision="external")
    vision_stream(r)
    r.run(0.7)
    assert r.v().status().pos_valid and r.v().nav == "LOITER"
    ss = r.take(typ="SYS_STATUS")[-1]
    assert ss.onboard_control_sensors_health & SENSOR_VISION
    assert not ss.onboard_control_sensors_health & PREARM
    assert r.cmd(400, 1) == M.MAV_RESULT_TEMPORARILY_REJECTED
    assert "Arming denied: Resolve system health failures first" in r.texts()
    assert "No valid global position estimate" in r.texts()
    r.send(M.MAVLink_set_gps_global_origin_message(1, 473977420, 85455940, 488000, 0))
    r.run(1.2)
    msgs = r.take()
    (org, *_) = [m for m in msgs if m.get_type() == "GPS_GLOBAL_ORIGIN"]
    assert (org.latitude, org.longitude, org.altitude) == (473977420, 85455940, 488000)
    ss = [m for m in msgs if m.get_type() == "SYS_STATUS"]
    assert ss and ss[-1].onboard_control_sensors_health & PREARM
    assert r.cmd(400, 1) == M.MAV_RESULT_ACCEPTED


def test_vision_loss_dead_reckons_for_noaid_tout_then_descends_after_pos_fs_delay():
    """EKF2 stops fusing after 0.4 s without vision but keeps its local position valid
    for EKF2_NOAID_TOUT (5 s), dead-reckoning; the commander's failsafe then acts
    COM_POS_FS_DELAY (1 s) later: Hold cannot run -> RTL -> Land -> Descend."""
    r = Rig(vision="external", params={"MIS_TAKEOFF_ALT": 1.5})
    vision = vision_stream(r)
    r.run(0.7)
    r.send(M.MAVLink_set_gps_global_origin_message(1, 473977420, 85455940, 488000, 0))
    r.run(0.1)
    r.arm_and_takeoff()
    r.run(1.0)
    hold = list(r.v().quad.pos)
    r.take()
    vision[0] = False  # MOCAP gone
    t_off = r.t
    # Dead reckoning: still valid, still in Hold, LOCAL_POSITION_NED flows.
    assert not r.run(4.8, until=lambda r: not r.v().status().pos_valid)
    assert r.v().nav == "LOITER"
    msgs = r.take()
    assert [m for m in msgs if m.get_type() == "LOCAL_POSITION_NED"
            and m.time_boot_ms / 1000 > t_off + 4.5]
    drift = math.dist(r.v().quad.pos, hold)
    assert drift < 0.5, f"dead reckoning drifted {drift:.2f} m in 4.8 s"
    assert r.run(0.5, until=lambda r: not r.v().status().pos_valid)
    t_invalid = r.t
    assert t_invalid - t_off == pytest.approx(5.0, abs=0.05)
    assert "Local position estimate invalid" in r.texts()
    r.run(0.3)
    late = [m for m in r.take() if m.get_type() == "LOCAL_POSITION_NED"
            and m.time_boot_ms / 1000 > t_invalid + 0.05]
    assert late == [], "LOCAL_POSITION_NED must stop once the local position is invalid"
    # ... the failsafe acts COM_POS_FS_DELAY after that: Descend.
    assert r.v().nav == "LOITER"
    assert r.run(1.0, until=lambda r: r.v().nav == "DESCEND")
    assert r.t - t_invalid == pytest.approx(1.0, abs=0.05)
    assert any(t.startswith("Failsafe activated") and "Descend" in t for t in r.texts())
    hb = None
    for _ in range(3):
        r.run(0.5)
        hbs = r.take(typ="HEARTBEAT")
        hb = hbs[-1] if hbs else hb
    assert hb is not None and hb.custom_mode == LAND  # PX4 shows DESCEND as AUTO.LAND
    # ... then descend and land without a position, and disarm.
    assert r.run(10, until=lambda r: not r.v().armed), "did not land and disarm"
    assert r.w.crashes == []
    assert r.v().quad.pos[2] == pytest.approx(0.0, abs=0.02)
    assert "Landing detected" in r.texts()


# --------------------------------------------------------------------- battery


def test_battery_drains_in_flight():
    r = Rig(params={"MIS_TAKEOFF_ALT": 1.0})
    for v in r.w.vehicles:
        v.battery_capacity = 100.0      # a tiny pack: mAh
    r.run(0.3)
    first = r.take(typ="BATTERY_STATUS")[0]
    assert first.battery_remaining == 100
    r.arm_and_takeoff()
    r.run(6.0)
    bats = r.take(typ="BATTERY_STATUS")
    assert len(bats) >= 2
    last = bats[-1]
    assert last.battery_remaining < first.battery_remaining - 5
    assert last.current_consumed > first.current_consumed + 5
    assert last.current_battery > 500  # cA: several amps in flight
    assert last.voltages[0] < first.voltages[0]
    rem = [b.battery_remaining for b in bats]
    assert rem == sorted(rem, reverse=True)
    assert r.w.summary()["vehicles"][0]["battery"] < 0.95


@pytest.mark.parametrize("act, nav", [(0, None), (1, "RTL"), (2, "LAND"), (3, "RTL")])
def test_critical_battery_takes_com_low_bat_act(act, nav):
    """failsafe.cpp fromBatteryWarningActParam: 0 warns, 1 (deprecated) and 3 return,
    2 lands."""
    r = Rig(params={"MIS_TAKEOFF_ALT": 1.0, "COM_LOW_BAT_ACT": act, "COM_FAIL_ACT_T": 0.0})
    r.run(0.3)
    r.arm_and_takeoff()
    r.run(1.0)
    before = r.v().nav
    r.v().set_battery(0.05)
    r.run(1.5)
    assert r.v().nav == (nav or before), r.texts()
    assert any("attery" in t for t in r.texts())
