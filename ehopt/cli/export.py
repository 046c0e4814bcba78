"""``ehopt export <kind>``: artefacts that leave the tool, one subcommand module per kind.

Each kind is a module ``ehopt.cli.export_<kind>`` with ``NAME``,
``register(subparsers)`` and ``run(args) -> int``; append it to `KINDS`.
"""

from __future__ import annotations

import argparse

from ehopt.cli import export_mpc

NAME = "export"
KINDS = (export_mpc,)


def register(subparsers) -> None:
    """Declare ``ehopt export`` and one subcommand per kind of `KINDS`."""
    p = subparsers.add_parser(
        NAME,
        help="write an artefact for use outside ehopt (C controllers, ...)",
        description="Write an artefact for use outside ehopt; 'ehopt export <kind> --help'.",
    )
    sub = p.add_subparsers(
        dest="kind",
        metavar="<kind>",
        required=True,
        help="artefact kind: " + ", ".join(k.NAME for k in KINDS),
    )
    for kind in KINDS:
        kind.register(sub)


def run(args: argparse.Namespace) -> int:  # pragma: no cover - each kind sets its handler
    return args.handler(args)
