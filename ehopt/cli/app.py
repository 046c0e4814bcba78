"""Command line ``ehopt``: a thin layer over the public API.

Subcommands
-----------
``ehopt simulate``  closed-loop simulation of the exact model -> CSV + metrics
``ehopt params``    the parameter table with units and provenance
``ehopt linearize`` trim + exact linearisation: Bode, root loci, margins -> DIR
``ehopt report``    regenerate report.html + report.md of a saved results folder
``ehopt mpc``       NMPC (real-time iteration or converged) on the exact plant -> CSV + timing

Adding a subcommand
-------------------
1. Write ``_add_<name>(subparsers) -> None`` that calls
   ``subparsers.add_parser("<name>", help=..., description=...)``, declares the
   options (put units in every help text) and ends with
   ``parser.set_defaults(handler=_run_<name>)``.
2. Write ``_run_<name>(args) -> int`` returning the exit code. Validate every
   option before any solver runs and raise `UsageError` naming the option and
   its value for bad input (exit 2); `ParameterError`, `ReferenceError` and
   `SimulationError` escaping a handler are reported on one line too (exit 2,
   2 and 1). Write output files with `_write_atomic`.
3. Append ``_add_<name>`` to `SUBCOMMANDS`.

Exit codes: 0 success, 1 simulation/solver failure, 2 bad input.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import tempfile
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from ehopt.io import dumps
from ehopt.model import references
from ehopt.model.params import ParameterError, Params, list_presets, load_preset
from ehopt.model.references import Reference, ReferenceError
from ehopt.sim.closed_loop import (
    CSV_COLUMNS,
    CSV_UNITS,
    SimResult,
    SimulationError,
    simulate,
    time_grid,
)

PROG = "ehopt"


class UsageError(Exception):
    """Bad command-line input; the message names the option and its value (exit 2)."""


class _Parser(argparse.ArgumentParser):
    """ArgumentParser that reports errors as one line (no usage dump) via `UsageError`."""

    def error(self, message: str):  # type: ignore[override]
        raise UsageError(f"{self.prog}: error: {message} (see '{self.prog} --help')")


# ----------------------------------------------------------------------------- shared options


def _add_param_options(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--preset",
        default="paper",
        metavar="NAME|FILE.toml",
        help=(
            "parameter preset: a shipped name (%(default)s = Table 1 of the paper, Ps = 70 bar, "
            "beta = 0 V and u_max = 1 V assumed) or a TOML file with the same layout "
            f"(shipped: {', '.join(list_presets())}; default: %(default)s)"
        ),
    )
    parser.add_argument(
        "--set",
        dest="sets",
        action="append",
        default=[],
        metavar="NAME=VALUE",
        help=(
            "override one parameter in SI units (repeatable), e.g. --set u_max=1.0 --set Tc=0; "
            f"names: {', '.join(f'{n} [{Params.unit(n)}]' for n in Params.names())}"
        ),
    )


def _params_from_args(args: argparse.Namespace) -> Params:
    """Preset plus ``--set`` overrides; every error names the option and value."""
    try:
        params = load_preset(args.preset)
    except ParameterError as err:
        raise UsageError(f"--preset {args.preset}: {err}") from None
    changes: dict[str, float] = {}
    for text in args.sets:
        name, sep, raw = text.partition("=")
        name = name.strip()
        if not sep:
            raise UsageError(f"--set {text!r}: expected NAME=VALUE, e.g. u_max=1.0")
        if name not in Params.names():
            raise UsageError(
                f"--set {text!r}: unknown parameter name {name!r}; "
                f"known names: {', '.join(Params.names())}"
            )
        try:
            value = float(raw)
        except ValueError:
            raise UsageError(f"--set {text!r}: value {raw!r} of {name} is not a number") from None
        changes[name] = value
    if changes:
        try:
            params = params.with_(**changes)
        except ParameterError as err:
            shown = " ".join(f"--set {n}={v:g}" for n, v in changes.items())
            raise UsageError(f"{shown}: {err}") from None
    return params


def _param_rows(params: Params) -> dict[str, dict]:
    return {row["name"]: {k: v for k, v in row.items() if k != "name"} for row in params.table()}


def _format_param(params: Params, name: str) -> str:
    src = params.provenance[name]
    note = f": {src.note}" if src.note else ""
    return f"{name} = {getattr(params, name):g} {params.unit(name)} ({src.kind}{note})"


def _write_atomic(path: Path, write: Callable[[Path], None]) -> None:
    """Write a file through ``write(tmp_path)`` in the target folder, then rename into place."""
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        write(Path(tmp))
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


# ----------------------------------------------------------------------------- simulate

_REF_KINDS = ("step", "sine", "ramp", "csv")


def _add_simulate(subparsers) -> None:
    p = subparsers.add_parser(
        "simulate",
        help="closed-loop simulation of the exact servo model, CSV output and metrics",
        description=(
            "Simulate the paper's controller u = Ka*(Kp*e1 + Kd*e2) [V] (e1 = Ks*ref - "
            "Ks*theta/n, e2 = -Kt*omega; kd = 0 is P-control, kd > 0 velocity feedback) on the "
            "exact model (stick/slip Coulomb friction, hard saturation at u_max, deadband beta). "
            "The plant starts at rest at theta_load = the reference's initial value (--initial, "
            "or the first CSV sample). Writes the CSV and prints step metrics (step reference) "
            "or tracking metrics (sine, ramp, csv)."
        ),
        epilog=(
            "CSV columns: "
            + ", ".join(f"{c} [{u}]" for c, u in zip(CSV_COLUMNS, CSV_UNITS, strict=True))
            + "; ref is the load-angle reference, u the amplifier voltage after saturation. "
            "Exit codes: 0 ok, 1 simulation failed, 2 bad input (nothing is written)."
        ),
    )
    p.add_argument("--kp", type=float, required=True, help="position gain Kp [1], >= 0")
    p.add_argument(
        "--kd", type=float, default=0.0, help="velocity-feedback gain Kd [1], >= 0 (default 0)"
    )
    p.add_argument(
        "--reference",
        choices=_REF_KINDS,
        default="step",
        help="load-angle reference shape (default: %(default)s)",
    )
    p.add_argument(
        "--amplitude",
        type=float,
        default=None,
        metavar="VALUE",
        help=(
            "step: signed step size [rad]; sine: amplitude [rad]; ramp: slope [rad/s] "
            "(default 1.0; not used with csv)"
        ),
    )
    p.add_argument(
        "--frequency",
        type=float,
        default=None,
        metavar="HZ",
        help="sine frequency [Hz] (sine only; default 1.0)",
    )
    p.add_argument(
        "--t-step",
        type=float,
        default=None,
        metavar="SECONDS",
        help="time of the step / start of the ramp [s], >= 0 (step, ramp; default 0)",
    )
    p.add_argument(
        "--initial",
        type=float,
        default=None,
        metavar="RAD",
        help=(
            "value before the step or ramp, offset of the sine [rad]; also the plant's "
            "initial load angle (step, sine, ramp; default 0)"
        ),
    )
    p.add_argument(
        "--reference-csv",
        type=Path,
        default=None,
        metavar="FILE",
        help="CSV with header columns t [s] and ref [rad] (required with --reference csv)",
    )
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
        choices=("flow", "eq8"),
        default="flow",
        help=(
            "model state form: flow = [theta, omega, p_load, q] (eqs. 1-5), eq8 = the paper's "
            "eq. (8) [theta, omega, p_load, dp_load/dt]; the CSV q column is then recovered "
            "from eq. (4) (default: %(default)s)"
        ),
    )
    _add_param_options(p)
    p.add_argument("--out", type=Path, required=True, metavar="FILE.csv", help="CSV file to write")
    p.add_argument(
        "--json",
        action="store_true",
        help="print a JSON object (metrics, gains, reference, parameters) instead of a table",
    )
    p.set_defaults(handler=_run_simulate)


def _finite(option: str, value: float | None) -> None:
    if value is not None and not math.isfinite(value):
        raise UsageError(f"{option} {value}: must be a finite number")


def _reference_from_args(args: argparse.Namespace) -> tuple[Reference, float]:
    """Build the reference; returns it and the plant's initial load angle [rad]."""
    kind = args.reference
    unused = {
        "step": ("--frequency", "--reference-csv"),
        "sine": ("--t-step", "--reference-csv"),
        "ramp": ("--frequency", "--reference-csv"),
        "csv": ("--amplitude", "--frequency", "--t-step", "--initial"),
    }[kind]
    for option in unused:
        value = getattr(args, option[2:].replace("-", "_"))
        if value is not None:
            raise UsageError(f"{option} {value}: not used with --reference {kind}")
    if kind == "csv":
        if args.reference_csv is None:
            raise UsageError("--reference csv needs --reference-csv FILE")
        try:
            ref = references.from_csv(args.reference_csv)
        except ReferenceError as err:
            raise UsageError(f"--reference-csv {args.reference_csv}: {err}") from None
        return ref, ref.values[0]
    amplitude = 1.0 if args.amplitude is None else args.amplitude
    initial = 0.0 if args.initial is None else args.initial
    t_step = 0.0 if args.t_step is None else args.t_step
    frequency = 1.0 if args.frequency is None else args.frequency
    for option, value in (
        ("--amplitude", amplitude),
        ("--initial", initial),
        ("--t-step", t_step),
        ("--frequency", frequency),
    ):
        _finite(option, value)
    if t_step < 0:
        raise UsageError(f"--t-step {t_step}: must be >= 0 s")
    if t_step >= args.t_final:
        raise UsageError(f"--t-step {t_step}: must be before --t-final {args.t_final} s")
    if kind == "step" and amplitude == 0:
        raise UsageError("--amplitude 0: a step needs a non-zero size [rad]")
    if kind == "sine" and frequency <= 0:
        raise UsageError(f"--frequency {frequency}: must be > 0 Hz")
    try:
        if kind == "step":
            ref = references.step(amplitude, t_step=t_step, initial=initial)
        elif kind == "sine":
            ref = references.sine(amplitude, frequency, offset=initial)
        else:
            ref = references.ramp(amplitude, t_start=t_step, initial=initial)
    except ReferenceError as err:  # checked above; kept so no traceback can escape
        raise UsageError(f"--reference {kind}: {err}") from None
    return ref, initial


