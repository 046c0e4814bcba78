"""Study reports from saved results: sections, self-containment, no re-solving,
Chromium rendering, and the committed results still matching the code."""

from __future__ import annotations

import html
import re
import shutil
import subprocess
from html.parser import HTMLParser
from pathlib import Path

import casadi
import numpy as np
import pytest

import ehopt.linearize as linearize_module
import ehopt.simulate as simulate_module
import ehopt.trim as trim_module
from ehopt import cli, references
from ehopt.io import read_summary
from ehopt.linear_analysis import hydraulics
from ehopt.linearize import linearize, loop_margins
from ehopt.params import load_preset
from ehopt.report import format_cell, render_markdown
from ehopt.report_builders import BUILDERS, ReportError, build_report
from ehopt.simulate import simulate
from ehopt.trim import load_operating_points, parse_op, trim

RESULTS = Path(__file__).resolve().parents[1] / "results"

# results folder -> section keys its report must have
REQUIRED = {
    "paper": (
        "findings", "model", "parameters", "assumptions", "gains", "claims", "metrics",
        "figures", "friction", "solver", "provenance",
    ),
    "linearize": (
        "findings", "model", "parameters", "assumptions", "operating_point", "linear_model",
        "poles", "hydraulics", "margins", "root_locus", "sweep", "step", "operating_points",
        "checks", "provenance",
    ),
    "time_optimal": (
        "findings", "model", "parameters", "assumptions", "limit", "constraints", "trajectories",
        "sweep", "solver", "provenance",
    ),
}  # fmt: skip

# Committed results vs a re-run of the code: the exact model is integrated with
# rtol 1e-8, so re-simulating the same gains must agree far inside these bounds.
TIME_ABS_S, TIME_REL = 1e-6, 1e-4  # rise, settling, t10/t90 [s]
PCT_ABS = 1e-4  # overshoot, final error [% of the step]
INTEGRAL_REL = 1e-4  # IAE, RMS error
LINEAR_REL = 1e-9  # margins, poles, omega_h, delta_h (same Jacobians, same python-control)


class _Collect(HTMLParser):
    """Ids, image sources and link targets; asserts tags are balanced."""

    void = {"meta", "img", "br", "hr", "link", "input"}

    def __init__(self):
        super().__init__()
        self.stack, self.ids, self.imgs, self.urls = [], [], [], []

    def handle_starttag(self, tag, attrs):
        attrs = dict(attrs)
        if tag not in self.void:
            self.stack.append(tag)
        if "id" in attrs:
            self.ids.append(attrs["id"])
        if tag == "img":
            self.imgs.append(attrs.get("src", ""))
        self.urls += [attrs[k] for k in ("src", "href") if k in attrs]

    def handle_endtag(self, tag):
        assert self.stack and self.stack[-1] == tag, f"unbalanced </{tag}>"
        self.stack.pop()


def _copy_results(name: str, dest: Path) -> Path:
    """A committed results folder without its reports, as a study leaves it before reporting."""
    src = RESULTS / name
    if not (src / "summary.json").is_file():
        pytest.fail(f"committed results folder {src} has no summary.json")
    out = dest / name
    shutil.copytree(src, out, ignore=shutil.ignore_patterns("report.html", "report.md"))
    return out


def _figures(folder: Path, summary: dict) -> list[str]:
    """The figure files of a results folder (listed in the summary, else every PNG)."""
    return summary.get("figures") or sorted(p.name for p in folder.glob("*.png"))


def _forbid_solving(monkeypatch) -> None:
    """Any simulation, trim, linearisation or CasADi solver call fails the test."""

    def boom(*args, **kwargs):
        raise AssertionError("the report must not simulate or solve")

    for target, name in (
        (simulate_module, "simulate"),
        (cli, "simulate"),
        (casadi, "nlpsol"),
        (casadi, "integrator"),
        (casadi, "rootfinder"),
        (casadi, "qpsol"),
    ):
        monkeypatch.setattr(target, name, boom)
    monkeypatch.setattr(linearize_module, "linearize", boom)
    monkeypatch.setattr(trim_module, "trim", boom)


