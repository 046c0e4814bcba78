"""The time-optimal limit against independent truth: flow bounds, steady speed,
symmetry, bang-bang structure, a good PD design, and a shooting (bang-bang) solution."""

import math

import numpy as np
import pytest
from scipy.optimize import brentq

from ehopt.limit.rotary.bangbang import bang_bang_step
from ehopt.limit.time_optimal import (
    OptimalControlError,
    full_drive_speed,
    slew_rate_bound,
    time_optimal_arrival,
    time_optimal_step,
)
from ehopt.model.family import Smoothing
from ehopt.model.presets import load_preset
from ehopt.model.references import step
from ehopt.sim.closed_loop import simulate
from ehopt.sim.openloop import replay_open_loop

P = load_preset("paper")
SOLVED = ("Solve_Succeeded", "Solved_To_Acceptable_Level")
_cache: dict = {}


def solve(amplitude, objective="rise"):
    """Quick solves, shared between tests (each takes well under a second)."""
    key = (amplitude, objective)
    if key not in _cache:
        _cache[key] = time_optimal_step(P, amplitude, objective=objective, quick=True)
    return _cache[key]


def steady_full_drive_speed(p) -> float:
    """Motor speed [rad/s] at full valve drive in steady slip, from the algebraic balance
    Vm*w = |Kx|*u_max*sqrt(1 - p_load/Ps) - Le*p_load with Vm*p_load = Tc + B*w."""
    q = abs(p.Kx) * p.u_max

    def resid(w):
        p_load = (p.Tc + p.B * w) / p.Vm
        return q * math.sqrt(1 - p_load / p.Ps) - p.Le * p_load - p.Vm * w

    return brentq(resid, 0.0, q / p.Vm)


def test_full_drive_speed_agrees_with_the_balance_and_the_exact_plant():
    w = full_drive_speed(P)
    assert w == pytest.approx(steady_full_drive_speed(P), rel=1e-9)
    # the exact plant under full drive for 1.5 s (~9 mechanical time constants)
    run = replay_open_loop(P, np.array([0.0, 1.5]), np.array([np.sign(P.Kx) * P.u_max]))
    assert run.x[-1, 1] == pytest.approx(w, rel=1e-3)


@pytest.mark.parametrize("amplitude", [1.0, -0.65])
def test_solution_is_consistent_and_replays_on_the_exact_plant(amplitude):
    r = solve(amplitude)
    assert r.success and r.status in SOLVED and r.iterations > 0
    assert r.t10_s < r.t90_s <= r.arrival_time_s
    assert r.rise_time_s == pytest.approx(r.t90_s - r.t10_s)
    # the crossing-time variables are the first crossings of the node trajectory
    assert r.ocp_metrics.t10_s == pytest.approx(r.t10_s, rel=1e-6)
    assert r.ocp_metrics.t90_s == pytest.approx(r.t90_s, rel=1e-6)
    # no overshoot, no undershoot, ends at rest at the reference (IPOPT relaxes
    # bounds by 1e-8 relative)
    y = r.position / amplitude
    assert y.min() >= -1e-6 and y.max() <= 1 + 1e-6
    assert y[-1] >= 1 - r.final_error_tol - 1e-6
    assert abs(r.x[-1, 1]) < 1e-6 and abs(P.Vm * r.x[-1, 2]) <= 0.5 * P.Tc * (1 + 1e-6)
    assert np.all(np.abs(r.u) <= P.u_max * (1 + 1e-6))
    # open-loop replay on the exact plant (stiction, hard nonlinearities): small drift
    e = r.exact
    assert e.success
    assert e.rise_time_s == pytest.approx(r.rise_time_s, rel=0.01)
    assert e.overshoot_pct < 0.5
    assert abs(e.final_error_pct) < 1.0


def test_rise_time_respects_flow_bounds_and_approaches_the_steady_speed_bound():
    w_ss = steady_full_drive_speed(P)  # ~142 rad/s: leakage, friction and sqrt factor
    w_slew = abs(P.Kx) * P.u_max / P.Vm  # ~190 rad/s: the largest no-load flow
    ratios = []
    for amplitude in (1.0, 30.0):
        r = solve(amplitude)
        assert r.rise_time_s >= slew_rate_bound(P, amplitude) == r.slew_bound_s
        bound_ss = 0.8 * amplitude * P.n / w_ss
        assert r.steady_speed_bound_s == pytest.approx(bound_ss)
        assert r.rise_time_s >= 0.999 * bound_ss  # the motor cannot outrun full drive
        ratios.append(r.rise_time_s / bound_ss)
    # for a large step the acceleration transient is short against the slew
    assert ratios[1] < 1.06 < ratios[0]
    r = solve(30.0)
    assert r.ratio_to_slew_bound == pytest.approx(w_slew / w_ss, rel=0.06)


