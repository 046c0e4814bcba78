"""Report of a design saved from the interactive page (``ehopt design``, **save**).

The gains and parameter overrides under the cursor when the user pressed save, the
exact step metrics of every scenario against the study's tolerances and the
time-optimal limit, the margins at the chosen operating point, and the figures,
all read from the folder's ``summary.json`` (written by `ehopt.design.save`) and
its PNG files. Nothing is solved or simulated here.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

from ehopt.report.document import Bullets, Report, Section, Table, Text
from ehopt.report.sections import (
    assumptions_section,
    model_section,
    parameters_section,
    provenance_section,
    saved_figures,
    summary_family,
)
from ehopt.report.tune_details import family_of_summary, step_unit

_CAPTIONS = {
    "step_responses": "Exact step responses at the saved gains and the time-optimal limit",
    "control_signals": "Amplifier output u (after saturation) and the time-optimal drive",
    "root_locus": "Root locus over Kp at the saved Kd at the operating point; current poles marked",
    "bode_open_loop": "Open-loop Bode at the valve input with the gain and phase margins",
}


def _ms(value) -> str:
    return "–" if value is None else f"{1e3 * value:.2f} ms"


def _findings(s: Mapping) -> list[str]:
    g, items = s["gains"], []
    unit, factor = step_unit(s)
    items.append(
        f"Saved design: Kp = {g['kp']:.6g}, Kd = {g['kd']:.6g}; {s['verdict']['message']}."
    )
    for row in s["scenarios"]:
        m = row["metrics"]
        text = (
            f"{row['name']} ({factor * row['amplitude']:+g} {unit}): rise "
            f"{_ms(m['rise_time_s'])}, overshoot {m['overshoot_pct']:.4g} %, final error "
            f"{m['final_error_pct']:.4g} %, settling {_ms(m['settling_time_s'])}"
        )
        ratio = row.get("ratio_to_time_optimal")
        if ratio is not None:
            text += (
                f"; {ratio:.4f} x the time-optimal rise {_ms(row['time_optimal']['rise_time_s'])}"
            )
        items.append(text + ".")
    m = s["margins"]
    items.append(
        f"At {s['operating_point']['description']}: phase margin "
        f"{_num(m['phase_margin_deg'])} deg, gain margin {_num(m['gain_margin_db'])} dB, "
        f"closed loop {'stable' if m['stable'] else 'UNSTABLE'}."
    )
    return items


def _num(v) -> str:
    return "–" if v is None else f"{v:.4g}"


def build(results_dir: str | Path, summary: Mapping) -> Report:
    """The report of a saved design folder (nothing is solved or simulated)."""
    folder = Path(results_dir)
    s = summary
    tol = s["tolerances"]
    overrides = s["overrides"]
    unit, factor = step_unit(s)
    design = Section(
        "design",
        "Design",
        (
            Table(
                ("item", "value"),
                (
                    ("Kp", s["gains"]["kp"]),
                    ("Kd", s["gains"]["kd"]),
                    ("controller", s.get("implementation_text", "analog loop")),
                    ("study", f"{s['study']['from_study']} ({s['study']['source']})"),
                    ("servo family", family_of_summary(s).title),
                    (
                        "parameter overrides",
                        ", ".join(f"{k} = {v:g}" for k, v in overrides.items()) or "none",
                    ),
                    ("operating point", s["operating_point"]["description"]),
                    ("study file", s["study_file"]),
                ),  # fmt: skip
            ),
            Text(
                f"{s['study_file']} holds the study with these gains as the NLP's starting "
                f"point and the overrides in [parameters]: 'ehopt tune {s['study_file']}' "
                "tunes from here."
            ),
        ),
    )
    responses = Section(
        "responses",
        "Exact step responses",
        (
            Table(
                (
                    "scenario",
                    f"step [{unit}]",
                    "rise [s]",
                    "overshoot [%]",
                    "final error [%]",
                    "settling [s]",
                    "time-optimal rise [s]",
                    "ratio to limit",
                    "within tolerances",
                ),
                tuple(
                    (
                        r["name"],
                        r["amplitude"] if factor == 1.0 else factor * r["amplitude"],
                        r["metrics"]["rise_time_s"],
                        r["metrics"]["overshoot_pct"],
                        r["metrics"]["final_error_pct"],
                        r["metrics"]["settling_time_s"],
                        (r.get("time_optimal") or {}).get("rise_time_s"),
                        r.get("ratio_to_time_optimal"),
                        not r["reasons"],
                    )
                    for r in s["scenarios"]
                ),
                f"exact plant (stick/slip friction, hard saturation, deadband); tolerances: "
                f"overshoot <= {tol['overshoot_pct']:g} %, |final error| <= "
                f"{tol['final_error_pct']:g} % of the step; rise 10-90 %, settling 2 %",
            ),  # fmt: skip
        ),
    )
    m = s["margins"]
    linear = Section(
        "margins",
        "Margins at the operating point",
        (
            Table(
                (
                    "gain margin [dB]",
                    "at [rad/s]",
                    "phase margin [deg]",
                    "at [rad/s]",
                    "bandwidth [rad/s]",
                    "stable",
                ),
                (
                    (
                        m["gain_margin_db"],
                        m["phase_crossover_rad_s"],
                        m["phase_margin_deg"],
                        m["gain_crossover_rad_s"],
                        m["bandwidth_rad_s"],
                        m["stable"],
                    ),
                ),
                f"loop broken at the valve input; {s['operating_point']['description']}",
            ),  # fmt: skip
            *(
                (Bullets(tuple(s["operating_point"]["notes"])),)
                if s["operating_point"]["notes"]
                else ()
            ),  # fmt: skip
        ),
    )
    figures = Section("figures", "Figures", tuple(saved_figures(folder, _CAPTIONS).values()))
    findings = Section("findings", "Findings", (Bullets(tuple(_findings(s))),))
    return Report(
        f"Design Kp = {s['gains']['kp']:.4g}, Kd = {s['gains']['kd']:.4g}",
        f"saved from ehopt design (study {s['study']['from_study']})",
        (
            findings,
            design,
            responses,
            linear,
            figures,
            model_section(summary_family(s)),
            parameters_section(s),
            assumptions_section(s),
            provenance_section(s),
        ),
    )
