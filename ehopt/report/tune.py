"""Report of the ``tune_pd`` study (``results/tune_pd``), from its saved summary.

The certified PD gains and their exact step metrics against the time-optimal
limit, the constraints active at the optimum, loop margins, the exact (Kp, Kd)
landscape, the P-only baseline, IPOPT statistics of the continuation (and,
for studies with a ``[confidence_region]``, the region and the worst case over it), all
read from ``summary.json`` (written by `ehopt.tuning.study.run`) and the PNG
figures beside it. Nothing is solved or simulated here: numbers are only
formatted, and at most divided or compared with each other.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

from ehopt.report.document import Bullets, Report, Section, Table, Text
from ehopt.report.sections import model_section, saved_figures, summary_family
from ehopt.report.tune_deployable import (
    deployable_findings,
    deployable_section,
    overview_section,
    tradeoff_section,
)
from ehopt.report.tune_details import (
    assumptions_of,
    cols,
    design_blocks,
    family_of_summary,
    landscape_section,
    limit_section,
    limits_by_name,
    margins_section,
    method_section,
    num,
    parameters_of,
    pct,
    provenance_of,
    solver_section,
    step_unit,
)

_FIGURE_CAPTIONS = {
    "step_responses": "Step responses on the exact plant: PD, P and the time-optimal limit",
    "control_signals": "Amplifier output u (after saturation) and the time-optimal drive",
    "landscape": "Worst-case rise time and overshoot over (Kp, Kd) on the batched exact "
    "plant; NLP optimum starred",
    "sample_time_tradeoff": "Deployable design: certified rise time and gains vs sample time",
}


def _scenario_findings(pd: Mapping, limits: Mapping[str, Mapping]) -> list[str]:
    items = []
    for row in pd["scenarios"]:
        lim = limits.get(row["name"])
        ratio = row.get("ratio_to_time_optimal")
        if ratio is None or lim is None:
            items.append(
                f"{row['name']}: exact rise {num(row['rise_time_s'])}; no time-optimal limit "
                "to compare with (not computed or not solved)."
            )
            continue
        text = (
            f"{row['name']}: exact rise {num(row['rise_time_s'])} = {ratio:.4f} x the "
            f"time-optimal limit {num(lim['rise_time_s'])}. The PD drive is at full saturation "
            f"until {num(row.get('saturated_until_s'))} and reverses at "
            f"{num(row.get('braking_starts_s'))}; the time-optimal drive reverses at "
            f"{num(lim.get('braking_starts_s'))} (its t90 {num(lim['t90_s'])})."
        )
        replay = lim.get("exact_open_loop_replay") or {}
        if ratio < 1 and replay.get("rise_time_s") is not None:
            gap = replay["rise_time_s"] / lim["rise_time_s"] - 1
            within = 1 - ratio <= abs(gap)
            text += (
                f" A ratio below 1 ({100 * (1 - ratio):.2g} % faster) is "
                + ("within" if within else "larger than")
                + f" the gap between the smooth OCP and its exact open-loop replay "
                f"({100 * gap:+.2g} %, replay rise {num(replay['rise_time_s'], 5)}): the limit is "
                "itself computed on a collocation grid with smoothed nonlinearities."
            )
        items.append(text)
    return items


def _p_finding(s: Mapping) -> str | None:
    p = s.get("p")
    if p is None:
        return None
    if p["is_design"]:
        return f"P-only baseline (Kd = 0): Kp = {p['kp']:.6g}, certified; see the design table."
    worst = max((r["overshoot_pct"] or 0.0) for r in p["scenarios"])
    text = (
        f"P-only baseline (Kd = 0) is not a design: IPOPT {p['solver']['status']} after "
        f"{p['solver']['iterations']} iterations; its last iterate Kp = {p['kp']:.4g} "
        f"overshoots up to {worst:.3g} % on the exact plant. The final-error tolerance needs "
        f"Kp >= {p['nlp']['kp_lower_bound']:.4g} (stall bound), while a P loop on this plant "
        "overshoots far below that gain"
    )
    line = (s.get("landscape") or {}).get("p_line") or {}
    if line.get("largest_kp_without_overshoot") is not None:
        reach = "reaches" if line["it_rises_on_all_scenarios"] else "does not reach"
        text += (
            f" (exact Kd = 0 scan: the largest Kp without overshoot is "
            f"{line['largest_kp_without_overshoot']:.3g}, whose response {reach} 90 % of every "
            f"step and stalls up to {line['its_final_error_pct']:.3g} % short)"
        )
    return text + "; velocity feedback is what allows a stiff position gain without overshoot."


def _margins_text(m: Mapping | None) -> str:
    if not m or "error" in m:
        return "not available" + (f" ({m['error']})" if m else "")

    def g(key: str, digits: int) -> str:  # None: an infinite margin or no crossover
        return "inf" if m.get(key) is None else f"{m[key]:.{digits}g}"

    return (
        f"phase margin {g('phase_margin_deg', 4)} deg at {g('gain_crossover_rad_s', 4)} rad/s, "
        f"gain margin {g('gain_margin_db', 3)} dB, stability margin min|1+L| = "
        f"{g('stability_margin', 3)}, closed loop {'stable' if m['stable'] else 'UNSTABLE'}"
    )


def _findings(s: Mapping) -> Section:
    pd, o, v = s["pd"], s["options"], s["verdict"]
    sv = pd["solver"]
    items = [
        f"Verdict: {'PASSED' if v['passed'] else 'FAILED'} — {v['message']}.",
        f"PD design: Kp = {pd['kp']:.6g}, Kd = {pd['kd']:.6g} (IPOPT {sv['status']}, "
        f"{sv['iterations']} iterations), "
        + ("certified on the exact plant." if pd["is_design"] else "NOT a certified design."),
        *_scenario_findings(pd, limits_by_name(s)),
        *deployable_findings(s),
    ]
    for row in pd["scenarios"]:
        items.append(
            f"{row['name']}: exact overshoot {pct(row['overshoot_pct'])} (allowed "
            f"{o['certify_overshoot_pct']:g} %), final error {pct(row['final_error_pct'])} "
            f"(allowed ±{o['final_error_pct']:g} %; analytic stall bound at this Kp "
            f"{pct(row['stall_error_bound_pct'])}), {row['exact_events']} stick/slip events."
        )
    items += [f"Certification: {r}" for r in pd["certification_reasons"]]
    stall = s["stall"]
    v_stall = min(stall["stall_voltage_V"].values())
    part = family_of_summary(s).moving_part
    if v_stall > 0:
        items.append(
            f"Friction stall: at rest the {part} stays stuck while |u| <= "
            f"{v_stall:.4g} V, so a P/PD loop stops up to "
            f"stall_voltage/(|Ka| Kp Ks) short of the target; the {o['final_error_pct']:g} % "
            f"tolerance needs Kp >= {stall['kp_lower_bound_for_tolerance']:.4g} "
            "(a bound in the NLP)."
        )
    else:
        items.append(
            f"Friction stall: the {part} has no static stall band (any valve opening breaks "
            "it away in the end), so the NLP has no stall bound on Kp; the final errors "
            "above are the exact plant's at t_final, stuck by stiction while the pressures "
            "build."
        )
    items.append(f"PD margins (linearised at rest): {_margins_text(s['margins']['pd'])}.")
    p_text = _p_finding(s)
    if p_text:
        items.append(p_text)
    land = s.get("landscape")
    best = (land or {}).get("best_feasible_grid_point")
    if best:
        worst = max(r["rise_time_s"] for r in pd["scenarios"])
        items.append(
            f"Landscape check ({len(land['kp'])} x {len(land['kd'])} grid on the batched "
            "exact plant, the fastest feasible points again on the event-driven exact model): "
            f"the fastest feasible grid point is Kp = {best['kp']:.4g}, "
            f"Kd = {best['kd']:.4g} with worst rise {num(best['rise_s'])}; the NLP optimum's "
            f"worst exact rise is {num(worst)}."
        )
    return Section("findings", "Findings", (Bullets(tuple(items)),))


# ----------------------------------------------------------------------------- region


def _region_value(value: float, centre: float) -> str:
    """A corner value with its offset from the centre (intervals can be 1e-4 relative)."""
    if value == centre:
        return f"{value:.6g}"
    rel = f" ({100 * (value / centre - 1):+.3g} %)" if centre else ""
    return f"{value:.6g}{rel}"


def _region(s: Mapping) -> tuple[Section, ...]:
    """The confidence region the scenarios span, and the design's worst case over it."""
    r = s.get("confidence_region")
    if r is None:
        return ()
    names, units, c = r["parameters"], r["units"], r["centre"]
    text = Text(
        f"The scenarios span the {100 * r['level']:g} % confidence box of "
        f"{', '.join(names)} identified in {r['experiment']!r} of {r['file']} ({r['format']}): "
        f"the centre is the estimates, the corners estimate ± {r['z']:.4g} std (each side the "
        f"two-sided per-parameter interval); the other parameters keep the study's values. "
        f"Every step is a scenario at each of the {len(r['points'])} points: "
        f"{len(r['scenarios'])} scenarios in the min-max and in the certification."
    )
    rows = tuple(
        (
            p["label"],
            *(_region_value(p["values"][n], c[n]) for n in names),
            ", ".join(f"{n} {p['unclipped'][n]:.4g} -> {p['values'][n]:.4g}" for n in p["clipped"])
            or "no",
        )
        for p in r["points"]
    )
    table = Table(
        ("point", *(f"{n} [{units[n]}]" for n in names), "clipped to the physical range"),
        rows,
        "; ".join(
            f"{n}: std {r['std'][n]:.4g}, half-width {r['half_width'][n]:.4g}, physical range "
            f"[{r['valid_range'][n][0]:.4g}, {r['valid_range'][n][1]:.4g}] {units[n]}"
            for n in names
        ),
    )
    pd = {row["name"]: row for row in s["pd"]["scenarios"]}
    steps: dict[str, list[Mapping]] = {}
    for sc in r["scenarios"]:
        steps.setdefault(sc["scenario"], []).append(sc)
    items = []
    for step, members in steps.items():
        centre = next(pd[m["name"]] for m in members if m["point"] == r["points"][0]["label"])
        rises = [(pd[m["name"]]["rise_time_s"], m["point"]) for m in members]
        if any(t is None for t, _ in rises):
            worst = ", ".join(p for t, p in rises if t is None)
            rise = f"no 10-90 % rise at {worst}"
        else:
            t, p = max(rises)
            rise = (
                f"worst {num(t, 5)} at {p}, {100 * (t / centre['rise_time_s'] - 1):+.3g} % on the "
                f"centre's {num(centre['rise_time_s'], 5)}"
            )
        over, p_over = max((pd[m["name"]]["overshoot_pct"] or 0.0, m["point"]) for m in members)
        over_text = f"largest overshoot {pct(over)} at {p_over}" if over > 0 else "no overshoot"
        failed = [m["point"] for m in members if not pd[m["name"]]["passed"]]
        items.append(
            f"{step}: PD exact rise {rise}; {over_text}; "
            + (
                f"outside the overshoot or final-error tolerance at {', '.join(failed)}."
                if failed
                else f"within the overshoot and final-error tolerances at all {len(members)} "
                "points."
            )
        )
    items += [
        f"{n}: the fit flags it not identifiable from those data (its interval is wide or "
        "unreliable)."
        for n in names
        if r["identifiable"].get(n) is False
    ]
    if r["clipped_points"]:
        items.append(
            f"Clipped corners: {', '.join(r['clipped_points'])} (the box leaves the physically "
            "possible range there; the clipped value is what was tuned)."
        )
    return (
        Section("confidence_region", "Confidence region", (text, table, Bullets(tuple(items)))),
    )


