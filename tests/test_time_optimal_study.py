"""Smoke test of studies/time_optimal.py in --quick mode."""

import importlib.util
from pathlib import Path

import pytest

from ehopt.io import read_summary

STUDY = Path(__file__).resolve().parents[1] / "studies" / "time_optimal.py"


@pytest.mark.slow
def test_time_optimal_study_quick(tmp_path, monkeypatch):
    monkeypatch.setenv("MPLBACKEND", "Agg")
    spec = importlib.util.spec_from_file_location("time_optimal_study", STUDY)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    out = tmp_path / "time_optimal"
    assert module.main(["--quick", "--out", str(out)]) == 0
    s = read_summary(out)
    assert {p.name for p in out.iterdir()} >= {
        "summary.json",
        "trajectories.png",
        "amplitude_sweep.png",
    }
    assert [row["amplitude"] for row in s["time_optimal"]] == [1.0, -0.65]
    for row, scen in zip(s["time_optimal"], s["scenarios"], strict=True):
        assert scen["rise"]["solver"]["success"] and scen["arrival"]["solver"]["success"]
        assert row["rise_time_s"] <= scen["arrival"]["rise_time_s"] + 1e-6
        assert row["arrival_time_s"] >= scen["arrival"]["t90_s"]
        assert row["pd_rise_time_ratio"] >= 1.0
    assert s["solver"]["failures"] == 0
    assert s["provenance"]["study"] == "time_optimal"
