"""The design page's server side: input validation, views against the library, save.

The browser tests are in ``test_design_browser.py``; the HTTP server itself (bad
requests, two clients at once, signals) in ``test_design_server.py``.
"""

from __future__ import annotations

import dataclasses
import json
import math
import tomllib
from pathlib import Path

import numpy as np
import pytest

from ehopt import cli
from ehopt.design import views
from ehopt.design.inputs import FieldError
from ehopt.design.save import check_folder, save_design, study_toml, toml_text
from ehopt.design.session import DesignSession, Worker
from ehopt.io import read_summary
from ehopt.linear.linearization import loop_margins
from ehopt.linear.rotary.operating_points import load_operating_points
from ehopt.model.references import step
from ehopt.sim.closed_loop import simulate
from ehopt.tuning.study_file import default_study, load_study, parse_study

ROOT = Path(__file__).resolve().parents[1]
TUNE = ROOT / "results" / "tune_pd"


@pytest.fixture(scope="module")
def session():
    s = DesignSession(default_study(), quick=True, tune_results=TUNE)
    yield s
    s.close()


def raw(session, **changes):
    """The page's request body of the initial state, with some fields changed."""
    st = session.initial_state()
    body = {
        "kp": str(st.kp),
        "kd": str(st.kd),
        "amplitudes": [str(a) for a in st.amplitudes],
        "params": {k[6:]: str(f.value) for k, f in session.fields.items() if k[:6] == "param."},
        "op": st.op,
    }
    for key, value in changes.items():
        if key.startswith("param_"):
            body["params"][key[6:]] = value
        elif key[:3] == "amp" and key[3:].isdigit():
            body["amplitudes"][int(key[3:])] = value
        else:
            body[key] = value
    return body


@pytest.mark.parametrize(
    ("changes", "field", "words"),
    [
        ({"kp": "abc"}, "kp", "Kp = 'abc' is not a number"),
        ({"kp": "1e6"}, "kp", "Kp = 1e+06 is out of range [0.05, 100]"),
        ({"kp": "nan"}, "kp", "not a finite number"),
        ({"kp": True}, "kp", "is not a number"),
        ({"kd": "-1"}, "kd", "Kd = -1 is out of range"),
        ({"amp0": "0.001"}, "amp.0", "|A| must be >= 0.01 rad"),
        ({"amp1": "x"}, "amp.1", "'x' is not a number"),
        ({"param_Tc": "-0.1"}, "param.Tc", "Tc = -0.1 is out of range"),
        ({"param_Kh": "1e3"}, "param.Kh", "Kh = 1000 is out of range"),
        ({"param_u_max": ""}, "param.u_max", "u_max = '' is not a number"),
        ({"param_J": "1"}, "param.J", "cannot be set here"),
        ({"op": "moon"}, "op", "operating point 'moon' is not one of"),
        ({"colour": "red"}, "colour", "unknown field 'colour'"),
        ({"impl": {"ts": 3e-4, "delay": 0}}, "impl.ts", "Ts = 0.0003 s: choose one of"),
        ({"impl": {"ts": 1e-3, "delay": 1.5}}, "impl.delay", "a whole number of samples"),
        ({"impl": {"ts": 1e-3, "delay": 9}}, "impl.delay", "delay = 9 is out of range [0, 7]"),
        ({"impl": {"ts": 0, "delay": 2}}, "impl.delay", "needs a sampled controller"),
        ({"impl": {"ts": 1e-3, "bits": 2}}, "impl", "impl must be an object"),
    ],
)
def test_bad_fields_are_named_with_their_value(session, changes, field, words):
    with pytest.raises(FieldError) as err:
        session.parse(raw(session, **changes))
    assert err.value.field == field
    assert words in str(err.value)
    shown = err.value.to_dict()
    assert shown["field"] == field and words in shown["error"]


