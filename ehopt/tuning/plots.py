"""Figures of the tuning study: responses, control signals, the (Kp, Kd) landscape.

Everything drawn here was computed elsewhere (`ehopt.tuning.gains`, `ehopt.limit.time_optimal`,
`ehopt.tuning.study`); these functions only plot, on plain `Figure` objects.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from matplotlib.figure import Figure

from ehopt.model.families import ROTARY
from ehopt.sim.plots import new_figure, styled

__all__ = ["control_figure", "landscape_figure", "response_figure"]


def _label(design: dict) -> str:
    tag = "" if design["success"] else " (not a design: NLP failed, last iterate)"
    return f"{design['label']} Kp = {design['kp']:.4g}, Kd = {design['kd']:.4g}{tag}"


def _response(run, origin: float, factor: float) -> np.ndarray:
    """A run's load position relative to the reference origin, in display units."""
    pos = getattr(run, "position", None)
    pos = run.position if pos is None else pos
    return (np.asarray(pos) - origin) * factor if (origin or factor != 1.0) else pos


def response_figure(
    scenarios: Sequence[dict],
    designs: Sequence[dict],
    limits: Sequence,
    family=None,
    origin: float = 0.0,
) -> Figure:
    """One axes per scenario: load angle of each design (exact plant) and the time-optimal limit.

    Parameters
    ----------
    scenarios : dicts with ``name``, ``amplitude``
    designs : dicts with ``label``, ``kp``, ``kd``, ``success`` and ``runs`` (a
        `SimResult` per scenario, exact plant) and optionally ``smooth`` (per scenario)
    limits : per scenario a `TimeOptimalResult` or None
    family : the servo family (axis names and display units; default the rotary servo);
        origin : its reference origin [position unit]
    """
    q = (family or ROTARY).position.quantity
    factor, unit, name = q.display_factor, q.shown_unit, q.symbol or q.name
    if origin:
        name = f"{name} - {name}_0"
    n = len(scenarios)
    fig, axes = new_figure(n, 1, size=(7.4, 2.9 * n), sharex=False)
    with styled():
        for i, sc in enumerate(scenarios):
            ax = axes[i, 0]
            A = sc["amplitude"]
            for j, d in enumerate(designs):
                r = d["runs"][i]
                ax.plot(r.t, _response(r, origin, factor), color=_color(j), label=_label(d))
                if d.get("smooth"):
                    s = d["smooth"][i]
                    ax.plot(s.t, _response(s, origin, factor), color=_color(j), ls=":", lw=1.0,
                            label=f"{d['label']} smooth model (NLP)")  # fmt: skip
            lim = limits[i] if limits else None
            if lim is not None and lim.success:
                label = f"time-optimal limit (rise {lim.rise_time_s * 1e3:.1f} ms)"
                ax.plot(lim.t, _response(lim, origin, factor), color="C2", lw=1.4, label=label)
            ax.axhline(A * factor, color="black", ls="--", lw=1.0, label="reference")
            for level in (0.1, 0.9):
                ax.axhline(level * A * factor, color="grey", ls=":", lw=0.7)
            t_end = max(d["runs"][i].t[-1] for d in designs)
            ax.set_xlim(0, min(t_end, 0.6))
            ax.set_ylabel(f"{name} [{unit}]")
            ax.set_title(f"{sc['name']}: step {A * factor:+g} {unit} (exact plant)")
            ax.legend(loc="lower right" if A > 0 else "upper right", fontsize=7)
        axes[-1, 0].set_xlabel("t [s]")
    return fig


def control_figure(scenarios: Sequence[dict], designs: Sequence[dict], limits: Sequence) -> Figure:
    """Amplifier output u [V] (after saturation) of each design and of the time-optimal drive."""
    n = len(scenarios)
    fig, axes = new_figure(n, 1, size=(7.4, 2.6 * n), sharex=False)
    with styled():
        for i, sc in enumerate(scenarios):
            ax = axes[i, 0]
            for j, d in enumerate(designs):
                r = d["runs"][i]
                ax.plot(r.t, r.u, color=_color(j), label=_label(d))
            lim = limits[i] if limits else None
            if lim is not None and lim.success:
                ax.step(lim.t[:-1], lim.u, where="post", color="C2", lw=1.2,
                        label="time-optimal drive")  # fmt: skip
            ax.set_xlim(0, min(max(d["runs"][i].t[-1] for d in designs), 0.6))
            ax.set_ylabel("u [V]")
            ax.set_title(f"{sc['name']}: control signal")
            ax.legend(fontsize=7, loc="best")
        axes[-1, 0].set_xlabel("t [s]")
    return fig


