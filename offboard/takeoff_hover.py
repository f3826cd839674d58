#!/usr/bin/env python3
"""Take off, hover, land: the first flight of a new vehicle (MAVSDK, asyncio).

    python offboard/takeoff_hover.py                                  # PX4 SITL / mavform sitl
    python offboard/takeoff_hover.py --connect serial:///dev/ttyUSB0:57600 --altitude 0.8

Waits for a local position and the arming checks (no GPS needed: a MOCAP-only
vehicle works), arms, climbs to ``--altitude`` m with PX4's takeoff mode, holds
for ``--hover`` s printing the position once a second, lands and waits for the
disarm. Ctrl-C or any error at any point lands the vehicle (a second Ctrl-C gives
up and leaves it to PX4's failsafes). Exit status: 0 done, 1 error, 130 interrupted.
"""

from __future__ import annotations

import asyncio
import math
import sys

import common
from common import ScriptError, say

NAME = "takeoff_hover"
STATE: dict = {}


async def run(args) -> None:
    # Keep the Offboard plugin alive while hovering: it re-sends the last setpoint at
    # 20 Hz (a plugin object that is collected stops streaming: offboard loss).
    _sdk, _system, action, tel, off = await common.open_vehicle(args, NAME, STATE)
    ground = await common.arm_and_takeoff(off, action, tel, args.altitude, 30.0, NAME)
    target = (ground[0], ground[1], ground[2] - args.altitude)
    say(NAME, f"hovering {args.hover:g} s at ({target[0]:.2f}, {target[1]:.2f}, {target[2]:.2f})")
    worst = 0.0
    loop = asyncio.get_running_loop()
    t_end = loop.time() + args.hover / args.sim_speed
    next_print = 0.0
    async for pv in tel.subscribe_position_velocity_ned():
        p = pv.position
        err = math.dist((p.north_m, p.east_m, p.down_m), target)
        worst = max(worst, err)
        now = loop.time()
        if now >= next_print:
            next_print = now + 1.0
            say(NAME, f"position ({p.north_m:6.3f}, {p.east_m:6.3f}, {p.down_m:6.3f}) m, "
                      f"error {err * 100:.1f} cm")
        if err > args.max_error:
            raise ScriptError(f"hover error {err:.2f} m beyond --max-error {args.max_error:g} m")
        if now >= t_end:
            break
    say(NAME, f"worst hover error {worst * 100:.1f} cm")
    await common.land_and_release(action, tel, NAME, STATE)


async def abort(why: str) -> None:
    await common.abort_vehicle(STATE, NAME, why)


def parse_args(argv=None):
    p = common.script_parser(__doc__, "MAVSDK connection URL (udpin://, udpout://, serial://)")
    p.add_argument("--altitude", type=float, default=1.0, metavar="M",
                   help="takeoff height above the ground (m)")
    p.add_argument("--hover", type=float, default=10.0, metavar="S", help="hover time (s)")
    p.add_argument("--max-error", type=float, default=0.5, metavar="M",
                   help="land at once if the hover error exceeds this (m)")
    common.add_sim_speed(p, "the hover lasts --hover simulated seconds")
    common.add_link_arguments(p)
    args = p.parse_args(argv)
    if not 0.2 <= args.altitude <= 10.0:
        p.error(f"--altitude must be in [0.2, 10] m, got {args.altitude}")
    if not args.hover >= 0 or not args.sim_speed > 0:
        p.error("--hover must be >= 0 and --sim-speed > 0")
    return args


if __name__ == "__main__":
    sys.exit(common.main_wrapper(NAME, run, abort, parse_args()))
