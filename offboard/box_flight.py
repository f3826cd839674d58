#!/usr/bin/env python3
"""Fly the paper's standard flight plan (the box) with offboard position setpoints (MAVSDK).

    python offboard/box_flight.py                          # PX4 SITL / mavform sitl, vehicle 0
    python offboard/box_flight.py --plan examples/box.toml --half

The plan (built-in ``box``: the 8 corners of x in {0, 1}, y in {0, 1}, z in
{-1, -1.5} m at 0.25 m/s with 3 s holds, PAPER.md; or a plan file) is turned
into a smooth reference by :class:`mavform.station.planning.WaypointPlanner` and streamed
at ``--rate`` Hz as position + velocity + acceleration setpoints (MAVSDK
``set_position_velocity_acceleration_ned``, PX4 type_mask 2048), so PX4 gets the
feed-forward and follows without lag. Positions are in the vehicle's local NED
frame, which with MOCAP is the MOCAP room's frame: the plan is checked against its
geofence before takeoff. ``--half`` flies only the first four corners, as the
paper did (its follower left the MOCAP volume).

Ctrl-C or any error lands the vehicle. Exit status: 0 done, 1 error, 130 interrupted.
"""

from __future__ import annotations

import asyncio
import dataclasses
import json
import math
import sys

import common
from common import ScriptError, say

NAME = "box_flight"
STATE: dict = {}


def load_plan(spec: str, half: bool):
    from mavform.station.plans import load_plan as _load

    try:
        plan = _load(spec)
    except (ValueError, OSError) as exc:
        raise ScriptError(str(exc)) from None
    if half:
        plan = dataclasses.replace(plan, waypoints=plan.waypoints[:4])
    for i, w in enumerate(plan.waypoints):
        bad = plan.fence.violations(w.pos)
        if bad:
            raise ScriptError(f"waypoint {i} {w.pos} is outside the geofence: {', '.join(bad)}")
    return plan


async def fly_plan(off, tel, plan, rate: float, clock: common.PlanClock, name: str,
                   track: list | None = None) -> None:
    """Stream the shaped plan as offboard setpoints until it is done (in OFFBOARD)."""
    from mavsdk.asyncio.plugins.offboard import AccelerationNed, PositionNedYaw, VelocityNedYaw

    from mavform.station.planning import WaypointPlanner

    pos, _ = await common.position_velocity(tel)
    att = await common.first(tel.subscribe_attitude_euler(), what="attitude")
    yaw0 = math.radians(att.yaw_deg)
    await off.set_position_ned(PositionNedYaw(*pos, att.yaw_deg))
    await off.start()
    say(name, f"offboard: flying '{plan.name}' ({len(plan.waypoints)} waypoints)")
    planner = WaypointPlanner(plan, start=pos, start_yaw=yaw0, t0=clock.now())
    last_wp = -1
    period = 1.0 / rate
    loop = asyncio.get_running_loop()
    t_next = loop.time()
    while True:
        t = clock.now()
        sp = planner.step(t)
        yd = common.deg(sp.yaw)
        await off.set_position_velocity_acceleration_ned(
            PositionNedYaw(*sp.pos, yd), VelocityNedYaw(*sp.vel, yd), AccelerationNed(*sp.acc))
        wp = planner.waypoint_index(t)
        if wp != last_wp:
            last_wp = wp
            say(name, f"to waypoint {wp}: {plan.waypoints[wp].pos}")
        if track is not None:
            track.append((t, sp.pos))
        if sp.done:
            break
        t_next += period
        await asyncio.sleep(max(0.0, t_next - loop.time()))
    await clock.sleep(1.0)   # settle on the last point


async def run(args) -> None:
    plan = load_plan(args.plan, args.half)
    clock = common.PlanClock(args.sim_speed)
    _sdk, _system, action, tel, off = await common.open_vehicle(args, NAME, STATE)
    ground, _ = await common.position_velocity(tel)
    first_z = plan.waypoints[0].pos[2]
    await common.arm_and_takeoff(off, action, tel, max(0.3, ground[2] - first_z), 30.0, NAME)
    await fly_plan(off, tel, plan, args.rate, clock, NAME)
    # Land straight from OFFBOARD: no Hold in between (a MOCAP-only PX4 without an
    # origin refuses Hold; Land needs only the local position).
    await common.land_and_release(action, tel, NAME, STATE)
    if args.json:
        print(json.dumps({"plan": plan.name, "waypoints": len(plan.waypoints), "done": True}))


async def abort(why: str) -> None:
    await common.abort_vehicle(STATE, NAME, why)


def parse_args(argv=None):
    p = common.script_parser(__doc__)
    p.add_argument("--plan", default="box", metavar="NAME|FILE",
                   help="built-in plan (box, hover) or a plan file (TOML)")
    p.add_argument("--half", action="store_true", help="only the first four waypoints")
    common.add_setpoint_rate(p)
    common.add_sim_speed(p, "the plan runs F times faster than wall time")
    p.add_argument("--json", action="store_true", help="print a JSON summary on stdout")
    common.add_link_arguments(p)
    args = p.parse_args(argv)
    common.check_setpoint_rate(p, args)
    return args


if __name__ == "__main__":
    sys.exit(common.main_wrapper(NAME, run, abort, parse_args()))
