"""``mavform demo``: the paper's leader/follower experiment in the fast co-simulation."""

from __future__ import annotations

import contextlib
import json
import math
import sys

from mavform.cli import add_command


def register(sub) -> None:
    p = add_command(
        sub, "demo", func=run,
        help="fly the paper's leader/follower experiment in the fast co-simulation",
        description=(
            "Run the paper's experiment end to end, faster than real time: two simulated "
            "PX4-like quadrotors with MOCAP-only positioning, one ground station each over "
            "MAVLink, the leader on the standard flight plan (the box) and the follower 1 m "
            "behind. Prints the results next to the paper's and writes the flight log and the "
            "figures into --out."
        ),
    )
    p.add_argument("--plan", default="box", help="leader plan: hover, box, or a plan file (TOML)")
    p.add_argument("--profile", default="ideal", metavar="NAME|FILE",
                   help="the world's disturbances: ideal (none), lab (an indoor MOCAP room: "
                        "drag, room air, motor scatter, mass error, 1 mm MOCAP), outdoor, or a "
                        "profile file (TOML; examples/profiles/)")
    p.add_argument("--fleet", metavar="FILE", help="fleet file (TOML): N vehicles and who follows whom")
    p.add_argument("--vehicles", type=int, default=2, metavar="N",
                   help="vehicles in a built-in V formation (2..5); 2 is the paper's pair")
    p.add_argument("--duration", type=float, metavar="S",
                   help="stop after S simulated seconds (default: when every vehicle has landed)")
    p.add_argument("--integral", action="store_true", help="on-board LQR with integral action")
    p.add_argument("--mass-error", type=float, default=0.0, metavar="FRAC",
                   help="followers' real mass = model x (1 + FRAC), e.g. 0.1 (the paper's z offset)")
    p.add_argument("--seed", type=int, default=0, help="seed of every noise source")
    p.add_argument("--out", default="mavform-demo", metavar="DIR",
                   help="folder for the flight log, figures and results.json")
    p.add_argument("--no-plots", action="store_true", help="skip the figures")
    p.add_argument("--inject", action="append", default=[], metavar="KIND:KEY=VALUE,...",
                   help="inject a fault (repeatable), e.g. mocap_drop:body=2,at=20,for=1.5 or "
                        "station_kill:station=follower,at=20; kinds and keys: docs/safety.md")
    p.add_argument("--signing-key", metavar="FILE",
                   help="MAVLink 2 signing with this 32-byte key on every link "
                        "(make one: head -c 32 /dev/urandom > FILE)")
    p.add_argument("--no-deadman", action="store_true",
                   help="no fleet-commander heartbeat (the stations' dead-man timer)")
    p.add_argument("--workers", type=int, metavar="N",
                   help="processes for the co-simulation (default: one per idle CPU, at most "
                        "one per vehicle); the flight is identical whatever N")
    p.add_argument("--json", action="store_true", help="print only one JSON object on stdout")


def _fmt(v, unit="m"):
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "-"
    return f"{v:.3f} {unit}" if unit == "m" else f"{v:.2f} {unit}"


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
    from rich.table import Table

    from mavform.cli import CliError
    from mavform.sim.demo import DemoOptions, run_demo

    if args.duration is not None and not args.duration > 0:
        raise CliError(f"--duration must be > 0 s, got {args.duration}", 2)
    from mavform.sim.faults import parse_fault

    for text in args.inject:
        try:
            parse_fault(text)
        except ValueError as exc:
            raise CliError(f"--inject: {exc}", 2) from None
    key = None
    if args.signing_key:
        from mavform.link import load_signing_key

        try:
            key = load_signing_key(args.signing_key)
        except ValueError as exc:
            raise CliError(f"--signing-key: {exc}", 2) from None
    from sitl.disturbances import ProfileError, load_profile

    try:
        profile = load_profile(args.profile)
    except ProfileError as exc:
        raise CliError(f"--profile: {exc}", 2) from None
    opts = DemoOptions(plan=args.plan, profile=profile, fleet=args.fleet, vehicles=args.vehicles,
                       duration=args.duration, integral=args.integral, mass_error=args.mass_error,
                       seed=args.seed, out=args.out, plots=not args.no_plots,
                       inject=list(args.inject), deadman=not args.no_deadman, signing_key=key,
                       workers=args.workers)
    if args.workers is not None and args.workers < 1:
        raise CliError(f"--workers must be >= 1, got {args.workers}", 2)
    err = Console(stderr=True)
    from mavform.core import jit
    from sitl import fw

    if not jit.loaded():
        # The first run on a machine compiles the simulator's 1 kHz step (~25 s).
        with err.status("loading the simulator's firmware step (compiled on the first run "
                        "only)", spinner="dots") if not args.json else contextlib.nullcontext():
            fw.load()
    with Progress(TextColumn("[bold]flying[/]"), BarColumn(), TextColumn("{task.description}"),
                  TimeElapsedColumn(), console=err, transient=True, disable=args.json) as prog:
        task = prog.add_task("", total=1.0)

        def progress(t, limit):
            prog.update(task, completed=min(t / limit, 1.0), description=f"sim {t:5.1f} s")

        try:
            s = run_demo(opts, progress=progress)
        except OSError as exc:
            raise CliError(f"{exc.filename or args.out}: {exc.strerror}") from None
    rc = 0 if s["collisions"] == 0 and not s["station_errors"] else 1
    if args.json:
        print(json.dumps(s, default=float))
        return rc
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
    t.add_row("follower p95 error", _fmt(s["follower_p95_m"]), "-")
    t.add_row("follower mean z error", _fmt(s["z_mean_error_m"]), "visible offset")
    t.add_row("follower lag behind the leader", _fmt(s["lag_s"], "s"), "visible lag")
    t.add_row("leader RMS error vs its plan", _fmt(s["leader_rms_m"]), "-")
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
    return rc
