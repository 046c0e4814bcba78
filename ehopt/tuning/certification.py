"""Certification of tuned gains on the exact plant.

Certification: the optimum is simulated on the *exact* plant (stick/slip
friction, hard saturation, deadband; `ehopt.sim.closed_loop.simulate`) and on the
smooth model (CVODES, independent of the shooting integrator). A design
whose exact response overshoots beyond ``certify_overshoot_pct`` or misses
the final-error tolerance fails certification.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from ehopt.model.family import Smoothing
from ehopt.model.references import step
from ehopt.sim.closed_loop import SimulationError, simulate
from ehopt.sim.metrics import StepMetrics
from ehopt.tuning.gains import Scenario, stall_error_bound

__all__ = ["Certification", "ScenarioCheck", "certify"]


@dataclass(frozen=True)
class ScenarioCheck:
    """Exact and smooth step metrics of one scenario at the tuned gains.

    Attributes
    ----------
    scenario : the scenario; exact : metrics on the exact plant; smooth : metrics on
        the smooth model (CVODES, the NLP's widths); nlp_rise_time_s : the NLP's value
    stall_error_bound_pct : analytic largest final error at these gains [% of step]
    passed : overshoot and final error within the tolerances on the exact plant
    reasons : why not, in words
    exact_result, smooth_result : the simulations (for plots)
    """

    scenario: Scenario
    exact: StepMetrics
    smooth: StepMetrics
    nlp_rise_time_s: float
    stall_error_bound_pct: float
    passed: bool
    reasons: tuple[str, ...]
    exact_result: object = field(repr=False, compare=False)
    smooth_result: object = field(repr=False, compare=False)

    def to_dict(self) -> dict:
        ex, sm = self.exact.to_dict(), self.smooth.to_dict()
        keys = ("rise_time_s", "overshoot_pct", "final_error_pct", "settling_time_s")
        gap = {k: (None if ex[k] is None or sm[k] is None else ex[k] - sm[k]) for k in keys}
        return {
            "name": self.scenario.name,
            "amplitude": self.scenario.amplitude,
            "t_final": self.scenario.t_final,
            **{k: ex[k] for k in keys},
            "t10_s": ex["t10_s"],
            "t90_s": ex["t90_s"],
            "rose": ex["rose"],
            "settled": ex["settled"],
            "exact": ex,
            "smooth": sm,
            "gap_exact_minus_smooth": gap,
            "nlp_rise_time_s": self.nlp_rise_time_s,
            "stall_error_bound_pct": self.stall_error_bound_pct,
            "exact_events": len(self.exact_result.events),
            "passed": self.passed,
            "reasons": list(self.reasons),
        }


@dataclass(frozen=True)
class Certification:
    """`certify` outcome: per-scenario checks and the verdict."""

    kp: float
    kd: float
    checks: tuple[ScenarioCheck, ...]
    passed: bool
    final_error_pct: float
    certify_overshoot_pct: float

    @property
    def reasons(self) -> list[str]:
        return [f"{c.scenario.name}: {r}" for c in self.checks for r in c.reasons]


def certify(
    scenarios,
    kp: float,
    kd: float,
    *,
    final_error_pct: float,
    certify_overshoot_pct: float,
    smoothing: Smoothing,
    nlp_rise_times: tuple[float, ...] | None = None,
    dt: float = 5e-4,
) -> Certification:
    """Simulate every scenario at (kp, kd) on the exact plant and the smooth model; judge it.

    Parameters
    ----------
    scenarios : the scenarios; kp, kd : gains
    final_error_pct : allowed |final error| on the exact plant [% of step]
    certify_overshoot_pct : allowed overshoot on the exact plant [% of step]
    smoothing : widths of the smooth model compared against
    nlp_rise_times : the NLP's rise times, reported beside the simulated ones
    dt : output sample time of the simulations [s] (the metrics interpolate)

    Returns
    -------
    Certification (``passed`` False if any scenario fails; the reasons say why)
    """
    checks = []
    for i, sc in enumerate(scenarios):
        t_final = round(sc.t_final / dt) * dt
        reasons = []
        try:
            ex = simulate(sc.params, kp, kd, step(sc.amplitude), t_final, dt=dt)
        except SimulationError as err:
            raise SimulationError(f"certification of {sc.name!r}: {err}", err.t_fail) from None
        sm = simulate(sc.params, kp, kd, step(sc.amplitude), t_final, dt=dt, smoothing=smoothing)
        me, ms = ex.step_metrics(), sm.step_metrics()
        if not me.rose:
            reasons.append("the exact response never reaches 90 % of the step")
        if me.overshoot_pct > certify_overshoot_pct:
            reasons.append(
                f"exact overshoot {me.overshoot_pct:.4g} % > {certify_overshoot_pct:g} %"
            )
        if abs(me.final_error_pct) > final_error_pct:
            reasons.append(
                f"exact final error {me.final_error_pct:.4g} % outside +/-{final_error_pct:g} %"
            )
        bound = 100 * stall_error_bound(sc.params, kp) / abs(sc.amplitude)
        checks.append(
            ScenarioCheck(
                scenario=sc,
                exact=me,
                smooth=ms,
                nlp_rise_time_s=math.nan if nlp_rise_times is None else nlp_rise_times[i],
                stall_error_bound_pct=bound,
                passed=not reasons,
                reasons=tuple(reasons),
                exact_result=ex,
                smooth_result=sm,
            )
        )
    return Certification(
        kp=float(kp),
        kd=float(kd),
        checks=tuple(checks),
        passed=all(c.passed for c in checks),
        final_error_pct=final_error_pct,
        certify_overshoot_pct=certify_overshoot_pct,
    )
