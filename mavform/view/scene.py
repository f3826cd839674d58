"""The Foxglove messages of a flight, built once for the MCAP export and the live view.

A :class:`Sample` is one vehicle at one instant as a ground station (or the simulator)
knows it; :func:`sample_from_row` makes one from a flight-log row (the columns of
:mod:`mavform.core.flightlog`), which is what both the export (rows read back from
the CSV) and the live view (rows as the station writes them) feed in.
:class:`SceneBuilder` turns samples, events and the room into ``(topic, message)``
pairs with the Foxglove SDK's own message types (``foxglove.messages``); a
:class:`Publisher` logs them on SDK channels of a ``foxglove.Context``, to which an
MCAP writer (``foxglove.open_mcap``) or the WebSocket server (``foxglove.start_server``)
is attached.

Topics (per vehicle ``<v>``; every position NED metres in the ``mocap_ned`` frame):

``/<v>/scene``     foxglove.SceneUpdate: entity ``<v>`` (body axes, four arms and rotors,
                   a label with the phase; grey when MOCAP lost the body),
                   ``<v>/trail`` (the last :attr:`SceneBuilder.trail_s` seconds),
                   ``<v>/setpoint`` (a sphere) and ``<v>/slot`` (a cube at the reference)
``/<v>/mocap``, ``/<v>/true``, ``/<v>/desired``, ``/<v>/setpoint``
                   foxglove.PoseInFrame: own body from MOCAP, true pose (simulator), the
                   planner's desired point, the setpoint sent (plot ``.pose.position.x``)
``/<v>/error``     mavform.TrackingError (JSON): position minus reference, per axis and norm
``/<v>/status``    mavform.Status (JSON): phase, mode, armed, MOCAP age, setpoint, telemetry
``/<v>/events``    foxglove.Log: phases, failsafes, refusals, ...

and ``/tf`` (foxglove.FrameTransforms: ``world`` (z up) -> ``mocap_ned`` -> ``<v>``) and
``/world/scene`` (foxglove.SceneUpdate: the capture volume and the geofence as boxes).
"""

from __future__ import annotations

import dataclasses
import json
import math
import typing
from collections import deque
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

from foxglove import Channel, Context, Schema
from foxglove import channels as fc
from foxglove import messages as fm

from mavform.core import rotations

FRAME = "mocap_ned"
WORLD = "world"
TF = "/tf"
WORLD_SCENE = "/world/scene"

#: Per-vehicle topic suffixes, in the order a sample's messages are built.
VEHICLE_TOPICS = ("scene", "mocap", "true", "desired", "setpoint", "error", "status", "events")

Vec = Sequence[float]


def _doc(text: str):
    return field(metadata={"description": text})


# ------------------------------------------------------------------ plottable JSON messages
@dataclass
class Vec3:
    """A NED vector; null = unknown."""

    x: float | None
    y: float | None
    z: float | None


@dataclass
class TrackingError:
    """One vehicle's position minus its reference (NED m)."""

    t: float = _doc("time of the sample (s)")
    kind: str = _doc("formation (reference: leader + offset) or tracking (own desired point)")
    reference: str = _doc("what the reference is, in words")
    in_mission: bool = _doc("the vehicle flies its mission (formation figures count then)")
    x: float = _doc("north error (m)")
    y: float = _doc("east error (m)")
    z: float = _doc("down error (m)")
    norm: float = _doc("3-D error (m)")


