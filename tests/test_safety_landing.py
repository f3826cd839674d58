"""Failsafe landings keep clear of vehicles on the floor, and a landing ends (issue 14).

* A vehicle's own failsafe landing (offboard loss: Hold for COM_FAIL_ACT_T, then
  COM_OBL_RC_ACT = 4, Land, where it is) must not come down on a vehicle already on the
  floor. The co-simulation flies it on a harsh link: a 2 s outage of the follower's
  uplink lands the follower (0.26 m from the leader's last waypoint), then a 2 s outage
  of the leader's uplink while it hovers there. On main the leader landed on the
  follower (contact at 18.95 s, 0.25 m apart horizontally, minimum separation 0.49 m).
  Now its station, its link back, takes the vehicle back into OFFBOARD and lands it at
  a clear spot (PX4 lets a mode switch take over from a failsafe's Hold or Land, if
  OFFBOARD can run: it needs the setpoints and the vehicle's position).
* Without its uplink for 7 s the vehicle has no position left (EKF2_NOAID_TOUT 5 s,
  COM_POS_FS_DELAY 1 s): Descend, which nobody can steer, and no link to steer it
  with. The station tries for 5 s, says it could not, and sends nothing over the
  vehicle's own descent: the known limit (docs/safety.md), measured here.
* A station in ``landing`` whose vehicle died (no HEARTBEAT) ends ``aborted`` (the CLI's
  exit code 1) after ``landing_timeout``, with one event line, whatever MOCAP shows,
  unless MOCAP shows the body on the floor and still (then ``done``, as before).
"""

from __future__ import annotations

import math

import pytest
from pymavlink.dialects.v20 import common as mavlink2

from mavform.core.flightlog import read_log
from mavform.core.frames import MocapFrame, RigidBody
from mavform.sim.demo import DemoOptions, run_demo
from mavform.station.groundstation import GroundStation, StationConfig
from mavform.station.plans import Plan, Waypoint

# The leader: out 1 m, hold 3 s, back to its start (right above the follower, landed
# there meanwhile), hold 6 s; the follower flies 1 m behind it.
OVER = Plan(waypoints=(Waypoint((0.0, 0.0, -1.0)), Waypoint((1.0, 0.0, -1.0), hold=3.0),
                       Waypoint((0.0, 0.0, -1.0), hold=6.0)),
            name="over", speed=0.5, hold=1.0,
            description="the leader back over the spot where the follower landed")
#: A harsh link: the follower's uplink out for 2 s (offboard loss: it lands where it
#: is), then the leader's while it hovers above the follower.
HARSH = ("link_cut:vehicle=2,dir=up,at=9.5,for=2", "link_cut:vehicle=1,dir=up,at=16,for=2")


def fly(inject, out) -> tuple[dict, dict]:
    """The flight's summary, and the leader's landing near the follower on the floor:
    ``landing_clearance_m``, their least horizontal distance while the leader descends
    (LAND or DESCEND) in the air; ``failsafe_clearance_m`` that distance when the
    leader's vehicle left OFFBOARD by itself after the follower landed (its failsafe),
    and ``drift_m`` how far the leader then moved horizontally until touchdown."""
    fig = {"landing_clearance_m": math.inf, "failsafe_clearance_m": None, "drift_m": None}

    def observe(sim):
        w = sim.world
        start = []

        def hook(t):
            if w.ticks % 10:
                return
            lead, fol = w.vehicles
            a, b = lead.quad.pos, fol.quad.pos
            h = math.hypot(a[0] - b[0], a[1] - b[1])
            if not fol.quad.on_ground or lead.quad.on_ground:
                if start and fig["drift_m"] is None and lead.quad.on_ground:
                    fig["drift_m"] = math.hypot(a[0] - start[0][0], a[1] - start[0][1])
                return
            if lead.nav in ("LAND", "DESCEND"):
                fig["landing_clearance_m"] = min(fig["landing_clearance_m"], h)
            if not start and lead.nav != "OFFBOARD":
                start.append((float(a[0]), float(a[1])))
                fig["failsafe_clearance_m"] = h
        return hook

    s = run_demo(DemoOptions(plan=OVER, out=str(out), plots=False, seed=1, inject=list(inject),
                             duration=30.0), observe=observe)
    return s, fig


def station_events(s, station):
    return [e["text"] for e in s["failsafes"] if e["station"] == station]


def test_a_vehicle_failsafe_landing_keeps_clear_of_a_vehicle_on_the_floor(tmp_path):
    s, fig = fly(HARSH, tmp_path / "harsh")
    assert s["station_errors"] == {}
    assert s["crashes"] == [], s["crashes"]
    assert s["min_separation_m"] >= 0.5, s["min_separation_m"]
    assert fig["landing_clearance_m"] >= 0.5, fig
    lead = station_events(s, "leader")
    assert any("no offboard signal" in x for x in lead), lead        # the vehicle's own
    assert any("taking it back into OFFBOARD" in x for x in lead), lead
    assert any("back in OFFBOARD" in x for x in lead), lead
    assert s["all_landed"] and set(s["stations"].values()) == {"done"}, s["stations"]


