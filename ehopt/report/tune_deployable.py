"""Sections of the ``tune_pd`` report on the deployable design and the sample-time trade-off.

Read from the saved summary's ``deployable`` and ``sample_time_tradeoff``
blocks (written by `ehopt.tuning.deployable_study`); numbers are only
formatted and divided by each other, nothing is solved.
"""

from __future__ import annotations

from collections.abc import Mapping

from ehopt.report.document import Bullets, Figure, Section, Table, Text
from ehopt.report.tune_details import family_of_summary, limits_by_name, num, pct, step_unit

__all__ = ["deployable_findings", "deployable_section", "overview_section", "tradeoff_section"]

# (key, label, unit): {y} and {v} the family's position and speed units (the keys name
# the rotary servo's), {sensor} what measures its speed
_KEYS = (
    ("controller", "controller", ""),
    ("sample_time_s", "sample time Ts", "s"),
    ("delay_samples", "computation delay", "samples"),
    ("position_bits", "position converter", "bits"),
    ("position_range_rad", "  over +-", "{y}"),
    ("speed_bits", "speed converter", "bits"),
    ("speed_range_rad_s", "  over +-", "{v}"),
    ("output_bits", "output converter (over +-u_max)", "bits"),
    ("position_noise_rms_rad", "position noise", "{y} rms"),
    ("speed_noise_rms_rad_s", "speed ({sensor}) noise", "{v} rms"),
    ("noise_seed", "noise seed", ""),
    ("speed_filter_s", "speed filter time constant", "s"),
)


def _worst(rows, key="rise_time_s"):
    values = [r[key] for r in rows if r.get(key) is not None]
    return max(values) if values else None


def _ratio_text(rows) -> str:
    ratios = [r.get("ratio_to_time_optimal") for r in rows]
    return ", ".join("n/a" if v is None else f"{v:.3f}" for v in ratios)


def deployable_findings(s: Mapping) -> list[str]:
    """Bullets for the report's findings (empty without a deployable design)."""
    d = s.get("deployable")
    if not d:
        return []
    pd = s["pd"]
    mc = d.get("monte_carlo") or {}
    items = [
        f"Deployable design for the loop as built ({d['implementation_description']}): "
        + (
            f"Kp = {d['kp']:.6g}, Kd = {d['kd']:.6g}, "
            if d["kp"] is not None
            else "no gains (no NLP ran), "
        )
        + ("CERTIFIED" if d["certified"] else "NOT certified")
        + f": {d['message']}.",
        f"Price of deployability: worst nominal rise {num(_worst(d['scenarios']))} on the loop "
        f"as built against {num(_worst(pd['scenarios']))} for the analog design on its own "
        f"loop; as ratios to the time-optimal limit per scenario "
        f"{_ratio_text(d['scenarios'])} (deployable) and {_ratio_text(pd['scenarios'])} (analog).",
    ]
    if mc:
        items.append(
            f"Monte Carlo on the exact sampled plant with sensor noise and parameter spread "
            f"({mc['stats']['uncertainty'] or 'nominal plant'}): {mc['failures']} of "
            f"{mc['draws']} draws overshoot by more than {mc['threshold_pct']:g} % on some step, "
            f"P = {pct(100 * mc['probability_of_overshoot'])} with one-sided "
            f"{100 * mc['confidence']:g} % upper bound {pct(100 * mc['upper_95'])} (certified "
            f"when at most {pct(100 * mc['max_probability'])})."
        )
    rows = s.get("sample_time_tradeoff") or []
    if rows:
        ok = [r for r in rows if r["certified"]]
        slowest = max(ok, key=lambda r: r["sample_time_s"]) if ok else None
        items.append(
            "Sample-time trade-off: certified worst rise "
            + "; ".join(
                f"{1e3 * r['sample_time_s']:g} ms: {num(r['rise_time_s'])}"
                + ("" if r["certified"] else " (not certified)")
                for r in rows
            )
            + (
                f". The slowest controller certified here samples every "
                f"{1e3 * slowest['sample_time_s']:g} ms."
                if slowest
                else "."
            )
        )
    return items


