"""Robust PD gains by worst-case grid search over parameter scenarios (derivative-free).

The worst case over scenarios is a non-smooth function of the gains (the
active scenario switches), so `robust_gains` searches a log-spaced grid and
refines it around the best point; every grid point is a batch of closed-loop
simulations of the exact model (`ehopt.sim.sweep.run_sweep`).
`robust_gains_scenario_loop` grows the scenario set from a larger pool's
violators and tunes again. The NLP counterpart is the min-max tuning of
`ehopt.tuning.gains`.
"""

from __future__ import annotations

import concurrent.futures as cf
import math
from dataclasses import dataclass, field

import numpy as np

from ehopt.sim.sweep import OVERSHOOT_THRESHOLD_PCT, SweepSpec, run_sweep

__all__ = ["RobustGains", "robust_gains", "robust_gains_scenario_loop"]


@dataclass(frozen=True)
class RobustGains:
    """Result of `robust_gains`: the worst-case-optimal gain pair over a scenario set.

    Attributes
    ----------
    kp, kd : the robust gains
    worst_rise_time_s : largest rise time over the scenarios at these gains [s]
    worst_overshoot_pct, worst_abs_final_error_pct : largest over the scenarios [% of step]
    feasible : some grid point met every constraint in every scenario
    grid : every evaluated point: kp, kd, worst rise, worst overshoot, worst |final error|
    scenarios : number of parameter scenarios
    stats : simulations, wall time
    """

    kp: float
    kd: float
    worst_rise_time_s: float
    worst_overshoot_pct: float
    worst_abs_final_error_pct: float
    feasible: bool
    grid: dict[str, np.ndarray]
    scenarios: int
    stats: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        return {
            "kp": self.kp,
            "kd": self.kd,
            "worst_rise_time_s": self.worst_rise_time_s,
            "worst_overshoot_pct": self.worst_overshoot_pct,
            "worst_abs_final_error_pct": self.worst_abs_final_error_pct,
            "feasible": self.feasible,
            "scenarios": self.scenarios,
            "grid_points": int(len(self.grid["kp"])),
            "stats": self.stats,
        }


def _worst_over_scenarios(spec, values, gains, executor, chunk_size):
    """Worst rise time, overshoot and |final error| of each gain pair over all scenarios."""
    n_s = values.shape[0]
    V = np.tile(values, (len(gains), 1))
    kp = np.repeat([g[0] for g in gains], n_s)
    kd = np.repeat([g[1] for g in gains], n_s)
    out = run_sweep(spec, V, kp, kd, executor=executor, chunk_size=chunk_size)
    rise = np.where(out["rose"], out["rise_time_s"], np.inf).reshape(len(gains), n_s)
    over = np.nan_to_num(out["overshoot_pct"], nan=np.inf).reshape(len(gains), n_s)
    fin = np.nan_to_num(np.abs(out["final_error_pct"]), nan=np.inf).reshape(len(gains), n_s)
    return rise.max(1), over.max(1), fin.max(1), out["wall_time_s"], len(V)


