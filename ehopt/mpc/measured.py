"""The NMPC on the rig's sensors: estimator + real-time iteration, and the rig's sampled loop.

`MeasuredNMPC` is the controller a user can deploy: every sample it takes the
measured load angle and motor speed (optionally a load pressure), corrects
the EKF of `ehopt.mpc.estimator`, hands the estimated state and input
disturbance to the real-time iteration (`ehopt.mpc.controller.NMPC`, which
predicts over the computation delay with the commands in flight), and
predicts the estimate one sample ahead with the command the valve holds over
the coming sample. The whole of it is timed as the sample's computation.

`rig_implementation` states the loop it runs in: the deployable design's
converters and sensor noise (`ehopt.model.implementation`) at the NMPC's
sample time, with one sample of computation delay; `rig_sensor` and
`output_converter` apply it in `ehopt.mpc.controller.run_closed_loop` (the
noise of draw ``draw`` is `ehopt.sim.sampled.noise_realisation`'s, the same the
sampled PD gets for that draw).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable

import numpy as np

from ehopt.model.implementation import Implementation, quantize
from ehopt.model.paramset import ParamSet as Params
from ehopt.model.presets import family_of
from ehopt.model.references import Reference
from ehopt.mpc.controller import NMPC, ControlMove, MPCConfig
from ehopt.mpc.estimator import EKF, EstimatorConfig, measurement_sigma
from ehopt.mpc.prediction import load_rows, mpc_spec
from ehopt.sim.sampled import measure, noise_realisation

__all__ = [
    "MeasuredNMPC",
    "estimator_config",
    "output_converter",
    "rig_implementation",
    "rig_sensor",
]


def rig_implementation(implementation: Implementation, dt: float, delay_samples: int = 1):
    """``implementation``'s converters and noise at sample time ``dt`` [s] with the given delay."""
    return implementation.with_(
        controller="sampled", sample_time_s=float(dt), delay_samples=int(delay_samples)
    )


def estimator_config(
    implementation: Implementation, params: Params | None = None, **changes
) -> EstimatorConfig:
    """`EstimatorConfig` whose measurement noise is ``implementation``'s (noise + rounding).

    ``params``: the servo whose family's sensors (`MPCSpec.sensors`) the filter reads;
    None or a family reading the position and the speed: the rotary rig's two sigmas;
    else ``output_sigma`` per sensor (`sensor_sigmas`).
    """
    pos, spd = measurement_sigma(implementation)
    if params is not None and tuple(mpc_spec(params)[1].sensors) != load_rows(params):
        sig = sensor_sigmas(implementation, params)
        return EstimatorConfig(**{"position_sigma_rad": pos, "output_sigma": sig, **changes})
    return EstimatorConfig(**{"position_sigma_rad": pos, "speed_sigma_rad_s": spd, **changes})


def sensor_sigmas(implementation: Implementation, params: Params) -> tuple[float, ...]:
    """Measurement rms of each of the family's sensors (`MPCSpec.sensors`) [SI]: noise and
    converter rounding (step^2 / 12) in variance, with a floor (1e-6 of the position
    unit, 1e-3 of the speed's, 1 Pa) that keeps the innovation covariance invertible."""
    family, spec = mpc_spec(params)
    ip, iv = load_rows(params)
    pos, spd = measurement_sigma(implementation)
    p_states = family.limits(params).pressure_states
    imp, out = implementation, []
    for i in spec.sensors:
        if i == ip:
            out.append(pos)
        elif i == iv:
            out.append(spd)
        elif i in p_states:
            _require_pressure(imp, family.name)
            p = math.hypot(imp.pressure_noise_rms_pa, imp.pressure_step_pa / math.sqrt(12))
            out.append(max(p, 1.0))
        else:
            raise ValueError(
                f"the {family.name} family's sensor of state {family.state_names[i]!r} has "
                "no converter in Implementation (position, speed and pressures have)"
            )
    return tuple(out)


def _require_pressure(implementation: Implementation, family: str) -> None:
    if not implementation.has_pressure_sensors:
        raise ValueError(
            f"the {family} family's NMPC reads pressures but the implementation states no "
            "pressure transducers (pressure_range_pa = 0)"
        )


