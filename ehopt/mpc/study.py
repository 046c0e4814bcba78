"""The NMPC comparison study: PD vs NMPC (converged and real-time) vs the time-optimal limit.

Over the paper's references (step up 1 rad, step down 0.65 rad, sine 1 rad at
0.5 Hz, ramp 1 rad/s: the sine and ramp values are the ones
`studies/reproduce_paper.py` uses, since the paper gives neither), each
controller runs on the exact plant:

- ``pd``: the paper's analog PD loop with the tuned gains, `ehopt.sim.closed_loop`
  (continuous time, no computation);
- ``nmpc_converged``: Gauss-Newton SQP to convergence every sample (IPOPT
  when it stalls), computation time counted but not acted on (the ideal);
- ``nmpc_rti``: one SQP iteration per sample: the compiled C step of
  `ehopt.export.mpc` when the study script passes a builder for it (and a C
  compiler works), else the Python RTI; the summary says which
  (``mpc_config.rti_implementation``). The Python RTI is real time (a result
  later than the sample time is not applied: shifted previous plan instead);
  the C step has no deadline logic (late samples are counted). With the C
  step, the Python RTI also runs on the nominal scenarios as the reference
  (deadlines counted, not acted on, as for the C step) and the largest
  command difference is recorded (``rti_c_vs_python``);
- ``time_optimal``: the minimum-rise-time trajectory (`ehopt.limit.time_optimal`),
  replayed open loop on the exact plant; steps only.

Then the same with plant parameters off nominal (Le, Tc, Kh +/- 30 %) while
the NMPC keeps the nominal model and the PD its gains.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ehopt.model import references
from ehopt.model.params import Params
from ehopt.mpc.config import OCPConfig
from ehopt.mpc.controller import (
    NMPC,
    ClosedLoopResult,
    MPCConfig,
    closed_loop_cost,
    run_closed_loop,
)
from ehopt.progress import Progress
from ehopt.sim.closed_loop import SimResult, simulate
from ehopt.sim.plant import SampledPlant
from ehopt.sim.plots import new_figure, styled

CONTROLLERS = ("pd", "nmpc_converged", "nmpc_rti", "time_optimal")
PYTHON_RTI = "Python RTI (ehopt.mpc.controller.NMPC: compiled QP builder + qpOASES)"
MISMATCH = {
    "Le-30%": ("Le", 0.7),
    "Le+30%": ("Le", 1.3),
    "Tc-30%": ("Tc", 0.7),
    "Tc+30%": ("Tc", 1.3),
    "Kh-30%": ("Kh", 0.7),
    "Kh+30%": ("Kh", 1.3),
}
QUICK_MISMATCH = ("Le+30%", "Tc+30%")
ROW_KEYS = (
    "rise_time_s",
    "overshoot_pct",
    "final_error_pct",
    "settling_time_s",
    "iae",
    "effort_v2s",
    "solve_time_ms_p50",
    "solve_time_ms_p99",
    "solve_time_ms_max",
    "cpu_time_ms_p50",
    "cpu_time_ms_p99",
    "cpu_time_ms_max",
    "deadline_misses",
    "failures",
    "fallbacks",
    "closed_loop_cost",
)


@dataclass(frozen=True)
class Scenario:
    """A reference and its simulated time span [s]."""

    name: str
    reference: references.Reference
    t_final: float


def scenarios(quick: bool) -> list[Scenario]:
    """The paper's four references; shorter spans in quick mode."""
    step_t = 0.4 if quick else 0.8
    return [
        Scenario("step_up", references.step(1.0), step_t),
        Scenario("step_down", references.step(-0.65), step_t),
        Scenario("sine", references.sine(1.0, 0.5), 1.0 if quick else 4.0),
        Scenario("ramp", references.ramp(1.0), 0.5 if quick else 2.0),
    ]


@dataclass
class StudyOutput:
    """What `run` returns: the summary, figures and extra files for `write_results`."""

    summary: dict
    figures: dict = field(default_factory=dict)
    files: dict = field(default_factory=dict)
    runs: dict = field(default_factory=dict)


