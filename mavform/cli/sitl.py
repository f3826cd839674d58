"""``mavform sitl`` (also ``python -m sitl``): N simulated PX4-like quadrotors over UDP."""

from __future__ import annotations

import argparse
import json
import math
import os
import signal
import sys
import time

from mavform import cli
from mavform.cli import CliError


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--vehicles", "-n", type=int, default=1, metavar="N",
                   help="number of vehicles (system ids 1..N)")
    p.add_argument("--speed", type=float, default=1.0, metavar="F",
                   help="run F times faster than real time (as PX4_SIM_SPEED_FACTOR)")
    cli.add_duration(p, "stop after S simulated seconds")
    cli.add_seed(p)
    p.add_argument("--vision", choices=("internal", "external"), default="internal",
                   help="position source: the vehicle's own sensor (fly with no ground station), "
                        "or only the VISION_POSITION_ESTIMATE/ODOMETRY it receives (MOCAP-only PX4)")
    p.add_argument("--host", default="127.0.0.1", help="address to bind and send to (loopback)")
    p.add_argument("--api-port", type=int, default=14540,
                   help="vehicle i's API link sends to this port + i (MAVSDK udpin)")
    p.add_argument("--api-local-port", type=int, default=14580,
                   help="vehicle i's API link binds this port + i")
    p.add_argument("--gcs-port", type=int, default=14550, help="GCS link sends here (QGroundControl)")
    p.add_argument("--gcs-local-port", type=int, default=18570,
                   help="vehicle i's GCS link binds this port + i")
    p.add_argument("--no-gcs", action="store_true", help="no GCS link")
    p.add_argument("--param", action="append", default=[], metavar="NAME=VALUE",
                   help="parameter override for every vehicle (repeatable), e.g. MFM_CTRL_INT=1")
    p.add_argument("--battery-mah", type=float, default=2200.0, metavar="MAH",
                   help="capacity of the simulated pack (the firmware is told BAT1_CAPACITY)")
    cli.add_profile(p)
    p.add_argument("--mass-error", type=float, default=0.0, metavar="FRAC",
                   help="real mass = model mass x (1 + FRAC), e.g. 0.1")
    p.add_argument("--start", action="append", default=[], metavar="X,Y",
                   help="start position on the floor (NED m) of vehicle 1, 2, ... (repeat per "
                        "vehicle; the rest get the default row)")
    p.add_argument("--bus", metavar="URL",
                   help="publish the simulated MOCAP (rigid body i = vehicle sysid i, 50 Hz, "
                        "capture times in UNIX seconds) onto this bus, e.g. mqtt://127.0.0.1:1883")
    p.add_argument("--fleet-name", default="default", help="bus namespace (topic prefix)")
    cli.add_inject(p, "inject a vehicle-side fault at a simulated time (repeatable): mocap_*, "
                      "link_loss/delay/cut, motor_weak, gust, mass, battery; e.g. "
                      "link_cut:vehicle=2,at=30,for=3 (docs/safety.md)")
    cli.add_signing_key(p, ": every frame sent is signed, unsigned or wrongly signed commands "
                           "and setpoints are refused")
    p.add_argument("--geofence", metavar="XMIN,YMIN,ZMIN,XMAX,YMAX,ZMAX",
                   help="a geofence box (NED m) for every vehicle; a breach triggers GF_ACTION "
                        "(GF_MAX_HOR_DIST / GF_MAX_VER_DIST work too, with --param)")
    from mavform.view import live

    live.add_arguments(p)
    p.add_argument("--json", action="store_true", help="print the exit summary as JSON on stdout")


def parse_params(items: list[str]) -> dict:
    from sitl.params import ParamStore

    out = {}
    store = ParamStore()
    for item in items:
        if "=" not in item:
            raise CliError(f"--param expects NAME=VALUE, got {item!r}", 2)
        name, _, value = item.partition("=")
        name = name.strip().upper()
        if name not in store:
            raise CliError(f"--param: unknown parameter {name!r}", 2)
        try:
            out[name] = float(value)
            store.set(name, out[name])
        except ValueError as exc:
            raise CliError(f"--param {name}: {exc}", 2) from None
    return out