def overview_section(s: Mapping) -> Section | None:
    """Both designs side by side: gains, loop, worst rise, ratios, overshoot, certification."""
    d = s.get("deployable")
    if not d:
        return None
    pd = s["pd"]
    rows = (
        (
            "pd (analog, nominal)",
            pd["kp"],
            pd["kd"],
            "the paper's analog loop, noise-free, nominal parameters",
            _worst(pd["scenarios"]),
            _ratio_text(pd["scenarios"]),
            _worst(pd["scenarios"], "overshoot_pct"),
            "exact plant, each scenario" if pd["certified"] else "NOT certified",
        ),
        (
            "deployable",
            d["kp"],
            d["kd"],
            d["implementation_description"],
            _worst(d["scenarios"]),
            _ratio_text(d["scenarios"]),
            _worst(d["scenarios"], "overshoot_pct"),
            (
                f"Monte Carlo, {d['monte_carlo']['draws']} draws"
                if d["certified"]
                else "NOT certified"
            ),
        ),
    )
    table = Table(
        (
            "design",
            "Kp",
            "Kd",
            "loop",
            "worst nominal rise [s]",
            "rise / limit per scenario",
            "worst nominal overshoot [%]",
            "certified by",
        ),
        rows,
        "nominal rows: exact plant, nominal parameters; the deployable one on its loop as "
        "built without noise (converters and delay kept)",
    )
    return Section("designs", "Designs at a glance", (table,))


def deployable_section(s: Mapping) -> Section | None:
    """The implementation with its assumptions, the NLP rounds, the Monte Carlo."""
    d = s.get("deployable")
    if not d:
        return None
    imp = d["implementation"]
    assumed = d.get("assumptions", {})
    fam = family_of_summary(s)
    words = {
        "y": fam.position.quantity.unit,
        "v": fam.speed.quantity.unit,
        "sensor": fam.report_text().speed_sensor,
    }
    imp_rows = tuple(
        (
            label.format(**words),
            imp[key],
            unit.format(**words),
            "assumption: " + assumed[key] if key in assumed else "study file",
        )
        for key, label, unit in _KEYS
        if imp["controller"] == "sampled" or key == "controller"
    )
    limits = limits_by_name(s)
    unit, factor = step_unit(s)
    sc_rows = tuple(
        (
            r["name"],
            r["amplitude"] * factor,
            r["rise_time_s"],
            r.get("ratio_to_time_optimal"),
            (limits.get(r["name"]) or {}).get("rise_time_s"),
            r["overshoot_pct"],
            r["final_error_pct"],
            r["settling_time_s"],
        )
        for r in d["scenarios"]
    )
    read = f"{fam.position.quantity.description} and the {fam.speed.quantity.description}"
    if imp.get("speed_source") == "position_difference":
        read = f"{fam.position.quantity.description} (the speed is its difference over Ts)"
    blocks = [
        Text(
            "The loop the design is for (design.md, 'Sampled loop'): the converters read the "
            f"{read} at t_k = k Ts with white noise, the PD law "
            "(speed filter, Ka (Kp e1 + Kd e2), saturation) computes u, the output converter "
            "rounds it and it reaches the valve delay_samples later, held until the next."
        ),
        Table(("item", "value", "unit", "source"), imp_rows, "the implementation as used"),
        Table(
            (
                "scenario",
                f"step [{unit}]",
                "rise [s]",
                "rise / limit",
                "limit [s]",
                "overshoot [%]",
                "final error [%]",
                "settling [s]",
            ),
            sc_rows,
            "exact sampled plant, nominal parameters, no noise (converters and delay kept)",
        ),
    ]
    rounds = tuple(
        (
            r["round"],
            r["scenarios"],
            r["margin_pct"],
            r["kp"],
            r["kd"],
            r["nlp_rise_time_s"],
            r["status"],
            ", ".join(
                r.get("pool_violators_added", []) + r.get("certification_violators_added", [])
            )
            or "-",
            "-"
            if "certification" not in r
            else (
                f"{r['certification']['failures']} fail, bound "
                f"{100 * r['certification']['upper_95']:.3g} %"
            ),
        )
        for r in d["rounds"]
    )
    blocks.append(
        Table(
            (
                "round",
                "NLP scenarios",
                "overshoot margin [%]",
                "Kp",
                "Kd",
                "NLP worst rise [s]",
                "NLP status",
                "critical draws added",
                "certification",
            ),
            rounds,
            "design rounds: the NLP on the loop as built, the pool check, the Monte Carlo",
        )
    )
    mc = d.get("monte_carlo")
    if mc:
        blocks.append(
            Table(
                (
                    "scenario",
                    "failures",
                    "worst overshoot [%]",
                    "median rise [s]",
                    "95th percentile rise [s]",
                    "largest |final error| [%]",
                    "no rise",
                ),  # fmt: skip
                tuple(
                    (
                        r["name"],
                        r["failures"],
                        r["worst_overshoot_pct"],
                        r["median_rise_time_s"],
                        r["p95_rise_time_s"],
                        r["max_abs_final_error_pct"],
                        r["no_rise"],
                    )
                    for r in mc["per_scenario"]
                ),
                f"Monte Carlo: {mc['draws']} draws (seed {mc['stats']['seed']}), each with its "
                "own noise; batched fixed-step exact-friction plant",
            )
        )
        blocks.append(
            Table(
                ("scenario", "draw", "batch overshoot [%]", "event-driven exact [%]"),
                tuple(
                    (
                        c["scenario"],
                        c["draw"],
                        c["batch_overshoot_pct"],
                        c["exact_overshoot_pct"],
                    )
                    for c in mc["exact_checks"]
                ),
                "the draws nearest the threshold again on the event-driven exact loop (same "
                f"noise): every batch overshoot was raised by {mc['batch_correction_pct']:.3g} "
                "% before counting (the largest shortfall found)",
            )
        )
    settings = d["settings"]
    blocks.append(
        Bullets(
            (
                "Method: the tuning NLP on the smooth sampled loop (zero-order hold, delay "
                "line and speed filter in the shooting; the crossing times tied to the "
                "metric's interpolation; phase margin of the loop with the hold and delay as "
                "a pure delay (d + 1/2) Ts) over the study's steps and the critical draws, "
                "the no-overshoot bound tightened by the noise margin: 3 standard deviations "
                f"of the {fam.wording().position_noun} that noise and converter rounding cause "
                "in the linearised sampled loop (a margin for noise, not noise in the NLP).",
                "Each NLP starts from the fastest point of a two-level (Kp, Kd) grid that is "
                "feasible on the batched exact plant under the loop as built (phase margin, "
                "stall bound on Kp and stability first, then overshoot within the margin and "
                "final error); the NLP is not convex in the gains. Its smoothing is the "
                "nominal width (factor 1): the Monte Carlo on the exact plant certifies. An "
                "NLP that stops at its iteration limit (its crossing times hopping between "
                "sample nodes along a flat optimum) goes on from its last point only if that "
                "meets the phase margin and the final error; the round table shows its status.",
                f"Critical draws: first the {settings['critical']} draws of a pool of "
                f"{settings['pool']} (seed {settings['seed'] + 1000}) that the analog design "
                "overshoots most, then per round up to as many pool draws that overshoot "
                "beyond the threshold on the loop as built, then the worst failing draws of a "
                "failed certification (the next certification draws afresh).",
                f"Certification: P(overshoot > {settings['threshold_pct']:g} %) by Monte Carlo, "
                f"one-sided Clopper-Pearson {100 * settings['confidence']:g} % upper bound at "
                f"most {100 * settings['max_probability']:g} %, and the phase margin and final "
                "error met on the exact nominal loop as built.",
                f"Final NLP overshoot margin {pct(d['overshoot_margin_pct'])}; "
                f"design wall time {num(d['wall_time_s']['design'])}, trade-off "
                f"{num(d['wall_time_s']['tradeoff'])}.",
            )
        )
    )
    return Section("deployable", "Deployable design: the loop as built", tuple(blocks))


