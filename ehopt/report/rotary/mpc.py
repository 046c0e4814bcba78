"""Design report of the ``mpc_compare`` study, built from its saved results folder only."""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path

from ehopt.report.document import Bullets, Report, Section, Table, Text
from ehopt.report.sections import (
    assumptions_section,
    figure,
    parameters_section,
    provenance_section,
)

_COLS = (
    "scenario",
    "controller",
    "rise [s]",
    "overshoot [%]",
    "final error [%]",
    "settling [s]",
    "IAE [rad s]",
    "effort [V^2 s]",
    "wall p50 [ms]",
    "wall p99 [ms]",
    "CPU p50 [ms]",
    "CPU p99 [ms]",
    "deadline misses",
    "fallbacks",
)


def _rows(results: Mapping, scenario_names) -> tuple:
    rows = []
    for sc in scenario_names:
        for ctrl, r in results[sc].items():
            rows.append(
                (
                    sc,
                    ctrl,
                    r.get("rise_time_s"),
                    r.get("overshoot_pct"),
                    r.get("final_error_pct"),
                    r.get("settling_time_s"),
                    r.get("iae"),
                    r.get("effort_v2s"),
                    r.get("solve_time_ms_p50"),
                    r.get("solve_time_ms_p99"),
                    r.get("cpu_time_ms_p50"),
                    r.get("cpu_time_ms_p99"),
                    r.get("deadline_misses"),
                    r.get("fallbacks"),
                )
            )
    return tuple(rows)


def _rti_bullet(cfg: Mapping) -> str:
    impl = cfg.get("rti_implementation")
    python = (
        f"condensed QP ({cfg['qp_solver']}), QP builder "
        f"{'compiled to C' if cfg['jit'] else 'in the CasADi VM'}; a result later than "
        f"{1e3 * cfg['deadline_s']:g} ms on the {cfg.get('deadline_clock', 'wall')} clock is "
        "not applied (shifted plan)"
    )
    if impl is None or impl.startswith("Python RTI"):
        note = f" [{impl}]" if impl else ""
        return f"NMPC RTI: one SQP iteration per sample, {python}{note}."
    return (
        f"NMPC RTI: one SQP iteration per sample as the {impl}; "
        f"{cfg.get('rti_deadline', '')}. The Python RTI ({python}) runs beside it on the "
        "nominal scenarios as the reference."
    )


