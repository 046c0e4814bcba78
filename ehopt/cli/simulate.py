"""``ehopt simulate``: one closed loop of the exact servo model -> CSV + metrics."""

from __future__ import annotations

import argparse
import math
from pathlib import Path
from typing import TextIO

import numpy as np

from ehopt.cli.common import (
    UsageError,
    add_implementation_options,
    add_param_options,
    add_reference_options,
    check_finite,
    check_json_with_stdout,
    check_out,
    check_samples,
    format_param,
    implementation_from_args,
    info_stream,
    is_stdout,
    param_rows,
    params_from_args,
    reference_from_args,
    write_output,
)
from ehopt.io import dumps
from ehopt.model.families import FAMILIES
from ehopt.model.family import Quantity
from ehopt.model.references import Reference
from ehopt.sim.closed_loop import SimResult, SimulationError, simulate

NAME = "simulate"


def register(subparsers) -> None:
    p = subparsers.add_parser(
        NAME,
        help="closed-loop simulation of the exact servo model, CSV output and metrics",
        description=(
            "Simulate the paper's controller u = Ka*(Kp*e1 + Kd*e2) [V] (rotary: e1 = Ks*ref - "
            "Ks*theta/n, e2 = -Kt*omega; cylinder: u = Ka*(Kp*Ks*(x_ref - x) - Kd*Kt*v), "
            "positive u extends; kd = 0 is P-control, kd > 0 velocity feedback) on the "
            "exact model (stick/slip Coulomb friction, hard saturation at u_max, deadband beta). "
            "The plant starts at rest at the reference's initial value (--initial, or the first "
            "CSV sample); a cylinder's references are relative to its x0 (--amplitude 0.05 steps "
            "from x0 to x0 + 50 mm) and it starts at its null pressures. Writes the CSV and "
            "prints step metrics (step reference) or tracking metrics (sine, ramp, csv)."
        ),
        epilog=(
            "CSV columns: "
            + "; ".join(
                f"{f.name}: " + ", ".join(f"{c} [{u}]" for c, u in f.csv_columns())
                for f in FAMILIES.values()
            )
            + " (absolute positions; ref is the position reference, u the amplifier voltage "
            "after saturation). Exit codes: 0 ok, 1 simulation failed, 2 bad input (nothing "
            "is written)."
        ),
    )
    p.add_argument("--kp", type=float, required=True, help="position gain Kp [1], >= 0")
    p.add_argument(
        "--kd", type=float, default=0.0, help="velocity-feedback gain Kd [1], >= 0 (default 0)"
    )
    add_reference_options(p)
    p.add_argument(
        "--t-final",
        type=float,
        required=True,
        metavar="SECONDS",
        help="simulation end time [s], a multiple of --dt",
    )
    p.add_argument(
        "--dt",
        type=float,
        default=1e-3,
        metavar="SECONDS",
        help="output sample time [s] (default %(default)g)",
    )
    p.add_argument(
        "--form",
        default=None,
        metavar="FORM",
        help=(
            "state form of the family's model (default: its first; "
            + "; ".join(f"{f.name}: {', '.join(f.forms)}" for f in FAMILIES.values())
            + "); a record of another form writes the first form's CSV columns, its states "
            "recovered (rotary eq8, the paper's eq. (8) states: q from eq. (4))"
        ),
    )
    add_param_options(p)
    add_implementation_options(p)
    p.add_argument(
        "--out",
        type=Path,
        required=True,
        metavar="FILE.csv",
        help=(
            "CSV file to write; - writes it to standard output (the text summary then goes to "
            "standard error; --json is refused with it)"
        ),
    )
    p.add_argument(
        "--json",
        action="store_true",
        help="print a JSON object (metrics, gains, reference, parameters) instead of a table",
    )
    p.set_defaults(handler=run)


