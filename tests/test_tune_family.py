"""The tuning pipeline through the family interface: both families, the cylinder's own facts.

- the shooting integrator of each family against CVODES on the same smooth model, and
  its carried sensitivities against central differences of the map;
- the sampled shooting integrator of the cylinder (position-difference speed) against
  the exact sampled loop, and the gain sensitivities it carries (first and second
  order) against central differences, on both families;
- the cylinder's stall voltage: a drive just below it never moves the piston, one
  above it does;
- the analog NLP on the cylinder: solved, certified on the exact plant, the modulus
  margin it imposes holds and the loop at rest is stable;
- study-file errors that name the field (a step leaving the stroke, margins).
"""

from __future__ import annotations

import re

import numpy as np
import pytest

from ehopt.linear.loop import rest_margins
from ehopt.model.families.cylinder import CYLINDER
from ehopt.model.implementation import Implementation
from ehopt.model.presets import family_of, load_preset
from ehopt.model.references import step
from ehopt.sim.closed_loop import simulate
from ehopt.sim.openloop import replay_open_loop
from ehopt.sim.sampled_shooting import (
    GAIN_PAIRS,
    sampled_grid,
    sampled_shooter,
    simulate_smooth_sampled,
)
from ehopt.sim.shooting import (
    N_THETA,
    position_readout,
    rest_start,
    shooter,
    simulate_fixed_step,
    widths_vector,
)
from ehopt.tuning.certification import certify
from ehopt.tuning.gains import (
    KP_MIN,
    Scenario,
    TuneOptions,
    kp_lower_bound,
    solve_gains,
    stall_voltage,
)
from ehopt.tuning.sampled_nlp import filter_coefficient, speed_path
from ehopt.tuning.study import QUICK_MESH
from ehopt.tuning.study_file import StudyError, parse_study

PAPER = load_preset("paper")
CYL = load_preset("cylinder")


@pytest.mark.parametrize(
    "params, kp, kd, amp",
    [(PAPER, 8.0, 6.0, 1.0), (CYL, 20.0, 0.0, 0.05), (CYL, 20.0, 0.0, -0.05)],
    ids=["rotary", "cylinder_extend", "cylinder_retract"],
)
def test_fixed_step_integrator_matches_cvodes_on_each_family(params, kp, kd, amp):
    family = family_of(params)
    sm = family.default_smoothing
    ref = simulate(params, kp, kd, step(amp), 0.5, dt=5e-4, smoothing=sm, rtol=1e-11, atol=1e-12)
    r = simulate_fixed_step(params, kp, kd, amp, 0.5, sm, h=5e-4)
    assert np.allclose(r.t, ref.t)
    assert r.origin == pytest.approx(float(family.reference_origin(params)))
    # absolute positions; the response is relative to the origin
    assert np.max(np.abs(r.position - ref.position)) < 2e-3 * abs(amp)
    assert r.response[0] == 0.0 and r.response[-1] == pytest.approx(amp, rel=0.02)


def test_cylinder_sensitivities_are_derivatives_of_the_map():
    """dz/d(kp, kd) carried by sens1 equals central differences of the order-0 map."""
    sh = shooter("rodas3", jit=False, family=CYLINDER)
    w, p = widths_vector(CYLINDER.default_smoothing.scaled(10)), CYL.to_vector()
    n, h, amp = 60, 1e-3, 0.05
    hs, dh = np.full((1, n), h), np.zeros((N_THETA, n))

    def run(kp, kd, order):
        za = rest_start(CYL, sh, order)
        args = (hs,) if order == 0 else (hs, dh)
        return np.asarray(sh.trajectory(order, n)(za, *args, amp, kp, kd, p, w))

    za = run(20.0, 0.01, 1)
    assert np.array_equal(za[:5], run(20.0, 0.01, 0))
    k = position_readout(CYL)[0]
    for a, (dkp, dkd) in enumerate(((1e-5, 0.0), (0.0, 1e-5))):
        fd = (run(20.0 + dkp, 0.01 + dkd, 0) - run(20.0 - dkp, 0.01 - dkd, 0)) / 2e-5
        rows = sh.sensitivity_rows(k, 1)
        assert np.max(np.abs(za[rows[a]] - fd[k])) < 1e-6 * np.max(np.abs(fd[k]))


