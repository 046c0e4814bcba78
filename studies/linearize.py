"""Linearise the servo at rest and at named operating points; Bode, root loci, margins.

At the nominal point (at rest, valve at null, slip-side friction) the plant is
linearised by exact CasADi Jacobians in scaled states; the study writes the
open- and closed-loop Bode diagrams (the closed loop overlaid with the first
harmonic of exact-model sine sweeps at several amplitudes: the analogue of
the paper's Fig. 2), root loci over Kp and over Kd, poles/zeros, a small-step
check of the linear model against the exact one, Merritt's omega_h and
delta_h, margins, and a table of the named operating points
(``ehopt/presets/operating_points.toml``).

Usage::

    python studies/linearize.py [--quick] [--out DIR] [--kp 3] [--kd 3] [--op NAME|key=value ...]

Writes ``DIR/summary.json``, ``DIR/linearization.json``, PNG figures and the
generated report (``DIR/report.html``, ``DIR/report.md``; default ``results/linearize``).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from ehopt.io import write_results
from ehopt.linear.rotary.operating_points import load_operating_points, parse_op
from ehopt.linear.rotary.study import run
from ehopt.model.presets import load_preset
from ehopt.report.builders import build_report
from ehopt.report.document import write_report

STUDY = "linearize"
DEFAULT_OUT = Path(__file__).resolve().parents[1] / "results" / "linearize"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="small sweep, short simulations")
    parser.add_argument(
        "--out", type=Path, default=DEFAULT_OUT, help=f"output folder (default {DEFAULT_OUT})"
    )
    parser.add_argument("--kp", type=float, default=3.0, help="position gain Kp [1] (default 3)")
    parser.add_argument("--kd", type=float, default=3.0, help="velocity gain Kd [1] (default 3)")
    parser.add_argument(
        "--op",
        action="append",
        default=[],
        metavar="NAME|KEY=VALUE",
        help="operating point: a named point and/or conditions in SI (default: rest)",
    )
    args = parser.parse_args(argv)
    params = load_preset("paper")
    spec = parse_op(args.op or ["rest"])
    others = [s for name, s in load_operating_points().items() if name != spec.name]
    out = run(params, spec, args.kp, args.kd, quick=args.quick, extra_points=others)
    path = write_results(
        args.out, out.summary, out.figures, out.files, study=STUDY, study_file=Path(__file__).name
    )
    write_report(build_report(path), path)  # from the saved folder only, as `ehopt report`
    s = out.summary
    m = s["margins"]
    print(f"operating point: {spec.describe()} -> {s['regime']}")
    for note in s["linearization_notes"]:
        print(f"  kink: {note}")
    print(
        f"omega_h = {s['omega_h_rad_s']:.4g} rad/s, delta_h = {s['delta_h']:.4g}, "
        f"mechanical pole {s['hydraulics'].mechanical_pole_rad_s:.4g} rad/s"
    )
    print(
        f"Kp = {args.kp:g}, Kd = {args.kd:g}: GM = {m.gain_margin_db:.2f} dB at "
        f"{m.phase_crossover_rad_s:.4g} rad/s, PM = {m.phase_margin_deg:.2f} deg at "
        f"{m.gain_crossover_rad_s:.4g} rad/s, bandwidth {m.bandwidth_rad_s:.4g} rad/s"
    )
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
