"""``mavform leader`` / ``mavform follower``: one ground station process per drone.

The real-time shell around :class:`mavform.station.groundstation.GroundStation`: MAVLink
through pymavlink (UDP or serial), MOCAP frames and fleet traffic from the bus,
a 50 Hz cycle on absolute deadlines, a live status line, a flight log flushed
every second. Times are UNIX seconds (``time.time()``), the time base MOCAP
frames and bus messages carry between machines (keep the machines on NTP).

Every failsafe is printed on the terminal (stderr) as it happens, whatever
``--quiet`` says, and written to the events CSV. ``--signing-key`` turns on MAVLink 2
signing; ``--deadman S`` lands (after a hold) when a fleet commander's heartbeat,
once heard, is silent for S seconds. The ``--json`` summary counts the 50 Hz cycles
that missed their deadline.

The cycle's grid of absolute deadlines follows the MOCAP frames' arrival
(:func:`cycle_shift`): each deadline falls a few milliseconds after a frame is due,
so that each cycle sees the frame of its period. On a grid of its own, a deadline
that falls where the frames arrive sees, with a millisecond of jitter, two frames in
one cycle and none in the next: 40-48 Hz of fresh MOCAP per cycle out of 50
(measured), whatever the broker and the network do.
"""

from __future__ import annotations

import argparse
import cmath
import gc
import json
import math
import os
import signal
import time
from pathlib import Path

from mavform import cli
from mavform.cli import CliError, floats


def add_arguments(p: argparse.ArgumentParser, role: str) -> None:
    """The options of the ``role`` station: most shared, defaults by role, then its own."""
    own, other = (1, 2) if role == "leader" else (2, 1)
    p.add_argument("--connect", metavar="URL",
                   help="MAVLink URL of the vehicle (udpin://HOST:PORT, udpout://HOST:PORT, "
                        "serial:///dev/ttyUSB0:921600); default its PX4 SITL port, "
                        "udpin://127.0.0.1:(14540 + system id - 1), as mavform sitl sends there")
    p.add_argument("--sysid", type=int, default=own, help="the vehicle's MAVLink system id")
    p.add_argument("--bus", default="mqtt://127.0.0.1:1883", metavar="URL",
                   help="bus carrying MOCAP frames and fleet traffic (mqtt://HOST:PORT)")
    p.add_argument("--fleet-name", default="default", help="bus namespace (topic prefix)")
    p.add_argument("--name", default=role, help="this station's name (logs, bus)")
    p.add_argument("--body", type=int, default=own, help="own rigid body id ('the UAV')")
    p.add_argument("--other", default=str(other), metavar="ID[,ID...]",
                   help="the other drones' rigid bodies ('the obstacle')")
    p.add_argument("--fleet", metavar="FILE",
                   help="take name, ids, bodies, offset and plan from this fleet file (with --name)")
    p.add_argument("--takeoff-height", type=float, metavar="M",
                   help="takeoff height above the floor (m); default the plan's first waypoint")
    p.add_argument("--min-separation", type=float, default=0.6, metavar="M",
                   help="no setpoint closer than this to another body")
    p.add_argument("--log", default="mavform-logs", metavar="DIR", help="flight-log folder")
    p.add_argument("--connect-timeout", type=float, default=10.0, metavar="S",
                   help="give up when the vehicle or MOCAP is not heard within S seconds")
    cli.add_duration(p, "land after S seconds at the latest")
    p.add_argument("--pos-sigma", type=float, default=0.001, metavar="M",
                   help="MOCAP position accuracy stated in the vision covariance")
    cli.add_signing_key(p, " (the vehicle's); unsigned or wrongly signed vehicle messages are "
                           "refused")
    p.add_argument("--deadman", type=float, metavar="S",
                   help="hold, then land, when the fleet commander's heartbeat (once heard) is "
                        "silent for S seconds")
    p.add_argument("--all-streams", action="store_true",
                   help="leave the vehicle's streams at their default (full) rates instead of "
                        "asking only for what the station uses")
    p.add_argument("--quiet", action="store_true",
                   help="no live status on the terminal (failsafes are still printed)")
    p.add_argument("--json", action="store_true", help="print a JSON summary on stdout at exit")
    from mavform.view import live

    live.add_arguments(p)
    if role == "leader":
        p.add_argument("--plan", default="box", help="hover, box or a plan file (TOML)")
        return
    p.add_argument("--offset", type=floats, default=[-1.0, 0.0, 0.0], metavar="X,Y,Z",
                   help="desired = leader + offset (NED m)")
    p.add_argument("--offset-frame", choices=("world", "heading"), default="world",
                   help="offset in the world frame or rotating with the leader's heading")
    p.add_argument("--leader-name", default="leader", help="the leader station's name on the bus")
    p.add_argument("--plan", help="the leader's plan, to check the offset path before flight")