def test_cylinder_position_readout_and_rest_start():
    k, scale, divisor = position_readout(CYL)
    assert (k, divisor) == (0, 1.0) and scale == CYLINDER.state_scale[0]
    sh = shooter("rodas3", jit=False, family=CYLINDER)
    z0 = rest_start(CYL, sh)
    assert z0 * 0 is not None and z0[0] * scale == pytest.approx(CYL.x0)
    # rotary: the load angle theta/n, rest at 0
    assert position_readout(PAPER)[0] == 0 and position_readout(PAPER)[2] == PAPER.n


@pytest.mark.parametrize("source", ["sensor", "position_difference"])
def test_cylinder_sampled_shooting_matches_the_exact_sampled_loop(source):
    imp = Implementation(
        controller="sampled", sample_time_s=1e-3, delay_samples=1, speed_source=source,
        speed_filter_s=2e-3,
    )  # fmt: skip
    t, y = simulate_smooth_sampled(
        CYL, 20.0, 0.1, 0.05, 0.3, CYLINDER.default_smoothing, 1e-3, 1,
        filter_coefficient(imp), difference=source != "sensor",
    )  # fmt: skip
    exact = simulate(CYL, 20.0, 0.1, step(0.05), 0.3, implementation=imp)
    ye = np.interp(t, exact.t, exact.position - CYL.x0)
    assert y[0] == 0.0
    assert np.max(np.abs(y - ye)) < 5e-4 * 0.05  # the smoothing's difference only


@pytest.mark.parametrize(
    "params, difference, kp, kd, amp, rel_step",
    [(PAPER, False, 8.0, 6.0, 1.0, 1e-3), (CYL, True, 20.0, 0.1, -0.05, 1e-5)],
    ids=["rotary_sensor", "cylinder_position_difference"],
)
def test_sampled_sensitivities_are_derivatives_of_the_sampled_map(
    params, difference, kp, kd, amp, rel_step
):
    """dz/d(kp, kd) (sens1, sens2) and d2z/d(kp, kd)2 (sens2) carried by the sampled
    shooter equal differences of its lower-order maps, over 0.1 s of 0.5 ms steps.

    Fourth-order central differences with a step of ``rel_step`` of the gain: the
    cylinder's valve saturates within 0.1 s and its smoothed corner needs a small step;
    the rotary servo's smaller response needs a larger one against round-off.
    """
    family = family_of(params)
    sh = sampled_shooter(1, False, family, difference)
    h, flag = sampled_grid(1e-3, 0.1, 5e-4)
    n, p = len(h), params.to_vector()
    w = widths_vector(family.default_smoothing.scaled(10))
    alpha = np.array([0.7, 1e3]) if difference else 0.7
    k = position_readout(params)[0]

    def run(order, gains):
        fn = sh.trajectory(order, n)
        za0 = sh.start(params, order)
        return np.asarray(fn(za0, h[None, :], flag[None, :], amp, *gains, alpha, p, w))[:, -1]

    def derivative(order, a):
        e = np.zeros(2)
        e[a] = rel_step * max(abs((kp, kd)[a]), 1.0)
        f = {j: run(order, np.array([kp, kd]) + j * e) for j in (-2, -1, 1, 2)}
        return (8 * (f[1] - f[-1]) - (f[2] - f[-2])) / (12 * e[a])

    z2, z1, z0 = run(2, (kp, kd)), run(1, (kp, kd)), run(0, (kp, kd))
    na = sh.n_states
    assert np.array_equal(z1[:na], z0) and np.array_equal(z2[:na], z0)
    assert np.allclose(z2[: len(z1)], z1, rtol=1e-12, atol=0.0)
    s_rows, q_rows = sh.sensitivity_rows(k, 1), sh.sensitivity_rows(k, 2)
    for a in range(2):
        fd = derivative(0, a)[k]
        assert z1[s_rows[a]] == pytest.approx(fd, rel=1e-6)
    for j, (a, b) in enumerate(GAIN_PAIRS):
        fd = derivative(1, b)[s_rows[a]]  # d/d gain_b of the carried d z/d gain_a
        assert z2[q_rows[j]] == pytest.approx(fd, rel=1e-5)


