"""The paper's figures (and a few more) as PNG files, from :mod:`mavform.analysis` series."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from .analysis import FormationResult, Series, _offset_world, _on_grid

AXES = ("x", "y", "z")


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _follower_error(res: FormationResult, name: str):
    s = res.series[name]
    meta = s.meta
    lead = res.series[meta["leader"]]
    lp = _on_grid(lead, s.t)
    lyaw = np.interp(s.t, lead.t, np.nan_to_num(lead.yaw))
    want = lp + _offset_world(meta.get("offset", (-1, 0, 0)), meta.get("offset_frame", "world"), lyaw)
    fl = s.flying
    return s.t[fl], (s.pos - want)[fl], s.pos[fl], want[fl]


def write_figures(res: FormationResult, out, title: str = "", dpi: int = 110) -> list[Path]:
    """Write every figure into ``out``; returns the paths written."""
    plt = _plt()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    written: list[Path] = []
    followers = [n for n, e in res.per_vehicle.items() if "formation" in e and e["formation"].get("n")]

    def save(fig, name):
        p = out / name
        fig.tight_layout()
        fig.savefig(p, dpi=dpi)
        plt.close(fig)
        written.append(p)

    for name in followers:
        t, err, pos, want = _follower_error(res, name)
        # Fig. 3 / 5: error vs time per axis.
        fig, axs = plt.subplots(3, 1, figsize=(8, 6), sharex=True)
        for i, ax in enumerate(axs):
            ax.plot(t, err[:, i] * 100, lw=0.8)
            ax.axhline(0, color="k", lw=0.5)
            ax.set_ylabel(f"{AXES[i]} error (cm)")
            ax.grid(alpha=0.3)
        axs[0].set_title(f"{title} {name}: position error vs leader + offset")
        axs[-1].set_xlabel("time (s)")
        save(fig, f"{name}-error-vs-time.png")
        # Fig. 2 / 4: histogram of the squared error.
        fig, ax = plt.subplots(figsize=(7, 4))
        sq = np.sum(err**2, axis=1)
        sq = sq[np.isfinite(sq)]
        ax.hist(sq * 1e4, bins=50, color="tab:blue", alpha=0.8)
        ax.set_xlabel("squared error (cm$^2$)")
        ax.set_ylabel("frequency (samples)")
        ax.set_title(f"{title} {name}: squared tracking error")
        ax.grid(alpha=0.3)
        save(fig, f"{name}-squared-error-histogram.png")
        # Fig. 6: follower position vs desired position per axis.
        fig, axs = plt.subplots(3, 1, figsize=(8, 6), sharex=True)
        for i, ax in enumerate(axs):
            ax.plot(t, want[:, i], "k--", lw=1.0, label="desired (leader + offset)")
            ax.plot(t, pos[:, i], lw=1.0, label="follower")
            ax.set_ylabel(f"{AXES[i]} (m)")
            ax.grid(alpha=0.3)
        axs[0].legend(loc="best", fontsize=8)
        axs[0].set_title(f"{title} {name}: position vs desired")
        axs[-1].set_xlabel("time (s)")
        save(fig, f"{name}-position-vs-desired.png")

    # Tracks: top view and 3-D.
    fig = plt.figure(figsize=(11, 5))
    ax1 = fig.add_subplot(1, 2, 1)
    ax2 = fig.add_subplot(1, 2, 2, projection="3d")
    for name, s in res.series.items():
        m = np.array([p not in ("connect", "preflight") for p in s.phase]) if s.phase else \
            np.ones(len(s.t), bool)
        p = s.pos[m]
        ax1.plot(p[:, 1], p[:, 0], lw=1.0, label=name)
        ax2.plot(p[:, 1], p[:, 0], -p[:, 2], lw=1.0, label=name)
    ax1.set_xlabel("y east (m)")
    ax1.set_ylabel("x north (m)")
    ax1.set_aspect("equal", adjustable="datalim")
    ax1.grid(alpha=0.3)
    ax1.legend(fontsize=8)
    ax1.set_title("top view")
    ax2.set_xlabel("y east (m)")
    ax2.set_ylabel("x north (m)")
    ax2.set_zlabel("height (m)")
    ax2.set_title("3-D tracks")
    save(fig, "tracks.png")

    # Separation of every pair over time.
    names = list(res.series)
    if len(names) > 1:
        fig, ax = plt.subplots(figsize=(8, 4))
        for i in range(len(names)):
            for j in range(i + 1, len(names)):
                a: Series = res.series[names[i]]
                bp = _on_grid(res.series[names[j]], a.t)
                d = np.linalg.norm(a.pos - bp, axis=1)
                ax.plot(a.t, d, lw=0.8, label=f"{names[i]}-{names[j]}")
        ax.axhline(0.6, color="r", ls="--", lw=1.0, label="minimum 0.6 m")
        ax.set_xlabel("time (s)")
        ax.set_ylabel("separation (m)")
        ax.grid(alpha=0.3)
        if len(names) <= 6:
            ax.legend(fontsize=8)
        ax.set_title("separation between vehicles")
        save(fig, "separation.png")
    return written


def fmt_m(v: float) -> str:
    return "-" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:.4f}"
