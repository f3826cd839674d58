"""Real-time factor of the fast co-simulation for N vehicles with full MAVLink traffic.

    python benchmarks/bench_cosim.py                       # N = 1, 2, 10, 100; table
    python benchmarks/bench_cosim.py --n 10 --workers 1,2  # one N, both paths
    python benchmarks/bench_cosim.py --json

The fleet is the paper's pair replicated on a grid: leader k flies the paper's box
(1 m x 1 m, 1.0 to 1.5 m high) around its own grid cell, its follower keeps 1 m
behind; a lone leader when N is odd. Everything the demo runs is on: one ground
station per vehicle (MOCAP frames in over the in-process bus at 50 Hz, vision and
setpoints out, telemetry in, all encoded and decoded by pymavlink), the fleet
commander's heartbeat, the vehicles' PX4-like autopilots, estimators and 1 kHz
LQR on the simulated IMU and MOCAP. Each station treats its partner as "the
obstacle" (the paper's body mapping), so a station's work does not grow with N.

The figure is simulated seconds per wall second over a window of steady formation
flight (after ``--warmup`` s: takeoff done), the median of ``--repeats`` runs;
``cpu_ms_per_vehicle_s`` is the CPU time (all processes) per vehicle and simulated
second, which shows how the cost grows with N.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from mavform.station.plans import BOX_CORNERS, Box, Fleet, Plan, VehicleSpec, Waypoint

TARGETS = {1: 50.0, 10: 5.0, 100: 1.0}      # issue 3 and issue 6 (real-time factor)
PAIR_DX, PAIR_DY = 3.0, 2.0                  # grid pitch of the pairs (m)


def pair_fleet(n: int, cols: int = 10) -> Fleet:
    """``n`` vehicles: leaders on the box around their cell, followers 1 m behind."""
    vehicles, plans = [], {}
    pairs = (n + 1) // 2
    cells = []
    for p in range(pairs):
        r, c = divmod(p, cols)
        cells.append((1.0 + PAIR_DX * r, PAIR_DY * c))
    xs = [x for x, _ in cells]
    ys = [y for _, y in cells]
    volume = Box((min(xs) - 2.5, min(ys) - 1.5, -3.0), (max(xs) + 2.0, max(ys) + 2.5, 0.0))
    fence = volume.inset(0.25, floor=False)
    sysid = 1
    for p, (x, y) in enumerate(cells):
        lead = f"L{p}"
        wps = tuple(Waypoint((x + cx, y + cy, cz)) for cx, cy, cz in BOX_CORNERS)
        wps += (Waypoint((x, y, -1.0), hold=0.0),)
        plans[lead] = Plan(waypoints=wps, name="box", hold=3.0, geofence=fence,
                           capture_volume=volume, source=f"<bench:{lead}>")
        vehicles.append(VehicleSpec(name=lead, system_id=sysid, body=sysid, role="leader",
                                    start=(x, y, 0.0)))
        sysid += 1
        if sysid <= n:
            vehicles.append(VehicleSpec(name=f"F{p}", system_id=sysid, body=sysid,
                                        role="follower", follows=lead, offset=(-1.0, 0.0, 0.0),
                                        start=(x - 1.0, y, 0.0)))
            sysid += 1
    return Fleet(vehicles=tuple(vehicles), plans=plans, name=f"pairs{n}", geofence=fence,
                 capture_volume=volume, source=f"<bench:pairs{n}>")


def build(n: int, seed: int = 0):
    """(world, station configs) of :func:`pair_fleet` as ``mavform demo`` builds its
    world: MOCAP-only vehicles, the api link only, dead-man heartbeat on the bus."""
    from dataclasses import replace

    from mavform.core.model import QuadParams
    from mavform.station.formation import start_positions, station_configs
    from sitl.commander.vehicle import VehicleConfig
    from sitl.world import MocapConfig, World, WorldConfig

    fleet = pair_fleet(n)
    starts = start_positions(fleet)
    model = QuadParams()
    vcs = [VehicleConfig(sysid=v.system_id, start=starts[v.name], vision="external", model=model)
           for v in sorted(fleet.vehicles, key=lambda v: v.system_id)]
    vol = fleet.volume
    world = World(WorldConfig(n=n, seed=seed, vision="external", vehicles=vcs,
                              mocap=MocapConfig(volume=tuple(zip(vol.lo, vol.hi))),
                              links=("api",)))
    cfgs = station_configs(fleet, bus_timeout=1.0)
    partner = {}
    for v in fleet.vehicles:
        if not v.is_leader:
            lead = fleet.vehicle(v.follows)
            partner[v.body], partner[lead.body] = lead.body, v.body
    cfgs = [replace(c, other_bodies=(partner[c.own_body],) if c.own_body in partner else ())
            for c in cfgs]
    return world, cfgs


def measure(n: int, workers: int = 1, warmup: float = 6.0, window: float = 5.0,
            seed: int = 0) -> dict:
    """One run: real-time factor and CPU per vehicle over ``window`` s after ``warmup`` s."""
    from mavform.sim.cosim import CoSim
    from mavform.sim.parallel import ParallelCoSim

    world, cfgs = build(n, seed)
    if workers > 1:
        sim = ParallelCoSim(world, cfgs, workers=workers, commander_period=0.2)
    else:
        sim = CoSim(world, cfgs, commander_period=0.2)
    def cpu_now() -> float:
        return sum(sim.stats["cpu_s"]) if workers > 1 else time.process_time()

    try:
        sim.run(warmup, stop_when_done=False)
        c0, w0 = cpu_now(), time.perf_counter()
        sim.run(window, stop_when_done=False)
        wall = time.perf_counter() - w0
        cpu = cpu_now() - c0
        phases = [gs.phase for gs in sim.stations]
    finally:
        if workers > 1:
            sim.close()
    return {"n": n, "workers": workers, "sim_s": window, "wall_s": wall, "rtf": window / wall,
            "cpu_ms_per_vehicle_s": cpu / (n * window) * 1e3,
            "flying": sum(p == "mission" for p in phases), "crashes": len(world.crashes)}


def run(ns=(1, 2, 10, 100), workers=(1, 2), repeats: int = 3, warmup: float = 6.0,
        window: float = 5.0) -> list[dict]:
    rows = []
    for n in ns:
        for w in workers:
            if w > n:
                continue
            runs = [measure(n, w, warmup, window) for _ in range(repeats)]
            med = {k: statistics.median(r[k] for r in runs)
                   for k in ("rtf", "wall_s", "cpu_ms_per_vehicle_s")}
            rows.append({**runs[0], **med, "runs": [round(r["rtf"], 3) for r in runs],
                         "target": TARGETS.get(n)})
            print(f"  N={n:3d} workers={w}: x{med['rtf']:.2f} real time "
                  f"({med['cpu_ms_per_vehicle_s']:.1f} ms CPU per vehicle-second; "
                  f"{runs[0]['flying']}/{n} in formation)", file=sys.stderr)
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", default="1,2,10,100", help="vehicle counts, comma-separated")
    ap.add_argument("--workers", default="1,2", help="worker processes to try, comma-separated")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--warmup", type=float, default=6.0, help="simulated s before timing")
    ap.add_argument("--window", type=float, default=5.0, help="simulated s timed")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)
    rows = run([int(x) for x in a.n.split(",")], [int(x) for x in a.workers.split(",")],
               a.repeats, a.warmup, a.window)
    if a.json:
        print(json.dumps({"load": os.getloadavg(), "rows": rows}))
    else:
        for r in rows:
            t = f"  target >= {r['target']:g}" if r["target"] else ""
            print(f"N={r['n']:3d} workers={r['workers']}  x{r['rtf']:6.2f}  "
                  f"{r['cpu_ms_per_vehicle_s']:6.1f} ms CPU/vehicle-s{t}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
