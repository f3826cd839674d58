"""MOCAP sources: real systems, recorded logs and the simulator, all as NED frames.

Every source yields :class:`~mavform.core.frames.MocapFrame` objects in the NED world
frame of the flight area with the capture time of each frame:

- :class:`MotionCaptureSource`: OptiTrack, Vicon, Qualisys, VRPN, ... through the
  ``motioncapture`` package (``pip install mavform[mocap]``), with a configurable
  axis convention (:data:`AXES`) and rigid-body name -> id map;
- :class:`ReplaySource`: plays back a frame log written by :class:`FrameRecorder`
  (JSON lines, format below), with the recorded inter-frame timing;
- :class:`SimulatedSource`: adapts any object with ``step(t) -> list[MocapFrame]``
  (the simulator's MOCAP model).

A source is iterated in real time with :meth:`MocapSource.frames` (blocking, paced
by the source itself). Sources with a notion of simulated time also offer
``step(t) -> list[MocapFrame]``, which never blocks.

Frame log format (``.jsonl``)
-----------------------------
UTF-8, one JSON object per line. The first line is a header::

    {"v":1,"k":"header","format":"mavform-frames","created":1718000000.0,"source":"optitrack:10.0.0.5"}

Every further line is one frame, exactly the bus's frame payload
(``docs/bus.md``)::

    {"v":1,"k":"frame","seq":42,"tc":12.340000,"tp":12.341000,"b":[[1,0.1,-0.5,-1.2,1,0,0,0,1]]}

``tc`` is the capture time (s, recorder's clock), ``b`` the bodies as
``[id, n, e, d, qw, qx, qy, qz, tracked]`` (m, unit quaternion body FRD -> NED,
tracked 1/0) or ``[id, 0]`` for a body seen without a pose. Capture times must
not decrease. Blank lines are ignored.
"""

from __future__ import annotations

import json
import logging
import math
import queue
import re
import threading
import time
from abc import ABC, abstractmethod
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

from mavform.bus import Kind, PayloadError, decode, encode_frame, parse_payload
from mavform.core.frames import MocapFrame, RigidBody

log = logging.getLogger(__name__)

_NAN = float("nan")

#: World matrices C with v_NED = C @ v_system, per axis convention (rows N, E, D).
#:
#: ``"z-up"``  (Vicon, Qualisys, OptiTrack with "Up axis: Z", most VRPN servers):
#:     x forward (north of the flight area), y left, z up:  N = x,  E = -y, D = -z.
#: ``"y-up"``  (OptiTrack Motive's default streaming frame):
#:     x forward (north), y up, z right:                   N = x,  E = z,  D = -y.
#: ``"enu"``   (x east, y north, z up, as ROS/MAVROS):        N = y,  E = x,  D = -z.
#: ``"ned"``   (already NED):                                 identity.
#:
#: Each is a proper rotation (det +1).
AXES: dict[str, tuple[tuple[float, float, float], ...]] = {
    "z-up": ((1.0, 0.0, 0.0), (0.0, -1.0, 0.0), (0.0, 0.0, -1.0)),
    "y-up": ((1.0, 0.0, 0.0), (0.0, 0.0, 1.0), (0.0, -1.0, 0.0)),
    "enu": ((0.0, 1.0, 0.0), (1.0, 0.0, 0.0), (0.0, 0.0, -1.0)),
    "ned": ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0)),
}

#: Body matrices B with v_FRD = B @ v_body, per convention. A MOCAP rigid body's
#: local axes are those of the world when it is defined; we assume the vehicle
#: stood level facing the world's +x axis then, so its local axes are (forward,
#: then the world's y and z): FLU for z-up and enu, (forward, up, right) for
#: y-up, FRD for ned. Attitudes convert as R_NED<-FRD = C R_sys B^T; for z-up,
#: y-up and ned B = C, so a vehicle defined facing +x reads as identity (level,
#: facing north); with enu it reads as yaw +90 deg (facing east, which it did).
BODY_AXES: dict[str, tuple[tuple[float, float, float], ...]] = {
    "z-up": AXES["z-up"],
    "y-up": AXES["y-up"],
    "enu": AXES["z-up"],  # body FLU -> FRD
    "ned": AXES["ned"],
}
_AXES_ALIASES = {"zup": "z-up", "z_up": "z-up", "yup": "y-up", "y_up": "y-up",
                 "optitrack": "y-up", "vicon": "z-up", "qualisys": "z-up", "flu": "z-up"}

