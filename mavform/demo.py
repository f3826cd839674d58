"""The paper's experiment end to end in the fast co-simulation (``mavform demo``).

Two (or more) simulated PX4-like vehicles with MOCAP-only position (external
vision), one ground station each, the leader on a plan and the followers on the
leader + offset, every message through pymavlink and every MOCAP frame through
the in-process bus. The flight log, the figures and the numbers land in one folder.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

from .analysis import analyse_folder
from .cosim import CoSim
from .flightlog import VehicleLogWriter, write_manifest
from .formation import start_positions, station_configs, v_fleet
from .model import QuadParams
from .plans import load_fleet, load_plan

PAPER = {"hover": {"follower_std_m": 0.1723}, "box": {"follower_std_m": 0.5824}}


@dataclass
class DemoOptions:
    plan: str = "box"
    fleet: str | None = None
    vehicles: int = 2
    duration: float | None = None
    integral: bool = False
    mass_error: float = 0.0
    seed: int = 0
    out: str = "mavform-demo"
    plots: bool = True
    mocap_dropout: float = 0.0
    params: dict = field(default_factory=dict)


def build(opts: DemoOptions):
    """(fleet, world, station configs) for the options; raises ValueError on bad input."""
    from sitl.vehicle import VehicleConfig
    from sitl.world import MocapConfig, World, WorldConfig

    if opts.fleet:
        fleet = load_fleet(opts.fleet)
    else:
        fleet = v_fleet(opts.vehicles, load_plan(opts.plan))
    from .planning import preflight_fleet

    problems = preflight_fleet(fleet)
    if problems:
        raise ValueError(f"preflight check failed: {problems[0]}"
                         + (f" (and {len(problems) - 1} more)" if len(problems) > 1 else ""))
    if not -0.5 < opts.mass_error < 1.0:
        raise ValueError(f"mass error must be in (-0.5, 1), got {opts.mass_error}")
    starts = start_positions(fleet)
    model = QuadParams()
    params = dict(opts.params)
    if opts.integral:
        params["MFM_CTRL_INT"] = 1
    vcs = []
    for v in sorted(fleet.vehicles, key=lambda v: v.system_id):
        true = None
        if opts.mass_error and not v.is_leader:
            true = model.with_(m=model.m * (1.0 + opts.mass_error))
        vcs.append(VehicleConfig(sysid=v.system_id, start=starts[v.name], vision="external",
                                 model=model, true_params=true, params=dict(params)))
    bodies = {v.system_id: v.body for v in fleet.vehicles}
    if sorted(bodies.values()) != list(range(1, len(bodies) + 1)) or \
            any(bodies[s] != s for s in bodies):
        raise ValueError("the simulator's MOCAP numbers rigid bodies by system id (body i = sysid i)")
    world = World(WorldConfig(n=len(vcs), seed=opts.seed, vision="external", vehicles=vcs,
                              mocap=MocapConfig(dropout=opts.mocap_dropout), links=("api",)))
    return fleet, world, station_configs(fleet)


def run_demo(opts: DemoOptions, progress: Callable[[float, float], None] | None = None) -> dict:
    """Fly, log, analyse and draw; returns the results dictionary."""
    fleet, world, cfgs = build(opts)
    out = Path(opts.out)
    out.mkdir(parents=True, exist_ok=True)
    plan_s = max(p.duration if hasattr(p, "duration") else 0.0 for p in fleet.plans.values()) \
        if fleet.plans else 0.0
    if not plan_s:
        from .planning import WaypointPlanner

        plan_s = max(WaypointPlanner(p).duration for p in fleet.plans.values())
    limit = opts.duration if opts.duration is not None else plan_s + 30.0
    if not limit > 0:
        raise ValueError(f"duration must be > 0 s, got {limit}")
    logs = {}

    def log_factory(name):
        logs[name] = VehicleLogWriter(out, name)
        return logs[name]

    sim = CoSim(world, cfgs, log_factory=log_factory)
    manifest = {
        "source": "sim", "created": time.strftime("%Y-%m-%dT%H:%M:%S"),
        "fleet": fleet.name, "plan": opts.plan if not opts.fleet else None, "seed": opts.seed,
        "integral": opts.integral, "mass_error": opts.mass_error,
        "mocap": {"rate_hz": world.cfg.mocap.rate_hz, "latency_s": world.cfg.mocap.latency,
                  "pos_noise_m": world.cfg.mocap.pos_noise},
        "vehicles": [
            {"name": c.name, "role": c.role, "sysid": c.sysid, "body": c.own_body,
             "leader": getattr(c, "leader_name", None), "offset": list(c.offset),
             "offset_frame": c.offset_frame, "csv": f"{c.name}.csv",
             "events": f"{c.name}-events.csv"} for c in cfgs],
    }
    write_manifest(out, manifest)
    wall0 = time.perf_counter()
    try:
        sim.run(limit, progress=(lambda t: progress(t, limit)) if progress else None)
    finally:
        for lg in logs.values():
            lg.close()
    wall = time.perf_counter() - wall0
    res = analyse_folder(out)
    summary = dict(res.summary)
    world_min = world.summary()["min_separation_m"]
    summary.update({
        "collisions": len(world.crashes),
        "min_separation_m": min(x for x in (summary["min_separation_m"], world_min or math.inf)
                                if x is not None and not math.isnan(x)),
        "sim_s": round(world.t, 3),
        "wall_s": round(wall, 3),
        "realtime_factor": round(world.t / wall, 2) if wall > 0 else None,
        "vehicles": len(world.vehicles),
        "all_landed": all(v.landed and not v.armed for v in world.vehicles),
        "stations": {gs.cfg.name: gs.phase for gs in sim.stations},
        "out": str(out),
    })
    if opts.plan in PAPER and not opts.fleet:
        summary["paper_follower_std_m"] = PAPER[opts.plan]["follower_std_m"]
    figures = []
    if opts.plots:
        from .plots import write_figures

        figures = [str(p) for p in write_figures(res, out, title=opts.plan)]
    summary["figures"] = figures
    (out / "results.json").write_text(json.dumps({"summary": summary,
                                                  "per_vehicle": res.per_vehicle}, indent=2,
                                                 default=float) + "\n")
    return summary