# ----------------------------------------------------------------------------- design


def _design_cols(unit: str):
    return cols(
        f"design; scenario; step [{unit}]; exact rise [s]; limit [s]; rise / limit; "
        "overshoot [%]; final error [%]; settling [s]; smooth rise [s]; "
        "NLP rise [s]; exact - smooth rise [s]; passed"
    )


def _design_rows(block: Mapping, limits: Mapping[str, Mapping], factor: float = 1.0) -> list:
    return [
        (
            block["label"],
            row["name"],
            row["amplitude"] * factor,
            row["rise_time_s"],
            (limits.get(row["name"]) or {}).get("rise_time_s"),
            row.get("ratio_to_time_optimal"),
            row["overshoot_pct"],
            row["final_error_pct"],
            row["settling_time_s"],
            row["smooth"]["rise_time_s"],
            row["nlp_rise_time_s"],
            row["gap_exact_minus_smooth"]["rise_time_s"],
            row["passed"],
        )
        for row in block["scenarios"]
    ]


def _design(s: Mapping) -> Section:
    limits = limits_by_name(s)
    designs = design_blocks(s)
    unit, factor = step_unit(s)
    rows = [r for block in designs for r in _design_rows(block, limits, factor)]
    notes = []
    p = s.get("p")
    if p is not None and not p["is_design"]:
        notes.append("The P rows are the last iterate of a failed NLP, not a design.")
    tol = s["options"]["certify_overshoot_pct"]
    fast = [
        f"{b['label']} on {r['name']}"
        for b in designs
        for r in b["scenarios"]
        if (r.get("ratio_to_time_optimal") or 1) < 1 and (r["overshoot_pct"] or 0) > tol
    ]
    if fast:
        notes.append(
            f"Below the limit with overshoot ({', '.join(fast)}): the limit is the fastest rise "
            "without overshoot, so it does not bound an overshooting response."
        )
    return Section(
        "design",
        "Design: exact step metrics per scenario",
        (
            Text(
                "Exact plant: stick/slip friction, hard saturation, deadband. Rise 10-90 %, "
                "settling into a 2 % band, overshoot and final error in % of the step. "
                "Limit = time-optimal rise time (any controller within ±u_max); smooth = the "
                "NLP's smoothed model simulated by CVODES; NLP = the crossing-time variables "
                "of the NLP."
            ),
            Table(
                _design_cols(unit),
                tuple(rows),
                "; ".join(f"{b['label']}: Kp = {b['kp']:.6g}, Kd = {b['kd']:.6g}" for b in designs)
                + "; passed = certified on the exact plant",
            ),
            *([Bullets(tuple(notes))] if notes else []),
        ),
    )


