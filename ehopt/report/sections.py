"""Report sections every study shares: model, parameters, assumptions, provenance.

Each function takes saved data (the ``summary.json`` mapping, a results
folder) and returns a `report.Section`; none of them computes anything new.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from pathlib import Path

from ehopt.model.params import Params, load_preset
from ehopt.report.document import Bullets, Equations, Figure, Section, Table, Text

MODEL_EQUATIONS = (
    r"$V_x = \mathrm{db}_\beta(\mathrm{sat}_{u_{max}}(u)),\quad"
    r" u = K_a\,(K_p e_1 + K_d e_2),\quad e_1 = K_s\theta_{ref} - K_s\theta/n,"
    r"\quad e_2 = -K_t\,\omega$",
    r"$\tau\,\dot q + q = K_x V_x\qquad$ (valve lag, eq. 2)",
    r"$Q = q\;\mathrm{sgn}(1 - \mathrm{sgn}(q)\,p_L/P_s)\,"
    r"\sqrt{|1 - \mathrm{sgn}(q)\,p_L/P_s|}\qquad$ (flow law, eq. 1)",
    r"$\frac{V_c}{4K_h}\,\dot p_L = Q - V_m\,\omega - L_e\,p_L\qquad$ (continuity, eq. 4)",
    r"$J\,\dot\omega = V_m\,p_L - B\,\omega - T_f,\quad \dot\theta = \omega\qquad$ (eq. 5)",
    r"$T_f = T_c\,\mathrm{sgn}(\omega)$ if $\omega \neq 0$;"
    r"  stuck ($\dot\omega = 0$) while $|V_m\,p_L| \leq T_c$",
)


def model_section() -> Section:
    """The servo equations as implemented (flow form), with the conventions."""
    return Section(
        "model",
        "Model equations",
        (
            Equations(MODEL_EQUATIONS, "Closed-loop servo model, states [theta, omega, p_L, q]"),
            Bullets(
                (
                    "theta is the motor shaft angle; the load angle is theta/n.",
                    "q is the valve no-load flow lagged by tau; the paper's eq. (8) form lags "
                    "the loaded flow instead and drops the derivative of the sqrt factor.",
                    "Table 1 has Kx < 0 and Ka < 0, so the pressure-drop factor uses the sign "
                    "of the flow direction (the printed eq. (1) with sgn(Vx) would let flow "
                    "grow against the load).",
                    "Friction with stiction is simulated exactly by stick/slip events; smooth "
                    "forms of every nonlinearity are used only inside optimisers.",
                )
            ),
        ),
    )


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
                "SI units; source: table1 = Table 1 of the paper, text = stated in the paper's "
                "text, assumption = not given by the paper, user = set for this run",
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
    return Section("assumptions", "Assumptions the paper leaves open", tuple(blocks))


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