def _check_out(path: Path) -> Path:
    if path.is_dir():
        raise UsageError(f"--out {path}: is a directory, expected a CSV file name")
    if not path.parent.is_dir():
        raise UsageError(f"--out {path}: folder {str(path.parent)!r} does not exist")
    if not os.access(path.parent, os.W_OK):
        raise UsageError(f"--out {path}: folder {str(path.parent)!r} is not writable")
    return path


def _eq8_flow_column(res: SimResult) -> np.ndarray:
    """No-load valve flow q [m^3/s] of an eq8-form result, from eq. (4) and eq. (1).

    eq. (4) gives the loaded flow Q = Vc/(4 Kh) p_load' + Vm omega + Le p_load;
    eq. (1) gives Q = q * ssqrt(1 - sign(q) p_load/Ps) with sign(q) = sign(Q).
    """
    p = res.params
    _, omega, p_load, dp = res.x.T
    flow = p.Vc / (4 * p.Kh) * dp + p.Vm * omega + p.Le * p_load
    arg = 1 - np.sign(flow) * p_load / p.Ps
    factor = np.sign(arg) * np.sqrt(np.abs(arg))
    with np.errstate(divide="ignore", invalid="ignore"):
        q = np.where(flow == 0, 0.0, flow / factor)
    if not np.all(np.isfinite(q)):
        k = int(np.flatnonzero(~np.isfinite(q))[0])
        raise SimulationError(
            f"cannot recover the valve flow q from the eq8 states at t = {res.t[k]:g} s "
            f"(p_load = {p_load[k]:g} Pa reaches Ps)",
            float(res.t[k]),
        )
    return q


