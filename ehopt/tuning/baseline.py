"""Derivative-free baseline for the PD tuning NLP: Nelder-Mead over simulations.

Same problem as `ehopt.tuning.gains.solve_gains` (same scenarios, same smooth model
and widths, same compiled RODAS3 integrator on a uniform grid), solved by
``scipy.optimize.minimize(method="Nelder-Mead")`` on ``log(kp), log(kd)``
with the constraints as penalties: the objective is the worst rise time
(crossings interpolated on the grid) plus ``PENALTY`` seconds per unit of
overshoot, final-error shortfall, stall-bound and phase-margin violation.
Used by the ``"tune"`` benchmark to compare wall time and optimum.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
from scipy.optimize import minimize

from ehopt.linear.loop import rest_margins
from ehopt.model.family import Smoothing
from ehopt.model.presets import family_of
from ehopt.sim.shooting import position_readout, rest_start, shooter, widths_vector
from ehopt.tuning.gains import Scenario, TuneOptions, kp_lower_bound

__all__ = [
    "NelderMeadRace",
    "NelderMeadResult",
    "PENALTY",
    "nelder_mead_gains",
    "nelder_mead_to_target",
    "penalised_objective",
]

PENALTY = 10.0  # s per unit (1 = 100 %) of constraint violation


@dataclass(frozen=True)
class NelderMeadResult:
    """Outcome of `nelder_mead_gains`.

    Attributes
    ----------
    kp, kd : best gains found; objective_s : penalised objective there [s]
    max_rise_s : worst rise time on the smooth model (grid crossings) [s]
    violation : summed constraint violation at the optimum (0: feasible)
    nfev, nit : objective evaluations and iterations; success, message : scipy's
    wall_time_s : total time [s]; eval_time_s : mean time per evaluation [s]
    """

    kp: float
    kd: float
    objective_s: float
    max_rise_s: float
    violation: float
    nfev: int
    nit: int
    success: bool
    message: str
    wall_time_s: float
    eval_time_s: float


def _crossing(t: np.ndarray, y: np.ndarray, level: float) -> float:
    k = np.flatnonzero(y >= level)
    if k.size == 0 or k[0] == 0:
        return math.nan
    i = int(k[0])
    return float(t[i - 1] + (level - y[i - 1]) * (t[i] - t[i - 1]) / (y[i] - y[i - 1]))


def penalised_objective(
    scenarios, options: TuneOptions, smoothing: Smoothing, h: float = 5e-4
):  # fmt: skip
    """``f(kp, kd) -> (objective [s], worst rise [s], violation)`` on the smooth model."""
    sh = shooter(options.scheme, options.jit, family=family_of(scenarios[0].params))
    w = widths_vector(smoothing)
    kp_min = kp_lower_bound(scenarios, options.final_error_pct)
    fe = options.final_error_pct / 100
    top = 1 - options.overshoot_margin_pct / 100
    grids = []
    for sc in scenarios:
        n = max(1, round(sc.t_final / h))
        grids.append((sh.trajectory(0, n), sc.t_final / n, np.arange(1, n + 1) * sc.t_final / n))

    def f(kp: float, kd: float) -> tuple[float, float, float]:
        worst, viol = 0.0, 0.0
        for sc, (traj, hs, t) in zip(scenarios, grids, strict=True):
            za0 = rest_start(sc.params, sh)
            z = np.asarray(traj(za0, hs, sc.amplitude, kp, kd, sc.params.to_vector(), w))
            k, scale_k, divisor = position_readout(sc.params)
            y = z[k] * scale_k / (divisor * sc.amplitude)
            origin = float(sh.family.reference_origin(sc.params))
            y = y - origin / sc.amplitude if origin else y
            if not np.all(np.isfinite(y)):
                return math.inf, math.inf, math.inf
            t10, t90 = _crossing(t, y, 0.1), _crossing(t, y, 0.9)
            if math.isnan(t90):  # never rises: penalise the shortfall, count the horizon
                worst = max(worst, sc.t_final)
                viol += 0.9 - float(np.max(y))
            else:
                worst = max(worst, t90 - (0.0 if math.isnan(t10) else t10))
            viol += max(0.0, float(np.max(y)) - top) + max(0.0, (1 - fe) - float(y[-1]))
        viol += max(0.0, kp_min - kp) / kp_min
        if options.phase_margin_deg is not None:
            pm = min(
                rest_margins(q, kp, kd, bandwidth=False)["phase_margin_deg"]
                for q in _param_sets(scenarios)
            )
            pm = pm if math.isfinite(pm) else 180.0
            viol += max(0.0, options.phase_margin_deg - pm) / options.phase_margin_deg
        return worst + PENALTY * viol, worst, viol

    return f


def _log_start(options: TuneOptions) -> np.ndarray:
    """``log(kp), log(kd)`` of the NLP's starting gains (kd = 0 moved to 1e-3: a log)."""
    return np.log([options.kp_initial, max(options.kd_initial, 1e-3)])


def _param_sets(scenarios):
    sets = []
    for sc in scenarios:
        if not any(sc.params == q for q in sets):
            sets.append(sc.params)
    return sets


