"""``mavform mocap``: publish MOCAP frames (a real system or a recorded log) on the bus.

Sources (``--source``):

- ``motioncapture:SYSTEM:HOST`` (or just ``SYSTEM:HOST``): a real system through
  the ``motioncapture`` package, e.g. ``motioncapture:optitrack:10.0.0.5``;
  ``--axes`` gives its axis convention, ``--body-map`` its rigid-body names.
- ``replay:FILE``: a frame log written with ``--record`` (or
  :class:`mavform.mocap.FrameRecorder`), at ``--speed``.
- ``sim``: nothing to do here: ``mavform sitl --bus URL`` publishes the
  simulated MOCAP itself.

Progress (rate, bodies seen, bus state) goes to stderr; ``--json`` prints a
summary object on stdout at the end. Ctrl-C stops cleanly.
"""

from __future__ import annotations

import argparse
import collections
import json
import logging
import math
import time

from mavform import cli
from mavform.cli import CliError, ints


def _body_map(text: str) -> dict[str, int]:
    out = {}
    for item in text.split(","):
        if not item.strip():
            continue
        name, sep, bid = item.rpartition("=")
        if not sep or not name.strip():
            raise argparse.ArgumentTypeError(f"expected NAME=ID,..., got {item!r}")
        try:
            out[name.strip()] = int(bid)
        except ValueError:
            raise argparse.ArgumentTypeError(f"body id must be an integer in {item!r}") from None
    return out


def add_arguments(p) -> None:
    p.add_argument("--source", required=True, metavar="SPEC",
                   help="motioncapture:SYSTEM:HOST | replay:FILE | sim")
    p.add_argument("--bus", default="mqtt://127.0.0.1:1883", metavar="URL",
                   help="mqtt://HOST:PORT, or inproc for a dry run (nothing leaves the process)")
    p.add_argument("--fleet", default="default", help="fleet name (second level of the MQTT topics)")
    p.add_argument("--bodies", type=ints, metavar="ID,ID", help="publish only these body ids")
    cli.add_duration(p, "stop after S seconds")
    p.add_argument("--speed", type=float, default=1.0, help="replay speed factor")
    p.add_argument("--loop", action="store_true", help="replay: start again at the end")
    p.add_argument("--axes", default="z-up", choices=["z-up", "y-up", "enu", "ned"],
                   help="axis convention of the MOCAP system (y-up: OptiTrack Motive's default)")
    p.add_argument("--body-map", type=_body_map, metavar="NAME=ID,...",
                   help="rigid-body names to ids (default: names that are or end in a number)")
    p.add_argument("--latency", type=float, default=0.0, metavar="S",
                   help="known MOCAP latency subtracted from the receive time")
    p.add_argument("--record", metavar="FILE", help="also write the published frames to a log")
    p.add_argument("--client-id", help="MQTT client id (default mavform-host-pid-xxxx)")
    p.add_argument("--connect-timeout", type=float, default=5.0, metavar="S",
                   help="give up if the broker cannot be reached within S seconds")
    p.add_argument("--json", action="store_true", help="print only a JSON summary on stdout at the end")


def open_source(spec: str, args: argparse.Namespace):
    """The :class:`~mavform.mocap.MocapSource` of a ``--source`` SPEC (``CliError`` if bad)."""
    from mavform.mocap import (
        MOTIONCAPTURE_SYSTEMS,
        MocapSourceError,
        MotionCaptureSource,
        ReplaySource,
    )

    spec = (spec or "").strip()
    kind, _, rest = spec.partition(":")
    kind = kind.lower()
    if kind in MOTIONCAPTURE_SYSTEMS:  # shorthand optitrack:HOST
        kind, rest = "motioncapture", spec
    try:
        if kind == "sim":
            raise CliError("--source sim: nothing to publish from here; `mavform sitl --bus URL` "
                           "publishes its simulated MOCAP itself", code=2)
        if kind == "replay":
            if not rest:
                raise CliError("--source replay:FILE needs a file", code=2)
            if not (math.isfinite(args.speed) and args.speed > 0):
                raise CliError(f"--speed must be positive, got {args.speed:g}", code=2)
            return ReplaySource(rest, speed=args.speed, loop=args.loop, bodies=args.bodies)
        if kind == "motioncapture":
            system, _, host = rest.partition(":")
            if not system or not host:
                raise CliError(f"bad --source {spec!r}: expected motioncapture:SYSTEM:HOST, "
                               f"e.g. motioncapture:optitrack:10.0.0.5", code=2)
            return MotionCaptureSource(system.lower(), host, axes=args.axes, body_map=args.body_map,
                                       bodies=args.bodies, latency=args.latency)
    except MocapSourceError as exc:
        raise CliError(str(exc)) from None
    raise CliError(f"bad --source {spec!r}: expected motioncapture:SYSTEM:HOST, replay:FILE or sim",
                   code=2)


def _ticks(source, period: float = 0.25):
    """Frames of a source, with None every ``period`` s of silence (to refresh and time out)."""
    read = getattr(source, "read", None)
    if read is not None:
        while True:
            yield read(period)
    else:
        yield from source.frames()


