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

from collections.abc import Mapping, Sequence
from pathlib import Path

from ehopt.report.document import Bullets, Figure, Report, Section, Table, Text
from ehopt.report.sections import (
    assumptions_section,
    model_section,
    parameters_section,
    provenance_section,
    saved_figures,
)

_FIGURE_CAPTIONS = {
    "step_responses": "Step responses on the exact plant: PD, P and the time-optimal limit",
    "control_signals": "Amplifier output u (after saturation) and the time-optimal drive",
    "landscape": "Worst-case exact rise time and overshoot over (Kp, Kd); NLP optimum starred",
}


def _cols(text: str) -> tuple[str, ...]:
    """Table columns from one "; "-separated string (keeps the headers readable in one place)."""
    return tuple(text.split("; "))


def _s(value, digits: int = 4) -> str:
    """Seconds to ``digits`` significant digits, or an en dash when not available."""
    return "–" if value is None else f"{value:.{digits}g} s"


def _pct(value, digits: int = 3) -> str:
    return "–" if value is None else f"{value:.{digits}g} %"


def _limits(s: Mapping) -> dict[str, Mapping]:
    """Time-optimal rows by scenario name (empty when the study skipped the limit)."""
    return {row["name"]: row for row in s.get("time_optimal") or []}


def _designs(s: Mapping) -> list[Mapping]:
    return [s["pd"]] + ([s["p"]] if s.get("p") else [])


# ----------------------------------------------------------------------------- findings


