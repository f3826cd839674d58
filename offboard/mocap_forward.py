#!/usr/bin/env python3
"""Forward one MOCAP rigid body to PX4 as VISION_POSITION_ESTIMATE (MAVSDK mocap plugin).

    python offboard/mocap_forward.py --source bus --bus mqtt://10.0.0.2:1883 --body 1
    python offboard/mocap_forward.py --source motioncapture:optitrack:10.0.0.5 --axes y-up --body 1

Frames come from the mavform bus (``mavform mocap`` or a simulator publishes them,
already in NED; ``mavform.bus.make_bus``) or straight from a MOCAP system through
the ``motioncapture`` package (``pip install 'mavform[mocap]'``; ``--axes`` gives
its convention, OptiTrack Motive's default is y-up). Each valid pose of
``--body`` is sent with ``mocap.set_vision_position_estimate`` (NED position,
roll/pitch/yaw, a diagonal covariance from ``--pos-sigma``/``--att-sigma``) at
most ``--rate`` times a second; PX4 recommends 30-50 Hz.

Which message: PX4 (v1.14+) fuses VISION_POSITION_ESTIMATE, and ODOMETRY only with
estimator type VISION/VIO (or unknown/naive) in a LOCAL_NED/FRD frame. MAVSDK's
``mocap.set_odometry`` sends estimator type MOCAP (6) and frame 14 by default,
which PX4 routes to ``vehicle_mocap_odometry`` and EKF2 never reads: the vehicle
would have no position. Hence VISION_POSITION_ESTIMATE here. On the PX4 side set
EKF2_EV_CTRL (horizontal + vertical position, yaw: 11), EKF2_HGT_REF = 3 (vision)
and EKF2_EV_DELAY (see docs/real-drone.md).

Timestamps: ``time_usec`` is the frame's capture time (UNIX us, what the bus
carries). PX4 maps it only once TIMESYNC has converged; before that it uses the
arrival time, so EKF2_EV_DELAY must cover the whole MOCAP-to-vehicle latency.

First it gives the vehicle the room's geodetic origin (``--origin``, MAVSDK's
``set_gps_global_origin``, i.e. SET_GPS_GLOBAL_ORIGIN): a PX4 on MOCAP alone has no
global position without it, so no Hold, Return or Mission, and no arming in Hold.

Stopping the forwarder takes the vehicle's position away: on Ctrl-C, if the
vehicle is flying, the script commands a landing and keeps forwarding until the
touchdown. Losing MOCAP (no valid pose for ``--timeout`` s) is reported; PX4's own
position-loss failsafe acts on it. Exit status: 0 done, 1 error, 130 interrupted.
"""

from __future__ import annotations

import asyncio
import json
import math
import sys
import time

import common
from common import ScriptError, say

from mavform.link import DEFAULT_ORIGIN

NAME = "mocap_forward"
STATE: dict = {}


async def bus_frames(url: str, fleet: str, timeout: float):
    """MOCAP frames from the mavform bus (MQTT), as an async iterator."""
    from mavform.bus import Kind, make_bus

    try:
        bus = make_bus(url, fleet=fleet, connect_timeout=timeout)
    except Exception as exc:
        raise ScriptError(f"bus {url}: {exc}") from None
    STATE["bus"] = bus
    sub = bus.subscribe({Kind.FRAME})
    async for msg in sub:
        yield msg


async def mocap_frames(spec: str, axes: str):
    """Frames from a MOCAP system through ``motioncapture`` (blocking reads in a thread)."""
    from mavform.mocap.sources import MocapSourceError, MotionCaptureSource

    parts = spec.split(":")
    if len(parts) != 3 or not parts[1] or not parts[2]:
        raise ScriptError(f"--source {spec!r}: expected motioncapture:SYSTEM:HOST")
    try:
        src = MotionCaptureSource(parts[1], parts[2], axes=axes)
    except (MocapSourceError, ValueError, ImportError) as exc:
        raise ScriptError(f"--source {spec}: {exc}") from None
    STATE["source"] = src
    loop = asyncio.get_running_loop()
    while True:
        frame = await loop.run_in_executor(None, src.read, 0.5)
        if frame is not None:
            yield frame


