"""Measure every speed figure of the project and print it beside its target.

    python benchmarks/run.py                    # everything (< 10 min), a table per section
    python benchmarks/run.py --quick            # shorter runs, fewer repeats (~2 min)
    python benchmarks/run.py --only core --only mavlink
    python benchmarks/run.py --json             # one JSON object on stdout
    python benchmarks/run.py --update-readme    # and rewrite the table in benchmarks/README.md

Sections (``--only`` names):

=========  ==============================================================================
core       physics step, LQR controller step (plain, integral), closed-loop hover
           real-time factor, the firmware tick (1 vehicle, a fleet of 100)
mavlink    pymavlink encode and decode cost of the messages the co-simulation carries
cosim      fast co-simulation real-time factor for 1, 2, 10, 100 vehicles with full
           MAVLink traffic (a ground station per vehicle), one process and parallel,
           and the CPU per vehicle and simulated second (how the cost grows with N)
demo       the 60 s two-vehicle ``mavform demo`` flight: wall time, one process / parallel
station    a real-time ``mavform leader`` over real UDP and MQTT: MOCAP frame to
           VISION_POSITION_ESTIMATE on the wire (p50 / p99), setpoint rate and jitter
rt         the 1 kHz real-time loop (benchmarks/bench_rt.py)
sitl_rt    real-time ``mavform sitl``: simulated time against wall time (drift)
companion  the companion's 1 kHz loop against ``mavform sitl`` (benchmarks/bench_companion.py)
=========  ==============================================================================

Figures are medians of repeats: the machine is shared and noisy, so the load
average and the idle CPUs are printed with the results. Targets come from the
issues (3, 4, 6) and the design card; where no issue sets one, the target is ours
and marked so.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import platform
import re
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(HERE))

QUICK = False


def row(name: str, value, unit: str, target=None, how: str = "le", note: str = "") -> dict:
    """One figure. ``how``: "le" (value <= target is met) or "ge"."""
    if isinstance(value, float) and not math.isfinite(value):
        value = None
    ok = None
    if target is not None and value is not None:
        ok = value <= target if how == "le" else value >= target
    return {"name": name, "value": value, "unit": unit, "target": target, "how": how, "ok": ok,
            "note": note}


def median_time(fn, n_inner: int, repeats: int = 7) -> float:
    """Median over ``repeats`` of the time per call (s) of ``fn`` run ``n_inner`` times."""
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn(n_inner)
        times.append((time.perf_counter() - t0) / n_inner)
    return statistics.median(times)


# ----------------------------------------------------------------------------- core
def bench_core() -> list[dict]:
    from mavform.core.model import QuadParams
    from mavform.flight.control import LQRController, Reference, design_gains
    from sitl.dynamics import Quad

    P = QuadParams()
    rep = 3 if QUICK else 7
    rows = []
    s = [P.hover_sigma] * 4
    q = Quad(P)
    q.set_hover((0.5, 0.5, -1.0))

    def phys(n, q=q):
        for _ in range(n):
            q.step(s)

    rows.append(row("physics step, one vehicle (Quad.step from Python, compiled stage)",
                    median_time(phys, 2000, rep) * 1e6, "us", 15.0))
    x = q.state
    ref = Reference(pos=(0.5, 0.5, -1.0))
    for label, make, tgt in (
            ("LQR + mixer", lambda: LQRController(design_gains(P)), 10.0),
            ("LQR + mixer with integral action", lambda: LQRController(design_gains(P, integral=True)),
             10.0)):
        c = make()

        def ctrl(n, c=c):
            for _ in range(n):
                c.step(x, ref)

        rows.append(row(f"controller step ({label})", median_time(ctrl, 5000, rep) * 1e6, "us", tgt))
    from sitl.closedloop import fly

    def hover60(_):
        qq = Quad(P)
        qq.set_hover((0.5, 0.5, -1.0))
        fly(LQRController(design_gains(P)), qq, ref, 60.0, record_every=1000)

    wall = median_time(hover60, 1, repeats=1 if QUICK else 3)
    rows.append(row("closed-loop hover (LQR + physics, 1 kHz, true state), real-time factor",
                    60.0 / wall, "x", None, "ge"))
    rows.extend(_bench_vehicle_tick(rep))
    return rows


def _bench_vehicle_tick(rep: int) -> list[dict]:
    """The whole on-board 1 kHz tick of a flying vehicle (IMU, estimator, shaper, LQR,
    mixer, RK4, the commander every 10th tick) in the firmware step, 1 and 10 ticks a
    call, and per vehicle of a fleet of 100 in 10-tick calls."""
    import bench_cosim as bc
    import numpy as np

    from mavform.core import jit
    from mavform.sim.cosim import CoSim
    from sitl.commander.vehicle import step_vehicles

    def flying(n=1):
        # A fresh fleet in formation flight for each figure: on its own it holds
        # (offboard loss) for a few seconds, then lands; a figure flies 1.4 s of it.
        world, cfgs = bc.build(n, 0)
        CoSim(world, cfgs, commander_period=0.2).run(6.0, stop_when_done=False)
        return world.vehicles

    rows = []
    from sitl import fw

    note = "numba " + str(fw.load().get("numba")) if jit.compiled() else "MAVFORM_JIT=0"
    for k in (1, 10):
        def tick(n, k=k, vs=flying()):
            for _ in range(n // k):
                step_vehicles(vs, k)

        rows.append(row(f"vehicle 1 kHz tick, firmware step in {k}-tick calls, per tick",
                        median_time(tick, 200, rep) * 1e6, "us", note=note))
    vs = flying(100)
    rows_ = np.arange(100, dtype=np.int64)

    def fleet(n, vs=vs):
        for _ in range(n // 10):
            step_vehicles(vs, 10, rows_)

    rows.append(row("vehicle 1 kHz tick, fleet of 100 in 10-tick calls, per vehicle and tick",
                    median_time(fleet, 100, rep) * 1e6 / 100, "us", note=note))
    return rows


# -------------------------------------------------------------------------- mavlink
def bench_mavlink() -> list[dict]:
    os.environ.setdefault("MAVLINK20", "1")
    from pymavlink.dialects.v20 import common as M

    mav = M.MAVLink(None, srcSystem=1, srcComponent=1)
    cov = [0.0] * 21
    cov[0] = cov[6] = cov[11] = 1e-6          # as a ground station sends it (mavform.link)
    cov[15] = cov[18] = cov[20] = 2.5e-5
    msgs = {
        "VISION_POSITION_ESTIMATE": lambda: M.MAVLink_vision_position_estimate_message(
            123456789, 0.5, 0.5, -1.0, 0.01, 0.02, 0.03, cov, 0),
        "SET_POSITION_TARGET_LOCAL_NED": lambda: M.MAVLink_set_position_target_local_ned_message(
            1234, 1, 1, 1, 0, 0.5, 0.5, -1.0, 0.1, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0),
        "LOCAL_POSITION_NED": lambda: M.MAVLink_local_position_ned_message(
            1234, 0.5, 0.5, -1.0, 0.1, 0.0, 0.0),
        "HEARTBEAT": lambda: M.MAVLink_heartbeat_message(2, 12, 129, 6 << 16, 4, 3),
        "ATTITUDE": lambda: M.MAVLink_attitude_message(1234, 0.01, 0.02, 0.03, 0.0, 0.0, 0.0),
        "HIGHRES_IMU": lambda: M.MAVLink_highres_imu_message(
            1234, 0.0, 0.0, -9.81, 0.0, 0.0, 0.0, 0.2, 0.0, 0.4, 1013.0, 0.0, 0.0, 20.0, 0x1FFF, 0),
    }
    rep = 3 if QUICK else 7
    rows = []
    enc_all, dec_all = [], []
    for name, make in msgs.items():
        def enc(n, make=make):
            for _ in range(n):
                make().pack(mav)

        data = make().pack(mav)
        parser = M.MAVLink(None)
        parser.robust_parsing = True

        def dec(n, data=data, parser=parser):
            for _ in range(n):
                parser.parse_buffer(data)

        e = median_time(enc, 2000, rep) * 1e6
        d = median_time(dec, 2000, rep) * 1e6
        enc_all.append(e)
        dec_all.append(d)
        rows.append(row(f"pymavlink encode {name} ({len(data)} B)", e, "us"))
        rows.append(row(f"pymavlink decode {name}", d, "us"))
    rows.append(row("pymavlink encode + decode, mean over these messages",
                    statistics.mean(enc_all) + statistics.mean(dec_all), "us", None,
                    note=_crc_note()))
    return rows


def _crc_note() -> str:
    from pymavlink.dialects.v20 import common as M

    fast = getattr(M, "fastcrc", None) is not None or "fastcrc" in sys.modules
    return "CRC by fastcrc" if fast else "pure-Python CRC (fastcrc not installed)"


# ---------------------------------------------------------------------------- cosim
def bench_cosim() -> list[dict]:
    import bench_cosim as bc

    from mavform.sim.parallel import default_workers, idle_cpus

    rows = []
    if QUICK:
        plan = [(1, (1,), 1), (2, (1, 2), 1), (10, (1, 2), 1), (100, (2,), 1)]
        warm, win = 5.0, 2.0
    else:
        plan = [(1, (1,), 3), (2, (1, 2), 3), (10, (1, 2), 3), (100, (1,), 1), (100, (2,), 3)]
        warm, win = 6.0, 4.0
    per_vehicle = {}
    for n, workers, reps in plan:
        for w in workers:
            runs, idles = [], []
            for _ in range(reps):
                idles.append(idle_cpus())
                runs.append(bc.measure(n, w, warm if n < 100 else 5.0, win if n < 100 else 3.0))
            rtf = statistics.median(r["rtf"] for r in runs)
            cpu = statistics.median(r["cpu_ms_per_vehicle_s"] for r in runs)
            per_vehicle[(n, w)] = cpu
            label = "one process" if w == 1 else f"{w} processes"
            flying = min(r["flying"] for r in runs)
            rows.append(row(f"co-sim real-time factor, {n} vehicle{'s' if n > 1 else ''}, {label}",
                            rtf, "x", bc.TARGETS.get(n), "ge",
                            note=f"{cpu:.1f} ms CPU per vehicle-second; {flying}/{n} in formation; "
                                 f"runs {[round(r['rtf'], 2) for r in runs]}; idle CPUs before "
                                 f"{[None if i is None else round(i, 1) for i in idles]}"))
            print(f"    {rows[-1]['name']}: x{rtf:.2f}", file=sys.stderr)
    for n in sorted({n for n, _ in per_vehicle}):
        rows.append(row(f"co-sim CPU per vehicle and simulated second, N={n}",
                        per_vehicle[(n, 1)] if (n, 1) in per_vehicle else per_vehicle[(n, 2)],
                        "ms", None, note="one process" if (n, 1) in per_vehicle else "2 processes"))
    rows.append(row("automatic worker count now (idle CPUs), for 2 vehicles", default_workers(2),
                    "", None, note="mavform.sim.parallel.default_workers"))
    return rows


# ----------------------------------------------------------------------------- demo
def bench_demo() -> list[dict]:
    from mavform.sim.demo import DemoOptions, run_demo
    from mavform.sim.parallel import idle_cpus

    reps = 1 if QUICK else 3
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for label, fn in (("one process (--workers 1)",
                           lambda o: run_demo(dataclasses.replace(o, workers=1))),
                          ("2 processes (--workers 2)",
                           lambda o: run_demo(dataclasses.replace(o, workers=2))),
                          ("automatic (mavform demo's default: workers by idle CPUs)",
                           lambda o: run_demo(o))):
            walls, totals, sim, idles = [], [], None, []
            for k in range(reps):
                idles.append(idle_cpus())
                t0 = time.perf_counter()
                s = fn(DemoOptions(plan="box", out=str(Path(tmp) / f"d{len(rows)}{k}"), seed=3,
                                   plots=False))
                totals.append(time.perf_counter() - t0)
                walls.append(s["wall_s"])
                sim = s["sim_s"]
            rows.append(row(f"60 s two-vehicle demo (box), flight wall time, {label}",
                            statistics.median(walls), "s", 5.0, "le",
                            note=f"{sim:.1f} s simulated; whole call incl. analysis "
                                 f"{statistics.median(totals):.2f} s; runs "
                                 f"{[round(w, 2) for w in walls]}; idle CPUs before each "
                                 f"{[None if i is None else round(i, 1) for i in idles]}"))
            print(f"    {rows[-1]['name']}: {rows[-1]['value']:.2f} s", file=sys.stderr)
    return rows


# -------------------------------------------------------------------------- station
def bench_station() -> list[dict]:
    import bench_station as bs

    r = bs.measure(8.0 if QUICK else 20.0)
    note = f"{r['vision_messages']} vision messages; kernel receive stamps: {r['kernel_timestamps']}"
    return [
        row("ground station: MOCAP frame -> VISION_POSITION_ESTIMATE on the wire, p50",
            r["latency_p50_ms"], "ms", 2.0, "le", note="target ours; MQTT broker + UDP; " + note),
        row("ground station: MOCAP frame -> VISION_POSITION_ESTIMATE on the wire, p99",
            r["latency_p99_ms"], "ms", 10.0, "le", note="target ours"),
        row("ground station: setpoint stream rate", r["setpoint_rate_hz"], "Hz", 49.5, "ge",
            note="50 Hz cycle; target ours"),
        row("ground station: setpoint inter-arrival jitter (std)", r["setpoint_jitter_ms"], "ms",
            2.0, "le", note=f"p99 gap {r['setpoint_gap_p99_ms']:.2f} ms, max "
                            f"{r['setpoint_gap_max_ms']:.2f} ms; target ours"),
    ]


# ------------------------------------------------------------------------------- rt
def _run_json(cmd: list[str], timeout: float) -> dict:
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, cwd=ROOT)
    if p.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd[1:3])} failed ({p.returncode}): {p.stderr.strip()[-300:]}")
    return json.loads(p.stdout)


def bench_rt() -> list[dict]:
    dur, runs = (3.0, 1) if QUICK else (10.0, 3)
    out = _run_json([sys.executable, str(HERE / "bench_rt.py"), "--json", "--duration", str(dur),
                     "--runs", str(runs)], timeout=dur * runs * 3 + 120)
    r = out.get("results", out)
    note = f"{runs} x {dur:g} s, {r.get('step', 'dummy 20 us')} step"
    return [
        row("rt loop (1 kHz): mean rate", r.get("mean_rate_hz"), "Hz", 999.0, "ge", note=note),
        row("rt loop: lateness p99", r.get("lateness_p99_us"), "us", 200.0, "le"),
        row("rt loop: lateness max", r.get("lateness_max_us"), "us"),
        row("rt loop: missed deadlines", r.get("missed_fraction"), "fraction", 0.001, "le"),
    ]


def bench_sitl_rt() -> list[dict]:
    import bench_sitl_rt as bsr

    dur = 15.0 if QUICK else 60.0
    r = bsr.measure(2, dur)
    return [
        row("real-time sitl: drift over 10 min (extrapolated)", r["drift_10min"] * 100, "%",
            bsr.TARGET_DRIFT * 100, "le",
            note=f"{dur:g} s run, 2 vehicles, all default streams; end drift "
                 f"{r['drift_end'] * 100:.4f} %, fit {r['drift_rate'] * 1e6:.1f} ppm"),
        row("real-time sitl: worst lag of simulated behind wall time", r["worst_lag_ms"], "ms",
            note=f"CPU {r['cpu_fraction'] * 100:.0f} % of one core"),
    ]


def bench_companion() -> list[dict]:
    script = HERE / "bench_companion.py"
    if not script.exists():
        return [row("companion loop", None, "", note="benchmarks/bench_companion.py not found")]
    dur = 5.0 if QUICK else 10.0
    out = _run_json([sys.executable, str(script), "--json", "--duration", str(dur)],
                    timeout=dur * 4 + 180)
    rows = []
    micro = out.get("micro_tick_us", {})
    for k, v in micro.items():
        rows.append(row(f"companion: one loop tick off-line ({k})", v, "us"))
    targets = {"mean_rate_hz": (999.0, "ge"), "lateness_p99_us": (200.0, "le"),
               "missed_fraction": (0.001, "le")}
    units = {"mean_rate_hz": "Hz", "lateness_p99_us": "us", "missed_fraction": "fraction",
             "state_age_p99_ms": "ms", "hover_rms_cm": "cm", "send_rate_hz": "Hz"}
    for output, fig in out.get("live", {}).items():
        for key, unit in units.items():
            if key in fig:
                t, how = targets.get(key, (None, "le"))
                rows.append(row(f"companion ({output}): {key}", fig[key], unit, t, how,
                                note=f"{dur:g} s live against mavform sitl"))
    return rows


SECTIONS = {"core": bench_core, "mavlink": bench_mavlink, "cosim": bench_cosim,
            "demo": bench_demo, "station": bench_station, "rt": bench_rt,
            "sitl_rt": bench_sitl_rt, "companion": bench_companion}


# -------------------------------------------------------------------------- machine
def machine() -> dict:
    import numpy

    from mavform.sim.parallel import idle_cpus

    model = platform.processor() or platform.machine()
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True, timeout=5).stdout
        m = re.search(r"Model name:\s*(.+)", out)
        if m:
            model = m.group(1).strip()
    except (OSError, subprocess.SubprocessError):
        pass
    try:
        import pymavlink

        pmv = getattr(pymavlink, "__version__", None)
        if pmv is None:
            from importlib.metadata import version

            pmv = version("pymavlink")
    except Exception:
        pmv = "?"
    try:
        from importlib.metadata import version

        nb = version("numba")
    except Exception:
        nb = None
    idle = idle_cpus(0.5)
    return {"date": time.strftime("%Y-%m-%d %H:%M"), "cpu": model, "cores": os.cpu_count(),
            "python": platform.python_version(), "numpy": numpy.__version__, "pymavlink": pmv,
            "numba": nb, "load": [round(x, 2) for x in os.getloadavg()],
            "idle_cpus": None if idle is None else round(idle, 2)}


def fmt(v) -> str:
    if v is None:
        return "-"
    if isinstance(v, bool):
        return str(v)
    if isinstance(v, int):
        return str(v)
    a = abs(v)
    return f"{v:.4f}" if a < 0.01 else f"{v:.3f}" if a < 10 else f"{v:.2f}" if a < 1000 else f"{v:.0f}"


def target_text(r) -> str:
    if r["target"] is None:
        return ""
    op = "<=" if r["how"] == "le" else ">="
    return f"{op} {fmt(r['target'])} {r['unit']}".strip()


def markdown(results: dict, mach: dict, elapsed: float, runs: dict | None = None) -> str:
    """The README table. ``runs``: per section, the machine line of the run that measured
    it (when the table merges sections measured at different times)."""
    head = (f"Machine: {mach['cpu']}, {mach['cores']} cores (KVM guest), Python {mach['python']}, "
            f"numpy {mach['numpy']}, pymavlink {mach['pymavlink']}, numba {mach.get('numba')}.")
    lines = [head, ""]
    runs = runs or {sec: {"machine": mach, "quick": QUICK, "elapsed_s": elapsed} for sec in results}
    seen = []
    for sec in results:
        m = runs[sec]["machine"]
        key = (m["date"], runs[sec]["quick"])
        if key not in [k for k, _ in seen]:
            seen.append((key, [sec]))
        else:
            next(v for k, v in seen if k == key).append(sec)
    for (date, quick), secs in seen:
        m = runs[secs[0]]["machine"]
        lines.append(f"- {', '.join(secs)}: {date}, `python benchmarks/run.py"
                     f"{' --quick' if quick else ''}`, load average {m['load'][0]:.2f} at the start, "
                     f"{m['idle_cpus']} CPUs idle")
    lines += ["", "| section | figure | value | target | met | note |", "|---|---|---|---|---|---|"]
    for sec, rows in results.items():
        for r in rows:
            met = "" if r["ok"] is None else ("yes" if r["ok"] else "**no**")
            v = fmt(r["value"]) + (f" {r['unit']}" if r["unit"] and r["value"] is not None else "")
            lines.append(f"| {sec} | {r['name']} | {v} | {target_text(r)} | {met} | {r['note']} |")
    return "\n".join(lines) + "\n"


LATEST = HERE / "latest.json"


def merge_latest(results: dict, mach: dict, elapsed: float) -> tuple[dict, dict]:
    """Merge this run's sections into benchmarks/latest.json; (results, runs) of all."""
    try:
        data = json.loads(LATEST.read_text())
    except (OSError, ValueError):
        data = {"sections": {}}
    for sec, rows in results.items():
        data["sections"][sec] = {"machine": mach, "quick": QUICK, "elapsed_s": round(elapsed, 1),
                                 "rows": rows}
    LATEST.write_text(json.dumps(data, indent=1, default=float) + "\n")
    order = [s for s in SECTIONS if s in data["sections"]]
    return ({s: data["sections"][s]["rows"] for s in order},
            {s: data["sections"][s] for s in order})


