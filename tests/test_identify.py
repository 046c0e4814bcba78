"""Identification: measured-data validation, recovery of known parameters from
synthetic data made by the EXACT simulator, confidence intervals, bias of the
smooth-model fit, identifiability warnings."""

from __future__ import annotations

import functools
import warnings

import numpy as np
import pytest

from ehopt.model import references
from ehopt.model.presets import load_preset
from ehopt.sim.closed_loop import simulate
from ehopt.sim.data import DataError, load_measurement, measurement
from ehopt.uq.identification import (
    Experiment,
    IdentifiabilityWarning,
    IdentificationError,
    identify,
)

P = load_preset("paper")
SIGMA_THETA = 5e-4  # rad: ~ a 12-bit position channel
SIGMA_U = 2e-3  # V


def synthetic(ref, t_final, kp=3.0, kd=3.0, seed=0, noise=True, params=P):
    """A closed-loop record from the exact (stick/slip) simulator, with white noise."""
    sim = simulate(params, kp, kd, ref, t_final)
    rng = np.random.default_rng(seed)
    s_th, s_u = (SIGMA_THETA, SIGMA_U) if noise else (1e-7, 1e-6)
    y = sim.position + s_th * rng.standard_normal(len(sim.t))
    u = sim.u + s_u * rng.standard_normal(len(sim.t))
    return Experiment(measurement(sim.t, sim.ref, y, u, origin="synthetic"), kp, kd)


def start_off(names, factor=1.3):
    return {n: getattr(P, n) * factor for n in names}


# ----------------------------------------------------------------------------- data


def write(tmp_path, text, name="d.csv"):
    path = tmp_path / name
    path.write_text(text)
    return path


def rows(n=30, fmt="{t},{r},{y}"):
    return "".join(fmt.format(t=i * 1e-3, r=1.0, y=0.01 * i) + "\n" for i in range(n))


def test_load_measurement_round_trip(tmp_path):
    e = synthetic(references.step(0.5), 0.1, noise=True)
    path = tmp_path / "m.csv"
    e.data.to_csv(path)
    m = load_measurement(path)
    assert m.n == e.data.n
    np.testing.assert_allclose(m.position, e.data.position, rtol=1e-11, atol=1e-14)
    np.testing.assert_allclose(m.u, e.data.u, rtol=1e-11, atol=1e-14)


def test_load_measurement_reads_simulate_csv(tmp_path):
    # the CSV of `ehopt simulate` (extra columns omega, p_load, q) is accepted
    sim = simulate(P, 3, 3, references.step(0.2), 0.05)
    path = tmp_path / "sim.csv"
    sim.to_csv(path)
    m = load_measurement(path)
    np.testing.assert_allclose(m.position, sim.position, rtol=1e-9, atol=1e-12)
    assert m.u is not None


def test_missing_column_is_named(tmp_path):
    path = write(tmp_path, "t,ref,theta\n" + rows())
    with pytest.raises(DataError, match=r"missing column\(s\) \['theta_load'\]"):
        load_measurement(path)


def test_nan_row_is_named_by_file_line(tmp_path):
    body = rows().splitlines()
    body[6] = "0.006,1.0,nan"  # data row 6 is file line 8 (header = line 1)
    path = write(tmp_path, "t,ref,theta_load\n" + "\n".join(body) + "\n")
    with pytest.raises(DataError, match=r"column 'theta_load' is not finite .* at line 8"):
        load_measurement(path)


def test_empty_cell_is_nan_and_named(tmp_path):
    body = rows().splitlines()
    body[3] = "0.003,,0.03"
    path = write(tmp_path, "t,ref,theta_load\n" + "\n".join(body) + "\n")
    with pytest.raises(DataError, match=r"column 'ref' .* at line 5"):
        load_measurement(path)


def test_non_monotonic_time_names_the_line(tmp_path):
    body = rows().splitlines()
    body[10] = "0.005,1.0,0.1"
    path = write(tmp_path, "t,ref,theta_load\n" + "\n".join(body) + "\n")
    with pytest.raises(DataError, match=r"strictly increasing; line 12 has t = 0.005 s"):
        load_measurement(path)


def test_text_cell_names_line_and_column(tmp_path):
    body = rows().splitlines()
    body[2] = "0.002,1.0,abc"
    path = write(tmp_path, "t,ref,theta_load\n" + "\n".join(body) + "\n")
    with pytest.raises(DataError, match=r"line 4: column 'theta_load' = 'abc' is not a number"):
        load_measurement(path)