def _constraints(s: Mapping) -> Section:
    blocks: list = [
        Text(
            "Constraints of the NLP with a non-negligible multiplier at the solution (read "
            "from IPOPT's multipliers by the tuner); the others (Kp and Kd bounds, final error, "
            "first crossings) are inactive unless listed."
        )
    ]
    for block in design_blocks(s):
        active = block["active_constraints"]
        if active:
            blocks += [Text(f"{block['label']}:"), Bullets(tuple(active))]
        elif not block["success"]:
            blocks.append(Text(f"{block['label']}: the NLP did not converge, so none are known."))
        else:
            blocks.append(Text(f"{block['label']}: none reported."))
    o, pd = s["options"], s["pd"]
    lo = pd["nlp"]["kp_lower_bound"]
    blocks.append(
        Bullets(
            (
                f"Kp bounds [{lo:.4g} (stall bound), {o['kp_max']:g}], Kd bounds "
                f"[0, {o['kd_max']:g}]; the PD optimum Kp = {pd['kp']:.6g}, Kd = "
                f"{pd['kd']:.6g}.",
                f"No overshoot: y <= 100 % at every grid point, the NLP's bound lowered by "
                f"{o['overshoot_margin_pct']:.3g} % of the step; certified on the exact plant "
                f"to {o['certify_overshoot_pct']:g} %.",
                *(
                    f"Tightening round {k + 1}: the exact overshoot exceeded the tolerance by "
                    f"{t['exact_overshoot_excess_pct']:.3g} %, so the NLP's margin became "
                    f"{t['new_margin_pct']:.3g} % and it was re-solved from the design."
                    for k, t in enumerate(s["overshoot_tightening"])
                ),
            )
        )
    )
    return Section("constraints", "Constraints active at the optimum", tuple(blocks))