def update_readme(text: str) -> None:
    path = HERE / "README.md"
    old = path.read_text() if path.exists() else "# Benchmarks\n"
    start = old.find("## Latest figures")
    if start < 0:
        new = old.rstrip() + "\n\n## Latest figures\n\n" + text
    else:
        end = old.find("\n## ", start + 5)
        tail = old[end:] if end >= 0 else ""
        new = old[:start] + "## Latest figures\n\n" + text + tail
    path.write_text(new)


def main(argv=None) -> int:
    global QUICK
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--json", action="store_true", help="print one JSON object (only JSON on stdout)")
    ap.add_argument("--only", choices=sorted(SECTIONS), action="append", metavar="SECTION",
                    help=f"run only this section (repeatable): {', '.join(SECTIONS)}")
    ap.add_argument("--quick", action="store_true", help="shorter runs and fewer repeats")
    ap.add_argument("--markdown", action="store_true", help="print the README table")
    ap.add_argument("--update-readme", action="store_true",
                    help="merge these sections into benchmarks/latest.json and write the table "
                         "into benchmarks/README.md (## Latest figures)")
    args = ap.parse_args(argv)
    QUICK = args.quick
    t0 = time.perf_counter()
    mach = machine()
    print(f"machine: {mach}", file=sys.stderr)
    results: dict[str, list[dict]] = {}
    for name in args.only or SECTIONS:
        print(f"running {name} ...", file=sys.stderr)
        ts = time.perf_counter()
        try:
            results[name] = SECTIONS[name]()
        except Exception as exc:      # one broken section must not hide the others
            results[name] = [row(f"{name}: failed", None, "", note=f"{type(exc).__name__}: {exc}")]
        print(f"  {name}: {time.perf_counter() - ts:.0f} s", file=sys.stderr)
    elapsed = time.perf_counter() - t0
    md = markdown(results, mach, elapsed)
    if args.update_readme:
        merged, runs = merge_latest(results, mach, elapsed)
        update_readme(markdown(merged, mach, elapsed, runs))
    if args.json:
        print(json.dumps({"machine": mach, "quick": QUICK, "elapsed_s": round(elapsed, 1),
                          "results": results}, default=float))
        return 0
    if args.markdown:
        print(md)
        return 0
    print(f"machine: {mach['cpu']}, {mach['cores']} cores, Python {mach['python']}, numpy "
          f"{mach['numpy']}; load {mach['load']}, idle CPUs {mach['idle_cpus']}")
    for name, rows in results.items():
        print(f"\n[{name}]")
        for r in rows:
            v = fmt(r["value"])
            t = target_text(r)
            met = "" if r["ok"] is None else ("  ok" if r["ok"] else "  MISS")
            print(f"  {r['name']:<78} {v:>10} {r['unit']:<8} {t:<14}{met}"
                  + (f"   ({r['note']})" if r["note"] else ""))
    print(f"\n({elapsed:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
