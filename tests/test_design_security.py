"""The design page obeys no other web page: Host, Origin and Content-Type checks, save root.

``ehopt design --port 0 --no-browser --quick --warm-up 0`` runs as a subprocess in a
temporary folder (its save root); raw requests (`http.client`, so any Host, Origin
and Content-Type can be forged) play the attacks another page in the same browser
could make: a DNS-rebinding page (its own Host), a cross-site form or fetch (its
Origin, text/plain bodies) and a save into a folder outside the root. Each is refused
with its status and the server's error shape, and afterwards nothing was written and
no tuning run was started; the page's own requests still succeed.
"""

from __future__ import annotations

import http.client
import json
import os
import socket
import stat
from pathlib import Path

import pytest

pytest.importorskip("uvicorn", reason="the design extra (starlette, uvicorn) is not installed")

from ehopt.design.probe import start_server, stop_server  # noqa: E402

EVIL = "evil.example.com"


@pytest.fixture(scope="module")
def dirs(tmp_path_factory):
    """``root`` (the server's cwd and save root) and ``outside`` (a folder beside it)."""
    base = tmp_path_factory.mktemp("security")
    root, outside = base / "root", base / "outside"
    root.mkdir()
    outside.mkdir()
    (root / "link").symlink_to(outside, target_is_directory=True)  # a way out of the root
    return {"base": base, "root": root, "outside": outside}


@pytest.fixture(scope="module")
def server(dirs):
    proc, url = start_server("--quick", "--warm-up", "0", cwd=dirs["root"])
    port = int(url.rstrip("/").rsplit(":", 1)[1])
    yield proc, port
    if proc.poll() is None:
        # SIGTERM: after a save (time-optimal solves in IPOPT) this server can ignore a
        # SIGINT, a separate issue from the one tested here
        code, out = stop_server(proc, "SIGTERM")
        assert code == 0 and "Traceback" not in out, out


def send(port, method, path, body=None, **headers):
    """One raw request; ``headers`` (``_`` for ``-``; None: left out) default to the page's.

    Returns ``(status, headers with lower-case names, decoded JSON or None)``.
    """
    hdrs = {"Host": f"127.0.0.1:{port}"}
    if body is not None:
        hdrs["Content-Type"] = "application/json"
    hdrs.update({k.replace("_", "-"): v for k, v in headers.items()})
    data = body if body is None or isinstance(body, bytes) else json.dumps(body).encode()
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=300)
    try:
        conn.putrequest(method, path, skip_host=True, skip_accept_encoding=True)
        for name, value in hdrs.items():
            if value is not None:
                conn.putheader(name, value)
        if data is not None:
            conn.putheader("Content-Length", str(len(data)))
        conn.endheaders(data)
        resp = conn.getresponse()
        raw = resp.read()
        got = {k.lower(): v for k, v in resp.getheaders()}
    finally:
        conn.close()
    is_json = got.get("content-type", "").startswith("application/json")
    return resp.status, got, json.loads(raw) if is_json and raw else None


def page_state(port) -> dict:
    code, _, config = send(port, "GET", "/api/config")
    assert code == 200
    s = config["state"]
    return {"kp": s["kp"], "kd": s["kd"], "amplitudes": s["amplitudes"], "op": s["op"],
            "params": {f["key"][6:]: f["value"] for f in config["fields"]
                       if f["key"].startswith("param.")}}  # fmt: skip


def refused(answer, status: int, field: str, value=None) -> None:
    code, headers, err = answer
    assert code == status, answer
    assert set(err) == {"error", "field", "value"} and err["field"] == field and err["error"]
    if value is not None:
        assert err["value"] == value
    assert not any(k.startswith("access-control-") for k in headers), headers


def no_tuning_run(port) -> None:
    """Job ids count from 1: no run was ever started."""
    refused(send(port, "GET", "/api/tune/1"), 404, "job")


def nothing_written(dirs) -> None:
    assert list(dirs["outside"].iterdir()) == []
    assert sorted(p.name for p in dirs["base"].iterdir()) == ["outside", "root"]