#: Systems the ``motioncapture`` package knows (``motioncapture.connect(type, cfg)``).
MOTIONCAPTURE_SYSTEMS = ("vicon", "optitrack", "optitrack_closed_source", "qualisys", "nokov",
                         "vrpn", "motionanalysis", "fzmotion")


class MocapSourceError(RuntimeError):
    """A source cannot run (missing package, no connection, bad file); one line."""


class ReplayFormatError(MocapSourceError, ValueError):
    """A corrupt frame log; the message names the file and line."""


# ----------------------------------------------------------------------------------------
# Axis conventions
# ----------------------------------------------------------------------------------------


def _convention(axes: str) -> str:
    key = axes.strip().lower()
    key = _AXES_ALIASES.get(key, key)
    if key not in AXES:
        raise ValueError(f"unknown axis convention {axes!r}; expected one of {', '.join(AXES)}")
    return key


def axes_matrix(axes: str | Sequence[Sequence[float]]) -> tuple[tuple[float, float, float], ...]:
    """The world rotation C (v_NED = C v_sys) of a convention name, or a given matrix checked.

    A given matrix must be a proper rotation (orthonormal, det +1); a reflection
    would mirror the flight area.
    """
    if isinstance(axes, str):
        return AXES[_convention(axes)]
    try:
        m = tuple(tuple(float(v) for v in row) for row in axes)
    except (TypeError, ValueError):
        raise ValueError("axes must be a convention name or a 3x3 matrix") from None
    if len(m) != 3 or any(len(r) != 3 for r in m):
        raise ValueError("axes matrix must be 3x3")
    for i in range(3):
        for j in range(3):
            dot = sum(m[i][k] * m[j][k] for k in range(3))
            if abs(dot - (1.0 if i == j else 0.0)) > 1e-6:
                raise ValueError("axes matrix must be orthonormal (a rotation)")
    det = (m[0][0] * (m[1][1] * m[2][2] - m[1][2] * m[2][1])
           - m[0][1] * (m[1][0] * m[2][2] - m[1][2] * m[2][0])
           + m[0][2] * (m[1][0] * m[2][1] - m[1][1] * m[2][0]))
    if det < 0:
        raise ValueError("axes matrix has det -1 (a reflection); MOCAP frames are right-handed")
    return m


def body_axes_matrix(axes: str | Sequence[Sequence[float]]) -> tuple[tuple[float, float, float], ...]:
    """The body rotation B (v_FRD = B v_body) of a convention; a given world matrix is its own B."""
    if isinstance(axes, str):
        return BODY_AXES[_convention(axes)]
    return axes_matrix(axes)


def _matrix_quat(m: Sequence[Sequence[float]]) -> tuple[float, float, float, float]:
    """Unit quaternion (w, x, y, z) of a rotation matrix (Shepperd's method)."""
    tr = m[0][0] + m[1][1] + m[2][2]
    if tr > 0:
        s = math.sqrt(tr + 1.0) * 2
        q = (0.25 * s, (m[2][1] - m[1][2]) / s, (m[0][2] - m[2][0]) / s, (m[1][0] - m[0][1]) / s)
    elif m[0][0] > m[1][1] and m[0][0] > m[2][2]:
        s = math.sqrt(1.0 + m[0][0] - m[1][1] - m[2][2]) * 2
        q = ((m[2][1] - m[1][2]) / s, 0.25 * s, (m[0][1] + m[1][0]) / s, (m[0][2] + m[2][0]) / s)
    elif m[1][1] > m[2][2]:
        s = math.sqrt(1.0 + m[1][1] - m[0][0] - m[2][2]) * 2
        q = ((m[0][2] - m[2][0]) / s, (m[0][1] + m[1][0]) / s, 0.25 * s, (m[1][2] + m[2][1]) / s)
    else:
        s = math.sqrt(1.0 + m[2][2] - m[0][0] - m[1][1]) * 2
        q = ((m[1][0] - m[0][1]) / s, (m[0][2] + m[2][0]) / s, (m[1][2] + m[2][1]) / s, 0.25 * s)
    return q