def test_missing_and_malformed_states(session):
    body = raw(session)
    del body["kd"]
    with pytest.raises(FieldError, match="missing field 'kd'"):
        session.parse(body)
    with pytest.raises(FieldError, match="list of 2 numbers"):
        session.parse(raw(session, amplitudes=[1.0]))
    with pytest.raises(FieldError, match="JSON object"):
        session.parse([1, 2])
    # the deadband must stay below the saturation: Params' own check, named as u_max
    text = default_study_text().replace(
        "[[scenarios]]", "[parameters]\nbeta = 0.2\n\n[[scenarios]]", 1
    )
    s2 = DesignSession(parse_study(text, "<beta>"), quick=True, study_text=text)
    try:
        with pytest.raises(FieldError) as err:
            s2.parse(raw(s2, param_u_max="0.1"))
        assert err.value.field == "param.u_max" and "beta" in str(err.value)
    finally:
        s2.close()


def default_study_text() -> str:
    from ehopt.tuning.study_file import DEFAULT_STUDY_TOML

    return DEFAULT_STUDY_TOML


def test_overrides_apply_to_every_scenario_and_the_linear_plant(session):
    st = session.parse(raw(session, param_Tc="0.1", param_u_max="2", param_Kh=str(1.4e9)))
    assert dict(st.overrides) == {"Tc": 0.1, "u_max": 2.0}  # Kh is the study's value
    for sc in session.scenarios(st):
        assert (sc.params.Tc, sc.params.u_max) == (0.1, 2.0)
        assert sc.params.provenance["Tc"].kind == "user"
    assert session.params(st).u_max == 2.0


def test_step_view_is_the_exact_simulation(session, capsys, tmp_path):
    st = session.parse(raw(session, kp="12.5", kd="7.25", amp1="-0.4"))
    out = session.step(st)
    assert out["state"]["kp"] == 12.5
    for block, amp in zip(out["scenarios"], (1.0, -0.4), strict=True):
        ref = simulate(session.nominal, 12.5, 7.25, step(amp), block["t_final"], dt=views.DT)
        assert block["metrics"] == ref.step_metrics().to_dict()
        assert block["bound"] == amp
        theta = views.unpacked(block["theta_load"])
        np.testing.assert_allclose(theta, ref.position, atol=1e-6)  # float32 on the wire
        np.testing.assert_allclose(views.unpacked(block["t"]), ref.t, rtol=1e-6)
        assert block["n"] == len(ref.t)
    # and what `ehopt simulate` prints for the same gains and step
    code = cli.main(["simulate", "--kp", "12.5", "--kd", "7.25", "--amplitude", "-0.4",
                     "--t-final", "1", "--json", "--out", str(tmp_path / "run.csv")])  # fmt: skip
    printed = json.loads(capsys.readouterr().out)
    assert code == 0 and printed["metrics"] == out["scenarios"][1]["metrics"]


def test_sampled_delayed_controller_is_the_sampled_simulation(session, capsys, tmp_path):
    st = session.parse(raw(session, kp="20", kd="12", impl={"ts": "0.002", "delay": "1"}))
    assert st.implementation.sample_time_s == 0.002 and st.implementation.delay_samples == 1
    out = session.step(st)
    assert "sampled at 500 Hz" in out["implementation"]
    ref = simulate(session.nominal, 20.0, 12.0, step(1.0), 1.0, dt=views.DT,
                   implementation=st.implementation).step_metrics().to_dict()  # fmt: skip
    assert out["scenarios"][0]["metrics"] == ref
    code = cli.main(["simulate", "--kp", "20", "--kd", "12", "--amplitude", "1", "--t-final",
                     "1", "--sample-time", "0.002", "--delay-samples", "1", "--json",
                     "--out", str(tmp_path / "run.csv")])  # fmt: skip
    assert code == 0 and json.loads(capsys.readouterr().out)["metrics"] == ref
    analog = session.step(session.parse(raw(session, kp="20", kd="12")))
    assert analog["scenarios"][0]["metrics"] != ref  # the delay shows


