"""``mavform demo``: the paper's leader/follower experiment in the fast co-simulation."""

from __future__ import annotations

import contextlib
import json
import math
import sys

from mavform import cli
from mavform.cli import CliError


def add_arguments(p) -> None:
    p.add_argument("--plan", default="box", help="leader plan: hover, box, or a plan file (TOML)")
    cli.add_profile(p, default="lab")
    p.add_argument("--budget", action="store_true",
                   help="the error budget of --profile: the flight with no effect, each effect "
                        "alone and all, over --seeds seeds; a table and OUT/error-budget.png")
    p.add_argument("--fleet", metavar="FILE", help="fleet file (TOML): N vehicles and who follows whom")
    p.add_argument("--vehicles", type=int, default=2, metavar="N",
                   help="vehicles in a built-in V formation (2..5); 2 is the paper's pair")
    cli.add_duration(p, "stop after S simulated seconds (default: when every vehicle has landed)")
    p.add_argument("--integral", action="store_true",
                   help="on-board LQR with integral action (the lab profile flies it already: "
                        "compare with --profile ideal)")
    p.add_argument("--mass-error", type=float, default=0.0, metavar="FRAC",
                   help="followers' real mass = model x (1 + FRAC), e.g. 0.1 (the paper's z offset)")
    cli.add_seed(p)
    p.add_argument("--seeds", type=int, default=1, metavar="N",
                   help="fly N seeds (--seed, --seed + 1, ...) and report the median and the "
                        "5-95 %% band of each figure; each seed's log in OUT/seed-K/")
    p.add_argument("--out", default="mavform-demo", metavar="DIR",
                   help="folder for the flight log, figures and results.json")
    p.add_argument("--no-plots", action="store_true", help="skip the figures")
    cli.add_inject(p, "inject a fault (repeatable), e.g. mocap_drop:body=2,at=20,for=1.5 or "
                      "station_kill:station=follower,at=20; kinds and keys: docs/safety.md")
    cli.add_signing_key(p, " on every link")
    p.add_argument("--no-deadman", action="store_true",
                   help="no fleet-commander heartbeat (the stations' dead-man timer)")
    p.add_argument("--workers", type=int, metavar="N",
                   help="processes for the co-simulation (default: one per idle CPU, at most "
                        "one per vehicle); the flight is identical whatever N")
    from mavform.view import live

    live.add_arguments(p, pace=True)
    p.add_argument("--json", action="store_true", help="print only one JSON object on stdout")


def _fmt(v, unit="m"):
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "-"
    return f"{v:.3f} {unit}" if unit == "m" else f"{v:.2f} {unit}"


def _budget_report(res: dict, args) -> int:
    """Print an error budget's table (or its JSON); the exit code."""
    from rich.console import Console
    from rich.table import Table

    rc = 0 if all(r["collisions"] == 0 for r in res["rows"]) else 1
    if args.json:
        print(json.dumps(res, default=float))
        return rc
    t = Table(title=f"error budget of the {res['profile']} world: plan {args.fleet or args.plan}, "
                    f"{res['seeds']} seed(s)")
    for col in ("effect alone", "follower RMS", "5-95 %", "p95 error", "mean z error"):
        t.add_column(col, justify="left" if col == "effect alone" else "right")
    for r in res["rows"]:
        b = r["follower_rms_m"]
        t.add_row(r["effect"], _fmt(b["median"]), f"{b['p5']:.3f}-{b['p95']:.3f} m",
                  _fmt(r["follower_p95_m"]["median"]), _fmt(r["z_mean_error_m"]["median"]))
    Console(file=sys.stdout).print(t)
    if res.get("figure"):
        Console(file=sys.stdout).print(f"figure: {res['figure']}")
    return rc


