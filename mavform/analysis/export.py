"""Export a flight log to MCAP, to open it in Foxglove (optional extra: ``pip install mcap``).

One flight becomes one ``.mcap`` file of JSON messages, each channel with a JSON
schema. Per vehicle ``<v>`` (topics are listed in :func:`topics_for`):

``/<v>/mocap``     foxglove.PoseInFrame: own rigid body from MOCAP (position, yaw)
``/<v>/true``      foxglove.PoseInFrame: true position (simulator logs only; yaw from MOCAP)
``/<v>/desired``   foxglove.PoseInFrame: the planner's desired point (yaw of the setpoint)
``/<v>/setpoint``  foxglove.PoseInFrame: the position setpoint sent, with its yaw
``/<v>/error``     mavform.TrackingError: position minus reference (leader + offset for a
                   follower, own desired point for a leader), per axis and 3-D norm
``/<v>/status``    mavform.Status: phase, mode, armed, MOCAP capture time, latency,
                   tracked flags, setpoint velocity/acceleration, vehicle telemetry
``/<v>/events``    foxglove.Log: the events file (phases, failsafes, refusals, ...)

plus ``/tf`` (foxglove.FrameTransform, one message): the ``mocap_ned`` frame of every
pose inside a z-up ``world`` frame (a 180 degree turn about north), so Foxglove's 3-D
panel shows height upwards. Poses are NED metres in ``mocap_ned``; a row whose values
are empty (NaN) gives no message on that topic. Message times are the log's ``t``
(s, as nanoseconds: simulator logs start near 0, i.e. 1970 in Foxglove's clock;
real flights carry UNIX time).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from mavform.analysis.metrics import FormationResult, analyse, reference_error
from mavform.core import rotations
from mavform.core.flightlog import VehicleLog

FRAME = "mocap_ned"
WORLD = "world"

_TIME = {"type": "object", "title": "time", "properties": {
    "sec": {"type": "integer", "minimum": 0},
    "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999}}}
_VEC3 = {"type": "object", "title": "foxglove.Vector3", "properties": {
    k: {"type": "number"} for k in "xyz"}, "required": list("xyz")}
_QUAT = {"type": "object", "title": "foxglove.Quaternion", "properties": {
    k: {"type": "number"} for k in "xyzw"}, "required": list("xyzw")}
_NUM = {"type": ["number", "null"]}

SCHEMAS = {
    "foxglove.PoseInFrame": {
        "title": "foxglove.PoseInFrame", "type": "object",
        "description": "A timestamped pose in a named frame (NED m, mavform)",
        "properties": {"timestamp": _TIME, "frame_id": {"type": "string"},
                       "pose": {"type": "object", "title": "foxglove.Pose",
                                "properties": {"position": _VEC3, "orientation": _QUAT},
                                "required": ["position", "orientation"]}},
        "required": ["timestamp", "frame_id", "pose"]},
    "foxglove.Log": {
        "title": "foxglove.Log", "type": "object",
        "properties": {"timestamp": _TIME,
                       "level": {"type": "integer", "minimum": 0, "maximum": 5,
                                 "description": "0 unknown, 1 debug, 2 info, 3 warning, "
                                                "4 error, 5 fatal"},
                       "message": {"type": "string"}, "name": {"type": "string"},
                       "file": {"type": "string"}, "line": {"type": "integer", "minimum": 0}},
        "required": ["timestamp", "level", "message", "name", "file", "line"]},
    "foxglove.FrameTransform": {
        "title": "foxglove.FrameTransform", "type": "object",
        "properties": {"timestamp": _TIME, "parent_frame_id": {"type": "string"},
                       "child_frame_id": {"type": "string"}, "translation": _VEC3,
                       "rotation": _QUAT},
        "required": ["timestamp", "parent_frame_id", "child_frame_id", "translation",
                     "rotation"]},
    "mavform.TrackingError": {
        "title": "mavform.TrackingError", "type": "object",
        "description": "Position minus reference, NED m",
        "properties": {"timestamp": _TIME, "t": {"type": "number"},
                       "kind": {"enum": ["formation", "tracking"]},
                       "reference": {"type": "string"}, "in_mission": {"type": "boolean"},
                       "x": {"type": "number"}, "y": {"type": "number"},
                       "z": {"type": "number"}, "norm": {"type": "number"}},
        "required": ["timestamp", "x", "y", "z", "norm"]},
    "mavform.Status": {
        "title": "mavform.Status", "type": "object",
        "description": "One ground-station cycle (NED, SI units; null = unknown)",
        "properties": {"timestamp": _TIME, "t": {"type": "number"},
                       "phase": {"type": "string"}, "mode": {"type": "string"},
                       "armed": {"type": ["boolean", "null"]},
                       "own_ok": {"type": ["boolean", "null"]},
                       "other_ok": {"type": ["boolean", "null"]},
                       "mocap_t": _NUM, "mocap_lat_s": _NUM,
                       "other": {"type": "object", "properties": {k: _NUM for k in "xyz"}},
                       "sp_velocity": {"type": "object", "properties": {k: _NUM for k in "xyz"}},
                       "sp_acceleration": {"type": "object",
                                           "properties": {k: _NUM for k in "xyz"}},
                       "sp_yaw": _NUM,
                       "tel_position": {"type": "object", "properties": {k: _NUM for k in "xyz"}},
                       "tel_velocity": {"type": "object",
                                        "properties": {k: _NUM for k in "xyz"}}},
        "required": ["timestamp", "t", "phase"]},
}

#: (topic suffix, schema) per vehicle, in file order.
TOPICS = (("mocap", "foxglove.PoseInFrame"), ("true", "foxglove.PoseInFrame"),
          ("desired", "foxglove.PoseInFrame"), ("setpoint", "foxglove.PoseInFrame"),
          ("error", "mavform.TrackingError"), ("status", "mavform.Status"),
          ("events", "foxglove.Log"))

_LEVEL = {"failsafe": 4, "error": 4, "crash": 5, "warning": 3, "refused": 3, "safety": 3,
          "link": 3}


def _need_mcap():
    try:
        from mcap.writer import CompressionType, Writer
    except ImportError:
        raise ValueError("MCAP export needs the mcap package: pip install mcap "
                         "(or pip install 'mavform[mcap]')") from None
    return Writer, CompressionType


def _vec(v, nullable: bool = False) -> dict:
    if nullable:
        return {a: _f(v[k]) for k, a in enumerate("xyz")}
    return {"x": float(v[0]), "y": float(v[1]), "z": float(v[2])}


def _stamp(t: float) -> dict:
    ns = round(float(t) * 1e9)
    return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}


def _yaw_quat(yaw: float) -> dict:
    if not math.isfinite(yaw):
        return {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}
    w, x, y, z = rotations.quat_from_euler(float(yaw), 0.0, 0.0)
    return {"x": x, "y": y, "z": z, "w": w}


def _f(v) -> float | None:
    v = float(v)
    return v if math.isfinite(v) else None


def _b(v) -> bool | None:
    v = float(v)
    return bool(v) if math.isfinite(v) else None


def topics_for(vl: VehicleLog, res: FormationResult | None = None) -> dict:
    """Expected message count per topic of one vehicle (what :func:`export_mcap` writes)."""
    d = vl.data
    n = len(vl)

    def finite(prefix):
        cols = [d.get(f"{prefix}_{a}") for a in "xyz"]
        if any(c is None for c in cols):
            return 0
        return int(np.isfinite(np.stack(cols, axis=1)).all(axis=1).sum())

    out = {f"/{vl.name}/mocap": finite("own"), f"/{vl.name}/true": finite("true"),
           f"/{vl.name}/desired": finite("des"), f"/{vl.name}/setpoint": finite("sp")}
    if res is not None and vl.name in res.series:
        err = reference_error(res, vl.name)[1]
        out[f"/{vl.name}/error"] = int(np.isfinite(err).all(axis=1).sum())
    out[f"/{vl.name}/status"] = n
    out[f"/{vl.name}/events"] = len(vl.events)
    return {k: v for k, v in out.items() if v}


def export_mcap(manifest: dict, logs: list[VehicleLog], path, res: FormationResult | None = None,
                folder: str | None = None) -> dict:
    """Write one flight as an MCAP file of JSON messages (see the module docstring).

    Parameters
    ----------
    manifest, logs
        The flight, as :func:`mavform.core.flightlog.read_log` returns it.
    path : path-like
        The ``.mcap`` file to write (replaced).
    res : FormationResult, optional
        Its analysis (computed when not given), for the error topics.
    folder : str, optional
        The log folder, recorded in the file's metadata.

    Returns
    -------
    dict
        Message count per topic.

    Raises
    ------
    ValueError
        The ``mcap`` package is missing, or a time is negative (MCAP times are unsigned).
    """
    Writer, CompressionType = _need_mcap()
    if res is None:
        res = analyse(manifest, logs)
    try:
        import zstandard  # noqa: F401

        comp = CompressionType.ZSTD
    except ImportError:
        comp = CompressionType.NONE
    items = _flight_messages(logs, res)
    path = Path(path)
    if path.parent and not path.parent.exists():
        path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as f:
        counts = _write_messages(Writer(f, compression=comp), items, manifest, logs, folder)
    tmp.replace(path)
    return counts


def _flight_messages(logs: list[VehicleLog], res: FormationResult) -> list[tuple]:
    """Every message of the flight as ``(ns, order, topic, message)``, in time order:
    the vehicles' samples and events (``order`` keeps their order within a time) and
    one ``/tf`` at the first sample."""
    msgs: list[tuple[int, str, dict]] = []
    t_first = math.inf
    for vl in logs:
        msgs += _sample_messages(vl, res)
        if len(vl):
            t_first = min(t_first, float(vl.data["t"][0]))
        msgs += _event_messages(vl)
    items = [(ns, order, topic, msg) for order, (ns, topic, msg) in enumerate(msgs)]
    if not math.isfinite(t_first):
        t_first = min((ns for ns, *_ in items), default=0) / 1e9
    items.append((round(t_first * 1e9), -1, "/tf", {
        "timestamp": _stamp(t_first), "parent_frame_id": WORLD, "child_frame_id": FRAME,
        "translation": {"x": 0.0, "y": 0.0, "z": 0.0},
        "rotation": {"x": 1.0, "y": 0.0, "z": 0.0, "w": 0.0}}))
    items.sort(key=lambda it: (it[0], it[1]))
    return items


def _sample_messages(vl: VehicleLog, res: FormationResult) -> list[tuple[int, str, dict]]:
    """``(ns, topic, message)`` of one vehicle's samples, in log order: per sample its
    poses (MOCAP, true, desired, setpoint; where finite), error (where finite), status."""
    d, n, name = vl.data, len(vl), vl.name
    t = d["t"]
    if n and t[0] < 0:
        raise ValueError(f"{vl.meta.get('csv', name + '.csv')}: line 2: negative time "
                         f"t = {t[0]!r}: MCAP needs t >= 0")
    phase = vl.text.get("phase", [""] * n)
    mode = vl.text.get("mode", [""] * n)
    yaw = d.get("own_yaw", np.full(n, np.nan))
    sp_yaw = d.get("sp_yaw", np.full(n, np.nan))
    cols = {"own": "own_{}", "true": "true_{}", "des": "des_{}", "sp": "sp_{}",
            "other": "other_{}", "sp_v": "sp_v{}", "sp_a": "sp_a{}", "tel": "tel_{}",
            "tel_v": "tel_v{}"}
    pos = {p: np.stack([d.get(c.format(a), np.full(n, np.nan)) for a in "xyz"], axis=1)
           for p, c in cols.items()}
    ok = {p: np.isfinite(v).all(axis=1) for p, v in pos.items()}
    _, err, _, _, kind = reference_error(res, name)
    err_ok = np.isfinite(err).all(axis=1)
    flying = res.series[name].flying
    ref_name = "leader + offset" if kind == "formation" else "own desired point"
    out: list[tuple[int, str, dict]] = []
    for i in range(n):
        ns = round(t[i] * 1e9)
        st = _stamp(t[i])
        for p, topic, q in (("own", "mocap", yaw[i]), ("true", "true", yaw[i]),
                            ("des", "desired", sp_yaw[i]), ("sp", "setpoint", sp_yaw[i])):
            if ok[p][i]:
                out.append((ns, f"/{name}/{topic}", {
                    "timestamp": st, "frame_id": FRAME,
                    "pose": {"position": _vec(pos[p][i]), "orientation": _yaw_quat(q)}}))
        if err_ok[i]:
            e = err[i]
            out.append((ns, f"/{name}/error", {
                "timestamp": st, "t": float(t[i]), "kind": kind, "reference": ref_name,
                "in_mission": bool(flying[i]), "x": float(e[0]), "y": float(e[1]),
                "z": float(e[2]), "norm": float(np.linalg.norm(e))}))
        out.append((ns, f"/{name}/status", {
            "timestamp": st, "t": float(t[i]), "phase": phase[i], "mode": mode[i],
            "armed": _b(d["armed"][i]) if "armed" in d else None,
            "own_ok": _b(d["own_ok"][i]) if "own_ok" in d else None,
            "other_ok": _b(d["other_ok"][i]) if "other_ok" in d else None,
            "mocap_t": _f(d["mocap_t"][i]) if "mocap_t" in d else None,
            "mocap_lat_s": _f(d["mocap_lat"][i]) if "mocap_lat" in d else None,
            "other": _vec(pos["other"][i], True), "sp_velocity": _vec(pos["sp_v"][i], True),
            "sp_acceleration": _vec(pos["sp_a"][i], True), "sp_yaw": _f(sp_yaw[i]),
            "tel_position": _vec(pos["tel"][i], True),
            "tel_velocity": _vec(pos["tel_v"][i], True)}))
    return out


def _event_messages(vl: VehicleLog) -> list[tuple[int, str, dict]]:
    """``(ns, topic, message)`` of one vehicle's events (foxglove.Log)."""
    name = vl.name
    events_file = vl.meta.get("events", f"{name}-events.csv")
    out: list[tuple[int, str, dict]] = []
    for k, (te, kind_e, text) in enumerate(vl.events):
        if te < 0:
            raise ValueError(f"{events_file}: line {k + 2}: negative time {te!r}: "
                             "MCAP needs t >= 0")
        out.append((round(te * 1e9), f"/{name}/events", {
            "timestamp": _stamp(te), "level": _LEVEL.get(kind_e, 2),
            "message": f"{kind_e}: {text}", "name": name, "file": events_file,
            "line": k + 2}))
    return out