def test_a_blind_descent_is_the_vehicles_own(tmp_path):
    """The leader's uplink out for 7 s over the landed follower: its vehicle holds on
    dead reckoning, its position runs out, it descends blind (Descend). Its station
    tries to take it back, cannot reach it, says so once, and sends no LAND over the
    descent. Measured, not fixed: it comes down on the follower (docs/safety.md)."""
    s, fig = fly((HARSH[0], "link_cut:vehicle=1,dir=up,at=16,for=7"), tmp_path / "blind")
    lead = station_events(s, "leader")
    assert any("switching to Descend" in x for x in lead), lead
    assert any("taking it back into OFFBOARD" in x for x in lead), lead
    _, logs = read_log(tmp_path / "blind")
    ev = next(v for v in logs if v.name == "leader").events
    assert len([e for e in ev if "could not take the vehicle back" in e[2]]) == 1, ev
    assert set(s["stations"].values()) <= {"done", "aborted"}, s["stations"]
    assert fig["failsafe_clearance_m"] < 0.5                 # it held above the follower


# ------------------------------------------------------------ a landing, its vehicle dead
class _Sink:
    def write(self, data):
        pass


def landing_station(timeout: float = 5.0) -> tuple[GroundStation, mavlink2.MAVLink]:
    """A leader's station landing its vehicle (armed, AUTO.LAND), and the vehicle's side."""
    cfg = StationConfig(plan=OVER, landing_timeout=timeout)
    gs = GroundStation(cfg, mavlink2.MAVLink(_Sink(), srcSystem=255, srcComponent=190))
    veh = mavlink2.MAVLink(_Sink(), srcSystem=cfg.sysid, srcComponent=1)
    gs.armed, gs.mode, gs.hb_t, gs.rx_t = True, "LAND", 0.0, 0.0
    gs.phase, gs.phase_t = "landing", 0.0
    return gs, veh


def _from(veh, msg):
    msg.pack(veh)
    return msg


def _fly_dead(gs, veh, until: float, other_messages: bool, mocap_z=None) -> float | None:
    """Step ``gs`` at 50 Hz to ``until`` with no HEARTBEAT from its vehicle (its other
    messages going on when ``other_messages``; MOCAP with the body at height ``mocap_z``
    swaying 3 cm every 0.5 s, never still, or none). The time it ended, or None."""
    for k in range(1, int(until / 0.02) + 1):
        t = k * 0.02
        if other_messages:
            gs.on_mavlink(t, _from(veh, veh.sys_status_encode(0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0)))
        if mocap_z is not None:
            x = 0.03 * (int(t / 0.5) % 2)
            gs.on_frame(t, MocapFrame(k, t - 0.01, {1: RigidBody(1, (x, 0.0, mocap_z),
                                                              (1.0, 0.0, 0.0, 0.0), True)}))
        gs.step(t)
        if gs.phase in ("done", "aborted"):
            return t
    return None


@pytest.mark.parametrize("other_messages, mocap_z", [
    (True, None),       # HEARTBEAT gone, the rest of its telemetry still coming
    (False, 0.0),       # all silent; MOCAP sees the body on the floor, never still
    (False, None),      # all silent, gone from MOCAP too
])
def test_a_landing_with_a_dead_vehicle_ends_aborted_with_one_line(other_messages, mocap_z):
    gs, veh = landing_station(timeout=5.0)
    gs.on_mavlink(0.0, _from(veh, veh.heartbeat_encode(2, 12, 128 | 1, 0, 4, 3)))
    ended = _fly_dead(gs, veh, 20.0, other_messages, mocap_z)
    assert gs.phase == "aborted", gs.events
    # After landing_timeout of HEARTBEAT silence (0.0 s: its last) and within a cycle.
    assert 5.0 < ended <= 5.0 + 0.05, ended
    lines = [e for e in gs.events if "aborted" in e[2] or "HEARTBEAT" in e[2]]
    assert len(lines) == 1, gs.events
    assert "HEARTBEAT" in lines[0][2] and "aborted" in lines[0][2]
    # Once ended, it stays ended and says nothing more.
    n = len(gs.events)
    for k in range(50):
        gs.step(ended + 0.02 * (k + 1))
    assert gs.phase == "aborted" and len(gs.events) == n


