"""``ehopt export fmu``: the plant or the closed loop as an FMI 2.0 FMU (Linux x86-64)."""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
from pathlib import Path

from ehopt.cli.common import (
    UsageError,
    add_implementation_options,
    add_param_options,
    implementation_from_args,
    param_names_help,
    params_from_args,
    reject_stdout,
)
from ehopt.cli.export_pd import warn_uncertified
from ehopt.io import output_file_problem
from ehopt.model.families.rotary_params import parse_assignment
from ehopt.model.paramset import ParameterError, ParamSet
from ehopt.model.presets import family_of, list_presets

KIND = "fmu"
SUMMARY = "the plant or the closed loop as an FMI 2.0 FMU (Co-Simulation and Model Exchange)"


def _family_outputs() -> str:
    """Each shipped family's FMU input reference and outputs, for the help text."""
    from ehopt.model.families import FAMILIES

    parts = []
    for family in FAMILIES.values():
        pos, speed = family.position.quantity, family.speed.quantity
        names = [pos.name] + [n for n in family.state_names if n != family.state_names[0]]
        if pos.name in family.state_names:
            names = list(family.state_names)
        if speed.name not in names:
            names.insert(1, speed.name)
        parts.append(
            f"{family.name}: input {pos.name}_ref [{pos.unit}] (closed loop), outputs "
            + ", ".join(names)
        )
    return "; ".join(parts)


def register(subparsers) -> None:
    from ehopt.export.design import DESIGNS
    from ehopt.export.fmu import DEFAULT_H_INTERNAL, FMU_KINDS

    p = subparsers.add_parser(
        KIND,
        help=SUMMARY,
        description=(
            "Write an FMI 2.0 FMU of ehopt's exact servo model for Simulink, OpenModelica, "
            "Dymola, Hopsan or SimulationX: Co-Simulation (internal RK4 at a fixed step "
            f"h_internal = {DEFAULT_H_INTERNAL:g} s, a parameter, with every stick/slip switch "
            "located inside its step) and Model Exchange (event indicators for the stick/slip "
            "switches). 'plant': input u [V] (amplifier voltage before saturation); outputs the "
            "servo family's position and speed and its states. 'closed-loop': input the "
            "absolute position reference, the paper's PD law inside (analog, or sampled as the "
            "deployable design is built), outputs as the plant's plus u [V]. Every parameter of "
            "the family's model is a tunable FMU parameter with its unit and description. "
            f"The family is the preset's or the study's ({_family_outputs()})."
        ),
        epilog=(
            "Gains: --study DIR --design NAME, or --kp/--kd (closed-loop only). Parameters: the "
            "study's plant (with --study), else --preset; --set overrides either. Exit codes: "
            "0 ok, 1 build failure (no C compiler, compiler error), 2 bad input (nothing is "
            "written)."
        ),
    )
    p.add_argument("--kind", required=True, choices=FMU_KINDS, help="what the FMU holds")
    p.add_argument(
        "--study",
        type=Path,
        default=None,
        metavar="DIR",
        help="results folder of a tuning study (summary.json) to take the design from",
    )
    p.add_argument(
        "--design",
        choices=DESIGNS,
        default=None,
        help="design of --study: 'pd' (analog) or 'deployable' (sampled, delayed, converted)",
    )
    p.add_argument(
        "--kp", type=float, default=None, help="position gain Kp [1], >= 0 (instead of --study)"
    )
    p.add_argument(
        "--kd",
        type=float,
        default=None,
        help="velocity-feedback gain Kd [1], >= 0 (with --kp; default 0)",
    )
    add_param_options(
        p,
        default=None,
        preset_help="parameter start values: a shipped preset or a TOML file (shipped: "
        f"{', '.join(list_presets())}; default: the study's plant with --study, "
        "else paper)",
        set_help="override one parameter's start value in SI units (repeatable); names: "
        + param_names_help(),
    )
    p.add_argument(
        "--co-simulation-only",
        action="store_true",
        help="offer Co-Simulation only (default: Model Exchange as well)",
    )
    p.add_argument(
        "--out",
        type=Path,
        required=True,
        metavar="FILE.fmu",
        help="FMU to write (a binary zip archive: - for standard output is refused)",
    )
    add_implementation_options(p)
    p.set_defaults(handler=run)


def _check_out(path: Path) -> Path:
    reject_stdout("--out", path, "an FMU is a binary zip archive: name a FILE.fmu")
    problem = output_file_problem(path)
    if problem is not None and path.is_dir():
        raise UsageError(f"--out {path}: is a directory, expected FILE.fmu")
    if path.suffix != ".fmu":
        raise UsageError(f"--out {path}: the file name must end in .fmu")
    if problem is not None:
        raise UsageError(f"--out {path}: {problem}")
    return path


