"""Report of the ``reproduce_paper`` study (``results/paper``), from its saved summary.

Every number is read from ``summary.json``; the text around it only states
which saved quantity it is. Nothing is simulated here.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

from ehopt.report.document import Bullets, Report, Section, Table, Text
from ehopt.report.sections import (
    assumptions_section,
    figure,
    model_section,
    parameters_section,
    provenance_section,
)

# Figures about friction go to the friction section, the rest to the responses.
_FRICTION_FIGURES = ("p_final_error_vs_kp", "p_step_friction", "p_step_paper_rise")
_FIGURE_TEXT = {
    "p_final_error_vs_kp": (
        "Error at the end of the P-control step vs Kp on the gain grid, Table 1 friction and "
        "Tc = 0, with the stall band; dotted lines mark the chosen no-overshoot gains"
    ),
}


def _pct(x: float | None) -> str:
    return "n/a" if x is None else f"{x:.3g} %"


def _num(x: float | None, unit: str = "", digits: int = 4) -> str:
    if x is None:
        return "n/a"
    return f"{x:.{digits}g}" + (f" {unit}" if unit else "")


def _findings(s: Mapping) -> Section:
    claims = s["claims"]
    yes = [c for c in claims if c["reproduced"]]
    unchecked = [c for c in claims if not c["reproduced"] and c["model_value"] is None]
    no = [c for c in claims if not c["reproduced"] and c["model_value"] is not None]
    items = [
        f"{len(yes)} of {len(claims)} claims of the paper are reproduced by the exact model, "
        f"{len(no)} are not, {len(unchecked)} cannot be checked."
    ]
    items += [
        f"Not reproduced: {c['claim']}. Paper: {c['paper_value']}; model: {c['model_value']}."
        for c in no
    ]
    items += [f"Cannot be checked: {c['claim']}. {c['note']}" for c in unchecked]
    items += [f"Reproduced: {c['claim']}. Model: {c['model_value']}." for c in yes]
    fr = s["friction"]
    at, at0 = fr["at_p_gain"], fr["at_p_gain_tc0"]
    items.append(
        f"Coulomb friction is what the paper's P-control result leaves out: the motor breaks "
        f"away only above {fr['breakaway_voltage_V']:.3g} V at the valve, so at the chosen "
        f"Kp = {at['kp']:.4g} the P loop can stick anywhere within "
        f"{at['stall_band_rad']:.3g} rad of the target; the no-overshoot gain of the "
        f"frictionless plant (Kp = {at0['kp']:.4g}) ends {_pct(at0['final_error_pct_table1'])} "
        f"short with Table 1 friction and {_pct(at0['final_error_pct_tc0'])} without it."
    )
    return Section("findings", "Findings", (Bullets(tuple(items)),))


def _assumption_texts(s: Mapping) -> list[str]:
    """Study-specific assumptions saved in ``summary['assumptions']`` (not parameters)."""
    return [
        f"{name.replace('_', ' ')}: {value}"
        for name, value in s["assumptions"].items()
        if not isinstance(value, Mapping)
    ]


def _saturation_effects(s: Mapping) -> list[str]:
    """Where the assumed u_max acted: scenarios whose amplifier voltage saturated."""
    u_max = s["params"]["u_max"]
    hit = {n: sc for n, sc in s["scenarios"].items() if sc["saturated_fraction"] > 0}
    free = [n for n in s["scenarios"] if n not in hit]
    lines = [
        f"u_max = {u_max:g} V: |u| saturated in {name} for {sc['saturated_fraction']:.0%} of "
        f"the {sc['t_final_s']:g} s run"
        for name, sc in hit.items()
    ]
    if free:
        peak = max(s["scenarios"][n]["max_abs_u_V"] for n in free)
        lines.append(
            f"u_max = {u_max:g} V never limited {', '.join(free)} (largest |u| there "
            f"{peak:.3g} V): they would be the same for any u_max above that."
        )
    beta = s["params"]["beta"]
    if beta == 0:
        lines.append(
            "beta = 0 V: no deadband in any run; this study did not vary beta, so its "
            "effect is not computed here."
        )
    return lines


def _parameters(s: Mapping) -> Section:
    base = parameters_section(s)
    p = s["params"]
    extra = [
        f"Breakaway valve voltage Tc*Le/(Vm*|Kx|) = {s['breakaway_voltage_V']:.4g} V "
        "(below it a motor at rest does not move)."
    ]
    if p["Ka"] < 0:
        extra.append(
            f"Ka = {p['Ka']:g} (Table 1), so the control signal u is negative while the load "
            "moves towards a larger angle."
        )
    return Section(base.key, base.title, (*base.blocks, Bullets(tuple(extra))))


def _gains(s: Mapping) -> Section:
    g = s["gain_selection"]
    p, p0, slow, pd = (
        g["p_control"],
        g["p_control_tc0"],
        g["p_control_paper_rise_tc0"],
        g["pd_control"],
    )
    rows = (
        ("P-control", p["kp"], p["kd"], p["rule"]),
        ("P-control, Tc = 0 plant", p0["kp"], p0["kd"], p0.get("note", p0["rule"])),
        ("P-control with the paper's rise time, Tc = 0 plant", slow["kp"], 0.0, slow["rule"]),
        ("PD (velocity feedback)", pd["kp"], pd["kd"], pd["rule"]),
    )
    close = pd["closest_to_paper_rise"]
    notes = [
        f"P bracket of the bisection: Kp in [{p['bracket'][0]:.4g}, {p['bracket'][1]:.4g}] "
        f"(last grid value without, first with overshoot).",
        f"PD grid pair closest to the paper's rise time: Kp = {close['kp']:.4g}, "
        f"Kd = {close['kd']:.4g}, rise {_num(close['rise_time_s'], 's', 3)}, overshoot "
        f"{_pct(close['overshoot_pct'])}.",
    ]
    if pd["on_grid_edge"]:
        notes.append(
            "The chosen PD pair lies on the edge of its grid: a wider grid could find a "
            "faster pair (the NLP tuning of tune_pd is the proper search)."
        )
    return Section(
        "gains",
        "Gain selection (the paper gives no gains)",
        (
            Table(("design", "Kp", "Kd", "rule"), rows, "Kp, Kd dimensionless"),
            Bullets(tuple(notes)),
        ),
    )


def _claims(s: Mapping) -> Section:
    th = s["thresholds"]
    text = (
        f"Judging thresholds: 'no overshoot' = at most {th['no_overshoot_pct']:g} % of the step; "
        f"'zero error' = |final error| at most {th['zero_error_pct']:g} % of the step; "
        f"'about' = within {th['rise_time_relative_tolerance']:.0%}; 'improving the rise time' "
        f"= Kp multiplied by {th['faster_gain_factor']:g}."
    )
    rows = tuple(
        (c["claim"], c["paper_value"], c["model_value"], c["reproduced"], c["note"])
        for c in s["claims"]
    )
    return Section(
        "claims",
        "Claims of the paper",
        (Text(text), Table(("claim", "paper", "model", "reproduced", "note"), rows)),
    )


def _scenarios(s: Mapping) -> Section:
    step_rows, track_rows = [], []
    for name, sc in s["scenarios"].items():
        head = (name, sc["controller"], sc["kp"], sc["kd"], sc["plant"], sc["reference"])
        tr = sc["tracking"]
        if sc["metrics_kind"] == "step":
            m = sc["metrics"]
            step_rows.append(
                (
                    *head,
                    m["rise_time_s"],
                    m["overshoot_pct"],
                    m["settling_time_s"],
                    m["final_error_pct"],
                    tr["iae"],
                    tr["rms_error"],
                    sc["max_abs_u_V"],
                    100 * sc["saturated_fraction"],
                    sc["figure"],
                )
            )
        else:
            track_rows.append(
                (
                    *head,
                    tr["iae"],
                    tr["rms_error"],
                    tr["max_abs_error"],
                    tr["final_abs_error"],
                    sc["max_abs_u_V"],
                    100 * sc["saturated_fraction"],
                    sc["figure"],
                )
            )
    cols = ("scenario", "controller", "Kp", "Kd", "plant", "reference")
    blocks = [
        Table(
            (
                *cols,
                "rise [s]",
                "overshoot [%]",
                "settling [s]",
                "final error [%]",
                "IAE [rad s]",
                "RMS error [rad]",
                "max |u| [V]",
                "saturated [%]",
                "figure",
            ),
            tuple(step_rows),
            "Step scenarios: rise 10-90 %, settling into a 2 % band, errors in % of the step; "
            "– = not reached (the response did not rise to 90 % or did not settle)",
        ),
        Table(
            (
                *cols,
                "IAE [rad s]",
                "RMS error [rad]",
                "max |error| [rad]",
                "final |error| [rad]",
                "max |u| [V]",
                "saturated [%]",
                "figure",
            ),
            tuple(track_rows),
            "Tracking scenarios (sine, ramp): errors of theta_load against the reference",
        ),
    ]
    return Section("metrics", "Metrics per controller and scenario", tuple(blocks))


def _solver(s: Mapping) -> Section:
    rows = []
    for name, sc in s["scenarios"].items():
        st = sc["stats"]
        rows.append(
            (
                name,
                sc["success"],
                st.get("integrator"),
                st.get("rtol"),
                st.get("integrator_calls"),
                sc["friction_events"],
                st.get("wall_time_s"),
            )
        )
    return Section(
        "solver",
        "Solver statistics",
        (
            Table(
                (
                    "scenario",
                    "success",
                    "integrator",
                    "rtol",
                    "integrator calls",
                    "stick/slip events",
                    "wall time [s]",
                ),
                tuple(rows),
                "Exact model: CVODES between friction events; wall time of the recorded run",
            ),
        ),
    )


def _friction(s: Mapping, figures: list) -> Section:
    fr = s["friction"]
    rows = []
    for key in ("at_p_gain", "at_p_gain_tc0", "at_paper_rise_gain"):
        r = fr[key]
        rows.append(
            (
                r["gain"],
                r["kp"],
                r["initial_drive_V"],
                r["stall_band_rad"],
                r["rise_time_s_table1"],
                r["rise_time_s_tc0"],
                r["overshoot_pct_table1"],
                r["overshoot_pct_tc0"],
                r["final_error_pct_table1"],
                r["final_error_pct_tc0"],
            )
        )
    table = Table(
        (
            "P gain",
            "Kp",
            "initial drive [V]",
            "stall band [rad]",
            "rise, Table 1 [s]",
            "rise, Tc = 0 [s]",
            "overshoot, Table 1 [%]",
            "overshoot, Tc = 0 [%]",
            "final error, Table 1 [%]",
            "final error, Tc = 0 [%]",
        ),
        tuple(rows),
        f"1 rad step under P-control with Table 1 friction (Tc = {s['params']['Tc']:g} N m) "
        f"and with Tc = 0; breakaway voltage {fr['breakaway_voltage_V']:.4g} V; initial drive "
        "= |Ka|*Kp*Ks*(1 rad); – = did not rise to 90 %",
    )
    return Section("friction", "Friction findings", (Text(fr["explanation"]), table, *figures))


def _figure_caption(stem: str, s: Mapping) -> str:
    shown = [
        f"{name}: {sc['controller']}, Kp = {sc['kp']:.4g}"
        + (f", Kd = {sc['kd']:.4g}" if sc["kd"] else "")
        + f", {sc['plant']}, {sc['reference']}"
        for name, sc in s["scenarios"].items()
        if sc["figure"] == f"{stem}.png"
    ]
    if shown:
        return "; ".join(shown)
    return _FIGURE_TEXT.get(stem, stem)


def build(results_dir: Path, s: Mapping) -> Report:
    """The ``reproduce_paper`` report; figures read from ``results_dir``."""
    stems = [name.removesuffix(".png") for name in s["figures"]]
    figs = {st: figure(results_dir, st, _figure_caption(st, s)) for st in stems}
    friction_figs = [figs[st] for st in _FRICTION_FIGURES if st in figs]
    response_figs = [f for st, f in figs.items() if st not in _FRICTION_FIGURES]
    mode = "--quick run (coarse grids, short horizons)" if s["quick"] else "full run"
    return Report(
        "Reproduction of the paper's Figs. 3-12 (exact model)",
        f"Study reproduce_paper, {mode}. {s['description']} Every number below is read from "
        "the runs recorded in summary.json.",
        (
            _findings(s),
            model_section(),
            _parameters(s),
            assumptions_section(s, _saturation_effects(s), _assumption_texts(s)),
            _gains(s),
            _claims(s),
            _scenarios(s),
            Section(
                "figures",
                "Responses (Figs. 3-12 of the paper)",
                (
                    Text("Each figure shows the load angle and the control signal u."),
                    *response_figs,
                ),
            ),
            _friction(s, friction_figs),
            _solver(s),
            provenance_section(s),
        ),
    )
