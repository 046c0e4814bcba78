"""The loop a user builds: the PD law sampled, delayed, converted and noisy, on the exact plant.

An `ehopt.model.implementation.Implementation` states the controller; this
module runs it against the exact servo (`ehopt.sim.plant.SampledPlant`:
stick/slip friction by events, hard saturation, deadband) in the order of
design.md's sampled-loop convention:

- at ``t_k = k*Ts`` the sensors read the load angle and the motor speed, plus
  white noise (`noise_realisation`), clipped and rounded by the converters;
- `PDLaw` filters the speed, computes ``u = Ka*(Kp*e1 + Kd*e2)`` and saturates
  it at ``+-u_max`` (exactly what the exported C controller computes); the
  output converter rounds it;
- the value reaches the valve ``delay_samples`` samples later and is held
  (zero-order hold); until the first one arrives the valve sees 0 V.

The plant advances in steps of ``min(Ts, dt)`` with the friction mode carried
over; outputs are on the grid ``dt`` and `SimResult.u` is the value held at
the valve.
"""

from __future__ import annotations

import collections
import math
import time

import numpy as np

from ehopt.model.implementation import Implementation, quantize
from ehopt.model.params import Params
from ehopt.model.references import Reference
from ehopt.sim.plant import SampledPlant
from ehopt.sim.result import SimResult, time_grid

__all__ = ["PDLaw", "measure", "noise_realisation", "output_step", "simulate_sampled"]


class PDLaw:
    """The paper's PD law as one sampled controller: speed filter, law, saturation.

    ``step(ref, theta_load, omega)`` takes the measured load angle [rad] and motor
    speed [rad/s] (already converted) and returns ``(u, u_law)``: the amplifier
    voltage saturated at ``+-u_max`` and the law's value before saturation [V].
    The operations and their order are those of the exported C (``ehopt_pd_step``):

        y    = y + a*(omega - y)          (a = 1 - exp(-Ts/tau_f); y = omega without filter)
        e1   = Ks*ref - Ks*theta_load
        e2   = -Kt*y
        u    = Ka*(kp*e1 + kd*e2),  then clipped to [-u_max, u_max]

    The filter state starts at 0 (the motor at rest).
    """

    def __init__(self, params: Params, kp: float, kd: float, implementation: Implementation):
        for name, g in (("kp", kp), ("kd", kd)):
            if isinstance(g, bool) or not isinstance(g, (int, float, np.floating)):
                raise ValueError(f"{name} = {g!r} is not a number")
            if not (math.isfinite(g) and g >= 0):
                raise ValueError(f"{name} = {g} must be finite and >= 0")
        self.params, self.kp, self.kd = params, float(kp), float(kd)
        self.implementation = implementation
        tau = implementation.speed_filter_s
        ts = implementation.sample_time_s
        self.alpha = 1.0 - math.exp(-ts / tau) if tau > 0 else 1.0
        self.filtered = 0.0

    def reset(self) -> None:
        """Back to the state after init (filter at 0)."""
        self.filtered = 0.0

    def step(self, ref: float, theta_load: float, omega: float) -> tuple[float, float]:
        p = self.params
        if self.alpha == 1.0:
            self.filtered = omega
        else:
            self.filtered = self.filtered + self.alpha * (omega - self.filtered)
        e1 = p.Ks * ref - p.Ks * theta_load
        e2 = -p.Kt * self.filtered
        u = p.Ka * (self.kp * e1 + self.kd * e2)
        return min(max(u, -p.u_max), p.u_max), u


def noise_realisation(
    implementation: Implementation, n_samples: int, draw: int | None = None
) -> np.ndarray:
    """Sensor noise of one run, (n_samples, 2): load angle [rad] and motor speed [rad/s].

    White and Gaussian with the implementation's rms values; seeded by
    ``noise_seed`` (and ``draw``, so each Monte-Carlo draw has its own realisation
    and the same seed always gives the same noise).
    """
    if n_samples < 0:
        raise ValueError(f"n_samples = {n_samples} must be >= 0")
    seed = [implementation.noise_seed] if draw is None else [implementation.noise_seed, draw]
    sigma = np.array([implementation.position_noise_rms_rad, implementation.speed_noise_rms_rad_s])
    if not np.any(sigma > 0):
        return np.zeros((n_samples, 2))
    return np.random.default_rng(seed).standard_normal((n_samples, 2)) * sigma


def measure(
    implementation: Implementation, theta_load: float, omega: float, noise: np.ndarray
) -> tuple[float, float]:
    """What the converters deliver for the true load angle [rad] and motor speed [rad/s]."""
    imp = implementation
    y_theta = quantize(theta_load + noise[0], imp.position_step_rad, imp.position_range_rad)
    y_omega = quantize(omega + noise[1], imp.speed_step_rad_s, imp.speed_range_rad_s)
    return y_theta, y_omega


def output_step(sample_time_s: float, dt_max: float = 1e-3) -> float:
    """The longest output step [s] at most ``dt_max`` that divides the sample time."""
    return sample_time_s / math.ceil(sample_time_s / dt_max - 1e-9)