def _write_csv(res: SimResult, path: Path) -> int:
    """Write the result's CSV atomically; returns the number of data rows."""
    if res.form == "flow":
        _write_atomic(path, res.to_csv)
        return len(res.t)
    table = np.column_stack(
        [res.t, res.ref, res.theta_load, res.x[:, 1], res.x[:, 2], _eq8_flow_column(res), res.u]
    )

    def write(tmp: Path) -> None:
        lines = [",".join(CSV_COLUMNS)]
        lines += [",".join(f"{v:.10g}" for v in row) for row in table]
        tmp.write_text("\n".join(lines) + "\n")

    _write_atomic(path, write)
    return len(res.t)


def _reference_info(ref: Reference) -> dict:
    info: dict = {"kind": ref.kind, "description": ref.describe()}
    if ref.kind == "step":
        info |= {
            "amplitude_rad": ref.amplitude,
            "initial_rad": ref.initial,
            "t_step_s": ref.t_start,
        }
    elif ref.kind == "sine":
        info |= {
            "amplitude_rad": ref.amplitude,
            "frequency_hz": ref.frequency_hz,
            "offset_rad": ref.initial,
        }
    elif ref.kind == "ramp":
        info |= {
            "slope_rad_per_s": ref.amplitude,
            "initial_rad": ref.initial,
            "t_start_s": ref.t_start,
        }
    else:
        info |= {"samples": len(ref.times)}
    return info