@dataclass
class Status:
    """One ground-station cycle (NED, SI units; null = unknown)."""

    t: float = _doc("time of the sample (s)")
    phase: str = _doc("ground-station phase (connect, preflight, takeoff, mission, ...)")
    mode: str = _doc("vehicle flight mode from its HEARTBEAT")
    armed: bool | None = _doc("vehicle armed")
    own_ok: bool | None = _doc("own body tracked by MOCAP and fresh")
    other_ok: bool | None = _doc("the other body (leader / nearest) tracked and fresh")
    mocap_t: float | None = _doc("capture time of the last MOCAP frame used (s)")
    mocap_lat_s: float | None = _doc("receive minus capture time of that frame (s)")
    other: Vec3 = _doc("the other body's position (m)")
    sp_velocity: Vec3 = _doc("setpoint velocity feed-forward (m/s)")
    sp_acceleration: Vec3 = _doc("setpoint acceleration feed-forward (m/s^2)")
    sp_yaw: float | None = _doc("setpoint yaw (rad)")
    tel_position: Vec3 = _doc("LOCAL_POSITION_NED from the vehicle (m)")
    tel_velocity: Vec3 = _doc("LOCAL_POSITION_NED velocity from the vehicle (m/s)")


_JSON_TYPES = {float: "number", int: "integer", str: "string", bool: "boolean"}


def json_schema(cls) -> dict:
    """The JSON schema of a message dataclass, from its type hints and field docs."""
    hints = typing.get_type_hints(cls)
    props = {}
    for f in dataclasses.fields(cls):
        tp = hints[f.name]
        args = [a for a in typing.get_args(tp) if a is not type(None)] or [tp]
        nullable = len(args) < len(typing.get_args(tp))
        base = args[0]
        if dataclasses.is_dataclass(base):
            p = json_schema(base)
        else:
            p = {"type": [_JSON_TYPES[base], "null"] if nullable else _JSON_TYPES[base]}
        if f.metadata.get("description"):
            p["description"] = f.metadata["description"]
        props[f.name] = p
    return {"title": f"mavform.{cls.__name__}", "type": "object",
            "description": (cls.__doc__ or "").strip(), "properties": props,
            "required": [f.name for f in dataclasses.fields(cls)]}


# ------------------------------------------------------------------------------ samples
def _num(v) -> float | None:
    if v is None or isinstance(v, str):
        return None
    v = float(v)
    return v if math.isfinite(v) else None


def _flag(v) -> bool | None:
    v = _num(v)
    return None if v is None else bool(v)


def _vec(row: Mapping, fmt: str) -> tuple[float, float, float] | None:
    v = tuple(_num(row.get(fmt.format(a))) for a in "xyz")
    return None if None in v else v


def _vec3(row: Mapping, fmt: str) -> Vec3:
    return Vec3(*(_num(row.get(fmt.format(a))) for a in "xyz"))


@dataclass
class Sample:
    """One vehicle at one instant, as its ground station (or the simulator) knows it.

    Positions are NED metres in the MOCAP frame; None = unknown.
    """

    t: float                                  # s (log time)
    name: str
    pos: Vec | None = None                    # own body (MOCAP, or the truth in sitl)
    q: tuple | None = None                    # body to NED attitude (w, x, y, z)
    tracked: bool = True                      # MOCAP sees the body (else drawn grey)
    true: Vec | None = None                   # true position (simulator)
    desired: Vec | None = None                # planner's desired point
    setpoint: Vec | None = None               # position setpoint sent
    sp_yaw: float | None = None               # rad
    ref: Vec | None = None                    # reference: formation slot or desired point
    error: Vec | None = None                  # position minus reference
    kind: str = "tracking"                    # "formation" or "tracking"
    in_mission: bool = False
    label: str = ""                           # under the name in the 3-D view
    status: Status | None = None


def status_from_row(row: Mapping) -> Status:
    """The :class:`Status` of one flight-log row."""
    return Status(
        t=float(row["t"]), phase=str(row.get("phase") or ""), mode=str(row.get("mode") or ""),
        armed=_flag(row.get("armed")), own_ok=_flag(row.get("own_ok")),
        other_ok=_flag(row.get("other_ok")), mocap_t=_num(row.get("mocap_t")),
        mocap_lat_s=_num(row.get("mocap_lat")), other=_vec3(row, "other_{}"),
        sp_velocity=_vec3(row, "sp_v{}"), sp_acceleration=_vec3(row, "sp_a{}"),
        sp_yaw=_num(row.get("sp_yaw")), tel_position=_vec3(row, "tel_{}"),
        tel_velocity=_vec3(row, "tel_v{}"))


