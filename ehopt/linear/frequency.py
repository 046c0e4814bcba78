"""Nonlinear frequency response: closed-loop sine sweeps of the exact model.

For each amplitude A and frequency f the exact closed loop (stiction,
saturation, deadband, square-root flow law) is simulated with the reference
``A*sin(2 pi f t)``; after the transient, the first harmonic of the load angle
(and of the amplifier voltage) is found by Fourier projection over whole
periods. Gain and phase against the reference are the describing-function
analogue of a measured Bode diagram (the paper's Fig. 2 is one): where they
depend on A, friction (small A), deadband or saturation (large A) make the
linear model wrong.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from ehopt.model.families.rotary_params import Params
from ehopt.model.references import sine
from ehopt.sim.closed_loop import simulate


def first_harmonic(t: np.ndarray, y: np.ndarray, frequency_hz: float) -> complex:
    """Complex amplitude c of the first harmonic, ``y ~ Re(c*exp(j w t))`` + others.

    Parameters
    ----------
    t : (N,) uniform samples [s] spanning a whole number of periods plus one
        sample (the last equals the first of the next period and is dropped)
    y : (N,) signal
    frequency_hz : fundamental frequency [Hz]

    Returns
    -------
    complex amplitude (|c| is the amplitude, angle(c) the phase of a cosine);
    for ``y = a*sin(w t + phi)``: ``c = a*exp(j(phi - pi/2))``.
    """
    t, y = np.asarray(t, float)[:-1], np.asarray(y, float)[:-1]
    w = 2 * math.pi * frequency_hz
    periods = (len(t)) * (t[1] - t[0]) * frequency_hz
    if abs(periods - round(periods)) > 1e-6 or round(periods) < 1:
        raise ValueError(f"samples span {periods:.6g} periods; need a whole number >= 1")
    return complex(2 * np.mean(y * np.exp(-1j * w * t)))


@dataclass(frozen=True)
class SineSweep:
    """First-harmonic closed-loop response over amplitudes x frequencies.

    Attributes
    ----------
    kp, kd : controller gains
    amplitudes_rad : (na,) reference amplitudes [rad, load angle]
    frequencies_hz : (nf,)
    gain : (na, nf) |theta_load_1 / ref_1|
    phase_deg : (na, nf) arg(theta_load_1 / ref_1), unwrapped along frequency
    u_amplitude_v : (na, nf) first-harmonic amplitude of the amplifier voltage
        after saturation [V]
    distortion : (na, nf) rms of what the first harmonic (and mean) leave of
        theta_load, relative to the rms of theta_load's oscillation (0 for a
        linear response)
    stuck_fraction : (na, nf) fraction of measured samples with the shaft stuck
    saturated_fraction : (na, nf) fraction of measured samples with |u_command| > u_max
    settle_s : (nf,) transient time discarded before measuring [s]
    periods : number of whole periods measured
    success : all simulations succeeded
    stats : number of simulations, wall time [s], friction events
    """

    kp: float
    kd: float
    amplitudes_rad: np.ndarray
    frequencies_hz: np.ndarray
    gain: np.ndarray
    phase_deg: np.ndarray
    u_amplitude_v: np.ndarray
    distortion: np.ndarray
    stuck_fraction: np.ndarray
    saturated_fraction: np.ndarray
    settle_s: np.ndarray
    periods: int
    success: bool
    stats: dict

    def to_dict(self) -> dict:
        return {k: getattr(self, k) for k in self.__dataclass_fields__}


def closed_loop_sweep(
    params: Params,
    kp: float,
    kd: float,
    amplitudes_rad: Sequence[float],
    frequencies_hz: Sequence[float],
    *,
    settle_s: float = 0.5,
    periods: int = 3,
    samples_per_period: int = 200,
    rtol: float = 1e-8,
) -> SineSweep:
    """Sine-sweep the exact closed loop and take first harmonics.

    Parameters
    ----------
    params : plant parameters
    kp, kd : controller gains
    amplitudes_rad : reference amplitudes [rad] (load angle), each > 0
    frequencies_hz : sweep frequencies [Hz], each > 0
    settle_s : minimum transient time discarded [s]; rounded up to whole periods
        (at least one period is always discarded)
    periods : whole periods measured after the transient
    samples_per_period : output samples per period (the integrator is adaptive)
    rtol : integrator relative tolerance

    Returns
    -------
    SineSweep (a failing simulation raises `SimulationError`)
    """
    amps = np.asarray(amplitudes_rad, dtype=float)
    freqs = np.asarray(frequencies_hz, dtype=float)
    for name, arr in (("amplitudes_rad", amps), ("frequencies_hz", freqs)):
        if arr.ndim != 1 or arr.size == 0 or not np.all(np.isfinite(arr)) or np.any(arr <= 0):
            raise ValueError(
                f"{name} = {arr.tolist()} must be a non-empty list of positive numbers"
            )
    if not (isinstance(periods, int) and periods >= 1):
        raise ValueError(f"periods = {periods!r} must be an integer >= 1")
    if not (isinstance(samples_per_period, int) and samples_per_period >= 16):
        raise ValueError(f"samples_per_period = {samples_per_period!r} must be an integer >= 16")
    if not (math.isfinite(settle_s) and settle_s >= 0):
        raise ValueError(f"settle_s = {settle_s} must be >= 0")
    shape = (amps.size, freqs.size)
    h_ratio = np.empty(shape, complex)
    out = {k: np.empty(shape) for k in ("u", "dist", "stuck", "sat")}
    settle = np.empty(freqs.size)
    wall, events, n_sims = time.perf_counter(), 0, 0
    for j, f in enumerate(freqs):
        n_settle = max(1, math.ceil(settle_s * f))
        settle[j] = n_settle / f
        dt = 1.0 / (f * samples_per_period)
        t_final = (n_settle + periods) * samples_per_period * dt
        k0 = n_settle * samples_per_period
        for i, a in enumerate(amps):
            res = simulate(params, kp, kd, sine(a, f), t_final, dt=dt, rtol=rtol)
            n_sims += 1
            events += len(res.events)
            t, y, u = res.t[k0:], res.position[k0:], res.u[k0:]
            c_y = first_harmonic(t, y, f)
            c_r = a * np.exp(-0.5j * math.pi)  # a*sin(w t)
            h_ratio[i, j] = c_y / c_r
            out["u"][i, j] = abs(first_harmonic(t, u, f))
            yy = y[:-1] - np.mean(y[:-1])
            fit = np.real(c_y * np.exp(2j * math.pi * f * t[:-1]))
            rms = math.sqrt(np.mean(yy**2))
            out["dist"][i, j] = math.sqrt(np.mean((yy - fit) ** 2)) / rms if rms > 0 else math.nan
            out["stuck"][i, j] = float(np.mean(res.modes[k0:-1] == 0))
            out["sat"][i, j] = float(np.mean(np.abs(res.u_command[k0:-1]) > params.u_max))
    phase = np.degrees(np.unwrap(np.angle(h_ratio), axis=1))
    # Keep the low-frequency phase near 0 (not near -360) after unwrapping.
    phase -= 360.0 * np.round(phase[:, :1] / 360.0)
    # A shaft that never moves has no phase (its first harmonic is exactly 0).
    phase[np.abs(h_ratio) <= 1e-12] = math.nan
    return SineSweep(
        kp=float(kp),
        kd=float(kd),
        amplitudes_rad=amps,
        frequencies_hz=freqs,
        gain=np.abs(h_ratio),
        phase_deg=phase,
        u_amplitude_v=out["u"],
        distortion=out["dist"],
        stuck_fraction=out["stuck"],
        saturated_fraction=out["sat"],
        settle_s=settle,
        periods=periods,
        success=True,
        stats={
            "simulations": n_sims,
            "friction_events": events,
            "wall_time_s": time.perf_counter() - wall,
        },
    )
