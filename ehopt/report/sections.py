"""Report sections every study shares: model, parameters, assumptions, provenance.

Each function takes saved data (the ``summary.json`` mapping, a results
folder) and returns a `report.Section`; none of them computes anything new.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from pathlib import Path

from ehopt.model.families import ROTARY
from ehopt.model.families.rotary_params import Params
from ehopt.model.family import Family
from ehopt.model.presets import family_of_table, load_preset
from ehopt.report.document import Bullets, Equations, Figure, Section, Table, Text


def summary_family(summary: Mapping) -> Family:
    """The servo family of a saved summary, from its parameter table's names (the rotary
    servo for summaries without ``params``: those written before families)."""
    return family_of_table(summary.get("params") or ())


def model_section(family: Family | None = None) -> Section:
    """The family's equations as implemented, with its conventions (`Family.report_text`);
    None: the rotary servo's (the seed's, in flow form)."""
    text = (family or ROTARY).report_text()
    shown = Equations(text.equations, text.caption) if text.equations else Text(text.caption)
    return Section("model", "Model equations", (shown, Bullets(text.notes)))


def params_rows(values: Mapping[str, float], table: list[Mapping] | None = None) -> list[dict]:
    """Parameter rows with unit, description and source.

    ``table`` (``Params.table()`` saved by the study) is used when present;
    otherwise sources are inferred: equal to the ``paper`` preset -> its
    source, different -> ``user``.
    """
    if table:
        return [dict(row) for row in table]
    paper = load_preset("paper")
    rows = []
    for name in Params.names():
        value = float(values[name])
        same = abs(value - getattr(paper, name)) <= 1e-12 * max(1.0, abs(value))
        source = paper.provenance[name] if same else None
        rows.append(
            {
                "name": name,
                "value": value,
                "unit": Params.unit(name),
                "description": Params.description(name),
                "source": source.kind if source else "user",
                "note": source.note if source else "differs from the paper preset",
            }
        )
    return rows


def _note(row: Mapping) -> str:
    """The row's note unless it only repeats the description."""
    return "" if row["note"] == row["description"] else row["note"]


def parameters_section(summary: Mapping) -> Section:
    """Parameter table (value, unit, source) of the run."""
    rows = params_rows(summary["params"], summary.get("params_table"))
    return Section(
        "parameters",
        "Parameters",
        (
            Table(
                ("name", "value", "unit", "description", "source", "note"),
                tuple(
                    (r["name"], r["value"], r["unit"], r["description"], r["source"], _note(r))
                    for r in rows
                ),
                summary_family(summary).report_text().params_caption,
            ),
        ),
    )


def assumptions_section(
    summary: Mapping, effects: list[str] | None = None, extra: list[str] | None = None
) -> Section:
    """The values the paper leaves open, as used, and any computed effect of them.

    ``extra`` lists study-specific assumptions (e.g. a reference the paper does
    not specify); ``effects`` lists what the study's own runs show about them.
    """
    rows = params_rows(summary["params"], summary.get("params_table"))
    open_values = [r for r in rows if r["source"] in ("assumption", "user")]
    blocks = [
        Bullets(
            tuple(
                f"{r['name']} = {r['value']:.4g} {r['unit']} ({r['source']}): {r['note']}"
                for r in open_values
            )
            + tuple(extra or ())
        )
    ]
    if effects:
        blocks.append(Text("Effect, from runs of this study:"))
        blocks.append(Bullets(tuple(effects)))
    title = summary_family(summary).report_text().assumptions_title
    return Section("assumptions", title, tuple(blocks))


def provenance_section(summary: Mapping) -> Section:
    """Versions, commit, command line, study file and date of the run."""
    prov = summary.get("provenance", {})
    keys = (
        "study",
        "ehopt_version",
        "git_commit",
        "git_dirty",
        "command_line",
        "study_file",
        "date_utc",
        "python",
        "casadi",
        "numpy",
        "scipy",
        "control",
        "matplotlib",
    )
    return Section(
        "provenance",
        "Provenance",
        # git_dirty only in runs that recorded it (older summaries lack it)
        (
            Table(
                ("item", "value"),
                tuple((k, prov.get(k)) for k in keys if k in prov or k != "git_dirty"),
            ),
        ),
    )


def figure(results_dir: str | Path, stem: str, caption: str) -> Figure:
    """A figure saved by the study as ``<stem>.png`` in ``results_dir``."""
    path = Path(results_dir) / f"{stem}.png"
    if not path.is_file():
        raise FileNotFoundError(f"figure {path.name} missing from {str(results_dir)!r}")
    return Figure(path.read_bytes(), path.name, caption)


def saved_figures(
    results_dir: str | Path, captions: Mapping[str, str], required: Iterable[str] = ()
) -> dict[str, Figure]:
    """Every PNG of ``results_dir`` by stem: those with a caption first, in its order, then
    the others sorted (captioned by their stem). A ``required`` stem that is missing is a
    `FileNotFoundError` naming it (the summary describes that figure)."""
    saved = {p.stem for p in Path(results_dir).glob("*.png")} | set(required)
    stems = [st for st in captions if st in saved] + sorted(saved - set(captions))
    return {st: figure(results_dir, st, captions.get(st, st)) for st in stems}
