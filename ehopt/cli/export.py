"""``ehopt export <kind>``: the design as an artefact for the world outside ehopt.

One subcommand per artefact kind, each a module ``ehopt.cli.export_<kind>``
with ``KIND``, ``register(subparsers)`` (adds its parser, ends with
``set_defaults(handler=run)``) and ``run(args) -> int``; append it to `KINDS`.
"""

from __future__ import annotations

from ehopt.cli import export_fmu, export_mpc, export_pd

NAME = "export"
KINDS = (export_pd, export_mpc, export_fmu)


def register(subparsers) -> None:
    p = subparsers.add_parser(
        NAME,
        help="export a design: C for the target (pd, mpc), FMUs for system simulators",
        description=(
            "Export a design out of ehopt: "
            + "; ".join(f"'{k.KIND}': {k.SUMMARY}" for k in KINDS)
            + ". Run 'ehopt export <kind> --help' for the options of each."
        ),
        epilog="Exit codes: 0 ok, 1 build failure (no C compiler, compiler error), 2 bad input.",
    )
    sub = p.add_subparsers(
        dest="kind",
        metavar="<kind>",
        required=True,
        help="artefact kind: " + ", ".join(k.KIND for k in KINDS),
    )
    for kind in KINDS:
        kind.register(sub)
