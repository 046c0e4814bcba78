"""The result of one closed-loop simulation, and the output grid every simulator shares.

`SimResult` holds the trajectories on a uniform output grid with the inputs
that made them; `output_samples` / `time_grid` check the grid before anything
is allocated (a record of a million samples or more is refused past
`MAX_OUTPUT_SAMPLES`).
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass
from pathlib import Path
from typing import TextIO

import numpy as np

from ehopt.io import open_output
from ehopt.model.families import ROTARY
from ehopt.model.family import Smoothing
from ehopt.model.implementation import Implementation
from ehopt.model.paramset import ParamSet as Params
from ehopt.model.presets import family_of
from ehopt.model.references import Reference
from ehopt.sim.events import FrictionEvent
from ehopt.sim.metrics import StepMetrics, TrackingMetrics, step_metrics, tracking_metrics

__all__ = [
    "CSV_COLUMNS",
    "CSV_UNITS",
    "MAX_OUTPUT_SAMPLES",
    "SimResult",
    "output_samples",
    "time_grid",
]

# the rotary servo's record (`SimResult.csv_columns` is any family's): from its declaration
CSV_COLUMNS = tuple(name for name, _ in ROTARY.csv_columns())
CSV_UNITS = tuple(unit for _, unit in ROTARY.csv_columns())
# Output samples one simulation may return: 2 million (e.g. 2000 s at 1 ms) is ~0.2 GB of
# arrays and CSV; longer records need a coarser output step.
MAX_OUTPUT_SAMPLES = 2_000_000


@dataclass(frozen=True)
class SimResult:
    """One closed-loop simulation on a uniform time grid.

    Attributes
    ----------
    t : (N+1,) time [s]
    x : (N+1, 4) states in SI units, named by `state_names`
    ref : (N+1,) load-angle reference [rad]
    position : (N+1,) the family's load position output, absolute (rotary: the load
        angle theta/n [rad]; cylinder: x [m])
    u : (N+1,) amplifier voltage after saturation [V]
    u_command : (N+1,) controller output before saturation [V]
    modes : (N+1,) friction mode at each sample (-1, 0 stuck, +1)
    events : stick/slip transitions, in time order
    success : True; a failed integration raises `SimulationError` instead
    stats : integrator statistics (calls, events, wall time, tolerances)
    implementation : the controller as built (None: the analog loop); for a sampled
        controller ``u`` is the value held at the valve (delayed, converted) and
        ``u_command`` the law's value before saturation of the sample it came from
    """

    t: np.ndarray
    x: np.ndarray
    ref: np.ndarray
    position: np.ndarray
    u: np.ndarray
    u_command: np.ndarray
    modes: np.ndarray
    events: tuple[FrictionEvent, ...]
    state_names: tuple[str, ...]
    state_units: tuple[str, ...]
    kp: float
    kd: float
    params: Params
    reference: Reference
    form: str
    smoothing: Smoothing | None
    success: bool
    message: str
    stats: dict
    implementation: Implementation | None = None
    reference_origin: float = 0.0

    def _absolute(self, value: float) -> float:
        return value if self.reference_origin == 0.0 else self.reference_origin + value

    def step_metrics(self, **kwargs) -> StepMetrics:
        """Step metrics of the position against the step reference (see `metrics.step_metrics`)."""
        ref = self.reference
        return step_metrics(
            self.t, self.position, self._absolute(ref.target),
            y_start=self._absolute(ref.initial), t_step=ref.t_start, **kwargs,
        )  # fmt: skip

    def tracking_metrics(self) -> TrackingMetrics:
        """Tracking error metrics of the position against the reference."""
        return tracking_metrics(self.t, self.ref, self.position)

    def csv_columns(self) -> tuple[tuple[str, str], ...]:
        """``(name, unit)`` of the CSV columns: t, ref, position, the other states, u."""
        return family_of(self.params).csv_columns()

    def to_csv(self, path: str | Path) -> None:
        """Write `csv_columns` (rotary: `CSV_COLUMNS`) to ``path``; the family's first form only.

        Written by `ehopt.io.open_output`: atomically onto a regular file or a new
        path, to a symbolic link's target, in place onto a FIFO or device.
        """
        self._check_form()
        with open_output(path, "w", newline="") as fh:
            self.write_csv(fh)

    def _check_form(self) -> None:
        family = family_of(self.params)
        if self.form != family.forms[0]:
            raise ValueError(
                f"CSV export needs the {family.forms[0]} form, this result is {self.form!r}"
            )

    def write_csv(self, fh: TextIO) -> None:
        """Write the `to_csv` table to the open text stream ``fh``; the family's first form."""
        self._check_form()
        others = np.delete(self.x, family_of(self.params).friction.position_state, axis=1)
        table = np.column_stack([self.t, self.ref, self.position, others, self.u])
        writer = csv.writer(fh)
        writer.writerow([name for name, _ in self.csv_columns()])
        for row in table:
            writer.writerow([f"{v:.10g}" for v in row])


def output_samples(t_final: float, dt: float) -> int:
    """Number of output samples ``t_final/dt + 1``, checked before anything is allocated.

    Raises ValueError for a non-positive or non-finite ``dt`` or ``t_final``, a
    ``t_final`` that is not a multiple of ``dt``, or more than
    `MAX_OUTPUT_SAMPLES` samples (each sample holds the states, the reference
    and the controller output: 10 million would need gigabytes).
    """
    if not (math.isfinite(dt) and dt > 0):
        raise ValueError(f"dt = {dt} s must be positive and finite")
    if not (math.isfinite(t_final) and t_final > 0):
        raise ValueError(f"t_final = {t_final} s must be positive and finite")
    ratio = t_final / dt
    if ratio + 1 > MAX_OUTPUT_SAMPLES:
        raise ValueError(
            f"t_final = {t_final:g} s with dt = {dt:g} s gives {ratio + 1:.4g} output samples; "
            f"at most {MAX_OUTPUT_SAMPLES:,} are allowed (shorten t_final or coarsen dt)"
        )
    n = round(ratio)
    if n < 1 or abs(n * dt - t_final) > 1e-9 * t_final:
        raise ValueError(f"t_final = {t_final} s must be a positive multiple of dt = {dt} s")
    return n + 1


def time_grid(t_final: float, dt: float) -> np.ndarray:
    """Uniform grid ``0, dt, ..., t_final`` (checked by `output_samples`)."""
    return np.arange(output_samples(t_final, dt)) * dt
