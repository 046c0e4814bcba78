"""The sampled loop as the tuning NLP sees it: speed reading, equivalent delay, its grid.

Small facts of a sampled PD loop shared by the sampled NLP (`ehopt.tuning.sampled_nlp`)
and the deployable design: the speed filter's coefficient, whether the speed is the
difference of the sampled position, the frequency response of that speed reading, the
equivalent pure delay of the hold and the computation, and the grid of one scenario
with the brackets of its crossing times (`SampledMesh`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import casadi as ca
import numpy as np

from ehopt.linear.loop import rest_loop
from ehopt.model.implementation import Implementation
from ehopt.model.paramset import ParamSet

__all__ = [
    "SampledMesh",
    "WINDOW_AHEAD",
    "WINDOW_BACK",
    "alpha_input",
    "delay_time",
    "differentiates",
    "filter_coefficient",
    "lowest_crossover",
    "mesh_for",
    "speed_path",
]

# the first-crossing rows skip WINDOW_BACK samples before a bracket (a crossing may travel
# that far earlier in one solve), the first-crossing and overshoot rows WINDOW_AHEAD after it
WINDOW_BACK, WINDOW_AHEAD = 6, 2


def filter_coefficient(implementation: Implementation) -> float:
    """``a = 1 - exp(-Ts/tau_f)`` of the speed filter (1: no filter)."""
    tau = implementation.speed_filter_s
    return 1.0 - math.exp(-implementation.sample_time_s / tau) if tau > 0 else 1.0


def differentiates(implementation: Implementation) -> bool:
    """Whether the loop has no speed sensor and differentiates the sampled position."""
    return getattr(implementation, "speed_source", "sensor") == "position_difference"


def alpha_input(implementation: Implementation):
    """The shooter's ``alpha`` input: the filter coefficient, with ``1/Ts`` beside it
    when the speed is the difference of the sampled position."""
    a = filter_coefficient(implementation)
    if differentiates(implementation):
        return np.array([a, 1.0 / implementation.sample_time_s])
    return a


def speed_path(implementation: Implementation, w):
    """``(Re, Im)`` of the speed reading's response to the true speed at ``w`` [rad/s].

    The first-order filter ``y += a (v - y)`` is ``a / (1 - (1 - a) e^{-jwTs})``; a
    position-difference speed ``(x_k - x_(k-1))/Ts`` adds ``(1 - e^{-jwTs})/(jwTs)``
    (both 1 at w = 0). ``w`` a number, an array or a CasADi expression; (1, 0) for a
    speed sensor without filter.
    """
    a = filter_coefficient(implementation)
    diff = differentiates(implementation)
    lib = ca if isinstance(w, (ca.SX, ca.MX)) else np
    theta = w * implementation.sample_time_s
    c, s = lib.cos(theta), lib.sin(theta)
    re, im = 1.0 + 0.0 * theta, 0.0 * theta
    if diff:  # (1 - cos + j sin)/(j theta) = (sin - j (1 - cos))/theta, -> 1 at theta -> 0
        small = (theta * theta) < 1e-12
        safe = lib.fmax(theta, 1e-9) if lib is ca else np.maximum(theta, 1e-9)
        re = lib.if_else(small, 1.0, s / safe) if lib is ca else np.where(small, 1.0, s / safe)
        im = (
            lib.if_else(small, 0.0, -(1 - c) / safe)
            if lib is ca
            else np.where(small, 0.0, -(1 - c) / safe)
        )
    if a < 1.0:  # a / ((1 - (1-a) cos) + j (1-a) sin)
        dr, di = 1 - (1 - a) * c, (1 - a) * s
        mag = dr * dr + di * di
        fr, fi = a * dr / mag, -a * di / mag
        re, im = re * fr - im * fi, re * fi + im * fr
    return re, im


def lowest_crossover(
    params: ParamSet, kp: float, kd: float, implementation: Implementation
) -> float:
    """The lowest gain crossover [rad/s] of the sampled loop as the NLP models it.

    ``|L(jw)| = |kp La + kd H Lb|`` on the loop at rest (`rest_loop`), ``H`` the speed
    reading's response (`speed_path`; the delay leaves ``|L|`` alone), first crossing of
    1 from above on a grid of 200 points per decade over 0.1 rad/s .. 100 krad/s,
    interpolated in ``log w``; NaN if ``|L|`` never crosses 1. The crossover the phase-
    margin rows start from where a modulus margin bounds the crossings a resonance adds
    above it (`rest_margins` reports the crossing of least phase margin: there the
    resonance's, where the delayed loop's phase has turned past -180 deg and the rows
    start infeasible).
    """
    w = np.geomspace(0.1, 1e5, 1201)
    loop = rest_loop(params)
    n = loop.A.shape[0]
    g = np.stack([np.linalg.solve(1j * wk * np.eye(n) - loop.A, loop.b)[:, 0] for wk in w])
    hr, hi = speed_path(implementation, w)
    with np.errstate(divide="ignore"):  # zero gains: log|L| = -inf, no crossing
        mag = np.log(np.abs(kp * (g @ loop.ka) + kd * (hr + 1j * hi) * (g @ loop.kb)))
    down = np.nonzero((mag[:-1] >= 0) & (mag[1:] < 0))[0]
    if not len(down):
        return math.nan
    k = down[0]
    f = mag[k] / (mag[k] - mag[k + 1])  # where log|L| = 0 between nodes k and k+1
    return float(math.exp(math.log(w[k]) + f * math.log(w[k + 1] / w[k])))


def delay_time(implementation: Implementation) -> float:
    """Equivalent pure delay of the hold and the computation delay, ``(d + 1/2) Ts`` [s]."""
    return (implementation.delay_samples + 0.5) * implementation.sample_time_s


@dataclass(frozen=True)
class SampledMesh:
    """The grid of one scenario: samples, substeps and the brackets of the two crossings.

    Attributes
    ----------
    ts : sample time [s]; n_samples : samples in the record; m : steps per sample
    a10, a90 : grid nodes after which y first reaches 10 % and 90 % (the crossing
        lies between node ``a`` and ``a + 1``; node ``i`` is at ``i Ts/m``)
    peak_span : the overshoot margin applies up to this long after t90 [s]; later
        nodes keep ``y <= 1`` (the smooth model creeps towards the target at rest,
        where the exact one sticks: a margin there would forbid small final errors)
    """

    ts: float
    n_samples: int
    m: int
    a10: int
    a90: int
    peak_span: float = 0.2

    @property
    def h(self) -> float:
        return self.ts / self.m

    def window(self, a: int) -> tuple[float, float]:
        """Times [s] a crossing bracketed by node ``a`` may take in one solve."""
        return (
            max(a - WINDOW_BACK * self.m, 1) * self.h,
            (a + 1 + WINDOW_AHEAD * self.m) * self.h,
        )

    def steps(self) -> tuple[np.ndarray, np.ndarray, list[str]]:
        """Step lengths (n,), sample flags (n,) and the kind of each node 1..n (n,)."""
        n = self.n_samples * self.m
        h = np.full(n, self.h)
        flag = np.zeros(n)
        flag[:: self.m] = 1.0
        back, ahead = WINDOW_BACK * self.m, WINDOW_AHEAD * self.m
        peak = self.a90 + 1 + ahead + round(self.peak_span / self.h)
        kinds = []
        for i in range(1, n + 1):
            if i < self.a10 - back:
                kinds.append("before10")
            elif i <= self.a10 + 1 + ahead:
                kinds.append("window")
            elif i < self.a90 - back:
                kinds.append("before90")
            elif i <= self.a90 + 1 + ahead:
                kinds.append("window")
            elif i <= peak:
                kinds.append("peak")
            else:
                kinds.append("tail")
        return h, flag, kinds


def mesh_for(ts: float, t_final: float, h_max: float, t10: float, t90: float) -> SampledMesh:
    n = round(t_final / ts)
    m = max(1, math.ceil(ts / h_max - 1e-9))
    h = ts / m
    a10 = min(max(int(t10 // h), 1), n * m - 8 * m)
    a90 = min(max(int(t90 // h), a10 + 2 * WINDOW_AHEAD * m + 3), n * m - 4 * m)
    return SampledMesh(ts, n, m, a10, a90)
