"""Formation metrics and the paper's figures, from flight logs (sim or real).

The numbers follow ``PAPER.md`` "Our definitions": a follower's tracking error is
its position minus (its leader's position + offset), per sample; we report the RMS
of the 3-D norm, per-axis mean and standard deviation, p95 and max. Positions are
the true ones when the log has them (simulator) and MOCAP otherwise (real flight),
so one function scores both.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .flightlog import VehicleLog, read_log

FLYING = ("mission",)


@dataclass
class Series:
    """One vehicle's samples on the ground station's 50 Hz grid."""

    name: str
    role: str
    t: np.ndarray
    pos: np.ndarray          # (K, 3) true if known, else MOCAP
    mocap: np.ndarray        # (K, 3)
    desired: np.ndarray      # (K, 3) planner output before safety filters
    setpoint: np.ndarray     # (K, 3)
    yaw: np.ndarray          # (K,)
    phase: list
    latency: np.ndarray      # (K,) s
    meta: dict = field(default_factory=dict)

    @property
    def flying(self) -> np.ndarray:
        return np.array([p in FLYING for p in self.phase], dtype=bool)


def series_from_log(vl: VehicleLog) -> Series:
    d = vl.data

    def cols(prefix):
        return np.stack([d.get(f"{prefix}_{a}", np.full(len(vl), np.nan)) for a in "xyz"], axis=1)

    mocap = cols("own")
    true = cols("true")
    pos = true if np.isfinite(true).all(axis=1).mean() > 0.5 else mocap
    return Series(name=vl.name, role=vl.meta.get("role", "leader"), t=d["t"], pos=pos,
                  mocap=mocap, desired=cols("des"), setpoint=cols("sp"),
                  yaw=d.get("own_yaw", np.full(len(vl), np.nan)), phase=vl.text.get("phase", []),
                  latency=d.get("mocap_lat", np.full(len(vl), np.nan)), meta=vl.meta)


def _on_grid(src: Series, t: np.ndarray) -> np.ndarray:
    """``src`` positions at times ``t`` (nearest sample within 15 ms, else NaN)."""
    out = np.full((len(t), 3), np.nan)
    if len(src.t) == 0:
        return out
    idx = np.clip(np.searchsorted(src.t, t), 0, len(src.t) - 1)
    idx_prev = np.clip(idx - 1, 0, len(src.t) - 1)
    use_prev = np.abs(src.t[idx_prev] - t) < np.abs(src.t[idx] - t)
    idx = np.where(use_prev, idx_prev, idx)
    ok = np.abs(src.t[idx] - t) <= 0.015
    out[ok] = src.pos[idx[ok]]
    return out


def _offset_world(offset, frame: str, yaw: np.ndarray) -> np.ndarray:
    off = np.asarray(offset, dtype=float)
    if frame != "heading":
        return np.broadcast_to(off, (len(yaw), 3)).copy()
    c, s = np.cos(yaw), np.sin(yaw)
    return np.stack([c * off[0] - s * off[1], s * off[0] + c * off[1],
                     np.full_like(yaw, off[2])], axis=1)


def error_stats(err: np.ndarray) -> dict:
    """Statistics of an (K, 3) error series (m)."""
    err = err[np.isfinite(err).all(axis=1)]
    if len(err) == 0:
        return {"n": 0}
    norm = np.linalg.norm(err, axis=1)
    return {
        "n": int(len(err)),
        "rms_m": float(np.sqrt(np.mean(norm**2))),
        "std_m": float(np.std(norm)),
        "mean_xyz_m": [float(v) for v in err.mean(axis=0)],
        "std_xyz_m": [float(v) for v in err.std(axis=0)],
        "rms_xyz_m": [float(v) for v in np.sqrt((err**2).mean(axis=0))],
        "p95_m": float(np.percentile(norm, 95)),
        "max_m": float(norm.max()),
    }


def lag_s(t: np.ndarray, follower: np.ndarray, leader: np.ndarray, max_lag: float = 2.0) -> float:
    """Delay of the follower behind the leader (s): the shift that best aligns their
    velocities (normalised cross-correlation over the three axes)."""
    ok = np.isfinite(follower).all(axis=1) & np.isfinite(leader).all(axis=1)
    if ok.sum() < 50:
        return math.nan
    dt = float(np.median(np.diff(t[ok])))
    vf = np.gradient(follower[ok], axis=0)
    vl = np.gradient(leader[ok], axis=0)
    n = len(vf)
    best, best_k = -np.inf, 0
    for k in range(0, min(int(max_lag / dt), n - 10) + 1):
        a, b = vf[k:], vl[: n - k]
        c = float((a * b).sum() / (np.linalg.norm(a) * np.linalg.norm(b) + 1e-12))
        if c > best:
            best, best_k = c, k
    return best_k * dt


@dataclass
class FormationResult:
    series: dict
    per_vehicle: dict
    pairs: dict
    min_separation_m: float
    summary: dict


def analyse(manifest: dict, logs: list[VehicleLog], settle_s: float = 0.0) -> FormationResult:
    """Metrics of every vehicle (and every pair) of one flight log."""
    series = {vl.name: series_from_log(vl) for vl in logs}
    by_name = {v.get("name"): v for v in manifest.get("vehicles", [])}
    per: dict = {}
    for name, s in series.items():
        meta = by_name.get(name, {})
        fl = s.flying
        if fl.any():
            t_fly0 = s.t[fl][0]
            fl &= s.t >= t_fly0 + settle_s
        entry = {"role": meta.get("role", s.role)}
        # Own tracking: position vs what the planner wanted.
        entry["tracking"] = error_stats((s.pos - s.desired)[fl])
        if entry["role"] == "follower" and meta.get("leader") in series:
            lead = series[meta["leader"]]
            lp = _on_grid(lead, s.t)
            lyaw = np.interp(s.t, lead.t, np.nan_to_num(lead.yaw)) if len(lead.t) else s.yaw
            want = lp + _offset_world(meta.get("offset", (-1, 0, 0)),
                                      meta.get("offset_frame", "world"), lyaw)
            err = (s.pos - want)[fl]
            entry["formation"] = error_stats(err)
            entry["lag_s"] = lag_s(s.t[fl], s.pos[fl], lp[fl])
            zt = s.t[fl]
            late = zt >= (zt[0] + 10.0 if len(zt) else 0)
            ez = err[:, 2][late]
            entry["z_mean_after_10s_m"] = float(np.nanmean(ez)) if np.isfinite(ez).any() else math.nan
        lat = s.latency[np.isfinite(s.latency)]
        entry["mocap"] = {
            "latency_p50_ms": float(np.median(lat) * 1e3) if len(lat) else math.nan,
            "latency_p99_ms": float(np.percentile(lat, 99) * 1e3) if len(lat) else math.nan,
        }
        per[name] = entry
    pairs = {}
    names = list(series)
    min_sep = math.inf
    for i in range(len(names)):
        for j in range(i + 1, len(names)):
            a, b = series[names[i]], series[names[j]]
            bp = _on_grid(b, a.t)
            air = np.array([p not in ("connect", "preflight", "arming", "done", "aborted")
                            for p in a.phase])
            d = np.linalg.norm(a.pos - bp, axis=1)
            d = d[air & np.isfinite(d)]
            if len(d):
                pairs[f"{names[i]}-{names[j]}"] = {"min_m": float(d.min())}
                min_sep = min(min_sep, float(d.min()))
    followers = [e for e in per.values() if "formation" in e and e["formation"].get("n")]
    leaders = [e for e in per.values() if e["role"] == "leader" and e["tracking"].get("n")]
    summary = {
        "follower_rms_m": max((e["formation"]["rms_m"] for e in followers), default=math.nan),
        "follower_std_m": max((e["formation"]["std_m"] for e in followers), default=math.nan),
        "follower_p95_m": max((e["formation"]["p95_m"] for e in followers), default=math.nan),
        "leader_rms_m": max((e["tracking"]["rms_m"] for e in leaders), default=math.nan),
        "z_mean_error_m": max((abs(e["formation"]["mean_xyz_m"][2]) for e in followers),
                              default=math.nan),
        "z_mean_after_10s_m": max((abs(e["z_mean_after_10s_m"]) for e in followers),
                                  default=math.nan),
        "lag_s": max((e["lag_s"] for e in followers), default=math.nan),
        "min_separation_m": min_sep if math.isfinite(min_sep) else math.nan,
    }
    return FormationResult(series, per, pairs, summary["min_separation_m"], summary)


def analyse_folder(folder, settle_s: float = 0.0) -> FormationResult:
    manifest, logs = read_log(folder)
    return analyse(manifest, logs, settle_s=settle_s)