def _write_csv(res: SimResult, path: Path) -> int:
    """Write the result's CSV to ``path`` (``-``: standard output); returns the data rows.

    A run in another state form than the family's first writes the first form's columns,
    its states recovered by the family (`Family.form_states`: the rotary's eq8 -> q).
    """
    family = type(res.params).family
    if res.form == family.forms[0]:
        write_output(path, res.write_csv)
        return len(res.t)
    x = family.form_states(res.form, res.x, res.params)
    lost = np.flatnonzero(~np.all(np.isfinite(x), axis=-1))
    if lost.size:
        k = int(lost[0])
        raise SimulationError(
            f"cannot recover the {family.forms[0]} states from the {res.form} states at "
            f"t = {res.t[k]:g} s (x = {np.array2string(res.x[k], precision=4)})",
            float(res.t[k]),
        )
    position = family.friction.position_state
    rest = [x[:, i] for i in range(family.n_states) if i != position]
    table = np.column_stack([res.t, res.ref, res.position, *rest, res.u])
    header = ",".join(name for name, _ in family.csv_columns())

    def write(fh: TextIO) -> None:
        fh.write(header + "\n")
        fh.writelines(",".join(f"{v:.10g}" for v in row) + "\n" for row in table)

    write_output(path, write)
    return len(res.t)


def _reference_info(ref: Reference, position: Quantity, origin: float) -> dict:
    """The reference as JSON, values in the unit of the family's ``position`` (their keys
    name it: ``amplitude_rad``, ``amplitude_m``); ``origin``: the position of reference 0
    (``origin_<unit>``, given where it is not 0: the cylinder's x0)."""
    unit = position.unit
    info: dict = {"kind": ref.kind, "description": ref.describe(unit) + _relative(position, origin)}
    if origin != 0.0:
        info[f"origin_{unit}"] = origin
    if ref.kind == "step":
        info |= {
            f"amplitude_{unit}": ref.amplitude,
            f"initial_{unit}": ref.initial,
            "t_step_s": ref.t_start,
        }
    elif ref.kind == "sine":
        info |= {
            f"amplitude_{unit}": ref.amplitude,
            "frequency_hz": ref.frequency_hz,
            f"offset_{unit}": ref.initial,
        }
    elif ref.kind == "ramp":
        info |= {
            f"slope_{unit}_per_s": ref.amplitude,
            f"initial_{unit}": ref.initial,
            "t_start_s": ref.t_start,
        }
    else:
        info |= {"samples": len(ref.times)}
    return info


def _relative(position: Quantity, origin: float) -> str:
    """`` from x0 = 0.15 m`` for references relative to a non-zero origin, else ``""``."""
    return "" if origin == 0.0 else f" from {position.name}0 = {origin:g} {position.unit}"


# (key, label, unit: "{y}" stands for the family's position unit)
_STEP_ROWS = (
    ("rise_time_s", "rise time (10-90 %)", "s"),
    ("t10_s", "t10", "s"),
    ("t90_s", "t90", "s"),
    ("overshoot_pct", "overshoot", "%"),
    ("peak_time_s", "peak time", "s"),
    ("settling_time_s", "settling time (2 %)", "s"),
    ("final_error_pct", "final error (of step)", "%"),
    ("iae", "IAE", "{y} s"),
    ("itae", "ITAE", "{y} s^2"),
)
_TRACK_ROWS = (
    ("iae", "IAE", "{y} s"),
    ("ise", "ISE", "{y}^2 s"),
    ("rms_error", "RMS error", "{y}"),
    ("max_abs_error", "max |error|", "{y}"),
    ("final_abs_error", "final |error|", "{y}"),
)


def _metric_lines(kind: str, metrics: dict, position_unit: str) -> list[str]:
    rows = _STEP_ROWS if kind == "step" else _TRACK_ROWS
    lines = [f"{kind} metrics:"]
    for key, label, unit in rows:
        value = metrics[key]
        shown = "n/a" if value is None else f"{value:.4g} {unit.format(y=position_unit)}"
        lines.append(f"  {label:<24} {shown}")
    if kind == "step":
        if not metrics["rose"]:
            lines.append("  (did not reach 90 % of the step: rise time undefined)")
        if not metrics["settled"]:
            lines.append("  (did not settle in the 2 % band: settling time undefined)")
    return lines


