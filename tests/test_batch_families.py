"""The batch simulators, the sweep and the Monte-Carlo certificate on any servo family.

The cylinder's batch runs (the generic linearly implicit Moreau step of
`ehopt.sim.batch`) against the event-driven references (`ehopt.sim.closed_loop.simulate`,
`ehopt.sim.sampled.simulate_sampled`), extending and retracting; the certificate and the
Monte Carlo on a handful of cylinder draws; the cylinder's uncertainty preset and
deployable loop; and the rotary servo's batch expressions, which must stay the ones its
committed results were computed with.
"""

from __future__ import annotations

import math
import tomllib
from importlib import resources

import casadi as ca
import numpy as np
import pytest

from ehopt import load_preset
from ehopt.model.families import CYLINDER, ROTARY
from ehopt.model.families.rotary_servo import controller_voltage, param_symbols
from ehopt.model.families.rotary_step import plant_step_expr
from ehopt.model.implementation import (
    CYLINDER_ASSUMPTIONS,
    CYLINDER_DEPLOYABLE,
    DEPLOYABLE,
    Implementation,
    ImplementationError,
    default_assumptions,
    default_implementation,
    implementation_from_mapping,
)
from ehopt.model.references import step
from ehopt.model.uncertainty import (
    UncertaintyError,
    default_uncertainty,
    load_uncertainty,
    uncertainty_from_mapping,
    uncertainty_preset,
)
from ehopt.sim.batch import BatchSimulator, step_function
from ehopt.sim.batch_sampled import SampledBatchSimulator
from ehopt.sim.closed_loop import simulate
from ehopt.sim.sampled import noise_realisation, simulate_sampled
from ehopt.sim.sweep import SweepSpec, monte_carlo, run_sweep
from ehopt.tuning import monte_carlo as mc
from ehopt.tuning.gains import Scenario
from ehopt.tuning.monte_carlo import certify_by_monte_carlo, noise_margin_pct

CYL = load_preset("cylinder")
PAPER = load_preset("paper")
GAINS = ((10.0, 0.1), (30.0, 0.2))  # around the cylinder's no-overshoot designs
T_FINAL = 0.3


@pytest.mark.parametrize("amplitude", [0.05, -0.05], ids=["extend", "retract"])
def test_batch_cylinder_matches_the_event_driven_exact_loop(amplitude):
    ref = step(amplitude)
    sim = BatchSimulator(ref, T_FINAL, family=CYLINDER)
    kp, kd = np.array([g[0] for g in GAINS]), np.array([g[1] for g in GAINS])
    res = sim.run(CYL, kp, kd)
    assert res.success.all() and res.origin == pytest.approx(CYL.x0)
    batch = res.step_metrics()
    for i, (p, d) in enumerate(GAINS):
        exact = simulate(CYL, p, d, ref, T_FINAL)
        m = exact.step_metrics()
        # the generic step at h = 0.1 ms: about 1e-4 s rise, 1e-4 % overshoot, 15 um
        assert abs(batch["rise_time_s"][i] - m.rise_time_s) < 3e-4
        assert abs(batch["overshoot_pct"][i] - m.overshoot_pct) < 2e-3
        assert abs(batch["final_error_pct"][i] - m.final_error_pct) < 5e-3
        assert np.max(np.abs(res.position[i] - exact.position)) < 5e-5  # [m]
        assert res.position[i, 0] == CYL.x0  # from the rest state at x0


def test_batch_cylinder_holds_at_rest_and_flags_leaving_the_stroke():
    ref = step(0.01, t_step=0.15)  # at rest at x0 until 0.15 s
    res = BatchSimulator(ref, 0.2, family=CYLINDER, jit=False).run(CYL, 20.0, 0.05)
    exact = simulate(CYL, 20.0, 0.05, ref, 0.2)
    # the rest state's slow leakage creep (um) as on the exact loop
    assert np.max(np.abs(res.position[0, :150] - exact.position[:150])) < 1e-8
    out = BatchSimulator(step(0.2), 0.3, family=CYLINDER, jit=False).run(CYL, 20.0, 0.05)
    assert out.left_range.tolist() == [True] and out.success.tolist() == [False]
    assert np.all(np.isnan(out.step_metrics()["rise_time_s"]))


def test_batch_refuses_parameters_of_another_family():
    sim = BatchSimulator(step(0.05), 0.01, family=CYLINDER, jit=False)
    with pytest.raises(ValueError, match="rotary parameter set given to a simulator of the cyl"):
        sim.run(PAPER, 1.0, 0.0)
    with pytest.raises(ValueError, match=r"shape \(n, 24\)"):
        sim.run(PAPER.to_vector(), 1.0, 0.0)
    with pytest.raises(ValueError, match="cylinder parameter set"):
        BatchSimulator(step(1.0), 0.01, jit=False).run(CYL, 1.0, 0.0)


