"""The physical limit of any family (`ehopt.limit.family_limit`) and the dispatch a study calls
(`ehopt.limit.dispatch`): the cylinder's extend and retract limits converge and differ, the
exact open-loop replay and PD loops on the exact plant are never faster, bad steps are refused
before any solver runs, a failed solve is reported as failed, and the rotary servo still gets
its own solver's result to the digit."""

from __future__ import annotations

import numpy as np
import pytest

from ehopt.limit import family_ocp
from ehopt.limit.dispatch import arrival_limit, limit_solver, rise_limit
from ehopt.limit.family_limit import family_rise_limit, family_slew_bound
from ehopt.limit.time_optimal import OptimalControlError, time_optimal_arrival, time_optimal_step
from ehopt.model.families import CYLINDER, ROTARY
from ehopt.model.presets import load_preset
from ehopt.model.references import step
from ehopt.sim.closed_loop import simulate

CYL = load_preset("cylinder")
PAPER = load_preset("paper")
STEP = 0.05  # m, from mid-stroke x0 = 0.15 m


@pytest.fixture(scope="module")
def rise():
    """Quick rise limits (with their exact replays) extending and retracting."""
    return {a: rise_limit(CYL, a, quick=True) for a in (STEP, -STEP)}


def test_cylinder_extend_and_retract_converge_and_differ(rise):
    out, back = rise[STEP], rise[-STEP]
    for r in (out, back):
        assert r.success and r.status == "Solve_Succeeded" and r.family == "cylinder"
        assert 0 < r.t10_s < r.t90_s < r.arrival_time_s
        assert r.t90_s - r.t10_s == pytest.approx(r.rise_time_s, rel=1e-12)
        assert np.max(np.abs(r.u)) <= CYL.u_max
        assert r.t.shape == (len(r.u) + 1,) and r.position.shape == r.t.shape
        # the node trajectory's own crossings agree with the crossing-time variables
        assert r.ocp_metrics.rise_time_s == pytest.approx(r.rise_time_s, rel=1e-6)
        assert r.ocp_metrics.overshoot_pct < 1e-6  # no overshoot at the nodes
        # the family's speed bound is a lower bound of the rise
        assert r.slew_bound_s == family_slew_bound(CYL, r.amplitude) < r.rise_time_s
        d = r.to_dict()
        assert d["solver"]["success"] and d["exact_open_loop"]["success"]
    # the single rod: retracting is slower (the matched lands throttle the cap side's
    # outflow, A_A/A_B = 2.08 times the rod side's inflow): ~1.47x, near sqrt(A_A/A_B) = 1.44
    assert 1.3 < back.rise_time_s / out.rise_time_s < 1.6
    assert out.rise_time_s == pytest.approx(0.0626, rel=0.02)
    assert back.rise_time_s == pytest.approx(0.0913, rel=0.02)


def test_exact_replay_is_not_faster_than_the_ocp(rise):
    """The smooth twin's optimum replayed open loop on the exact plant: hard saturation,
    stick/slip. It rises within 2 % of the OCP, never faster beyond the smoothing's share
    (the exact saturation gives the full u_max that the smooth corner shaves by w/2)."""
    for r in rise.values():
        e = r.exact
        assert e.success and np.isfinite(e.rise_time_s)
        assert r.rise_time_s <= e.rise_time_s * (1 + 1e-4)
        assert e.rise_time_s == pytest.approx(r.rise_time_s, rel=0.02)


@pytest.mark.parametrize(
    "kp, kd, amplitude",
    [(20.0, 0.0, STEP), (20.0, 0.0, -STEP), (30.0, 0.0, STEP), (30.0, 0.0, -STEP),
     (80.0, 1.0, -STEP)],
)  # fmt: skip
def test_pd_on_the_exact_plant_never_rises_faster_than_the_limit(rise, kp, kd, amplitude):
    """PD steps with no overshoot (the limit's own constraint), up to gains whose drive
    saturates nearly to 90 % (80/1 retracting: within 0.3 % of the limit)."""
    m = simulate(CYL, kp, kd, step(amplitude), 0.4).step_metrics()
    assert m.rose and m.overshoot_pct < 0.01
    assert m.rise_time_s >= rise[amplitude].rise_time_s


def test_arrival_is_no_earlier_than_the_rise_optimum_reaches_90_percent():
    for a in (STEP, -STEP):
        r = arrival_limit(CYL, a, quick=True)
        assert r.success and r.objective == "arrival"
        assert r.t90_s < r.arrival_time_s
        assert r.exact.final_error_pct == pytest.approx(0.0, abs=1.0)  # stays near the target