def _write_messages(w, items: list[tuple], manifest: dict, logs: list[VehicleLog],
                    folder: str | None) -> dict:
    """Write ``items`` with the MCAP writer ``w``: schemas, a channel per topic present,
    the manifest as metadata, the messages; returns the message count per topic."""
    w.start(profile="", library="mavform")
    schema_ids = {name: w.register_schema(name=name, encoding="jsonschema",
                                          data=json.dumps(sch).encode())
                  for name, sch in SCHEMAS.items()}
    present = {it[2] for it in items}
    channels = {"/tf": w.register_channel("/tf", "json", schema_ids["foxglove.FrameTransform"])}
    for vl in logs:
        for suffix, schema in TOPICS:
            topic = f"/{vl.name}/{suffix}"
            if topic in present:
                channels[topic] = w.register_channel(topic, "json", schema_ids[schema],
                                                     metadata={"vehicle": vl.name})
    meta = {"format": str(manifest.get("format", "")),
            "source": str(manifest.get("source", "")), "manifest": json.dumps(manifest)}
    if folder:
        meta["log"] = str(folder)
    w.add_metadata("mavform", meta)
    counts: dict = {}
    for ns, _, topic, msg in items:
        w.add_message(channels[topic], log_time=ns, publish_time=ns,
                      data=json.dumps(msg, separators=(",", ":"), allow_nan=False).encode())
        counts[topic] = counts.get(topic, 0) + 1
    w.finish()
    return counts


def export_folder(folder, path, allow_truncated: bool = False, warn=None) -> dict:
    """Read the flight log in ``folder`` and write it as MCAP to ``path``; counts per topic."""
    from mavform.core.flightlog import read_log

    manifest, logs = read_log(folder, allow_truncated=allow_truncated, warn=warn)
    return export_mcap(manifest, logs, path, folder=str(folder))
