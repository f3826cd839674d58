"""The paper's experiment end to end in the fast co-simulation (``mavform demo``).

Two (or more) simulated PX4-like vehicles with MOCAP-only position (external
vision), one ground station each, the leader on a plan and the followers on the
leader + offset, every message through pymavlink and every MOCAP frame through
the in-process bus. The flight log, the figures and the numbers land in one folder.

Safety (``docs/safety.md``): a fleet commander's heartbeat runs on the bus as every
station's dead-man timer (``deadman``), each vehicle has a geofence box 0.1 m
outside the fleet's (``vehicle_fence``), faults can be injected at set times
(``inject``, :mod:`mavform.sim.faults`) and MAVLink 2 signing turned on (``signing_key``).
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from mavform.analysis.metrics import analyse_folder
from mavform.core.flightlog import VehicleLogWriter, write_manifest
from mavform.core.model import QuadParams
from mavform.link import vehicle_failsafe
from mavform.sim.cosim import CoSim
from mavform.station.formation import start_positions, station_configs, v_fleet
from mavform.station.plans import Plan, load_plan
from sitl.disturbances import load_profile

PAPER = {"hover": {"follower_std_m": 0.1723}, "box": {"follower_std_m": 0.5824}}


@dataclass
class DemoOptions:
    plan: str = "box"
    profile: str | None = None                      # sitl.disturbances profile (None: ideal)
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
    inject: list = field(default_factory=list)     # fault texts (mavform.sim.faults)
    deadman: bool = True                            # fleet heartbeat + station bus_timeout
    bus_timeout: float = 1.0
    vehicle_fence: bool = True                      # vehicles' own geofence box
    signing_key: bytes | str | None = None          # 32 bytes, or a key file
    workers: int | None = None                      # processes; None = one per idle CPU
    station: dict = field(default_factory=dict)     # StationConfig overrides


def build(opts: DemoOptions):
    """(fleet, world, station configs) for the options; raises ValueError on bad input."""
    from sitl.commander.vehicle import VehicleConfig
    from sitl.world import MocapConfig, World, WorldConfig

    fleet, _ = _fleet(opts)
    from mavform.station.planning import preflight_fleet

    problems = preflight_fleet(fleet)
    if problems:
        raise ValueError(f"preflight check failed: {problems[0]}"
                         + (f" (and {len(problems) - 1} more)" if len(problems) > 1 else ""))
    if not -0.5 < opts.mass_error < 1.0:
        raise ValueError(f"mass error must be in (-0.5, 1), got {opts.mass_error}")
    starts = start_positions(fleet)
    model = QuadParams()
    world_kind = load_profile(opts.profile)
    params = dict(opts.params)
    if opts.integral:
        params["MFM_CTRL_INT"] = 1
    vcs = []
    for v in sorted(fleet.vehicles, key=lambda v: v.system_id):
        true = None
        if opts.mass_error and not v.is_leader:
            true = model.with_(m=model.m * (1.0 + opts.mass_error))
        fence = None
        if opts.vehicle_fence:
            f = fleet.fence
            # 0.1 m outside the fleet's fence; no floor face (the estimate of a vehicle
            # descending on its IMU may read below the floor: that is no breach).
            fence = tuple((f.lo[i] - 0.1, f.hi[i] + (0.1 if i < 2 else 1.0)) for i in range(3))
        vcs.append(VehicleConfig(**world_kind.vehicle(
            opts.seed, v.system_id, start=starts[v.name], vision="external", model=model,
            true_params=true, params=dict(params), geofence=fence)))
    bodies = {v.system_id: v.body for v in fleet.vehicles}
    if sorted(bodies.values()) != list(range(1, len(bodies) + 1)) or \
            any(bodies[s] != s for s in bodies):
        raise ValueError("the simulator's MOCAP numbers rigid bodies by system id (body i = sysid i)")
    mocap = MocapConfig(**world_kind.mocap())
    if opts.mocap_dropout:
        mocap.dropout = opts.mocap_dropout
    world = World(WorldConfig(n=len(vcs), seed=opts.seed, vision="external", vehicles=vcs,
                              mocap=mocap, links=("api",)))
    over = {**world_kind.station, **opts.station}
    if opts.deadman:
        over.setdefault("bus_timeout", opts.bus_timeout)
    return fleet, world, station_configs(fleet, **over)


def _fleet(opts: DemoOptions):
    """(fleet, fault texts from the fleet file)."""
    if opts.fleet:
        from mavform.sim.faults import load_fleet_with_faults

        return load_fleet_with_faults(opts.fleet)
    plan = opts.plan if isinstance(opts.plan, Plan) else load_plan(opts.plan)
    return v_fleet(opts.vehicles, plan), []


def _signing_key(key) -> bytes | None:
    if key is None or isinstance(key, bytes):
        return key
    from mavform.link import load_signing_key

    return load_signing_key(key)


def fault_specs(opts: DemoOptions) -> list:
    """The faults to inject: the fleet file's, then ``opts.inject`` (parsed)."""
    from mavform.sim.faults import parse_faults

    texts = list(_fleet(opts)[1]) if opts.fleet else []
    return parse_faults(texts + list(opts.inject))


