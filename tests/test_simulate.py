"""Tests of `ehopt.sim.closed_loop` against independent truth.

- a second simulator (scipy ``solve_ivp`` Radau/BDF on a numpy re-implementation
  of the equations with its own stick/slip events, `ehopt.sim.rotary.scipy_reference`),
  agreement stated relative to the tolerance asked for;
- the linear closed loop built by hand (python-control), mass balance,
  steady-state balances, time shift, saturation, deadband;
- the two model forms (flow vs the paper's eq. 8);
- references read from CSV files, and bad arguments.
"""

import math

import control
import numpy as np
import pytest
from scipy.integrate import simpson

from ehopt.model import references as refs
from ehopt.model.families.rotary_servo import flow_to_eq8
from ehopt.model.presets import load_preset
from ehopt.sim.closed_loop import simulate
from ehopt.sim.rotary.scipy_reference import simulate_scipy

RTOL = 1e-8


@pytest.fixture(scope="module")
def paper():
    return load_preset("paper")


def load_factor(q, p_load, Ps):
    """F of eq. (1) with the flow-direction sign (numpy)."""
    a = 1.0 - np.sign(q) * p_load / Ps
    return np.sign(a) * np.sqrt(np.abs(a))


def rel_to_tol(a, b, rtol=RTOL):
    """max |a - b| in units of ``rtol * max|a|``."""
    return float(np.max(np.abs(a - b)) / (rtol * np.max(np.abs(a))))


# --- cross-check against scipy solve_ivp ------------------------------------------

CASES = {
    "pd_step_up": (3.0, 3.0, refs.step(1.0)),
    "p_step_up": (1.0, 0.0, refs.step(1.0)),  # 40 % overshoot, stick/slip reversals
    "pd_step_down": (3.0, 3.0, refs.step(-0.65)),
    "pd_sine": (3.0, 3.0, refs.sine(0.5, 1.0)),
}


@pytest.fixture(scope="module")
def ehopt_runs(paper):
    return {
        name: simulate(paper, kp, kd, ref, 1.5, rtol=RTOL) for name, (kp, kd, ref) in CASES.items()
    }


@pytest.mark.parametrize("method", ["Radau", "BDF"])
@pytest.mark.parametrize("case", list(CASES))
def test_matches_scipy(paper, ehopt_runs, case, method):
    kp, kd, ref = CASES[case]
    ours = ehopt_runs[case]
    theirs = simulate_scipy(paper, kp, kd, ref, 1.5, method=method, rtol=RTOL, atol=1e-9)
    # Measured (rtol = 1e-8): theta_load 1.4-3.7, omega 2.5-8.5, p_load 6-32, q 5-27
    # (each in units of rtol * max|state|): global error a few times the local tolerance.
    assert rel_to_tol(ours.position, theirs.position) < 20
    for i in (1, 2, 3):
        assert rel_to_tol(ours.x[:, i], theirs.x[:, i]) < 100, ours.state_names[i]
    assert np.max(np.abs(ours.u - theirs.u)) < 1e-6  # V
    # the same stick/slip sequence, switching times within 1 us (measured <= 3e-8 s)
    assert [(e.mode_before, e.mode_after) for e in ours.events] == [
        (e.mode_before, e.mode_after) for e in theirs.events
    ]
    for a, b in zip(ours.events, theirs.events, strict=True):
        assert a.t == pytest.approx(b.t, abs=1e-6)
    np.testing.assert_array_equal(ours.modes, theirs.modes)


def test_p_control_has_reversals(ehopt_runs):
    """The P-loop case really exercises slip reversals and a final stick."""
    events = ehopt_runs["p_step_up"].events
    pairs = [(e.mode_before, e.mode_after) for e in events]
    assert pairs[0] == (0, 1)  # breakaway
    assert pairs.count((1, -1)) >= 2 and pairs.count((-1, 1)) >= 1
    assert pairs[-1][1] == 0  # sticks at the end
    assert ehopt_runs["p_step_up"].step_metrics().overshoot_pct > 30


def test_error_follows_tolerance(paper):
    """ehopt's error against a much tighter scipy run stays a few times the rtol asked for."""
    ref = refs.step(1.0)
    truth = simulate_scipy(paper, 1.0, 0.0, ref, 1.0, method="BDF", rtol=1e-11, atol=1e-12)
    errors = {}
    for rtol in (1e-5, 1e-7):
        ours = simulate(paper, 1.0, 0.0, ref, 1.0, rtol=rtol, atol=rtol / 10)
        errors[rtol] = rel_to_tol(truth.position, ours.position, rtol)
        assert errors[rtol] < 20, errors  # measured 1.9-7.6 for rtol 1e-5..1e-9
    assert errors[1e-7] * 1e-7 < errors[1e-5] * 1e-5 / 10  # tighter tolerance, smaller error


