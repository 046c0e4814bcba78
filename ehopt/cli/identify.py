"""``ehopt identify``: estimate parameters from a measured closed-loop record.

A thin layer over `ehopt.uq.identification.identify`; every option is checked before
the solver runs, and bad input raises `UsageError` naming the option and value.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from ehopt.cli.common import (
    UsageError,
    add_param_options,
    add_progress_options,
    check_gain,
    params_from_args,
    progress_from_args,
)
from ehopt.io import dumps
from ehopt.model.params import Params
from ehopt.sim.data import REQUIRED, DataError, load_measurement
from ehopt.uq.identification import Experiment, IdentificationError, identify

NAME = "identify"
HELP = "estimate model parameters from a measured closed-loop record (CSV)"
DESCRIPTION = (
    "Fit chosen parameters of the smooth servo model to a measured closed-loop record "
    "(the paper's controller with the gains given here) by multiple-shooting least squares "
    "(CasADi + IPOPT, Gauss-Newton Hessian), and print the estimates with 95 % confidence "
    "intervals from the Fisher information, the noise level estimated from the residuals, "
    "and a warning for every parameter the data cannot identify. The record starts at rest "
    "at t = 0."
)
EPILOG = (
    f"CSV columns: {', '.join(REQUIRED)} (t [s], ref and theta_load [rad]) and optionally u "
    "[V] (amplifier voltage after saturation, fitted too). Exit codes: 0 ok (identifiability "
    "warnings are printed to stderr), 1 the solver failed, 2 bad input."
)


def register(subparsers) -> None:
    p = subparsers.add_parser(NAME, help=HELP, description=DESCRIPTION, epilog=EPILOG)
    p.add_argument("data", type=Path, metavar="DATA.csv", help="measured closed-loop record")
    p.add_argument("--kp", type=float, required=True, help="position gain Kp [1] of the record")
    p.add_argument("--kd", type=float, default=0.0, help="velocity gain Kd [1] (default 0)")
    p.add_argument(
        "--estimate",
        default="Le,Tc,B",
        metavar="NAMES",
        help="comma-separated parameters to estimate (default %(default)s), e.g. Le,Tc,B,Kh,tau",
    )
    p.add_argument(
        "--initial",
        action="append",
        default=[],
        metavar="NAME=VALUE",
        help="starting value [SI] of an estimated parameter (repeatable; default: the preset)",
    )
    p.add_argument("--no-u", action="store_true", help="ignore the u column even if present")
    p.add_argument(
        "--interval", type=int, default=20, help="samples per shooting interval (default 20)"
    )
    p.add_argument("--json", action="store_true", help="print a JSON object instead of a table")
    add_param_options(p)
    add_progress_options(p)
    p.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    params = params_from_args(args)
    kp, kd = check_gain("--kp", args.kp), check_gain("--kd", args.kd)
    names = [n.strip() for n in args.estimate.split(",") if n.strip()]
    if not names:
        raise UsageError(f"--estimate {args.estimate!r}: name at least one parameter")
    for n in names:
        if n not in Params.names():
            raise UsageError(
                f"--estimate {args.estimate}: unknown parameter {n!r}; "
                f"known: {', '.join(Params.names())}"
            )
    initial: dict[str, float] = {}
    for text in args.initial:
        name, sep, raw = text.partition("=")
        name = name.strip()
        if not sep or name not in names:
            raise UsageError(f"--initial {text!r}: expected NAME=VALUE with NAME in --estimate")
        try:
            initial[name] = float(raw)
        except ValueError:
            raise UsageError(f"--initial {text!r}: {raw!r} is not a number") from None
    if args.interval < 1:
        raise UsageError(f"--interval {args.interval}: must be >= 1")
    try:
        data = load_measurement(args.data)
    except DataError as err:
        raise UsageError(f"DATA {args.data}: {err}") from None
    try:
        res = identify(
            Experiment(data, kp, kd, name=str(args.data)),
            params,
            names,
            initial=initial,
            use_u=not args.no_u,
            interval=args.interval,
            warn=False,
            progress=progress_from_args(args, "ehopt identify"),
        )
    except IdentificationError as err:
        raise UsageError(str(err)) from None
    for msg in res.issues:
        print(f"warning: {msg}", file=sys.stderr)
    if args.json:
        print(dumps({"command": "identify", "data": str(args.data), **res.to_dict()}), end="")
    else:
        print(
            f"{args.data}: {data.n} samples over {data.duration:g} s; kp = {kp:g}, kd = {kd:g}; "
            f"solver: {res.status} ({res.stats['iterations']} iterations, "
            f"{res.stats['wall_time_s']:.1f} s)"
        )
        noise = ", ".join(f"{k} {v:.3g}" for k, v in res.noise_std.items())
        print(f"noise std from residuals: {noise}")
        print(f"{'name':<6} {'estimate':>12} {'95 % CI':>27} {'rel':>8} {'unit':<10} status")
        for row in res.table():
            status = "ok" if row["identifiable"] else "NOT IDENTIFIABLE"
            print(
                f"{row['name']:<6} {row['estimate']:>12.5g} "
                f"[{row['ci95_low']:>12.5g}, {row['ci95_high']:>12.5g}] "
                f"{100 * row['relative_ci95']:>7.3g}% {row['unit']:<10} {status}"
            )
    if not res.success:
        print(f"error: the solver did not converge: {res.status}", file=sys.stderr)
        return 1
    return 0
