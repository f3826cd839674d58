"""Flight logs: one format for simulated and real flights (for users: ``docs/logs.md``).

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
mocap_n         frames of the own body taken so far (a row shows only the last of the
                frames that came within one cycle; this counts them all)
des_x..z        desired point from the planner, before safety filters
sp_x..sp_yaw    the setpoint sent (position, velocity, acceleration, yaw)
tel_x..tel_vz   LOCAL_POSITION_NED from the vehicle
true_x..z       true position (simulator only)
plan_t          the fleet's plan time (s): a leader's mission time (paused while it
                holds), a follower's the time it flies its keyframed slots at
=============== ============================================================
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
from collections.abc import Callable
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np

try:  # POSIX: serialise the manifest's read-modify-write between station processes
    import fcntl
except ImportError:  # pragma: no cover - Windows
    fcntl = None

FORMAT = "mavform-log/1"

COLUMNS = (
    "t", "phase", "mode", "armed",
    "own_x", "own_y", "own_z", "own_yaw", "own_ok",
    "other_x", "other_y", "other_z", "other_ok",
    "mocap_t", "mocap_lat", "mocap_n",
    "des_x", "des_y", "des_z",
    "sp_x", "sp_y", "sp_z", "sp_vx", "sp_vy", "sp_vz", "sp_ax", "sp_ay", "sp_az", "sp_yaw",
    "tel_x", "tel_y", "tel_z", "tel_vx", "tel_vy", "tel_vz",
    "true_x", "true_y", "true_z",
    "plan_t",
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


@contextmanager
def _folder_lock(folder: Path):
    """Exclusive lock on the log folder while one process updates its manifest, so two
    ground stations starting at the same instant do not lose each other's entry."""
    fd = None
    if fcntl is not None:
        try:
            fd = os.open(folder, os.O_RDONLY)
            fcntl.flock(fd, fcntl.LOCK_EX)
        except OSError:
            if fd is not None:
                os.close(fd)
            fd = None
    try:
        yield
    finally:
        if fd is not None:
            fcntl.flock(fd, fcntl.LOCK_UN)
            os.close(fd)


