"""Drive the design page in headless Chromium: latency of slider moves, a screenshot.

Used by the browser tests and by ``studies/design_page.py`` (which writes
``results/design/latency.json`` and ``screenshot.png``). The server runs as its own
process (``ehopt design --port 0 --no-browser``, `start_server`), as a user runs it;
Playwright (PyPI) drives the system's Chromium (Debian's ``chromium``: Playwright's
own browser downloads are not used).

Latency is measured by the page itself (``window.ehoptDesign.latencies``): from the
slider's ``input`` event to the animation frame after the new step responses were
drawn, i.e. the request, the exact simulations, the JSON and the redraw. Each move
is one ArrowRight key press on the focused Kp slider (one slider step, ~0.76 % in
Kp), the next one sent after the previous redraw.
"""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

__all__ = [
    "CHROMIUM_FLAGS",
    "chromium_path",
    "launch",
    "measure_latency",
    "start_server",
    "stop_server",
    "wait_ready",
]

# Without the background-networking flags Chromium keeps trying hosts this offline
# machine cannot reach; --headless comes from Playwright.
CHROMIUM_FLAGS = (
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
)
_URL = re.compile(r"serving (http://127\.0\.0\.1:\d+/)")


def chromium_path() -> str | None:
    """The system Chromium, or None."""
    return shutil.which("chromium") or shutil.which("chromium-browser")


def launch(playwright, executable: str | None = None):
    """Headless Chromium through Playwright, with `CHROMIUM_FLAGS`."""
    exe = executable or chromium_path()
    if exe is None:
        raise RuntimeError("chromium is not installed (apt-get install chromium)")
    return playwright.chromium.launch(executable_path=exe, headless=True,
                                      args=list(CHROMIUM_FLAGS))  # fmt: skip


def start_server(*args: str, cwd: Path | None = None, timeout: float = 180.0):
    """Start ``ehopt design --port 0 --no-browser ARGS``; returns ``(process, url)``.

    Raises RuntimeError with the server's output if it exits or stays silent.
    """
    cmd = [sys.executable, "-m", "ehopt.cli", "design", "--port", "0", "--no-browser", *args]
    proc = subprocess.Popen(cmd, cwd=cwd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True, bufsize=1)  # fmt: skip
    seen = []
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        line = proc.stdout.readline()
        if not line:
            if proc.poll() is not None:
                break
            continue
        seen.append(line)
        match = _URL.search(line)
        if match:
            # keep reading its output, so a chatty server never blocks on a full pipe
            proc.output = seen
            proc.reader = threading.Thread(target=lambda: seen.extend(proc.stdout), daemon=True)
            proc.reader.start()
            return proc, match.group(1)
    proc.kill()
    proc.wait()
    proc.stdout.close()
    raise RuntimeError("ehopt design did not start:\n" + "".join(seen))


def stop_server(proc, signal_name: str = "SIGINT", timeout: float = 30.0) -> tuple[int, str]:
    """Send SIGINT or SIGTERM; returns ``(exit code, the rest of its output)``."""
    import signal

    proc.send_signal(getattr(signal, signal_name))
    try:
        code = proc.wait(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        code = proc.wait()
    proc.reader.join(timeout=10)  # it reads to the end of the output
    proc.stdout.close()
    return code, "".join(proc.output)


def wait_ready(page, timeout_ms: float = 120_000) -> None:
    """Wait until the page drew its step responses, limits, landscape and linear views."""
    page.wait_for_function(
        "document.body.dataset.ready === '1' && +document.body.dataset.drawn >= 1",
        timeout=timeout_ms,
    )
    page.wait_for_function(
        "document.querySelectorAll('#metrics td[id$=\"-limit\"][data-value]').length === "
        "window.ehoptDesign.S.cfg.scenarios.length && "
        "document.getElementById('land-chart').dataset.status === 'ready' && "
        "window.ehoptDesign.S.linear !== null",
        timeout=timeout_ms,
    )


def move_slider(page, key: str, presses: int = 1, direction: str = "ArrowRight") -> None:
    """Press an arrow key on a field's slider and wait for the step responses to redraw."""
    slider = page.locator("#slider-" + key.replace(".", "\\."))  # keys like impl.ts
    slider.focus()
    for _ in range(presses):
        drawn = page.evaluate("window.ehoptDesign.drawn()")
        slider.press(direction)
        page.wait_for_function(f"window.ehoptDesign.drawn() > {drawn} && "
                               "!window.ehoptDesign.S.inflight.step", timeout=30_000)  # fmt: skip


def measure_latency(page, moves: int = 20) -> dict:
    """``moves`` single-step Kp slider moves; the page's latencies and their p50/p95 [ms]."""
    before = len(page.evaluate("window.ehoptDesign.latencies()"))
    kp0 = page.locator("#in-kp").input_value()
    move_slider(page, "kp", moves)
    lat = np.asarray(page.evaluate("window.ehoptDesign.latencies()")[before:], dtype=float)
    if lat.size != moves:
        raise RuntimeError(f"{lat.size} latencies recorded for {moves} moves")
    return {
        "moves": moves,
        "what": "Kp slider input event -> step responses (all scenarios) redrawn, in the page",
        "kp_from": float(kp0),
        "kp_to": float(page.locator("#in-kp").input_value()),
        "latency_ms": [round(v, 2) for v in lat.tolist()],
        "p50_ms": float(np.percentile(lat, 50)),
        "p95_ms": float(np.percentile(lat, 95)),
        "max_ms": float(lat.max()),
        "min_ms": float(lat.min()),
    }
