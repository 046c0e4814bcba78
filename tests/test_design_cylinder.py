"""The design page on the differential cylinder: session and API, through the family.

``ehopt design --study studies/tune_pd_cylinder.toml`` serves the cylinder: its
config names the family and its display units (positions in mm, chamber pressures in
bar), a step returns the piston position in mm and both chamber pressures, the
overrides are the family's own (`Family.page_overrides`) and a bad one answers 422
naming the field; the linear view, the limit of each direction, the landscape and the
save are the library's. The requests go through the page's ASGI app in this process
(no server process: ``test_design_server.py`` and the browser test run those); the
cylinder page in a browser and its latency are in ``test_design_browser.py``. The last
test puts ``studies/custom_servo.py``'s drive, which declares nothing for the page, on it.
"""

from __future__ import annotations

import asyncio
import dataclasses
import json
import math
import re
import time
from pathlib import Path

import numpy as np
import pytest

from ehopt import cli
from ehopt.design import views
from ehopt.design.inputs import FieldError
from ehopt.design.save import save_design
from ehopt.design.session import DesignSession
from ehopt.io import read_summary
from ehopt.linear.family_linear import family_margins
from ehopt.linear.loop import rest_margins
from ehopt.model.families import CYLINDER
from ehopt.model.families.cylinder import CylinderParams
from ehopt.model.family import PageOverride
from ehopt.model.references import step
from ehopt.sim.closed_loop import simulate
from ehopt.tuning.study_file import load_study

ROOT = Path(__file__).resolve().parents[1]
STUDY = ROOT / "studies" / "tune_pd_cylinder.toml"
TUNE = ROOT / "results" / "tune_pd_cylinder"
PORT = 8765  # the app's own port: the Host and Origin it accepts (no socket is opened)


@pytest.fixture(scope="module")
def session():
    s = DesignSession(load_study(STUDY), quick=True, tune_results=TUNE)
    yield s
    s.close()


def body(session, **changes):
    """The page's request body of the initial state (steps as the fields show them, mm)."""
    f = session.fields
    out = {
        "kp": str(f["kp"].value),
        "kd": str(f["kd"].value),
        "amplitudes": [str(f[f"amp.{i}"].value) for i in range(len(session.specs))],
        "params": {k[6:]: str(v.value) for k, v in f.items() if k.startswith("param.")},
        "op": session.op_names[0],
    }
    for key, value in changes.items():
        if key.startswith("param_"):
            out["params"][key[6:]] = value
        elif key[:3] == "amp" and key[3:].isdigit():
            out["amplitudes"][int(key[3:])] = value
        else:
            out[key] = value
    return out


def asgi(app, method: str, path: str, payload=None) -> tuple[int, dict]:
    """One request through the ASGI app (Host and Content-Type as the page sends them)."""
    raw = b"" if payload is None else json.dumps(payload).encode()
    sent = []

    async def receive():
        return {"type": "http.request", "body": raw, "more_body": False}

    async def send(message):
        sent.append(message)

    scope = {
        "type": "http", "asgi": {"version": "3.0"}, "http_version": "1.1", "method": method,
        "scheme": "http", "path": path, "raw_path": path.encode(), "query_string": b"",
        "root_path": "", "client": ("127.0.0.1", 50000), "server": ("127.0.0.1", PORT),
        "headers": [(b"host", f"127.0.0.1:{PORT}".encode()),
                    (b"content-type", b"application/json")],
    }  # fmt: skip
    asyncio.run(app(scope, receive, send))
    status = next(m["status"] for m in sent if m["type"] == "http.response.start")
    text = b"".join(m.get("body", b"") for m in sent if m["type"] == "http.response.body")
    return status, json.loads(text)


@pytest.fixture(scope="module")
def app(session, tmp_path_factory):
    pytest.importorskip("starlette", reason="the design extra (starlette) is not installed")
    from ehopt.design.server import create_app

    return create_app(session, port=PORT, save_root=tmp_path_factory.mktemp("save_root"))


