"""Summary and findings of the ``mpc_compare`` study (`ehopt.mpc.rotary.study`): numbers
to sentences."""

from __future__ import annotations

import math

from ehopt.mpc.controller import MPCConfig

CONTROLLERS = ("pd", "pd_deployable", "nmpc_converged", "nmpc_rti", "nmpc_measured", "time_optimal")


def _ratio(a, b):
    if a is None or b is None or not (math.isfinite(a) and math.isfinite(b)) or b == 0:
        return None
    return a / b


def summary(
    params, kp, kd, source, mpc: MPCConfig, quick, nominal, mismatch, scenario_info
) -> dict:
    """The study's summary from its rows (``scenario_info``: ``{name: {reference, t_final_s}}``)."""
    ocp = mpc.ocp
    rti_vs = {}
    for sc, rows in nominal.items():
        c_rti, c_conv = (
            rows["nmpc_rti"]["closed_loop_cost"],
            rows["nmpc_converged"]["closed_loop_cost"],
        )
        ratio = _ratio(c_rti, c_conv)
        rti_vs[sc] = {
            "cost_rti": c_rti,
            "cost_converged": c_conv,
            "ratio": ratio,
            "within_10pct": ratio is not None and ratio <= 1.1,
        }
    limit = {}
    for sc, rows in nominal.items():
        topt = rows.get("time_optimal")
        if topt is None or topt["rise_time_s"] is None:
            continue
        limit[sc] = {
            c: _ratio(rows[c]["rise_time_s"], topt["rise_time_s"])
            for c in CONTROLLERS[:-1]
            if c in rows
        }
    all_rti = [rows["nmpc_rti"] for rows in nominal.values()]
    findings = _findings(nominal, mismatch, rti_vs, limit, mpc)
    findings.insert(0, "Main NMPC: nmpc_measured (rig sensors, estimator, tightened bound).")
    return {
        "study": "mpc_compare",
        "quick": quick,
        "params": params.to_dict(),
        "params_table": params.table(),
        "pd_gains": {"kp": kp, "kd": kd, "source": source},
        "mpc_config": {
            "dt_s": ocp.dt,
            "horizon": ocp.horizon,
            "horizon_s": ocp.dt * ocp.horizon,
            "integrator": ocp.integrator,
            "substeps": ocp.n_substeps,
            "smoothing": vars(ocp.smoothing),
            "weights": vars(ocp.weights),
            "constraints": ocp.constraints,
            "lead_time_s": ocp.lead,
            "tail_time_s": ocp.tail_time,
            "tail_steps": ocp.tail_steps,
            "tail_model": [list(item) for item in ocp.tail_model],
            "qp_solver": mpc.qp_solver,
            "jit": mpc.jit,
            "deadline_s": mpc.deadline,
            "deadline_clock": mpc.deadline_clock,
            "solve_time_ms_is": "wall clock per sample (includes other jobs' time slices)",
            "cpu_time_ms_is": "CPU time of the computing thread per sample",
            "tail_lead_time_s": ocp.tail_lead_time,
            "backoff_rad": ocp.backoff_rad,
            "state_measurement": (
                "nmpc_converged, nmpc_rti: full state measured, noise-free, no delay (the ideal "
                "references); nmpc_measured: see 'measured'"
            ),
        },
        "scenarios": scenario_info,
        "results": {"nominal": nominal, "mismatch": mismatch},
        "rti_vs_converged": rti_vs,
        "rise_time_over_time_optimal": limit,
        "rti_timing_all_nominal_ms": {
            "p50_max_over_scenarios": max(r["solve_time_ms_p50"] for r in all_rti),
            "p99_max_over_scenarios": max(r["solve_time_ms_p99"] for r in all_rti),
            "max": max(r["solve_time_ms_max"] for r in all_rti),
            "cpu_p50_max_over_scenarios": max(r["cpu_time_ms_p50"] for r in all_rti),
            "cpu_p99_max_over_scenarios": max(r["cpu_time_ms_p99"] for r in all_rti),
            "cpu_max": max(r["cpu_time_ms_max"] for r in all_rti),
            "deadline_misses": sum(r["deadline_misses"] for r in all_rti),
            "samples": sum(r["samples"] for r in all_rti),
        },
        "findings": findings,
    }