def saved_in(root: Path) -> list[str]:
    """What the root holds, less the C source CasADi's jit writes there for a moment
    while the server builds an integrator (`ehopt.sim.fast_path` removes it)."""
    return sorted(p.name for p in root.iterdir() if not p.name.startswith("ehopt_jit_"))


def test_the_attack_as_reported_is_refused(server, dirs):
    _, port = server
    target = str(dirs["outside"] / "stolen")
    body = json.dumps({"state": page_state(port), "folder": target}).encode()
    answer = send(port, "POST", "/api/save", body, Host=EVIL, Origin=f"http://{EVIL}",
                  Content_Type="text/plain")  # fmt: skip
    refused(answer, 403, "Host", EVIL)
    # each check alone refuses it too
    refused(send(port, "POST", "/api/save", body, Origin=f"http://{EVIL}",
                 Content_Type="text/plain"), 403, "Origin", f"http://{EVIL}")  # fmt: skip
    refused(send(port, "POST", "/api/save", body, Content_Type="text/plain"), 415,
            "Content-Type", "text/plain")  # fmt: skip
    refused(send(port, "POST", "/api/save", body), 422, "folder", target)
    nothing_written(dirs)


@pytest.mark.parametrize(
    "host",
    [EVIL, f"{EVIL}:{{port}}", "127.0.0.1", "localhost", "127.0.0.1:1", "127.0.0.2:{port}",
     "localhost.evil.example.com:{port}", "0.0.0.0:{port}", "[::1]:{port}", ""],
)  # fmt: skip
def test_a_foreign_host_is_refused_on_every_route(server, dirs, host):
    _, port = server
    host = host.format(port=port)
    body = {"state": page_state(port), "folder": "rebound"}
    for method, path, data in [
        ("GET", "/api/config", None),
        ("GET", "/", None),
        ("GET", "/static/app.js", None),
        ("GET", "/favicon.ico", None),
        ("GET", "/api/tune/1", None),
        ("GET", "/no/such/page", None),
        ("HEAD", "/", None),
        ("POST", "/api/save", body),
        ("POST", "/api/tune", body["state"]),
        ("POST", "/api/step", body["state"]),
    ]:
        code, headers, err = send(port, method, path, data, Host=host)
        assert code == 403, (method, path, host, code)
        if method != "HEAD":
            assert err["field"] == "Host" and err["value"] == host, err
        assert not any(k.startswith("access-control-") for k in headers)
    nothing_written(dirs)
    assert not (dirs["root"] / "rebound").exists()
    no_tuning_run(port)


def test_a_request_without_a_host_is_refused(server):
    _, port = server
    with socket.create_connection(("127.0.0.1", port), timeout=60) as sock:
        sock.sendall(b"GET /api/config HTTP/1.0\r\n\r\n")  # HTTP/1.0 may leave Host out
        raw = b""
        while chunk := sock.recv(65536):
            raw += chunk
    head, _, body = raw.partition(b"\r\n\r\n")
    assert head.split()[1] == b"403", raw[:200]
    assert json.loads(body)["field"] == "Host"


@pytest.mark.parametrize(
    "origin",
    [f"http://{EVIL}", "null", "http://127.0.0.1:1", "https://127.0.0.1:{port}",
     "http://127.0.0.1", "http://localhost", f"http://{EVIL}:{{port}}"],
)  # fmt: skip
def test_a_post_from_another_origin_is_refused(server, dirs, origin):
    _, port = server
    origin = origin.format(port=port)
    st = page_state(port)
    for path, body in [("/api/save", {"state": st, "folder": "crossed"}), ("/api/tune", st),
                       ("/api/step", st), ("/api/linear", st), ("/api/landscape", st)]:  # fmt: skip
        refused(send(port, "POST", path, body, Origin=origin), 403, "Origin", origin)
    nothing_written(dirs)
    assert not (dirs["root"] / "crossed").exists()
    no_tuning_run(port)


