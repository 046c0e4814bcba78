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

import time
from collections.abc import Callable

import numpy as np

from ehopt.model.implementation import Implementation, quantize
from ehopt.model.params import Params
from ehopt.model.references import Reference
from ehopt.mpc.controller import NMPC, ControlMove, MPCConfig
from ehopt.mpc.estimator import EKF, EstimatorConfig, measurement_sigma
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


def estimator_config(implementation: Implementation, **changes) -> EstimatorConfig:
    """`EstimatorConfig` whose measurement noise is ``implementation``'s (noise + rounding)."""
    pos, spd = measurement_sigma(implementation)
    return EstimatorConfig(**{"position_sigma_rad": pos, "speed_sigma_rad_s": spd, **changes})


def rig_sensor(
    implementation: Implementation,
    params: Params,
    n_samples: int,
    draw: int | None = None,
    *,
    pressure_sigma_pa: float | None = None,
) -> Callable[[int, np.ndarray], np.ndarray]:
    """``sensor(k, x) -> y``: load angle [rad] and motor speed [rad/s] as the converters read them.

    The noise is ``noise_realisation(implementation, n_samples, draw)``; with
    ``pressure_sigma_pa`` a load-pressure reading [Pa] with that white noise (seeded
    apart from the angle and speed noise) is appended.
    """
    noise = noise_realisation(implementation, n_samples, draw)
    p_noise = None
    if pressure_sigma_pa is not None:
        seed = [implementation.noise_seed, 1 if draw is None else draw, 7]
        p_noise = np.random.default_rng(seed).standard_normal(n_samples) * pressure_sigma_pa

    def sensor(k: int, x: np.ndarray) -> np.ndarray:
        y_theta, y_omega = measure(implementation, x[0] / params.n, float(x[1]), noise[k])
        if p_noise is None:
            return np.array([y_theta, y_omega])
        return np.array([y_theta, y_omega, x[2] + p_noise[k]])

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
        """Cold start; the filter starts from its first measurement (or ``xi0`` (5,), scaled)."""
        self.nmpc.reset(np.zeros(4) if x0 is None else x0, t0)
        self.ekf.reset(xi0)
        self._line = [0.0] * self.delay  # commands computed, not yet at the valve
        self.estimates = []

    def step(self, t: float, y: np.ndarray) -> ControlMove:
        """Measurement ``y`` [rad, rad/s(, Pa)] at ``t`` [s] -> the command [V] for the valve."""
        start, cpu = time.perf_counter(), time.thread_time()
        xi = self.ekf.correct(y)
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
