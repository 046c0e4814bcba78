"""Linearisation: trim, exact Jacobians, scaling invariance, theory, margins."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.optimize import brentq

from ehopt.linearize import (
    SCALINGS,
    Margins,
    feedback_gain,
    linearize,
    loop_margins,
)
from ehopt.params import load_preset


@pytest.fixture(scope="module")
def paper():
    return load_preset("paper")


def _loop_response(plant, kp, kd, w):
    """L(jw) = K (jw I - A)^-1 B_u evaluated directly (no python-control)."""
    K = feedback_gain(plant, kp, kd)
    b = plant.B[:, :1]
    return (K @ np.linalg.solve(1j * w * np.eye(4) - plant.A, b))[0, 0]


@pytest.mark.parametrize(("kp", "kd"), [(3.0, 3.0), (1.0, 0.0), (10.0, 1.0)])
def test_loop_margins_match_direct_frequency_response(paper, kp, kd):
    m = loop_margins(paper, kp, kd)
    assert isinstance(m, Margins)
    plant = linearize(paper)
    # gain crossover by root finding on |L(jw)| = 1
    wgc = brentq(lambda w: abs(_loop_response(plant, kp, kd, w)) - 1, 1e-2, 1e5, xtol=1e-12)
    assert m.gain_crossover_rad_s == pytest.approx(wgc, rel=1e-8)
    ws = np.array([1e-3, wgc])
    phase = np.unwrap([np.angle(_loop_response(plant, kp, kd, w)) for w in ws])
    assert m.phase_margin_deg == pytest.approx(180 + np.degrees(phase[-1]), abs=1e-6)
    # phase crossover: arg L = -180 deg, found on an unwrapped grid then refined
    grid = np.logspace(-2, 5, 4000)
    ph = np.unwrap([np.angle(_loop_response(plant, kp, kd, w)) for w in grid])
    i = int(np.argmax(ph < -np.pi))
    assert i > 0
    wpc = brentq(lambda w: _loop_response(plant, kp, kd, w).imag, grid[i - 1], grid[i])
    assert m.phase_crossover_rad_s == pytest.approx(wpc, rel=1e-6)
    gm = 1 / abs(_loop_response(plant, kp, kd, wpc))
    assert m.gain_margin == pytest.approx(gm, rel=1e-6)
    assert m.gain_margin_db == pytest.approx(20 * math.log10(gm), rel=1e-6)
    assert m.stable == (m.gain_margin > 1)
    assert "slip side" in " ".join(m.linearization)


def test_margins_do_not_depend_on_scaling(paper):
    a = loop_margins(paper, 3.0, 3.0, scaling=SCALINGS["MPa_Lmin"])
    b = loop_margins(paper, 3.0, 3.0, scaling=SCALINGS["bar_1e-4"])
    for name in (
        "gain_margin",
        "phase_margin_deg",
        "gain_crossover_rad_s",
        "phase_crossover_rad_s",
        "bandwidth_rad_s",
        "stability_margin",
    ):
        assert getattr(a, name) == pytest.approx(getattr(b, name), rel=1e-9), name
    np.testing.assert_allclose(
        np.sort_complex(np.array(a.closed_loop_poles)),
        np.sort_complex(np.array(b.closed_loop_poles)),
        rtol=1e-9,
    )


def test_high_gain_p_loop_is_unstable(paper):
    # P-control: phase crossover exists; the gain margin is the factor to instability.
    m1 = loop_margins(paper, 1.0, 0.0)
    m2 = loop_margins(paper, 1.0 * m1.gain_margin * 1.01, 0.0)
    m3 = loop_margins(paper, 1.0 * m1.gain_margin * 0.99, 0.0)
    assert m1.stable and m3.stable and not m2.stable


@pytest.mark.parametrize("bad", [-1.0, math.nan, math.inf, "3"])
def test_loop_margins_rejects_bad_gain(paper, bad):
    with pytest.raises(ValueError, match="kp"):
        loop_margins(paper, bad, 1.0)
