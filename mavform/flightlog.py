"""Flight logs: one format for simulated and real flights.

A flight log is a folder::

    manifest.json            what flew: vehicles, roles, bodies, plan, MOCAP, source
    <vehicle>.csv            one row per ground-station cycle (50 Hz), columns below
    <vehicle>-events.csv     t, kind, text: phases, failsafes, refusals, faults

Every ground station writes its own CSV (so a killed station loses only its
unflushed tail, at most one second: rows are flushed every second of log time).
Columns of ``<vehicle>.csv`` (NED, SI units; empty = unknown):

=============== ============================================================
t               ground-station time (s)
phase           ground-station phase (connect, preflight, takeoff, mission, ...)
mode, armed     vehicle flight mode and armed flag from its HEARTBEAT
own_x..own_yaw  own rigid body from MOCAP (m, rad); own_ok = 1 when tracked
other_x..z      the other body (leader for a follower, nearest for a leader)
mocap_t         capture time of the last frame used; mocap_lat = receive - capture (s)
des_x..z        desired point from the planner, before safety filters
sp_x..sp_yaw    the setpoint sent (position, velocity, acceleration, yaw)
tel_x..tel_vz   LOCAL_POSITION_NED from the vehicle
true_x..z       true position (simulator only)
=============== ============================================================
"""

from __future__ import annotations

import csv
import json
import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

FORMAT = "mavform-log/1"

COLUMNS = (
    "t", "phase", "mode", "armed",
    "own_x", "own_y", "own_z", "own_yaw", "own_ok",
    "other_x", "other_y", "other_z", "other_ok",
    "mocap_t", "mocap_lat",
    "des_x", "des_y", "des_z",
    "sp_x", "sp_y", "sp_z", "sp_vx", "sp_vy", "sp_vz", "sp_ax", "sp_ay", "sp_az", "sp_yaw",
    "tel_x", "tel_y", "tel_z", "tel_vx", "tel_vy", "tel_vz",
    "true_x", "true_y", "true_z",
)
TEXT_COLUMNS = ("phase", "mode")
EVENT_COLUMNS = ("t", "kind", "text")


def _fmt(v) -> str:
    if v is None:
        return ""
    if isinstance(v, bool):
        return "1" if v else "0"
    if isinstance(v, float):
        if math.isnan(v):
            return ""
        return f"{v:.6f}".rstrip("0").rstrip(".") if abs(v) < 1e6 else repr(v)
    return str(v)


class VehicleLogWriter:
    """Writes one vehicle's CSV and events, flushed every ``flush_every`` s of log time."""

    def __init__(self, folder, name: str, flush_every: float = 1.0):
        self.folder = Path(folder)
        self.folder.mkdir(parents=True, exist_ok=True)
        self.name = name
        self.path = self.folder / f"{name}.csv"
        self.events_path = self.folder / f"{name}-events.csv"
        self._f = open(self.path, "w", newline="")
        self._ef = open(self.events_path, "w", newline="")
        self._w = csv.writer(self._f)
        self._ew = csv.writer(self._ef)
        self._w.writerow(COLUMNS)
        self._ew.writerow(EVENT_COLUMNS)
        self._f.flush()
        self._ef.flush()
        self.flush_every = flush_every
        self._last_flush = -math.inf
        self.rows = 0

    def row(self, values: dict) -> None:
        """Append a row; keys are :data:`COLUMNS` (missing = empty)."""
        self._w.writerow([_fmt(values.get(c)) for c in COLUMNS])
        self.rows += 1
        t = values.get("t", 0.0) or 0.0
        if t - self._last_flush >= self.flush_every:
            self.flush()
            self._last_flush = t

    def event(self, t: float, kind: str, text: str) -> None:
        self._ew.writerow([_fmt(t), kind, text])
        self._ef.flush()

    def flush(self) -> None:
        self._f.flush()
        self._ef.flush()

    def close(self) -> None:
        if not self._f.closed:
            self.flush()
            self._f.close()
            self._ef.close()


