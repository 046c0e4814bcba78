"""Design reports: one self-contained HTML file plus a Markdown twin.

A `Report` is plain data (sections of text, tables, figures, equations) built
from saved results only; nothing here solves or simulates. Figures are PNG
bytes embedded as base64 data URIs, equations are rendered to PNG with
matplotlib's mathtext, so the HTML needs no network and no LaTeX to view.
The Markdown twin links the PNG files that sit beside it.
"""

from __future__ import annotations

import base64
import html
import io
import os
import secrets
from dataclasses import dataclass, field
from pathlib import Path


@dataclass(frozen=True)
class Text:
    """A paragraph (plain text; blank lines are not interpreted)."""

    text: str


@dataclass(frozen=True)
class Bullets:
    """A bulleted list of plain-text items."""

    items: tuple[str, ...]


@dataclass(frozen=True)
class Table:
    """A table; cells are formatted with `format_cell`."""

    columns: tuple[str, ...]
    rows: tuple[tuple, ...]
    caption: str = ""


@dataclass(frozen=True)
class Figure:
    """A PNG figure: its bytes and the file name it has beside the report."""

    png: bytes
    file_name: str
    caption: str = ""


@dataclass(frozen=True)
class Equations:
    """Mathtext (LaTeX subset) lines, rendered to one PNG per line."""

    lines: tuple[str, ...]
    caption: str = ""


Block = Text | Bullets | Table | Figure | Equations


@dataclass(frozen=True)
class Section:
    """A titled section of blocks; ``key`` is a stable id for links and tests."""

    key: str
    title: str
    blocks: tuple[Block, ...] = field(default_factory=tuple)


@dataclass(frozen=True)
class Report:
    """A whole report: title, one-line subtitle and sections in order."""

    title: str
    subtitle: str
    sections: tuple[Section, ...]


def format_cell(value) -> str:
    """Numbers to 4 significant digits, None/NaN to an en dash, booleans to yes/no."""
    if value is None:
        return "–"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if value != value:
            return "–"
        return f"{value:.4g}"
    return str(value)


def render_equation(line: str, dpi: int = 150) -> bytes:
    """PNG bytes of one mathtext line (e.g. ``r"$\\tau \\dot q + q = K_x V_x$"``)."""
    from matplotlib import mathtext

    buf = io.BytesIO()
    mathtext.math_to_image(line, buf, dpi=dpi, format="png")
    return buf.getvalue()


def _data_uri(png: bytes) -> str:
    return "data:image/png;base64," + base64.b64encode(png).decode("ascii")


_CSS = """
body{font-family:sans-serif;max-width:60em;margin:2em auto;padding:0 1em;color:#222}
p,li{line-height:1.45}
h1{margin-bottom:.1em} .subtitle{color:#555;margin-top:0}
.table{overflow-x:auto;margin:.6em 0} table{border-collapse:collapse;font-size:.9em}
td,th{border:1px solid #bbb;padding:.2em .5em;vertical-align:top}
th{background:#eee} td{font-variant-numeric:tabular-nums}
figure{margin:1em 0} figure img{max-width:100%} figcaption,caption{color:#555;font-size:.9em}
nav ol{columns:2} .eq img{display:block;margin:.3em 0}
"""


def _html_block(block: Block) -> str:
    if isinstance(block, Text):
        return f"<p>{html.escape(block.text)}</p>"
    if isinstance(block, Bullets):
        items = "".join(f"<li>{html.escape(item)}</li>" for item in block.items)
        return f"<ul>{items}</ul>"
    if isinstance(block, Table):
        cap = f"<caption>{html.escape(block.caption)}</caption>" if block.caption else ""
        head = "".join(f"<th>{html.escape(c)}</th>" for c in block.columns)
        body = "".join(
            "<tr>" + "".join(f"<td>{html.escape(format_cell(v))}</td>" for v in row) + "</tr>"
            for row in block.rows
        )
        # wide tables scroll inside their own box instead of overflowing the page
        table = f"<table>{cap}<thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"
        return f'<div class="table">{table}</div>'
    if isinstance(block, Figure):
        alt = html.escape(block.caption or block.file_name)
        cap = f"<figcaption>{html.escape(block.caption)}</figcaption>" if block.caption else ""
        return f'<figure><img src="{_data_uri(block.png)}" alt="{alt}">{cap}</figure>'
    if isinstance(block, Equations):
        imgs = "".join(
            f'<img src="{_data_uri(render_equation(line))}" alt="{html.escape(line)}">'
            for line in block.lines
        )
        cap = f"<figcaption>{html.escape(block.caption)}</figcaption>" if block.caption else ""
        return f'<figure class="eq">{imgs}{cap}</figure>'
    raise TypeError(f"unknown report block {type(block).__name__}")


