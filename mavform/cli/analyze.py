"""``mavform analyze`` and ``mavform export``: numbers, figures and MCAP from flight logs.

A LOG is a flight-log folder (``manifest.json`` + ``<vehicle>.csv`` +
``<vehicle>-events.csv``, see ``docs/logs.md``), from ``mavform demo`` or from the
ground stations of a real flight (``mavform leader`` / ``mavform follower --log DIR``).
Several LOGs are several flights, overlaid in the figures; ``--join`` makes them the
parts of one flight (one folder per ground station, e.g. from two machines);
``--compare A B`` overlays two flights and prints B - A for every number.
"""

from __future__ import annotations

import json
import math
import sys
from dataclasses import dataclass
from pathlib import Path

from mavform.cli import CliError


def _add_logs(p, nargs: str, help: str) -> None:
    """The LOG folders, how to read them, and --json: what analyze and export share."""
    p.add_argument("logs", nargs=nargs, metavar="LOG", help=help)
    p.add_argument("--join", action="store_true",
                   help="the LOG folders are parts of ONE flight (one per ground station)")
    p.add_argument("--allow-truncated", action="store_true",
                   help="drop an incomplete last CSV row (a station killed mid-write)")
    p.add_argument("--json", action="store_true", help="print only one JSON object on stdout")


def add_analyze_arguments(p) -> None:
    p.add_argument("--compare", nargs=2, metavar=("A", "B"),
                   help="overlay two flights and print every number's difference B - A")
    p.add_argument("--out", default="mavform-analysis", metavar="DIR", help="folder for the PNGs")
    p.add_argument("--no-plots", action="store_true", help="numbers only, no figures")
    p.add_argument("--dpi", type=int, default=110, help="figure resolution (pixels per inch)")
    p.add_argument("--vehicle", action="append", metavar="NAME",
                   help="only this vehicle's numbers and figures (repeatable)")
    p.add_argument("--settle", type=float, default=0.0, metavar="S",
                   help="ignore the first S seconds of the mission in the numbers")
    p.add_argument("--mcap", metavar="FILE", help="also export the flight to this MCAP file")
    _add_logs(p, "*", "flight-log folder(s); several = several flights, overlaid")


def add_export_arguments(p) -> None:
    p.add_argument("-o", "--out", metavar="FILE", help="the .mcap file (default LOG/flight.mcap)")
    _add_logs(p, "+", "flight-log folder (several only with --join)")


# -- loading ---------------------------------------------------------------------------------


@dataclass
class Flight:
    """One flight, read and analysed."""

    label: str
    folders: list
    manifest: dict
    logs: list
    res: object


def _status(err, msg: str) -> None:
    err.print(msg, highlight=False, markup=False, soft_wrap=True)


def _warn_fn(err):
    from rich.markup import escape

    return lambda msg: err.print(f"[yellow]warning:[/] {escape(msg)}", highlight=False,
                                 soft_wrap=True)


def _unlisted(folder: Path, manifest: dict) -> list[str]:
    listed = set()
    for v in manifest.get("vehicles", []):
        listed.add(v.get("csv", f"{v['name']}.csv"))
        listed.add(v.get("events", f"{v['name']}-events.csv"))
    return sorted(p.name for p in folder.glob("*.csv") if p.name not in listed)


