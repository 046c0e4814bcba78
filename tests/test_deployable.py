"""The deployable design: the sampled loop's simulators and NLP, the Monte-Carlo certificate,
the study-file tables, and the committed ``deployable`` design against the code."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from ehopt import load_preset
from ehopt.linear.linearization import delayed_phase_margins, loop_margins
from ehopt.model.family import Smoothing
from ehopt.model.implementation import DEPLOYABLE, Implementation
from ehopt.model.references import step
from ehopt.model.uncertainty import load_uncertainty
from ehopt.sim.closed_loop import simulate
from ehopt.sim.sampled import noise_realisation, simulate_sampled
from ehopt.sim.sampled_shooting import simulate_smooth_sampled
from ehopt.sim.sweep import SweepSpec, run_sweep
from ehopt.tuning.gains import Scenario, TuneOptions
from ehopt.tuning.monte_carlo import (
    certify_by_monte_carlo,
    clopper_pearson_upper,
    noise_margin_pct,
)
from ehopt.tuning.sampled_nlp import delay_time, solve_sampled_gains
from ehopt.tuning.study_file import StudyError, parse_study

ROOT = Path(__file__).resolve().parents[1]
PAPER = load_preset("paper")
QUIET = DEPLOYABLE.with_(position_noise_rms_rad=0.0, speed_noise_rms_rad_s=0.0)
IDEAL = Implementation(controller="sampled", sample_time_s=1e-3, delay_samples=1)


# ----------------------------------------------------------------------------- simulators


def test_batch_sampled_loop_matches_the_event_driven_one_with_the_same_noise():
    """The Monte-Carlo batch (fixed step, exact friction) against `ehopt.sim.sampled`."""
    unc = load_uncertainty("uncertainty")
    draws = unc.sample(PAPER, 3, seed=4)
    spec = SweepSpec(step(1.0), 1.0, implementation=DEPLOYABLE)
    out = run_sweep(spec, draws.values, 7.3, 7.9, first_draw=11)
    for i in range(3):
        params = draws.params(i)
        noise = noise_realisation(DEPLOYABLE, 1000, draw=11 + i)
        res = simulate_sampled(params, 7.3, 7.9, step(1.0), 1.0, DEPLOYABLE, dt=1e-3, noise=noise)
        m = res.step_metrics()
        assert out["rise_time_s"][i] == pytest.approx(m.rise_time_s, rel=5e-3)
        # the batch scheme under-reads the overshoot slightly (module docstring): 0.1 pp
        assert abs(out["overshoot_pct"][i] - m.overshoot_pct) < 0.1
        assert abs(out["final_error_pct"][i] - m.final_error_pct) < 0.1


def test_smooth_sampled_shooting_approaches_the_exact_sampled_loop():
    """The NLP's model (RODAS3, held control, delay line) at narrow smoothing widths."""
    t, theta = simulate_smooth_sampled(
        PAPER, 10.0, 7.0, 1.0, 1.0, Smoothing().scaled(0.1), 1e-3, 1, h_max=1e-3
    )
    exact = simulate(PAPER, 10.0, 7.0, step(1.0), 1.0, dt=1e-3, implementation=IDEAL)
    np.testing.assert_allclose(t, exact.t, atol=1e-12)
    # the smooth model differs at stiction (it creeps at rest): a small gap only
    assert np.max(np.abs(theta - exact.position)) < 5e-3


# ----------------------------------------------------------------------------- the NLP


@pytest.fixture(scope="module")
def sampled_design():
    sc = [Scenario("up", 1.0, 1.0, PAPER)]
    opts = TuneOptions(kp_initial=10.0, kd_initial=7.0, width_factors=(1.0, 0.1))
    return solve_sampled_gains(sc, IDEAL, opts)


def test_sampled_nlp_rise_is_the_exact_sampled_loop_rise(sampled_design):
    nlp = sampled_design
    assert nlp.success, nlp.status
    exact = simulate(PAPER, nlp.kp, nlp.kd, step(1.0), 1.0, dt=1e-3, implementation=IDEAL)
    m = exact.step_metrics()
    # the NLP's crossing rows are the metric's interpolation on the sample grid: the smooth
    # and the exact loop differ only by the smoothing (narrowest width here)
    assert nlp.rise_time_s[0] == pytest.approx(m.rise_time_s, rel=1e-2)
    assert m.overshoot_pct < 0.05
    # faster than the analog design (Kp 26.2, Kd 17.0) on this loop, which overshoots
    analog = simulate(PAPER, 26.18, 16.96, step(1.0), 1.0, dt=1e-3, implementation=IDEAL)
    assert analog.step_metrics().overshoot_pct > 0.1


