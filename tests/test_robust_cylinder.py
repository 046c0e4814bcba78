"""The robustness study on the differential cylinder (``studies/robustness.py --study``).

The cylinder's tuning study (``results/tune_pd_cylinder``: its pd design, the study file
it names, the uncertainty its deployable design is certified over) runs through the
same study as the rotary servo, in ``--quick`` mode into a temporary folder; the report
names the family and shows its units.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from ehopt.tuning.study_file import load_study
from ehopt.uq.robustness_study import Setting, StudyInputError, run

ROOT = Path(__file__).resolve().parents[1]
TUNED = ROOT / "results" / "tune_pd_cylinder"


def test_setting_takes_the_cylinder_study_and_keeps_the_rotary_default():
    rotary = Setting.of(None)
    assert (rotary.amplitude, rotary.t_final) == (1.0, 2.0)
    assert rotary.kp_range == (0.5, 100.0) and rotary.kd_range == (0.2, 100.0)
    study = load_study(ROOT / "studies" / "tune_pd_cylinder.toml")
    cyl = Setting.of(study)
    first = study.scenario_specs[0]
    assert (cyl.amplitude, cyl.t_final) == (first.amplitude, first.t_final)
    assert cyl.kd_range == (study.options.kd_max / 500, study.options.kd_max)


def test_an_uncertainty_of_another_family_is_refused():
    study = load_study(ROOT / "studies" / "tune_pd_cylinder.toml")
    with pytest.raises(StudyInputError, match="rotary family's, the plant is a cylinder one"):
        run(quick=True, study=study, uncertainty="uncertainty")


@pytest.mark.slow
def test_robustness_study_quick_on_the_cylinder(tmp_path):
    out = tmp_path / "rob_cyl"
    env = {**os.environ, "MPLBACKEND": "Agg"}
    done = subprocess.run(
        [sys.executable, str(ROOT / "studies" / "robustness.py"), "--quick", "--study",
         str(TUNED), "--out", str(out), "--scheduler", "threads"],
        capture_output=True, text=True, env=env, timeout=900, check=False,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr[-2000:]
    s = json.loads((out / "summary.json").read_text())
    tuned = json.loads((TUNED / "summary.json").read_text())
    assert s["success"] and s["samples"] == 200 and s["quick"]
    assert s["tune_study"]["family"] == "cylinder"
    assert s["uncertainty"]["origin"] == "preset uncertainty_cylinder"
    assert set(s["uncertainty"]["parameters"]) >= {"m", "Fc", "B", "Ci", "Kh", "air_fraction"}
    assert s["params"] == tuned["params"]  # the study's plant
    nominal = s["designs"]["nominal"]
    assert (nominal["kp"], nominal["kd"]) == (tuned["pd"]["kp"], tuned["pd"]["kd"])
    assert s["nominal_gains_source"].endswith("tune_pd_cylinder/summary.json")
    assert s["design_settings"]["step_m"] == 0.05  # the extension of the study, in m
    assert set(s["designs"]) == {"nominal", "robust_nlp", "robust_grid"}
    for name in ("histograms", "scatter", "worst_cases", "robust_grid"):
        assert (out / f"{name}.png").stat().st_size > 1000
    report = (out / "report.md").read_text()
    assert "cylinder family" in report and "step [m]" in report and "Fc [N]" in report
    assert "theta" not in report  # no rotary names in the cylinder's report


def test_cli_robustness_on_the_cylinder(capsys):
    from ehopt.cli import main

    args = ["robustness", "--preset", "cylinder", "--kp", "28", "--samples", "8"]
    rc = main([*args, "--amplitude", "0.05", "--t-final", "0.5", "--scheduler", "threads"])
    out = capsys.readouterr()
    assert rc == 0, out.err
    assert "preset uncertainty_cylinder; cylinder family" in out.out and "step 0.05 m" in out.out
    assert main(args) == 2  # a step within the stroke must be given
    assert "--amplitude: required for the cylinder family" in capsys.readouterr().err
    assert main([*args, "--amplitude", "0.05", "--uncertainty", "uncertainty"]) == 2
    assert "the preset is a cylinder one" in capsys.readouterr().err


@pytest.mark.committed
def test_committed_cylinder_robustness_matches_the_tuning_study_and_the_code():
    """results/robustness_cylinder (``studies/robustness.py --study results/tune_pd_cylinder``):
    its plant, uncertainty and nominal design are the tuning study's, and each design's
    worst draws re-simulated on the exact simulator from their saved parameters match the
    exact re-check the study saved (the tolerances of the rotary servo's committed check:
    the exact model at rtol 1e-8 reproduces them far inside)."""
    from ehopt.model import references
    from ehopt.model.presets import load_preset
    from ehopt.sim.closed_loop import simulate

    s = json.loads((ROOT / "results" / "robustness_cylinder" / "summary.json").read_text())
    tuned = json.loads((TUNED / "summary.json").read_text())
    assert s["success"] and not s["quick"] and s["samples"] >= 4000
    assert s["tune_study"]["family"] == "cylinder" and s["params"] == tuned["params"]
    assert s["uncertainty"]["origin"] == "preset uncertainty_cylinder"
    nominal = s["designs"]["nominal"]
    assert (nominal["kp"], nominal["kd"]) == (tuned["pd"]["kp"], tuned["pd"]["kd"])
    # a robust NLP that did not converge is reported so, never as a design
    nlp = s["robust_nlp_tuning"]
    assert nlp["certified"] or nlp["message"].startswith("FAILED")
    cyl = load_preset("cylinder")
    setting = Setting.of(load_study(ROOT / "studies" / "tune_pd_cylinder.toml"))
    ref = references.step(setting.amplitude)
    assert ref.describe("m") == s["reference"] and setting.t_final == s["t_final_s"]
    for name, design in s["designs"].items():
        for key, worst in design["worst_case"].items():
            res = simulate(cyl.with_(**worst["params"]), design["kp"], design["kd"], ref,
                           s["t_final_s"])  # fmt: skip
            new, old = res.step_metrics().to_dict(), s["exact_check"][name][key]["exact"]
            what = f"{name} worst {key}"
            assert new["rise_time_s"] == pytest.approx(old["rise_time_s"], rel=1e-4, abs=1e-6)
            for k in ("overshoot_pct", "final_error_pct"):
                assert new[k] == pytest.approx(old[k], abs=1e-4), f"{what} {k}"