def robust_gains(
    scenarios: np.ndarray,
    spec: SweepSpec,
    *,
    kp_range: tuple[float, float] = (0.5, 12.0),
    kd_range: tuple[float, float] = (0.2, 12.0),
    n_grid: int = 10,
    refine: int = 2,
    overshoot_limit_pct: float = OVERSHOOT_THRESHOLD_PCT,
    final_error_limit_pct: float = 5.0,
    admissible=None,
    executor: cf.Executor | None = None,
    chunk_size: int = 64,
) -> RobustGains:
    """Gains minimising the worst-case rise time over parameter scenarios.

    min over (kp, kd) of max over scenarios of the 10-90 % rise time, subject
    to: in EVERY scenario the overshoot stays below ``overshoot_limit_pct`` and
    the final error below ``final_error_limit_pct`` (% of the step). The
    worst case over scenarios is a non-smooth function of the gains (the
    active scenario switches), so it is searched on a log-spaced grid, then
    refined ``refine`` times on a 5 x 5 grid of half the spacing around the
    best point; every point is a batch of closed-loop simulations of the
    exact model (`run_sweep`).

    Parameters
    ----------
    scenarios : (n, 16) parameter sets [SI] (e.g. `Samples.values`, or the
        corners of an identified confidence region)
    spec : reference (a step) and simulation settings
    kp_range, kd_range : search box of the gains (log-spaced grid)
    n_grid : points per gain axis in the coarse grid
    refine : number of local refinements
    overshoot_limit_pct, final_error_limit_pct : constraints on the worst case
    admissible : optional ``f(kp, kd) -> bool``, a further constraint on the
        gains alone (e.g. a phase margin), checked before any simulation
    executor, chunk_size : where and how the batches run (see `run_sweep`)
    """
    scenarios = np.atleast_2d(np.asarray(scenarios, dtype=float))
    if spec.reference.kind != "step":
        raise ValueError("robust_gains needs a step reference")
    if n_grid < 2 or refine < 0:
        raise ValueError(f"n_grid = {n_grid} must be >= 2 and refine = {refine} >= 0")
    for name, (lo, hi) in (("kp_range", kp_range), ("kd_range", kd_range)):
        if not (0 < lo < hi and math.isfinite(hi)):
            raise ValueError(f"{name} = {(lo, hi)} must satisfy 0 < low < high")
    log_kp = np.linspace(math.log(kp_range[0]), math.log(kp_range[1]), n_grid)
    log_kd = np.linspace(math.log(kd_range[0]), math.log(kd_range[1]), n_grid)
    step_kp, step_kd = log_kp[1] - log_kp[0], log_kd[1] - log_kd[0]
    points = [(a, b) for a in log_kp for b in log_kd]
    rows: list[tuple] = []
    wall, sims = 0.0, 0
    best = None
    for level in range(refine + 1):
        gains = [(math.exp(a), math.exp(b)) for a, b in points]
        allowed = [admissible is None or bool(admissible(*g)) for g in gains]
        rise, over, fin, w, n = _worst_over_scenarios(spec, scenarios, gains, executor, chunk_size)
        wall, sims = wall + w, sims + n
        rows += [
            (g[0], g[1], r, o, f, a)
            for g, r, o, f, a in zip(gains, rise, over, fin, allowed, strict=True)
        ]
        ok = [
            r
            for r in rows
            if r[5] and r[3] <= overshoot_limit_pct and r[4] <= final_error_limit_pct
        ]
        # infeasible everywhere: fall back to the least overshoot, then rise time
        best = (
            min(ok, key=lambda r: r[2]) if ok else min(rows, key=lambda r: (not r[5], r[3], r[2]))
        )
        if level == refine:
            break
        step_kp, step_kd = step_kp / 2, step_kd / 2
        c_kp, c_kd = math.log(best[0]), math.log(best[1])
        points = [
            (c_kp + i * step_kp, c_kd + j * step_kd)
            for i in (-2, -1, 0, 1, 2)
            for j in (-2, -1, 0, 1, 2)
            if (i, j) != (0, 0)
        ]
    grid = {
        key: np.array([r[i] for r in rows])
        for i, key in enumerate(
            (
                "kp",
                "kd",
                "worst_rise_time_s",
                "worst_overshoot_pct",
                "worst_abs_final_error_pct",
                "admissible",
            )
        )
    }
    feasible = bool(best[5] and best[3] <= overshoot_limit_pct and best[4] <= final_error_limit_pct)
    return RobustGains(
        kp=float(best[0]),
        kd=float(best[1]),
        worst_rise_time_s=float(best[2]),
        worst_overshoot_pct=float(best[3]),
        worst_abs_final_error_pct=float(best[4]),
        feasible=feasible,
        grid=grid,
        scenarios=int(scenarios.shape[0]),
        stats={
            "simulations": sims,
            "sweep_wall_time_s": wall,
            "overshoot_limit_pct": overshoot_limit_pct,
            "final_error_limit_pct": final_error_limit_pct,
            "refinements": refine,
        },
    )


def robust_gains_scenario_loop(
    scenarios: np.ndarray,
    pool: np.ndarray,
    spec: SweepSpec,
    *,
    rounds: int = 3,
    add: int = 16,
    executor: cf.Executor | None = None,
    chunk_size: int = 64,
    **kwargs,
) -> tuple[RobustGains, list[dict]]:
    """`robust_gains` with scenario generation: add the pool's violators and re-tune.

    A finite scenario set under-represents the tails of the distribution. After
    each tuning, the gains are checked on a larger ``pool`` of parameter sets;
    up to ``add`` of the worst violators (largest overshoot, then slowest
    rise) join the scenarios and the gains are tuned again, for at most
    ``rounds`` rounds or until no pool member violates the constraints.

    Returns the final `RobustGains` and one record per round (scenario count,
    gains, violations in the pool).
    """
    limit = kwargs.get("overshoot_limit_pct", OVERSHOOT_THRESHOLD_PCT)
    fin_limit = kwargs.get("final_error_limit_pct", 5.0)
    scen = np.atleast_2d(np.asarray(scenarios, dtype=float))
    pool = np.atleast_2d(np.asarray(pool, dtype=float))
    history: list[dict] = []
    rg = None
    for r in range(max(rounds, 1)):
        rg = robust_gains(scen, spec, executor=executor, chunk_size=chunk_size, **kwargs)
        out = run_sweep(spec, pool, rg.kp, rg.kd, executor=executor, chunk_size=chunk_size)
        over = np.nan_to_num(out["overshoot_pct"], nan=np.inf)
        fin = np.nan_to_num(np.abs(out["final_error_pct"]), nan=np.inf)
        bad = np.flatnonzero((over > limit) | (fin > fin_limit))
        history.append(
            {
                "round": r,
                "scenarios": int(scen.shape[0]),
                "kp": rg.kp,
                "kd": rg.kd,
                "worst_rise_time_s": rg.worst_rise_time_s,
                "pool": int(pool.shape[0]),
                "pool_violations": int(bad.size),
                "pool_max_overshoot_pct": float(over.max()),
            }
        )
        if bad.size == 0 or r == rounds - 1:
            break
        worst = bad[np.argsort(-over[bad])][:add]
        scen = np.vstack([scen, pool[worst]])
    return rg, history
