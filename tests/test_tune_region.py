"""Robust tuning over the identified confidence region: schema, expansion, an end-to-end run."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path
from statistics import NormalDist

import pytest

from ehopt.model.presets import load_preset
from ehopt.report import tune as report_tune
from ehopt.report.document import render_markdown
from ehopt.tuning.confidence_region import valid_range
from ehopt.tuning.study_file import DEFAULT_STUDY_TOML, StudyError, default_study, parse_study

ROOT = Path(__file__).resolve().parents[1]
PAPER = load_preset("paper")
IDENTIFY = ROOT / "results" / "identify" / "summary.json"
Z95 = NormalDist().inv_cdf(0.975)

_UP = """
[[scenarios]]
name = "up"
amplitude = 1.0
t_final = 1.0
"""
_DOWN = """
[[scenarios]]
name = "down"
amplitude = -0.65
t_final = 1.0
"""


def _row(name, estimate, std, **extra):
    return {"name": name, "estimate": estimate, "std": std, **extra}


def _identify_summary(**fast_rows) -> dict:
    """A small file in the format of ``studies/identify.py``: two experiments, noisy fits."""
    fast = [_row("Le", 3.0e-11, 1.0e-12), _row("Tc", 0.2, 0.15)]
    fast = [fast_rows.get(r["name"], r) for r in fast]
    return {
        "study": "identify",
        "experiments": {
            "fast": {"noisy": {"success": True, "parameters": fast}, "noise_free": {}},
            "sine": {
                "noisy": {
                    "success": False,
                    "status": "Maximum_Iterations_Exceeded",
                    "parameters": [_row("B", 3e-3, 1e-4)],
                }
            },
        },
        "identifiability": {
            "fast: Le, Tc, B, Kh, tau": {
                "success": True,
                "parameters": [
                    _row("Le", 2.8e-11, 1e-14),
                    _row("Tc", 0.22, 1e-3),
                    _row("B", 2.9e-3, 2e-5),
                    _row("Kh", 1.3e9, 7.6e8, identifiable=False),
                    _row("tau", 2.3e-3, 7e-5),
                ],
            }
        },
    }


def _study(tmp_path: Path, region: str, data=None, scenarios: str = _UP) -> str:
    (tmp_path / "fits.json").write_text(json.dumps(_identify_summary() if data is None else data))
    return scenarios + "\n[confidence_region]\n" + region


# ----------------------------------------------------------------------------- schema


@pytest.mark.parametrize(
    ("region", "needle"),
    [
        ('experiment = "fast"\n', "confidence_region.file is missing"),
        ('file = "none.json"\n', "confidence_region.file = 'none.json' does not exist"),
        ('file = "bad.txt"\n', "confidence_region.file = 'bad.txt' is not JSON"),
        ('file = "list.json"\n', "confidence_region.file = 'list.json' holds no identification"),
        ('file = "fits.json"\n', "confidence_region.experiment is missing: 'fits.json' holds 3"),
        (
            'file = "fits.json"\nexperiment = "slow"\n',
            "confidence_region.experiment = 'slow' is not in 'fits.json'; known: 'fast', 'sine'",
        ),
        ('file = "fits.json"\nexperiment = "sine"\n', "did not converge (Maximum_Iterations"),
        (
            'file = "fits.json"\nexperiment = "fast"\nparameters = ["Le", "Kh"]\n',
            "'Kh' was not estimated in 'fast' of 'fits.json'; estimated: Le, Tc",
        ),
        (
            'file = "fits.json"\nexperiment = "fast"\nparameters = []\n',
            "confidence_region.parameters = [] must be a non-empty list",
        ),
        (
            'file = "fits.json"\nexperiment = "fast"\nparameters = ["Le", "Le"]\n',
            "names 'Le' twice",
        ),
        (
            'file = "fits.json"\nexperiment = "fast: Le, Tc, B, Kh, tau"\n',
            "5 parameters make 2^5 = 32 corners per scenario",
        ),
        (
            'file = "fits.json"\nexperiment = "fast"\nlevel = 1.0\n',
            "level = 1.0 must lie in (0, 1)",
        ),
        ('file = "fits.json"\nexperiment = "fast"\nlevel = 0\n', "level = 0 must lie in (0, 1)"),
        ('file = "fits.json"\nexperiment = "fast"\nlevel = "95%"\n', "level = '95%' must lie"),
        ('file = "fits.json"\nlevels = 0.9\n', "unknown key confidence_region.levels = 0.9"),
    ],
)
def test_bad_region_gets_a_clear_error(tmp_path, region, needle):
    (tmp_path / "bad.txt").write_text("{not json")
    (tmp_path / "list.json").write_text("[1, 2]")
    with pytest.raises(StudyError) as info:
        parse_study(_study(tmp_path, region), "bad.toml", base_dir=tmp_path)
    assert needle in str(info.value)
    assert str(info.value).startswith("bad.toml: ")


@pytest.mark.parametrize(
    ("rows", "needle"),
    [
        ({"Tc": {"name": "Tc", "estimate": 0.2}}, "the std of Tc in 'fast' is None (missing"),
        ({"Tc": _row("Tc", 0.2, None)}, "the std of Tc in 'fast' is None"),
        ({"Tc": _row("Tc", 0.2, float("inf"))}, "the std of Tc in 'fast' is inf"),
        ({"Tc": _row("Tc", 0.2, 0.0)}, "the std of Tc in 'fast' is 0.0; it must be > 0"),
        ({"Tc": _row("Tc", None, 0.1)}, "the estimate of Tc in 'fast' is None"),
        ({"Tc": _row("Tc", -0.5, 0.1)}, "Tc = -0.5 N m lies outside its physical range [0,"),
    ],
)
def test_bad_estimates_in_the_file_are_named(tmp_path, rows, needle):
    text = _study(tmp_path, 'file = "fits.json"\nexperiment = "fast"\n', _identify_summary(**rows))
    with pytest.raises(StudyError, match="confidence_region") as info:
        parse_study(text, "s.toml", base_dir=tmp_path)
    assert needle in str(info.value)


def test_region_parameters_may_not_be_set_twice(tmp_path):
    region = 'file = "fits.json"\nexperiment = "fast"\n'
    with pytest.raises(StudyError, match=r"parameters\.Tc = 0\.3 is also spanned by"):
        parse_study("[parameters]\nTc = 0.3\n" + _study(tmp_path, region), "s", tmp_path)
    varied = _UP + "parameters = { Le = 1e-11 }\n"
    with pytest.raises(StudyError, match=r"scenarios\[0\]\.parameters\.Le = 1e-11 is also"):
        parse_study(_study(tmp_path, region, scenarios=varied), "s", tmp_path)


# ----------------------------------------------------------------------------- expansion


def test_every_scenario_expands_to_centre_and_corners_with_clipping(tmp_path):
    region = 'file = "fits.json"\nexperiment = "fast"\nparameters = ["Le", "Tc"]\n'
    study = parse_study(_study(tmp_path, region, scenarios=_UP + _DOWN), "s.toml", tmp_path)
    labels = ["centre", "Le-Tc-", "Le-Tc+", "Le+Tc-", "Le+Tc+"]
    assert [s.name for s in study.scenarios] == [f"{w}@{p}" for w in ("up", "down") for p in labels]
    assert [s.amplitude for s in study.scenarios] == [1.0] * 5 + [-0.65] * 5
    le = {"-": 3.0e-11 - Z95 * 1e-12, "+": 3.0e-11 + Z95 * 1e-12}
    tc = {"-": 0.0, "+": 0.2 + Z95 * 0.15}  # 0.2 - 1.96*0.15 < 0: clipped to Tc >= 0
    for sc, spec in zip(study.scenarios, study.scenario_specs, strict=True):
        point = spec.region_point
        want = (3.0e-11, 0.2) if point == "centre" else (le[point[2]], tc[point[5]])
        assert (sc.params.Le, sc.params.Tc) == pytest.approx(want, rel=1e-12, abs=0)
        assert sc.params.with_(Le=PAPER.Le, Tc=PAPER.Tc) == PAPER  # nothing else moves
        assert spec.written_name == sc.name.split("@")[0]
    r = study.region
    assert r.level == 0.95 and r.z == pytest.approx(1.959964, abs=1e-6)
    assert r.half_width == pytest.approx({"Le": Z95 * 1e-12, "Tc": Z95 * 0.15})
    clipped = {p.label: p.clipped for p in r.points}
    assert clipped == {"centre": (), "Le-Tc-": ("Tc",), "Le-Tc+": (), "Le+Tc-": ("Tc",),
                       "Le+Tc+": ()}  # fmt: skip
    assert r.points[1].unclipped["Tc"] == pytest.approx(0.2 - Z95 * 0.15)
    d = r.to_dict()
    assert d["clipped_points"] == ["Le-Tc-", "Le+Tc-"] and d["points"][0]["kind"] == "centre"
    assert d["valid_range"]["Tc"] == [0.0, min(10.0, PAPER.Vm * PAPER.Ps)]


def test_level_sets_the_quantile_and_a_physical_bound_clips(tmp_path):
    region = 'file = "fits.json"\nexperiment = "fast: Le, Tc, B, Kh, tau"\nparameters = ["Kh"]\n'
    study = parse_study(_study(tmp_path, region + "level = 0.5\n"), "s.toml", tmp_path)
    z = NormalDist().inv_cdf(0.75)
    kh = [s.params.Kh for s in study.scenarios]
    assert kh == pytest.approx([1.3e9, 1.3e9 - z * 7.6e8, 1.3e9 + z * 7.6e8])
    study = parse_study(_study(tmp_path, region), "s.toml", tmp_path)  # 1.3e9 - 1.96*7.6e8 < 0
    assert study.scenarios[1].params.Kh == valid_range("Kh", PAPER)[0] == 1e7
    assert study.region.points[1].clipped == ("Kh",)
    assert study.region.identifiable == {"Kh": False}


def test_cli_json_format_has_one_fit_and_all_estimates_by_default(tmp_path):
    cli = {"command": "identify", "data": "runs/step.csv", "success": True,
           "parameters": [_row("Tc", 0.23, 1e-3), _row("B", 3e-3, 1e-5)]}  # fmt: skip
    for region in ('file = "fits.json"\n', 'file = "fits.json"\nexperiment = "runs/step.csv"\n'):
        study = parse_study(_study(tmp_path, region, cli), "s.toml", tmp_path)
        assert study.region.experiment == "step" and study.region.names == ("Tc", "B")
        assert study.region.file_format == "ehopt identify --json"
        assert len(study.scenarios) == 5 and study.scenarios[4].name == "up@Tc+B+"


def test_studies_without_the_section_are_unchanged():
    study = default_study()
    assert study.region is None
    assert [s.name for s in study.scenarios] == ["step_up_1rad", "step_down_0.65rad"]
    assert all(s.region_point is None and s.written_name is None for s in study.scenario_specs)
    assert parse_study(DEFAULT_STUDY_TOML, "<default>") == study


@pytest.mark.committed
def test_committed_identify_summary_gives_the_region_it_holds():
    text = _UP + f'\n[confidence_region]\nfile = "{IDENTIFY}"\nexperiment = "fast_step"\n'
    study = parse_study(text + 'parameters = ["Le", "Tc"]\n', "s.toml")
    saved = json.loads(IDENTIFY.read_text())["experiments"]["fast_step"]["noisy"]["parameters"]
    rows = {r["name"]: r for r in saved}
    for n in ("Le", "Tc"):
        assert study.region.centre[n] == rows[n]["estimate"]
        assert study.region.half_width[n] == pytest.approx(Z95 * rows[n]["std"], rel=1e-12)
    # the interval the identify study saved is the same box at 95 %
    up = study.scenarios[4].params  # Le+Tc+
    assert (up.Le, up.Tc) == pytest.approx((rows["Le"]["ci95_high"], rows["Tc"]["ci95_high"]))


# ----------------------------------------------------------------------------- end to end


@pytest.mark.slow
def test_quick_robust_tuning_over_the_identified_region(tmp_path):
    study = tmp_path / "robust.toml"
    study.write_text(
        '[study]\nname = "robust"\n'
        + _UP.replace('"up"', '"step_up_1rad"')
        + "\n[baselines]\np_only = false\ntime_optimal = false\nlandscape = false\n"
        + f'\n[confidence_region]\nfile = "{IDENTIFY}"\nexperiment = "slow_sine"\n'
        + 'parameters = ["Tc", "B"]\nlevel = 0.95\n'
    )
    out = tmp_path / "out"
    proc = subprocess.run(
        [sys.executable, "-m", "ehopt.cli", "tune", str(study), "--quick", "--out", str(out)],
        capture_output=True,
        text=True,
        timeout=300,
        env={**os.environ, "MPLBACKEND": "Agg"},
    )
    assert proc.returncode in (0, 1), proc.stdout + proc.stderr
    s = json.loads((out / "summary.json").read_text())
    names = [sc["name"] for sc in s["scenarios"]]
    labels = ["centre", "Tc-B-", "Tc-B+", "Tc+B-", "Tc+B+"]
    assert names == [f"step_up_1rad@{p}" for p in labels]
    region = s["confidence_region"]
    assert [p["label"] for p in region["points"]] == labels
    assert region["experiment"] == "slow_sine" and region["level"] == 0.95
    for sc, p in zip(s["scenarios"], region["points"], strict=True):
        assert {n: sc["params"][n] for n in ("Tc", "B")} == p["values"]
    pd = s["pd"]
    assert [r["name"] for r in pd["scenarios"]] == names
    if proc.returncode == 0:
        assert s["verdict"]["passed"] and all(r["passed"] for r in pd["scenarios"])
    else:  # a failure must be reported, per scenario and in the verdict
        assert not s["verdict"]["passed"] and s["verdict"]["message"].startswith("FAILED")
        assert pd["certification_reasons"] or not pd["success"]
    md = (out / "report.md").read_text()
    assert "## Confidence region" in md and "95 % confidence box of Tc, B" in md
    assert "step_up_1rad: PD exact rise worst" in md
    # a clipped corner and a non-identifiable parameter are said (report from the summary only)
    corner = region["points"][1]
    corner["unclipped"]["Tc"], corner["values"]["Tc"], corner["clipped"] = -0.01, 0.0, ["Tc"]
    region["clipped_points"], region["identifiable"]["B"] = [corner["label"]], False
    md = render_markdown(report_tune.build(out, s))
    assert "| Tc-B- | 0 (-100 %) |" in md and "| Tc -0.01 -> 0 |" in md
    assert "Clipped corners: Tc-B- (the box leaves the physically possible range" in md
    assert "B: the fit flags it not identifiable" in md
