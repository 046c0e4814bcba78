"""Figures of the uncertainty studies: Monte-Carlo distributions, worst cases, grids, fits.

Figures are plain matplotlib `Figure` objects in the house style of
`ehopt.sim.plots`, built from result objects; nothing is solved here except
the re-simulation of the worst cases the robustness figure shows.
"""

from __future__ import annotations

import numpy as np

from ehopt.model.presets import family_of
from ehopt.sim.closed_loop import simulate
from ehopt.sim.plots import new_figure, styled
from ehopt.sim.sweep import OVERSHOOT_THRESHOLD_PCT

__all__ = [
    "confidence_figure",
    "fit_figure",
    "grid_figure",
    "histogram_figure",
    "scatter_figure",
    "worst_case_figure",
]


def histogram_figure(designs):
    """Rise time, overshoot and final error histograms of each design (same draws)."""
    fig, axes = new_figure(1, 3, size=(12.0, 3.8), sharex=False)
    keys = (
        ("rise_time_s", "rise time 10-90 % [s]", 1.0),
        ("overshoot_pct", "overshoot [% of step]", 1.0),
        ("final_error_pct", "final error [% of step]", 1.0),
    )
    with styled():
        for ax, (key, label, _) in zip(axes[0], keys, strict=True):
            data = [mc.metrics[key][np.isfinite(mc.metrics[key])] for mc, _ in designs]
            lo = min(d.min() for d in data if d.size)
            hi = max(d.max() for d in data if d.size)
            bins = np.linspace(lo, hi if hi > lo else lo + 1e-9, 40)
            for d, (mc, name) in zip(data, designs, strict=True):
                ax.hist(d, bins=bins, alpha=0.55, label=f"{name} (Kp {mc.kp:.3g}, Kd {mc.kd:.3g})")
            ax.set_xlabel(label)
            ax.set_ylabel("samples")
        axes[0, 0].legend(fontsize=8)
    return fig


def scatter_figure(designs, samples):
    """Overshoot against oil temperature and final error against Coulomb friction (the
    family's friction element: the rotary servo's Tc [N m], the cylinder's Fc [N])."""
    fig, axes = new_figure(1, 2, size=(11.0, 3.8), sharex=False)
    friction = samples.params_type.family.friction
    coulomb = friction.coulomb
    with styled():
        for mc, name in designs:
            axes[0, 0].scatter(samples.temperature, mc.metrics["overshoot_pct"], s=4, label=name)
            final = mc.metrics["final_error_pct"]
            axes[0, 1].scatter(samples.column(coulomb), final, s=4, label=name)
        axes[0, 0].set_xlabel("oil temperature [degC]")
        axes[0, 0].set_ylabel("overshoot [% of step]")
        axes[0, 1].set_xlabel(f"Coulomb friction {coulomb} [{friction.unit}]")
        axes[0, 1].set_ylabel("final error [% of step]")
        axes[0, 0].legend(fontsize=8, markerscale=3)
    return fig


def worst_case_figure(designs, samples, spec, nominal_params, amplitude: float):
    """The worst draws of each design re-simulated on the exact simulator.

    ``amplitude``: the step [the family's position unit], drawn at the family's origin
    plus it; positions in the family's display unit.
    """
    fig, axes = new_figure(1, len(designs), size=(4.6 * len(designs), 3.8), sharex=False)
    family = family_of(nominal_params)
    q = family.position.quantity
    k = q.display_factor
    target = float(family.reference_origin(nominal_params)) + amplitude
    with styled():
        for ax, (mc, name) in zip(axes[0], designs, strict=True):
            res = simulate(nominal_params, mc.kp, mc.kd, spec.reference, spec.t_final)
            ax.plot(res.t, k * res.position, "k--", lw=1.0, label="nominal parameters")
            worst: dict[int, list[str]] = {}
            for key, label in (
                ("overshoot_pct", "max overshoot"),
                ("rise_time_s", "slowest rise"),
                ("abs_final_error_pct", "largest |final error|"),
            ):
                worst.setdefault(mc.summary["worst_case"][key]["sample"], []).append(label)
            for i, labels in worst.items():
                res = simulate(samples.params(i), mc.kp, mc.kd, spec.reference, spec.t_final)
                T = samples.temperature[i]
                label = f"{', '.join(labels)}: draw {i}, {T:.0f} degC"
                ax.plot(res.t, k * res.position, label=label)
            ax.axhline(k * target, color="k", lw=0.6)
            ax.set_title(f"{name}: Kp {mc.kp:.3g}, Kd {mc.kd:.3g} (exact simulator)")
            ax.set_xlabel("t [s]")
            ax.set_ylabel(f"{q.name} [{q.shown_unit}]")
            ax.set_xlim(0, min(0.8, spec.t_final))
            ax.legend(fontsize=7)
    return fig


