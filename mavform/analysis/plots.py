"""The paper's figures (and a few more) as PNG files, from :mod:`mavform.analysis.metrics` results.

Every figure takes one or several flights (``[(label, FormationResult), ...]``) and
overlays them, so the same code draws one demo run, a comparison of two runs
(``mavform analyze --compare A B``) or a series of flights. Per vehicle (matched by
name across flights):

``<vehicle>-squared-error-histogram.png``
    histogram of the squared 3-D error (the paper's Fig. 2 and 4),
``<vehicle>-error-vs-time.png``
    error per axis vs time (Fig. 3 and 5),
``<vehicle>-position-vs-desired.png``
    position and reference per axis vs time (Fig. 6);
``<vehicle>-path-vs-reference.png``, ``<vehicle>-speed.png``
    for a vehicle whose reference travels (spans more than 0.3 m horizontally: a
    curve, a box; not a hover): the path and its reference in the top view, and the
    speed along the path with the reference's (:func:`mavform.analysis.metrics.speeds`)
    vs time;

and for the whole fleet ``tracks.png`` (top view and 3-D view of every track) and
``separation.png`` (distance between each pair over time; for more than 15 pairs,
each vehicle's distance to its nearest neighbour). A follower's error is against its
leader + offset, a leader's against its own desired point. Time axes are seconds
since the flight's mission start; positions NED m (plots show height = -z).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from mavform.analysis.metrics import (
    FormationResult,
    Series,
    _on_grid,
    mission_start,
    reference_error,
    speeds,
)

AXES = ("x", "y", "z")
AXIS_NAMES = ("x north", "y east", "z down")

#: Figure sizes (inches); the PNGs are these times ``dpi`` pixels.
FIGSIZE = {
    "squared-error-histogram": (7, 4),
    "error-vs-time": (8, 6),
    "position-vs-desired": (8, 6),
    "tracks": (11, 5),
    "separation": (8, 4),
    "path-vs-reference": (6, 6),
    "speed": (8, 4),
}
#: A reference spanning more than this (m) horizontally gets the path and speed figures.
TRAVELS = 0.3
DPI = 110
LINESTYLES = ("-", "--", ":", "-.")
MAX_PAIR_LINES = 15
MAX_LEGEND = 12
GROUND = ("connect", "preflight")


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _follower_error(res: FormationResult, name: str):
    """(t, err, pos, want) of a follower over its mission samples (kept for callers)."""
    t, err, pos, ref, _ = reference_error(res, name)
    fl = res.series[name].flying
    return t[fl], err[fl], pos[fl], ref[fl]


def _vehicle_order(flights) -> list[str]:
    names: list[str] = []
    for _, res in flights:
        names += [n for n in res.series if n not in names]
    return names


def write_figures(res: FormationResult, out, title: str = "", dpi: int = DPI) -> list[Path]:
    """Write every figure of one flight into ``out``; returns the paths written."""
    return write_flight_figures([(title, res)], out, dpi=dpi)


def write_flight_figures(flights: Sequence[tuple[str, FormationResult]], out, dpi: int = DPI,
                         vehicles: Sequence[str] | None = None,
                         min_separation: float | None = None) -> list[Path]:
    """Write the figures of one or several flights, overlaid, into ``out``.

    Parameters
    ----------
    flights : sequence of (label, FormationResult)
        The flights; the label names each in legends (may be empty for one flight).
    out : path-like
        Folder for the PNG files (created).
    dpi : int
        Pixels per inch; a figure is ``FIGSIZE[kind] * dpi`` pixels.
    vehicles : sequence of str, optional
        Draw the per-vehicle figures for these vehicles only (default: all).
    min_separation : float, optional
        Minimum separation (m) drawn on ``separation.png``; default the manifest's
        ``min_separation_m`` or 0.6 m.

    Returns
    -------
    list of Path
        The files written.
    """
    plt = _plt()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    sink = _Sink(plt, out, dpi, multi=len(flights) > 1)
    t0 = [mission_start(res) for _, res in flights]
    names = _vehicle_order(flights)
    if vehicles is not None:
        names = [n for n in names if n in set(vehicles)]
    for name in names:
        v = _vehicle_runs(flights, name, t0)
        if v is None:
            continue
        _error_vs_time(sink, v)
        _squared_error_histogram(sink, v)
        _position_vs_desired(sink, v)
        _path_and_speed(sink, v)
    _tracks(sink, flights)
    if any(len(res.series) > 1 for _, res in flights):
        _separation(sink, flights, t0, min_separation)
    return sink.written


@dataclass
class _Sink:
    """Where the figures go: matplotlib, the folder, the resolution, the files written."""

    plt: object
    out: Path
    dpi: int
    multi: bool                 # several flights overlaid: a colour and a legend entry each
    written: list[Path] = field(default_factory=list)

    def save(self, fig, name: str) -> None:
        p = self.out / name
        fig.savefig(p, dpi=self.dpi)
        self.plt.close(fig)
        self.written.append(p)

    @staticmethod
    def legend(ax, n: int) -> None:
        if 0 < n <= MAX_LEGEND:
            ax.legend(loc="best", fontsize=7)


@dataclass
class _VehicleRuns:
    """One vehicle's mission samples in every flight that has them, for its figures.

    ``runs`` holds ``(k, label, t, err, pos, ref, kind)`` per flight ``k``: time since
    the mission start, error, position and reference (n x 3), and the reference's kind."""

    name: str
    runs: list
    head: str                   # the title's subject
    against: str                # what the error is against, in words
    multi: bool

    def label(self, r) -> str:
        return (r[1] or f"flight {r[0] + 1}") if self.multi else self.name


