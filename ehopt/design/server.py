"""The design page's HTTP server: a small Starlette (ASGI) app run by uvicorn on 127.0.0.1.

Routes (JSON in and out; every POST body is the page's whole state, see
`ehopt.design.inputs`)::

    GET  /                  the page (ehopt/design/static/index.html)
    GET  /static/...        its script, style and the vendored uPlot (package data)
    GET  /api/config        study, scenarios, fields and ranges, operating points, markers
    POST /api/step          exact step responses, u(t), metrics, bound, time-optimal limit
    POST /api/linear        root locus, closed-loop poles, open-loop Bode and margins
    POST /api/landscape     the (Kp, Kd) landscape (saved, cached or pending)
    POST /api/tune          start "tune from here" -> {"id": ...}
    GET  /api/tune/{id}     its status, progress lines and result
    POST /api/save          {"state": ..., "folder": ...}: study file + report

Bad input answers 422 ``{"error", "field", "value"}`` (400 for a body that is not
JSON, 409 when a tuning run is already going); a failure inside a handler answers
500 with the error in words, and the server goes on serving. Solvers run on
worker threads (`starlette.concurrency.run_in_threadpool`), never on the event loop.
"""

from __future__ import annotations

import json
import signal
import socket
import sys
import threading
import traceback
import webbrowser
from collections.abc import Callable

from starlette.applications import Starlette
from starlette.concurrency import run_in_threadpool
from starlette.requests import Request
from starlette.responses import FileResponse, Response
from starlette.routing import Mount, Route
from starlette.staticfiles import StaticFiles

from ehopt.design.inputs import FieldError
from ehopt.design.save import save_design
from ehopt.design.session import DesignSession
from ehopt.io import jsonable
from ehopt.sim.hybrid import SimulationError

__all__ = ["HOST", "MAX_BODY", "bind", "create_app", "serve"]

HOST = "127.0.0.1"  # never another interface: the page can write files and start solvers
MAX_BODY = 64 * 1024  # bytes; the page's state is < 2 kB


def _json(content, status: int = 200) -> Response:
    try:
        text = json.dumps(content, allow_nan=False, separators=(",", ":"))
    except (TypeError, ValueError):  # numpy values or NaN deep inside: convert
        text = json.dumps(jsonable(content), allow_nan=False, separators=(",", ":"))
    return Response(text, status_code=status, media_type="application/json")


def _error(message: str, status: int, field: str | None = None, value=None) -> Response:
    return _json({"error": message, "field": field, "value": value}, status)


async def _body(request: Request) -> object:
    raw = await request.body()
    if len(raw) > MAX_BODY:
        raise FieldError("body", f"{len(raw)} bytes", f"request body over {MAX_BODY} bytes")
    try:
        return json.loads(raw)
    except (ValueError, UnicodeDecodeError):
        raise FieldError("body", raw[:80].decode("utf-8", "replace"),
                         "request body is not valid JSON") from None  # fmt: skip