#: How long after the frames' mean arrival the station's cycle runs (s): a quarter of
#: the 20 ms period, beyond the arrival jitter of a loaded 2-core machine (p99 3 ms
#: from one frame to the next through mosquitto, measured), and as much before the
#: next frame.
FRAME_MARGIN_S = 0.005


def cycle_shift(arrivals, origin: float, period: float, margin: float = FRAME_MARGIN_S,
                min_coherence: float = 0.3) -> float:
    """How far to move a cycle grid ``origin + k * period`` (s) so that its deadlines
    fall ``margin`` after the frames' arrival, in (-period/2, period/2]; 0 when fewer
    than 10 arrivals or when they keep no common phase on this grid (a MOCAP at
    another rate: the resultant length of their phases is below ``min_coherence``;
    it is ~0 for 40, 60, 100 or 120 Hz frames on a 50 Hz grid, and 0.64 for 50 Hz
    frames with 3 ms of jitter, as while a fleet's processes start on two CPUs).

    ``arrivals`` are receive times (s, the grid's clock) of frames at ``1 / period`` Hz.
    """
    arr = list(arrivals)
    if len(arr) < 10:
        return 0.0
    z = sum(cmath.exp(2j * math.pi * ((t - origin) % period) / period) for t in arr) / len(arr)
    if abs(z) < min_coherence:
        return 0.0
    phase = (cmath.phase(z) / (2 * math.pi)) * period          # mean arrival, in the grid
    shift = (phase + margin) % period
    return shift - period if shift > period / 2 else shift


def _station_overrides(args) -> dict:
    over = {}
    if getattr(args, "deadman", None) is not None:
        if not args.deadman > 0:
            raise CliError(f"--deadman must be > 0 s, got {args.deadman}", 2)
        over["bus_timeout"] = args.deadman
    if getattr(args, "all_streams", False):
        over["streams"] = "default"
    return over


def station_config(args):
    from mavform.station.groundstation import StationConfig
    from mavform.station.plans import load_plan

    if args.fleet:
        from mavform.sim.faults import load_fleet_with_faults
        from mavform.station.formation import station_configs

        fleet, _ = load_fleet_with_faults(args.fleet)      # [faults] is for the simulator
        cfgs = {c.name: c for c in station_configs(fleet, **_station_overrides(args))}
        if args.name not in cfgs:
            raise CliError(f"{args.fleet}: no vehicle named {args.name!r} (have {sorted(cfgs)})", 2)
        cfg = cfgs[args.name]
        if cfg.role != args.role:
            raise CliError(f"{args.fleet}: vehicle {args.name!r} is a {cfg.role}, not a {args.role}", 2)
        return cfg
    try:
        others = tuple(int(v) for v in str(args.other).split(",") if v.strip())
    except ValueError:
        raise CliError(f"--other expects rigid-body ids like 2 or 2,3, got {args.other!r}", 2) from None
    kw = dict(name=args.name, role=args.role, sysid=args.sysid, own_body=args.body,
              other_bodies=others, min_separation=args.min_separation, pos_sigma=args.pos_sigma,
              **_station_overrides(args))
    plan = load_plan(args.plan) if getattr(args, "plan", None) else None
    if args.role == "leader":
        kw["plan"] = plan
        kw["takeoff_height"] = args.takeoff_height or -plan.waypoints[0].pos[2]
    else:
        if len(args.offset) != 3:
            raise CliError(f"--offset needs 3 numbers, got {len(args.offset)}", 2)
        kw.update(offset=tuple(args.offset), offset_frame=args.offset_frame,
                  leader_name=args.leader_name, leader_body=others[0] if others else None)
        if args.takeoff_height:
            kw["takeoff_height"] = args.takeoff_height
        elif plan is not None:
            kw["takeoff_height"] = -(plan.waypoints[0].pos[2] + args.offset[2])
    cfg = StationConfig(**kw)
    if plan is not None:
        from mavform.station.planning import preflight_check

        offsets = [tuple(args.offset)] if args.role == "follower" else []
        problems = preflight_check(plan, offsets=offsets, offset_frame=getattr(args, "offset_frame", "world"))
        if problems:
            raise CliError(f"preflight check failed: {problems[0]}", 2)
    return cfg


