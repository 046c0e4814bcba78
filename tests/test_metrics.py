"""Tests for ehopt.sim.metrics against analytic responses and python-control."""

import json
import math

import control
import numpy as np
import pytest

from ehopt.sim.metrics import StepMetrics, step_metrics, tracking_metrics


def first_order(t, tau=1.0):
    return 1.0 - np.exp(-t / tau)


def second_order(t, zeta=0.5, wn=2.0):
    wd = wn * math.sqrt(1.0 - zeta**2)
    phi = math.acos(zeta)
    return 1.0 - np.exp(-zeta * wn * t) * np.sin(wd * t + phi) / math.sqrt(1 - zeta**2)


# --- analytic truth -------------------------------------------------------


@pytest.mark.parametrize("tau", [0.5, 1.0, 3.0])
def test_first_order_analytic(tau):
    t = np.linspace(0.0, 30.0 * tau, 300_001)
    m = step_metrics(t, first_order(t, tau), target=1.0)
    assert m.rose and m.settled
    assert m.rise_time_s == pytest.approx(tau * math.log(9.0), rel=1e-4)
    assert m.t10_s == pytest.approx(tau * math.log(10.0 / 9.0), rel=1e-4)
    assert m.t90_s == pytest.approx(tau * math.log(10.0), rel=1e-4)
    assert m.overshoot_pct == 0.0
    assert m.settling_time_s == pytest.approx(tau * math.log(50.0), rel=1e-4)
    assert m.iae == pytest.approx(tau, rel=1e-5)  # int exp(-t/T) dt = T
    assert m.itae == pytest.approx(tau**2, rel=1e-5)  # int t exp(-t/T) dt = T^2
    assert m.final_error_pct == pytest.approx(100 * math.exp(-30.0), abs=1e-9)


def test_settling_band_and_rise_limits_configurable():
    tau = 2.0
    t = np.linspace(0.0, 40.0, 400_001)
    m = step_metrics(t, first_order(t, tau), 1.0, rise_limits=(0.05, 0.95), settling_band=0.05)
    assert m.rise_time_s == pytest.approx(tau * math.log(19.0), rel=1e-4)
    assert m.settling_time_s == pytest.approx(tau * math.log(20.0), rel=1e-4)


def test_second_order_analytic():
    zeta, wn = 0.5, 2.0
    t = np.linspace(0.0, 20.0, 200_001)
    m = step_metrics(t, second_order(t, zeta, wn), target=1.0)
    os_true = 100.0 * math.exp(-math.pi * zeta / math.sqrt(1.0 - zeta**2))
    tp_true = math.pi / (wn * math.sqrt(1.0 - zeta**2))
    assert m.overshoot_pct == pytest.approx(os_true, rel=1e-6)
    assert m.peak_time_s == pytest.approx(tp_true, abs=2 * (t[1] - t[0]))
    assert m.rose and m.settled
    # Settling: the last 2 % band exit, checked on a finer independent grid.
    tf = np.linspace(0.0, 20.0, 2_000_001)
    out = np.abs(second_order(tf, zeta, wn) - 1.0) > 0.02
    assert m.settling_time_s == pytest.approx(tf[np.flatnonzero(out)[-1]], abs=1e-4)


# --- python-control cross-check --------------------------------------------

SYSTEMS = [
    control.tf([4.0], [1.0, 2.0, 4.0]),  # zeta = 0.5, wn = 2
    control.tf([1.0], [1.0, 1.0]),  # first order, tau = 1
    control.tf([6.0], [1.0, 6.0, 11.0, 6.0]),  # (s+1)(s+2)(s+3), overdamped
    control.tf([10.0], [1.0, 7.0, 12.0, 10.0]),  # (s+5)(s^2+2s+2), underdamped
]


@pytest.mark.parametrize("sys", SYSTEMS, ids=lambda s: str(s.den[0][0]))
def test_against_control_step_info(sys):
    # All systems have unit DC gain and the record is long, so step_info's
    # reference (sys.dcgain() = final value) equals our target = 1 and its
    # zero start equals our y_start = y[0] = 0. Definitional difference:
    # step_info takes the first *sample* at/after each level (rise) and the
    # sample after the last band exit (settling); we interpolate, so those
    # agree only to within one grid step. Overshoot and peak time both use
    # the sampled maximum and agree to rounding.
    assert sys.dcgain() == pytest.approx(1.0)
    t = np.linspace(0.0, 40.0, 40_001)
    dt = t[1] - t[0]
    _, y = control.step_response(sys, t)
    info = control.step_info(sys, t)
    m = step_metrics(t, y, target=1.0)
    assert m.rise_time_s == pytest.approx(info["RiseTime"], abs=dt)
    assert m.settling_time_s == pytest.approx(info["SettlingTime"], abs=dt)
    assert m.settling_time_s <= info["SettlingTime"]
    assert m.overshoot_pct == pytest.approx(info["Overshoot"], rel=1e-9, abs=1e-12)
    assert m.peak_time_s == pytest.approx(info["PeakTime"], abs=1e-12)