def write_manifest(folder, manifest: dict) -> Path:
    """Write ``manifest.json`` (adds the format tag); merges with an existing one."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / "manifest.json"
    data = {"format": FORMAT}
    if path.exists():
        try:
            old = json.loads(path.read_text())
            if isinstance(old, dict):
                data.update(old)
        except json.JSONDecodeError:
            pass
    vehicles = {v["name"]: v for v in data.get("vehicles", [])}
    for v in manifest.get("vehicles", []):
        vehicles[v["name"]] = v
    data.update({k: v for k, v in manifest.items() if k != "vehicles"})
    data["vehicles"] = list(vehicles.values())
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(data, indent=2) + "\n")
    os.replace(tmp, path)
    return path


@dataclass
class VehicleLog:
    """One vehicle's log, read back: numeric columns as float arrays (NaN = empty)."""

    name: str
    meta: dict
    data: dict
    text: dict
    events: list

    def __getitem__(self, col: str) -> np.ndarray:
        return self.data[col]

    def __len__(self) -> int:
        return len(self.data["t"])


class LogError(ValueError):
    pass


def read_vehicle_csv(path) -> tuple[dict, dict]:
    path = Path(path)
    try:
        f = open(path, newline="")
    except OSError as exc:
        raise LogError(f"{path}: cannot read ({exc.strerror})") from None
    with f:
        r = csv.reader(f)
        try:
            header = next(r)
        except StopIteration:
            raise LogError(f"{path}: empty file (no header)") from None
        missing = [c for c in ("t", "own_x", "own_y", "own_z") if c not in header]
        if missing:
            raise LogError(f"{path}: line 1: missing columns {missing}")
        cols = {c: [] for c in header}
        for lineno, row in enumerate(r, start=2):
            if len(row) != len(header):
                raise LogError(f"{path}: line {lineno}: {len(row)} fields, expected {len(header)}"
                               " (truncated or corrupt)")
            for c, v in zip(header, row):
                cols[c].append(v)
    data, text = {}, {}
    for c, vals in cols.items():
        if c in TEXT_COLUMNS:
            text[c] = vals
            continue
        arr = np.empty(len(vals))
        for i, v in enumerate(vals):
            if v == "":
                arr[i] = np.nan
                continue
            try:
                arr[i] = float(v)
            except ValueError:
                raise LogError(f"{path}: line {i + 2}: column {c!r}: not a number: {v!r}") from None
        data[c] = arr
    return data, text


def read_log(folder) -> tuple[dict, list[VehicleLog]]:
    """Read a flight-log folder: (manifest, [VehicleLog, ...])."""
    folder = Path(folder)
    mpath = folder / "manifest.json"
    if not folder.is_dir():
        raise LogError(f"{folder}: not a flight-log folder")
    try:
        manifest = json.loads(mpath.read_text())
    except OSError:
        raise LogError(f"{mpath}: missing manifest") from None
    except json.JSONDecodeError as exc:
        raise LogError(f"{mpath}: line {exc.lineno}: not valid JSON ({exc.msg})") from None
    if not isinstance(manifest, dict) or manifest.get("format") != FORMAT:
        raise LogError(f"{mpath}: not a {FORMAT} manifest")
    logs = []
    for v in manifest.get("vehicles", []):
        name = v.get("name")
        if not name:
            raise LogError(f"{mpath}: a vehicle entry has no name")
        data, text = read_vehicle_csv(folder / v.get("csv", f"{name}.csv"))
        events = []
        epath = folder / v.get("events", f"{name}-events.csv")
        if epath.exists():
            with open(epath, newline="") as f:
                r = csv.reader(f)
                next(r, None)
                for lineno, row in enumerate(r, start=2):
                    if len(row) != 3:
                        raise LogError(f"{epath}: line {lineno}: expected 3 fields")
                    try:
                        events.append((float(row[0]), row[1], row[2]))
                    except ValueError:
                        raise LogError(f"{epath}: line {lineno}: bad time {row[0]!r}") from None
        logs.append(VehicleLog(name=name, meta=v, data=data, text=text, events=events))
    return manifest, logs
