"""Batched fixed-step simulation of the sampled loop: many plants, delays, converters and noise.

The sampled counterpart of `ehopt.sim.batch`, for any servo family: the same
fixed-step exact-friction plant step (the family's own, `Family.fixed_step`, the
rotary servo's exact valve lag, implicit pressure and speed and Moreau stick/slip
projection; or the generic linearly implicit Moreau step of `ehopt.sim.batch`) now
runs under the controller of an `ehopt.model.implementation.Implementation`. One
CasADi function advances one controller sample ``Ts``:

1. converters: ``q(position + n_position)``, ``q(speed + n_speed)`` of the family's
   outputs (clip, round half up; rotary: load angle and motor speed); without a speed
   sensor (``speed_source = "position_difference"``) the speed is the difference of
   two position readings over Ts (0 at the first sample);
2. `ehopt.sim.sampled.PDLaw`'s law: speed filter, the family's sampled law
   (`Family.sampled_law`; rotary ``u = Ka*(Kp*e1 + Kd*e2)``) against the absolute
   reference (the family's origin plus the reference), saturation, then the output
   converter;
3. the delay line: the valve gets the value of ``delay_samples`` samples ago
   (0 V before the first one arrives) and holds it over ``m`` plant substeps
   of about 0.1 ms (``m = Ts/h``; the position by the trapezoidal rule), with ``r``
   outputs per sample (``r = Ts/1 ms`` for Ts above 1 ms, else 1).

The rotary scheme is first order: at h = 0.1 ms it underestimates the overshoot of
the main job's sampled designs by about 0.05 % of the step against the
event-driven `ehopt.sim.sampled.simulate_sampled` (0.1 % with the implicit
angle update of `ehopt.sim.batch`); a certification corrects for it with the
difference measured on its worst draws (`ehopt.tuning.deployable`).

It is accumulated over the record (``mapaccum``, the sensor noise of each
sample as a mapped input) and mapped over the batch on every core, compiled to
C when a compiler is found. The noise of draw ``i`` is
`ehopt.sim.sampled.noise_realisation` with ``draw=i``, so a batch run and the
event-driven `ehopt.sim.sampled.simulate_sampled` see the same noise.
"""

from __future__ import annotations

import math
import os
import time
from functools import lru_cache
from types import SimpleNamespace

import casadi as ca
import numpy as np

from ehopt.cache import c_compiler
from ehopt.model.families import ROTARY
from ehopt.model.family import Family
from ehopt.model.implementation import Implementation
from ehopt.model.paramset import ParamSet
from ehopt.model.references import Reference
from ehopt.sim.batch import (
    BatchResult,
    _broadcast,
    _plant_step,
    _success,
    compile_function,
    initial_states,
    param_matrix,
)
from ehopt.sim.closed_loop import absolute_reference
from ehopt.sim.sampled import noise_realisation

__all__ = ["SampledBatchSimulator", "sample_layout"]

H_TARGET = 1e-4  # [s] plant substep, as the analog batch scheme (convergence: tests)
OUTPUT_STEP = 1e-3  # [s] outputs at least this often


def sample_layout(ts: float) -> tuple[int, int]:
    """``(m, r)``: plant substeps and outputs per controller sample of length ``ts`` [s]."""
    r = max(1, round(ts / OUTPUT_STEP))
    m = r * max(1, round(ts / (r * H_TARGET)))
    return m, r


def _quantize(x, step, full_scale, ideal: bool = False):
    """Clip to +-full_scale and round half up to a multiple of ``step`` (as `quantize`)."""
    v = ca.fmin(ca.fmax(x, -full_scale), full_scale)
    return v if ideal else step * ca.floor(v / step + 0.5)


def _n_extra(loop: tuple) -> int:
    """Controller states after the plant's and time: filter, delay line, difference."""
    d, differences = loop[1], loop[8]
    return 1 + d + (2 if differences else 0)


def _controller_function(family: Family, reference: Reference, loop: tuple) -> ca.Function:
    """``ctrl(X, noise[2], w) -> (controller states next, u_valve)`` at a sample's start."""
    ts, d, pos, spd, out_bits, alpha, m, r, differences = loop
    n, n_p = family.n_states, len(family.params_type.names())
    X = ca.SX.sym("X", n + 1 + _n_extra(loop))
    noise = ca.SX.sym("noise", 2)
    w = ca.SX.sym("w", n_p + 2)
    P = family.symbols(w[:n_p])
    kp, kd = w[n_p], w[n_p + 1]
    s, y_f, line = X[: n + 1], X[n + 1], [X[n + 2 + i] for i in range(d)]
    th = _quantize(family.position_of(s, P) + noise[0], *pos, ideal=pos[0] <= 0)
    extra = []
    if differences:
        before, started = X[n + 2 + d], X[n + 3 + d]
        om = ca.if_else(started > 0, (th - before) / ts, 0.0)
        extra = [th, ca.SX(1.0)]
    else:
        om = _quantize(family.speed_of(s, P) + noise[1], *spd, ideal=spd[0] <= 0)
    y_f = om if alpha == 1.0 else y_f + alpha * (om - y_f)
    u = family.sampled_law(
        SimpleNamespace(**P), kp, kd, absolute_reference(family, P, reference.expr(s[n])), th, y_f
    )
    u_max = P[family.saturation]
    u = ca.fmin(ca.fmax(u, -u_max), u_max)
    if out_bits:
        u = _quantize(u, 2 * u_max / 2**out_bits, u_max)
    if d:
        u_valve, line = line[0], [*line[1:], u]
    else:
        u_valve = u
    return X, noise, w, P, s, ca.vertcat(y_f, *line, *extra), u_valve


