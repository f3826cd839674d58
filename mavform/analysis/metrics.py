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

from mavform.core.flightlog import VehicleLog, read_log
from mavform.station.planning import follower_slot

FLYING = ("mission",)
#: The phases of a whole flight, takeoff to touchdown (the paper's "entire flight").
AIRBORNE = ("takeoff", "mission", "hold", "landing")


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
    mocap_t: np.ndarray | None = None   # (K,) capture time of the last MOCAP frame used (s)
    own_ok: np.ndarray | None = None    # (K,) 1 when the own body was tracked, 0 lost, NaN unknown
    plan_t: np.ndarray | None = None    # (K,) the fleet's plan time (s), NaN unknown
    mocap_n: np.ndarray | None = None   # (K,) frames of the own body taken so far

    @property
    def flying(self) -> np.ndarray:
        return np.array([p in FLYING for p in self.phase], dtype=bool)

    @property
    def airborne(self) -> np.ndarray:
        return np.array([p in AIRBORNE for p in self.phase], dtype=bool)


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
                  latency=d.get("mocap_lat", np.full(len(vl), np.nan)), meta=vl.meta,
                  mocap_t=d.get("mocap_t", np.full(len(vl), np.nan)),
                  own_ok=d.get("own_ok", np.full(len(vl), np.nan)), plan_t=d.get("plan_t"),
                  mocap_n=d.get("mocap_n"))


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


def _slot(meta: dict, lead: Series, lp: np.ndarray, lyaw: np.ndarray,
          t: np.ndarray) -> np.ndarray:
    """A follower's slot (K, 3) at times ``t``: its leader's positions ``lp`` plus its
    offset, or its keyframed slots (``meta["slots"]``) at the leader's plan time (its
    ``plan_t`` column, paused while it held; a log without one: the time since its
    first ``mission`` phase in the log)."""
    off = meta.get("offset", (-1, 0, 0))
    ts = None
    if meta.get("slots"):
        from mavform.station.plans import Slots

        off = Slots(meta["slots"])
        pt = lead.plan_t
        ok = np.isfinite(pt) if pt is not None else np.zeros(len(lead.t), bool)
        started = [tt for tt, ph in zip(lead.t, lead.phase) if ph == "mission"]
        if ok.any():
            ts = np.interp(t, lead.t[ok], pt[ok], left=-1.0)
        else:
            ts = t - started[0] if started else np.full(len(t), -1.0)
    return follower_slot(lp, off, meta.get("offset_frame", "world"), lyaw, t=ts)


def _phase_on_grid(src: Series, t: np.ndarray, phases) -> np.ndarray:
    """True where ``src``'s phase at times ``t`` (its last sample at or before, within
    50 ms) is one of ``phases``."""
    if len(src.t) == 0:
        return np.zeros(len(t), bool)
    idx = np.clip(np.searchsorted(src.t, t + 1e-9, side="right") - 1, 0, len(src.t) - 1)
    inside = np.array([p in phases for p in src.phase], bool)[idx]
    return inside & (np.abs(src.t[idx] - t) <= 0.05)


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
        # One standard deviation pooled over the three axes: sqrt(mean of the variances).
        "pooled_std_m": float(np.sqrt(np.mean(err.var(axis=0)))),
        "rms_xyz_m": [float(v) for v in np.sqrt((err**2).mean(axis=0))],
        "p95_m": float(np.percentile(norm, 95)),
        "max_m": float(norm.max()),
    }


def spread_m(pos: np.ndarray) -> float:
    """RMS distance of (K, 3) positions from their mean (m): sqrt of the trace of their
    covariance. Of a follower's positions over a whole flight, it is our reading of the
    paper's "standard deviation of the entire flight" (README, "How to read")."""
    pos = pos[np.isfinite(pos).all(axis=1)]
    return float(np.sqrt(pos.var(axis=0).sum())) if len(pos) else math.nan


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


def _z_after(t: np.ndarray, err: np.ndarray, after_s: float = 10.0) -> float:
    """Mean z error (m) of the samples at least ``after_s`` after the first one."""
    if len(t) == 0:
        return math.nan
    ez = err[:, 2][t >= t[0] + after_s]
    return float(np.nanmean(ez)) if np.isfinite(ez).any() else math.nan