def sample_from_row(name: str, row: Mapping, ref: Vec | None = None, kind: str = "tracking",
                    error: Vec | None = None, in_mission: bool | None = None) -> Sample:
    """A :class:`Sample` from one flight-log row (keys: :data:`~mavform.core.flightlog.COLUMNS`).

    ``ref`` is the reference (default the row's desired point) and ``error`` the
    position minus it (default: the true position where known, else MOCAP, minus
    ``ref``: the analysis's definition); ``in_mission`` defaults to phase == mission.
    """
    pos, true, des = _vec(row, "own_{}"), _vec(row, "true_{}"), _vec(row, "des_{}")
    yaw = _num(row.get("own_yaw"))
    if ref is not None and None in (_num(c) for c in ref):
        ref = None
    ref = ref if ref is not None else des
    if error is None and ref is not None:
        p = true or pos
        error = None if p is None else tuple(a - b for a, b in zip(p, ref))
    elif error is not None and None in (_num(c) for c in error):
        error = None
    phase = str(row.get("phase") or "")
    own_ok = _flag(row.get("own_ok"))
    return Sample(
        t=float(row["t"]), name=name, pos=pos,
        q=rotations.quat_from_euler(yaw, 0.0, 0.0) if yaw is not None else None,
        tracked=own_ok is not False, true=true, desired=des, setpoint=_vec(row, "sp_{}"),
        sp_yaw=_num(row.get("sp_yaw")), ref=ref, error=error, kind=kind,
        in_mission=phase == "mission" if in_mission is None else bool(in_mission),
        label=phase, status=status_from_row(row))


# ------------------------------------------------------------------------ SDK messages
def timestamp(t: float) -> fm.Timestamp:
    ns = stamp_ns(t)
    return fm.Timestamp(ns // 1_000_000_000, ns % 1_000_000_000)


def stamp_ns(t: float) -> int:
    """Time (s, >= 0) as integer nanoseconds (MCAP and Foxglove times are unsigned)."""
    ns = round(float(t) * 1e9)
    if ns < 0:
        raise ValueError(f"negative time t = {t!r}: Foxglove needs t >= 0")
    return ns


def _v(p) -> fm.Vector3:
    return fm.Vector3(x=float(p[0]), y=float(p[1]), z=float(p[2]))


def _pt(p) -> fm.Point3:
    return fm.Point3(x=float(p[0]), y=float(p[1]), z=float(p[2]))


def _q(q) -> fm.Quaternion:
    w, x, y, z = q if q is not None else (1.0, 0.0, 0.0, 0.0)
    return fm.Quaternion(x=float(x), y=float(y), z=float(z), w=float(w))


def _pose(p, q=None) -> fm.Pose:
    return fm.Pose(position=_v(p), orientation=_q(q))


def _yaw_q(yaw) -> tuple:
    return rotations.quat_from_euler(yaw, 0.0, 0.0) if yaw is not None else (1.0, 0.0, 0.0, 0.0)


def _rgba(c, a=1.0) -> fm.Color:
    return fm.Color(r=c[0], g=c[1], b=c[2], a=a)


#: Vehicle colours, in the order vehicles first appear.
PALETTE = ((0.12, 0.47, 0.71), (1.0, 0.5, 0.05), (0.17, 0.63, 0.17), (0.84, 0.15, 0.16),
           (0.58, 0.4, 0.74), (0.55, 0.34, 0.29), (0.89, 0.47, 0.76), (0.5, 0.5, 0.5))
GREY = (0.6, 0.6, 0.6)
#: Body axes: (axis rotation from the arrow's +x, colour): x red, y green, z (down) blue.
_AXES = (((1.0, 0.0, 0.0, 0.0), (0.9, 0.1, 0.1)),
         (rotations.quat_from_euler(math.pi / 2, 0.0, 0.0), (0.1, 0.8, 0.1)),
         (rotations.quat_from_euler(0.0, -math.pi / 2, 0.0), (0.1, 0.3, 0.9)))
_LEVEL = {"failsafe": fm.LogLevel.Error, "error": fm.LogLevel.Error, "crash": fm.LogLevel.Fatal,
          "warning": fm.LogLevel.Warning, "refused": fm.LogLevel.Warning,
          "safety": fm.LogLevel.Warning, "link": fm.LogLevel.Warning}


def _box_edges(lo, hi) -> list:
    """The 12 edges of a box as a LineList's point pairs."""
    c = [(x, y, z) for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])]
    pts = []
    for i in range(8):
        for j in range(i + 1, 8):
            if sum(a != b for a, b in zip(c[i], c[j])) == 1:
                pts += [_pt(c[i]), _pt(c[j])]
    return pts


