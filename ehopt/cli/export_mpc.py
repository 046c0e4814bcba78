"""``ehopt export mpc``: the NMPC as a self-contained C folder (`ehopt.export.mpc`).

Every option, the study file and the compiler are checked before any code is
generated; the folder is written and built in a temporary sibling and renamed
into place only when everything succeeded (nothing half-written).
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

from ehopt.cli.common import UsageError, add_param_options, params_from_args, reject_stdout
from ehopt.io import dumps

KIND = NAME = "mpc"
HELP = SUMMARY = "the NMPC as C: generated real-time-iteration step, Makefile, example"
DESCRIPTION = (
    "Write a self-contained C folder with the NMPC of ehopt (the mpc_compare NMPC: smooth "
    "servo model, ROS2 multiple shooting, soft no-overshoot rows, brake-tail terminal set, "
    "LQR terminal cost), one real-time iteration per call of ehopt_mpc_step: CasADi-generated "
    "model step, reference preview, linearisation and condensing, a dense active-set QP "
    "solver and a driver, C99, static memory, libm only. 'make' in the folder builds "
    "libehopt_mpc.so and an example program; the export builds it once to check."
)
EPILOG = (
    "Interface and units: ehopt_mpc.h in the folder. Exit codes: 0 written, 1 the build "
    "failed, 2 bad input or no compiler (nothing is written)."
)
DT_RANGE = (1e-4, 0.05)


def register(subparsers) -> None:
    """Declare ``ehopt export mpc`` and its options (units in every help text)."""
    from ehopt.export.mpc import MAX_HORIZON

    p = subparsers.add_parser(NAME, help=HELP, description=DESCRIPTION, epilog=EPILOG)
    p.add_argument(
        "--out", type=Path, required=True, metavar="DIR", help="folder to write (absent or empty)"
    )
    p.add_argument(
        "--study",
        type=Path,
        default=None,
        metavar="DIR",
        help="an mpc_compare results folder (e.g. results/mpc_compare): its NMPC settings, "
        "model parameters and PD gains (default: the default NMPC, --preset/--set parameters)",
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
        "samples ahead with the commands already sent (default: 0 for --nmpc full-state, the "
        "study's (else 1) for --nmpc measured)",
    )
    p.add_argument(
        "--nmpc",
        choices=("full-state", "measured"),
        default="full-state",
        help="which NMPC's settings: 'full-state' (the study's ideal NMPC) or 'measured' (its "
        "main NMPC on the rig's sensors: tightened no-overshoot bound, the estimator's noise "
        "levels); both folders hold ehopt_mpc_step and ehopt_mpc_step_measured "
        "(default %(default)s)",
    )
    for gain in ("kp", "kd"):
        p.add_argument(
            f"--{gain}",
            type=float,
            default=None,
            help=f"{gain.capitalize()} [1] of the PD fallback (default: the study's, else 3)",
        )
    p.add_argument(
        "--no-build", action="store_true", help="write the sources only (no compiler needed)"
    )
    p.add_argument("--json", action="store_true", help="print a JSON object instead of text")
    add_param_options(p)
    p.set_defaults(handler=run)


def _summary(args: argparse.Namespace) -> dict:
    if args.preset != "paper" or args.sets:
        raise UsageError("--study: the model parameters come from the study; drop --preset/--set")
    path = args.study / "summary.json"
    if not path.is_file():
        raise UsageError(f"--study {args.study}: no summary.json in that folder")
    try:
        summary = json.loads(path.read_text())
    except (OSError, ValueError) as err:
        raise UsageError(f"--study {args.study}: summary.json is not valid JSON ({err})") from None
    return summary


def _study(args: argparse.Namespace, summary: dict):
    from ehopt.export.mpc import config_from_study

    try:
        return config_from_study(summary, dt=args.sample_time, horizon=args.horizon)
    except ValueError as err:
        raise UsageError(f"--study {args.study}: summary.json {err}") from None


def _measured(args: argparse.Namespace, summary: dict | None, ocp):
    """``(ocp with the measured NMPC's tightening, estimator, delay)`` of the study or defaults."""
    import dataclasses

    from ehopt.export.mpc import measured_from_study
    from ehopt.mpc.measured_study import ROBUST

    if summary is None:
        return dataclasses.replace(ocp, **ROBUST), None, 1
    try:
        tightening, estimator, delay = measured_from_study(summary)
    except ValueError as err:
        raise UsageError(f"--study {args.study}: summary.json {err}") from None
    return dataclasses.replace(ocp, **tightening), estimator, delay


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
    from ehopt.mpc.config import OCPConfig
    from ehopt.mpc.controller import MPCConfig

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
    summary = _summary(args) if args.study is not None else None
    if summary is not None:
        params, ocp, kp, kd = _study(args, summary)
        source = f"NMPC of {args.study}"
    else:
        params = params_from_args(args)
        ocp = OCPConfig(
            dt=2e-3 if args.sample_time is None else args.sample_time,
            horizon=20 if args.horizon is None else args.horizon,
        )
        kp = kd = 3.0
        source = "default NMPC configuration"
    kp = kp if args.kp is None else args.kp
    kd = kd if args.kd is None else args.kd
    estimator, delay = None, 0
    if args.nmpc == "measured":
        ocp, estimator, delay = _measured(args, summary, ocp)
        source += " (measured-output NMPC: tightened bound, estimator)"
    delay = delay if args.delay_samples is None else args.delay_samples
    if not 0 <= delay < ocp.horizon:
        raise UsageError(f"--delay-samples {delay}: must lie in 0..{ocp.horizon - 1}")
    config = MPCConfig(ocp=ocp, fallback_kp=kp, fallback_kd=kd, delay_samples=delay)
    try:
        check_config(config)
    except ValueError as err:
        raise UsageError(f"--study {args.study}: {err}") from None
    if not args.no_build and c_compiler() is None:
        raise UsageError(
            "no C compiler: gcc and make must be on PATH to build the folder "
            "(--no-build writes the sources only)"
        )
    try:
        result = export_mpc(
            args.out,
            params,
            config,
            provenance=source,
            build_it=not args.no_build,
            estimator=estimator,
        )
    except ExportError as err:
        print(f"ehopt export mpc: {err}")
        return 1
    if args.json:
        print(
            dumps(
                {
                    "command": "export mpc",
                    "out": str(result.folder),
                    "files": list(result.files),
                    "horizon": result.horizon,
                    "sample_time_s": result.dt,
                    "delay_samples": result.delay_samples,
                    "fallback_pd": {"kp": kp, "kd": kd},
                    "source": source,
                    "built": result.library is not None,
                    "library": None if result.library is None else str(result.library),
                    "stats": result.stats,
                }
            ),
            end="",
        )
        return 0
    print(
        f"wrote {result.folder}: the NMPC as C ({source}), N = {result.horizon}, "
        f"Ts = {1e3 * result.dt:g} ms, delay compensated {result.delay_samples} sample(s)"
    )
    print(f"files: {', '.join(result.files)}")
    if result.library is not None:
        print(f"built with make in {result.stats['build_s']:.1f} s: {result.library.name}, example")
    return 0
