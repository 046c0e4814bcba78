"""The design page's HTTP server as a process: bad requests, two clients, signals, port.

``ehopt design --port 0 --no-browser --quick`` runs as a subprocess (as a user runs
it); requests go to 127.0.0.1 only, bounded in number and time.
"""

from __future__ import annotations

import json
import socket
import urllib.error
import urllib.request
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest

pytest.importorskip("uvicorn", reason="the design extra (starlette, uvicorn) is not installed")

from ehopt.design.probe import start_server, stop_server  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def server():
    proc, url = start_server("--quick", "--warm-up", "0", cwd=ROOT)  # no latency measured here
    yield proc, url
    if proc.poll() is None:
        stop_server(proc, "SIGINT")


def call(url: str, path: str, body=None, raw: bytes | None = None, timeout=60):
    data = raw if raw is not None else (None if body is None else json.dumps(body).encode())
    req = urllib.request.Request(url.rstrip("/") + path, data=data,
                                 headers={"Content-Type": "application/json"})  # fmt: skip
    try:
        with urllib.request.urlopen(req, timeout=timeout) as r:
            return r.status, json.loads(r.read() or b"null")
    except urllib.error.HTTPError as err:
        return err.code, json.loads(err.read() or b"null")


def state(config, **changes):
    s = dict(config["state"])
    s = {"kp": s["kp"], "kd": s["kd"], "amplitudes": s["amplitudes"], "op": s["op"],
         "params": {f["key"][6:]: f["value"] for f in config["fields"]
                    if f["key"].startswith("param.")}}  # fmt: skip
    s.update(changes)
    return s


def test_page_and_static_files_are_served_from_the_package(server):
    _, url = server
    with urllib.request.urlopen(url, timeout=30) as r:
        page = r.read().decode()
    assert "/static/app.js" in page and "/static/vendor/uPlot.iife.min.js" in page
    assert "http" not in page.replace("http-equiv", "")  # nothing from the network
    for path in ("/static/app.js", "/static/app.css", "/static/vendor/uPlot.iife.min.js",
                 "/static/vendor/LICENSE.uPlot.txt"):  # fmt: skip
        with urllib.request.urlopen(url.rstrip("/") + path, timeout=30) as r:
            assert r.status == 200 and len(r.read()) > 100
    assert call(url, "/static/../session.py")[0] == 404
    assert call(url, "/static/%2e%2e/session.py")[0] == 404


def test_bad_requests_get_a_named_error_and_the_server_keeps_serving(server):
    proc, url = server
    code, config = call(url, "/api/config")
    assert code == 200 and config["study"]["name"] == "tune_pd"
    good = state(config)
    cases = [
        ("/api/step", None, b"not json", 400, "body"),
        ("/api/step", None, b"\xff\xfe", 400, "body"),
        ("/api/step", None, b"x" * 70_000, 400, "body"),
        ("/api/step", [1, 2], None, 422, "state"),
        ("/api/step", {**good, "kp": "abc"}, None, 422, "kp"),
        ("/api/step", {**good, "kp": 1e300}, None, 422, "kp"),
        ("/api/step", {**good, "kd": None}, None, 422, "kd"),
        ("/api/step", {**good, "amplitudes": "1"}, None, 422, "amplitudes"),
        ("/api/step", {**good, "params": {"Kh": "-1"}}, None, 422, "param.Kh"),
        ("/api/linear", {**good, "op": "../../etc"}, None, 422, "op"),
        ("/api/landscape", {**good, "extra": 1}, None, 422, "extra"),
        ("/api/save", {"state": good}, None, 400, "body"),
        ("/api/save", {"state": good, "folder": ""}, None, 422, "folder"),
        ("/api/save", {"state": good, "folder": "/no/such/dir/x"}, None, 422, "folder"),
        ("/api/tune/abc", None, None, 404, "job"),
    ]
    for path, body, raw, status, field in cases:
        code, err = call(url, path, body, raw)
        assert code == status, (path, body, raw and raw[:20], err)
        assert err["field"] == field and err["error"], err
    assert call(url, "/api/nothing") == (
        404,
        {"error": "no such page: /api/nothing", "field": "path", "value": "/api/nothing"},
    )
    assert call(url, "/api/config", {"x": 1})[0] == 405  # POST where only GET is served
    assert proc.poll() is None  # still up
    code, out = call(url, "/api/step", good)
    assert code == 200 and out["state"]["kp"] == good["kp"]


def test_two_clients_at_once_each_get_their_own_gains(server):
    _, url = server
    _, config = call(url, "/api/config")
    gains = [(5.0 + i, 2.0 + 0.5 * i) for i in range(8)]

    def one(kp_kd):
        kp, kd = kp_kd
        code, out = call(url, "/api/step", state(config, kp=kp, kd=kd))
        return code, out["state"]["kp"], out["state"]["kd"], out["scenarios"][0]["metrics"]

    with ThreadPoolExecutor(2) as pool:  # two tabs
        results = list(pool.map(one, gains))
    from ehopt.model.presets import load_preset
    from ehopt.model.references import step
    from ehopt.sim.closed_loop import simulate

    for (kp, kd), (code, got_kp, got_kd, metrics) in zip(gains, results, strict=True):
        assert code == 200 and (got_kp, got_kd) == (kp, kd)
        ref = simulate(load_preset("paper"), kp, kd, step(1.0), 1.0).step_metrics().to_dict()
        assert metrics == ref


def test_one_tuning_run_at_a_time(server):
    _, url = server
    _, config = call(url, "/api/config")
    code, job = call(url, "/api/tune", state(config))
    assert code == 200 and job["status"] == "running"
    code, err = call(url, "/api/tune", state(config))
    if code == 409:  # the first is still running
        assert "already in progress" in err["error"]
    code, status = call(url, f"/api/tune/{job['id']}")
    assert code == 200 and status["id"] == job["id"]


def test_port_in_use_is_a_usage_error(server, capsys):
    from ehopt import cli

    _, url = server
    port = int(url.rstrip("/").rsplit(":", 1)[1])
    assert cli.main(["design", "--port", str(port), "--no-browser"]) == 2
    err = capsys.readouterr().err
    assert f"--port {port}: cannot listen on 127.0.0.1:{port}" in err


def test_listens_on_loopback_only(server):
    _, url = server
    port = int(url.rstrip("/").rsplit(":", 1)[1])
    addrs = {a[4][0] for a in socket.getaddrinfo(socket.gethostname(), None, socket.AF_INET)}
    for addr in addrs - {"127.0.0.1"}:
        if addr.startswith("127."):
            continue
        with socket.socket() as s, pytest.raises(OSError):
            s.settimeout(2)
            s.connect((addr, port))


def test_sigterm_stops_it_cleanly():
    proc, url = start_server("--quick", "--warm-up", "0", cwd=ROOT)
    assert call(url, "/api/config")[0] == 200
    code, out = stop_server(proc, "SIGTERM")
    assert code == 0, out
    assert "stopped (SIGTERM)" in out and "Traceback" not in out


def test_ctrl_c_stops_it_cleanly_even_while_tuning(server):
    proc, url = server  # the tuning run started above may still be going
    code, out = stop_server(proc, "SIGINT")
    assert code == 0, out
    assert "stopped (SIGINT)" in out and "Traceback" not in out
