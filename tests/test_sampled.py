"""The sampled loop: converges to the analog loop, quantises, delays and adds noise as specified."""

from __future__ import annotations

import math

import numpy as np
import pytest

from ehopt import cli
from ehopt.model import references
from ehopt.model.implementation import (
    DEPLOYABLE,
    Implementation,
    ImplementationError,
    implementation_from_mapping,
    quantize,
)
from ehopt.model.presets import load_preset
from ehopt.sim.closed_loop import CSV_COLUMNS, simulate
from ehopt.sim.sampled import PDLaw, measure, noise_realisation, simulate_sampled

PAPER = load_preset("paper")
KP, KD = 26.18, 16.96  # the main job's analog design: zero overshoot on the knife edge


def sampled(ts: float, **kw) -> Implementation:
    return Implementation(controller="sampled", sample_time_s=ts, **kw)


def test_short_sample_time_converges_to_the_analog_loop():
    ref = references.step(1.0)
    analog = simulate(PAPER, KP, KD, ref, 0.3, dt=1e-4)
    errors = []
    for ts in (4e-4, 2e-4, 1e-4):
        res = simulate(PAPER, KP, KD, ref, 0.3, dt=1e-4, implementation=sampled(ts))
        errors.append(np.max(np.abs(res.position - analog.position)))
    # a zero-order hold lags by Ts/2: the error falls in proportion to Ts
    assert errors[0] > errors[1] > errors[2]
    assert errors[2] / errors[0] == pytest.approx(0.25, rel=0.35)
    assert errors[2] < 2e-3  # rad, at Ts = 0.1 ms on a 1 rad step
    m_a = analog.step_metrics()
    m_s = simulate(PAPER, KP, KD, ref, 0.3, dt=1e-4, implementation=sampled(1e-4)).step_metrics()
    assert m_s.rise_time_s == pytest.approx(m_a.rise_time_s, abs=2e-4)


def test_quantize_rounds_half_up_and_clips():
    assert quantize(0.26, 0.5, 10.0) == 0.5
    assert quantize(0.25, 0.5, 10.0) == 0.5  # half up, like floor(x/step + 0.5) in C
    assert quantize(-0.25, 0.5, 10.0) == 0.0
    assert quantize(-0.26, 0.5, 10.0) == -0.5
    assert quantize(12.0, 0.5, 10.0) == 10.0 and quantize(-12.0, 0.5, 10.0) == -10.0
    assert quantize(0.123456, 0.0, 1.0) == 0.123456  # 0 bits: only the range clips


def test_converters_resolution_and_range():
    imp = sampled(1e-3, position_bits=12, speed_bits=8, position_range_rad=math.pi)
    assert imp.position_step_rad == pytest.approx(2 * math.pi / 4096)
    assert imp.speed_step_rad_s == pytest.approx(400 / 256)
    y_theta, y_omega = measure(imp, 0.5, 10.0, np.zeros(2))
    assert abs(y_theta - 0.5) <= imp.position_step_rad / 2
    assert y_theta / imp.position_step_rad == pytest.approx(round(y_theta / imp.position_step_rad))
    assert abs(y_omega - 10.0) <= imp.speed_step_rad_s / 2
    assert measure(imp, 9.0, -500.0, np.zeros(2)) == (pytest.approx(math.pi), -200.0)


def test_output_converter_rounds_the_valve_voltage():
    imp = sampled(1e-3, output_bits=6)
    res = simulate(PAPER, 3.0, 3.0, references.step(0.2), 0.2, implementation=imp)
    step_v = imp.output_step_V(PAPER.u_max)
    assert step_v == pytest.approx(2 / 64)
    assert np.allclose(res.u / step_v, np.round(res.u / step_v), atol=1e-9)


def test_delay_holds_the_law_value_of_d_samples_before():
    ref = references.step(1.0)
    d = 2
    imp = sampled(1e-3, delay_samples=d)
    res = simulate(PAPER, KP, KD, ref, 0.2, implementation=imp)  # output grid = samples
    law = PDLaw(PAPER, KP, KD, imp)
    values = np.array(
        [law.step(1.0, th, w)[0] for th, w in zip(res.position, res.x[:, 1], strict=True)]
    )
    assert np.all(res.u[:d] == 0.0)  # nothing computed has reached the valve yet
    assert np.array_equal(res.u[d:-1], values[: -d - 1])  # to the bit
    no_delay = simulate(PAPER, KP, KD, ref, 0.2, implementation=sampled(1e-3))
    assert res.step_metrics().overshoot_pct > no_delay.step_metrics().overshoot_pct


def test_sample_time_coarser_than_the_output_grid_holds_u():
    res = simulate(PAPER, KP, KD, references.step(1.0), 0.1, implementation=sampled(4e-3))
    u = res.u[:-1].reshape(-1, 4)  # 1 ms rows, 4 per sample
    assert np.all(u == u[:, :1])


