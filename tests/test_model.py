"""Symbolic model: both state forms, the paper's literal eq. (8), friction modes."""

import casadi as ca
import numpy as np
import pytest

from ehopt.model.families.rotary_servo import (
    controller_voltage,
    flow_to_eq8,
    param_symbols,
    servo_model,
)
from ehopt.model.family import Smoothing
from ehopt.model.presets import load_preset

RNG = np.random.default_rng(0)


def _closed_loop_fn(form, params, kp, kd, smoothing=None):
    """f(x, ref, mode) -> xdot of the closed loop, numeric params and gains."""
    m = servo_model(form, smoothing)
    P = param_symbols(m.p)
    ref = ca.SX.sym("ref")
    u = controller_voltage(m.x, ref, kp, kd, P)
    xdot = ca.substitute(m.xdot, ca.vertcat(m.u, m.t_load), ca.vertcat(u, 0))
    xdot = ca.substitute(xdot, m.p, ca.DM(params.to_vector()))
    return ca.Function("f", [m.x, ref, m.mode], [xdot])


def _paper_eq8_x4dot(x, u1, p, k_theta, k_omega):
    """Eq. (8) of the paper, term by term, as printed (sgn V_x of the drive)."""
    x1, x2, x3, x4 = x
    Vx = p.Ka * (u1 - k_theta * p.Ks * x1 / p.n - k_omega * p.Kt * x2)
    s = np.sign(1 - np.sign(Vx) * x3 / p.Ps) * np.sqrt(abs(1 - np.sign(Vx) * x3 / p.Ps))
    c = 4 * p.Kh / (p.tau * p.Vc)
    return (
        -x1 * c * p.Kx * p.Ka * k_theta * p.Ks / p.n * s
        + x2 * c * (p.tau * p.Vm * p.B / p.J - p.Vm - p.Kx * p.Ka * p.Kt * k_omega * s)
        - x3 * (4 * p.Kh * p.Vm**2 / (p.J * p.Vc) + 4 * p.Kh * p.Le / (p.tau * p.Vc))
        - x4 * (1 / p.tau + 4 * p.Kh * p.Le / p.Vc)
        + 4 * p.Kh * p.Vm / (p.J * p.Vc) * p.Tc * np.sign(x2)
        + c * p.Kx * p.Ka * u1 * s
    )


def _random_states(n=20):
    return np.column_stack(
        [
            RNG.uniform(-5, 5, n),  # theta [rad]
            RNG.uniform(-50, 50, n),  # omega [rad/s]
            RNG.uniform(-4e6, 4e6, n),  # p_load [Pa]
            RNG.uniform(-1e-4, 1e-4, n),  # q or dp_load (rescaled below)
        ]
    )


def test_eq8_form_is_the_papers_eq8():
    # Eq. (8) uses sgn(Vx) for the pressure-drop factor; our eq8 form uses the sign of the
    # flow Kx*Vx (physical for Kx < 0). With positive Kx and Ka both agree, so the
    # printed equation must match term by term (here Kp plays K_theta, Kd plays K_omega;
    # the reference voltage u1 = Kp*Vi because our Kp also multiplies Vi).
    p = load_preset().with_(Kx=1.36e-4, Ka=1.0, u_max=100.0)
    kp, kd = 0.8, 0.5
    f = _closed_loop_fn("eq8", p, kp, kd)
    for x in _random_states():
        x = x * [1, 1, 1, 1e8 / 1e-4]  # dp_load in Pa/s
        x[2] = np.clip(x[2], -0.9 * p.Ps, 0.9 * p.Ps)
        ref = RNG.uniform(-1, 1)
        mode = np.sign(x[1])
        xdot = np.asarray(f(x, ref, mode)).ravel()
        paper = _paper_eq8_x4dot(x, kp * p.Ks * ref, p, kp, kd)
        assert xdot[3] == pytest.approx(paper, rel=1e-9, abs=1e-3)
        assert xdot[2] == x[3]
        assert xdot[1] == pytest.approx((p.Vm * x[2] - p.B * x[1] - p.Tc * mode) / p.J)