@pytest.mark.parametrize("amplitude", [0.05, -0.05], ids=["extend", "retract"])
def test_sampled_batch_cylinder_matches_the_reference_sampled_loop(amplitude):
    """The deployable loop (no velocity sensor: differenced position, filter, 16-bit
    converters, noise, one sample of delay) on the batch and on `ehopt.sim.sampled`."""
    imp = CYLINDER_DEPLOYABLE
    ref = step(amplitude)
    sim = SampledBatchSimulator(ref, T_FINAL, imp, family=CYLINDER)
    draws = np.array([5, 6])
    res = sim.run(CYL, [g[0] for g in GAINS], [g[1] for g in GAINS], draws=draws)
    assert res.success.all()
    batch = res.step_metrics()
    k = round(T_FINAL / imp.sample_time_s)
    for i, (p, d) in enumerate(GAINS):
        noise = noise_realisation(imp, k, draw=int(draws[i]))
        exact = simulate_sampled(CYL, p, d, ref, T_FINAL, imp, dt=1e-3, noise=noise)
        m = exact.step_metrics()
        assert np.max(np.abs(res.position[i] - exact.position)) < 5e-6  # [m]
        assert abs(batch["rise_time_s"][i] - m.rise_time_s) < 1e-4
        assert abs(batch["overshoot_pct"][i] - m.overshoot_pct) < 2e-3
        # the held voltage is the same but where a sub-um difference flips a converter step
        assert np.mean(np.abs(res.u[i] - exact.u) < 1e-9) > 0.75


def test_sampled_batch_differences_the_position_on_the_rotary_servo_too():
    """``speed_source = "position_difference"`` on the rotary batch (it read the
    tachogenerator regardless before) against the reference sampled loop."""
    imp = DEPLOYABLE.with_(speed_source="position_difference", speed_filter_s=2e-3)
    res = SampledBatchSimulator(step(1.0), 0.5, imp, jit=False).run(PAPER, 5.0, 2.0, draws=[3])
    noise = noise_realisation(imp, 500, draw=3)
    exact = simulate_sampled(PAPER, 5.0, 2.0, step(1.0), 0.5, imp, dt=1e-3, noise=noise)
    assert np.max(np.abs(res.position[0] - exact.position)) < 2e-3  # [rad], of 1 rad
    m, b = exact.step_metrics(), res.step_metrics()
    assert abs(b["rise_time_s"][0] - m.rise_time_s) < 2e-3


def test_rotary_batch_step_is_the_expression_its_results_were_computed_with():
    """The family-generic step function of the rotary servo generates the same C as the
    pre-family code: ``controller_voltage`` on ``[theta, omega, p_load, q, t]`` and the
    rotary scheme, parameters named by ``param_symbols``."""
    ref = step(1.0)
    s, w = ca.SX.sym("s", 5), ca.SX.sym("w", 18)
    P = param_symbols(w[:16])
    u = controller_voltage(s, ref.expr(s[4]), w[16], w[17], P)
    old = ca.Function("servo_step", [s, w], [plant_step_expr(s, u, P, 1e-4)], ["s", "w"],
                      ["s_next"])  # fmt: skip

    def c_code(fn):
        gen = ca.CodeGenerator("x.c", {"with_header": False})
        gen.add(fn)
        return gen.dump()

    assert ROTARY.fixed_step is plant_step_expr
    assert c_code(step_function(ref, 1e-4)) == c_code(old)
    assert c_code(step_function(ref, 1e-4, ROTARY)) == c_code(old)


# ------------------------------------------------------------------ sweep and Monte Carlo


def test_sweep_and_monte_carlo_run_on_the_cylinder():
    unc = default_uncertainty(CYL)
    spec = SweepSpec(step(0.05), T_FINAL, jit=False)
    res = monte_carlo(CYL, 20.0, 0.05, unc, 4, spec, seed=2, chunk_size=3)
    assert res.ok and res.n == 4 and res.samples.params_type is type(CYL)
    assert set(res.summary["worst_case"]["overshoot_pct"]["params"]) == set(unc.varied)
    cyl_spec = SweepSpec(step(0.05), T_FINAL, jit=False, family="cylinder")
    out = run_sweep(cyl_spec, res.samples.values, 20.0, 0.05, chunk_size=2)
    assert np.array_equal(out["overshoot_pct"], res.metrics["overshoot_pct"], equal_nan=True)
    assert not out["left_range"].any()
    with pytest.raises(ValueError, match="the sweep is for the rotary family"):
        monte_carlo(CYL, 20.0, 0.05, unc, 4, SweepSpec(step(0.05), T_FINAL, family="rotary"))
    with pytest.raises(ValueError, match="not a known servo family"):
        run_sweep(SweepSpec(step(0.05), T_FINAL, family="linear_drive"), CYL.to_vector(), 1, 0)