# --- PD gains ------------------------------------------------------------------------------
def pd_gains(results_root: Path, params: Params, quick: bool) -> tuple[float, float, str]:
    """Tuned (kp, kd) from ``results/tune_pd/summary.json``, else re-tuned by the tuner.

    Returns ``(kp, kd, source)``. Raises RuntimeError if neither works.
    """
    path = results_root / "tune_pd" / "summary.json"
    if path.is_file():
        data = json.loads(path.read_text())
        try:
            kp, kd = float(data["pd"]["kp"]), float(data["pd"]["kd"])
        except (KeyError, TypeError, ValueError) as err:
            raise RuntimeError(f"{path}: no numeric pd.kp / pd.kd ({err})") from None
        return kp, kd, f"tuned, read from {path.relative_to(results_root.parent)}"
    try:
        return _retune(quick)
    except Exception as err:  # noqa: BLE001 - report why, whatever the tuner raised
        raise RuntimeError(
            f"{path} is missing and re-tuning with ehopt.tuning.study failed: "
            f"{type(err).__name__}: {err}"
        ) from None


def _retune(quick: bool) -> tuple[float, float, str]:
    """The tuner's default study (steps up 1 rad, down 0.65 rad), PD design only."""
    import dataclasses

    from ehopt.tuning.study import run as tune_run
    from ehopt.tuning.study_file import default_study

    study = dataclasses.replace(default_study(), p_only=False, time_optimal=False, landscape=False)
    out = tune_run(study, quick=quick)
    kp, kd = float(out.summary["pd"]["kp"]), float(out.summary["pd"]["kd"])
    verdict = "certified on the exact model" if out.passed else f"NOT certified: {out.message}"
    return kp, kd, f"re-tuned by ehopt.tuning.study (no saved tune_pd result), {verdict}"


# --- one scenario ---------------------------------------------------------------------------
def _row_from_closed_loop(res: ClosedLoopResult, params: Params, ocp: OCPConfig) -> dict:
    m = res.metrics
    row = dict.fromkeys(ROW_KEYS)
    if "step" in m:
        s = m["step"]
        row.update({k: s[k] for k in ("rise_time_s", "overshoot_pct", "final_error_pct")})
        row["settling_time_s"] = s["settling_time_s"]
        row["iae"] = s["iae"]
    else:
        row["iae"] = m["tracking"]["iae"]
    row["max_abs_error"] = m["tracking"]["max_abs_error"]
    row["effort_v2s"] = m["effort_v2s"]
    st = m["solve_time_ms"]
    row["solve_time_ms_p50"], row["solve_time_ms_p99"] = st["p50"], st["p99"]
    row["solve_time_ms_max"] = st["max"]
    ct = m["cpu_time_ms"]
    row["cpu_time_ms_p50"], row["cpu_time_ms_p99"] = ct["p50"], ct["p99"]
    row["cpu_time_ms_max"] = ct["max"]
    row["deadline_misses"], row["failures"] = res.deadline_misses, res.failures
    row["fallbacks"] = res.fallbacks
    row["closed_loop_cost"] = closed_loop_cost(res, params, ocp)
    row["samples"] = len(res.u)
    return row


def _row_from_pd(sim: SimResult) -> dict:
    row = dict.fromkeys(ROW_KEYS)
    if sim.reference.kind == "step":
        s = sim.step_metrics()
        row.update(
            rise_time_s=s.rise_time_s,
            overshoot_pct=s.overshoot_pct,
            final_error_pct=s.final_error_pct,
            settling_time_s=s.settling_time_s,
            iae=s.iae,
        )
    else:
        row["iae"] = sim.tracking_metrics().iae
    row["max_abs_error"] = sim.tracking_metrics().max_abs_error
    row["effort_v2s"] = float(np.trapezoid(sim.u**2, sim.t))
    row["deadline_misses"] = row["failures"] = row["fallbacks"] = 0
    row["note"] = "analog loop: no computation per sample"
    return row


