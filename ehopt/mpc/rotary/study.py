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
- ``nmpc_measured``: the main NMPC, the one a rig can run: it reads the load
  angle and the motor speed through the deployable loop's converters and noise
  at its own sample time with one sample of computation delay, estimates the
  rest (`ehopt.mpc.estimator`: EKF with the leakage deviation) and keeps the
  no-overshoot bound tightened for model mismatch (`ehopt.mpc.measured_study`);
  the compiled C step ``ehopt_mpc_step_measured`` when the study script passes
  a builder, else the Python `ehopt.mpc.measured.MeasuredNMPC`;
- ``pd_deployable``: the deployable sampled PD (`ehopt.sim.sampled`), the design
  the tuning study certifies for the loop as built, when the study script
  passes one;
- ``time_optimal``: the minimum-rise-time trajectory (`ehopt.limit.time_optimal`),
  replayed open loop on the exact plant; steps only.

``nmpc_converged`` and ``nmpc_rti`` measure the full state, noise-free and
without delay: the ideal references the measured-output NMPC pays against.
Then the same with plant parameters off nominal (Le, Tc, Kh +/- 30 %, the hot-
and cold-oil ends of the uncertainty preset) while the NMPC keeps the nominal
model and the PD its gains, and a Monte Carlo over the uncertainty preset of
the measured-output NMPC beside the deployable PD (`ehopt.mpc.measured_study`).
"""

from __future__ import annotations

import functools
import json
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ehopt.model import references
from ehopt.model.families.rotary_params import Params
from ehopt.model.implementation import DEPLOYABLE, Implementation
from ehopt.model.uncertainty import load_uncertainty
from ehopt.mpc.config import OCPConfig
from ehopt.mpc.controller import (
    NMPC,
    ClosedLoopResult,
    MPCConfig,
    closed_loop_cost,
    run_closed_loop,
)
from ehopt.mpc.estimator import EstimatorConfig
from ehopt.mpc.measured import estimator_config, rig_implementation
from ehopt.mpc.measured_study import (
    SampledPDDesign,
    mismatch_plants,
    monte_carlo,
    python_measured_factory,
    robust_ocp,
    run_measured,
    run_pd_sampled,
)
from ehopt.mpc.rotary.study_figures import figures
from ehopt.mpc.rotary.study_summary import findings_measured, summary
from ehopt.progress import Progress
from ehopt.sim.closed_loop import SimResult, simulate
from ehopt.sim.plant import SampledPlant

PYTHON_RTI = "Python RTI (ehopt.mpc.controller.NMPC: compiled QP builder + qpOASES)"
PYTHON_MEASURED = "Python EKF + RTI (ehopt.mpc.measured.MeasuredNMPC)"
QUICK_MISMATCH = ("Le+30%", "Tc-30%", "hot_oil")
MC_DRAWS, MC_DRAWS_QUICK, MC_SEED = 500, 2, 2024
# the step scenarios' span: a late overshoot (a PD creeping past the reference after
# its rise, the tuning study's binding point is near 0.5 s) is inside the window
MC_T_FINAL, MC_T_FINAL_QUICK = 0.8, 0.3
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
    """The paper's four references; shorter spans in quick mode (sine: its first quarter
    period, ramp: 0.25 s, past the NMPC's 40 ms preview)."""
    step_t = 0.4 if quick else 0.8
    return [
        Scenario("step_up", references.step(1.0), step_t),
        Scenario("step_down", references.step(-0.65), step_t),
        Scenario("sine", references.sine(1.0, 0.5), 0.5 if quick else 4.0),
        Scenario("ramp", references.ramp(1.0), 0.25 if quick else 2.0),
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


@dataclass(frozen=True)
class MeasuredSetup:
    """The measured-output NMPC of the study and the deployable PD beside it.

    Attributes
    ----------
    config : its NMPC options (`robust_ocp`, one sample of delay compensated)
    estimator : its EKF noise levels
    implementation : the rig's loop at the NMPC's sample time (converters, noise, delay)
    factory : ``factory(reference)`` -> the controller (compiled C step or Python)
    python_factory : the Python `MeasuredNMPC` factory (the reference beside the C step)
    description : which implementation runs
    pd : the deployable PD (None: not run)
    """

    config: MPCConfig
    estimator: EstimatorConfig
    implementation: Implementation
    factory: Callable
    python_factory: Callable
    description: str
    pd: SampledPDDesign | None
    cache: dict = field(default_factory=dict, compare=False, repr=False)

    def controller(self, reference: references.Reference, python: bool = False):
        """The controller for ``reference``, built once per reference (every run resets it)."""
        key = (reference.describe(), python)
        if key not in self.cache:
            self.cache[key] = (self.python_factory if python else self.factory)(reference)
        return self.cache[key]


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
    measured: MeasuredSetup | None = None,
    converged: bool = True,
    problems: dict | None = None,
) -> tuple[dict, dict]:
    """All controllers on one scenario: ``(rows by controller, raw runs for figures)``.

    ``rti_controller(reference)`` builds the ``nmpc_rti`` controller (default: the
    Python `NMPC`); with it, the Python RTI also runs as ``runs["nmpc_rti_python"]``.
    ``measured`` adds ``nmpc_measured`` (and, with a compiled step on the nominal
    plant, its Python twin as ``runs["nmpc_measured_python"]``) and ``pd_deployable``.
    ``converged=False`` leaves ``nmpc_converged`` out (the quick run's mismatched plants).
    ``problems``: the built OCPs the Python NMPCs share (`NMPC`'s; default: each its own).
    """
    progress = progress or Progress.off()
    rows, runs = {}, {}
    sim = simulate(plant_params, kp, kd, sc.reference, sc.t_final, dt=1e-3)
    rows["pd"], runs["pd"] = _row_from_pd(sim), sim
    variants = {
        "nmpc_converged": MPCConfig(**{**vars(mpc), "solver": "sqp", "on_deadline": "count"}),
        "nmpc_rti": MPCConfig(**{**vars(mpc), "solver": "rti", "on_deadline": "fallback"}),
    }
    if not converged:
        del variants["nmpc_converged"]
    for name, cfg in variants.items():
        progress.say(f"{sc.name}: {name}")
        compiled = name == "nmpc_rti" and rti_controller is not None
        ctrl = (
            rti_controller(sc.reference)
            if compiled
            else NMPC(model_params, sc.reference, cfg, problems=problems)
        )
        plant = SampledPlant(plant_params, cfg.dt)
        res = run_closed_loop(ctrl, plant, sc.reference, sc.t_final)
        rows[name], runs[name] = _row_from_closed_loop(res, model_params, cfg.ocp), res
        if compiled and with_optimal:  # nominal: the Python reference beside the C step
            # deadlines counted, as for the C step: the same solves applied
            ideal = MPCConfig(**{**vars(cfg), "on_deadline": "count"})
            ref_run = run_closed_loop(
                NMPC(model_params, sc.reference, ideal, problems=problems),
                SampledPlant(plant_params, cfg.dt),
                sc.reference,
                sc.t_final,
            )
            runs["nmpc_rti_python"] = ref_run
    if measured is not None:
        progress.say(f"{sc.name}: nmpc_measured")
        imp = measured.implementation
        res = run_measured(
            measured.controller(sc.reference), plant_params, sc.reference, sc.t_final, imp
        )
        rows["nmpc_measured"] = _row_from_closed_loop(res, model_params, measured.config.ocp)
        runs["nmpc_measured"] = res
        if with_optimal and measured.factory is not measured.python_factory:
            runs["nmpc_measured_python"] = run_measured(
                measured.controller(sc.reference, python=True),
                plant_params,
                sc.reference,
                sc.t_final,
                imp,
            )
        if measured.pd is not None:
            sim = run_pd_sampled(measured.pd, plant_params, sc.reference, sc.t_final)
            rows["pd_deployable"], runs["pd_deployable"] = _row_from_pd(sim), sim
            rows["pd_deployable"]["note"] = measured.pd.implementation.describe()
    if with_optimal and sc.reference.kind == "step":
        rows["time_optimal"], runs["time_optimal"] = _time_optimal(
            plant_params, sc.reference.amplitude, quick
        )
    return rows, runs