@pytest.mark.parametrize(
    "content_type",
    ["text/plain", "text/plain;charset=UTF-8", "application/x-www-form-urlencoded",
     "multipart/form-data; boundary=x", "application/jsonx", "", None],
)  # fmt: skip
def test_a_post_that_is_not_json_gets_415(server, dirs, content_type):
    _, port = server
    st = page_state(port)
    for path, body in [("/api/save", {"state": st, "folder": "plain"}), ("/api/tune", st),
                       ("/api/step", st)]:  # fmt: skip
        refused(send(port, "POST", path, body, Content_Type=content_type), 415,
                "Content-Type")  # fmt: skip
    nothing_written(dirs)
    assert not (dirs["root"] / "plain").exists()
    no_tuning_run(port)


def test_no_cors_preflight_is_answered(server):
    _, port = server
    for path in ("/api/save", "/api/tune", "/api/step", "/"):
        for origin in (f"http://{EVIL}", f"http://127.0.0.1:{port}"):
            code, headers, _ = send(port, "OPTIONS", path, Origin=origin,
                                    Access_Control_Request_Method="POST",
                                    Access_Control_Request_Headers="content-type")  # fmt: skip
            assert code in (403, 405), (path, origin, code)
            assert not any(k.startswith("access-control-") for k in headers), headers
    code, headers, _ = send(port, "GET", "/api/config", Origin=f"http://{EVIL}")
    assert code == 200 and not any(k.startswith("access-control-") for k in headers)


def test_save_outside_the_root_is_refused(server, dirs):
    _, port = server
    st = page_state(port)
    root, outside = dirs["root"], dirs["outside"]
    for folder in [
        str(outside / "abs"),
        str(root / "inside_but_absolute"),
        "~/ehopt_design_escape",
        "../x",
        "../outside/y",
        "a/../../x",
        "link/through_symlink",
        ".",
        "",
    ]:
        refused(send(port, "POST", "/api/save", {"state": st, "folder": folder}), 422,
                "folder", folder)  # fmt: skip
    nothing_written(dirs)
    assert saved_in(root) == ["link"]
    assert not (Path.home() / "ehopt_design_escape").exists()
    no_tuning_run(port)


def test_the_page_own_requests_still_work(server, dirs):
    proc, port = server
    st = page_state(port)
    code, _, config = send(port, "GET", "/api/config", Host=f"localhost:{port}")
    assert code == 200 and config["save_root"] == str(dirs["root"].resolve())
    assert send(port, "GET", "/", Host=f"LOCALHOST:{port}")[0] == 200
    for headers in [
        {},
        {"Origin": f"http://127.0.0.1:{port}"},
        {"Origin": f"http://localhost:{port}", "Host": f"localhost:{port}"},
        {"Content-Type": "application/json; charset=utf-8"},
        {"Content-Type": "Application/JSON"},
    ]:
        code, _, out = send(port, "POST", "/api/step", st, **headers)
        assert code == 200 and out["state"]["kp"] == st["kp"], (headers, out)
    (dirs["root"] / "designs").mkdir()
    mask = os.umask(0)
    os.umask(mask)
    code, _, out = send(port, "POST", "/api/save", {"state": st, "folder": "designs/kp"},
                        Origin=f"http://127.0.0.1:{port}")  # fmt: skip
    assert code == 200, out
    folder = dirs["root"].resolve() / "designs" / "kp"
    assert Path(out["folder"]) == folder
    assert {"study.toml", "summary.json", "report.html", "report.md"} <= set(out["files"])
    assert stat.S_IMODE(folder.stat().st_mode) == 0o777 & ~mask  # not tempfile's 0o700
    for name in out["files"]:
        mode = (folder / name).stat()
        assert stat.S_ISREG(mode.st_mode) and mode.st_uid == os.getuid()
        assert stat.S_IMODE(mode.st_mode) == 0o666 & ~mask, (name, oct(mode.st_mode))
    nothing_written(dirs)
    assert saved_in(dirs["root"]) == ["designs", "link"]
    assert sorted(p.name for p in (dirs["root"] / "designs").iterdir()) == ["kp"]
    # only now a tuning run starts: id 1, so no refused request above started one
    no_tuning_run(port)
    code, _, job = send(port, "POST", "/api/tune", st, Origin=f"http://127.0.0.1:{port}")
    assert code == 200 and job["id"] == 1 and job["status"] == "running", job
    assert proc.poll() is None