def landscape_figure(land: dict, optimum: tuple[float, float], pm_min: float | None) -> Figure:
    """Worst-case exact rise time and overshoot over the (Kp, Kd) grid, optimum marked.

    Parameters
    ----------
    land : ``kp``, ``kd`` (grids), ``rise_s`` and ``overshoot_pct`` (worst over the
        scenarios, shape (len(kd), len(kp))), ``phase_margin_deg`` (same shape)
    optimum : tuned (kp, kd); pm_min : the phase-margin bound, drawn as a contour
    """
    kp, kd = np.asarray(land["kp"]), np.asarray(land["kd"])
    rise = np.asarray(land["rise_s"], float)
    over = np.asarray(land["overshoot_pct"], float)
    fig, axes = new_figure(1, 2, size=(10.5, 4.3), sharex=False)
    with styled():
        ax = axes[0, 0]
        feasible = np.where(over <= land.get("overshoot_tol_pct", 0.01), rise * 1e3, np.nan)
        pc = ax.pcolormesh(kp, kd, feasible, shading="nearest", cmap="viridis")
        fig.colorbar(pc, ax=ax, label="worst rise time [ms] (no-overshoot points)")
        ax.set_title("rise time where the exact response does not overshoot")
        ax2 = axes[0, 1]
        pc2 = ax2.pcolormesh(kp, kd, np.clip(over, 1e-3, None), shading="nearest", cmap="magma",
                             norm=_log_norm(over))  # fmt: skip
        fig.colorbar(pc2, ax=ax2, label="worst overshoot [%] (clipped at 1e-3)")
        ax2.set_title("exact overshoot")
        for a in (ax, ax2):
            a.set_xscale("log")
            a.set_yscale("log")
            a.set_xlabel("Kp [1]")
            a.set_ylabel("Kd [1]")
            if np.nanmax(over) > 0.01 > np.nanmin(over):
                a.contour(kp, kd, over, levels=[0.01], colors="white", linewidths=1.0)
            pm = land.get("phase_margin_deg")
            if pm_min is not None and pm is not None:
                pm = np.asarray(pm, float)
                if np.nanmax(pm) > pm_min > np.nanmin(pm):
                    cs = a.contour(kp, kd, pm, levels=[pm_min], colors="cyan", linewidths=1.0,
                                   linestyles="--")  # fmt: skip
                    a.clabel(cs, fmt=f"PM = {pm_min:g}°", fontsize=7)
            a.plot(*optimum, marker="*", color="red", ms=13, mec="white", label="NLP optimum")
            a.legend(loc="upper left", fontsize=8)
    return fig


def _log_norm(values: np.ndarray):
    from matplotlib.colors import LogNorm

    top = float(np.nanmax(values)) if np.isfinite(values).any() else 1.0
    return LogNorm(vmin=1e-3, vmax=max(top, 1e-2))


def _color(j: int) -> str:
    """Colour of design j: C0, C1, then past C2 (the time-optimal limit's)."""
    return f"C{j if j < 2 else j + 1}"


def tradeoff_figure(rows: Sequence[dict], limits: Sequence, pd_block: dict) -> Figure:
    """Certified rise time of the deployable design and its gains against the sample time.

    Parameters
    ----------
    rows : ``sample_time_tradeoff`` rows (``sample_time_s``, ``rise_time_s``, ``kp``,
        ``kd``, ``certified``)
    limits : per scenario the time-optimal result (the worst is drawn), or None
    pd_block : the analog design's summary block (its worst exact rise is drawn)
    """
    fig, axes = new_figure(2, 1, size=(7.0, 5.6))
    ts = np.array([r["sample_time_s"] for r in rows]) * 1e3
    ok = np.array([bool(r["certified"]) for r in rows])
    rise = np.array([np.nan if r["rise_time_s"] is None else r["rise_time_s"] for r in rows])
    with styled():
        ax = axes[0, 0]
        ax.plot(ts[ok], 1e3 * rise[ok], "o-", color="C0", label="certified (Monte Carlo)")
        if (~ok).any():
            # no certified design there: marked on the top edge
            top = 1.05 * np.nanmax(1e3 * rise) if ok.any() else 1.0
            ax.plot(ts[~ok], np.full((~ok).sum(), top), "x", color="C3", ms=8,
                    label="no certified design")  # fmt: skip
        analog = max(r["rise_time_s"] for r in pd_block["scenarios"])
        label = f"analog design, nominal ({1e3 * analog:.1f} ms)"
        ax.axhline(1e3 * analog, color="C1", ls="--", lw=1.0, label=label)
        lims = [lim.rise_time_s for lim in (limits or []) if lim is not None and lim.success]
        if lims:
            label = f"time-optimal limit ({1e3 * max(lims):.1f} ms)"
            ax.axhline(1e3 * max(lims), color="C2", lw=1.0, label=label)
        ax.set_xscale("log")
        ax.set_ylabel("worst rise time [ms]")
        ax.set_title("Deployable design: rise time on the loop as built vs sample time")
        ax.legend(fontsize=8)
        ax = axes[1, 0]
        kp = np.array([np.nan if r["kp"] is None else r["kp"] for r in rows])
        kd = np.array([np.nan if r["kd"] is None else r["kd"] for r in rows])
        ax.plot(ts[ok], kp[ok], "o-", label="Kp")
        ax.plot(ts[ok], kd[ok], "s-", label="Kd")
        ax.set_xscale("log")
        for a in axes[:, 0]:  # the sample times themselves as ticks, in ms
            a.set_xticks(ts, [f"{t:g}" for t in ts])
            a.minorticks_off()
        ax.set_xlabel("sample time Ts [ms] (same delay in samples, converters, noise)")
        ax.set_ylabel("gain [1]")
        ax.legend(fontsize=8)
    return fig
