"""Tune Kp and Kd for the minimum 10-90 % rise time with zero overshoot (the main job).

The NLP (CasADi + IPOPT, exact derivatives) runs single shooting on the smooth
closed loop with free crossing times, shared gains over the scenarios
(min-max), continuation on the smoothing widths, then certifies every scenario
on the exact plant (stick/slip friction, hard saturation, deadband). With an
``[implementation]`` and a ``[deployable]`` table (the default study has both),
also the deployable design for the loop as built, certified by Monte Carlo, and
its sample-time trade-off. Beside them: the P-only baseline, the time-optimal
limit per scenario, loop margins and the (Kp, Kd) landscape. Exits 1 if a
design fails its certification.

Usage::

    python studies/tune_pd.py [STUDY.toml] [--quick] [--out DIR] [--quiet | --progress]

Without a study file the built-in default runs (identical to
``studies/tune_pd.toml``: steps up 1 rad and down 0.65 rad). Writes
``DIR/summary.json``, PNG figures and the report built from them
(``DIR/report.html``, ``DIR/report.md``; default ``results/tune_pd``).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from ehopt.io import write_results
from ehopt.progress import Progress
from ehopt.report.builders import build_report
from ehopt.report.document import write_report
from ehopt.tuning.study import run
from ehopt.tuning.study_file import StudyError, default_study, load_study

DEFAULT_OUT = Path(__file__).resolve().parents[1] / "results" / "tune_pd"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("study", nargs="?", type=Path, help="study TOML (default: built-in)")
    parser.add_argument("--quick", action="store_true", help="coarse grids: a smoke test")
    parser.add_argument(
        "--out", type=Path, default=None, help=f"output folder (default {DEFAULT_OUT})"
    )
    parser.add_argument("--quiet", action="store_true", help="no progress lines on stderr")
    parser.add_argument("--progress", action="store_true", help="progress even if not a tty")
    args = parser.parse_args(argv)
    try:
        study = load_study(args.study) if args.study else default_study()
    except StudyError as err:
        print(f"tune_pd: {err}", file=sys.stderr)
        return 2
    out_dir = args.out or (DEFAULT_OUT if args.study is None else DEFAULT_OUT.parent / study.name)
    out = run(
        study, quick=args.quick, progress=Progress.from_flags("tune_pd", args.quiet, args.progress)
    )
    path = write_results(
        out_dir, out.summary, out.figures, study="tune_pd", study_file=study.source
    )
    write_report(build_report(path), path)  # from the saved folder only, as `ehopt report`
    print(f"tune_pd: {out.message}")
    print(f"tune_pd: wrote {path}")
    return out.exit_code


if __name__ == "__main__":
    sys.exit(main())