def test_too_short_and_duplicate_and_ragged(tmp_path):
    with pytest.raises(DataError, match="too short: 5 samples"):
        load_measurement(write(tmp_path, "t,ref,theta_load\n" + rows(5)))
    with pytest.raises(DataError, match=r"duplicate column\(s\) \['ref'\]"):
        load_measurement(write(tmp_path, "t,ref,ref,theta_load\n" + rows(), "b.csv"))
    with pytest.raises(DataError, match="line 3: 2 fields, the header has 3"):
        load_measurement(write(tmp_path, "t,ref,theta_load\n0,1,0\n0.001,1\n", "c.csv"))
    with pytest.raises(DataError, match="does not exist"):
        load_measurement(tmp_path / "nope.csv")
    late = "".join(f"{0.5 + i * 1e-3},1.0,0.0\n" for i in range(30))
    with pytest.raises(DataError, match="must start at 0 s"):
        load_measurement(write(tmp_path, "t,ref,theta_load\n" + late, "d.csv"))


def test_noise_estimate_is_model_free():
    # third differences cancel the response; the MAD ignores the step corner
    e = synthetic(references.step(1.0), 0.5, noise=True)
    assert e.data.noise_estimate() == pytest.approx(SIGMA_THETA, rel=0.1)
    assert e.data.noise_estimate("u") == pytest.approx(SIGMA_U, rel=0.1)


def test_bad_identification_input_is_named():
    e = synthetic(references.step(1.0), 0.05)
    with pytest.raises(IdentificationError, match="unknown parameter 'Lx'"):
        identify(e, P, ["Lx"])
    with pytest.raises(IdentificationError, match="Ks is an electronics"):
        identify(e, P, ["Ks"])
    with pytest.raises(IdentificationError, match="initial Tc = -1"):
        identify(e, P, ["Tc"], initial={"Tc": -1.0})
    with pytest.raises(IdentificationError, match="kd = -1"):
        identify(Experiment(e.data, 3.0, -1.0), P, ["Tc"])


# ----------------------------------------------------------------------------- recovery

FIT = ("Le", "Tc", "B")
RISE = (references.step(2.0), 0.3)  # a large fast step: the saturated slew and the landing


def check_recovered(res, names=FIT, z_max=3.0):
    """Every true value inside the stated interval (z_max standard deviations)."""
    assert res.success, res.status
    for name in names:
        truth = getattr(P, name)
        z = (res.value(name) - truth) / res.std[res.names.index(name)]
        assert abs(z) < z_max, (
            f"{name}: estimate {res.value(name):.5g}, truth {truth:.5g}, z {z:.2f}"
        )
        lo, hi = res.interval(name)
        assert lo < hi


@functools.cache
def fast_step_fit():
    """The fit of `FIT` to the noisy fast step from 30 % off: one solve for the tests that
    read it (the result is frozen; warnings, if any, are raised by the solve itself)."""
    return identify(synthetic(*RISE), P, FIT, initial=start_off(FIT))


def test_recovers_friction_and_leakage_from_a_fast_step():
    res = fast_step_fit()
    check_recovered(res)
    assert res.all_identifiable and not res.issues
    # the noise level is re-estimated from the residuals
    assert res.noise_std["theta_load"] == pytest.approx(SIGMA_THETA, rel=0.15)
    assert res.noise_std["u"] == pytest.approx(SIGMA_U, rel=0.15)
    # the estimates moved from the 30 % wrong start to within a few % of the truth
    assert np.all(np.abs(res.estimate / res.initial - 1 / 1.3) < 0.05)


@pytest.mark.slow
def test_recovers_parameters_from_a_slow_sine():
    # one period of the study's quick slow sine (0.2 rad at 4 Hz, 251 samples): no
    # saturation, two speed reversals through stick/slip, as a slower sine has
    e = synthetic(references.sine(0.2, 4.0), 0.25, seed=1)
    res = identify(e, P, FIT, initial=start_off(FIT))
    check_recovered(res)
    assert res.all_identifiable


