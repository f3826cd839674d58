"""``mavform plan``: make trajectories (Crazyswarm's piecewise-polynomial CSV)."""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import numpy as np

from mavform.cli import CliError, floats


def add_arguments(p) -> None:
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--minsnap", metavar="WAYPOINTS.toml",
                     help="plan the minimum-snap trajectory through these waypoints")
    src.add_argument("plan", nargs="?", metavar="PLAN",
                     help="a plan file with a [trajectory] table, or waypoints flown through "
                          "(pass = true): write its trajectory")
    p.add_argument("--out", required=True, metavar="FILE.csv", help="the CSV file to write")
    p.add_argument("--origin", type=floats, metavar="X,Y,Z",
                   help="with PLAN: the NED point (m) that becomes the file's (0, 0, 0) "
                        "(default: the capture volume's centre, 1 m up, where a .csv plan "
                        "puts it back)")
    p.add_argument("--json", action="store_true", help="print only a JSON summary on stdout")


def run(args) -> int:
    from mavform.station import trajectory as tj
    from mavform.station.planning import trajectory_problems
    from mavform.station.plans import load_minsnap, load_plan, trajectory_origin

    if args.minsnap:
        if args.origin is not None:
            raise CliError("--origin is for PLAN (minsnap points are relative to the origin)", 2)
        traj = load_minsnap(args.minsnap)
    else:
        from mavform.station.planning import WaypointPlanner

        plan = load_plan(args.plan)
        try:
            runs = WaypointPlanner(plan).runs
        except tj.PointError as exc:                  # a run that cannot be built
            raise CliError(exc.line(plan.source), 2) from None
        if plan.trajectory is None and len(runs) != 1:
            raise CliError(f"{args.plan}: the plan has no [trajectory] and "
                           f"{len(runs) or 'no'} runs through waypoints (pass = true) to "
                           f"write: one is needed", 2)
        src = plan.trajectory if plan.trajectory is not None else runs[0]
        origin = trajectory_origin(plan.volume) if args.origin is None else tuple(args.origin)
        if len(origin) != 3 or not all(math.isfinite(v) for v in origin):
            raise CliError(f"--origin must be 3 finite numbers X,Y,Z, got {args.origin}", 2)
        traj = src.transformed(origin=tuple(-v for v in origin))
        traj.source = src.source
    try:
        Path(args.out).write_text(tj.csv_text(traj))
    except OSError as exc:
        raise CliError(f"cannot write {args.out}: {exc.strerror}") from None
    problems = trajectory_problems(traj)
    t = np.linspace(0.0, traj.duration, max(int(traj.duration * 100), 2) + 1)
    _, v, a = traj.sample(t)
    summary = {"out": args.out, "pieces": len(traj.durations), "duration_s": traj.duration,
               "peak_speed_mps": float(np.linalg.norm(v[:, :3], axis=1).max()),
               "peak_accel_mps2": float(np.linalg.norm(a[:, :3], axis=1).max()),
               "problems": problems}
    if args.json:
        print(json.dumps(summary))
    else:
        print(f"{args.out}: {summary['pieces']} pieces, {traj.duration:.2f} s, peak speed "
              f"{summary['peak_speed_mps']:.2f} m/s, peak acceleration "
              f"{summary['peak_accel_mps2']:.2f} m/s^2")
        for m in problems:
            print(f"problem: {m}", file=sys.stderr)
    return 1 if problems else 0
