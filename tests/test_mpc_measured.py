"""The NMPC on the rig's sensors: the estimator, offset-free tracking, the bound under mismatch.

Every closed loop runs on the exact sampled plant (stick/slip friction, hard
saturation) through the rig's loop: 12-bit converters, sensor noise, one
sample of computation delay (`ehopt.mpc.measured`), Ts = 2 ms.
"""

import numpy as np
import pytest

from ehopt.model import references as refs
from ehopt.model.implementation import DEPLOYABLE
from ehopt.model.presets import load_preset
from ehopt.model.uncertainty import load_uncertainty
from ehopt.mpc.controller import MPCConfig, pd_voltage, run_closed_loop
from ehopt.mpc.estimator import EKF, EstimatorConfig, measurement_sigma
from ehopt.mpc.measured import (
    MeasuredNMPC,
    estimator_config,
    output_converter,
    rig_implementation,
    rig_sensor,
)
from ehopt.mpc.measured_study import (
    clopper_pearson_upper,
    mismatch_plants,
    robust_ocp,
    run_measured,
)
from ehopt.mpc.prediction import SCALE
from ehopt.sim.plant import SampledPlant

PAPER = load_preset("paper")
DT = 2e-3
RIG = rig_implementation(DEPLOYABLE, DT, 1)
IDEAL = rig_implementation(
    DEPLOYABLE.with_(
        position_noise_rms_rad=0.0,
        speed_noise_rms_rad_s=0.0,
        position_bits=0,
        speed_bits=0,
        output_bits=0,
    ),
    DT,
    1,
)
CONFIG = MPCConfig(ocp=robust_ocp(DT, 20), delay_samples=1, on_deadline="count")


@pytest.fixture(scope="module")
def controllers():
    """One measured-output NMPC per step (reset by every closed loop), rig noise levels."""
    est = estimator_config(RIG)
    return {a: MeasuredNMPC(PAPER, refs.step(a), CONFIG, est) for a in (1.0, -0.65)}


def test_estimator_converges_on_the_nominal_plant_from_a_wrong_initial_state():
    """EKF on a plant the sampled PD drives: 50 mrad, 20 rad/s, 2 MPa, d = 0.5 wrong at start."""
    ekf = EKF(PAPER, CONFIG.ocp, estimator_config(RIG))
    plant = SampledPlant(PAPER, DT)
    sensor = rig_sensor(RIG, PAPER, 150, draw=3)
    x_true = plant.x.copy()
    wrong = np.array([0.05 * PAPER.n, 20.0, 2e6, 0.0]) / SCALE
    ekf.reset(np.concatenate([wrong, [0.5]]))
    ref, errors = 0.5, []
    for k in range(150):
        xi = ekf.correct(sensor(k, plant.x))
        errors.append(np.abs(xi[:4] * SCALE - plant.x))
        u = pd_voltage(PAPER, 3.0, 3.0, ref, plant.x)
        ekf.predict(u)
        x_true = plant.step(u).x
    errors = np.array(errors)
    assert errors[0, 0] / PAPER.n > 0.03 and errors[0, 2] > 1e6  # started wrong
    late = errors[-50:]  # the last 0.1 s: moving and at rest
    assert np.max(late[:, 0]) / PAPER.n < 1.5e-3  # load angle [rad]: the converter's step
    assert np.max(late[:, 1]) < 2.0  # motor speed [rad/s]
    assert np.max(late[:, 2]) < 0.3e6  # load pressure [Pa]: not measured, estimated
    assert np.all(np.isfinite(x_true))
    assert ekf.position_sigma() < 1e-3
    # the filter's own noise model: sensor noise and converter rounding
    pos, spd = measurement_sigma(RIG)
    assert pos == pytest.approx(
        np.hypot(RIG.position_noise_rms_rad, RIG.position_step_rad / 12**0.5)
    )
    assert spd > RIG.speed_noise_rms_rad_s


def test_ramp_with_a_constant_leakage_error_is_tracked_without_offset():
    """Le +30 %: the leakage state converges to 0.3 and removes the offset the error causes.

    Ideal sensors, so the steady ramp error is the loop's own; the reference is the
    same controller on the nominal plant (its one-sample-delay compensation leaves a
    ~0.3 ms lead on a ramp, with or without the estimator). With the leakage state
    frozen at 0 the error moves by the leakage error's share.
    """
    ref = refs.ramp(1.0)
    plant = PAPER.with_(Le=1.3 * PAPER.Le)
    frozen = EstimatorConfig(
        process_sigma=(1e-5, 2e-3, 0.05, 0.02, 1e-9),
        initial_sigma=(1e-3, 0.01, 2.0, 1.0, 1e-9),
        **dict(
            zip(("position_sigma_rad", "speed_sigma_rad_s"), measurement_sigma(IDEAL), strict=True)
        ),
    )
    out = {}
    for name, est, p in (
        ("nominal", estimator_config(IDEAL), PAPER),
        ("leak", estimator_config(IDEAL), plant),
        ("frozen", frozen, plant),
    ):
        ctrl = MeasuredNMPC(PAPER, ref, CONFIG, est)
        res = run_measured(ctrl, p, ref, 0.5, IDEAL)
        error = res.ref - res.position
        out[name] = (float(np.mean(error[-75:])), float(np.ptp(error[-75:])), ctrl.estimates[-1][4])
    assert out["leak"][2] == pytest.approx(0.3, abs=0.02)  # the leakage deviation found
    assert out["nominal"][2] == pytest.approx(0.0, abs=0.02)
    assert out["leak"][1] < 2e-5  # steady: no drift of the error along the ramp
    assert abs(out["leak"][0] - out["nominal"][0]) < 3e-5  # no offset from the leakage error
    assert abs(out["frozen"][0] - out["nominal"][0]) > 1e-4  # without the state: an offset


