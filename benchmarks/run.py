"""Measure every speed figure of the project and print it beside its target.

    python benchmarks/run.py            # table
    python benchmarks/run.py --json     # one JSON object
    python benchmarks/run.py --only core

Figures are medians of several repeats (the machines are shared and noisy).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from mavform.control import LQRController, Reference, design_gains  # noqa: E402
from mavform.model import QuadParams  # noqa: E402
from sitl.dynamics import Quad, QuadBatch  # noqa: E402

P = QuadParams()


def median_time(fn, n_inner: int, repeats: int = 7) -> float:
    """Median over ``repeats`` of the time per call (s) of ``fn`` run ``n_inner`` times."""
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn(n_inner)
        times.append((time.perf_counter() - t0) / n_inner)
    return statistics.median(times)


def bench_core() -> list[dict]:
    rows = []
    q = Quad(P)
    q.set_hover((0.5, 0.5, -1.0))
    s = [P.hover_sigma] * 4

    def phys(n):
        for _ in range(n):
            q.step(s)

    rows.append({"name": "physics step, single vehicle (plain floats)",
                 "value": median_time(phys, 2000) * 1e6, "unit": "us", "target": 15.0, "le": True})
    for n in (1, 10, 100, 1000):
        b = QuadBatch(n, P, positions=[[0.5, 0.5, -1.0]] * n)
        b.sigma[:] = P.hover_sigma
        cmd = b.sigma.copy()

        def bat(k, b=b, cmd=cmd):
            for _ in range(k):
                b.step(cmd)

        per = median_time(bat, 200 if n < 1000 else 50) / n
        rows.append({"name": f"physics step, batched N={n}, per vehicle", "value": per * 1e6,
                     "unit": "us", "target": 1.0 if n == 1000 else None, "le": True})
    c = LQRController(design_gains(P))
    ref = Reference(pos=(0.5, 0.5, -1.0))
    x = q.state

    def ctrl(n):
        for _ in range(n):
            c.step(x, ref)

    rows.append({"name": "controller step (LQR + mixer)", "value": median_time(ctrl, 5000) * 1e6,
                 "unit": "us", "target": 10.0, "le": True})
    ci = LQRController(design_gains(P, integral=True))

    def ctrl_i(n):
        for _ in range(n):
            ci.step(x, ref)

    rows.append({"name": "controller step with integral action", "value": median_time(ctrl_i, 5000) * 1e6,
                 "unit": "us", "target": 10.0, "le": True})
    # 60 s closed-loop single-vehicle hover on the true state.
    from sitl.closedloop import fly

    def hover60(_):
        qq = Quad(P)
        qq.set_hover((0.5, 0.5, -1.0))
        fly(LQRController(design_gains(P)), qq, ref, 60.0, record_every=1000)

    wall = median_time(hover60, 1, repeats=3)
    rows.append({"name": "closed-loop hover, real-time factor (60 s, 1 kHz)", "value": 60.0 / wall,
                 "unit": "x", "target": None, "le": False})
    return rows


SECTIONS = {"core": bench_core}


def machine() -> dict:
    return {"python": platform.python_version(), "machine": platform.machine(),
            "processor": platform.processor() or platform.machine(), "cpus": os.cpu_count(),
            "date": time.strftime("%Y-%m-%d")}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    ap.add_argument("--only", choices=sorted(SECTIONS), action="append", help="run only these sections")
    args = ap.parse_args(argv)
    results = {}
    for name in args.only or SECTIONS:
        print(f"running {name} ...", file=sys.stderr)
        results[name] = SECTIONS[name]()
    if args.json:
        print(json.dumps({"machine": machine(), "results": results}))
        return 0
    print(f"machine: {machine()}")
    for name, rows in results.items():
        print(f"\n[{name}]")
        for r in rows:
            tgt = ""
            if r["target"] is not None:
                ok = r["value"] <= r["target"] if r["le"] else r["value"] >= r["target"]
                tgt = f"  target {'<=' if r['le'] else '>='} {r['target']:g} {r['unit']}  {'ok' if ok else 'MISS'}"
            v = r["value"]
            print(f"  {r['name']:<58} {v:10.2f} {r['unit']}{tgt}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
