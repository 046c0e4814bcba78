"""Figures of the rotary servo's linear analysis: Bode (with the nonlinear sweep), poles, steps.

Frequency responses and loci are computed by python-control / `ehopt`
functions and only drawn here, on plain `Figure` objects (`ehopt.sim.plots` style).
"""

from __future__ import annotations

from collections.abc import Sequence

import control as ct
import numpy as np
from matplotlib.figure import Figure

from ehopt.linear.frequency import SineSweep
from ehopt.linear.linearization import (
    LinearPlant,
    Margins,
    closed_loop,
    loop_transfer,
    reference_path,
)
from ehopt.linear.locus import axis_view
from ehopt.linear.rotary.analysis import StepComparison
from ehopt.sim.plots import new_figure, styled


def _response(sys: ct.StateSpace, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Magnitude [dB] and unwrapped phase [deg] of a SISO system on ``w`` [rad/s]."""
    h = np.asarray(ct.frequency_response(sys, w).complex).ravel()
    return 20 * np.log10(np.abs(h)), np.degrees(np.unwrap(np.angle(h)))


def open_loop_bode_figure(plant: LinearPlant, margins: Margins, w: np.ndarray) -> Figure:
    """Bode of the plant u -> theta_load and of the loop L at the valve input, margins marked."""
    fig, axes = new_figure(2, 1, size=(7.2, 6.0))
    ax_m, ax_p = axes[0, 0], axes[1, 0]
    kp, kd = margins.kp, margins.kd
    sign = plant.params.Kx * plant.valve_slope < 0
    curves = [
        (plant.siso(), "plant u → θ_load [rad/V]" + (" (Kx < 0: +90° at low ω)" if sign else "")),
        (loop_transfer(plant, kp, kd), f"loop L at valve input (Kp = {kp:g}, Kd = {kd:g})"),
    ]
    with styled():
        for sys, label in curves:
            mag, ph = _response(sys, w)
            ax_m.semilogx(w, mag, label=label)
            ax_p.semilogx(w, ph, label=label)
        ax_m.axhline(0, color="grey", lw=0.8)
        ax_p.axhline(-180, color="grey", lw=0.8)
        if np.isfinite(margins.gain_crossover_rad_s):
            ax_p.axvline(margins.gain_crossover_rad_s, color="C1", ls=":", lw=1)
            ax_p.annotate(
                f"PM = {margins.phase_margin_deg:.1f}°\n@ {margins.gain_crossover_rad_s:.3g} rad/s",
                (margins.gain_crossover_rad_s, -180 + margins.phase_margin_deg),
                fontsize=8,
                xytext=(5, 5),
                textcoords="offset points",
            )
        if np.isfinite(margins.phase_crossover_rad_s):
            ax_m.axvline(margins.phase_crossover_rad_s, color="C1", ls=":", lw=1)
            ax_m.annotate(
                f"GM = {margins.gain_margin_db:.1f} dB\n"
                f"@ {margins.phase_crossover_rad_s:.3g} rad/s",
                (margins.phase_crossover_rad_s, -margins.gain_margin_db),
                fontsize=8,
                xytext=(5, -25),
                textcoords="offset points",
            )
        ax_m.set_ylabel("magnitude [dB]")
        ax_p.set_ylabel("phase [deg]")
        ax_p.set_xlabel("frequency ω [rad/s]")
        ax_m.legend(loc="lower left")
        fig.suptitle(
            f"Open loop at '{plant.op.spec.name}': {plant.op.regime.describe()};\n"
            f"friction linearised on the {plant.friction} side, dVx/du = {plant.valve_slope:g}",
            fontsize=10,
        )
    return fig


def closed_loop_bode_figure(
    plant: LinearPlant, kp: float, kd: float, w: np.ndarray, sweep: SineSweep | None = None
) -> Figure:
    """Linear closed-loop Bode ref -> theta_load with the nonlinear first harmonics overlaid."""
    fig, axes = new_figure(2, 1, size=(7.2, 6.0))
    ax_m, ax_p = axes[0, 0], axes[1, 0]
    mag, ph = _response(reference_path(plant, kp, kd), w)
    with styled():
        ax_m.semilogx(w, mag, color="black", label="linear model")
        ax_p.semilogx(w, ph, color="black", label="linear model")
        if sweep is not None:
            ws = 2 * np.pi * sweep.frequencies_hz
            for i, a in enumerate(sweep.amplitudes_rad):
                g = sweep.gain[i]
                with np.errstate(divide="ignore"):
                    gdb = np.where(g > 0, 20 * np.log10(np.where(g > 0, g, 1.0)), np.nan)
                label = f"exact model about rest, amplitude {a:g} rad"
                if np.all(~np.isfinite(gdb)):
                    label += " (stuck: no motion)"
                ax_m.semilogx(ws, gdb, "o--", ms=4, lw=0.8, label=label)
                ax_p.semilogx(ws, sweep.phase_deg[i], "o--", ms=4, lw=0.8, label=label)
        ax_m.set_ylabel("|θ_load / ref| [dB]")
        ax_p.set_ylabel("phase [deg]")
        ax_p.set_xlabel("frequency ω [rad/s]")
        ax_m.legend(loc="lower left", fontsize=8)
        fig.suptitle(
            f"Closed loop Kp = {kp:g}, Kd = {kd:g}: linear Bode vs first harmonic of sine sweeps"
        )
    return fig


def pole_zero_figure(plant: LinearPlant, kp: float, kd: float, *, far: float = 1000.0) -> Figure:
    """Poles and zeros of the plant u -> theta_load and poles of the closed loop."""
    fig, axes = new_figure(1, 1, size=(7.0, 5.0))
    ax = axes[0, 0]
    siso = plant.siso()
    pp, zz = siso.poles(), siso.zeros()
    cp = closed_loop(plant, kp, kd).poles()
    with styled():
        ax.plot(pp.real, pp.imag, "x", ms=9, color="k", label="plant poles")
        if zz.size:
            ax.plot(zz.real, zz.imag, "o", mfc="none", ms=8, color="k", label="plant zeros")
        ax.plot(cp.real, cp.imag, "s", ms=6, color="C1", label=f"closed loop Kp={kp:g}, Kd={kd:g}")
        xl, yl = axis_view(np.concatenate([pp, cp]), far)
        ax.set_xlim(*xl)
        ax.set_ylim(*yl)
        ax.axvline(0, color="grey", lw=0.8)
        fast = sorted(round(p.real) for p in np.concatenate([pp, cp]) if abs(p) >= far)
        ax.set_title(
            "Poles and zeros" + (f"\noff scale: {fast} rad/s" if fast else ""), fontsize=10
        )
        ax.set_xlabel("real part [1/s]")
        ax.set_ylabel("imaginary part [rad/s]")
        ax.legend(loc="upper left", fontsize=8)
    return fig


def step_comparison_figure(comparisons: Sequence[StepComparison], labels: Sequence[str]) -> Figure:
    """Linear (dashed) vs exact nonlinear (solid) small-step responses."""
    fig, axes = new_figure(1, 1, size=(7.0, 4.5))
    ax = axes[0, 0]
    with styled():
        for k, (c, label) in enumerate(zip(comparisons, labels, strict=True)):
            color = f"C{k}"
            err = f"max error {100 * c.relative_error:.2g} % of step"
            ax.plot(c.t, c.y_nonlinear / c.amplitude, color=color, label=f"{label}: exact ({err})")
            ax.plot(c.t, c.y_linear / c.amplitude, "--", color=color, label=f"{label}: linear")
        ax.set_xlabel("time t [s]")
        ax.set_ylabel("θ_load deviation / step size")
        ax.legend(loc="lower right", fontsize=8)
        ax.set_title("Small reference step: linearised vs exact closed loop", fontsize=10)
    return fig