def test_optional_load_pressure_sensor_sharpens_the_pressure_estimate():
    """A third output, p_load with 20 kPa noise: the step keeps the bound, p is tracked closer."""
    ref, n, sigma_p = refs.step(1.0), 150, 2e4
    err = {}
    for name, p_sigma in (("angle+speed", None), ("angle+speed+p", sigma_p)):
        ctrl = MeasuredNMPC(PAPER, ref, CONFIG, estimator_config(RIG, pressure_sigma_pa=p_sigma))
        res = run_closed_loop(
            ctrl,
            SampledPlant(PAPER, DT),
            ref,
            n * DT,
            delay_samples=1,
            sensor=rig_sensor(RIG, PAPER, n, draw=2, pressure_sigma_pa=p_sigma),
            output=output_converter(RIG, PAPER.u_max),
        )
        assert ctrl.ekf.config.n_outputs == (2 if p_sigma is None else 3)
        step = res.metrics["step"]
        assert res.failures == 0 and step["rose"] and step["overshoot_pct"] <= 0.1, (name, step)
        p_hat = np.array([xi[2] for xi in ctrl.estimates]) * SCALE[2]
        err[name] = float(np.sqrt(np.mean((p_hat[20:] - res.x[20:n, 2]) ** 2)))
    assert err["angle+speed+p"] < 0.5 * err["angle+speed"], err


CASES = ["Le-30%", "Le+30%", "Tc-30%", "Tc+30%", "Kh-30%", "Kh+30%", "cold_oil", "hot_oil"]


@pytest.mark.parametrize("case", CASES)
def test_bound_held_under_mismatch_with_noisy_delayed_sensors(controllers, case):
    """Steps up 1 rad and down 0.65 rad keep overshoot <= 0.1 % (quick: 0.3 s, one noise draw)."""
    plant = mismatch_plants(PAPER, load_uncertainty("uncertainty"))[case][0]
    for amp, ctrl in controllers.items():
        res = run_measured(ctrl, plant, refs.step(amp), 0.3, RIG, draw=1)
        step = res.metrics["step"]
        assert res.failures == 0
        assert step["overshoot_pct"] <= 0.1, (case, amp, step)
        assert step["rose"]


def test_oil_ends_and_clopper_pearson():
    unc = load_uncertainty("uncertainty")
    assert sorted(mismatch_plants(PAPER, unc)) == sorted(CASES)
    ends = unc.temperature_ends()
    assert ends == {"cold_oil": 20.0, "hot_oil": 60.0}
    hot = unc.at_temperature(PAPER, 60.0)
    assert hot.Le / PAPER.Le == pytest.approx(np.exp(0.045 * 20))
    assert hot.Kh / PAPER.Kh == pytest.approx(0.9) and hot.Tc == PAPER.Tc
    assert clopper_pearson_upper(0, 500) == pytest.approx(1 - 0.05 ** (1 / 500))
    assert clopper_pearson_upper(5, 5) == 1.0


def test_bad_estimator_options_and_solver_are_refused():
    with pytest.raises(ValueError, match="position_sigma_rad"):
        EstimatorConfig(position_sigma_rad=0.0)
    with pytest.raises(ValueError, match="process_sigma"):
        EstimatorConfig(process_sigma=(1.0, 1.0))
    with pytest.raises(ValueError, match="leak_range"):
        EstimatorConfig(leak_range=(1.5, 2.0))
    with pytest.raises(ValueError, match="solver"):
        MeasuredNMPC(PAPER, refs.step(1.0), MPCConfig(solver="ipopt"))
    ekf = EKF(PAPER, CONFIG.ocp)
    with pytest.raises(ValueError, match="y = "):
        ekf.correct(np.array([np.nan, 0.0]))