def measured_setup(
    params: Params,
    mpc: MPCConfig,
    implementation: Implementation,
    pd: SampledPDDesign | None,
    builder: Callable | None,
    progress: Progress,
    problems: dict | None = None,
) -> MeasuredSetup:
    """The measured-output NMPC: `robust_ocp`, delay 1, the EKF for ``implementation``'s sensors.

    ``builder(params, config, estimator) -> (factory | None, description)`` supplies the
    compiled step (`ehopt.export.mpc_runtime.compiled_rti_builder`); ``factory(reference,
    measured=True)`` must then give the measured step. ``problems``: the built OCPs the
    Python measured-output NMPCs share (`NMPC`'s; default: each its own).
    """
    imp = rig_implementation(implementation, mpc.dt, 1)
    cfg = MPCConfig(**{**vars(mpc), "ocp": robust_ocp(mpc.dt, mpc.ocp.horizon), "delay_samples": 1})
    est = estimator_config(imp)
    py = python_measured_factory(params, cfg, est, problems)
    factory, desc = py, PYTHON_MEASURED
    # the Python twin beside a compiled step counts late samples as the C step does
    py_twin = python_measured_factory(
        params, MPCConfig(**{**vars(cfg), "on_deadline": "count"}), est
    )
    if builder is not None:
        progress.say("building the compiled measured-output step")
        make, why = builder(params, cfg, est)
        if make is not None:
            factory, py = functools.partial(make, measured=True), py_twin
            desc = why.replace("compiled C step", "compiled C step ehopt_mpc_step_measured", 1)
        else:
            desc = f"{PYTHON_MEASURED}; {why}"
    return MeasuredSetup(cfg, est, imp, factory, py, desc, pd)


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
    pd_design: SampledPDDesign | None = None,
    mc_draws: int | None = None,
    workers: int = 1,
    uncertainty: str = "uncertainty",
) -> StudyOutput:
    """Run the comparison (nominal and mismatched plants, Monte Carlo); build summary and figures.

    ``progress`` gets a line per scenario and controller (default: none).
    ``rti_builder(params, mpc_config, estimator=None) -> (factory | None, description)``
    supplies the compiled RTI and measured step (`ehopt.export.mpc_runtime.
    compiled_rti_builder`); without it, or when it returns None, the Python ones run.
    ``pd_design``: the deployable PD (default: the analog gains ``kp``, ``kd`` in
    `DEPLOYABLE`'s loop, recorded as such). ``mc_draws``: Monte-Carlo draws (default
    500, 2 with ``quick``), split over ``workers`` processes. With ``quick`` the
    measured-output NMPC runs in Python (its C step is built for full runs only), the
    Python NMPCs share their built OCPs and the mismatched plants run without the
    converged NMPC.
    """
    progress = progress or Progress.off()
    mpc = MPCConfig(ocp=OCPConfig(dt=dt, horizon=horizon), jit=jit, fallback_kp=kp, fallback_kd=kd)
    rti_controller, rti_impl = None, PYTHON_RTI
    if rti_builder is not None:
        progress.say("building the compiled RTI step")
        rti_controller, rti_impl = rti_builder(params, mpc)
    if pd_design is None:
        pd_design = SampledPDDesign(
            kp, kd, DEPLOYABLE, f"the analog gains ({gains_source}) in the DEPLOYABLE loop"
        )
    unc = load_uncertainty(uncertainty)
    # quick: the OCPs built once for all Python NMPCs of a model (each build ~0.3-1 s)
    problems = {} if quick else None
    # quick: the Python measured step (no second C build; the C step has its own tests)
    measured = measured_setup(
        params, mpc, pd_design.implementation, pd_design, None if quick else rti_builder,
        progress, problems,
    )  # fmt: skip
    out = StudyOutput(summary={})
    nominal, raw = {}, {}
    wall = time.perf_counter()
    common = {"quick": quick, "rti_controller": rti_controller, "measured": measured}
    if quick:
        common["problems"] = problems
    for sc in scenarios(quick):
        nominal[sc.name], raw[sc.name] = run_scenario(
            sc, params, params, kp, kd, mpc, with_optimal=True,
            progress=progress.child("nominal"), **common,
        )  # fmt: skip
    plants = mismatch_plants(params, unc)
    cases = QUICK_MISMATCH if quick else tuple(plants)
    mismatch = {}
    for case in cases:
        mismatch[case] = {}
        for sc in scenarios(quick):
            if quick and sc.reference.kind != "step":
                continue
            # quick: no converged NMPC off nominal (the mismatch figures and findings compare
            # the PDs, the RTI and the measured-output NMPC; nmpc_converged runs nominally)
            mismatch[case][sc.name], _ = run_scenario(
                sc, params, plants[case][0], kp, kd, mpc, with_optimal=False,
                progress=progress.child(case), converged=not quick, **common,
            )  # fmt: skip
    n_mc = mc_draws if mc_draws is not None else (MC_DRAWS_QUICK if quick else MC_DRAWS)
    mc_factory = measured.factory
    if problems is not None and workers > 1:  # worker processes: a picklable factory
        mc_factory = python_measured_factory(params, measured.config, measured.estimator)
    mc = monte_carlo(
        params, unc, n_mc, MC_SEED, mc_factory, measured.implementation, pd_design,
        t_final=MC_T_FINAL_QUICK if quick else MC_T_FINAL, workers=workers,
        progress=progress.child("mc"),
    )  # fmt: skip
    info = {
        sc.name: {"reference": sc.reference.describe(), "t_final_s": sc.t_final}
        for sc in scenarios(quick)
    }
    out.summary = summary(params, kp, kd, gains_source, mpc, quick, nominal, mismatch, info)
    out.summary["mpc_config"]["rti_implementation"] = rti_impl
    out.summary["mismatch_cases"] = {c: {"plant": plants[c][1]} for c in mismatch}
    if rti_controller is not None:
        out.summary["mpc_config"]["rti_deadline"] = (
            "compiled C step: late samples are counted, the result is applied"
        )
        out.summary["rti_c_vs_python"] = _c_vs_python(raw, "nmpc_rti", "nmpc_rti_python")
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
    if "nmpc_measured_python" in raw[scenarios(quick)[0].name]:
        out.summary["measured_c_vs_python"] = _c_vs_python(
            raw, "nmpc_measured", "nmpc_measured_python"
        )
    out.summary["measured"] = _measured_block(measured, pd_design, unc, mc)
    out.summary["findings"] += findings_measured(out.summary)
    out.summary["wall_time_s"] = time.perf_counter() - wall
    out.runs = raw
    out.figures = figures(raw, nominal, mismatch, mpc, quick, mc)
    return out