def test_eq8_drops_the_derivative_of_the_sqrt_factor():
    # Differentiating p_load' of the flow form along its own trajectory gives
    # c_h*(q'*F + q*F'(p_load)*p_load' - Vm*omega' - Le*p_load''). Eq. (8) has only the
    # q'*F part: the difference is exactly c_h*q*dF/dp*p_load'.
    p = load_preset()
    flow = _closed_loop_fn("flow", p, 3.0, 3.0)
    eq8 = _closed_loop_fn("eq8", p, 3.0, 3.0)
    m = servo_model("flow")
    P = param_symbols(m.p)
    F = ca.sign(1 - ca.sign(m.x[3]) * m.x[2] / P["Ps"]) * ca.sqrt(
        ca.fabs(1 - ca.sign(m.x[3]) * m.x[2] / P["Ps"])
    )
    dF = ca.Function("dF", [m.x, m.p], [ca.jacobian(F, m.x[2])])
    ch = 4 * p.Kh / p.Vc
    gaps = []
    for x in _random_states():
        x[3] = abs(x[3])  # flow direction must agree with the drive's (Kx < 0, Ka < 0)
        ref = x[0] / p.n + 2.0  # large positive error: u = Ka*(...) < 0, Kx*Vx > 0
        mode = np.sign(x[1])
        xd = np.asarray(flow(x, ref, mode)).ravel()
        z = flow_to_eq8(x, p)
        zd = np.asarray(eq8(z, ref, mode)).ravel()
        assert zd[2] == pytest.approx(xd[2], rel=1e-12)  # same p_load'
        # p_load'' along the flow form (chain rule on p_load' = c_h(qF - Vm w - Le p))
        Fx = z[3] / ch + p.Vm * x[1] + p.Le * x[2]  # = q*F
        dFdp = float(dF(x, p.to_vector()))
        pdd_flow = ch * (xd[3] * Fx / x[3] + x[3] * dFdp * xd[2] - p.Vm * xd[1] - p.Le * xd[2])
        dropped = ch * x[3] * dFdp * xd[2]
        assert zd[3] == pytest.approx(pdd_flow - dropped, rel=1e-9, abs=1e-6 * abs(pdd_flow))
        gaps.append(abs(dropped) / abs(pdd_flow))
    # the dropped term matters: not a rounding-level difference at high pressure rates
    assert max(gaps) > 1e-3


def test_forms_agree_at_low_pressure():
    # With p_load << Ps the sqrt factor is ~1 and its derivative ~0: the two forms coincide.
    p = load_preset()
    flow = _closed_loop_fn("flow", p, 3.0, 3.0)
    eq8 = _closed_loop_fn("eq8", p, 3.0, 3.0)
    x = np.array([0.1, 5.0, 1e3, -2e-6])
    xd = np.asarray(flow(x, 0.5, 1)).ravel()
    zd = np.asarray(eq8(flow_to_eq8(x, p), 0.5, 1)).ravel()
    assert zd[:3] == pytest.approx(xd[:3], rel=1e-12)
    ch = 4 * p.Kh / p.Vc
    pdd_flow = ch * (xd[3] - p.Vm * xd[1] - p.Le * xd[2])  # F ~ 1, F' ~ 0
    assert zd[3] == pytest.approx(pdd_flow, rel=2e-3)


def test_friction_modes_and_smooth_friction():
    p = load_preset()
    m = servo_model("flow")
    f = m.function()
    x = np.array([0.0, 0.0, 2e5, 0.0])  # below breakaway: Vm*p = 0.14 N m < Tc
    stuck = np.asarray(f(x, 0.0, 0.0, 0, p.to_vector())).ravel()
    assert stuck[0] == 0.0 and stuck[1] == 0.0
    for mode in (-1, 1):
        slip = np.asarray(f(x, 0.0, 0.0, mode, p.to_vector())).ravel()
        assert slip[1] == pytest.approx((p.Vm * 2e5 - p.Tc * mode) / p.J)
    smooth = servo_model("flow", Smoothing(speed=1e-3)).function()
    x_moving = np.array([0.0, 1.0, 2e5, 0.0])
    sd = np.asarray(smooth(x_moving, 0.0, 0.0, 0, p.to_vector())).ravel()
    assert sd[1] == pytest.approx((p.Vm * 2e5 - p.B - p.Tc) / p.J, rel=1e-5)


def test_saturation_deadband_and_lag_in_valve_equation():
    p = load_preset().with_(beta=0.1)
    f = servo_model("flow").function()
    x = np.zeros(4)
    for u, vx in [(0.05, 0.0), (0.5, 0.4), (5.0, 0.9), (-5.0, -0.9)]:
        qdot = float(f(x, u, 0.0, 0, p.to_vector())[3])
        assert qdot == pytest.approx(p.Kx * vx / p.tau)


def test_steady_state_flow_balance():
    # At rest with the valve holding pressure, q*F(p) = Le*p is an equilibrium of p_load.
    p = load_preset()
    f = servo_model("flow").function()
    p_load = 3e5
    q = p.Le * p_load / np.sqrt(1 - p_load / p.Ps)  # q > 0 feeds the high-pressure side
    xdot = np.asarray(f([0, 0, p_load, q], 0.0, 0.0, 0, p.to_vector())).ravel()
    assert xdot[2] == pytest.approx(0.0, abs=1e-9 * 4 * p.Kh / p.Vc * q)


def test_bad_form_and_smoothing():
    with pytest.raises(ValueError, match="form = 'eq9'"):
        servo_model("eq9")
    with pytest.raises(ValueError, match="Smoothing.speed = 0.0"):
        Smoothing(speed=0.0)