def test_config_names_the_family_its_units_and_its_overrides(app, session):
    status, cfg = asgi(app, "GET", "/api/config")
    assert status == 200
    fam = cfg["family"]
    assert fam["name"] == "cylinder" and fam["title"] == CYLINDER.title
    assert fam["origin"] == session.nominal.x0 == 0.15
    assert fam["position"] == {"name": "x", "unit": "mm", "factor": 1e3,
                               "description": "piston position"}  # fmt: skip
    assert [(q["name"], q["unit"], q["factor"]) for q in fam["states"]] == [
        ("p_A", "bar", 1e-5), ("p_B", "bar", 1e-5)]  # fmt: skip
    fields = {f["key"]: f for f in cfg["fields"]}
    # the steps in mm, inside the stroke from x0 = 150 mm of 300 mm
    assert [(fields[f"amp.{i}"]["value"], fields[f"amp.{i}"]["unit"]) for i in (0, 1)] == [
        (50.0, "mm"), (-50.0, "mm")]  # fmt: skip
    assert fields["amp.0"]["factor"] == 1e3 and -150 <= fields["amp.0"]["lo"] < 0
    # the overrides are the family's declaration, with the table's units
    offered = [k[6:] for k in fields if k.startswith("param.")]
    assert offered == [ov.name for ov in CYLINDER.overrides()]
    assert {"m", "Fc", "Kh"} <= set(offered)
    for name in offered:
        assert fields[f"param.{name}"]["unit"] == CylinderParams.unit(name)
        assert fields[f"param.{name}"]["value"] == getattr(session.nominal, name)
    ops = list(CYLINDER.operating_points(session.nominal))
    assert [o["name"] for o in cfg["operating_points"]] == ops
    assert cfg["state"]["op"] == "rest_mid" and cfg["state"]["amplitudes"] == [0.05, -0.05]
    # the page starts at the saved NLP optimum and marks the deployable design
    saved = read_summary(TUNE)
    assert cfg["markers"]["nlp"]["kp"] == saved["pd"]["kp"]
    assert cfg["markers"]["deployable"]["kd"] == saved["deployable"]["kd"]


def test_step_returns_mm_and_both_chamber_pressures(app, session, capsys, tmp_path):
    status, out = asgi(app, "POST", "/api/step", body(session, kp="30", kd="0.01"))
    assert status == 200
    x0 = session.nominal.x0
    for block, amp in zip(out["scenarios"], (0.05, -0.05), strict=True):
        ref = simulate(session.nominal, 30.0, 0.01, step(amp), block["t_final"], dt=views.DT)
        assert block["metrics"] == ref.step_metrics().to_dict()
        assert block["amplitude"] == amp and block["bound"] == pytest.approx(1e3 * (x0 + amp))
        x_mm = views.unpacked(block["x"])
        np.testing.assert_allclose(x_mm, 1e3 * ref.position, rtol=1e-6)  # float32 on the wire
        for i, name in ((2, "p_A"), (3, "p_B")):  # absolute chamber pressures [bar]
            np.testing.assert_allclose(views.unpacked(block["states"][name]),
                                       1e-5 * ref.x[:, i], rtol=1e-6)  # fmt: skip
        assert block["u_max"] == session.nominal.u_max
    x_out, x_in = (views.unpacked(b["x"]) for b in out["scenarios"])
    assert x_out[0] == x_in[0] == pytest.approx(150.0)  # both from x0 = 150 mm
    assert x_out[-1] == pytest.approx(200.0, abs=0.5) and x_in[-1] == pytest.approx(100.0, abs=0.5)
    # extend and retract differ (the differential cylinder's asymmetry)
    rise = [b["metrics"]["rise_time_s"] for b in out["scenarios"]]
    assert abs(rise[0] - rise[1]) > 0.1 * min(rise)
    # what `ehopt simulate` prints for the cylinder's retract step
    code = cli.main(["simulate", "--preset", "cylinder", "--kp", "30", "--kd", "0.01",
                     "--amplitude", "-0.05", "--t-final", "1", "--json",
                     "--out", str(tmp_path / "run.csv")])  # fmt: skip
    printed = json.loads(capsys.readouterr().out)
    assert code == 0 and printed["metrics"] == out["scenarios"][1]["metrics"]


def test_sampled_delayed_controller_is_the_sampled_simulation(session):
    st = session.parse(body(session, kp="30", kd="0.01", impl={"ts": "0.002", "delay": "1"}))
    out = session.step(st)
    assert "sampled at 500 Hz" in out["implementation"]
    block = out["scenarios"][1]  # the retract step
    ref = simulate(session.nominal, 30.0, 0.01, step(-0.05), 1.0, dt=views.DT,
                   implementation=st.implementation)  # fmt: skip
    assert block["metrics"] == ref.step_metrics().to_dict()
    np.testing.assert_allclose(views.unpacked(block["x"]), 1e3 * ref.position, rtol=1e-6)