def _manifest(opts: DemoOptions, fleet, world, cfgs, specs, key, radio, plan_name) -> dict:
    """The flight log's manifest of a demo flight (mavform.core.flightlog)."""
    return {
        "source": "sim", "created": time.strftime("%Y-%m-%dT%H:%M:%S"),
        "fleet": fleet.name, "plan": plan_name, "seed": opts.seed,
        "profile": load_profile(opts.profile).name,
        "faults": [str(s) for s in specs], "signing": key is not None,
        "radio": dataclasses.asdict(radio) if radio is not None else None,
        "integral": opts.integral, "mass_error": opts.mass_error,
        "geofence": fleet.fence.to_dict(), "capture_volume": fleet.volume.to_dict(),
        "mocap": {"rate_hz": world.cfg.mocap.rate_hz, "latency_s": world.cfg.mocap.latency,
                  "pos_noise_m": world.cfg.mocap.pos_noise},
        "vehicles": [
            {"name": c.name, "role": c.role, "sysid": c.sysid, "body": c.own_body,
             "leader": getattr(c, "leader_name", None), "offset": list(c.offset),
             "offset_frame": c.offset_frame, "csv": f"{c.name}.csv",
             **({"slots": c.slots.rows()} if getattr(c, "slots", None) is not None else {}),
             "events": f"{c.name}-events.csv"} for c in cfgs],
    }


