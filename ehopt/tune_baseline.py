"""Derivative-free baseline for the PD tuning NLP: Nelder-Mead over simulations.

Same problem as `ehopt.tune.solve_gains` (same scenarios, same smooth model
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

from ehopt.linearize import loop_margins
from ehopt.model import Smoothing
from ehopt.shooting import SCALE, shooter, widths_vector
from ehopt.tune import Scenario, TuneOptions, kp_lower_bound

__all__ = ["NelderMeadResult", "PENALTY", "nelder_mead_gains", "penalised_objective"]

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
    sh = shooter(options.scheme, options.jit)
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
            z = np.asarray(traj(np.zeros(4), hs, sc.amplitude, kp, kd, sc.params.to_vector(), w))
            y = z[0] * SCALE[0] / (sc.params.n * sc.amplitude)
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
            pm = min(loop_margins(q, kp, kd).phase_margin_deg for q in _param_sets(scenarios))
            pm = pm if math.isfinite(pm) else 180.0
            viol += max(0.0, options.phase_margin_deg - pm) / options.phase_margin_deg
        return worst + PENALTY * viol, worst, viol

    return f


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
    scenarios, options : as for `ehopt.tune.solve_gains`
    smoothing : model widths (default: the NLP's last continuation stage)
    h : grid step [s]; xatol : tolerance on log gains; fatol : on the objective [s]
    maxfev : evaluation budget
    """
    options = options or TuneOptions()
    smoothing = smoothing or Smoothing().scaled(options.width_factors[-1])
    f = penalised_objective(tuple(scenarios), options, smoothing, h)
    wall = time.perf_counter()
    kd0 = max(options.kd_initial, 1e-3)

    def obj(v: np.ndarray) -> float:
        return f(math.exp(v[0]), math.exp(v[1]))[0]

    res = minimize(
        obj,
        np.log([options.kp_initial, kd0]),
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
