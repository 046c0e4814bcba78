"""Measured closed-loop data: CSV loading and validation.

A measurement is a closed-loop record of the servo under the paper's P/PD
controller: columns ``t`` [s], ``ref`` [rad] (load-angle reference),
``theta_load`` [rad] (measured load angle) and optionally ``u`` [V]
(amplifier voltage after saturation). Other columns (e.g. the ``omega``,
``p_load``, ``q`` columns of `SimResult.to_csv`) are ignored. Every problem is
reported with the file, the line (1 = header) or the column it concerns,
before any solver runs.
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ehopt.io import open_output

__all__ = ["DataError", "Measurement", "load_measurement", "measurement", "REQUIRED", "OPTIONAL"]

REQUIRED = ("t", "ref", "theta_load")
OPTIONAL = ("u",)
UNITS = {"t": "s", "ref": "rad", "theta_load": "rad", "u": "V"}
MIN_SAMPLES = 20


class DataError(ValueError):
    """Measured data are unusable; the message names the file, line or column."""


@dataclass(frozen=True)
class Measurement:
    """A validated closed-loop record.

    Attributes
    ----------
    t : (N,) strictly increasing sample times [s]
    ref : (N,) load-angle reference [rad]
    theta_load : (N,) measured load angle [rad]
    u : (N,) measured amplifier voltage after saturation [V], or None
    origin : file name or description, for messages and reports
    """

    t: np.ndarray
    ref: np.ndarray
    theta_load: np.ndarray
    u: np.ndarray | None
    origin: str = "measurement"

    @property
    def n(self) -> int:
        """Number of samples."""
        return len(self.t)

    @property
    def duration(self) -> float:
        """Record length [s]."""
        return float(self.t[-1] - self.t[0])

    def noise_estimate(self, column: str = "theta_load") -> float:
        """Model-free noise standard deviation of a column (units of the column).

        Third differences cancel any signal smooth on the sample scale; for
        white noise of variance s^2 they have variance 20 s^2. A median-based
        scale (MAD) keeps steps and stick/slip corners from inflating it.
        """
        y = getattr(self, column)
        if y is None:
            raise DataError(f"{self.origin}: no column {column!r}")
        d3 = np.diff(y, 3)
        mad = np.median(np.abs(d3 - np.median(d3)))
        return float(1.4826 * mad / math.sqrt(20.0))

    def to_csv(self, path: str | Path) -> None:
        """Write the record as CSV with the columns t, ref, theta_load[, u]."""
        cols = [self.t, self.ref, self.theta_load] + ([self.u] if self.u is not None else [])
        names = list(REQUIRED) + (["u"] if self.u is not None else [])
        with open_output(path, "w", newline="") as fh:  # atomic; a FIFO or device in place
            writer = csv.writer(fh)
            writer.writerow(names)
            for row in np.column_stack(cols):
                writer.writerow([f"{v:.12g}" for v in row])


def measurement(
    t, ref, theta_load, u=None, origin: str = "measurement", min_samples: int = MIN_SAMPLES
) -> Measurement:
    """Validate arrays into a `Measurement` (same checks as `load_measurement`).

    Rows are numbered from 0 here (array index); `load_measurement` reports
    file line numbers instead.
    """
    return _validated(t, ref, theta_load, u, origin, min_samples, lambda i: f"row {i}")


def _validated(t, ref, theta_load, u, origin, min_samples, where) -> Measurement:
    """Checks shared by arrays and files; ``where(i)`` names data row ``i`` in messages."""
    cols = {"t": t, "ref": ref, "theta_load": theta_load}
    if u is not None:
        cols["u"] = u
    arrays = {}
    for name, values in cols.items():
        arr = np.asarray(values, dtype=float)
        if arr.ndim != 1:
            raise DataError(f"{origin}: column {name!r} must be 1-D, got shape {arr.shape}")
        arrays[name] = arr
    lengths = {name: len(arr) for name, arr in arrays.items()}
    if len(set(lengths.values())) != 1:
        raise DataError(f"{origin}: columns have different lengths {lengths}")
    n = lengths["t"]
    if n < min_samples:
        raise DataError(
            f"{origin}: too short: {n} samples, at least {min_samples} are needed "
            "(a record must cover the response, not just a few samples)"
        )
    for name, arr in arrays.items():
        bad = np.flatnonzero(~np.isfinite(arr))
        if bad.size:
            rows = ", ".join(where(int(i)) for i in bad[:5])
            more = f" and {bad.size - 5} more" if bad.size > 5 else ""
            raise DataError(
                f"{origin}: column {name!r} is not finite (NaN, inf or empty) at {rows}{more}"
            )
    t_arr = arrays["t"]
    back = np.flatnonzero(np.diff(t_arr) <= 0)
    if back.size:
        i = int(back[0]) + 1
        raise DataError(
            f"{origin}: time column 't' must be strictly increasing; {where(i)} "
            f"has t = {t_arr[i]:.9g} s after t = {t_arr[i - 1]:.9g} s"
        )
    if abs(t_arr[0]) > 1e-9 * max(1.0, abs(t_arr[-1])):
        # The closed loop starts at rest at t = 0 (reference time origin).
        raise DataError(
            f"{origin}: time column 't' must start at 0 s (the experiment start), "
            f"got t = {t_arr[0]:.9g} s at {where(0)}"
        )
    return Measurement(
        t=t_arr,
        ref=arrays["ref"],
        theta_load=arrays["theta_load"],
        u=arrays.get("u"),
        origin=origin,
    )


def load_measurement(path: str | Path, min_samples: int = MIN_SAMPLES) -> Measurement:
    """Read and validate a measured closed-loop record from CSV.

    Parameters
    ----------
    path : CSV file with a header line naming at least the columns
        ``t`` [s], ``ref`` [rad], ``theta_load`` [rad]; optionally ``u`` [V]
    min_samples : fewest samples accepted

    Returns
    -------
    Measurement

    Raises
    ------
    DataError naming the file and the offending line (header = line 1) or
    column: missing file or columns, duplicate columns, a non-number, NaN or
    inf, time not strictly increasing or not starting at 0, too few samples.
    """
    path = Path(path)
    origin = str(path)
    if not path.is_file():
        raise DataError(f"data file {origin!r} does not exist")
    with path.open(newline="") as fh:
        reader = csv.reader(fh)
        try:
            header = next(reader)
        except StopIteration:
            raise DataError(f"{origin}: file is empty (expected a header line)") from None
        except csv.Error as err:
            raise DataError(f"{origin}: line 1: not CSV: {err}") from None
        header = [h.strip() for h in header]
        dups = sorted({h for h in header if header.count(h) > 1})
        if dups:
            raise DataError(f"{origin}: duplicate column(s) {dups} in the header")
        missing = [c for c in REQUIRED if c not in header]
        if missing:
            raise DataError(
                f"{origin}: missing column(s) {missing}; found {header}; "
                f"required: {list(REQUIRED)} ({', '.join(f'{c} [{UNITS[c]}]' for c in REQUIRED)}),"
                f" optional: u [V]"
            )
        wanted = list(REQUIRED) + [c for c in OPTIONAL if c in header]
        index = {c: header.index(c) for c in wanted}
        columns: dict[str, list[float]] = {c: [] for c in [*wanted, "_line"]}
        try:
            for row in reader:
                line = reader.line_num
                if not row or all(not cell.strip() for cell in row):
                    continue  # blank line
                if len(row) != len(header):
                    raise DataError(
                        f"{origin}: line {line}: {len(row)} fields, the header has {len(header)}"
                    )
                columns["_line"].append(line)
                for c in wanted:
                    cell = row[index[c]].strip()
                    try:
                        columns[c].append(float(cell) if cell else math.nan)
                    except ValueError:
                        raise DataError(
                            f"{origin}: line {line}: column {c!r} = {cell!r} is not a number"
                        ) from None
        except csv.Error as err:
            raise DataError(f"{origin}: line {reader.line_num}: not CSV: {err}") from None
    lines = columns.pop("_line")
    return _validated(
        columns["t"],
        columns["ref"],
        columns["theta_load"],
        columns.get("u"),
        origin,
        min_samples,
        lambda i: f"line {lines[i]}",
    )