def _vehicle_runs(flights, name: str, t0: list[float]) -> _VehicleRuns | None:
    """``name``'s runs (None if no flight has a finite error for it)."""
    runs = []
    for k, (label, res) in enumerate(flights):
        if name not in res.series:
            continue
        t, err, pos, ref, kind = reference_error(res, name)
        fl = res.series[name].flying
        if not np.isfinite(err[fl]).all(axis=1).any():
            continue
        runs.append((k, label, t[fl] - t0[k], err[fl], pos[fl], ref[fl], kind))
    if not runs:
        return None
    multi = len(flights) > 1
    kinds = {r[6] for r in runs}
    against = "leader + offset" if kinds == {"formation"} else \
        "desired point" if kinds == {"tracking"} else "reference"
    head = (f"{flights[0][0]} " if not multi and flights[0][0] else "") + name
    return _VehicleRuns(name, runs, head, against, multi)


def _error_vs_time(sink: _Sink, v: _VehicleRuns) -> None:
    """Fig. 3 / 5: error vs time per axis."""
    fig, axs = sink.plt.subplots(3, 1, figsize=FIGSIZE["error-vs-time"], sharex=True,
                                 layout="constrained")
    for i, ax in enumerate(axs):
        for r in v.runs:
            ax.plot(r[2], r[3][:, i] * 100, lw=0.8, color=f"C{r[0] % 10}", label=v.label(r))
        ax.axhline(0, color="k", lw=0.5)
        ax.set_ylabel(f"{AXIS_NAMES[i]}\nerror (cm)")
        ax.grid(alpha=0.3)
    if v.multi:
        sink.legend(axs[0], len(v.runs))
    axs[0].set_title(f"{v.head}: position error vs {v.against}")
    axs[-1].set_xlabel("time since mission start (s)")
    sink.save(fig, f"{v.name}-error-vs-time.png")


def _squared_error_histogram(sink: _Sink, v: _VehicleRuns) -> None:
    """Fig. 2 / 4: histogram of the squared error, the axis clipped at its p99."""
    fig, ax = sink.plt.subplots(figsize=FIGSIZE["squared-error-histogram"], layout="constrained")
    sqs = []
    for r in v.runs:
        sq = np.sum(r[3] ** 2, axis=1) * 1e4
        sqs.append(sq[np.isfinite(sq)])
    allsq = np.concatenate(sqs)
    top = float(np.percentile(allsq, 99)) if len(allsq) else 0.0
    beyond = int((allsq > top).sum()) if top > 0 else 0
    bins = np.linspace(0.0, top, 51) if top > 0 else 50
    if beyond:
        ax.text(0.98, 0.95, f"axis clipped at p99: {beyond} samples up to "
                f"{allsq.max():.3g} cm$^2$ not shown", transform=ax.transAxes,
                ha="right", va="top", fontsize=7)
    for r, sq in zip(v.runs, sqs):
        if v.multi:
            ax.hist(sq, bins=bins, histtype="step", lw=1.4, color=f"C{r[0] % 10}",
                    label=v.label(r))
        else:
            ax.hist(sq, bins=bins, color="tab:blue", alpha=0.8)
    if v.multi:
        sink.legend(ax, len(v.runs))
    ax.set_xlabel("squared error (cm$^2$)")
    ax.set_ylabel("frequency (samples)")
    ax.set_title(f"{v.head}: squared error vs {v.against}")
    ax.grid(alpha=0.3)
    sink.save(fig, f"{v.name}-squared-error-histogram.png")