def test_the_limit_arrives_and_is_drawn_on_the_response_grid(session):
    st = session.initial_state()
    sc = session.scenarios(st)[0]
    lim = session.limit(sc, wait=180)
    assert lim["status"] == "ready", lim
    res = lim["result"]
    block = session.step(st)["scenarios"][0]
    assert block["limit"]["status"] == "ready"
    theta = views.unpacked(block["limit"]["theta_load"])
    t = views.unpacked(block["t"])
    np.testing.assert_allclose(theta, np.interp(t, res.t, res.position), atol=1e-6)
    assert theta[-1] == pytest.approx(res.position[-1], abs=1e-6)  # held after arrival
    u = views.unpacked(block["limit"]["u"])
    assert np.max(np.abs(u)) <= sc.params.u_max * (1 + 1e-6)
    assert block["limit"]["rise_time_s"] == res.rise_time_s
    m = block["metrics"]
    assert block["ratio_to_limit"] == pytest.approx(m["rise_time_s"] / res.rise_time_s)


@pytest.mark.parametrize("op", ["rest", "slew_30", "saturated"])
def test_linear_view_matches_loop_margins(session, op):
    st = dataclasses.replace(session.initial_state(), kp=20.0, kd=10.0, op=op)
    out = session.linear(st)
    spec = load_operating_points()[op]
    ref = loop_margins(session.nominal, 20.0, 10.0, spec)
    m = out["margins"]
    for key in ("phase_margin_deg", "gain_crossover_rad_s"):
        want = getattr(ref, key)
        assert (m[key] is None) if not math.isfinite(want) else m[key] == pytest.approx(want)
    poles = np.array(out["poles"][0]) + 1j * np.array(out["poles"][1])
    want = np.sort_complex(np.array(ref.closed_loop_poles))
    np.testing.assert_allclose(np.sort_complex(poles), want, rtol=1e-6)
    assert m["stable"] == ref.stable
    assert out["loop_open"] == (op == "saturated") and (out["bode"] is None) == out["loop_open"]
    if not out["loop_open"]:  # one branch per closed-loop pole
        assert len(out["locus"]["branches"]) == 4


@pytest.mark.committed
def test_landscape_is_the_saved_one_for_the_study_and_computed_otherwise(session):
    st = session.initial_state()
    out = session.landscape(st)
    land = read_summary(TUNE)["landscape"]
    assert out["status"] == "ready" and "saved" in out["source"]
    assert out["kp"] == pytest.approx(land["kp"]) and len(out["rise_ok_s"]) == len(land["kd"])
    tol = session.study.options.certify_overshoot_pct
    for row_ok, row_r, row_o in zip(out["rise_ok_s"], land["rise_s"], land["overshoot_pct"],
                                    strict=True):  # fmt: skip
        for ok, r, o in zip(row_ok, row_r, row_o, strict=True):
            assert (ok is None) == (r is None or o > tol)
    # another Coulomb friction: the saved grid does not apply, it is computed (quick: 4 x 4)
    st2 = session.parse(raw(session, param_Tc="0.15"))
    assert session.landscape(st2)["status"] in ("pending", "ready")
    key = ("landscape", session.scenarios(st2))
    got = session.worker.wait(key, lambda: None, timeout=300)
    assert got["status"] == "ready" and "computed here" in got["source"]
    kp, kd = got["kp"][1], got["kd"][2]
    worst = max(
        simulate(sc.params, kp, kd, step(sc.amplitude), sc.t_final).step_metrics().rise_time_s
        for sc in session.scenarios(st2)
    )
    ok = got["rise_ok_s"][2][1]
    assert ok is None or ok == pytest.approx(worst, rel=1e-6)


