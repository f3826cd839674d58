"""The ``mavform`` command line: one sub-command per job.

Each sub-command lives in its own module that provides ``register(subparsers)``,
which makes its parser with :func:`add_command` (giving the ``func`` that runs it).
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

from mavform import __version__

#: Sub-command modules, in the order ``mavform --help`` lists them.
COMMAND_MODULES = (
    "mavform.cli.gains",
    "mavform.cli.sitl",
    "mavform.cli.mocap",
    "mavform.cli.demo",
    "mavform.cli.plan",
    "mavform.cli.analyze",
    "mavform.cli.station",
    "mavform.cli.companion",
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


def add_command(sub, name: str, *, func, help: str, description: str, aliases=(),
                **defaults) -> argparse.ArgumentParser:
    """The parser of sub-command ``name``: ``help`` is its line in ``mavform --help``,
    ``description`` heads its own help (which shows every default), ``func(args)`` runs
    it; ``defaults`` are further values set on ``args``."""
    p = sub.add_parser(name, aliases=list(aliases), help=help, description=description,
                       formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.set_defaults(func=func, **defaults)
    return p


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
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(sub)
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