# --- analytic checks ------------------------------------------------------------------


def linear_closed_loop(p, kp, kd):
    """Closed loop linearised at rest (p_load = 0, F = 1), built by hand from eqs. 1-5."""
    c = 4 * p.Kh / p.Vc
    g = p.Kx * p.Ka / p.tau  # q' = g*(Kp*Ks*(r - theta/n) - Kd*Kt*omega) - q/tau
    A = np.array(
        [
            [0, 1, 0, 0],
            [0, -p.B / p.J, p.Vm / p.J, 0],
            [0, -c * p.Vm, -c * p.Le, c],
            [-g * kp * p.Ks / p.n, -g * kd * p.Kt, 0, -1 / p.tau],
        ]
    )
    B = np.array([[0], [0], [0], [g * kp * p.Ks]])
    C = np.array([[1 / p.n, 0, 0, 0]])
    return control.ss(A, B, C, 0)


def test_linear_limit_is_exact(paper):
    """Tc = 0, beta = 0, Ps -> 1e12 Pa, no saturation: the model *is* the linear loop."""
    p = paper.with_(Tc=0.0, Ps=1e12)
    amp = 0.01
    res = simulate(p, 3.0, 3.0, refs.step(amp), 1.0)
    assert np.max(np.abs(res.u_command)) < p.u_max
    lin = control.forced_response(linear_closed_loop(p, 3.0, 3.0), res.t, amp * np.ones_like(res.t))
    y = np.squeeze(lin.outputs)
    assert rel_to_tol(y, res.position) < 20


def test_linear_small_amplitude(paper):
    """With Ps = 70 bar the only remaining nonlinearity is the sqrt factor, O(p_load/Ps):
    the relative deviation from the linear loop halves with the amplitude."""
    p = paper.with_(Tc=0.0)
    sys = linear_closed_loop(p, 3.0, 3.0)
    rel = {}
    for amp in (0.01, 0.005):
        res = simulate(p, 3.0, 3.0, refs.step(amp), 1.0)
        y = np.squeeze(control.forced_response(sys, res.t, amp * np.ones_like(res.t)).outputs)
        rel[amp] = np.max(np.abs(y - res.position)) / amp
        assert rel[amp] < np.max(np.abs(res.x[:, 2])) / p.Ps  # measured 0.05 * p/Ps
    assert rel[0.01] / rel[0.005] == pytest.approx(2.0, rel=0.05)  # measured 2.008


def test_mass_balance(paper):
    """int Q dt = Vm*theta + Vc/(4Kh)*p_load + Le*int p_load dt (eq. 4 integrated)."""
    res = simulate(paper, 1.0, 0.0, refs.step(1.0), 1.0, dt=2e-4)
    theta, _, p_load, q = res.x.T
    inflow = simpson(q * load_factor(q, p_load, paper.Ps), x=res.t)
    stored = (
        paper.Vm * theta[-1]
        + paper.Vc / (4 * paper.Kh) * p_load[-1]
        + paper.Le * simpson(p_load, x=res.t)
    )
    assert stored == pytest.approx(inflow, rel=2e-5)  # measured 3e-6 (quadrature error)


def test_momentum_balance(paper):
    """J*omega(T) = int (Vm p - B omega - Tc*mode) dt over slip phases (stuck: no motion)."""
    res = simulate(paper, 1.0, 0.0, refs.step(1.0), 0.5, dt=1e-4)
    _, omega, p_load, _ = res.x.T
    slip = res.modes != 0
    torque = np.where(slip, paper.Vm * p_load - paper.B * omega - paper.Tc * res.modes, 0.0)
    # the integrand jumps at the events: trapezoid on a fine grid, checked against its scale
    impulse, scale = np.trapezoid(torque, res.t), np.trapezoid(abs(torque), res.t)
    assert paper.J * omega[-1] == pytest.approx(impulse, abs=2e-4 * scale)  # measured 2.4e-5