def _ratio(a: float, b: float) -> int | None:
    """``a / b`` if it is a whole number (to 1e-9), else None."""
    r = round(a / b)
    return r if r >= 1 and abs(r * b - a) <= 1e-9 * a else None


def simulate_sampled(
    params: Params,
    kp: float,
    kd: float,
    reference: Reference,
    t_final: float,
    implementation: Implementation,
    *,
    dt: float = 1e-3,
    x0: np.ndarray | None = None,
    noise: np.ndarray | None = None,
    rtol: float = 1e-8,
    atol: float = 1e-9,
) -> SimResult:
    """Simulate the sampled PD loop on the exact plant (see the module docstring).

    Parameters
    ----------
    params : plant and controller parameters (SI)
    kp, kd : gains (>= 0)
    reference : load-angle reference, read by the controller at each sample
    t_final : end time [s], a multiple of ``dt`` and of the plant step ``min(Ts, dt)``
    implementation : a sampled `Implementation`
    dt : output sample time [s]; ``Ts/dt`` or ``dt/Ts`` must be a whole number
    x0 : (4,) initial state, SI (default: at rest, zero, as `ehopt.sim.closed_loop.simulate`)
    noise : (samples, 2) sensor noise to use instead of `noise_realisation`
    rtol, atol : CVODES tolerances of the plant

    Returns
    -------
    SimResult (flow form; ``u`` is the voltage held at the valve)

    Raises
    ------
    ValueError for bad arguments; `SimulationError` if the plant integration fails.
    """
    imp = implementation
    if not imp.sampled:
        raise ValueError("simulate_sampled needs a sampled implementation (controller = 'sampled')")
    ts = imp.sample_time_s
    t = time_grid(t_final, dt)
    h = min(ts, dt)
    per_sample, per_output = _ratio(ts, h), _ratio(dt, h)
    if per_sample is None or per_output is None:
        raise ValueError(
            f"sample_time_s = {ts:g} s and dt = {dt:g} s: one must be a whole multiple of the other"
        )
    n_steps = _ratio(t_final, h)
    if n_steps is None:
        raise ValueError(f"t_final = {t_final} s must be a multiple of the plant step {h:g} s")
    n_samples = -(-n_steps // per_sample)  # controller updates, the first at t = 0
    if noise is None:
        noise = noise_realisation(imp, n_samples)
    noise = np.asarray(noise, dtype=float)
    if noise.shape != (n_samples, 2) or not np.all(np.isfinite(noise)):
        raise ValueError(f"noise must be finite with shape ({n_samples}, 2), got {noise.shape}")
    x0 = np.zeros(4) if x0 is None else np.asarray(x0, dtype=float)
    if x0.shape != (4,) or not np.all(np.isfinite(x0)):
        raise ValueError(f"x0 = {x0!r} must be 4 finite numbers")
    law = PDLaw(params, kp, kd, imp)
    plant = SampledPlant(params, h, x0, rtol=rtol, atol=atol)
    out_step = imp.output_step_V(params.u_max)
    line = collections.deque([(0.0, 0.0)] * imp.delay_samples)  # (u at the valve, u_law)
    n_out = len(t)
    xs, modes = np.empty((n_out, 4)), np.empty(n_out, dtype=int)
    us, u_cmds = np.empty(n_out), np.empty(n_out)
    xs[0], modes[0] = plant.x, plant.mode
    held = (0.0, 0.0)
    wall = time.perf_counter()
    for j in range(n_steps):
        if j % per_sample == 0:
            k = j // per_sample
            y_theta, y_omega = measure(imp, plant.theta_load, float(plant.x[1]), noise[k])
            u, u_law = law.step(float(reference(j * h)), y_theta, y_omega)
            line.append((quantize(u, out_step, params.u_max), u_law))
            held = line.popleft()
        if j % per_output == 0:  # u of a row: the value held from its time on
            us[j // per_output], u_cmds[j // per_output] = held
        plant.step(held[0])
        if (j + 1) % per_output == 0:
            xs[(j + 1) // per_output], modes[(j + 1) // per_output] = plant.x, plant.mode
    us[-1], u_cmds[-1] = held  # the last row: the value held up to t_final
    stats = {
        "integrator": "cvodes (BDF), event-driven stick/slip, one call per plant step",
        "controller": imp.describe(),
        "plant_step_s": h,
        "controller_updates": n_samples,
        "friction_events": len(plant.events),
        "rtol": rtol,
        "atol_scaled": atol,
        "wall_time_s": time.perf_counter() - wall,
    }
    return SimResult(
        t=t,
        x=xs,
        ref=reference(t),
        theta_load=xs[:, 0] / params.n,
        u=us,
        u_command=u_cmds,
        modes=modes,
        events=tuple(plant.events),
        state_names=("theta", "omega", "p_load", "q"),
        state_units=("rad", "rad/s", "Pa", "m^3/s"),
        kp=law.kp,
        kd=law.kd,
        params=params,
        reference=reference,
        form="flow",
        smoothing=None,
        success=True,
        message="integration successful",
        stats=stats,
        implementation=imp,
    )