def test_a_silent_vehicle_on_the_floor_and_still_is_done():
    """Telemetry lost, MOCAP shows the body on the floor and still for 3 s: landed
    (the vehicle's link died, not the vehicle), as before."""
    gs, veh = landing_station(timeout=5.0)
    gs.on_mavlink(0.0, _from(veh, veh.heartbeat_encode(2, 12, 128 | 1, 0, 4, 3)))
    for k in range(1, 400):
        t = k * 0.02
        gs.on_frame(t, MocapFrame(k, t - 0.01, {1: RigidBody(1, (0.0, 0.0, 0.0),
                                                          (1.0, 0.0, 0.0, 0.0), True)}))
        gs.step(t)
        if gs.phase == "done":
            break
    assert gs.phase == "done" and t < 5.0, (t, gs.events)


# -------------------------------------------- taken back from its failsafe, to a clear spot
class _Capture:
    """What a station sends, parsed back."""

    def __init__(self):
        self.parser = mavlink2.MAVLink(None)
        self.msgs = []

    def write(self, data):
        self.msgs.extend(self.parser.parse_buffer(bytes(data)) or [])


def _frame(k, t, own, other):
    return MocapFrame(k, t - 0.01, {1: RigidBody(1, own, (1.0, 0.0, 0.0, 0.0), True),
                                    2: RigidBody(2, other, (1.0, 0.0, 0.0, 0.0), True)})


@pytest.mark.parametrize("answer, text, fs_mode", [
    (0, "Failsafe activated: no offboard signal, entering Hold for 5 seconds", (4, 3)),
    (1, "Failsafe activated: no valid local position estimate, switching to Descend", (4, 6)),
])
def test_a_vehicle_in_its_own_failsafe_above_another_is_taken_back_to_a_clear_spot(
        answer, text, fs_mode):
    """A leader hovering near a vehicle on the floor (closer than the 0.85 m a landing
    wants); its vehicle says a failsafe acted. The station streams
    a hold at the MOCAP position and asks for OFFBOARD. Accepted (Hold, position
    valid): it flies to the clear spot and lands there. Refused (Descend, no
    position): it leaves the vehicle's own descent be (no LAND over it)."""
    out = _Capture()
    gs = GroundStation(StationConfig(plan=OVER), mavlink2.MAVLink(out, 255, 190))
    veh = mavlink2.MAVLink(_Sink(), srcSystem=1, srcComponent=1)
    own, other = (0.2, 0.0, -1.0), (0.0, 0.0, 0.0)
    gs.phase, gs.armed, gs.mode, gs._hold_until = "hold", True, "OFFBOARD", math.inf
    gs.shaper.reset(own, yaw=0.0)
    asked = px4 = None
    for k in range(1, 600):
        t = k * 0.02
        # OFFBOARD; from its failsafe on the failsafe's mode; then what it answered.
        mode = (6, 0) if k < 100 else fs_mode if px4 is None else px4
        if k % 25 == 1 or k == 101:
            gs.on_mavlink(t, _from(veh, veh.heartbeat_encode(2, 12, 128 | 1, (mode[1] << 24)
                                                             | (mode[0] << 16), 4, 3)))
        gs.on_mavlink(t, _from(veh, veh.sys_status_encode(0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0)))
        if k == 100:
            gs.on_mavlink(t, _from(veh, veh.statustext_encode(2, text.encode())))
        asks = [m for m in out.msgs if m.get_type() == "COMMAND_LONG" and m.command == 176]
        if asks and asked is None:
            asked = t
            gs.on_mavlink(t + 0.01, _from(veh, veh.command_ack_encode(176, answer)))
            px4 = (6, 0) if answer == 0 else fs_mode
        sp = [m for m in out.msgs if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED"]
        if mode == (6, 0) and sp:                  # in OFFBOARD it flies the setpoints
            d = (sp[-1].x - own[0], sp[-1].y - own[1])
            n = math.hypot(*d)
            step = min(n, 0.02)                     # at up to 1 m/s
            if n > 1e-9:
                own = (own[0] + d[0] * step / n, own[1] + d[1] * step / n, own[2])
        wobble = (own[0] + 1e-4 * (k % 3), own[1], own[2])     # MOCAP noise: not frozen
        gs.on_frame(t, _frame(k, t, wobble, other))
        gs.step(t)
        if any(m.get_type() == "COMMAND_LONG" and m.command == 21 for m in out.msgs):
            break
    texts = [x for _, _, x in gs.events]
    assert any("taking it back into OFFBOARD" in x for x in texts), texts
    assert asked is not None and asked < 2.0 + 0.2         # asked within 0.2 s of the text
    lands = [m for m in out.msgs if m.get_type() == "COMMAND_LONG" and m.command == 21]
    if answer == 0:
        assert any("back in OFFBOARD" in x for x in texts), texts
        assert lands and math.hypot(own[0] - other[0], own[1] - other[1]) >= 0.85 - 0.08, own
    else:
        assert any("could not take the vehicle back" in x for x in texts), texts
        assert not lands                 # its own Descend goes on: no LAND over it
        assert gs.phase == "landing"