def _seeds_report(res: dict, args, profile) -> int:
    """Print a multi-seed demo's table (or its JSON); the exit code."""
    from rich.console import Console
    from rich.table import Table

    s = res["summary"]
    rc = 0 if s["collisions"] == 0 and not s["station_errors"] else 1
    if args.json:
        print(json.dumps(res, default=float))
        return rc
    t = Table(title=f"mavform demo: plan {args.fleet or args.plan}, world {profile.name}, "
                    f"{s['seeds']} seeds from {s['first_seed']}")
    for col in ("figure", "median", "5 %", "95 %"):
        t.add_column(col, justify="left" if col == "figure" else "right")
    for key, label in (("follower_rms_m", "follower RMS error vs leader + offset"),
                       ("follower_std_m", "follower error standard deviation"),
                       ("follower_p95_m", "follower p95 error"),
                       ("z_mean_error_m", "follower mean z error"),
                       ("lag_s", "follower lag behind the leader"),
                       ("leader_rms_m", "leader RMS error vs its plan"),
                       ("min_separation_m", "minimum separation"),
                       ("follower_flight_spread_m",
                        "spread of the follower's positions (the paper's reading)")):
        b = s[key]
        unit = "s" if key.endswith("_s") else "m"
        t.add_row(label, *(("-",) * 3 if b is None else
                           (_fmt(b["median"], unit), _fmt(b["p5"], unit), _fmt(b["p95"], unit))))
    t.add_row("collisions (all seeds)", str(s["collisions"]), "", "")
    out = Console(file=sys.stdout)
    out.print(t)
    out.print(f"each seed's flight log in {s['out']}/seed-K/, the table in {s['out']}/results.json")
    return rc


def _radio_table(out, radio: dict) -> None:
    from rich.table import Table

    rt = Table(title="MAVLink radio (up: station to vehicle, down: vehicle to station)")
    for c in ("station", "way", "load (B/s)", "lost", "overflow", "queueing mean / max"):
        rt.add_column(c, justify="left" if c in ("station", "way") else "right")
    for name, link in radio.items():
        for d, e in link.items():
            load = f"{e.get('load_Bps', 0.0):.0f}" + (f"/{e['baud'] / 10:.0f}" if e["baud"] else "")
            rt.add_row(name, d, load, f"{e['lost']} / {e['sent']}", str(e["overflow"]),
                       f"{e['queue_delay_mean_s'] * 1e3:.1f} / {e['queue_delay_max_s'] * 1e3:.1f} ms")
    out.print(rt)


def run(args) -> int:
    from rich.console import Console
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    from mavform.sim.demo import DemoOptions, run_demo

    cli.parse_faults(args.inject)            # refused here; run_demo parses them again
    key = cli.signing_key(args.signing_key)
    profile = cli.world_profile(args.profile)
    opts = DemoOptions(plan=args.plan, profile=profile, fleet=args.fleet, vehicles=args.vehicles,
                       duration=args.duration, integral=args.integral, mass_error=args.mass_error,
                       seed=args.seed, out=args.out, plots=not args.no_plots,
                       inject=list(args.inject), deadman=not args.no_deadman, signing_key=key,
                       workers=args.workers)
    if args.workers is not None and args.workers < 1:
        raise CliError(f"--workers must be >= 1, got {args.workers}", 2)
    if args.seeds < 1:
        raise CliError(f"--seeds must be >= 1, got {args.seeds}", 2)
    observe = view = None
    if args.live is not None:
        if args.seeds > 1 or args.budget:
            raise CliError("--live streams one flight: not with --seeds or --budget", 2)
        if not args.live_pace >= 0:
            raise CliError(f"--live-pace must be >= 0, got {args.live_pace}", 2)
        from mavform.view.live import cosim_observer, open_live

        # The stations' logs are streamed as they are written: one process.
        opts.workers = 1
    err = Console(stderr=True)
    if args.live is not None:
        view = open_live(args, "mavform demo")
        observe = cosim_observer(view, args.live_pace, folder=args.out)
        err.print(f"live view on {view.url} (Foxglove: Open connection, Foxglove WebSocket)")
    from mavform.core import jit
    from sitl import fw

    if not jit.loaded():
        # The first run on a machine compiles the simulator's 1 kHz step (~25 s).
        with err.status("loading the simulator's firmware step (compiled on the first run "
                        "only)", spinner="dots") if not args.json else contextlib.nullcontext():
            fw.load()
    with Progress(TextColumn("[bold]flying[/]"), BarColumn(), TextColumn("{task.description}"),
                  TimeElapsedColumn(), console=err, transient=True, disable=args.json) as prog:
        task = prog.add_task("", total=None if args.budget else float(args.seeds))

        def progress(k, t, limit):
            seed = f"seed {args.seed + k} ({k + 1}/{args.seeds}), " if args.seeds > 1 else ""
            prog.update(task, completed=k + min(t / limit, 1.0),
                        description=f"{seed}sim {t:5.1f} s")

        try:
            if args.budget:
                from mavform.sim.demo import run_budget

                def budget_progress(effect, k, t, limit):
                    prog.update(task, completed=k + min(t / limit, 1.0),
                                description=f"{effect}: seed {args.seed + k}, sim {t:5.1f} s")

                return _budget_report(run_budget(opts, args.seeds, progress=budget_progress),
                                      args)
            if args.seeds > 1:
                from mavform.sim.demo import run_seeds

                return _seeds_report(run_seeds(opts, args.seeds, progress=progress), args,
                                     profile)
            s = run_demo(opts, progress=lambda t, lim: progress(0, t, lim), observe=observe)
        except OSError as exc:
            raise CliError(f"{exc.filename or args.out}: {exc.strerror}") from None
        finally:
            if view is not None:
                view.close()
    rc = 0 if s["collisions"] == 0 and not s["station_errors"] else 1
    if args.json:
        print(json.dumps(s, default=float))
    else:
        _flight_report(s, args, profile)
    return rc


