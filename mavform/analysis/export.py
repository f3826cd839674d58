"""Export a flight log to MCAP, to open it in Foxglove (the Foxglove SDK writes it).

One flight becomes one ``.mcap`` file whose topics are the live view's (the messages
are built by :mod:`mavform.view.scene`, the one builder of both; topics listed there
and in ``docs/live.md``): per vehicle its scene, poses, tracking error, status and
events, plus ``/tf`` and the room (``/world/scene``: the manifest's capture volume and
geofence) once at the first sample. Message times are the log's ``t`` (s, as
nanoseconds: simulator logs start near 0, i.e. 1970 in Foxglove's clock; real flights
carry UNIX time). The tracking error is the
analysis's (:func:`mavform.analysis.metrics.reference_error`: leader + offset for a
follower, the own desired point for a leader).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from mavform.analysis.metrics import FormationResult, analyse, reference_error
from mavform.core.flightlog import COLUMNS, VehicleLog


def _need_mcap():
    """The SDK's ``open_mcap`` and write options; one clear line when it is missing."""
    try:
        from foxglove import open_mcap
        from foxglove.mcap import MCAPWriteOptions
    except ImportError:
        raise ValueError("MCAP export needs the Foxglove SDK: pip install foxglove-sdk") from None
    return open_mcap, MCAPWriteOptions


def room(manifest: dict):
    """``(capture volume, geofence)`` of a flight from its manifest (``capture_volume`` /
    ``geofence``: ``{"min": [x, y, z], "max": [...]}``, NED m); None where it has none
    or a malformed one (nothing is drawn rather than a box the flight did not use)."""
    from mavform.station.plans import Box

    def box(key):
        d = manifest.get(key)
        if isinstance(d, dict) and "min" in d and "max" in d:
            try:
                return Box(tuple(d["min"]), tuple(d["max"]))
            except (TypeError, ValueError):
                return None
        return None

    return box("capture_volume"), box("geofence")


def _rows(vl: VehicleLog):
    """Each row of a vehicle's log as a dict of the CSV's columns (NaN = empty)."""
    d, n = vl.data, len(vl)
    cols = [c for c in COLUMNS if c in d]
    texts = {c: vl.text.get(c, [""] * n) for c in ("phase", "mode")}
    arrays = [d[c] for c in cols]
    for i in range(n):
        row = {c: a[i] for c, a in zip(cols, arrays)}
        row.update({c: v[i] for c, v in texts.items()})
        yield row


def _messages(manifest: dict, logs: list[VehicleLog], res: FormationResult) -> list[tuple]:
    """Every message of the flight as ``(t, order, topic, message)`` in time order (the
    vehicles' samples and events, ``order`` keeping their order within a time; the
    frames and the room at the first sample)."""
    from mavform.view.scene import SceneBuilder, sample_from_row

    b = SceneBuilder()
    per: list[tuple[float, str, object]] = []
    t_first = math.inf
    for vl in logs:
        name = vl.name
        t = vl.data["t"]
        if len(vl) and t[0] < 0:
            raise ValueError(f"{vl.meta.get('csv', name + '.csv')}: line 2: negative time "
                             f"t = {t[0]!r}: MCAP needs t >= 0")
        if len(vl):
            t_first = min(t_first, float(t[0]))
        _, err, _, ref, kind = reference_error(res, name)
        flying = res.series[name].flying
        for i, row in enumerate(_rows(vl)):
            per.append((float(t[i]), name, (row, ref[i], err[i], kind, bool(flying[i]))))
        events_file = vl.meta.get("events", f"{name}-events.csv")
        for k, (te, kind_e, text) in enumerate(vl.events):
            if te < 0:
                raise ValueError(f"{events_file}: line {k + 2}: negative time {te!r}: "
                                 "MCAP needs t >= 0")
            per.append((float(te), name, ("event", kind_e, text, events_file, k + 2)))
    # One builder for the whole flight, fed in time order (the trails need it).
    order = sorted(range(len(per)), key=lambda k: (per[k][0], k))
    items: list[tuple] = []
    if not math.isfinite(t_first):
        t_first = min((p[0] for p in per), default=0.0)
    volume, fence = room(manifest)
    items += [(t_first, -1, topic, msg) for topic, msg in b.world(t_first, volume, fence)]
    for k in order:
        t, name, what = per[k]
        if what[0] == "event":
            _, kind_e, text, file, line = what
            items.append((t, k, *b.event(name, t, kind_e, text, file, line)))
        else:
            row, ref, err, kind, flying = what
            s = sample_from_row(name, row, ref=ref, kind=kind, error=err, in_mission=flying)
            items += [(t, k, topic, msg) for topic, msg in b.vehicle(s)]
    return items


def topics_for(vl: VehicleLog, res: FormationResult | None = None) -> dict:
    """Expected message count per topic of one vehicle (what :func:`export_mcap` writes;
    ``/tf`` and ``/world/scene`` are the flight's, not a vehicle's)."""
    d = vl.data
    n = len(vl)

    def finite(prefix):
        cols = [d.get(f"{prefix}_{a}") for a in "xyz"]
        if any(c is None for c in cols):
            return 0
        return int(np.isfinite(np.stack(cols, axis=1)).all(axis=1).sum())

    out = {f"/{vl.name}/scene": n, f"/{vl.name}/mocap": finite("own"),
           f"/{vl.name}/true": finite("true"), f"/{vl.name}/desired": finite("des"),
           f"/{vl.name}/setpoint": finite("sp")}
    if res is not None and vl.name in res.series:
        err = reference_error(res, vl.name)[1]
        out[f"/{vl.name}/error"] = int(np.isfinite(err).all(axis=1).sum())
    out[f"/{vl.name}/status"] = n
    out[f"/{vl.name}/events"] = len(vl.events)
    return {k: v for k, v in out.items() if v}


def export_mcap(manifest: dict, logs: list[VehicleLog], path, res: FormationResult | None = None,
                folder: str | None = None) -> dict:
    """Write one flight as an MCAP file through the Foxglove SDK (module docstring).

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
        The SDK is missing, or a time is negative (MCAP times are unsigned).
    """
    open_mcap, MCAPWriteOptions = _need_mcap()
    from foxglove import Context

    from mavform.view.scene import Publisher

    if res is None:
        res = analyse(manifest, logs)
    items = _messages(manifest, logs, res)
    items.sort(key=lambda it: (it[0], it[1]))
    path = Path(path)
    if path.parent and not path.parent.exists():
        path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    ctx = Context()
    pub = Publisher(ctx)
    writer = open_mcap(tmp, allow_overwrite=True, context=ctx,
                       writer_options=MCAPWriteOptions(profile="", compression_threads=0))
    try:
        meta = {"format": str(manifest.get("format", "")),
                "source": str(manifest.get("source", "")), "manifest": json.dumps(manifest)}
        if folder:
            meta["log"] = str(folder)
        writer.write_metadata("mavform", meta)
        for t, _, topic, msg in items:
            pub.log(topic, msg, t)
    finally:
        writer.close()
        pub.close()
    tmp.replace(path)
    return dict(pub.counts)


def export_folder(folder, path, allow_truncated: bool = False, warn=None) -> dict:
    """Read the flight log in ``folder`` and write it as MCAP to ``path``; counts per topic."""
    from mavform.core.flightlog import read_log

    manifest, logs = read_log(folder, allow_truncated=allow_truncated, warn=warn)
    return export_mcap(manifest, logs, path, folder=str(folder))
