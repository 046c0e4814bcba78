"""Closed loops of a sampled controller on the exact plant: the run, its metrics, its cost.

`run_closed_loop` drives any controller with ``reset(x0, t0)`` and ``step(t, y)``
(`ehopt.mpc.controller.NMPC`, `SampledPD`, `ehopt.mpc.measured.MeasuredNMPC`) against a
`SampledPlant` (the exact model: stiction, hard saturation, deadband), never against the
prediction model, with the computation delay and the rig's converters and noise
(``sensor``, ``output``) a study asks for. References are relative to the family's
reference origin (rotary: 0; cylinder: x0); positions and metrics are absolute.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from ehopt.model.paramset import ParamSet as Params
from ehopt.model.presets import family_of
from ehopt.model.references import Reference
from ehopt.mpc.config import OCPConfig
from ehopt.mpc.prediction import load_rows, scale_of, trim
from ehopt.sim.metrics import step_metrics, tracking_metrics
from ehopt.sim.plant import SampledPlant
from ehopt.sim.sampled import check_position_range

__all__ = [
    "ClosedLoopResult",
    "absolute",
    "closed_loop_cost",
    "reference_origin",
    "reference_rate",
    "run_closed_loop",
]


def reference_rate(reference: Reference, t: np.ndarray, dt: float) -> np.ndarray:
    """d/dt of the load-angle reference [rad/s] at times ``t`` (0 across a step's jump)."""
    t = np.asarray(t, dtype=float)
    kind = reference.kind
    if kind == "step":
        return np.zeros_like(t)
    if kind == "sine":
        w = 2 * np.pi * reference.frequency_hz
        return reference.amplitude * w * np.cos(w * t)
    if kind == "ramp":
        return np.where(t >= reference.t_start, reference.amplitude, 0.0)
    h = 0.5 * dt
    return (reference(t + h) - reference(t - h)) / (2 * h)


def reference_origin(params: Params) -> float:
    """Absolute load position of reference 0 (rotary: 0; cylinder: x0)."""
    return float(family_of(params).reference_origin(params))


def absolute(reference_value, origin: float):
    """A reference value made absolute (untouched when the origin is 0)."""
    return reference_value if origin == 0.0 else reference_value + origin


@dataclass(frozen=True)
class ClosedLoopResult:
    """A sampled-data closed loop on the exact plant.

    Attributes
    ----------
    t : (K+1,) sample times [s]
    x : (K+1, n) plant states, SI units
    position : (K+1,) load position [rad or m, absolute]
    ref : (K+1,) reference [rad or m, absolute]
    u : (K,) command held over ``[t_k, t_k+1)`` [V]
    solve_times_s : (K,) controller wall time per sample [s]
    cpu_times_s : (K,) controller thread CPU time per sample [s]
    deadline_misses, failures, fallbacks : counts over the K samples
    statuses : distinct solver statuses with their counts
    metrics : step (if a step reference) and tracking metrics, effort, solve-time percentiles
    controller : controller name; reference: the reference tracked
    success : the loop ran to t_final
    """

    t: np.ndarray
    x: np.ndarray
    position: np.ndarray
    ref: np.ndarray
    u: np.ndarray
    solve_times_s: np.ndarray
    cpu_times_s: np.ndarray
    deadline_misses: int
    failures: int
    fallbacks: int
    statuses: dict
    metrics: dict
    controller: str
    reference: Reference
    success: bool
    message: str


def run_closed_loop(
    controller,
    plant: SampledPlant,
    reference: Reference,
    t_final: float,
    *,
    delay_samples: int = 0,
    sensor: Callable[[int, np.ndarray], np.ndarray] | None = None,
    output: Callable[[float], float] | None = None,
) -> ClosedLoopResult:
    """Run ``controller`` against the exact ``plant`` from its current state to ``t_final``.

    Parameters
    ----------
    controller : `NMPC`, `SampledPD` or anything with ``reset(x0, t0)`` and ``step(t, x)``
    plant : exact sampled plant; its ``dt`` must equal the controller's
    reference : the reference the controller tracks (used for the metrics here)
    t_final : end time [s], a multiple of the sample time
    delay_samples : computation delay d [samples]: the command computed at t_k is held
        over [t_(k+d), t_(k+d+1)); the valve gets 0 V until the first one arrives
    sensor : ``sensor(k, x) -> y``, what the controller reads at sample k from the true
        state x (default: x itself, the full state; `ehopt.mpc.measured.rig_sensor`:
        the rig's converters and noise)
    output : ``output(u) -> u``, the output converter between the controller and the
        delay line (default: none)

    Raises
    ------
    ValueError for mismatched sample times; `SimulationError` if the plant fails or the
    load leaves the family's position range (naming the first time).
    """
    dt = plant.dt
    ctrl_dt = getattr(controller, "dt", dt)
    if abs(ctrl_dt - dt) > 1e-12 * dt:
        raise ValueError(f"controller dt = {ctrl_dt} s differs from plant dt = {dt} s")
    K = round(t_final / dt)
    if K < 1 or abs(K * dt - t_final) > 1e-9 * max(t_final, 1.0):
        raise ValueError(f"t_final = {t_final} s must be a positive multiple of dt = {dt} s")
    if isinstance(delay_samples, bool) or not isinstance(delay_samples, int) or delay_samples < 0:
        raise ValueError(f"delay_samples = {delay_samples!r} must be an integer >= 0")
    in_flight = [0.0] * delay_samples
    family = family_of(plant.params)
    xs = np.empty((K + 1, family.n_states))
    ts = plant.t0 + dt * np.arange(K + 1)
    xs[0] = plant.x
    us, times, cpus = np.empty(K), np.empty(K), np.empty(K)
    misses = failures = fallbacks = 0
    statuses: dict[str, int] = {}
    # a load outside the family's position range (the cylinder's stroke) is an error that
    # names the time, never a result: at the start, before any solve, and over the run
    check_position_range(family, plant.params, ts[:1], family.position_of(xs[:1], plant.params))
    controller.reset(plant.x.copy(), plant.t)
    for k in range(K):
        y = xs[k].copy() if sensor is None else sensor(k, xs[k].copy())
        move = controller.step(float(ts[k]), y)
        in_flight.append(move.u if output is None else output(move.u))
        us[k], times[k], cpus[k] = in_flight.pop(0), move.solve_time_s, move.cpu_time_s
        misses += move.deadline_miss
        failures += move.failed
        fallbacks += move.fallback
        statuses[move.status] = statuses.get(move.status, 0) + 1
        xs[k + 1] = plant.step(us[k]).x
    position = family.position_of(xs, plant.params)
    check_position_range(family, plant.params, ts, position)
    ref = absolute(reference(ts), reference_origin(plant.params))
    metrics = _metrics(ts, position, ref, us, times, cpus, reference, plant.params)
    name = getattr(controller, "name", type(controller).__name__)
    return ClosedLoopResult(
        ts,
        xs,
        position,
        ref,
        us,
        times,
        cpus,
        int(misses),
        int(failures),
        int(fallbacks),
        statuses,
        metrics,
        name,
        reference,
        True,
        "ran to t_final",
    )


def _percentiles_ms(seconds) -> dict:
    ms = 1e3 * np.asarray(seconds)
    return {
        "p50": float(np.percentile(ms, 50)),
        "p99": float(np.percentile(ms, 99)),
        "max": float(np.max(ms)),
        "mean": float(np.mean(ms)),
    }


def _metrics(t, y, ref, u, solve_times, cpu_times, reference: Reference, params: Params) -> dict:
    dt = t[1] - t[0]
    u_max = getattr(params, family_of(params).saturation)
    u_sat = np.clip(u, -u_max, u_max)
    out: dict = {"tracking": tracking_metrics(t, ref, y).to_dict()}
    if reference.kind == "step":
        origin = reference_origin(params)
        out["step"] = step_metrics(
            t,
            y,
            absolute(reference.target, origin),
            y_start=absolute(reference.initial, origin),
            t_step=reference.t_start,
        ).to_dict()
    out["effort_v2s"] = float(np.sum(u_sat**2) * dt)  # integral of u^2 (ZOH) [V^2 s]
    out["mean_abs_u_v"] = float(np.mean(np.abs(u_sat)))
    out["solve_time_ms"] = _percentiles_ms(solve_times)  # wall clock
    out["cpu_time_ms"] = _percentiles_ms(cpu_times)  # computing thread's CPU time
    return out


def closed_loop_cost(result: ClosedLoopResult, params: Params, config: OCPConfig) -> float:
    """The NMPC stage cost summed along a closed-loop run (one scale to compare controllers).

    ``sum_k w_theta e_theta^2 + w_omega e_omega^2 + w_u (u - u_ss)^2 + w_du du^2`` over
    the K samples, with the same weights, references and steady inputs as the NMPC.
    """
    w = config.weights
    t = result.t[:-1]
    dt = float(result.t[1] - result.t[0])
    r_dot = reference_rate(result.reference, t, dt)
    zref, uref = trim(params, r_dot)
    iv = load_rows(params)[1]
    e_th = result.position[:-1] - result.ref[:-1]
    e_w = result.x[:-1, iv] / scale_of(params)[iv] - zref[iv]
    u = result.u
    du = np.diff(np.concatenate([[0.0], u]))
    return float(
        np.sum(w.theta * e_th**2 + w.omega * e_w**2 + w.u * (u - uref) ** 2 + w.du * du**2)
    )
