"""Choices of the NMPC problem: cost weights, horizon, discretisation, constraints, terminal set.

`OCPConfig` validates every choice on construction; `ehopt.mpc.prediction`
builds the prediction model from it and `ehopt.mpc.ocp` the problems.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ehopt.model.family import Smoothing
from ehopt.model.presets import FAMILIES

__all__ = ["INTEGRATORS", "OCPConfig", "Weights"]

INTEGRATORS = ("ros2", "rk4")


@dataclass(frozen=True)
class Weights:
    """Stage and terminal weights of the least-squares NMPC cost.

    Attributes
    ----------
    theta : on the load-position error (rotary: theta_load - r) [1/position unit^2]
    omega : on the scaled speed error of the moving part (rotary: (omega - n dr/dt) /
        100 rad/s; the family's speed state over its scale) [1]
    u : on the input deviation from its steady-state value [1/V^2]
    du : on the input increment u_k - u_{k-1} [1/V^2]
    rho : exact-penalty weight on the overshoot slack (soft constraints) [1/rad]
    """

    theta: float = 2e4
    omega: float = 1.0
    u: float = 1.0
    du: float = 1.0
    rho: float = 1e6

    def __post_init__(self) -> None:
        for name, value in vars(self).items():
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"Weights.{name} = {value} must be finite and >= 0")
        if self.theta <= 0 or self.u + self.du <= 0:
            raise ValueError(
                f"Weights.theta = {self.theta} must be > 0 and u + du = {self.u + self.du} > 0"
            )


@dataclass(frozen=True)
class OCPConfig:
    """Discretisation and constraint choices of the NMPC problem.

    Attributes
    ----------
    dt : sample time Ts [s] (the plant's zero-order hold)
    horizon : number N of shooting intervals
    integrator : ``"ros2"`` (L-stable Rosenbrock, default) or ``"rk4"``
    substeps : integrator steps per interval (default: ros2 1 per ms, rk4 8 per ms)
    smoothing : widths of the smooth prediction model
    weights : cost weights
    constraints : ``"soft"`` (exact L-infinity penalty) or ``"hard"``
    tail_time : length of the terminal brake tail [s] (0: no terminal set)
    tail_steps : number of tail points (geometric grid from Ts)
    tail_model : ``((name, factor), ...)`` parameter changes of the model used for the
        brake tail only: a robust terminal set that assumes weaker braking than the
        nominal model (e.g. ``(("Le", 1.3), ("Tc", 0.7))``, names of a family's
        table); empty = nominal
    lead_time : the no-overshoot rows constrain ``position + lead_time*load_speed``
        [s] (default 2 Ts): a back-off proportional to the speed towards the
        reference, zero at rest (so no final error), that absorbs the one-sample
        lag of the real-time iteration when it rides the constraint while braking
    backoff_rad : constant back-off b [rad] of the no-overshoot rows: they keep
        the position at least b on the near side of a step's reference (0: none); an NMPC
        fed by an estimator sizes it from the estimate's position uncertainty at rest
    tail_lead_time : the brake tail's stopping points must stay ``tail_lead_time *
        omega_load(z_N)`` [s] on the near side of the reference: a back-off of the
        predicted stopping point proportional to the speed at the end of the horizon,
        zero at rest (so no final error), sized for the estimation error and model
        mismatch of the measured-output NMPC (0: none)
    terminal_scale : the terminal cost: None (default) the discrete-time LQR cost-to-go of
        the model linearised at rest; a number c > 0: ``c`` times the stage weight (for
        a servo whose LQR cost-to-go is ill-conditioned at rest, such as the cylinder's,
        whose pressure level is uncontrollable at null and couples into it)
    bound_unit : the no-overshoot rows and their slack are in this unit [load position
        unit] (1: rad or m as the family's; the cylinder's mm rows, 1e-3 m, keep the QP's
        constraint rows near 1 per V); ``rho`` is per bound unit
    """

    dt: float = 2e-3
    horizon: int = 20
    integrator: str = "ros2"
    substeps: int | None = None
    smoothing: Smoothing = field(default_factory=Smoothing)
    weights: Weights = field(default_factory=Weights)
    constraints: str = "soft"
    tail_time: float = 0.25
    tail_steps: int = 24
    tail_model: tuple[tuple[str, float], ...] = ()
    lead_time: float | None = None
    backoff_rad: float = 0.0
    tail_lead_time: float = 0.0
    terminal_scale: float | None = None
    bound_unit: float = 1.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.dt) and 1e-4 <= self.dt <= 0.05):
            raise ValueError(f"dt = {self.dt} s must lie in [1e-4, 0.05] s")
        if isinstance(self.horizon, bool) or not isinstance(self.horizon, int):
            raise ValueError(f"horizon = {self.horizon!r} must be an integer")
        if not 2 <= self.horizon <= 400:
            raise ValueError(f"horizon = {self.horizon} must lie in 2..400")
        if self.integrator not in INTEGRATORS:
            raise ValueError(f"integrator = {self.integrator!r} must be one of {INTEGRATORS}")
        if self.substeps is not None and not (
            isinstance(self.substeps, int) and 1 <= self.substeps <= 200
        ):
            raise ValueError(f"substeps = {self.substeps!r} must be an integer in 1..200")
        if self.constraints not in ("soft", "hard"):
            raise ValueError(f"constraints = {self.constraints!r} must be 'soft' or 'hard'")
        if not (math.isfinite(self.tail_time) and 0 <= self.tail_time <= 5):
            raise ValueError(f"tail_time = {self.tail_time} s must lie in [0, 5] s")
        for item in self.tail_model:
            if not (
                isinstance(item, tuple)
                and len(item) == 2
                and any(item[0] in f.params_type.names() for f in FAMILIES.values())
                and isinstance(item[1], (int, float))
                and math.isfinite(item[1])
                and item[1] > 0
            ):
                raise ValueError(
                    f"tail_model entry {item!r} must be (parameter name, positive factor)"
                )
        if self.lead_time is not None and not (
            math.isfinite(self.lead_time) and 0 <= self.lead_time <= 1
        ):
            raise ValueError(f"lead_time = {self.lead_time} s must lie in [0, 1] s")
        if not (math.isfinite(self.backoff_rad) and 0 <= self.backoff_rad <= 0.05):
            raise ValueError(f"backoff_rad = {self.backoff_rad} rad must lie in [0, 0.05] rad")
        if not (math.isfinite(self.tail_lead_time) and 0 <= self.tail_lead_time <= 1):
            raise ValueError(f"tail_lead_time = {self.tail_lead_time} s must lie in [0, 1] s")
        if not (math.isfinite(self.bound_unit) and 0 < self.bound_unit <= 1e3):
            raise ValueError(f"bound_unit = {self.bound_unit} must lie in (0, 1e3]")
        c = self.terminal_scale
        if c is not None and not (isinstance(c, (int, float)) and math.isfinite(c) and c > 0):
            raise ValueError(f"terminal_scale = {c!r} must be None or a positive number")
        if not (isinstance(self.tail_steps, int) and 1 <= self.tail_steps <= 100):
            raise ValueError(f"tail_steps = {self.tail_steps!r} must be an integer in 1..100")

    @property
    def n_substeps(self) -> int:
        """Integrator steps per interval actually used."""
        if self.substeps is not None:
            return self.substeps
        per_ms = 1 if self.integrator == "ros2" else 8
        return max(1, math.ceil(self.dt * 1e3 * per_ms - 1e-9))

    @property
    def lead(self) -> float:
        """Lead time of the no-overshoot rows actually used [s]."""
        return 2 * self.dt if self.lead_time is None else self.lead_time

    @property
    def tail_grid(self) -> np.ndarray:
        """Step lengths [s] of the brake tail: geometric from Ts, summing to tail_time."""
        if self.tail_time <= 0:
            return np.zeros(0)
        m = self.tail_steps
        ratio = _geometric_ratio(self.dt, self.tail_time, m)
        return self.dt * ratio ** np.arange(m) * (self.tail_time / (self.dt * _gsum(ratio, m)))


def _gsum(ratio: float, m: int) -> float:
    return float(m) if abs(ratio - 1) < 1e-12 else (ratio**m - 1) / (ratio - 1)


def _geometric_ratio(h0: float, total: float, m: int) -> float:
    """Ratio q >= 1 with h0 * (1 + q + ... + q^(m-1)) = total (q = 1 if h0*m >= total)."""
    if h0 * m >= total:
        return 1.0
    lo, hi = 1.0, 10.0
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if h0 * _gsum(mid, m) > total:
            hi = mid
        else:
            lo = mid
    return 0.5 * (lo + hi)
