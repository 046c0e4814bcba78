"""Design report of a family NMPC study (`ehopt.mpc.family_study`), from its folder only.

The family is named in the summary (``family``); its units come from the family
(`ehopt.model.family.Family`: the position's display unit, such as the cylinder's mm,
the pressures' bar), never from this module.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path

from ehopt.model.families import FAMILIES
from ehopt.model.presets import family_of_table
from ehopt.report.document import Bullets, Report, Section, Table, Text
from ehopt.report.sections import figure, parameters_section, provenance_section

__all__ = ["build"]

LABELS = {
    "nmpc_full": "NMPC, full state (ideal)",
    "nmpc_measured": "NMPC, measured outputs",
    "pd_deployable": "deployable PD",
}


def _family(summary: Mapping):
    name = summary.get("family")
    return FAMILIES[name] if name in FAMILIES else family_of_table(summary["params"])


def _ms(v):
    return None if v is None else 1e3 * v


def _rows(results: Mapping, limits: Mapping, ratios: Mapping, pos_f: float) -> tuple:
    rows = []
    for sc, per in results.items():
        rows.append((sc, "time-optimal limit", _ms(limits[sc]["rise_time_s"]), 0.0, None, None,
                     None, None, None))  # fmt: skip
        for ctrl, row in per.items():
            rows.append((
                sc, LABELS.get(ctrl, ctrl), _ms(row["rise_time_s"]), row["overshoot_pct"],
                row["final_error_pct"], ratios.get(sc, {}).get(ctrl), row.get("cpu_ms_p50"),
                row.get("cpu_ms_p99"), row.get("fallbacks"),
            ))  # fmt: skip
    return tuple(rows)


def build(results_dir: str | Path, summary: Mapping | None = None) -> Report:
    """The report of a saved family NMPC study folder (nothing is solved or simulated)."""
    folder = Path(results_dir)
    if summary is None:
        summary = json.loads((folder / "summary.json").read_text())
    family = _family(summary)
    pos = family.position.quantity
    f, unit = pos.display_factor, pos.shown_unit
    p_units = sorted({q.shown_unit for q in family.states if q.unit == "Pa"})
    cfg, meas = summary["mpc_config"], summary["measured"]
    mcfg = meas["config"]
    steps = summary["steps"]
    nominal = summary["results"]["nominal"]
    sensors = ", ".join(meas["sensors"])
    setup = Section(
        "setup",
        "Controllers and set-up",
        (
            Text(
                f"Servo family: {family.name} ({summary.get('family_title', family.title)}). "
                f"Positions are shown in {unit} relative to the reference origin"
                + (f", pressures in {', '.join(p_units)}" if p_units else "")
                + ". Every closed loop runs on the exact plant (stick/slip friction, hard "
                "saturation); the NMPC predicts with the family's smoothed model on scaled "
                "states."
            ),
            Bullets(
                (
                    "Steps: "
                    + ", ".join(f"{sc} {f * a:+g} {unit}" for sc, a in steps.items())
                    + f", each over {1e3 * summary['t_final_s']:g} ms.",
                    f"NMPC, full state: Ts = {1e3 * cfg['dt_s']:g} ms, N = {cfg['horizon']} "
                    f"({1e3 * cfg['horizon_s']:g} ms), {cfg['integrator']}, real-time iteration "
                    f"with {cfg['qp_solver']}, soft no-overshoot rows (lead "
                    f"{1e3 * cfg['lead_time_s']:g} ms) and a full-braking terminal set "
                    f"({cfg['tail_steps']} points over {1e3 * cfg['tail_time_s']:g} ms); the "
                    "true state, no noise, no delay.",
                    f"NMPC, measured outputs: reads {sensors} through {meas['loop_description']}"
                    f"; an extended Kalman filter estimates the state and "
                    f"{meas['estimator']['disturbance'][0]} "
                    f"({meas['estimator']['disturbance'][1]}); {mcfg['delay_samples']} sample of "
                    f"delay compensated; bound tightened: lead {1e3 * mcfg['lead_time_s']:g} ms, "
                    f"tail lead {1e3 * mcfg['tail_lead_time_s']:g} ms, tail model "
                    f"{mcfg['tail_model'] or 'nominal'}.",
                    f"Deployable PD: kp = {summary['pd']['kp']:.4g}, kd = {summary['pd']['kd']:.4g}"
                    f" ({summary['pd']['source']}).",
                    "Computation: the Python RTI; its CPU time is recorded, not acted on "
                    f"(on_deadline = {cfg['on_deadline']}).",
                )
            ),
        ),
    )
    cols = ("step", "controller", "rise [ms]", "overshoot [%]", "final error [%]",
            "rise / limit", "CPU p50 [ms]", "CPU p99 [ms]", "fallbacks")  # fmt: skip
    metrics = Section(
        "metrics",
        "Nominal plant",
        (
            Table(
                cols,
                _rows(nominal, summary["time_optimal"], summary["rise_time_over_time_optimal"], f),
                "rise 10-90 %; overshoot and final error in % of the step",
            ),  # fmt: skip
            *(
                figure(folder, f"response_{sc}", f"{sc}: {pos.name} [{unit}] and valve command")
                for sc in steps
            ),  # fmt: skip
        ),
    )
    mm_rows = []
    for case, block in summary["mismatch_cases"].items():
        for sc, per in block["results"].items():
            for ctrl, row in per.items():
                mm_rows.append((case, sc, LABELS.get(ctrl, ctrl), _ms(row["rise_time_s"]),
                                row["overshoot_pct"], row["final_error_pct"]))  # fmt: skip
    mismatch = Section(
        "mismatch",
        "Plant off the model (models kept nominal)",
        (
            Bullets(
                tuple(f"{c}: {b['description']}" for c, b in summary["mismatch_cases"].items())
            ),
            Table(
                ("case", "step", "controller", "rise [ms]", "overshoot [%]", "final error [%]"),
                tuple(mm_rows),
            ),  # fmt: skip
            *(
                figure(folder, f"mismatch_{sc}", f"{sc}: measured-output NMPC, mismatch cases")
                for sc in steps
            ),  # fmt: skip
        ),
    )
    mc = summary["monte_carlo"]
    mc_rows = []
    for ctrl, per in mc["controllers"].items():
        for sc in steps:
            s = per[sc]
            rise = s["rise_time_s"]
            mc_rows.append((ctrl, sc, s["violations"], 100 * s["probability"],
                            100 * s["upper_95"], s["overshoot_pct"]["max"],
                            _ms(rise["p50"]), _ms(rise["p95"])))  # fmt: skip
    monte = Section(
        "monte_carlo",
        f"Monte Carlo over the uncertainty preset ({mc['draws']} draws)",
        (
            Table(("controller", "step", "draws > 0.1 %", "P [%]", "95 % bound [%]",
                   "max overshoot [%]", "rise p50 [ms]", "rise p95 [ms]"), tuple(mc_rows)),
            figure(folder, "monte_carlo", "overshoot over the draws"),
        ),
    )  # fmt: skip
    goals = summary["goals"]
    verdict = Section(
        "findings",
        "Findings and goals",
        (
            Bullets(tuple(summary["findings"])),
            Text(
                f"Goals: overshoot <= {goals['overshoot_pct']:g} % on every case: "
                + ("met" if goals["overshoot_met"] else "NOT met")
                + f"; rise within {goals['rise_ratio']:g}x the limit nominally: "
                + ("met" if goals["rise_met"] else "NOT met")
                + "."
            ),
        ),
    )
    return Report(
        f"NMPC comparison: {family.name} servo",
        summary["study"].get("description") or summary["study"]["name"],
        (verdict, setup, metrics, mismatch, monte, parameters_section(summary),
         provenance_section(summary)),
    )  # fmt: skip
