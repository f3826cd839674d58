"""From a fleet to start points and station configurations (mavform.station.formation)."""

import math

import pytest

from mavform.station.formation import paper_fleet, start_positions, station_configs, v_fleet
from mavform.station.plans import Fleet, Plan, VehicleSpec, Waypoint


def _east_pair(frame: str) -> Fleet:
    """A leader facing east (yaw 90 deg) at (0, 0, -1); a follower 1 m behind, then a
    second follower 1 m behind the first (a chain)."""
    plan = Plan(waypoints=(Waypoint((0.0, 0.0, -1.0)),), yaw=math.pi / 2)
    vs = (VehicleSpec(name="lead", system_id=1, body=1),
          VehicleSpec(name="f1", system_id=2, body=2, role="follower", follows="lead",
                      offset=(-1.0, 0.0, 0.0), offset_frame=frame),
          VehicleSpec(name="f2", system_id=3, body=3, role="follower", follows="f1",
                      offset=(-1.0, 0.0, 0.0), offset_frame=frame))
    return Fleet(vehicles=vs, plans={"lead": plan})


def test_start_positions_put_a_heading_follower_behind_its_leader():
    s = start_positions(_east_pair("heading"))
    assert s["lead"] == (0.0, 0.0, 0.0)
    # Behind an east-facing leader is west (-y); the chain shares the root's heading.
    assert s["f1"] == pytest.approx((0.0, -1.0, 0.0), abs=1e-12)
    assert s["f2"] == pytest.approx((0.0, -2.0, 0.0), abs=1e-12)


def test_start_positions_in_the_world_frame_ignore_the_heading():
    s = start_positions(_east_pair("world"))
    assert s["f1"] == (-1.0, 0.0, 0.0) and s["f2"] == (-2.0, 0.0, 0.0)


def test_built_in_fleets_start_the_followers_at_their_slots():
    s = start_positions(paper_fleet("box"))
    lx, ly, _ = s["leader"]
    assert s["follower"] == (lx - 1.0, ly, 0.0)
    s5 = start_positions(v_fleet(5, "box"))
    assert len(s5) == 5 and len({v[:2] for v in s5.values()}) == 5


def test_station_configs_carry_the_offset_frame():
    cfgs = {c.name: c for c in station_configs(_east_pair("heading"))}
    assert cfgs["f1"].offset == (-1.0, 0.0, 0.0) and cfgs["f1"].offset_frame == "heading"
    assert cfgs["f2"].leader_name == "f1"
