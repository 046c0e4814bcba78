"""The loop a user builds: the PD law sampled, delayed, converted and noisy, on the exact plant.

An `ehopt.model.implementation.Implementation` states the controller; this
module runs it against the exact servo (`ehopt.sim.plant.SampledPlant`:
stick/slip friction by events, hard saturation, deadband) in the order of
design.md's sampled-loop convention:

- at ``t_k = k*Ts`` the sensors read the load position and speed (the servo
  family's outputs: the rotary servo's load angle and motor speed), plus white
  noise (`noise_realisation`), clipped and rounded by the converters; without a
  speed sensor (``speed_source = "position_difference"``) the speed is the
  difference of two position readings over Ts;
- `PDLaw` filters the speed, computes the family's law (``u = Ka*(Kp*e1 + Kd*e2)``
  for the rotary servo, exactly what the exported C controller computes) and
  saturates it at ``+-u_max``; the output converter rounds it;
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
from ehopt.model.paramset import ParamSet as Params
from ehopt.model.presets import family_of
from ehopt.model.references import Reference
from ehopt.sim.events import SimulationError
from ehopt.sim.plant import SampledPlant
from ehopt.sim.result import SimResult, time_grid

__all__ = ["PDLaw", "measure", "noise_realisation", "output_step", "simulate_sampled"]


class PDLaw:
    """The paper's PD law as one sampled controller: speed filter, law, saturation.

    ``step(ref, position, speed)`` takes the measured load position and speed (the
    rotary servo's load angle [rad] and motor speed [rad/s]; already converted) and
    returns ``(u, u_law)``: the amplifier voltage saturated at ``+-u_max`` and the
    law's value before saturation [V]. ``ref`` is the absolute position reference.
    For the rotary servo the operations and their order are those of the exported C
    (``ehopt_pd_step``):

        y    = y + a*(speed - y)          (a = 1 - exp(-Ts/tau_f); y = speed without filter)
        e1   = Ks*ref - Ks*position
        e2   = -Kt*y
        u    = Ka*(kp*e1 + kd*e2),  then clipped to [-u_max, u_max]

    With ``speed_source = "position_difference"`` the speed fed to the filter is
    ``(position - previous position)/Ts``, the previous reading starting at the
    first one (the servo at rest). The filter state starts at 0.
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
        self.previous: float | None = None  # last position reading (position_difference)
        self.family = family_of(params)
        if self.family.sampled_law is None:
            raise ValueError(f"the {self.family.name} family states no sampled_law")
        self.u_max = float(getattr(params, self.family.saturation))

    def reset(self) -> None:
        """Back to the state after init (filter at 0, no previous reading)."""
        self.filtered = 0.0
        self.previous = None

    def step(self, ref: float, position: float, speed: float) -> tuple[float, float]:
        if self.implementation.differentiates_position:
            before = position if self.previous is None else self.previous
            speed = (position - before) / self.implementation.sample_time_s
            self.previous = position
        if self.alpha == 1.0:
            self.filtered = speed
        else:
            self.filtered = self.filtered + self.alpha * (speed - self.filtered)
        u = self.family.sampled_law(self.params, self.kp, self.kd, ref, position, self.filtered)
        return min(max(u, -self.u_max), self.u_max), u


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
    implementation: Implementation, position: float, speed: float, noise: np.ndarray
) -> tuple[float, float]:
    """What the converters deliver for the true load position and speed (rotary: rad, rad/s)."""
    imp = implementation
    y_position = quantize(position + noise[0], imp.position_step_rad, imp.position_range_rad)
    y_speed = quantize(speed + noise[1], imp.speed_step_rad_s, imp.speed_range_rad_s)
    return y_position, y_speed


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
    x0 : (n,) initial state, SI (default: the family's rest state at its reference origin,
        as `ehopt.sim.closed_loop.simulate`: zero for the rotary servo)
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
    family = family_of(params)
    origin = float(family.reference_origin(params))
    n_x = family.n_states
    x0 = family.rest_state(params, origin) if x0 is None else np.asarray(x0, dtype=float)
    if x0.shape != (n_x,) or not np.all(np.isfinite(x0)):
        raise ValueError(f"x0 = {x0!r} must be {n_x} finite numbers")
    law = PDLaw(params, kp, kd, imp)
    plant = SampledPlant(params, h, x0, rtol=rtol, atol=atol)
    u_max = float(getattr(params, family.saturation))
    out_step = imp.output_step_V(u_max)
    iv = family.friction.speed_state
    line = collections.deque([(0.0, 0.0)] * imp.delay_samples)  # (u at the valve, u_law)
    n_out = len(t)
    xs, modes = np.empty((n_out, n_x)), np.empty(n_out, dtype=int)
    us, u_cmds = np.empty(n_out), np.empty(n_out)
    xs[0], modes[0] = plant.x, plant.mode
    held = (0.0, 0.0)
    wall = time.perf_counter()
    for j in range(n_steps):
        if j % per_sample == 0:
            k = j // per_sample
            y_position, y_speed = measure(imp, plant.position, float(plant.x[iv]), noise[k])
            r = float(reference(j * h))
            u, u_law = law.step(r if origin == 0.0 else origin + r, y_position, y_speed)
            line.append((quantize(u, out_step, u_max), u_law))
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
    position = family.position_of(xs, params)
    check_position_range(family, params, t, position)
    return SimResult(
        t=t,
        x=xs,
        ref=reference(t) if origin == 0.0 else origin + reference(t),
        position=position,
        u=us,
        u_command=u_cmds,
        modes=modes,
        events=tuple(plant.events),
        state_names=family.state_names,
        state_units=family.state_units,
        kp=law.kp,
        kd=law.kd,
        params=params,
        reference=reference,
        form=family.forms[0],
        smoothing=None,
        success=True,
        message="integration successful",
        stats=stats,
        implementation=imp,
        reference_origin=origin,
    )


def check_position_range(family, params: Params, t: np.ndarray, position) -> None:
    """SimulationError naming the first time the load position leaves the family's range."""
    limits = family.limits(params)
    if limits.position is None:
        return
    lo, hi = limits.position
    out = np.flatnonzero((position < lo) | (position > hi))
    if out.size:
        k = int(out[0])
        q = family.position.quantity
        raise SimulationError(
            f"the {q.description or q.name} leaves its range [{lo:g}, {hi:g}] {q.unit} at "
            f"t = {t[k]:.6g} s ({q.name} = {position[k]:.6g} {q.unit}): the reference or the "
            "gains drive the load past its end stop",
            float(t[k - 1] if k else t[k]),
        )
