"""Real-time mode of the simulator: does simulated time keep to wall time?

    python benchmarks/bench_sitl_rt.py                 # 2 vehicles, 60 s
    python benchmarks/bench_sitl_rt.py --duration 600  # the full 10 minutes of issue 3
    python benchmarks/bench_sitl_rt.py --json

Runs :class:`sitl.server.Server` (what ``mavform sitl`` runs) at speed 1 with its
UDP sockets on free loopback ports and every default MAVLink stream on both links
(nobody listening: the frames are still built, encoded and sent), the vehicles on
the floor. Once a second it records simulated time against ``time.monotonic()``.

Figures: the drift at the end, ``|t_sim - t_wall| / t_wall``; the worst lag of
simulated behind wall time during the run; and the drift rate from a straight-line
fit of (t_sim - t_wall) against t_wall, extrapolated to 10 minutes. The target of
issue 3 is 0.1 % over 10 minutes (0.6 s). A shorter run is extrapolated: the loop
steps to absolute deadlines, so a lag does not accumulate unless the CPU cannot
keep up at all, which the worst-lag figure shows.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

TARGET_DRIFT = 0.001          # fraction of wall time, over 10 minutes (issue 3)


def _free_base(n: int) -> int:
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))
    from mavform.testing.sitl import _free_block

    return _free_block(n)


def measure(n: int = 2, duration: float = 60.0) -> dict:
    from sitl.server import Ports, Server
    from sitl.world import World, WorldConfig

    world = World(WorldConfig(n=n, seed=0))
    ports = Ports(api_remote=_free_base(n), api_local=_free_base(n), gcs_remote=_free_base(1),
                  gcs_local=_free_base(n))
    server = Server(world, ports, speed=1.0)
    samples: list[tuple[float, float]] = []
    step0 = world.step
    nxt = [0.0]

    def step():
        step0()
        if world.t >= nxt[0]:
            samples.append((time.monotonic(), world.t))
            nxt[0] += 1.0

    world.step = step
    c0 = time.process_time()
    w0 = time.monotonic()
    try:
        server.run(duration)
    finally:
        server.close()
    wall = time.monotonic() - w0
    cpu = time.process_time() - c0
    tw0, ts0 = samples[0]
    xs = [tw - tw0 for tw, _ in samples]
    ys = [(ts - ts0) - (tw - tw0) for tw, ts in samples]      # sim minus wall (s)
    mx, my = sum(xs) / len(xs), sum(ys) / len(ys)
    sxx = sum((x - mx) ** 2 for x in xs) or 1.0
    slope = sum((x - mx) * (y - my) for x, y in zip(xs, ys)) / sxx
    end_drift = abs(world.t - wall) / wall
    return {"vehicles": n, "duration_s": duration, "wall_s": wall, "sim_s": world.t,
            "drift_end": end_drift, "drift_rate": slope,
            "drift_10min_s": abs(slope) * 600.0 + max(abs(y) for y in ys),
            "drift_10min": abs(slope) + max(abs(y) for y in ys) / 600.0,
            "worst_lag_ms": max(-min(ys), server.stats["max_lag_s"]) * 1e3,
            "cpu_fraction": cpu / wall, "tx": server.stats["tx"]}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--vehicles", type=int, default=2)
    ap.add_argument("--duration", type=float, default=60.0, help="seconds (wall = simulated)")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)
    res = measure(a.vehicles, a.duration)
    res["load"] = os.getloadavg()
    if a.json:
        print(json.dumps(res))
    else:
        for k, v in res.items():
            print(f"{k:16s} {v}")
        print(f"target: drift over 10 min <= {TARGET_DRIFT * 100:g} % -> "
              f"{'ok' if res['drift_10min'] <= TARGET_DRIFT else 'MISS'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