def body_correction(c: Sequence[Sequence[float]], b: Sequence[Sequence[float]]) -> tuple[float, float, float, float] | None:
    """Quaternion of D = C B^T (right factor of the attitude conversion), None if identity."""
    d = tuple(tuple(sum(c[i][k] * b[j][k] for k in range(3)) for j in range(3)) for i in range(3))
    if all(abs(d[i][j] - (1.0 if i == j else 0.0)) < 1e-12 for i in range(3) for j in range(3)):
        return None
    return _matrix_quat(d)


def to_ned(c: Sequence[Sequence[float]], pos: Sequence[float], quat_wxyz: Sequence[float],
           scale: float = 1.0, body: tuple[float, float, float, float] | None = None,
           ) -> tuple[tuple[float, float, float], tuple[float, float, float, float]]:
    """Convert one pose from a system frame to NED.

    Parameters
    ----------
    c : 3x3
        World rotation v_NED = C v_sys (from :func:`axes_matrix`).
    pos : (3,)
        Position in the system frame (system units; times ``scale`` gives m).
    quat_wxyz : (4,)
        Attitude body -> system world, unit quaternion (w, x, y, z).
    scale : float
        Metres per system unit (1.0 for m, 0.001 for mm).
    body : (4,), optional
        Quaternion of D = C B^T from :func:`body_correction` when the body axes
        differ from the world's (``enu``); None when B = C.

    Returns
    -------
    pos_ned : (3,) floats
        m, NED.
    quat_ned : (4,) floats
        Body FRD -> NED, (w, x, y, z): R = C R_sys B^T = (C R_sys C^T) D. Conjugating
        by a rotation keeps ``w`` and rotates the vector part, so the first factor
        is (w, C v); D multiplies on the right.
    """
    x, y, z = float(pos[0]) * scale, float(pos[1]) * scale, float(pos[2]) * scale
    p = (c[0][0] * x + c[0][1] * y + c[0][2] * z,
         c[1][0] * x + c[1][1] * y + c[1][2] * z,
         c[2][0] * x + c[2][1] * y + c[2][2] * z)
    w, qx, qy, qz = (float(v) for v in quat_wxyz)
    a1 = c[0][0] * qx + c[0][1] * qy + c[0][2] * qz
    b1 = c[1][0] * qx + c[1][1] * qy + c[1][2] * qz
    c1 = c[2][0] * qx + c[2][1] * qy + c[2][2] * qz
    if body is None:
        return p, (w, a1, b1, c1)
    w2, a2, b2, c2 = body
    return p, (w * w2 - a1 * a2 - b1 * b2 - c1 * c2,
               w * a2 + a1 * w2 + b1 * c2 - c1 * b2,
               w * b2 - a1 * c2 + b1 * w2 + c1 * a2,
               w * c2 + a1 * b2 - b1 * a2 + c1 * w2)


# ----------------------------------------------------------------------------------------
# Base class
# ----------------------------------------------------------------------------------------


def _body_filter(bodies: Iterable[int] | None) -> frozenset[int] | None:
    if bodies is None:
        return None
    out = set()
    for b in bodies:
        if isinstance(b, bool) or not isinstance(b, int):
            raise ValueError(f"body ids must be integers, got {b!r}")
        out.add(b)
    return frozenset(out)


def filter_bodies(frame: MocapFrame, keep: frozenset[int] | None) -> MocapFrame:
    """The frame with only the bodies in ``keep`` (the same object if nothing is removed)."""
    if keep is None or all(k in keep for k in frame.bodies):
        return frame
    return replace(frame, bodies={k: b for k, b in frame.bodies.items() if k in keep})


class MocapSource(ABC):
    """A producer of NED MOCAP frames.

    Use :meth:`frames` (or iterate the source) in real time; close it when done
    (it is a context manager).
    """

    #: Short description for status lines (``"optitrack:10.0.0.5"``).
    name: str = "mocap"

    @abstractmethod
    def frames(self) -> Iterator[MocapFrame]:
        """Frames as they come (blocking, real time), until the source ends or is closed."""

    def close(self) -> None:
        """Release the source."""

    def __iter__(self) -> Iterator[MocapFrame]:
        return self.frames()

    def __enter__(self) -> MocapSource:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# ----------------------------------------------------------------------------------------
