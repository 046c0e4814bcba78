"""The design page in a real browser: Playwright (PyPI) driving Debian's Chromium.

Moving a slider shows the metrics ``ehopt simulate`` prints for those gains; clicking
the landscape moves the gains there; bad input shows an inline message and keeps the
last good state; two tabs work at once; tune from here (``--quick``) moves the
sliders to the NLP's result; save writes a study file; the latency of 20 slider moves
is measured (a generous bound only: the machine is shared) and written with a
screenshot into the test's folder (``studies/design_page.py`` writes the committed
``results/design``).
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest

from ehopt import cli
from ehopt.design.probe import (
    chromium_path,
    launch,
    measure_latency,
    move_slider,
    start_server,
    stop_server,
    wait_ready,
)

ROOT = Path(__file__).resolve().parents[1]
sync_api = pytest.importorskip(
    "playwright.sync_api", reason="playwright not installed (pip install playwright)"
)
pytest.importorskip("uvicorn", reason="the design extra (starlette, uvicorn) is not installed")
if chromium_path() is None:
    pytest.skip("Chromium not installed (apt-get install chromium): the design page is untested "
                "in a browser", allow_module_level=True)  # fmt: skip


@pytest.fixture(scope="module")
def save_root(tmp_path_factory):
    return tmp_path_factory.mktemp("save_root")


@pytest.fixture(scope="module")
def server(save_root):
    proc, url = start_server("--quick", "--save-root", str(save_root), cwd=ROOT)
    yield url
    code, out = stop_server(proc, "SIGINT")
    assert code == 0 and "Traceback" not in out, out


@pytest.fixture(scope="module")
def browser(server):
    with sync_api.sync_playwright() as pw:
        b = launch(pw)
        yield b
        b.close()


@pytest.fixture(scope="module")
def page(browser, server):
    p = browser.new_page(viewport={"width": 1500, "height": 1250})
    errors = []
    p.on("pageerror", lambda e: errors.append(str(e)))
    p.goto(server)
    wait_ready(p)
    yield p
    assert not errors, errors
    p.close()


@pytest.fixture
def simulate_json(capsys, tmp_path):
    """``simulate_json(kp, kd, amplitude, extra=())``: the metrics `ehopt simulate --json` prints.

    The CSV goes into the test's own temporary folder.
    """

    def run(kp: str, kd: str, amplitude: float, extra=()) -> dict:
        code = cli.main(["simulate", "--kp", kp, "--kd", kd, "--amplitude", str(amplitude),
                         "--t-final", "1", "--json", "--out", str(tmp_path / "simulate.csv"),
                         *extra])  # fmt: skip
        assert code == 0
        return json.loads(capsys.readouterr().out)["metrics"]

    return run


def shown(page, i: int, key: str) -> tuple[str, float | None]:
    cell = page.locator(f"#m-{i}-{key}")
    value = cell.get_attribute("data-value")
    return cell.inner_text(), None if value is None else float(value)


def check_metrics_equal_simulate(page, simulate_json) -> None:
    kp, kd = page.locator("#in-kp").input_value(), page.locator("#in-kd").input_value()
    assert page.locator("#metrics").get_attribute("data-kp") == kp
    ts, delay = (page.locator(f"#in-impl\\.{k}").input_value() for k in ("ts", "delay"))
    extra = () if float(ts) == 0 else ("--sample-time", ts, "--delay-samples", delay)
    for i, amp in enumerate((1.0, -0.65)):
        want = simulate_json(kp, kd, amp, extra)
        for key, name, unit in (("rise", "rise_time_s", 1e3), ("overshoot", "overshoot_pct", 1),
                                ("final_error", "final_error_pct", 1),
                                ("settling", "settling_time_s", 1e3)):  # fmt: skip
            text, value = shown(page, i, key)
            assert value == pytest.approx(want[name], rel=1e-12, abs=1e-15), (key, text)
            shown_number = float(re.match(r"-?[\d.e+-]+", text).group())
            assert shown_number == pytest.approx(unit * want[name], rel=6e-4, abs=1e-12), text


def test_slider_move_shows_what_ehopt_simulate_prints(page, simulate_json):
    before = page.locator("#in-kp").input_value()
    move_slider(page, "kp", 3, "ArrowLeft")
    assert page.locator("#in-kp").input_value() != before
    check_metrics_equal_simulate(page, simulate_json)
    move_slider(page, "kd", 40, "ArrowLeft")  # less damping: overshoot
    check_metrics_equal_simulate(page, simulate_json)
    text, value = shown(page, 0, "overshoot")
    assert value > 0.01 and page.locator("#m-0-overshoot").get_attribute("class") == "bad"


def test_sample_time_and_delay_show_the_sampled_loop(page, simulate_json):
    # TS_CHOICES: End jumps from 0 to 10 ms, three steps down are 5, 2, 1 ms (the way up
    # from 0 would simulate the 0.1 to 0.5 ms loops on the way: ten times the samples)
    drawn = page.evaluate("window.ehoptDesign.drawn()")
    move_slider(page, "impl.ts", 1, "End")
    move_slider(page, "impl.ts", 3, "ArrowLeft")
    move_slider(page, "impl.delay", 1)
    assert page.locator("#in-impl\\.ts").input_value() == "0.001"
    assert page.locator("#in-impl\\.delay").input_value() == "1"
    assert page.evaluate("window.ehoptDesign.drawn()") >= drawn + 2
    assert "sampled at 1000 Hz" in page.locator("#status").inner_text()
    check_metrics_equal_simulate(page, simulate_json)
    field = page.locator("#in-impl\\.ts")
    field.fill("0.0003")
    field.press("Enter")
    page.wait_for_function("document.getElementById('msg-impl.ts').textContent.length > 0")
    assert "choose one of" in page.locator("#msg-impl\\.ts").inner_text()
    move_slider(page, "impl.delay", 1, "ArrowLeft")
    move_slider(page, "impl.ts", 1, "Home")  # back to the analog loop
    assert page.locator("#in-impl\\.ts").input_value() == "0"
    check_metrics_equal_simulate(page, simulate_json)


def test_root_locus_and_bode_follow_the_gains_and_the_operating_point(page):
    from ehopt.linear.linearization import loop_margins
    from ehopt.linear.rotary.operating_points import load_operating_points
    from ehopt.model.presets import load_preset

    for op in ("slew_30", "rest"):
        page.locator("#op").select_option(op)
        move_slider(page, "kd", 2, "ArrowRight")
        kp, kd = (float(page.locator(f"#in-{k}").input_value()) for k in ("kp", "kd"))
        want = loop_margins(load_preset("paper"), kp, kd, load_operating_points()[op])
        page.wait_for_function(
            "([op, kd]) => { const s = window.ehoptDesign.S; return s.linear && "
            "s.linear.operating_point.startsWith(op + ':') && s.linear.locus.kd === kd; }",
            arg=[op, kd],
            timeout=30_000,
        )
        pm = float(page.locator("#margins").get_attribute("data-pm"))
        assert pm == pytest.approx(want.phase_margin_deg, rel=1e-9)
        assert f"PM {want.phase_margin_deg:.3g}" in page.locator("#margins").inner_text()


def test_clicking_the_landscape_moves_the_gains_there(page, simulate_json):
    drawn = page.evaluate("window.ehoptDesign.drawn()")
    at = page.evaluate("window.ehoptDesign.landscapePoint(10, 7)")
    page.mouse.click(at["x"], at["y"])
    page.wait_for_function(f"window.ehoptDesign.drawn() > {drawn}")
    kp, kd = (float(page.locator(f"#in-{k}").input_value()) for k in ("kp", "kd"))
    assert kp == pytest.approx(10, rel=0.02) and kd == pytest.approx(7, rel=0.02)
    check_metrics_equal_simulate(page, simulate_json)
    assert "saved" in page.locator("#land-status").inner_text()


def test_bad_input_shows_a_message_and_keeps_the_last_good_state(page):
    kp_good = page.locator("#metrics").get_attribute("data-kp")
    rise_good = shown(page, 0, "rise")[1]
    for text, words in (("abc", "Kp = 'abc' is not a number"),
                        ("1e6", "Kp = 1e+06 is out of range [0.05, 100]")):  # fmt: skip
        field = page.locator("#in-kp")
        field.fill(text)
        field.press("Enter")
        page.wait_for_function(
            "w => document.getElementById('msg-kp').textContent.includes(w)",
            arg=words,
            timeout=30_000,
        )
        assert words in page.locator("#msg-kp").inner_text()
        assert "invalid" in field.get_attribute("class")
        assert page.locator("#metrics").get_attribute("data-kp") == kp_good
        assert shown(page, 0, "rise")[1] == rise_good
    tc = page.locator("#in-param\\.Tc")
    tc.fill("-3")
    tc.press("Enter")
    page.wait_for_function("document.getElementById('msg-param.Tc').textContent.length > 0")
    assert "Tc = -3 is out of range" in page.locator("#msg-param\\.Tc").inner_text()
    # fixing the fields clears the messages and moves on
    tc.fill("0.225")
    tc.press("Enter")
    drawn = page.evaluate("window.ehoptDesign.drawn()")
    page.locator("#in-kp").fill("20")
    page.locator("#in-kp").press("Enter")
    page.wait_for_function(f"window.ehoptDesign.drawn() > {drawn}")
    page.wait_for_function("document.getElementById('msg-kp').textContent === ''")
    assert page.locator("#metrics").get_attribute("data-kp") == "20"


def test_two_tabs_at_once(browser, server, page, simulate_json):
    other = browser.new_page(viewport={"width": 1300, "height": 1000})
    try:
        other.goto(server)
        wait_ready(other)
        move_slider(other, "kd", 30, "ArrowRight")
        move_slider(page, "kp", 5, "ArrowRight")
        assert other.locator("#in-kd").input_value() != page.locator("#in-kd").input_value()
        check_metrics_equal_simulate(other, simulate_json)
        check_metrics_equal_simulate(page, simulate_json)
    finally:
        other.close()


def test_tune_from_here_moves_the_sliders_to_the_result(page, simulate_json):
    page.locator("#in-kp").fill("3")  # the study's own starting gains
    page.locator("#in-kp").press("Enter")
    page.locator("#in-kd").fill("3.5")
    page.locator("#in-kd").press("Enter")  # sent while the Kp change may still be computing
    page.wait_for_function("document.getElementById('metrics').dataset.kd === '3.5'")
    assert page.locator("#metrics").get_attribute("data-kp") == "3"
    page.locator("#tune").click()
    page.wait_for_function(
        "['done', 'failed'].includes(document.getElementById('tune').dataset.status)",
        timeout=400_000,
    )
    log = page.locator("#tune-log").inner_text()
    message = page.locator("#msg-tune").inner_text()
    assert "warm start at Kp = 3, Kd = 3.5 (quick settings)" in log
    assert "stage 1/2" in log
    assert page.locator("#tune").get_attribute("data-status") == "done", message
    m = re.search(r"Kp = ([\d.e+-]+), Kd = ([\d.e+-]+)", message)
    page.wait_for_function(f"document.getElementById('metrics').dataset.kp === '{m.group(1)}'")
    assert page.locator("#in-kp").input_value() == m.group(1)
    assert page.locator("#in-kd").input_value() == m.group(2)
    check_metrics_equal_simulate(page, simulate_json)


def test_save_writes_a_study_file_for_the_gains(page, save_root):
    from ehopt.tuning.study_file import load_study

    assert str(save_root.resolve()) in page.locator("#save-root").inner_text()
    page.locator("#folder").fill("designs_saved")  # relative to the save root
    page.locator("#save").click()
    page.wait_for_function("document.getElementById('save-note').textContent.startsWith('wrote')",
                           timeout=300_000)  # fmt: skip
    study = load_study(save_root / "designs_saved" / "study.toml")
    assert study.options.kp_initial == float(page.locator("#in-kp").input_value())
    assert (save_root / "designs_saved" / "report.html").is_file()
    for folder, words in (("", "name a folder"), (str(save_root / "abs"), "not an absolute"),
                          ("../escaped", "outside the save root")):  # fmt: skip
        page.locator("#folder").fill(folder)
        page.evaluate("document.getElementById('msg-folder').textContent = ''")
        page.locator("#save").click()
        page.wait_for_function("document.getElementById('msg-folder').textContent.length > 0")
        assert words in page.locator("#msg-folder").inner_text()
    assert sorted(p.name for p in save_root.iterdir()) == ["designs_saved"]
    assert not (save_root.parent / "escaped").exists()


def test_latency_of_slider_moves_and_a_screenshot(page, tmp_path):
    page.locator("#in-kp").fill("26.18")
    page.locator("#in-kp").press("Enter")
    page.locator("#in-kd").fill("16.96")
    page.locator("#in-kd").press("Enter")
    page.wait_for_function("document.getElementById('metrics').dataset.kd === '16.96'")
    lat = measure_latency(page, moves=20)
    assert len(lat["latency_ms"]) == 20
    # not the 150 ms target (a shared machine): a bound that only a broken page misses
    assert lat["p95_ms"] < 3000, lat
    (tmp_path / "latency.json").write_text(json.dumps(lat, indent=2))
    page.screenshot(path=str(tmp_path / "screenshot.png"), full_page=True)
    assert (tmp_path / "screenshot.png").stat().st_size > 50_000


@pytest.mark.committed
@pytest.mark.parametrize("folder", ["design", "design_cylinder"])
def test_committed_latency_record_is_from_the_page(folder):
    path = ROOT / "results" / folder / "latency.json"
    rec = json.loads(path.read_text())
    assert rec["moves"] == len(rec["latency_ms"]) >= 20
    assert rec["p95_ms"] == pytest.approx(np.percentile(rec["latency_ms"], 95), abs=0.01)
    assert rec["meets_target"] == (rec["p95_ms"] <= rec["target_p95_ms"] == 150)
    assert (ROOT / "results" / folder / "screenshot.png").stat().st_size > 50_000


# ---------------------------------------------------------------------------- the cylinder
# The same browser, a second server on the cylinder's study (``ehopt design --study
# studies/tune_pd_cylinder.toml``): positions in mm, chamber pressures, its overrides.

CYLINDER_STUDY = ROOT / "studies" / "tune_pd_cylinder.toml"


@pytest.fixture(scope="module")
def cylinder_server(save_root):
    proc, url = start_server("--quick", "--study", str(CYLINDER_STUDY), "--save-root",
                             str(save_root), cwd=ROOT)  # fmt: skip
    yield url
    code, out = stop_server(proc, "SIGINT")
    assert code == 0 and "Traceback" not in out, out


@pytest.fixture(scope="module")
def cylinder_page(browser, cylinder_server):
    p = browser.new_page(viewport={"width": 1500, "height": 1400})
    errors = []
    p.on("pageerror", lambda e: errors.append(str(e)))
    p.goto(cylinder_server)
    wait_ready(p)
    yield p
    assert not errors, errors
    p.close()


def check_cylinder_metrics(page, capsys, tmp_path) -> None:
    """The page's metrics are what ``ehopt simulate --preset cylinder`` prints."""
    kp, kd = page.locator("#in-kp").input_value(), page.locator("#in-kd").input_value()
    assert page.locator("#metrics").get_attribute("data-kp") == kp
    for i, amp in enumerate((0.05, -0.05)):
        code = cli.main(["simulate", "--preset", "cylinder", "--kp", kp, "--kd", kd,
                         "--amplitude", str(amp), "--t-final", "1", "--json",
                         "--out", str(tmp_path / "simulate.csv")])  # fmt: skip
        assert code == 0
        want = json.loads(capsys.readouterr().out)["metrics"]
        for key, name in (("rise", "rise_time_s"), ("overshoot", "overshoot_pct"),
                          ("final_error", "final_error_pct")):  # fmt: skip
            assert shown(page, i, key)[1] == pytest.approx(want[name], rel=1e-12, abs=1e-15)