@pytest.mark.committed
def test_markers_come_from_the_saved_results(session):
    mk = session.markers()
    pd = read_summary(TUNE)["pd"]
    assert mk["nlp"]["kp"] == pd["kp"] and mk["nlp"]["kd"] == pd["kd"]
    summary = read_summary(TUNE)
    assert (mk["deployable"] is None) == ("deployable" not in summary)
    # a study with other scenarios does not take them
    text = default_study_text().replace("amplitude = 1.0", "amplitude = 0.8")
    s2 = DesignSession(parse_study(text, "<x>"), tune_results=TUNE, study_text=text)
    try:
        assert s2.markers()["nlp"] is None and s2.saved is None
    finally:
        s2.close()


def test_deployable_design_is_marked_when_the_summary_has_one(tmp_path):
    summary = read_summary(TUNE)
    summary["deployable"] = {
        "kp": 12.5,
        "kd": 9.5,
        "certified": True,
        "implementation": {"controller": "sampled", "sample_time_s": 1e-3},
    }
    (tmp_path / "summary.json").write_text(json.dumps(summary))
    s = DesignSession(default_study(), tune_results=tmp_path)
    try:
        dep = s.markers()["deployable"]
        assert (dep["kp"], dep["kd"], dep["certified"]) == (12.5, 9.5, True)
        assert s.config()["markers"]["deployable"]["implementation"]["sample_time_s"] == 1e-3
    finally:
        s.close()


def test_worker_runs_newest_first_and_reports_failures():
    w = Worker(depth=2)
    try:
        assert w.wait("bad", lambda: 1 / 0, timeout=10)["status"] == "failed"
        assert "ZeroDivisionError" in w.get("bad")["message"]
        assert w.wait("ok", lambda: {"status": "ready"}, timeout=10) == {"status": "ready"}
    finally:
        w.close()


def test_study_file_of_a_design_loads_back(session, tmp_path):
    st = session.parse(raw(session, kp="20.5", kd="9.75", amp0="0.8", param_Tc="0.2"))
    text = study_toml(session.study_text, session.study_dir, st)
    study = parse_study(text, "saved", base_dir=tmp_path)
    assert (study.options.kp_initial, study.options.kd_initial) == (20.5, 9.75)
    assert [s.amplitude for s in study.scenario_specs] == [0.8, -0.65]
    assert study.base.Tc == 0.2
    # everything else of the study is kept
    assert study.options.certify_overshoot_pct == default_study().options.certify_overshoot_pct
    assert study.landscape and study.p_only
    # the writer's TOML reads back as the same data
    data = {
        "study": {"name": "x", "description": 'a "quoted" ü'},
        "gains": {"kp_initial": 1e-05},
        "scenarios": [{"amplitude": -0.5, "parameters": {"Kh": 1.2e9}}, {"amplitude": 1}],
    }
    assert tomllib.loads(toml_text(data)) == data


def test_region_study_keeps_its_region_with_an_absolute_file(tmp_path):
    path = ROOT / "studies" / "tune_pd_region.toml"
    study = load_study(path)
    s = DesignSession(study, quick=True)
    try:
        assert all("@centre" in sc.name for sc in s.specs)
        text = study_toml(s.study_text, s.study_dir, s.initial_state())
        saved = parse_study(text, "saved", base_dir=tmp_path)  # from another folder
        assert saved.region is not None and saved.region.names == study.region.names
        assert len(saved.scenario_specs) == len(study.scenario_specs)
    finally:
        s.close()