def run(args) -> int:
    from rich.console import Console

    err = Console(stderr=True)
    cfg = station_config(args)
    if args.connect is None:
        from mavform.link import api_port

        args.connect = f"udpin://127.0.0.1:{api_port(cfg.sysid)}"
    conn, key = _open_link(args)
    bus = _open_bus(args, cfg)
    station = _StationLoop(args, cfg, conn, key, bus, err)
    err.print(f"[bold]mavform {cfg.role}[/] {cfg.name}: vehicle sysid {cfg.sysid} on {args.connect}, "
              f"body {cfg.own_body}, others {list(cfg.other_bodies)}, bus {args.bus}")
    rc = station.run()
    if not args.quiet:
        err.print()
    gs = station.gs
    if args.json:
        print(json.dumps(station.summary()))
    else:
        err.print(f"{cfg.name}: {gs.phase}; {gs.vision_sent} vision messages, "
                  f"{gs.setpoints_sent} setpoints; log in {station.folder}/")
    return rc


def _open_link(args):
    """``(connection, signing key or None)``: the vehicle's MAVLink link, signed with
    ``--signing-key`` if given."""
    from mavform import link as ml

    key = cli.signing_key(args.signing_key)
    try:
        conn = ml.open_link(args.connect, exclusive=True)
    except ml.PortTaken as exc:
        raise CliError(f"{exc} (a station for this vehicle already running? one station "
                       "per vehicle, or give --connect)", 2) from None
    except ValueError as exc:
        raise CliError(str(exc)) from None
    if key is not None:
        ml.setup_signing(conn, key)
    return conn, key


def _open_bus(args, cfg):
    from mavform.bus import BusError, make_bus

    try:
        return make_bus(args.bus, fleet=args.fleet_name, client_id=f"mavform-{cfg.name}-{os.getpid()}")
    except (BusError, ValueError) as exc:
        raise CliError(f"bus {args.bus}: {exc}") from None


