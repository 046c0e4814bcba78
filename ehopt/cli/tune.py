"""``ehopt tune [STUDY.toml] [--quick] [--out DIR]``: the tuning study -> results + report."""

from __future__ import annotations

import argparse
from pathlib import Path

from ehopt.cli.common import UsageError, add_progress_options, progress_from_args, reject_stdout

NAME = "tune"

HELP = "tune Kp, Kd for the minimum rise time with zero overshoot; certify on the exact plant"
DESCRIPTION = (
    "Solve the PD tuning NLP (CasADi + IPOPT, exact derivatives, single shooting on the "
    "smoothed model with the 10-90 % crossing times as decision variables, shared gains, "
    "min-max over the scenarios, continuation on the smoothing widths), certify every "
    "scenario on the exact plant (stick/slip friction, hard saturation, deadband), and "
    "compare with the P-only baseline and the time-optimal limit. Without STUDY.toml the "
    "built-in default runs (steps up 1 rad and down 0.65 rad; the same as "
    "studies/tune_pd.toml). Writes summary.json, PNG figures and the report built from them "
    "(report.html, report.md)."
)
EPILOG = (
    "Exit codes: 0 the PD design is certified, 1 the NLP failed or the design fails "
    "certification on the exact plant (the report says why), 2 bad input (study file, "
    "options). The schema of the study file is in the docstring of ehopt.tuning.study_file."
)


def register(subparsers) -> None:
    p = subparsers.add_parser(NAME, help=HELP, description=DESCRIPTION, epilog=EPILOG)
    p.add_argument(
        "study",
        nargs="?",
        type=Path,
        metavar="STUDY.toml",
        help="tuning study file (default: the built-in study, see ehopt.tuning.study_file)",
    )
    p.add_argument("--quick", action="store_true", help="coarse grids, a few seconds (smoke test)")
    p.add_argument(
        "--out",
        type=Path,
        default=None,
        metavar="DIR",
        help="output folder (default: results/<study name> in the current directory)",
    )
    add_progress_options(p)
    p.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    from ehopt.io import write_results
    from ehopt.report.builders import build_report
    from ehopt.report.document import write_report
    from ehopt.tuning.study import run as run_study
    from ehopt.tuning.study_file import StudyError, default_study, load_study

    reject_stdout("--out", args.out, "this command writes a folder: name a DIR")
    try:
        study = load_study(args.study) if args.study is not None else default_study()
    except StudyError as err:
        raise UsageError(f"STUDY.toml: {err}") from None
    out_dir = args.out if args.out is not None else Path("results") / study.name
    if out_dir.exists() and not out_dir.is_dir():
        raise UsageError(f"--out {out_dir}: exists and is not a folder")
    out = run_study(study, quick=args.quick, progress=progress_from_args(args, "ehopt tune"))
    path = write_results(
        out_dir, out.summary, out.figures, study="tune_pd", study_file=study.source
    )
    write_report(build_report(path), path)  # from the saved folder, as `ehopt report` does
    print(f"ehopt tune: {out.message}")
    print(f"wrote {path}")
    return out.exit_code
