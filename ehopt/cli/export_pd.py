"""``ehopt export pd``: the sampled PD law of a saved study as C99 (``ehopt_pd.h``, ``.c``)."""

from __future__ import annotations

import argparse
import math
import os
import sys
from pathlib import Path

from ehopt.cli.common import UsageError, reject_stdout

KIND = "pd"
SUMMARY = "the sampled PD law as C99 (ehopt_pd.h, ehopt_pd.c), gains and limits baked in"


def register(subparsers) -> None:
    from ehopt.export.design import DESIGNS

    p = subparsers.add_parser(
        KIND,
        help=SUMMARY,
        description=(
            "Write ehopt_pd.h and ehopt_pd.c into DIR: the paper's PD law of the study's servo "
            "family in its own units (rotary: u = Ka*(Kp*e1 + Kd*e2), e1 = Ks*ref - "
            "Ks*theta_load, e2 = -Kt*omega; the cylinder: u = Ka*(Kp*Ks*(x_ref - x) - "
            "Kd*Kt*v)), the speed filter of the design if any, saturation at +-u_max, as one C99 "
            "step per sample, with the design's gains and limits baked in and its sample time, "
            "units and provenance in the header. With a speed sensor the step is "
            "ehopt_pd_step(c, ref, position, speed); a design whose speed is the difference of "
            "the sampled position (speed_source = position_difference, e.g. the cylinder's "
            "deployable design) gets ehopt_pd_step(c, ref, position), the difference and its "
            "filter inside. No allocation, no library calls. The C computes the same bits as "
            "ehopt's sampled simulation (ehopt.sim.sampled.PDLaw); converter rounding and the "
            "delay are the target's hardware and scheduler."
        ),
        epilog="Exit codes: 0 ok, 2 bad input (nothing is written).",
    )
    p.add_argument(
        "--study",
        type=Path,
        default=Path("results/tune_pd"),
        metavar="DIR",
        help="results folder of a tuning study holding summary.json (default: %(default)s)",
    )
    p.add_argument(
        "--design",
        choices=DESIGNS,
        default="deployable",
        help=(
            "which design of the study: 'deployable' (sampled, as built) or 'pd' (the analog "
            "design; needs --sample-time) (default: %(default)s)"
        ),
    )
    p.add_argument(
        "--sample-time",
        type=float,
        default=None,
        metavar="SECONDS",
        help="sample time Ts [s] to run the analog 'pd' design at (refused for 'deployable')",
    )
    p.add_argument(
        "--out",
        type=Path,
        required=True,
        metavar="DIR",
        help="folder to write ehopt_pd.h and ehopt_pd.c into (created if its parent exists)",
    )
    p.set_defaults(handler=run)


def check_out_dir(path: Path) -> Path:
    """An output folder: existing, or creatable in an existing writable parent."""
    reject_stdout("--out", path, "this command writes a folder: name a DIR")
    if path.exists() and not path.is_dir():
        raise UsageError(f"--out {path}: exists and is not a folder")
    parent = path if path.is_dir() else path.parent
    if not parent.is_dir():
        raise UsageError(f"--out {path}: folder {str(parent)!r} does not exist")
    if not os.access(parent, os.W_OK):
        raise UsageError(f"--out {path}: folder {str(parent)!r} is not writable")
    return path


def design_from_args(args: argparse.Namespace):
    """The study's design, made sampled by ``--sample-time`` where it is analog."""
    from ehopt.export.design import DesignError, load_design
    from ehopt.model.implementation import Implementation, ImplementationError

    try:
        design = load_design(args.study, args.design)
    except DesignError as err:
        raise UsageError(f"--study {args.study} --design {args.design}: {err}") from None
    ts = args.sample_time
    if design.sampled:
        if ts is not None:
            raise UsageError(
                f"--sample-time {ts:g}: design '{design.name}' is already sampled at "
                f"Ts = {design.implementation.sample_time_s:g} s (it was certified as built)"
            )
        return design
    if ts is None:
        raise UsageError(
            f"--design {design.name}: the analog design has no sample time; give "
            "--sample-time SECONDS (or export --design deployable)"
        )
    if not math.isfinite(ts):
        raise UsageError(f"--sample-time {ts}: must be a finite number of seconds")
    try:
        imp = Implementation(controller="sampled", sample_time_s=ts)
    except ImplementationError as err:
        raise UsageError(f"--sample-time {ts:g}: {str(err).partition(': ')[2]}") from None
    import dataclasses

    note = (
        f"the analog design '{design.name}' run at the sample time given at export "
        f"(--sample-time {ts:g}); it was tuned and certified as a continuous loop, not at this Ts"
    )
    return dataclasses.replace(design, implementation=imp, note=note)


def warn_uncertified(design) -> None:
    """A design the study did not certify on the exact plant is exported, with a warning."""
    if design.certified is False:
        print(
            f"warning: design '{design.name}' is NOT certified on the exact plant "
            f"(see {design.study_dir}/summary.json); exporting it as saved",
            file=sys.stderr,
        )


def run(args: argparse.Namespace) -> int:
    from ehopt.export.pd import write_pd

    out = check_out_dir(args.out)
    design = design_from_args(args)
    warn_uncertified(design)
    from ehopt.export.pd import pd_sources

    try:
        pd_sources(design)  # a family without a C law (Family.c_law) fails here, not half-way
    except ValueError as err:
        raise UsageError(f"--study {args.study} --design {args.design}: {err}") from None
    out.mkdir(exist_ok=True)
    result = write_pd(design, out, command="ehopt export pd")
    for path in result.files:
        print(f"wrote {path}")
    imp = design.implementation
    print(
        f"design '{design.name}': Kp = {design.kp:.6g}, Kd = {design.kd:.6g}, "
        f"Ts = {imp.sample_time_s:g} s, u_max = {design.params.u_max:g} V"
        + ("; speed from the position difference" if imp.differentiates_position else "")
    )
    return 0