def test_speed_path_is_one_at_dc_and_lags_at_the_resonance():
    imp = Implementation(
        controller="sampled", sample_time_s=1e-3, delay_samples=1,
        speed_source="position_difference", speed_filter_s=2e-3,
    )  # fmt: skip
    re, im = speed_path(imp, np.array([0.0, 870.0]))
    assert (re[0], im[0]) == (1.0, 0.0)
    assert np.degrees(np.arctan2(im[1], re[1])) < -45  # the difference and the filter lag


def test_cylinder_has_no_static_stall_band():
    """At equal pressures the cap side pushes (A_A - A_B) p >> Fc: a drive of 1 mV (a
    spool opening of 1e-4) breaks the piston away within 2 s, so no stall bound on Kp."""
    assert stall_voltage(CYL) == 0.0
    assert kp_lower_bound([Scenario("s", 0.05, 1.0, CYL)], 1.0) == KP_MIN
    t = np.linspace(0.0, 2.0, 201)
    moved = replay_open_loop(CYL, t, np.full(200, 1e-3))
    assert moved.x[-1, 0] > CYL.x0 and np.all(moved.x[:, 2] > 0)


@pytest.mark.slow
def test_cylinder_nlp_is_solved_certified_and_stable():
    scenarios = [Scenario("extend", 0.05, 1.0, CYL), Scenario("retract", -0.05, 1.0, CYL)]
    opts = TuneOptions(
        kp_initial=20.0, kd_initial=0.005, kd_max=1.0, overshoot_margin_pct=-0.05,
        certify_overshoot_pct=0.1, modulus_margin=0.5, width_factors=(10.0, 0.1),
        mesh=QUICK_MESH, tol=1e-6,
    )  # fmt: skip
    r = solve_gains(scenarios, opts)
    assert r.success and r.kp > 1.0 and r.kd >= 0.0
    cert = certify(
        scenarios, r.kp, r.kd, final_error_pct=1.0, certify_overshoot_pct=0.1,
        smoothing=r.smoothing, nlp_rise_times=r.rise_time_s,
    )  # fmt: skip
    assert cert.passed, cert.reasons
    m = rest_margins(CYL, r.kp, r.kd)
    assert m["stable"] and m["stability_margin"] >= 0.5 - 0.02
    # the directional asymmetry: retracting (the annulus side) is slower
    rise = {c.scenario.name: c.exact.rise_time_s for c in cert.checks}
    assert rise["retract"] > 1.2 * rise["extend"]
    assert any("modulus margin" in a for a in r.active)


_CYL_STUDY = """
[study]
preset = "cylinder"
[[scenarios]]
amplitude = {amp}
t_final = 1.0
[tolerances]
overshoot_pct = 0.1
overshoot_margin_pct = {margin}
[margins]
modulus_margin = {mm}
"""