def _time_optimal(params: Params, amplitude: float, quick: bool):
    from ehopt.limit.time_optimal import time_optimal_step

    start = time.perf_counter()
    res = time_optimal_step(params, amplitude, quick=quick)
    row = dict.fromkeys(ROW_KEYS)
    row["rise_time_s"] = res.rise_time_s if res.success else None
    row["note"] = "open-loop OCP solution; exact-plant replay in exact_open_loop"
    row["solver_status"] = res.status
    row["ocp_wall_time_s"] = time.perf_counter() - start
    if res.exact is not None and res.exact.metrics is not None:
        ex = res.exact.metrics.to_dict()
        row["exact_open_loop"] = {
            k: ex[k] for k in ("rise_time_s", "overshoot_pct", "final_error_pct", "iae")
        }
        row["overshoot_pct"] = ex["overshoot_pct"]
        row["final_error_pct"] = ex["final_error_pct"]
        row["iae"] = ex["iae"]
    return row, res


def run_scenario(
    sc: Scenario,
    model_params: Params,
    plant_params: Params,
    kp: float,
    kd: float,
    mpc: MPCConfig,
    *,
    quick: bool,
    with_optimal: bool,
    progress: Progress | None = None,
    rti_controller: Callable | None = None,
) -> tuple[dict, dict]:
    """All controllers on one scenario: ``(rows by controller, raw runs for figures)``.

    ``rti_controller(reference)`` builds the ``nmpc_rti`` controller (default: the
    Python `NMPC`); with it, the Python RTI also runs as ``runs["nmpc_rti_python"]``.
    """
    progress = progress or Progress.off()
    rows, runs = {}, {}
    sim = simulate(plant_params, kp, kd, sc.reference, sc.t_final, dt=1e-3)
    rows["pd"], runs["pd"] = _row_from_pd(sim), sim
    variants = {
        "nmpc_converged": MPCConfig(**{**vars(mpc), "solver": "sqp", "on_deadline": "count"}),
        "nmpc_rti": MPCConfig(**{**vars(mpc), "solver": "rti", "on_deadline": "fallback"}),
    }
    for name, cfg in variants.items():
        progress.say(f"{sc.name}: {name}")
        compiled = name == "nmpc_rti" and rti_controller is not None
        ctrl = rti_controller(sc.reference) if compiled else NMPC(model_params, sc.reference, cfg)
        plant = SampledPlant(plant_params, cfg.dt)
        res = run_closed_loop(ctrl, plant, sc.reference, sc.t_final)
        rows[name], runs[name] = _row_from_closed_loop(res, model_params, cfg.ocp), res
        if compiled and with_optimal:  # nominal: the Python reference beside the C step
            # deadlines counted, as for the C step: the same solves applied
            ideal = MPCConfig(**{**vars(cfg), "on_deadline": "count"})
            ref_run = run_closed_loop(
                NMPC(model_params, sc.reference, ideal),
                SampledPlant(plant_params, cfg.dt),
                sc.reference,
                sc.t_final,
            )
            runs["nmpc_rti_python"] = ref_run
    if with_optimal and sc.reference.kind == "step":
        rows["time_optimal"], runs["time_optimal"] = _time_optimal(
            plant_params, sc.reference.amplitude, quick
        )
    return rows, runs


