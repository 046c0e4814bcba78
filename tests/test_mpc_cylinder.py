"""The NMPC of `ehopt.mpc` on the differential cylinder (a family other than the rotary servo).

The full-state NMPC of the study file in closed loop on the exact plant (no overshoot,
rise near the time-optimal limit), the estimator from the cylinder's sensors (piston
position and both chamber pressures: the unmeasured speed and spool are recovered),
the sensors' converters and the pressure-transducer fields of `Implementation`,
``ehopt mpc --preset cylinder`` (the family's columns, start and defaults), the quick
mode of the study, and the committed ``results/mpc_compare_cylinder`` against
the code (a case re-simulated, the goals recomputed from its tables).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from ehopt.model.families.cylinder import CYLINDER
from ehopt.model.implementation import (
    CYLINDER_DEPLOYABLE,
    DEPLOYABLE,
    Implementation,
    ImplementationError,
)
from ehopt.model.presets import load_preset
from ehopt.model.references import step
from ehopt.mpc.controller import NMPC, run_closed_loop
from ehopt.mpc.estimator import EKF, initial_estimate, sensor_states
from ehopt.mpc.family_study import load_study, mpc_config, ocp_config
from ehopt.mpc.measured import estimator_config, rig_implementation, rig_sensor
from ehopt.mpc.measured_study import SampledPDDesign, run_pd_sampled
from ehopt.sim.plant import SampledPlant

ROOT = Path(__file__).resolve().parents[1]
STUDY = ROOT / "studies" / "mpc_compare_cylinder.toml"
FOLDER = ROOT / "results" / "mpc_compare_cylinder"
CYL = load_preset("cylinder")


@pytest.fixture(scope="module")
def study():
    return load_study(STUDY)


def _pd(kp=39.2, kd=0.076):
    return SampledPDDesign(kp, kd, CYLINDER_DEPLOYABLE, "test gains")


def test_pressure_fields_leave_the_rotary_loop_as_it_was():
    assert not DEPLOYABLE.has_pressure_sensors
    assert "pressure_bits" not in DEPLOYABLE.to_dict()  # the rotary tables read back equal
    assert Implementation(**DEPLOYABLE.to_dict()) == DEPLOYABLE
    cyl = CYLINDER_DEPLOYABLE.to_dict()
    assert cyl["pressure_range_pa"] == 250e5 and Implementation(**cyl) == CYLINDER_DEPLOYABLE
    assert CYLINDER_DEPLOYABLE.pressure_step_pa == pytest.approx(2 * 250e5 / 2**16)
    with pytest.raises(ImplementationError, match="pressure_noise_rms_pa"):
        DEPLOYABLE.with_(pressure_noise_rms_pa=-1.0)
    with pytest.raises(ImplementationError, match="pressure_range_pa = 0"):
        DEPLOYABLE.with_(pressure_bits=12)


def test_full_state_nmpc_steps_the_exact_cylinder_without_overshoot(study):
    """The study's full-state NMPC, extend 50 mm: no overshoot, within 0.5 % at 250 ms, rise
    within 1.3x the time-optimal limit the tuning study reports (62.6 ms; the study's
    input weights, chosen for the measured-output NMPC, give about 1.2x here)."""
    cfg = mpc_config(study, ocp_config(study, CYL, measured=False), _pd(), 0)
    ref = step(0.05)
    ctrl = NMPC(CYL, ref, cfg)
    res = run_closed_loop(ctrl, SampledPlant(CYL, cfg.dt), ref, 0.25)
    m = res.metrics["step"]
    limit = json.loads((ROOT / "results/tune_pd_cylinder/summary.json").read_text())
    limit = limit["time_optimal"][0]["rise_time_s"]
    assert m["overshoot_pct"] <= 0.1
    assert limit <= m["rise_time_s"] <= 1.3 * limit
    assert abs(m["final_error_pct"]) <= 0.5
    assert res.x.shape == (251, 5) and res.position[0] == pytest.approx(CYL.x0)


def test_estimator_recovers_speed_and_spool_from_position_and_pressures(study):
    """EKF on (x, p_A, p_B) through the rig's converters and noise, valve driven open
    loop: the unmeasured speed and spool follow the plant's, the pressures within 0.5 bar."""
    imp = rig_implementation(CYLINDER_DEPLOYABLE, 1e-3, 1)
    ocp = ocp_config(study, CYL, measured=True)
    est = estimator_config(imp, CYL, **{k: tuple(v) for k, v in study.raw["estimator"].items()})
    assert est.n_outputs == 3 and sensor_states(CYL, est) == (0, 2, 3)
    ekf = EKF(CYL, ocp, est)
    plant = SampledPlant(CYL, 1e-3)
    sensor = rig_sensor(imp, CYL, 120, draw=3)
    u_seq = np.concatenate([np.full(30, 6.0), np.full(10, -6.0), np.zeros(40), np.full(40, -4.0)])
    err_v, err_p, err_s = [], [], []
    for k, u in enumerate(u_seq):
        y = sensor(k, plant.x)
        assert y[1] == pytest.approx(plant.x[2], abs=5e4)  # a pressure reading [Pa]
        ekf.correct(y)
        if k >= 10:
            e = ekf.state - plant.x
            err_v.append(abs(e[1]))
            err_p.append(max(abs(e[2]), abs(e[3])))
            err_s.append(abs(e[4]))
        ekf.predict(u)
        plant.step(u)
    assert np.median(err_v) < 0.02  # m/s (the slew speed is ~0.4 m/s at 6 V)
    assert max(err_p) < 0.5e5  # Pa
    assert np.median(err_s) < 0.05


