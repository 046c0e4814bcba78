"""Batched fixed-step simulator against the event-driven exact simulator, the
uncertainty schema, Monte-Carlo sweeps (in-process, process pool, local Dask
cluster) and robust gains."""

from __future__ import annotations

import concurrent.futures as cf
import textwrap

import numpy as np
import pytest

from ehopt.model import references
from ehopt.model.presets import load_preset
from ehopt.model.uncertainty import UncertaintyError, load_uncertainty, uncertainty_from_mapping
from ehopt.sim.batch import BatchSimulator, convergence_table, step_function
from ehopt.sim.closed_loop import simulate
from ehopt.sim.sweep import SweepSpec, monte_carlo, run_sweep, sweep_executor
from ehopt.tuning.robust_grid import robust_gains

P = load_preset("paper")

# Tolerances of the default scheme (h = 0.1 ms) against the exact simulator:
RISE_TOL_S = 1e-3  # rise time
OVERSHOOT_TOL_PCT = 0.3  # overshoot, % of the step
FINAL_TOL_PCT = 0.1  # final error, % of the step

CASES = [
    # name, params, kp, kd, reference, initial load angle
    ("pd_no_overshoot", P, 3.0, 3.0, references.step(1.0), 0.0),
    ("p_overshoot_40pct", P, 1.0, 0.0, references.step(1.0), 0.0),
    ("stall_short_of_target", P, 0.3, 0.5, references.step(0.1), 0.0),
    ("deadband", P.with_(beta=0.03), 3.0, 3.0, references.step(0.5), 0.0),
    ("step_down_from_offset", P, 2.0, 1.0, references.step(-0.5, initial=0.3), 0.3),
    (
        "hot_oil_low_friction",
        P.with_(Kh=1.0e9, Le=5e-11, Tc=0.15),
        3.0,
        2.0,
        references.step(1.0),
        0.0,
    ),
]


@pytest.mark.parametrize("case", CASES, ids=[c[0] for c in CASES])
def test_batch_matches_exact_simulator(case):
    _, params, kp, kd, ref, theta0 = case
    x0 = np.array([theta0 * params.n, 0.0, 0.0, 0.0])
    exact = simulate(params, kp, kd, ref, 2.0, x0=x0)
    me = exact.step_metrics()
    res = BatchSimulator(ref, 2.0).run(params, kp, kd, x0=x0)
    mb = res.step_metrics()
    assert res.success.all()
    assert mb["rose"][0] == me.rose
    if me.rose:
        assert abs(mb["rise_time_s"][0] - me.rise_time_s) < RISE_TOL_S
    assert abs(mb["overshoot_pct"][0] - me.overshoot_pct) < OVERSHOOT_TOL_PCT
    assert abs(mb["final_error_pct"][0] - me.final_error_pct) < FINAL_TOL_PCT
    # both agree on whether the motor is stuck at the end (exactly zero speed)
    assert bool(res.stuck_at_end[0]) == (exact.modes[-1] == 0)


def test_batch_error_shrinks_first_order():
    rows = convergence_table(P, 1.0, 0.0, references.step(1.0), 1.0, substeps=(2, 8))
    e2, e8 = (r["max_abs_theta_load_error_rad"] for r in rows)
    # first-order scheme: 4x smaller steps give ~4x smaller error
    assert 2.5 < e2 / e8 < 6.0


def test_stiction_holds_exactly_below_breakaway():
    # kp = 0.1 on a 0.05 rad step: the valve drive never reaches breakaway
    res = BatchSimulator(references.step(0.05), 0.5).run(P, 0.1, 0.0)
    assert np.all(res.position[0] == 0.0)
    assert res.stuck_at_end[0]
    exact = simulate(P, 0.1, 0.0, references.step(0.05), 0.5)
    assert np.all(exact.modes == 0)