def test_noise_is_reproducible_and_has_the_stated_rms():
    imp = sampled(1e-3, position_noise_rms_rad=1e-3, speed_noise_rms_rad_s=0.5, noise_seed=7)
    a, b = noise_realisation(imp, 20000), noise_realisation(imp, 20000)
    assert np.array_equal(a, b)
    assert not np.array_equal(a, noise_realisation(imp.with_(noise_seed=8), 20000))
    assert not np.array_equal(noise_realisation(imp, 10, draw=1), noise_realisation(imp, 10, 2))
    assert np.std(a, axis=0) == pytest.approx([1e-3, 0.5], rel=0.03)
    r1 = simulate(PAPER, 3, 3, references.step(1.0), 0.3, implementation=imp)
    r2 = simulate(PAPER, 3, 3, references.step(1.0), 0.3, implementation=imp)
    assert np.array_equal(r1.position, r2.position)


def test_speed_filter_is_first_order_at_the_sample_rate():
    imp = sampled(1e-3, speed_filter_s=5e-3)
    law = PDLaw(PAPER.with_(Ka=1.0, Ks=1.0, Kt=1.0, u_max=1e3), 0.0, 1.0, imp)
    a = 1 - math.exp(-1e-3 / 5e-3)
    out = [law.step(0.0, 0.0, 1.0)[0] for _ in range(5)]  # u = -Kt*y with Ka = kd = 1
    assert out == pytest.approx([-(1 - (1 - a) ** (k + 1)) for k in range(5)], rel=1e-14)


def test_deployable_defaults_are_a_valid_sampled_loop():
    assert DEPLOYABLE.sampled and DEPLOYABLE.delay_samples == 1
    assert DEPLOYABLE.position_bits == DEPLOYABLE.speed_bits == DEPLOYABLE.output_bits == 12
    assert "1 kHz" in DEPLOYABLE.describe() or "1000 Hz" in DEPLOYABLE.describe()


@pytest.mark.parametrize(
    ("values", "key"),
    [
        ({"controller": "digital"}, "controller"),
        ({"controller": "sampled", "sample_time_s": -1e-3}, "sample_time_s"),
        ({"controller": "sampled", "delay_samples": 1.5}, "delay_samples"),
        ({"controller": "sampled", "delay_samples": -1}, "delay_samples"),
        ({"controller": "sampled", "position_bits": 40}, "position_bits"),
        ({"controller": "sampled", "speed_noise_rms_rad_s": -0.1}, "speed_noise_rms_rad_s"),
        ({"controller": "sampled", "speed_filter_s": math.inf}, "speed_filter_s"),
        ({"controller": "analog", "delay_samples": 1}, "delay_samples"),
        ({"controller": "sampled", "latency": 1}, "latency"),
    ],
)
def test_bad_values_name_the_key(values, key):
    with pytest.raises(ImplementationError, match=key):
        implementation_from_mapping(values, "study.toml: [implementation]")


def test_sampled_needs_a_whole_ratio_of_sample_time_and_output_step():
    with pytest.raises(ValueError, match="whole multiple"):
        simulate_sampled(PAPER, 3, 3, references.step(1.0), 0.3, sampled(3e-3), dt=2e-3)


def test_cli_sampled_run_writes_the_same_columns(tmp_path, capsys):
    out = tmp_path / "s.csv"
    args = ["simulate", "--kp", "3", "--kd", "3", "--t-final", "0.2", "--out", str(out)]
    args += ["--sample-time", "1e-3", "--delay-samples", "1", "--speed-noise", "0.5"]
    assert cli.main(args) == 0
    assert "controller: sampled at 1000 Hz" in capsys.readouterr().out
    header = out.read_text().splitlines()[0].split(",")
    assert tuple(header) == CSV_COLUMNS
    imp = sampled(1e-3, delay_samples=1, speed_noise_rms_rad_s=0.5)
    direct = simulate(PAPER, 3, 3, references.step(1.0), 0.2, implementation=imp)
    data = np.loadtxt(out, delimiter=",", skiprows=1)
    assert np.allclose(data[:, 2], direct.position, rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize(
    ("extra", "option"),
    [
        (["--delay-samples", "1"], "--delay-samples 1: needs --sample-time"),
        (["--sample-time", "-1"], "--sample-time -1"),
        (["--sample-time", "1e-3", "--position-bits", "40"], "--position-bits 40"),
        (["--sample-time", "3e-3", "--dt", "2e-3"], "--sample-time 0.003"),
    ],
)
def test_cli_bad_implementation_options_exit_2(tmp_path, capsys, extra, option):
    out = tmp_path / "s.csv"
    args = ["simulate", "--kp", "3", "--t-final", "0.6", "--out", str(out), *extra]
    assert cli.main(args) == 2
    err = capsys.readouterr().err
    assert option in err and len(err.strip().splitlines()) == 1
    assert not out.exists()
