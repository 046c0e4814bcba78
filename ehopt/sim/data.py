"""Measured closed-loop data: CSV loading and validation.

A measurement is a closed-loop record of a servo family under the paper's P/PD
controller: columns ``t`` [s], ``ref`` (the absolute position reference), the
family's measured load position (``theta_load`` [rad] for the rotary servo, ``x`` [m]
for the cylinder: `Family.position`), optionally ``u`` [V] (amplifier voltage after
saturation) and the states the family's identification fits when measured
(`IdentificationSpec.measured`: the cylinder's ``p_A``, ``p_B`` [Pa]). Other columns
(the rest of `SimResult.to_csv`'s) are ignored. Every problem is reported with the
file, the line (1 = header) or the column it concerns, before any solver runs.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ehopt.io import open_output
from ehopt.model.families import ROTARY
from ehopt.model.family import Family

__all__ = [
    "DataError",
    "Measurement",
    "OPTIONAL",
    "columns",
    "load_measurement",
    "measurement",
]

OPTIONAL = ("u",)
MIN_SAMPLES = 20


def columns(family: Family = ROTARY) -> tuple[tuple[str, ...], tuple[str, ...], dict[str, str]]:
    """``(required, optional, units)`` of a record of ``family``: ``t``, ``ref`` and its
    position are required; ``u`` and its identification's measured states optional."""
    units = dict(family.csv_columns())
    pos = family.position.quantity.name
    optional = ("u", *family.identification.measured)
    for name in optional:
        if name not in units:
            raise ValueError(
                f"{family.name} family: measured channel {name!r} is not a column of its "
                f"records {list(units)}"
            )
    return ("t", "ref", pos), optional, units


class DataError(ValueError):
    """Measured data are unusable; the message names the file, line or column."""


@dataclass(frozen=True)
class Measurement:
    """A validated closed-loop record.

    Attributes
    ----------
    t : (N,) strictly increasing sample times [s]
    ref : (N,) absolute position reference [the family's position unit]
    position : (N,) measured load position [the family's position unit]
    u : (N,) measured amplifier voltage after saturation [V], or None
    position_name : the family's name of the position column (``theta_load``, ``x``)
    origin : file name or description, for messages and reports
    channels : other measured states by name, (N,) each [SI] (the cylinder's pressures)
    """

    t: np.ndarray
    ref: np.ndarray
    position: np.ndarray
    u: np.ndarray | None
    position_name: str
    origin: str = "measurement"
    channels: Mapping[str, np.ndarray] = field(default_factory=dict)

    def column(self, name: str) -> np.ndarray | None:
        """The column ``name`` (t, ref, the position, u or a channel), None if not measured."""
        if name == self.position_name:
            return self.position
        if name in ("t", "ref", "u"):
            return getattr(self, name)
        return self.channels.get(name)

    @property
    def n(self) -> int:
        """Number of samples."""
        return len(self.t)

    @property
    def duration(self) -> float:
        """Record length [s]."""
        return float(self.t[-1] - self.t[0])

    def noise_estimate(self, column: str | None = None) -> float:
        """Model-free noise standard deviation of a column (units of the column).

        Third differences cancel any signal smooth on the sample scale; for
        white noise of variance s^2 they have variance 20 s^2. A median-based
        scale (MAD) keeps steps and stick/slip corners from inflating it.
        """
        column = self.position_name if column is None else column
        y = self.column(column)
        if y is None:
            raise DataError(f"{self.origin}: no column {column!r}")
        d3 = np.diff(y, 3)
        mad = np.median(np.abs(d3 - np.median(d3)))
        return float(1.4826 * mad / math.sqrt(20.0))

    def to_csv(self, path: str | Path) -> None:
        """Write the record as CSV: t, ref, the position, the channels[, u]."""
        names = ["t", "ref", self.position_name, *self.channels]
        cols = [self.t, self.ref, self.position, *self.channels.values()]
        if self.u is not None:
            names, cols = [*names, "u"], [*cols, self.u]
        with open_output(path, "w", newline="") as fh:  # atomic; a FIFO or device in place
            writer = csv.writer(fh)
            writer.writerow(names)
            for row in np.column_stack(cols):
                writer.writerow([f"{v:.12g}" for v in row])