def test_save_writes_study_file_summary_and_report(session, tmp_path):
    st = session.parse(raw(session, kp="26.18", kd="16.96", param_B="0.003"))
    out = save_design(session, st, "mine", root=tmp_path)
    folder = Path(out["folder"])
    assert folder == (tmp_path / "mine").resolve()
    names = set(out["files"])
    assert {"study.toml", "summary.json", "report.html", "report.md", "step_responses.png",
            "root_locus.png", "bode_open_loop.png", "control_signals.png"} <= names  # fmt: skip
    study = load_study(folder / "study.toml")
    assert (study.options.kp_initial, study.options.kd_initial) == (26.18, 16.96)
    assert study.base.B == 0.003
    s = read_summary(folder)
    assert s["provenance"]["study"] == "design" and s["gains"] == {"kp": 26.18, "kd": 16.96}
    ref = simulate(study.base, 26.18, 16.96, step(1.0), 1.0, dt=views.DT).step_metrics()
    assert s["scenarios"][0]["metrics"]["rise_time_s"] == ref.rise_time_s
    html = (folder / "report.html").read_text()
    for section in ("findings", "design", "responses", "margins", "figures", "parameters",
                    "provenance"):  # fmt: skip
        assert f'id="{section}"' in html
    assert f"{ref.rise_time_s * 1e3:.2f} ms" in html
    # `ehopt report` rebuilds it from the folder alone
    assert cli.main(["report", str(folder)]) == 0
    # a second save into the same folder replaces it; a foreign folder is refused
    save_design(session, st, "mine", root=tmp_path)
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("keep me")
    with pytest.raises(FieldError, match="holds other files") as err:
        save_design(session, st, "foreign", root=tmp_path)
    assert err.value.field == "folder"
    assert sorted(p.name for p in foreign.iterdir()) == ["notes.txt"]


@pytest.mark.parametrize(
    ("folder", "words"),
    [
        ("", "name a folder"),
        ("no/such/parent/x", "does not exist"),
        (3, "name a folder"),
        ("/tmp/x", "not an absolute path"),
        ("~/x", "not an absolute path"),
        ("../x", "outside the save root"),
        ("a/../../x", "outside the save root"),
        (".", "the save root"),
        ("a/..", "the save root"),
        ("x\0y", "not a usable folder name"),
    ],
)
def test_save_refuses_bad_folders_before_writing(tmp_path, folder, words):
    root = tmp_path / "root"
    root.mkdir()
    with pytest.raises(FieldError, match=words) as err:
        check_folder(folder, root)
    assert err.value.field == "folder"
    assert list(tmp_path.iterdir()) == [root] and list(root.iterdir()) == []


def test_save_folder_through_a_symlink_out_of_the_root_is_refused(tmp_path):
    root, outside = tmp_path / "root", tmp_path / "outside"
    root.mkdir()
    outside.mkdir()
    (root / "link").symlink_to(outside, target_is_directory=True)
    (root / "inner").mkdir()
    (root / "back").symlink_to(root / "inner", target_is_directory=True)
    with pytest.raises(FieldError, match="outside the save root"):
        check_folder("link/x", root)
    assert check_folder("back/x", root) == (root / "inner" / "x").resolve()  # stays inside
    assert check_folder("designs/../kp26", root) == (root / "kp26").resolve()
    assert list(outside.iterdir()) == []


def test_cli_rejects_bad_options_before_serving(tmp_path, capsys):
    assert cli.main(["design", "--port", "70000", "--no-browser"]) == 2
    assert "--port 70000" in capsys.readouterr().err
    assert cli.main(["design", "--warm-up", "-1", "--no-browser"]) == 2
    assert "--warm-up -1: must be in 0..20" in capsys.readouterr().err
    bad = tmp_path / "bad.toml"
    bad.write_text("[study]\nname = 'x'\n")
    assert cli.main(["design", "--study", str(bad), "--no-browser", "--port", "0"]) == 2
    assert "no [[scenarios]]" in capsys.readouterr().err
    assert cli.main(["design", "--study", str(tmp_path / "none.toml"), "--no-browser"]) == 2
    assert "does not exist" in capsys.readouterr().err
    missing = tmp_path / "no_such_root"
    assert cli.main(["design", "--save-root", str(missing), "--no-browser", "--port", "0"]) == 2
    assert f"--save-root {missing}: does not exist (name an existing folder)" in (
        capsys.readouterr().err
    )
    assert cli.main(["design", "--save-root", str(bad), "--no-browser", "--port", "0"]) == 2
    assert f"--save-root {bad}: is not a folder" in capsys.readouterr().err
    assert not missing.exists()
