"""Friction events and where they happen: the shared types and the interpolated switch times.

A stick/slip switch of the exact model happens where a margin ``g`` of the
current friction mode (``-s*omega`` slipping, ``|Vm*p_load| - Tc`` stuck)
crosses zero. `interpolated_root` finds that time between dense sub-samples
of one output interval from the polynomial through about six of them
(degree 5, Newton form, safeguarded by bisection), and refuses when the
degree-5 and degree-3 estimates disagree (a kink nearby), so the caller can
resolve the interval another way. `lagrange_weights` interpolates the state
at that time from the same stencil.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = [
    "FallbackError",
    "FrictionEvent",
    "MAX_EVENTS_PER_SAMPLE",
    "SimulationError",
    "initial_mode",
    "interpolated_root",
    "lagrange_weights",
    "stencil",
]

MAX_EVENTS_PER_SAMPLE = 50  # more friction events in one output interval: chattering
STENCIL = 6  # interpolation points (degree 5) for event times and states


class SimulationError(RuntimeError):
    """Integration failed; ``t_fail`` is the time [s] at which it failed."""

    def __init__(self, message: str, t_fail: float):
        super().__init__(message)
        self.t_fail = t_fail


@dataclass(frozen=True)
class FrictionEvent:
    """A stick/slip transition: time [s], friction mode before and after (-1, 0, +1)."""

    t: float
    mode_before: int
    mode_after: int


def initial_mode(friction, x0: np.ndarray, params) -> int:
    """Friction mode at the initial state ``x0`` (SI): slipping if moving or if it breaks away."""
    if x0[friction.speed_state] != 0:
        return int(np.sign(x0[friction.speed_state]))
    drive = friction.drive(x0, params)
    return 0 if abs(drive) <= friction.level(params) else int(np.sign(drive))


class FallbackError(Exception):
    """The fast path cannot continue; the classic path takes over from its last accepted sample."""

    def __init__(self, reason: str):
        super().__init__(reason)
        self.reason = reason


def _newton_form(nodes: list[float], vals: list[float]) -> list[float]:
    """Divided-difference coefficients of the polynomial through ``(nodes, vals)``."""
    c = list(vals)
    for j in range(1, len(nodes)):
        for i in range(len(nodes) - 1, j - 1, -1):
            c[i] = (c[i] - c[i - 1]) / (nodes[i] - nodes[i - j])
    return c


def _newton_eval(nodes: list[float], c: list[float], x: float) -> tuple[float, float]:
    """Value and derivative at ``x`` of the polynomial in Newton form."""
    v, d = c[-1], 0.0
    for i in range(len(c) - 2, -1, -1):
        d = d * (x - nodes[i]) + v
        v = v * (x - nodes[i]) + c[i]
    return v, d


def lagrange_weights(nodes: np.ndarray, x: float) -> np.ndarray:
    """Weights ``l_i(x)`` of the Lagrange polynomial through ``nodes``."""
    nd = [float(v) for v in nodes]
    w = []
    for i, a in enumerate(nd):
        num = den = 1.0
        for j, b in enumerate(nd):
            if j != i:
                num *= x - b
                den *= a - b
        w.append(num / den)
    return np.array(w)


def stencil(i: int, size: int, npts: int) -> slice:
    """``npts`` consecutive node indices around the bracket (i-1, i], inside [0, size)."""
    lo = min(max(i - npts // 2, 0), max(size - npts, 0))
    return slice(lo, min(lo + npts, size))


def interpolated_root(T: np.ndarray, g: np.ndarray, i: int) -> float | None:
    """Root in ``(T[i-1], T[i]]`` of the polynomial through ~6 samples of ``g`` around it.

    ``g[i-1] <= 0 < g[i]``. Returns None when the degree-5 and degree-3 estimates
    disagree by more than 1e-4 of the node spacing (a kink nearby): the caller
    then resolves the interval the classic way.
    """
    a0 = float(T[i - 1])
    width = float(T[i]) - a0
    if float(g[i - 1]) == 0.0:
        return a0
    estimates = []
    for npts in (STENCIL, 4):
        sl = stencil(i, len(T), npts)
        # nodes relative to the bracket start: keeps the divided differences well scaled
        nodes = [float(v) - a0 for v in T[sl]]
        c = _newton_form(nodes, [float(v) for v in g[sl]])
        # Newton on the interpolant, kept inside the shrinking bracket [a, b] (bisection
        # when a step leaves it); sign change guaranteed at the bracket ends
        a, b = 0.0, width
        ga, gb = float(g[i - 1]), float(g[i])
        x = b - gb * (b - a) / (gb - ga)
        tol = 1e-14 * width
        for _ in range(60):
            gx, dx = _newton_eval(nodes, c, x)
            if gx > 0:
                b = x
            else:
                a = x
            if b - a <= tol:
                break
            x_new = x - gx / dx if dx != 0 else -1.0
            if not (a < x_new < b):
                x_new = 0.5 * (a + b)
            if abs(x_new - x) <= tol:
                x = x_new
                break
            x = x_new
        estimates.append(a0 + x)
    if abs(estimates[0] - estimates[1]) > 1e-4 * width:
        return None
    return estimates[0]