@pytest.fixture(scope="module", params=sorted(REQUIRED))
def regenerated(request, tmp_path_factory):
    """``ehopt report DIR`` run on a copy of a committed results folder, solvers disabled."""
    name = request.param
    folder = _copy_results(name, tmp_path_factory.mktemp("results"))
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("MPLBACKEND", "Agg")
        _forbid_solving(mp)
        code = cli.main(["report", str(folder)])
    assert code == 0
    return name, folder


def test_report_has_every_section_and_is_self_contained(regenerated):
    name, folder = regenerated
    text = (folder / "report.html").read_text()
    parser = _Collect()
    parser.feed(text)
    assert parser.stack in (["html"], [])
    missing = set(REQUIRED[name]) - set(parser.ids)
    assert not missing, f"{name} report lacks sections {sorted(missing)}"
    assert parser.imgs and all(s.startswith("data:image/png;base64,") for s in parser.imgs)
    assert all(u.startswith(("data:", "#")) for u in parser.urls)
    assert not re.search(r"(https?:)?//[a-z0-9.-]+\.[a-z]{2,}", text, re.I)  # no external URL
    summary = read_summary(folder)
    # every saved figure is embedded once in the HTML and linked in the Markdown twin
    md = (folder / "report.md").read_text()
    figures = _figures(folder, summary)
    assert figures, f"{name}: no figures"
    for fig in figures:
        assert f"]({fig})" in md, fig
    assert len(parser.imgs) >= len(figures)
    # provenance of the run is shown
    prov = summary["provenance"]
    for key in ("git_commit", "casadi", "date_utc", "command_line"):
        assert html.escape(str(prov[key])) in text, key


def test_report_states_the_saved_numbers(regenerated):
    name, folder = regenerated
    text = html.unescape((folder / "report.html").read_text())
    s = read_summary(folder)
    if name == "paper":
        for c in s["claims"]:
            assert c["claim"] in text and c["note"] in text
        n_yes = sum(c["reproduced"] for c in s["claims"])
        assert f"{n_yes} of {len(s['claims'])} claims" in text
        for sc in s["scenarios"].values():
            if sc["metrics_kind"] == "step" and sc["metrics"]["rise_time_s"] is not None:
                assert format_cell(sc["metrics"]["rise_time_s"]) in text
        assert format_cell(s["gain_selection"]["pd_control"]["kd"]) in text
        assert f"{s['breakaway_voltage_V']:.4g} V" in text
    elif name == "time_optimal":
        for lim in s["time_optimal"]:
            assert f"{lim['rise_time_s']:.4g} s" in text
            assert f"{lim['pd_rise_time_ratio']:.3g} x the limit" in text
        assert "Constraints at the optimum" in text and "saturation bound active" in text
    else:
        m = s["margins"]
        for key in ("gain_margin_db", "phase_margin_deg", "bandwidth_rad_s"):
            assert format_cell(m[key]) in text, key
        assert format_cell(s["omega_h_rad_s"]) in text and format_cell(s["delta_h"]) in text
        for o in s["other_operating_points"]:
            assert o["operating_point"]["name"] in text


def test_committed_reports_are_current():
    """The committed report.md is what the current builders make of the committed summary."""
    for name in REQUIRED:
        folder = RESULTS / name
        committed = folder / "report.md"
        assert committed.is_file(), f"{committed} not committed"
        assert render_markdown(build_report(folder)) == committed.read_text(), (
            f"{committed} is stale: run 'ehopt report {folder}' (or the study) and commit it"
        )


def test_bad_folders_are_clear_errors(tmp_path, capsys):
    with pytest.raises(ReportError, match="does not exist"):
        build_report(tmp_path / "nowhere")
    with pytest.raises(ReportError, match="no summary.json"):
        build_report(tmp_path)
    (tmp_path / "summary.json").write_text('{"study": "no_such_study", "provenance": {}}')
    with pytest.raises(ReportError, match="no report builder for study 'no_such_study'"):
        build_report(tmp_path)
    (tmp_path / "summary.json").write_text("[1, 2")
    with pytest.raises(ReportError, match="not readable JSON"):
        build_report(tmp_path)
    assert cli.main(["report", str(tmp_path / "nowhere")]) == 2
    assert "nowhere" in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["summary.json"]  # nothing written
    assert set(BUILDERS) >= {"reproduce_paper", "linearize"}


