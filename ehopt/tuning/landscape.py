"""The exact (Kp, Kd) landscape of a tuning study and its P-only line.

Worst-case rise time, overshoot and final error over a log grid of the gains on the
batched exact-friction plant (`ehopt.sim.sweep`), the delayed phase margins of the loop
at rest (`ehopt.linear.loop`), the fastest grid point that is feasible on the
event-driven exact model, and the P-only scan along Kp; used by `ehopt.tuning.study`.
"""

from __future__ import annotations

import math
import time

import numpy as np

from ehopt.linear.loop import rest_delayed_phase_margins
from ehopt.model.references import step
from ehopt.progress import Progress
from ehopt.sim.closed_loop import simulate
from ehopt.sim.sweep import SweepSpec, family_spec, run_sweep
from ehopt.tuning.study_file import Study

__all__ = ["LANDSCAPE_CHECKS", "LANDSCAPE_KD", "LANDSCAPE_KP", "LANDSCAPE_N", "landscape"]

LANDSCAPE_N = {False: 15, True: 4}
LANDSCAPE_CHECKS = 10  # batch-feasible grid points checked on the exact model, fastest first
LANDSCAPE_KP = (1.0, 100.0)  # per 100 of kp_max (the grid's ends over the bound)
LANDSCAPE_KD = (0.5, 100.0)  # per 100 of kd_max


def landscape(study: Study, quick: bool, opts, progress: Progress | None = None) -> dict:
    """Worst-case rise time, overshoot and final error over a log grid of (Kp, Kd).

    The grid runs on the batched exact-friction plant (`ehopt.sim.sweep`: fixed step,
    every grid point of a scenario in one sweep; it reads overshoot a few hundredths of
    a percent low); the fastest points it finds feasible are then simulated on the
    event-driven exact model, and the best grid point reported is the fastest that
    is feasible there (`_best_grid_point`).
    """
    progress = progress or Progress.off()
    n = LANDSCAPE_N[quick]
    # the grid spans the study's gain bounds (the rotary servo's 1-100 and 0.5-100)
    kp = np.geomspace(LANDSCAPE_KP[0] * opts.kp_max / 100, opts.kp_max, n)
    kd = np.geomspace(LANDSCAPE_KD[0] * opts.kd_max / 100, opts.kd_max, n)
    KP, KD = np.meshgrid(kp, kd)  # rows Kd, columns Kp
    wall = time.perf_counter()
    rise, over, fe, _ = (a.reshape(n, n) for a in _batch_worst(study, KP.ravel(), KD.ravel()))
    rise[~np.isfinite(rise)] = np.nan
    # with a modulus margin the resonance's crossings are its to bound: the phase margin
    # at the lowest crossover, as the NLP's rows (the rotary servo: every crossing)
    first = opts.modulus_margin is not None
    pm = rest_delayed_phase_margins(study.base, KP.ravel(), KD.ravel(), first_only=first)
    pm = pm.reshape(n, n)
    land = {
        "p_line": _p_line(study, quick),
        "kp": kp,
        "kd": kd,
        "rise_s": rise,
        "overshoot_pct": over,
        "final_error_pct": fe,
        "phase_margin_deg": pm,
        "overshoot_tol_pct": opts.certify_overshoot_pct,
        "note": "batched exact-friction plant (fixed step 0.1 ms), worst case over the "
        "scenarios; rows Kd, columns Kp",
    }
    land["best_feasible_grid_point"] = _best_grid_point(land, opts, study)
    land["wall_time_s"] = time.perf_counter() - wall
    progress.say(f"landscape ({n} x {n} gains, batched exact plant): {land['wall_time_s']:.1f} s")
    return land


def _worst_exact(study: Study, kp: float, kd: float) -> tuple[float, float, float, bool]:
    """Worst rise [s], overshoot [%] and |final error| [%] over the scenarios, exact model."""
    worst_r, worst_o, worst_e, rose = 0.0, 0.0, 0.0, True
    for sc in study.scenarios:
        m = simulate(sc.params, kp, kd, step(sc.amplitude), sc.t_final).step_metrics()
        worst_r = max(worst_r, m.rise_time_s if m.rose else math.inf)
        worst_o = max(worst_o, m.overshoot_pct)
        worst_e = max(worst_e, abs(m.final_error_pct))
        rose = rose and m.rose
    return worst_r, worst_o, worst_e, rose