_STEP_ROWS = (
    ("rise_time_s", "rise time (10-90 %)", "s"),
    ("t10_s", "t10", "s"),
    ("t90_s", "t90", "s"),
    ("overshoot_pct", "overshoot", "%"),
    ("peak_time_s", "peak time", "s"),
    ("settling_time_s", "settling time (2 %)", "s"),
    ("final_error_pct", "final error (of step)", "%"),
    ("iae", "IAE", "rad s"),
    ("itae", "ITAE", "rad s^2"),
)
_TRACK_ROWS = (
    ("iae", "IAE", "rad s"),
    ("ise", "ISE", "rad^2 s"),
    ("rms_error", "RMS error", "rad"),
    ("max_abs_error", "max |error|", "rad"),
    ("final_abs_error", "final |error|", "rad"),
)


def _metric_lines(kind: str, metrics: dict) -> list[str]:
    rows = _STEP_ROWS if kind == "step" else _TRACK_ROWS
    lines = [f"{kind} metrics:"]
    for key, label, unit in rows:
        value = metrics[key]
        shown = "n/a" if value is None else f"{value:.4g} {unit}"
        lines.append(f"  {label:<24} {shown}")
    if kind == "step":
        if not metrics["rose"]:
            lines.append("  (did not reach 90 % of the step: rise time undefined)")
        if not metrics["settled"]:
            lines.append("  (did not settle in the 2 % band: settling time undefined)")
    return lines


def _run_simulate(args: argparse.Namespace) -> int:
    # Validate everything before the solver runs, so bad input writes nothing.
    for option in ("kp", "kd"):
        value = getattr(args, option)
        if not math.isfinite(value) or value < 0:
            raise UsageError(f"--{option} {value}: must be a finite number >= 0")
    for option, value in (("--t-final", args.t_final), ("--dt", args.dt)):
        _finite(option, value)
        if value <= 0:
            raise UsageError(f"{option} {value}: must be > 0 s")
    try:
        t = time_grid(args.t_final, args.dt)
    except ValueError:
        raise UsageError(
            f"--t-final {args.t_final}: must be a multiple of --dt {args.dt} s"
        ) from None
    params = _params_from_args(args)
    ref, theta0 = _reference_from_args(args)
    out = _check_out(args.out)
    x0 = np.array([theta0 * params.n, 0.0, 0.0, 0.0])

    res = simulate(params, args.kp, args.kd, ref, args.t_final, dt=args.dt, x0=x0, form=args.form)
    rows = _write_csv(res, out)
    kind = "step" if ref.kind == "step" else "tracking"
    metrics = (res.step_metrics() if kind == "step" else res.tracking_metrics()).to_dict()
    shown_params = [
        n for n in Params.names() if params.provenance[n].kind in ("assumption", "user")
    ]
    if args.json:
        print(
            dumps(
                {
                    "command": "simulate",
                    "success": res.success,
                    "message": res.message,
                    "gains": {"kp": res.kp, "kd": res.kd},
                    "reference": _reference_info(ref),
                    "form": res.form,
                    "model": "exact (stick/slip friction, hard saturation, deadband)",
                    "t_final_s": args.t_final,
                    "dt_s": args.dt,
                    "samples": len(t),
                    "out": str(out),
                    "csv_columns": dict(zip(CSV_COLUMNS, CSV_UNITS, strict=True)),
                    "metrics_kind": kind,
                    "metrics": metrics,
                    "final_theta_load_rad": res.theta_load[-1],
                    "friction_events": len(res.events),
                    "stats": res.stats,
                    "preset": str(args.preset),
                    "params": _param_rows(params),
                    "breakaway_voltage_V": params.breakaway_voltage,
                }
            ),
            end="",
        )
        return 0
    print(
        f"{ref.describe()}; kp = {res.kp:g}, kd = {res.kd:g}; exact model, {res.form} form; "
        f"t = 0..{args.t_final:g} s, dt = {args.dt:g} s"
    )
    print(f"wrote {out} ({rows} rows; columns {', '.join(CSV_COLUMNS)})")
    print("parameters (assumed or set here):")
    for name in shown_params:
        print(f"  {_format_param(params, name)}")
    print(f"breakaway valve voltage Tc*Le/(Vm*|Kx|) = {params.breakaway_voltage:.4g} V")
    print(f"friction stick/slip events: {len(res.events)}")
    print("\n".join(_metric_lines(kind, metrics)))
    return 0