def test_monte_carlo_certificate_runs_on_the_cylinder():
    scenarios = [Scenario("extend", 0.05, T_FINAL, CYL), Scenario("retract", -0.05, T_FINAL, CYL)]
    imp, unc = default_implementation(CYL), default_uncertainty(CYL)
    cert = certify_by_monte_carlo(
        scenarios, 20.0, 0.05, imp, unc, CYL, draws=6, seed=1, exact_checks=2
    )
    assert cert.stats["all_simulations_succeeded"] and cert.stats["simulations"] == 12
    assert cert.failures == 0 and not cert.certified  # 6 draws cannot bound 1 %
    assert cert.upper_95 == mc.clopper_pearson_upper(0, 6)
    for check in cert.exact_checks:  # the batch against the event-driven loop, same noise
        assert abs(check["exact_overshoot_pct"] - check["batch_overshoot_pct"]) < 5e-3
    rows = {row["name"]: row for row in cert.per_scenario}
    assert rows["retract"]["worst_overshoot_pct"] == 0.0
    assert 0.05 < rows["extend"]["median_rise_time_s"] < 0.1
    assert cert.stats["uncertainty"] == "preset uncertainty_cylinder"


def test_analog_certificate_on_the_nominal_cylinder():
    """No uncertainty, the analog loop: every draw is the nominal plant on the analog batch."""
    scenarios = [Scenario("extend", 0.05, T_FINAL, CYL)]
    cert = certify_by_monte_carlo(
        scenarios, 20.0, 0.05, Implementation(), None, CYL, draws=2, exact_checks=1
    )
    (check,) = cert.exact_checks
    assert cert.stats["all_simulations_succeeded"] and cert.stats["uncertainty"] is None
    assert abs(check["exact_overshoot_pct"] - check["batch_overshoot_pct"]) < 2e-3


def test_noise_margin_through_the_family_linearisation():
    imp = DEPLOYABLE
    # the rotary servo's own plant and the family linearisation give the same margin
    for kp, kd in ((7.0, 8.0), (3.0, 3.0)):
        own = noise_margin_pct(PAPER, kp, kd, imp, 1.0)
        A, b, c_th, c_om, k_th, k_y = mc._family_loop(PAPER, kp, kd)
        assert k_th == pytest.approx(-PAPER.Ka * kp * PAPER.Ks, rel=1e-15)
        assert k_y == pytest.approx(-PAPER.Ka * kd * PAPER.Kt, rel=1e-15)
        rot = mc._rotary_loop(PAPER, kp, kd)
        z_own = np.linalg.eigvals(rot[0])
        z_fam = np.linalg.eigvals(A)
        assert np.sort_complex(z_own) == pytest.approx(np.sort_complex(z_fam), rel=1e-9)
        assert own > 0
    # the cylinder: no speed sensor, the differenced position carries the noise
    cyl = CYLINDER_DEPLOYABLE
    one = noise_margin_pct(CYL, 20.0, 0.05, cyl, 0.05)
    assert 0 < one < 0.1 and math.isfinite(one)
    assert noise_margin_pct(CYL, 20.0, 0.05, cyl, 0.025) == pytest.approx(2 * one, rel=1e-9)
    quiet = cyl.with_(position_noise_rms_rad=0.0, position_bits=0, output_bits=0)
    assert noise_margin_pct(CYL, 20.0, 0.05, quiet, 0.05) == 0.0
    assert noise_margin_pct(CYL, 20.0, 0.05, cyl.with_(position_noise_rms_rad=1e-5), 0.05) > one
    # near the loop's stability edge the slow leakage modes sit near 1: the balanced
    # Lyapunov solve gives its answer without an ill-conditioning warning (an error here)
    edge = noise_margin_pct(CYL, 1.0, 0.77, cyl, 0.05)
    assert edge == pytest.approx(0.0231245630542, rel=1e-8)  # the series sum, 2e5 terms


# ------------------------------------------------------------- uncertainty and the loop


