"""Robustness of the tuned PD under parameter uncertainty (Monte Carlo) and robust tuning.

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
        [--uncertainty FILE.toml] [--seed N]

Writes ``DIR/summary.json``, figures and the report (``report.html`` and its
Markdown twin ``report.md``, built from the saved folder by
`ehopt.report.robustness`, as ``ehopt report DIR`` does; default
``results/robustness``). The study itself is `ehopt.uq.robustness_study`;
progress goes to stderr on a terminal (``--quiet``, ``--progress``).
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

from ehopt.io import write_results
from ehopt.progress import Progress
from ehopt.report import build_report, write_report
from ehopt.uq.robustness_study import STUDY, StudyInputError, run

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_OUT = ROOT / "results" / STUDY
TUNE_SUMMARY = ROOT / "results" / "tune_pd" / "summary.json"


def _fmt(v, f=".3g"):
    return "n/a" if v is None or (isinstance(v, float) and not math.isfinite(v)) else format(v, f)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="few samples and a coarse gain grid")
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT, help=f"output folder ({DEFAULT_OUT})")
    ap.add_argument("--samples", type=int, default=None, help="Monte-Carlo samples per design")
    ap.add_argument(
        "--scheduler",
        default="processes",
        metavar="NAME|ADDRESS",
        help="threads, processes (default), dask-local, or a Dask scheduler address tcp://host:port",
    )
    ap.add_argument("--workers", type=int, default=None, help="processes / Dask workers (cores)")
    ap.add_argument("--uncertainty", default="uncertainty", help="uncertainty preset or TOML file")
    ap.add_argument("--preset", default="paper", help="nominal parameter preset or TOML file")
    ap.add_argument("--seed", type=int, default=0, help="Monte-Carlo seed (scenarios: seed + 1000)")
    ap.add_argument("--quiet", action="store_true", help="no progress lines on stderr")
    ap.add_argument("--progress", action="store_true", help="progress lines even if not a tty")
    args = ap.parse_args(argv)
    if args.samples is not None and args.samples < 1:
        ap.error(f"--samples {args.samples}: must be >= 1")
    if args.workers is not None and args.workers < 1:
        ap.error(f"--workers {args.workers}: must be >= 1")
    try:
        out = run(
            quick=args.quick,
            samples=args.samples,
            scheduler=args.scheduler,
            workers=args.workers,
            uncertainty=args.uncertainty,
            preset=args.preset,
            seed=args.seed,
            tune_summary=TUNE_SUMMARY,
            tune_summary_shown_as=str(TUNE_SUMMARY.relative_to(ROOT)),
            progress=Progress.from_flags(STUDY, args.quiet, args.progress),
        )
    except StudyInputError as err:
        print(f"{STUDY}: {err}", file=sys.stderr)
        return 2
    path = write_results(args.out, out.summary, out.figures, study=STUDY)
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
