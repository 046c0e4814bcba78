"""``ehopt params``: the parameter table with SI units and provenance."""

from __future__ import annotations

import argparse

from ehopt.cli.common import add_param_options, param_rows, params_from_args
from ehopt.io import dumps

NAME = "params"


def register(subparsers) -> None:
    p = subparsers.add_parser(
        NAME,
        help="print the parameter table (SI units, provenance)",
        description=(
            "Print every model parameter with its SI unit, its source (table1 = Table 1 of the "
            "paper, text = stated in the paper's text, assumption = not given by the paper, "
            "user = set here) and a note."
        ),
    )
    add_param_options(p)
    p.add_argument("--json", action="store_true", help="print a JSON object instead of a table")
    p.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    params = params_from_args(args)
    if args.json:
        data = {
            "preset": str(args.preset),
            "params": param_rows(params),
            "derived": {"breakaway_voltage_V": params.breakaway_voltage},
        }
        print(dumps(data), end="")
        return 0
    rows = params.table()
    print(f"parameters (preset {args.preset}; SI units)")
    print(f"{'name':<6} {'value':>12} {'unit':<10} {'source':<10} note")
    for row in rows:
        note = row["note"] or row["description"]
        print(
            f"{row['name']:<6} {row['value']:>12.5g} {row['unit']:<10} {row['source']:<10} {note}"
        )
    print(f"derived: breakaway valve voltage Tc*Le/(Vm*|Kx|) = {params.breakaway_voltage:.4g} V")
    return 0