def run_demo(opts: DemoOptions, progress: Callable[[float, float], None] | None = None,
             observe: Callable | None = None) -> dict:
    """Fly, log, analyse and draw; returns the results dictionary.

    ``observe(sim)``, if given, is called with the :class:`~mavform.sim.cosim.CoSim`
    before the flight and may return a hook ``f(t)`` called after every 1 ms step
    (tests measure with it).
    """
    fleet, world, cfgs = build(opts)
    specs = fault_specs(opts)
    key = _signing_key(opts.signing_key)
    out = Path(opts.out)
    out.mkdir(parents=True, exist_ok=True)
    plan_s = max(p.duration if hasattr(p, "duration") else 0.0 for p in fleet.plans.values()) \
        if fleet.plans else 0.0
    if not plan_s:
        from mavform.station.planning import WaypointPlanner

        plan_s = max(WaypointPlanner(p).duration for p in fleet.plans.values())
    limit = opts.duration if opts.duration is not None else plan_s + 30.0
    if not limit > 0:
        raise ValueError(f"duration must be > 0 s, got {limit}")
    logs = {}

    def log_factory(name):
        logs[name] = VehicleLogWriter(out, name)
        return logs[name]

    # The profile's radio (none: a perfect link), seeded by the run's seed and each
    # vehicle's system id; the link faults act in its queues.
    radio = radio_config(opts)
    kw = dict(commander_period=0.2 if opts.deadman else None, signing_key=key, radio=radio,
              radio_seed=opts.seed)
    if specs:
        # Fault injection reaches into every vehicle: it runs in one process.
        sim = CoSim(world, cfgs, log_factory=log_factory, **kw)
    else:
        from mavform.sim.parallel import make_cosim

        # One process per idle CPU (the shards run in lockstep); the flight is bit for bit
        # the same whatever the count (tests/test_parallel.py).
        sim = make_cosim(world, cfgs, log_factory=log_factory, workers=opts.workers, **kw)
    injector = None
    if specs:
        from mavform.sim.faults import FaultInjector

        injector = FaultInjector(specs, world, sim, seed=opts.seed)
    plan_name = None if opts.fleet else (opts.plan.name if isinstance(opts.plan, Plan)
                                         else opts.plan)
    write_manifest(out, _manifest(opts, fleet, world, cfgs, specs, key, radio, plan_name))
    hooks = injector.step if injector is not None else None
    watch = observe(sim) if observe is not None else None
    if watch is not None:
        if hooks is None:
            hooks = watch
        else:
            inj = hooks

            def hooks(t):
                inj(t)
                watch(t)
    wall0 = time.perf_counter()
    try:
        sim.run(limit, progress=(lambda t: progress(t, limit)) if progress else None,
                hooks=hooks)
    finally:
        for lg in logs.values():
            lg.close()
    wall = time.perf_counter() - wall0
    res = analyse_folder(out)
    summary = dict(res.summary)
    world_min = world.summary()["min_separation_m"]
    summary.update({
        "collisions": len(world.crashes),
        "crashes": world.summary()["crashes"],
        "min_separation_m": min(x for x in (summary["min_separation_m"], world_min or math.inf)
                                if x is not None and not math.isnan(x)),
        "sim_s": round(world.t, 3),
        "wall_s": round(wall, 3),
        "realtime_factor": round(world.t / wall, 2) if wall > 0 else None,
        "vehicles": len(world.vehicles),
        "all_landed": all(v.landed and not v.armed for v in world.vehicles),
        "stations": {gs.cfg.name: ("killed" if k in sim.dead and gs.cfg.name not in
                                   sim.station_errors else gs.phase)
                     for k, gs in enumerate(sim.stations)},
        "station_errors": dict(sim.station_errors),
        "faults": [{"t": round(t, 3), "fault": x} for t, x in
                   (injector.applied if injector is not None else [])],
        "failsafes": failsafe_events(sim),
        "radio": radio_summary(sim, cfgs),
        "out": str(out),
    })
    if plan_name in PAPER and not opts.fleet:
        summary["paper_follower_std_m"] = PAPER[plan_name]["follower_std_m"]
    figures = []
    if opts.plots:
        from mavform.analysis.plots import write_figures

        figures = [str(p) for p in write_figures(res, out, title=plan_name or fleet.name)]
    summary["figures"] = figures
    (out / "results.json").write_text(json.dumps({"summary": summary,
                                                  "per_vehicle": res.per_vehicle}, indent=2,
                                                 default=float) + "\n")
    return summary


#: The figures a multi-seed demo reports as a median and a 5-95 % band.
SEED_FIGURES = ("follower_rms_m", "follower_std_m", "follower_p95_m", "z_mean_error_m", "lag_s",
                "leader_rms_m", "leader_speed_ratio_min", "min_separation_m",
                "follower_flight_spread_m")


