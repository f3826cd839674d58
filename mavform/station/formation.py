"""From a fleet (who follows whom) to ground-station configurations and start points."""

from __future__ import annotations

import math

from mavform.station.groundstation import StationConfig
from mavform.station.planning import follower_slot
from mavform.station.plans import Fleet, Plan, VehicleSpec, load_plan

#: V formation behind one leader (examples/fleet-v5.toml): neighbours 0.82 m apart.
V_OFFSETS = ((-0.58, -0.58, 0.0), (-0.58, 0.58, 0.0), (-1.16, -1.16, 0.0), (-1.16, 1.16, 0.0))
V_NAMES = ("left1", "right1", "left2", "right2")


def paper_fleet(plan: Plan | str = "box", offset=(-1.0, 0.0, 0.0)) -> Fleet:
    """The paper's pair: leader (body 1) flies the plan, follower (body 2) 1 m behind."""
    plan = load_plan(plan) if isinstance(plan, str) else plan
    vs = (VehicleSpec(name="leader", system_id=1, body=1, role="leader"),
          VehicleSpec(name="follower", system_id=2, body=2, role="follower", follows="leader",
                      offset=tuple(offset)))
    return Fleet(vehicles=vs, plans={"leader": plan}, name="paper")


def v_fleet(n: int, plan: Plan | str = "box") -> Fleet:
    """A leader and up to four followers in a V (``n`` = 2..5)."""
    if not 2 <= n <= 5:
        raise ValueError(f"a built-in formation has 2 to 5 vehicles, got {n} (use a fleet file)")
    if n == 2:
        return paper_fleet(plan)
    plan = load_plan(plan) if isinstance(plan, str) else plan
    vs = [VehicleSpec(name="lead", system_id=1, body=1, role="leader")]
    for i in range(n - 1):
        vs.append(VehicleSpec(name=V_NAMES[i], system_id=i + 2, body=i + 2, role="follower",
                              follows="lead", offset=V_OFFSETS[i]))
    return Fleet(vehicles=tuple(vs), plans={"lead": plan}, name=f"v{n}")


def leader_plan(fleet: Fleet, name: str) -> Plan:
    plan = fleet.plans.get(name)
    if plan is None:
        raise ValueError(f"fleet {fleet.name}: leader {name!r} has no plan")
    return plan


def start_positions(fleet: Fleet) -> dict[str, tuple[float, float, float]]:
    """On the floor: leaders below their first waypoint, followers below their slot.

    A follower's slot is :func:`~mavform.station.planning.follower_slot` of the vehicle it
    follows, at that vehicle's start heading for a ``"heading"`` offset: a leader's
    plan starts at its first waypoint's heading, and a follower flies its leader's
    heading (so a chain shares its root's).
    """
    out: dict[str, tuple[float, float, float]] = {}
    yaw: dict[str, float] = {}
    for v in fleet.order():
        if v.is_leader:
            yaw[v.name] = leader_plan(fleet, v.name).yaw_of(0)
        else:
            yaw[v.name] = yaw[v.follows]  # type: ignore[index]
        if v.start is not None:
            out[v.name] = (v.start[0], v.start[1], 0.0)
        elif v.is_leader:
            p = leader_plan(fleet, v.name).waypoints[0].pos
            out[v.name] = (p[0], p[1], 0.0)
        else:
            x, y, _ = follower_slot(out[v.follows], v.offset or (-1.0, 0.0, 0.0),  # type: ignore[index]
                                    v.offset_frame or "world", yaw[v.follows])  # type: ignore[index]
            out[v.name] = (x, y, 0.0)
    return out


def station_configs(fleet: Fleet, **overrides) -> list[StationConfig]:
    """One :class:`StationConfig` per vehicle of ``fleet``."""
    bodies = {v.name: v.body for v in fleet.vehicles}
    out = []
    for v in fleet.vehicles:
        others = tuple(b for n, b in bodies.items() if n != v.name)
        kw = dict(name=v.name, role=v.role, sysid=v.system_id, own_body=v.body,
                  other_bodies=others, min_separation=fleet.min_distance,
                  geofence=fleet.fence)
        if fleet.origin is not None:
            kw["origin"] = fleet.origin
        if v.is_leader:
            plan = leader_plan(fleet, v.name)
            kw.update(plan=plan, takeoff_height=-plan.waypoints[0].pos[2])
        else:
            leader = fleet.vehicle(v.follows)
            kw.update(leader_body=leader.body, leader_name=leader.name,
                      offset=tuple(v.offset or (-1.0, 0.0, 0.0)),
                      offset_frame=v.offset_frame or "world", slots=v.slots,
                      takeoff_height=_takeoff_height(fleet, v))
        kw.update(overrides)
        out.append(StationConfig(**kw))
    return out


def _takeoff_height(fleet: Fleet, v: VehicleSpec) -> float:
    """A follower climbs to its slot's height at the leader's first waypoint."""
    leader = fleet.root_of(v.name)
    z = leader_plan(fleet, leader.name).waypoints[0].pos[2]
    dz = 0.0
    cur = v
    while not cur.is_leader:
        dz += (cur.offset or (0, 0, 0))[2]
        cur = fleet.vehicle(cur.follows)
    h = -(z + dz)
    if not math.isfinite(h) or h <= 0.2:
        raise ValueError(f"vehicle {v.name}: its slot at the start is below 0.2 m")
    return h
