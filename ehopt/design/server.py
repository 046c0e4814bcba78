"""The design page's HTTP server: a small Starlette (ASGI) app run by uvicorn on 127.0.0.1.

Routes (JSON in and out; every POST body is the page's whole state, see
`ehopt.design.inputs`)::

    GET  /                  the page (ehopt/design/static/index.html)
    GET  /static/...        its script, style and the vendored uPlot (package data)
    GET  /api/config        study, scenarios, fields and ranges, operating points, markers,
                            the save root
    POST /api/step          exact step responses, u(t), metrics, bound, time-optimal limit
    POST /api/linear        root locus, closed-loop poles, open-loop Bode and margins
    POST /api/landscape     the (Kp, Kd) landscape (saved, cached or pending)
    POST /api/tune          start "tune from here" -> {"id": ...}
    GET  /api/tune/{id}     its status, progress lines and result
    POST /api/save          {"state": ..., "folder": ...}: study file + report into
                            the folder, relative to the save root

The page can write files and start solvers, so it obeys no other web page (as
Jupyter's server protects itself). `LocalOnly`, an ASGI middleware around the whole
app (every route, the page and the static files included), answers before any route
runs and does nothing else:

* 403 ``Host``: the Host header is not ``127.0.0.1:PORT`` or ``localhost:PORT``
  (PORT the bound port): a DNS-rebinding page, whose requests name its own host;
* 403 ``Origin``: a request other than GET or HEAD whose Origin header is present and
  is not the page's own (``http://127.0.0.1:PORT``, ``http://localhost:PORT``): another
  site's form or fetch;
* 415 ``Content-Type``: a POST whose body is not declared ``application/json``
  (parameters such as ``; charset=utf-8`` allowed): the "simple" cross-site requests
  (text/plain, forms) a browser sends without asking the server first.

No route answers OPTIONS and no response carries Access-Control-Allow-* headers, so a
browser lets no other origin send JSON or read an answer. A save writes only inside
the save root (`ehopt.design.save.check_folder`: 422 ``folder`` for an absolute path
or one that leaves the root).

Bad input answers 422 ``{"error", "field", "value"}`` (400 for a body that is not
JSON, 409 when a tuning run is already going); refusals use the same shape; a
failure inside a handler answers 500 with the error in words, and the server goes on
serving. Solvers run on worker threads (`starlette.concurrency.run_in_threadpool`),
never on the event loop.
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
from dataclasses import dataclass
from pathlib import Path

from starlette.applications import Starlette
from starlette.concurrency import run_in_threadpool
from starlette.datastructures import Headers
from starlette.middleware import Middleware
from starlette.requests import Request
from starlette.responses import FileResponse, Response
from starlette.routing import Mount, Route
from starlette.staticfiles import StaticFiles
from starlette.types import ASGIApp, Receive, Scope, Send

from ehopt.design.inputs import FieldError
from ehopt.design.save import save_design
from ehopt.design.session import DesignSession
from ehopt.io import jsonable
from ehopt.sim.hybrid import SimulationError

__all__ = ["HOST", "MAX_BODY", "LocalOnly", "bind", "create_app", "refusal", "serve"]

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


_SAFE = frozenset({"GET", "HEAD"})  # methods that change nothing here


def refusal(method: str, headers: Headers, port: int) -> Response | None:
    """The 403 or 415 answer to a request the page did not send, or None to serve it.

    Parameters
    ----------
    method : the request's method
    headers : its headers
    port : the port the server listens on

    Returns
    -------
    None, or an error response ``{"error", "field", "value"}`` with field ``Host``,
    ``Origin`` or ``Content-Type`` (see the module docstring).
    """
    own = (f"{HOST}:{port}", f"localhost:{port}")
    hosts = headers.getlist("host")
    if len(hosts) != 1 or hosts[0].lower() not in own:
        value = hosts[0] if len(hosts) == 1 else hosts
        return _error(f"Host {value!r} refused: this server answers only {own[0]} and "
                      f"{own[1]}", 403, "Host", value)  # fmt: skip
    if method in _SAFE:
        return None
    for origin in headers.getlist("origin"):
        if origin.lower() not in (f"http://{h}" for h in own):
            return _error(f"Origin {origin!r} refused: only the design page itself "
                          f"(http://{own[0]}) may send requests", 403, "Origin",
                          origin)  # fmt: skip
    if method == "POST":
        types = headers.getlist("content-type")
        kind = types[0].split(";", 1)[0].strip().lower() if len(types) == 1 else None
        if kind != "application/json":
            value = types[0] if len(types) == 1 else types
            return _error(f"Content-Type {value!r} refused: the body must be application/json",
                          415, "Content-Type", value)  # fmt: skip
    return None


@dataclass(frozen=True)
class LocalOnly:
    """ASGI middleware: `refusal` of every HTTP request before ``app`` sees it.

    A WebSocket is refused outright (the page opens none, and browsers do not stop
    another site's page from opening one).

    Parameters
    ----------
    app : the wrapped ASGI app
    port : the port the server listens on (the Host and Origin it accepts)
    """

    app: ASGIApp
    port: int

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] == "websocket":  # the page opens none: refused before accepting
            await send({"type": "websocket.close", "code": 1008})
            return
        if scope["type"] != "http":  # lifespan
            await self.app(scope, receive, send)
            return
        refused = refusal(scope["method"], Headers(scope=scope), self.port)
        if refused is None:
            await self.app(scope, receive, send)
        else:
            await refused(scope, receive, send)


def create_app(session: DesignSession, *, port: int, save_root: Path) -> Starlette:
    """The ASGI app of the page over one `DesignSession`.

    Parameters
    ----------
    session : what the requests share
    port : the port the server listens on (`LocalOnly` accepts only this Host and Origin)
    save_root : an existing folder; saves write only inside it
    """
    from importlib import resources

    if not isinstance(port, int) or not 0 < port <= 65535:
        raise ValueError(f"port {port!r}: must be the bound port, 1..65535")
    root = Path(save_root).resolve()
    if not root.is_dir():
        raise ValueError(f"save_root {str(save_root)!r}: is not an existing folder")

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
        return _json({**session.config(), "save_root": str(root)})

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
        return _json(await run_in_threadpool(save_design, session, state, body["folder"],
                                             root=root))  # fmt: skip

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

    return Starlette(routes=routes, exception_handlers={404: not_found, 405: wrong_method},
                     middleware=[Middleware(LocalOnly, port=port)])  # fmt: skip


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
    save_root: Path,
    open_browser: bool = True,
    say: Callable[[str], None] = print,
) -> str:
    """Serve the page on ``sock`` until SIGINT or SIGTERM; returns what stopped it.

    Saves write only inside ``save_root`` (see `create_app`).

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
    app = create_app(session, port=port, save_root=save_root)
    config = uvicorn.Config(app, log_level="warning", access_log=False,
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