def _ekf_run(params, ekf, u_seq, sensor):
    """Closed nothing: the filter on the exact plant driven open loop by ``u_seq`` [V];
    returns the corrected d and its variance per sample and the command held before each."""
    plant = SampledPlant(params, ekf.ocp.dt)
    d, var, held = [], [], [None]
    for k, u in enumerate(u_seq):
        xi = ekf.correct(sensor(k, plant.x))
        d.append(xi[-1])
        var.append(ekf.P[-1, -1])
        ekf.predict(u)
        plant.step(u)
        held.append(u)
    return np.array(d), np.array(var), held[:-1]


def test_cylinder_ekf_keeps_d_after_a_saturated_sample(study):
    """`MPCSpec.hold_saturated`: a correction after a sample at +-u_max leaves d and its
    variance as predicted (the consider update), one after an unsaturated sample moves d;
    on a plant with 30 % more mass (an acceleration error the filter would take for a force)
    d stays where it was over the whole saturated stretch."""
    assert CYL.family.mpc.hold_saturated == 0.999
    imp = rig_implementation(CYLINDER_DEPLOYABLE, 1e-3, 1)
    ocp = ocp_config(study, CYL, measured=True)
    est = estimator_config(imp, CYL, **{k: tuple(v) for k, v in study.raw["estimator"].items()})
    ekf = EKF(CYL, ocp, est)
    assert ekf.correct_fn.n_in() == 4 and ekf.correct_fn.name_in(3) == "hold"
    heavy = CYL.with_(m=1.3 * CYL.m)
    u_seq = np.concatenate([np.full(25, CYL.u_max), np.full(15, 0.6 * CYL.u_max)])
    d, var, held = _ekf_run(heavy, ekf, u_seq, rig_sensor(imp, heavy, 40, draw=1))
    q_d = est.process_sigma[-1] ** 2  # the random walk's variance per sample
    for k in range(1, 26):  # the held command of samples 1..25 was u_max
        assert d[k] == d[k - 1], k
        assert var[k] == pytest.approx(var[k - 1] + q_d, rel=1e-9), k
    moved = np.abs(np.diff(d[26:]))  # unsaturated: the corrections update d
    assert np.all(moved > 0) and np.max(moved) > 1e-4
    # the same functions with the flag 0 (no hold) take the mass error for a force
    plant, sensor = SampledPlant(heavy, 1e-3), rig_sensor(imp, heavy, 40, draw=1)
    xi0 = initial_estimate(CYL, sensor(0, plant.x))
    xi, P = (np.asarray(v) for v in ekf.correct_fn(xi0, ekf.P0, sensor(0, plant.x), 0.0))
    d_free = [float(xi.ravel()[-1])]
    for k, u in enumerate(u_seq[:25], start=1):
        plant.step(u)
        xi, P = ekf.predict_fn(xi, P, u)
        xi, P = (np.asarray(v) for v in ekf.correct_fn(xi, P, sensor(k, plant.x), 0.0))
        d_free.append(float(xi.ravel()[-1]))
    assert np.max(np.abs(d_free)) > 0.05


def test_rotary_ekf_has_no_hold():
    """The rotary servo declares no hold: its correction has three inputs (its C exports'
    functions) and a saturated sample still updates the leakage deviation."""
    from ehopt.model.family import MPCSpec
    from ehopt.mpc.config import OCPConfig
    from ehopt.mpc.estimator import EstimatorConfig, hold_threshold

    rot = load_preset("paper")
    assert rot.family.mpc.hold_saturated is None and hold_threshold(rot) is None
    ekf = EKF(rot, OCPConfig(), EstimatorConfig())
    assert ekf.correct_fn.n_in() == 3 and ekf._hold_u is None
    plant = SampledPlant(rot, 2e-3)
    for _ in range(10):
        xi = ekf.correct(np.array([plant.x[0] / rot.n, plant.x[1]]))
        ekf.predict(rot.u_max)
        plant.step(rot.u_max)
    assert xi[-1] != 0.0
    spec = CYL.family.mpc
    for bad in (0.0, 1.5, float("nan")):
        with pytest.raises(ValueError, match="MPCSpec.hold_saturated"):
            MPCSpec(spec.trim, spec.brake_voltage, spec.disturbance, spec.sensors,
                    hold_saturated=bad)  # fmt: skip