def _position_vs_desired(sink: _Sink, v: _VehicleRuns) -> None:
    """Fig. 6: position vs desired per axis."""
    fig, axs = sink.plt.subplots(3, 1, figsize=FIGSIZE["position-vs-desired"], sharex=True,
                                 layout="constrained")
    for i, ax in enumerate(axs):
        for r in v.runs:
            c = f"C{r[0] % 10}"
            pre = f"{v.label(r)}: " if v.multi else ""
            ax.plot(r[2], r[5][:, i], "--", color="k" if not v.multi else c, lw=1.0,
                    alpha=0.8, label=f"{pre}{v.against}")
            ax.plot(r[2], r[4][:, i], lw=1.0, color=c, label=f"{pre}{v.name}")
        ax.set_ylabel(f"{AXIS_NAMES[i]} (m)")
        ax.grid(alpha=0.3)
    sink.legend(axs[0], 2 * len(v.runs))
    axs[0].set_title(f"{v.head}: position vs {v.against}")
    axs[-1].set_xlabel("time since mission start (s)")
    sink.save(fig, f"{v.name}-position-vs-desired.png")


def _path_and_speed(sink: _Sink, v: _VehicleRuns) -> None:
    """The top view of the path vs its reference, and the speed along the path vs the
    reference's, for a vehicle whose reference travels (:data:`TRAVELS`)."""
    sp = []
    for r in v.runs:
        ok = np.isfinite(r[4]).all(axis=1) & np.isfinite(r[5]).all(axis=1)
        sp.append((r, ok, *speeds(r[2], r[4], r[5], ok)))
    if not any(ok.any() and np.ptp(r[5][ok, :2], axis=0).max() > TRAVELS
               for r, ok, _, _ in sp):
        return
    fig, ax = sink.plt.subplots(figsize=FIGSIZE["path-vs-reference"], layout="constrained")
    for r, ok, _, _ in sp:
        c = f"C{r[0] % 10}"
        pre = f"{v.label(r)}: " if v.multi else ""
        ax.plot(r[5][ok, 1], r[5][ok, 0], "--", color="k" if not v.multi else c, lw=1.0,
                label=f"{pre}{v.against}")
        ax.plot(r[4][ok, 1], r[4][ok, 0], color=c, lw=1.0, label=f"{pre}{v.name}")
    ax.set_xlabel("y east (m)")
    ax.set_ylabel("x north (m)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(alpha=0.3)
    sink.legend(ax, 2 * len(sp))
    ax.set_title(f"{v.head}: path vs {v.against} (top view)")
    sink.save(fig, f"{v.name}-path-vs-reference.png")
    fig, ax = sink.plt.subplots(figsize=FIGSIZE["speed"], layout="constrained")
    for r, _, ref, spd in sp:
        c = f"C{r[0] % 10}"
        pre = f"{v.label(r)}: " if v.multi else ""
        ax.plot(r[2], ref, "--", color="k" if not v.multi else c, lw=1.0,
                label=f"{pre}{v.against}")
        ax.plot(r[2], spd, color=c, lw=1.0, label=f"{pre}{v.name}")
    ax.set_xlabel("time since mission start (s)")
    ax.set_ylabel("speed along the path (m/s)")
    ax.grid(alpha=0.3)
    sink.legend(ax, 2 * len(sp))
    ax.set_title(f"{v.head}: speed vs {v.against}'s")
    sink.save(fig, f"{v.name}-speed.png")


def _tracks(sink: _Sink, flights) -> None:
    """Tracks of every vehicle in every flight: top view and 3-D (equal scale)."""
    all_names = _vehicle_order(flights)
    fig = sink.plt.figure(figsize=FIGSIZE["tracks"], layout="constrained")
    ax1 = fig.add_subplot(1, 2, 1)
    ax2 = fig.add_subplot(1, 2, 2, projection="3d")
    n_lines = 0
    pts = []
    for k, (label, res) in enumerate(flights):
        for name, s in res.series.items():
            m = np.array([p not in GROUND for p in s.phase], dtype=bool) \
                if len(s.phase) == len(s.t) else np.ones(len(s.t), bool)
            p = s.pos[m]
            p = p[np.isfinite(p).all(axis=1)]
            if not len(p):
                continue
            c = f"C{all_names.index(name) % 10}"
            ls = LINESTYLES[k % len(LINESTYLES)]
            lab = f"{label or f'flight {k + 1}'}: {name}" if sink.multi else name
            ax1.plot(p[:, 1], p[:, 0], ls, color=c, lw=1.0, label=lab)
            ax1.plot(p[0, 1], p[0, 0], "o", color=c, ms=3)
            ax2.plot(p[:, 1], p[:, 0], -p[:, 2], ls, color=c, lw=1.0)
            pts.append(p)
            n_lines += 1
    if pts:  # equal scale on the three axes, at least 0.5 m across
        allp = np.concatenate(pts)
        lo, hi = allp.min(axis=0), allp.max(axis=0)
        mid, half = (lo + hi) / 2, max(float((hi - lo).max()) / 2, 0.25) * 1.1
        ax2.set_xlim(mid[1] - half, mid[1] + half)
        ax2.set_ylim(mid[0] - half, mid[0] + half)
        ax2.set_zlim(-mid[2] - half, -mid[2] + half)
    ax1.set_xlabel("y east (m)")
    ax1.set_ylabel("x north (m)")
    ax1.set_aspect("equal", adjustable="datalim")
    ax1.grid(alpha=0.3)
    sink.legend(ax1, n_lines)
    ax1.set_title("top view (o = start)")
    ax2.set_xlabel("y east (m)")
    ax2.set_ylabel("x north (m)")
    ax2.set_zlabel("height (m)")
    ax2.set_title("3-D tracks")
    sink.save(fig, "tracks.png")


def _separation(sink: _Sink, flights, t0: list[float], min_separation: float | None) -> None:
    """Separation of every pair over time (for many pairs: each to its nearest)."""
    all_names = _vehicle_order(flights)
    fig, ax = sink.plt.subplots(figsize=FIGSIZE["separation"], layout="constrained")
    n_lines = 0
    limit = min_separation
    for k, (label, res) in enumerate(flights):
        names_k = list(res.series)
        ls = LINESTYLES[k % len(LINESTYLES)]
        pre = f"{label or f'flight {k + 1}'}: " if sink.multi else ""
        if limit is None and isinstance(res.manifest.get("min_separation_m"), (int, float)):
            limit = float(res.manifest["min_separation_m"])
        pairs = [(a, b) for i, a in enumerate(names_k) for b in names_k[i + 1:]]
        if len(pairs) <= MAX_PAIR_LINES:
            for j, (a, b) in enumerate(pairs):
                sa: Series = res.series[a]
                d = np.linalg.norm(sa.pos - _on_grid(res.series[b], sa.t), axis=1)
                ax.plot(sa.t - t0[k], d, ls, lw=0.8, color=f"C{j % 10}", label=f"{pre}{a}-{b}")
                n_lines += 1
        else:
            for a in names_k:
                sa = res.series[a]
                near = np.full(len(sa.t), np.inf)
                for b in names_k:
                    if b != a:
                        d = np.linalg.norm(sa.pos - _on_grid(res.series[b], sa.t), axis=1)
                        near = np.fmin(near, d)
                near[~np.isfinite(near)] = np.nan
                ax.plot(sa.t - t0[k], near, ls, lw=0.6, color=f"C{all_names.index(a) % 10}",
                        label=f"{pre}{a} to nearest")
                n_lines += 1
    limit = 0.6 if limit is None else limit
    ax.axhline(limit, color="r", ls="--", lw=1.0, label=f"minimum {limit:g} m")
    ax.set_xlabel("time since mission start (s)")
    ax.set_ylabel("separation (m)")
    ax.grid(alpha=0.3)
    sink.legend(ax, n_lines + 1)
    ax.set_title("separation between vehicles")
    sink.save(fig, "separation.png")


def error_budget_figure(rows: Sequence[dict], path, title: str = "error budget",
                        dpi: int = DPI) -> Path:
    """Bars of the follower's RMS error with each effect alone (``rows`` from
    :func:`mavform.sim.demo.run_budget`: median and, over seeds, the 5-95 % band)."""
    plt = _plt()
    names = [r["effect"] for r in rows]
    med = np.array([r["follower_rms_m"]["median"] for r in rows]) * 100.0
    lo = med - np.array([r["follower_rms_m"]["p5"] for r in rows]) * 100.0
    hi = np.array([r["follower_rms_m"]["p95"] for r in rows]) * 100.0 - med
    fig, ax = plt.subplots(figsize=(7.5, 0.45 * len(rows) + 1.5))
    colors = ["0.6" if n in ("none", "all") else "tab:blue" for n in names]
    y = np.arange(len(rows))[::-1]
    ax.barh(y, med, xerr=np.vstack([lo, hi]), color=colors, capsize=3)
    for yy, m, h in zip(y, med, hi):
        ax.text(m + h, yy, f"  {m:.2f}", va="center", fontsize=8)
    ax.set_xlim(0, float(np.max(med + hi)) * 1.15)
    ax.set_yticks(y, names)
    ax.set_xlabel("follower RMS error vs leader + offset (cm)")
    ax.set_title(title)
    ax.grid(axis="x", alpha=0.3)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
    return path


def fmt_m(v: float) -> str:
    return "-" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:.4f}"
