"""Failsafe landings keep clear of vehicles on the floor, and a landing ends (issue 14).

* A vehicle's own failsafe landing (offboard loss: Hold for COM_FAIL_ACT_T, then
  COM_OBL_RC_ACT = 4, Land, where it is) above a vehicle already on the floor: its
  station, its link back, takes it back into OFFBOARD (PX4 lets a mode switch take over
  from a failsafe's Hold or Land) and lands it at a clear spot. The co-simulation
  flies it on a harsh link: a 2 s outage of the follower's uplink lands the follower
  (0.26 m from the leader's last waypoint), then a 2 s outage of the leader's uplink
  while it hovers there. Without the takeover the leader landed on the follower
  (contact at 18.95 s, 0.25 m apart horizontally, minimum separation 0.48 m).
* A station in ``landing`` whose vehicle died (no HEARTBEAT) ends ``aborted`` (the CLI's
  exit code 1) after ``landing_timeout``, with one event line, whatever MOCAP shows,
  unless MOCAP shows the body on the floor and still (then ``done``, as before).
"""

from __future__ import annotations

import math

import pytest
from pymavlink.dialects.v20 import common as mavlink2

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
    """The flight's summary, and the leader's landing: the least horizontal distance to
    the follower on the floor while the leader descends (LAND or DESCEND) in the air."""
    fig = {"landing_clearance_m": math.inf}

    def observe(sim):
        w = sim.world

        def hook(t):
            if w.ticks % 10:
                return
            lead, fol = w.vehicles
            if fol.quad.on_ground and not lead.quad.on_ground and lead.nav in ("LAND", "DESCEND"):
                a, b = lead.quad.pos, fol.quad.pos
                h = math.hypot(a[0] - b[0], a[1] - b[1])
                fig["landing_clearance_m"] = min(fig["landing_clearance_m"], h)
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