def mocap_quality(t: np.ndarray, mocap_t: np.ndarray, own_ok: np.ndarray | None = None,
                  latency: np.ndarray | None = None, rate_hz: float | None = None,
                  mocap_n: np.ndarray | None = None) -> dict:
    """MOCAP as one ground station saw it: frame rate and dropouts.

    Parameters
    ----------
    t : (K,) array
        Ground-station time of each log row (s).
    mocap_t : (K,) array
        Capture time of the last MOCAP frame used at each row (s); NaN = none yet.
        A frame is counted once however many rows repeat it.
    own_ok : (K,) array, optional
        1 when the station had its own body tracked, 0 when lost (NaN = unknown).
    latency : (K,) array, optional
        Receive minus capture time (s), to place a final gap on the capture clock.
    rate_hz : float, optional
        Nominal MOCAP rate (the manifest's ``mocap.rate_hz``); default the median
        interval between distinct capture times.
    mocap_n : (K,) array, optional
        Frames the station had taken at each row (the log's ``mocap_n``). A row shows
        only the last of the frames that came within one cycle; with the count, frames
        that came two to a cycle are counted, and a jump in ``mocap_t`` over which
        frames were taken is no gap. Without it (older logs) every jump is one.

    Returns
    -------
    dict
        ``frames`` distinct frames seen, ``rate_hz`` frames per second between the
        first and the last one, ``period_s`` the frame period used, ``dropouts`` the
        number of gaps longer than 1.5 periods (a gap is a jump in ``mocap_t``, a
        stretch of ``own_ok == 0``, or no new frame from the last one to the end of the
        log; overlapping ones count once), ``dropout_s`` the time they lost (each gap's
        length minus one period: missed frames x period) and ``longest_gap_s`` the
        longest interval without a frame (s).
    """
    t = np.asarray(t, dtype=float)
    mt = np.asarray(mocap_t, dtype=float)
    cap = np.unique(mt[np.isfinite(mt)])
    out = {"frames": len(cap), "rate_hz": math.nan, "period_s": math.nan,
           "dropouts": 0, "dropout_s": 0.0, "longest_gap_s": math.nan}
    if len(cap) < 2:
        return out
    span = float(cap[-1] - cap[0])
    d = np.diff(cap)
    taken = np.ones(len(d))          # frames taken from one distinct capture to the next
    if mocap_n is not None and len(mocap_n) == len(mt):
        n = np.asarray(mocap_n, dtype=float)
        ok = np.isfinite(mt) & np.isfinite(n)
        if ok.sum() >= 2:
            first = np.unique(mt[ok], return_index=True)[1]
            nc = n[ok][first]
            if len(nc) == len(cap) and np.all(np.diff(nc) >= 1):
                taken = np.diff(nc)
                out["frames"] = int(nc[-1] - nc[0]) + 1
    out["rate_hz"] = (out["frames"] - 1) / span if span > 0 else math.nan
    step = d / taken                 # the interval between frames over each stretch
    period = 1.0 / rate_hz if rate_hz and rate_hz > 0 else float(np.median(step))
    out["period_s"] = period
    limit = 1.5 * period
    gaps = [(float(cap[i]), float(cap[i + 1])) for i in np.flatnonzero(step > limit)]
    longest = float(step.max())
    # Station times to the capture clock (receive - latency), then a frame that never
    # came back before the log ended.
    lat = latency[np.isfinite(latency)] if latency is not None else np.array([])
    shift = float(np.median(lat)) if len(lat) else 0.0
    t_end = float(t[np.isfinite(t)][-1]) - shift if np.isfinite(t).any() else cap[-1]
    if t_end - cap[-1] > limit:
        gaps.append((float(cap[-1]), t_end))
        longest = max(longest, t_end - float(cap[-1]))
    # Stretches the station declared its body lost (after it was first seen).
    if own_ok is not None and len(own_ok) == len(t):
        ok = np.asarray(own_ok, dtype=float)
        seen = np.flatnonzero(ok == 1)
        if len(seen):
            lost = (ok == 0)
            lost[: seen[0]] = False
            k = 0
            idx = np.flatnonzero(lost)
            while k < len(idx):
                j = k
                while j + 1 < len(idx) and idx[j + 1] == idx[j] + 1:
                    j += 1
                a = idx[k] - 1                      # last row with the body tracked
                b = min(idx[j] + 1, len(t) - 1)     # first row with it back (or the end)
                if t[b] - t[a] > limit:
                    gaps.append((float(t[a]) - shift, float(t[b]) - shift))
                k = j + 1
    if gaps:
        gaps.sort()
        merged = [list(gaps[0])]
        for a, b in gaps[1:]:
            if a < merged[-1][1] - 1e-9:   # overlapping (sharing a frame is two gaps)
                merged[-1][1] = max(merged[-1][1], b)
            else:
                merged.append([a, b])
        out["dropouts"] = len(merged)
        out["dropout_s"] = float(sum(max(b - a - period, 0.0) for a, b in merged))
        longest = max(longest, max(b - a for a, b in merged))
    out["longest_gap_s"] = longest
    return out