def build(results_dir: str | Path, summary: Mapping | None = None) -> Report:
    """The report of a saved ``mpc_compare`` folder (nothing is solved or simulated)."""
    folder = Path(results_dir)
    if summary is None:
        summary = json.loads((folder / "summary.json").read_text())
    cfg = summary["mpc_config"]
    nominal = summary["results"]["nominal"]
    gains = summary["pd_gains"]
    setup = Section(
        "setup",
        "Controllers and set-up",
        (
            Text(
                "Every closed loop runs on the exact plant (stick/slip friction, hard saturation, "
                "deadband). The NMPC predicts with the smoothed servo model on scaled states."
            ),
            Bullets(
                (
                    f"PD: the paper's analog loop, kp = {gains['kp']:.4g}, kd = {gains['kd']:.4g} "
                    f"({gains['source']}).",
                    f"NMPC: Ts = {1e3 * cfg['dt_s']:g} ms, N = {cfg['horizon']} "
                    f"({1e3 * cfg['horizon_s']:g} ms), {cfg['integrator']} with "
                    f"{cfg['substeps']} substep(s) per interval, multiple shooting, hard input "
                    f"bounds, {cfg['constraints']} no-overshoot constraints (exact L-infinity "
                    f"penalty, lead {1e3 * cfg['lead_time_s']:g} ms), terminal LQR cost and a "
                    f"full-braking terminal set ({cfg['tail_steps']} points over "
                    f"{cfg['tail_time_s']:g} s); {cfg['state_measurement']}.",
                    "NMPC converged: Gauss-Newton SQP iterated to |du| < 1e-6 V every sample "
                    "(IPOPT when it stalls); its computation time is counted, not acted on.",
                    _rti_bullet(cfg),
                    "Time-optimal: minimum 10-90 % rise-time OCP (ehopt.limit.time_optimal), "
                    "its input replayed open loop on the exact plant; steps only.",
                    *_measured_bullets(summary),
                )
            ),
        ),
    )
    names = list(nominal)
    metrics = Section(
        "metrics",
        "Metrics per controller and scenario (nominal plant)",
        (
            Table(_COLS, _rows(nominal, names), "IAE over the whole run; n/a where undefined"),
            *(
                figure(folder, f"response_{sc}", f"{sc}: load angle and valve command")
                for sc in names
            ),
        ),
    )
    limit = summary.get("rise_time_over_time_optimal", {})
    rti = summary["rti_vs_converged"]
    timing = summary["rti_timing_all_nominal_ms"]
    compare = Section(
        "limit",
        "Gap to the physical limit, real-time cost",
        (
            Table(
                (
                    "scenario",
                    "PD / limit",
                    "PD deployable / limit",
                    "NMPC converged / limit",
                    "NMPC RTI (full state) / limit",
                    "NMPC measured / limit",
                ),
                tuple(
                    (
                        sc,
                        r.get("pd"),
                        r.get("pd_deployable"),
                        r.get("nmpc_converged"),
                        r.get("nmpc_rti"),
                        r.get("nmpc_measured"),
                    )
                    for sc, r in limit.items()
                ),
                "rise time divided by the time-optimal rise time (the price of the rig: "
                "NMPC measured against NMPC RTI)",
            ),
            Table(
                ("scenario", "cost RTI", "cost converged", "ratio", "within 10 %"),
                tuple(
                    (sc, r["cost_rti"], r["cost_converged"], r["ratio"], r["within_10pct"])
                    for sc, r in rti.items()
                ),
                "closed-loop NMPC stage cost summed over the run",
            ),
            Text(
                f"RTI computation per sample over all nominal scenarios, CPU time of the "
                f"computing thread: p50 <= {timing['cpu_p50_max_over_scenarios']:.3g} ms, p99 <= "
                f"{timing['cpu_p99_max_over_scenarios']:.3g} ms, max {timing['cpu_max']:.3g} ms; "
                f"wall clock: p50 <= {timing['p50_max_over_scenarios']:.3g} ms, p99 <= "
                f"{timing['p99_max_over_scenarios']:.3g} ms, max {timing['max']:.3g} ms (shared "
                f"2-core machine); {timing['deadline_misses']} of {timing['samples']} samples "
                "over the deadline."
            ),
            figure(folder, "solve_times", "Distribution of the solve time per sample"),
        ),
    )
    blocks = []
    for case, scs in summary["results"]["mismatch"].items():
        blocks.append(Table(_COLS, _rows(scs, list(scs)), f"plant {case}, NMPC model nominal"))
    cases = summary.get("mismatch_cases", {})
    if cases:
        blocks.insert(0, Bullets(tuple(f"{c}: {d.get('plant', d)}" for c, d in cases.items())))
    for sc in ("step_up", "step_down"):
        if (folder / f"mismatch_{sc}.png").is_file():
            blocks.append(figure(folder, f"mismatch_{sc}", f"{sc} with the plant off nominal"))
    mismatch = Section("mismatch", "Model mismatch", tuple(blocks))
    measured = _measured_section(folder, summary)
    findings = Section("findings", "Findings", (Bullets(tuple(summary["findings"])),))
    extra = [
        f"{sc}: {d['reference']}, simulated for {d['t_final_s']:g} s"
        for sc, d in summary["scenarios"].items()
    ]
    return Report(
        "NMPC vs tuned PD vs the time-optimal limit",
        "ehopt study mpc_compare" + (" (quick run)" if summary.get("quick") else ""),
        (
            findings,
            setup,
            metrics,
            compare,
            *([measured] if measured is not None else []),
            mismatch,
            parameters_section(summary),
            assumptions_section(summary, extra=extra),
            provenance_section(summary),
        ),
    )


