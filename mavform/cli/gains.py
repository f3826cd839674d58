"""``mavform gains``: design the paper's LQR and print or save the gain matrix."""

from __future__ import annotations

import json
import sys

from mavform.cli import CliError, floats


def add_arguments(p) -> None:
    p.add_argument("--integral", action="store_true",
                   help="15-state design with integral action on the x, y, z position errors")
    p.add_argument("--q", type=floats, metavar="W,W,...",
                   help="diagonal of Q: 12 weights (15 with --integral); default the paper's, "
                        "with integral weights 100,100,1000")
    p.add_argument("--r", type=floats, metavar="W,W,W,W", help="diagonal of R: 4 weights; default 150 each")
    p.add_argument("--mass", type=float, help="vehicle mass (kg) for the design; default 0.709")
    p.add_argument("--name", default="default", help="label stored in the gain file")
    p.add_argument("--json", action="store_true", help="print only a JSON object {K, Q, R, integral}")
    p.add_argument("--out", metavar="FILE", help="write a gain file the controller loads (JSON)")


def run(args) -> int:
    from mavform.core.model import INPUT_NAMES, QuadParams
    from mavform.flight.control import design_gains

    params = QuadParams() if args.mass is None else QuadParams().with_(m=args.mass)
    gains = design_gains(params, q=args.q, r=args.r, integral=args.integral, name=args.name)
    if args.out:
        try:
            gains.save(args.out)
        except OSError as exc:
            raise CliError(f"cannot write {args.out}: {exc.strerror}") from None
    if args.json:
        print(json.dumps({"K": gains.K.tolist(), "Q": list(gains.Q), "R": list(gains.R),
                          "integral": gains.integral}))
        return 0
    from rich.console import Console
    from rich.table import Table

    names = gains.state_names
    table = Table(title=f"LQR gains K ({4}x{len(names)}, SI units; u = u_e - K x_c)")
    table.add_column("input")
    for n in names:
        table.add_column(n, justify="right")
    for i, row in enumerate(gains.K):
        cells = ["0" if abs(v) < 5e-5 else f"{v:.4f}" for v in row]
        table.add_row(INPUT_NAMES[i], *cells)
    console = Console(file=sys.stdout, width=max(160, 9 * len(names) + 10))
    console.print(table)
    console.print(f"Q = diag({', '.join(f'{q:g}' for q in gains.Q)})")
    console.print(f"R = diag({', '.join(f'{r:g}' for r in gains.R)})")
    if args.out:
        console.print(f"wrote {args.out}")
    return 0