def _params(args: argparse.Namespace, base: ParamSet | None) -> ParamSet:
    """Start values: --preset (default paper) or the study's plant ``base``, then --set."""
    if base is None or args.preset is not None:
        params = params_from_args(argparse.Namespace(preset=args.preset or "paper", sets=args.sets))
        if base is not None and family_of(params) is not family_of(base):
            raise UsageError(
                f"--preset {args.preset}: a {family_of(params).name} preset, but the study's "
                f"design is for the {family_of(base).name} family (leave --preset out to take "
                "the study's plant)"
            )
        return params
    changes = {}
    for text in args.sets:
        try:
            name, value = parse_assignment(text)
        except ParameterError as err:
            raise UsageError(f"--set {text}: {err}") from None
        changes[name] = value
    try:
        return base.with_(**changes) if changes else base
    except ParameterError as err:
        raise UsageError(f"--set {' --set '.join(args.sets)}: {err}") from None


def _design(args: argparse.Namespace):
    """The closed loop's design from --study/--design or --kp/--kd (None for the plant)."""
    from ehopt.export.design import DesignError, design_from_gains, load_design

    implementation = implementation_from_args(args)
    if args.kind == "plant":
        given = [
            f"{option} {value}"
            for option, value in (
                ("--study", args.study),
                ("--design", args.design),
                ("--kp", args.kp),
                ("--kd", args.kd),
                ("--sample-time", args.sample_time),
            )
            if value is not None
        ]
        if given:
            raise UsageError(
                f"{', '.join(given)}: not used with --kind plant (no controller: the plant's "
                "input is u [V]; give the parameters by --preset, --set)"
            )
        return None
    if args.study is not None:
        for option, value in (("--kp", args.kp), ("--kd", args.kd)):
            if value is not None:
                raise UsageError(f"{option} {value}: give the gains by --study or by --kp/--kd")
        if implementation is not None:
            raise UsageError(
                f"--sample-time {args.sample_time:g}: the study's design states its controller"
            )
        if args.design is None:
            raise UsageError(f"--study {args.study}: needs --design pd|deployable")
        try:
            return load_design(args.study, args.design)
        except DesignError as err:
            raise UsageError(f"--study {args.study} --design {args.design}: {err}") from None
    if args.design is not None:
        raise UsageError(f"--design {args.design}: needs --study DIR")
    if args.kp is None:
        raise UsageError("--kind closed-loop needs the gains: --study DIR --design NAME, or --kp")
    kd = 0.0 if args.kd is None else args.kd
    for option, value in (("--kp", args.kp), ("--kd", kd)):
        if not math.isfinite(value) or value < 0:
            raise UsageError(f"{option} {value}: must be a finite number >= 0")
    params = _params(args, None)
    implementation = implementation_from_args(args, type(params).family)  # its converters
    return design_from_gains(args.kp, kd, params, implementation)


def run(args: argparse.Namespace) -> int:
    from ehopt.export.cbuild import CompileError
    from ehopt.export.fmu import build_fmu

    out = _check_out(args.out)
    design = _design(args)
    if design is None:
        params = _params(args, None)
    else:
        if design.study_dir is not None:  # the study's plant, unless --preset; then --set
            design = dataclasses.replace(design, params=_params(args, design.params))
        params = design.params
        warn_uncertified(design)
    try:
        result = build_fmu(
            args.kind,
            out,
            params=params,
            design=design,
            model_exchange=not args.co_simulation_only,
            command="ehopt export fmu",
        )
    except CompileError as err:
        print(f"ehopt export fmu: building the FMU failed: {err}", file=sys.stderr)
        return 1
    except ValueError as err:  # a family that cannot be exported (no rest state, no C law)
        source = f"--study {args.study}" if args.study is not None else f"--preset {args.preset}"
        raise UsageError(f"{source}: {err}") from None
    print(f"wrote {result.path} ({result.stats['bytes']} bytes)")
    print(
        f"{result.model_identifier}: {' and '.join(result.interfaces)}, FMI 2.0, linux64; "
        f"{result.stats['real_variables']} Real and {result.stats['integer_variables']} Integer "
        "variables"
    )
    if design is not None:
        family = family_of(design.params)
        controller = (
            design.implementation.describe(family) if design.sampled else "analog controller"
        )
        print(f"Kp = {design.kp:.6g}, Kd = {design.kd:.6g}; {controller}")
    return 0