class _StationLoop:
    """The station's 50 Hz loop on absolute deadlines: MAVLink and bus in, a
    :class:`GroundStation` step per cycle, state out on the bus, start-up checks, the
    operator's stop; it counts cycles and missed deadlines for the summary."""

    PERIOD = 0.02

    def __init__(self, args, cfg, conn, key, bus, err):
        from mavform.bus import CommandTracker, Kind
        from mavform.core.flightlog import VehicleLogWriter, write_manifest
        from mavform.station.groundstation import GroundStation

        self.args, self.cfg, self.conn, self.key, self.bus, self.err = args, cfg, conn, key, bus, err
        self.sub = bus.subscribe((Kind.FRAME, Kind.STATE, Kind.COMMAND, Kind.HEARTBEAT))
        self.folder = Path(args.log)
        self.log = VehicleLogWriter(self.folder, cfg.name)
        write_manifest(self.folder, {"source": "real", "vehicles": [{
            "name": cfg.name, "role": cfg.role, "sysid": cfg.sysid, "body": cfg.own_body,
            "leader": cfg.leader_name, "offset": list(cfg.offset), "offset_frame": cfg.offset_frame,
            "csv": f"{cfg.name}.csv", "events": f"{cfg.name}-events.csv"}],
            **({"geofence": cfg.geofence.to_dict()} if cfg.geofence is not None else {})})
        from mavform.view.live import open_live, station_bodies

        # --live: the station streams what it knows (its vehicle, the other bodies).
        self.view = open_live(args, f"mavform {cfg.role} {cfg.name}")
        if self.view is not None:
            self.view.room(None, cfg.geofence)
            self.log = self.view.tee(cfg.name, self.log, kind="formation" if
                                     cfg.role == "follower" else "tracking")
        self.gs = GroundStation(cfg, conn.mav, log=self.log)
        if self.view is not None:
            self.log.also = station_bodies(self.gs)
            err.print(f"live view on {self.view.url} (Foxglove: Open connection, "
                      "Foxglove WebSocket)")
        self.orders = CommandTracker()
        self.shown = 0                    # events already printed
        self.cycles = self.late = 0
        self.max_late = 0.0
        self.stop_requested = False
        signal.signal(signal.SIGTERM, lambda *_: setattr(self, "stop_requested", True))
        self.t0 = time.time()
        self.grid = self.t0            # the cycle's deadlines: grid + k * PERIOD (cycle_shift)
        self.arrivals: list[float] = []
        self.k = 0
        self.last_state = 0.0
        self.frames_seen = 0
        self.land_sent = False
        self.waited: list = []

    def run(self) -> int:
        """Fly until the station is done (0) or aborted (1), or Ctrl-C (130: LAND sent
        if flying); closes the log, the bus and the link."""
        from mavform import link as ml

        gs = self.gs
        rc = 0
        # The set-up's objects live as long as the process: frozen, a full collection
        # scans only what the loop makes (~0.1 ms, not ~100 ms of a late MOCAP frame).
        gc.freeze()
        try:
            while True:
                now = time.time()
                self._mavlink_in(now)
                self._bus_in(now)
                deadline = self.grid + (self.k + 1) * self.PERIOD
                if now >= deadline:
                    done = self._cycle(now, deadline)
                    if done is not None:
                        rc = done
                        break
                self.waited = self.sub.wait(max(0.0, min(deadline - time.time(), 0.005)))
        except KeyboardInterrupt:
            if gs.phase not in ("connect", "preflight", "done", "aborted"):
                ml.land(self.conn.mav, self.cfg.sysid)
                gs.event("operator", "Ctrl-C: LAND sent")
            rc = 130
        finally:
            self.log.close()
            self.bus.close()
            self.conn.close()
            if self.view is not None:
                self.view.close()
        return rc

    def _mavlink_in(self, now: float) -> None:
        while True:
            msg = self.conn.recv_msg()
            if msg is None:
                break
            if msg.get_type() != "BAD_DATA":
                self.gs.on_mavlink(now, msg)

    def _bus_in(self, now: float) -> None:
        """Bus in (frames are forwarded as vision at once)."""
        from mavform.bus import FleetCommand, FleetHeartbeat, VehicleState
        from mavform.core.frames import MocapFrame

        gs = self.gs
        inbox = self.waited + self.sub.poll()
        self.waited = []
        for m in inbox:
            if isinstance(m, MocapFrame):
                self.frames_seen += 1
                t = time.time()
                self.arrivals.append(t)
                gs.on_frame(t, m)
            elif isinstance(m, VehicleState):
                if m.name != self.cfg.name:
                    gs.on_bus_state(m)
            elif isinstance(m, (FleetCommand, FleetHeartbeat)):
                cmd = self.orders.feed(m)       # each command once (also a standing order)
                if cmd is not None:
                    gs.on_bus_command(now, str(cmd.command), cmd.seq)
                if isinstance(m, FleetHeartbeat):
                    gs.on_bus_heartbeat(now)

    def _cycle(self, now: float, deadline: float) -> int | None:
        """One 50 Hz cycle; the exit code once the station is done or aborted."""
        args, gs = self.args, self.gs
        lateness = now - deadline
        self.cycles += 1
        if lateness > self.PERIOD:
            self.late += 1          # this cycle started after the next one was due
        self.max_late = max(self.max_late, lateness)
        self.k = int((now - self.grid) / self.PERIOD)
        if len(self.arrivals) >= 25:        # twice a second: follow the frames' phase
            shift = cycle_shift(self.arrivals, self.grid, self.PERIOD)
            self.arrivals.clear()
            if abs(shift) > 0.0015:         # a little hysteresis: no dithering
                self.grid += shift
                self.k = int((now - self.grid) / self.PERIOD)
        gs.step(now)
        self.shown = _show_failsafes(self.err, gs, self.shown, self.t0)
        self._publish_state(now)
        if not args.quiet and self.k % 10 == 0:
            self.err.print(_status(gs), end="\r", highlight=False)
        age = now - self.t0
        self._check_start(now, age)
        if (self.stop_requested or (args.duration and age > args.duration)) and not self.land_sent:
            self.land_sent = True
            gs._land("operator stop" if self.stop_requested else "duration reached")
        if gs.phase in ("done", "aborted"):
            return 0 if gs.phase == "done" else 1
        return None

    def _publish_state(self, now: float) -> None:
        """The vehicle's state on the bus, at 10 Hz once its position is known."""
        if now - self.last_state < 0.1:
            return
        st = self.gs.bus_state(now)
        if all(math.isfinite(v) for v in st.pos):
            self.last_state = now
            self.bus.publish_state(st)

    def _check_start(self, now: float, age: float) -> None:
        """Bad input caught before anything arms: no vehicle, no MOCAP body, not armable."""
        from mavform import link as ml

        args, cfg, gs = self.args, self.cfg, self.gs
        if gs.phase == "connect" and age > args.connect_timeout:
            hint = ""
            if self.key is not None and ml.signing_counts(self.conn)["refused"]:
                hint = (f" ({ml.signing_counts(self.conn)['refused']} unsigned or wrongly "
                        "signed messages refused: does the vehicle use this key?)")
            raise CliError(f"no HEARTBEAT from system {cfg.sysid} on {args.connect} "
                           f"within {args.connect_timeout:g} s{hint}")
        if gs.phase == "preflight" and age > args.connect_timeout:
            if not gs.own.fresh(now, 1.0):
                raise CliError(f"rigid body {cfg.own_body} not seen in MOCAP on {args.bus} "
                               f"({self.frames_seen} frames received)")
            if not gs.armable:
                raise CliError(f"vehicle {cfg.sysid} is not armable (no position fused? "
                               f"last message: {gs.statustext[-1][1] if gs.statustext else '-'})")

    def summary(self) -> dict:
        from mavform import link as ml

        gs, t0 = self.gs, self.t0
        return {"name": self.cfg.name, "phase": gs.phase, "vision_sent": gs.vision_sent,
                "setpoints_sent": gs.setpoints_sent, "frames": self.frames_seen,
                "events": [f"{t - t0:.2f} {k}: {x}" for t, k, x in gs.events[-20:]],
                "failsafes": [f"{t - t0:.2f} {c}: {a}" for t, c, a in gs.failsafes],
                "cycles": self.cycles, "missed_deadlines": self.late,
                "max_late_ms": round(self.max_late * 1e3, 2),
                "signing": ml.signing_counts(self.conn) if self.key is not None else None,
                "log": str(self.folder)}


