"""Build a study's design report from its saved results folder.

`build_report` reads ``summary.json`` (and, for some studies, other saved
JSON) and the PNG figures of a results folder and returns a `report.Report`;
it never simulates or solves, so ``ehopt report DIR`` regenerates a report
from saved results alone. One builder per study, chosen by the study name the
summary records (``provenance.study``, else ``study``).
"""

from __future__ import annotations

import importlib
import json
from collections.abc import Mapping
from pathlib import Path

from ehopt.report.document import Report

# study name -> module of ehopt.report whose ``build(results_dir, summary) -> Report``
# reports it; imported on use, so one study's report does not import every other's.
BUILDERS: dict[str, str] = {
    "reproduce_paper": "rotary.paper",
    "linearize": "rotary.linear",
    "linearize_family": "family_linear",  # a family's linearisation (ehopt linearize --preset)
    "time_optimal": "rotary.time_optimal",
    "tune_pd": "tune",
    "mpc_compare": "rotary.mpc",  # written with the mpc_compare study
    "identify": "identify",
    "robustness": "robustness",
    "design": "design",  # a design saved from the interactive page (ehopt design)
}


class ReportError(ValueError):
    """A results folder cannot be reported: missing, no summary, unknown study, missing data."""


def study_name(summary: Mapping) -> str | None:
    """The study that wrote ``summary`` (``provenance.study``, else ``study``), or None."""
    prov = summary.get("provenance")
    name = prov.get("study") if isinstance(prov, Mapping) else None
    return name or summary.get("study")


def read_results_summary(results_dir: str | Path) -> dict:
    """``summary.json`` of a results folder; `ReportError` naming the folder otherwise."""
    folder = Path(results_dir)
    if not folder.is_dir():
        raise ReportError(f"results folder {str(folder)!r} does not exist or is not a folder")
    path = folder / "summary.json"
    if not path.is_file():
        raise ReportError(
            f"no summary.json in {str(folder)!r}: not a results folder of an ehopt study"
        )
    try:
        summary = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise ReportError(f"{path}: not readable JSON ({err})") from None
    if not isinstance(summary, dict):
        raise ReportError(f"{path}: top level is {type(summary).__name__}, expected an object")
    return summary


def build_report(results_dir: str | Path) -> Report:
    """The design report of a saved results folder (nothing is solved or simulated).

    Parameters
    ----------
    results_dir : folder written by a study (``summary.json`` + PNG figures)

    Returns
    -------
    Report, ready for `ehopt.report.document.write_report`.

    Raises
    ------
    ReportError : no such folder, no ``summary.json``, a study without a
        builder, or a summary or figure the builder needs is missing.
    """
    folder = Path(results_dir)
    summary = read_results_summary(folder)
    study = study_name(summary)
    if study is None:
        raise ReportError(
            f"{folder / 'summary.json'} names no study (neither provenance.study nor study)"
        )
    module = BUILDERS.get(study)
    if module is None:
        raise ReportError(
            f"no report builder for study {study!r} ({str(folder)!r}); "
            f"known studies: {', '.join(sorted(BUILDERS))}"
        )
    builder = importlib.import_module(f"ehopt.report.{module}").build
    try:
        return builder(folder, summary)
    except KeyError as err:
        raise ReportError(
            f"{folder / 'summary.json'} lacks {err} needed by the {study} report "
            "(written by a different version of the study?)"
        ) from None
    except FileNotFoundError as err:
        raise ReportError(f"{study} report: {err}") from None
