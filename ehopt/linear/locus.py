"""Root loci of any family's loop: the closed-loop poles as one gain varies, and their figure.

A `Locus` holds the poles python-control's ``root_locus_map`` computes on the loop
closed inside ``L0`` (``1 + gain * L0 = 0``); `root_locus_figure` only draws it, on a
plain `Figure` (`ehopt.sim.plots` style), fast poles listed instead of shown.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from matplotlib.figure import Figure

from ehopt.sim.plots import new_figure, styled

__all__ = ["Locus", "axis_view", "root_locus_figure"]


@dataclass(frozen=True)
class Locus:
    """Closed-loop poles as one gain varies with the other fixed.

    Attributes
    ----------
    vary : ``"kp"`` or ``"kd"``; fixed : value of the other gain
    gains : (n,) values of the varied gain
    loci : (n, 4) closed-loop poles [rad/s] (python-control root_locus_map)
    open_loop_poles, zeros : of the root-locus system L0 (1 + gain*L0 = 0)
    """

    vary: str
    fixed: float
    gains: np.ndarray
    loci: np.ndarray
    open_loop_poles: np.ndarray
    zeros: np.ndarray


def axis_view(points: np.ndarray, far: float) -> tuple[tuple[float, float], tuple[float, float]]:
    """Axis limits around the poles slower than ``far`` rad/s (fast ones are listed instead)."""
    near = points[np.abs(points) < far]
    if near.size == 0:
        near = points
    re_lo = min(float(np.min(near.real)), -1.0)
    im = max(float(np.max(np.abs(near.imag))), 0.3 * abs(re_lo))
    return (1.15 * re_lo, 0.15 * abs(re_lo)), (-1.15 * im, 1.15 * im)


def root_locus_figure(locus: Locus, mark: float, *, far: float = 1000.0) -> Figure:
    """Root locus over one gain; closed-loop poles at the gain ``mark`` highlighted."""
    fig, axes = new_figure(1, 1, size=(7.0, 5.0))
    ax = axes[0, 0]
    other = "Kd" if locus.vary == "kp" else "Kp"
    name = "Kp" if locus.vary == "kp" else "Kd"
    with styled():
        for k in range(locus.loci.shape[1]):
            branch = locus.loci[:, k]
            ax.plot(branch.real, branch.imag, "-", lw=1.2, color="C0")
        ax.plot(locus.open_loop_poles.real, locus.open_loop_poles.imag, "x", ms=8, color="k",
                label=f"poles at {name} = 0")  # fmt: skip
        if locus.zeros.size:
            ax.plot(locus.zeros.real, locus.zeros.imag, "o", mfc="none", ms=7, color="k",
                    label="zeros")  # fmt: skip
        i = int(np.argmin(np.abs(locus.gains - mark)))
        at = locus.loci[i]
        ax.plot(at.real, at.imag, "s", ms=6, color="C1", label=f"{name} = {locus.gains[i]:g}")
        pts = np.concatenate([locus.loci.ravel(), locus.open_loop_poles])
        xl, yl = axis_view(pts[np.isfinite(pts)], far)
        ax.set_xlim(*xl)
        ax.set_ylim(*yl)
        ax.axvline(0, color="grey", lw=0.8)
        fast = sorted({round(p.real) for p in locus.open_loop_poles if abs(p) >= far})
        note = f"off scale: poles at {fast} rad/s" if fast else ""
        ax.set_title(
            f"Root locus over {name} ({name} = {locus.gains[0]:g} … {locus.gains[-1]:g}), "
            f"{other} = {locus.fixed:g}\n{note}",
            fontsize=10,
        )
        ax.set_xlabel("real part [1/s]")
        ax.set_ylabel("imaginary part [rad/s]")
        ax.legend(loc="upper left", fontsize=8)
    return fig
