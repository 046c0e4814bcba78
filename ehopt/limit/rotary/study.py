"""The physical limit: minimum rise time and minimum arrival time of any drive signal.

For the paper's two steps (up 1 rad, down 0.65 rad) the study solves the
time-optimal control problems of `ehopt.limit.time_optimal` (valve drive free within
+/-u_max, no overshoot, start and end at rest): minimum 10-90 % rise time and
minimum time to arrive at rest at the reference. It replays each optimal
drive open loop on the exact plant, compares with the PD design Kp = Kd = 3
simulated on the exact plant, checks the no-reversal assumption
(``monotone=False``), and sweeps the step size against the two flow bounds
(the largest no-load flow and the steady full-drive speed).

`run` returns the summary and the figures (``trajectories``,
``amplitude_sweep``); ``studies/time_optimal.py`` writes them and the report.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from ehopt.limit.time_optimal import (
    REG_END_TIME,
    REG_GRID,
    full_drive_speed,
    time_optimal_step,
)
from ehopt.model.presets import load_preset
from ehopt.model.references import step
from ehopt.sim.closed_loop import simulate
from ehopt.sim.plots import new_figure, styled

__all__ = ["STUDY", "StudyOutput", "run"]

STUDY = "time_optimal"


@dataclass(frozen=True)
class StudyOutput:
    """What `run` hands to `ehopt.io.write_results`: the summary and the figures."""

    summary: dict
    figures: dict


SCENARIOS = (("step up 1 rad", 1.0), ("step down 0.65 rad", -0.65))
PD_KP, PD_KD = 3.0, 3.0  # a good no-overshoot PD design (paper Section III structure)
SWEEP = {False: (0.1, 0.3, 1.0, 3.0, 10.0, 30.0), True: (0.3, 3.0, 30.0)}


def _solve(params, amplitude, objective, quick, **kw):
    return time_optimal_step(params, amplitude, objective=objective, quick=quick, **kw)


def _scenario(params, name, amplitude, quick):
    rise = _solve(params, amplitude, "rise", quick)
    arrival = _solve(params, amplitude, "arrival", quick)
    free = _solve(params, amplitude, "rise", quick, monotone=False, raise_on_failure=False)
    pd = simulate(params, PD_KP, PD_KD, step(amplitude), 2.0)
    m = pd.step_metrics()
    summary = {
        "name": name,
        "amplitude": amplitude,
        "rise": rise.to_dict(arrays=True),
        "arrival": arrival.to_dict(arrays=True),
        "rise_non_monotone": free.to_dict(),
        "pd": {
            "kp": PD_KP,
            "kd": PD_KD,
            "exact_metrics": m.to_dict(),
            "rise_time_ratio_to_limit": m.rise_time_s / rise.rise_time_s,
            "t90_ratio_to_arrival_limit": m.t90_s / arrival.arrival_time_s,
        },
    }
    return summary, (rise, arrival, pd)


def _trajectory_figure(runs, params):
    fig, axes = new_figure(3, len(runs), size=(11.0, 8.0))
    with styled():
        for j, (name, (rise, arrival, pd)) in enumerate(runs):
            A = rise.amplitude
            t_max = 1.6 * max(arrival.arrival_time_s, rise.arrival_time_s)
            keep = pd.t <= t_max
            ax = axes[0, j]
            ax.plot(rise.t, rise.position, "-", label=f"min rise (OCP): {rise.rise_time_s:.4f} s")
            ax.plot(
                arrival.t,
                arrival.position,
                "-",
                label=f"min arrival (OCP): at rest {arrival.arrival_time_s:.4f} s",
            )
            e = rise.exact
            ax.plot(e.t, e.position, ":", color="k", label="min rise, exact open-loop replay")
            ax.plot(
                pd.t[keep],
                pd.position[keep],
                "--",
                label=f"PD {PD_KP:g}/{PD_KD:g} (exact): {pd.step_metrics().rise_time_s:.4f} s",
            )
            for level in (0.1, 0.9, 1.0):
                ax.axhline(level * A, color="0.6", lw=0.8)
            ax.plot([rise.t10_s, rise.t90_s], [0.1 * A, 0.9 * A], "o", color="C0", ms=4)
            ax.set_title(name)
            ax.set_ylabel("theta_load [rad]")
            ax.legend(loc="lower right" if A > 0 else "upper right", fontsize=7)
            ax = axes[1, j]
            for r, label in ((rise, "min rise"), (arrival, "min arrival")):
                ax.step(r.t, np.append(r.u, r.u[-1]), where="post", label=label)
            ax.plot(pd.t[keep], pd.u[keep], "--", label="PD (after saturation)")
            ax.axhline(params.u_max, color="0.6", lw=0.8)
            ax.axhline(-params.u_max, color="0.6", lw=0.8)
            ax.set_ylabel("u [V]")
            ax.legend(fontsize=7)
            ax = axes[2, j]
            for r, label in ((rise, "min rise"), (arrival, "min arrival")):
                ax.plot(r.t, r.x[:, 2] / 1e6, label=label)
            ax.plot(pd.t[keep], pd.x[keep, 2] / 1e6, "--", label="PD")
            ax.set_ylabel("p_load [MPa]")
            ax.set_xlabel("t [s]")
            ax.set_xlim(0, t_max)
            ax.legend(fontsize=7)
    return fig


def _sweep_figure(sweep):
    fig, axes = new_figure(1, 2, size=(10.0, 4.0), sharex=False)
    a = np.array([row["amplitude"] for row in sweep])
    rise = np.array([row["rise_time_s"] for row in sweep])
    slew = np.array([row["slew_bound_s"] for row in sweep])
    ss = np.array([row["steady_speed_bound_s"] for row in sweep])
    with styled():
        ax = axes[0, 0]
        ax.loglog(a, rise, "o-", label="time-optimal rise time")
        ax.loglog(a, ss, "--", label="80 % of the step at the full-drive steady speed")
        ax.loglog(a, slew, ":", label="80 % of the step at the largest no-load flow")
        ax.set_xlabel("step |A| [rad]")
        ax.set_ylabel("rise time [s]")
        ax.legend(fontsize=8)
        ax = axes[0, 1]
        ax.semilogx(a, rise / slew, "o-", label="limit / slew-rate bound")
        ax.semilogx(a, rise / ss, "s-", label="limit / steady-speed bound")
        ax.axhline(1.0, color="0.6", lw=0.8)
        ax.axhline(
            ss[0] / slew[0], color="0.6", lw=0.8, ls="--", label="no-load / full-drive speed"
        )
        ax.set_xlabel("step |A| [rad]")
        ax.set_ylabel("ratio [1]")
        ax.legend(fontsize=8)
    return fig


def run(quick: bool = False) -> StudyOutput:
    """Solve the time-optimal problems and the step-size sweep (nothing is written here)."""
    wall = time.perf_counter()
    params = load_preset("paper")
    scenarios, runs = [], []
    for name, amplitude in SCENARIOS:
        summary, run = _scenario(params, name, amplitude, quick)
        scenarios.append(summary)
        runs.append((name, run))
    sweep = []
    for amplitude in SWEEP[quick]:
        r = time_optimal_step(params, amplitude, quick=quick, exact_check=False)
        sweep.append(
            {
                "amplitude": amplitude,
                "rise_time_s": r.rise_time_s,
                "arrival_time_s": r.arrival_time_s,
                "slew_bound_s": r.slew_bound_s,
                "steady_speed_bound_s": r.steady_speed_bound_s,
                "ratio_to_slew_bound": r.ratio_to_slew_bound,
                "ratio_to_steady_speed_bound": r.rise_time_s / r.steady_speed_bound_s,
                "status": r.status,
                "iterations": r.iterations,
                "wall_time_s": r.wall_time_s,
            }
        )
    solves = [s[k] for s in scenarios for k in ("rise", "arrival", "rise_non_monotone")]
    first = runs[0][1][0]
    summary = {
        "quick": quick,
        "params": params.to_dict(),
        "settings": {
            "smoothing": vars(first.smoothing),
            "final_error_tol": first.final_error_tol,
            "n_intervals": list(first.n_intervals),
            "monotone": first.monotone,
            "reg_end_time": REG_END_TIME,
            "reg_grid_per_s": REG_GRID,
        },
        "definitions": {
            "rise": "min t90 - t10 over the drive u(t), |u| <= u_max (crossing times free)",
            "arrival": "min t_end: at rest at the reference, held by stiction, valve flow steady",
            "constraints": "no overshoot or undershoot at any node or collocation point; "
            "monotone: the load never moves away from the target (rise_non_monotone drops it)",
            "exact_open_loop": "the optimal u replayed without feedback on the exact plant",
            "pd": f"Kp = {PD_KP:g}, Kd = {PD_KD:g} simulated on the exact plant, 2 s",
            "slew_bound_s": "0.8|A| n Vm / (|Kx| u_max): the largest no-load flow",
            "steady_speed_bound_s": "0.8|A| n / full_drive_speed_rad_s",
        },
        "full_drive_speed_rad_s": full_drive_speed(params),
        "no_load_speed_rad_s": abs(params.Kx) * params.u_max / params.Vm,
        "time_optimal": [
            {
                "name": s["name"],
                "amplitude": s["amplitude"],
                "rise_time_s": s["rise"]["rise_time_s"],
                "arrival_time_s": s["arrival"]["arrival_time_s"],
                "exact_replay_rise_time_s": s["rise"]["exact_open_loop"]["rise_time_s"],
                "exact_replay_overshoot_pct": s["rise"]["exact_open_loop"]["overshoot_pct"],
                "pd_rise_time_ratio": s["pd"]["rise_time_ratio_to_limit"],
            }
            for s in scenarios
        ],
        "scenarios": scenarios,
        "amplitude_sweep": sweep,
        "solver": {
            "solves": len(solves) + len(sweep),
            "failures": sum(not s["solver"]["success"] for s in solves),
            "solve_wall_times_s": [s["solver"]["wall_time_s"] for s in solves]
            + [row["wall_time_s"] for row in sweep],
            "study_wall_time_s": time.perf_counter() - wall,
        },
    }
    figures = {
        "trajectories": _trajectory_figure(runs, params),
        "amplitude_sweep": _sweep_figure(sweep),
    }
    return StudyOutput(summary, figures)
