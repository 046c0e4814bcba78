"""Reproduce the scenarios of the paper's Figs. 3-12 and check its claims on the exact model.

P-control (Kd = 0) and velocity feedback (PD) on a 1 rad step (Figs. 3-6),
the step decrease 0 -> -0.65 rad (Figs. 7-8), a sine (Figs. 9-10) and a ramp
(Figs. 11-12), each with its control signal. The paper gives no gains, so they
are chosen here by a stated computation (a grid, plus bisection for P); the
proper NLP tuning is ``studies/tune_pd.py``'s job. Every claim of the paper is
then checked with numbers from these runs, and the P loop is re-run with
Tc = 0 to show that Coulomb friction is what the paper's P result leaves out.

Usage::

    python studies/reproduce_paper.py [--quick] [--out DIR]

Writes ``DIR/summary.json``, PNG figures and the generated report
(``DIR/report.html``, ``DIR/report.md``; default ``results/paper``).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from ehopt.io import write_results
from ehopt.report import build_report, write_report
from ehopt.sim.rotary.paper_study import STUDY, run

DEFAULT_OUT = Path(__file__).resolve().parents[1] / "results" / "paper"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument(
        "--quick", action="store_true", help="coarse grids and short horizons (a few seconds)"
    )
    parser.add_argument(
        "--out", type=Path, default=DEFAULT_OUT, help=f"output folder (default {DEFAULT_OUT})"
    )
    args = parser.parse_args(argv)
    out = run(args.quick)
    write_results(args.out, out.summary, out.figures, study=STUDY, study_file=Path(__file__).name)
    # The report is built from the saved folder only, as `ehopt report` would.
    write_report(build_report(args.out), args.out)
    summary = out.summary
    for c in summary["claims"]:
        print(f"[{'yes' if c['reproduced'] else ' no'}] {c['claim']}: {c['model_value']}")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
