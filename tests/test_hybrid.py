"""Tests of the event-driven stick/slip simulation (`ehopt.sim.hybrid` through `simulate`).

- the friction stall band: the exact model stops with the error the breakaway
  voltage predicts, where a smoothed friction creeps on (it must not hide stiction);
- a drive below breakaway never moves at all;
- the breakaway time against the analytic pressure build-up;
- failures raise `SimulationError` with the time, never a result with NaN in it.
"""

import functools
import math

import casadi as ca
import numpy as np
import pytest
from scipy.optimize import brentq

import ehopt.sim.closed_loop as sim
from ehopt.model import references as refs
from ehopt.model.families import ROTARY
from ehopt.model.families.rotary_servo import controller_voltage, param_symbols, servo_model
from ehopt.model.family import Smoothing
from ehopt.model.presets import load_preset
from ehopt.sim.closed_loop import simulate
from ehopt.sim.hybrid import HybridIntegrator, SimulationError
from ehopt.sim.rotary.scipy_reference import simulate_scipy


@pytest.fixture(scope="module")
def paper():
    return load_preset("paper")


def stall_margin(p):
    """|Vx| at a stall is at most breakaway/F, F = sqrt(1 - Tc/(Vm Ps)) the load factor there."""
    return p.breakaway_voltage / math.sqrt(1.0 - p.Tc / (p.Vm * p.Ps))


# --- stiction -----------------------------------------------------------------------


@pytest.mark.parametrize("kp", [0.3, 1.0])
def test_low_gain_p_loop_stalls_in_band(paper, kp):
    """P-loop: the motor sticks for good with |Ka*Kp*Ks*e| within the breakaway band."""
    exact = simulate(paper, kp, 0.0, refs.step(1.0), 3.0)
    assert exact.modes[-1] == 0
    last = exact.events[-1]
    assert last.mode_after == 0 and last.t < 2.0
    stuck = exact.t > last.t
    assert np.all(exact.x[stuck, 1] == 0.0)  # omega exactly 0
    assert np.all(exact.x[stuck, 0] == exact.x[-1, 0])  # theta frozen
    e = 1.0 - exact.position[-1]
    drive = abs(paper.Ka * kp * paper.Ks * e)
    assert drive <= stall_margin(paper)
    assert drive > 0.3 * paper.breakaway_voltage  # measured: 0.70 (kp 0.3), 0.37 (kp 1)
    assert abs(e) > 5e-3  # a real steady-state error (4.4 % and 0.69 % of the step)

    smooth = simulate(paper, kp, 0.0, refs.step(1.0), 3.0, smoothing=Smoothing())
    e_smooth = 1.0 - smooth.position
    # the smooth friction is a viscous drag Tc/w near omega = 0: it creeps towards zero error
    assert abs(e_smooth[-1]) < 0.7 * abs(e)  # measured 0.55 (kp 0.3), 0.22 (kp 1) at 3 s
    assert smooth.x[-1, 1] != 0.0
    assert abs(e_smooth[-1]) < abs(e_smooth[-500])  # still creeping in the last 0.5 s


def test_stall_error_matches_scipy(paper):
    """The independent solve_ivp simulator stalls at the same place."""
    ours = simulate(paper, 0.3, 0.0, refs.step(1.0), 2.0)
    theirs = simulate_scipy(paper, 0.3, 0.0, refs.step(1.0), 2.0, method="BDF")
    assert theirs.modes[-1] == 0
    assert ours.position[-1] == pytest.approx(theirs.position[-1], abs=1e-6)


@pytest.mark.parametrize("kp", [0.005, 0.015])
def test_drive_below_breakaway_never_moves(paper, kp):
    """|Vx| below breakaway from rest: the pressure builds, but theta stays exactly 0."""
    res = simulate(paper, kp, 0.0, refs.step(1.0), 1.0)
    assert abs(res.u[0]) < paper.breakaway_voltage
    assert np.all(res.modes == 0) and res.events == ()
    assert np.all(res.x[:, 0] == 0.0) and np.all(res.x[:, 1] == 0.0)
    torque = paper.Vm * res.x[-1, 2]
    assert 0.0 < abs(torque) <= paper.Tc  # pressurised, but below the stiction torque


def test_drive_just_above_breakaway_moves(paper):
    """|Vx| = 0.0688 V, just above breakaway/F = 0.0662 V: it breaks away."""
    res = simulate(paper, 0.02, 0.0, refs.step(1.0), 1.0)
    assert abs(res.u[0]) > stall_margin(paper)
    assert res.events and res.events[0].mode_before == 0
    assert res.position[-1] > 0.01