def test_steady_state_balances(paper):
    """At a stall (stuck, p' = q' = 0): q = Kx*Vx, q*F(p) = Le*p and |Vm*p| <= Tc."""
    res = simulate(paper, 1.0, 0.0, refs.step(1.0), 2.0)
    assert res.modes[-1] == 0
    _, omega, p_load, q = res.x[-1]
    assert omega == 0.0
    assert q == pytest.approx(paper.Kx * res.u[-1], rel=1e-9)
    assert q * load_factor(q, p_load, paper.Ps) == pytest.approx(paper.Le * p_load, rel=1e-9)
    assert abs(paper.Vm * p_load) <= paper.Tc


def test_step_time_shift(paper):
    """A step at t_step = 0.1 s gives the t_step = 0 response, shifted, and rest before."""
    base = simulate(paper, 3.0, 3.0, refs.step(1.0), 1.0)
    late = simulate(paper, 3.0, 3.0, refs.step(1.0, t_step=0.1), 1.1)
    shift = 100
    assert np.all(late.x[:shift] == 0.0) and np.all(late.u[:shift] == 0.0)
    assert late.u[shift] == base.u[0]
    assert rel_to_tol(base.position, late.position[shift:]) < 20
    assert late.events[0].t == pytest.approx(base.events[0].t + 0.1, abs=1e-9)


def test_saturation_bounds(paper):
    """A 3 rad step drives u_command to 31 V; u stays within u_max and |q| <= |Kx|*u_max."""
    res = simulate(paper, 3.0, 3.0, refs.step(3.0), 1.0)
    assert np.max(np.abs(res.u_command)) > 30 * paper.u_max
    assert np.max(np.abs(res.u)) == paper.u_max  # reached, never exceeded
    np.testing.assert_array_equal(res.u, np.clip(res.u_command, -paper.u_max, paper.u_max))
    # q' = (Kx*Vx - q)/tau bounds |q| by |Kx|*u_max, up to the integration error
    # (measured overshoot 1.1e-8 relative, i.e. ~rtol)
    assert np.max(np.abs(res.x[:, 3])) <= abs(paper.Kx) * paper.u_max * (1 + 100 * RTOL)


def test_deadband_blocks_small_drive(paper):
    """|u| < beta from rest: the valve never opens, q (and everything else) stays exactly 0."""
    p = paper.with_(beta=0.2)
    res = simulate(p, 0.05, 0.0, refs.step(1.0), 1.0)
    assert 0 < np.max(np.abs(res.u_command)) < p.beta
    assert np.all(res.x == 0.0)


def test_deadband_matches_scipy(paper):
    """Above the deadband the drive is u -/+ beta: same response as the scipy reference."""
    p = paper.with_(beta=0.2)
    ours = simulate(p, 3.0, 3.0, refs.step(1.0), 1.0)
    theirs = simulate_scipy(p, 3.0, 3.0, refs.step(1.0), 1.0, method="BDF")
    assert rel_to_tol(ours.position, theirs.position) < 20
    # final error: the stall band widens by the deadband, |u| <= beta + breakaway margin
    assert abs(ours.u[-1]) <= p.beta + 1.03 * p.breakaway_voltage


# --- the two model forms ----------------------------------------------------------------


def test_eq8_agrees_for_low_pressure(paper):
    """eq. 8 drops q*dF/dp*p' of d(qF)/dt: negligible while p_load << Ps (Tc = 0 keeps it low)."""
    p = paper.with_(Tc=0.0)
    rel_p = {}
    for amp in (0.01, 0.005):
        flow = simulate(p, 3.0, 3.0, refs.step(amp), 1.0)
        eq8 = simulate(p, 3.0, 3.0, refs.step(amp), 1.0, form="eq8")
        p_max = np.max(np.abs(flow.x[:, 2]))
        assert p_max / p.Ps < 0.06
        assert np.max(np.abs(flow.position - eq8.position)) / amp < 5e-4  # measured 1.9e-4
        rel_p[amp] = np.max(np.abs(flow.x[:, 2] - eq8.x[:, 2])) / p_max
        # eq8's 4th state is dp_load/dt: the flow-form states map onto it by eq. 4
        dp = flow_to_eq8(flow.x, p)[:, 3]
        assert np.max(np.abs(dp - eq8.x[:, 3])) < 0.02 * np.max(np.abs(dp))
    assert rel_p[0.01] < 0.01  # measured 0.65 % of the peak pressure
    assert rel_p[0.01] / rel_p[0.005] == pytest.approx(2.0, rel=0.1)  # O(p/Ps)


