"""The committed cylinder tuning study (``results/tune_pd_cylinder``) against the code.

The summary's designs re-simulated on the exact plant give the metrics it reports
(rel 1e-6: the event-driven integrator's tolerance, not the 15th digit); both designs
are certified; the limits show the directional asymmetry (retracting is slower than
extending, by the annulus's smaller area) and no certified rise beats its limit;
the report speaks of the cylinder in its units.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from ehopt.model.implementation import Implementation
from ehopt.model.presets import load_preset
from ehopt.model.references import step
from ehopt.sim.closed_loop import simulate
from ehopt.tuning.study_file import load_study

ROOT = Path(__file__).resolve().parents[1]
FOLDER = ROOT / "results" / "tune_pd_cylinder"

pytestmark = pytest.mark.committed


@pytest.fixture(scope="module")
def summary() -> dict:
    return json.loads((FOLDER / "summary.json").read_text())


def test_the_committed_study_is_the_study_file(summary):
    study = load_study(ROOT / "studies" / "tune_pd_cylinder.toml")
    assert summary["study"]["name"] == "tune_pd_cylinder" and not summary["study"]["quick"]
    assert summary["params"] == study.base.to_dict()
    assert [s["amplitude"] for s in summary["scenarios"]] == [0.05, -0.05]


def test_the_analog_design_is_certified_and_reproduces(summary):
    pd = summary["pd"]
    assert pd["certified"] and pd["is_design"] and summary["verdict"]["passed"]
    params = load_preset("cylinder")
    for row in pd["scenarios"]:
        m = simulate(params, pd["kp"], pd["kd"], step(row["amplitude"]), row["t_final"],
                     dt=5e-4).step_metrics()  # fmt: skip
        assert m.rise_time_s == pytest.approx(row["rise_time_s"], rel=1e-6)
        assert m.overshoot_pct <= summary["options"]["certify_overshoot_pct"]
    assert pd["margins"]["stable"]
    assert pd["margins"]["stability_margin"] >= summary["options"]["modulus_margin"] - 0.02


def test_the_deployable_design_is_certified_on_the_loop_as_built(summary):
    dep = summary["deployable"]
    assert dep["certified"]
    imp = Implementation(**dep["implementation"])
    assert imp.speed_source == "position_difference"  # no velocity sensor
    mc = dep["monte_carlo"]
    assert mc["draws"] >= 500 and mc["upper_95"] <= 0.01
    params = load_preset("cylinder")
    quiet = imp.with_(position_noise_rms_rad=0.0, speed_noise_rms_rad_s=0.0)
    for row in dep["scenarios"]:
        res = simulate(params, dep["kp"], dep["kd"], step(row["amplitude"]), 1.0, dt=1e-3,
                       implementation=quiet)  # fmt: skip
        assert res.step_metrics().rise_time_s == pytest.approx(row["rise_time_s"], rel=1e-6)


def test_the_limits_show_the_directional_asymmetry(summary):
    limits = {r["name"]: r for r in summary["time_optimal"]}
    out, back = limits["extend_50mm"]["rise_time_s"], limits["retract_50mm"]["rise_time_s"]
    assert back > 1.3 * out
    for row in summary["pd"]["scenarios"]:
        assert row["rise_time_s"] >= limits[row["name"]]["rise_time_s"] * (1 - 1e-3)
        assert row["ratio_to_time_optimal"] == pytest.approx(
            row["rise_time_s"] / limits[row["name"]]["rise_time_s"]
        )
    rises = {r["name"]: r["rise_time_s"] for r in summary["pd"]["scenarios"]}
    assert rises["retract_50mm"] > rises["extend_50mm"]


def test_the_report_speaks_of_the_cylinder(summary):
    md = (FOLDER / "report.md").read_text()
    assert "step [mm]" in md and "piston" in md
    assert "θ_load" not in md and "motor speed" not in md
    for name in ("step_responses.png", "control_signals.png", "landscape.png"):
        assert (FOLDER / name).is_file(), name


def test_the_report_states_the_cylinders_equations():
    """The model section is the cylinder's own: its states and parameters, none of the
    rotary servo's; the parameter table and the assumptions speak of no paper."""
    md = (FOLDER / "report.md").read_text()
    model = md.split("## Model equations", 1)[1].split("\n## ", 1)[0]
    assert "states [x, v, p_A, p_B, s]" in model
    for word in ("p_A", "p_B", "Q_{Bo}", "V_{0A}", "C_v = Q_n", "K_{he}", "F_c", "x_0 + r"):
        assert word in model, word
    for word in ("theta", "omega", "p_load", "p_L", "Vm", "V_m", "Table 1", "motor"):
        assert word not in model, word
    assert "Table 1 of the paper" not in md and "the paper leaves open" not in md