def _fmt(v, spec=".3g"):
    return "n/a" if v is None else format(v, spec)


def _findings(nominal, mismatch, rti_vs, limit, mpc: MPCConfig) -> list[str]:
    out = []
    for sc in ("step_up", "step_down"):
        if sc not in nominal:
            continue
        rows = nominal[sc]
        topt = rows.get("time_optimal", {}).get("rise_time_s")
        pd, rti = rows["pd"]["rise_time_s"], rows["nmpc_rti"]["rise_time_s"]
        conv = rows["nmpc_converged"]["rise_time_s"]
        gap = ""
        if topt is not None and pd is not None and rti is not None:
            ratios = ", ".join(
                f"{n} {v / topt:.4f}"
                for n, v in (("PD", pd), ("converged NMPC", conv), ("RTI", rti))
                if v is not None
            )
            gap = f" (rise time / limit: {ratios})"
        out.append(
            f"{sc}: rise time PD {_fmt(pd, '.4g')} s, NMPC-RTI {_fmt(rti, '.4g')} s, converged "
            f"NMPC {_fmt(conv, '.4g')} s, time-optimal limit {_fmt(topt, '.4g')} s"
            + gap
            + f"; overshoot PD {_fmt(rows['pd']['overshoot_pct'])} %, RTI "
            f"{_fmt(rows['nmpc_rti']['overshoot_pct'])} %; final error PD "
            f"{_fmt(rows['pd']['final_error_pct'])} %, RTI "
            f"{_fmt(rows['nmpc_rti']['final_error_pct'])} %."
        )
    for sc in ("sine", "ramp"):
        if sc in nominal:
            rows = nominal[sc]
            out.append(
                f"{sc}: IAE PD {_fmt(rows['pd']['iae'])} rad s, NMPC-RTI "
                f"{_fmt(rows['nmpc_rti']['iae'])} rad s (the NMPC previews the reference over "
                f"its {1e3 * mpc.ocp.dt * mpc.ocp.horizon:.0f} ms horizon and feeds forward the "
                "steady valve flow; the PD does neither)."
            )
    worst = max((v["ratio"] for v in rti_vs.values() if v["ratio"] is not None), default=None)
    out.append(
        f"Closed-loop cost of the RTI relative to converged NMPC: at most {_fmt(worst, '.4f')} "
        "over the nominal scenarios (goal <= 1.10)."
    )
    t = [r["nmpc_rti"] for r in nominal.values()]
    out.append(
        f"RTI computation per sample over all nominal scenarios, CPU time of the thread: p50 "
        f"up to {max(r['cpu_time_ms_p50'] for r in t):.3g} ms, p99 up to "
        f"{max(r['cpu_time_ms_p99'] for r in t):.3g} ms, max "
        f"{max(r['cpu_time_ms_max'] for r in t):.3g} ms; wall clock: p50 up to "
        f"{max(r['solve_time_ms_p50'] for r in t):.3g} ms, p99 up to "
        f"{max(r['solve_time_ms_p99'] for r in t):.3g} ms, max "
        f"{max(r['solve_time_ms_max'] for r in t):.3g} ms (the machine is shared: the wall "
        f"clock includes other jobs' time slices); against Ts = {1e3 * mpc.dt:g} ms, "
        f"{sum(r['deadline_misses'] for r in t)} of {sum(r['samples'] for r in t)} samples "
        f"missed the deadline on the {mpc.deadline_clock} clock and used the fallback."
    )
    for case, scs in mismatch.items():
        parts = []
        for sc, rows in scs.items():
            parts.append(
                f"{sc}: overshoot PD {_fmt(rows['pd']['overshoot_pct'])} % / RTI "
                f"{_fmt(rows['nmpc_rti']['overshoot_pct'])} %, final error PD "
                f"{_fmt(rows['pd']['final_error_pct'])} % / RTI "
                f"{_fmt(rows['nmpc_rti']['final_error_pct'])} %"
                if rows["pd"]["overshoot_pct"] is not None
                else f"{sc}: IAE PD {_fmt(rows['pd']['iae'])} / RTI {_fmt(rows['nmpc_rti']['iae'])}"
            )
        out.append(f"plant {case} (NMPC model nominal): " + "; ".join(parts) + ".")
    return out


