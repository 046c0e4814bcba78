"""``ehopt mpc``: one NMPC closed loop on the exact plant -> CSV + metrics + solve times.

Options are checked with the shared helpers of `ehopt.cli.common` before any
solver is built; the NMPC modules are imported only when the command runs.
"""

from __future__ import annotations

import argparse
import csv
import math
from pathlib import Path
from typing import TextIO

from ehopt.cli.common import (
    UsageError,
    add_param_options,
    add_reference_options,
    check_json_with_stdout,
    check_out,
    check_samples,
    info_stream,
    is_stdout,
    params_from_args,
    reference_from_args,
    write_output,
)
from ehopt.io import dumps

NAME = "mpc"

HELP = "nonlinear MPC (real-time iteration or converged) on the exact servo: CSV, metrics, timing"
DESCRIPTION = (
    "Run the NMPC of ehopt.mpc.controller in closed loop on the exact plant of the preset's "
    "servo family (stick/slip friction, hard saturation, deadband), sampled with a "
    "zero-order hold every --dt seconds. Prediction model: the family's smoothed model "
    "with the preset's parameters (with --model-nominal: without the --set changes, which "
    "then act on the plant only), the family's default NMPC weights and settings "
    "(Family.mpc). Full state measured. The plant starts at rest at the reference's "
    "initial value (relative to the family's reference origin, the cylinder's x0). Prints "
    "step metrics (step reference) or tracking metrics, and the solve time per sample "
    "with the deadline misses, failures and fallbacks."
)


def columns(family) -> tuple[str, ...]:
    """The CSV's columns for ``family``: its simulation record's, then ``solve_ms``."""
    return (*(name for name, _ in family.csv_columns()), "solve_ms")


def _epilog() -> str:
    from ehopt.model.presets import FAMILIES

    shown = "; ".join(
        f"{f.name}: " + ", ".join(f"{c} [{u}]" for c, u in f.csv_columns()) + ", solve_ms [ms]"
        for f in FAMILIES.values()
    )
    defaults = "; ".join(
        f"{f.name} {1e3 * d.dt:g} ms, {d.horizon}, {d.fallback_kp:g}, {d.fallback_kd:g}"
        for f in FAMILIES.values()
        if f.mpc is not None and f.mpc.code is not None
        for d in (f.mpc.code.defaults,)
    )
    return (
        f"CSV columns per family: {shown} (absolute positions; u is the command held over "
        "the next sample, empty in the last row). Defaults of --dt, --horizon, --kp and --kd "
        f"are the family's (Family.mpc: {defaults}). "
        "Exit codes: 0 ok, 1 simulation failed, 2 bad input (nothing is written)."
    )


