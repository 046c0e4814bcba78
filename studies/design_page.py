"""Latency of the design page in a real browser, and a screenshot of it.

Starts ``ehopt design --port 0 --no-browser`` (the built-in study and the saved
``results/tune_pd`` landscape and optimum, or ``--study FILE``, any family's, with its
own ``results/<study name>``), drives the page in headless Chromium
with Playwright, waits until every view is drawn, moves the Kp slider ``--moves``
times (one step each, the next after the previous redraw) and records the page's
own latency from the input event to the redrawn step responses
(`ehopt.design.probe`). Writes ``DIR/latency.json`` (every latency, p50, p95, the
target, the machine's load) and ``DIR/screenshot.png``.

Usage::

    python studies/design_page.py [--moves N] [--out DIR]   # default results/design
    python studies/design_page.py --study studies/tune_pd_cylinder.toml \
        --out results/design_cylinder                        # the cylinder's page
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

from ehopt.design.probe import launch, measure_latency, start_server, stop_server, wait_ready
from ehopt.io import jsonable, provenance, write_file

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_OUT = ROOT / "results" / "design"
TARGET_P95_MS = 150.0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--moves", type=int, default=20, help="slider moves (default 20)")
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT, help="output folder")
    parser.add_argument("--study", type=Path, default=None,
                        help="tuning study file (default: the built-in study)")  # fmt: skip
    args = parser.parse_args(argv)
    if args.moves < 5:
        parser.error(f"--moves {args.moves}: at least 5 for a 95th percentile")
    from playwright.sync_api import sync_playwright

    args.out.mkdir(parents=True, exist_ok=True)
    study = () if args.study is None else ("--study", str(args.study.resolve()))
    proc, url = start_server(*study, cwd=ROOT)
    try:
        with sync_playwright() as pw:
            browser = launch(pw)
            page = browser.new_page(viewport={"width": 1500, "height": 1250})
            page.goto(url)
            wait_ready(page)
            load = os.getloadavg()
            lat = measure_latency(page, moves=args.moves)
            page.mouse.move(0, 0)
            # the root locus and Bode follow once the moves pause: wait for them
            page.wait_for_function(
                "() => { const s = window.ehoptDesign.S; return s.linear && "
                "String(s.linear.state.kp) === String(s.good.kp); }",
                timeout=30_000,
            )
            shot = page.screenshot(full_page=True)
            version = browser.version
            browser.close()
    finally:
        code, log = stop_server(proc, "SIGINT")
    if code != 0:
        print(f"design_page: the server exited with {code}:\n{log}", file=sys.stderr)
        return 1
    record = {
        **lat,
        "target_p95_ms": TARGET_P95_MS,
        "meets_target": lat["p95_ms"] <= TARGET_P95_MS,
        "browser": f"Chromium {version} (headless, Playwright)",
        "load_average_1_5_15_min": list(load),
        "cpus": os.cpu_count(),
        "study": "built-in (tune_pd)" if args.study is None else str(args.study),
        "provenance": provenance("design_page"),
    }
    write_file(args.out / "screenshot.png", shot)  # atomic, the umask's mode
    write_file(args.out / "latency.json", json.dumps(jsonable(record), indent=2) + "\n")
    print(f"design_page: {args.moves} Kp slider moves: latency p50 {lat['p50_ms']:.0f} ms, "
          f"p95 {lat['p95_ms']:.0f} ms, max {lat['max_ms']:.0f} ms (target p95 <= "
          f"{TARGET_P95_MS:g} ms); load average {load[0]:.2f}")  # fmt: skip
    print(f"design_page: wrote {args.out / 'latency.json'} and screenshot.png")
    return 0


if __name__ == "__main__":
    sys.exit(main())