def test_sampled_nlp_phase_margin_includes_the_delay(sampled_design):
    nlp = sampled_design
    m = loop_margins(PAPER, nlp.kp, nlp.kd)
    pm = m.phase_margin_deg - math.degrees(m.gain_crossover_rad_s * delay_time(IDEAL))
    assert pm >= TuneOptions().phase_margin_deg - 1e-3
    assert delay_time(IDEAL) == pytest.approx(1.5e-3)


def test_vectorised_delayed_phase_margins_match_python_control():
    rng = np.random.default_rng(0)
    kp = np.exp(rng.uniform(0.0, np.log(100.0), 12))
    kd = np.exp(rng.uniform(np.log(0.5), np.log(100.0), 12))
    for tau in (0.0, 1.5e-3, 7.5e-3):
        pm = delayed_phase_margins(PAPER, kp, kd, tau)
        for a, b, got in zip(kp, kd, pm, strict=True):
            m = loop_margins(PAPER, a, b)
            want = m.phase_margin_deg - math.degrees(m.gain_crossover_rad_s * tau)
            assert got == pytest.approx(want, abs=5e-3), (a, b, tau)


# ----------------------------------------------------------------------------- certificate


def test_clopper_pearson_bound():
    # no failure in n draws: 1 - (1 - c)^(1/n)
    assert clopper_pearson_upper(0, 300) == pytest.approx(1 - 0.05 ** (1 / 300), rel=1e-12)
    assert clopper_pearson_upper(0, 300) < 0.01 < clopper_pearson_upper(1, 300)
    # 2 failures in 2000 draws (the committed design's count): 0.31 %
    assert clopper_pearson_upper(2, 2000) == pytest.approx(0.003144, abs=2e-6)


def test_noise_margin_is_zero_without_noise_and_linear_in_the_noise():
    assert noise_margin_pct(PAPER, 7.0, 8.0, IDEAL, 1.0) == 0.0
    one = noise_margin_pct(PAPER, 7.0, 8.0, IDEAL.with_(speed_noise_rms_rad_s=0.2), 1.0)
    two = noise_margin_pct(PAPER, 7.0, 8.0, IDEAL.with_(speed_noise_rms_rad_s=0.4), 1.0)
    assert one > 0 and two == pytest.approx(2 * one, rel=1e-9)
    # in % of the step: half the step, twice the margin
    assert noise_margin_pct(
        PAPER, 7.0, 8.0, IDEAL.with_(speed_noise_rms_rad_s=0.2), 0.5
    ) == pytest.approx(2 * one, rel=1e-9)


def _certificate(seed):
    sc = [Scenario("up", 1.0, 1.0, PAPER)]
    return certify_by_monte_carlo(
        sc, 7.27, 7.94, DEPLOYABLE, load_uncertainty("uncertainty"), PAPER, draws=120,
        seed=seed, exact_checks=2,
    )  # fmt: skip


def test_monte_carlo_certificate_is_reproducible_for_a_fixed_seed():
    a, b, other = _certificate(3), _certificate(3), _certificate(4)
    da, db = a.to_dict(), b.to_dict()
    for d in (da, db):
        d["stats"].pop("wall_time_s")  # the one thing that may differ
    assert json.dumps(da) == json.dumps(db)
    assert a.stats["simulations"] == 120 and a.draws == 120
    assert a.upper_95 == clopper_pearson_upper(a.failures, 120)
    # another seed: other draws, other numbers
    key = "median_rise_time_s"
    assert other.per_scenario[0][key] != a.per_scenario[0][key]
    # the draws nearest the threshold were re-simulated on the event-driven loop
    assert len(a.exact_checks) == 2 and a.correction_pct >= 0


# ----------------------------------------------------------------------------- study file

_STUDY = """
[[scenarios]]
name = "up"
amplitude = 1.0
t_final = 1.0

[implementation]
controller = "sampled"
sample_time_s = 1e-3
delay_samples = 1
"""


def test_implementation_and_deployable_tables_parse_with_stated_assumptions():
    s = parse_study(_STUDY + "\n[deployable]\ndraws = 500\n", "ok.toml")
    assert s.implementation.sample_time_s == 1e-3 and s.implementation.delay_samples == 1
    assert s.deployable.draws == 500 and s.deployable.uncertainty is not None
    # keys not given take the stated hardware defaults, recorded as assumptions
    assert "speed_noise_rms_rad_s" in s.deployable.assumed
    assert "sample_time_s" not in s.deployable.assumed


