"""``ehopt export mpc``: the NMPC as a self-contained C folder (`ehopt.export.mpc`).

Which NMPC and whose settings (`ehopt.export.mpc_settings`): ``--nmpc`` picks the
measured-output NMPC (default) or the full-state one; the settings are those of
``--study DIR``, else of ``results/mpc_compare`` when that folder is in the
current directory and no ``--preset``/``--set`` asks for other parameters, else
(or with ``--no-study``) ehopt's defaults. A default study folder that cannot be
read is an error (naming ``--no-study``), never silently skipped; the output, the
JSON and the header's "Settings:" line say which source was used.

Every option, the study file and the compiler are checked before any code is
generated; the folder is written and built in a temporary sibling and renamed
into place only when everything succeeded (nothing half-written).
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path
from typing import TYPE_CHECKING

from ehopt.cli.common import (
    UsageError,
    add_param_options,
    param_names_help,
    params_from_args,
    reject_stdout,
)
from ehopt.io import dumps

if TYPE_CHECKING:
    from ehopt.export.mpc_settings import ExportSettings

KIND = NAME = "mpc"
HELP = SUMMARY = "the NMPC as C: the measured-output NMPC (default) or the full-state one"
DEFAULT_STUDY = Path("results") / "mpc_compare"
DESCRIPTION = (
    "Write a self-contained C folder with the NMPC of ehopt (the mpc_compare NMPC: smooth "
    "servo model, ROS2 multiple shooting, soft no-overshoot rows, brake-tail terminal set, "
    "LQR terminal cost), one real-time iteration per call. By default the measured-output "
    "NMPC, the one for the rig's sensors: ehopt_mpc_step_measured(y, ref, &u) with y = load "
    "angle [rad] and motor speed [rad/s], an extended Kalman filter for the rest of the state "
    "and the leakage, the no-overshoot bound tightened for model mismatch and noise, one "
    "sample of computation delay compensated (ehopt_mpc_step, from a measured full state, is "
    "in the folder too, with the same settings). --nmpc full-state exports the study's ideal "
    "NMPC instead: ehopt_mpc_step only, which needs the full state without noise. Settings: "
    "those of --study DIR; without --study, those of results/mpc_compare when that folder "
    "exists in the current directory and neither --preset nor --set is given (the output "
    "and the header say so); else, or with --no-study, ehopt's defaults (for the "
    "measured-output NMPC the same tightening, the deployable loop's sensors, delay 1) with "
    "the --preset/--set parameters. CasADi-generated model step, reference preview, "
    "linearisation and condensing (and filter), a dense active-set QP solver and a driver, "
    "C99, static memory, libm only. 'make' in the folder builds libehopt_mpc.so and an "
    "example program; the export builds it once to check. Another servo family (--preset "
    "cylinder, or --study of its mpc_compare study with or without --preset naming the "
    "family): the same folder for that family, ehopt_mpc_step_measured reading its sensors "
    "(the cylinder's y[3] = piston position x [m], chamber pressures p_A, p_B [Pa]; "
    "ehopt_mpc_outputs() returns the length), references as absolute positions; without "
    "a study the family's own default settings."
)
EPILOG = (
    "Interface and units: ehopt_mpc.h in the folder (it states the NMPC, the delay, the "
    "sensors and the settings' source). Exit codes: 0 written, 1 the build failed, 2 bad "
    "input or no compiler (nothing is written)."
)
DT_RANGE = (1e-4, 0.05)


def register(subparsers) -> None:
    """Declare ``ehopt export mpc`` and its options (units in every help text)."""
    from ehopt.export.mpc import MAX_HORIZON
    from ehopt.model.presets import list_presets

    p = subparsers.add_parser(NAME, help=HELP, description=DESCRIPTION, epilog=EPILOG)
    p.add_argument(
        "--out", type=Path, required=True, metavar="DIR", help="folder to write (absent or empty)"
    )
    p.add_argument(
        "--nmpc",
        choices=("measured", "full-state"),
        default="measured",
        help="which NMPC: 'measured' (the measured-output NMPC on the rig's load-angle and "
        "motor-speed sensors: estimator, tightened bound; ehopt_mpc_step_measured and "
        "ehopt_mpc_step) or 'full-state' (the ideal NMPC on the measured, noise-free full "
        "state; ehopt_mpc_step only) (default %(default)s)",
    )
    source = p.add_mutually_exclusive_group()
    source.add_argument(
        "--study",
        type=Path,
        default=None,
        metavar="DIR",
        help="an mpc_compare results folder: its NMPC settings, model parameters and PD gains "
        f"(default: {DEFAULT_STUDY} when that folder exists in the current directory and "
        "neither --preset nor --set is given; else ehopt's default configuration)",
    )
    source.add_argument(
        "--no-study",
        action="store_true",
        help=f"ignore {DEFAULT_STUDY} in the current directory: ehopt's default configuration "
        "with the --preset/--set parameters",
    )
    p.add_argument(
        "--horizon",
        type=int,
        default=None,
        metavar="N",
        help=f"prediction horizon [intervals], 2..{MAX_HORIZON} (default: the study's, else 20)",
    )
    p.add_argument(
        "--sample-time",
        type=float,
        default=None,
        metavar="SECONDS",
        help=f"sample time Ts [s], {DT_RANGE[0]:g}..{DT_RANGE[1]:g} "
        "(default: the study's, else 0.002)",
    )
    p.add_argument(
        "--delay-samples",
        type=int,
        default=None,
        metavar="D",
        help="computation delay to compensate [samples], 0..N-1: the state is predicted D "
        "samples ahead with the commands already sent (default: the study's, else 1, for "
        "--nmpc measured; 0 for --nmpc full-state)",
    )
    for gain in ("kp", "kd"):
        p.add_argument(
            f"--{gain}",
            type=float,
            default=None,
            help=f"{gain.capitalize()} [1] of the PD fallback (default: the study's, else 3)",
        )
    add_param_options(
        p,
        default=None,
        preset_help="model parameters without a study (with --study: the family the study "
        "must be of): a shipped preset or a TOML file "
        f"(shipped: {', '.join(list_presets())}; default paper); given without --study, "
        f"it keeps {DEFAULT_STUDY} from being read (the preset family's defaults are used)",
        set_help="override one parameter in SI units (repeatable; as --preset, not with a "
        "study); names: " + param_names_help(),
    )
    p.add_argument(
        "--no-build", action="store_true", help="write the sources only (no compiler needed)"
    )
    p.add_argument("--json", action="store_true", help="print a JSON object instead of text")
    p.set_defaults(handler=run)


def _study_folder(args: argparse.Namespace) -> tuple[Path | None, str]:
    """The study folder to read (None: the defaults) and the option it stands for."""
    params_given = args.preset is not None or bool(args.sets)
    if args.study is not None:
        if args.sets:
            raise UsageError(
                f"--study {args.study}: the model parameters come from the study; "
                "drop --preset/--set (or drop --study)"
            )
        return args.study, f"--study {args.study}"
    if args.no_study or params_given or not DEFAULT_STUDY.is_dir():
        return None, ""
    return DEFAULT_STUDY, (
        f"--study {DEFAULT_STUDY} (the default: that folder is in the current directory; "
        "--no-study ignores it)"
    )


def _summary(folder: Path, option: str) -> dict:
    path = folder / "summary.json"
    if not path.is_file():
        raise UsageError(f"{option}: no summary.json in that folder")
    try:
        summary = json.loads(path.read_text())
    except (OSError, ValueError) as err:
        raise UsageError(f"{option}: summary.json is not valid JSON ({err})") from None
    if not isinstance(summary, dict):
        raise UsageError(f"{option}: summary.json is not a JSON object")
    return summary


def _settings(args: argparse.Namespace) -> tuple[ExportSettings, str]:
    """`ExportSettings` of the options; every error names its option (`UsageError`)."""
    from ehopt.export.mpc_settings import default_settings, study_settings

    folder, option = _study_folder(args)
    params = params_from_args(argparse.Namespace(preset=args.preset or "paper", sets=args.sets))
    summary = None if folder is None else _summary(folder, option)
    if summary is not None and args.preset is not None:
        _check_family(summary, params, args, option)
    common = {"dt": args.sample_time, "horizon": args.horizon, "kp": args.kp, "kd": args.kd}

    def make(delay: int | None) -> ExportSettings:
        try:
            if summary is None:
                return default_settings(params, args.nmpc, delay_samples=delay, **common)
            return study_settings(
                summary, args.nmpc, label=str(folder), delay_samples=delay, **common
            )
        except ValueError as err:
            where = option if summary is not None else "the default configuration"
            raise UsageError(f"{where}: {err}") from None

    settings = make(None)
    if args.delay_samples is not None:
        n = settings.config.ocp.horizon
        if not 0 <= args.delay_samples < n:
            raise UsageError(f"--delay-samples {args.delay_samples}: must lie in 0..{n - 1}")
        settings = make(args.delay_samples)
    return settings, option


def _check_family(summary: dict, params, args: argparse.Namespace, option: str) -> None:
    """With ``--study`` and ``--preset``: the preset names the study's family (its
    parameters are the study's); a UsageError naming both otherwise."""
    from ehopt.export.mpc_settings import study_family
    from ehopt.model.presets import family_of

    want = family_of(params).name
    try:
        name = summary["family"] if isinstance(summary.get("study"), dict) else None
        have = name if name is not None else study_family(summary).name
    except (KeyError, ValueError) as err:
        raise UsageError(f"{option}: {err}") from None
    if have != want:
        raise UsageError(
            f"--preset {args.preset}: a {want} preset, but {option} is an NMPC study of the "
            f"{have} family (give --preset of the {have} family or another --study)"
        )


