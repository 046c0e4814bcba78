"""The deployable part of the tuning study: the design for the loop as built and its price.

`run_deployable` designs and certifies the deployable gains of a study that
has ``[implementation]`` and ``[deployable]`` (`ehopt.tuning.deployable`),
starting from the analog design, redoes them at the trade-off sample times,
and returns the summary blocks (``deployable``, ``sample_time_tradeoff``),
the exact runs for the figures and the verdict. Nothing is written here.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass

from ehopt.model.implementation import ASSUMPTIONS, default_assumptions
from ehopt.model.presets import family_of
from ehopt.progress import Progress
from ehopt.tuning.deployable import (
    DeployableDesign,
    DeployableSpec,
    design_deployable,
)
from ehopt.tuning.deployable_tradeoff import sample_time_tradeoff
from ehopt.tuning.gains import TuneOptions
from ehopt.tuning.sampled_nlp import delay_time
from ehopt.tuning.study_file import Study

__all__ = ["DeployableOutput", "QUICK", "run_deployable"]

# --quick: fewer draws (300 with no failure still bound P below 1 %), fewer rounds, and of
# the curve only the design's own sample time and the longest one (the cheapest NLPs); the
# study's pool (at most `QUICK_POOL` draws, the default study's) and critical draws: with
# a 64-draw pool and 2 critical draws the default study's first design failed its
# certification, and the second round's NLP cost far more than the batch sweeps of the
# larger pool; `QUICK_EXACT_CHECKS` draws of each certification re-simulated on the
# event-driven loop (the full run: `ehopt.tuning.monte_carlo.EXACT_CHECKS`, 6)
QUICK = {"draws": 300, "rounds": 3, "tradeoff_draws": 300}
QUICK_POOL = 256
QUICK_EXACT_CHECKS = 2


@dataclass(frozen=True)
class DeployableOutput:
    """What `run_deployable` hands back to the study.

    Attributes
    ----------
    design : the deployable design; block : ``summary["deployable"]``
    tradeoff : ``summary["sample_time_tradeoff"]`` rows; spec : the settings used
    """

    design: DeployableDesign
    block: dict
    tradeoff: list[dict]
    spec: DeployableSpec


def _spec(study: Study, quick: bool) -> DeployableSpec:
    spec = study.deployable
    if not quick:
        return spec
    times = spec.tradeoff_sample_times_s
    own = spec.implementation.sample_time_s
    ends = tuple(sorted({own, times[-1]})) if times else ()
    pool = min(spec.pool, QUICK_POOL)
    return dataclasses.replace(spec, tradeoff_sample_times_s=ends, pool=pool, **QUICK)


def _ratio(value, limit) -> float | None:
    ok = value is not None and limit is not None and limit.success
    return value / limit.rise_time_s if ok else None


def _assumptions(study) -> dict[str, str]:
    """Where each assumed hardware figure comes from: the family's stated sources."""
    try:
        return default_assumptions(study.base)
    except ValueError:  # a family without a stated deployable loop: the rotary's words
        return dict(ASSUMPTIONS)


def run_deployable(
    study: Study,
    options: TuneOptions,
    start: tuple[float, float],
    limits,
    *,
    quick: bool = False,
    executor=None,
    progress: Progress | None = None,
) -> DeployableOutput:
    """The deployable design of ``study`` and its trade-off curve (see the module docstring).

    Parameters
    ----------
    study : a study with ``deployable``; options : the NLP settings in use
    start : starting gains (the analog design)
    limits : per study scenario the time-optimal result (or None), for the ratios
    quick : the `QUICK` settings; executor : where batches run; progress : lines
    """
    progress = progress or Progress.off()
    spec = _spec(study, quick)
    checks = {"exact_checks": QUICK_EXACT_CHECKS} if quick else {}
    imp = spec.implementation
    wall = time.perf_counter()
    progress.say(f"deployable design for {imp.describe(family_of(study.base))}")
    design = design_deployable(
        study.scenarios,
        spec,
        options,
        start,
        executor=executor,
        progress=progress.child("deployable"),
        **checks,
    )
    t_design = time.perf_counter() - wall
    tradeoff = []
    if design.certified and spec.tradeoff_sample_times_s:
        shown = ", ".join(f"{1e3 * ts:g}" for ts in spec.tradeoff_sample_times_s)
        progress.say(f"trade-off over Ts = {shown} ms")
        tradeoff = sample_time_tradeoff(
            design,
            study.scenarios,
            spec,
            options,
            executor=executor,
            progress=progress.child("tradeoff"),
            **checks,
        )
    rows = []
    for i, row in enumerate(design.nominal):
        lim = limits[i] if limits else None
        rows.append({**row, "ratio_to_time_optimal": _ratio(row["rise_time_s"], lim)})
    cert = design.certificate
    nlp = design.nlp
    block = {
        "label": "deployable",
        # no NLP ran (no start found): no gains to speak of
        "kp": design.kp if nlp is not None else None,
        "kd": design.kd if nlp is not None else None,
        "implementation": imp.to_dict(),
        "implementation_description": imp.describe(family_of(study.base)),
        "equivalent_delay_s": delay_time(imp) if imp.sampled else 0.0,
        "assumptions": {k: _assumptions(study).get(k, "") for k in spec.assumed},
        "scenarios": rows,
        "monte_carlo": None if cert is None else cert.to_dict(),
        "certified": design.certified,
        "message": design.message,
        "settings": {
            **{k: v for k, v in spec.to_dict().items() if k != "implementation"},
            "quick": quick,
            **checks,
        },
        "design_scenarios": [
            {"name": sc.name, "amplitude": sc.amplitude, "params": sc.params.to_dict()}
            for sc in design.scenarios[len(study.scenarios) :]
        ],
        "overshoot_margin_pct": design.margin_pct,
        "rounds": list(design.rounds),
        "solver": None
        if nlp is None
        else {
            "status": nlp.status,
            "iterations": nlp.iterations,
            "wall_time_s": nlp.wall_time_s,
            "stages": list(nlp.stages),
            "active_constraints": list(nlp.active),
            "nlp_rise_time_s": list(nlp.rise_time_s[: len(study.scenarios)]),
        },
        "wall_time_s": {"design": t_design, "tradeoff": time.perf_counter() - wall - t_design},
    }
    return DeployableOutput(design, block, tradeoff, spec)
