"""``studies/custom_servo.py``: a family written outside the package runs through the interface."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_custom_servo_study_simulates_linearises_and_reports(tmp_path):
    out = tmp_path / "drive"
    done = subprocess.run(
        [sys.executable, str(ROOT / "studies" / "custom_servo.py"), "--out", str(out), "--quick"],
        capture_output=True, text=True, timeout=600, env={**os.environ, "MPLBACKEND": "Agg"},
    )  # fmt: skip
    assert done.returncode == 0, done.stderr[-2000:]
    s = json.loads((out / "summary.json").read_text())
    assert s["family"] == "linear_drive" and [q["name"] for q in s["states"]] == ["x", "v", "i"]
    for name, m in s["steps"].items():  # the exact simulation of each step rose and settled
        assert m["rose"] and m["overshoot_pct"] <= 1.0, name
    assert all(p["margins"]["stable"] for p in s["points"])
    assert "electric linear drive" in (out / "report.md").read_text()
    assert {"steps.png", "bode_open_loop.png"} <= {p.name for p in out.glob("*.png")}
    assert "custom_servo: step +0.05 m: rise" in done.stdout
    # its own tuning study: certified on its exact plant, never faster than its limit
    t = json.loads((out / "tune" / "summary.json").read_text())
    assert t["verdict"]["passed"] and t["pd"]["certified"], t["verdict"]["message"]
    limits = {r["name"]: r["rise_time_s"] for r in t["time_optimal"]}
    for row in t["pd"]["scenarios"]:
        assert row["overshoot_pct"] <= 0.01
        assert row["rise_time_s"] >= limits[row["name"]] * (1 - 1e-3)
    md = (out / "tune" / "report.md").read_text()
    assert "step [mm]" in md and "θ_load" not in md
    # a family that states no equations: the model section lists its own states
    model = md.split("## Model equations", 1)[1].split("\n## ", 1)[0]
    assert "electric linear drive: DC motor on a ball screw, states [x, v, i]" in model
    assert "theta" not in model and "p_L" not in model and "Table 1 of the paper" not in md
