"""The deployable design: the fastest PD gains that keep zero overshoot on the loop as built.

For an implementation (`ehopt.model.implementation.Implementation`: sampled,
delayed, converters, noise) and a parameter spread (an uncertainty preset),
`design_deployable` first adds, as scenarios, the ``critical`` draws of a *pool*
of parameter draws that the start design (the analog one) overshoots most,
then repeats, at most ``rounds`` times:

1. from the fastest feasible point of a gain grid (batched exact plant), the
   tuning NLP on the loop as built (`ehopt.tuning.sampled_nlp`, or the
   analog NLP for an analog implementation), min-max over the study's
   scenarios plus the *critical draws* found so far, with the overshoot bound
   tightened by the noise margin (`ehopt.tuning.monte_carlo.noise_margin_pct`:
   3 standard deviations of the load angle that sensor noise and converter
   rounding cause in the linearised sampled loop) plus any extra margin the
   certification asked for; its smoothing is `WIDTH_FACTOR` (the Monte Carlo
   on the exact plant certifies, not the NLP's model). At its iteration limit
   the NLP is resumed (`ehopt.tuning.sampled_nlp`); if it still stops there, it
   is wandering along a flat optimum (the crossing times hop between sample
   nodes) and its last point goes on when it meets the phase margin and the
   final error (`_requirements`), the round recording that it did not converge;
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
   next certification uses fresh draws again). A design that passes is
   certified only if it also meets the phase margin and the final error on
   the exact nominal loop as built.

A design that is not certified after ``rounds`` says so; the study then
exits non-zero. `sample_time_tradeoff` redoes the design at other sample
times (the critical draws found kept, no pool search, the neighbouring
design's gains a candidate start), answering "how fast must my controller
run?".
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, field

import numpy as np

from ehopt.linear.loop import rest_delayed_phase_margins, rest_modulus_margins
from ehopt.model.implementation import Implementation
from ehopt.model.presets import family_of
from ehopt.model.references import step
from ehopt.model.uncertainty import Uncertainty
from ehopt.progress import Progress
from ehopt.sim.closed_loop import simulate
from ehopt.sim.sampled import output_step
from ehopt.sim.sweep import SweepSpec, family_spec, run_sweep
from ehopt.tuning.gains import NlpResult, Scenario, TuneOptions, kp_lower_bound, solve_gains
from ehopt.tuning.monte_carlo import (
    EXACT_CHECKS,
    MonteCarloCertificate,
    certify_by_monte_carlo,
    noise_margin_pct,
)
from ehopt.tuning.nlp import MODULUS_GRID
from ehopt.tuning.sampled_loop import differentiates, filter_coefficient, speed_path
from ehopt.tuning.sampled_nlp import delay_time, solve_sampled_gains

__all__ = ["DeployableDesign", "DeployableSpec", "design_deployable"]

# how a certified design from an NLP at its iteration limit is described (the report
# lists the trade-off rows whose message says "the NLP stopped at")
UNCONVERGED = "the gains are its last iterate, certified but not a converged optimum"
MARGIN_STEP_PCT = 0.02  # least growth of the margin after a failed certification
POOL_DRAWS = 10**6  # noise draws of the pool start here (the certification's start at 0)
# start grid of the NLP (log-spaced), per 100 of the study's kp_max and kd_max
GRID_KP, GRID_KD, GRID_N = (1.0, 60.0), (0.5, 60.0), 8
# the NLP's smoothing (`ehopt.model.family.Smoothing().scaled`): the exact Monte Carlo
# certifies, and narrower widths move the gains by < 0.1 % while IPOPT cycles on them at
# short sample times
WIDTH_FACTOR = 1.0
# IPOPT iterations per solve: a solve that stops there with its crossings off their
# brackets is resumed with the brackets moved (`ehopt.tuning.sampled_nlp`)
MAX_ITER = 40
PM_TOL_DEG = 0.01  # the NLP holds its phase-margin row to IPOPT's tolerance
MM_TOL = 1e-3  # and its modulus-margin rows (grid points: a hair below between them)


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
    max_iter : IPOPT iterations per solve of a round's NLP (each solve resumes twice
        after the limit; a servo whose rise is nearly flat in the gains needs more)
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
    max_iter: int = MAX_ITER

    def to_dict(self) -> dict:
        d = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        if self.max_iter == MAX_ITER:  # the default: the summaries' settings as before it
            del d["max_iter"]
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
        return None if not rises or any(v is None for v in rises) else max(rises)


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
        sweep = family_spec(
            SweepSpec(step(sc.amplitude), sc.t_final, implementation=loop), sc.params
        )
        first = POOL_DRAWS + s * len(pool.values)
        out = run_sweep(sweep, pool.values, kp, kd, executor=executor, first_draw=first)
        # a run that failed (a diverging loop) ranks no draw: it says nothing about which
        # parameters are critical
        over = np.where(out["success"], out["overshoot_pct"], np.nan)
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
        table = type(sc.params)
        params = table(**dict(zip(table.names(), row["values"], strict=True)))
        out.append(Scenario(name, sc.amplitude, sc.t_final, params))
    return out


def _grid_start(
    base, scenarios, imp: Implementation, options: TuneOptions, extra, executor, current
) -> tuple[float, float] | None:
    """The best start for the NLP: the fastest feasible point of a gain grid, refined once.

    Every point of a log grid (and the current gains) runs every scenario on the
    batched exact-friction plant under the controller as built without noise; a
    point is feasible when its sampled loop is stable and no scenario overshoots by
    more than its own noise margin plus ``extra`` [% of step] (the NLP's bound there),
    the study's steps end within the final-error tolerance and the nominal phase
    margin of the delayed loop (`delay_time`) holds. A second, finer grid spans one
    cell of the first around its best point. The NLP is not convex in the gains:
    this keeps it from settling in a slow local optimum, and a start near the
    optimum saves the active-set moves of its crossing brackets.

    With no feasible point, the start is the point that meets the phase margin and
    the stall bound on Kp (`ehopt.tuning.gains.kp_lower_bound`) with the least
    overshoot excess: the NLP then decides. None when no point meets those two (the
    sample time is too long for the phase margin and the final error together).
    """
    # the grid spans the study's gain bounds as the rotary servo's spans 100
    kp_s, kd_s = options.kp_max / 100, options.kd_max / 100
    kps = np.geomspace(GRID_KP[0] * kp_s, GRID_KP[1] * kp_s, GRID_N)
    kds = np.geomspace(GRID_KD[0] * kd_s, GRID_KD[1] * kd_s, GRID_N)
    gains = [current, *((a, b) for a in kps for b in kds)]
    best = _best_gains(base, scenarios, imp, options, extra, executor, gains)
    if best is None:
        return None
    cell_kp, cell_kd = (kps[1] / kps[0]), (kds[1] / kds[0])
    kps = best[0] * np.geomspace(1 / cell_kp, cell_kp, GRID_N)
    kds = best[1] * np.geomspace(1 / cell_kd, cell_kd, GRID_N)
    fine = [best, *((a, b) for a in kps for b in kds)]
    return _best_gains(base, scenarios, imp, options, extra, executor, fine) or best


def _best_gains(base, scenarios, imp, options, extra, executor, gains):
    """The best of ``gains`` as `_grid_start` ranks them, or None.

    The linear checks (a stable linearised sampled loop, Kp above the stall bound, the
    phase margin) come first; only the points that pass them are simulated.
    """
    kp, kd = np.array([g[0] for g in gains]), np.array([g[1] for g in gains])
    base_ok = kp >= kp_lower_bound(base, options.final_error_pct)
    if options.phase_margin_deg is not None:
        tau = delay_time(imp) if imp.sampled else 0.0
        pm = rest_delayed_phase_margins(
            base[0].params, kp, kd, tau, first_only=options.modulus_margin is not None
        )
        base_ok &= pm >= options.phase_margin_deg
    if options.modulus_margin is not None:
        base_ok &= _modulus(base, kp, kd, imp) >= options.modulus_margin
    margin = np.full(len(gains), np.inf)
    for i in np.flatnonzero(base_ok):
        margin[i] = _noise_margin(base, kp[i], kd[i], imp) + extra
    base_ok &= np.isfinite(margin)  # inf: the linearised sampled loop is unstable
    idx = np.flatnonzero(base_ok)
    if idx.size == 0:
        return None
    quiet = (
        imp.with_(position_noise_rms_rad=0.0, speed_noise_rms_rad_s=0.0) if imp.sampled else None
    )
    worst_rise = np.zeros(idx.size)
    excess = np.zeros(idx.size)  # worst overshoot beyond the bound [% of step]
    final_ok = np.ones(idx.size, dtype=bool)
    for s, sc in enumerate(scenarios):
        spec = family_spec(
            SweepSpec(step(sc.amplitude), sc.t_final, implementation=quiet), sc.params
        )
        values = np.tile(sc.params.to_vector(), (idx.size, 1))
        out = run_sweep(spec, values, kp[idx], kd[idx], executor=executor)
        over = np.nan_to_num(out["overshoot_pct"], nan=np.inf)
        excess = np.maximum(excess, over - margin[idx])
        if s < len(base):
            final = np.abs(np.nan_to_num(out["final_error_pct"], nan=np.inf))
            final_ok &= final <= options.final_error_pct
            worst_rise = np.maximum(worst_rise, np.where(out["rose"], out["rise_time_s"], np.inf))
    ok = final_ok & (excess <= 0)
    j = int(np.argmin(np.where(ok, worst_rise, np.inf))) if ok.any() else int(np.argmin(excess))
    return (float(kp[idx[j]]), float(kd[idx[j]]))


def _modulus(base, kp, kd, imp: Implementation) -> np.ndarray:
    """Modulus margins of the delayed nominal loop as the sampled NLP's rows see it."""
    if not imp.sampled:
        return rest_modulus_margins(base[0].params, kp, kd, MODULUS_GRID)
    filtered = differentiates(imp) or filter_coefficient(imp) < 1.0
    path = speed_path(imp, MODULUS_GRID) if filtered else None
    return rest_modulus_margins(base[0].params, kp, kd, MODULUS_GRID, delay_time(imp), path)


def _requirements(base, kp, kd, imp: Implementation, options: TuneOptions) -> list[str]:
    """The design requirements besides overshoot that ``(kp, kd)`` misses (empty: none).

    The phase margin of the delayed nominal loop (`delay_time`) and the final error of
    the study's steps on the exact loop as built, nominal parameters, no noise.
    """
    unmet = []
    if options.phase_margin_deg is not None:
        tau = delay_time(imp) if imp.sampled else 0.0
        pm = float(
            rest_delayed_phase_margins(
                base[0].params, [kp], [kd], tau, first_only=options.modulus_margin is not None
            )[0]
        )
        if pm < options.phase_margin_deg - PM_TOL_DEG:
            unmet.append(f"phase margin {pm:.4g} deg < {options.phase_margin_deg:g} deg")
    if options.modulus_margin is not None:
        mm = float(_modulus(base, [kp], [kd], imp)[0])
        if mm < options.modulus_margin - MM_TOL:
            unmet.append(f"modulus margin {mm:.4g} < {options.modulus_margin:g}")
    rows, _ = _nominal_rows(base, kp, kd, imp)
    for row in rows:
        fe = abs(row["final_error_pct"])
        if not fe <= options.final_error_pct:
            unmet.append(f"{row['name']}: final error {fe:.3g} % > {options.final_error_pct:g} %")
    return unmet


def _nominal_rows(base, kp, kd, imp: Implementation) -> tuple[list[dict], list]:
    """Exact metrics of the study scenarios on the loop as built, nominal plant, no noise."""
    quiet = None
    if imp.sampled:
        quiet = imp.with_(position_noise_rms_rad=0.0, speed_noise_rms_rad_s=0.0)
    dt = output_step(imp.sample_time_s) if imp.sampled else 1e-3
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


def certified_message(shown: str, kp: float, kd: float, spec: DeployableSpec, cert, nlp) -> str:
    """The message of a certified design: the loop ``shown``, the gains, the certificate
    (`MonteCarloCertificate`), and, when its NLP (`NlpResult`) stopped short of
    convergence (a usable last iterate), that the gains are no converged optimum."""
    message = (
        f"certified for {shown}: kp = {kp:.6g}, kd = {kd:.6g}; P(overshoot > "
        f"{spec.threshold_pct:g} %) = {100 * cert.probability_of_overshoot:.2f} % "
        f"(95 % bound {100 * cert.upper_95:.2f} % <= {100 * spec.max_probability:g} %) over "
        f"{cert.draws} draws"
    )
    if not nlp.success:
        message += (
            f"; the NLP stopped at {nlp.status} after {nlp.iterations} iterations: {UNCONVERGED}"
        )
    return message


def design_deployable(
    base_scenarios,
    spec: DeployableSpec,
    options: TuneOptions,
    start: tuple[float, float],
    *,
    critical_scenarios: tuple[Scenario, ...] = (),
    executor=None,
    progress: Progress | None = None,
    exact_checks: int = EXACT_CHECKS,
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
    exact_checks : draws of each certification re-simulated on the event-driven loop
        (`certify_by_monte_carlo`; the quick study's fewer)
    """
    progress = progress or Progress.off()
    wall = time.perf_counter()
    imp = spec.implementation
    base = tuple(base_scenarios)
    nominal = base[0].params
    shown = imp.describe(family_of(nominal))  # in the family's units
    pool = None
    if spec.uncertainty is not None and spec.pool > 0:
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
    if (
        pool is not None
        and not critical_scenarios
        and math.isfinite(_noise_margin(base, kp, kd, imp))
    ):
        # the draws the start design (e.g. the analog one) fails worst join from round 1
        # (if its sampled loop is stable: a diverging loop ranks nothing)
        seeds = _pool_violators(base, kp, kd, imp, pool, spec, known, executor)
        scenarios += seeds
        known |= {sc.name for sc in seeds}
        progress.say(f"{len(seeds)} pool draws the start design overshoots most: scenarios")
    for r in range(spec.rounds):
        if warm is None:  # a new scenario set: start from the best grid point
            found = _grid_start(base, scenarios, imp, options, extra, executor, (kp, kd))
            if found is None:
                message = (
                    "no gains of the start grid keep a stable sampled loop with the phase margin"
                    f" (delay {1e3 * delay_time(imp):.3g} ms included) and Kp above the final "
                    "error's stall bound together: no design for "
                    + imp.describe(family_of(nominal))
                )
                break
            kp, kd = found
            progress.say(f"round {r + 1}: start at the best grid point, Kp {kp:.4g}, Kd {kd:.4g}")
        # the noise margin tightens the study's own bound (0 for a no-overshoot study;
        # negative where the study allows a creep past the target)
        margin = _noise_margin(base, kp, kd, imp) + extra
        if options.overshoot_margin_pct:
            margin += options.overshoot_margin_pct
        opts = dataclasses.replace(
            options,
            overshoot_margin_pct=margin,
            kp_initial=kp,
            kd_initial=kd,
            width_factors=(WIDTH_FACTOR,),
            max_iter=spec.max_iter,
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
        # at its iteration limit the NLP was wandering along a flat optimum (the crossings
        # hop between sample nodes); its last point goes on if it meets the requirements
        # the Monte Carlo does not check, the certification then decides
        usable = nlp.status == "Maximum_Iterations_Exceeded" and not _requirements(
            base, nlp.kp, nlp.kd, imp, options
        )
        record["converged"] = nlp.success
        if not nlp.success and not usable:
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
            exact_checks=exact_checks,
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
    rows, runs = _nominal_rows(base, kp, kd, imp) if nlp is not None else ([], [])
    unmet = _requirements(base, kp, kd, imp, options) if certified else []
    if unmet:
        certified = False
        message = "Monte Carlo passed, but " + "; ".join(unmet)
    if certified:
        message = certified_message(shown, kp, kd, spec, cert, nlp)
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