def test_drive_is_bang_bang_during_the_rise():
    r = solve(1.0)
    rising = r.phase < 2
    h = np.diff(r.t)[rising]
    at_bound = np.abs(r.u[rising]) >= 0.99 * P.u_max
    assert h[at_bound].sum() / h.sum() > 0.85
    # full opening towards the target first (Kx < 0: negative drive moves theta up)
    assert np.sign(r.u[0]) == np.sign(P.Kx)


@pytest.mark.parametrize("amplitude", [1.0, -0.65])
def test_limit_is_faster_than_a_good_pd_design(amplitude):
    pd = simulate(P, 3.0, 3.0, step(amplitude), 2.0).step_metrics()
    assert pd.overshoot_pct == 0.0
    assert solve(amplitude).rise_time_s <= pd.rise_time_s


def test_steps_up_and_down_are_mirror_images():
    # the model is odd in (x, u): the step down must mirror the step up exactly
    up = time_optimal_step(P, 0.65, quick=True, exact_check=False)
    down = solve(-0.65)
    assert down.rise_time_s == pytest.approx(up.rise_time_s, rel=1e-5)
    np.testing.assert_allclose(down.position, -up.position, atol=1e-6)
    np.testing.assert_allclose(down.u, -up.u, atol=1e-4)


def test_arrival_problem_differs_from_rise_problem_and_matches_bang_bang_shooting():
    rise, arrival = solve(1.0), solve(1.0, "arrival")
    assert arrival.objective == "arrival" and arrival.success
    assert arrival.arrival_time_s >= arrival.t90_s
    # each optimum is at least as good as the other in its own objective
    assert rise.rise_time_s <= arrival.rise_time_s + 1e-6
    assert arrival.arrival_time_s <= rise.arrival_time_s + 1e-6
    # full drive, then full reverse at the switching time that stops on target
    # (shooting with CVODES and root finding): the OCP also needs the pressure
    # unloaded and the valve closed, so it arrives a little later
    bb = bang_bang_step(P, 1.0, Smoothing())
    assert bb.theta_load_stop == pytest.approx(1.0, rel=1e-4)
    assert bb.t_stop <= arrival.arrival_time_s <= 1.05 * bb.t_stop


def test_time_optimal_arrival_is_the_arrival_objective():
    r = time_optimal_arrival(P, 0.3, quick=True, exact_check=False)
    assert r.objective == "arrival" and r.success and r.exact is None


def test_impossible_final_time_reports_the_ipopt_status():
    # half the time the largest no-load flow needs for the whole step
    t_final = 0.5 * slew_rate_bound(P, 1.0) / 0.8
    r = time_optimal_step(P, 1.0, quick=True, t_final=t_final, raise_on_failure=False)
    assert not r.success and r.exact is None
    assert r.status not in SOLVED and r.status == r.stages[-1]["status"]
    with pytest.raises(OptimalControlError, match=r.status) as info:
        time_optimal_step(P, 1.0, quick=True, t_final=t_final)
    assert not info.value.result.success


@pytest.mark.parametrize(
    "kwargs, field",
    [
        ({"amplitude": 0.0}, "amplitude"),
        ({"amplitude": float("nan")}, "amplitude"),
        ({"objective": "fastest"}, "objective"),
        ({"final_error_tol": -0.01}, "final_error_tol"),
        ({"t_final": -1.0}, "t_final"),
        ({"n_intervals": (1, 4, 4)}, "n_intervals"),
        ({"width_factors": (0.5,)}, "width_factors"),
    ],
)
def test_bad_arguments_fail_before_solving(kwargs, field):
    args = {"amplitude": 1.0, **kwargs}
    with pytest.raises(ValueError, match=field):
        time_optimal_step(P, args.pop("amplitude"), quick=True, **args)
