"""The ``mavform`` command line: one sub-command per job.

Each sub-command lives in its own module that provides ``register(subparsers)``,
which makes its parser with :func:`add_command` (giving the ``func`` that runs it). Errors the user can fix (bad flags, bad
files, unreachable peers) are raised as :class:`CliError` or ``ValueError`` and
printed as one line, with a non-zero exit and no traceback.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from mavform import __version__

#: Sub-command modules, in the order ``mavform --help`` lists them.
COMMAND_MODULES = (
    "mavform.cli.gains",
    "mavform.cli.sitl",
    "mavform.cli.mocap",
    "mavform.cli.demo",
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
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got {text!r}") from None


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
    parser = argparse.ArgumentParser(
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