def _scenario_findings(pd: Mapping, limits: Mapping[str, Mapping]) -> list[str]:
    items = []
    for row in pd["scenarios"]:
        lim = limits.get(row["name"])
        ratio = row.get("ratio_to_time_optimal")
        if ratio is None or lim is None:
            items.append(
                f"{row['name']}: exact rise {_s(row['rise_time_s'])}; no time-optimal limit "
                "to compare with (not computed or not solved)."
            )
            continue
        text = (
            f"{row['name']}: exact rise {_s(row['rise_time_s'])} = {ratio:.4f} x the "
            f"time-optimal limit {_s(lim['rise_time_s'])}. The PD drive is at full saturation "
            f"until {_s(row.get('saturated_until_s'))} and reverses at "
            f"{_s(row.get('braking_starts_s'))}; the time-optimal drive reverses at "
            f"{_s(lim.get('braking_starts_s'))} (its t90 {_s(lim['t90_s'])})."
        )
        replay = lim.get("exact_open_loop_replay") or {}
        if ratio < 1 and replay.get("rise_time_s") is not None:
            gap = replay["rise_time_s"] / lim["rise_time_s"] - 1
            within = 1 - ratio <= abs(gap)
            text += (
                f" A ratio below 1 ({100 * (1 - ratio):.2g} % faster) is "
                + ("within" if within else "larger than")
                + f" the gap between the smooth OCP and its exact open-loop replay "
                f"({100 * gap:+.2g} %, replay rise {_s(replay['rise_time_s'], 5)}): the limit is "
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
    return (
        f"phase margin {m['phase_margin_deg']:.4g} deg at {m['gain_crossover_rad_s']:.4g} rad/s, "
        f"gain margin {m['gain_margin_db']:.3g} dB, stability margin min|1+L| = "
        f"{m['stability_margin']:.3g}, closed loop {'stable' if m['stable'] else 'UNSTABLE'}"
    )


def _findings(s: Mapping) -> Section:
    pd, o, v = s["pd"], s["options"], s["verdict"]
    sv = pd["solver"]
    items = [
        f"Verdict: {'PASSED' if v['passed'] else 'FAILED'} — {v['message']}.",
        f"PD design: Kp = {pd['kp']:.6g}, Kd = {pd['kd']:.6g} (IPOPT {sv['status']}, "
        f"{sv['iterations']} iterations), "
        + ("certified on the exact plant." if pd["is_design"] else "NOT a certified design."),
        *_scenario_findings(pd, _limits(s)),
    ]
    for row in pd["scenarios"]:
        items.append(
            f"{row['name']}: exact overshoot {_pct(row['overshoot_pct'])} (allowed "
            f"{o['certify_overshoot_pct']:g} %), final error {_pct(row['final_error_pct'])} "
            f"(allowed ±{o['final_error_pct']:g} %; analytic stall bound at this Kp "
            f"{_pct(row['stall_error_bound_pct'])}), {row['exact_events']} stick/slip events."
        )
    items += [f"Certification: {r}" for r in pd["certification_reasons"]]
    stall = s["stall"]
    items.append(
        f"Friction stall: at rest the motor stays stuck while |u| <= "
        f"{min(stall['stall_voltage_V'].values()):.4g} V, so a P/PD loop stops up to "
        f"stall_voltage/(|Ka| Kp Ks) short of the target; the {o['final_error_pct']:g} % "
        f"tolerance needs Kp >= {stall['kp_lower_bound_for_tolerance']:.4g} (a bound in the NLP)."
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
            f"Landscape check ({len(land['kp'])} x {len(land['kd'])} exact simulations per "
            f"scenario): the fastest feasible grid point is Kp = {best['kp']:.4g}, "
            f"Kd = {best['kd']:.4g} with worst rise {_s(best['rise_s'])}; the NLP optimum's "
            f"worst exact rise is {_s(worst)}."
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
                f"worst {_s(t, 5)} at {p}, {100 * (t / centre['rise_time_s'] - 1):+.3g} % on the "
                f"centre's {_s(centre['rise_time_s'], 5)}"
            )
        over, p_over = max((pd[m["name"]]["overshoot_pct"] or 0.0, m["point"]) for m in members)
        over_text = f"largest overshoot {_pct(over)} at {p_over}" if over > 0 else "no overshoot"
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


_DESIGN_COLS = _cols(
    "design; scenario; step [rad]; exact rise [s]; limit [s]; rise / limit; "
    "overshoot [%]; final error [%]; settling [s]; smooth rise [s]; "
    "NLP rise [s]; exact - smooth rise [s]; passed"
)


def _design_rows(block: Mapping, limits: Mapping[str, Mapping]) -> list[tuple]:
    return [
        (
            block["label"],
            row["name"],
            row["amplitude"],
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
    limits = _limits(s)
    designs = _designs(s)
    rows = [r for block in designs for r in _design_rows(block, limits)]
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
                _DESIGN_COLS,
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
    for block in _designs(s):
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


def _limit(s: Mapping) -> Section:
    rows, notes = [], []
    for row in s.get("time_optimal") or []:
        replay = row.get("exact_open_loop_replay") or {}
        rows.append(
            (
                row["name"],
                row["amplitude"],
                row["rise_time_s"],
                row["t10_s"],
                row["t90_s"],
                row["arrival_time_of_rise_optimum_s"],
                row["arrival_time_s"],
                row["slew_bound_s"],
                replay.get("rise_time_s"),
                (row.get("rise_solver") or {}).get("status"),
                (row.get("arrival_solver") or {}).get("status"),
            )
        )
        notes += [f"{row['name']}: {row[k]}" for k in ("rise_error", "arrival_error") if k in row]
    if not rows:
        return Section("limit", "The time-optimal limit", (Text("Not computed in this run."),))
    return Section(
        "limit",
        "The time-optimal limit (ehopt.limit.time_optimal)",
        (
            Table(
                _cols(
                    "scenario; step [rad]; min rise [s]; t10 [s]; t90 [s]; "
                    "arrival of that trajectory [s]; min arrival at rest [s]; "
                    "slew bound [s]; exact replay rise [s]; status (rise); status (arrival)"
                ),
                tuple(rows),
                "Minimum 10-90 % rise time and minimum time to arrive at rest within ±u_max "
                "(smooth model, collocation); slew bound = 80 % of the step at the no-load "
                "flow |Kx| u_max; exact replay = the min-rise drive open loop on the exact plant",
            ),
            *([Bullets(tuple(notes))] if notes else []),
        ),
    )


# ----------------------------------------------------------------------------- margins


def _poles(pairs: Sequence[Sequence[float]]) -> str:
    """Closed-loop poles [rad/s], conjugate pairs written once as a ± bj."""
    out = []
    for real, imag in pairs:
        if imag < 0 and any(abs(r - real) < 1e-12 and abs(i + imag) < 1e-12 for r, i in pairs):
            continue  # the conjugate with imag > 0 is written
        out.append(f"{real:.4g} ± {abs(imag):.4g}j" if imag else f"{real:.4g}")
    return ", ".join(out)


def _margins(s: Mapping) -> Section:
    rows, errors = [], []
    for label, m in (("PD", s["margins"]["pd"]), ("P", s["margins"].get("p"))):
        if m is None:
            continue
        if "error" in m:
            errors.append(f"{label}: margins not available ({m['error']}).")
            continue
        rows.append(
            (
                label,
                m["kp"],
                m["kd"],
                m["gain_margin_db"],
                m["phase_margin_deg"],
                m["gain_crossover_rad_s"],
                m["phase_crossover_rad_s"],
                m["stability_margin"],
                m["bandwidth_rad_s"],
                m["stable"],
                _poles(m["closed_loop_poles"]),
            )
        )
    blocks: list = [
        Table(
            _cols(
                "design; Kp; Kd; gain margin [dB]; phase margin [deg]; "
                "gain crossover [rad/s]; phase crossover [rad/s]; min |1+L|; "
                "bandwidth [rad/s]; stable; closed-loop poles [rad/s]"
            ),
            tuple(rows),
            "python-control on the loop linearised at rest "
            "(ehopt.linear.linearization.loop_margins)",
        )
    ]
    pm = s["margins"]["pd"]
    if "error" not in pm:
        blocks.append(
            Bullets(
                (
                    f"Operating point: {pm['operating_point']}; regime: {pm['regime']}; "
                    f"state scaling {pm['scaling']}.",
                    *pm["linearization"],
                )
            )
        )
        bound, wc = s["options"]["phase_margin_deg"], s["pd"]["nlp"]["crossover_rad_s"]
        if bound is not None and wc:
            rel = wc[0] / pm["gain_crossover_rad_s"] - 1
            blocks.append(
                Text(
                    f"The NLP's phase-margin constraint (PM >= {bound:g} deg) has its own "
                    f"crossover variable, {wc[0]:.6g} rad/s at the optimum; python-control "
                    f"finds the gain crossover at {pm['gain_crossover_rad_s']:.6g} rad/s "
                    f"({rel:+.2g} relative) and a phase margin of {pm['phase_margin_deg']:.5g} "
                    "deg."
                )
            )
    if errors:
        blocks.append(Bullets(tuple(errors)))
    return Section("margins", "Loop margins", tuple(blocks))


# ----------------------------------------------------------------------------- figures


def _landscape(s: Mapping, figs: Mapping[str, Figure]) -> Section:
    land = s.get("landscape")
    if land is None:
        return Section(
            "landscape", "Exact (Kp, Kd) landscape", (Text("Not computed in this run."),)
        )
    kp, kd = land["kp"], land["kd"]
    items = [
        f"{len(kp)} x {len(kd)} log-spaced grid, Kp {kp[0]:.3g} to {kp[-1]:.3g}, Kd {kd[0]:.3g} "
        f"to {kd[-1]:.3g}; {land['note']}; {land['wall_time_s']:.3g} s.",
        f"Feasible: worst overshoot <= {land['overshoot_tol_pct']:g} %, worst final error "
        f"<= {s['options']['final_error_pct']:g} %"
        + (
            f", phase margin >= {s['options']['phase_margin_deg']:g} deg."
            if s["options"]["phase_margin_deg"] is not None
            else "."
        ),
    ]
    best = land.get("best_feasible_grid_point")
    if best:
        items.append(
            f"Fastest feasible grid point: Kp = {best['kp']:.4g}, Kd = {best['kd']:.4g}, worst "
            f"rise {_s(best['rise_s'])} (the NLP optimum: Kp = {s['pd']['kp']:.6g}, Kd = "
            f"{s['pd']['kd']:.6g})."
        )
    else:
        items.append("No grid point is feasible.")
    line = land.get("p_line") or {}
    if line.get("kp"):
        items.append(
            f"Kd = 0 scan over Kp {line['kp'][0]:.3g} to {line['kp'][-1]:.3g} "
            f"({len(line['kp'])} points): largest Kp without overshoot "
            + (
                "none"
                if line["largest_kp_without_overshoot"] is None
                else f"{line['largest_kp_without_overshoot']:.3g}, final error "
                f"{line['its_final_error_pct']:.3g} %"
            )
            + "."
        )
    return Section(
        "landscape",
        "Exact (Kp, Kd) landscape",
        (Bullets(tuple(items)), figs["landscape"]),
    )


# ----------------------------------------------------------------------------- solver, method


def _solver(s: Mapping) -> Section:
    designs = _designs(s)
    nlp_rows = tuple(
        (
            b["label"],
            b["solver"]["status"],
            b["success"],
            b["solver"]["iterations"],
            len(b["solver"]["stages"]),
            b["solver"]["solve_time_s"],
            b["solver"]["wall_time_s"],
            b["solver"]["compiled"],
        )
        for b in designs
    )
    stage_rows = tuple(
        (
            b["label"],
            k + 1,
            st["width_factor"],
            st["warm_start"],
            st["status"],
            st["iterations"],
            st["objective_s"],
            st["kp"],
            st["kd"],
            ", ".join(str(n) for n in st["steps"]),
            st["setup_time_s"],
            st["solve_time_s"],
        )
        for b in designs
        for k, st in enumerate(b["solver"]["stages"])
    )
    ocp_rows = tuple(
        (row["name"], label, sv["status"], sv["success"], sv["iterations"], sv["wall_time_s"])
        for row in s.get("time_optimal") or []
        for label, sv in (
            ("min rise", row.get("rise_solver")),
            ("min arrival", row.get("arrival_solver")),
        )
        if sv
    )
    timing = tuple((k.removesuffix("_s").replace("_", " "), v) for k, v in s["timing"].items())
    return Section(
        "solver",
        "Solver statistics",
        (
            Table(
                _cols(
                    "NLP; status; success; iterations; stages; IPOPT time [s]; "
                    "wall time [s]; compiled"
                ),
                nlp_rows,
                "IPOPT on the tuning NLP; iterations and times summed over the stages",
            ),
            Table(
                _cols(
                    "NLP; stage; width factor; warm start; status; iterations; max rise [s]; "
                    "Kp; Kd; integrator steps per scenario; setup [s]; solve [s]"
                ),
                stage_rows,
                "Continuation on the smoothing widths (factor x the target widths); a repeated "
                "last factor is an overshoot-tightening re-solve",
            ),
            Table(
                ("scenario", "OCP", "status", "success", "iterations", "wall time [s]"),
                ocp_rows,
                "Time-optimal OCPs (ehopt.limit.time_optimal)",
            ),
            Table(("step", "wall time [s]"), timing, "Wall time of the study's steps"),
        ),
    )


def _method(s: Mapping) -> Section:
    pd, o = s["pd"], s["options"]
    factors = ", ".join(f"{st['width_factor']:g}" for st in pd["solver"]["stages"])
    opts = [(k, v) for k, v in o.items() if k != "mesh"]
    opts += [(f"mesh.{k}", v) for k, v in o["mesh"].items()]
    return Section(
        "method",
        "Method",
        (
            Bullets(
                (
                    "NLP: CasADi nlpsol + IPOPT, exact first and second derivatives of the "
                    "discretised problem (forward sensitivities through the integrator). "
                    "Variables Kp, Kd, per scenario t10 and the rise time (free-time segments "
                    "[0, t10], [t10, t90], [t90, t_final]), an epigraph variable for the "
                    "min-max over the scenarios, and the gain-crossover frequency for the phase "
                    "margin.",
                    "Constraints at every grid point: y(t10) = 10 %, y(t90) = 90 %, first "
                    "crossings, y <= 100 % (no overshoot, steps up and down), y(t_final) within "
                    "the final-error tolerance, Kp above the analytic stall bound, PM >= the "
                    "bound (|L(jwc)| = 1, Re L(jwc) >= -cos PM).",
                    f"Single shooting on the smooth model with the {o['scheme']} integrator "
                    "(ehopt.sim.shooting, "
                    f"{'compiled C' if pd['solver']['compiled'] else 'CasADi VM'})"
                    f"; continuation on the smoothing widths, stage factors {factors}, each "
                    "stage warm-started from the last.",
                    "Certification on the exact plant with ehopt.sim.closed_loop.simulate "
                    "(event-driven stick/slip on CVODES); the P-only baseline is the same NLP "
                    "with Kd = 0; the limit is ehopt.limit.time_optimal's minimum-time OCPs.",
                )
            ),
            Table(
                ("option", "value"),
                tuple(opts),
                "Tuning options as given (any tightening rounds: see the constraints)",
            ),
        ),
    )


# ----------------------------------------------------------------------------- the rest


def _assumptions(s: Mapping) -> Section:
    p, stall = s["params"], s["stall"]
    sm = ", ".join(f"{k} {v:g}" for k, v in s["pd"]["nlp"]["smoothing"].items())
    extra = [
        f"The NLP uses the smooth model (target smoothing widths: {sm}); every design is "
        "certified on the exact model.",
        "Margins are those of the loop linearised at rest with slip-side friction.",
    ]
    if any(r.get("saturated_until_s") is not None for r in s["pd"]["scenarios"]):
        extra[-1] += " The steps of this study saturate the drive (below), outside that regime."
    effects = []
    for row in s["pd"]["scenarios"]:
        if row.get("saturated_until_s") is not None:
            effects.append(
                f"u_max = {p['u_max']:g} V: on {row['name']} the PD drive sits at ±u_max until "
                f"{_s(row['saturated_until_s'])} of its {_s(row['t90_s'])} t90, and the "
                "time-optimal limit is bounded by the same ±u_max (its slew bound is inversely "
                "proportional to u_max), so the rise times scale with the assumed saturation "
                "(this study does not vary u_max)."
            )
    vs = min(stall["stall_voltage_V"].values())
    friction = vs - p["beta"]
    effects.append(
        f"beta = {p['beta']:g} V: the stall voltage {vs:.4g} V is beta plus the friction part "
        f"{friction:.4g} V, and the Kp bound for the final-error tolerance "
        f"({stall['kp_lower_bound_for_tolerance']:.4g}) is proportional to it: a deadband beta "
        f"multiplies the bound by (beta + {friction:.4g} V)/{friction:.4g} V"
        + (" (no deadband in this run)." if p["beta"] == 0 else ".")
    )
    return assumptions_section(s, effects, extra)


def _parameters(s: Mapping) -> Section:
    sec = parameters_section(s)
    changed = [
        f"Scenario {sc['name']} varies {sc['parameter_changes']}."
        for sc in s["scenarios"]
        if sc["parameter_changes"]
    ]
    return Section(sec.key, sec.title, sec.blocks + ((Bullets(tuple(changed)),) if changed else ()))


def _provenance(s: Mapping) -> Section:
    sec = provenance_section(s)
    st = s["study"]
    rows = (
        ("study name", st["name"]),
        ("description", st["description"]),
        ("study file", st["source"]),
        ("preset", st["preset"]),
        ("quick mode", st["quick"]),
    )
    return Section(sec.key, sec.title, (Table(("study", "value"), rows),) + sec.blocks)


def build(results_dir: Path, summary: Mapping) -> Report:
    """The ``tune_pd`` report; figures read from ``results_dir`` (every PNG there)."""
    s = summary
    # the landscape is summarised, so its figure must be there; it sits with its numbers,
    # every other PNG goes to "figures"
    own = {"landscape"} if s.get("landscape") is not None else set()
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
        (
            _findings(s),
            *_region(s),
            _design(s),
            _constraints(s),
            _limit(s),
            _margins(s),
            _landscape(s, figs),
            Section("figures", "Figures", rest),
            _solver(s),
            model_section(),
            _parameters(s),
            _assumptions(s),
            _method(s),
            _provenance(s),
        ),
    )
