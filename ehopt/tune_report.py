"""Markdown design report of the tuning study, written from its summary dict only.

Nothing is computed here beyond formatting and ratios of numbers already in
the summary (``ehopt.tune_study.run`` builds it), so the report always
agrees with ``summary.json``.
"""

from __future__ import annotations

import math


def _f(value, digits: int = 4, scale: float = 1.0, unit: str = "") -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "–"
    return f"{value * scale:.{digits}g}{unit}"


def _ms(value) -> str:
    return _f(value, 5, 1e3)


def _design_table(block: dict, limits: list[dict]) -> list[str]:
    lines = [
        "| scenario | step [rad] | exact rise [ms] | limit [ms] | ratio | overshoot [%] "
        "| final error [%] | settling 2 % [ms] | smooth rise [ms] | NLP rise [ms] "
        "| gap exact−smooth rise [ms] |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for i, row in enumerate(block["scenarios"]):
        lim = limits[i]["rise_time_s"] if i < len(limits) else None
        gap = row["gap_exact_minus_smooth"]["rise_time_s"]
        lines.append(
            f"| {row['name']} | {row['amplitude']:+g} | {_ms(row['rise_time_s'])} | {_ms(lim)} "
            f"| {_f(row['ratio_to_time_optimal'], 4)} | {_f(row['overshoot_pct'], 3)} "
            f"| {_f(row['final_error_pct'], 3)} | {_ms(row['settling_time_s'])} "
            f"| {_ms(row['smooth']['rise_time_s'])} | {_ms(row['nlp_rise_time_s'])} "
            f"| {_f(gap, 3, 1e3)} |"
        )
    return lines


def _margins_line(m: dict | None) -> str:
    if not m or "error" in m:
        return "margins: not available" + (f" ({m['error']})" if m else "")
    return (
        f"phase margin {_f(m['phase_margin_deg'], 4)} deg at {_f(m['gain_crossover_rad_s'], 4)} "
        f"rad/s, gain margin {_f(m['gain_margin_db'], 3)} dB, stability margin "
        f"min|1+L| = {_f(m['stability_margin'], 3)}, closed loop "
        f"{'stable' if m['stable'] else 'UNSTABLE'} (linearised at rest, slip-side friction)"
    )


def _p_line_text(land: dict | None) -> str:
    line = (land or {}).get("p_line")
    if not line or line.get("largest_kp_without_overshoot") is None:
        return ""
    rises = "reaches" if line["it_rises_on_all_scenarios"] else "does not reach"
    return (
        f" (exact Kd = 0 scan: the largest Kp without overshoot is "
        f"{line['largest_kp_without_overshoot']:.3g}, whose response {rises} 90 % of every step "
        f"and stalls up to {line['its_final_error_pct']:.3g} % short)"
    )


def report_markdown(summary: dict, figures: list[str]) -> str:
    """The report text (Markdown) for a tuning-study summary."""
    s = summary
    o, pd, p = s["options"], s["pd"], s.get("p")
    limits = s.get("time_optimal") or []
    out = [f"# PD tuning: {s['study']['name']}", ""]
    if s["study"].get("description"):
        out += [s["study"]["description"], ""]
    out += [
        f"**Verdict: {'PASSED' if s['verdict']['passed'] else 'FAILED'}** — "
        f"{s['verdict']['message']}",
        "",
        f"Study file: `{s['study']['source']}`; preset `{s['study']['preset']}`"
        + ("; **quick mode** (coarse grids, not a result to quote)" if s["study"]["quick"] else ""),
        "",
        "## Design (exact plant: stick/slip friction, hard saturation, deadband)",
        "",
        f"PD: **Kp = {pd['kp']:.6g}, Kd = {pd['kd']:.6g}** (IPOPT {pd['solver']['status']}, "
        f"{pd['solver']['iterations']} iterations, {pd['solver']['solve_time_s']:.2f} s in IPOPT, "
        f"{pd['solver']['wall_time_s']:.2f} s with setup).",
        "",
        *_design_table(pd, limits),
        "",
        "Ratio = exact rise time / time-optimal rise time (the physical limit, any controller "
        "within ±u_max). Smooth = the NLP's smoothed model simulated by CVODES; NLP = the "
        "crossing-time variables of the NLP.",
        "",
        "### Constraints active at the optimum",
        "",
    ]
    out += [f"- {a}" for a in pd["active_constraints"]] or ["- none reported"]
    out += ["", "### Findings", ""]
    findings = []
    for i, row in enumerate(pd["scenarios"]):
        r = row.get("ratio_to_time_optimal")
        if r is not None:
            lim = limits[i]
            findings.append(
                f"{row['name']}: the PD rise time is {r:.4f} × the time-optimal limit "
                f"({_ms(row['rise_time_s'])} ms vs {_ms(lim['rise_time_s'])} ms). The PD drive "
                f"is at full saturation until {_ms(row.get('saturated_until_s'))} ms and "
                f"reverses at {_ms(row.get('braking_starts_s'))} ms; the time-optimal drive "
                f"reverses at {_ms(lim.get('braking_starts_s'))} ms (its t90: "
                f"{_ms(lim['t90_s'])} ms)."
            )
    for row in pd["scenarios"]:
        findings.append(
            f"{row['name']}: exact overshoot {_f(row['overshoot_pct'], 3)} % (allowed "
            f"{o['certify_overshoot_pct']:g} %), final error {_f(row['final_error_pct'], 3)} % "
            f"(allowed ±{o['final_error_pct']:g} %; analytic stall bound at this Kp "
            f"{_f(row['stall_error_bound_pct'], 3)} %), {row['exact_events']} stick/slip events."
        )
    stall = s["stall"]
    findings.append(
        f"Friction stall: at rest the motor stays stuck while |u| <= "
        f"{_f(min(stall['stall_voltage_V'].values()), 4)} V, so a P/PD loop stops up to "
        f"stall_voltage/(|Ka| Kp Ks) short of the target; the {o['final_error_pct']:g} % tolerance "
        f"needs Kp >= {stall['kp_lower_bound_for_tolerance']:.4g} (imposed in the NLP as a bound)."
    )
    findings.append("PD margins: " + _margins_line(pd["margins"]) + ".")
    if o["phase_margin_deg"] is not None and pd["nlp"]["crossover_rad_s"]:
        findings.append(
            f"The NLP's phase-margin constraint (PM >= {o['phase_margin_deg']:g} deg, crossover "
            f"variable {_f(pd['nlp']['crossover_rad_s'][0], 5)} rad/s) agrees with "
            f"python-control's margins above."
        )
    if p is not None:
        if p["is_design"]:
            findings.append(
                f"P-only baseline: Kp = {p['kp']:.5g} (certified); see the table below."
            )
        else:
            worst = max((r["overshoot_pct"] or 0.0) for r in p["scenarios"])
            findings.append(
                f"P-only baseline (Kd = 0) is **not a design**: IPOPT {p['solver']['status']} "
                f"after {p['solver']['iterations']} iterations; its last iterate Kp = "
                f"{p['kp']:.4g} overshoots up to {worst:.3g} % on the exact plant. Reason: the "
                f"final-error tolerance needs Kp >= {p['nlp']['kp_lower_bound']:.4g} "
                f"(stall bound), "
                f"while a P loop on this plant overshoots far below that gain"
                + _p_line_text(s.get("landscape"))
                + "; velocity feedback is what allows a stiff position gain without overshoot."
            )
    land = s.get("landscape")
    if land and land.get("best_feasible_grid_point"):
        b = land["best_feasible_grid_point"]
        findings.append(
            f"Landscape check ({len(land['kp'])} × {len(land['kd'])} exact simulations per "
            f"scenario): the fastest feasible grid point is Kp = {b['kp']:.4g}, Kd = {b['kd']:.4g} "
            f"with worst rise {_ms(b['rise_s'])} ms; the NLP optimum's worst exact rise is "
            f"{_ms(max(r['rise_time_s'] for r in pd['scenarios']))} ms."
        )
    out += [f"- {f}" for f in findings]
    if p is not None:
        out += [
            "",
            "### P-only baseline (Kd = 0)"
            + ("" if p["is_design"] else " — last iterate, not a design"),
            "",
        ]
        out += _design_table(p, limits)
    if limits:
        out += [
            "",
            "## Physical limit (time-optimal control, ehopt.optimal)",
            "",
            "| scenario | step [rad] | min rise [ms] | t10 [ms] | t90 [ms] "
            "| arrival of that trajectory [ms] "
            "| min arrival at rest [ms] | slew bound [ms] | status |",
            "|---|---|---|---|---|---|---|---|---|",
        ]
        for row in limits:
            st = row.get("rise_solver") or {}
            out.append(
                f"| {row['name']} | {row['amplitude']:+g} | {_ms(row['rise_time_s'])} "
                f"| {_ms(row['t10_s'])} | {_ms(row['t90_s'])} "
                f"| {_ms(row['arrival_time_of_rise_optimum_s'])} | {_ms(row['arrival_time_s'])} "
                f"| {_ms(row['slew_bound_s'])} | {st.get('status', '–')} |"
            )
    out += [
        "",
        "## Parameters used",
        "",
        "| name | value | unit | source | note |",
        "|---|---|---|---|---|",
    ]
    for row in s["parameter_table"]:
        flag = " **(assumption)**" if row["source"] == "assumption" else ""
        out.append(
            f"| {row['name']} | {row['value']:.6g} | {row['unit']} | {row['source']}{flag} "
            f"| {row['note']} |"
        )
    changed = [sc for sc in s["scenarios"] if sc["parameter_changes"]]
    for sc in changed:
        out.append("")
        out.append(f"Scenario {sc['name']} varies: {sc['parameter_changes']}")
    out += [
        "",
        "## Method",
        "",
        "- NLP: CasADi `nlpsol` + IPOPT, exact first and second derivatives of the discretised "
        "problem (forward sensitivities through the integrator). Variables Kp, Kd, per scenario "
        "t10 and the rise time (free-time segments [0, t10], [t10, t90], [t90, t_final]), an "
        "epigraph variable for the min-max, and the gain-crossover frequency for the phase margin.",
        "- Constraints at every grid point: y(t10) = 10 %, y(t90) = 90 %, first crossings, "
        "y <= 100 % (no overshoot, steps up and down), y(t_final) within the final-error "
        "tolerance, Kp above the analytic stall bound, PM >= the bound (|L(jwc)| = 1, Re L(jwc) "
        ">= -cos PM).",
        f"- Single shooting on the smooth model with the compiled RODAS3 integrator "
        f"(`ehopt.shooting`, {pd['solver']['compiled'] and 'compiled C' or 'CasADi VM'}); "
        f"continuation on the smoothing widths, factors {o['width_factors']}, each stage "
        f"warm-started.",
        "- Certification on the exact plant with `ehopt.simulate.simulate` (event-driven "
        "stick/slip on CVODES).",
        "",
        "| stage | width factor | status | iterations | max rise [ms] | Kp | Kd | steps "
        "| solve [s] |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for k, st in enumerate(pd["solver"]["stages"]):
        out.append(
            f"| {k + 1} | {st['width_factor']:g} | {st['status']} | {st['iterations']} "
            f"| {_ms(st['objective_s'])} | {st['kp']:.6g} | {st['kd']:.6g} "
            f"| {st['steps']} | {st['solve_time_s']:.2f} |"
        )
    out += ["", "## Figures", ""]
    captions = {
        "step_responses": "Step responses on the exact plant: PD, P and the time-optimal limit",
        "control_signals": "Amplifier output u (after saturation) and the time-optimal drive",
        "landscape": "Worst-case exact rise time and overshoot over (Kp, Kd); NLP optimum starred",
    }
    for name in figures:
        out += [
            f"![{captions.get(name, name)}]({name}.png)",
            "",
            f"*{captions.get(name, name)}*",
            "",
        ]
    t = s["timing"]
    out += [
        "## Timing",
        "",
        ", ".join(f"{k.replace('_s', '')} {v:.2f} s" for k, v in t.items()),
        "",
    ]
    return "\n".join(out)