def write_manifest(folder, manifest: dict) -> Path:
    """Write ``manifest.json`` (adds the format tag); merges with an existing one."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    with _folder_lock(folder):
        return _write_manifest(folder, manifest)


def _write_manifest(folder: Path, manifest: dict) -> Path:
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


def _read_lines(path: Path, allow_truncated: bool, warn) -> str:
    """The text of a log CSV; checks the encoding and that the last line is complete."""
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise LogError(f"{path}: cannot read ({exc.strerror})") from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        line = raw.count(b"\n", 0, exc.start) + 1
        raise LogError(f"{path}: line {line}: not UTF-8 text (corrupt file?)") from None
    if "\x00" in text:
        line = text.count("\n", 0, text.index("\x00")) + 1
        raise LogError(f"{path}: line {line}: NUL bytes (corrupt file?)")
    if text and not text.endswith("\n"):
        line = text.count("\n") + 1
        if not allow_truncated or line == 1:
            raise LogError(f"{path}: line {line}: the file ends mid-line (truncated: was the "
                           "station killed?); --allow-truncated drops the incomplete row")
        if warn:
            warn(f"{path}: line {line}: incomplete last row dropped (truncated file)")
        text = text[: text.rindex("\n") + 1]
    return text


def read_vehicle_csv(path, allow_truncated: bool = False,
                     warn: Callable[[str], None] | None = None) -> tuple[dict, dict]:
    """Read one ``<vehicle>.csv``: (numeric columns as float arrays, text columns as lists).

    Parameters
    ----------
    path : path-like
        The CSV file.
    allow_truncated : bool
        Drop an incomplete last row (a station killed mid-write) instead of failing.
    warn : callable, optional
        Called with a one-line message for what was dropped.

    Raises
    ------
    LogError
        One line naming the file and the line: unreadable, truncated, a row with the
        wrong number of fields, a non-number in a numeric column, an empty or
        decreasing time ``t``.
    """
    path = Path(path)
    text = _read_lines(path, allow_truncated, warn)
    r = csv.reader(io.StringIO(text, newline=""))
    try:
        header = next(r)
    except StopIteration:
        raise LogError(f"{path}: empty file (no header)") from None
    except csv.Error as exc:
        raise LogError(f"{path}: line 1: {exc}") from None
    missing = [c for c in ("t", "own_x", "own_y", "own_z") if c not in header]
    if missing:
        raise LogError(f"{path}: line 1: missing columns {missing}")
    dup = sorted({c for c in header if header.count(c) > 1})
    if dup:
        raise LogError(f"{path}: line 1: repeated columns {dup}")
    cols = {c: [] for c in header}
    lineno = 1
    try:
        for lineno, row in enumerate(r, start=2):
            if len(row) != len(header):
                raise LogError(f"{path}: line {lineno}: {len(row)} fields, expected {len(header)}"
                               " (truncated or corrupt)")
            for c, v in zip(header, row):
                cols[c].append(v)
    except csv.Error as exc:
        raise LogError(f"{path}: line {lineno + 1}: {exc}") from None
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
    t = data["t"]
    bad = np.flatnonzero(~np.isfinite(t))
    if len(bad):
        raise LogError(f"{path}: line {bad[0] + 2}: column 't' is empty or not finite")
    back = np.flatnonzero(np.diff(t) < 0)
    if len(back):
        i = back[0] + 1
        raise LogError(f"{path}: line {i + 2}: time t goes backwards ({t[i]!r} after {t[i - 1]!r})")
    return data, text


def _check_manifest(mpath: Path, manifest: dict) -> None:
    vehicles = manifest.get("vehicles")
    if not isinstance(vehicles, list) or not vehicles:
        raise LogError(f"{mpath}: 'vehicles': expected a non-empty list of vehicles")
    seen = set()
    for i, v in enumerate(vehicles):
        where = f"{mpath}: vehicles[{i}]"
        if not isinstance(v, dict):
            raise LogError(f"{where}: expected an object, got {v!r}")
        name = v.get("name")
        if not name or not isinstance(name, str):
            raise LogError(f"{where}: a vehicle entry has no name")
        if name in seen:
            raise LogError(f"{where}: vehicle {name!r} listed twice")
        seen.add(name)
        for key in ("csv", "events"):
            if key in v and not isinstance(v[key], str):
                raise LogError(f"{where}.{key}: expected a file name, got {v[key]!r}")
        if v.get("role", "leader") not in ("leader", "follower"):
            raise LogError(f"{where}.role: expected 'leader' or 'follower', got {v['role']!r}")
        off = v.get("offset")
        if off is not None and not (isinstance(off, list) and len(off) == 3 and all(
                isinstance(x, (int, float)) and not isinstance(x, bool) for x in off)):
            raise LogError(f"{where}.offset: expected 3 numbers (NED m), got {off!r}")
        if v.get("offset_frame", "world") not in ("world", "heading"):
            raise LogError(f"{where}.offset_frame: expected 'world' or 'heading', "
                           f"got {v['offset_frame']!r}")


def read_events_csv(path, allow_truncated: bool = False,
                    warn: Callable[[str], None] | None = None) -> list:
    """Read ``<vehicle>-events.csv``: a list of (t, kind, text); errors name file and line."""
    path = Path(path)
    text = _read_lines(path, allow_truncated, warn)
    events = []
    r = csv.reader(io.StringIO(text, newline=""))
    lineno = 1
    try:
        next(r, None)
        for lineno, row in enumerate(r, start=2):
            if len(row) != 3:
                raise LogError(f"{path}: line {lineno}: expected 3 fields (t, kind, text), "
                               f"got {len(row)}")
            try:
                events.append((float(row[0]), row[1], row[2]))
            except ValueError:
                raise LogError(f"{path}: line {lineno}: bad time {row[0]!r}") from None
    except csv.Error as exc:
        raise LogError(f"{path}: line {lineno + 1}: {exc}") from None
    return events


def read_log(folder, allow_truncated: bool = False,
             warn: Callable[[str], None] | None = None) -> tuple[dict, list[VehicleLog]]:
    """Read a flight-log folder: (manifest, [VehicleLog, ...]).

    Raises :class:`LogError` (a ``ValueError``) with one line naming the file and the
    line (or the manifest key) for a missing, truncated or corrupt log.
    ``allow_truncated`` drops an incomplete last row of a CSV instead (``warn`` is
    told).
    """
    folder = Path(folder)
    mpath = folder / "manifest.json"
    if not folder.is_dir():
        raise LogError(f"{folder}: not a flight-log folder")
    try:
        manifest = json.loads(mpath.read_bytes().decode("utf-8"))
    except OSError:
        csvs = sorted(p.name for p in folder.glob("*.csv"))
        raise LogError(f"{mpath}: missing manifest" + (
            f" (the folder has {', '.join(csvs[:4])}{' ...' if len(csvs) > 4 else ''}: "
            "every ground station writes it when it starts)" if csvs else "")) from None
    except UnicodeDecodeError:
        raise LogError(f"{mpath}: not UTF-8 text (corrupt file?)") from None
    except json.JSONDecodeError as exc:
        raise LogError(f"{mpath}: line {exc.lineno}: not valid JSON ({exc.msg})") from None
    if not isinstance(manifest, dict) or manifest.get("format") != FORMAT:
        raise LogError(f"{mpath}: not a {FORMAT} manifest")
    _check_manifest(mpath, manifest)
    logs = []
    for v in manifest["vehicles"]:
        name = v["name"]
        data, text = read_vehicle_csv(folder / v.get("csv", f"{name}.csv"),
                                      allow_truncated=allow_truncated, warn=warn)
        epath = folder / v.get("events", f"{name}-events.csv")
        events = read_events_csv(epath, allow_truncated, warn) if epath.exists() else []
        logs.append(VehicleLog(name=name, meta=v, data=data, text=text, events=events))
    return manifest, logs