def _flight_report(s: dict, args, profile) -> None:
    """Print one flight's tables: its figures beside the paper's, the radio, the faults
    and failsafes, and what did not end well."""
    from rich.console import Console
    from rich.table import Table

    out = Console(file=sys.stdout)
    t = Table(title=f"mavform demo: {s['vehicles']} vehicles, plan {args.fleet or args.plan}, "
                    f"world {profile.name}"
                    f"{', integral action' if args.integral else ''}"
                    f"{f', follower mass +{args.mass_error * 100:.0f} %' if args.mass_error else ''}")
    t.add_column("figure")
    t.add_column("mavform", justify="right")
    t.add_column("paper", justify="right")
    paper = s.get("paper_follower_std_m")
    t.add_row("follower RMS error vs leader + offset", _fmt(s["follower_rms_m"]), "-")
    t.add_row("follower error standard deviation", _fmt(s["follower_std_m"]), _fmt(paper))
    t.add_row("follower error std, whole flight: of the norm / pooled per axis",
              f"{_fmt(s['follower_flight_std_m'])} / {_fmt(s['follower_flight_pooled_std_m'])}",
              _fmt(paper))
    t.add_row("spread of the follower's positions, whole flight (the paper's reading)",
              _fmt(s["follower_flight_spread_m"]), _fmt(paper))
    t.add_row("follower p95 error", _fmt(s["follower_p95_m"]), "-")
    t.add_row("follower mean z error", _fmt(s["z_mean_error_m"]), "visible offset")
    t.add_row("follower lag behind the leader", _fmt(s["lag_s"], "s"), "visible lag")
    t.add_row("leader RMS error vs its plan", _fmt(s["leader_rms_m"]), "-")
    ratio = s.get("leader_speed_ratio_min")
    t.add_row("leader's least speed / reference speed (moving)",
              "-" if ratio is None or ratio != ratio else f"{ratio:.2f}", "-")
    t.add_row("minimum separation", _fmt(s["min_separation_m"]), "-")
    t.add_row("collisions", str(s["collisions"]), "-")
    t.add_row("simulated / wall time", f"{s['sim_s']:.1f} s / {s['wall_s']:.1f} s "
                                       f"(x{s['realtime_factor']})", "-")
    out.print(t)
    if s.get("radio"):
        _radio_table(out, s["radio"])
    if s["faults"] or s["failsafes"]:
        ft = Table(title="faults injected and failsafes")
        ft.add_column("t (s)", justify="right")
        ft.add_column("who")
        ft.add_column("what")
        rows = [(f["t"], "[magenta]fault[/]", f["fault"]) for f in s["faults"]]
        rows += [(e["t"], f"{e['station']} ({e['by']})", e["text"]) for e in s["failsafes"]]
        for tt, who, what in sorted(rows, key=lambda r: r[0]):
            ft.add_row(f"{tt:.2f}", who, what)
        out.print(ft)
    for name, why in s["station_errors"].items():
        out.print(f"[red]ground station {name} crashed: {why}[/]")
    if not s["all_landed"]:
        out.print(f"[yellow]not every vehicle landed: {s['stations']}[/]")
    out.print(f"flight log, figures and results.json in {s['out']}/")