def load_flight(folders: list, label: str, settle: float = 0.0, allow_truncated: bool = False,
                warn=None) -> Flight:
    """Read one flight from one folder, or from several (one per station) joined."""
    from mavform.analysis.metrics import analyse
    from mavform.core.flightlog import read_log

    manifest: dict = {}
    logs: list = []
    owner: dict = {}
    for folder in folders:
        m, lg = read_log(folder, allow_truncated=allow_truncated, warn=warn)
        for v in lg:
            if v.name in owner:
                raise ValueError(f"{Path(folder) / 'manifest.json'}: vehicle {v.name!r} is also "
                                 f"in {owner[v.name]}: --join takes one folder per station")
            owner[v.name] = str(Path(folder) / "manifest.json")
        if not manifest:
            manifest = dict(m)
            manifest["vehicles"] = list(m["vehicles"])
        else:
            manifest["vehicles"] += m["vehicles"]
            for k, val in m.items():
                manifest.setdefault(k, val)
        logs += lg
        if warn:
            extra = _unlisted(Path(folder), m)
            if extra:
                warn(f"{folder}: {', '.join(extra)} not listed in manifest.json, ignored")
    if len(folders) > 1:
        manifest["parts"] = [str(f) for f in folders]
    names = {v.name for v in logs}
    if warn:
        for v in logs:
            lead = v.meta.get("leader")
            if v.meta.get("role") == "follower" and lead not in names:
                warn(f"{v.name}: its leader {lead!r} is not in this log; its error is against "
                     f"its own desired point" + (" (--join the leader's folder?)"
                                                 if len(folders) == 1 else ""))
    res = analyse(manifest, logs, settle_s=settle)
    return Flight(label=label, folders=[str(f) for f in folders], manifest=manifest, logs=logs,
                  res=res)


def _label(folder: str) -> str:
    p = Path(folder).resolve()
    return p.name or str(p)


def _labels(folders: list) -> list[str]:
    labels = [_label(f) for f in folders]
    for i, lab in enumerate(labels):
        if labels.count(lab) > 1:
            labels[i] = f"{i + 1}:{lab}"
    return labels


# -- numbers ---------------------------------------------------------------------------------


