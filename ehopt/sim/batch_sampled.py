"""Batched fixed-step simulation of the sampled loop: many plants, delays, converters and noise.

The sampled counterpart of `ehopt.sim.batch`: the same exact-friction
fixed-step plant step (`ehopt.sim.batch.plant_step_expr`: exact valve lag,
implicit pressure and speed, Moreau stick/slip projection) now runs under the
controller of an `ehopt.model.implementation.Implementation`. One CasADi
function advances one controller sample ``Ts``:

1. converters: ``q(theta_load + n_theta)``, ``q(omega + n_omega)`` (clip, round half up);
2. `ehopt.sim.sampled.PDLaw`'s law: speed filter, ``u = Ka*(Kp*e1 + Kd*e2)``,
   saturation, then the output converter;
3. the delay line: the valve gets the value of ``delay_samples`` samples ago
   (0 V before the first one arrives) and holds it over ``m`` plant substeps
   of about 0.1 ms (``m = Ts/h``; the angle by the trapezoidal rule), with ``r``
   outputs per sample (``r = Ts/1 ms`` for Ts above 1 ms, else 1).

The scheme is first order: at h = 0.1 ms it underestimates the overshoot of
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

import casadi as ca
import numpy as np

from ehopt.model.implementation import Implementation
from ehopt.model.params import Params
from ehopt.model.references import Reference
from ehopt.model.servo import param_symbols
from ehopt.sim.batch import (
    BatchResult,
    _param_matrix,
    c_compiler,
    compile_function,
    plant_step_expr,
)
from ehopt.sim.sampled import noise_realisation

__all__ = ["SampledBatchSimulator", "sample_layout"]

_N_W = len(Params.names()) + 2  # parameters, kp, kd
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


@lru_cache(maxsize=16)
def _sample_function(reference: Reference, loop: tuple) -> ca.Function:
    """``sample(X[6+d], noise[2], w[18]) -> (X_next, y[r], u_valve)`` for one Ts."""
    ts, d, pos, spd, out_bits, alpha, m, r = loop
    X = ca.SX.sym("X", 6 + d)  # [theta, omega, p_load, q, t, y_filter, line(d)]
    noise = ca.SX.sym("noise", 2)
    w = ca.SX.sym("w", _N_W)
    P = param_symbols(w[: _N_W - 2])
    kp, kd = w[_N_W - 2], w[_N_W - 1]
    s, y_f, line = X[:5], X[5], [X[6 + i] for i in range(d)]
    th = _quantize(s[0] / P["n"] + noise[0], *pos, ideal=pos[0] <= 0)
    om = _quantize(s[1] + noise[1], *spd, ideal=spd[0] <= 0)
    y_f = om if alpha == 1.0 else y_f + alpha * (om - y_f)
    e1 = P["Ks"] * reference.expr(s[4]) - P["Ks"] * th
    e2 = -P["Kt"] * y_f
    u = P["Ka"] * (kp * e1 + kd * e2)
    u = ca.fmin(ca.fmax(u, -P["u_max"]), P["u_max"])
    if out_bits:
        u = _quantize(u, 2 * P["u_max"] / 2**out_bits, P["u_max"])
    if d:
        u_valve, line = line[0], [*line[1:], u]
    else:
        u_valve = u
    h = ts / m
    ys = []
    for k in range(m):
        s = plant_step_expr(s, u_valve, P, h, trapezoidal_angle=True)
        if (k + 1) % (m // r) == 0:
            ys.append(s[0] / P["n"])
    X_next = ca.vertcat(s, y_f, *line)
    return ca.Function("servo_sample_zoh", [X, noise, w], [X_next, ca.vertcat(*ys), u_valve])


@lru_cache(maxsize=16)
def _trajectory(reference: Reference, loop: tuple, n_samples: int, jit: bool) -> ca.Function:
    """``traj(X0, w, noise[2, K]) -> (y[1, K*r + 1], u[1, K], X_final)``."""
    sample = _sample_function(reference, loop)
    if jit:
        sample = compile_function(sample)
    accum = sample.mapaccum("accum_zoh", n_samples)
    d, r = loop[1], loop[7]
    X0 = ca.MX.sym("X0", 6 + d)
    w = ca.MX.sym("w", _N_W)
    noise = ca.MX.sym("noise", 2, n_samples)
    states, ys, us = accum(X0, noise, w)
    P = param_symbols(w[: _N_W - 2])
    y = ca.horzcat(X0[0] / P["n"], ca.reshape(ys, 1, r * n_samples))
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
    reference : load-angle reference shared by the batch
    t_final : end time [s], a multiple of the sample time
    implementation : a sampled `Implementation` (its noise seed seeds the draws)
    threads : CasADi map threads (default ``os.cpu_count()``)
    jit : compile the sample function to C; None (default): when a compiler is found
    """

    def __init__(
        self,
        reference: Reference,
        t_final: float,
        implementation: Implementation,
        *,
        threads: int | None = None,
        jit: bool | None = None,
    ):
        if not implementation.sampled:
            raise ValueError("SampledBatchSimulator needs a sampled implementation")
        ts = implementation.sample_time_s
        n = round(t_final / ts)
        if not math.isfinite(t_final) or n < 1 or abs(n * ts - t_final) > 1e-9 * t_final:
            raise ValueError(f"t_final = {t_final} s must be a positive multiple of Ts = {ts} s")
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
        )
        self.threads = threads or os.cpu_count() or 1
        self.jit = c_compiler() is not None if jit is None else bool(jit)
        self._traj = _trajectory(reference, self.loop, n, self.jit)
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
        params: Params | np.ndarray | list,
        kp: float | np.ndarray,
        kd: float | np.ndarray,
        *,
        draws: np.ndarray | None = None,
        x0: np.ndarray | None = None,
    ) -> BatchResult:
        """Simulate every parameter set / gain pair of the batch.

        Parameters
        ----------
        params : a `Params`, a list of them, or an (n, 16) array (SI, canonical order)
        kp, kd : scalars or (n,) gains, broadcast against the parameter sets
        draws : (n,) noise draw indices (default ``0..n-1``): draw ``i`` sees
            ``noise_realisation(implementation, K, draw=i)``
        x0 : (4,) or (n, 4) initial states (default: at rest at the reference's start)

        Returns
        -------
        BatchResult (``u`` is the value held at the valve at each output time)
        """
        P = _param_matrix(params)
        kp, kd = np.asarray(kp, dtype=float), np.asarray(kd, dtype=float)
        n = max(P.shape[0], kp.size, kd.size)
        P = np.broadcast_to(P, (n, P.shape[1]))
        kp, kd = np.broadcast_to(kp.ravel(), (n,)), np.broadcast_to(kd.ravel(), (n,))
        if not (np.all(np.isfinite(kp)) and np.all(np.isfinite(kd))):
            raise ValueError("kp, kd must be finite")
        if np.any(kp < 0) or np.any(kd < 0):
            raise ValueError("kp, kd must be >= 0")
        draws = np.arange(n) if draws is None else np.asarray(draws, dtype=int).ravel()
        if draws.shape != (n,):
            raise ValueError(f"draws must have {n} entries, got {draws.shape}")
        if x0 is None:
            X0 = np.zeros((n, 4))
            X0[:, 0] = self.reference.initial * P[:, 12]  # theta = n * theta_load
        else:
            X0 = np.broadcast_to(np.asarray(x0, dtype=float), (n, 4))
        d = self.implementation.delay_samples
        S0 = np.column_stack([X0, np.zeros((n, 2 + d))]).T  # time, filter, line start at 0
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
        success = np.all(np.isfinite(y), axis=1) & np.all(np.isfinite(u), axis=1)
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
        return BatchResult(self.t, y, u, xf[1] == 0, success, self.reference, stats)
