"""Options and handlers of ``ehopt identify`` and ``ehopt robustness`` (registered in `ehopt.cli`).

Both are thin layers over `ehopt.uq.identify.identify` and `ehopt.sim.sweep.monte_carlo`;
every option is checked before any solver runs, and bad input raises the
CLI's `UsageError` naming the option and its value.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
from pathlib import Path

from ehopt.io import dumps
from ehopt.model.params import Params
from ehopt.sim.data import REQUIRED, DataError, load_measurement
from ehopt.uq.identify import Experiment, IdentificationError, identify

IDENTIFY_HELP = "estimate model parameters from a measured closed-loop record (CSV)"
IDENTIFY_DESCRIPTION = (
    "Fit chosen parameters of the smooth servo model to a measured closed-loop record "
    "(the paper's controller with the gains given here) by multiple-shooting least squares "
    "(CasADi + IPOPT, Gauss-Newton Hessian), and print the estimates with 95 % confidence "
    "intervals from the Fisher information, the noise level estimated from the residuals, "
    "and a warning for every parameter the data cannot identify. The record starts at rest "
    "at t = 0."
)
IDENTIFY_EPILOG = (
    f"CSV columns: {', '.join(REQUIRED)} (t [s], ref and theta_load [rad]) and optionally u "
    "[V] (amplifier voltage after saturation, fitted too). Exit codes: 0 ok (identifiability "
    "warnings are printed to stderr), 1 the solver failed, 2 bad input."
)
ROBUST_HELP = "Monte-Carlo step responses of a P/PD design under parameter uncertainty"
ROBUST_DESCRIPTION = (
    "Simulate many closed-loop step responses of the exact model (stiction, saturation, "
    "deadband) with parameters drawn from an uncertainty TOML (ehopt/presets/uncertainty.toml "
    "documents the schema), batched in CasADi over the cores, and print the distributions of "
    "rise time, overshoot and final error, the probability of overshoot and the worst cases."
)
ROBUST_EPILOG = "Exit codes: 0 ok, 1 some simulations failed, 2 bad input."


def add_identify_arguments(p: argparse.ArgumentParser) -> None:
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


def _gain(option: str, value: float, usage_error) -> float:
    if not math.isfinite(value) or value < 0:
        raise usage_error(f"{option} {value}: must be a finite number >= 0")
    return value


def run_identify(args: argparse.Namespace, params: Params, usage_error) -> int:
    kp, kd = _gain("--kp", args.kp, usage_error), _gain("--kd", args.kd, usage_error)
    names = [n.strip() for n in args.estimate.split(",") if n.strip()]
    if not names:
        raise usage_error(f"--estimate {args.estimate!r}: name at least one parameter")
    for n in names:
        if n not in Params.names():
            raise usage_error(
                f"--estimate {args.estimate}: unknown parameter {n!r}; "
                f"known: {', '.join(Params.names())}"
            )
    initial: dict[str, float] = {}
    for text in args.initial:
        name, sep, raw = text.partition("=")
        name = name.strip()
        if not sep or name not in names:
            raise usage_error(f"--initial {text!r}: expected NAME=VALUE with NAME in --estimate")
        try:
            initial[name] = float(raw)
        except ValueError:
            raise usage_error(f"--initial {text!r}: {raw!r} is not a number") from None
    if args.interval < 1:
        raise usage_error(f"--interval {args.interval}: must be >= 1")
    try:
        data = load_measurement(args.data)
    except DataError as err:
        raise usage_error(f"DATA {args.data}: {err}") from None
    try:
        res = identify(
            Experiment(data, kp, kd, name=str(args.data)),
            params,
            names,
            initial=initial,
            use_u=not args.no_u,
            interval=args.interval,
            warn=False,
        )
    except IdentificationError as err:
        raise usage_error(str(err)) from None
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


def add_robustness_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--kp", type=float, required=True, help="position gain Kp [1], >= 0")
    p.add_argument("--kd", type=float, default=0.0, help="velocity gain Kd [1] (default 0)")
    p.add_argument("--samples", type=int, default=1000, help="parameter draws (default 1000)")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument(
        "--uncertainty",
        default="uncertainty",
        metavar="NAME|FILE.toml",
        help="parameter distributions (default: the shipped 'uncertainty' preset)",
    )
    p.add_argument("--amplitude", type=float, default=1.0, help="step size [rad] (default 1)")
    p.add_argument("--t-final", type=float, default=2.0, help="record length [s] (default 2)")
    p.add_argument(
        "--scheduler",
        default="threads",
        metavar="NAME|ADDRESS",
        help="threads (default), processes, dask-local or a Dask scheduler address",
    )
    p.add_argument("--json", action="store_true", help="print a JSON object instead of a table")


def run_robustness(args: argparse.Namespace, params: Params, usage_error) -> int:
    from ehopt.model.references import step
    from ehopt.model.uncertainty import UncertaintyError, load_uncertainty
    from ehopt.sim.sweep import SweepSpec, monte_carlo, sweep_executor

    kp, kd = _gain("--kp", args.kp, usage_error), _gain("--kd", args.kd, usage_error)
    if args.samples < 1:
        raise usage_error(f"--samples {args.samples}: must be >= 1")
    if not math.isfinite(args.amplitude) or args.amplitude == 0:
        raise usage_error(f"--amplitude {args.amplitude}: must be a finite non-zero step [rad]")
    n_steps = round(args.t_final / 1e-3)
    if not (
        math.isfinite(args.t_final) and n_steps >= 1 and abs(n_steps * 1e-3 - args.t_final) < 1e-9
    ):
        raise usage_error(f"--t-final {args.t_final}: must be a positive multiple of 1 ms")
    try:
        unc = load_uncertainty(args.uncertainty)
        samples = unc.sample(params, args.samples, seed=args.seed)
    except UncertaintyError as err:
        raise usage_error(f"--uncertainty {args.uncertainty}: {err}") from None
    sched = args.scheduler
    if sched not in ("threads", "processes", "dask-local") and "://" not in sched:
        raise usage_error(
            f"--scheduler {sched}: expected threads, processes, dask-local or tcp://host:port"
        )
    with sweep_executor(sched, os.cpu_count()) as (executor, info):
        spec = SweepSpec(step(args.amplitude), args.t_final, threads=info["threads_per_task"])
        mc = monte_carlo(
            params, kp, kd, unc, args.samples, spec, samples=samples, executor=executor
        )
    s = mc.summary
    if args.json:
        print(
            dumps({"command": "robustness", "kp": kp, "kd": kd, "summary": s, "stats": mc.stats}),
            end="",
        )
    else:
        print(
            f"{args.samples} draws from {unc.origin}; kp = {kp:g}, kd = {kd:g}; step "
            f"{args.amplitude:g} rad; {mc.stats['simulations_per_s']:.0f} simulations/s"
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