@pytest.mark.parametrize(
    ("changes", "field", "words"),
    [
        ({"param_Kh": "1e3"}, "param.Kh", "Kh = 1000 is out of range [1e+07, 3e+09]"),
        ({"param_Kh": "-1.4e9"}, "param.Kh", "Kh = -1.4e+09 is out of range"),
        ({"param_Kh": "stiff"}, "param.Kh", "Kh = 'stiff' is not a number"),
        ({"param_Kh": "inf"}, "param.Kh", "Kh = 'inf' is not a finite number"),
        ({"param_Kh": None}, "param.Kh", "Kh = None is not a number"),
        ({"param_m": "0"}, "param.m", "m = 0 is out of range"),
        ({"param_A_A": "1e-3"}, "param.A_A", "cannot be set here; the page overrides m, Fc, Kh"),
        ({"amp0": "160"}, "amp.0", "step extend_50mm = 160 is out of range [-140, 140]"),
        ({"amp1": "0.5"}, "amp.1", "|A| must be >= 1 mm"),
        ({"op": "rest"}, "op", "operating point 'rest' is not one of rest_mid"),
    ],
)
def test_bad_values_answer_422_naming_the_field(app, session, changes, field, words):
    status, err = asgi(app, "POST", "/api/step", body(session, **changes))
    assert status == 422, err
    assert err["field"] == field and words in err["error"], err


def test_overrides_reach_every_scenario_and_the_linear_loop(session):
    st = session.parse(body(session, param_Kh="7e8", param_m="40", param_Fc="100"))
    assert dict(st.overrides) == {"m": 40.0, "Kh": 7e8}  # Fc is the study's value
    for sc in session.scenarios(st):
        assert (sc.params.Kh, sc.params.m) == (7e8, 40.0)
        assert sc.params.provenance["Kh"].kind == "user"
    assert session.params(st).Kh == 7e8
    # a softer oil and a heavier load lower the hydraulic resonance the margins see
    stiff = session.linear(session.parse(body(session, kp="30", kd="0.01")))
    soft = session.linear(session.parse(body(session, kp="30", kd="0.01", param_Kh="7e8",
                                             param_m="40")))  # fmt: skip
    assert soft["margins"]["phase_crossover_rad_s"] < stiff["margins"]["phase_crossover_rad_s"]


@pytest.mark.parametrize("op", ["rest_mid", "slew_out"])
def test_linear_view_is_the_familys_at_its_operating_point(app, session, op):
    status, out = asgi(app, "POST", "/api/linear", body(session, kp="30", kd="0.01", op=op))
    assert status == 200 and out["operating_point"].startswith(op + ":")
    ref = family_margins(session.nominal, 30.0, 0.01, op)
    m = out["margins"]
    for key in ("phase_margin_deg", "gain_crossover_rad_s", "phase_crossover_rad_s"):
        assert m[key] == pytest.approx(getattr(ref, key), rel=1e-9)
    assert m["gain_margin_db"] == pytest.approx(ref.gain_margin_db, rel=1e-9)
    poles = np.array(out["poles"][0]) + 1j * np.array(out["poles"][1])
    np.testing.assert_allclose(np.sort_complex(poles), np.sort_complex(  # 7 decimals sent
        np.array(ref.closed_loop_poles)), rtol=1e-9, atol=1e-7)  # fmt: skip
    assert m["stable"] == ref.stable and not out["loop_open"] and out["bode"] is not None
    assert len(out["locus"]["branches"]) == CYLINDER.n_states
    if op == "rest_mid":  # mid-stroke is x0: the loop at rest of `ehopt.linear.loop`
        rest = rest_margins(session.nominal, 30.0, 0.01)
        assert m["phase_margin_deg"] == pytest.approx(rest["phase_margin_deg"], rel=1e-9)


def test_the_limit_of_each_direction_in_mm(session):
    st = session.initial_state()
    results = []
    for sc in session.scenarios(st):
        lim = session.limit(sc, wait=180)
        assert lim["status"] == "ready", lim
        results.append(lim["result"])
    for block, res, amp in zip(session.step(st)["scenarios"], results, (0.05, -0.05),
                               strict=True):  # fmt: skip
        assert block["limit"]["status"] == "ready"
        x = views.unpacked(block["limit"]["x"])
        t = views.unpacked(block["t"])
        np.testing.assert_allclose(x, 1e3 * np.interp(t, res.t, res.position), rtol=1e-6)
        assert x[-1] == pytest.approx(1e3 * (0.15 + amp), abs=0.1)  # held at the target
        assert block["limit"]["rise_time_s"] == res.rise_time_s
        rise = block["metrics"]["rise_time_s"]
        assert block["ratio_to_limit"] == pytest.approx(rise / res.rise_time_s)
        assert block["ratio_to_limit"] >= 1 - 1e-3  # no loop beats the limit
    # the limits differ out and in (the extension has the larger piston area)
    assert not math.isclose(results[0].rise_time_s, results[1].rise_time_s, rel_tol=0.05)


