"""Reproduce the scenarios of the paper's Figs. 3-12 and check its claims on the exact model.

P-control (Kd = 0) and velocity feedback (PD) on a 1 rad step (Figs. 3-6),
the step decrease 0 -> -0.65 rad (Figs. 7-8), a sine (Figs. 9-10) and a ramp
(Figs. 11-12), each with its control signal. The paper gives no gains, so they
are chosen here by a stated computation (a grid, plus bisection for P); the
proper NLP tuning is ``studies/tune_pd.py``'s job. Every claim of the paper is
then checked with numbers from these runs, and the P loop is re-run with
Tc = 0 to show that Coulomb friction is what the paper's P result leaves out.

`run` returns the summary and figures; ``studies/reproduce_paper.py`` writes
them (``results/paper``) and the report built from the saved folder.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from ehopt.model import references
from ehopt.model.families.rotary_params import Params
from ehopt.model.presets import load_preset
from ehopt.sim.closed_loop import SimResult, simulate
from ehopt.sim.plots import new_figure, response_figure, styled
from ehopt.sim.rotary.paper_claims import (
    FASTER_FACTOR,
    LOWER_FACTOR,
    OVERSHOOT_TOL_PCT,
    PAPER_P_RISE_S,
    PAPER_PD_RISE_S,
    RAMP_SLOPE_RAD_S,
    RISE_REL_TOL,
    SINE_AMPLITUDE_RAD,
    SINE_FREQUENCY_HZ,
    STEADY_SPAN_PCT,
    STEADY_WINDOW,
    STEP_DOWN_RAD,
    STEP_UP_RAD,
    ZERO_ERROR_PCT,
    friction_section,
    judge_claims,
    stall_band_rad,
)

__all__ = ["STUDY", "Settings", "StudyOutput", "choose_p_gain", "choose_pd_gains", "run"]

STUDY = "reproduce_paper"


@dataclass(frozen=True)
class StudyOutput:
    """What `run` hands to `ehopt.io.write_results`: the summary and the figures."""

    summary: dict
    figures: dict


@dataclass(frozen=True)
class Settings:
    """Grid sizes and horizons of one run (full or ``--quick``)."""

    quick: bool
    p_grid: np.ndarray  # Kp candidates for P-control [1]
    p_bisections: int
    p_horizon_s: float
    pd_kp_grid: np.ndarray
    pd_kd_grid: np.ndarray
    pd_horizon_s: float
    track_horizon_s: float

    @classmethod
    def make(cls, quick: bool) -> Settings:
        if quick:
            return cls(True, np.geomspace(0.005, 1.0, 10), 6, 3.0, *_pd_grids(4), 1.0, 2.0)
        return cls(False, np.geomspace(0.005, 1.0, 25), 14, 6.0, *_pd_grids(9), 2.0, 4.0)


def _pd_grids(n: int) -> tuple[np.ndarray, np.ndarray]:
    return np.geomspace(0.5, 16.0, n), np.geomspace(0.5, 16.0, n)


# ----------------------------------------------------------------------------- gain selection


def _step(params: Params, kp: float, kd: float, t_final: float, amp: float = STEP_UP_RAD):
    return simulate(params, kp, kd, references.step(amp), t_final)


def _no_overshoot(res: SimResult) -> bool:
    return res.step_metrics().overshoot_pct <= OVERSHOOT_TOL_PCT


def _grid_row(res: SimResult) -> dict:
    m = res.step_metrics()
    return {
        "kp": res.kp,
        "kd": res.kd,
        "rise_time_s": m.rise_time_s,
        "overshoot_pct": m.overshoot_pct,
        "final_error_pct": m.final_error_pct,
        "rose": m.rose,
        # the final error is a steady-state error only if the response has stopped changing
        "steady_at_end": _steady_at_end(res),
    }


def _steady_at_end(res: SimResult) -> bool:
    """True if theta_load varies by at most STEADY_SPAN_PCT % of the step in the last window."""
    tail = res.position[res.t >= (1 - STEADY_WINDOW) * res.t[-1]]
    step = abs(res.reference.amplitude)
    return bool(np.ptp(tail) <= STEADY_SPAN_PCT / 100 * step)


def _bisect(ok: Callable[[float], bool], lo: float, hi: float, iterations: int) -> float:
    """Geometric bisection between ``ok(lo)`` True and ``ok(hi)`` False; returns the last ok."""
    for _ in range(iterations):
        mid = math.sqrt(lo * hi)
        if ok(mid):
            lo = mid
        else:
            hi = mid
    return lo


def choose_p_gain(params: Params, s: Settings) -> dict:
    """Largest Kp without overshoot on the 1 rad step: log grid, then bisection."""
    rows = [_grid_row(_step(params, kp, 0.0, s.p_horizon_s)) for kp in s.p_grid]
    first_bad = next(
        (i for i, r in enumerate(rows) if r["overshoot_pct"] > OVERSHOOT_TOL_PCT), None
    )
    if first_bad is None or first_bad == 0:
        raise RuntimeError(
            "P gain grid does not bracket the overshoot onset: "
            f"first overshooting index {first_bad} of {len(rows)}"
        )
    kp = _bisect(
        lambda k: _no_overshoot(_step(params, k, 0.0, s.p_horizon_s)),
        float(s.p_grid[first_bad - 1]),
        float(s.p_grid[first_bad]),
        s.p_bisections,
    )
    return {
        "rule": (
            f"largest Kp (Kd = 0) whose {STEP_UP_RAD:g} rad step response on the exact model "
            f"overshoots by at most {OVERSHOOT_TOL_PCT} %: log-spaced grid of {len(s.p_grid)} "
            f"values in [{s.p_grid[0]:g}, {s.p_grid[-1]:g}], then {s.p_bisections} geometric "
            "bisections between the last grid value without and the first with overshoot "
            f"(horizon {s.p_horizon_s:g} s)"
        ),
        "method": "grid + bisection",
        "kp": kp,
        "kd": 0.0,
        "bracket": [float(s.p_grid[first_bad - 1]), float(s.p_grid[first_bad])],
        "grid_horizon_s": s.p_horizon_s,
        "grid": rows,
    }


def choose_pd_gains(params: Params, s: Settings) -> dict:
    """(Kp, Kd) on a coarse grid with no overshoot and the fastest 10-90 % rise."""
    rows = [
        _grid_row(_step(params, kp, kd, s.pd_horizon_s))
        for kp in s.pd_kp_grid
        for kd in s.pd_kd_grid
    ]
    ok = [r for r in rows if r["rose"] and r["overshoot_pct"] <= OVERSHOOT_TOL_PCT]
    if not ok:
        raise RuntimeError("no (Kp, Kd) pair of the PD grid rises without overshoot")
    best = min(ok, key=lambda r: r["rise_time_s"])
    closest = min(ok, key=lambda r: abs(r["rise_time_s"] - PAPER_PD_RISE_S))
    edge = best["kp"] in (s.pd_kp_grid[0], s.pd_kp_grid[-1]) or best["kd"] in (
        s.pd_kd_grid[0],
        s.pd_kd_grid[-1],
    )
    return {
        "rule": (
            f"coarse grid (not an optimiser) of {len(s.pd_kp_grid)} x {len(s.pd_kd_grid)} "
            f"log-spaced (Kp, Kd) in [{s.pd_kp_grid[0]:g}, {s.pd_kp_grid[-1]:g}]^2: among pairs "
            f"that reach 90 % of the {STEP_UP_RAD:g} rad step with at most {OVERSHOOT_TOL_PCT} % "
            f"overshoot on the exact model (horizon {s.pd_horizon_s:g} s), the one with the "
            "smallest 10-90 % rise time"
        ),
        "method": "grid",
        "kp": best["kp"],
        "kd": best["kd"],
        "on_grid_edge": bool(edge),
        "closest_to_paper_rise": closest,
        "grid": rows,
    }


def kp_for_rise_time(params: Params, target_s: float, lo: float, hi: float, s: Settings) -> float:
    """Kp (Kd = 0) whose 10-90 % rise time is ``target_s``, by bisection (rise falls with Kp)."""
    horizon = max(s.p_horizon_s, 4.0 * target_s)

    def slower(kp: float) -> bool:
        m = _step(params, kp, 0.0, horizon).step_metrics()
        return not m.rose or m.rise_time_s > target_s

    if not slower(lo) or slower(hi):
        raise RuntimeError(f"Kp bracket [{lo:g}, {hi:g}] does not contain rise time {target_s} s")
    return _bisect(lambda k: slower(k), lo, hi, s.p_bisections)


# ----------------------------------------------------------------------------- scenarios


def _record(res: SimResult, figure: str, plant: str) -> dict:
    ref = res.reference
    kind = "step" if ref.kind == "step" else "tracking"
    rec = {
        "figure": f"{figure}.png",
        "controller": "P" if res.kd == 0 else "PD (velocity feedback)",
        "kp": res.kp,
        "kd": res.kd,
        "plant": plant,
        "reference": ref.describe(),
        "t_final_s": float(res.t[-1]),
        "metrics_kind": kind,
        "metrics": (res.step_metrics() if kind == "step" else res.tracking_metrics()).to_dict(),
        "tracking": res.tracking_metrics().to_dict(),
        "max_abs_u_V": float(np.max(np.abs(res.u))),
        "saturated_fraction": float(np.mean(np.abs(res.u) >= res.params.u_max * (1 - 1e-9))),
        "friction_events": len(res.events),
        "success": res.success,
        "stats": res.stats,
    }
    return rec


def _label(kp: float, kd: float, plant: str) -> str:
    ctrl = f"P, Kp = {kp:.3g}" if kd == 0 else f"PD, Kp = {kp:.3g}, Kd = {kd:.3g}"
    return f"{ctrl} ({plant})"


def run(quick: bool = False) -> StudyOutput:
    """Run the whole study: the summary and the figures (nothing is written here)."""
    s = Settings.make(quick)
    p = load_preset("paper")
    p0 = p.with_(Tc=0.0)
    table1, no_fric = "Table 1 friction", "Tc = 0"

    p_sel = choose_p_gain(p, s)
    p0_sel = choose_p_gain(p0, s)
    pd_sel = choose_pd_gains(p, s)
    kp_p, kp_p0 = p_sel["kp"], p0_sel["kp"]
    kp_pd, kd_pd = pd_sel["kp"], pd_sel["kd"]
    kp_slow = kp_for_rise_time(p0, PAPER_P_RISE_S, float(s.p_grid[0]), kp_p0, s)

    T, Tpd, Ttr = s.p_horizon_s, s.pd_horizon_s, s.track_horizon_s
    sims: dict[str, SimResult] = {
        "p_step": _step(p, kp_p, 0.0, T),
        "p_step_tc0": _step(p0, kp_p, 0.0, T),
        "p_step_faster": _step(p, FASTER_FACTOR * kp_p, 0.0, T),
        "p_step_lower": _step(p, LOWER_FACTOR * kp_p, 0.0, T),
        "p0_step_tc0": _step(p0, kp_p0, 0.0, T),
        "p0_step": _step(p, kp_p0, 0.0, T),
        "p0_step_faster_tc0": _step(p0, FASTER_FACTOR * kp_p0, 0.0, T),
        "p_slow_tc0": _step(p0, kp_slow, 0.0, max(T, 4 * PAPER_P_RISE_S)),
        "p_slow": _step(p, kp_slow, 0.0, max(T, 4 * PAPER_P_RISE_S)),
        "pd_step": _step(p, kp_pd, kd_pd, Tpd),
        "pd_step_tc0": _step(p0, kp_pd, kd_pd, Tpd),
        "p_step_down": _step(p, kp_p, 0.0, T, STEP_DOWN_RAD),
        "pd_step_down": _step(p, kp_pd, kd_pd, Tpd, STEP_DOWN_RAD),
    }
    sine = references.sine(SINE_AMPLITUDE_RAD, SINE_FREQUENCY_HZ)
    ramp = references.ramp(RAMP_SLOPE_RAD_S)
    for name, ref in (("sine", sine), ("ramp", ramp)):
        sims[f"p_{name}"] = simulate(p, kp_p, 0.0, ref, Ttr)
        sims[f"pd_{name}"] = simulate(p, kp_pd, kd_pd, ref, Ttr)

    figures = _figures(sims, kp_p, kp_p0, kp_slow, kp_pd, kd_pd, table1, no_fric)
    figures["p_final_error_vs_kp"] = _final_error_figure(p, p_sel, p0_sel)
    scenarios = {}
    for name, (fig_name, plant) in _SCENARIOS.items():
        scenarios[name] = _record(sims[name], fig_name, {"t1": table1, "t0": no_fric}[plant])
    friction = friction_section(p, sims, kp_p, kp_p0, kp_slow)
    claims = judge_claims(p, sims, pd_sel, kp_p, kp_slow, friction)

    summary = {
        "study": STUDY,
        "description": (
            "Scenarios of Figs. 3-12 of the seed paper on the exact model (event-driven stick/slip "
            "Coulomb friction, hard saturation, deadband), gains chosen by the stated rules, and "
            "each claim of the paper checked with numbers from these runs."
        ),
        "quick": quick,
        "params": p.to_dict(),
        "param_units": {n: Params.unit(n) for n in Params.names()},
        "param_sources": {n: p.provenance[n].kind for n in Params.names()},
        "assumptions": {
            **{
                n: {"value": getattr(p, n), "unit": Params.unit(n), "note": p.provenance[n].note}
                for n in Params.names()
                if p.provenance[n].kind == "assumption"
            },
            "sine_reference": (
                f"{SINE_AMPLITUDE_RAD:g} rad at {SINE_FREQUENCY_HZ:g} Hz (the paper gives neither)"
            ),
            "ramp_reference": f"{RAMP_SLOPE_RAD_S:g} rad/s from t = 0 (the paper gives no slope)",
        },
        "breakaway_voltage_V": p.breakaway_voltage,
        "thresholds": {
            "no_overshoot_pct": OVERSHOOT_TOL_PCT,
            "zero_error_pct": ZERO_ERROR_PCT,
            "rise_time_relative_tolerance": RISE_REL_TOL,
            "faster_gain_factor": FASTER_FACTOR,
        },
        "gain_selection": {
            "p_control": p_sel,
            "p_control_tc0": {**p0_sel, "note": "same rule on the plant with Tc = 0"},
            "p_control_paper_rise_tc0": {
                "rule": (
                    f"Kp giving the paper's {PAPER_P_RISE_S} s rise time on the plant with "
                    f"Tc = 0, by {s.p_bisections} geometric bisections in "
                    f"[{s.p_grid[0]:g}, {kp_p0:.4g}]"
                ),
                "kp": kp_slow,
            },
            "pd_control": pd_sel,
        },
        "friction": friction,
        "scenarios": scenarios,
        "claims": claims,
        "figures": sorted(f"{k}.png" for k in figures),
    }
    return StudyOutput(summary, figures)


# scenario name -> (figure stem, plant)
_SCENARIOS = {
    "p_step": ("fig03_04_p_step", "t1"),
    "p_step_faster": ("fig03_04_p_step", "t1"),
    "p_step_lower": ("fig03_04_p_step", "t1"),
    "p_step_tc0": ("p_step_friction", "t0"),
    "p0_step_tc0": ("p_step_friction", "t0"),
    "p0_step": ("p_step_friction", "t1"),
    "p0_step_faster_tc0": ("p_step_friction", "t0"),
    "p_slow_tc0": ("p_step_paper_rise", "t0"),
    "p_slow": ("p_step_paper_rise", "t1"),
    "pd_step": ("fig05_06_pd_step", "t1"),
    "pd_step_tc0": ("fig05_06_pd_step", "t0"),
    "p_step_down": ("fig07_p_step_down", "t1"),
    "pd_step_down": ("fig08_pd_step_down", "t1"),
    "p_sine": ("fig09_p_sine", "t1"),
    "pd_sine": ("fig10_pd_sine", "t1"),
    "p_ramp": ("fig11_p_ramp", "t1"),
    "pd_ramp": ("fig12_pd_ramp", "t1"),
}


def _figures(sims, kp_p, kp_p0, kp_slow, kp_pd, kd_pd, t1, t0):
    L = _label
    F = FASTER_FACTOR
    figs = {
        "fig03_04_p_step": response_figure(
            [sims["p_step"], sims["p_step_faster"], sims["p_step_lower"]],
            [
                L(kp_p, 0, t1),
                L(F * kp_p, 0, t1) + f": {F:g} x Kp",
                L(LOWER_FACTOR * kp_p, 0, t1) + f": {LOWER_FACTOR:g} x Kp",
            ],
            title=f"Figs. 3-4: P-control, {STEP_UP_RAD:g} rad step, and its control signal",
        ),
        "p_step_friction": response_figure(
            [sims["p0_step_tc0"], sims["p0_step"], sims["p0_step_faster_tc0"]],
            [L(kp_p0, 0, t0), L(kp_p0, 0, t1), L(F * kp_p0, 0, t0) + f": {F:g} x Kp"],
            title="P-control: the no-overshoot gain of the Tc = 0 plant, with and without friction",
        ),
        "p_step_paper_rise": response_figure(
            [sims["p_slow_tc0"], sims["p_slow"]],
            [L(kp_slow, 0, t0), L(kp_slow, 0, t1)],
            title=(
                f"P-control with the paper's {PAPER_P_RISE_S} s rise time "
                "(Kp found on the Tc = 0 plant)"
            ),
        ),
        "fig05_06_pd_step": response_figure(
            [sims["pd_step"], sims["pd_step_tc0"]],
            [L(kp_pd, kd_pd, t1), L(kp_pd, kd_pd, t0)],
            title=f"Figs. 5-6: velocity feedback (PD), {STEP_UP_RAD:g} rad step, control signal",
        ),
        "fig07_p_step_down": response_figure(
            [sims["p_step_down"]],
            [L(kp_p, 0, t1)],
            title=f"Fig. 7: P-control, step decrease 0 -> {STEP_DOWN_RAD:g} rad",
        ),
        "fig08_pd_step_down": response_figure(
            [sims["pd_step_down"]],
            [L(kp_pd, kd_pd, t1)],
            title=f"Fig. 8: velocity feedback (PD), step decrease 0 -> {STEP_DOWN_RAD:g} rad",
        ),
        "fig09_p_sine": response_figure(
            [sims["p_sine"]],
            [L(kp_p, 0, t1)],
            title=f"Fig. 9: P-control, sine {SINE_AMPLITUDE_RAD:g} rad at {SINE_FREQUENCY_HZ:g} Hz",
        ),
        "fig10_pd_sine": response_figure(
            [sims["pd_sine"]],
            [L(kp_pd, kd_pd, t1)],
            title=(
                f"Fig. 10: velocity feedback (PD), sine {SINE_AMPLITUDE_RAD:g} rad at "
                f"{SINE_FREQUENCY_HZ:g} Hz"
            ),
        ),
        "fig11_p_ramp": response_figure(
            [sims["p_ramp"]],
            [L(kp_p, 0, t1)],
            title=f"Fig. 11: P-control, ramp {RAMP_SLOPE_RAD_S:g} rad/s",
        ),
        "fig12_pd_ramp": response_figure(
            [sims["pd_ramp"]],
            [L(kp_pd, kd_pd, t1)],
            title=f"Fig. 12: velocity feedback (PD), ramp {RAMP_SLOPE_RAD_S:g} rad/s",
        ),
    }
    return figs


def _final_error_figure(p: Params, p_sel: dict, p0_sel: dict):
    """Final error of the P loop on the Kp grid, Table 1 vs Tc = 0, with the stall band."""
    fig, axes = new_figure(1, 1, size=(7.0, 4.2))
    ax = axes[0, 0]
    with styled():
        kp = np.array([r["kp"] for r in p_sel["grid"]])
        band = 100 * np.minimum(stall_band_rad(p, 1.0) / kp / abs(STEP_UP_RAD), 1.0)
        ax.fill_between(kp, -band, band, color="grey", alpha=0.2, label="stall band (±)")
        for sel, label, marker in ((p_sel, "Table 1 friction", "o"), (p0_sel, "Tc = 0", "s")):
            fe = np.array([r["final_error_pct"] for r in sel["grid"]])
            over = np.array([r["overshoot_pct"] > OVERSHOOT_TOL_PCT for r in sel["grid"]])
            (line,) = ax.plot(kp, fe, marker=marker, markersize=4, label=label)
            ax.plot(kp[over], fe[over], marker, color=line.get_color(), mfc="none", ms=9)
            ax.axvline(sel["kp"], color=line.get_color(), linestyle=":", linewidth=1.2)
            moving = np.array([not r["steady_at_end"] for r in sel["grid"]])
            ax.plot(kp[moving], fe[moving], "x", color="black", ms=8)
        ax.plot([], [], "o", color="black", mfc="none", ms=9, label="overshoot > 0.1 %")
        ax.plot([], [], "x", color="black", ms=8, label="not steady at the horizon")
        ax.set_xscale("log")
        ax.set_xlabel("position gain Kp [1] (Kd = 0)")
        horizon = p_sel["grid_horizon_s"]
        ax.set_ylabel(f"error at t = {horizon:g} s [% of the {STEP_UP_RAD:g} rad step]")
        ax.set_title("P-control: final error vs Kp; dotted: chosen no-overshoot gains")
        ax.legend(loc="upper right")
    return fig