def check_args(args) -> dict:
    """Refuse bad flags (one line, exit 2) before anything heavy is imported or bound;
    returns the parameter overrides."""
    if not 1 <= args.vehicles <= 250:
        raise CliError(f"--vehicles must be in 1..250, got {args.vehicles}", 2)
    if not 0 < args.speed < math.inf:
        raise CliError(f"--speed must be a finite number > 0, got {args.speed}", 2)
    if not -0.5 < args.mass_error < 1.0:
        raise CliError(f"--mass-error must be in (-0.5, 1), got {args.mass_error}", 2)
    args.world = cli.world_profile(getattr(args, "profile", None))
    if args.seed < 0:
        raise CliError(f"--seed must be >= 0, got {args.seed}", 2)
    if not 0 < args.battery_mah < math.inf:
        raise CliError(f"--battery-mah must be a number > 0, got {args.battery_mah}", 2)
    n = args.vehicles
    for flag, port, count in (("--api-port", args.api_port, n),
                              ("--api-local-port", args.api_local_port, n),
                              ("--gcs-port", args.gcs_port, 1),
                              ("--gcs-local-port", args.gcs_local_port, n)):
        if not 1 <= port <= 65535 - (count - 1):
            raise CliError(f"{flag} must be in 1..{65535 - (count - 1)} for {count} "
                           f"port(s), got {port}", 2)
    # A vehicle must never send to a port the simulator itself is bound to (with the
    # defaults, vehicle 40's API link would feed vehicle 0's), nor bind one port twice.
    local = [("--api-local-port", range(args.api_local_port, args.api_local_port + n))]
    if not args.no_gcs:
        local.append(("--gcs-local-port", range(args.gcs_local_port, args.gcs_local_port + n)))
    remote = [("--api-port", range(args.api_port, args.api_port + n))]
    if not args.no_gcs:
        remote.append(("--gcs-port", range(args.gcs_port, args.gcs_port + 1)))
    pairs = [(a, b) for i, a in enumerate(local) for b in local[i + 1:]]
    pairs += [(a, b) for a in remote for b in local]
    for (fa, ra), (fb, rb) in pairs:
        if ra.start < rb.stop and rb.start < ra.stop:
            raise CliError(f"{fa} {ra.start}..{ra.stop - 1} overlaps {fb} {rb.start}..{rb.stop - 1} "
                           f"for {n} vehicle(s); move one of them", 2)
    starts = []
    for i, item in enumerate(args.start):
        try:
            xy = [float(v) for v in item.split(",")]
        except ValueError:
            xy = []
        if len(xy) != 2 or not all(math.isfinite(v) for v in xy):
            raise CliError(f"--start expects X,Y (m), got {item!r}", 2)
        starts.append((xy[0], xy[1], 0.0))
    if len(starts) > n:
        raise CliError(f"{len(starts)} --start positions for {n} vehicle(s)", 2)
    args.starts = starts
    args.faults = cli.parse_faults(getattr(args, "inject", None))
    args.key = cli.signing_key(getattr(args, "signing_key", None))
    args.fence = None
    if getattr(args, "geofence", None):
        try:
            v = [float(x) for x in args.geofence.split(",")]
        except ValueError:
            v = []
        if len(v) != 6 or not all(math.isfinite(x) for x in v) or \
                not all(v[i] < v[i + 3] for i in range(3)):
            raise CliError("--geofence expects XMIN,YMIN,ZMIN,XMAX,YMAX,ZMAX (NED m) with "
                           f"min < max, got {args.geofence!r}", 2)
        args.fence = tuple((v[i], v[i + 3]) for i in range(3))
    return parse_params(args.param)


def build_world(args):
    params = check_args(args)
    from mavform.core.model import QuadParams
    from sitl.commander.vehicle import VehicleConfig
    from sitl.world import MocapConfig, World, WorldConfig, default_starts

    model = QuadParams()
    true = model.with_(m=model.m * (1 + args.mass_error)) if args.mass_error else None
    starts = default_starts(args.vehicles)
    starts[: len(args.starts)] = args.starts
    kind = args.world
    vcs = [VehicleConfig(**kind.vehicle(args.seed, i + 1, start=starts[i], vision=args.vision,
                                        params=dict(params), model=model, true_params=true,
                                        geofence=getattr(args, "fence", None),
                                        battery_mah=args.battery_mah))
           for i in range(args.vehicles)]
    world = World(WorldConfig(n=args.vehicles, seed=args.seed, vision=args.vision, vehicles=vcs,
                              mocap=MocapConfig(**kind.mocap())))
    if getattr(args, "key", None) is not None:
        for ap in world.autopilots:
            ap.enable_signing(args.key)
    return world