def _show_failsafes(err, gs, shown: int, t0: float) -> int:
    """Print the station's new failsafe events (and the vehicle's) on the terminal."""
    from mavform.link import vehicle_failsafe

    ev = gs.events
    for t, kind, text in ev[shown:]:
        if kind == "failsafe" or (kind == "vehicle" and vehicle_failsafe(text)):
            who = gs.cfg.name if kind == "failsafe" else f"{gs.cfg.name}'s vehicle"
            err.print(f"\n[bold red]FAILSAFE[/] t={t - t0:.2f} s {who}: {text}", highlight=False)
        elif kind == "fleet":
            err.print(f"\n[bold]fleet[/] t={t - t0:.2f} s {gs.cfg.name}: {text}", highlight=False)
    return len(ev)


def _status(gs) -> str:
    p = gs.own.pos
    pos = "-" if not all(math.isfinite(v) for v in p) else f"({p[0]:+.2f} {p[1]:+.2f} {p[2]:+.2f})"
    lat = gs.last_latency * 1e3 if math.isfinite(gs.last_latency) else float("nan")
    return (f"{gs.cfg.name}: {gs.phase:<9} {gs.mode:<8} {'ARMED' if gs.armed else 'disarmed':<8} "
            f"pos {pos} mocap {lat:4.1f} ms vision {gs.vision_sent}"
            f"{' FAILSAFE ' + gs.failsafe if gs.failsafe else ''}")