@pytest.mark.committed
def test_landscape_is_the_saved_one_and_computed_under_an_override(session):
    st = session.initial_state()
    out = session.landscape(st)
    assert out["status"] == "ready" and "saved" in out["source"]
    land = read_summary(TUNE)["landscape"]
    # the grid as saved, to the 7 decimals the page sends
    assert out["kp"] == pytest.approx(land["kp"], abs=1e-7)
    assert out["kd"] == pytest.approx(land["kd"], abs=1e-7)
    st2 = session.parse(body(session, param_Fc="300"))
    assert session.landscape(st2)["status"] in ("pending", "ready")
    got = session.worker.wait(("landscape", session.scenarios(st2)), lambda: None, timeout=300)
    assert got["status"] == "ready" and "computed here (4 x 4" in got["source"]
    o = session.study.options  # the tuning study's own grid
    assert got["kp"] == pytest.approx(np.geomspace(o.kp_max / 100, o.kp_max, 4), abs=1e-7)
    assert got["kd"] == pytest.approx(np.geomspace(0.5 * o.kd_max / 100, o.kd_max, 4), abs=1e-7)
    kp, kd = got["kp"][1], got["kd"][0]
    runs = [simulate(sc.params, kp, kd, step(sc.amplitude), sc.t_final).step_metrics()
            for sc in session.scenarios(st2)]  # fmt: skip
    ok = got["rise_ok_s"][0][1]
    feasible = all(m.rose and m.overshoot_pct <= o.certify_overshoot_pct for m in runs)
    assert (ok is not None) == feasible
    if feasible:
        assert ok == pytest.approx(max(m.rise_time_s for m in runs), rel=1e-6)


def test_save_writes_the_cylinders_study_file_and_report(session, tmp_path):
    st = session.parse(body(session, kp="35", kd="0.02", amp0="40", param_m="30",
                            op="slew_in"))  # fmt: skip
    out = save_design(session, st, "cyl", root=tmp_path)
    folder = Path(out["folder"])
    assert {"study.toml", "summary.json", "report.html", "report.md", "step_responses.png",
            "control_signals.png", "root_locus.png", "bode_open_loop.png"} <= set(
        out["files"])  # fmt: skip
    study = load_study(folder / "study.toml")
    assert type(study.base) is CylinderParams and study.base.m == 30.0
    assert [s.amplitude for s in study.scenario_specs] == [0.04, -0.05]
    assert (study.options.kp_initial, study.options.kd_initial) == (35.0, 0.02)
    s = read_summary(folder)
    assert s["overrides"] == {"m": 30.0} and s["operating_point"]["name"] == "slew_in"
    ref = simulate(study.base, 35.0, 0.02, step(0.04), 1.0, dt=views.DT).step_metrics()
    assert s["scenarios"][0]["metrics"]["rise_time_s"] == ref.rise_time_s
    want = family_margins(study.base, 35.0, 0.02, "slew_in")
    assert s["margins"]["phase_margin_deg"] == pytest.approx(want.phase_margin_deg, rel=1e-9)
    md = (folder / "report.md").read_text()
    assert "extend_50mm (+40 mm)" in md and "step [mm]" in md
    assert s["family"]["name"] == "cylinder" and CYLINDER.title in md
    model = md.split("## Model equations", 1)[1].split("\n## ", 1)[0]
    assert "states [x, v, p_A, p_B, s]" in model and "theta" not in model
    assert cli.main(["report", str(folder)]) == 0


def test_a_step_that_leaves_the_stroke_is_a_message_naming_the_time(app, session):
    # a 5 t load without damping, stiff P control, 140 mm out: it overshoots into the end
    changes = {"kp": "100", "kd": "0", "amp0": "140", "param_m": "5000", "param_B": "0"}
    status, err = asgi(app, "POST", "/api/step", body(session, **changes))
    assert status == 422 and err["field"] == "state", err
    assert "leaves its range [0, 0.3] m at t = " in err["error"], err
    status, again = asgi(app, "POST", "/api/step", body(session))  # and it goes on serving
    assert status == 200 and len(again["scenarios"]) == 2


