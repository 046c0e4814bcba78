"""The sample-time trade-off: the deployable design redone at other sample times.

Each point of the curve is a full design (`ehopt.tuning.deployable.design_deployable`)
for the same loop at another Ts (same delay in samples, converters and noise), started
from the previous point, with the main design's critical draws as its scenarios and
the certification's failing draws joining them; its row states the certified rise
time, the gains and the certificate.
"""

from __future__ import annotations

import dataclasses
import time

from ehopt.progress import Progress
from ehopt.tuning.deployable import DeployableDesign, DeployableSpec, design_deployable
from ehopt.tuning.gains import TuneOptions
from ehopt.tuning.monte_carlo import EXACT_CHECKS
from ehopt.tuning.sampled_nlp import delay_time

__all__ = ["TRADEOFF_ROUNDS", "sample_time_tradeoff"]

# a point of the trade-off curve: no pool search (the main design's critical draws are its
# scenarios, the certification's failing draws join them), at most this many rounds
TRADEOFF_ROUNDS = 3


def sample_time_tradeoff(
    design: DeployableDesign,
    base_scenarios,
    spec: DeployableSpec,
    options: TuneOptions,
    *,
    executor=None,
    progress: Progress | None = None,
    exact_checks: int = EXACT_CHECKS,
) -> list[dict]:
    """Certified rise time against sample time: the design redone at each Ts (module doc).

    ``exact_checks``: as for `design_deployable`.
    """
    progress = progress or Progress.off()
    base = tuple(base_scenarios)
    ts0 = design.implementation.sample_time_s
    times = spec.tradeoff_sample_times_s
    # outwards from the design's own Ts, each point starting from its neighbour's gains
    shorter = sorted((t for t in times if t < ts0 * (1 - 1e-12)), reverse=True)
    longer = sorted(t for t in times if t > ts0 * (1 + 1e-12))
    rows = {}
    if len(shorter) + len(longer) < len(times):
        rows[ts0] = _tradeoff_row(design.implementation, design, design.certificate, 0.0)
    for chain in (shorter, longer):
        prev = design
        for ts in chain:
            wall = time.perf_counter()
            imp = design.implementation.with_(sample_time_s=ts)
            sub = dataclasses.replace(
                spec,
                implementation=imp,
                draws=spec.tradeoff_draws,
                pool=0,
                rounds=min(spec.rounds, TRADEOFF_ROUNDS),
            )
            progress.say(
                f"trade-off: Ts = {1e3 * ts:g} ms, from Kp {prev.kp:.4g}, Kd {prev.kd:.4g}"
            )
            d = _redesign(
                design, prev, base, sub, options, executor, progress.child(f"{1e3 * ts:g}ms"),
                exact_checks,
            )  # fmt: skip
            rows[ts] = _tradeoff_row(imp, d, d.certificate, time.perf_counter() - wall)
            if d.certified:
                prev = d
    return [rows[ts] for ts in sorted(rows)]


def _redesign(
    design, prev, base, spec, options, executor, progress, exact_checks=EXACT_CHECKS
) -> DeployableDesign:
    """The deployable design at another sample time, with the design's critical draws;
    the neighbouring design's gains are a candidate of the grid start."""
    critical = tuple(sc for sc in design.scenarios if sc not in base)
    return design_deployable(
        base,
        spec,
        options,
        (prev.kp, prev.kd),
        critical_scenarios=critical,
        executor=executor,
        progress=progress,
        exact_checks=exact_checks,
    )


def _tradeoff_row(imp, d: DeployableDesign, cert, wall) -> dict:
    """A point of the curve; without a certified design, no rise time (and no gains if
    no NLP ran)."""
    solved = d.nlp is not None
    return {
        "sample_time_s": imp.sample_time_s,
        "delay_samples": imp.delay_samples,
        "equivalent_delay_s": delay_time(imp),
        "kp": d.kp if solved else None,
        "kd": d.kd if solved else None,
        "rise_time_s": d.rise_time_s if d.certified else None,
        "certified": d.certified,
        "message": d.message,
        "probability_of_overshoot": None if cert is None else cert.probability_of_overshoot,
        "upper_95": None if cert is None else cert.upper_95,
        "draws": None if cert is None else cert.draws,
        "wall_time_s": wall,
    }
