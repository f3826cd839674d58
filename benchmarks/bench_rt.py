"""Timing of the 1 kHz real-time loop (mavform.core.rt.RealTimeLoop) on this machine.

    python benchmarks/bench_rt.py                  # 3 runs of 10 s, median, table
    python benchmarks/bench_rt.py --json           # the same as one JSON object
    python benchmarks/bench_rt.py --no-rt          # normal scheduling, not pinned
    python benchmarks/bench_rt.py --fifo 50 --cpu 1
    python benchmarks/bench_rt.py --sweep 0,100,200,300,500 --duration 5

The step is a calibrated ~20 us of plain-float arithmetic (about the cost of
the LQR controller plus one physics step); ``--step closedloop`` runs the real
controller and dynamics instead. The loop runs as ``mavform companion``'s does:
SCHED_FIFO 50 pinned to the last CPU when permitted, else normal scheduling
(``mavform.core.rt.AUTO``); ``--no-rt`` measures normal scheduling. Each figure is the median over the runs (the
machine is shared and noisy). Targets (idle machine): mean rate >= 999 Hz,
p99 lateness <= 200 us, missed deadlines < 0.1 %.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from mavform.core.rt import AUTO, DEFAULT_BUSY_WAIT_S, RealTimeLoop, describe_realtime  # noqa: E402

TARGETS = {  # figure -> (bound, "ge" | "le" | "lt")
    "mean_rate_hz": (999.0, "ge"),
    "lateness_p99_us": (200.0, "le"),
    "missed_fraction": (0.001, "lt"),
}


def meets(value, key: str) -> bool:
    b, how = TARGETS[key]
    if value is None:
        return False
    return value >= b if how == "ge" else value <= b if how == "le" else value < b
FIGURES = ["ticks", "missed", "missed_fraction", "mean_rate_hz", "lateness_mean_us",
           "lateness_p50_us", "lateness_p99_us", "lateness_max_us", "behind_max_us", "step_p50_us",
           "step_p99_us", "step_max_us"]


def _work(n: int) -> float:
    x = 0.1
    for _ in range(n):
        x = x * 0.999 + 0.001
    return x


def make_dummy_step(cost_us: float):
    """A step of ~``cost_us`` of plain-float work (median over calibration calls)."""
    n = 100
    while True:  # calibrate: iterations per microsecond
        t0 = time.perf_counter_ns()
        _work(n)
        dt = time.perf_counter_ns() - t0
        if dt > 2_000_000:
            break
        n *= 2
    per_us = n / (dt / 1e3)
    iters = max(1, round(cost_us * per_us))
    samples = []
    for _ in range(200):
        t0 = time.perf_counter_ns()
        _work(iters)
        samples.append((time.perf_counter_ns() - t0) / 1e3)
    iters = max(1, round(iters * cost_us / statistics.median(samples)))

    def step(k: int, t_deadline: float, t_actual: float, _n=iters) -> None:
        _work(_n)

    return step


def make_closedloop_step():
    """One LQR controller step plus one 1 ms physics step of a hovering quad."""
    from mavform.core.model import QuadParams
    from mavform.flight.control import LQRController, Reference, design_gains
    from sitl.dynamics import Quad

    p = QuadParams()
    quad = Quad(p)
    quad.set_hover((0.5, 0.5, -1.0))
    ctrl = LQRController(design_gains(p))
    ref = Reference(pos=(0.5, 0.5, -1.0))
    sigma_of = ctrl.mixer.sigma_of

    def step(k: int, t_deadline: float, t_actual: float) -> None:
        quad.step(sigma_of(ctrl.step(quad.state, ref)), 0.001)

    return step


def machine_floor(duration: float, period_s: float, cpu: int | None) -> dict:
    """Spin on the clock (no sleep, no step) and count the stalls the machine imposes.

    A gap longer than a period between two consecutive clock reads is time the
    process was not running (preempted, or its vCPU descheduled by the host):
    no loop can meet a deadline inside one. This is the floor of the figures.
    """
    old = os.sched_getaffinity(0) if cpu is not None else None
    if cpu is not None:
        os.sched_setaffinity(0, [cpu])
    try:
        pc = time.perf_counter_ns
        limit = int(period_s * 1e9)
        stalls, worst, lost = 0, 0, 0
        t_end = pc() + int(duration * 1e9)
        prev = pc()
        while prev < t_end:
            t = pc()
            gap = t - prev
            if gap > worst:
                worst = gap
            if gap > limit:
                stalls += 1
                lost += gap // limit
            prev = t
    finally:
        if old is not None:
            os.sched_setaffinity(0, old)
    return {"duration_s": duration, "stalls_over_one_period": stalls,
            "periods_lost_fraction": lost * period_s / duration, "max_stall_us": worst / 1e3}


def run_once(args, step, busy_wait_s: float) -> dict:
    auto = None if args.no_rt else AUTO
    fifo = auto if args.fifo is None else (args.fifo or None)
    loop = RealTimeLoop(args.rate, busy_wait_s=busy_wait_s, disable_gc=not args.keep_gc,
                        cpus=auto if args.cpu is None else [args.cpu], fifo_priority=fifo)
    return loop.run(step, duration=args.duration).as_dict()


def median_of(runs: list[dict]) -> dict:
    out = dict(runs[0])
    for key in FIGURES:
        vals = [r[key] for r in runs if r[key] is not None]
        out[key] = statistics.median(vals) if vals else None
    out["runs"] = len(runs)
    out["per_run"] = {key: [r[key] for r in runs] for key in
                      ("mean_rate_hz", "lateness_p99_us", "lateness_max_us", "missed_fraction")}
    out["targets_met"] = all(meets(out[key], key) for key in TARGETS)
    return out


def table(res: dict) -> str:
    def tgt(key):
        if key not in TARGETS:
            return ""
        b, how = TARGETS[key]
        verdict = "ok" if meets(res[key], key) else "MISSED"
        if key == "missed_fraction":
            return f"< {100 * b:g} %  {verdict}"
        return f"{'>=' if how == 'ge' else '<='} {b:g}  {verdict}"

    def fmt(key):
        v = res[key]
        if v is None:
            return "-"
        if key == "missed_fraction":
            return f"{100 * v:.4f} %"
        if key in ("ticks", "missed"):
            return f"{v:.0f}"
        return f"{v:.1f}"

    names = {"ticks": "ticks", "missed": "missed deadlines", "missed_fraction": "missed",
             "mean_rate_hz": "mean rate (Hz)", "lateness_mean_us": "lateness mean (us)",
             "lateness_p50_us": "lateness p50 (us)", "lateness_p99_us": "lateness p99 (us)",
             "lateness_max_us": "lateness max (us)",
             "behind_max_us": "longest stall (us)", "step_p50_us": "step p50 (us)",
             "step_p99_us": "step p99 (us)", "step_max_us": "step max (us)"}
    head = f"figure (median of {res['runs']} x {res['duration_s_nominal']:g} s)"
    lines = [f"| {head} | value | target |", "|---|---|---|"]
    lines += [f"| {names[k]} | {fmt(k)} | {tgt(k)} |" for k in FIGURES]
    aff = res["affinity"]
    lines.append("")
    lines.append(f"busy-wait {res['busy_wait_us']:.0f} us, gc disabled: {res['gc_disabled']}, "
                 f"pinned: {'no' if aff is None else aff}, "
                 f"SCHED_FIFO: {res['fifo_priority'] or 'no'}, "
                 f"timer slack: {res['timer_slack_ns'] or 'unchanged'} ns, "
                 f"GIL switch interval: {res['switch_interval_us'] or 'unchanged'} us, "
                 f"step: {res['step']}; {describe_realtime(res)}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=10.0, help="seconds per run (default 10)")
    ap.add_argument("--runs", type=int, default=3, help="runs; figures are medians (default 3)")
    ap.add_argument("--rate", type=float, default=1000.0, help="loop rate, Hz (default 1000)")
    ap.add_argument("--step-us", type=float, default=20.0, help="dummy step cost, us (default 20)")
    ap.add_argument("--step", choices=["dummy", "closedloop"], default="dummy")
    ap.add_argument("--busy-wait-us", type=float, default=DEFAULT_BUSY_WAIT_S * 1e6)
    ap.add_argument("--sweep", help="comma-separated busy-wait values (us) to compare")
    ap.add_argument("--fifo", type=int, default=None,
                    help="SCHED_FIFO priority (needs root; default 50 when permitted; 0: none)")
    ap.add_argument("--cpu", type=int, default=None,
                    help="pin the loop to this CPU (default: the last one, with SCHED_FIFO)")
    ap.add_argument("--no-rt", action="store_true",
                    help="normal scheduling, not pinned (unless --fifo / --cpu)")
    ap.add_argument("--keep-gc", action="store_true", help="leave the garbage collector on")
    ap.add_argument("--floor", action="store_true",
                    help="first measure the machine's own stalls (a pure spin, one run)")
    ap.add_argument("--json", action="store_true", help="JSON on stdout only")
    args = ap.parse_args(argv)

    step = make_dummy_step(args.step_us) if args.step == "dummy" else make_closedloop_step()
    bws = [float(x) for x in args.sweep.split(",")] if args.sweep else [args.busy_wait_us]
    floor = None
    if args.floor:
        floor = machine_floor(args.duration, 1.0 / args.rate, args.cpu)
        print(f"machine floor: {floor['stalls_over_one_period']} stalls > 1 period in "
              f"{args.duration:g} s, max {floor['max_stall_us']:.0f} us", file=sys.stderr)
    results = []
    for bw in bws:
        runs = []
        for i in range(args.runs):
            r = run_once(args, step, bw * 1e-6)
            print(f"busy-wait {bw:.0f} us, run {i + 1}/{args.runs}: "
                  f"rate {r['mean_rate_hz']:.2f} Hz, lateness p99 {r['lateness_p99_us']:.1f} us,"
                  f" max {r['lateness_max_us']:.0f} us, missed {r['missed']}", file=sys.stderr)
            runs.append(r)
        res = median_of(runs)
        res["duration_s_nominal"] = args.duration
        res["step"] = f"dummy {args.step_us:g} us" if args.step == "dummy" else "closedloop"
        results.append(res)

    meta = {"machine": platform.machine(), "cpus": os.cpu_count(),
            "python": platform.python_version(), "load_avg_1min": os.getloadavg()[0],
            "date": time.strftime("%Y-%m-%d %H:%M"), "machine_floor": floor}
    if args.json:
        out = {"meta": meta, "results": results if args.sweep else results[0]}
        print(json.dumps(out, indent=2))
    else:
        print(f"{meta['machine']}, {meta['cpus']} CPUs, Python {meta['python']}, "
              f"load {meta['load_avg_1min']:.2f}, {meta['date']}\n")
        print("\n\n".join(table(r) for r in results))
        if floor is not None:
            print(f"\nmachine floor (pure spin, SCHED_OTHER, {floor['duration_s']:g} s"
                  f"{'' if args.cpu is None else f', CPU {args.cpu}'}): "
                  f"{floor['stalls_over_one_period']} stalls longer than a period, "
                  f"{100 * floor['periods_lost_fraction']:.3f} % of periods lost, "
                  f"max stall {floor['max_stall_us']:.0f} us")
    return 0


if __name__ == "__main__":
    sys.exit(main())