def test_cylinder_page_shows_mm_pressures_and_its_own_overrides(cylinder_page, capsys, tmp_path):
    page = cylinder_page
    assert page.locator("#m-0-amp").inner_text() == "50 mm"
    assert page.locator("#m-1-amp").inner_text() == "-50 mm"
    assert page.locator("#in-amp\\.0").input_value() == "50"
    label = "window.ehoptDesign.S.charts[{!r}].axes[1].label"  # drawn on the canvas
    assert page.evaluate(label.format("step0")) == "x [mm]"
    assert page.evaluate(label.format("states")) == "p_A, p_B [bar]"
    assert "piston position" in page.locator("#step-chart-0").inner_text()
    for name in ("m", "Fc", "Kh"):
        assert page.locator(f"#in-param\\.{name}").count() == 1
    assert page.locator("#in-param\\.Tc").count() == 0
    options = page.locator("#op option").all_inner_texts()
    assert options[0] == "rest_mid" and "slew_in" in options
    assert "saved" in page.locator("#land-status").inner_text()
    # the pressures drawn are in bar: p_A at rest between tank and supply (1 .. 140 bar)
    p_a0 = page.evaluate("window.ehoptDesign.S.charts.states.data[1][0]")
    assert 1.0 < p_a0 < 140.0
    move_slider(page, "kp", 3, "ArrowLeft")
    check_cylinder_metrics(page, capsys, tmp_path)
    kh = page.locator("#in-param\\.Kh")
    kh.fill("1e3")
    kh.press("Enter")
    page.wait_for_function("document.getElementById('msg-param.Kh').textContent.length > 0")
    assert "Kh = 1000 is out of range" in page.locator("#msg-param\\.Kh").inner_text()
    kh.fill("1.4e9")
    kh.press("Enter")
    page.wait_for_function("document.getElementById('msg-param.Kh').textContent === ''")
    page.locator("#op").select_option("slew_out")
    page.wait_for_function("window.ehoptDesign.S.linear && "
                           "window.ehoptDesign.S.linear.operating_point.startsWith('slew_out:')",
                           timeout=30_000)  # fmt: skip
    assert "PM" in page.locator("#margins").inner_text()


def test_cylinder_latency_of_slider_moves(cylinder_page, tmp_path):
    lat = measure_latency(cylinder_page, moves=20)
    assert len(lat["latency_ms"]) == 20
    # not the 150 ms target (a shared machine): a bound that only a broken page misses
    assert lat["p95_ms"] < 3000, lat
    (tmp_path / "latency_cylinder.json").write_text(json.dumps(lat, indent=2))
    print(f"cylinder page: p50 {lat['p50_ms']:.1f} ms, p95 {lat['p95_ms']:.1f} ms, "
          f"max {lat['max_ms']:.1f} ms over {lat['moves']} Kp moves")  # fmt: skip
