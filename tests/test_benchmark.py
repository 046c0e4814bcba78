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


def test_time_command_times_a_run_and_names_a_failing_one():
    from ehopt.tuning.bench_studies import spread, time_command

    t = time_command([sys.executable, "-c", "sum(range(10**6))"])
    assert t["wall_s"] > 0 and t["cpu_s"] > 0
    with pytest.raises(RuntimeError, match=r"failed with exit code 3:\nboom"):
        time_command([sys.executable, "-c", "import sys; print('boom'); sys.exit(3)"])
    assert spread([3.0, 1.0, 2.0]) == {"median": 2.0, "min": 1.0, "max": 3.0,
                                       "values": [3.0, 1.0, 2.0]}  # fmt: skip


def test_benchmark_studies_refuses_a_folder_without_the_studies(tmp_path):
    from ehopt.tuning.bench_studies import benchmark_studies

    with pytest.raises(FileNotFoundError, match="no tune_pd.py there"):
        benchmark_studies(tmp_path)
    with pytest.raises(ValueError, match="repeats = 0"):
        benchmark_studies(tmp_path, repeats=0)


@pytest.mark.committed
def test_committed_tune_studies_block_states_its_goal_from_its_timings():
    """results/benchmark.json's ``tune_studies`` (the cylinder's study cold and warm beside
    the main job): a full run, its spread and ratios consistent, the goal judged from
    the measured times."""
    data = json.loads((SCRIPT.parents[1] / "results" / "benchmark.json").read_text())
    block = data["tune_studies"]
    assert not block["quick"]
    warm, main = block["cylinder_warm_wall_s"], block["main_job_wall_s"]
    assert len(warm["values"]) == len(main["values"]) >= 3
    for s in (warm, main, block["ratio_cylinder_to_main_job"]):
        assert s["min"] <= s["median"] <= s["max"]
    ratios = [c / r for c, r in zip(warm["values"], main["values"], strict=True)]
    assert block["ratio_cylinder_to_main_job"]["values"] == pytest.approx(ratios, rel=1e-12)
    goal = block["goal"]["cylinder_study_s_below"]
    assert goal == 120.0
    met = block["cylinder_cold"]["wall_s"] < goal and warm["max"] < goal
    assert block["goal_met"] == met
    assert ("goal 120 s met" if met else "goal 120 s NOT met") in block["verdict"]
