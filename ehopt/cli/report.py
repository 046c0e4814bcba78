"""``ehopt report``: rebuild report.html + report.md of a saved results folder (no solving)."""

from __future__ import annotations

import argparse
from pathlib import Path

from ehopt.cli.common import UsageError

NAME = "report"


def register(subparsers) -> None:
    from ehopt.report.builders import BUILDERS

    p = subparsers.add_parser(
        NAME,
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
    p.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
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