def create_app(session: DesignSession) -> Starlette:
    """The ASGI app of the page over one `DesignSession`."""
    from importlib import resources

    static = resources.files("ehopt.design") / "static"

    def guarded(handler: Callable) -> Callable:
        async def endpoint(request: Request) -> Response:
            try:
                return await handler(request)
            except FieldError as err:
                status = 400 if err.field == "body" else 422
                return _json(err.to_dict(), status)
            except SimulationError as err:
                return _error(f"simulation failed at t = {err.t_fail:g} s: {err}", 422, "state")
            except Exception as err:  # never let one request take the server down
                traceback.print_exc(file=sys.stderr)
                return _error(f"internal error: {type(err).__name__}: {err}", 500)

        return endpoint

    def computing(method: Callable) -> Callable:
        async def handler(request: Request) -> Response:
            state = session.parse(await _body(request))
            return _json(await run_in_threadpool(method, state))

        return guarded(handler)

    async def index(request: Request) -> Response:
        return FileResponse(str(static / "index.html"), media_type="text/html")

    async def config(request: Request) -> Response:
        return _json(session.config())

    async def tune(request: Request) -> Response:
        state = session.parse(await _body(request))
        try:
            job = session.start_tune(state)
        except RuntimeError as err:
            return _error(str(err), 409, "tune")
        return _json(job.to_dict())

    async def tune_status(request: Request) -> Response:
        raw = request.path_params["job"]
        job = session.job(int(raw)) if raw.isdigit() else None
        if job is None:
            return _error(f"no tuning run {raw!r}", 404, "job", raw)
        return _json(job.to_dict())

    async def save(request: Request) -> Response:
        body = await _body(request)
        if not isinstance(body, dict) or set(body) != {"state", "folder"}:
            raise FieldError("body", "", 'save needs {"state": {...}, "folder": "..."}')
        state = session.parse(body["state"])
        return _json(await run_in_threadpool(save_design, session, state, body["folder"]))

    async def no_icon(request: Request) -> Response:
        return Response(status_code=204)

    routes = [
        Route("/", guarded(index)),
        Route("/favicon.ico", no_icon),
        Route("/api/config", guarded(config)),
        Route("/api/step", computing(session.step), methods=["POST"]),
        Route("/api/linear", computing(session.linear), methods=["POST"]),
        Route("/api/landscape", computing(session.landscape), methods=["POST"]),
        Route("/api/tune", guarded(tune), methods=["POST"]),
        Route("/api/tune/{job}", guarded(tune_status)),
        Route("/api/save", guarded(save), methods=["POST"]),
        Mount("/static", StaticFiles(packages=[("ehopt.design", "static")])),
    ]

    async def not_found(request: Request, exc) -> Response:
        return _error(f"no such page: {request.url.path}", 404, "path", request.url.path)

    async def wrong_method(request: Request, exc) -> Response:
        return _error(f"{request.method} is not allowed on {request.url.path}", 405, "method",
                      request.method)  # fmt: skip

    return Starlette(routes=routes, exception_handlers={404: not_found, 405: wrong_method})


def bind(port: int) -> socket.socket:
    """A listening socket on 127.0.0.1:``port`` (0: a free port); OSError if taken."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        sock.bind((HOST, port))
        sock.listen(64)
    except OSError:
        sock.close()
        raise
    sock.set_inheritable(True)
    return sock


def serve(
    session: DesignSession,
    sock: socket.socket,
    *,
    open_browser: bool = True,
    say: Callable[[str], None] = print,
) -> str:
    """Serve the page on ``sock`` until SIGINT or SIGTERM; returns what stopped it.

    uvicorn shuts down gracefully on either signal (in-flight requests finish) and
    then re-raises it; the handlers installed here take that re-raised signal, so the
    process leaves through the normal path (exit code 0) instead of dying by it.
    """
    import uvicorn

    got: list[int] = []
    previous = {s: signal.signal(s, lambda n, f: got.append(n))
                for s in (signal.SIGINT, signal.SIGTERM)}  # fmt: skip
    port = sock.getsockname()[1]
    url = f"http://{HOST}:{port}/"
    config = uvicorn.Config(create_app(session), log_level="warning", access_log=False,
                            lifespan="off", timeout_graceful_shutdown=5)  # fmt: skip
    server = uvicorn.Server(config)

    def announce() -> None:
        while not server.started and not server.should_exit:
            threading.Event().wait(0.02)
        if server.started:
            say(f"ehopt design: serving {url} (Ctrl-C to stop)")
            if open_browser:
                webbrowser.open(url)

    threading.Thread(target=announce, name="ehopt-design-announce", daemon=True).start()
    try:
        server.run(sockets=[sock])
    finally:
        session.close()
        for s, handler in previous.items():
            signal.signal(s, handler)
    names = {signal.SIGINT: "SIGINT", signal.SIGTERM: "SIGTERM"}
    return names.get(got[0], str(got[0])) if got else "shutdown"