def _measured_bullets(summary: Mapping) -> tuple[str, ...]:
    m = summary.get("measured")
    if m is None:
        return ()
    t, e, pd = m["tightening"], m["estimator"], m["pd_deployable"]
    tail = ", ".join(f"{n} x{f:g}" for n, f in t["tail_model"]) or "nominal"
    return (
        f"NMPC measured (the main NMPC): {m['implementation']}; it reads the load angle and "
        f"the motor speed through {m['loop_description']}; estimator: {e['method']}"
        f"{' (why: ' + e['why'] + ')' if e.get('why') else ''}; the "
        f"no-overshoot rows tightened: lead {1e3 * t['lead_time_s']:g} ms on the horizon, "
        f"{1e3 * t['tail_lead_time_s']:g} ms on the brake tail's stopping points (both "
        f"proportional to the speed, zero at rest), brake tail with {tail}, constant back-off "
        f"{1e3 * t['backoff_rad']:g} mrad; delay compensated: {m['delay_samples']} sample.",
        f"PD deployable: kp = {pd['kp']:.4g}, kd = {pd['kd']:.4g}, {pd['source']}.",
    )


def _measured_section(folder: Path, summary: Mapping) -> Section | None:
    m = summary.get("measured")
    if m is None:
        return None
    mc = m["monte_carlo"]
    rows = []
    for ctrl, label in (("nmpc", "NMPC measured"), ("pd", "PD deployable")):
        c = mc["controllers"][ctrl]
        for sc in ("step_up", "step_down"):
            r = c[sc]
            rows.append(
                (
                    label,
                    sc,
                    r["violations"],
                    r["probability"],
                    r["upper_95"],
                    r["overshoot_pct"]["p99"],
                    r["overshoot_pct"]["max"],
                    r["rise_time_s"]["p5"],
                    r["rise_time_s"]["p50"],
                    r["rise_time_s"]["p95"],
                    r["abs_final_error_pct"]["p95"],
                )
            )
        e = c["either_step"]
        rows.append((label, "either step", e["violations"], e["probability"], e["upper_95"]))
    cols = (
        "controller",
        "step",
        "draws > 0.1 %",
        "P(overshoot > 0.1 %)",
        "95 % upper bound",
        "overshoot p99 [%]",
        "overshoot max [%]",
        "rise p5 [s]",
        "rise p50 [s]",
        "rise p95 [s]",
        "|final error| p95 [%]",
    )
    blocks = [
        Text(
            f"Monte Carlo over the uncertainty preset '{m['uncertainty']}': {mc['draws']} draws "
            f"(seed {mc['seed']}), each a step up 1 rad and a step down 0.65 rad of "
            f"{mc['t_final_s']:g} s for both controllers, with the noise realisation of its draw "
            f"({mc['noise']}); upper bounds exact (Clopper-Pearson); wall time "
            f"{mc['wall_time_s']:.0f} s over {mc['workers']} process(es)."
        ),
        Table(cols, tuple(rows), "probability of overshoot above 0.1 % of the step"),
    ]
    if (folder / "monte_carlo.png").is_file():
        blocks.append(figure(folder, "monte_carlo", "Monte Carlo: rise time and overshoot"))
    cvp = summary.get("measured_c_vs_python")
    if cvp:
        blocks.append(
            Text(
                "The compiled measured step and the Python EKF + RTI on the same measurements "
                "(nominal scenarios): largest command difference "
                f"{max(v['max_abs_du_v'] for v in cvp.values()):.3g} V."
            )
        )
    return Section("measured", "The NMPC on the rig's sensors", tuple(blocks))