def speeds(t: np.ndarray, pos: np.ndarray, desired: np.ndarray, mask: np.ndarray,
           window: float = 0.1) -> tuple[np.ndarray, np.ndarray]:
    """(reference speed, speed) (m/s) at times ``t`` (s): the central differences over
    ``window`` s of ``desired`` and ``pos`` (K, 3) m; NaN outside ``mask``."""
    n = len(t)
    ref = np.full(n, np.nan)
    spd = np.full(n, np.nan)
    if n < 3 or not mask.any():
        return ref, spd
    dt = float(np.median(np.diff(t)))
    k = max(int(round(window / (2 * dt))), 1)
    i = np.arange(k, n - k)
    span = (t[i + k] - t[i - k])[:, None]
    ref[i] = np.linalg.norm((desired[i + k] - desired[i - k]) / span, axis=1)
    spd[i] = np.linalg.norm((pos[i + k] - pos[i - k]) / span, axis=1)
    inside = np.zeros(n, bool)
    inside[i] = mask[i] & mask[i - k] & mask[i + k]
    ref[~inside] = np.nan
    spd[~inside] = np.nan
    return ref, spd


def speed_stats(t: np.ndarray, pos: np.ndarray, desired: np.ndarray, mask: np.ndarray,
                moving: float = 0.1) -> dict:
    """How a vehicle's speed keeps up with its reference's (:func:`speeds`):
    ``ratio_min``, the least ratio of the speed to the reference speed where the
    reference moves faster than ``moving`` m/s (NaN if it never does: a hover), and
    ``ref_max_mps``, the reference's peak speed (m/s)."""
    ref, spd = speeds(t, pos, desired, mask)
    go = np.isfinite(ref) & np.isfinite(spd) & (np.nan_to_num(ref) > moving)
    if not go.any():
        return {"ratio_min": math.nan, "ref_max_mps": math.nan}
    return {"ratio_min": float(np.min(spd[go] / ref[go])), "ref_max_mps": float(ref[go].max())}