def register(subparsers) -> None:
    """Declare ``ehopt mpc`` and its options (units in every help text)."""
    p = subparsers.add_parser(NAME, help=HELP, description=DESCRIPTION, epilog=_epilog())
    p.add_argument(
        "--solver",
        choices=("rti", "sqp", "ipopt"),
        default="rti",
        help=(
            "rti = one SQP iteration per sample (real time), sqp = Gauss-Newton SQP to "
            "convergence, ipopt = IPOPT to convergence (default: %(default)s)"
        ),
    )
    add_reference_options(p)
    p.add_argument(
        "--t-final",
        type=float,
        required=True,
        metavar="SECONDS",
        help="end time [s], a multiple of --dt",
    )
    p.add_argument(
        "--dt",
        type=float,
        default=None,
        metavar="SECONDS",
        help="NMPC sample time Ts [s] (default: the family's)",
    )
    p.add_argument(
        "--horizon",
        type=int,
        default=None,
        metavar="N",
        help="prediction horizon [intervals of --dt] (default: the family's)",
    )
    p.add_argument(
        "--constraints",
        choices=("soft", "hard"),
        default="soft",
        help="no-overshoot constraints: soft = exact L-infinity penalty (default), hard",
    )
    p.add_argument(
        "--no-jit",
        action="store_true",
        help="do not compile the RTI's QP builder to C (slower, no compiler needed)",
    )
    p.add_argument(
        "--deadline",
        type=float,
        default=None,
        metavar="SECONDS",
        help="computation deadline per sample [s] (default: --dt)",
    )
    p.add_argument(
        "--kp",
        type=float,
        default=None,
        help="Kp [1] of the saturated PD fallback (default: the family's)",
    )
    p.add_argument(
        "--kd",
        type=float,
        default=None,
        help="Kd [1] of the saturated PD fallback (default: the family's)",
    )
    p.add_argument(
        "--model-nominal",
        action="store_true",
        help="the NMPC model ignores --set (plant/model mismatch experiments)",
    )
    p.add_argument(
        "--out",
        type=Path,
        default=None,
        metavar="FILE.csv",
        help=(
            "CSV file to write (optional); - writes it to standard output (the text summary "
            "then goes to standard error; --json is refused with it)"
        ),
    )
    p.add_argument("--json", action="store_true", help="print a JSON object instead of text")
    add_param_options(p)
    p.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    """Handler of ``ehopt mpc`` (validates every option before any solver runs)."""
    from ehopt.model.presets import family_of, load_preset
    from ehopt.mpc.config import OCPConfig, Weights
    from ehopt.mpc.controller import NMPC, MPCConfig, run_closed_loop
    from ehopt.sim.plant import SampledPlant

    plant_params = params_from_args(args)
    family = family_of(plant_params)
    if family.mpc is None:
        raise UsageError(f"--preset {args.preset}: the {family.name} family declares no NMPC")
    # the family's default NMPC settings (a family without an MPCCode: the options say all)
    defaults = None if family.mpc.code is None else family.mpc.code.defaults
    for name in ("dt", "horizon", "kp", "kd"):
        if getattr(args, name) is None:
            if defaults is None:
                raise UsageError(
                    f"--{name}: needed, the {family.name} family states no default NMPC "
                    "settings (MPCSpec.code)"
                )
            field = {"kp": "fallback_kp", "kd": "fallback_kd"}.get(name, name)
            setattr(args, name, getattr(defaults, field))
    weights = () if defaults is None else defaults.weights
    for option, value in (("--t-final", args.t_final), ("--dt", args.dt)):
        if not (math.isfinite(value) and value > 0):
            raise UsageError(f"{option} {value}: must be a finite number > 0 s")
    for option, value in (("--kp", args.kp), ("--kd", args.kd)):
        if not (math.isfinite(value) and value >= 0):
            raise UsageError(f"{option} {value}: must be a finite number >= 0")
    if args.deadline is not None and not (math.isfinite(args.deadline) and args.deadline > 0):
        raise UsageError(f"--deadline {args.deadline}: must be > 0 s")
    check_samples(args.t_final, args.dt)
    model_params = load_preset(args.preset) if args.model_nominal else plant_params
    ref, start = reference_from_args(args)
    out = None if args.out is None else check_out(args.out)
    check_json_with_stdout(out, args.json)
    try:
        ocp = OCPConfig(
            dt=args.dt,
            horizon=args.horizon,
            constraints=args.constraints,
            smoothing=family.default_smoothing,
            **({"weights": Weights(**dict(weights))} if weights else {}),
            **dict(() if defaults is None else defaults.ocp),
        )
        cfg = MPCConfig(
            ocp=ocp,
            solver=args.solver,
            jit=not args.no_jit,
            deadline_s=args.deadline,
            fallback_kp=args.kp,
            fallback_kd=args.kd,
            **(
                {}
                if defaults is None
                else {
                    "qp_solver": defaults.qp_solver,
                    "qp_violation_tol": defaults.qp_violation_tol,
                }
            ),
        )
    except ValueError as err:
        raise UsageError(str(err)) from None
    origin = float(family.reference_origin(plant_params))
    x0 = family.rest_state(plant_params, start if origin == 0.0 else origin + start)
    ctrl = NMPC(model_params, ref, cfg)
    plant = SampledPlant(plant_params, args.dt, x0)
    res = run_closed_loop(ctrl, plant, ref, args.t_final)
    names = columns(family)
    if out is not None:
        write_output(out, lambda fh: _write_csv(res, family, fh))
    kind = "step" if "step" in res.metrics else "tracking"
    metrics = res.metrics[kind]
    if args.json:
        print(
            dumps(
                {
                    "command": "mpc",
                    "solver": args.solver,
                    "reference": ref.describe(),
                    "dt_s": args.dt,
                    "horizon": args.horizon,
                    "constraints": args.constraints,
                    "jit": not args.no_jit,
                    "model_nominal": args.model_nominal,
                    "metrics_kind": kind,
                    "metrics": metrics,
                    "tracking": res.metrics["tracking"],
                    "effort_v2s": res.metrics["effort_v2s"],
                    "solve_time_ms": res.metrics["solve_time_ms"],
                    "deadline_s": cfg.deadline,
                    "deadline_misses": res.deadline_misses,
                    "failures": res.failures,
                    "fallbacks": res.fallbacks,
                    "statuses": res.statuses,
                    "samples": len(res.u),
                    "out": None if out is None else str(out),
                    "plant_params": plant_params.to_dict(),
                    "model_params": model_params.to_dict(),
                }
            ),
            end="",
        )
        return 0
    st = res.metrics["solve_time_ms"]
    info = info_stream(out)
    print(
        f"{ref.describe()}; NMPC {args.solver}, Ts = {1e3 * args.dt:g} ms, N = {args.horizon}, "
        f"{args.constraints} no-overshoot constraints; exact plant, t = 0..{args.t_final:g} s",
        file=info,
    )
    if out is not None:
        shown = "standard output" if is_stdout(out) else out
        print(f"wrote {shown} ({len(res.t)} rows; columns {', '.join(names)})", file=info)
    print(f"{kind} metrics:", file=info)
    for key, value in metrics.items():
        print(f"  {key:<18} {'n/a' if value is None else format(value, '.4g')}", file=info)
    print(
        f"solve time per sample: p50 {st['p50']:.3g} ms, p99 {st['p99']:.3g} ms, "
        f"max {st['max']:.3g} ms (deadline {1e3 * cfg.deadline:g} ms)",
        file=info,
    )
    print(
        f"samples {len(res.u)}: deadline misses {res.deadline_misses}, failures "
        f"{res.failures}, fallbacks {res.fallbacks}",
        file=info,
    )
    return 0


def _write_csv(res, family, fh: TextIO) -> None:
    """The closed loop's CSV (`columns` of ``family``) to the open text stream ``fh``."""
    writer = csv.writer(fh)
    writer.writerow(columns(family))
    others = [i for i in range(family.n_states) if i != family.friction.position_state]
    for k in range(len(res.t)):
        last = k == len(res.u)
        row = [res.t[k], res.ref[k], res.position[k], *res.x[k, others]]
        row += ["", ""] if last else [res.u[k], 1e3 * res.solve_times_s[k]]
        writer.writerow([v if v == "" else f"{v:.10g}" for v in row])
