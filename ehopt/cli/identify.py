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
from ehopt.model.families import FAMILIES
from ehopt.model.presets import family_of
from ehopt.sim.data import DataError, columns, load_measurement
from ehopt.uq.identification import Experiment, IdentificationError, identify

NAME = "identify"
HELP = "estimate model parameters from a measured closed-loop record (CSV)"
DESCRIPTION = (
    "Fit chosen parameters of the smooth model of the preset's servo family to a measured "
    "closed-loop record (the paper's controller with the gains given here) by "
    "multiple-shooting least squares (CasADi + IPOPT, Gauss-Newton Hessian), and print the "
    "estimates with 95 % confidence intervals from the Fisher information, the noise level "
    "estimated from the residuals, and a warning for every parameter the data cannot "
    "identify. The record starts at rest at t = 0."
)


def _columns_text() -> str:
    parts = []
    for family in FAMILIES.values():
        required, optional, units = columns(family)
        parts.append(
            f"{family.name}: {', '.join(f'{c} [{units[c]}]' for c in required)}, optionally "
            + ", ".join(f"{c} [{units[c]}]" for c in optional)
        )
    return "; ".join(parts)


EPILOG = (
    f"CSV columns by family ({_columns_text()}); ref and the position are absolute, u is the "
    "amplifier voltage after saturation; the optional columns are fitted when present (the "
    "other columns `ehopt simulate --out` writes are ignored). Exit codes: 0 ok "
    "(identifiability warnings are printed to stderr), 1 the solver failed, 2 bad input."
)


def register(subparsers) -> None:
    p = subparsers.add_parser(NAME, help=HELP, description=DESCRIPTION, epilog=EPILOG)
    p.add_argument("data", type=Path, metavar="DATA.csv", help="measured closed-loop record")
    p.add_argument("--kp", type=float, required=True, help="position gain Kp [1] of the record")
    p.add_argument("--kd", type=float, default=0.0, help="velocity gain Kd [1] (default 0)")
    p.add_argument(
        "--estimate",
        default=None,
        metavar="NAMES",
        help="comma-separated parameters to estimate (default: the family's, rotary "
        "Le,Tc,B, cylinder Fc,B,Ci,Kh), e.g. Le,Tc,B,Kh,tau",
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
        "--no-measured",
        action="store_true",
        help="ignore the family's other measured columns (cylinder: p_A, p_B) even if present",
    )
    p.add_argument(
        "--interval", type=int, default=20, help="samples per shooting interval (default 20)"
    )
    p.add_argument("--json", action="store_true", help="print a JSON object instead of a table")
    add_param_options(p)
    add_progress_options(p)
    p.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    params = params_from_args(args)
    family = family_of(params)
    table = type(params)
    kp, kd = check_gain("--kp", args.kp), check_gain("--kd", args.kd)
    text = ",".join(family.identification.estimate) if args.estimate is None else args.estimate
    names = [n.strip() for n in text.split(",") if n.strip()]
    if not names:
        raise UsageError(f"--estimate {text!r}: name at least one parameter")
    for n in names:
        if n not in table.names():
            raise UsageError(
                f"--estimate {text}: unknown parameter {n!r} of the {family.name} family; "
                f"known: {', '.join(table.names())}"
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
        data = load_measurement(args.data, family=family)
    except DataError as err:
        raise UsageError(f"DATA {args.data}: {err}") from None
    try:
        res = identify(
            Experiment(data, kp, kd, name=str(args.data)),
            params,
            names,
            initial=initial,
            use_u=not args.no_u,
            measured=() if args.no_measured else None,
            interval=args.interval,
            warn=False,
            progress=progress_from_args(args, "ehopt identify"),
        )
    except IdentificationError as err:
        raise UsageError(str(err)) from None
    for msg in res.issues:
        print(f"warning: {msg}", file=sys.stderr)
    if args.json:
        head = {"command": "identify", "data": str(args.data), "family": family.name}
        print(dumps({**head, **res.to_dict()}), end="")
    else:
        fitted = ", ".join(res.noise_std)
        print(
            f"{args.data}: {family.name} family ({family.title}); {data.n} samples over "
            f"{data.duration:g} s, fitted {fitted}; kp = {kp:g}, kd = {kd:g}; "
            f"solver: {res.status} ({res.stats['iterations']} iterations, "
            f"{res.stats['wall_time_s']:.1f} s)"
        )
        units = columns(family)[2]
        noise = ", ".join(f"{k} {v:.3g} {units[k]}" for k, v in res.noise_std.items())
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