# ----------------------------------------------------------------------------- params


def _add_params(subparsers) -> None:
    p = subparsers.add_parser(
        "params",
        help="print the parameter table (SI units, provenance)",
        description=(
            "Print every model parameter with its SI unit, its source (table1 = Table 1 of the "
            "paper, text = stated in the paper's text, assumption = not given by the paper, "
            "user = set here) and a note."
        ),
    )
    _add_param_options(p)
    p.add_argument("--json", action="store_true", help="print a JSON object instead of a table")
    p.set_defaults(handler=_run_params)


def _run_params(args: argparse.Namespace) -> int:
    params = _params_from_args(args)
    if args.json:
        data = {
            "preset": str(args.preset),
            "params": _param_rows(params),
            "derived": {"breakaway_voltage_V": params.breakaway_voltage},
        }
        print(dumps(data), end="")
        return 0
    rows = params.table()
    print(f"parameters (preset {args.preset}; SI units)")
    print(f"{'name':<6} {'value':>12} {'unit':<10} {'source':<10} note")
    for row in rows:
        note = row["note"] or row["description"]
        print(
            f"{row['name']:<6} {row['value']:>12.5g} {row['unit']:<10} {row['source']:<10} {note}"
        )
    print(f"derived: breakaway valve voltage Tc*Le/(Vm*|Kx|) = {params.breakaway_voltage:.4g} V")
    return 0


# ----------------------------------------------------------------------------- linearize


