"""Smoke test of ``studies/benchmark.py --quick`` (no timing assertions)."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parents[1] / "studies" / "benchmark.py"


def run_benchmark(out: Path) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, str(SCRIPT), "--quick", "--out", str(out)],
        capture_output=True,
        text=True,
        timeout=300,
    )


@pytest.mark.slow
def test_benchmark_quick_merges_topic(tmp_path):
    out = tmp_path / "benchmark.json"
    out.write_text(json.dumps({"tune": {"kept": True}}))
    proc = run_benchmark(out)
    assert proc.returncode == 0, proc.stderr
    data = json.loads(out.read_text())
    assert data["tune"] == {"kept": True}  # other topics survive
    block = data["simulate"]
    single = block["single_simulation"]
    assert set(single["scipy"]) == {"LSODA", "BDF", "Radau"}
    for entry in single["scipy"].values():
        # the same equations: agreement to a few times the tolerance, same events
        assert entry["max_abs_theta_load_diff_over_rtol"] < 20
        assert entry["friction_events"] == single["ehopt"]["friction_events"]
    assert single["target_met"] == (single["speedup_vs_fastest_scipy"] >= 20)
    assert block["batch"]["max_abs_theta_load_diff_serial_vs_pool_rad"] == 0.0
    assert block["provenance"]["study"] == "benchmark"
    assert "faster" in proc.stdout
    fam = data["families"]  # both families timed in the same run, the goal stated
    assert {c["family"] for c in fam["cases"]} == {"rotary", "cylinder"}
    for c in fam["cases"]:
        assert c["wall_min_s"] <= c["wall_median_s"] <= c["wall_max_s"] and c["repeats"] == 5
        assert c["step_metrics"]["rose"]
    cyl = [c["wall_median_s"] for c in fam["cases"] if c["family"] == "cylinder"]
    assert fam["goal_met"] == (max(cyl) <= fam["goal_cylinder_step_s"])
    assert "families: 1 s exact step" in proc.stdout
    cyl_mpc = data["mpc_cylinder"]  # the cylinder's C NMPC step, its own topic
    assert cyl_mpc["family"] == "cylinder" and "measured_cylinder" not in data["mpc"]
    assert "c" in cyl_mpc or "skipped" in cyl_mpc


def test_benchmark_refuses_corrupt_output(tmp_path):
    out = tmp_path / "benchmark.json"
    out.write_text("{not json")
    proc = run_benchmark(out)
    assert proc.returncode != 0
    assert "not valid JSON" in proc.stderr
    assert out.read_text() == "{not json"  # untouched