@pytest.mark.parametrize(
    "amplitude, field",
    [
        (0.0, "amplitude = 0.0 m"),
        (float("nan"), "amplitude = nan m"),
        (True, "amplitude = True m"),
        (0.2, "Family.limits(params).position = (0, 0.3) m"),  # 0.15 + 0.2 leaves the stroke
        (-0.15, "target 0 m"),  # exactly the retracted end
    ],
)
def test_bad_steps_are_refused_before_any_solver(monkeypatch, amplitude, field):
    def no_solver(*args, **kwargs):
        raise AssertionError("a solver was built for a bad step")

    monkeypatch.setattr(family_ocp, "build_solver", no_solver)
    monkeypatch.setattr(family_ocp, "bang_bang", no_solver)
    for fn in (rise_limit, arrival_limit, family_rise_limit):
        with pytest.raises(ValueError, match="amplitude") as err:
            fn(CYL, amplitude)
        assert field in str(err.value)


def test_a_failed_solve_is_reported_not_returned_as_a_limit():
    """IPOPT stopped after 3 iterations: its status is raised, or returned with
    ``success=False`` and no exact replay, never as a limit."""
    with pytest.raises(OptimalControlError, match="Maximum_Iterations_Exceeded") as err:
        family_rise_limit(CYL, STEP, quick=True, max_iter=3)
    r = err.value.result
    assert not r.success and r.status == "Maximum_Iterations_Exceeded" and r.exact is None
    r = rise_limit(CYL, STEP, quick=True, max_iter=3)  # the study's raise_on_failure=False
    assert not r.success and r.status == "Maximum_Iterations_Exceeded" and r.iterations == 3
    assert r.to_dict()["solver"]["success"] is False


def test_dispatch_is_declared_by_the_family():
    assert limit_solver(ROTARY, "rise") is time_optimal_step
    assert limit_solver(ROTARY, "arrival") is time_optimal_arrival
    assert limit_solver(CYLINDER, "rise") is family_rise_limit
    with pytest.raises(ValueError, match="objective"):
        limit_solver(CYLINDER, "settle")


def test_rotary_dispatch_returns_its_own_solvers_result_exactly():
    """Same function, same arguments: every number of the rotary limit as before."""
    kw = {"quick": True, "raise_on_failure": False, "exact_check": False}
    new, old = rise_limit(PAPER, 1.0, **kw), time_optimal_step(PAPER, 1.0, **kw)
    assert type(new) is type(old) and new.success
    for name in ("rise_time_s", "t10_s", "t90_s", "arrival_time_s", "slew_bound_s", "status",
                 "iterations"):  # fmt: skip
        assert getattr(new, name) == getattr(old, name), name
    for name in ("t", "u", "x"):
        np.testing.assert_array_equal(getattr(new, name), getattr(old, name))
    # the rotary family's speed bound is its slew-rate bound
    assert family_slew_bound(PAPER, 1.0) == pytest.approx(old.slew_bound_s, rel=1e-12)


@pytest.mark.parametrize(
    "amplitude, factor", [(STEP, 0.7), (-STEP, 1.3)], ids=["extend-30%", "retract+30%"]
)
def test_perturbed_cylinder_converges_quick(amplitude, factor):
    """m, Fc, Kh and Ci all 30 % off: the quick limit still converges, near the nominal one
    (the single rod's asymmetry dominates; mass and stiffness move it by ~1 %)."""
    p = CYL.with_(**{n: factor * getattr(CYL, n) for n in ("m", "Fc", "Kh", "Ci")})
    r = rise_limit(p, amplitude, quick=True, exact_check=False)
    assert r.success and r.exact is None
    nominal = 0.0626 if amplitude > 0 else 0.0913
    assert r.rise_time_s == pytest.approx(nominal, rel=0.03)


def test_the_generic_ocp_agrees_with_the_rotary_servos_own_solver():
    """Two transcriptions of the same problem (the rotary's own, and the generic one asked
    through the Family interface only) land on the same minimum rise time within 0.2 %."""
    kw = {"quick": True, "exact_check": False}
    own = time_optimal_step(PAPER, 1.0, **kw)
    generic = family_rise_limit(PAPER, 1.0, **kw)
    assert generic.success and generic.family == "rotary"
    assert generic.rise_time_s == pytest.approx(own.rise_time_s, rel=2e-3)
    assert generic.slew_bound_s == pytest.approx(own.slew_bound_s, rel=1e-12)


def test_a_users_family_gets_its_limit(monkeypatch):
    """The electric linear drive of ``studies/custom_servo.py`` (a family outside the
    package, no speed bound stated): symmetric limits, ``slew_bound_s`` None."""
    import importlib.util
    import sys
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "studies" / "custom_servo.py"
    spec = importlib.util.spec_from_file_location("custom_servo_limit", path)
    module = importlib.util.module_from_spec(spec)
    monkeypatch.setitem(sys.modules, spec.name, module)
    spec.loader.exec_module(module)
    params = module.DriveParams(**module.VALUES, provenance={n: module.NOTE for n in module.VALUES})
    out, back = (rise_limit(params, a, quick=True) for a in (STEP, -STEP))
    for r in (out, back):
        assert r.success and r.family == "linear_drive" and r.slew_bound_s is None
        assert r.to_dict()["ratio_to_slew_bound"] is None
        assert r.rise_time_s <= r.exact.rise_time_s * (1 + 1e-4)
    assert back.rise_time_s == pytest.approx(out.rise_time_s, rel=1e-3)
