"""Command line ``ehopt``: a thin layer over the public API.

Commands, one module each in ``ehopt.cli``
------------------------------------------
``ehopt simulate``   closed-loop simulation of the exact model -> CSV + metrics
``ehopt params``     the parameter table with units and provenance
``ehopt linearize``  trim + exact linearisation: Bode, root loci, margins -> DIR
``ehopt report``     regenerate report.html + report.md of a saved results folder
``ehopt mpc``        NMPC (real-time iteration or converged) on the exact plant -> CSV + timing
``ehopt identify``   parameter estimates from a measured closed-loop record
``ehopt robustness`` Monte-Carlo step responses under parameter uncertainty
``ehopt tune``       the PD tuning study -> results folder + report
``ehopt export``     a design as C (``pd``, ``mpc``) or as an FMU (``fmu``) -> files
``ehopt design``     the interactive design page (local web server, optional extra ``design``)

Adding a command
----------------
Write ``ehopt/cli/<name>.py`` with ``NAME``, ``register(subparsers)`` (calls
``subparsers.add_parser(NAME, ...)``, declares the options with units in every
help text, ends with ``parser.set_defaults(handler=run)``) and ``run(args) ->
int``. Validate every option before any solver runs and raise
`ehopt.cli.common.UsageError` naming the option and its value (exit 2);
`ParameterError`, `ReferenceError` and `SimulationError` escaping a handler are
reported on one line too (exit 2, 2 and 1). Write a single text file with
`ehopt.cli.common.write_output` (``--out -`` is standard output; human-readable
lines then go to `info_stream`, standard error) and anything else through
`ehopt.io` (`write_file`, `write_results`), which never replaces a FIFO, device
or symbolic link at the path; a folder-writing ``--out`` calls `reject_stdout`.
Then append the module to `COMMANDS`.

Exit codes: 0 success, 1 simulation/solver failure, 2 bad input.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from ehopt.cli import (
    design,
    export,
    identify,
    linearize,
    mpc,
    params,
    report,
    robustness,
    simulate,
    tune,
)
from ehopt.cli.common import PROG, Parser, UsageError
from ehopt.model.paramset import ParameterError
from ehopt.model.references import ReferenceError
from ehopt.sim.hybrid import SimulationError

COMMANDS = (simulate, params, linearize, report, mpc, identify, robustness, tune, export, design)


def build_parser() -> argparse.ArgumentParser:
    """The ``ehopt`` argument parser with every command of `COMMANDS`."""
    parser = Parser(
        prog=PROG,
        description=(
            "ehopt: model-based design of the electro-hydraulic rotary position servo of "
            "Aly's paper (Moog servovalve, axial-piston motor, 70 bar). SI units throughout; "
            "run 'ehopt <command> --help' for the options of each command."
        ),
    )
    sub = parser.add_subparsers(dest="command", metavar="<command>", required=True)
    for command in COMMANDS:
        command.register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command line; returns the exit code (0 ok, 1 failure, 2 bad input)."""
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except UsageError as err:
        print(err, file=sys.stderr)
        return 2
    except SystemExit as exc:  # --help
        return exc.code if isinstance(exc.code, int) else 0
    prog = f"{PROG} {args.command}"
    try:
        return args.handler(args)
    except UsageError as err:
        print(f"{prog}: error: {err}", file=sys.stderr)
        return 2
    except (ParameterError, ReferenceError) as err:
        print(f"{prog}: error: {err}", file=sys.stderr)
        return 2
    except SimulationError as err:
        print(f"{prog}: simulation failed at t = {err.t_fail:g} s: {err}", file=sys.stderr)
        return 1
    except BrokenPipeError:  # output piped into e.g. `head`, which closed early
        sys.stderr.close()  # nothing more can be said; keep Python from complaining at exit
        return 0
