"""The physical limit: minimum rise time and minimum arrival time of any drive signal.

For the paper's two steps (up 1 rad, down 0.65 rad) the study solves the
time-optimal control problems of `ehopt.limit.time_optimal` (valve drive free within
+/-u_max, no overshoot, start and end at rest): minimum 10-90 % rise time and
minimum time to arrive at rest at the reference. It replays each optimal
drive open loop on the exact plant, compares with the PD design Kp = Kd = 3
simulated on the exact plant, checks the no-reversal assumption
(``monotone=False``), and sweeps the step size against the two flow bounds
(the largest no-load flow and the steady full-drive speed).

Usage::

    python studies/time_optimal.py [--quick] [--out DIR]

Writes ``DIR/summary.json``, ``DIR/trajectories.png``, ``DIR/amplitude_sweep.png``
and the report built from them (``DIR/report.html``, ``DIR/report.md``;
default ``results/time_optimal``). The study itself is `ehopt.limit.rotary.study`.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from ehopt.io import write_results
from ehopt.limit.rotary.study import STUDY, run
from ehopt.report import build_report, write_report

DEFAULT_OUT = Path(__file__).resolve().parents[1] / "results" / "time_optimal"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="coarse grids, fewer step sizes")
    parser.add_argument(
        "--out", type=Path, default=DEFAULT_OUT, help=f"output folder (default {DEFAULT_OUT})"
    )
    args = parser.parse_args(argv)
    out = run(args.quick)
    summary, scenarios = out.summary, out.summary["scenarios"]
    path = write_results(
        args.out, summary, out.figures, study=STUDY, study_file=Path(__file__).name
    )
    write_report(build_report(path), path)  # from the saved folder only, as `ehopt report`
    for s in scenarios:
        r, a, pd = s["rise"], s["arrival"], s["pd"]
        e = r["exact_open_loop"]
        print(
            f"{s['name']}: min rise {r['rise_time_s']:.4f} s"
            f" (exact replay {e['rise_time_s']:.4f} s,"
            f" overshoot {e['overshoot_pct']:.3f} %), min arrival {a['arrival_time_s']:.4f} s;"
            f" PD rise / limit = {pd['rise_time_ratio_to_limit']:.3f}"
        )
    print(f"{summary['solver']['solves']} solves in {summary['solver']['study_wall_time_s']:.1f} s")
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
