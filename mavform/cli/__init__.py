"""The ``mavform`` command line: one sub-command per job.

Every sub-command is a row of :data:`COMMANDS`: its name, the help texts and the module
whose functions add its arguments and run it; :func:`build_parser` makes them all.
Options several sub-commands share are declared here once (``add_seed``,
``add_duration``, ``add_inject``, ``add_signing_key``), each with the check of its
value (an argparse type, ``parse_faults``, ``signing_key``). Errors the user can
fix (bad flags, bad files, unreachable peers) are raised as :class:`CliError` or
``ValueError`` and printed as one line, with a non-zero exit and no traceback.
"""

from __future__ import annotations

import argparse
import importlib
import math
import sys
from dataclasses import dataclass, field

from mavform import __version__


@dataclass(frozen=True)
class Command:
    """A sub-command: ``help`` is its line in ``mavform --help``, ``description`` heads
    its own help (which shows every default). ``module`` has the functions that run it,
    ``run(args)``, and that add its arguments, ``arguments(parser, **defaults)``;
    ``defaults`` are further values set on ``args`` (a station's role)."""

    name: str
    module: str
    help: str
    description: str
    aliases: tuple[str, ...] = ()
    run: str = "run"
    arguments: str = "add_arguments"
    defaults: dict = field(default_factory=dict)