def covariance(pos_sigma: float, att_sigma: float) -> list[float]:
    """Upper triangle (21) of the 6x6 pose covariance, row-major.

    The variances sit at 0, 6, 11 (x, y, z) and 15, 18, 20 (roll, pitch, yaw)."""
    cov = [0.0] * 21
    cov[0] = cov[6] = cov[11] = pos_sigma ** 2
    cov[15] = cov[18] = cov[20] = att_sigma ** 2
    return cov


async def forward(mocap, frames, args, stats: dict) -> None:
    from mavsdk.asyncio.plugins.mocap import (
        AngleBody,
        Covariance,
        PositionBody,
        VisionPositionEstimate,
    )

    from mavform.core.rotations import euler_from_quat

    cov = Covariance(covariance(args.pos_sigma, math.radians(args.att_sigma)))
    min_gap = 1.0 / args.rate
    t_last = -math.inf
    async for frame in frames:
        stats["frames"] += 1
        body = frame.body(args.body)
        if body is None:
            continue
        now = time.time()
        stats["t_valid"] = now
        # Decimated on the capture times (frames arrive in bursts; their arrival times
        # would drop good frames): at most --rate poses per second of MOCAP time.
        tc = frame.t_capture
        if tc - t_last < min_gap * 0.9 and tc >= t_last:
            continue
        t_last = tc
        yaw, pitch, roll = euler_from_quat(tuple(map(float, body.quat)))
        usec = int(tc * 1e6) if 1e9 < tc < 1e10 else int(now * 1e6)   # UNIX time, else now
        await mocap.set_vision_position_estimate(VisionPositionEstimate(
            usec, PositionBody(*body.pos), AngleBody(roll, pitch, yaw), cov, 0))
        stats["sent"] += 1
        if frame.t_received == frame.t_received:
            stats["latency_sum"] += frame.t_received - tc
            stats["latency_n"] += 1


async def watchdog(args, stats: dict) -> None:
    lost = False
    t_next = time.time() + 5.0
    while True:
        await asyncio.sleep(0.1)
        now = time.time()
        age = now - stats["t_valid"]
        if age > args.timeout and not lost:
            lost = True
            say(NAME, f"no valid pose of body {args.body} for {age:.1f} s "
                      "(PX4 dead-reckons, then loses its position after EKF2_NOAID_TOUT)")
        elif age <= args.timeout and lost:
            lost = False
            say(NAME, f"body {args.body} tracked again")
        if now >= t_next and not args.quiet:
            t_next = now + 5.0
            dt = now - stats["t0"]
            say(NAME, f"{stats['sent']} poses sent ({stats['sent'] / dt:.1f} Hz), "
                      f"{stats['frames']} frames in")


async def run(args) -> None:
    from mavsdk.asyncio.plugins.mocap import MocapAsync

    if args.source == "bus":
        frames = bus_frames(args.bus, args.fleet, args.timeout * 10)
    elif args.source.startswith("motioncapture:"):
        frames = mocap_frames(args.source, args.axes)
    else:
        raise ScriptError(f"--source must be bus or motioncapture:SYSTEM:HOST, got {args.source!r}")
    sdk, system = await common.connect(args.connect, args.connect_timeout, NAME, args.signing_key)
    STATE.update(sdk=sdk, system=system)
    stats = {"frames": 0, "sent": 0, "t_valid": time.time(), "t0": time.time(),
             "latency_sum": 0.0, "latency_n": 0}
    STATE["stats"] = stats
    if args.origin is not None:
        # A MOCAP-only PX4 has no global position (so no Hold, Return, Mission, and no
        # arming in Hold) until it is given the room's origin: SET_GPS_GLOBAL_ORIGIN.
        from mavsdk.asyncio.plugins.action import ActionAsync

        await common.act(ActionAsync(system).set_gps_global_origin(*args.origin),
                         "setting the global origin")
        say(NAME, "global origin set: {:.6f} {:.6f} {:.1f} m".format(*args.origin))
    say(NAME, f"forwarding body {args.body} from {args.source} as VISION_POSITION_ESTIMATE")
    fwd = asyncio.create_task(forward(MocapAsync(system), frames, args, stats))
    dog = asyncio.create_task(watchdog(args, stats))
    STATE["tasks"] = (fwd, dog)
    if args.duration is not None:
        await asyncio.wait({asyncio.shield(fwd)}, timeout=args.duration)
    else:
        await asyncio.shield(fwd)      # runs until Ctrl-C (shield: keep forwarding)
    if fwd.done() and fwd.exception() is not None:
        raise fwd.exception()
    finish()