def _provenance(args: argparse.Namespace, settings: ExportSettings, option: str) -> str:
    """The header's "Settings:" line: the source, how the study was chosen, the overrides."""
    text = settings.source
    if option and args.study is None:
        text += (
            f"; {DEFAULT_STUDY} read as the default --study (it is in the current directory; "
            "--no-study ignores it)"
        )
    changed = [
        f"{flag} {value:g}"
        for flag, value in (
            ("--horizon", args.horizon),
            ("--sample-time", args.sample_time),
            ("--delay-samples", args.delay_samples),
            ("--kp", args.kp),
            ("--kd", args.kd),
        )
        if value is not None
    ]
    changed += [f"--preset {args.preset}"] if args.preset is not None else []
    changed += [f"--set {text}" for text in args.sets]
    return text + (f"; options: {' '.join(changed)}" if changed else "")


def _y_words(params) -> str:
    """The measurement vector in words (`MPCCode.sensors`)."""
    from ehopt.model.mpc_code import family_code
    from ehopt.model.presets import family_of

    return ", ".join(desc for desc, _, _ in family_code(family_of(params)).sensors)


def run(args: argparse.Namespace) -> int:
    """Handler of ``ehopt export mpc`` (validates everything before generating)."""
    from ehopt.export.mpc import (
        MAX_HORIZON,
        ExportError,
        c_compiler,
        check_config,
        check_out_dir,
        export_mpc,
    )

    if args.horizon is not None and not 2 <= args.horizon <= MAX_HORIZON:
        raise UsageError(f"--horizon {args.horizon}: must lie in 2..{MAX_HORIZON}")
    if args.sample_time is not None and not (
        math.isfinite(args.sample_time) and DT_RANGE[0] <= args.sample_time <= DT_RANGE[1]
    ):
        lo, hi = DT_RANGE
        raise UsageError(f"--sample-time {args.sample_time}: must lie in {lo:g}..{hi:g} s")
    for option, value in (("--kp", args.kp), ("--kd", args.kd)):
        if value is not None and not (math.isfinite(value) and value >= 0):
            raise UsageError(f"{option} {value}: must be a finite number >= 0")
    reject_stdout("--out", args.out, "this command writes a folder: name a DIR")
    try:
        check_out_dir(args.out)
    except ValueError as err:
        raise UsageError(str(err)) from None
    settings, option = _settings(args)
    try:
        check_config(settings.config)
    except ValueError as err:
        raise UsageError(f"{option or 'the default configuration'}: {err}") from None
    if not args.no_build and c_compiler() is None:
        raise UsageError(
            "no C compiler: gcc and make must be on PATH to build the folder "
            "(--no-build writes the sources only)"
        )
    provenance = _provenance(args, settings, option)
    try:
        result = export_mpc(
            args.out,
            settings.params,
            settings.config,
            provenance=provenance,
            build_it=not args.no_build,
            estimator=settings.estimator,
        )
    except ExportError as err:
        print(f"ehopt export mpc: {err}")
        return 1
    measured = settings.estimator is not None
    step = (
        f"ehopt_mpc_step_measured(y, ref, &u), y = {_y_words(settings.params)}"
        if measured
        else "ehopt_mpc_step(x, ref, &u), x = the full state (no measured step in this folder)"
    )
    if args.json:
        cfg = settings.config
        print(
            dumps(
                {
                    "command": "export mpc",
                    "out": str(result.folder),
                    "files": list(result.files),
                    "nmpc": result.nmpc,
                    "step": step,
                    "horizon": result.horizon,
                    "sample_time_s": result.dt,
                    "delay_samples": result.delay_samples,
                    "fallback_pd": {"kp": cfg.fallback_kp, "kd": cfg.fallback_kd},
                    "study": None if not option else str(args.study or DEFAULT_STUDY),
                    "source": provenance,
                    "estimator": None if not measured else vars(settings.estimator),
                    "built": result.library is not None,
                    "library": None if result.library is None else str(result.library),
                    "stats": result.stats,
                }
            ),
            end="",
        )
        return 0
    print(
        f"wrote {result.folder}: the {result.nmpc} NMPC as C, N = {result.horizon}, "
        f"Ts = {1e3 * result.dt:g} ms, delay compensated {result.delay_samples} sample(s)"
    )
    print(f"settings: {provenance}")
    print(f"step: {step}")
    print(f"files: {', '.join(result.files)}")
    if result.library is not None:
        print(f"built with make in {result.stats['build_s']:.1f} s: {result.library.name}, example")
    return 0