def test_every_tradeoff_point_converged_and_the_report_notes_none(summary):
    """In the committed run every trade-off NLP converged (the 2 ms point in 113 of its
    150 iterations; it used to stop at the limit): no row says its NLP stopped, and the
    report notes no row."""
    rows = summary["sample_time_tradeoff"]
    md = (FOLDER / "report.md").read_text()
    for r in rows:
        assert r["certified"] and "the NLP stopped at" not in r["message"], r["message"]
        assert f"Ts = {1e3 * r['sample_time_s']:g} ms: " not in md


def test_a_design_whose_nlp_stopped_says_so_in_its_message_and_the_report(summary):
    """A certified design whose NLP reached its iteration limit is its last iterate: its
    message says so (`certified_message`), and the trade-off section lists such a row."""
    from types import SimpleNamespace

    from ehopt.report.document import Bullets
    from ehopt.report.tune_deployable import tradeoff_section
    from ehopt.tuning.deployable import UNCONVERGED, DeployableSpec, certified_message

    cert = SimpleNamespace(probability_of_overshoot=0.0, upper_95=0.006, draws=500)
    spec = DeployableSpec(implementation=None)
    done = SimpleNamespace(success=True, status="Solve_Succeeded", iterations=65)
    stopped = SimpleNamespace(success=False, status="Maximum_Iterations_Exceeded", iterations=150)
    converged = certified_message("the loop", 35.2, 0.13, spec, cert, done)
    assert converged.startswith("certified for the loop: kp = 35.2, kd = 0.13")
    assert "stopped" not in converged
    note = certified_message("the loop", 35.2, 0.13, spec, cert, stopped)
    assert note == (
        converged + "; the NLP stopped at Maximum_Iterations_Exceeded after 150 iterations: "
        + UNCONVERGED
    )  # fmt: skip
    rows = [dict(r) for r in summary["sample_time_tradeoff"]]
    rows[1]["message"] = note
    section = tradeoff_section({**summary, "sample_time_tradeoff": rows}, {})
    bullets = [b for b in section.blocks if isinstance(b, Bullets)]
    ts = 1e3 * rows[1]["sample_time_s"]
    assert [b.items for b in bullets] == [(f"Ts = {ts:g} ms: {note}.",)]
    plain = tradeoff_section(summary, {})
    assert not [b for b in plain.blocks if isinstance(b, Bullets)]


def test_the_p_baseline_started_from_the_pd_design_and_the_report_says_so(summary):
    """The cylinder's PD optimum has Kd at its bound 0, so the P-only NLP starts from it
    (one warm-started stage at the last width factor, its own iterations) and lands on
    the same gains; the method section says so."""
    p, pd = summary["p"], summary["pd"]
    assert pd["kd"] == 0.0 and p["kd"] == 0.0
    (stage,) = p["solver"]["stages"]
    assert (
        stage["warm_start"] and stage["width_factor"] == pd["solver"]["stages"][-1]["width_factor"]
    )
    assert p["solver"]["iterations"] == stage["iterations"] < pd["solver"]["iterations"]
    assert p["kp"] == pytest.approx(pd["kp"], rel=1e-5)
    started = "the P-only baseline is the same NLP with Kd = 0, started from the PD design"
    assert started in (FOLDER / "report.md").read_text()