@pytest.mark.parametrize(
    ("text", "needle"),
    [
        (_STUDY.replace("1e-3", "-1e-3"), "implementation.sample_time_s = -0.001"),
        (_STUDY.replace("= 1\n", "= 1.5\n"), "implementation.delay_samples = 1.5"),
        (_STUDY.replace("= 1\n", "= -1\n"), "implementation.delay_samples = -1"),
        (_STUDY.replace("1e-3", "0.02"), "implementation.sample_time_s = 0.02 s is too long"),
        (_STUDY.replace("1e-3", "3e-3"), "does not divide scenario 'up'"),
        (_STUDY.replace('"sampled"', '"digital"'), "implementation.controller"),
        (_STUDY + "speed_bits = 2.5\n", "implementation.speed_bits"),
        (_STUDY + "speed_noise_rms_rad_s = -0.1\n", "implementation.speed_noise_rms_rad_s"),
        (_STUDY + "colour = 1\n", "implementation: unknown key(s) ['colour']"),
        (_STUDY + "\n[deployable]\ndraws = 10\n", "deployable.draws = 10"),
        (_STUDY + "\n[deployable]\nmax_probability = 1.5\n", "deployable.max_probability"),
        (_STUDY + "\n[deployable]\nuncertainty = 'nope'\n", "deployable.uncertainty = 'nope'"),
        (_STUDY + "\n[deployable]\ntradeoff_sample_times_s = [1e-3, 1e-3]\n", "repeats"),
        (_STUDY + "\n[deployable]\ntradeoff_sample_times_s = [0.1]\n", "too long"),
        (_STUDY + "\n[deployable]\nspread = 1\n", "unknown key deployable.spread"),
        (_STUDY.split("[implementation]")[0] + "\n[deployable]\n", "needs an [implementation]"),
    ],
)
def test_bad_implementation_values_name_the_key(text, needle):
    with pytest.raises(StudyError) as info:
        parse_study(text, "bad.toml")
    assert needle in str(info.value), str(info.value)
    assert str(info.value).startswith("bad.toml: ")


# ----------------------------------------------------------------------------- committed


@pytest.mark.committed
def test_committed_deployable_design_matches_the_code():
    """The committed design re-simulated on the exact sampled loop (nominal, no noise), its
    certificate's size and bound, and the trade-off rows' consistency."""
    s = json.loads((ROOT / "results" / "tune_pd" / "summary.json").read_text())
    dep = s["deployable"]
    assert dep["certified"] and s["verdict"]["passed"]
    imp = Implementation(**dep["implementation"])
    assert imp.sample_time_s == 1e-3 and imp.delay_samples == 1
    quiet = imp.with_(position_noise_rms_rad=0.0, speed_noise_rms_rad_s=0.0)
    for row in dep["scenarios"]:
        res = simulate(
            PAPER, dep["kp"], dep["kd"], step(row["amplitude"]), row["t_final"], dt=1e-3,
            implementation=quiet,
        )  # fmt: skip
        m = res.step_metrics()
        assert m.rise_time_s == pytest.approx(row["rise_time_s"], rel=1e-6, abs=1e-9)
        assert m.overshoot_pct == pytest.approx(row["overshoot_pct"], abs=1e-6)
        assert m.overshoot_pct <= dep["monte_carlo"]["threshold_pct"]
    mc = dep["monte_carlo"]
    assert mc["draws"] >= 2000 and mc["threshold_pct"] == 0.1
    assert mc["upper_95"] == pytest.approx(clopper_pearson_upper(mc["failures"], mc["draws"]))
    assert mc["upper_95"] <= dep["settings"]["max_probability"]
    assert mc["probability_of_overshoot"] == mc["failures"] / mc["draws"]
    rows = s["sample_time_tradeoff"]
    assert [r["sample_time_s"] for r in rows] == sorted(r["sample_time_s"] for r in rows)
    own = [r for r in rows if r["sample_time_s"] == imp.sample_time_s]
    assert own and own[0]["kp"] == dep["kp"] and own[0]["kd"] == dep["kd"]
    for r in rows:
        for key in ("sample_time_s", "kp", "kd", "rise_time_s", "certified"):
            assert key in r, key


def test_a_loop_without_a_design_fails_the_study_with_exit_1(tmp_path):
    """At Ts = 5 ms with a sample of delay no PD keeps the phase margin and the stall bound:
    the study says so and exits non-zero, after writing its results."""
    study = tmp_path / "slow.toml"
    study.write_text(
        _STUDY.replace("1e-3", "5e-3")
        + "\n[deployable]\ndraws = 100\npool = 16\ntradeoff_sample_times_s = []\n"
        + "\n[baselines]\np_only = false\ntime_optimal = false\nlandscape = false\n"
    )
    out = tmp_path / "out"
    proc = subprocess.run(
        [sys.executable, str(ROOT / "studies" / "tune_pd.py"), str(study), "--quick",
         "--out", str(out)],
        capture_output=True, text=True, timeout=600, env={**os.environ, "MPLBACKEND": "Agg"},
    )  # fmt: skip
    assert proc.returncode == 1, proc.stdout + proc.stderr
    s = json.loads((out / "summary.json").read_text())
    assert s["pd"]["certified"] and not s["deployable"]["certified"]
    assert not s["verdict"]["passed"]
    assert "no gains of the start grid" in s["deployable"]["message"]
    assert "deployable FAILED" in s["verdict"]["message"]
