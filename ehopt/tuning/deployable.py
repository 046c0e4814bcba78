"""The deployable design: the fastest PD gains that keep zero overshoot on the loop as built.

For an implementation (`ehopt.model.implementation.Implementation`: sampled,
delayed, converters, noise) and a parameter spread (an uncertainty preset),
`design_deployable` repeats, at most ``rounds`` times:

1. the tuning NLP on the loop as built (`ehopt.tuning.sampled_nlp`, or the
   analog NLP for an analog implementation), min-max over the study's
   scenarios plus the *critical draws* found so far, with the overshoot bound
   tightened by the noise margin (`ehopt.tuning.monte_carlo.noise_margin_pct`:
   3 standard deviations of the load angle that sensor noise and converter
   rounding cause in the linearised sampled loop) plus any extra margin the
   certification asked for;
2. a check on a *pool* of parameter draws (batched exact-friction plant, the
   controller as built, noise): up to ``critical`` draws that overshoot most
   beyond the threshold join the NLP's scenarios (for the step on which they
   are worst), and the NLP runs again;
3. with no violator left in the pool, the certification by Monte Carlo on
   fresh draws (`ehopt.tuning.monte_carlo.certify_by_monte_carlo`, at least
   ``draws`` of them, another seed than the pool): certified when the 95 %
   upper bound of P(overshoot > threshold) is at most ``max_probability``.
   If it fails, the margin grows by the excess of the ``1 - max_probability``
   quantile of the overshoot over the threshold, and the loop goes on (the
   next certification uses fresh draws again).

A design that is not certified after ``rounds`` says so; the study then
exits non-zero. `sample_time_tradeoff` repeats steps 1 and 3 for other
sample times (the final scenario set kept), answering "how fast must my
controller run?".
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, field

import numpy as np

from ehopt.linear.linearization import loop_margins
from ehopt.model.implementation import Implementation
from ehopt.model.params import Params
from ehopt.model.references import step
from ehopt.model.uncertainty import Uncertainty
from ehopt.progress import Progress
from ehopt.sim.closed_loop import simulate
from ehopt.sim.sweep import SweepSpec, run_sweep
from ehopt.tuning.gains import NlpResult, Scenario, TuneOptions, solve_gains
from ehopt.tuning.monte_carlo import (
    MonteCarloCertificate,
    certify_by_monte_carlo,
    noise_margin_pct,
)
from ehopt.tuning.sampled_nlp import delay_time, solve_sampled_gains

__all__ = ["DeployableDesign", "DeployableSpec", "design_deployable", "sample_time_tradeoff"]

MARGIN_STEP_PCT = 0.02  # least growth of the margin after a failed certification
POOL_DRAWS = 10**6  # noise draws of the pool start here (the certification's start at 0)
GRID_KP, GRID_KD, GRID_N = (1.0, 60.0), (0.5, 60.0), 8  # start grid of the NLP (log-spaced)


@dataclass(frozen=True)
class DeployableSpec:
    """What the deployable design is for and how it is certified.

    Attributes
    ----------
    implementation : the controller as built
    assumed : implementation keys not given by the study (the stated hardware defaults)
    uncertainty : the parameter spread (None: the nominal plant, noise only)
    draws : Monte-Carlo draws of the certification (each runs every scenario)
    threshold_pct : an overshoot above this fails a draw [% of step]
    max_probability : certified when the upper bound of P(fail) is at most this
    confidence : of the upper bound
    seed : of the Monte-Carlo draws (the pool uses seed + 1000)
    pool, critical, rounds : scenario generation: pool size, draws added per round, rounds
    tradeoff_sample_times_s : sample times of the trade-off curve [s] (empty: none)
    tradeoff_draws : Monte-Carlo draws per point of the curve
    """

    implementation: Implementation
    assumed: tuple[str, ...] = ()
    uncertainty: Uncertainty | None = None
    draws: int = 2000
    threshold_pct: float = 0.1
    max_probability: float = 0.01
    confidence: float = 0.95
    seed: int = 0
    pool: int = 256
    critical: int = 3
    rounds: int = 6
    tradeoff_sample_times_s: tuple[float, ...] = ()
    tradeoff_draws: int = 500

    def to_dict(self) -> dict:
        d = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        d["implementation"] = self.implementation.to_dict()
        d["uncertainty"] = None if self.uncertainty is None else self.uncertainty.origin
        return d


@dataclass(frozen=True)
class DeployableDesign:
    """Outcome of `design_deployable`.

    Attributes
    ----------
    kp, kd : the gains; implementation : the loop they are for
    nlp : the last NLP; certificate : the last Monte-Carlo certification (or None)
    scenarios : the NLP's scenarios (the study's plus the critical draws)
    nominal : exact metrics per study scenario on the loop as built, nominal
        parameters, no noise (`ehopt.sim.sampled`), as rows
    margin_pct : the overshoot margin of the last NLP [% of step]
    rounds : per round: scenarios, margin, gains, rise, pool violators, certification
    certified, message : the verdict
    """

    kp: float
    kd: float
    implementation: Implementation
    nlp: NlpResult
    certificate: MonteCarloCertificate | None
    scenarios: tuple[Scenario, ...]
    nominal: tuple[dict, ...]
    margin_pct: float
    rounds: tuple[dict, ...]
    certified: bool
    message: str
    wall_time_s: float
    runs: tuple = field(default=(), repr=False, compare=False)

    @property
    def rise_time_s(self) -> float | None:
        """Worst rise over the study's scenarios on the nominal loop as built [s]."""
        rises = [r["rise_time_s"] for r in self.nominal]
        return None if any(v is None for v in rises) else max(rises)


