"""Exact sampled-data plant: the servo under a zero-order-hold valve command.

A digital controller (MPC, sampled PD) holds its output ``u`` constant over a
sample period ``Ts``. `SampledPlant` integrates the EXACT servo model
(stiction by stick/slip events, hard saturation, deadband) over one period at
a time on the event-driven CVODES integrator of `ehopt.sim.hybrid`, with the
run-time vector ``w = [params (16), u]``.

The friction mode is state, not something to re-derive: between samples it
is carried over from the end of the previous period. (`HybridIntegrator.run`
derives the initial mode from ``x0`` instead: slipping with ``sign(omega)``
if ``omega != 0``, stuck or breaking away from the pressure if ``omega == 0``.
That agrees with the carried mode whenever the previous period ended in a
mode, because a stuck motor has ``omega`` exactly 0 and a slipping one ends a
period with ``mode*omega >= 0``; the only disagreement is a slipping motor
that ends a period exactly at a reversal instant, where the carried mode is
the right one. Carrying the mode avoids the question and also saves one
50-sample CVODES block per period that ``run`` integrates for a single
sample.)
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ehopt.model.paramset import ParamSet as Params
from ehopt.model.presets import family_of
from ehopt.sim.hybrid import FrictionEvent, SimulationError
from ehopt.sim.openloop import open_loop_integrator

__all__ = ["SampledPlant", "PlantStep", "SimulationError"]


@dataclass(frozen=True)
class PlantStep:
    """One sample period of the plant.

    Attributes
    ----------
    t : time at the end of the period [s]
    x : (n,) state at the end of the period, SI units (the family's states)
    mode : friction mode at the end of the period (-1, 0 stuck, +1)
    events : stick/slip transitions inside the period
    """

    t: float
    x: np.ndarray
    mode: int
    events: tuple[FrictionEvent, ...]


class SampledPlant:
    """The exact servo of ``params``' family driven by a piecewise-constant voltage ``u``.

    Parameters
    ----------
    params : plant parameters (SI); may differ from a controller's model
    dt : sample period Ts [s]
    x0 : (n,) initial state, SI units (default: the family's rest state at its
        reference origin; zero for the rotary servo)
    rtol, atol : CVODES tolerances (atol on the scaled states)

    Notes
    -----
    ``u`` is the amplifier voltage before saturation [V]: the plant saturates
    it at ``params.u_max`` itself, as the real amplifier does.
    """

    def __init__(
        self,
        params: Params,
        dt: float,
        x0: np.ndarray | None = None,
        *,
        rtol: float = 1e-8,
        atol: float = 1e-9,
    ):
        if not (math.isfinite(dt) and dt > 0):
            raise ValueError(f"dt = {dt} s must be positive and finite")
        self.params = params
        self.family = family_of(params)
        self.dt = float(dt)
        self._integ = open_loop_integrator(float(rtol), float(atol), self.family)
        self._w = np.concatenate([params.to_vector(), [0.0]])
        self.reset(x0)

    def reset(self, x0: np.ndarray | None = None, t0: float = 0.0) -> None:
        """Restart at state ``x0`` (SI, default the rest state) and time ``t0`` [s]."""
        fam, n = self.family, self.family.n_states
        if x0 is None:
            x0 = fam.rest_state(self.params, fam.reference_origin(self.params))
        x0 = np.array(x0, dtype=float)
        if x0.shape != (n,) or not np.all(np.isfinite(x0)):
            raise ValueError(f"x0 = {x0!r} must be {n} finite numbers")
        self.mode = self._integ.initial_mode(x0, self.params)
        if self.mode == 0:
            x0[fam.friction.speed_state] = 0.0
        self.x = x0
        self.t0 = float(t0)
        self.k = 0  # periods done; t = t0 + k*dt without accumulated round-off
        self.events: list[FrictionEvent] = []

    @property
    def t(self) -> float:
        """Current time [s]."""
        return self.t0 + self.k * self.dt

    def step(self, u: float) -> PlantStep:
        """Hold ``u`` [V] for one period, return the state at its end.

        Raises
        ------
        ValueError if ``u`` is not finite; SimulationError if CVODES fails.
        """
        u = float(u)
        if not math.isfinite(u):
            raise ValueError(f"valve command u = {u} is not finite (t = {self.t:.6g} s)")
        self._w[-1] = u
        scale = self._integ.scale
        before = len(self.events)
        # one output interval with every stick/slip event inside it, mode carried over
        t_a, t_b = self.t, self.t0 + (self.k + 1) * self.dt
        z, mode = self._integ._through_sample(
            self.x / scale, t_a, t_b, self.mode, self._w, self.params, self.events
        )
        self.x = np.asarray(z, dtype=float) * scale
        self.mode = int(mode)
        self.k += 1
        return PlantStep(self.t, self.x.copy(), self.mode, tuple(self.events[before:]))

    @property
    def position(self) -> float:
        """Current load position (the family's position output) [rad or m]."""
        return float(self.family.position_of(self.x, self.params))
