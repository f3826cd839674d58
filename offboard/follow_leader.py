#!/usr/bin/env python3
"""Two vehicles: the follower holds the leader's position plus an offset (MAVSDK, asyncio).

    python offboard/follow_leader.py --leader-plan box          # mavform sitl --vehicles 2
    python offboard/follow_leader.py --leader udpin://0.0.0.0:14540 \\
        --follower udpin://0.0.0.0:14541 --offset=-1,0,0 --duration 60   # leader flown by others

Each vehicle is its own MAVSDK connection (PX4 SITL and ``mavform sitl``: vehicle i
on udp 14540+i). The leader's LOCAL_POSITION_NED goes through
:class:`mavform.station.planning.FollowerPlanner` (a constant-acceleration filter with a
jump gate, prediction, leader-lost hold, a smooth join into the slot) and the
follower gets position + velocity + acceleration setpoints at ``--rate`` Hz:
``desired = leader + offset`` (PAPER.md: offset (-1, 0, 0) m, the paper's
position-only chase lagged; the velocity feed-forward removes that lag).

Both vehicles must share one local frame: true with MOCAP (both fuse the room's
frame) and in ``mavform sitl``; not with GPS, where each PX4 has its own origin.

The leader flies ``--leader-plan`` (box, hover, or a plan file) with offboard
setpoints, or, with ``none``, is flown by someone else (a ground station, a pilot)
and only watched. If the vehicles come closer than ``--min-separation`` the
follower holds where it is; below half of it the script lands both. Ctrl-C or
any error lands both. Exit status: 0 done, 1 error, 130 interrupted.
"""

from __future__ import annotations

import asyncio
import json
import math
import sys

import common
from common import ScriptError, say

NAME = "follow_leader"
STATE: dict = {"systems": [], "sdks": []}


async def connect_pair(args) -> tuple:
    """Connect to the leader and the follower (remembered in STATE for the abort; the
    follower lands first), ask for 50 Hz positions, wait until both are ready.
    Returns ``((action, telemetry, offboard) of the leader, the same of the follower)``."""
    from mavsdk.asyncio.plugins.action import ActionAsync
    from mavsdk.asyncio.plugins.offboard import OffboardAsync
    from mavsdk.asyncio.plugins.telemetry import TelemetryAsync

    sdk_l, sys_l = await common.connect(args.leader, args.timeout, NAME + " (leader)",
                                          args.signing_key)
    STATE["sdks"].append(sdk_l)
    STATE["systems"].append(sys_l)
    sdk_f, sys_f = await common.connect(args.follower, args.timeout, NAME + " (follower)",
                                          args.signing_key)
    STATE["sdks"].append(sdk_f)
    STATE["systems"].insert(0, sys_f)         # the follower lands first on abort
    lead = ActionAsync(sys_l), TelemetryAsync(sys_l), OffboardAsync(sys_l)
    wing = ActionAsync(sys_f), TelemetryAsync(sys_f), OffboardAsync(sys_f)
    for tel in (lead[1], wing[1]):
        try:
            await tel.set_rate_position_velocity_ned(50.0)
        except Exception:
            pass
    await asyncio.gather(common.wait_ready(lead[1], args.timeout * 3, NAME + " (leader)"),
                         common.wait_ready(wing[1], args.timeout * 3, NAME + " (follower)"))
    return lead, wing


async def take_off(args, plan, lead, wing) -> None:
    """The follower takes off; the leader too when it has a plan (else it must be flying)."""
    act_l, tel_l, off_l = lead
    act_f, tel_f, off_f = wing
    if plan is None:
        if not await common.in_air(tel_l):
            raise ScriptError("--leader-plan none: the leader must already be flying")
        await common.arm_and_takeoff(off_f, act_f, tel_f, args.altitude, 30.0,
                                     NAME + " (follower)")
    else:
        ground, _ = await common.position_velocity(tel_l)
        alt_l = max(0.3, ground[2] - plan.waypoints[0].pos[2])
        await asyncio.gather(
            common.arm_and_takeoff(off_l, act_l, tel_l, alt_l, 30.0, NAME + " (leader)"),
            common.arm_and_takeoff(off_f, act_f, tel_f, args.altitude, 30.0,
                                   NAME + " (follower)"))


def error_summary(errors: list[float]) -> dict:
    """The follower's distances to its slot: count, RMS, p95, max (m; None without any)."""
    e = sorted(errors)
    return {"samples": len(e),
            "rms_m": math.sqrt(sum(v * v for v in e) / len(e)) if e else None,
            "p95_m": e[int(0.95 * (len(e) - 1))] if e else None,
            "max_m": e[-1] if e else None}