def test_rig_sensor_quantises_the_pressures_and_needs_transducers():
    imp = rig_implementation(CYLINDER_DEPLOYABLE, 1e-3, 1)
    sensor = rig_sensor(imp.with_(pressure_noise_rms_pa=0.0), CYL, 3)
    y = sensor(0, CYLINDER.rest_state(CYL, CYL.x0))
    step_pa = imp.pressure_step_pa
    assert y[1] / step_pa == pytest.approx(round(y[1] / step_pa), abs=1e-9)
    with pytest.raises(ValueError, match="pressure transducers"):
        rig_sensor(imp.with_(pressure_bits=0, pressure_range_pa=0.0, pressure_noise_rms_pa=0.0),
                   CYL, 3)  # fmt: skip


def test_cli_mpc_runs_the_cylinder_with_its_columns_start_and_defaults(tmp_path, capsys):
    """``ehopt mpc --preset cylinder``: the family's CSV columns (positions absolute), the
    plant at rest at x0, the reference x0 + amplitude, the family's NMPC defaults (Ts
    1 ms, its weights and fallback); the CSV equals the same loop built by hand."""
    from ehopt.cli import main
    from ehopt.mpc.config import OCPConfig, Weights
    from ehopt.mpc.controller import MPCConfig

    out = tmp_path / "cyl.csv"
    # a deadline of 10 s: no wall-clock fallback, so that both loops are the same numbers
    args = ["mpc", "--preset", "cylinder", "--amplitude", "0.05", "--t-final", "0.05"]
    assert main([*args, "--no-jit", "--deadline", "10", "--json", "--out", str(out)]) == 0
    data = json.loads(capsys.readouterr().out)
    assert data["dt_s"] == 1e-3 and data["horizon"] == 20 and data["samples"] == 50
    assert data["failures"] == data["fallbacks"] == 0 and data["plant_params"]["x0"] == CYL.x0
    rows = out.read_text().splitlines()
    assert rows[0].split(",") == ["t", "ref", "x", "v", "p_A", "p_B", "s", "u", "solve_ms"]
    first = [float(v) for v in rows[1].split(",")]
    assert first[1] == pytest.approx(CYL.x0 + 0.05) and first[2] == CYL.x0 and first[3] == 0.0
    d = CYLINDER.mpc.code.defaults
    ocp = OCPConfig(dt=1e-3, horizon=20, smoothing=CYLINDER.default_smoothing,
                    weights=Weights(**dict(d.weights)), **dict(d.ocp))  # fmt: skip
    cfg = MPCConfig(ocp=ocp, jit=False, fallback_kp=d.fallback_kp, fallback_kd=d.fallback_kd,
                    qp_solver=d.qp_solver, qp_violation_tol=d.qp_violation_tol,
                    deadline_s=10.0)  # fmt: skip
    res = run_closed_loop(NMPC(CYL, step(0.05), cfg), SampledPlant(CYL, 1e-3), step(0.05), 0.05)
    csv = np.genfromtxt(out, delimiter=",", skip_header=1)  # 10 significant digits
    assert np.allclose(csv[:, 2], res.position, rtol=1e-9, atol=0.0)
    assert np.allclose(csv[:-1, 7], res.u, rtol=1e-9, atol=1e-12)
    assert res.metrics["step"]["overshoot_pct"] == pytest.approx(
        data["metrics"]["overshoot_pct"], abs=1e-9
    )


def test_cli_mpc_refuses_a_bad_cylinder_parameter_before_any_solver(tmp_path, capsys):
    from ehopt.cli import main

    out = tmp_path / "cyl.csv"
    args = ["mpc", "--preset", "cylinder", "--t-final", "0.05", "--out", str(out)]
    assert main([*args, "--set", "A_B=1"]) == 2
    assert "A_B" in capsys.readouterr().err and not out.exists()


def test_cylinder_study_quick(tmp_path):
    """The quick mode of the cylinder study end to end: summary, figures, report in mm."""
    out = tmp_path / "cyl"
    env = {**os.environ, "MPLBACKEND": "Agg", "PYTHONPATH": str(ROOT)}
    cmd = [sys.executable, str(ROOT / "studies" / "mpc_compare.py"), "--study", str(STUDY),
           "--quick", "--out", str(out), "--quiet"]  # fmt: skip
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=900, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr[-2000:]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["family"] == "cylinder" and summary["quick"]
    assert summary["measured"]["sensors"] == ["x", "p_A", "p_B"]
    assert set(summary["results"]["nominal"]) == {"extend_50mm", "retract_50mm"}
    report = (out / "report.md").read_text()
    assert "cylinder" in report and "[mm]" in report and "bar" in report
    for stem in ("response_extend_50mm", "mismatch_retract_50mm", "monte_carlo"):
        assert (out / f"{stem}.png").is_file()