def test_step_function_moreau_cases():
    # at rest with zero drive the step keeps omega exactly 0; with a huge
    # pressure it slips in the direction of the drive torque
    f = step_function(references.step(0.0 + 1e-9), 1e-4)
    w = np.concatenate([P.to_vector(), [0.0, 0.0]])
    s = np.asarray(f(np.zeros(5), w)).ravel()
    assert s[1] == 0.0 and s[0] == 0.0
    s = np.asarray(f(np.array([0, 0, 2e6, 0, 0]), w)).ravel()
    assert s[1] > 0
    s = np.asarray(f(np.array([0, 0, -2e6, 0, 0]), w)).ravel()
    assert s[1] < 0


def test_batch_broadcasts_and_rejects_bad_input():
    sim = BatchSimulator(references.step(1.0), 0.2)
    res = sim.run(P, [1.0, 2.0, 3.0], 3.0)
    assert res.position.shape == (3, 201)
    # independent simulations: higher kp rises faster
    t = res.step_metrics(rise_limits=(0.1, 0.5))["rise_time_s"]
    assert t[0] > t[1] > t[2]
    with pytest.raises(ValueError, match="must be >= 0"):
        sim.run(P, -1.0, 3.0)
    with pytest.raises(ValueError, match="shape"):
        sim.run(np.ones((2, 3)), 1.0, 1.0)
    with pytest.raises(ValueError, match="multiple of dt"):
        BatchSimulator(references.step(1.0), 0.2005)


# ----------------------------------------------------------------------------- uncertainty


def test_shipped_uncertainty_samples_reproducibly_with_temperature_laws():
    unc = load_uncertainty()
    a = unc.sample(P, 400, seed=3)
    b = unc.sample(P, 400, seed=3)
    np.testing.assert_array_equal(a.values, b.values)
    assert set(a.varied) == {"Kh", "Le", "B", "Tc", "Ps", "beta"}
    assert a.temperature.min() >= 20 and a.temperature.max() <= 60
    # hot oil: softer and leakier, less viscous friction
    T = a.temperature
    assert np.corrcoef(T, np.log(a.column("Kh")))[0, 1] < -0.2
    assert np.corrcoef(T, np.log(a.column("Le")))[0, 1] > 0.5
    assert np.corrcoef(T, np.log(a.column("B")))[0, 1] < -0.5
    # absolute spreads in their units: Ps in bar within the truncation, beta in [0, 0.02] V
    assert a.column("Ps").min() >= 62e5 and a.column("Ps").max() <= 78e5
    assert a.column("beta").min() >= 0 and a.column("beta").max() <= 0.02
    # unvaried parameters keep their nominal values; samples are valid Params
    np.testing.assert_array_equal(a.column("J"), P.J)
    assert a.params(0).Kh == a.column("Kh")[0]


def base_table():
    return {
        "temperature": {"distribution": "uniform", "low": 20.0, "high": 60.0, "reference": 40.0},
        "parameters": {
            "Tc": {"distribution": "uniform", "low": 0.8, "high": 1.2, "scale": "relative"}
        },
    }


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (
            lambda d: d["parameters"]["Tc"].update(spread=1),
            r"\[parameters.Tc\]: unknown key\(s\) \['spread'\]",
        ),
        (lambda d: d["parameters"].update(Tx={}), r"unknown parameter 'Tx'"),
        (
            lambda d: d["parameters"]["Tc"].update(distribution="beta"),
            "distribution = 'beta' must be one of",
        ),
        (lambda d: d["parameters"]["Tc"].pop("high"), r"a uniform distribution needs \['high'\]"),
        (lambda d: d["parameters"]["Tc"].update(low=2.0), "low = 2 must be below high = 1.2"),
        (lambda d: d["parameters"]["Tc"].update(low="a"), "low = 'a' is not a number"),
        (
            lambda d: d["parameters"]["Tc"].update(scale="percent"),
            "scale = 'percent' must be one of",
        ),
        (
            lambda d: d["parameters"]["Tc"].update(unit="N m"),
            "unit is only used with scale = 'absolute'",
        ),
        (
            lambda d: d["parameters"]["Tc"].update(low=-0.1),
            "reaches -0.1, but Tc must be nonnegative",
        ),
        (
            lambda d: d["parameters"]["Tc"].update(temperature_law="linear"),
            "needs temperature_coefficient",
        ),
        (
            lambda d: d["parameters"]["Tc"].update(
                temperature_law="linear", temperature_coefficient=-0.1
            ),
            r"temperature factor .* reaches -1",
        ),
        (lambda d: d["temperature"].pop("reference"), "needs reference"),
        (lambda d: d["temperature"].update(unit="K"), "unit = 'K' must be 'degC'"),
        (lambda d: d.update(extra={}), r"unknown table\(s\) \['extra'\]"),
        (
            lambda d: d["parameters"].update(
                Ps={
                    "distribution": "normal",
                    "mean": 70,
                    "std": 3,
                    "scale": "absolute",
                    "unit": "psi",
                }
            ),
            "unit = 'psi' not accepted for Ps",
        ),
        (
            lambda d: d["parameters"].update(
                Ps={
                    "distribution": "normal",
                    "mean": 70,
                    "std": 3,
                    "scale": "absolute",
                    "unit": "bar",
                }
            ),
            "give a low bound",
        ),
    ],
)
def test_uncertainty_schema_errors_name_table_and_key(change, message):
    data = base_table()
    change(data)
    with pytest.raises(UncertaintyError, match=message):
        uncertainty_from_mapping(data, "u.toml")