def _solve(scenarios, n_base: int, imp, options: TuneOptions, warm, progress) -> NlpResult:
    # the phase margin at the nominal plant (the first scenario's) and the final error
    # on the study's scenarios, as the analog design; the draws: no overshoot only
    if imp.sampled:
        return solve_sampled_gains(
            scenarios,
            imp,
            options,
            warm_start=warm,
            raise_on_failure=False,
            progress=progress,
            pm_params=[scenarios[0].params],
            nominal_scenarios=n_base,
        )
    return solve_gains(
        scenarios, options, warm_start=warm, raise_on_failure=False, progress=progress
    )


def _noise_margin(scenarios, kp, kd, imp: Implementation) -> float:
    return max(noise_margin_pct(sc.params, kp, kd, imp, sc.amplitude) for sc in scenarios)


def _pool_violators(base, kp, kd, imp, pool, spec, known, executor) -> list[Scenario]:
    """The pool draws that overshoot most beyond the threshold, as new scenarios."""
    worst: dict[int, tuple[float, Scenario]] = {}
    for s, sc in enumerate(base):
        loop = imp if imp.sampled else None
        sweep = SweepSpec(step(sc.amplitude), sc.t_final, implementation=loop)
        first = POOL_DRAWS + s * len(pool.values)
        out = run_sweep(sweep, pool.values, kp, kd, executor=executor, first_draw=first)
        over = np.nan_to_num(out["overshoot_pct"], nan=np.inf)
        for i in (int(i) for i in np.flatnonzero(over > spec.threshold_pct)):
            if any(f"{b.name}@pool{i}" in known for b in base):
                continue  # already a scenario (for one step or the other)
            if i not in worst or over[i] > worst[i][0]:
                draw = Scenario(f"{sc.name}@pool{i}", sc.amplitude, sc.t_final, pool.params(i))
                worst[i] = (float(over[i]), draw)
    ranked = sorted(worst.items(), key=lambda kv: -kv[1][0])[: spec.critical]
    return [sc for _, (_, sc) in ranked]