@pytest.mark.committed
def test_committed_mpc_compare_runs_the_measured_nmpc_of_this_code():
    """results/mpc_compare: the main NMPC's settings are this code's, its numbers consistent."""
    import json
    from pathlib import Path

    from ehopt.export.mpc import measured_from_study
    from ehopt.mpc.measured_study import ROBUST

    path = Path(__file__).resolve().parents[1] / "results" / "mpc_compare" / "summary.json"
    s = json.loads(path.read_text())
    tightening, est, delay = measured_from_study(s)
    assert tightening == {**ROBUST, "backoff_rad": 0.0} and delay == 1
    loop = rig_implementation(DEPLOYABLE.with_(**s["measured"]["loop"]), DT, 1)
    assert est == estimator_config(loop)
    mc = s["measured"]["monte_carlo"]
    assert mc["draws"] >= 500 and len(s["measured"]["monte_carlo_draws"]) == mc["draws"]
    for ctrl in ("nmpc", "pd"):
        c = mc["controllers"][ctrl]
        for sc in ("step_up", "step_down"):
            over = [
                r[f"{ctrl}_{sc}"]["overshoot_pct"] or 0.0
                for r in s["measured"]["monte_carlo_draws"]
            ]
            k = sum(v > 0.1 for v in over)
            assert c[sc]["violations"] == k and c[sc]["probability"] == k / mc["draws"]
            assert c[sc]["upper_95"] == pytest.approx(clopper_pearson_upper(k, mc["draws"]))
    for case, scs in s["results"]["mismatch"].items():  # the bound the issue asks for
        for sc in ("step_up", "step_down"):
            assert scs[sc]["nmpc_measured"]["overshoot_pct"] <= 0.1, (case, sc)
    assert set(s["results"]["mismatch"]) == set(CASES)


@pytest.mark.committed
def test_committed_deployable_pd_is_the_tuning_studys_and_its_draws_rerun():
    """mpc_compare's PD is results/tune_pd's deployable design; its worst draw re-simulates."""
    import json
    from pathlib import Path

    from ehopt.export.design import load_design
    from ehopt.mpc.measured_study import SampledPDDesign, run_pd_sampled

    results = Path(__file__).resolve().parents[1] / "results"
    s = json.loads((results / "mpc_compare" / "summary.json").read_text())
    pd = s["measured"]["pd_deployable"]
    design = load_design(results / "tune_pd", "deployable")
    # results/tune_pd is regenerated by the main job, results/mpc_compare only by its own
    # study: the deployable NLP re-run lands on the same gains to floating-point noise
    # (1e-15 relative seen between two runs on one machine; another BLAS moves the converged
    # point by at most IPOPT's tolerance). 1e-6 relative is far above that noise and far below
    # a change that shows in any reported figure (rise times are reported to 0.1 ms of ~150 ms).
    assert pd["kp"] == pytest.approx(design.kp, rel=1e-6)
    assert pd["kd"] == pytest.approx(design.kd, rel=1e-6)
    assert pd["implementation"] == design.implementation.to_dict()
    assert "results/tune_pd/summary.json" in pd["source"]
    mc = s["measured"]["monte_carlo"]
    worst = mc["controllers"]["pd"]["step_up"]["worst_draws"][0]["draw"]
    row = next(r for r in s["measured"]["monte_carlo_draws"] if r["draw"] == worst)
    plant = load_uncertainty("uncertainty").sample(PAPER, mc["draws"], mc["seed"]).params(worst)
    sim = run_pd_sampled(
        SampledPDDesign(design.kp, design.kd, design.implementation, "test"),
        plant,
        refs.step(1.0),
        mc["t_final_s"],
        draw=worst,
    )
    new = sim.step_metrics().to_dict()
    assert new["overshoot_pct"] == pytest.approx(row["pd_step_up"]["overshoot_pct"], abs=1e-6)
    assert new["rise_time_s"] == pytest.approx(row["pd_step_up"]["rise_time_s"], abs=1e-6)


@pytest.mark.committed
def test_committed_benchmark_times_the_measured_step_of_this_code():
    """results/benchmark.json, topic mpc: the measured step of this configuration, repeated."""
    import json
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "results" / "benchmark.json"
    block = json.loads(path.read_text())["mpc"]
    m = block["measured"]
    assert m["config"] == "robust_ocp (tightened bound), delay 1 sample, " + RIG.describe()
    assert block["quick"] is False
    for side in ("python", "c", "c_full_state_same_config"):
        r = m[side]
        reps = r["repeats"]
        assert len(reps["cpu_p99_ms"]) == len(reps["wall_p50_ms"]) >= 3, side
        assert r["failures"] == 0 and r["samples"] >= 1000, side
        assert min(reps["cpu_p99_ms"]) <= r["cpu"]["max_ms"], side
        assert r["overshoot_pct"] <= 0.1, side
    assert m["python"]["p99_within_sample_time_cpu"] == (m["python"]["cpu"]["p99_ms"] <= 1e3 * DT)
    goal = m["goal"]
    assert goal["p99_met_cpu"] == (m["c"]["cpu"]["p99_ms"] <= goal["p99_ms"])
    assert goal["p50_met_cpu"] == (m["c"]["cpu"]["p50_ms"] <= goal["p50_ms"])