# motioncapture (real systems)
# ----------------------------------------------------------------------------------------


def _import_motioncapture() -> Any:
    try:
        import motioncapture  # type: ignore[import-not-found]
    except ImportError:
        raise MocapSourceError(
            "the motioncapture package is not installed: pip install 'mavform[mocap]'") from None
    return motioncapture


class MotionCaptureSource(MocapSource):
    """Frames from a real MOCAP system through the ``motioncapture`` package.

    Parameters
    ----------
    system : str
        ``motioncapture`` system type: ``optitrack``, ``vicon``, ``qualisys``,
        ``vrpn``, ``nokov``, ``motionanalysis``, ``optitrack_closed_source``, ...
    hostname : str
        Address of the MOCAP server (``"10.0.0.5"``; some systems take host:port).
    axes : str or 3x3
        Axis convention of the system's world frame (:data:`AXES`,
        :data:`BODY_AXES`): ``"z-up"`` (default), ``"y-up"`` (OptiTrack Motive's
        default), ``"enu"``, ``"ned"``, or a rotation matrix C with
        v_NED = C v_sys (then also used for the body axes).
    body_map : mapping str -> int, optional
        Rigid-body name (as in the MOCAP software) -> our body id. Names not in
        the map are used if they are an integer (``"3"``) or end in one
        (``"cf3"``, ``"uav_3"``); other names are ignored (logged once).
    bodies : iterable of int, optional
        Only these ids are published.
    scale : float
        Metres per system unit (``motioncapture`` reports metres: 1.0).
    latency : float
        Known pipeline latency (s) subtracted from the receive time to give the
        capture time (the Python bindings do not expose the systems' own
        latency estimate; measure it, e.g. Motive's "latency" readout).
    clock : callable
        Time source (s); default ``time.time`` (what :class:`~mavform.bus.MqttBus`
        stamps receptions with).
    options : mapping, optional
        Extra ``motioncapture.connect`` options (strings), e.g.
        ``{"port": "22222"}`` for Qualisys.
    connection : object, optional
        An already connected object with ``waitForNextFrame()`` and
        ``rigidBodies`` (name -> body with ``position`` (3,) and ``rotation`` with
        ``w, x, y, z``); for tests, or to share one connection.

    Notes
    -----
    ``waitForNextFrame`` blocks in C++ without a timeout, so a reader thread
    calls it and converts each frame; :meth:`read` and :meth:`frames` take from
    its queue (the newest ``queue_size`` frames are kept).
    """

    def __init__(self, system: str, hostname: str, *, axes: str | Sequence[Sequence[float]] = "z-up",
                 body_map: Mapping[str, int] | None = None, bodies: Iterable[int] | None = None,
                 scale: float = 1.0, latency: float = 0.0, clock: Callable[[], float] = time.time,
                 options: Mapping[str, str] | None = None, connection: Any = None,
                 queue_size: int = 8):
        self.system = str(system)
        self.hostname = str(hostname)
        self.name = f"{self.system}:{self.hostname}"
        self.axes = axes if isinstance(axes, str) else "custom"
        self.c = axes_matrix(axes)
        self._body_q = body_correction(self.c, body_axes_matrix(axes))
        self.body_map = {}
        for k, v in (body_map or {}).items():
            if isinstance(v, bool) or not isinstance(v, int):
                raise ValueError(f"body_map[{k!r}] must be an integer id, got {v!r}")
            self.body_map[str(k)] = v
        self.keep = _body_filter(bodies)
        if not (math.isfinite(scale) and scale > 0):
            raise ValueError(f"scale must be positive, got {scale!r}")
        if not (math.isfinite(latency) and latency >= 0):
            raise ValueError(f"latency must be >= 0 s, got {latency!r}")
        self.scale = float(scale)
        self.latency = float(latency)
        self.clock = clock
        self._ids: dict[str, int | None] = {}
        self._logged: set = set()
        self._seq = 0
        self._queue: queue.Queue = queue.Queue(maxsize=max(1, queue_size))
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._error: BaseException | None = None
        self.frames_dropped = 0
        if connection is None:
            connection = self._connect(dict(options or {}))
        self.connection = connection

    def _connect(self, options: dict[str, str]) -> Any:
        mc = _import_motioncapture()
        cfg = {"hostname": self.hostname, **{str(k): str(v) for k, v in options.items()}}
        try:
            try:
                return mc.connect(self.system, cfg)
            except TypeError:  # older bindings: connect(type, hostname)
                return mc.connect(self.system, self.hostname)
        except Exception as exc:  # noqa: BLE001 - C++ errors arrive as RuntimeError
            hint = "" if self.system in MOTIONCAPTURE_SYSTEMS else (
                f" (known systems: {', '.join(MOTIONCAPTURE_SYSTEMS)})")
            raise MocapSourceError(
                f"cannot connect to {self.system} at {self.hostname}: {exc}{hint}") from None

    # -- conversion (pure; tested on fake bodies) ---------------------------------------------
    def body_id(self, name: str) -> int | None:
        """Our id of a rigid-body name, or None (ignored)."""
        try:
            return self._ids[name]
        except KeyError:
            pass
        bid: int | None
        if name in self.body_map:
            bid = self.body_map[name]
        elif name.strip().isdigit():
            bid = int(name)
        else:
            m = re.search(r"(\d+)$", name)
            bid = int(m.group(1)) if m else None
            if bid is not None:
                log.info("MOCAP rigid body %r -> id %d (trailing digits; pass a body map to be "
                         "explicit)", name, bid)
            else:
                log.warning("MOCAP rigid body %r has no id (not in the body map, no number in "
                            "its name): ignored", name)
        self._ids[name] = bid
        return bid

    def convert(self, rigid_bodies: Mapping[str, Any], t_capture: float, seq: int | None = None) -> MocapFrame:
        """One frame from ``motioncapture``'s ``rigidBodies`` (name -> body).

        Bodies whose pose is not finite, or whose quaternion is far from unit
        (norm off by more than 1 %), are reported untracked; others get their
        quaternion renormalised. Two names mapping to one id are both dropped
        (logged once): an ambiguous pose must not steer a vehicle.
        """
        if seq is None:
            seq = self._seq
            self._seq += 1
        out: dict[int, RigidBody] = {}
        clash: set[int] = set()
        for name, obj in rigid_bodies.items():
            bid = self.body_id(str(name))
            if bid is None or (self.keep is not None and bid not in self.keep):
                continue
            if bid in out or bid in clash:
                clash.add(bid)
                out.pop(bid, None)
                if ("clash", bid) not in self._logged:
                    self._logged.add(("clash", bid))
                    log.error("two MOCAP rigid bodies map to id %d: both ignored; fix the body map", bid)
                continue
            try:
                r = obj.rotation
                p, q = to_ned(self.c, obj.position, (r.w, r.x, r.y, r.z), self.scale, self._body_q)
            except (AttributeError, TypeError, ValueError, IndexError) as exc:
                if ("shape", name) not in self._logged:
                    self._logged.add(("shape", name))
                    log.warning("MOCAP rigid body %r unreadable (%s): ignored", name, exc)
                continue
            vals = (*p, *q)
            tracked = all(math.isfinite(v) for v in vals) and not bool(getattr(obj, "occluded", False))
            if tracked:
                n = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
                if abs(n - 1.0) > 1e-2:
                    tracked = False
                else:
                    q = (q[0] / n, q[1] / n, q[2] / n, q[3] / n)
            out[bid] = RigidBody(bid, p, q, tracked)
        return MocapFrame(seq, t_capture, out)

    # -- real time -------------------------------------------------------------------------------
    def _reader(self) -> None:
        conn = self.connection
        try:
            while not self._stop.is_set():
                conn.waitForNextFrame()
                t = self.clock() - self.latency
                frame = self.convert(conn.rigidBodies, t)
                while True:
                    try:
                        self._queue.put_nowait(frame)
                        break
                    except queue.Full:
                        try:
                            self._queue.get_nowait()
                            self.frames_dropped += 1
                        except queue.Empty:
                            pass
        except Exception as exc:  # noqa: BLE001 - reported by read()
            self._error = exc
            self._queue.put(None)

    def _ensure_reader(self) -> None:
        if self._thread is None:
            self._thread = threading.Thread(target=self._reader, daemon=True,
                                            name=f"mavform-mocap-{self.system}")
            self._thread.start()

    def read(self, timeout: float | None = None) -> MocapFrame | None:
        """The next frame, or None after ``timeout`` s without one."""
        if self._error is not None:
            raise MocapSourceError(f"{self.name}: {self._error}")
        self._ensure_reader()
        try:
            frame = self._queue.get(timeout=timeout)
        except queue.Empty:
            return None
        if frame is None:
            raise MocapSourceError(f"{self.name}: {self._error}")
        return frame

    def frames(self, timeout: float = 0.5) -> Iterator[MocapFrame]:
        """Frames as they arrive; waits in ``timeout`` s slices (Ctrl-C stays responsive)."""
        while not self._stop.is_set():
            f = self.read(timeout)
            if f is not None:
                yield f

    def close(self) -> None:
        """Stop the reader (it exits after the next frame; it is a daemon thread)."""
        self._stop.set()