def finish() -> None:
    for task in STATE.get("tasks", ()):
        task.cancel()
    stats = STATE.get("stats")
    if stats is not None and STATE.get("json"):
        n = stats["latency_n"]
        print(json.dumps({"frames": stats["frames"], "sent": stats["sent"],
                          "rate_hz": stats["sent"] / max(time.time() - stats["t0"], 1e-9),
                          "latency_ms": 1e3 * stats["latency_sum"] / n if n else None}))
        STATE["json"] = False
    for key in ("bus", "source"):
        obj = STATE.pop(key, None)
        if obj is not None:
            try:
                obj.close()
            except Exception:
                pass
    sdk = STATE.pop("sdk", None)
    if sdk is not None:
        sdk.destroy()


async def abort(why: str) -> None:
    """Still forwarding: land if flying, wait for the touchdown, then stop."""
    system = STATE.get("system")
    try:
        if system is not None:
            await common.abort_land(system, NAME, why)
    finally:
        finish()


def _origin(text: str):
    """argparse type: LAT,LON,ALT (checked), or 'none'."""
    import argparse

    from mavform.link import check_origin

    if text.strip().lower() == "none":
        return None
    try:
        return check_origin(common.vec3(text))
    except (ValueError, argparse.ArgumentTypeError) as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def parse_args(argv=None):
    p = common.script_parser(__doc__)
    p.add_argument("--source", default="bus", metavar="bus|motioncapture:SYSTEM:HOST")
    p.add_argument("--bus", default="mqtt://127.0.0.1:1883", metavar="URL",
                   help="--source bus: the MQTT broker of the mavform bus")
    p.add_argument("--fleet", default="default", help="--source bus: fleet name (topic prefix)")
    p.add_argument("--axes", default="z-up", choices=["z-up", "y-up", "enu", "ned"],
                   help="--source motioncapture: the system's axis convention")
    p.add_argument("--body", type=int, default=1, help="rigid-body id of this vehicle")
    p.add_argument("--rate", type=float, default=50.0, metavar="HZ", help="largest forwarding rate")
    p.add_argument("--pos-sigma", type=float, default=0.001, metavar="M",
                   help="position standard deviation stated in the covariance")
    p.add_argument("--att-sigma", type=float, default=0.5, metavar="DEG",
                   help="attitude standard deviation stated in the covariance")
    p.add_argument("--timeout", type=float, default=0.5, metavar="S",
                   help="report MOCAP loss after this long without a valid pose")
    p.add_argument("--connect-timeout", type=float, default=10.0, metavar="S")
    p.add_argument("--duration", type=float, metavar="S", help="stop after S seconds")
    p.add_argument("--quiet", action="store_true", help="no periodic status")
    p.add_argument("--json", action="store_true", help="print counts on stdout at the end")
    p.add_argument("--origin", type=_origin, default=DEFAULT_ORIGIN, metavar="LAT,LON,ALT",
                   help="the room's geodetic origin sent to the vehicle first (deg, deg, m "
                        "AMSL); 'none' sends none")
    common.add_signing_argument(p)
    args = p.parse_args(argv)
    if not 1.0 <= args.rate <= 500.0:
        p.error(f"--rate must be in [1, 500] Hz, got {args.rate}")
    if not (args.source == "bus" or args.source.startswith("motioncapture:")):
        p.error(f"--source must be bus or motioncapture:SYSTEM:HOST, got {args.source!r}")
    STATE["json"] = args.json
    return args


if __name__ == "__main__":
    sys.exit(common.main_wrapper(NAME, run, abort, parse_args()))
