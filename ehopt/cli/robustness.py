"""``ehopt robustness``: Monte-Carlo step responses of a P/PD design under parameter uncertainty.

A thin layer over `ehopt.sim.sweep.monte_carlo`; every option is checked
before any simulation runs, and bad input raises `UsageError`.
"""

from __future__ import annotations

import argparse
import math
import os

from ehopt.cli.common import (
    UsageError,
    add_param_options,
    add_progress_options,
    check_gain,
    params_from_args,
    progress_from_args,
)
from ehopt.io import dumps

NAME = "robustness"
HELP = "Monte-Carlo step responses of a P/PD design under parameter uncertainty"
DESCRIPTION = (
    "Simulate many closed-loop step responses of the exact model (stiction, saturation, "
    "deadband) with parameters drawn from an uncertainty TOML (ehopt/presets/uncertainty.toml "
    "documents the schema), batched in CasADi over the cores, and print the distributions of "
    "rise time, overshoot and final error, the probability of overshoot and the worst cases."
)
EPILOG = "Exit codes: 0 ok, 1 some simulations failed, 2 bad input."


def register(subparsers) -> None:
    p = subparsers.add_parser(NAME, help=HELP, description=DESCRIPTION, epilog=EPILOG)
    p.add_argument("--kp", type=float, required=True, help="position gain Kp [1], >= 0")
    p.add_argument("--kd", type=float, default=0.0, help="velocity gain Kd [1] (default 0)")
    p.add_argument("--samples", type=int, default=1000, help="parameter draws (default 1000)")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument(
        "--uncertainty",
        default=None,
        metavar="NAME|FILE.toml",
        help="parameter distributions (default: the preset family's shipped one, "
        "'uncertainty' for the rotary servo, 'uncertainty_cylinder' for the cylinder)",
    )
    p.add_argument(
        "--amplitude",
        type=float,
        default=None,
        help="step size from the family's origin [its position unit: rad, m] (default 1 for "
        "a family without a position range; a family with a stroke needs it given)",
    )
    p.add_argument("--t-final", type=float, default=2.0, help="record length [s] (default 2)")
    p.add_argument(
        "--scheduler",
        default="threads",
        metavar="NAME|ADDRESS",
        help="threads (default), processes, dask-local or a Dask scheduler address",
    )
    p.add_argument("--json", action="store_true", help="print a JSON object instead of a table")
    add_param_options(p)
    add_progress_options(p)
    p.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    params = params_from_args(args)
    from ehopt.model.presets import family_of
    from ehopt.model.references import step
    from ehopt.model.uncertainty import UncertaintyError, load_uncertainty, uncertainty_preset
    from ehopt.sim.sweep import SweepSpec, monte_carlo, sweep_executor

    family = family_of(params)
    unit = family.position.quantity.unit
    if args.amplitude is None:
        if family.limits(params).position is not None:
            raise UsageError(
                f"--amplitude: required for the {family.name} family (its position range "
                f"bounds the step), e.g. --amplitude 0.05 [{unit}]"
            )
        args.amplitude = 1.0
    if args.uncertainty is None:
        args.uncertainty = uncertainty_preset(family)

    kp, kd = check_gain("--kp", args.kp), check_gain("--kd", args.kd)
    if args.samples < 1:
        raise UsageError(f"--samples {args.samples}: must be >= 1")
    if not math.isfinite(args.amplitude) or args.amplitude == 0:
        raise UsageError(f"--amplitude {args.amplitude}: must be a finite non-zero step [{unit}]")
    n_steps = round(args.t_final / 1e-3)
    if not (
        math.isfinite(args.t_final) and n_steps >= 1 and abs(n_steps * 1e-3 - args.t_final) < 1e-9
    ):
        raise UsageError(f"--t-final {args.t_final}: must be a positive multiple of 1 ms")
    try:
        unc = load_uncertainty(args.uncertainty)
        if unc.params_type is not type(params):
            raise UncertaintyError(
                f"its parameters are the {unc.params_type.family.name} family's, the preset "
                f"is a {family.name} one"
            )
        samples = unc.sample(params, args.samples, seed=args.seed)
    except UncertaintyError as err:
        raise UsageError(f"--uncertainty {args.uncertainty}: {err}") from None
    sched = args.scheduler
    if sched not in ("threads", "processes", "dask-local") and "://" not in sched:
        raise UsageError(
            f"--scheduler {sched}: expected threads, processes, dask-local or tcp://host:port"
        )
    with sweep_executor(sched, os.cpu_count()) as (executor, info):
        spec = SweepSpec(step(args.amplitude), args.t_final, threads=info["threads_per_task"])
        mc = monte_carlo(
            params,
            kp,
            kd,
            unc,
            args.samples,
            spec,
            samples=samples,
            executor=executor,
            progress=progress_from_args(args, "ehopt robustness"),
        )
    s = mc.summary
    if args.json:
        print(
            dumps({"command": "robustness", "kp": kp, "kd": kd, "summary": s, "stats": mc.stats}),
            end="",
        )
    else:
        print(
            f"{args.samples} draws from {unc.origin}; {family.name} family; kp = {kp:g}, "
            f"kd = {kd:g}; step {args.amplitude:g} {unit}; "
            f"{mc.stats['simulations_per_s']:.0f} simulations/s"
        )
        print(
            f"P(overshoot > {s['overshoot_threshold_pct']:g} %) = "
            f"{s['probability_of_overshoot']:.3f} +- {s['probability_of_overshoot_std_error']:.3f}"
        )
        for key, label in (
            ("rise_time_s", "rise time [s]"),
            ("overshoot_pct", "overshoot [%]"),
            ("final_error_pct", "final error [%]"),
        ):
            d = s["distributions"][key]
            if d["count"] == 0:
                print(f"  {label:<18} undefined in every draw")
                continue
            print(
                f"  {label:<18} p5 {d['p5']:.4g}  median {d['median']:.4g}  p95 {d['p95']:.4g}  "
                f"max {d['max']:.4g}  ({d['undefined']} undefined)"
            )
        for key, w in s["worst_case"].items():
            print(
                f"  worst {key}: {w['value']:.4g} "
                f"(draw {w['sample']}, {w['temperature_degC']:.1f} degC)"
            )
    return 0 if mc.ok else 1