async def run(args) -> None:
    import box_flight
    from mavsdk.asyncio.plugins.offboard import AccelerationNed, PositionNedYaw, VelocityNedYaw

    from mavform.station.planning import FollowerPlanner, follower_slot

    plan = None if args.leader_plan == "none" else box_flight.load_plan(args.leader_plan, args.half)
    clock = common.PlanClock(args.sim_speed)
    lead_plugins, wing_plugins = await connect_pair(args)
    act_l, tel_l, off_l = lead_plugins
    act_f, tel_f, off_f = wing_plugins
    await take_off(args, plan, lead_plugins, wing_plugins)

    own, _ = await common.position_velocity(tel_f)
    planner = FollowerPlanner(offset=args.offset, yaw=math.radians(args.yaw), start=own,
                              timeout=1.0, rejoin_speed=0.5)
    latest = {"leader": None, "own": own}
    errors: list[float] = []
    done = asyncio.Event()

    async def watch(tel, key):
        async for pv in tel.subscribe_position_velocity_ned():
            p = pv.position
            pos = (p.north_m, p.east_m, p.down_m)
            latest[key] = pos
            if key == "leader":
                planner.update_leader(clock.now(), pos)
            else:
                planner.update_own(clock.now(), pos)

    async def follow():
        yd = args.yaw
        await off_f.set_position_ned(PositionNedYaw(*latest["own"], yd))
        await off_f.start()
        say(NAME, f"follower in offboard, offset {args.offset}")
        loop = asyncio.get_running_loop()
        t_next = loop.time()
        holding = False
        while not done.is_set():
            t = clock.now()
            sp = planner.step(t)
            lp, mp = latest["leader"], latest["own"]
            sep = math.dist(lp, mp) if lp is not None else math.inf
            if sep < 0.5 * args.min_separation:
                raise ScriptError(f"vehicles {sep:.2f} m apart (< half of --min-separation)")
            slot_sep = math.dist(sp.pos, lp) if lp is not None else math.inf
            if sep < args.min_separation or slot_sep < args.min_separation:
                if not holding:
                    say(NAME, f"too close to the leader ({sep:.2f} m): follower holds")
                    holding = True
                await off_f.set_position_ned(PositionNedYaw(*mp, yd))
            else:
                holding = False
                await off_f.set_position_velocity_acceleration_ned(
                    PositionNedYaw(*sp.pos, common.deg(sp.yaw)),
                    VelocityNedYaw(*sp.vel, common.deg(sp.yaw)), AccelerationNed(*sp.acc))
            if lp is not None and STATE.get("leading"):
                errors.append(math.dist(mp, follower_slot(lp, args.offset)))
            t_next += 1.0 / args.rate
            await asyncio.sleep(max(0.0, t_next - loop.time()))

    async def lead():
        # Let the follower join its slot first.
        t_end = clock.now() + 15.0
        while clock.now() < t_end:
            lp, mp = latest["leader"], latest["own"]
            if lp is not None and math.dist(mp, follower_slot(lp, args.offset)) < 0.1:
                break
            await asyncio.sleep(0.1)
        STATE["leading"] = True
        if plan is None:
            say(NAME, f"following for {args.duration:g} s")
            await clock.sleep(args.duration)
        else:
            await box_flight.fly_plan(off_l, tel_l, plan, args.rate, clock, NAME + " (leader)")
            await clock.sleep(2.0)
        done.set()

    tasks = [asyncio.create_task(watch(tel_l, "leader")), asyncio.create_task(watch(tel_f, "own"))]
    try:
        await asyncio.gather(follow(), lead())
    finally:
        for task in tasks:
            task.cancel()
    # Land straight from OFFBOARD (a MOCAP-only PX4 without an origin refuses Hold).
    if plan is not None:
        await asyncio.gather(common.land_and_wait(act_f, tel_f, name=NAME + " (follower)"),
                             common.land_and_wait(act_l, tel_l, name=NAME + " (leader)"))
    else:
        await common.land_and_wait(act_f, tel_f, name=NAME + " (follower)")
    summary = error_summary(errors)
    say(NAME, f"follower error to its slot: rms {summary['rms_m'] or 0:.3f} m, "
              f"max {summary['max_m'] or 0:.3f} m")
    for sdk in STATE["sdks"]:
        sdk.destroy()
    STATE["systems"].clear()
    if args.json:
        print(json.dumps(summary))


async def abort(why: str) -> None:
    systems = list(STATE["systems"])
    if not systems:
        return
    follower_only = len(systems) == 2 and STATE.get("leader_plan") == "none"
    await asyncio.gather(*(common.abort_land(s, NAME, why)
                           for s in (systems[:1] if follower_only else systems)))
    for sdk in STATE["sdks"]:
        sdk.destroy()


def parse_args(argv=None):
    p = common.script_parser(__doc__, connect_help=None)
    p.add_argument("--leader", default="udpin://0.0.0.0:14540", metavar="URL")
    p.add_argument("--follower", default="udpin://0.0.0.0:14541", metavar="URL")
    p.add_argument("--offset", type=common.vec3, default=(-1.0, 0.0, 0.0), metavar="X,Y,Z",
                   help="follower position relative to the leader (NED m)")
    p.add_argument("--leader-plan", default="none", metavar="none|box|hover|FILE",
                   help="what the leader flies; none: someone else flies it")
    p.add_argument("--half", action="store_true", help="leader plan: first four waypoints only")
    p.add_argument("--duration", type=float, default=60.0, metavar="S",
                   help="--leader-plan none: follow this long, then land the follower")
    p.add_argument("--altitude", type=float, default=1.0, metavar="M",
                   help="follower takeoff height (m)")
    p.add_argument("--yaw", type=float, default=0.0, metavar="DEG", help="follower heading")
    p.add_argument("--min-separation", type=float, default=0.6, metavar="M")
    common.add_setpoint_rate(p)
    common.add_sim_speed(p, "plan and follower clocks run F x wall time")
    p.add_argument("--json", action="store_true", help="print the follower's error summary")
    common.add_link_arguments(p)
    args = p.parse_args(argv)
    if args.leader == args.follower:
        p.error("--leader and --follower must be different connections")
    common.check_setpoint_rate(p, args)
    STATE["leader_plan"] = args.leader_plan
    return args


if __name__ == "__main__":
    sys.exit(common.main_wrapper(NAME, run, abort, parse_args()))
