"""The companion's 1 kHz loop against `mavform sitl`: timing and flight figures.

    python benchmarks/bench_companion.py                     # both outputs, 20 s each, table
    python benchmarks/bench_companion.py --json
    python benchmarks/bench_companion.py --fifo 50 --cpu 1   # real-time priority (root)
    python benchmarks/bench_companion.py --no-rt             # normal scheduling (default:
                                                             # SCHED_FIFO 50 when permitted)
    python benchmarks/bench_companion.py --micro             # only the per-tick cost

Two parts:

* **micro**: the cost of one tick of the companion's loop body, off-line
  (parse one ODOMETRY and one HIGHRES_IMU every other tick as the simulator sends
  them, predict, shape the reference, LQR, encode the command), per output form.
* **live**: ``mavform sitl`` (speed 1) and ``mavform companion --takeoff --hold
  0.5,-1,-1 --step 1,0,0`` as two real processes over UDP; the companion's JSON
  summary gives the loop's rate, lateness p50/p99/max and missed deadlines, the
  rates the link really carried, the state's age at each tick, the hover error
  and the step's settling time.

Targets for the loop (idle machine): mean rate >= 999 Hz, p99 lateness <= 200 us,
< 0.1 % missed. The machine is shared: the load average is printed with the figures.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))

TARGETS = {"mean_rate_hz": (999.0, "ge"), "lateness_p99_us": (200.0, "le"),
           "missed_fraction": (0.001, "le")}


def micro(n: int = 20000) -> dict:
    """Median-of-3 cost (us) of one loop tick, per output form."""
    os.environ.setdefault("MAVLINK20", "1")
    from pymavlink.dialects.v20 import common as m2

    from mavform.cli.companion import CompanionConfig, CompanionSession

    class Sink:
        def write(self, b):
            pass

    class Conn:
        def __init__(self):
            self.q = []
            self.mav = m2.MAVLink(Sink(), 1, 191)

        def recv(self, n):
            return self.q.pop() if self.q else b""

        def close(self):
            pass

    enc = m2.MAVLink(Sink(), 1, 1)
    nan21 = [math.nan] * 21
    out = {}
    for output in ("motors", "rates"):
        s = CompanionSession(CompanionConfig(quiet=True, output=output))
        s.conn = Conn()
        s.mav = s.conn.mav
        s.mav.robust_parsing = True
        s.target = 1
        s.pred.on_odometry(0.0, 0.0, 1, 1, (0.5, -1, -1), (1, 0, 0, 0), (0, 0, 0), (0, 0, 0))
        s.engaged, s.t_engaged = True, 0.0
        s.refm.set_target(0.0, (1.5, -1.0, -1.0))
        s.refm.engage(0.0, [0.5, -1.0, -1.0] + [0.0] * 9)
        odo = [m2.MAVLink_odometry_message(
            int(k * 2000), 1, 1, 0.5, -1.0, -1.0, (1, 0, 0, 0), 0, 0, 0, 0, 0, 0, nan21, nan21,
            0, 5, 0).pack(enc) for k in range(n // 2 + 1)]
        imu = [m2.MAVLink_highres_imu_message(
            int(k * 2000), 0, 0, -9.81, 0, 0, 0, 0.2, 0.0, 0.4, 1000, 0, 100, 25, 0x1FFF,
            0).pack(enc) for k in range(n // 2 + 1)]
        runs = []
        for _ in range(3):
            t0 = time.perf_counter()
            for k in range(n):
                t = k * 1e-3
                if k % 2 == 0:
                    s.conn.q = [imu[k // 2], odo[k // 2]]
                s._tick(k, t, t)
            runs.append((time.perf_counter() - t0) / n * 1e6)
        out[output] = round(sorted(runs)[1], 1)
    return out


def live(output: str, duration: float, extra: list[str]) -> dict:
    from mavform.testing.sitl import sitl

    with sitl(1, speed=1.0) as s:
        cmd = [sys.executable, "-m", "mavform", "companion", "--connect",
               f"udpin://127.0.0.1:{s['api']}", "--output", output, "--takeoff", "--hold",
               "0.5,-1,-1", "--step", "1,0,0", "--step-at", str(duration * 0.6), "--duration",
               str(duration), "--json", "--quiet", *extra]
        p = subprocess.run(cmd, capture_output=True, text=True, timeout=duration + 60, cwd=ROOT)
        if p.returncode != 0:
            raise SystemExit(f"companion failed ({p.returncode}): {p.stderr.strip()}")
        return json.loads(p.stdout)


def figures(summary: dict) -> dict:
    L, link = summary["loop"], summary["link"]
    segs = summary["flight"]["segments"]
    hover = segs[0] if segs else {}
    step = segs[1] if len(segs) > 1 else {}
    return {
        "mean_rate_hz": L["mean_rate_hz"], "lateness_p50_us": L["lateness_p50_us"],
        "lateness_p99_us": L["lateness_p99_us"], "lateness_max_us": L["lateness_max_us"],
        "missed": L["missed"], "missed_fraction": L["missed_fraction"],
        "step_p50_us": L["step_p50_us"], "step_p99_us": L["step_p99_us"],
        "send_rate_hz": link["send_rate_hz"], "state_rate_hz": link["state_rate_hz"],
        "imu_rate_hz": link["imu_rate_hz"], "state_age_p50_ms": link["state_age_p50_ms"],
        "state_age_p99_ms": link["state_age_p99_ms"],
        "hover_rms_cm": None if "rms_m" not in hover else round(hover["rms_m"] * 100, 2),
        "hover_max_cm": None if "max_m" not in hover else round(hover["max_m"] * 100, 2),
        "step_settle_s": step.get("settle_s"),
        "step_rms_after_settle_cm": None if "rms_m" not in step else round(step["rms_m"] * 100, 2),
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--duration", type=float, default=20.0, help="seconds of control per run")
    ap.add_argument("--outputs", default="motors,rates")
    ap.add_argument("--fifo", type=int, help="SCHED_FIFO priority for the companion's loop")
    ap.add_argument("--cpu", help="pin the companion's loop to these CPUs")
    ap.add_argument("--no-rt", action="store_true",
                    help="the companion's --no-rt: normal scheduling, not pinned")
    ap.add_argument("--busy-wait", type=float, metavar="US",
                    help="the companion's --busy-wait: spin before each deadline (us)")
    ap.add_argument("--micro", action="store_true", help="only the per-tick cost")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args()
    extra = []
    if a.fifo is not None:
        extra += ["--fifo", str(a.fifo)]
    if a.cpu:
        extra += ["--cpu", a.cpu]
    if a.no_rt:
        extra += ["--no-rt"]
    if a.busy_wait is not None:
        extra += ["--busy-wait", str(a.busy_wait)]
    res = {"machine": f"{platform.machine()}, {os.cpu_count()} CPUs, Python "
                      f"{platform.python_version()}",
           "load_before": round(os.getloadavg()[0], 2), "micro_tick_us": micro(),
           "live": {}, "options": " ".join(extra) or "none"}
    if not a.micro:
        for output in a.outputs.split(","):
            res["live"][output] = figures(live(output, a.duration, extra))
    res["load_after"] = round(os.getloadavg()[0], 2)
    if a.json:
        print(json.dumps(res))
        return 0
    print(f"{res['machine']}; load {res['load_before']} -> {res['load_after']}; "
          f"loop options: {res['options']}")
    print(f"micro: one tick {res['micro_tick_us']['motors']} us (motors), "
          f"{res['micro_tick_us']['rates']} us (rates)")
    if res["live"]:
        outs = list(res["live"])
        print("\n| figure | " + " | ".join(outs) + " | target |")
        print("|---|" + "---|" * len(outs) + "---|")
        for key in next(iter(res["live"].values())):
            vals = []
            for o in outs:
                v = res["live"][o][key]
                vals.append("-" if v is None else (f"{v:.4g}" if isinstance(v, float) else str(v)))
            tgt = ""
            if key in TARGETS:
                bound, how = TARGETS[key]
                vals_k = [res["live"][o][key] for o in outs]
                ok = all(v is not None and (v >= bound if how == "ge" else v <= bound)
                         for v in vals_k)
                tgt = f"{'>=' if how == 'ge' else '<='} {bound:g} {'ok' if ok else 'MISSED'}"
            print(f"| {key} | " + " | ".join(vals) + f" | {tgt} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
