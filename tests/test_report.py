"""Report rendering: valid, self-contained HTML and Markdown; Chromium shows the figures."""

import io
import re
import shutil
import subprocess
from html.parser import HTMLParser

import matplotlib.pyplot as plt
import pytest

from ehopt.model.presets import load_preset
from ehopt.report.document import (
    Bullets,
    Equations,
    Figure,
    Report,
    Section,
    Table,
    Text,
    format_cell,
    render_html,
    render_markdown,
    write_report,
)
from ehopt.report.sections import (
    assumptions_section,
    model_section,
    parameters_section,
    provenance_section,
)


class _Collect(HTMLParser):
    def __init__(self):
        super().__init__()
        self.stack, self.ids, self.imgs, self.urls = [], [], [], []
        self.void = {"meta", "img", "br", "hr", "link", "input"}

    def handle_starttag(self, tag, attrs):
        attrs = dict(attrs)
        if tag not in self.void:
            self.stack.append(tag)
        if "id" in attrs:
            self.ids.append(attrs["id"])
        if tag == "img":
            self.imgs.append(attrs.get("src", ""))
        for key in ("src", "href"):
            if key in attrs:
                self.urls.append(attrs[key])

    def handle_endtag(self, tag):
        assert self.stack and self.stack[-1] == tag, f"unbalanced </{tag}>"
        self.stack.pop()


def _png() -> bytes:
    fig, ax = plt.subplots(figsize=(3, 2))
    ax.plot([0, 1], [0, 1])
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    plt.close(fig)
    return buf.getvalue()


def _report() -> Report:
    summary = {"params": load_preset().to_dict(), "provenance": {"study": "test"}}
    return Report(
        "Test report",
        "subtitle",
        (
            model_section(),
            parameters_section(summary),
            assumptions_section(summary, ["u_max doubled: rise 10 % faster (example line)"]),
            Section(
                "results",
                "Results <&>",
                (
                    Text("a < b & c"),
                    Bullets(("one", "two")),
                    Table(("x", "y"), ((1, 0.123456), (True, None)), "caption"),
                    Figure(_png(), "fig.png", "a figure"),
                    Equations((r"$a^2 + b^2 = c^2$",)),
                ),
            ),
            provenance_section(summary),
        ),
    )


def test_html_is_valid_self_contained_and_has_every_section():
    text = render_html(_report())
    parser = _Collect()
    parser.feed(text)
    assert parser.stack == ["html"] or parser.stack == []  # only </html> may close last
    for key in ("model", "parameters", "assumptions", "results", "provenance"):
        assert key in parser.ids
    # every image is embedded; no URL points outside the document
    assert parser.imgs and all(src.startswith("data:image/png;base64,") for src in parser.imgs)
    assert all(u.startswith(("data:", "#")) for u in parser.urls)
    assert not re.search(r"https?://", text)
    assert "Results &lt;&amp;&gt;" in text and "a &lt; b &amp; c" in text
    # the parameter table carries units and provenance
    assert "m^3/s/V" in text and "table1" in text and "assumption" in text


def test_markdown_twin_links_figures_and_tables():
    md = render_markdown(_report())
    assert md.startswith("# Test report")
    assert "## Parameters" in md and "| tau | 0.0023 | s |" in md
    assert "![a figure](fig.png)" in md
    assert "| yes | – |" in md


def test_format_cell():
    assert format_cell(float("nan")) == "–"
    assert format_cell(None) == "–"
    assert format_cell(0.000123456) == "0.0001235"
    assert format_cell(3) == "3"
    assert format_cell(False) == "no"


def test_write_report_writes_both_files(tmp_path):
    html_path, md_path = write_report(_report(), tmp_path)
    assert html_path.read_text().startswith("<!DOCTYPE html>")
    assert md_path.read_text().startswith("# Test report")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["report.html", "report.md"]


def _chromium() -> str | None:
    return shutil.which("chromium") or shutil.which("chromium-browser")


def test_chromium_renders_the_figures(tmp_path):
    browser = _chromium()
    if browser is None:
        pytest.skip("Chromium not installed (apt-get install chromium): figure rendering unchecked")
    html_path, _ = write_report(_report(), tmp_path)
    probe = tmp_path / "probe.html"
    # Count images that decoded to a real bitmap once the page has loaded.
    script = (
        "<script>window.addEventListener('load',()=>{const i=[...document.images];"
        "document.title='loaded:'+i.filter(x=>x.complete&&x.naturalWidth>0).length"
        "+'/'+i.length;});</script>"
    )
    probe.write_text(html_path.read_text().replace("</body>", script + "</body>"))
    out = subprocess.run(
        [
            browser,
            "--headless",
            "--no-sandbox",
            "--disable-gpu",
            "--disable-background-networking",
            "--disable-component-update",
            "--disable-sync",
            "--no-first-run",
            f"--user-data-dir={tmp_path / 'profile'}",
            "--virtual-time-budget=5000",
            "--dump-dom",
            probe.as_uri(),
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    match = re.search(r"<title>loaded:(\d+)/(\d+)</title>", out.stdout)
    assert match, f"Chromium produced no DOM: {out.stderr[-500:]}"
    loaded, total = map(int, match.groups())
    assert total >= 2 and loaded == total
