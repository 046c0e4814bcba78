"""Report of the ``robustness`` study (``results/robustness``), from its saved summary.

Any servo family (the rotary servo's ``results/robustness``, the cylinder's
``results/robustness_cylinder``): the family is read from the summary's parameter
names (`ehopt.model.presets.family_of_table`), its parameter units from its table and
its step unit from its position output.

Probability of overshoot and step-metric distributions of the nominal and the
two robust PD designs under the same Monte-Carlo parameter draws, the worst
cases, the check of the batched fixed-step simulator against the
event-driven exact one, the robust tuning rounds and the throughput, all read
from ``summary.json``; the figures are the PNG files beside it. Nothing is
simulated or tuned here.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

from ehopt.model.families import ROTARY
from ehopt.model.presets import family_of_table
from ehopt.report.document import Bullets, Report, Section, Table, Text
from ehopt.report.sections import (
    assumptions_section,
    model_section,
    parameters_section,
    provenance_section,
    saved_figures,
)

_METRICS = (
    ("rise_time_s", "rise time 10-90 % [s]"),
    ("overshoot_pct", "overshoot [% of step]"),
    ("final_error_pct", "final error [% of step]"),
)
_QUANTILES = ("mean", "std", "min", "p5", "median", "p95", "max")
_WORST = (
    ("overshoot_pct", "largest overshoot", "%"),
    ("rise_time_s", "slowest rise", "s"),
    ("abs_final_error_pct", "largest |final error|", "%"),
)
_WORST_LABEL = {key: label for key, label, _ in _WORST}
_FIGURE_CAPTIONS = {
    "histograms": "Distributions of rise time, overshoot and final error, per design "
    "(same Monte-Carlo draws)",
    "scatter": "Overshoot against oil temperature, final error against Coulomb friction",
    "worst_cases": "Worst-case draws of each design re-simulated on the event-driven exact "
    "simulator, beside the response at nominal parameters",
    "robust_grid": "Worst-case grid search over (Kp, Kd): worst-case rise time where no "
    "scenario overshoots, the overshooting and inadmissible points, the robust gains",
}


def _family(s: Mapping):
    """The servo family of the saved study (from its parameter names)."""
    return family_of_table(s["params"])


def _unit(s: Mapping, name: str) -> str:
    return _family(s).params_type.unit(name)


def _ratio(new: float, old: float) -> str:
    """``x new/old`` as the findings show it; n/a from a zero gain."""
    return f"x {new / old:.3g}" if old else "from 0"


def _g(value: float) -> str:
    """A number as the tables show it (4 significant digits)."""
    return f"{value:.4g}"


def _pct(p: float) -> str:
    return f"{100 * p:.3g} %"


def _abs_final_error_max(b: Mapping) -> float:
    d = b["distributions"]["final_error_pct"]
    return max(abs(d["min"]), abs(d["max"]))


def _findings(s: Mapping) -> Section:
    d, n = s["designs"], s["samples"]
    items = []
    for name, b in d.items():
        w = b["worst_case"]["overshoot_pct"]
        rise = b["distributions"]["rise_time_s"]
        # with no overshoot anywhere the "worst" draw is just the first one: say so instead
        worst = (
            f"worst overshoot {_g(w['value'])} % (draw {w['sample']}, "
            f"{w['temperature_degC']:.1f} degC oil)"
            if w["value"] > 0
            else "no draw overshoots at all"
        )
        items.append(
            f"{name} (Kp = {_g(b['kp'])}, Kd = {_g(b['kd'])}): overshoot above "
            f"{b['overshoot_threshold_pct']:g} % of the step in "
            f"{_pct(b['probability_of_overshoot'])} "
            f"(+- {_pct(b['probability_of_overshoot_std_error'])}) of the {n} draws; {worst}; "
            f"median rise time {_g(rise['median'])} s, slowest {_g(rise['max'])} s; "
            f"|final error| up to {_g(_abs_final_error_max(b))} %."
        )
    nom = d["nominal"]
    for name in ("robust_nlp", "robust_grid"):
        b = d[name]
        r_nom = nom["distributions"]["rise_time_s"]["median"]
        r_rob = b["distributions"]["rise_time_s"]["median"]
        items.append(
            f"{name} vs nominal: Kp {_g(nom['kp'])} -> {_g(b['kp'])} "
            f"({_ratio(b['kp'], nom['kp'])}), Kd {_g(nom['kd'])} -> {_g(b['kd'])} "
            f"({_ratio(b['kd'], nom['kd'])}); P(overshoot) "
            f"{_pct(nom['probability_of_overshoot'])} -> {_pct(b['probability_of_overshoot'])}; "
            f"median rise time {_g(r_nom)} s -> {_g(r_rob)} s (x {r_rob / r_nom:.3g})."
        )
    limit = s["design_settings"]["final_error_limit_pct"]
    for name, b in d.items():
        worst = _abs_final_error_max(b)
        if worst > limit:
            items.append(
                f"{name}: |final error| {_g(worst)} % in the worst draw exceeds the "
                f"{limit:g} % design limit."
            )
        if b["failed_simulations"] or b["probability_of_no_rise"]:
            items.append(
                f"{name}: {b['failed_simulations']} failed simulations; "
                f"{_pct(b['probability_of_no_rise'])} of the draws never reach 90 % of the step."
            )
    rt, nlp = s["robust_tuning"], s["robust_nlp_tuning"]
    items.append(
        f"robust_grid on its own {rt['scenarios']} design scenarios: worst overshoot "
        f"{_g(rt['worst_overshoot_pct'])} %, worst |final error| "
        f"{_g(rt['worst_abs_final_error_pct'])} %, worst rise time {_g(rt['worst_rise_time_s'])} s "
        f"({'feasible' if rt['feasible'] else 'NOT feasible'}); robust_nlp "
        f"{'certified' if nlp['certified'] else 'NOT certified'} by the tuner on its "
        f"{len(nlp['scenarios'])} scenarios."
    )
    diff = s["exact_check_max_abs_difference"]
    items.append(
        "Worst cases re-simulated on the event-driven exact simulator differ from the batch "
        f"simulator by at most {_g(diff['rise_time_s'])} s in rise time, "
        f"{_g(diff['overshoot_pct'])} % in overshoot and {_g(diff['final_error_pct'])} % in "
        "final error."
    )
    return Section("findings", "Findings", (Bullets(tuple(items)),))


def _setup(s: Mapping) -> Section:
    unc, ex, batch = s["uncertainty"], s["executor"], s["batch"]
    rows = tuple(
        (name, _unit(s, name), p["distribution"], p["scale"], p["temperature_law"], p["note"])
        for name, p in unc["parameters"].items()
    )
    return Section(
        "setup",
        "Set-up",
        (
            Text(
                f"Monte Carlo: {s['samples']} closed-loop responses per design to the reference "
                f"'{s['reference']}', simulated for {s['t_final_s']:g} s on the exact model "
                "(stick/slip friction, hard saturation, deadband), every design under the same "
                f"draws (seed {s['seed']}). Parameters from {unc['origin']}: "
                f"{unc['description']}."
            ),
            Bullets(tuple(s["uncertainty_lines"])),
            Table(
                ("parameter", "SI unit", "distribution", "scale", "temperature law", "note"),
                rows,
                "Random inputs; relative = factor on the nominal value",
            ),
            Bullets(
                (
                    f"Samples per design: {s['samples']}; Monte-Carlo seed {s['seed']}, design "
                    f"scenario seed {s['scenario_seed']}, pool seed "
                    f"{s['robust_tuning']['pool_seed']} (the designs never see the Monte-Carlo "
                    "draws).",
                    f"Batch simulator: fixed step {batch['h_s']:g} s ({batch['substeps']} "
                    f"substeps per {batch['dt_s']:g} s sample).",
                    f"Executor: {ex['scheduler']}, {ex['workers']} worker(s), CasADi threads per "
                    f"task {ex['threads_per_task'] if ex['threads_per_task'] else 'all'}.",
                )
            ),
        ),
    )


def _designs(s: Mapping) -> Section:
    d, ds = s["designs"], s["design_settings"]
    nlp, rt = s["robust_nlp_tuning"], s["robust_tuning"]
    how = {
        "nominal": f"gains from {s['nominal_gains_source']}",
        "robust_nlp": (
            f"the project's tuner (ehopt.tuning.study, min-max NLP, same options) on "
            f"{len(nlp['scenarios'])} scenarios: its nominal steps plus pool draws "
            f"{', '.join(str(i) for i in nlp['pool_draws'])} where the nominal gains do worst; "
            f"{'certified' if nlp['certified'] else 'NOT certified'} on the exact model"
        ),
        "robust_grid": (
            f"minimum worst-case rise time on a log-spaced {ds['grid']} x {ds['grid']} grid, "
            f"Kp in [{ds['kp_range'][0]:g}, {ds['kp_range'][1]:g}], Kd in "
            f"[{ds['kd_range'][0]:g}, {ds['kd_range'][1]:g}], {ds['refine']} refinement(s); "
            f"nominal phase margin >= {ds['phase_margin_min_deg']:g} deg, overshoot <= "
            f"{rt['stats']['overshoot_limit_pct']:g} % and |final error| <= "
            f"{rt['stats']['final_error_limit_pct']:g} % in every one of {rt['scenarios']} "
            "scenarios"
        ),
    }
    rows = tuple((name, b["kp"], b["kd"], b["label"], how[name]) for name, b in d.items())
    return Section(
        "designs",
        "Designs",
        (
            Table(
                ("design", "Kp", "Kd", "description", "how obtained"),
                rows,
                "Controller u = Ka (Kp e1 + Kd e2); all three run under the same Monte-Carlo draws",
            ),
        ),
    )


def _distributions(s: Mapping) -> Section:
    rows = []
    for name, b in s["designs"].items():
        for key, label in _METRICS:
            q = b["distributions"][key]
            rows.append((name, label, *(q.get(k) for k in _QUANTILES), q.get("undefined")))
    prob = tuple(
        (
            name,
            b["probability_of_overshoot"],
            b["probability_of_overshoot_std_error"],
            b["overshoot_threshold_pct"],
            b["probability_of_no_rise"],
            b["failed_simulations"],
        )
        for name, b in s["designs"].items()
    )
    return Section(
        "distributions",
        "Distributions",
        (
            Table(
                (
                    "design",
                    "P(overshoot)",
                    "standard error",
                    "overshoot threshold [% of step]",
                    "P(no rise to 90 %)",
                    "failed simulations",
                ),
                prob,
                f"Fractions of {s['samples']} draws; binomial standard error",
            ),
            Table(
                ("design", "metric", *_QUANTILES, "undefined"),
                tuple(rows),
                "Quantiles over the draws (p5, p95: 5th and 95th percentiles); undefined = "
                "draws where the metric does not exist",
            ),
        ),
    )


def _worst_cases(s: Mapping) -> Section:
    first = next(iter(s["designs"].values()))["worst_case"]["overshoot_pct"]
    names = tuple(first["params"])
    rows = []
    for name, b in s["designs"].items():
        for key, label, unit in _WORST:
            w = b["worst_case"][key]
            rows.append(
                (
                    name,
                    label,
                    f"{_g(w['value'])} {unit}",
                    w["sample"],
                    w["temperature_degC"],
                    *(w["params"][p] for p in names),
                )
            )
    cols = tuple(f"{p} [{_unit(s, p)}]" for p in names)
    return Section(
        "worst_cases",
        "Worst cases",
        (
            Table(
                ("design", "worst", "value", "draw", "oil temperature [degC]", *cols),
                tuple(rows),
                "The draw where each design does worst, with its parameters (SI units)",
            ),
        ),
    )


def _exact_check(s: Mapping) -> Section:
    rows = []
    for name, checks in s["exact_check"].items():
        for key, c in checks.items():
            rows.append(
                (
                    name,
                    _WORST_LABEL.get(key, key),
                    c["sample"],
                    *(c[kind][m] for m, _ in _METRICS for kind in ("batch", "exact", "difference")),
                )
            )
    conv = tuple(
        (
            r["substeps"],
            r["h_s"],
            r["rise_time_s"],
            r["exact_rise_time_s"],
            r["error_rise_time_s"],
            r["overshoot_pct"],
            r["exact_overshoot_pct"],
            r["error_overshoot_pct"],
            r["final_error_pct"],
            r["exact_final_error_pct"],
            r["error_final_error_pct"],
            r["max_abs_theta_load_error_rad"],
        )
        for r in s["batch_convergence_vs_exact"]
    )
    diff, batch = s["exact_check_max_abs_difference"], s["batch"]
    pos = _family(s).position.quantity
    trio = ("batch", "exact", "difference")
    return Section(
        "exact_check",
        "Batch simulator vs event-driven exact simulator",
        (
            Text(
                "The Monte Carlo runs on the batched fixed-step scheme (ehopt.sim.batch, step "
                f"{batch['h_s']:g} s); each design's worst-case draws are re-simulated on the "
                "event-driven exact simulator (ehopt.sim.closed_loop). Largest differences: "
                f"{_g(diff['rise_time_s'])} s in rise time, {_g(diff['overshoot_pct'])} % in "
                f"overshoot, {_g(diff['final_error_pct'])} % in final error."
            ),
            Table(
                (
                    "design",
                    "worst case",
                    "draw",
                    *(f"rise {k} [s]" for k in trio),
                    *(f"overshoot {k} [%]" for k in trio),
                    *(f"final error {k} [%]" for k in trio),
                ),
                tuple(rows),
                "difference = batch - exact",
            ),
            Table(
                (
                    "substeps",
                    "h [s]",
                    "rise batch [s]",
                    "rise exact [s]",
                    "rise error [s]",
                    "overshoot batch [%]",
                    "overshoot exact [%]",
                    "overshoot error [%]",
                    "final error batch [%]",
                    "final error exact [%]",
                    "final error error [%]",
                    f"max |{pos.name} error| [{pos.unit}]",
                ),
                conv,
                "Convergence of the batch scheme with the substep count, nominal design at the "
                "nominal parameters; error = batch - exact",
            ),
        ),
    )


def _robust_tuning(s: Mapping) -> Section:
    rt, nlp, ds = s["robust_tuning"], s["robust_nlp_tuning"], s["design_settings"]
    rounds = tuple(
        (
            h["round"],
            h["scenarios"],
            h["kp"],
            h["kd"],
            h["worst_rise_time_s"],
            h["pool"],
            h["pool_violations"],
            h["pool_max_overshoot_pct"],
        )
        for h in rt["scenario_rounds"]
    )
    table = _family(s).params_type
    varied = sorted({k for sc in nlp["scenarios"] for k in sc["changes"]}, key=table.names().index)
    pos = _family(s).position.quantity
    scen = tuple(
        (sc["name"], sc["amplitude"], *(sc["changes"].get(k) for k in varied))
        for sc in nlp["scenarios"]
    )
    st = rt["stats"]
    crit = ds["critical_draws"]
    return Section(
        "robust_tuning",
        "Robust tuning",
        (
            Text(
                f"Grid search (robust_grid): {ds['scenarios']} random design scenarios (seed "
                f"{s['scenario_seed']}), grown round by round (at most {ds['rounds']}) by the "
                f"worst violators among {ds['pool']} pool draws (seed {rt['pool_seed']}). Final: "
                f"Kp = {_g(rt['kp'])}, Kd = {_g(rt['kd'])} on {rt['scenarios']} scenarios, "
                f"{rt['grid_points']} grid points, {st['simulations']} simulations in "
                f"{st['sweep_wall_time_s']:.3g} s; "
                f"{'feasible' if rt['feasible'] else 'NOT feasible'}."
            ),
            Table(
                (
                    "round",
                    "scenarios",
                    "Kp",
                    "Kd",
                    "worst rise time [s]",
                    "pool draws",
                    "pool violations",
                    "pool max overshoot [%]",
                ),
                rounds,
                f"Violation: overshoot > {st['overshoot_limit_pct']:g} % or |final error| > "
                f"{st['final_error_limit_pct']:g} % of the step",
            ),
            Text(
                f"Tuner (robust_nlp): pool draws where the nominal gains overshoot most "
                f"({crit['overshoot']}), rise slowest ({crit['rise_time']}) and end farthest "
                f"({crit['final_error']}) join the tuner's nominal steps. Status: "
                f"{'certified' if nlp['certified'] else 'NOT certified'}, exit code "
                f"{nlp['exit_code']}: {nlp['message']}."
            ),
            Table(
                ("scenario", f"step [{pos.unit}]", *(f"{k} [{table.unit(k)}]" for k in varied)),
                scen,
                "Scenarios of the tuner's min-max NLP; – = nominal value",
            ),
        ),
    )


def _family_model(s: Mapping) -> Section:
    """The family's states and outputs (a family other than the seed's rotary servo)."""
    family = _family(s)
    rows = tuple((q.name, q.unit, q.shown_unit, q.description) for q in family.states)
    pos, speed = family.position, family.speed
    return Section(
        "model",
        "Model",
        (
            Text(
                f"{family.title}. Position output {pos.quantity.name} [{pos.quantity.unit}] "
                f"(transducer {pos.gain}), speed {speed.quantity.name} [{speed.quantity.unit}] "
                f"({speed.gain}); Coulomb {family.friction.kind} {family.friction.coulomb} with "
                "stiction, simulated exactly by stick/slip events; the controller is the "
                "paper's law in the family's units."
            ),
            Table(("state", "SI unit", "shown in", "description"), rows, "States, in order"),
        ),
    )


def _throughput(s: Mapping) -> Section:
    t, ex = s["throughput"], s["executor"]
    rows = tuple(
        (
            name,
            s["samples"],
            b["stats"]["wall_time_s"],
            b["stats"]["simulations_per_s"],
            b["stats"]["chunk_size"],
        )
        for name, b in s["designs"].items()
    )
    return Section(
        "throughput",
        "Throughput",
        (
            Text(
                f"{t['simulations']} closed-loop simulations ({t['counted']}) in "
                f"{t['sweep_wall_time_s']:.3g} s: {t['simulations_per_s']:.4g} simulations per "
                f"second on the {ex['scheduler']} executor with {ex['workers']} worker(s); the "
                f"whole study took {t['study_wall_time_s']:.3g} s."
            ),
            Table(
                ("design", "simulations", "wall time [s]", "simulations/s", "chunk size"),
                rows,
                "Monte Carlo per design",
            ),
        ),
    )


def build(results_dir: Path, summary: Mapping) -> Report:
    """The ``robustness`` report; figures read from ``results_dir``."""
    s = summary
    # the study's four figures must be there (a clear error otherwise), and any other PNG too
    figs = tuple(saved_figures(results_dir, _FIGURE_CAPTIONS, required=_FIGURE_CAPTIONS).values())
    diff = s["exact_check_max_abs_difference"]
    extra = [f"{name}: {p['note']}" for name, p in s["uncertainty"]["parameters"].items()]
    effects = [
        "The Monte Carlo uses the batch fixed-step scheme; on the worst cases it differs from "
        f"the event-driven exact simulator by at most {_g(diff['rise_time_s'])} s in rise time "
        f"and {_g(diff['overshoot_pct'])} % in overshoot."
    ]
    mode = "quick run" if s["quick"] else "full run"
    family = _family(s)
    intro = (
        f"ehopt study robustness ({mode}). Every number below is read from the saved summary.json."
    )
    if family is not ROTARY:  # the seed's servo keeps its report as it was
        intro = (
            f"ehopt study robustness ({mode}) of the {family.name} family ({family.title}); "
            f"tuning study {s['tune_study']['source']}, Monte Carlo on its scenario "
            f"{s['tune_study']['monte_carlo_scenario']}. Every number below is read from the "
            "saved summary.json."
        )
    return Report(
        "Robustness of the PD servo under parameter uncertainty",
        intro,
        (
            _findings(s),
            _setup(s),
            model_section() if family is ROTARY else _family_model(s),
            _designs(s),
            _distributions(s),
            _worst_cases(s),
            _exact_check(s),
            _robust_tuning(s),
            _throughput(s),
            Section("figures", "Figures", figs),
            parameters_section(s),
            assumptions_section(s, effects=effects, extra=extra),
            provenance_section(s),
        ),
    )
