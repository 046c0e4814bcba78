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
    family = type(params).family
    derived = family.derived(params)
    if args.json:
        data = {
            "preset": str(args.preset),
            "family": family.name,
            "params": param_rows(params),
            "derived": {name: value for name, (value, _, _) in derived.items()},
        }
        print(dumps(data), end="")
        return 0
    rows = params.table()
    width = max(6, *(len(r["name"]) for r in rows))
    print(f"parameters (preset {args.preset}, family {family.name}: {family.title}; SI units)")
    print(f"{'name':<{width}} {'value':>12} {'unit':<10} {'source':<10} note")
    for row in rows:
        note = row["note"] or row["description"]
        print(
            f"{row['name']:<{width}} {row['value']:>12.5g} {row['unit']:<10} "
            f"{row['source']:<10} {note}"
        )
    for value, unit, text in derived.values():
        print(f"derived: {text} = {value:.4g} {unit}")
    return 0