def render_html(report: Report) -> str:
    """The report as one self-contained HTML document (no external resources)."""
    nav = "".join(
        f'<li><a href="#{s.key}">{html.escape(s.title)}</a></li>' for s in report.sections
    )
    body = "".join(
        f'<section id="{s.key}"><h2>{html.escape(s.title)}</h2>'
        + "".join(_html_block(b) for b in s.blocks)
        + "</section>"
        for s in report.sections
    )
    return (
        '<!DOCTYPE html><html lang="en"><head><meta charset="utf-8">'
        f"<title>{html.escape(report.title)}</title><style>{_CSS}</style></head><body>"
        f"<h1>{html.escape(report.title)}</h1>"
        f'<p class="subtitle">{html.escape(report.subtitle)}</p>'
        f"<nav><ol>{nav}</ol></nav>{body}</body></html>\n"
    )


def _md_block(block: Block) -> str:
    if isinstance(block, Text):
        return block.text
    if isinstance(block, Bullets):
        return "\n".join(f"- {item}" for item in block.items)
    if isinstance(block, Table):

        def cell(v) -> str:
            return format_cell(v).replace("|", "\\|")

        lines = [
            "| " + " | ".join(c.replace("|", "\\|") for c in block.columns) + " |",
            "|" + "---|" * len(block.columns),
            *("| " + " | ".join(cell(v) for v in row) + " |" for row in block.rows),
        ]
        return ("*" + block.caption + "*\n\n" if block.caption else "") + "\n".join(lines)
    if isinstance(block, Figure):
        return f"![{block.caption or block.file_name}]({block.file_name})"
    if isinstance(block, Equations):
        # GitHub-flavoured Markdown renders $...$ as math; one line per paragraph.
        text = "\n\n".join(block.lines)
        return text + (f"\n\n*{block.caption}*" if block.caption else "")
    raise TypeError(f"unknown report block {type(block).__name__}")


def render_markdown(report: Report) -> str:
    """The report as Markdown; figures are linked by their file names."""
    parts = [f"# {report.title}", report.subtitle]
    for s in report.sections:
        parts.append(f"## {s.title}")
        parts.extend(_md_block(b) for b in s.blocks)
    return "\n\n".join(parts) + "\n"


def _write_atomic(path: Path, text: str) -> None:
    # not tempfile.mkstemp: its 0o600 would stay on the report; O_EXCL with mode 0o666
    # gives the umask's permissions, as a plain open() would
    for _ in range(100):
        tmp = path.with_name(f".{path.name}.{secrets.token_hex(6)}")
        try:
            fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
        except FileExistsError:
            continue
        break
    else:
        raise FileExistsError(f"no free temporary name for {path}")
    try:
        with os.fdopen(fd, "w") as fh:
            fh.write(text)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def write_report(report: Report, out_dir: str | Path) -> tuple[Path, Path]:
    """Write ``report.html`` and ``report.md`` into ``out_dir``; return both paths."""
    out_dir = Path(out_dir)
    html_text, md_text = render_html(report), render_markdown(report)  # render before writing
    html_path, md_path = out_dir / "report.html", out_dir / "report.md"
    _write_atomic(html_path, html_text)
    _write_atomic(md_path, md_text)
    return html_path, md_path