@lru_cache(maxsize=16)
def _sample_function(reference: Reference, loop: tuple, family: Family = ROTARY) -> ca.Function:
    """``sample(X[n+2+d(+2)], noise[2], w[n_p+2]) -> (X_next, y[r], u_valve)`` for one Ts."""
    if family.sampled_law is None:
        raise ValueError(f"the {family.name} family states no sampled_law")
    ts, m, r = loop[0], loop[6], loop[7]
    n, n_p = family.n_states, len(family.params_type.names())
    X, noise, w, P, s, ctrl, u_valve = _controller_function(family, reference, loop)
    h = ts / m
    if family.fixed_step is not None:
        # the family's own step, unrolled into one SX expression (the rotary servo's
        # generated C is what it always was)
        ys = []
        for k in range(m):
            s = _plant_step(family, s, u_valve, P, w[:n_p], h, True)
            if (k + 1) % (m // r) == 0:
                ys.append(family.position_of(s, P))
        return ca.Function(
            "servo_sample_zoh", [X, noise, w], [ca.vertcat(s, ctrl), ca.vertcat(*ys), u_valve]
        )
    # the generic step folded over the m/r substeps between two outputs (a loop in C)
    ss, us, ws = ca.SX.sym("s", n + 1), ca.SX.sym("u"), ca.SX.sym("w", n_p + 2)
    step = _plant_step(family, ss, us, family.symbols(ws[:n_p]), ws[:n_p], h)
    sub = ca.Function("plant_step", [ss, us, ws], [step])
    chunk = sub.fold(m // r)
    control = ca.Function("control", [X, noise, w], [s, ctrl, u_valve])
    Xm, noisem, wm = ca.MX.sym("X", X.numel()), ca.MX.sym("noise", 2), ca.MX.sym("w", n_p + 2)
    sm, ctrlm, um = control(Xm, noisem, wm)
    pos = ca.Function("position", [ss, ws], [family.position_of(ss, family.symbols(ws[:n_p]))])
    ys = []
    for _ in range(r):
        sm = chunk(sm, um, wm)
        ys.append(pos(sm, wm))
    return ca.Function(
        "servo_sample_zoh", [Xm, noisem, wm], [ca.vertcat(sm, ctrlm), ca.vertcat(*ys), um]
    )


@lru_cache(maxsize=16)
def _trajectory(
    reference: Reference, loop: tuple, n_samples: int, jit: bool, family: Family = ROTARY
) -> ca.Function:
    """``traj(X0, w, noise[2, K]) -> (y[1, K*r + 1], u[1, K], X_final)``."""
    sample = _sample_function(reference, loop, family)
    if jit:
        sample = compile_function(sample)
    accum = sample.mapaccum("accum_zoh", n_samples)
    r = loop[7]
    n, n_p = family.n_states, len(family.params_type.names())
    X0 = ca.MX.sym("X0", n + 1 + _n_extra(loop))
    w = ca.MX.sym("w", n_p + 2)
    noise = ca.MX.sym("noise", 2, n_samples)
    states, ys, us = accum(X0, noise, w)
    P = family.symbols(w[:n_p])
    y = ca.horzcat(family.position_of(X0, P), ca.reshape(ys, 1, r * n_samples))
    return ca.Function(
        "trajectory_zoh",
        [X0, w, noise],
        [y, us, states[:, -1]],
        ["X0", "w", "noise"],
        ["y", "u", "Xf"],
    )


class SampledBatchSimulator:
    """Fixed-step exact-friction simulator of the sampled loop for batches of plants.

    Parameters
    ----------
    reference : position reference shared by the batch, relative to the family's origin
    t_final : end time [s], a multiple of the sample time
    implementation : a sampled `Implementation` (its noise seed seeds the draws)
    threads : CasADi map threads (default ``os.cpu_count()``)
    jit : compile the sample function to C; None (default): when a compiler is found
    family : the servo family of every run (default: the rotary servo)
    """

    def __init__(
        self,
        reference: Reference,
        t_final: float,
        implementation: Implementation,
        *,
        threads: int | None = None,
        jit: bool | None = None,
        family: Family | None = None,
    ):
        if not implementation.sampled:
            raise ValueError("SampledBatchSimulator needs a sampled implementation")
        ts = implementation.sample_time_s
        n = round(t_final / ts)
        if not math.isfinite(t_final) or n < 1 or abs(n * ts - t_final) > 1e-9 * t_final:
            raise ValueError(f"t_final = {t_final} s must be a positive multiple of Ts = {ts} s")
        self.family = family or ROTARY
        self.reference, self.implementation = reference, implementation
        self.t_final, self.n_samples = float(t_final), n
        self.m, self.r = sample_layout(ts)
        imp = implementation
        tau = imp.speed_filter_s
        self.loop = (
            ts,
            imp.delay_samples,
            (imp.position_step_rad, imp.position_range_rad),
            (imp.speed_step_rad_s, imp.speed_range_rad_s),
            imp.output_bits,
            1.0 - math.exp(-ts / tau) if tau > 0 else 1.0,
            self.m,
            self.r,
            imp.differentiates_position,
        )
        self.threads = threads or os.cpu_count() or 1
        self.jit = c_compiler() is not None if jit is None else bool(jit)
        self._traj = _trajectory(reference, self.loop, n, self.jit, self.family)
        self._mapped: dict[int, ca.Function] = {}

    @property
    def t(self) -> np.ndarray:
        """Output times (K*r + 1,) [s]."""
        return np.arange(self.n_samples * self.r + 1) * (self.implementation.sample_time_s / self.r)

    def noise(self, draws: np.ndarray) -> np.ndarray:
        """Sensor noise of the given draws, (2, K*n) as the mapped function takes it."""
        K = self.n_samples
        if not self.implementation.noisy:
            return np.zeros((2, K * len(draws)))
        return np.hstack([noise_realisation(self.implementation, K, draw=int(i)).T for i in draws])

    def run(
        self,
        params: ParamSet | np.ndarray | list,
        kp: float | np.ndarray,
        kd: float | np.ndarray,
        *,
        draws: np.ndarray | None = None,
        x0: np.ndarray | None = None,
    ) -> BatchResult:
        """Simulate every parameter set / gain pair of the batch.

        Parameters
        ----------
        params : a parameter set of the simulator's family, a list of them, or an
            (n, n_p) array (SI, the table's order; rotary (n, 16))
        kp, kd : scalars or (n,) gains, broadcast against the parameter sets
        draws : (n,) noise draw indices (default ``0..n-1``): draw ``i`` sees
            ``noise_realisation(implementation, K, draw=i)``
        x0 : (n_x,) or (n, n_x) initial states (default: the family's rest state at its
            origin plus the reference's start)

        Returns
        -------
        BatchResult (``u`` is the value held at the valve at each output time)
        """
        P, kp, kd = _broadcast(param_matrix(params, self.family), kp, kd)
        n = P.shape[0]
        draws = np.arange(n) if draws is None else np.asarray(draws, dtype=int).ravel()
        if draws.shape != (n,):
            raise ValueError(f"draws must have {n} entries, got {draws.shape}")
        X0, origin, limits = initial_states(self.family, P, self.reference.initial, x0)
        extra = _n_extra(self.loop)
        S0 = np.column_stack([X0, np.zeros((n, 1 + extra))]).T  # time, filter, line... at 0
        W = np.column_stack([P, kp, kd]).T
        noise = self.noise(draws)
        if n not in self._mapped:
            self._mapped[n] = self._traj.map(n, "thread", min(self.threads, n))
        wall = time.perf_counter()
        y, u, xf = self._mapped[n](S0, W, noise)
        wall = time.perf_counter() - wall
        K, r = self.n_samples, self.r
        y = np.asarray(y).reshape(n, K * r + 1)
        u_s = np.asarray(u).reshape(n, K)
        u = np.column_stack([np.repeat(u_s, r, axis=1), u_s[:, -1]])
        xf = np.asarray(xf)
        success, left = _success(y, u, limits)
        stats = {
            "simulator": "fixed-step semi-implicit Euler, Moreau stick/slip, sampled controller",
            "controller": self.implementation.describe(),
            "n": n,
            "dt_s": self.implementation.sample_time_s / r,
            "substeps_per_sample": self.m,
            "h_s": self.implementation.sample_time_s / self.m,
            "threads": min(self.threads, n),
            "jit": self.jit,
            "wall_time_s": wall,
            "simulations_per_s": n / wall if wall > 0 else math.inf,
        }
        if self.family.fixed_step is None:
            stats["controller"] = self.implementation.describe(self.family)
            stats["simulator"] = (
                "fixed-step linearly implicit, Moreau stick/slip, sampled controller"
            )
        stuck = xf[self.family.friction.speed_state] == 0
        return BatchResult(self.t, y, u, stuck, success, self.reference, stats, origin, left)
