#!/usr/bin/env python3
"""Take off with MAVSDK, then fly the paper's 1 kHz LQR from this computer, then land.

    python offboard/companion_lqr.py --output rates                 # stock PX4 >= 1.14
    python offboard/companion_lqr.py --output motors --hold 0.5,-1,-1 --duration 30   # mavform sitl

Two phases on one MAVLink link:

1. MAVSDK (asyncio): connect, wait for a local position and the arming checks, arm,
   take off to ``--altitude`` with PX4's takeoff mode. Then MAVSDK lets go of the
   link (``Mavsdk.destroy``); the vehicle holds on its own meanwhile.
2. :class:`mavform.cli.companion.CompanionSession` (the core of ``mavform
   companion``, built on :mod:`mavform.companion.controller` and :mod:`mavform.core.rt`) takes the
   same link: ODOMETRY + HIGHRES_IMU at 500 Hz, state prediction, the LQR at
   1 kHz on absolute deadlines, SET_ATTITUDE_TARGET (``rates``) or
   SET_ACTUATOR_CONTROL_TARGET (``motors``), OFFBOARD, ``--hold`` (default: where
   the vehicle is after the takeoff) for ``--duration`` s, then LAND, and it waits
   for the touchdown and the disarm.

Why not MAVSDK for the 1 kHz part: ``offboard.set_attitude_rate`` sends once and
then re-sends at a fixed 20 Hz, each call is a round trip into the C++ library,
and ``set_actuator_control`` is message 139, which PX4 >= 1.14 ignores.

Ctrl-C or an error in either phase lands the vehicle (in phase 2 through the
companion, which keeps its commands fresh until the autopilot has taken over).
The 1 kHz loop runs in a worker thread; keep this process otherwise idle (the GIL).
Exit status: 0 done, 1 error, 3 the vehicle left OFFBOARD on its own, 130 interrupted.
"""

from __future__ import annotations

import asyncio
import json
import sys

import common
from common import ScriptError, say

NAME = "companion_lqr"
STATE: dict = {}


def mavlink_url(url: str) -> str:
    """MAVSDK's URL form is also mavform's (udpin://, udpout://, serial://)."""
    return url


async def run(args) -> None:
    from mavform.cli.companion import CompanionConfig, CompanionSession

    cfg = CompanionConfig(
        connect=mavlink_url(args.connect), output=args.output, gains=args.gains,
        integral=args.integral, duration=args.duration, hold=args.hold, offboard=True,
        on_exit="land", wait_landed=True, quiet=args.quiet, cpus=args.cpu, fifo=args.fifo,
        signing_key=args.signing_key)
    try:
        session = CompanionSession(cfg, log=None if args.quiet else (lambda t: say(NAME, t)))
    except ValueError as exc:              # gain file, flags
        raise ScriptError(str(exc)) from None

    # Phase 1: MAVSDK takes off.
    sdk, _system, action, tel, off = await common.open_vehicle(args, NAME, STATE)
    ground = await common.arm_and_takeoff(off, action, tel, args.altitude, 30.0, NAME)
    # Hold while the link changes hands (MAVSDK's setpoints stop with it). A MOCAP-only
    # PX4 has Hold only with an origin: mocap_forward.py sends one.
    try:
        await off.stop()
    except Exception as exc:
        raise ScriptError(f"Hold refused after the takeoff ({exc}): a MOCAP-only PX4 needs a "
                          "global origin (mocap_forward.py --origin sends one)") from None
    if args.hold is None:
        pos, _ = await common.position_velocity(tel)
        session.cfg.hold = (pos[0], pos[1], ground[2] - args.altitude)
    sdk.destroy()
    common.release_link(args.connect)      # the signing relay, if any: the companion signs itself
    STATE.clear()
    say(NAME, "MAVSDK released the link; the companion takes over")

    # Phase 2: the companion flies, then lands.
    STATE["session"] = session
    loop = asyncio.get_running_loop()
    fut = loop.run_in_executor(None, session.run)
    try:
        code, summary = await asyncio.shield(fut)
    except asyncio.CancelledError:
        session.request_stop()             # lands, with fresh commands until LAND is taken
        code, summary = await fut
        STATE["summary"] = summary
        raise
    STATE.clear()
    if args.json:
        print(json.dumps(summary))
    if code not in (0, 130):
        raise ScriptError(summary["exit"]["reason"])


async def abort(why: str) -> None:
    if "session" in STATE:                  # the companion has already landed the vehicle
        if STATE.get("summary") is not None and "--json" in sys.argv:
            print(json.dumps(STATE["summary"]))
        return
    await common.abort_vehicle(STATE, NAME, why)


def parse_args(argv=None):
    from mavform.cli import ints
    from mavform.cli.companion import _vec

    p = common.script_parser(__doc__, "MAVLink URL, used by MAVSDK and then by the companion")
    p.add_argument("--output", choices=("motors", "rates"), default="rates",
                   help="rates: SET_ATTITUDE_TARGET (stock PX4); motors: the simulator's "
                        "SET_ACTUATOR_CONTROL_TARGET mode")
    p.add_argument("--altitude", type=float, default=1.0, metavar="M", help="takeoff height")
    p.add_argument("--hold", type=_vec(3, 4), metavar="X,Y,Z[,YAW]",
                   help="point to hold (NED m, yaw deg); default where the takeoff ends")
    p.add_argument("--duration", type=float, default=20.0, metavar="S",
                   help="seconds of companion control before landing")
    p.add_argument("--gains", metavar="FILE", help="gain file (default: the paper's)")
    p.add_argument("--integral", action="store_true", help="LQR with integral action")
    p.add_argument("--cpu", type=ints, metavar="N", help="pin the 1 kHz loop to these CPUs")
    p.add_argument("--fifo", type=int, metavar="PRIO", help="SCHED_FIFO priority of the loop")
    p.add_argument("--quiet", action="store_true")
    p.add_argument("--json", action="store_true", help="print the companion's summary on stdout")
    common.add_link_arguments(p)
    args = p.parse_args(argv)
    if not 0.3 <= args.altitude <= 10:
        p.error(f"--altitude must be in [0.3, 10] m, got {args.altitude}")
    if not args.duration > 0:
        p.error("--duration must be > 0 s")
    return args


if __name__ == "__main__":
    sys.exit(common.main_wrapper(NAME, run, abort, parse_args()))