def build(results_dir: Path, summary: Mapping) -> Report:
    """The ``tune_pd`` report; figures read from ``results_dir`` (every PNG there)."""
    s = summary
    # the landscape is summarised, so its figure must be there; it sits with its numbers,
    # every other PNG goes to "figures"
    own = {"landscape"} if s.get("landscape") is not None else set()
    if s.get("sample_time_tradeoff"):
        own.add("sample_time_tradeoff")
    figs = saved_figures(results_dir, _FIGURE_CAPTIONS, required=own)
    rest = tuple(f for st, f in figs.items() if st not in own)
    mode = (
        "--quick run (coarse grids, not a result to quote)" if s["study"]["quick"] else "full run"
    )
    verdict = "PASSED" if s["verdict"]["passed"] else "FAILED"
    return Report(
        f"PD tuning: fastest rise without overshoot ({s['study']['name']})",
        f"Study tune_pd, {mode}, verdict {verdict}. Every number below is read from the saved "
        "summary.json.",
        tuple(
            section
            for section in (
                _findings(s),
                overview_section(s),
                deployable_section(s),
                tradeoff_section(s, figs),
                *_region(s),
                _design(s),
                _constraints(s),
                limit_section(s),
                margins_section(s),
                landscape_section(s, figs),
                Section("figures", "Figures", rest),
                solver_section(s),
                model_section(summary_family(s)),
                parameters_of(s),
                assumptions_of(s),
                method_section(s),
                provenance_of(s),
            )
            if section is not None
        ),
    )