# ----------------------------------------------------------------------------------------
# Recording and replay
# ----------------------------------------------------------------------------------------


class FrameRecorder:
    """Writes frames to a ``.jsonl`` frame log (format in the module docstring).

    The file is flushed at least every ``flush_interval`` seconds (a background
    timer flushes even when no frame comes) and on :meth:`close`.

    Parameters
    ----------
    path : str or Path
        File to create (overwritten).
    source : str
        Description stored in the header.
    flush_interval : float
        Seconds between flushes (at most).
    """

    def __init__(self, path: str | Path, source: str = "", flush_interval: float = 1.0):
        self.path = Path(path)
        if not (math.isfinite(flush_interval) and flush_interval > 0):
            raise ValueError(f"flush_interval must be positive, got {flush_interval!r}")
        try:
            self._f = open(self.path, "w", encoding="utf-8")
        except OSError as exc:
            raise MocapSourceError(f"cannot write {self.path}: {exc.strerror}") from None
        self._lock = threading.Lock()
        self._closed = False
        self.count = 0
        header = {"v": 1, "k": "header", "format": "mavform-frames", "created": time.time(),
                  "source": source}
        self._f.write(json.dumps(header, separators=(",", ":")) + "\n")
        self._f.flush()
        self._dirty = False
        self._stop = threading.Event()
        self._interval = float(flush_interval)
        self._flusher = threading.Thread(target=self._flush_loop, daemon=True, name="mavform-recorder")
        self._flusher.start()

    def write(self, frame: MocapFrame) -> None:
        """Append one frame (its ``t_capture`` is recorded; ``tp`` is the write time)."""
        line = encode_frame(frame, time.time())
        with self._lock:
            if self._closed:
                raise ValueError(f"recorder {self.path} is closed")
            self._f.write(line)
            self._f.write("\n")
            self._dirty = True
            self.count += 1

    def flush(self) -> None:
        with self._lock:
            if not self._closed and self._dirty:
                self._f.flush()
                self._dirty = False

    def _flush_loop(self) -> None:
        while not self._stop.wait(self._interval):
            try:
                self.flush()
            except (OSError, ValueError):
                return

    def close(self) -> None:
        self._stop.set()
        with self._lock:
            if self._closed:
                return
            self._closed = True
            self._f.flush()
            self._f.close()

    def __enter__(self) -> FrameRecorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def read_frame_log(path: str | Path) -> tuple[dict, list[MocapFrame]]:
    """The header and frames of a frame log; :class:`ReplayFormatError` naming file:line if corrupt."""
    p = Path(path)
    try:
        f = open(p, "rb")
    except FileNotFoundError:
        raise MocapSourceError(f"{p}: no such file") from None
    except OSError as exc:
        raise MocapSourceError(f"{p}: {exc.strerror}") from None
    header: dict | None = None
    frames: list[MocapFrame] = []
    last_t = -math.inf
    with f:
        for lineno, raw in enumerate(f, start=1):
            try:
                line = raw.decode("utf-8")
            except UnicodeDecodeError:
                raise ReplayFormatError(f"{p}:{lineno}: not UTF-8 text") from None
            if not line.strip():
                continue
            try:
                d = parse_payload(line)
            except PayloadError as exc:
                raise ReplayFormatError(f"{p}:{lineno}: not a JSON object ({exc.detail or exc.reason})") from None
            if header is None:
                if d.get("k") != "header" or d.get("format") != "mavform-frames":
                    raise ReplayFormatError(f"{p}:{lineno}: not a mavform frame log (no header line)")
                if d.get("v") != 1:
                    raise ReplayFormatError(f"{p}:{lineno}: frame log version {d.get('v')!r}, expected 1")
                header = d
                continue
            try:
                frame = decode(Kind.FRAME, d)
            except PayloadError as exc:
                raise ReplayFormatError(f"{p}:{lineno}: bad frame ({exc})") from None
            if frame.t_capture < last_t:
                raise ReplayFormatError(
                    f"{p}:{lineno}: capture time {frame.t_capture:.6f} s goes back "
                    f"(previous {last_t:.6f} s)")
            last_t = frame.t_capture
            frames.append(frame)
    if header is None:
        raise ReplayFormatError(f"{p}:1: empty file, not a mavform frame log")
    return header, frames