# --- the whole study ------------------------------------------------------------------------------
def run(
    params: Params,
    kp: float,
    kd: float,
    gains_source: str,
    *,
    quick: bool = False,
    jit: bool = True,
    dt: float = 2e-3,
    horizon: int = 20,
    progress: Progress | None = None,
    rti_builder: Callable | None = None,
) -> StudyOutput:
    """Run the comparison (nominal and mismatched plants) and build summary and figures.

    ``progress`` gets a line per scenario and controller (default: none).
    ``rti_builder(params, mpc_config) -> (controller(reference) | None, description)``
    supplies the compiled RTI (`ehopt.export.mpc_runtime.compiled_rti_builder`);
    without it, or when it returns None, the Python RTI runs.
    """
    progress = progress or Progress.off()
    mpc = MPCConfig(ocp=OCPConfig(dt=dt, horizon=horizon), jit=jit, fallback_kp=kp, fallback_kd=kd)
    rti_controller, rti_impl = None, PYTHON_RTI
    if rti_builder is not None:
        progress.say("building the compiled RTI step")
        rti_controller, rti_impl = rti_builder(params, mpc)
    out = StudyOutput(summary={})
    nominal, raw = {}, {}
    wall = time.perf_counter()
    for sc in scenarios(quick):
        nominal[sc.name], raw[sc.name] = run_scenario(
            sc,
            params,
            params,
            kp,
            kd,
            mpc,
            quick=quick,
            with_optimal=True,
            progress=progress.child("nominal"),
            rti_controller=rti_controller,
        )
    cases = QUICK_MISMATCH if quick else tuple(MISMATCH)
    mismatch = {}
    for case in cases:
        name, factor = MISMATCH[case]
        plant = params.with_(**{name: factor * getattr(params, name)})
        mismatch[case] = {}
        for sc in scenarios(quick):
            if quick and sc.reference.kind != "step":
                continue
            mismatch[case][sc.name], _ = run_scenario(
                sc,
                params,
                plant,
                kp,
                kd,
                mpc,
                quick=quick,
                with_optimal=False,
                progress=progress.child(case),
                rti_controller=rti_controller,
            )
    out.summary = _summary(params, kp, kd, gains_source, mpc, quick, nominal, mismatch)
    out.summary["mpc_config"]["rti_implementation"] = rti_impl
    if rti_controller is not None:
        out.summary["mpc_config"]["rti_deadline"] = (
            "compiled C step: late samples are counted, the result is applied"
        )
        out.summary["rti_c_vs_python"] = {
            sc: {
                "max_abs_du_v": float(np.max(np.abs(r["nmpc_rti"].u - r["nmpc_rti_python"].u))),
                "samples": len(r["nmpc_rti"].u),
                "python_fallbacks": r["nmpc_rti_python"].fallbacks,
            }
            for sc, r in raw.items()
        }
        worst = max(v["max_abs_du_v"] for v in out.summary["rti_c_vs_python"].values())
        out.summary["findings"] = [  # the C step applies late results: say so
            f.replace(" and used the fallback.", " (counted: the C step applies its result).")
            for f in out.summary["findings"]
        ]
        out.summary["findings"].append(
            f"The RTI ran as the compiled C step (ehopt export mpc, through ctypes); the Python "
            f"RTI on the same nominal scenarios commands at most {worst:.3g} V differently "
            "at any sample."
        )
    out.summary["wall_time_s"] = time.perf_counter() - wall
    out.runs = raw
    out.figures = _figures(raw, nominal, mismatch, mpc, quick)
    return out


def _ratio(a, b):
    if a is None or b is None or not (math.isfinite(a) and math.isfinite(b)) or b == 0:
        return None
    return a / b


def _summary(params, kp, kd, source, mpc: MPCConfig, quick, nominal, mismatch) -> dict:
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
            c: _ratio(rows[c]["rise_time_s"], topt["rise_time_s"]) for c in CONTROLLERS[:3]
        }
    all_rti = [rows["nmpc_rti"] for rows in nominal.values()]
    findings = _findings(nominal, mismatch, rti_vs, limit, mpc)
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
            "state_measurement": "full state measured (no estimator)",
        },
        "scenarios": {
            sc.name: {"reference": sc.reference.describe(), "t_final_s": sc.t_final}
            for sc in scenarios(quick)
        },
        "results": {"nominal": nominal, "mismatch": mismatch},
        "mismatch_cases": {
            c: {"param": MISMATCH[c][0], "factor": MISMATCH[c][1]} for c in mismatch
        },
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


