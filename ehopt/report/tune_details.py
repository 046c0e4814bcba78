"""Sections of the ``tune_pd`` report past the design: limit, margins, landscape, solver, method.

Read from the saved summary only (see `ehopt.report.tune`); the small
formatting helpers here serve both modules.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

from ehopt.model.presets import family_of_table
from ehopt.report.document import Bullets, Figure, Section, Table, Text
from ehopt.report.sections import assumptions_section, parameters_section, provenance_section


def cols(text: str) -> tuple[str, ...]:
    """Table columns from one "; "-separated string (keeps the headers readable in one place)."""
    return tuple(text.split("; "))


def num(value, digits: int = 4) -> str:
    """Seconds to ``digits`` significant digits, or an en dash when not available."""
    return "–" if value is None else f"{value:.{digits}g} s"


def pct(value, digits: int = 3) -> str:
    return "–" if value is None else f"{value:.{digits}g} %"


def family_of_summary(s: Mapping):
    """The servo family of a saved study, from its parameter table's names."""
    return family_of_table(s["params"])


def step_unit(s: Mapping) -> tuple[str, float]:
    """``(unit, factor)`` the study's steps are shown in (rad; the cylinder's mm)."""
    q = family_of_summary(s).position.quantity
    return q.shown_unit, q.display_factor


def limits_by_name(s: Mapping) -> dict[str, Mapping]:
    """Time-optimal rows by scenario name (empty when the study skipped the limit)."""
    return {row["name"]: row for row in s.get("time_optimal") or []}


def design_blocks(s: Mapping) -> list[Mapping]:
    return [s["pd"]] + ([s["p"]] if s.get("p") else [])


# ----------------------------------------------------------------------------- findings


def limit_section(s: Mapping) -> Section:
    rows, notes = [], []
    unit, factor = step_unit(s)
    for row in s.get("time_optimal") or []:
        replay = row.get("exact_open_loop_replay") or {}
        rows.append(
            (
                row["name"],
                row["amplitude"] * factor,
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
                cols(
                    f"scenario; step [{unit}]; min rise [s]; t10 [s]; t90 [s]; "
                    "arrival of that trajectory [s]; min arrival at rest [s]; "
                    "slew bound [s]; exact replay rise [s]; status (rise); status (arrival)"
                ),
                tuple(rows),
                "Minimum 10-90 % rise time and minimum time to arrive at rest within ±u_max "
                "(smooth model); slew bound = 80 % of the step at the largest no-load "
                "speed at full drive; exact replay = the min-rise drive open loop on the "
                "exact plant",
            ),
            *([Bullets(tuple(notes))] if notes else []),
        ),
    )


# ----------------------------------------------------------------------------- margins


def poles_text(pairs: Sequence[Sequence[float]]) -> str:
    """Closed-loop poles [rad/s], conjugate pairs written once as a ± bj."""
    out = []
    for real, imag in pairs:
        if imag < 0 and any(abs(r - real) < 1e-12 and abs(i + imag) < 1e-12 for r, i in pairs):
            continue  # the conjugate with imag > 0 is written
        out.append(f"{real:.4g} ± {abs(imag):.4g}j" if imag else f"{real:.4g}")
    return ", ".join(out)


def margins_section(s: Mapping) -> Section:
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
                poles_text(m["closed_loop_poles"]),
            )
        )
    blocks: list = [
        Table(
            cols(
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


def landscape_section(s: Mapping, figs: Mapping[str, Figure]) -> Section:
    land = s.get("landscape")
    if land is None:
        return Section("landscape", "(Kp, Kd) landscape", (Text("Not computed in this run."),))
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
            f"Fastest feasible grid point, checked on the event-driven exact model: Kp = "
            f"{best['kp']:.4g}, Kd = {best['kd']:.4g}, worst exact rise {num(best['rise_s'])} "
            f"(the NLP optimum: Kp = {s['pd']['kp']:.6g}, Kd = {s['pd']['kd']:.6g})."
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
        "(Kp, Kd) landscape",
        (Bullets(tuple(items)), figs["landscape"]),
    )


# ----------------------------------------------------------------------------- solver, method


def solver_section(s: Mapping) -> Section:
    designs = design_blocks(s)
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
                cols(
                    "NLP; status; success; iterations; stages; IPOPT time [s]; "
                    "wall time [s]; compiled"
                ),
                nlp_rows,
                "IPOPT on the tuning NLP; iterations and times summed over the stages",
            ),
            Table(
                cols(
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


def method_section(s: Mapping) -> Section:
    pd, o = s["pd"], s["options"]
    factors = ", ".join(f"{st['width_factor']:g}" for st in pd["solver"]["stages"])
    # a PD design with Kd at 0 starts the P-only NLP (`ehopt.tuning.study.run`): say so
    p = s.get("p") or {}
    p_stages = (p.get("solver") or {}).get("stages") or []
    from_pd = pd.get("kd") == 0.0 and len(p_stages) == 1 and p_stages[0].get("warm_start")
    p_words = "with Kd = 0" + (
        ", started from the PD design (its Kd is at the bound 0, so that point meets the "
        "P-only problem's optimality conditions)"
        if from_pd
        else ""
    )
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
                    f"{p_words}; the limit is ehopt.limit.time_optimal's minimum-time OCPs.",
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


def assumptions_of(s: Mapping) -> Section:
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
                f"{num(row['saturated_until_s'])} of its {num(row['t90_s'])} t90, and the "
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


def parameters_of(s: Mapping) -> Section:
    sec = parameters_section(s)
    changed = [
        f"Scenario {sc['name']} varies {sc['parameter_changes']}."
        for sc in s["scenarios"]
        if sc["parameter_changes"]
    ]
    return Section(sec.key, sec.title, sec.blocks + ((Bullets(tuple(changed)),) if changed else ()))


def provenance_of(s: Mapping) -> Section:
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