# --- direction, offset, interpolation -------------------------------------


@pytest.mark.parametrize(("y_start", "target"), [(0.0, 1.0), (5.0, 2.0), (-3.0, 7.0), (1.0, -1.0)])
def test_step_down_and_nonzero_start_identical(y_start, target):
    t = np.linspace(0.0, 20.0, 20_001)
    shape = second_order(t)
    ref = step_metrics(t, shape, 1.0)
    step = target - y_start
    m = step_metrics(t, y_start + step * shape, target)
    for name in ("rise_time_s", "t10_s", "t90_s", "overshoot_pct", "peak_time_s"):
        assert getattr(m, name) == pytest.approx(getattr(ref, name), rel=1e-9)
    for name in ("settling_time_s", "final_error_pct"):
        assert getattr(m, name) == pytest.approx(getattr(ref, name), abs=1e-9)
    # Integral errors scale with |step| (units of y).
    assert m.iae == pytest.approx(abs(step) * ref.iae, rel=1e-9)
    assert m.itae == pytest.approx(abs(step) * ref.itae, rel=1e-9)
    # Explicit y_start (y[0] is only ~1e-16 off it here) changes nothing.
    explicit = step_metrics(t, y_start + step * shape, target, y_start=y_start)
    assert explicit.to_dict() == pytest.approx(m.to_dict(), rel=1e-9, abs=1e-12)


def test_t_step_shift_identical():
    t = np.linspace(0.0, 20.0, 20_001)
    ref = step_metrics(t, first_order(t), 1.0)
    t_step = 1.2345  # not on the grid
    ts = np.linspace(0.0, 20.0 + t_step, 20_001)
    ys = np.where(ts < t_step, 0.0, first_order(np.maximum(ts - t_step, 0.0)))
    m = step_metrics(ts, ys, 1.0, t_step=t_step)
    assert m.rise_time_s == pytest.approx(ref.rise_time_s, rel=1e-4)
    assert m.t10_s == pytest.approx(ref.t10_s, rel=1e-3)
    assert m.settling_time_s == pytest.approx(ref.settling_time_s, rel=1e-4)
    assert m.iae == pytest.approx(ref.iae, rel=1e-4)


def test_interpolation_beats_grid_spacing():
    dt = 0.2
    t = np.arange(0.0, 15.0 + dt / 2, dt)
    m = step_metrics(t, first_order(t), 1.0)
    exact_tr, exact_ts = math.log(9.0), math.log(50.0)
    assert abs(m.rise_time_s - exact_tr) < dt / 20
    assert abs(m.settling_time_s - exact_ts) < dt / 20
    # The sample-based step_info is off by a sizeable fraction of dt here.
    info = control.step_info(first_order(t), t, final_output=1.0)
    assert abs(m.rise_time_s - exact_tr) < abs(info["RiseTime"] - exact_tr)


# --- undefined metrics and final error -------------------------------------


def test_never_rising_gives_nan():
    t = np.linspace(0.0, 10.0, 1001)
    m = step_metrics(t, 0.5 * first_order(t), 1.0)  # stalls at 50 %
    assert not m.rose and not m.settled
    assert math.isnan(m.rise_time_s) and math.isnan(m.t90_s)
    assert math.isnan(m.settling_time_s)
    assert m.t10_s == pytest.approx(-math.log(0.8), rel=1e-3)  # 0.5(1-e^-t) = 0.1
    assert m.overshoot_pct == 0.0
    d = m.to_dict()
    assert d["rise_time_s"] is None and d["t90_s"] is None and d["rose"] is False
    assert json.loads(json.dumps(d, allow_nan=False)) == d


def test_non_settling_oscillation_gives_nan():
    t = np.linspace(0.0, 50.0, 5001)
    m = step_metrics(t, 1.0 - np.cos(t), 1.0)  # oscillates 0..2 forever
    assert m.rose and not m.settled
    assert math.isnan(m.settling_time_s)
    assert m.overshoot_pct == pytest.approx(100.0, rel=1e-4)
    assert m.to_dict()["settling_time_s"] is None


def test_final_error_sign():
    t = np.linspace(0.0, 3.0, 3001)
    short = step_metrics(t, first_order(t), 1.0)
    assert short.final_error_pct == pytest.approx(100 * math.exp(-3.0), rel=1e-9)
    tp = math.pi / (2.0 * math.sqrt(0.75))
    t_os = np.linspace(0.0, tp, 3001)  # record ends at the overshoot peak
    over = step_metrics(t_os, second_order(t_os), 1.0)
    assert over.final_error_pct < 0.0
    assert over.final_error_pct == pytest.approx(-over.overshoot_pct, rel=1e-9)
    # Step down that ends above its (lower) target is short: positive.
    down = step_metrics(t, 1.0 - first_order(t), 0.0)
    assert down.final_error_pct == pytest.approx(short.final_error_pct, rel=1e-9)