class SceneBuilder:
    """``(topic, message)`` pairs for samples, events and the room (module docstring).

    Parameters
    ----------
    trail_s : float
        Length of each vehicle's trail (s of sample time).
    trail_every : float
        One trail point per this many seconds.
    arm : float
        Arm length of the drawn airframe (m; the model's ``l``).
    """

    def __init__(self, trail_s: float = 5.0, trail_every: float = 0.1, arm: float = 0.1725):
        self.trail_s, self.trail_every, self.arm = trail_s, trail_every, arm
        self._trails: dict[str, deque] = {}
        self._colour: dict[str, tuple] = {}

    def colour(self, name: str) -> tuple:
        if name not in self._colour:
            self._colour[name] = PALETTE[len(self._colour) % len(PALETTE)]
        return self._colour[name]

    # -- per vehicle
    def vehicle(self, s: Sample) -> list[tuple[str, object]]:
        """The messages of one sample, in :data:`VEHICLE_TOPICS` order (``/tf`` after
        the scene); a topic whose value is unknown gets no message."""
        v = s.name
        out: list[tuple[str, object]] = [(f"/{v}/scene", self.scene(s))]
        ts = timestamp(s.t)
        if s.pos is not None:
            out.append((TF, fm.FrameTransforms(transforms=[fm.FrameTransform(
                timestamp=ts, parent_frame_id=FRAME, child_frame_id=v, translation=_v(s.pos),
                rotation=_q(s.q))])))
        sp_q = _yaw_q(s.sp_yaw)
        for topic, p, q in (("mocap", s.pos, s.q), ("true", s.true, s.q),
                            ("desired", s.desired, sp_q), ("setpoint", s.setpoint, sp_q)):
            if p is not None:
                out.append((f"/{v}/{topic}", fm.PoseInFrame(timestamp=ts, frame_id=FRAME,
                                                            pose=_pose(p, q))))
        if s.error is not None:
            e = [float(c) for c in s.error]
            out.append((f"/{v}/error", TrackingError(
                t=float(s.t), kind=s.kind,
                reference="leader + offset" if s.kind == "formation" else "own desired point",
                in_mission=bool(s.in_mission), x=e[0], y=e[1], z=e[2],
                norm=math.sqrt(sum(c * c for c in e)))))
        if s.status is not None:
            out.append((f"/{v}/status", s.status))
        return out

    def _trail(self, s: Sample) -> list:
        tr = self._trails.setdefault(s.name, deque())
        if s.pos is not None and (not tr or s.t - tr[-1][0] >= self.trail_every):
            tr.append((s.t, tuple(s.pos)))
        while tr and tr[0][0] < s.t - self.trail_s:
            tr.popleft()
        return [_pt(p) for _, p in tr] + ([_pt(s.pos)] if s.pos is not None else [])

    def scene(self, s: Sample) -> fm.SceneUpdate:
        """The vehicle's SceneUpdate: body, trail, setpoint and slot entities."""
        v, ts, col = s.name, timestamp(s.t), self.colour(s.name)
        body_col = col if s.tracked else GREY
        ents = []
        trail = self._trail(s)
        if s.pos is not None:
            q = s.q if s.q is not None else (1.0, 0.0, 0.0, 0.0)
            pose = _pose(s.pos, q)
            a = self.arm / math.sqrt(2.0)
            tips = [(a, a, 0.0), (-a, -a, 0.0), (a, -a, 0.0), (-a, a, 0.0)]
            rotors = [fm.CylinderPrimitive(
                pose=_pose([p + d for p, d in zip(s.pos, rotations.rotate(q, tip))], q),
                size=fm.Vector3(x=0.12, y=0.12, z=0.01), color=_rgba(body_col, 0.6))
                for tip in tips]
            arrows = [fm.ArrowPrimitive(pose=_pose(s.pos, rotations.quat_mul(q, aq)),
                                        shaft_length=0.15, shaft_diameter=0.01,
                                        head_length=0.04, head_diameter=0.025, color=_rgba(c))
                      for aq, c in _AXES]
            arms = fm.LinePrimitive(type=fm.LinePrimitiveLineType.LineList, pose=pose,
                                    thickness=0.02, points=[_pt(p) for tip in tips
                                                            for p in ((0, 0, 0), tip)],
                                    color=_rgba(body_col))
            text = fm.TextPrimitive(pose=_pose((s.pos[0], s.pos[1], s.pos[2] - 0.25)),
                                    billboard=True, font_size=14, scale_invariant=True,
                                    color=_rgba(body_col), text=f"{v} {s.label}".strip())
            ents.append(fm.SceneEntity(timestamp=ts, frame_id=FRAME, id=v, arrows=arrows,
                                       lines=[arms], cylinders=rotors, texts=[text]))
        if len(trail) > 1:
            ents.append(fm.SceneEntity(timestamp=ts, frame_id=FRAME, id=f"{v}/trail", lines=[
                fm.LinePrimitive(type=fm.LinePrimitiveLineType.LineStrip, pose=_pose((0, 0, 0)),
                                 thickness=0.01, points=trail, color=_rgba(col, 0.7))]))
        if s.setpoint is not None:
            ents.append(fm.SceneEntity(timestamp=ts, frame_id=FRAME, id=f"{v}/setpoint", spheres=[
                fm.SpherePrimitive(pose=_pose(s.setpoint), size=fm.Vector3(x=0.06, y=0.06, z=0.06),
                                   color=_rgba(col, 0.9))]))
        if s.ref is not None:
            ents.append(fm.SceneEntity(timestamp=ts, frame_id=FRAME, id=f"{v}/slot", cubes=[
                fm.CubePrimitive(pose=_pose(s.ref, _yaw_q(s.sp_yaw)),
                                 size=fm.Vector3(x=0.15, y=0.15, z=0.15), color=_rgba(col, 0.25))]))
        return fm.SceneUpdate(entities=ents)

    def event(self, name: str, t: float, kind: str, text: str, file: str = "",
              line: int = 0) -> tuple[str, fm.Log]:
        """One vehicle's event as a foxglove.Log on ``/<name>/events``."""
        return (f"/{name}/events", fm.Log(timestamp=timestamp(t),
                                          level=_LEVEL.get(kind, fm.LogLevel.Info),
                                          message=f"{kind}: {text}", name=name, file=file,
                                          line=line))

    # -- once
    def world(self, t: float, volume=None, fence=None) -> list[tuple[str, object]]:
        """The frames (``world`` z-up -> ``mocap_ned``, a half turn about north) and the
        room: the capture volume and the geofence (``Box`` objects with ``lo``/``hi``,
        NED m) as boxes on ``/world/scene``."""
        ts = timestamp(t)
        out: list[tuple[str, object]] = [(TF, fm.FrameTransforms(transforms=[fm.FrameTransform(
            timestamp=ts, parent_frame_id=WORLD, child_frame_id=FRAME,
            translation=fm.Vector3(x=0.0, y=0.0, z=0.0),
            rotation=fm.Quaternion(x=1.0, y=0.0, z=0.0, w=0.0))]))]
        ents = []
        for ident, box, col, alpha in (("capture_volume", volume, (0.3, 0.6, 1.0), 0.05),
                                       ("geofence", fence, (1.0, 0.3, 0.2), 0.0)):
            if box is None:
                continue
            lo, hi = box.lo, box.hi
            centre = [(a + b) / 2 for a, b in zip(lo, hi)]
            cubes = [fm.CubePrimitive(pose=_pose(centre), size=_v([b - a for a, b in zip(lo, hi)]),
                                      color=_rgba(col, alpha))] if alpha else []
            ents.append(fm.SceneEntity(
                timestamp=ts, frame_id=FRAME, id=ident, cubes=cubes,
                lines=[fm.LinePrimitive(type=fm.LinePrimitiveLineType.LineList,
                                        pose=_pose((0, 0, 0)), thickness=0.01,
                                        points=_box_edges(lo, hi), color=_rgba(col, 0.8))],
                metadata=[fm.KeyValuePair(key="min", value=json.dumps(list(lo))),
                          fm.KeyValuePair(key="max", value=json.dumps(list(hi)))]))
        if ents:
            out.append((WORLD_SCENE, fm.SceneUpdate(entities=ents)))
        return out