def test_eq8_differs_for_large_saturated_step(paper):
    """A saturated step drives p_load to 0.64 Ps: the forms differ by >10 % of peak pressure."""
    flow = simulate(paper, 10.0, 3.0, refs.step(1.0), 1.0)
    eq8 = simulate(paper, 10.0, 3.0, refs.step(1.0), 1.0, form="eq8")
    p_max = np.max(np.abs(flow.x[:, 2]))
    assert p_max / paper.Ps > 0.5
    assert np.max(np.abs(flow.u_command)) > 10 * paper.u_max
    # measured: 14.4 % of peak pressure, 0.40 % of the step in theta_load
    assert np.max(np.abs(flow.x[:, 2] - eq8.x[:, 2])) / p_max > 0.10
    assert np.max(np.abs(flow.position - eq8.position)) > 1e-3


# --- references from CSV ---------------------------------------------------------------


def write(path, text):
    path.write_text(text)
    return path


def test_csv_reference_equals_ramp(paper, tmp_path):
    """A CSV of a hold-then-ramp is the same function as `ramp`: same simulation."""
    f = write(tmp_path / "ref.csv", "t,ref\n0,0\n0.5,0\n2.0,0.3\n")
    from_file = simulate(paper, 3.0, 3.0, refs.from_csv(f), 1.5)
    ramp = simulate(paper, 3.0, 3.0, refs.ramp(0.2, t_start=0.5), 1.5)
    np.testing.assert_allclose(from_file.ref, ramp.ref, atol=1e-15)
    assert np.max(np.abs(from_file.position - ramp.position)) < 20 * RTOL * 0.3
    assert from_file.position[-1] > 0.1  # it moved


@pytest.mark.parametrize(
    ("text", "needle"),
    [
        ("time,ref\n0,0\n1,1\n", "missing column"),
        ("t,value\n0,0\n1,1\n", "missing column"),
        ("t,ref\n0,0\n0.2,1\n0.1,1\n", "t = 0.1 after t = 0.2"),
        ("t,ref\n0,0\n0.1,nan\n0.2,1\n", "ref is not finite at sample 1"),
        ("t,ref\n0,0\nx,1\n", "line 3"),
        ("t,ref\n0,0\n", "at least 2 samples"),
    ],
)
def test_csv_reference_bad_files(tmp_path, text, needle):
    f = write(tmp_path / "bad.csv", text)
    with pytest.raises(refs.ReferenceError, match=needle):
        refs.from_csv(f)


def test_csv_reference_missing_file(tmp_path):
    with pytest.raises(refs.ReferenceError, match="does not exist"):
        refs.from_csv(tmp_path / "nope.csv")


# --- bad arguments --------------------------------------------------------------------


@pytest.mark.parametrize(
    ("kwargs", "needle"),
    [
        ({"kp": -1.0}, "kp"),
        ({"kd": math.inf}, "kd"),
        ({"kp": "3"}, "kp"),
        ({"t_final": 1.0005}, "t_final"),
        ({"t_final": -1.0}, "t_final"),
        ({"dt": 0.0}, "dt"),
        ({"x0": np.zeros(3)}, "x0"),
        ({"x0": np.array([0.0, np.nan, 0.0, 0.0])}, "x0"),
        ({"form": "eq9"}, "form"),
    ],
)
def test_bad_arguments(paper, kwargs, needle):
    args = {"kp": 3.0, "kd": 3.0, "reference": refs.step(1.0), "t_final": 1.0, **kwargs}
    with pytest.raises(ValueError, match=needle):
        simulate(paper, **args)


@pytest.mark.parametrize(
    ("kwargs", "needle"),
    [({"method": "RK45"}, "method"), ({"kp": -1.0}, "kp"), ({"t_final": 1.0005}, "t_final")],
)
def test_scipy_reference_bad_arguments(paper, kwargs, needle):
    args = {"kp": 3.0, "kd": 3.0, "reference": refs.step(1.0), "t_final": 1.0, **kwargs}
    with pytest.raises(ValueError, match=needle):
        simulate_scipy(paper, **args)


def test_too_many_output_samples_are_refused_before_allocation():
    """1e9 samples would need tens of GB: a ValueError naming the sizes, no MemoryError."""
    from ehopt.sim.closed_loop import MAX_OUTPUT_SAMPLES, output_samples

    assert output_samples(2.0, 1e-3) == 2001
    with pytest.raises(ValueError, match="t_final = 1e\\+06 s with dt = 0.001 s"):
        simulate(load_preset("paper"), 1.0, 1.0, refs.step(1.0), 1e6)
    n = MAX_OUTPUT_SAMPLES - 1
    assert output_samples(n * 1e-3, 1e-3) == MAX_OUTPUT_SAMPLES