def _c_vs_python(raw: dict, c_name: str, py_name: str) -> dict:
    return {
        sc: {
            "max_abs_du_v": float(np.max(np.abs(r[c_name].u - r[py_name].u))),
            "samples": len(r[c_name].u),
            "python_fallbacks": r[py_name].fallbacks,
        }
        for sc, r in raw.items()
    }


def _measured_block(m: MeasuredSetup, pd: SampledPDDesign, unc, mc: dict) -> dict:
    ocp = m.config.ocp
    return {
        "implementation": m.description,
        "loop": m.implementation.to_dict(),
        "loop_description": m.implementation.describe(),
        "estimator": {
            "method": "extended Kalman filter on the prediction model, state + leakage "
            "deviation d (Le (1 + d)) as a random-walk parameter",
            "why": "the leakage is the parameter that moves most (oil viscosity) and its "
            "error, a flow dLe p_load, weakens the braking exactly when the motor brakes; "
            "d absorbs any steady flow error (offset-free tracking while p_load != 0); one "
            "5-state EKF correction and prediction cost microseconds, where a moving-horizon "
            "estimator would solve a second optimisation problem every sample",
            **{
                k: (list(v) if isinstance(v, tuple) else v)
                for k, v in vars(m.estimator).items()
                if not (k == "output_sigma" and v is None)  # a family's sensors: not the rig's
            },
        },
        "tightening": {
            "lead_time_s": ocp.lead,
            "tail_lead_time_s": ocp.tail_lead_time,
            "tail_model": [list(t) for t in ocp.tail_model],
            "backoff_rad": ocp.backoff_rad,
        },
        "delay_samples": m.config.delay_samples,
        "pd_deployable": {
            "kp": pd.kp,
            "kd": pd.kd,
            "implementation": pd.implementation.to_dict(),
            "source": pd.source,
        },
        "uncertainty": unc.origin,
        "monte_carlo": {k: v for k, v in mc.items() if k != "draws_table"},
        "monte_carlo_draws": mc["draws_table"],
    }
