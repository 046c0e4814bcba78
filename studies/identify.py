"""Closed-loop parameter identification on synthetic measurements with known truth.

Measured records are made by the EXACT simulator (stick/slip friction, hard
saturation) with the Table 1 parameters, plus white noise on the load angle
(0.5 mrad, ~ a 12-bit position channel) and on the amplifier voltage
(2 mV). `ehopt.uq.identification.identify` fits the SMOOTH model to them by
multiple-shooting least squares, from a start 30 % off the truth. For each
experiment the study reports the estimates with 95 % confidence intervals
against the truth, the model-mismatch bias (the same fit on noise-free data)
against the interval, and which parameters the experiment cannot identify:

- ``fast_step``: 2 rad step, 0.3 s (saturated slew and landing);
- ``slow_sine``: 0.2 rad sine at 0.5 Hz, 2 s (speed reversals, stiction);
- ``stalled_step``: 1 rad step, 1 s, 0.7 s of it stalled by friction: here
  the smooth model's creep biases the fit beyond the interval (shown, not hidden);
- identifiability: (Le, Tc, B, Kh, tau) from the fast step, and (Tc, B, Kh,
  tau) with the leakage known from the fast step (Tc and B then merge into one
  torque Tc + B*omega of the slew) and from the slow sine (which separates them).

The records are written as CSV (``<name>.csv``, columns t, ref, theta_load,
u) so ``ehopt identify results/identify/fast_step.csv --kp 3 --kd 3`` can be
run on them.

Usage::

    python studies/identify.py [--quick] [--out DIR] [--quiet | --progress]

The study itself is `ehopt.uq.identify_study`; progress goes to stderr on a
terminal.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from ehopt.io import write_results
from ehopt.progress import Progress
from ehopt.report import build_report, write_report
from ehopt.uq.identify_study import STUDY, run

DEFAULT_OUT = Path(__file__).resolve().parents[1] / "results" / STUDY


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument(
        "--quick", action="store_true", help="shorter sine, no stalled step, coarser fit grid"
    )
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT, help=f"output folder ({DEFAULT_OUT})")
    ap.add_argument("--quiet", action="store_true", help="no progress lines on stderr")
    ap.add_argument("--progress", action="store_true", help="progress lines even if not a tty")
    args = ap.parse_args(argv)
    out = run(args.quick, Progress.from_flags(STUDY, args.quiet, args.progress))
    path = write_results(args.out.resolve(), out.summary, out.figures, out.files, study=STUDY)
    write_report(build_report(path), path)  # from the saved folder only, as `ehopt report`
    summary = out.summary
    for f in summary["findings"]:
        print(f)
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