def rig_sensor(
    implementation: Implementation,
    params: Params,
    n_samples: int,
    draw: int | None = None,
    *,
    pressure_sigma_pa: float | None = None,
) -> Callable[[int, np.ndarray], np.ndarray]:
    """``sensor(k, x) -> y``: the family's sensors (`MPCSpec.sensors`) as the converters
    read them (rotary: load angle [rad] and motor speed [rad/s]; cylinder: piston
    position [m] and the chamber pressures [Pa]).

    The position and speed noise is ``noise_realisation(implementation, n_samples,
    draw)`` (the sampled PD's of that draw); the pressures get the implementation's
    pressure noise (seeded apart) and converter. With ``pressure_sigma_pa`` (the rotary
    rig's optional load-pressure sensor) a reading [Pa] of the family's first pressure
    state with that white noise is appended.
    """
    family, spec = mpc_spec(params)
    ip, iv = load_rows(params)
    noise = noise_realisation(implementation, n_samples, draw)
    p_states = [i for i in spec.sensors if i in family.limits(params).pressure_states]
    seed = [implementation.noise_seed, 1 if draw is None else draw, 7]
    p_noise = pn = None
    if pressure_sigma_pa is not None:
        p_noise = np.random.default_rng(seed).standard_normal(n_samples) * pressure_sigma_pa
        p_extra = family.limits(params).pressure_states[0]
    if p_states:
        _require_pressure(implementation, family.name)
        sigma = implementation.pressure_noise_rms_pa
        pn = np.random.default_rng(seed).standard_normal((n_samples, len(p_states))) * sigma
        p_step, p_range = implementation.pressure_step_pa, implementation.pressure_range_pa
    other = [i for i in spec.sensors if i not in (ip, iv, *p_states)]
    if other:
        raise ValueError(f"no converter for the {family.name} family's sensor states {other}")

    def sensor(k: int, x: np.ndarray) -> np.ndarray:
        position = family.position_of(x, params)
        y_theta, y_omega = measure(implementation, position, float(x[iv]), noise[k])
        y = []
        for i in spec.sensors:
            if i == ip:
                y.append(y_theta)
            elif i == iv:
                y.append(y_omega)
            else:
                j = p_states.index(i)
                y.append(quantize(float(x[i]) + pn[k, j], p_step, p_range))
        if p_noise is not None:
            y.append(x[p_extra] + p_noise[k])
        return np.array(y)

    return sensor


def output_converter(implementation: Implementation, u_max: float) -> Callable[[float], float]:
    """``u -> u`` rounded by the output converter over ``+-u_max`` [V]."""
    step = implementation.output_step_V(u_max)
    return lambda u: quantize(u, step, u_max)


class MeasuredNMPC:
    """EKF + real-time-iteration NMPC on measured outputs (see the module docstring).

    Parameters
    ----------
    params : prediction-model parameters (nominal; the plant may differ)
    reference : load-angle reference
    config : NMPC options; the solver must be ``"rti"``; ``delay_samples`` is the
        computation delay of the loop (the command reaches the valve that many samples
        after its measurement)
    estimator : EKF noise levels (default `EstimatorConfig()`)
    problems : built OCPs shared between controllers (`NMPC`'s ``problems``; default none)
    """

    def __init__(
        self,
        params: Params,
        reference: Reference,
        config: MPCConfig | None = None,
        estimator: EstimatorConfig | None = None,
        *,
        problems: dict | None = None,
    ):
        config = config or MPCConfig()
        if config.solver != "rti":
            raise ValueError(
                f"solver = {config.solver!r}: the measured-output NMPC runs the real-time "
                "iteration ('rti'), the one with an input-disturbance model"
            )
        self.nmpc = NMPC(params, reference, config, problems=problems)
        self.ekf = EKF(params, config.ocp, estimator, jit=config.jit)
        self.params, self.reference, self.config = params, reference, config
        self.dt, self.N, self.delay = self.nmpc.dt, self.nmpc.N, config.delay_samples
        self.name = "nmpc_measured"
        self.estimates: list[np.ndarray] = []
        self.reset()

    def reset(self, x0: np.ndarray | None = None, t0: float = 0.0, xi0=None) -> None:
        """Cold start; the filter starts from its first measurement (or ``xi0`` (n + 1,),
        scaled)."""
        if x0 is None:
            family = family_of(self.params)
            x0 = family.rest_state(self.params, family.reference_origin(self.params))
        self.nmpc.reset(x0, t0)
        self.ekf.reset(xi0)
        self._line = [0.0] * self.delay  # commands computed, not yet at the valve
        self.estimates = []
        self.resets = 0  # filter restarts after a non-finite estimate

    def step(self, t: float, y: np.ndarray) -> ControlMove:
        """Measurement ``y`` (the family's sensors, SI) at ``t`` [s] -> the command [V]."""
        start, cpu = time.perf_counter(), time.thread_time()
        xi = self.ekf.correct(y)
        if not np.all(np.isfinite(xi)):  # a diverged filter restarts from this measurement
            self.ekf.reset()
            xi = self.ekf.correct(y)
            self.resets += 1
        self.estimates.append(xi)
        move = self.nmpc.step(t, self.ekf.state, self.ekf.disturbance)
        # the valve holds, over [t_k, t_(k+1)), the command computed `delay` samples ago
        if self.delay:
            held = self._line[0]
            self._line = [*self._line[1:], move.u]
        else:
            held = move.u
        self.ekf.predict(held)
        elapsed, cpu = time.perf_counter() - start, time.thread_time() - cpu
        late = (cpu if self.config.deadline_clock == "cpu" else elapsed) > self.config.deadline
        return ControlMove(
            move.u,
            elapsed,
            cpu,
            move.status,
            move.failed,
            move.fallback,
            late or move.deadline_miss,
            move.iterations,
        )
