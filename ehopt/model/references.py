"""Load-angle references theta_load_ref(t) [rad]: step, sine, ramp, time series.

Each reference evaluates both numerically (numpy) and symbolically (CasADi),
so the same object drives the exact simulator and the optimisers.
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass
from pathlib import Path

import casadi as ca
import numpy as np

KINDS = ("step", "sine", "ramp", "series")


class ReferenceError(ValueError):
    """A reference definition or reference data file is invalid."""


@dataclass(frozen=True)
class Reference:
    """A load-angle reference; build it with `step`, `sine`, `ramp` or `series`.

    Attributes
    ----------
    kind : one of ``KINDS``
    amplitude : step size [rad] (signed), sine amplitude [rad] or ramp slope [rad/s]
    initial : value before a step or ramp starts, offset of a sine [rad]
    t_start : time of the step or ramp start [s]
    frequency_hz : sine frequency [Hz]
    times, values : samples of a time series [s], [rad] (linear interpolation,
        held constant outside the samples)
    """

    kind: str
    amplitude: float = 0.0
    initial: float = 0.0
    t_start: float = 0.0
    frequency_hz: float = 0.0
    times: tuple[float, ...] = ()
    values: tuple[float, ...] = ()

    def expr(self, t: ca.SX) -> ca.SX:
        """Symbolic reference at time ``t`` (CasADi expression)."""
        if self.kind == "step":
            return self.initial + self.amplitude * (t >= self.t_start)
        if self.kind == "sine":
            return self.initial + self.amplitude * ca.sin(2 * math.pi * self.frequency_hz * t)
        if self.kind == "ramp":
            return self.initial + self.amplitude * ca.fmax(t - self.t_start, 0)
        tt = ca.fmin(ca.fmax(t, self.times[0]), self.times[-1])
        return ca.pw_lin(tt, ca.DM(self.times), ca.DM(self.values))

    def __call__(self, t: np.ndarray | float) -> np.ndarray:
        """Numeric reference at times ``t`` [s], same shape as ``t``."""
        t = np.asarray(t, dtype=float)
        if self.kind == "step":
            return self.initial + self.amplitude * (t >= self.t_start)
        if self.kind == "sine":
            return self.initial + self.amplitude * np.sin(2 * np.pi * self.frequency_hz * t)
        if self.kind == "ramp":
            return self.initial + self.amplitude * np.maximum(t - self.t_start, 0.0)
        return np.interp(t, self.times, self.values)

    @property
    def breakpoints(self) -> tuple[float, ...]:
        """Times [s] where the reference jumps (the simulator restarts there)."""
        return (self.t_start,) if self.kind == "step" and self.t_start > 0 else ()

    @property
    def target(self) -> float:
        """Final value of a step [rad]; ValueError for other kinds."""
        if self.kind != "step":
            raise ReferenceError(f"a {self.kind} reference has no step target")
        return self.initial + self.amplitude

    def describe(self, unit: str = "rad") -> str:
        """One-line human description, e.g. ``step 0 -> 1 rad at t = 0 s``.

        ``unit``: of the position (the rotary servo's load angle: rad; a cylinder: m).
        """
        if self.kind == "step":
            return f"step {self.initial:g} -> {self.target:g} {unit} at t = {self.t_start:g} s"
        if self.kind == "sine":
            return (
                f"sine {self.amplitude:g} {unit} at {self.frequency_hz:g} Hz, "
                f"offset {self.initial:g} {unit}"
            )
        if self.kind == "ramp":
            return f"ramp {self.amplitude:g} {unit}/s from t = {self.t_start:g} s"
        return (
            f"time series of {len(self.times)} samples over {self.times[0]:g}..{self.times[-1]:g} s"
        )


def _finite(name: str, value: float) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.floating, np.integer)):
        raise ReferenceError(f"{name} = {value!r} is not a number")
    if not math.isfinite(value):
        raise ReferenceError(f"{name} = {value} is not finite")
    return float(value)


def step(amplitude: float, t_step: float = 0.0, initial: float = 0.0) -> Reference:
    """Step of signed size ``amplitude`` [rad] from ``initial`` at ``t_step`` [s]."""
    if _finite("amplitude", amplitude) == 0:
        raise ReferenceError("step amplitude = 0: a step needs a non-zero size")
    if _finite("t_step", t_step) < 0:
        raise ReferenceError(f"t_step = {t_step} s must be >= 0")
    return Reference("step", amplitude, _finite("initial", initial), float(t_step))


def sine(amplitude: float, frequency_hz: float, offset: float = 0.0) -> Reference:
    """Sine ``offset + amplitude*sin(2 pi f t)`` [rad]."""
    if _finite("frequency_hz", frequency_hz) <= 0:
        raise ReferenceError(f"frequency_hz = {frequency_hz} must be positive")
    return Reference(
        "sine", _finite("amplitude", amplitude), _finite("offset", offset), 0.0, float(frequency_hz)
    )


def ramp(slope: float, t_start: float = 0.0, initial: float = 0.0) -> Reference:
    """Ramp of ``slope`` [rad/s] starting at ``t_start`` [s] from ``initial`` [rad]."""
    if _finite("t_start", t_start) < 0:
        raise ReferenceError(f"t_start = {t_start} s must be >= 0")
    return Reference("ramp", _finite("slope", slope), _finite("initial", initial), float(t_start))


def series(times: np.ndarray, values: np.ndarray, origin: str = "series") -> Reference:
    """Piecewise-linear reference through samples ``(times [s], values [rad])``."""
    times = np.asarray(times, dtype=float)
    values = np.asarray(values, dtype=float)
    if times.ndim != 1 or times.shape != values.shape:
        raise ReferenceError(f"{origin}: t and ref must be 1-D of equal length")
    if len(times) < 2:
        raise ReferenceError(f"{origin}: needs at least 2 samples, got {len(times)}")
    for name, arr in (("t", times), ("ref", values)):
        bad = np.flatnonzero(~np.isfinite(arr))
        if bad.size:
            raise ReferenceError(f"{origin}: {name} is not finite at sample {bad[0]}")
    steps = np.flatnonzero(np.diff(times) <= 0)
    if steps.size:
        i = steps[0] + 1
        raise ReferenceError(
            f"{origin}: t must be strictly increasing; sample {i} has t = {times[i]:g} "
            f"after t = {times[i - 1]:g}"
        )
    return Reference("series", times=tuple(times.tolist()), values=tuple(values.tolist()))


def from_csv(path: str | Path) -> Reference:
    """Read a reference from a CSV file with header columns ``t`` [s] and ``ref`` [rad]."""
    path = Path(path)
    if not path.is_file():
        raise ReferenceError(f"reference file {str(path)!r} does not exist")
    with path.open(newline="") as fh:
        reader = csv.DictReader(fh)
        cols = reader.fieldnames or []
        missing = [c for c in ("t", "ref") if c not in cols]
        if missing:
            raise ReferenceError(f"{path}: missing column(s) {missing}; found {cols}")
        times, values = [], []
        for line, row in enumerate(reader, start=2):
            try:
                times.append(float(row["t"]))
                values.append(float(row["ref"]))
            except (TypeError, ValueError):
                raise ReferenceError(
                    f"{path}: line {line}: t = {row['t']!r}, ref = {row['ref']!r} are not numbers"
                ) from None
    return series(np.array(times), np.array(values), origin=str(path))
