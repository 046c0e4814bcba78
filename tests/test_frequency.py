"""Nonlinear sine sweeps vs the linear Bode; small steps; root loci; the study."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import control as ct
import numpy as np
import pytest

from ehopt.linear.frequency import closed_loop_sweep, first_harmonic
from ehopt.linear.linearization import closed_loop, linearize, reference_path
from ehopt.linear.rotary.analysis import gain_locus, step_comparison
from ehopt.linear.rotary.operating_points import trim
from ehopt.model.presets import load_preset

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def paper():
    return load_preset("paper")


def test_first_harmonic_of_a_known_signal():
    f, n = 2.0, 3
    t = np.linspace(0, n / f, 300 * n + 1)
    y = 0.7 * np.sin(2 * np.pi * f * t + 0.4) + 0.2 * np.sin(6 * np.pi * f * t) + 1.5
    c = first_harmonic(t, y, f)
    assert abs(c) == pytest.approx(0.7, rel=1e-12)
    assert np.angle(c) == pytest.approx(0.4 - np.pi / 2, abs=1e-12)
    with pytest.raises(ValueError, match="whole number"):
        first_harmonic(t[:-50], y[:-50], f)


def _linear_bode(plant, kp, kd, f_hz):
    h = np.asarray(ct.frequency_response(reference_path(plant, kp, kd), 2 * np.pi * f_hz).complex)
    return np.abs(h.ravel()), np.degrees(np.unwrap(np.angle(h.ravel())))


def test_sweep_without_friction_matches_linear_bode(paper):
    # Tc = 0 and a small amplitude: no nonlinearity is active, the first harmonic is the Bode.
    p = paper.with_(Tc=0.0)
    f = np.array([0.5, 3.0, 20.0])
    sw = closed_loop_sweep(p, 3.0, 3.0, [0.002, 0.0005], f, periods=2)
    mag, ph = _linear_bode(linearize(p), 3.0, 3.0, f)
    np.testing.assert_allclose(sw.gain[1], mag, rtol=2e-3)
    np.testing.assert_allclose(sw.phase_deg[1], ph, atol=0.2)
    assert np.all(sw.saturated_fraction == 0) and np.all(sw.distortion < 5e-3)
    # What is left is the flow-direction kink of the sqrt law (Kc ~ |q|): first order in the
    # amplitude, so the gap to the linear Bode shrinks ~4x from 0.002 to 0.0005 rad.
    gap = np.abs(sw.gain - mag)
    assert 3 < gap[0, 2] / gap[1, 2] < 5


def test_sweep_shows_friction_and_saturation(paper):
    f = np.array([0.5, 20.0])
    sw = closed_loop_sweep(paper, 3.0, 3.0, [0.003, 0.01, 1.0], f, periods=2)
    mag, _ = _linear_bode(linearize(paper), 3.0, 3.0, f)
    # 0.003 rad asks for ~0.03 V, below the ~0.065 V breakaway: the shaft never moves.
    assert np.all(sw.gain[0] == 0) and np.all(np.isnan(sw.phase_deg[0]))
    assert np.all(sw.stuck_fraction[0] == 1)
    # 0.01 rad moves with stick-slip: gain well below the linear one
    assert np.all(sw.gain[1] < 0.6 * mag) and np.all(sw.stuck_fraction[1] > 0.1)
    # 1 rad at 20 Hz saturates the amplifier and loses gain against the linear model
    assert sw.saturated_fraction[2, 1] > 0.5 and sw.gain[2, 1] < 0.5 * mag[1]
    assert sw.gain[2, 0] == pytest.approx(mag[0], rel=0.05)  # slow and large: near linear
    assert sw.u_amplitude_v[2, 1] <= paper.u_max * 4 / math.pi + 1e-9  # square-wave bound


def test_sweep_rejects_bad_grid(paper):
    with pytest.raises(ValueError, match="frequencies_hz"):
        closed_loop_sweep(paper, 3.0, 3.0, [0.1], [0.0])
    with pytest.raises(ValueError, match="amplitudes_rad"):
        closed_loop_sweep(paper, 3.0, 3.0, [], [1.0])


def test_small_step_linear_vs_exact_without_friction(paper):
    p = paper.with_(Tc=0.0)
    big = step_comparison(p, 3.0, 3.0, 0.01, 0.4)
    small = step_comparison(p, 3.0, 3.0, 0.001, 0.4)
    assert big.relative_error < 5e-3 and small.relative_error < 5e-4
    # the mismatch is second order in the amplitude: the linearisation is exact to first order
    assert 50 < big.max_abs_error / small.max_abs_error < 200


def test_small_step_about_a_slipping_point_with_friction(paper):
    # slewing at 30 rad/s with Table 1 friction: Coulomb is a constant torque, no events
    c = step_comparison(paper, 3.0, 3.0, 0.01, 0.4, trim(paper, omega=30.0))
    assert c.friction_events == 0 and c.relative_error < 5e-3
    # at rest the same step stalls in friction: the linear model is far off
    stall = step_comparison(paper, 3.0, 3.0, 0.01, 0.4)
    assert stall.relative_error > 0.3


@pytest.mark.parametrize(("vary", "fixed"), [("kp", 3.0), ("kd", 3.0), ("kp", 0.0)])
def test_root_locus_matches_closed_loop_eigenvalues(paper, vary, fixed):
    plant = linearize(paper)
    gains = np.array([0.0, 0.5, 3.0, 40.0])
    locus = gain_locus(plant, vary, fixed, gains)
    for g, roots in zip(gains, locus.loci, strict=True):
        kp, kd = (g, fixed) if vary == "kp" else (fixed, g)
        eig = np.linalg.eigvals(closed_loop(plant, kp, kd).A)
        np.testing.assert_allclose(
            np.sort_complex(roots), np.sort_complex(eig), rtol=1e-6, atol=1e-6
        )


@pytest.mark.slow
def test_study_quick(tmp_path):
    out = tmp_path / "lin"
    # a bare environment, but this tree's package (not whichever ehopt is installed)
    env = {"MPLBACKEND": "Agg", "PATH": "/usr/bin:/bin", "PYTHONPATH": str(ROOT)}
    subprocess.run(
        [sys.executable, str(ROOT / "studies" / "linearize.py"), "--quick", "--out", str(out)],
        check=True,
        env=env,
        capture_output=True,
    )
    summary = json.loads((out / "summary.json").read_text())
    lin = json.loads((out / "linearization.json").read_text())
    for key in ("A", "B", "C", "D", "states", "state_units", "inputs", "outputs", "poles_rad_s"):
        assert key in lin
    assert lin["omega_h_rad_s"] == pytest.approx(203.0, abs=0.5)
    assert summary["theory_check"]["a0_rel_error"] < 1e-10
    assert summary["scaling_check"]["max_relative_difference"] < 1e-8
    for fig in summary["figures"]:
        assert (out / fig).stat().st_size > 10_000