#: The sub-commands, in the order ``mavform --help`` lists them.
COMMANDS = (
    Command("gains", "mavform.cli.gains",
            help="design the LQR gains (the paper's Q and R by default) and print or save them",
            description=(
                "Design the LQR about hover for the paper's quadrotor and print the gain "
                "matrix K (u = u_e - K x_c) with state and input names, in SI units. The "
                "defaults reproduce the paper's Eq. 10.")),
    Command("sitl", "mavform.cli.sitl",
            help="run N simulated PX4-like quadrotors that MAVSDK, pymavlink and QGC can fly",
            description=(
                "Simulate N quadrotors that speak MAVLink 2 like PX4 SITL: system id i+1, API "
                "link to 127.0.0.1:14540+i (connect MAVSDK with udpin://0.0.0.0:14540), GCS "
                "link to 127.0.0.1:14550 (QGroundControl). Each flies the paper's LQR at 1 kHz "
                "on its own estimate (IMU + position source).")),
    Command("mocap", "mavform.cli.mocap",
            help="publish MOCAP frames (a real system or a recorded log) on the bus",
            description=(
                "Read a MOCAP source and publish its frames, converted to NED, on the bus. "
                "SPEC is motioncapture:SYSTEM:HOST (optitrack, vicon, qualisys, vrpn, ...; "
                "needs pip install 'mavform[mocap]'), replay:FILE (a log written with "
                "--record), or sim (mavform sitl publishes its simulated MOCAP itself).")),
    Command("demo", "mavform.cli.demo",
            help="fly the paper's leader/follower experiment in the fast co-simulation",
            description=(
                "Run the paper's experiment end to end, faster than real time: two simulated "
                "PX4-like quadrotors with MOCAP-only positioning, one ground station each over "
                "MAVLink, the leader on the standard flight plan (the box) and the follower 1 "
                "m behind, in an indoor MOCAP room's disturbances (--profile lab; ideal for "
                "none). Prints the results next to the paper's and writes the flight log and "
                "the figures into --out.")),
    Command("plan", "mavform.cli.plan",
            help="make a trajectory file: minimum snap through waypoints, or a plan's shape",
            description=(
                "Write a trajectory as Crazyswarm's piecewise-polynomial CSV (Duration, "
                "x^0..x^7, y^0..y^7, z^0..z^7, yaw^0..yaw^7; one row per piece, coefficients "
                "in ascending powers of the time since the piece's start, Crazyswarm's z-up "
                "frame), which a plan flies with [trajectory] csv = FILE or `mavform demo "
                "--plan FILE.csv`. --minsnap WAYPOINTS.toml: the minimum-snap trajectory (7th "
                "order, from rest to rest) through the points of a [minsnap] table: points = "
                "[[x, y, z], ...] (NED m, relative to the trajectory's origin), and speed = "
                "M/S (mean speed: each leg takes its length / speed) or times = [s, ...]; "
                "optional yaw = [deg, ...]. PLAN: the trajectory of a plan file with a "
                "[trajectory] (a circle, figure8 or helix), or its run through waypoints flown "
                "through (pass = true: the blended corners and the speed profile the leader "
                "flies), written relative to --origin. The trajectory is checked as the "
                "preflight does (the station's speed, acceleration and tilt limits, the "
                "motors' thrust): problems are printed and make the exit status 1, the file is "
                "written anyway.")),
    Command("analyze", "mavform.cli.analyze", aliases=("analyse",), run="run_analyze",
            arguments="add_analyze_arguments",
            help="numbers and the paper's figures from flight logs (sim or real); MCAP export",
            description=(
                "Read flight logs (folders written by 'mavform demo' or by the ground stations "
                "of a real flight) and print, per vehicle, the tracking error (RMS, mean and "
                "std per axis, p95, max, steady-state z error), the lag behind the leader, the "
                "minimum separation, the MOCAP rate, latency and dropouts; write the paper's "
                "figures (squared-error histogram, error vs time, position vs desired) and the "
                "tracks and separation of every vehicle as PNG into --out. A follower's error "
                "is against its leader + offset, a leader's against its own desired point.")),
    Command("export", "mavform.cli.analyze", run="run_export", arguments="add_export_arguments",
            help="export a flight log to MCAP (open it in Foxglove)",
            description=(
                "Write one flight as an MCAP file through the Foxglove SDK, with the live "
                "view's topics (docs/live.md): per vehicle its 3-D scene, poses, tracking "
                "error, status (phase, mode, latency) and events; /tf and the room.")),
    Command("leader", "mavform.cli.station", defaults={"role": "leader"},
            help="ground station of the leader: MOCAP -> vision, waypoint plan -> setpoints",
            description=(
                "Ground station of the leader drone (the paper's 'UAV' = body 1, 'obstacle' = "
                "body 2). Forwards its rigid body from MOCAP to the vehicle as "
                "VISION_POSITION_ESTIMATE, arms, takes off in OFFBOARD, flies the plan with "
                "shaped setpoints (position, velocity and acceleration feed-forward), lands "
                "and disarms.")),
    Command("follower", "mavform.cli.station", defaults={"role": "follower"},
            help="ground station of a follower: leader's body + offset -> setpoints",
            description=(
                "Ground station of a follower drone (own body 2, leader body 1 by default): "
                "flies the leader's filtered MOCAP track plus an offset (default 1 m behind), "
                "with the leader's velocity fed forward, a separation filter and a geofence; "
                "lands when the leader lands and holds its place if the leader is lost.")),
    Command("companion", "mavform.cli.companion",
            help=("run the paper's LQR at 1 kHz on a companion computer against a MAVLink "
                  "autopilot"),
            description=(
                "The paper's LQR (plain or with integral action) at 1 kHz beside a MAVLink "
                "autopilot: state from ODOMETRY/HIGHRES_IMU, predicted between samples; "
                "reference from --hold or from the POSITION_TARGET_LOCAL_NED the autopilot "
                "echoes; output motor commands (--output motors, the simulator's "
                "external-control mode) or body rates + thrust (--output rates, stock PX4 >= "
                "1.14 in OFFBOARD). On exit, Ctrl-C or a fault the vehicle is told to LAND "
                "(--on-exit) before the commands stop.")),
)


class CliError(Exception):
    """An error to report as one line; ``code`` is the exit status."""

    def __init__(self, message: str, code: int = 1):
        super().__init__(message)
        self.code = code


def floats(text: str) -> list[float]:
    """argparse type: comma-separated numbers."""
    try:
        return [float(v) for v in text.split(",") if v.strip() != ""]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated numbers, got {text!r}") from None


def ints(text: str) -> list[int]:
    """argparse type: comma-separated integers."""
    try:
        return [int(v) for v in text.split(",") if v.strip() != ""]
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected comma-separated integers, got {text!r}") from None


# -- Options several sub-commands share: the flag, its type, metavar and default once,
# -- here; the help a command passes says what the option does there.


def _seed(text: str) -> int:
    try:
        n = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number >= 0, got {text!r}") from None
    if n < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0 (numpy seeds are), got {n}")
    return n