def test_missing_figure_or_key_fails_before_writing(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("MPLBACKEND", "Agg")
    folder = _copy_results("paper", tmp_path)
    (folder / "fig05_06_pd_step.png").unlink()
    assert cli.main(["report", str(folder)]) == 2
    assert "fig05_06_pd_step.png" in capsys.readouterr().err
    assert not (folder / "report.html").exists() and not (folder / "report.md").exists()
    folder = _copy_results("linearize", tmp_path / "b")
    text = (folder / "summary.json").read_text().replace('"margins"', '"margins_renamed"')
    (folder / "summary.json").write_text(text)
    with pytest.raises(ReportError, match="lacks 'margins'"):
        build_report(folder)


def _chromium() -> str | None:
    return shutil.which("chromium") or shutil.which("chromium-browser")


def test_chromium_shows_every_figure(regenerated, tmp_path):
    browser = _chromium()
    if browser is None:
        pytest.skip("Chromium not installed (apt-get install chromium): figure rendering unchecked")
    name, folder = regenerated
    n_figures = len(_figures(folder, read_summary(folder)))
    probe = tmp_path / "probe.html"
    script = (
        "<script>window.addEventListener('load',()=>{const i=[...document.images];"
        "document.title='loaded:'+i.filter(x=>x.complete&&x.naturalWidth>0).length"
        "+'/'+i.length;});</script>"
    )
    probe.write_text((folder / "report.html").read_text().replace("</body>", script + "</body>"))
    out = subprocess.run(
        [browser, "--headless", "--no-sandbox", "--disable-gpu",
         "--disable-background-networking", "--disable-component-update", "--disable-sync",
         "--no-first-run", f"--user-data-dir={tmp_path / 'profile'}",
         "--virtual-time-budget=5000", "--dump-dom", probe.as_uri()],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    match = re.search(r"<title>loaded:(\d+)/(\d+)</title>", out.stdout)
    assert match, f"Chromium produced no DOM for the {name} report: {out.stderr[-500:]}"
    loaded, total = map(int, match.groups())
    assert total >= n_figures and loaded == total, f"{name}: {loaded} of {total} images decoded"


# ----------------------------------------------------------------------------- results vs code


def _close(new, old, abs_tol, rel_tol, what):
    if old is None or new is None:
        assert new is None and old is None, f"{what}: {new} vs committed {old}"
        return
    assert abs(new - old) <= max(abs_tol, rel_tol * abs(old)), f"{what}: {new} vs committed {old}"


_PAPER_REFS = {
    "p_step": references.step(1.0),
    "pd_step": references.step(1.0),
    "p_step_tc0": references.step(1.0),
    "p_step_down": references.step(-0.65),
    "pd_step_down": references.step(-0.65),
    "p_sine": references.sine(1.0, 0.5),
    "pd_ramp": references.ramp(1.0),
}


@pytest.mark.parametrize("scenario", sorted(_PAPER_REFS))
def test_committed_paper_metrics_match_the_code(scenario):
    s = read_summary(RESULTS / "paper")
    sc = s["scenarios"][scenario]
    ref = _PAPER_REFS[scenario]
    assert ref.describe() == sc["reference"]  # the same scenario as committed
    paper = load_preset("paper")
    assert paper.to_dict() == s["params"]
    params = paper if sc["plant"] == "Table 1 friction" else paper.with_(Tc=0.0)
    assert sc["plant"] in ("Table 1 friction", "Tc = 0")
    res = simulate(params, sc["kp"], sc["kd"], ref, sc["t_final_s"])
    assert res.success
    if sc["metrics_kind"] == "step":
        new, old = res.step_metrics().to_dict(), sc["metrics"]
        for key in ("rise_time_s", "t10_s", "t90_s", "settling_time_s"):
            _close(new[key], old[key], TIME_ABS_S, TIME_REL, f"{scenario} {key}")
        for key in ("overshoot_pct", "final_error_pct"):
            _close(new[key], old[key], PCT_ABS, 0.0, f"{scenario} {key}")
        assert (new["rose"], new["settled"]) == (old["rose"], old["settled"])
    tr = res.tracking_metrics().to_dict()
    for key in ("iae", "rms_error"):
        _close(tr[key], sc["tracking"][key], 1e-12, INTEGRAL_REL, f"{scenario} {key}")
    _close(float(np.max(np.abs(res.u))), sc["max_abs_u_V"], 1e-9, 1e-6, f"{scenario} max|u|")


def _poles(pairs) -> np.ndarray:
    return np.sort_complex(np.array([complex(*p) for p in pairs]))


def _assert_poles(new, old, what):
    scale = np.maximum(np.abs(old), 1.0)
    assert np.all(np.abs(np.sort_complex(new) - old) <= LINEAR_REL * scale), what


def test_committed_linearization_matches_the_code():
    s = read_summary(RESULTS / "linearize")
    params = load_preset("paper")
    assert params.to_dict() == s["params"]
    kp, kd = s["kp"], s["kd"]
    points = {s["operating_point"]["name"]: (s["margins"], s["poles_rad_s"], s)}
    for o in s["other_operating_points"]:
        points[o["operating_point"]["name"]] = (o["margins"], o["poles_rad_s"], o)
    named = load_operating_points()
    assert set(points) <= set(named)
    for name, (m_old, poles_old, rec) in points.items():
        op = trim(params, parse_op([name]))
        m = loop_margins(params, kp, kd, op).to_dict()
        for key in ("gain_margin_db", "phase_margin_deg", "gain_crossover_rad_s",
                    "phase_crossover_rad_s", "bandwidth_rad_s", "stability_margin"):  # fmt: skip
            new = m[key] if m[key] is None or np.isfinite(m[key]) else None
            _close(new, m_old[key], 1e-12, LINEAR_REL, f"{name} {key}")
        assert m["stable"] == m_old["stable"], name
        _assert_poles(_poles(m["closed_loop_poles"]), _poles(m_old["closed_loop_poles"]), name)
        plant = linearize(params, op)
        _assert_poles(np.linalg.eigvals(plant.A), _poles(poles_old), f"{name} open-loop poles")
        hyd = hydraulics(plant)
        _close(hyd.omega_h_rad_s, rec["omega_h_rad_s"], 0.0, LINEAR_REL, f"{name} omega_h")
        _close(hyd.delta_h, rec["delta_h"], 0.0, LINEAR_REL, f"{name} delta_h")


def test_committed_time_optimal_pd_and_bounds_match_the_code():
    """The PD comparison re-simulated, and the flow bounds from their stated formulas."""
    s = read_summary(RESULTS / "time_optimal")
    params = load_preset("paper")
    assert params.to_dict() == s["params"]
    for sc in s["scenarios"]:
        pd = sc["pd"]
        res = simulate(params, pd["kp"], pd["kd"], references.step(sc["amplitude"]), 2.0)
        new, old = res.step_metrics().to_dict(), pd["exact_metrics"]
        for key in ("rise_time_s", "t10_s", "t90_s", "settling_time_s"):
            _close(new[key], old[key], TIME_ABS_S, TIME_REL, f"{sc['name']} PD {key}")
        for key in ("overshoot_pct", "final_error_pct"):
            _close(new[key], old[key], PCT_ABS, 0.0, f"{sc['name']} PD {key}")
        ratio = new["rise_time_s"] / sc["rise"]["rise_time_s"]
        _close(ratio, pd["rise_time_ratio_to_limit"], 0.0, TIME_REL, f"{sc['name']} PD ratio")
    p = params
    assert s["no_load_speed_rad_s"] == pytest.approx(abs(p.Kx) * p.u_max / p.Vm, rel=1e-12)
    for row in s["amplitude_sweep"]:
        slew = 0.8 * abs(row["amplitude"]) * p.n * p.Vm / (abs(p.Kx) * p.u_max)
        assert row["slew_bound_s"] == pytest.approx(slew, rel=1e-12)
        speed = 0.8 * abs(row["amplitude"]) * p.n / s["full_drive_speed_rad_s"]
        assert row["steady_speed_bound_s"] == pytest.approx(speed, rel=1e-12)
        assert row["rise_time_s"] >= row["slew_bound_s"]  # the limit respects its lower bound