def _certificate_violators(base, cert: MonteCarloCertificate, spec, known) -> list[Scenario]:
    """The certification's worst failing draws (not yet scenarios), as scenarios."""
    out = []
    for row in cert.worst_draws:
        name = f"{row['scenario']}@mc{cert.stats['seed']}.{row['draw']}"
        if name in known or len(out) == spec.critical:
            continue
        sc = next(s for s in base if s.name == row["scenario"])
        params = Params(**dict(zip(Params.names(), row["values"], strict=True)))
        out.append(Scenario(name, sc.amplitude, sc.t_final, params))
    return out


def _grid_start(
    base, scenarios, imp: Implementation, options: TuneOptions, margin, executor, current
) -> tuple[float, float]:
    """The best start for the NLP: the fastest feasible point of a coarse gain grid.

    Every point of a log grid (and the current gains) runs every scenario on the
    batched exact-friction plant under the controller as built without noise; a
    point is feasible when no scenario overshoots by more than ``margin`` [% of step],
    the study's steps end within the final-error tolerance and the nominal phase
    margin of the delayed loop (`delay_time`) holds. The NLP is not convex in the
    gains: this keeps it from settling in a slow local optimum.
    """
    kps, kds = np.geomspace(*GRID_KP, GRID_N), np.geomspace(*GRID_KD, GRID_N)
    gains = [current, *((a, b) for a in kps for b in kds)]
    quiet = (
        imp.with_(position_noise_rms_rad=0.0, speed_noise_rms_rad_s=0.0) if imp.sampled else None
    )
    worst_rise = np.zeros(len(gains))
    ok = np.ones(len(gains), dtype=bool)
    for s, sc in enumerate(scenarios):
        spec = SweepSpec(step(sc.amplitude), sc.t_final, implementation=quiet)
        values = np.tile(sc.params.to_vector(), (len(gains), 1))
        kp, kd = [g[0] for g in gains], [g[1] for g in gains]
        out = run_sweep(spec, values, kp, kd, executor=executor)
        ok &= np.nan_to_num(out["overshoot_pct"], nan=np.inf) <= margin
        if s < len(base):
            final = np.abs(np.nan_to_num(out["final_error_pct"], nan=np.inf))
            ok &= final <= options.final_error_pct
            worst_rise = np.maximum(worst_rise, np.where(out["rose"], out["rise_time_s"], np.inf))
    if options.phase_margin_deg is not None:
        tau = delay_time(imp) if imp.sampled else 0.0
        for i, (kp, kd) in enumerate(gains):
            if ok[i]:
                m = loop_margins(base[0].params, kp, kd)
                pm = m.phase_margin_deg - math.degrees(m.gain_crossover_rad_s * tau)
                ok[i] = m.stable and pm >= options.phase_margin_deg
    if not ok.any():
        return current
    i = int(np.argmin(np.where(ok, worst_rise, np.inf)))
    return gains[i]


def _nominal_rows(base, kp, kd, imp: Implementation) -> tuple[list[dict], list]:
    """Exact metrics of the study scenarios on the loop as built, nominal plant, no noise."""
    quiet = None
    if imp.sampled:
        quiet = imp.with_(position_noise_rms_rad=0.0, speed_noise_rms_rad_s=0.0)
    dt = min(1e-3, imp.sample_time_s) if imp.sampled else 1e-3
    keys = ("rise_time_s", "overshoot_pct", "final_error_pct", "settling_time_s", "t10_s")
    keys += ("t90_s", "rose", "settled")
    rows, runs = [], []
    for sc in base:
        ref = step(sc.amplitude)
        res = simulate(sc.params, kp, kd, ref, sc.t_final, dt=dt, implementation=quiet)
        m = res.step_metrics().to_dict()
        row = {"name": sc.name, "amplitude": sc.amplitude, "t_final": sc.t_final}
        rows.append({**row, **{k: m[k] for k in keys}, "exact_events": len(res.events)})
        runs.append(res)
    return rows, runs