def test_uncertainty_file_errors(tmp_path):
    with pytest.raises(UncertaintyError, match="does not exist"):
        load_uncertainty(tmp_path / "none.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[temperature\n")
    with pytest.raises(UncertaintyError, match="invalid TOML"):
        load_uncertainty(bad)
    ok = tmp_path / "ok.toml"
    ok.write_text(
        textwrap.dedent(
            """
            [temperature]
            distribution = "uniform"
            low = 30.0
            high = 50.0
            reference = 40.0
            [parameters.beta]
            distribution = "uniform"
            low = 0.0
            high = 0.01
            scale = "relative"
            """
        )
    )
    unc = load_uncertainty(ok)
    with pytest.raises(UncertaintyError, match="nominal beta is 0, so it cannot vary"):
        unc.sample(P, 4, seed=0)  # a relative spread cannot move beta = 0
    assert unc.sample(P.with_(beta=0.01), 4, seed=0).column("beta").max() <= 0.01
    with pytest.raises(UncertaintyError, match="integer >= 1"):
        unc.sample(P, 0)


# ----------------------------------------------------------------------------- Monte Carlo

SPEC = SweepSpec(references.step(1.0), 1.0)


def test_monte_carlo_summary_and_exact_worst_case():
    unc = load_uncertainty()
    mc = monte_carlo(P, 3.0, 3.0, unc, 24, SPEC, seed=7, chunk_size=10)
    assert mc.ok and mc.n == 24
    s = mc.summary
    over = mc.metrics["overshoot_pct"]
    assert s["probability_of_overshoot"] == pytest.approx(np.mean(over > 0.1))
    assert s["distributions"]["rise_time_s"]["max"] == pytest.approx(
        np.nanmax(mc.metrics["rise_time_s"])
    )
    worst = s["worst_case"]["overshoot_pct"]
    assert worst["value"] == pytest.approx(over.max())
    # the worst case re-simulated on the event-driven exact simulator agrees
    i = worst["sample"]
    exact = simulate(mc.samples.params(i), 3.0, 3.0, SPEC.reference, SPEC.t_final)
    assert exact.step_metrics().overshoot_pct == pytest.approx(
        worst["value"], abs=OVERSHOOT_TOL_PCT
    )
    assert set(worst["params"]) == set(unc.varied)


def test_process_pool_gives_the_same_sweep():
    unc = load_uncertainty()
    values = unc.sample(P, 6, seed=1).values
    here = run_sweep(SPEC, values, 3.0, 3.0, chunk_size=3)
    with cf.ProcessPoolExecutor(max_workers=2) as pool:
        there = run_sweep(
            SweepSpec(SPEC.reference, SPEC.t_final, threads=1), values, 3.0, 3.0, pool, 3
        )
    for key in ("rise_time_s", "overshoot_pct", "final_error_pct"):
        np.testing.assert_allclose(there[key], here[key], rtol=1e-12, atol=1e-12)