@pytest.mark.committed
def test_committed_cylinder_study_against_the_code(study):
    """The committed study: the study file's steps and size, goals recomputed from its own
    tables, the deployable PD's nominal extend re-simulated (rel 1e-6 on rise, 1e-3 %
    abs on overshoot: the event-driven integrator's tolerance)."""
    summary = json.loads((FOLDER / "summary.json").read_text())
    assert summary["family"] == "cylinder" and not summary["quick"]
    assert summary["steps"] == study.steps and summary["params"] == CYL.to_dict()
    assert summary["monte_carlo"]["draws"] >= 500
    assert len(summary["mismatch_cases"]) == 2 * 4 + 2  # m, Fc, Kh, Ci +-30 %, warm, cold oil
    worst = max(
        [summary["results"]["nominal"][sc]["nmpc_measured"]["overshoot_pct"] or 0.0
         for sc in study.steps]
        + [b["results"][sc]["nmpc_measured"]["overshoot_pct"] or 0.0
           for b in summary["mismatch_cases"].values() for sc in study.steps]
    )  # fmt: skip
    goals = summary["goals"]
    assert goals["overshoot_met"] == (worst <= goals["overshoot_pct"])
    ratios = summary["rise_time_over_time_optimal"]
    assert goals["rise_met"] == all(
        r["nmpc_measured"] is not None and r["nmpc_measured"] <= goals["rise_ratio"]
        for r in ratios.values()
    )
    pd = summary["pd"]
    design = SampledPDDesign(pd["kp"], pd["kd"], Implementation(**pd["implementation"]), "")
    sim = run_pd_sampled(design, CYL, step(0.05), summary["t_final_s"])
    m = sim.step_metrics().to_dict()
    row = summary["results"]["nominal"]["extend_50mm"]["pd_deployable"]
    assert m["rise_time_s"] == pytest.approx(row["rise_time_s"], rel=1e-6)
    assert m["overshoot_pct"] == pytest.approx(row["overshoot_pct"], abs=1e-3)
    report = (FOLDER / "report.md").read_text()
    assert "cylinder" in report and "mm" in report


@pytest.mark.committed
def test_committed_benchmark_times_the_cylinders_c_step_of_the_committed_study():
    """results/benchmark.json, topic mpc_cylinder: the C measured-output step at the committed
    study's measured-output settings (horizon, Ts, delay), enough samples, goals recomputed
    from the figures."""
    root = Path(__file__).resolve().parents[1] / "results"
    block = json.loads((root / "benchmark.json").read_text())["mpc_cylinder"]
    summary = json.loads((root / "mpc_compare_cylinder" / "summary.json").read_text())
    assert block["family"] == "cylinder"
    assert "results/mpc_compare_cylinder" in block["settings"]
    assert block["horizon"] == summary["measured"]["config"]["horizon"]
    assert block["dt_s"] == pytest.approx(summary["measured"]["config"]["dt_s"], rel=1e-12)
    assert block["delay_samples"] == summary["measured"]["config"]["delay_samples"]
    c, goal = block["c"], block["goal"]
    assert c["samples"] >= goal["min_samples"] and len(c["repeats"]["cpu_p99_ms"]) >= 2
    assert goal["p50_met_cpu"] == (c["cpu"]["p50_ms"] <= goal["p50_ms"])
    assert goal["p99_met_cpu"] == (c["cpu"]["p99_ms"] <= goal["p99_ms"])
    assert goal["p99_met"] == (c["p99_ms"] <= goal["p99_ms"])
    assert set(c["steps"]) == set(summary["steps"])


@pytest.mark.parametrize(
    "extra, when",
    [
        (["--reference", "sine", "--initial", "0.3", "--amplitude", "0.01"], "at t = 0 s"),
        (["--amplitude", "0.2"], "at t = 0.2"),  # the reference 0.35 m, past the stroke
    ],
    ids=["start_outside", "driven_past_the_end"],
)
def test_cli_mpc_names_the_time_the_piston_leaves_its_stroke(tmp_path, capsys, extra, when):
    """Leaving the stroke is an error naming the time (exit 1, nothing written), never a
    result: a start outside it is refused before any solve."""
    from ehopt.cli import main

    out = tmp_path / "cyl.csv"
    args = ["mpc", "--preset", "cylinder", "--t-final", "0.3", "--no-jit", "--out", str(out)]
    assert main([*args, *extra]) == 1
    err = capsys.readouterr().err
    assert "the piston position leaves its range [0, 0.3] m" in err and when in err, err
    assert not out.exists()