def test_to_dict_is_strict_json():
    t = np.linspace(0.0, 10.0, 101)
    d = step_metrics(t, first_order(t), 1.0).to_dict()
    assert set(d) == set(StepMetrics.__dataclass_fields__)
    assert json.loads(json.dumps(d, allow_nan=False)) == d
    assert all(type(v) in (float, bool) for v in d.values())


# --- input validation ------------------------------------------------------

T5 = np.linspace(0.0, 1.0, 5)
Y5 = np.array([0.0, 0.5, 0.9, 1.0, 1.0])


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"t": [0.0, 0.5, 0.5, 0.7, 1.0]}, r"^t must be strictly increasing.*t\[2\]"),
        ({"t": [0.0, 0.6, 0.5, 0.7, 1.0]}, r"^t must be strictly increasing.*t\[2\]"),
        ({"y": Y5[:4]}, r"^y shape \(4,\) differs from t shape \(5,\)"),
        ({"y": [0.0, 0.5, np.nan, 1.0, 1.0]}, r"^y contains non-finite .*index 2"),
        ({"t": [0.0, 0.1, np.inf, 0.7, 1.0]}, r"^t contains non-finite .*index 2"),
        ({"t": [0.0], "y": [0.0]}, r"^t must have at least 2 samples"),
        ({"t": np.zeros((5, 1))}, r"^t must be 1-D"),
        ({"rise_limits": (0.9, 0.1)}, r"^rise_limits must satisfy .*\(0\.9, 0\.1\)"),
        ({"rise_limits": (0.0, 0.9)}, r"^rise_limits"),
        ({"rise_limits": (0.1, 1.0)}, r"^rise_limits"),
        ({"rise_limits": (0.1,)}, r"^rise_limits must be a pair"),
        ({"settling_band": 0.0}, r"^settling_band must be positive, got 0"),
        ({"settling_band": -0.02}, r"^settling_band"),
        ({"target": 0.0}, r"^step size \(target - y_start\) is zero"),
        ({"y_start": 1.0}, r"^step size \(target - y_start\) is zero"),
        ({"target": math.nan}, r"^target must be finite"),
        ({"t_step": 1.0}, r"^t_step=1\.0 must lie in"),
        ({"t_step": -0.1}, r"^t_step"),
    ],
)
def test_step_metrics_bad_input(kwargs, match):
    args = {"t": T5, "y": Y5, "target": 1.0} | kwargs
    with pytest.raises(ValueError, match=match):
        step_metrics(**args)


# --- tracking --------------------------------------------------------------


def test_tracking_constant_offset():
    c, t_end = 0.3, 7.0
    t = np.linspace(0.0, t_end, 701)
    ref = np.sin(2.0 * t) + 0.5 * t  # sine plus ramp
    m = tracking_metrics(t, ref, ref - c)
    assert m.iae == pytest.approx(c * t_end, rel=1e-12)
    assert m.ise == pytest.approx(c**2 * t_end, rel=1e-12)
    assert m.rms_error == pytest.approx(c, rel=1e-12)
    assert m.max_abs_error == pytest.approx(c, rel=1e-12)
    assert m.final_abs_error == pytest.approx(c, rel=1e-12)
    assert json.dumps(m.to_dict(), allow_nan=False)


def test_tracking_sinusoidal_error():
    a, w, periods = 0.2, 3.0, 5
    t_end = periods * 2.0 * math.pi / w
    t = np.linspace(0.0, t_end, 100_001)
    ref = np.sin(w * t)
    m = tracking_metrics(t, ref, ref - a * np.sin(w * t))
    assert m.rms_error == pytest.approx(a / math.sqrt(2.0), rel=1e-6)
    assert m.ise == pytest.approx(a**2 * t_end / 2.0, rel=1e-6)
    assert m.iae == pytest.approx(2.0 * a * t_end / math.pi, rel=1e-6)
    assert m.max_abs_error == pytest.approx(a, rel=1e-6)
    assert m.final_abs_error == pytest.approx(0.0, abs=1e-12)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"ref": np.zeros(4)}, r"^ref shape \(4,\) differs"),
        ({"y": np.zeros(6)}, r"^y shape \(6,\) differs"),
        ({"ref": [0.0, np.nan, 0.0, 0.0, 0.0]}, r"^ref contains non-finite .*index 1"),
        ({"t": [0.0, 0.2, 0.1, 0.3, 0.4]}, r"^t must be strictly increasing"),
        ({"t": [0.0], "ref": [0.0], "y": [0.0]}, r"^t must have at least 2"),
    ],
)
def test_tracking_bad_input(kwargs, match):
    args = {"t": T5, "ref": np.zeros(5), "y": np.zeros(5)} | kwargs
    with pytest.raises(ValueError, match=match):
        tracking_metrics(**args)
