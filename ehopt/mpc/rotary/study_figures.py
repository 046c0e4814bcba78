"""Figures of the ``mpc_compare`` study (`ehopt.mpc.rotary.study`): responses, solve times,
mismatch."""

from __future__ import annotations

import numpy as np

from ehopt.mpc.controller import ClosedLoopResult, MPCConfig
from ehopt.mpc.rotary.study_summary import CONTROLLERS
from ehopt.sim.plots import new_figure, styled
from ehopt.sim.result import SimResult

_LABELS = {
    "pd": "PD (analog, tuned)",
    "nmpc_converged": "NMPC converged",
    "nmpc_rti": "NMPC RTI",
    "nmpc_rti_python": "NMPC RTI, Python reference",
    "nmpc_measured": "NMPC on the rig's sensors (main)",
    "nmpc_measured_python": "NMPC on the rig's sensors, Python",
    "pd_deployable": "PD deployable (sampled)",
    "time_optimal": "time-optimal (open loop)",
}


def _trace(run):
    """(t, position, t_u, u) of any run object."""
    if isinstance(run, SimResult):
        return run.t, run.position, run.t, run.u
    if isinstance(run, ClosedLoopResult):
        return run.t, run.position, run.t[:-1], run.u
    t = np.asarray(run.t)
    return t, np.asarray(run.position), t[:-1], np.asarray(run.u)


def figures(raw, nominal, mismatch, mpc: MPCConfig, quick: bool, mc: dict | None = None) -> dict:
    """The study's figures from its runs and rows (``mc``: the Monte-Carlo block)."""
    figs = {}
    for sc, runs in raw.items():
        fig, axes = new_figure(2, 1, size=(7.5, 5.5))
        with styled():
            ax_y, ax_u = axes[:, 0]
            ref_run = runs["nmpc_rti"]
            ax_y.plot(ref_run.t, ref_run.ref, "k--", lw=1.1, label="reference")
            for name in CONTROLLERS:
                if name not in runs:
                    continue
                t, y, tu, u = _trace(runs[name])
                style = {"drawstyle": "steps-post"} if name not in ("pd", "pd_deployable") else {}
                ax_y.plot(t, y, label=_LABELS[name])
                ax_u.plot(tu, u, label=_LABELS[name], **style)
            ax_y.set_ylabel("theta_load [rad]")
            ax_y.set_title(f"{sc}: exact plant, nominal parameters")
            ax_y.legend(loc="best")
            ax_u.set_ylabel("u [V]")
            ax_u.set_xlabel("t [s]")
        figs[f"response_{sc}"] = fig
    fig, axes = new_figure(1, 1, size=(7.0, 4.0), sharex=False)
    with styled():
        ax = axes[0, 0]
        compiled = all("nmpc_rti_python" in runs for runs in raw.values())
        for name in ("nmpc_rti", "nmpc_rti_python", "nmpc_converged", "nmpc_measured"):
            if name == "nmpc_rti_python" and not compiled:
                continue
            if not all(name in runs for runs in raw.values()):
                continue
            ms = np.concatenate([1e3 * runs[name].solve_times_s for runs in raw.values()])
            label = "NMPC RTI, compiled C" if compiled and name == "nmpc_rti" else _LABELS[name]
            ax.plot(np.sort(ms), np.linspace(0, 1, len(ms)), label=f"{label} (n={len(ms)})")
        ax.axvline(1e3 * mpc.dt, color="k", ls=":", label=f"Ts = {1e3 * mpc.dt:g} ms")
        ax.set_xscale("log")
        ax.set_xlabel("solve time per sample [ms]")
        ax.set_ylabel("fraction of samples")
        ax.set_title("Computation time per sample, all nominal scenarios")
        ax.legend(loc="lower right")
    figs["solve_times"] = fig
    if mismatch:
        cases = list(mismatch)
        names = [
            n
            for n in ("pd", "pd_deployable", "nmpc_rti", "nmpc_measured")
            if all(n in mismatch[c]["step_up"] for c in cases)
        ]
        for sc in ("step_up", "step_down"):
            if not all(sc in mismatch[c] for c in cases):
                continue
            fig, axes = new_figure(1, 2, size=(13.0, 4.4), sharex=False)
            with styled():
                for ax, key, label in zip(
                    axes[0],
                    ("rise_time_s", "overshoot_pct"),
                    ("rise time [s]", "overshoot [%]"),
                    strict=True,
                ):
                    width = 0.8 / len(names)
                    x = np.arange(len(cases))
                    for i, name in enumerate(names):
                        vals = [mismatch[c][sc][name][key] for c in cases]
                        vals = [np.nan if v is None else v for v in vals]
                        ax.bar(
                            x + (i - (len(names) - 1) / 2) * width, vals, width, label=_LABELS[name]
                        )
                    if key == "overshoot_pct":
                        ax.axhline(0.1, color="k", ls=":", lw=1, label="0.1 % bound")
                        ax.set_yscale("symlog", linthresh=0.1)
                    ax.set_xticks(x, cases, rotation=30)
                    ax.set_ylabel(label)
                    ax.set_title(f"{sc}, plant off nominal: {label}", fontsize=9)
                axes[0, 1].legend(loc="upper left", fontsize=7)
            figs[f"mismatch_{sc}"] = fig
    if mc is not None:
        figs["monte_carlo"] = _mc_figure(mc)
    return figs


def _mc_figure(mc: dict):
    fig, axes = new_figure(1, 2, size=(12.0, 4.2), sharex=False)
    rows = mc["draws_table"]
    with styled():
        for ax, sc in zip(axes[0], ("step_up", "step_down"), strict=True):
            for ctrl, label in (
                ("nmpc", _LABELS["nmpc_measured"]),
                ("pd", _LABELS["pd_deployable"]),
            ):
                rise = [r[f"{ctrl}_{sc}"]["rise_time_s"] for r in rows]
                over = [r[f"{ctrl}_{sc}"]["overshoot_pct"] for r in rows]
                keep = [i for i, v in enumerate(rise) if v is not None and over[i] is not None]
                ax.scatter(
                    [rise[i] for i in keep], [max(over[i], 1e-4) for i in keep], s=8, label=label
                )
            ax.axhline(0.1, color="k", ls=":", lw=1, label="0.1 % bound")
            ax.set_yscale("log")
            ax.set_xlabel("rise time [s]")
            ax.set_ylabel("overshoot [%] (0 drawn at 1e-4)")
            ax.set_title(f"Monte Carlo, {mc['draws']} draws: {sc}", fontsize=9)
            ax.legend(loc="upper right", fontsize=7)
    return fig
