"""Robustness of the tuned PD under parameter uncertainty (Monte Carlo) and robust tuning.

Any servo family: without ``--study`` the rotary servo of the paper (its defaults below,
into ``results/robustness``); with ``--study`` a tuning study of any family, given as its
results folder (``results/tune_pd_cylinder``: the designs in its ``summary.json``, the
study file named there) or as its study file (``studies/tune_pd_cylinder.toml``: the
designs then from ``results/<study name>`` when that has run, else tuned here). The
study's preset, first scenario (the Monte-Carlo step and horizon), tolerances, margins,
gain box and the uncertainty its deployable design is certified over
(``uncertainty_cylinder``) are used; the output goes to ``results/robustness_<family>``.

Thousands of closed-loop 1 rad step responses of the EXACT model (stiction,
hard saturation, deadband) with parameters drawn from the uncertainty TOML
(oil temperature 20-60 degC moving the bulk modulus, leakage and viscous
friction; Coulomb friction, supply pressure, deadband), simulated in batches
by `ehopt.sim.batch` (CasADi ``map`` over the cores) and spread over a
`concurrent.futures` executor: processes (default), this process's threads,
a local Dask cluster or a Dask scheduler (``--scheduler tcp://host:8786``).

1. Nominal design: the tuned PD gains from ``results/tune_pd/summary.json``
   (``pd.kp``, ``pd.kd``) when that study has run, else the tuner's default
   study run here (recorded as such).
2. Robust designs, from draws of other seeds than the Monte Carlo: the
   project's tuner (`ehopt.tuning.study`, min-max NLP) on the nominal steps plus
   the pool draws where the nominal gains do worst; and a worst-case grid
   search over a scenario set grown from the pool's violators
   (`ehopt.tuning.robust_grid.robust_gains_scenario_loop`), no overshoot and |final error|
   <= 1 % in every scenario.
3. Both designs under the same Monte-Carlo samples (common random numbers,
   not the design scenarios): distributions of rise time, overshoot and final
   error, the probability of overshoot, the worst cases, re-simulated on the
   event-driven exact simulator as a check of the batch scheme.

Usage::

    python studies/robustness.py [--quick] [--out DIR] [--samples N]
        [--scheduler threads|processes|dask-local|ADDRESS] [--workers N]
        [--uncertainty FILE.toml] [--seed N] [--preset NAME | --study DIR|FILE.toml]

Writes ``DIR/summary.json``, figures and the report (``report.html`` and its
Markdown twin ``report.md``, built from the saved folder by
`ehopt.report.robustness`, as ``ehopt report DIR`` does; default
``results/robustness``). The study itself is `ehopt.uq.robustness_study`;
progress goes to stderr on a terminal (``--quiet``, ``--progress``).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
from pathlib import Path

from ehopt.io import write_results
from ehopt.model.presets import family_of
from ehopt.progress import Progress
from ehopt.report import build_report, write_report
from ehopt.tuning.study_file import StudyError, load_study
from ehopt.uq.robustness_study import STUDY, StudyInputError, run

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_OUT = ROOT / "results" / STUDY
TUNE_SUMMARY = ROOT / "results" / "tune_pd" / "summary.json"


def _fmt(v, f=".3g"):
    return "n/a" if v is None or (isinstance(v, float) and not math.isfinite(v)) else format(v, f)


def default_out(study) -> Path:
    """``results/robustness_<family>``: where a tuning study's robustness run goes."""
    return ROOT / "results" / f"{STUDY}_{family_of(study.base).name}"


def tuning_study(given: Path):
    """``(study, summary path or None)`` of ``--study``: a results folder or a study file."""
    if given.is_dir():
        summary = given / "summary.json"
        if not summary.is_file():
            raise StudyInputError(f"--study {given}: no summary.json in this results folder")
        try:
            source = json.loads(summary.read_text())["study"]["source"]
        except (KeyError, TypeError, ValueError) as err:
            raise StudyInputError(
                f"--study {given}: its summary names no study file ({err})"
            ) from None
        path = Path(source)
        path = path if path.is_absolute() else ROOT / path
    else:
        path, summary = given, None
    try:
        study = load_study(path)
    except (StudyError, OSError) as err:
        raise StudyInputError(f"--study {given}: {err}") from None
    if path.resolve().is_relative_to(ROOT):  # recorded as the tuning study records it
        study = dataclasses.replace(study, source=str(path.resolve().relative_to(ROOT)))
    if summary is None:
        summary = ROOT / "results" / study.name / "summary.json"
    return study, summary


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="few samples and a coarse gain grid")
    ap.add_argument(
        "--out",
        type=Path,
        default=None,
        help=f"output folder (default {DEFAULT_OUT}; with --study results/robustness_<family>)",
    )
    ap.add_argument("--samples", type=int, default=None, help="Monte-Carlo samples per design")
    ap.add_argument(
        "--scheduler",
        default="processes",
        metavar="NAME|ADDRESS",
        help="threads, processes (default), dask-local, or a Dask scheduler address tcp://host:port",
    )
    ap.add_argument("--workers", type=int, default=None, help="processes / Dask workers (cores)")
    ap.add_argument(
        "--uncertainty",
        default=None,
        help="uncertainty preset or TOML file (default: uncertainty; with --study the one "
        "its deployable design is certified over)",
    )
    group = ap.add_mutually_exclusive_group()
    group.add_argument("--preset", default=None, help="nominal parameter preset (default paper)")
    group.add_argument(
        "--study",
        type=Path,
        default=None,
        metavar="DIR|FILE.toml",
        help="a tuning study of any family: its results folder or its study file",
    )
    ap.add_argument("--seed", type=int, default=0, help="Monte-Carlo seed (scenarios: seed + 1000)")
    ap.add_argument("--quiet", action="store_true", help="no progress lines on stderr")
    ap.add_argument("--progress", action="store_true", help="progress lines even if not a tty")
    args = ap.parse_args(argv)
    if args.samples is not None and args.samples < 1:
        ap.error(f"--samples {args.samples}: must be >= 1")
    if args.workers is not None and args.workers < 1:
        ap.error(f"--workers {args.workers}: must be >= 1")
    try:
        study, summary = (None, TUNE_SUMMARY) if args.study is None else tuning_study(args.study)
        shown = summary.relative_to(ROOT) if summary.is_relative_to(ROOT) else summary
        out = run(
            quick=args.quick,
            samples=args.samples,
            scheduler=args.scheduler,
            workers=args.workers,
            uncertainty=args.uncertainty,
            preset=args.preset or "paper",
            seed=args.seed,
            tune_summary=summary,
            tune_summary_shown_as=str(shown),
            study=study,
            progress=Progress.from_flags(STUDY, args.quiet, args.progress),
        )
    except StudyInputError as err:
        print(f"{STUDY}: {err}", file=sys.stderr)
        return 2
    out_dir = args.out
    if out_dir is None:
        out_dir = DEFAULT_OUT if study is None else default_out(study)
    path = write_results(out_dir, out.summary, out.figures, study=STUDY)
    write_report(build_report(path), path)  # from the saved folder only, as `ehopt report`
    s = out.summary
    for name, b in s["designs"].items():
        print(
            f"{name}: Kp {b['kp']:.3g} Kd {b['kd']:.3g}: P(overshoot) "
            f"{b['probability_of_overshoot']:.3f}, worst overshoot "
            f"{b['worst_case']['overshoot_pct']['value']:.3g} %, median rise "
            f"{_fmt(b['distributions']['rise_time_s'].get('median'))} s"
        )
    print(f"{s['throughput']['simulations_per_s']:.0f} simulations/s; wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
