"""Smoke test of ``studies/reproduce_paper.py --quick``: structure and computed claims."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from ehopt.io import read_summary
from ehopt.model.families.rotary_params import Params
from ehopt.model.presets import load_preset

STUDY = Path(__file__).resolve().parents[1] / "studies" / "reproduce_paper.py"


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("paper") / "paper"
    env = {**os.environ, "MPLBACKEND": "Agg"}
    proc = subprocess.run(
        [sys.executable, str(STUDY), "--quick", "--out", str(out)],
        capture_output=True,
        text=True,
        env=env,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr
    return out, read_summary(out), proc.stdout


@pytest.mark.slow
def test_summary_structure(quick_run):
    out, summary, stdout = quick_run
    assert summary["quick"] is True
    assert set(summary["params"]) == set(Params.names())
    assert summary["params"] == load_preset("paper").to_dict()
    assert {"beta", "u_max"} <= set(summary["assumptions"])
    assert summary["param_sources"]["beta"] == "assumption"
    assert summary["param_sources"]["u_max"] == "assumption"
    assert summary["provenance"]["study"] == "reproduce_paper"
    for fig in summary["figures"]:
        assert (out / fig).stat().st_size > 10_000, fig
    stems = {f.removesuffix(".png") for f in summary["figures"]}
    for n in ("fig03_04", "fig05_06", "fig07", "fig08", "fig09", "fig10", "fig11", "fig12"):
        assert any(s.startswith(n) for s in stems), n
    for sc in summary["scenarios"].values():
        assert sc["success"] is True and sc["figure"] in summary["figures"]
    report = (out / "report.md").read_text()
    assert "| claim | paper | model | reproduced | note |" in report
    for claim in summary["claims"]:
        assert set(claim) == {"claim", "paper_value", "model_value", "reproduced", "note"}
        assert isinstance(claim["reproduced"], bool)
        assert claim["claim"] in report
    assert "[yes]" in stdout or "[ no]" in stdout
    for rule in ("p_control", "pd_control"):
        assert "grid" in summary["gain_selection"][rule]["rule"]


@pytest.mark.slow
def test_gain_rules_hold_on_their_own_grids(quick_run):
    _, summary, _ = quick_run
    tol = summary["thresholds"]["no_overshoot_pct"]
    sel = summary["gain_selection"]
    p = sel["p_control"]
    lo, hi = p["bracket"]
    assert lo <= p["kp"] < hi
    grid = {r["kp"]: r for r in p["grid"]}
    assert grid[lo]["overshoot_pct"] <= tol < grid[hi]["overshoot_pct"]
    assert all(r["overshoot_pct"] <= tol for r in p["grid"] if r["kp"] <= lo)
    assert summary["scenarios"]["p_step"]["metrics"]["overshoot_pct"] <= tol
    pd = sel["pd_control"]
    feasible = [r for r in pd["grid"] if r["rose"] and r["overshoot_pct"] <= tol]
    best = min(r["rise_time_s"] for r in feasible)
    assert summary["scenarios"]["pd_step"]["metrics"]["rise_time_s"] == pytest.approx(best)
    assert (pd["kp"], pd["kd"]) in {(r["kp"], r["kd"]) for r in feasible}


@pytest.mark.slow
def test_friction_is_what_stalls_p_control(quick_run):
    _, summary, _ = quick_run
    fr = summary["friction"]
    breakaway = summary["breakaway_voltage_V"]
    assert breakaway == pytest.approx(0.0647, rel=1e-3)
    # the no-overshoot P gain of the frictionless plant: tiny error without friction,
    # a large stall with Table 1 friction
    at = fr["at_p_gain_tc0"]
    assert abs(at["final_error_pct_tc0"]) < 0.1
    assert at["final_error_pct_table1"] > 10
    assert at["final_error_pct_table1"] > 100 * abs(at["final_error_pct_tc0"])
    # the paper's 1.5 s rise gain cannot even break away: initial drive below breakaway
    slow = fr["at_paper_rise_gain"]
    assert slow["initial_drive_V"] < breakaway
    assert slow["final_error_pct_table1"] == pytest.approx(100.0, abs=1e-6)
    assert slow["rise_time_s_tc0"] == pytest.approx(1.5, rel=0.02)
    # theory: a stuck P loop rests inside the stall band |e| < breakaway/(|Ka| Kp Ks)
    # (5 % margin: the band ignores the sqrt pressure factor)
    sc = summary["scenarios"]
    p = load_preset("paper")
    for name in ("p_step", "p_step_lower", "p0_step", "p_step_down"):
        kp = sc[name]["kp"]
        band_pct = 100 * breakaway / (abs(p.Ka) * kp * p.Ks)
        step = 0.65 if name == "p_step_down" else 1.0
        err = abs(sc[name]["metrics"]["final_error_pct"]) * step
        assert err <= 1.05 * min(band_pct, 100.0), name


@pytest.mark.slow
def test_claims_are_computed_from_the_runs(quick_run):
    _, summary, _ = quick_run
    claims = {c["claim"].split(" (")[0]: c for c in summary["claims"]}
    sc = summary["scenarios"]
    zero_error = claims["P-control: zero steady-state error"]
    errors = [
        sc[n]["metrics"]["final_error_pct"] for n in ("p_step", "p_step_down", "p_step_lower")
    ]
    limit = summary["thresholds"]["zero_error_pct"]
    assert zero_error["reproduced"] == all(abs(e) <= limit for e in errors)
    assert f"{sc['p_step_down']['metrics']['final_error_pct']:.3g} %" in zero_error["model_value"]
    faster = claims["P-control: improving the rise time makes an overshoot appear"]
    assert faster["reproduced"] is True
    assert sc["p_step_faster"]["metrics"]["overshoot_pct"] > 1.0
    for name in ("sine", "ramp"):
        claim = next(c for c in summary["claims"] if f"tracks the {name}" in c["claim"])
        p_iae, pd_iae = sc[f"p_{name}"]["metrics"]["iae"], sc[f"pd_{name}"]["metrics"]["iae"]
        assert claim["reproduced"] == (
            pd_iae < p_iae
            and sc[f"pd_{name}"]["metrics"]["rms_error"] < sc[f"p_{name}"]["metrics"]["rms_error"]
        )
        assert f"{p_iae:.3g}" in claim["model_value"]
    bode = claims["Simulated and experimental Bode diagrams agree"]
    assert bode["reproduced"] is False and bode["model_value"] is None
