"""Step-response and tracking metrics for sampled time responses.

Pure numpy (no CasADi). Amplitudes are in the units of the response ``y``;
times are in seconds. Step metrics are computed on the normalised response
``e = (y - y_start) / (target - y_start)``, so steps up, steps down and steps
from a non-zero start are treated identically. All step times are measured
from the step instant ``t_step``. Undefined results (no rise, no settling) are
``NaN`` with a ``False`` flag, never a misleading number.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = ["StepMetrics", "TrackingMetrics", "step_metrics", "tracking_metrics"]

JsonValue = float | bool | None


class _JsonDict:
    """Mixin giving dataclasses a strict-JSON ``to_dict``."""

    def to_dict(self) -> dict[str, JsonValue]:
        """Return the fields as a dict with non-finite floats (NaN) mapped to ``None``."""
        d = asdict(self)  # type: ignore[call-overload]
        return {
            k: None if isinstance(v, float) and not math.isfinite(v) else v for k, v in d.items()
        }


@dataclass(frozen=True)
class StepMetrics(_JsonDict):
    """Step-response metrics; times in s from ``t_step``, ``NaN`` if undefined.

    Attributes
    ----------
    rise_time_s : float
        ``t90_s - t10_s`` (upper minus lower rise level); NaN if not ``rose``.
    t10_s, t90_s : float
        First interpolated crossing of the lower / upper rise level.
    overshoot_pct : float
        Largest excursion beyond the target in the step direction,
        in % of ``|step|``; 0.0 if never beyond the target.
    peak_time_s : float
        Sample time of the largest value in the step direction.
    settling_time_s : float
        Time after which ``|y - target| <= settling_band * |step|`` until the
        end of the record (last exit interpolated); NaN if not ``settled``.
    final_error_pct : float
        ``(target - y[-1]) / (target - y_start) * 100``; > 0 is short of target.
    iae : float
        Integral of ``|target - y|`` over ``[t_step, t_end]``, units of y*s.
    itae : float
        Integral of ``(t - t_step) * |target - y|``, units of y*s**2.
    rose, settled : bool
        Whether the upper rise level was reached / the response settled.
    """

    rise_time_s: float
    t10_s: float
    t90_s: float
    overshoot_pct: float
    peak_time_s: float
    settling_time_s: float
    final_error_pct: float
    iae: float
    itae: float
    rose: bool
    settled: bool


@dataclass(frozen=True)
class TrackingMetrics(_JsonDict):
    """Tracking-error metrics over the whole record, error ``ref - y``.

    Attributes
    ----------
    iae : float
        Integral of ``|ref - y|`` dt, units of y*s.
    ise : float
        Integral of ``(ref - y)**2`` dt, units of y**2*s.
    rms_error : float
        ``sqrt(ise / (t[-1] - t[0]))`` (time-weighted), units of y.
    max_abs_error, final_abs_error : float
        ``max |ref - y|`` and ``|ref[-1] - y[-1]|``, units of y.
    """

    iae: float
    ise: float
    rms_error: float
    max_abs_error: float
    final_abs_error: float


def _validate(t: ArrayLike, **series: ArrayLike) -> list[NDArray[np.float64]]:
    """Return ``[t, *series]`` as float arrays after checking them."""
    arrays = {"t": np.asarray(t, dtype=float)}
    t_arr = arrays["t"]
    if t_arr.ndim != 1:
        raise ValueError(f"t must be 1-D, got shape {t_arr.shape}")
    if t_arr.size < 2:
        raise ValueError(f"t must have at least 2 samples, got {t_arr.size}")
    for name, a in series.items():
        arrays[name] = np.asarray(a, dtype=float)
        if arrays[name].shape != t_arr.shape:
            raise ValueError(
                f"{name} shape {arrays[name].shape} differs from t shape {t_arr.shape}"
            )
    for name, a in arrays.items():
        bad = np.flatnonzero(~np.isfinite(a))
        if bad.size:
            raise ValueError(f"{name} contains non-finite value {a[bad[0]]} at index {bad[0]}")
    bad = np.flatnonzero(np.diff(t_arr) <= 0.0)
    if bad.size:
        i = int(bad[0])
        raise ValueError(
            f"t must be strictly increasing: t[{i + 1}]={t_arr[i + 1]} <= t[{i}]={t_arr[i]}"
        )
    return list(arrays.values())


def _segment_time(t: NDArray, e: NDArray, k: int, level: float) -> float:
    """Time in ``[t[k], t[k+1]]`` where the linear segment of ``e`` hits ``level``."""
    frac = (level - e[k]) / (e[k + 1] - e[k])
    return float(t[k] + frac * (t[k + 1] - t[k]))


def _first_crossing(t: NDArray, e: NDArray, level: float) -> float:
    """First (interpolated) time at which ``e >= level``; NaN if never."""
    idx = np.flatnonzero(e >= level)
    if idx.size == 0:
        return math.nan
    k = int(idx[0])
    return float(t[0]) if k == 0 else _segment_time(t, e, k - 1, level)


def step_metrics(
    t: ArrayLike,
    y: ArrayLike,
    target: float,
    y_start: float | None = None,
    t_step: float = 0.0,
    rise_limits: tuple[float, float] = (0.1, 0.9),
    settling_band: float = 0.02,
) -> StepMetrics:
    """Rise, overshoot, settling and integral metrics of a step response.

    Parameters
    ----------
    t : array_like, shape (n,)
        Sample times in s, strictly increasing, n >= 2.
    y : array_like, shape (n,)
        Response samples (any unit), finite.
    target : float
        Reference value after the step (units of y).
    y_start : float, optional
        Value before the step (units of y); default ``y[0]``.
    t_step : float
        Step instant in s, ``t[0] <= t_step < t[-1]``; only samples after it
        are used (``y`` at ``t_step`` is linearly interpolated).
    rise_limits : (float, float)
        Lower and upper rise levels as fractions of the step, ``0 < lo < hi < 1``.
    settling_band : float
        Half-width of the settling band as a fraction of ``|step|``, > 0.

    Returns
    -------
    StepMetrics
        See `StepMetrics`; times in s measured from ``t_step``.

    Raises
    ------
    ValueError
        On invalid input or a zero-size step (``target == y_start``).
    """
    t_arr, y_arr = _validate(t, y=y)
    y0 = float(y_arr[0]) if y_start is None else float(y_start)
    target = float(target)
    for name, v in (("target", target), ("y_start", y0), ("t_step", t_step)):
        if not math.isfinite(v):
            raise ValueError(f"{name} must be finite, got {v}")
    step = target - y0
    if step == 0.0:
        raise ValueError(f"step size (target - y_start) is zero: target={target}, y_start={y0}")
    try:
        lo, hi = (float(v) for v in rise_limits)
    except (TypeError, ValueError):
        raise ValueError(f"rise_limits must be a pair (lo, hi), got {rise_limits!r}") from None
    if not 0.0 < lo < hi < 1.0:
        raise ValueError(f"rise_limits must satisfy 0 < lo < hi < 1, got {rise_limits}")
    if not (math.isfinite(settling_band) and settling_band > 0.0):
        raise ValueError(f"settling_band must be positive, got {settling_band}")
    if not t_arr[0] <= t_step < t_arr[-1]:
        raise ValueError(f"t_step={t_step} must lie in [t[0], t[-1]) = [{t_arr[0]}, {t_arr[-1]})")

    k0 = int(np.searchsorted(t_arr, t_step, side="right"))
    tw = np.concatenate(([t_step], t_arr[k0:])) - t_step  # time since step
    yw = np.concatenate(([np.interp(t_step, t_arr, y_arr)], y_arr[k0:]))
    e = (yw - y0) / step

    t10 = _first_crossing(tw, e, lo)
    t90 = _first_crossing(tw, e, hi)
    rose = not math.isnan(t90)

    k_pk = int(np.argmax(e))
    overshoot = max(0.0, 100.0 * (float(e[k_pk]) - 1.0))

    outside = np.flatnonzero(np.abs(e - 1.0) > settling_band)
    settled = bool(outside.size == 0 or outside[-1] < e.size - 1)
    t_settle = 0.0 if outside.size == 0 else math.nan
    if outside.size and settled:
        j = int(outside[-1])
        edge = 1.0 + settling_band if e[j] > 1.0 else 1.0 - settling_band
        t_settle = _segment_time(tw, e, j, edge)

    abs_err = np.abs(target - yw)
    return StepMetrics(
        rise_time_s=t90 - t10 if rose else math.nan,
        t10_s=t10,
        t90_s=t90,
        overshoot_pct=overshoot,
        peak_time_s=float(tw[k_pk]),
        settling_time_s=t_settle,
        final_error_pct=100.0 * (1.0 - float(e[-1])),
        iae=float(np.trapezoid(abs_err, tw)),
        itae=float(np.trapezoid(tw * abs_err, tw)),
        rose=rose,
        settled=settled,
    )


def tracking_metrics(t: ArrayLike, ref: ArrayLike, y: ArrayLike) -> TrackingMetrics:
    """Tracking-error metrics of ``y`` against a reference ``ref``.

    Parameters
    ----------
    t : array_like, shape (n,)
        Sample times in s, strictly increasing, n >= 2.
    ref, y : array_like, shape (n,)
        Reference and response samples (same units), finite.

    Returns
    -------
    TrackingMetrics
        Integrals by the trapezoid rule over ``[t[0], t[-1]]``.

    Raises
    ------
    ValueError
        On invalid input.
    """
    t_arr, ref_arr, y_arr = _validate(t, ref=ref, y=y)
    err = ref_arr - y_arr
    ise = float(np.trapezoid(err**2, t_arr))
    return TrackingMetrics(
        iae=float(np.trapezoid(np.abs(err), t_arr)),
        ise=ise,
        rms_error=math.sqrt(ise / float(t_arr[-1] - t_arr[0])),
        max_abs_error=float(np.max(np.abs(err))),
        final_abs_error=float(abs(err[-1])),
    )
