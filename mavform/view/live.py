"""The live view: a flight streamed to Foxglove while it flies (``--live [HOST:PORT]``).

:class:`LiveView` starts the Foxglove SDK's WebSocket server (``foxglove.start_server``,
127.0.0.1:8765 by default) on its own ``foxglove.Context`` and publishes what
:class:`~mavform.view.scene.SceneBuilder` builds (the MCAP export's messages: the same
topics, ``docs/live.md``). What feeds it:

* a ground station: :meth:`LiveView.tee` wraps its flight-log writer, so every row it
  logs (and every event) is also a sample on the live topics (``mavform leader`` /
  ``follower``, and every station of ``mavform demo``'s co-simulation:
  :func:`cosim_observer`); ``also`` adds what else the station knows (the other
  bodies from MOCAP);
* the simulator (``mavform sitl``): :func:`sitl_frames` publishes every vehicle's true
  pose at each MOCAP frame.

Pacing the fast co-simulation to the wall clock (:class:`Pacer`) is a hook of the
shell: the co-simulation itself never sleeps.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable

from mavform.view.scene import Publisher, Sample, SceneBuilder, sample_from_row

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 8765
DEFAULT = f"{DEFAULT_HOST}:{DEFAULT_PORT}"


def parse_address(text: str | None) -> tuple[str, int]:
    """``(host, port)`` of ``HOST:PORT``, ``:PORT`` or ``PORT`` (host 127.0.0.1), or
    the default 127.0.0.1:8765 for None/empty; raises ValueError naming the problem."""
    if not text:
        return DEFAULT_HOST, DEFAULT_PORT
    host, sep, port = text.strip().rpartition(":")
    if not sep:
        host, port = "", text.strip()
    host = host.strip("[]") or DEFAULT_HOST
    try:
        p = int(port)
    except ValueError:
        raise ValueError(f"--live {text}: expected HOST:PORT, e.g. {DEFAULT} "
                         f"(port {port!r} is not a number)") from None
    if not 0 <= p <= 65535:
        raise ValueError(f"--live {text}: port {p} out of range 0..65535")
    return host, p


class LiveView:
    """The SDK's WebSocket server and the live topics.

    Parameters
    ----------
    host, port : str, int
        Where to serve (port 0: any free port, see :attr:`port`).
    name : str
        The server's name, shown by Foxglove.
    volume, fence : Box or None
        The capture volume and geofence drawn on ``/world/scene``.
    world_every : float
        Republish the frames and the room every this many seconds of sample time
        (the server keeps no history: a client that connects later still gets them).

    Raises
    ------
    ValueError
        The server cannot start (port in use, unknown host): one line saying so.
    """

    def __init__(self, host: str = DEFAULT_HOST, port: int = DEFAULT_PORT, name: str = "mavform",
                 volume=None, fence=None, world_every: float = 1.0):
        import foxglove

        self.context = foxglove.Context()
        try:
            self.server = foxglove.start_server(name=name, host=host, port=port,
                                                context=self.context)
        except RuntimeError as exc:
            why = str(exc).removeprefix("FoxgloveError: ")
            raise ValueError(f"live view: cannot serve on {host}:{port}: {why}") from None
        self.host = host
        self.pub = Publisher(self.context)
        self.builder = SceneBuilder()
        self.volume, self.fence = volume, fence
        self.world_every = world_every
        self._world_t = -math.inf

    @property
    def port(self) -> int:
        return self.server.port

    @property
    def url(self) -> str:
        return f"ws://{self.host}:{self.port}"

    def room(self, volume=None, fence=None) -> None:
        """Set the capture volume and geofence (republished at the next sample)."""
        self.volume, self.fence = volume, fence
        self._world_t = -math.inf

    def _world(self, t: float) -> None:
        if t - self._world_t >= self.world_every or t < self._world_t:
            self._world_t = t
            self.pub.log_all(self.builder.world(t, self.volume, self.fence), t)

    def sample(self, s: Sample) -> None:
        """Publish one vehicle sample (and the room when due)."""
        self._world(s.t)
        self.pub.log_all(self.builder.vehicle(s), s.t)

    def row(self, name: str, row: dict, **kw) -> None:
        """Publish one flight-log row of vehicle ``name`` (:func:`sample_from_row`)."""
        self.sample(sample_from_row(name, row, **kw))

    def event(self, name: str, t: float, kind: str, text: str) -> None:
        topic, msg = self.builder.event(name, t, kind, text)
        self.pub.log(topic, msg, t)

    def tee(self, name: str, log, kind: str = "tracking",
            also: Callable[[float], list] | None = None):
        """A flight-log writer that also streams: rows and events go to ``log`` (may be
        None) and to the live topics of vehicle ``name``; ``also(t)`` returns further
        samples to publish with each row."""
        return _TeeLog(self, name, log, kind, also)

    def close(self) -> None:
        self.server.stop()
        self.pub.close()


class _TeeLog:
    """A :class:`~mavform.core.flightlog.VehicleLogWriter` stand-in: writes through to
    the real writer and publishes each row and event live."""

    def __init__(self, view: LiveView, name: str, log, kind: str, also):
        self.view, self.name, self.log, self.kind, self.also = view, name, log, kind, also

    def row(self, values: dict) -> None:
        if self.log is not None:
            self.log.row(values)
        self.view.row(self.name, values, kind=self.kind)
        if self.also is not None:
            for s in self.also(values["t"]):
                self.view.sample(s)

    def event(self, t: float, kind: str, text: str) -> None:
        if self.log is not None:
            self.log.event(t, kind, text)
        self.view.event(self.name, t, kind, text)

    def flush(self) -> None:
        if self.log is not None:
            self.log.flush()

    def close(self) -> None:
        if self.log is not None:
            self.log.close()

    def __getattr__(self, attr):           # rows, path, ... of the real writer
        return getattr(self.log, attr)


class Pacer:
    """A co-simulation hook ``f(t)`` that holds simulated time to ``pace`` x the wall
    clock (1 real time, 2 twice as fast; 0 or less: no pacing), sleeping in steps of
    ``every`` simulated seconds."""

    def __init__(self, pace: float, every: float = 0.01, clock=time.perf_counter,
                 sleep=time.sleep):
        self.pace, self.every, self.clock, self.sleep = pace, every, clock, sleep
        self._t0 = self._wall0 = None
        self._next = -math.inf

    def __call__(self, t: float) -> None:
        if self.pace <= 0 or t < self._next:
            return
        self._next = t + self.every
        now = self.clock()
        if self._t0 is None:
            self._t0, self._wall0 = t, now
            return
        ahead = self._wall0 + (t - self._t0) / self.pace - now
        if ahead > 0:
            self.sleep(ahead)


def cosim_observer(view: LiveView, pace: float, folder=None):
    """``observe(sim)`` for :func:`mavform.sim.demo.run_demo`: every station's log
    streams live (followers' errors are against their formation slot, the desired
    point), the room is the flight log's (``folder``'s manifest, when given) and the
    returned hook paces the flight (:class:`Pacer`)."""

    def observe(sim):
        if folder is not None:
            import json
            from pathlib import Path

            from mavform.analysis.export import room

            try:
                view.room(*room(json.loads((Path(folder) / "manifest.json").read_text())))
            except (OSError, ValueError):
                pass
        for gs in sim.stations:
            kind = "formation" if gs.cfg.role == "follower" else "tracking"
            gs.log = view.tee(gs.cfg.name, gs.log, kind=kind)
        return Pacer(pace)

    return observe


def station_bodies(gs, timeout: float | None = None, name: str = "body{}"):
    """``also(t)`` for :meth:`LiveView.tee` of a ground station ``gs``: the other rigid
    bodies it tracks from MOCAP (named ``body<id>``, grey when stale), each row."""
    timeout = gs.cfg.other_timeout if timeout is None else timeout

    def also(t):
        out = []
        for bid, tr in gs.others.items():
            if all(math.isfinite(c) for c in tr.pos):
                out.append(Sample(t=t, name=name.format(bid), pos=tuple(tr.pos),
                                  q=tuple(tr.quat), tracked=tr.fresh(t, timeout),
                                  label="MOCAP"))
        return out

    return also


def sitl_frames(view: LiveView, world, clock: Callable[[float], float],
                inner: Callable | None = None, name: str = "vehicle{}"):
    """An ``on_frames`` callback for :class:`sitl.server.Server`: at each MOCAP frame
    every vehicle's true pose (named ``vehicle<sysid>``, label its mode), and the
    simulator's new events (crashes) as logs; ``clock`` maps simulated to UNIX seconds;
    ``inner`` (e.g. the bus publisher) gets the frames first."""
    seen = [0]

    def on_frames(frames):
        if inner is not None:
            inner(frames)
        t = clock(world.t)
        for v in world.vehicles:
            q = tuple(float(c) for c in v.quad.q)
            label = f"{v.nav}{' armed' if v.armed else ''}"
            view.sample(Sample(t=t, name=name.format(v.sysid),
                               pos=tuple(float(c) for c in v.quad.pos), q=q, label=label))
        for te, sysid, _, text in world.events[seen[0]:]:
            view.event(name.format(sysid), clock(te),
                       "crash" if text.startswith("Crash") else "vehicle", text)
        seen[0] = len(world.events)

    return on_frames


def add_arguments(p, pace: bool = False) -> None:
    """``--live [HOST:PORT]`` (and ``--live-pace F`` with ``pace``) on a command."""
    p.add_argument("--live", nargs="?", const=DEFAULT, default=None, metavar="HOST:PORT",
                   help=f"stream to Foxglove (its WebSocket server; {DEFAULT} if no address "
                        "given); topics: docs/live.md")
    if pace:
        p.add_argument("--live-pace", type=float, default=1.0, metavar="F",
                       help="with --live: simulated seconds per wall second (1 real time, "
                            "0 as fast as it runs)")


def open_live(args, name: str, **kw) -> LiveView | None:
    """The :class:`LiveView` of ``args.live`` (None without ``--live``); a bad address
    or a port in use is one line (:class:`mavform.cli.CliError`)."""
    if getattr(args, "live", None) is None:
        return None
    from mavform.cli import CliError

    try:
        host, port = parse_address(args.live)
    except ValueError as exc:
        raise CliError(str(exc), 2) from None
    try:
        return LiveView(host, port, name=name, **kw)
    except ValueError as exc:
        raise CliError(str(exc)) from None