def run_seeds(opts: DemoOptions, seeds: int,
              progress: Callable[[int, float, float], None] | None = None) -> dict:
    """Fly the demo for ``seeds`` seeds (``opts.seed``, ``opts.seed + 1``, ...), each in
    its own sub-folder of ``opts.out`` (figures for the first only). Returns
    ``{"seeds": [summary per seed], "summary": {figure: {median, p5, p95}, collisions,
    ...}}``, also written to ``opts.out/results.json``. ``progress(k, t, limit)``."""
    from dataclasses import replace

    if seeds < 1:
        raise ValueError(f"seeds must be >= 1, got {seeds}")
    out = Path(opts.out)
    runs = []
    for k in range(seeds):
        o = replace(opts, seed=opts.seed + k, out=str(out / f"seed-{opts.seed + k}"),
                    plots=opts.plots and k == 0)
        runs.append(run_demo(o, progress=(lambda t, lim, k=k: progress(k, t, lim))
                             if progress else None))
    summary = {}
    for key in SEED_FIGURES:
        v = np.array([r[key] for r in runs if r.get(key) is not None], float)
        v = v[np.isfinite(v)]
        summary[key] = ({"median": float(np.median(v)), "p5": float(np.percentile(v, 5)),
                         "p95": float(np.percentile(v, 95))} if v.size else None)
    summary.update({"seeds": seeds, "first_seed": opts.seed,
                    "collisions": sum(r["collisions"] for r in runs),
                    "all_landed": all(r["all_landed"] for r in runs),
                    "station_errors": {r["out"]: r["station_errors"] for r in runs
                                       if r["station_errors"]},
                    "profile": load_profile(opts.profile).name, "out": str(out)})
    res = {"seeds": runs, "summary": summary}
    out.mkdir(parents=True, exist_ok=True)
    (out / "results.json").write_text(json.dumps(res, indent=2, default=float) + "\n")
    return res


def run_budget(opts: DemoOptions, seeds: int = 1,
               progress: Callable[[str, int, float, float], None] | None = None) -> dict:
    """The error budget of ``opts.profile``: the demo flown with no effect, with each
    effect of the profile alone (:data:`sitl.disturbances.EFFECTS`) and with all, over
    ``seeds`` seeds each; the controller (the profile's parameters) is the same in
    every run. Writes ``error-budget.png`` and ``budget.json`` into ``opts.out``;
    returns ``{"rows": [{"effect", "follower_rms_m": band, ...}], "profile"}``."""
    from dataclasses import replace

    from sitl.disturbances import EFFECTS

    full = load_profile(opts.profile)
    cases = [("none", full.only(None))]
    cases += [(e, full.only(e)) for e in EFFECTS if full.has(e)]
    cases.append(("all", full))
    out = Path(opts.out)
    rows = []
    for k, (name, prof) in enumerate(cases):
        o = replace(opts, profile=prof, out=str(out / f"{k:02d}-{name.replace(' ', '-')}"),
                    plots=False)
        r = run_seeds(o, seeds, progress=(lambda j, t, lim, name=name: progress(name, j, t, lim))
                      if progress else None)["summary"]
        rows.append({"effect": name, **{key: r[key] for key in SEED_FIGURES},
                     "collisions": r["collisions"]})
    res = {"profile": full.name, "seeds": seeds, "rows": rows}
    out.mkdir(parents=True, exist_ok=True)
    (out / "budget.json").write_text(json.dumps(res, indent=2, default=float) + "\n")
    if opts.plots:
        from mavform.analysis.plots import error_budget_figure

        res["figure"] = str(error_budget_figure(rows, out / "error-budget.png",
                                                title=f"error budget: {full.name}"))
    return res


def radio_config(opts: DemoOptions):
    """The :class:`~mavform.sim.radio.RadioConfig` of the options' profile (None: none)."""
    from mavform.sim.radio import RadioConfig

    return RadioConfig.from_dict(load_profile(opts.profile).radio())


def radio_summary(sim, cfgs) -> dict:
    """Each station's radio link counters (``up``: to the vehicle, ``down``: from it;
    :meth:`mavform.sim.radio.RadioLink.stats`), by station name; {} with no radio."""
    name = {c.sysid: c.name for c in cfgs}
    return {name.get(sysid, str(sysid)): st for sysid, st in sim.radio_stats().items()}


def failsafe_events(sim) -> list[dict]:
    """Every failsafe of the flight, in time order: the stations' (cause and action)
    and the vehicles' own (their STATUSTEXT, :func:`~mavform.link.vehicle_failsafe`:
    actions and warnings), with who and when; a vehicle's crash too."""
    out = []
    for gs in sim.stations:
        for t, kind, text in gs.events:
            if kind == "failsafe" or (kind == "vehicle" and (vehicle_failsafe(text)
                                                             or text.startswith("Crash"))):
                out.append({"t": round(t, 3), "station": gs.cfg.name,
                            "by": "station" if kind == "failsafe" else "vehicle", "text": text})
    out.sort(key=lambda e: e["t"])
    return out