class _Status:
    """Counters and the status table for stderr."""

    def __init__(self, source_name: str, bus_url: str):
        self.source = source_name
        self.bus_url = bus_url
        self.t0 = time.monotonic()
        self.n = 0
        self.recent: collections.deque = collections.deque()
        self.bodies: dict[int, list] = {}  # id -> [frames, tracked, last pos]
        self.last_latency = math.nan

    def add(self, frame, t_wall: float) -> None:
        now = time.monotonic()
        self.n += 1
        self.recent.append(now)
        while self.recent and now - self.recent[0] > 1.0:
            self.recent.popleft()
        for bid, b in frame.bodies.items():
            e = self.bodies.setdefault(bid, [0, 0, None])
            e[0] += 1
            if b.is_valid():
                e[1] += 1
                e[2] = b.pos
        self.last_latency = t_wall - frame.t_capture

    def rate(self) -> float:
        now = time.monotonic()
        while self.recent and now - self.recent[0] > 1.0:
            self.recent.popleft()
        return float(len(self.recent))

    def render(self, bus):
        from rich.table import Table

        st = bus.status()
        up = "[green]connected[/]" if st.connected else "[red]disconnected[/]"
        t = Table(title=f"mavform mocap: {self.source} -> {self.bus_url} ({up})", title_justify="left")
        t.add_column("body", justify="right")
        t.add_column("frames", justify="right")
        t.add_column("tracked", justify="right")
        t.add_column("N, E, D (m)", justify="right")
        for bid in sorted(self.bodies):
            n, tr, pos = self.bodies[bid]
            p = "-" if pos is None else f"{pos[0]:+.3f}, {pos[1]:+.3f}, {pos[2]:+.3f}"
            t.add_row(str(bid), str(n), f"{100.0 * tr / max(n, 1):.0f} %", p)
        lat = "" if not math.isfinite(self.last_latency) else f"  age at publish {self.last_latency * 1e3:.1f} ms"
        t.caption = (f"{self.n} frames, {self.rate():.1f} Hz, {time.monotonic() - self.t0:.0f} s{lat}")
        return t

    def line(self, bus) -> str:
        up = "connected" if bus.status().connected else "DISCONNECTED"
        ids = ",".join(str(b) for b in sorted(self.bodies)) or "none"
        return f"{self.n} frames, {self.rate():.1f} Hz, bodies {ids}, bus {up}"

    def summary(self, bus) -> dict:
        s = bus.stats()
        dt = time.monotonic() - self.t0
        return {
            "source": self.source, "bus": self.bus_url, "frames": self.n, "seconds": round(dt, 3),
            "rate_hz": round(self.n / dt, 2) if dt > 0 else 0.0,
            "bodies": {str(b): {"frames": v[0], "tracked": v[1]} for b, v in sorted(self.bodies.items())},
            "refused": s.refused, "offline": s.offline,
        }


def run(args) -> int:
    from rich.console import Console

    if args.duration is not None and not (math.isfinite(args.duration) and args.duration > 0):
        raise CliError(f"--duration must be positive, got {args.duration:g}", code=2)
    console = Console(stderr=True)
    # warnings (broker lost, unknown rigid bodies, ...) print above the live table
    from rich.logging import RichHandler

    handler = RichHandler(console=console, show_path=False, show_time=False, markup=False)
    pkg_log = logging.getLogger("mavform")
    old_level = pkg_log.level
    pkg_log.addHandler(handler)
    if pkg_log.getEffectiveLevel() > logging.INFO:
        pkg_log.setLevel(logging.INFO)
    try:
        return _run(args, console)
    finally:
        pkg_log.removeHandler(handler)
        pkg_log.setLevel(old_level)


def _run(args, console) -> int:
    from rich.live import Live

    from mavform.bus import BusConnectionError, MqttBus, make_bus
    from mavform.mocap import FrameRecorder, MocapSourceError

    source = open_source(args.source, args)
    recorder = None
    bus = None
    try:
        try:
            bus = make_bus(args.bus, fleet=args.fleet, client_id=args.client_id,
                           connect_timeout=args.connect_timeout)
        except BusConnectionError as exc:
            raise CliError(str(exc)) from None
        bus_url = bus.url if isinstance(bus, MqttBus) else "inproc (dry run)"
        if args.record:
            try:
                recorder = FrameRecorder(args.record, source=source.name)
            except MocapSourceError as exc:
                raise CliError(str(exc)) from None
        status = _Status(source.name, bus_url)
        if not args.json:
            axes = getattr(source, "axes", None)
            console.print(f"[bold]mavform mocap[/]: {source.name} -> {bus_url}, fleet {args.fleet}"
                          + (f", axes {axes}" if axes else "") + "  (Ctrl-C to stop)")
        t_end = None if args.duration is None else time.monotonic() + args.duration
        live = None
        if console.is_terminal and not args.json:
            live = Live(status.render(bus), console=console, refresh_per_second=4, transient=False)
            live.start()
        t_show = time.monotonic()
        interrupted = False
        try:
            for frame in _ticks(source):
                now = time.monotonic()
                if t_end is not None and now >= t_end:
                    break
                if frame is not None:
                    bus.publish_frame(frame)
                    status.add(frame, time.time())
                    if recorder is not None:
                        recorder.write(frame)
                if now - t_show >= (0.25 if live is not None else 5.0):
                    t_show = now
                    if live is not None:
                        live.update(status.render(bus))
                    elif not args.json:
                        console.print(status.line(bus))
        except KeyboardInterrupt:
            interrupted = True
        except MocapSourceError as exc:
            raise CliError(str(exc)) from None
        finally:
            if live is not None:
                live.update(status.render(bus))
                live.stop()
        summary = status.summary(bus)
        summary["interrupted"] = interrupted
        if args.json:
            print(json.dumps(summary))
        else:
            console.print(f"published {summary['frames']} frames in {summary['seconds']:.1f} s "
                          f"({summary['rate_hz']:.1f} Hz)" + (" (interrupted)" if interrupted else ""))
        return 0
    finally:
        source.close()
        if recorder is not None:
            recorder.close()
        if bus is not None:
            bus.close()