def run(args) -> int:
    check_args(args)
    from rich.console import Console

    from sitl.server import PortInUse, Ports, Server

    err = Console(stderr=True)
    from mavform.view.live import open_live, sitl_frames

    view = open_live(args, "mavform sitl")
    from sitl import fw

    # Compile (first run) or load the 1 kHz step now, before the real-time loop.
    with err.status("loading the simulator's firmware step (compiled on the first run only)",
                    spinner="dots"):
        fw.load()
    world = build_world(args)
    injector = None
    if args.faults:
        from mavform.sim.faults import FaultInjector

        def say(t, text):
            err.print(f"[magenta]fault[/] t={t:.2f} s: {text}")

        try:
            injector = FaultInjector(args.faults, world, None, seed=args.seed, say=say)
        except ValueError as exc:
            raise CliError(f"--inject: {exc}", 2) from None
        injector.attach(world)
    ports = Ports(host=args.host, api_remote=args.api_port, api_local=args.api_local_port,
                  gcs_remote=args.gcs_port, gcs_local=args.gcs_local_port, gcs=not args.no_gcs)
    bus = None
    on_frames = None
    if args.bus:
        from mavform.bus import BusError, make_bus

        try:
            bus = make_bus(args.bus, fleet=args.fleet_name, client_id=f"mavform-sitl-{os.getpid()}")
        except (BusError, ValueError) as exc:
            raise CliError(f"bus {args.bus}: {exc}") from None
        on_frames = _mocap_publisher(bus, lambda t: server.unix_time_of(t),
                                     injector.filter_frame if injector is not None else None)
    if view is not None:
        if args.fence is not None:
            from mavform.station.plans import Box

            view.room(None, Box(*zip(*args.fence)))
        on_frames = sitl_frames(view, world, lambda t: server.unix_time_of(t), inner=on_frames)
        err.print(f"live view on {view.url} (Foxglove: Open connection, Foxglove WebSocket)")
    try:
        server = Server(world, ports, speed=args.speed, on_frames=on_frames)
    except PortInUse as exc:
        if bus is not None:
            bus.close()
        if view is not None:
            view.close()
        hint = " (another simulator running? pick other ports)" if "in use" in str(exc) else ""
        raise CliError(f"{exc}{hint}") from None
    err.print(f"[bold]mavform sitl[/]: {args.vehicles} vehicle(s), vision {args.vision}, "
              f"speed x{args.speed:g}, seed {args.seed}, world {args.world.name}"
              f"{', MAVLink signing on' if args.key is not None else ''}")
    if args.world.radio() is not None:
        err.print(f"  the {args.world.name} profile's \\[radio] is flown by `mavform demo` only: "
                  "over UDP the link is the real network's")
    for line in server.endpoints():
        err.print("  " + line)
    if args.vision == "external":
        from sitl.params import EXTERNAL_VISION_PARAMS

        ps = world.vehicles[0].params
        err.print("  MOCAP-only airframe (as docs/real-drone.md sets on a real PX4): "
                  + ", ".join(f"{k}={ps[k]:g}" for k in EXTERNAL_VISION_PARAMS))
        err.print("  no global position until a client sends SET_GPS_GLOBAL_ORIGIN "
                  "(Hold is not armable before that; the ground stations send it)")
    signal.signal(signal.SIGTERM, lambda *_: server.stop())
    wall0 = time.monotonic()
    try:
        server.run(args.duration)
    except KeyboardInterrupt:
        pass
    finally:
        server.close()
        if bus is not None:
            bus.close()
        if view is not None:
            view.close()
    wall = time.monotonic() - wall0
    summary = world.summary()
    summary.update({"wall_s": wall, "udp": server.stats})
    if injector is not None:
        summary["faults"] = [{"t": round(t, 3), "fault": x} for t, x in injector.applied]
    if args.key is not None:
        summary["signing_refused"] = [ap.signing_refused for ap in world.autopilots]
    if args.json:
        print(json.dumps(summary))
    else:
        err.print(f"simulated {summary['sim_s']:.1f} s in {wall:.1f} s wall; "
                  f"{server.stats['rx']} datagrams in, {server.stats['tx']} out")
        for v in summary["vehicles"]:
            err.print(f"  sysid {v['sysid']}: {v['mode']}, {'armed' if v['armed'] else 'disarmed'}, "
                      f"{'CRASHED' if v['crashed'] else ('landed' if v['landed'] else 'in air')}, "
                      f"at ({', '.join(f'{c:.2f}' for c in v['pos'])}) m, "
                      f"battery {v['battery'] * 100:.0f} %")
        for c in summary["crashes"]:
            err.print(f"  [red]crash[/] t={c['t']} s sysid {c['sysid']}: {c['why']}")
    return 0


def _mocap_publisher(bus, clock, frame_filter=None):
    """Frames from simulated time to UNIX time (the time base MOCAP frames carry between
    machines), onto the bus. ``clock`` maps simulated seconds to UNIX seconds;
    ``frame_filter`` (the fault injector's) may change a frame first."""
    import dataclasses

    def publish(frames):
        for f in frames:
            if frame_filter is not None:
                f = frame_filter(f)
            bus.publish_frame(dataclasses.replace(
                f, t_capture=clock(f.t_capture), t_received=clock(f.t_received)))

    return publish


def main(argv=None) -> int:
    """``python -m sitl``: the same as ``mavform sitl``."""
    from mavform.cli import main as cli_main

    return cli_main(["sitl", *(sys.argv[1:] if argv is None else argv)])
