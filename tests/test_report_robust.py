"""The robustness study's report (`ehopt.report.robustness`) on the committed full run.

Every section in order, a self-contained HTML with every saved figure embedded
byte for byte, the saved probabilities of overshoot and gains shown, and
``ehopt report DIR`` rebuilding the same report with every solver and
simulator disabled. (The study itself runs in ``--quick`` mode in
``tests/test_robust.py``; Chromium rendering is checked with the other reports
in ``tests/test_report_builders.py``.)
"""

from __future__ import annotations

import base64
import html
import json
import re
import shutil
from pathlib import Path

import casadi
import pytest

import ehopt.sim.closed_loop as simulate_module
from ehopt import cli
from ehopt.report.builders import ReportError, build_report
from ehopt.report.document import format_cell

COMMITTED = Path(__file__).resolve().parents[1] / "results" / "robustness"
SECTIONS = (
    "findings", "setup", "designs", "distributions", "worst_cases", "exact_check",
    "robust_tuning", "throughput", "figures", "parameters", "assumptions", "provenance",
)  # fmt: skip
DESIGNS = ("nominal", "robust_nlp", "robust_grid")


@pytest.fixture(scope="module")
def study(tmp_path_factory) -> tuple[Path, dict]:
    """A copy of the committed ``results/robustness`` (a full run); its folder and summary."""
    out = tmp_path_factory.mktemp("robustness") / "rob"
    shutil.copytree(COMMITTED, out)
    return out, json.loads((out / "summary.json").read_text())


def test_study_writes_every_section_self_contained(study):
    out, _ = study
    text = (out / "report.html").read_text()
    # balanced tags and no external resources: the generic checks in test_report_builders.py
    sections = re.findall(r'<section id="([^"]+)"', text)
    imgs = re.findall(r'<img [^>]*src="([^"]+)"', text)
    # every section, in the documented order (model equations may sit in between)
    assert [k for k in sections if k in SECTIONS] == list(SECTIONS)
    assert not re.search(r"(https?:)?//[a-z0-9.-]+\.[a-z]{2,}", text, re.I)  # no external URL
    # every figure the study saved is embedded byte for byte and linked from the Markdown twin
    pngs = sorted(out.glob("*.png"))
    assert {p.stem for p in pngs} == {"histograms", "scatter", "worst_cases", "robust_grid"}
    md = (out / "report.md").read_text()
    for png in pngs:
        uri = "data:image/png;base64," + base64.b64encode(png.read_bytes()).decode("ascii")
        assert uri in imgs, png.name
        assert f"]({png.name})" in md, png.name


def test_report_states_the_saved_numbers(study):
    out, s = study
    text = html.unescape((out / "report.html").read_text())
    for name in DESIGNS:
        b = s["designs"][name]
        for key in ("kp", "kd", "probability_of_overshoot", "probability_of_overshoot_std_error"):
            assert format_cell(b[key]) in text, (name, key)
        assert f"{100 * b['probability_of_overshoot']:.3g} %" in text, name  # findings
        worst = b["worst_case"]["overshoot_pct"]["value"]
        assert f"{format_cell(worst)} %" in text, name
        for q in ("p5", "median", "p95"):
            assert format_cell(b["distributions"]["rise_time_s"][q]) in text, (name, q)
    assert s["nominal_gains_source"] in text
    assert s["robust_nlp_tuning"]["message"] in text
    assert f"{s['throughput']['simulations_per_s']:.4g} simulations per second" in text
    for line in s["uncertainty_lines"]:
        assert line in text
    for key, diff in s["exact_check_max_abs_difference"].items():
        assert format_cell(diff) in text, key
    for h in s["robust_tuning"]["scenario_rounds"]:
        assert format_cell(h["kp"]) in text and format_cell(h["worst_rise_time_s"]) in text
    assert html.escape(s["provenance"]["git_commit"]) in text


def test_ehopt_report_rebuilds_it_without_solving(study, tmp_path, monkeypatch):
    out, _ = study
    folder = tmp_path / "copy"
    shutil.copytree(out, folder, ignore=shutil.ignore_patterns("report.html", "report.md"))

    def boom(*args, **kwargs):
        raise AssertionError("the report must not simulate or solve")

    for target, name in (
        (simulate_module, "simulate"),
        (casadi, "nlpsol"),
        (casadi, "integrator"),
        (casadi, "qpsol"),
    ):
        monkeypatch.setattr(target, name, boom)
    monkeypatch.setenv("MPLBACKEND", "Agg")
    assert cli.main(["report", str(folder)]) == 0
    for name in ("report.md", "report.html"):
        assert (folder / name).read_text() == (out / name).read_text(), name


def test_missing_figure_or_key_is_a_clear_error(study, tmp_path):
    out, s = study
    folder = tmp_path / "no_figure"
    shutil.copytree(out, folder)
    (folder / "worst_cases.png").unlink()
    with pytest.raises(ReportError, match="worst_cases.png"):
        build_report(folder)
    folder = tmp_path / "no_key"
    shutil.copytree(out, folder)
    (folder / "summary.json").write_text(
        json.dumps({k: v for k, v in s.items() if k != "design_settings"})
    )
    with pytest.raises(ReportError, match="lacks 'design_settings'"):
        build_report(folder)