def design_deployable(
    base_scenarios,
    spec: DeployableSpec,
    options: TuneOptions,
    start: tuple[float, float],
    *,
    critical_scenarios: tuple[Scenario, ...] = (),
    executor=None,
    progress: Progress | None = None,
) -> DeployableDesign:
    """The deployable design for ``spec`` (see the module docstring).

    Parameters
    ----------
    base_scenarios : the study's scenarios (nominal parameters, or a region's points):
        the NLP's, the certification's and the reported ones
    spec : implementation, spread and certification settings
    options : the study's NLP options (tolerances, phase margin, continuation)
    start : starting gains (e.g. the analog design)
    critical_scenarios : parameter draws known to be critical (another design's), also
        in the NLP from the start
    executor : where the batched simulations run (default: this process)
    progress : progress lines (default: none)
    """
    progress = progress or Progress.off()
    wall = time.perf_counter()
    imp = spec.implementation
    base = tuple(base_scenarios)
    nominal = base[0].params
    pool = None
    if spec.uncertainty is not None:
        pool = spec.uncertainty.sample(nominal, spec.pool, seed=spec.seed + 1000)
    scenarios = [*base, *critical_scenarios]
    known = {sc.name for sc in critical_scenarios}  # names of the draws in the NLP
    kp, kd = start
    extra = 0.0
    nlp = cert = None
    history: list[dict] = []
    certified, message = False, ""
    warm = None
    mc_seed = spec.seed
    for r in range(spec.rounds):
        margin = _noise_margin(base, kp, kd, imp) + extra
        if warm is None:  # a new scenario set: start from the best grid point
            kp, kd = _grid_start(base, scenarios, imp, options, margin, executor, (kp, kd))
        opts = dataclasses.replace(
            options,
            overshoot_margin_pct=margin,
            kp_initial=kp,
            kd_initial=kd,
            width_factors=options.width_factors[-2:]
            if warm is None
            else options.width_factors[-1:],
        )
        progress.say(
            f"round {r + 1}: NLP over {len(scenarios)} scenarios, overshoot margin {margin:.3f} %"
        )
        nlp = _solve(scenarios, len(base), imp, opts, warm, progress)
        record = {
            "round": r + 1,
            "scenarios": len(scenarios),
            "margin_pct": margin,
            "status": nlp.status,
            "kp": nlp.kp,
            "kd": nlp.kd,
            "nlp_rise_time_s": nlp.objective_s,
        }
        history.append(record)
        if not nlp.success:
            message = f"the deployable NLP failed ({nlp.status} after {nlp.iterations} iterations)"
            break
        kp, kd = nlp.kp, nlp.kd
        new = (
            [] if pool is None else _pool_violators(base, kp, kd, imp, pool, spec, known, executor)
        )
        record["pool_violators_added"] = [sc.name for sc in new]
        if new:
            progress.say(f"round {r + 1}: {len(new)} pool draws overshoot: added as scenarios")
            scenarios += new
            known |= {sc.name for sc in new}
            warm = None
            continue
        progress.say(f"round {r + 1}: Monte-Carlo certification, {spec.draws} draws")
        cert = certify_by_monte_carlo(
            base,
            kp,
            kd,
            imp,
            spec.uncertainty,
            nominal,
            draws=spec.draws,
            seed=mc_seed,
            threshold_pct=spec.threshold_pct,
            max_probability=spec.max_probability,
            confidence=spec.confidence,
            executor=executor,
            progress=progress,
        )
        record["certification"] = {
            "seed": mc_seed,
            "failures": cert.failures,
            "upper_95": cert.upper_95,
            "certified": cert.certified,
        }
        if cert.certified:
            certified = True
            break
        # failing draws join the scenarios (parameter-driven failures) and the margin grows
        # by the excess of the overshoot quantile that must hold (noise-driven ones); the
        # next certification draws afresh
        failing = _certificate_violators(base, cert, spec, known)
        scenarios += failing
        known |= {sc.name for sc in failing}
        step_up = max(cert.quantile_pct - spec.threshold_pct, MARGIN_STEP_PCT)
        extra += step_up
        mc_seed += 7919
        warm = None if failing else nlp
        record["certification_violators_added"] = [sc.name for sc in failing]
        progress.say(
            f"round {r + 1}: not certified (upper bound {100 * cert.upper_95:.2f} % > "
            f"{100 * spec.max_probability:g} %): {len(failing)} failing draws added, margin "
            f"+ {step_up:.3f} %"
        )
    rows, runs = _nominal_rows(base, kp, kd, imp)
    if certified:
        message = (
            f"certified for {imp.describe()}: kp = {kp:.6g}, kd = {kd:.6g}; P(overshoot > "
            f"{spec.threshold_pct:g} %) = {100 * cert.probability_of_overshoot:.2f} % "
            f"(95 % bound {100 * cert.upper_95:.2f} % <= {100 * spec.max_probability:g} %) over "
            f"{cert.draws} draws"
        )
    elif not message:
        bound = "no certification ran"
        if cert is not None:
            bound = (
                f"95 % bound of P(overshoot) {100 * cert.upper_95:.2f} % > "
                f"{100 * spec.max_probability:g} %"
            )
        message = f"NOT certified after {spec.rounds} rounds: {bound}"
    return DeployableDesign(
        kp=float(kp),
        kd=float(kd),
        implementation=imp,
        nlp=nlp,
        certificate=cert,
        scenarios=tuple(scenarios),
        nominal=tuple(rows),
        margin_pct=history[-1]["margin_pct"] if history else math.nan,
        rounds=tuple(history),
        certified=certified,
        message=message,
        wall_time_s=time.perf_counter() - wall,
        runs=tuple(runs),
    )