def _float_list(option: str, text: str | None) -> tuple[float, ...] | None:
    """Parse ``--amplitudes 0.01,1`` style lists of positive numbers."""
    if text is None:
        return None
    try:
        values = tuple(float(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise UsageError(f"{option} {text!r}: expected comma-separated numbers") from None
    if not values or not all(math.isfinite(v) and v > 0 for v in values):
        raise UsageError(f"{option} {text!r}: every value must be a positive finite number")
    return values


def _add_linearize(subparsers) -> None:
    from ehopt.linear.linearization import SCALINGS
    from ehopt.linear.trim import CONDITIONS, SIDES, load_operating_points

    sides = ", ".join(f"{k}={'|'.join(v)}" for k, v in SIDES.items())
    p = subparsers.add_parser(
        "linearize",
        help="linearise at an operating point: Bode, root loci, margins -> DIR",
        description=(
            "Trim the servo at an operating point, linearise it exactly (CasADi Jacobians, "
            "scaled states), and write Bode diagrams (the closed loop overlaid with the first "
            "harmonic of exact-model sine sweeps), root loci over Kp and Kd, poles/zeros, a "
            "small-step linear-vs-exact check, summary.json and linearization.json (A, B, C, D, "
            "names, units, operating point, regime, poles, omega_h, delta_h, margins) and the "
            "report (report.html, report.md) to DIR. "
            "An untrimmable point is an error (exit 2) and nothing is written."
        ),
    )
    _add_param_options(p)
    p.add_argument(
        "--op",
        action="append",
        default=[],
        metavar="NAME|KEY=VALUE",
        help=(
            "operating point (repeatable): a named point "
            f"({', '.join(load_operating_points())}) and/or conditions in SI units, at most two "
            f"of {', '.join(CONDITIONS)} (u [V], omega [rad/s], p_load [Pa], t_load [N m]) plus "
            f"theta [rad], and kink sides {sides}; default: rest"
        ),
    )
    p.add_argument("--ops-file", type=Path, default=None, metavar="FILE.toml",
                   help="TOML file of named operating points (default: shipped)")  # fmt: skip
    p.add_argument("--kp", type=float, default=3.0, help="position gain Kp [1] (default 3)")
    p.add_argument("--kd", type=float, default=3.0, help="velocity gain Kd [1] (default 3)")
    p.add_argument(
        "--scaling",
        choices=sorted(SCALINGS),
        default="MPa_Lmin",
        help="units of the linear states (default %(default)s: rad, rad/s, MPa, L/min)",
    )
    p.add_argument("--quick", action="store_true", help="small sine sweep, short simulations")
    p.add_argument("--no-sweep", dest="sweep", action="store_false",
                   help="skip the nonlinear sine sweep")  # fmt: skip
    p.add_argument("--amplitudes", default=None, metavar="A1,A2,...",
                   help="sweep amplitudes [rad, load angle], e.g. 0.01,0.1,1")  # fmt: skip
    p.add_argument("--frequencies", default=None, metavar="F1,F2,...",
                   help="sweep frequencies [Hz], e.g. 0.5,3,20")  # fmt: skip
    p.add_argument("--out", type=Path, required=True, metavar="DIR",
                   help="results folder (replaced as a whole)")  # fmt: skip
    p.set_defaults(handler=_run_linearize)


def _run_linearize(args: argparse.Namespace) -> int:
    from ehopt.io import write_results
    from ehopt.linear.linearization import SCALINGS
    from ehopt.linear.study import run
    from ehopt.linear.trim import TrimError, parse_op

    params = _params_from_args(args)
    for option, value in (("--kp", args.kp), ("--kd", args.kd)):
        if not math.isfinite(value):
            raise UsageError(f"{option} {value}: must be a finite number")
    if args.kp <= 0:
        raise UsageError(f"--kp {args.kp:g}: must be > 0 (the loop needs position feedback)")
    if args.kd < 0:
        raise UsageError(f"--kd {args.kd:g}: must be >= 0")
    amplitudes = _float_list("--amplitudes", args.amplitudes)
    frequencies = _float_list("--frequencies", args.frequencies)
    out = args.out
    if out.exists() and not out.is_dir():
        raise UsageError(f"--out {out}: exists and is not a folder")
    if not out.resolve().parent.is_dir():
        raise UsageError(f"--out {out}: parent folder {str(out.resolve().parent)!r} does not exist")
    try:
        spec = parse_op(args.op or ["rest"], args.ops_file)
        result = run(
            params,
            spec,
            args.kp,
            args.kd,
            quick=args.quick,
            sweep=args.sweep,
            amplitudes=amplitudes,
            frequencies=frequencies,
            scaling=SCALINGS[args.scaling],
        )
    except TrimError as err:
        raise UsageError(f"--op {' '.join(args.op) or 'rest'}: {err}") from None
    path = write_results(out, result.summary, result.figures, result.files, study="linearize")
    from ehopt.report.builders import build_report
    from ehopt.report.document import write_report

    write_report(build_report(path), path)  # from the saved folder, as `ehopt report` does
    s, m = result.summary, result.summary["margins"]
    print(f"operating point: {spec.describe()}")
    print(f"regime: {s['regime']}")
    for note in s["linearization_notes"]:
        print(f"kink: {note}")
    print(f"omega_h = {s['omega_h_rad_s']:.4g} rad/s, delta_h = {s['delta_h']:.4g}")
    print(
        f"Kp = {args.kp:g}, Kd = {args.kd:g}: gain margin {m.gain_margin_db:.3g} dB "
        f"(at {m.phase_crossover_rad_s:.4g} rad/s), phase margin {m.phase_margin_deg:.3g} deg "
        f"(at {m.gain_crossover_rad_s:.4g} rad/s), closed-loop bandwidth "
        f"{m.bandwidth_rad_s:.4g} rad/s, {'stable' if m.stable else 'UNSTABLE'}"
    )
    print(f"wrote {path}")
    return 0


# ----------------------------------------------------------------------------- report


def _add_report(subparsers) -> None:
    from ehopt.report.builders import BUILDERS

    p = subparsers.add_parser(
        "report",
        help="regenerate report.html and report.md of a saved results folder (no re-solving)",
        description=(
            "Build the design report of a results folder written by a study (summary.json and "
            "its PNG figures) and write report.html (self-contained: figures and equations "
            "embedded, viewable offline) and report.md (links the PNGs beside it) into that "
            "folder. Only saved results are read: nothing is simulated or solved. Studies with "
            f"a report: {', '.join(sorted(BUILDERS))}."
        ),
        epilog="Exit codes: 0 ok, 2 bad input (no folder, no summary.json, unknown study).",
    )
    p.add_argument(
        "results_dir", type=Path, metavar="RESULTS_DIR", help="results folder, e.g. results/paper"
    )
    p.set_defaults(handler=_run_report)


def _run_report(args: argparse.Namespace) -> int:
    from ehopt.report.builders import ReportError, build_report
    from ehopt.report.document import write_report

    try:
        report = build_report(args.results_dir)
    except ReportError as err:
        raise UsageError(f"RESULTS_DIR {args.results_dir}: {err}") from None
    html_path, md_path = write_report(report, args.results_dir)
    print(f"wrote {html_path}")
    print(f"wrote {md_path}")
    return 0


# ----------------------------------------------------------------------------- mpc


def _add_mpc(subparsers) -> None:
    from ehopt import cli_mpc  # options and handler live there

    p = subparsers.add_parser(
        "mpc", help=cli_mpc.HELP, description=cli_mpc.DESCRIPTION, epilog=cli_mpc.EPILOG
    )
    cli_mpc.add_arguments(p)
    _add_param_options(p)
    p.set_defaults(handler=_run_mpc)


def _run_mpc(args: argparse.Namespace) -> int:
    from ehopt.cli import mpc as cli_mpc

    return cli_mpc.run(args)


# ----------------------------------------------------------------------------- identify, robustness


def _add_identify(subparsers) -> None:
    from ehopt.cli import identify as ci  # options and handler live there

    p = subparsers.add_parser(
        "identify",
        help=ci.IDENTIFY_HELP,
        description=ci.IDENTIFY_DESCRIPTION,
        epilog=ci.IDENTIFY_EPILOG,
    )
    ci.add_identify_arguments(p)
    _add_param_options(p)
    p.set_defaults(handler=_run_identify)


def _run_identify(args: argparse.Namespace) -> int:
    from ehopt.cli import identify as cli_identify

    return cli_identify.run_identify(args, _params_from_args(args), UsageError)


def _add_robustness(subparsers) -> None:
    from ehopt.cli import identify as ci

    p = subparsers.add_parser(
        "robustness",
        help=ci.ROBUST_HELP,
        description=ci.ROBUST_DESCRIPTION,
        epilog=ci.ROBUST_EPILOG,
    )
    ci.add_robustness_arguments(p)
    _add_param_options(p)
    p.set_defaults(handler=_run_robustness)


def _run_robustness(args: argparse.Namespace) -> int:
    from ehopt.cli import identify as cli_identify

    return cli_identify.run_robustness(args, _params_from_args(args), UsageError)


# ----------------------------------------------------------------------------- tune


def _add_tune(subparsers) -> None:
    from ehopt import cli_tune  # options and handler live there

    p = subparsers.add_parser(
        "tune", help=cli_tune.HELP, description=cli_tune.DESCRIPTION, epilog=cli_tune.EPILOG
    )
    cli_tune.add_arguments(p)
    p.set_defaults(handler=_run_tune)


def _run_tune(args: argparse.Namespace) -> int:
    from ehopt.cli import tune as cli_tune

    return cli_tune.run(args, UsageError)


# ----------------------------------------------------------------------------- entry point

SUBCOMMANDS: list[Callable[[argparse._SubParsersAction], None]] = [
    _add_simulate,
    _add_params,
    _add_linearize,
    _add_report,
    _add_mpc,
    _add_identify,
    _add_robustness,
    _add_tune,
]


def build_parser() -> argparse.ArgumentParser:
    """The ``ehopt`` argument parser with every subcommand of `SUBCOMMANDS`."""
    parser = _Parser(
        prog=PROG,
        description=(
            "ehopt: model-based design of the electro-hydraulic rotary position servo of "
            "Aly's paper (Moog servovalve, axial-piston motor, 70 bar). SI units throughout; "
            "run 'ehopt <command> --help' for the options of each command."
        ),
    )
    sub = parser.add_subparsers(dest="command", metavar="<command>", required=True)
    for add in SUBCOMMANDS:
        add(sub)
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


if __name__ == "__main__":
    raise SystemExit(main())