def test_breakaway_time_analytic(paper):
    """Stuck from rest with a constant saturated drive and F = 1 (Ps -> inf), the pressure
    is p(t) = c K [(1 - e^{-at})/a - (e^{-bt} - e^{-at})/(a - b)]; breakaway at Vm p = Tc."""
    p = paper.with_(Ps=1e12)
    res = simulate(p, 3.0, 3.0, refs.step(1.0), 0.01)
    c, a, b = 4 * p.Kh / p.Vc, 4 * p.Kh * p.Le / p.Vc, 1 / p.tau
    K = p.Kx * res.u[0]  # saturated drive, q -> K
    assert abs(res.u[0]) == p.u_max

    def torque_margin(t):
        pl = c * K * ((1 - math.exp(-a * t)) / a - (math.exp(-b * t) - math.exp(-a * t)) / (a - b))
        return p.Vm * pl - p.Tc

    t_b = brentq(torque_margin, 1e-9, 0.01, xtol=1e-15)
    assert res.events[0].t == pytest.approx(t_b, abs=1e-9)  # located to ~machine precision


def test_zero_coulomb_friction(paper):
    """Tc = 0: no stiction; only the start (from rest) and speed reversals are events."""
    p = paper.with_(Tc=0.0)
    ours = simulate(p, 1.0, 0.0, refs.step(1.0), 1.0)
    assert ours.events[0].mode_before == 0
    assert all(e.mode_after != 0 for e in ours.events)
    theirs = simulate_scipy(p, 1.0, 0.0, refs.step(1.0), 1.0, method="BDF")
    assert np.max(np.abs(ours.position - theirs.position)) < 20 * 1e-8 * 1.5


# --- failures -----------------------------------------------------------------------


def closed_loop_rhs(poison_after=None):
    """Closed-loop RHS ``(x, t, mode, w)`` built from the public model API."""
    m = servo_model()
    P = param_symbols(m.p)
    t, kp, kd = ca.SX.sym("t"), ca.SX.sym("kp"), ca.SX.sym("kd")
    w = ca.vertcat(m.p, kp, kd)
    u = controller_voltage(m.x, refs.step(1.0).expr(t), kp, kd, P)
    xdot = ca.substitute(m.xdot, ca.vertcat(m.u, m.t_load), ca.vertcat(u, 0))
    if poison_after is not None:
        xdot = ca.if_else(t > poison_after, np.nan * xdot, xdot)
    return ca.Function("cl", [m.x, t, m.mode, w], [xdot]), w.numel(), m.state_scale


def run_integrator(paper, integ, t_final=1.0):
    t = np.arange(round(t_final / 1e-3) + 1) * 1e-3
    return integ.run(np.zeros(4), t, np.concatenate([paper.to_vector(), [3.0, 3.0]]), paper)


def test_too_few_steps_raises(paper):
    rhs, n_w, scale = closed_loop_rhs()
    integ = HybridIntegrator(rhs, n_w, scale, family=ROTARY, max_steps=20)
    with pytest.raises(SimulationError, match=r"t = 0 s .*CV_TOO_MUCH_WORK") as info:
        run_integrator(paper, integ)
    assert info.value.t_fail == 0.0


def test_nan_rhs_raises_with_time(paper):
    """The RHS turns NaN after 0.5 s: the error names the start of the failing call."""
    rhs, n_w, scale = closed_loop_rhs(poison_after=0.5)
    integ = HybridIntegrator(rhs, n_w, scale, family=ROTARY, max_steps=2000)  # fail fast
    with pytest.raises(SimulationError) as info:
        run_integrator(paper, integ)
    t_fail = info.value.t_fail
    assert 0.5 - 0.05 <= t_fail <= 0.5  # calls span at most 50 samples of 1 ms
    assert f"t = {t_fail:.6g} s" in str(info.value)


def test_absurd_valid_params_fail_cleanly(paper):
    """Ps = 1e-3 Pa is a valid parameter set on which CVODES cannot advance."""
    with pytest.raises(SimulationError, match="CVODES failed integrating from t = ") as info:
        simulate(paper.with_(Ps=1e-3), 3.0, 3.0, refs.step(1.0), 0.5)
    assert 0.0 <= info.value.t_fail < 0.5


@pytest.fixture
def fresh_cache():
    sim._closed_loop.cache_clear()
    yield
    sim._closed_loop.cache_clear()


def test_simulate_max_steps_raises(paper, monkeypatch, fresh_cache):
    monkeypatch.setattr(sim, "HybridIntegrator", functools.partial(HybridIntegrator, max_steps=20))
    with pytest.raises(SimulationError) as info:
        simulate(paper, 3.0, 3.0, refs.step(1.0), 1.0)
    assert isinstance(info.value, RuntimeError) and info.value.t_fail == 0.0


class _NaNAfter(HybridIntegrator):
    """Integrator whose CVODES calls return NaN states from t0 >= 0.3 s (no error code)."""

    def _call(self, fn, z, t0, h, mode, w):
        if t0 >= 0.3:
            real = fn
            fn = lambda **kw: {"xf": np.nan * np.asarray(real(**kw)["xf"])}  # noqa: E731
        return super()._call(fn, z, t0, h, mode, w)


def test_non_finite_state_never_leaks(paper, monkeypatch, fresh_cache):
    monkeypatch.setattr(sim, "HybridIntegrator", _NaNAfter)
    with pytest.raises(SimulationError, match="non-finite state after t = ") as info:
        simulate(paper, 3.0, 3.0, refs.step(1.0), 1.0)
    assert 0.3 <= info.value.t_fail < 0.35