class ReplaySource(MocapSource):
    """Plays back a frame log with its recorded inter-frame timing.

    Parameters
    ----------
    log_path : str or Path
        A log written by :class:`FrameRecorder` (read and checked at once: a
        corrupt line raises :class:`ReplayFormatError` naming file and line).
    speed : float
        Playback speed (2.0 = twice as fast); inter-frame gaps are divided by it.
    loop : bool
        Start again at the end (sequence numbers keep increasing).
    restamp : bool
        Give frames capture times on ``clock`` (playback start + recorded offset /
        speed), as a live source would; False keeps the recorded times.
    bodies : iterable of int, optional
        Only these ids.
    clock, sleep : callables
        Time source and sleeper (s) for :meth:`frames`; defaults ``time.time``,
        ``time.sleep``. Injected in tests.
    """

    def __init__(self, log_path: str | Path, speed: float = 1.0, *, loop: bool = False,
                 restamp: bool = True, bodies: Iterable[int] | None = None,
                 clock: Callable[[], float] = time.time, sleep: Callable[[float], None] = time.sleep):
        if isinstance(speed, bool) or not isinstance(speed, (int, float)) or not (math.isfinite(speed) and speed > 0):
            raise ValueError(f"replay speed must be a positive number, got {speed!r}")
        self.path = Path(log_path)
        self.name = f"replay:{self.path.name}"
        self.speed = float(speed)
        self.loop = bool(loop)
        self.restamp = bool(restamp)
        self.keep = _body_filter(bodies)
        self.clock = clock
        self.sleep = sleep
        self.header, self._frames = read_frame_log(self.path)
        if not self._frames:
            raise ReplayFormatError(f"{self.path}: no frames")
        self._t0_log = self._frames[0].t_capture
        self._closed = False
        # step() state
        self._step_t0: float | None = None
        self._step_i = 0
        self._step_lap = 0

    def __len__(self) -> int:
        return len(self._frames)

    @property
    def duration(self) -> float:
        """Recorded span (s, at speed 1)."""
        return self._frames[-1].t_capture - self._t0_log

    def _lap_span(self) -> float:
        # one lap lasts the recorded span plus one mean frame interval, so that laps do not overlap
        n = len(self._frames)
        gap = self.duration / (n - 1) if n > 1 else 0.02
        return self.duration + gap

    def _emit(self, i: int, lap: int, t_play0: float) -> tuple[float, MocapFrame]:
        f = self._frames[i]
        offset = (f.t_capture - self._t0_log + lap * self._lap_span()) / self.speed
        due = t_play0 + offset
        seq = f.seq + lap * (self._frames[-1].seq + 1)
        if self.restamp:
            f = replace(f, seq=seq, t_capture=due)
        elif lap:
            f = replace(f, seq=seq)
        return due, filter_bodies(f, self.keep)

    def frames(self) -> Iterator[MocapFrame]:
        """Frames at their recorded pace (absolute deadlines on ``clock``)."""
        t_play0 = self.clock()
        lap = 0
        while not self._closed:
            for i in range(len(self._frames)):
                if self._closed:
                    return
                due, frame = self._emit(i, lap, t_play0)
                wait = due - self.clock()
                if wait > 0:
                    self.sleep(wait)
                yield frame
            if not self.loop:
                return
            lap += 1

    def step(self, t: float) -> list[MocapFrame]:
        """Frames due by time ``t`` (s; the first call starts playback at ``t``). Never blocks."""
        if self._step_t0 is None:
            self._step_t0 = t
        out = []
        while not self._closed:
            if self._step_i >= len(self._frames):
                if not self.loop:
                    break
                self._step_i = 0
                self._step_lap += 1
            due, frame = self._emit(self._step_i, self._step_lap, self._step_t0)
            if due > t + 1e-12:
                break
            out.append(frame)
            self._step_i += 1
        return out

    @property
    def done(self) -> bool:
        """True when :meth:`step` has played every frame (never with ``loop``)."""
        return not self.loop and self._step_i >= len(self._frames)

    def close(self) -> None:
        self._closed = True