def test_tune_from_here_on_the_cylinder_is_certified():
    """The tuning job warm-started at the study's gains (quick settings, ~20 s): a session
    of its own (a SOLO unit, tests/conftest.py)."""
    s = DesignSession(load_study(STUDY), quick=True)
    try:
        job = s.start_tune(s.initial_state())
        with pytest.raises(RuntimeError, match="already in progress"):
            s.start_tune(s.initial_state())
        while job.status == "running":
            time.sleep(0.2)
        assert job.status == "done", job.message
        assert job.result["certified"], job.result["reasons"]
        lines = "\n".join(job.stream.lines)
        assert "warm start at Kp = 20, Kd = 0.005 (quick settings)" in lines
        assert "certification on the exact plant" in lines
        saved = read_summary(TUNE)["pd"]  # the committed study's optimum, near enough
        assert job.result["kp"] == pytest.approx(saved["kp"], rel=0.05)
        assert job.result["kd"] <= 0.05
    finally:
        s.close()


def test_parse_rejects_what_the_session_cannot_simulate(session):
    with pytest.raises(FieldError, match="list of 2 numbers") as err:
        session.parse(body(session, amplitudes=["50"]))
    assert err.value.field == "amplitudes"


@pytest.mark.committed
def test_the_pages_limit_without_quick_is_the_committed_studys():
    """``ehopt design`` without --quick solves the full limit (coarse grid, then refined:
    `ehopt.limit.radau.refine`), as ``studies/tune_pd.py`` did for the committed
    results (a SOLO unit, tests/conftest.py: ~10 s)."""
    s = DesignSession(load_study(STUDY))
    try:
        sc = s.scenarios(s.initial_state())[0]
        lim = s.limit(sc, wait=300)
        assert lim["status"] == "ready", lim
        saved = read_summary(TUNE)["time_optimal"][0]
        assert saved["name"] == sc.name
        # the same solver on the same grid: floating-point noise between machines only
        assert lim["result"].rise_time_s == pytest.approx(saved["rise_time_s"], rel=1e-6)
    finally:
        s.close()


def test_a_family_that_declares_nothing_for_the_page_gets_the_defaults(monkeypatch):
    """``studies/custom_servo.py``'s drive (written outside the package) on the page: no
    page fields of its own, so the defaults (`default_page_overrides`: its table has no
    physical bounds, so no overrides; `Family.page_amplitude` inside its travel)."""
    import importlib.util
    import sys

    spec = importlib.util.spec_from_file_location("custom_servo_page",
                                                  ROOT / "studies" / "custom_servo.py")  # fmt: skip
    mod = importlib.util.module_from_spec(spec)
    monkeypatch.setitem(sys.modules, spec.name, mod)  # its dataclasses look themselves up
    spec.loader.exec_module(mod)
    params = mod.DriveParams(**mod.VALUES, provenance={n: mod.NOTE for n in mod.VALUES})
    s = DesignSession(mod._study(params), quick=True, study_text='[study]\nname = "drive"\n')
    try:
        cfg = s.config()
        assert cfg["family"]["name"] == "linear_drive" and cfg["family"]["states"] == []
        assert cfg["family"]["position"]["unit"] == "mm"
        keys = [f["key"] for f in cfg["fields"]]
        assert not [k for k in keys if k.startswith("param.")]
        amp = next(f for f in cfg["fields"] if f["key"] == "amp.0")
        assert (amp["lo"], amp["hi"]) == (-250.0, 250.0)  # x0 = 250 mm of a 500 mm travel
        st = s.initial_state()
        for block, sc in zip(s.step(st)["scenarios"], s.scenarios(st), strict=True):
            ref = simulate(params, st.kp, st.kd, step(sc.amplitude), sc.t_final, dt=views.DT)
            assert block["metrics"] == ref.step_metrics().to_dict()
        out = s.linear(st)
        assert out["operating_point"].startswith(s.op_names[0] + ":") and out["margins"]["stable"]
    finally:
        s.close()


@pytest.mark.parametrize(
    ("changes", "words"),
    [
        ({"page_states": (5,)}, "page_states: 5 is no state index of 'cylinder' (0..4)"),
        ({"page_amplitude": (0.1, 0.01)}, "page_amplitude = (0.1, 0.01): needs 0 < least"),
        ({"page_overrides": (PageOverride("Tc"),)}, "'Tc' is not a parameter of CylinderParams"),
        ({"page_overrides": (PageOverride("u_max"),)}, "'u_max' has no bounds"),
    ],
)
def test_a_familys_page_fields_are_checked_when_it_is_built(changes, words):
    try:
        with pytest.raises(ValueError, match=re.escape(words)):
            dataclasses.replace(CYLINDER, **changes)
    finally:
        assert CylinderParams.family is CYLINDER  # refused before the table is linked
    with pytest.raises(ValueError, match="scale = 'cubic'"):
        PageOverride("m", scale="cubic")