@dataclass
class FormationResult:
    series: dict
    per_vehicle: dict
    pairs: dict
    min_separation_m: float
    summary: dict
    manifest: dict = field(default_factory=dict)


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
        entry["tracking_z_after_10s_m"] = _z_after(s.t[fl], (s.pos - s.desired)[fl])
        if entry["role"] == "leader":
            entry["speed"] = speed_stats(s.t, s.pos, s.desired, fl)
        if entry["role"] == "follower" and meta.get("leader") in series:
            lead = series[meta["leader"]]
            lp = _on_grid(lead, s.t)
            lyaw = np.interp(s.t, lead.t, np.nan_to_num(lead.yaw)) if len(lead.t) else s.yaw
            want = _slot(meta, lead, lp, lyaw, s.t)
            # The formation exists while both fly the mission: a follower airborne
            # before its leader has taken off (a lost arming command, retried) is not
            # behind it yet.
            fl = fl & _phase_on_grid(lead, s.t, FLYING)
            err = (s.pos - want)[fl]
            entry["formation"] = error_stats(err)
            entry["formation_flight"] = error_stats((s.pos - want)[s.airborne])
            entry["flight_spread_m"] = spread_m(s.pos[s.airborne])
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
        mc = manifest.get("mocap")
        rate = mc.get("rate_hz") if isinstance(mc, dict) else None
        rate = float(rate) if _num(rate) else None
        entry["mocap"].update(mocap_quality(s.t, s.mocap_t, s.own_ok, s.latency, rate,
                                            s.mocap_n))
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
                pairs[f"{names[i]}-{names[j]}"] = {"min_m": float(d.min()),
                                                   "vehicles": [names[i], names[j]]}
                min_sep = min(min_sep, float(d.min()))
    for name, entry in per.items():
        near = [p["min_m"] for p in pairs.values() if name in p["vehicles"]]
        entry["min_separation_m"] = min(near) if near else math.nan
    followers = [e for e in per.values() if "formation" in e and e["formation"].get("n")]
    leaders = [e for e in per.values() if e["role"] == "leader" and e["tracking"].get("n")]
    summary = {
        "follower_rms_m": max((e["formation"]["rms_m"] for e in followers), default=math.nan),
        "follower_std_m": max((e["formation"]["std_m"] for e in followers), default=math.nan),
        "follower_p95_m": max((e["formation"]["p95_m"] for e in followers), default=math.nan),
        "leader_rms_m": max((e["tracking"]["rms_m"] for e in leaders), default=math.nan),
        "leader_speed_ratio_min": min((e["speed"]["ratio_min"] for e in leaders
                                       if math.isfinite(e["speed"]["ratio_min"])),
                                      default=math.nan),
        "z_mean_error_m": max((abs(e["formation"]["mean_xyz_m"][2]) for e in followers),
                              default=math.nan),
        "z_mean_after_10s_m": max((abs(e["z_mean_after_10s_m"]) for e in followers),
                                  default=math.nan),
        "lag_s": max((e["lag_s"] for e in followers), default=math.nan),
        # The readings of the paper's "standard deviation of the entire flight": the
        # pooled per-axis std over the mission, and the three statistics over the whole
        # flight (takeoff to touchdown).
        "follower_pooled_std_m": max((e["formation"]["pooled_std_m"] for e in followers),
                                     default=math.nan),
        **{f"follower_flight_{k}": max((e["formation_flight"].get(k, math.nan)
                                        for e in followers), default=math.nan)
           for k in ("rms_m", "std_m", "pooled_std_m")},
        # ... and the one that matches its magnitudes: the spread of the follower's
        # positions (not of its error) over the whole flight.
        "follower_flight_spread_m": max((e["flight_spread_m"] for e in followers),
                                        default=math.nan),
        "min_separation_m": min_sep if math.isfinite(min_sep) else math.nan,
    }
    return FormationResult(series, per, pairs, summary["min_separation_m"], summary,
                           manifest=manifest)


def analyse_folder(folder, settle_s: float = 0.0) -> FormationResult:
    manifest, logs = read_log(folder)
    return analyse(manifest, logs, settle_s=settle_s)


#: The per-vehicle numbers of ``mavform analyze``: (key, label, unit), in table order.
#: Keys carry their unit; positions in m, NED; errors are position minus reference.
VEHICLE_METRICS = (
    ("samples", "samples in the mission", ""),
    ("rms_m", "RMS error (3-D)", "m"),
    ("std_m", "std of the error norm", "m"),
    ("mean_x_m", "mean error x (north)", "m"),
    ("mean_y_m", "mean error y (east)", "m"),
    ("mean_z_m", "mean error z (down)", "m"),
    ("std_x_m", "std error x", "m"),
    ("std_y_m", "std error y", "m"),
    ("std_z_m", "std error z", "m"),
    ("pooled_std_m", "std pooled over the axes", "m"),
    ("flight_std_m", "std of the norm, whole flight", "m"),
    ("flight_spread_m", "position spread, whole flight", "m"),
    ("p95_m", "p95 error (3-D)", "m"),
    ("max_m", "max error (3-D)", "m"),
    ("z_ss_m", "steady z error (after 10 s)", "m"),
    ("lag_s", "lag behind the leader", "s"),
    ("tracking_rms_m", "RMS error vs own desired point", "m"),
    ("min_separation_m", "minimum separation", "m"),
    ("mocap_rate_hz", "MOCAP rate seen", "Hz"),
    ("mocap_frames", "MOCAP frames seen", ""),
    ("latency_p50_ms", "MOCAP latency p50", "ms"),
    ("latency_p99_ms", "MOCAP latency p99", "ms"),
    ("dropouts", "MOCAP dropouts (> 1.5 periods)", ""),
    ("dropout_s", "time lost in dropouts", "s"),
    ("longest_gap_s", "longest MOCAP gap", "s"),
)