# --- figures --------------------------------------------------------------------------------------
_LABELS = {
    "pd": "PD (analog, tuned)",
    "nmpc_converged": "NMPC converged",
    "nmpc_rti": "NMPC RTI",
    "nmpc_rti_python": "NMPC RTI, Python reference",
    "time_optimal": "time-optimal (open loop)",
}


def _trace(run):
    """(t, theta_load, t_u, u) of any run object."""
    if isinstance(run, SimResult):
        return run.t, run.theta_load, run.t, run.u
    if isinstance(run, ClosedLoopResult):
        return run.t, run.theta_load, run.t[:-1], run.u
    t = np.asarray(run.t)
    return t, np.asarray(run.theta_load), t[:-1], np.asarray(run.u)


def _figures(raw, nominal, mismatch, mpc: MPCConfig, quick: bool) -> dict:
    figs = {}
    for sc, runs in raw.items():
        fig, axes = new_figure(2, 1, size=(7.5, 5.5))
        with styled():
            ax_y, ax_u = axes[:, 0]
            ref_run = runs["nmpc_rti"]
            ax_y.plot(ref_run.t, ref_run.ref, "k--", lw=1.1, label="reference")
            for name in CONTROLLERS:
                if name not in runs:
                    continue
                t, y, tu, u = _trace(runs[name])
                style = {"drawstyle": "steps-post"} if name != "pd" else {}
                ax_y.plot(t, y, label=_LABELS[name])
                ax_u.plot(tu, u, label=_LABELS[name], **style)
            ax_y.set_ylabel("theta_load [rad]")
            ax_y.set_title(f"{sc}: exact plant, nominal parameters")
            ax_y.legend(loc="best")
            ax_u.set_ylabel("u [V]")
            ax_u.set_xlabel("t [s]")
        figs[f"response_{sc}"] = fig
    fig, axes = new_figure(1, 1, size=(7.0, 4.0), sharex=False)
    with styled():
        ax = axes[0, 0]
        compiled = all("nmpc_rti_python" in runs for runs in raw.values())
        for name in ("nmpc_rti", "nmpc_rti_python", "nmpc_converged"):
            if name == "nmpc_rti_python" and not compiled:
                continue
            ms = np.concatenate([1e3 * runs[name].solve_times_s for runs in raw.values()])
            label = "NMPC RTI, compiled C" if compiled and name == "nmpc_rti" else _LABELS[name]
            ax.plot(np.sort(ms), np.linspace(0, 1, len(ms)), label=f"{label} (n={len(ms)})")
        ax.axvline(1e3 * mpc.dt, color="k", ls=":", label=f"Ts = {1e3 * mpc.dt:g} ms")
        ax.set_xscale("log")
        ax.set_xlabel("solve time per sample [ms]")
        ax.set_ylabel("fraction of samples")
        ax.set_title("Computation time per sample, all nominal scenarios")
        ax.legend(loc="lower right")
    figs["solve_times"] = fig
    if mismatch:
        cases = list(mismatch)
        fig, axes = new_figure(1, 3, size=(13.0, 4.2), sharex=False)
        with styled():
            for ax, key, label in zip(
                axes[0],
                ("rise_time_s", "overshoot_pct", "iae"),
                ("rise time [s]", "overshoot [%]", "IAE [rad s]"),
                strict=True,
            ):
                width = 0.27
                x = np.arange(len(cases))
                for i, name in enumerate(("pd", "nmpc_converged", "nmpc_rti")):
                    vals = [
                        np.nan
                        if mismatch[c]["step_up"][name][key] is None
                        else mismatch[c]["step_up"][name][key]
                        for c in cases
                    ]
                    ax.bar(x + (i - 1) * width, vals, width, label=_LABELS[name])
                ax.set_xticks(x, cases, rotation=30)
                ax.set_ylabel(label)
                ax.set_title(f"step up 1 rad, plant off nominal: {label}", fontsize=9)
            axes[0, 0].legend(loc="lower right", fontsize=8)
        figs["mismatch_step_up"] = fig
    return figs