def _seconds(text: str) -> float:
    try:
        s = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected seconds, got {text!r}") from None
    if not 0 < s < math.inf:
        raise argparse.ArgumentTypeError(f"must be a finite number of seconds > 0, got {text}")
    return s


def add_seed(p: argparse.ArgumentParser) -> None:
    """``--seed N``: the simulator's noise (N >= 0, refused otherwise by argparse)."""
    p.add_argument("--seed", type=_seed, default=0, help="seed of every noise source")


def add_profile(p: argparse.ArgumentParser, default: str = "ideal") -> None:
    """``--profile NAME|FILE``: the simulated world's disturbances (docs/world.md)."""
    p.add_argument("--profile", default=default, metavar="NAME|FILE",
                   help="the world's disturbances (docs/world.md): ideal (none), lab (an indoor "
                        "MOCAP room: drag, room air, motor scatter, mass error, MOCAP flaws, a "
                        "telemetry radio), "
                        "paper (the paper's follower in that room), outdoor, or a profile file "
                        "(TOML; examples/profiles/)")


def world_profile(name):
    """The :class:`sitl.disturbances.Profile` of ``--profile`` (a bad one: exit 2)."""
    from sitl.disturbances import ProfileError, load_profile

    try:
        return load_profile(name)
    except ProfileError as exc:
        raise CliError(f"--profile: {exc}", 2) from None


def add_duration(p: argparse.ArgumentParser, help: str) -> None:
    """``--duration S``, none by default; argparse refuses S <= 0, NaN and inf."""
    p.add_argument("--duration", type=_seconds, metavar="S", help=help)


def add_inject(p: argparse.ArgumentParser, help: str) -> None:
    """``--inject KIND:KEY=VALUE,...`` (repeatable); :func:`parse_faults` reads them."""
    p.add_argument("--inject", action="append", default=[], metavar="KIND:KEY=VALUE,...",
                   help=help)


def parse_faults(texts) -> list:
    """The ``--inject`` faults as :class:`mavform.sim.faults.FaultSpec`; a bad one is a
    CliError (exit 2)."""
    from mavform.sim.faults import parse_fault

    faults = []
    for text in texts or ():
        try:
            faults.append(parse_fault(text))
        except ValueError as exc:
            raise CliError(f"--inject: {exc}", 2) from None
    return faults


def add_signing_key(p: argparse.ArgumentParser, what: str) -> None:
    """``--signing-key FILE``: MAVLink 2 signing; ``what`` ends the help's first clause
    (what the command signs and refuses); :func:`signing_key` loads the key."""
    p.add_argument("--signing-key", metavar="FILE",
                   help=f"MAVLink 2 signing with this 32-byte key{what} (make one: "
                        "head -c 32 /dev/urandom > FILE, or python -m mavform.link --new-key FILE)")


def signing_key(path: str | None) -> bytes | None:
    """The key in the ``--signing-key`` file, None without one; an unreadable or
    malformed file is a CliError (exit 2)."""
    if not path:
        return None
    from mavform.link import load_signing_key

    try:
        return load_signing_key(path)
    except ValueError as exc:
        raise CliError(f"--signing-key: {exc}", 2) from None


class _Parser(argparse.ArgumentParser):
    """argparse with a one-line error (no usage block): ``prog: error: message (see
    prog --help)``, exit code 2. The sub-commands' parsers are of this class too."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="mavform",
        description=(
            "Formation flight of PX4-style quadrotors from motion capture, over MAVLink, "
            "with a built-in PX4-like simulator."
        ),
    )
    parser.add_argument("--version", action="version", version=f"mavform {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for c in COMMANDS:
        module = importlib.import_module(c.module)
        p = sub.add_parser(c.name, aliases=list(c.aliases), help=c.help,
                           description=c.description,
                           formatter_class=argparse.ArgumentDefaultsHelpFormatter)
        p.set_defaults(func=getattr(module, c.run), **c.defaults)
        getattr(module, c.arguments)(p, **c.defaults)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help(sys.stderr)
        return 2
    try:
        rc = args.func(args)
    except CliError as exc:
        print(f"mavform {args.command}: error: {exc}", file=sys.stderr)
        return exc.code
    except ValueError as exc:
        print(f"mavform {args.command}: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"mavform {args.command}: interrupted", file=sys.stderr)
        return 130
    return int(rc or 0)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