# ----------------------------------------------------------------------------------------
# Simulator adapter
# ----------------------------------------------------------------------------------------


class SimulatedSource(MocapSource):
    """Adapts the simulator's MOCAP model (anything with ``step(t) -> list[MocapFrame]``).

    Parameters
    ----------
    system : object
        Has ``step(t)`` returning the frames captured by time ``t`` (s, simulated).
        Duck-typed: ``sitl.sensors.MocapSystem`` fits, nothing is imported.
    bodies : iterable of int, optional
        Only these ids.
    rate : float
        Calls of ``step`` per second in :meth:`frames` (real time), Hz.
    clock, sleep : callables
        For :meth:`frames`; defaults ``time.time``, ``time.sleep``.

    Notes
    -----
    :meth:`step` passes frames through unchanged (simulated times); :meth:`frames`
    runs the model in real time with simulated time ``clock() - start`` and
    shifts capture times by ``start``, so they are on ``clock``.
    """

    name = "sim"

    def __init__(self, system: Any, *, bodies: Iterable[int] | None = None, rate: float = 200.0,
                 clock: Callable[[], float] = time.time, sleep: Callable[[float], None] = time.sleep):
        if not callable(getattr(system, "step", None)):
            raise TypeError(f"{type(system).__name__} has no step(t) -> list[MocapFrame] method")
        if not (math.isfinite(rate) and rate > 0):
            raise ValueError(f"rate must be positive, got {rate!r}")
        self.system = system
        self.keep = _body_filter(bodies)
        self.rate = float(rate)
        self.clock = clock
        self.sleep = sleep
        self._closed = False
        self._logged = False
        self.rejected = 0

    def step(self, t: float) -> list[MocapFrame]:
        """The model's frames at simulated time ``t`` (s); non-frames are dropped (logged once)."""
        try:
            got = self.system.step(t)
        except Exception as exc:  # noqa: BLE001 - a model bug is reported, not fatal
            self._reject(f"step({t!r}) raised {type(exc).__name__}: {exc}")
            return []
        if got is None:
            return []
        if isinstance(got, MocapFrame):
            got = [got]
        out = []
        try:
            for f in got:
                if isinstance(f, MocapFrame) and isinstance(f.t_capture, (int, float)) and math.isfinite(f.t_capture):
                    out.append(filter_bodies(f, self.keep))
                else:
                    self._reject(f"step() returned {type(f).__name__}, not a finite MocapFrame")
        except TypeError:
            self._reject(f"step() returned {type(got).__name__}, not a list of MocapFrame")
        return out

    def _reject(self, why: str) -> None:
        self.rejected += 1
        if not self._logged:
            self._logged = True
            log.error("simulated MOCAP: %s (dropped; further ones counted)", why)

    def frames(self) -> Iterator[MocapFrame]:
        start = self.clock()
        k = 0
        while not self._closed:
            k += 1
            due = start + k / self.rate
            wait = due - self.clock()
            if wait > 0:
                self.sleep(wait)
            for f in self.step(self.clock() - start):
                yield replace(f, t_capture=f.t_capture + start)

    def close(self) -> None:
        self._closed = True


__all__ = [
    "AXES", "BODY_AXES", "MOTIONCAPTURE_SYSTEMS", "FrameRecorder", "MocapSource", "MocapSourceError",
    "MotionCaptureSource", "ReplayFormatError", "ReplaySource", "SimulatedSource",
    "axes_matrix", "body_axes_matrix", "body_correction", "filter_bodies", "read_frame_log",
    "to_ned",
]