def measurement(
    t,
    ref,
    position,
    u=None,
    origin: str = "measurement",
    min_samples: int = MIN_SAMPLES,
    *,
    family: Family = ROTARY,
    channels: Mapping[str, object] | None = None,
) -> Measurement:
    """Validate arrays into a `Measurement` of ``family`` (same checks as `load_measurement`).

    ``position`` is the family's measured position, ``channels`` its other measured states
    by name (only those of `IdentificationSpec.measured`). Rows are numbered from 0 here
    (array index); `load_measurement` reports file line numbers instead.
    """
    _, optional, _ = columns(family)
    extra = dict(channels or {})
    unknown = sorted(set(extra) - set(optional[1:]))
    if unknown:
        raise DataError(
            f"{origin}: channel(s) {unknown} are not measured states of the {family.name} "
            f"family's identification (those are {list(optional[1:])})"
        )
    return _validated(family, t, ref, position, u, extra, origin, min_samples, lambda i: f"row {i}")


def _validated(family, t, ref, position, u, channels, origin, min_samples, where) -> Measurement:
    """Checks shared by arrays and files; ``where(i)`` names data row ``i`` in messages."""
    pos = family.position.quantity.name
    cols = {"t": t, "ref": ref, pos: position, **channels}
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
        position=arrays[pos],
        u=arrays.get("u"),
        origin=origin,
        position_name=pos,
        channels={name: arrays[name] for name in channels},
    )


def load_measurement(
    path: str | Path, min_samples: int = MIN_SAMPLES, family: Family = ROTARY
) -> Measurement:
    """Read and validate a measured closed-loop record of ``family`` from CSV.

    Parameters
    ----------
    path : CSV file with a header line naming at least the columns ``t`` [s], ``ref``
        and the family's position (rotary: ``theta_load`` [rad]; cylinder: ``x`` [m]);
        optionally ``u`` [V] and the family's measured states (cylinder: ``p_A``, ``p_B``)
    min_samples : fewest samples accepted
    family : the servo family the record is of (default: the rotary servo)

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
        required, optional, units = columns(family)
        missing = [c for c in required if c not in header]
        if missing:
            raise DataError(
                f"{origin}: missing column(s) {missing}; found {header}; "
                f"required for the {family.name} family: {list(required)} "
                f"({', '.join(f'{c} [{units[c]}]' for c in required)}), optional: "
                + ", ".join(f"{c} [{units[c]}]" for c in optional)
            )
        wanted = list(required) + [c for c in optional if c in header]
        index = {c: header.index(c) for c in wanted}
        values: dict[str, list[float]] = {c: [] for c in [*wanted, "_line"]}
        try:
            for row in reader:
                line = reader.line_num
                if not row or all(not cell.strip() for cell in row):
                    continue  # blank line
                if len(row) != len(header):
                    raise DataError(
                        f"{origin}: line {line}: {len(row)} fields, the header has {len(header)}"
                    )
                values["_line"].append(line)
                for c in wanted:
                    cell = row[index[c]].strip()
                    try:
                        values[c].append(float(cell) if cell else math.nan)
                    except ValueError:
                        raise DataError(
                            f"{origin}: line {line}: column {c!r} = {cell!r} is not a number"
                        ) from None
        except csv.Error as err:
            raise DataError(f"{origin}: line {reader.line_num}: not CSV: {err}") from None
    lines = values.pop("_line")
    channels = {c: values[c] for c in optional[1:] if c in values}
    return _validated(
        family,
        values["t"],
        values["ref"],
        values[required[2]],
        values.get("u"),
        channels,
        origin,
        min_samples,
        lambda i: f"line {lines[i]}",
    )