def test_cylinder_uncertainty_preset_is_the_cylinders_and_samples_valid_tables():
    assert uncertainty_preset(CYLINDER) == "uncertainty_cylinder"
    assert uncertainty_preset(PAPER) == "uncertainty"
    unc = default_uncertainty("cylinder")
    assert unc.family is CYLINDER and unc.to_dict()["family"] == "cylinder"
    assert "family" not in load_uncertainty().to_dict()  # the rotary record unchanged
    assert {"m", "Fc", "B", "Ci", "Kh", "air_fraction"} <= set(unc.varied)
    assert all(s.note.startswith("assumption:") for s in unc.spreads)
    samples = unc.sample(CYL, 200, seed=0)
    assert samples.params(7).m == samples.column("m")[7]
    hot = unc.at_temperature(CYL, 60.0)  # thinner oil: more leakage, less viscous friction
    assert hot.Ci > CYL.Ci and hot.B < CYL.B and hot.Kh < CYL.Kh and hot.m == CYL.m
    with pytest.raises(UncertaintyError, match="nominal is a rotary parameter set"):
        unc.sample(PAPER, 3)
    with pytest.raises(UncertaintyError, match="'uncertainty_cylinder'"):
        load_uncertainty().sample(CYL, 3)
    with pytest.raises(UncertaintyError, match="ships no uncertainty preset"):
        default_uncertainty("linear_drive")


def _cylinder_table() -> dict:
    text = (resources.files("ehopt") / "presets" / "uncertainty_cylinder.toml").read_text()
    return tomllib.loads(text)


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (lambda d: d["parameters"].update(Le={}, Tc={}), r"unknown parameters 'Le', 'Tc' of the "
         r"cylinder family; known: A_A"),
        (lambda d: d["parameters"].update(Jm={}), r"unknown parameter 'Jm' of the cylinder"),
        (lambda d: d["settings"].update(family="linear_drive"), "not a known servo family"),
        (lambda d: d["settings"].update(family=3), "must be a string"),
        (lambda d: d["settings"].update(colour="red"), "may only hold 'description' and"),
        (lambda d: d.update(family="cylinder"), r"unknown table\(s\) \['family'\]"),
        (lambda d: d["parameters"]["Fc"].update(low=-0.5), "must be nonnegative"),
        (lambda d: d["parameters"]["m"].update(hgh=1.3), r"unknown key\(s\) \['hgh'\]"),
    ],
)  # fmt: skip
def test_cylinder_uncertainty_is_validated_strictly(change, message):
    data = _cylinder_table()
    change(data)
    with pytest.raises(UncertaintyError, match=message):
        uncertainty_from_mapping(data, "u.toml")


def test_uncertainty_family_checks():
    # the rotary file read as a cylinder one: its names are not the cylinder's
    rotary = tomllib.loads((resources.files("ehopt") / "presets" / "uncertainty.toml").read_text())
    with pytest.raises(UncertaintyError, match="unknown parameters 'Le', 'Tc'"):
        uncertainty_from_mapping(rotary, "u.toml", family=CYLINDER)
    with pytest.raises(UncertaintyError, match="but the family given is 'rotary'"):
        uncertainty_from_mapping(_cylinder_table(), "u.toml", family=ROTARY)
    # a draw that breaks the table's cross-field rule names the draw
    data = _cylinder_table()
    data["parameters"]["F_ext"] = {
        "distribution": "uniform", "low": -9000.0, "high": 9000.0, "scale": "absolute",
        "unit": "N", "note": "too wide: the rest state cannot hold it",
    }  # fmt: skip
    unc = uncertainty_from_mapping(data, "u.toml")
    with pytest.raises(UncertaintyError, match=r"u.toml: sample \d+ is not a valid .*F_ext"):
        unc.sample(CYL, 50, seed=0)


def test_cylinder_deployable_implementation_is_stated():
    imp = default_implementation(CYLINDER)
    assert imp is CYLINDER_DEPLOYABLE and default_implementation(CYL) is imp
    assert imp.sampled and imp.differentiates_position and imp.speed_filter_s > 0
    assert imp.speed_noise_rms_rad_s == 0.0 and imp.speed_bits == 0
    assert imp.position_range_rad >= CYL.stroke  # the converter spans the stroke
    assert 0 < imp.position_step_rad < 1e-4  # [m]
    assumptions = default_assumptions("cylinder")
    assert assumptions == CYLINDER_ASSUMPTIONS
    changed = {k for k, v in imp.to_dict().items() if k != "controller" and v != 0}
    assert changed - {"noise_seed"} <= set(assumptions)
    assert "noise 0.005 mm rms" in imp.describe(CYLINDER)  # the family's units
    assert "noise 0.2 mrad and 0.2 rad/s rms" in DEPLOYABLE.describe()  # unchanged
    assert default_implementation("rotary") is DEPLOYABLE
    with pytest.raises(ImplementationError, match="no default deployable implementation"):
        default_implementation("linear_drive")
    table = {"controller": "sampled", "delay_samples": 2}
    read = implementation_from_mapping(table, "implementation", defaults=imp)
    assert read == imp.with_(delay_samples=2)
    assert implementation_from_mapping(table, "i") == DEPLOYABLE.with_(delay_samples=2)