def _batch_worst(study: Study, kp: np.ndarray, kd: np.ndarray) -> tuple[np.ndarray, ...]:
    """Worst rise [s], overshoot [%], |final error| [%] and "rose on all" per gain pair,
    on the batched exact-friction plant (NaN where a run failed)."""
    n = len(kp)
    rise, over, fe = np.zeros(n), np.zeros(n), np.zeros(n)
    ok, rose = np.ones(n, dtype=bool), np.ones(n, dtype=bool)
    for sc in study.scenarios:
        values = np.tile(sc.params.to_vector(), (n, 1))
        out = run_sweep(
            family_spec(SweepSpec(step(sc.amplitude), sc.t_final), sc.params), values, kp, kd
        )
        ok &= out["success"]
        rose &= out["rose"]
        rise = np.maximum(rise, np.where(out["rose"], out["rise_time_s"], np.inf))
        over = np.maximum(over, out["overshoot_pct"])
        fe = np.maximum(fe, np.abs(out["final_error_pct"]))
    rise, over, fe = (np.where(ok, a, np.nan) for a in (rise, over, fe))
    return rise, over, fe, rose


def _p_line(study: Study, quick: bool) -> dict:
    """P-only (Kd = 0) scan along Kp: worst overshoot, final error and rise.

    The scan runs on the batched exact-friction plant; the largest Kp without
    overshoot is confirmed on the event-driven exact model (the next smaller one is
    tried while it overshoots there), and its final error is the exact one.
    """
    kp = np.geomspace(0.02, 30.0, 6 if quick else 24)
    _, over, fe, rose = _batch_worst(study, kp, np.zeros_like(kp))
    tol = study.options.certify_overshoot_pct
    best = best_fe = best_rose = None
    for i in np.flatnonzero(over <= tol)[::-1][:LANDSCAPE_CHECKS]:
        _, o, e, r = _worst_exact(study, float(kp[i]), 0.0)
        if o <= tol:
            best, best_fe, best_rose = float(kp[i]), e, r
            break
    return {
        "kp": kp,
        "overshoot_pct": over,
        "final_error_pct": fe,
        "rose": [bool(r) for r in rose],
        "largest_kp_without_overshoot": best,
        "its_final_error_pct": best_fe,
        "it_rises_on_all_scenarios": best_rose,
        "note": "batched exact-friction plant; the largest Kp without overshoot and its "
        "final error checked on the event-driven exact model",
    }


def _best_grid_point(land: dict, opts, study: Study) -> dict | None:
    """Fastest grid point feasible on the exact plant (no overshoot, final error, PM).

    Candidates in the order of the batch's worst rise, the batch-feasible ones first
    (at most `LANDSCAPE_CHECKS`), each simulated on the event-driven exact model.
    """
    ok = (land["overshoot_pct"] <= opts.certify_overshoot_pct) & (
        land["final_error_pct"] <= opts.final_error_pct
    )
    if opts.phase_margin_deg is not None:
        ok &= land["phase_margin_deg"] >= opts.phase_margin_deg
    rise = np.where(ok, land["rise_s"], np.nan)
    order = [i for i in np.argsort(np.where(np.isfinite(rise), rise, np.inf), axis=None)]
    for flat in order[:LANDSCAPE_CHECKS]:
        i, j = np.unravel_index(flat, rise.shape)
        if not np.isfinite(rise[i, j]):
            break
        kp, kd = float(land["kp"][j]), float(land["kd"][i])
        worst_r, worst_o, worst_e, _ = _worst_exact(study, kp, kd)
        if worst_o <= opts.certify_overshoot_pct and worst_e <= opts.final_error_pct:
            return {"kp": kp, "kd": kd, "rise_s": worst_r, "exact_overshoot_pct": worst_o}
    return None