def tradeoff_section(s: Mapping, figs: Mapping[str, Figure]) -> Section | None:
    """How fast must the controller run: certified rise against sample time."""
    rows = s.get("sample_time_tradeoff")
    if not rows:
        return None
    table = Table(
        (
            "Ts [ms]",
            "delay [samples]",
            "Kp",
            "Kd",
            "worst rise [s]",
            "certified",
            "P(overshoot)",
            "95 % bound",
            "draws",
        ),
        tuple(
            (
                1e3 * r["sample_time_s"],
                r["delay_samples"],
                r["kp"],
                r["kd"],
                r["rise_time_s"],
                "yes" if r["certified"] else "NO",
                r["probability_of_overshoot"],
                r["upper_95"],
                r["draws"],
            )
            for r in rows
        ),
        "the deployable design redone at each sample time (same delay in samples, "
        "converters, noise and critical draws); rise on the nominal loop as built",
    )
    blocks = []
    certified = [r for r in rows if r["certified"]]
    if certified:
        slow = max(certified, key=lambda r: r["sample_time_s"])
        fast = min(certified, key=lambda r: r["rise_time_s"])
        blocks.append(
            Text(
                "The longest sample time with a certified design is "
                f"{1e3 * slow['sample_time_s']:g} ms (worst nominal rise "
                f"{num(slow['rise_time_s'])}); the fastest certified rise is "
                f"{num(fast['rise_time_s'])} at {1e3 * fast['sample_time_s']:g} ms."
            )
        )
    else:
        blocks.append(Text("No sample time of the curve has a certified design."))
    blocks.append(table)
    # rows without a design, and certified ones whose NLP stopped at its iteration limit
    # (`ehopt.tuning.deployable` says so in the message)
    noted = [r for r in rows if not r["certified"] or "the NLP stopped at" in r["message"]]
    if noted:
        blocks.append(
            Bullets(tuple(f"Ts = {1e3 * r['sample_time_s']:g} ms: {r['message']}." for r in noted))
        )
    if "sample_time_tradeoff" in figs:
        blocks.append(figs["sample_time_tradeoff"])
    return Section("tradeoff", "How fast must the controller run?", tuple(blocks))