def findings_measured(summary: dict) -> list[str]:
    """Sentences on the measured-output NMPC: price, mismatch bound, Monte Carlo, timing."""
    out = []
    nominal, mismatch = summary["results"]["nominal"], summary["results"]["mismatch"]
    m = summary["measured"]
    for sc in ("step_up", "step_down"):
        rows = nominal.get(sc)
        if rows is None or "nmpc_measured" not in rows:
            continue
        meas, rti = rows["nmpc_measured"]["rise_time_s"], rows["nmpc_rti"]["rise_time_s"]
        topt = rows.get("time_optimal", {}).get("rise_time_s")
        out.append(
            f"{sc}, price of the rig: measured-output NMPC rise time {_fmt(meas, '.4g')} s vs "
            f"full-state NMPC {_fmt(rti, '.4g')} s (x{_fmt(_ratio(meas, rti), '.4f')}) and the "
            f"time-optimal limit {_fmt(topt, '.4g')} s (x{_fmt(_ratio(meas, topt), '.4f')}); "
            f"overshoot {_fmt(rows['nmpc_measured']['overshoot_pct'])} %, final error "
            f"{_fmt(rows['nmpc_measured']['final_error_pct'])} %."
        )
    worst, where = -1.0, None
    for case, scs in mismatch.items():
        for sc in ("step_up", "step_down"):
            row = scs.get(sc, {}).get("nmpc_measured")
            if (
                row is not None
                and row["overshoot_pct"] is not None
                and row["overshoot_pct"] > worst
            ):
                worst, where = row["overshoot_pct"], f"{case} {sc}"
    if where is not None:
        verdict = "held" if worst <= 0.1 else "NOT held"
        out.append(
            f"Bound under mismatch ({', '.join(mismatch)}; noisy, quantised, delayed sensors): "
            f"largest overshoot of the measured-output NMPC {worst:.3g} % ({where}): the 0.1 % "
            f"bound is {verdict}."
        )
    pd = m["pd_deployable"]
    out.append(
        f"Deployable PD beside it (same draws, same noise): kp = {pd['kp']:.4g}, kd = "
        f"{pd['kd']:.4g}, {pd['source']}."
    )
    mc = m["monte_carlo"]
    for ctrl, label in (("nmpc", "measured-output NMPC"), ("pd", "deployable PD")):
        c = mc["controllers"][ctrl]
        e = c["either_step"]
        out.append(
            f"Monte Carlo ({mc['draws']} draws of {m['uncertainty']}, steps up 1 rad and down "
            f"0.65 rad each): {label} overshoots > 0.1 % in {e['violations']} draws, "
            f"probability {e['probability']:.3g} (95 % upper bound {e['upper_95']:.3g}); rise "
            f"time p50 {_fmt(c['step_up']['rise_time_s']['p50'], '.4g')} s up, "
            f"{_fmt(c['step_down']['rise_time_s']['p50'], '.4g')} s down; largest overshoot "
            f"{max(c[sc]['overshoot_pct']['max'] for sc in ('step_up', 'step_down')):.3g} %."
        )
    t = [r["nmpc_measured"] for r in nominal.values() if "nmpc_measured" in r]
    if t:
        out.append(
            f"Measured-output NMPC computation per sample ({m['implementation']}), all nominal "
            f"scenarios, CPU time: p50 up to {max(r['cpu_time_ms_p50'] for r in t):.3g} ms, p99 "
            f"up to {max(r['cpu_time_ms_p99'] for r in t):.3g} ms; wall clock p99 up to "
            f"{max(r['solve_time_ms_p99'] for r in t):.3g} ms (Ts = "
            f"{1e3 * summary['mpc_config']['dt_s']:g} ms)."
        )
    cvp = summary.get("measured_c_vs_python")
    if cvp:
        out.append(
            "The measured-output C step (ehopt_mpc_step_measured) and the Python EKF + RTI "
            f"command at most {max(v['max_abs_du_v'] for v in cvp.values()):.3g} V differently "
            "on the nominal scenarios (the same measurements)."
        )
    return out