def _clean(obj):
    """JSON-safe: NaN and inf become null."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {str(k): _clean(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_clean(v) for v in obj]
    if hasattr(obj, "item"):          # numpy scalars
        return _clean(obj.item())
    return obj


def flight_numbers(f: Flight, vehicles=None) -> dict:
    """The numbers ``mavform analyze`` prints for one flight (NaN where unknown)."""
    from mavform.analysis.metrics import vehicle_metrics

    per = vehicle_metrics(f.res)
    if vehicles:
        per = {k: v for k, v in per.items() if k in vehicles}
    pairs = {k: v for k, v in f.res.pairs.items()
             if not vehicles or set(v["vehicles"]) & set(vehicles)}
    m = f.manifest
    return {"log": f.folders[0] if len(f.folders) == 1 else f.folders, "label": f.label,
            "source": m.get("source"), "plan": m.get("plan"), "fleet": m.get("fleet"),
            "summary": dict(f.res.summary), "vehicles": per, "pairs": pairs}


def compare_numbers(a: dict, b: dict) -> dict:
    """Differences B - A of two :func:`flight_numbers` results."""
    from mavform.analysis.metrics import diff_numbers

    va, vb = a["vehicles"], b["vehicles"]
    return {"a": a["label"], "b": b["label"],
            "summary": diff_numbers(a["summary"], b["summary"]),
            "vehicles": {n: diff_numbers(va[n], vb[n]) for n in va if n in vb},
            "only_in_a": [n for n in va if n not in vb],
            "only_in_b": [n for n in vb if n not in va]}


SUMMARY_ROWS = (
    ("follower_rms_m", "follower RMS error vs leader + offset", "m"),
    ("follower_std_m", "follower error std (the paper's figure)", "m"),
    ("follower_p95_m", "follower p95 error", "m"),
    ("z_mean_error_m", "follower |mean z error|", "m"),
    ("z_mean_after_10s_m", "follower |mean z error| after 10 s", "m"),
    ("lag_s", "follower lag behind the leader", "s"),
    ("leader_rms_m", "leader RMS error vs its plan", "m"),
    ("leader_speed_ratio_min", "leader's least speed / reference speed (moving)", "ratio"),
    ("min_separation_m", "minimum separation", "m"),
)


def _fmt(v, unit: str, signed: bool = False) -> str:
    if v is None or isinstance(v, str):
        return "-" if v is None else v
    if isinstance(v, float) and not math.isfinite(v):
        return "-"
    sign = "+" if signed else ""
    if unit == "":
        return f"{v:{sign}.0f}"
    digits = {"m": 4, "s": 3, "Hz": 1, "ms": 1}.get(unit, 3)
    return f"{v:{sign}.{digits}f}"


def _print_flight(out, num: dict) -> None:
    from rich.markup import escape
    from rich.table import Table

    from mavform.analysis.metrics import VEHICLE_METRICS

    names = list(num["vehicles"])
    bits = [num.get("source") and f"{num['source']} flight",
            num.get("plan") and f"plan {num['plan']}",
            f"{len(names)} vehicle{'s' if len(names) != 1 else ''}"]
    title = f"{num['label']}: " + ", ".join(b for b in bits if b)
    width = max(len(label) for _, label, _ in VEHICLE_METRICS)
    per = max(1, (out.width - width - 13) // 12)        # vehicle columns that fit
    for k in range(0, max(len(names), 1), per):
        chunk = names[k:k + per]
        part = f" ({k + 1}-{k + len(chunk)} of {len(names)})" if len(names) > per else ""
        t = Table(title=escape(title + part))
        t.add_column("metric", no_wrap=True)
        t.add_column("unit", no_wrap=True)
        for n in chunk:
            t.add_column(escape(n), justify="right")
        t.add_row("role", "", *[num["vehicles"][n]["role"] for n in chunk])
        t.add_row("error against", "", *[
            escape(f"{num['vehicles'][n]['leader']}+offset") if num["vehicles"][n]["leader"]
            else "own plan" for n in chunk])
        for key, label, unit in VEHICLE_METRICS:
            t.add_row(label, unit, *[_fmt(num["vehicles"][n][key], unit) for n in chunk])
        out.print(t)
    s = Table(title=escape(f"{num['label']}: formation summary"))
    s.add_column("figure")
    s.add_column("unit")
    s.add_column("value", justify="right")
    for key, label, unit in SUMMARY_ROWS:
        s.add_row(label, unit, _fmt(num["summary"].get(key), unit))
    out.print(s)


def _print_compare(out, a: dict, b: dict, diff: dict) -> None:
    from rich.markup import escape
    from rich.table import Table

    from mavform.analysis.metrics import VEHICLE_METRICS

    def table(title, rows, va, vb, dv):
        t = Table(title=escape(title))
        t.add_column("metric")
        t.add_column("unit")
        t.add_column(escape(f"A: {a['label']}"), justify="right")
        t.add_column(escape(f"B: {b['label']}"), justify="right")
        t.add_column("B - A", justify="right")
        for key, label, unit in rows:
            t.add_row(label, unit, _fmt(va.get(key), unit), _fmt(vb.get(key), unit),
                      _fmt(dv.get(key), unit, signed=True))
        out.print(t)

    for n, dv in diff["vehicles"].items():
        va, vb = a["vehicles"][n], b["vehicles"][n]
        ref = f"{va['leader']} + offset" if va["leader"] else "its desired point"
        table(f"{n} ({va['role']}, error against {ref})", VEHICLE_METRICS, va, vb, dv)
    table("formation summary", SUMMARY_ROWS, a["summary"], b["summary"], diff["summary"])
    for side, names in (("A", diff["only_in_a"]), ("B", diff["only_in_b"])):
        if names:
            out.print(f"only in {side}: {', '.join(names)}", markup=False)


# -- commands --------------------------------------------------------------------------------


def _export(flight: Flight, path: str, err) -> dict:
    from mavform.analysis.export import export_mcap

    try:
        counts = export_mcap(flight.manifest, flight.logs, path, res=flight.res,
                             folder=",".join(flight.folders))
    except OSError as exc:
        raise CliError(f"{exc.filename or path}: {exc.strerror}") from None
    _status(err, f"wrote {path}: {sum(counts.values())} messages on {len(counts)} topics")
    return counts


def run_analyze(args) -> int:
    from rich.console import Console

    err = Console(stderr=True)
    warn = _warn_fn(err)
    if args.compare and args.logs:
        raise CliError("give either LOG folders or --compare A B, not both", 2)
    if not args.compare and not args.logs:
        raise CliError("give at least one LOG folder (or --compare A B)", 2)
    if args.join and args.compare:
        raise CliError("--join and --compare do not mix: join each flight's folders first", 2)
    if not 10 <= args.dpi <= 600:
        raise CliError(f"--dpi must be in 10..600, got {args.dpi}", 2)
    if not (math.isfinite(args.settle) and args.settle >= 0):
        raise CliError(f"--settle must be >= 0 s, got {args.settle}", 2)
    kw = {"settle": args.settle, "allow_truncated": args.allow_truncated, "warn": warn}
    if args.compare:
        la, lb = _labels(list(args.compare))
        flights = [load_flight([args.compare[0]], la, **kw),
                   load_flight([args.compare[1]], lb, **kw)]
    elif args.join:
        flights = [load_flight(list(args.logs), "+".join(_labels(list(args.logs))), **kw)]
    else:
        flights = [load_flight([f], lab, **kw) for f, lab in zip(args.logs, _labels(args.logs))]
    for f in flights:
        _status(err, f"read {', '.join(f.folders)}: {len(f.logs)} vehicles, "
                     f"{sum(len(v) for v in f.logs)} rows")
    if args.vehicle:
        known = {v.name for f in flights for v in f.logs}
        unknown = [n for n in args.vehicle if n not in known]
        if unknown:
            raise CliError(f"--vehicle {unknown[0]}: no such vehicle in the log "
                           f"(vehicles: {', '.join(sorted(known))})", 2)
    if args.mcap and len(flights) != 1:
        raise CliError("--mcap exports one flight: give one LOG (or --join its parts)", 2)
    if args.mcap:
        from mavform.analysis.export import _need_mcap

        _need_mcap()  # fail before the slow part
    nums = [flight_numbers(f, args.vehicle) for f in flights]
    result: dict = {"flights": nums}
    if args.compare:
        result["compare"] = compare_numbers(nums[0], nums[1])
    figures: list = []
    if not args.no_plots:
        from mavform.analysis.plots import write_flight_figures

        labelled = [(f.label if len(flights) == 1 else
                     (f"{'AB'[i]}: {f.label}" if args.compare else f.label), f.res)
                    for i, f in enumerate(flights)]
        try:
            figures = [str(p) for p in write_flight_figures(labelled, args.out, dpi=args.dpi,
                                                            vehicles=args.vehicle)]
        except OSError as exc:
            raise CliError(f"{exc.filename or args.out}: {exc.strerror}") from None
        _status(err, f"wrote {len(figures)} figures into {args.out}/")
    result["figures"] = figures
    if args.mcap:
        result["mcap"] = {"file": args.mcap, "topics": _export(flights[0], args.mcap, err)}
    if args.json:
        print(json.dumps(_clean(result)))
        return 0
    out = Console(file=sys.stdout)
    if args.compare:
        _print_compare(out, nums[0], nums[1], result["compare"])
    else:
        for n in nums:
            _print_flight(out, n)
    return 0


def run_export(args) -> int:
    from rich.console import Console

    err = Console(stderr=True)
    if len(args.logs) > 1 and not args.join:
        raise CliError("export writes one flight: give one LOG (or --join the parts of one "
                       "flight)", 2)
    from mavform.analysis.export import _need_mcap

    _need_mcap()
    flight = load_flight(list(args.logs), "+".join(_labels(list(args.logs))),
                         allow_truncated=args.allow_truncated, warn=_warn_fn(err))
    path = args.out or str(Path(args.logs[0]) / "flight.mcap")
    counts = _export(flight, path, err)
    if args.json:
        print(json.dumps({"mcap": path, "topics": counts}))
    return 0
