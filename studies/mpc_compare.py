"""Compare the tuned PD, nonlinear MPC (converged and real-time) and the time-optimal limit.

All closed loops run on the exact plant (stiction, hard saturation,
deadband). References: step up 1 rad, step down 0.65 rad, sine 1 rad at 0.5 Hz,
ramp 1 rad/s; then the plant off nominal (Le, Tc, Kh +/- 30 %, hot and cold oil)
with the NMPC's model kept nominal, and a Monte Carlo over the uncertainty preset.
The main NMPC reads the rig's sensors (load angle, motor speed) and estimates the
rest. PD gains: ``results/tune_pd/summary.json`` (``pd.kp``, ``pd.kd``), re-tuned
with `ehopt.tuning.gains` if that file is absent; the deployable PD (sampled loop,
Monte Carlo) is that summary's ``deployable`` design (the tuned gains in the
DEPLOYABLE loop, said so in the summary, while it has none).

Usage::

    python studies/mpc_compare.py [--quick] [--out DIR] [--no-jit] [--dt 0.002] [--horizon 20]
                                  [--kp KP --kd KD] [--python-rti] [--draws N] [--workers W]
    python studies/mpc_compare.py --study studies/mpc_compare_cylinder.toml [--quick]
                                  [--out DIR] [--draws N] [--workers W]

With ``--study FILE`` the comparison of another servo family's steps
(`ehopt.mpc.family_study`: full-state and measured-output NMPC, the deployable PD
and the time-optimal limit, mismatch cases, Monte Carlo), written to
``results/<the study's name>`` by default.

The real-time NMPC runs as the compiled C step of ``ehopt export mpc`` when gcc
and make are present (the Python RTI beside it as the reference), else (or with
``--python-rti``) as the Python RTI; the summary says which.

Writes ``DIR/summary.json``, PNG figures and ``DIR/report.md`` + ``report.html``
(default ``results/mpc_compare``).
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

from ehopt.export.design import DesignError, load_design
from ehopt.export.mpc_runtime import compiled_rti_builder
from ehopt.io import write_results
from ehopt.model.families import FAMILIES
from ehopt.model.implementation import DEPLOYABLE
from ehopt.model.presets import load_preset
from ehopt.mpc.family_figures import figures as family_figures
from ehopt.mpc.family_study import load_study, run_study
from ehopt.mpc.measured_study import SampledPDDesign
from ehopt.mpc.rotary.study import pd_gains, run
from ehopt.progress import Progress
from ehopt.report.document import write_report
from ehopt.report.mpc_family import build as build_family
from ehopt.report.rotary.mpc import build

STUDY = "mpc_compare"
ROOT = Path(__file__).resolve().parents[1]
DEFAULT_OUT = ROOT / "results" / STUDY


def deployable_pd(kp: float, kd: float, source: str) -> SampledPDDesign:
    """The tuning study's deployable design, or the tuned gains in the DEPLOYABLE loop."""
    folder = ROOT / "results" / "tune_pd"
    try:
        design = load_design(folder, "deployable")
    except DesignError as err:
        why = str(err).replace(f"{ROOT}/", "")
        return SampledPDDesign(
            kp, kd, DEPLOYABLE, f"NOT the deployable design ({why}): the PD gains ({source}) "
            "in the DEPLOYABLE loop"
        )  # fmt: skip
    certified = {True: "certified", False: "NOT certified", None: "certification not stated"}
    prov = design.provenance
    return SampledPDDesign(
        design.kp,
        design.kd,
        design.implementation,
        f"the tuning study's design 'deployable', read from "
        f"{folder.relative_to(ROOT)}/summary.json ({certified[design.certified]} there; study "
        f"run {prov.get('date_utc') or '?'}, commit {prov.get('git_commit') or '?'})",
    )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument(
        "--quick",
        action="store_true",
        help="short runs, three mismatch cases (steps, no converged NMPC), 2 Monte-Carlo draws",
    )
    parser.add_argument(
        "--out", type=Path, default=DEFAULT_OUT, help=f"output folder (default {DEFAULT_OUT})"
    )
    parser.add_argument(
        "--no-jit", action="store_true", help="do not compile the RTI's QP builder to C"
    )
    parser.add_argument("--dt", type=float, default=2e-3, help="NMPC sample time Ts [s]")
    parser.add_argument("--horizon", type=int, default=20, help="NMPC horizon N [intervals]")
    parser.add_argument(
        "--kp", type=float, help="PD gain Kp [1] (default: the tuned one, tune_pd results)"
    )
    parser.add_argument("--kd", type=float, help="PD gain Kd [1] (give with --kp)")
    parser.add_argument(
        "--python-rti", action="store_true", help="run the Python RTI, not the compiled C step"
    )
    parser.add_argument("--draws", type=int, help="Monte-Carlo draws (default 500, 2 with --quick)")
    parser.add_argument(
        "--workers", type=int, default=1, help="processes for the Monte Carlo (default 1)"
    )
    parser.add_argument(
        "--study", type=Path, help="a family study file (e.g. studies/mpc_compare_cylinder.toml)"
    )
    parser.add_argument("--quiet", action="store_true", help="no progress lines on stderr")
    parser.add_argument("--progress", action="store_true", help="progress even if not a tty")
    args = parser.parse_args(argv)
    if (args.kp is None) != (args.kd is None):
        parser.error("--kp and --kd go together")
    for name in ("kp", "kd"):
        value = getattr(args, name)
        if value is not None and not (math.isfinite(value) and value >= 0):
            parser.error(f"--{name} {value}: must be finite and >= 0")
    if not (math.isfinite(args.dt) and 1e-4 <= args.dt <= 0.05):
        parser.error(f"--dt {args.dt}: must lie in [1e-4, 0.05] s")
    if not 2 <= args.horizon <= 400:
        parser.error(f"--horizon {args.horizon}: must lie in 2..400")
    if args.draws is not None and not 1 <= args.draws <= 100000:
        parser.error(f"--draws {args.draws}: must lie in 1..100000")
    if not 1 <= args.workers <= 64:
        parser.error(f"--workers {args.workers}: must lie in 1..64")
    if args.study is not None:
        return run_family_study(args)
    params = load_preset("paper")
    if args.kp is not None:
        kp, kd, source = args.kp, args.kd, "given on the command line"
    else:
        kp, kd, source = pd_gains(ROOT / "results", params, args.quick)
    pd_design = deployable_pd(kp, kd, source)
    out = run(
        params,
        kp,
        kd,
        source,
        pd_design=pd_design,
        mc_draws=args.draws,
        workers=args.workers,
        quick=args.quick,
        jit=not args.no_jit,
        dt=args.dt,
        horizon=args.horizon,
        progress=Progress.from_flags(STUDY, args.quiet, args.progress),
        rti_builder=None if args.python_rti else compiled_rti_builder,
    )
    path = write_results(
        args.out, out.summary, out.figures, out.files, study=STUDY, study_file=Path(__file__).name
    )
    write_report(build(path), path)
    print(f"PD gains kp = {kp:.4g}, kd = {kd:.4g} ({source})")
    print(f"NMPC RTI: {out.summary['mpc_config']['rti_implementation']}")
    print(f"measured-output NMPC: {out.summary['measured']['implementation']}")
    print(f"deployable PD: {pd_design.source}")
    for line in out.summary["findings"]:
        print(f"- {line}")
    print(f"wrote {path}")
    return 0


def run_family_study(args) -> int:
    """``--study FILE``: the family study of `ehopt.mpc.family_study` and its report."""
    study = load_study(args.study)
    out_dir = args.out if args.out != DEFAULT_OUT else ROOT / "results" / study.name
    progress = Progress.from_flags(study.name, args.quiet, args.progress)
    summary, traces = run_study(
        study, ROOT, quick=args.quick, workers=args.workers, progress=progress, draws=args.draws
    )
    family = FAMILIES[summary["family"]]
    figs = family_figures(family, study.steps, traces, summary["time_optimal"])
    path = write_results(out_dir, summary, figs, study=study.name, study_file=str(args.study.name))
    write_report(build_family(path), path)
    for line in summary["findings"]:
        print(f"- {line}")
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
