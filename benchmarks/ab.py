"""Interleaved A/B of the fast co-simulation: two checkouts, the same flight, second by second.

    git worktree add /tmp/base main~3                    # the code to compare against
    python benchmarks/ab.py /tmp/base . --n 100 --workers 2 --rounds 12

This machine's speed drifts by 20-30 % within minutes (other sessions share it), so two
benchmark runs made a few minutes apart can differ more than the change being measured.
Here both checkouts build the same co-simulation (``bench_cosim.build``: N vehicles,
full MAVLink traffic), fly the same warm-up, and then take turns: each runs ``--chunk``
simulated seconds of the same flight while the other waits, alternating which goes
first. Both see the same minutes of the machine, and the ratio of each round (B / A)
cancels most of the drift. It prints the medians of CPU time per vehicle and simulated
second, the real-time factors, and the per-round ratios.
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import time
from pathlib import Path


def _worker(root: str, n: int, workers: int, warmup: float) -> None:
    """Build and warm up a co-simulation from ``root``; then, for each line on stdin
    (a duration), run it and print ``cpu_s wall_s``."""
    sys.path.insert(0, root)
    sys.path.insert(0, str(Path(root) / "benchmarks"))
    import bench_cosim

    try:
        from mavform.sim.cosim import CoSim
        from mavform.sim.parallel import ParallelCoSim
    except ImportError:          # a checkout before the subpackage layout
        from mavform.cosim import CoSim
        from mavform.parallel import ParallelCoSim
    try:                         # a checkout before the firmware step was written once
        from sitl.fast import speed_up_world
    except ImportError:
        speed_up_world = None

    world, cfgs = bench_cosim.build(n, 0)
    if workers > 1:
        sim = ParallelCoSim(world, cfgs, workers=workers, commander_period=0.2)

        def cpu() -> float:
            return sum(sim.stats["cpu_s"])
    else:
        if speed_up_world is not None:
            speed_up_world(world)
        sim = CoSim(world, cfgs, commander_period=0.2)
        cpu = time.process_time
    try:
        sim.run(warmup, stop_when_done=False)
        print("ready", flush=True)
        for line in sys.stdin:
            c0, w0 = cpu(), time.perf_counter()
            sim.run(float(line), stop_when_done=False)
            print(cpu() - c0, time.perf_counter() - w0, flush=True)
    finally:
        if workers > 1:
            sim.close()


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("a", help="checkout A (the reference), a folder with mavform/ and sitl/")
    ap.add_argument("b", help="checkout B (the change)")
    ap.add_argument("--n", type=int, default=100, help="vehicles (default 100)")
    ap.add_argument("--workers", type=int, default=1, help="processes per co-simulation")
    ap.add_argument("--rounds", type=int, default=12)
    ap.add_argument("--chunk", type=float, default=1.0, help="simulated s per turn")
    ap.add_argument("--warmup", type=float, default=6.0, help="simulated s before timing")
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.worker:
        _worker(a.a, a.n, a.workers, a.warmup)
        return 0
    roots = [str(Path(r).resolve()) for r in (a.a, a.b)]
    for r in roots:
        if not (Path(r) / "mavform").is_dir() or not (Path(r) / "sitl").is_dir():
            ap.error(f"{r}: not a mavform checkout (no mavform/ and sitl/ folders)")
    if a.n < 1 or a.workers < 1 or a.rounds < 1 or not a.chunk > 0:
        ap.error("--n, --workers, --rounds must be >= 1 and --chunk > 0")
    cmd = [sys.executable, str(Path(__file__).resolve()), "--worker", "--n", str(a.n),
           "--workers", str(a.workers), "--warmup", str(a.warmup)]
    procs = [subprocess.Popen([*cmd, r, r], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                              text=True, cwd=r) for r in roots]
    try:
        for r, p in zip(roots, procs):
            if p.stdout.readline().strip() != "ready":
                print(f"error: the co-simulation of {r} did not start", file=sys.stderr)
                return 1
        cpu: list[list[float]] = [[], []]
        wall: list[list[float]] = [[], []]
        for i in range(a.rounds):
            for k in ((0, 1) if i % 2 == 0 else (1, 0)):
                procs[k].stdin.write(f"{a.chunk}\n")
                procs[k].stdin.flush()
                c, w = map(float, procs[k].stdout.readline().split())
                cpu[k].append(c)
                wall[k].append(w)
            print(f"  round {i + 1}/{a.rounds}: B/A CPU {cpu[1][-1] / cpu[0][-1]:.3f}",
                  file=sys.stderr)
    finally:
        for p in procs:
            if p.stdin:
                p.stdin.close()
            p.wait()
    ms = [statistics.median(c) / (a.n * a.chunk) * 1e3 for c in cpu]
    rtf = [a.chunk / statistics.median(w) for w in wall]
    rc = [y / x for x, y in zip(*cpu)]
    rw = [y / x for x, y in zip(*wall)]
    print(f"N={a.n} workers={a.workers}, {a.rounds} rounds of {a.chunk:g} s")
    for name, r, m, f in zip("AB", roots, ms, rtf):
        print(f"  {name}: {m:6.2f} ms CPU per vehicle-second, x{f:.2f} real time  ({r})")
    print(f"  B/A per round: CPU median {statistics.median(rc):.3f} "
          f"(min {min(rc):.3f}, max {max(rc):.3f}); wall median {statistics.median(rw):.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