def run(args: argparse.Namespace) -> int:
    # Validate everything before the solver runs, so bad input writes nothing.
    for option in ("kp", "kd"):
        value = getattr(args, option)
        if not math.isfinite(value) or value < 0:
            raise UsageError(f"--{option} {value}: must be a finite number >= 0")
    for option, value in (("--t-final", args.t_final), ("--dt", args.dt)):
        check_finite(option, value)
        if value <= 0:
            raise UsageError(f"{option} {value}: must be > 0 s")
    samples = check_samples(args.t_final, args.dt)
    params = params_from_args(args)
    ref, theta0 = reference_from_args(args)
    out = check_out(args.out)
    check_json_with_stdout(out, args.json)
    family = type(params).family
    implementation = implementation_from_args(args, family)
    form = family.forms[0] if args.form is None else args.form
    if form not in family.forms:
        raise UsageError(f"--form {args.form}: the {family.name} family has forms {family.forms}")
    if implementation is not None and form != family.forms[0]:
        raise UsageError(f"--form {args.form}: a sampled controller runs on the flow form")
    origin = float(family.reference_origin(params))
    x0 = family.rest_state(params, theta0 if origin == 0.0 else origin + theta0)
    if implementation is not None:
        ts, dt = implementation.sample_time_s, args.dt
        if not (_whole(ts / dt) or _whole(dt / ts)):
            raise UsageError(
                f"--sample-time {ts:g}: it or --dt {dt:g} s must be a whole multiple of the other"
            )
        if not _whole(args.t_final / min(ts, dt)):
            raise UsageError(
                f"--t-final {args.t_final}: must be a multiple of --sample-time {ts:g} s"
            )

    res = simulate(
        params,
        args.kp,
        args.kd,
        ref,
        args.t_final,
        dt=args.dt,
        x0=x0,
        form=form,
        implementation=implementation,
    )
    rows = _write_csv(res, out)
    kind = "step" if ref.kind == "step" else "tracking"
    metrics = (res.step_metrics() if kind == "step" else res.tracking_metrics()).to_dict()
    shown_params = [
        n for n in type(params).names() if params.provenance[n].kind in ("assumption", "user")
    ]
    derived = family.derived(params)
    columns = dict(res.csv_columns())
    pos = family.position.quantity
    if args.json:
        print(
            dumps(
                {
                    "command": "simulate",
                    "success": res.success,
                    "message": res.message,
                    "gains": {"kp": res.kp, "kd": res.kd},
                    "reference": _reference_info(ref, pos, origin),
                    "form": res.form,
                    "model": "exact (stick/slip friction, hard saturation, deadband)",
                    "controller": (
                        "analog" if implementation is None else implementation.describe(family)
                    ),
                    "implementation": None if implementation is None else implementation.to_dict(),
                    "t_final_s": args.t_final,
                    "dt_s": args.dt,
                    "samples": samples,
                    "out": str(out),
                    "family": family.name,
                    "csv_columns": columns,
                    "metrics_kind": kind,
                    "metrics": metrics,
                    f"final_{pos.name}_{pos.unit.replace('/', '_')}": res.position[-1],
                    "friction_events": len(res.events),
                    "stats": res.stats,
                    "preset": str(args.preset),
                    "params": param_rows(params),
                    **{name: value for name, (value, _, _) in derived.items()},
                }
            ),
            end="",
        )
        return 0
    info = info_stream(out)
    print(
        f"{ref.describe(pos.unit)}{_relative(pos, origin)}; kp = {res.kp:g}, kd = {res.kd:g}; "
        f"exact model, {res.form} form; "
        f"t = 0..{args.t_final:g} s, dt = {args.dt:g} s",
        file=info,
    )
    if implementation is not None:
        print(f"controller: {implementation.describe(family)}", file=info)
    shown_out = "standard output" if is_stdout(out) else out
    print(f"wrote {shown_out} ({rows} rows; columns {', '.join(columns)})", file=info)
    print("parameters (assumed or set here):", file=info)
    for name in shown_params:
        print(f"  {format_param(params, name)}", file=info)
    for value, unit, text in derived.values():
        print(f"{text} = {value:.4g} {unit}", file=info)
    print(f"friction stick/slip events: {len(res.events)}", file=info)
    print("\n".join(_metric_lines(kind, metrics, pos.unit)), file=info)
    return 0


def _whole(ratio: float) -> bool:
    return round(ratio) >= 1 and abs(round(ratio) - ratio) <= 1e-9 * ratio