def sample_time_tradeoff(
    design: DeployableDesign,
    base_scenarios,
    spec: DeployableSpec,
    options: TuneOptions,
    *,
    executor=None,
    progress: Progress | None = None,
) -> list[dict]:
    """Certified rise time against sample time: the design redone at each Ts (module doc)."""
    progress = progress or Progress.off()
    base = tuple(base_scenarios)
    rows = []
    for ts in spec.tradeoff_sample_times_s:
        wall = time.perf_counter()
        imp = design.implementation.with_(sample_time_s=ts)
        if abs(ts - design.implementation.sample_time_s) <= 1e-12 * ts:
            rows.append(_tradeoff_row(design.implementation, design, base, design.certificate, 0.0))
            continue
        sub = dataclasses.replace(spec, implementation=imp, draws=spec.tradeoff_draws)
        progress.say(f"trade-off: Ts = {1e3 * ts:g} ms")
        d = _redesign(design, base, sub, options, executor, progress.child(f"Ts={1e3 * ts:g}ms"))
        rows.append(_tradeoff_row(imp, d, base, d.certificate, time.perf_counter() - wall))
    return rows


def _redesign(design, base, spec, options, executor, progress) -> DeployableDesign:
    """The deployable design at another sample time, from the final scenario set."""
    critical = tuple(sc for sc in design.scenarios if sc not in base)
    return design_deployable(
        base,
        spec,
        options,
        (design.kp, design.kd),
        critical_scenarios=critical,
        executor=executor,
        progress=progress,
    )


def _tradeoff_row(imp, d: DeployableDesign, base, cert, wall) -> dict:
    return {
        "sample_time_s": imp.sample_time_s,
        "delay_samples": imp.delay_samples,
        "equivalent_delay_s": delay_time(imp),
        "kp": d.kp,
        "kd": d.kd,
        "rise_time_s": d.rise_time_s,
        "certified": d.certified,
        "probability_of_overshoot": None if cert is None else cert.probability_of_overshoot,
        "upper_95": None if cert is None else cert.upper_95,
        "draws": None if cert is None else cert.draws,
        "wall_time_s": wall,
    }