def nelder_mead_gains(
    scenarios: list[Scenario] | tuple[Scenario, ...],
    options: TuneOptions | None = None,
    *,
    smoothing: Smoothing | None = None,
    h: float = 5e-4,
    xatol: float = 1e-4,
    fatol: float = 1e-7,
    maxfev: int = 4000,
) -> NelderMeadResult:
    """Minimise the penalised objective with Nelder-Mead from the NLP's starting gains.

    Parameters
    ----------
    scenarios, options : as for `ehopt.tuning.gains.solve_gains`
    smoothing : model widths (default: the NLP's last continuation stage)
    h : grid step [s]; xatol : tolerance on log gains; fatol : on the objective [s]
    maxfev : evaluation budget
    """
    options = options or TuneOptions()
    smoothing = smoothing or family_of(scenarios[0].params).default_smoothing.scaled(
        options.width_factors[-1]
    )
    f = penalised_objective(tuple(scenarios), options, smoothing, h)
    wall = time.perf_counter()

    def obj(v: np.ndarray) -> float:
        return f(math.exp(v[0]), math.exp(v[1]))[0]

    res = minimize(
        obj,
        _log_start(options),
        method="Nelder-Mead",
        options={"xatol": xatol, "fatol": fatol, "maxfev": maxfev, "adaptive": False},
    )
    wall = time.perf_counter() - wall
    kp, kd = (float(math.exp(v)) for v in res.x)
    value, worst, viol = f(kp, kd)
    return NelderMeadResult(
        kp=kp,
        kd=kd,
        objective_s=float(value),
        max_rise_s=float(worst),
        violation=float(viol),
        nfev=int(res.nfev),
        nit=int(res.nit),
        success=bool(res.success),
        message=str(res.message),
        wall_time_s=wall,
        eval_time_s=wall / max(int(res.nfev), 1),
    )


@dataclass(frozen=True)
class NelderMeadRace:
    """Outcome of `nelder_mead_to_target`: how long Nelder-Mead needs to match an optimum.

    Attributes
    ----------
    target_max_rise_s : worst smooth rise time to match [s]; rel_tol : allowed excess (1e-3: 0.1 %)
    reached : whether a feasible point within the tolerance was found
    nfev_to_target, time_to_target_s : evaluations and wall time [s] until then (None if not)
    restarts : Nelder-Mead runs started (1 = no restart); nfev, wall_time_s : totals
    kp, kd, max_rise_s : best feasible point found (violation 0), its worst rise [s]
    """

    target_max_rise_s: float
    rel_tol: float
    reached: bool
    nfev_to_target: int | None
    time_to_target_s: float | None
    restarts: int
    nfev: int
    wall_time_s: float
    kp: float
    kd: float
    max_rise_s: float


def nelder_mead_to_target(
    scenarios: list[Scenario] | tuple[Scenario, ...],
    options: TuneOptions,
    target_max_rise_s: float,
    *,
    smoothing: Smoothing | None = None,
    rel_tol: float = 1e-3,
    h: float = 5e-4,
    max_restarts: int = 20,
    maxfev: int = 4000,
    kick: float = 0.5,
    seed: int = 0,
) -> NelderMeadRace:
    """Nelder-Mead with restarts until it matches a given optimum (or the budget ends).

    One Nelder-Mead run stops on its simplex tolerance, often far along the flat
    valley of this problem (rise time falls slowly as both gains grow together);
    a user would restart it. Each restart starts from the last result plus a
    normal kick of ``kick`` on ``log(kp), log(kd)`` (seeded: reproducible). The
    race ends at the first evaluation that is feasible (no penalty) with a worst
    rise time within ``rel_tol`` of ``target_max_rise_s``, or after
    ``max_restarts`` runs or ``maxfev`` evaluations in all.
    """
    if not (target_max_rise_s > 0 and math.isfinite(target_max_rise_s)):
        raise ValueError(f"target_max_rise_s = {target_max_rise_s}: must be positive and finite")
    smoothing = smoothing or family_of(scenarios[0].params).default_smoothing.scaled(
        options.width_factors[-1]
    )
    f = penalised_objective(tuple(scenarios), options, smoothing, h)
    limit = target_max_rise_s * (1 + rel_tol)
    rng = np.random.default_rng(seed)
    nfev, best = 0, (math.inf, math.nan, math.nan)
    hit: tuple[int, float] | None = None
    wall = time.perf_counter()

    class _RaceOverError(Exception):
        pass

    def obj(v: np.ndarray) -> float:
        nonlocal nfev, best, hit
        nfev += 1
        kp, kd = math.exp(v[0]), math.exp(v[1])
        value, worst, viol = f(kp, kd)
        if viol == 0.0 and worst < best[0]:
            best = (worst, kp, kd)
        if viol == 0.0 and worst <= limit:
            hit = (nfev, time.perf_counter() - wall)
            raise _RaceOverError
        if nfev >= maxfev:
            raise _RaceOverError  # budget spent: stop this run and the race
        return value

    x = _log_start(options)
    runs = 0
    while runs < max_restarts:
        runs += 1
        try:
            out = minimize(
                obj,
                x,
                method="Nelder-Mead",
                options={"xatol": 1e-4, "fatol": 1e-7, "maxfev": maxfev},
            )
        except _RaceOverError:
            break
        x = out.x + rng.normal(0.0, kick, 2)
    return NelderMeadRace(
        target_max_rise_s=float(target_max_rise_s),
        rel_tol=rel_tol,
        reached=hit is not None,
        nfev_to_target=None if hit is None else hit[0],
        time_to_target_s=None if hit is None else hit[1],
        restarts=runs,
        nfev=nfev,
        wall_time_s=time.perf_counter() - wall,
        kp=best[1],
        kd=best[2],
        max_rise_s=best[0],
    )