@pytest.mark.parametrize(
    "amp, margin, mm, needle",
    [
        (0.2, -0.05, 0.5, "scenarios[0].amplitude = 0.2 m leaves the cylinder's position range"),
        (0.05, -0.1, 0.5, "tolerances.overshoot_margin_pct = -0.1"),
        (0.05, -0.05, 1.5, "margins.modulus_margin = 1.5 must lie in (0, 1)"),
    ],
)
def test_cylinder_study_errors_name_the_field(amp, margin, mm, needle):
    with pytest.raises(StudyError, match=re.escape(needle)):
        parse_study(_CYL_STUDY.format(amp=amp, margin=margin, mm=mm))


def test_cylinder_study_rejects_a_rotary_parameter():
    text = _CYL_STUDY.format(amp=0.05, margin=-0.05, mm=0.5) + "[parameters]\nVm = 1e-5\n"
    with pytest.raises(StudyError, match="unknown parameter parameters.Vm"):
        parse_study(text)


def test_lowest_crossover_is_the_cylinders_low_frequency_crossing_not_its_resonance():
    """Issue 20: the sampled NLP's phase-margin crossover starts at the lowest |L| = 1 of
    the loop it models (speed reading included), ~70 rad/s for the cylinder at the
    deployable start gains; `rest_margins` reports the resonance's crossing (~865 rad/s),
    where the delayed loop's rows started infeasible and IPOPT stalled at max_iter."""
    from ehopt.model.implementation import CYLINDER_DEPLOYABLE
    from ehopt.tuning.nlp import loop_response
    from ehopt.tuning.sampled_loop import lowest_crossover, speed_path

    params = load_preset("cylinder")
    kp, kd = 33.43, 0.005
    wc = lowest_crossover(params, kp, kd, CYLINDER_DEPLOYABLE)
    assert 30.0 < wc < 200.0
    assert rest_margins(params, kp, kd)["gain_crossover_rad_s"] > 500.0
    ra, ia = (float(v) for v in loop_response(params)(wc, kp, 0.0))
    rb, ib = (float(v) for v in loop_response(params)(wc, 0.0, kd))
    hr, hi = (float(v) for v in speed_path(CYLINDER_DEPLOYABLE, wc))
    assert abs(complex(ra, ia) + complex(rb, ib) * complex(hr, hi)) == pytest.approx(1.0, abs=1e-3)
    assert np.isnan(lowest_crossover(params, 0.0, 0.0, CYLINDER_DEPLOYABLE))  # |L| = 0


def test_modulus_rows_are_the_loop_per_unit_gain_times_the_gains():
    """The NLP's modulus rows take L = kp L_kp + kd L_kd from numbers computed once
    (`rest_loop_per_gain`): they equal the symbolic loop (`loop_response`) with its delay
    and speed reading, and |1 + L|^2 of `rest_modulus_margins`' least distance."""
    from ehopt.linear.loop import rest_loop_per_gain, rest_modulus_margins
    from ehopt.tuning.nlp import loop_response

    w = np.array([3.0, 70.0, 870.0, 5e3])
    imp = Implementation(
        controller="sampled", sample_time_s=1e-3, delay_samples=1,
        speed_source="position_difference", speed_filter_s=1e-3,
    )  # fmt: skip
    tau, path = 1.5e-3, speed_path(imp, w)
    l_kp, l_kd = rest_loop_per_gain(CYL, w, tau, path)
    h = np.asarray(path[0]) + 1j * np.asarray(path[1])
    for i, wk in enumerate(w):
        fn = loop_response(CYL)
        la = complex(*(float(v) for v in fn(wk, 1.0, 0.0)))
        lb = complex(*(float(v) for v in fn(wk, 0.0, 1.0)))
        delay = np.exp(-1j * wk * tau)
        assert l_kp[i] == pytest.approx(la * delay, rel=1e-9)
        assert l_kd[i] == pytest.approx(lb * h[i] * delay, rel=1e-9)
    kp, kd = 30.0, 0.1
    least = rest_modulus_margins(CYL, kp, kd, w, tau, path)[0]
    assert least == pytest.approx(np.min(np.abs(1 + kp * l_kp + kd * l_kd)), rel=1e-12)
