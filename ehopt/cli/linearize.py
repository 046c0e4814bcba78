"""``ehopt linearize``: trim + exact linearisation at an operating point -> results folder."""

from __future__ import annotations

import argparse
import math
from pathlib import Path

from ehopt.cli.common import (
    UsageError,
    add_param_options,
    float_list,
    params_from_args,
    reject_stdout,
)

NAME = "linearize"
DEFAULT = "MPa_Lmin"  # --scaling of a family's own study
# options only a family's own study (`Family.linear_study`) reads: (dest, option)
_OWN_STUDY = (("ops_file", "--ops-file"), ("scaling", "--scaling"), ("amplitudes", "--amplitudes"),
              ("frequencies", "--frequencies"), ("quick", "--quick"))  # fmt: skip


def register(subparsers) -> None:
    from ehopt.linear.linearization import SCALINGS
    from ehopt.linear.rotary.operating_points import CONDITIONS, SIDES, load_operating_points

    sides = ", ".join(f"{k}={'|'.join(v)}" for k, v in SIDES.items())
    p = subparsers.add_parser(
        NAME,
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
    add_param_options(p)
    p.add_argument(
        "--op",
        action="append",
        default=[],
        metavar="NAME|KEY=VALUE",
        help=(
            "operating point. A family with its own linearisation study (the rotary servo; "
            "repeatable): a named point "
            f"({', '.join(load_operating_points())}) and/or conditions in SI units, at most two "
            f"of {', '.join(CONDITIONS)} (u [V], omega [rad/s], p_load [Pa], t_load [N m]) plus "
            f"theta [rad], and kink sides {sides}; default: rest. Any other family (the "
            "cylinder): one of its named points (Family.operating_points; a name it lacks is "
            "an error that lists them; default: its first)"
        ),
    )
    p.add_argument("--ops-file", type=Path, default=None, metavar="FILE.toml",
                   help="TOML file of named operating points (default: shipped; a family "
                        "with its own study only)")  # fmt: skip
    p.add_argument("--kp", type=float, default=3.0, help="position gain Kp [1] (default 3)")
    p.add_argument("--kd", type=float, default=3.0, help="velocity gain Kd [1] (default 3)")
    p.add_argument(
        "--scaling",
        choices=sorted(SCALINGS),
        default=None,
        help=(
            f"units of the linear states (a family with its own study; default {DEFAULT}: "
            "rad, rad/s, MPa, L/min)"
        ),
    )
    own = " (a family with its own study)"
    p.add_argument("--quick", action="store_true",
                   help="small sine sweep, short simulations" + own)  # fmt: skip
    p.add_argument("--no-sweep", dest="sweep", action="store_false",
                   help="skip the nonlinear sine sweep" + own)  # fmt: skip
    p.add_argument("--amplitudes", default=None, metavar="A1,A2,...",
                   help="sweep amplitudes [position unit: rad of load angle], e.g. "
                        "0.01,0.1,1" + own)  # fmt: skip
    p.add_argument("--frequencies", default=None, metavar="F1,F2,...",
                   help="sweep frequencies [Hz], e.g. 0.5,3,20" + own)  # fmt: skip
    p.add_argument("--out", type=Path, required=True, metavar="DIR",
                   help="results folder (replaced as a whole)")  # fmt: skip
    p.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    from ehopt.io import write_results
    from ehopt.linear.linearization import SCALINGS
    from ehopt.linear.rotary.operating_points import TrimError, parse_op

    params = params_from_args(args)
    for option, value in (("--kp", args.kp), ("--kd", args.kd)):
        if not math.isfinite(value):
            raise UsageError(f"{option} {value}: must be a finite number")
    if args.kp <= 0:
        raise UsageError(f"--kp {args.kp:g}: must be > 0 (the loop needs position feedback)")
    if args.kd < 0:
        raise UsageError(f"--kd {args.kd:g}: must be >= 0")
    amplitudes = float_list("--amplitudes", args.amplitudes)
    frequencies = float_list("--frequencies", args.frequencies)
    out = args.out
    reject_stdout("--out", out, "this command writes a folder: name a DIR")
    if out.exists() and not out.is_dir():
        raise UsageError(f"--out {out}: exists and is not a folder")
    if not out.resolve().parent.is_dir():
        raise UsageError(f"--out {out}: parent folder {str(out.resolve().parent)!r} does not exist")
    family = type(params).family
    if family.linear_study is None:  # the generic study of the family's named points
        return _run_family(args, params, out)
    study = _callable(family)
    try:
        spec = parse_op(args.op or ["rest"], args.ops_file)
        result = study(
            params,
            spec,
            args.kp,
            args.kd,
            quick=args.quick,
            sweep=args.sweep,
            amplitudes=amplitudes,
            frequencies=frequencies,
            scaling=SCALINGS[args.scaling or DEFAULT],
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


def _callable(family):
    """`Family.linear_study` of ``family`` as a callable (it or its ``"module:function"``)."""
    import importlib

    target = family.linear_study
    if callable(target):
        return target
    if isinstance(target, str) and target.count(":") == 1:
        module, name = target.split(":")
        try:
            fn = getattr(importlib.import_module(module), name)
        except (ImportError, AttributeError) as err:
            raise UsageError(f"Family.linear_study of {family.name!r}: {target!r} cannot be "
                             f"imported ({err})") from None  # fmt: skip
        if callable(fn):
            return fn
    raise UsageError(f"Family.linear_study of {family.name!r} = {target!r}: a callable or a "
                     "'module:function' path")  # fmt: skip


def _run_family(args: argparse.Namespace, params, out: Path) -> int:
    """``ehopt linearize`` of a family other than the seed's: `ehopt.linear.family_study`."""
    from ehopt.io import write_results
    from ehopt.linear.family_linear import FamilyTrimError
    from ehopt.linear.family_study import run_family_study
    from ehopt.report.builders import build_report
    from ehopt.report.document import write_report

    family = type(params).family
    names = list(family.operating_points(params))
    if len(args.op) > 1 or (args.op and args.op[0] not in names):
        raise UsageError(
            f"--op {' '.join(args.op)}: the {family.name} family has the named points "
            f"{', '.join(names)} (one at a time)"
        )
    for dest, option in (*_OWN_STUDY, ("sweep", "--no-sweep")):
        value = getattr(args, dest, None)
        if (not value) if dest == "sweep" else value:
            raise UsageError(
                f"{option}: not used with the {family.name} family (its study linearises "
                "its named points, no sine sweep)"
            )
    try:
        result = run_family_study(params, args.op[0] if args.op else None, args.kp, args.kd)
    except FamilyTrimError as err:
        raise UsageError(f"--op {' '.join(args.op) or names[0]}: {err}") from None
    path = write_results(out, result.summary, result.figures, study="linearize_family")
    write_report(build_report(path), path)
    for p in result.summary["points"]:
        m = p["margins"]
        closed = p.get("omega_h_closed_form_rad_s")
        extra = "" if closed is None else f" (closed form {closed:.4g})"
        gm = m["gain_margin_db"]
        gm_text = "inf" if gm is None or gm == float("inf") else f"{gm:.3g}"
        mode = (
            "no oscillatory mode"
            if p["omega_h_rad_s"] is None
            else f"omega_h = {p['omega_h_rad_s']:.4g} rad/s{extra}, delta_h = {p['delta_h']:.3g}"
        )
        print(
            f"{p['name']}: {mode}; gain margin {gm_text} dB, phase margin "
            f"{m['phase_margin_deg']:.3g} deg, {'stable' if m['stable'] else 'UNSTABLE'}"
        )
    print(f"wrote {path}")
    return 0