def test_local_dask_cluster_runs_the_same_sweep():
    pytest.importorskip("distributed")
    unc = load_uncertainty()
    values = unc.sample(P, 4, seed=2).values
    here = run_sweep(SPEC, values, 3.0, 3.0, chunk_size=2)
    with sweep_executor("dask-local", workers=2) as (executor, info):
        spec = SweepSpec(SPEC.reference, SPEC.t_final, threads=info["threads_per_task"])
        there = run_sweep(spec, values, 3.0, 3.0, executor, chunk_size=2)
    assert info["scheduler"] == "dask-local" and info["workers"] == 2
    for key in ("rise_time_s", "overshoot_pct", "final_error_pct"):
        np.testing.assert_allclose(there[key], here[key], rtol=1e-12, atol=1e-12)


def test_sweep_executor_rejects_unknown_scheduler():
    with pytest.raises(ValueError, match="expected one of"), sweep_executor("cluster"):
        pass


def test_robust_gains_meet_the_worst_case_constraint():
    unc = load_uncertainty()
    scen = unc.sample(P, 6, seed=4).values
    rg = robust_gains(scen, SPEC, n_grid=4, refine=1, kp_range=(1.0, 8.0), kd_range=(0.5, 8.0))
    assert rg.feasible
    assert rg.worst_overshoot_pct <= 0.1
    # check the claim independently: every scenario on the exact simulator
    for row in scen:
        m = simulate(
            P.__class__(**dict(zip(P.names(), row, strict=True))),
            rg.kp,
            rg.kd,
            SPEC.reference,
            SPEC.t_final,
        ).step_metrics()
        assert m.overshoot_pct <= 0.1 + OVERSHOOT_TOL_PCT
        assert m.rise_time_s <= rg.worst_rise_time_s + RISE_TOL_S
    # and it is the fastest feasible grid point
    g = rg.grid
    feasible = (g["worst_overshoot_pct"] <= 0.1) & (g["worst_abs_final_error_pct"] <= 5.0)
    assert rg.worst_rise_time_s == pytest.approx(g["worst_rise_time_s"][feasible].min())


def test_cli_robustness(capsys):
    import json

    from ehopt.cli import main

    rc = main(
        ["robustness", "--kp", "3", "--kd", "3", "--samples", "16", "--t-final", "1", "--json"]
    )
    out = capsys.readouterr()
    assert rc == 0, out.err
    s = json.loads(out.out)["summary"]
    assert s["n"] == 16 and 0 <= s["probability_of_overshoot"] <= 1
    assert main(["robustness", "--kp", "3", "--samples", "0"]) == 2
    assert "--samples 0: must be >= 1" in capsys.readouterr().err
    assert main(["robustness", "--kp", "3", "--uncertainty", "nope.toml"]) == 2
    assert "does not exist" in capsys.readouterr().err


@pytest.mark.slow
def test_robustness_study_quick(tmp_path):
    import json
    import os
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    out = tmp_path / "rob"
    env = {**os.environ, "MPLBACKEND": "Agg"}
    done = subprocess.run(
        [
            sys.executable,
            str(root / "studies" / "robustness.py"),
            "--quick",
            "--out",
            str(out),
            "--scheduler",
            "threads",
        ],
        capture_output=True,
        text=True,
        env=env,
        timeout=600,
        check=False,
    )
    assert done.returncode == 0, done.stderr[-2000:]
    assert "robustness/nominal" not in done.stderr  # no progress: stderr is not a terminal
    s = json.loads((out / "summary.json").read_text())
    assert s["success"] and s["samples"] == 200
    assert set(s["designs"]) == {"nominal", "robust_nlp", "robust_grid"}
    for name in ("histograms", "scatter", "worst_cases", "robust_grid"):
        assert (out / f"{name}.png").stat().st_size > 1000
    # the report is `ehopt.report.robustness`'s, built from the saved folder (HTML + Markdown)
    assert "# Robustness of the PD servo" in (out / "report.md").read_text()
    assert 'id="distributions"' in (out / "report.html").read_text()