def vehicle_metrics(res: FormationResult) -> dict:
    """Flat per-vehicle numbers (the keys of :data:`VEHICLE_METRICS`) of one flight.

    A follower's error is against its leader + offset (``PAPER.md`` "Tracking
    error"); a leader's (or any vehicle without a leader in the log) against its own
    desired point from the planner. Both use the mission samples only (after
    ``settle_s``). ``reference`` says which. Missing numbers are NaN.
    """
    out = {}
    nan = math.nan
    for name, e in res.per_vehicle.items():
        form = e.get("formation")
        follower = form is not None
        st = form if follower else e["tracking"]
        has = st.get("n", 0) > 0
        mean = st.get("mean_xyz_m", [nan] * 3)
        std = st.get("std_xyz_m", [nan] * 3)
        mc = e.get("mocap", {})
        out[name] = {
            "role": e.get("role", "leader"),
            "reference": "leader + offset" if follower else "own desired point",
            "leader": res.series[name].meta.get("leader") if follower else None,
            "samples": int(st.get("n", 0)),
            "rms_m": st["rms_m"] if has else nan,
            "std_m": st["std_m"] if has else nan,
            "mean_x_m": mean[0], "mean_y_m": mean[1], "mean_z_m": mean[2],
            "std_x_m": std[0], "std_y_m": std[1], "std_z_m": std[2],
            "pooled_std_m": st["pooled_std_m"] if has else nan,
            "flight_std_m": e.get("formation_flight", {}).get("std_m", nan) if follower else nan,
            "flight_spread_m": e.get("flight_spread_m", nan) if follower else nan,
            "p95_m": st["p95_m"] if has else nan,
            "max_m": st["max_m"] if has else nan,
            "z_ss_m": e.get("z_mean_after_10s_m", nan) if follower
            else e.get("tracking_z_after_10s_m", nan),
            "lag_s": e.get("lag_s", nan) if follower else nan,
            "tracking_rms_m": e["tracking"]["rms_m"] if e["tracking"].get("n") else nan,
            "min_separation_m": e.get("min_separation_m", nan),
            "mocap_rate_hz": mc.get("rate_hz", nan),
            "mocap_frames": mc.get("frames", 0),
            "latency_p50_ms": mc.get("latency_p50_ms", nan),
            "latency_p99_ms": mc.get("latency_p99_ms", nan),
            "dropouts": mc.get("dropouts", 0),
            "dropout_s": mc.get("dropout_s", nan),
            "longest_gap_s": mc.get("longest_gap_s", nan),
        }
    return out


def _num(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def diff_numbers(a: dict, b: dict) -> dict:
    """``b - a`` for every numeric key both have (NaN where either is NaN)."""
    return {k: float(b[k]) - float(a[k]) for k in a if k in b and _num(a[k]) and _num(b[k])}


def mission_start(res: FormationResult) -> float:
    """Earliest mission sample of any vehicle (s, log time); the first sample if none flew."""
    starts = [s.t[s.flying][0] for s in res.series.values() if len(s.t) and s.flying.any()]
    if starts:
        return float(min(starts))
    firsts = [s.t[0] for s in res.series.values() if len(s.t)]
    return float(min(firsts)) if firsts else 0.0


def reference_error(res: FormationResult, name: str):
    """One vehicle's error series against its reference, over the whole log.

    Returns
    -------
    t : (K,) array
        Log time (s).
    err, pos, ref : (K, 3) arrays
        Position minus reference, position (true if known, else MOCAP) and the
        reference (leader + offset for a follower with its leader in the log, else
        the vehicle's own desired point), NED m.
    kind : str
        ``"formation"`` or ``"tracking"``.
    """
    s = res.series[name]
    meta = s.meta
    lead = res.series.get(meta.get("leader")) if meta.get("role") == "follower" else None
    if lead is not None and "formation" in res.per_vehicle.get(name, {}):
        lp = _on_grid(lead, s.t)
        lyaw = np.interp(s.t, lead.t, np.nan_to_num(lead.yaw)) if len(lead.t) else s.yaw
        ref = _slot(meta, lead, lp, lyaw, s.t)
        kind = "formation"
    else:
        ref = s.desired
        kind = "tracking"
    return s.t, s.pos - ref, s.pos, ref, kind
