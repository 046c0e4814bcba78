"""Linearisation: trim, exact Jacobians, scaling invariance, theory, margins."""

from __future__ import annotations

import math

import casadi as ca
import numpy as np
import pytest
from scipy.optimize import brentq

from ehopt.linear.linearization import (
    SCALINGS,
    Margins,
    closed_loop,
    feedback_gain,
    linearize,
    loop_margins,
)
from ehopt.linear.rotary.analysis import hold_reference, hydraulics, linearization_record
from ehopt.linear.rotary.operating_points import OperatingSpec, trim
from ehopt.model.families.rotary_servo import controller_voltage, param_symbols, servo_model
from ehopt.model.presets import load_preset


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


# --- theory -----------------------------------------------------------------------
def test_merritt_hydraulic_frequency_and_damping(paper):
    plant = linearize(paper)
    hyd = hydraulics(plant)
    assert hyd.omega_h_rad_s == pytest.approx(203.0, abs=0.5)
    assert hyd.delta_h == pytest.approx(18.8, abs=0.1)
    assert hyd.mechanical_pole_rad_s == pytest.approx(-6.26, abs=0.01)
    assert hyd.valve_pole_rad_s == pytest.approx(-1 / paper.tau)
    # the poles of the Jacobian contain exactly these roots, the valve lag and the integrator
    poles = np.sort(np.linalg.eigvals(plant.A).real)
    expected = np.sort(
        [hyd.hydraulic_pole_rad_s, hyd.valve_pole_rad_s, hyd.mechanical_pole_rad_s, 0.0]
    )
    np.testing.assert_allclose(poles, expected, rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize("cond", [{}, {"omega": 30.0}, {"u": 0.5}, {"t_load": 2.0}])
def test_hydromechanical_quadratic_matches_merritt_closed_form(paper, cond):
    # s^2 + 2 delta_h omega_h s + omega_h^2 (1 + B Kce/Vm^2), Kce = Le + Kc at the point
    hyd = hydraulics(linearize(paper, trim(paper, **cond)))
    P = paper
    kce = hyd.kce_m3_s_pa
    a0 = 4 * P.Kh * P.Vm**2 / (P.Vc * P.J) * (1 + P.B * kce / P.Vm**2)
    a1 = (
        2
        * hyd.omega_h_rad_s
        * (
            kce / P.Vm * math.sqrt(P.Kh * P.J / P.Vc)
            + P.B / (4 * P.Vm) * math.sqrt(P.Vc / (P.Kh * P.J))
        )
    )
    assert hyd.a0_rad2_s2 == pytest.approx(a0, rel=1e-12)
    assert hyd.a1_rad_s == pytest.approx(a1, rel=1e-12)
    # Kc from the flow law: -dQ/dp = q * sign(q)/(2 Ps sqrt(1 - sign(q) p/Ps))
    op = trim(P, **cond)
    q, p = op.x[3], op.x[2]
    kc = abs(q) / (2 * P.Ps * math.sqrt(1 - np.sign(q) * p / P.Ps)) if q != 0 else 0.0
    assert hyd.kc_m3_s_pa == pytest.approx(kc, rel=1e-9, abs=1e-20)


def test_slow_pole_and_speed_gain_from_statics(paper):
    # Steady speed per volt: omega/Vx = Kx*Vm/(Vm^2 + B*Le) (leakage-dominated DC gain)
    plant = linearize(paper)
    rec = linearization_record(plant, 3.0, 3.0)
    P = paper
    assert rec["dc_gain_u_to_omega_rad_s_per_V"] == pytest.approx(
        P.Kx * P.Vm / (P.Vm**2 + P.B * P.Le), rel=1e-10
    )


# --- exact Jacobians ---------------------------------------------------------------
def _si(plant):
    S = np.diag(plant.scaling.factors)
    return S @ plant.A @ np.linalg.inv(S), S @ plant.B


@pytest.mark.parametrize(
    "cond", [{"omega": 30.0}, {"u": -0.4, "t_load": 0.5}, {"omega": -50.0, "t_load": -1.0}]
)
def test_jacobian_matches_central_differences_of_exact_model(paper, cond):
    op = trim(paper, **cond)
    assert op.regime.valve == "linear" and not op.regime.stuck and op.x[3] != 0
    plant = linearize(paper, op)
    A, B = _si(plant)
    f = servo_model("flow").function()
    mode = float(np.sign(op.x[1]))
    pv = paper.to_vector()

    def xdot(x, u, t):
        return np.asarray(f(x, u, t, mode, pv)).ravel()

    scale = np.array([1.0, 100.0, 1e6, 1e-4])
    fd_a = np.empty((4, 4))
    for j in range(4):
        h = 1e-6 * scale[j]
        e = np.zeros(4)
        e[j] = h
        fd_a[:, j] = (xdot(op.x + e, op.u, op.t_load) - xdot(op.x - e, op.u, op.t_load)) / (2 * h)
    h = 1e-6
    fd_b = np.column_stack(
        [
            (xdot(op.x, op.u + h, op.t_load) - xdot(op.x, op.u - h, op.t_load)) / (2 * h),
            (xdot(op.x, op.u, op.t_load + h) - xdot(op.x, op.u, op.t_load - h)) / (2 * h),
        ]
    )
    # compare column by column relative to each column's size
    for M, F in ((A, fd_a), (B, fd_b)):
        for j in range(M.shape[1]):
            np.testing.assert_allclose(M[:, j], F[:, j], rtol=0, atol=1e-6 * np.abs(F[:, j]).max())
    # and the exact model's own value vanishes at the trimmed point (omega' and p', q')
    np.testing.assert_allclose(xdot(op.x, op.u, op.t_load)[1:] / scale[1:], 0, atol=1e-8)


def test_closed_loop_equals_jacobian_of_nonlinear_closed_loop(paper):
    op = trim(paper, omega=30.0)
    kp, kd = 3.0, 2.0
    model = servo_model("flow")
    P = param_symbols(model.p)
    ref = ca.SX.sym("ref")
    u = controller_voltage(model.x, ref, kp, kd, P)
    xdot = ca.substitute(model.xdot, model.u, u)
    jac = ca.Function(
        "j", [model.x, ref, model.t_load, model.mode, model.p], [ca.jacobian(xdot, model.x)]
    )
    r0 = hold_reference(op, paper, kp, kd)
    A_nl = np.asarray(jac(op.x, r0, op.t_load, 1.0, paper.to_vector()))
    plant = linearize(paper, op)
    S = np.diag(plant.scaling.factors)
    A_cl = S @ closed_loop(plant, kp, kd).A @ np.linalg.inv(S)
    for j in range(4):
        np.testing.assert_allclose(
            A_cl[:, j], A_nl[:, j], rtol=1e-10, atol=1e-10 * np.abs(A_nl[:, j]).max()
        )


def test_poles_do_not_depend_on_scaling(paper):
    for cond in ({}, {"omega": 30.0}, {"t_load": 2.0}):
        op = trim(paper, **cond)
        pa = np.sort_complex(np.linalg.eigvals(linearize(paper, op, SCALINGS["MPa_Lmin"]).A))
        pb = np.sort_complex(np.linalg.eigvals(linearize(paper, op, SCALINGS["bar_1e-4"]).A))
        np.testing.assert_allclose(pa, pb, rtol=1e-10, atol=1e-9)
        za = linearize(paper, op, SCALINGS["MPa_Lmin"]).siso().zeros()
        zb = linearize(paper, op, SCALINGS["bar_1e-4"]).siso().zeros()
        np.testing.assert_allclose(np.sort_complex(za), np.sort_complex(zb), rtol=1e-8)


@pytest.mark.parametrize(
    ("spec", "why"),
    [
        (OperatingSpec(friction="stuck"), "stuck side"),
        (OperatingSpec(u=1.5), "saturated"),
    ],
)
def test_open_loop_points_report_no_margins(paper, spec, why):
    # stuck shaft or saturated amplifier: the valve input does not reach the load angle
    m = loop_margins(paper, 3.0, 3.0, spec)
    assert m.gain_margin == math.inf and m.phase_margin_deg == math.inf
    assert math.isnan(m.gain_crossover_rad_s) and math.isnan(m.bandwidth_rad_s) and not m.stable
    assert why in " ".join(m.linearization)
