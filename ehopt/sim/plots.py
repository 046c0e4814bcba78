"""Shared plotting helpers: one house style and the response + control-signal figure.

Figures are built as plain `matplotlib.figure.Figure` objects (no pyplot
state, no global rcParams changes), so they are safe in tests and scripts and
go straight into `ehopt.io.write_results(figures=...)`. The house style is
applied only while a figure is being built, through `styled()`.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from contextlib import contextmanager

import matplotlib as mpl
import numpy as np
from matplotlib.axes import Axes
from matplotlib.figure import Figure

from ehopt.sim.closed_loop import SimResult

__all__ = ["STYLE", "styled", "new_figure", "response_figure"]

# Applied with rc_context while building a figure, never globally.
STYLE: dict[str, object] = {
    "font.size": 10,
    "axes.titlesize": 11,
    "axes.labelsize": 10,
    "legend.fontsize": 9,
    "axes.grid": True,
    "grid.alpha": 0.35,
    "grid.linestyle": ":",
    "lines.linewidth": 1.6,
    "axes.prop_cycle": mpl.cycler(
        color=["#1f77b4", "#d62728", "#2ca02c", "#9467bd", "#ff7f0e", "#8c564b"]
    ),
    "figure.dpi": 110,
}

_REF_STYLE = {"color": "black", "linestyle": "--", "linewidth": 1.2}


@contextmanager
def styled() -> Iterator[None]:
    """Context manager applying `STYLE` to the artists created inside it."""
    with mpl.rc_context(STYLE):
        yield


def new_figure(
    nrows: int = 1, ncols: int = 1, *, size: tuple[float, float] = (7.0, 4.5), sharex=True
) -> tuple[Figure, np.ndarray]:
    """A styled figure with a grid of axes: ``(fig, axes)``, axes of shape (nrows, ncols).

    Build the artists inside ``with styled():`` to get the house fonts and colours.
    """
    with styled():
        fig = Figure(figsize=size, layout="constrained")
        axes = fig.subplots(nrows, ncols, sharex=sharex, squeeze=False)
    return fig, axes


def response_figure(
    results: Sequence[SimResult],
    labels: Sequence[str],
    *,
    title: str = "",
    reference_label: str = "reference",
    show_limits: bool = True,
) -> Figure:
    """Load angle and control signal of one or more simulations, on a common time axis.

    Top panel: ``theta_load`` [rad] of each result, with the reference of the
    first result dashed (the references of all results are drawn if they differ).
    Bottom panel: amplifier voltage ``u`` after saturation [V], with the
    saturation limits ``±u_max`` of the first result dotted.

    Parameters
    ----------
    results : simulations to draw, in legend order
    labels : one legend label per result
    title : figure title
    reference_label : legend label of the reference curve
    show_limits : draw ``±u_max`` on the control-signal panel

    Returns
    -------
    Figure (not registered with pyplot)
    """
    if not results:
        raise ValueError("response_figure needs at least one SimResult")
    if len(labels) != len(results):
        raise ValueError(f"{len(labels)} labels for {len(results)} results")
    fig, axes = new_figure(2, 1, size=(7.0, 5.2))
    ax_y, ax_u = axes[0, 0], axes[1, 0]
    with styled():
        _draw_references(ax_y, results, reference_label)
        for res, label in zip(results, labels, strict=True):
            ax_y.plot(res.t, res.position, label=label)
            ax_u.plot(res.t, res.u, label=label)
        if show_limits:
            u_max = results[0].params.u_max
            for sign in (1, -1):
                ax_u.axhline(sign * u_max, color="grey", linestyle=":", linewidth=1.0)
            ax_u.text(
                results[0].t[-1],
                -u_max,
                f"±u_max = {u_max:g} V ",
                ha="right",
                va="bottom",
                fontsize=8,
                color="grey",
            )
        ax_y.set_ylabel("load angle θ_load [rad]")
        ax_u.set_ylabel("control signal u [V]")
        ax_u.set_xlabel("time t [s]")
        ax_y.legend(loc="best")  # the control panel uses the same colours
        if title:
            fig.suptitle(title)
    return fig


def _draw_references(ax: Axes, results: Sequence[SimResult], label: str) -> None:
    first = results[0]
    ax.plot(first.t, first.ref, label=label, **_REF_STYLE)
    for res in results[1:]:
        same = res.t.shape == first.t.shape and np.allclose(res.ref, first.ref)
        if not same:
            ax.plot(res.t, res.ref, alpha=0.6, **{**_REF_STYLE, "linestyle": "-."})