# ----------------------------------------------------------------------------- channels
_TYPED = {fm.SceneUpdate: fc.SceneUpdateChannel, fm.FrameTransforms: fc.FrameTransformsChannel,
          fm.PoseInFrame: fc.PoseInFrameChannel, fm.Log: fc.LogChannel}


def json_channel_schema(cls) -> Schema:
    """The SDK Schema of a JSON message dataclass (``mavform.<Name>``, jsonschema)."""
    return Schema(name=f"mavform.{cls.__name__}", encoding="jsonschema",
                  data=json.dumps(json_schema(cls)).encode())


class Publisher:
    """Logs ``(topic, message)`` pairs on SDK channels of ``context`` (one per topic,
    opened on first use: the SDK's typed channel for its messages, a JSON channel with
    the dataclass's schema for ours); counts the messages per topic."""

    def __init__(self, context: Context):
        self.context = context
        self.channels: dict[str, object] = {}
        self.counts: dict[str, int] = {}

    def _open(self, topic: str, msg):
        typed = _TYPED.get(type(msg))
        if typed is not None:
            ch = typed(topic, context=self.context)
        elif dataclasses.is_dataclass(msg):
            ch = Channel(topic, schema=json_channel_schema(type(msg)), message_encoding="json",
                         context=self.context)
        else:
            raise TypeError(f"{topic}: no channel for {type(msg).__name__}")
        self.channels[topic] = ch
        return ch

    def log(self, topic: str, msg, t: float) -> None:
        """Log ``msg`` on ``topic`` at time ``t`` (s)."""
        ch = self.channels.get(topic) or self._open(topic, msg)
        if dataclasses.is_dataclass(msg):
            msg = json.dumps(dataclasses.asdict(msg), separators=(",", ":"),
                             allow_nan=False).encode()
        ch.log(msg, log_time=stamp_ns(t))
        self.counts[topic] = self.counts.get(topic, 0) + 1

    def log_all(self, items, t: float) -> None:
        for topic, msg in items:
            self.log(topic, msg, t)

    def close(self) -> None:
        for ch in self.channels.values():
            ch.close()
        self.channels.clear()