@pytest.mark.slow
def test_smooth_model_bias_is_below_the_confidence_interval():
    # Fit noise-free exact data: what remains is the smooth-vs-exact model bias. The clean
    # fit starts at the noisy fit's estimates (the same optimum in fewer iterations, as in
    # the study's quick run), the noisy fit 30 % off the truth.
    noisy = fast_step_fit()
    start = {name: noisy.value(name) for name in FIT}
    clean = identify(synthetic(*RISE, noise=False), P, FIT, initial=start, warn=False)
    assert clean.success and noisy.success
    for name in FIT:
        i = clean.names.index(name)
        bias = abs(clean.estimate[i] - getattr(P, name))
        half_width = 1.96 * noisy.std[i]
        assert bias < 0.5 * half_width, f"{name}: bias {bias:.3g} vs CI half-width {half_width:.3g}"


def test_warns_when_friction_is_not_separable_from_a_fast_step():
    # During the saturated slew Coulomb and viscous friction act as one torque
    # Tc + B*omega at nearly one speed: with the leakage known, the step
    # cannot tell them apart, and the result must say so.
    names = ("Tc", "B", "Kh", "tau")
    with pytest.warns(IdentifiabilityWarning, match="Tc and B are not separately identifiable"):
        res = identify(synthetic(*RISE), P, names)
    assert res.success
    flags = dict(zip(res.names, res.identifiable, strict=True))
    assert not flags["Tc"] and not flags["B"]
    assert abs(res.correlation[0, 1]) > 0.98
    assert any("Tc and B" in msg for msg in res.issues)


def test_no_warning_escapes_when_disabled():
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        res = identify(synthetic(*RISE), P, ("Tc", "B", "Kh", "tau"), warn=False)
    assert not res.all_identifiable  # still flagged in the result


# ----------------------------------------------------------------------------- CLI


def test_cli_identify_on_a_csv(tmp_path, capsys):
    from ehopt.cli import main

    path = tmp_path / "rise.csv"
    synthetic(*RISE).data.to_csv(path)
    rc = main(
        [
            "identify",
            str(path),
            "--kp",
            "3",
            "--kd",
            "3",
            "--estimate",
            "Tc,Le",
            "--initial",
            "Tc=0.3",
            "--json",
        ]
    )
    out = capsys.readouterr()
    assert rc == 0, out.err
    import json

    data = json.loads(out.out)
    assert data["success"]
    est = {r["name"]: r for r in data["parameters"]}
    assert abs(est["Tc"]["estimate"] - P.Tc) < 3 * est["Tc"]["std"]


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--estimate", "Tc,Qq"], "unknown parameter 'Qq'"),
        (["--initial", "B=1"], "--initial 'B=1': expected NAME=VALUE with NAME in --estimate"),
        (["--kp", "-1"], "--kp -1.0: must be a finite number >= 0"),
        (["--set", "Tc=-1"], "Tc = -1"),
    ],
)
def test_cli_identify_bad_input_exit_2(tmp_path, capsys, extra, message):
    from ehopt.cli import main

    path = tmp_path / "rise.csv"
    synthetic(references.step(1.0), 0.05).data.to_csv(path)
    args = ["identify", str(path), "--kp", "3", "--estimate", "Tc", *extra]
    assert main(args) == 2
    assert message in capsys.readouterr().err


def test_cli_identify_bad_csv_names_the_line(tmp_path, capsys):
    from ehopt.cli import main

    path = write(tmp_path, "t,ref,theta_load\n" + rows().replace("0.005,1.0,0.05", "0.005,1.0,nan"))
    assert main(["identify", str(path), "--kp", "3"]) == 2
    assert "at line 7" in capsys.readouterr().err


@pytest.mark.slow
def test_identify_study_quick(tmp_path):
    import json
    import os
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    out = tmp_path / "ident"
    env = {**os.environ, "MPLBACKEND": "Agg"}
    done = subprocess.run(
        [sys.executable, str(root / "studies" / "identify.py"), "--quick", "--out", str(out)],
        capture_output=True,
        text=True,
        env=env,
        timeout=900,
        check=False,
    )
    assert done.returncode == 0, done.stderr[-2000:]
    s = json.loads((out / "summary.json").read_text())
    assert s["success"]
    assert set(s["experiments"]) == {"fast_step", "slow_sine"}
    # the written record is a valid measurement for `ehopt identify`
    assert load_measurement(out / "fast_step.csv").n == 301
    assert (out / "fits.png").stat().st_size > 1000
    # the report is the builder's, from the saved folder (HTML + Markdown twin)
    assert "# Parameter identification" in (out / "report.md").read_text()
    assert 'id="estimates"' in (out / "report.html").read_text()