def grid_figure(rg, pm_min_deg: float):
    """The robust grid search: worst-case rise time over the evaluated gains."""
    fig, axes = new_figure(1, 1, size=(6.0, 4.5))
    g = rg.grid
    with styled():
        ax = axes[0, 0]
        adm = g["admissible"].astype(bool)
        ok = (g["worst_overshoot_pct"] <= OVERSHOOT_THRESHOLD_PCT) & adm
        sc = ax.scatter(
            g["kp"][ok], g["kd"][ok], c=g["worst_rise_time_s"][ok], s=30, cmap="viridis"
        )
        over = (g["worst_overshoot_pct"] > OVERSHOOT_THRESHOLD_PCT) & adm
        ax.scatter(g["kp"][over], g["kd"][over], marker="x", c="tab:red", s=20, label="overshoots")
        ax.scatter(
            g["kp"][~adm],
            g["kd"][~adm],
            marker=".",
            c="0.6",
            s=20,
            label=f"phase margin < {pm_min_deg:g} deg",
        )
        ax.scatter([rg.kp], [rg.kd], marker="*", s=200, c="k", label="robust gains")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("Kp")
        ax.set_ylabel("Kd")
        fig.colorbar(sc, ax=ax, label="worst-case rise time [s]")
        ax.legend(fontsize=8)
    return fig


def fit_figure(fits):
    """Measured and fitted load position of each experiment, and the residuals (in the
    family's display unit; the residuals in a thousandth of it: mrad, um)."""
    fig, axes = new_figure(2, len(fits), size=(4.2 * len(fits), 5.5), sharex=False)
    with styled():
        for j, (name, exp, res) in enumerate(fits):
            f = res.fits[0]
            d = exp.data
            q = family_of(res.params).position.quantity
            k, unit = q.display_factor, q.shown_unit
            fitted = f[d.position_name]
            axes[0, j].plot(d.t, k * d.position, ".", ms=1.5, label="measured (exact sim + noise)")
            axes[0, j].plot(f["t"], k * fitted, "-", lw=1.2, label="fitted smooth model")
            axes[0, j].set_title(name)
            axes[0, j].set_ylabel(f"{d.position_name} [{unit}]")
            axes[1, j].plot(d.t, 1e3 * k * (d.position - fitted), ".", ms=1.5)
            small = {"rad": "mrad", "mm": "um", "m": "mm"}.get(unit, f"1e-3 {unit}")
            axes[1, j].set_ylabel(f"residual [{small}]")
            axes[1, j].set_xlabel("t [s]")
        axes[0, 0].legend(fontsize=8)
    return fig


def confidence_figure(blocks):
    """Estimates with 95 % intervals against the truth, and the noise-free bias."""
    fig, axes = new_figure(1, len(blocks), size=(4.2 * len(blocks), 3.6), sharex=False)
    with styled():
        for ax, (name, b) in zip(axes[0], blocks.items(), strict=True):
            rs = b["noisy"]["parameters"]
            y = np.arange(len(rs))
            rel = [100 * (r["estimate"] / r["truth"] - 1) for r in rs]
            half = [100 * 1.96 * r["std"] / r["truth"] for r in rs]
            bias = [100 * r["error"] / r["truth"] for r in b["noise_free"]["parameters"]]
            ax.errorbar(rel, y, xerr=half, fmt="o", capsize=4, label="noisy fit, 95 % CI")
            ax.plot(bias, y, "x", ms=8, label="noise-free fit (bias)")
            ax.axvline(0, color="k", lw=0.6)
            ax.set_yticks(y, [r["name"] for r in rs])
            ax.set_xlabel("error [% of truth]")
            ax.set_title(name)
        axes[0, 0].legend(fontsize=8)
    return fig
