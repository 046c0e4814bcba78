"""The tuning study: from a `Study` to its summary and figures (nothing written here).

Used by ``studies/tune_pd.py`` and ``ehopt tune``. Steps: the PD NLP
(`ehopt.tuning.gains.solve_gains`), its certification on the exact plant, the
P-only baseline (same NLP with Kd = 0), the physical limit per scenario
(`ehopt.limit.time_optimal`: minimum rise time and minimum time to arrive at rest),
margins (`ehopt.linear.linearization.loop_margins`), the exact rise-time / overshoot
landscape over a (Kp, Kd) grid, and figures. The caller writes the folder
with `ehopt.io.write_results`, then the report from the saved folder
(``write_report(build_report(path), path)``, as ``ehopt report`` does, by
`ehopt.report.tune`), and exits with `StudyOutput.exit_code`: 0 when the PD
design is certified on the exact plant, 1 when its NLP failed or the
certification failed (the summary and report then say why). A failing
P-only baseline is a finding, not a failure. With a ``[confidence_region]``
the scenarios are each step at the region's centre and corners (min-max over
all of them, `ehopt.tuning.study_file`), and the summary records the region under
``confidence_region`` (absent otherwise).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from ehopt.limit.dispatch import arrival_limit, rise_limit
from ehopt.limit.time_optimal import OptimalControlError
from ehopt.linear.loop import rest_margins
from ehopt.model.presets import family_of
from ehopt.progress import Progress
from ehopt.sim.shooting import simulate_fixed_step
from ehopt.tuning.certification import Certification, certify
from ehopt.tuning.deployable_study import run_deployable
from ehopt.tuning.gains import (
    Mesh,
    NlpResult,
    kp_lower_bound,
    solve_gains,
    stall_voltage,
)
from ehopt.tuning.landscape import landscape
from ehopt.tuning.plots import control_figure, landscape_figure, response_figure, tradeoff_figure
from ehopt.tuning.study_file import Study, default_study, load_study

__all__ = ["QUICK_MESH", "StudyOutput", "run", "tune", "tune_and_certify", "tune_options"]

QUICK_MESH = Mesh(h_rise=1e-3, h_fine=1e-3, fine_span=0.1, growth=1.25, h_max=2e-2)
P_MAX_ITER = {False: 100, True: 25}
TIGHTEN_ROUNDS = 2
TIGHTEN_MAX_PCT = 1.0  # larger exact overshoot is a real model gap, not discretisation


@dataclass(frozen=True)
class StudyOutput:
    """What `run` hands to `write_results`, and the verdict."""

    summary: dict
    figures: dict
    passed: bool
    exit_code: int
    message: str


def _certify(scenarios, nlp: NlpResult, opts) -> Certification:
    return certify(
        scenarios,
        nlp.kp,
        nlp.kd,
        final_error_pct=opts.final_error_pct,
        certify_overshoot_pct=opts.certify_overshoot_pct,
        smoothing=nlp.smoothing,
        nlp_rise_times=nlp.rise_time_s,
    )


def tune_options(study: Study, quick: bool):
    """The NLP settings of a study; ``quick``: the coarse grid and two continuation widths."""
    o = study.options
    if quick:
        # coarse grid; continuation from the widest to the target widths only
        wf = tuple(dict.fromkeys((o.width_factors[0], o.width_factors[-1])))
        o = replace(o, width_factors=wf, mesh=QUICK_MESH, max_iter=200, tol=1e-6)
    return o


def tune_and_certify(
    scenarios, opts, progress: Progress | None = None, timing: dict | None = None
) -> tuple[NlpResult, Certification, object, list[dict]]:
    """The PD NLP, its certification on the exact plant, and the overshoot tightening.

    The NLP holds the smooth response at or below the target on its grid; the
    discretisation (and the smooth-exact gap) can leave a tiny exact overshoot. If it
    exceeds the tolerance, the NLP's bound is tightened by the excess and the NLP
    re-solved from the design (at most `TIGHTEN_ROUNDS` times); every round is reported.

    Parameters
    ----------
    scenarios : `Scenario` tuple; opts : `TuneOptions` (``kp_initial``, ``kd_initial``
        are the starting gains)
    progress : progress lines (default: none)
    timing : dict that receives ``nlp_pd_s`` and ``certification_s`` [s], if given

    Returns
    -------
    (NlpResult, Certification, the options of the last solve, tightening rounds)
    """
    progress = progress or Progress.off()
    timing = {} if timing is None else timing
    t0 = time.perf_counter()
    progress.say(f"PD tuning NLP over {len(scenarios)} scenarios")
    pd = solve_gains(scenarios, opts, raise_on_failure=False, progress=progress)
    timing["nlp_pd_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    progress.say("certification on the exact plant")
    cert = _certify(scenarios, pd, opts)
    timing["certification_s"] = time.perf_counter() - t0
    tightening = []
    for _ in range(TIGHTEN_ROUNDS):
        excess = max(c.exact.overshoot_pct for c in cert.checks) - opts.certify_overshoot_pct
        if not pd.success or cert.passed or excess <= 0 or excess > TIGHTEN_MAX_PCT:
            break
        margin = opts.overshoot_margin_pct + 1.5 * excess + 0.002
        tightening.append({"exact_overshoot_excess_pct": excess, "new_margin_pct": margin})
        opts = replace(opts, overshoot_margin_pct=margin, width_factors=opts.width_factors[-1:])
        t0 = time.perf_counter()
        progress.say(
            f"exact overshoot {excess:.3g} % over the tolerance: re-solve, margin {margin:.3g} %"
        )
        pd = solve_gains(scenarios, opts, warm_start=pd, raise_on_failure=False, progress=progress)
        timing["nlp_pd_s"] += time.perf_counter() - t0
        cert = _certify(scenarios, pd, opts)
    return pd, cert, opts, tightening


def _margins(params, kp, kd) -> dict:
    try:
        return rest_margins(params, kp, kd)
    except (ValueError, RuntimeError) as err:  # python-control can fail on odd loops
        return {"error": str(err)}


def drive_reversal_time(t: np.ndarray, u: np.ndarray) -> float | None:
    """First time [s] the drive u reverses sign against its initial direction (braking)."""
    u = np.asarray(u, float)
    start = np.flatnonzero(np.abs(u) > 1e-9)
    if start.size == 0:
        return None
    s0 = np.sign(u[start[0]])
    k = np.flatnonzero(np.sign(u[start[0] :]) == -s0)
    return None if k.size == 0 else float(t[start[0] + k[0]])


def _saturated_until(t: np.ndarray, u: np.ndarray, u_max: float) -> float | None:
    """End [s] of the initial full-drive phase (|u| within 0.1 % of u_max), if any."""
    full = np.abs(np.asarray(u, float)) >= (1 - 1e-3) * u_max
    if not full.any():
        return None
    first = int(np.flatnonzero(full)[0])
    gaps = np.flatnonzero(~full[first:])
    return float(t[-1] if gaps.size == 0 else t[first + gaps[0]])


def _design(label: str, nlp: NlpResult, cert: Certification, limits, study: Study) -> dict:
    """Summary block of one design: gains, solver, exact/smooth metrics, ratios, margins."""
    rows = []
    for i, chk in enumerate(cert.checks):
        row = chk.to_dict()
        lim = limits[i] if limits else None
        ok = lim is not None and lim.success and row["rise_time_s"] is not None
        row["ratio_to_time_optimal"] = row["rise_time_s"] / lim.rise_time_s if ok else None
        r = chk.exact_result
        params = chk.scenario.params
        u_max = getattr(params, family_of(params).saturation)
        row["saturated_until_s"] = _saturated_until(r.t, r.u, u_max)
        row["braking_starts_s"] = drive_reversal_time(r.t, r.u)
        rows.append(row)
    margins = _margins(study.base, nlp.kp, nlp.kd)
    # a step on the exact plant can look fine while the loop at rest is unstable (a lightly
    # damped hydraulic mode the saturated step never excites): no design then
    unstable = margins.get("stable") is False
    reasons = list(cert.reasons)
    if unstable:
        reasons.append("the loop linearised at rest is unstable (closed-loop poles in the RHP)")
    return {
        "label": label,
        "kp": nlp.kp,
        "kd": nlp.kd,
        "success": nlp.success,
        "is_design": nlp.success and cert.passed and not unstable,
        "certified": cert.passed and not unstable,
        "certification_reasons": reasons if unstable else cert.reasons,
        "solver": {
            "status": nlp.status,
            "iterations": nlp.iterations,
            "wall_time_s": nlp.wall_time_s,
            "solve_time_s": nlp.solve_time_s,
            "stages": list(nlp.stages),
            "compiled": nlp.setup.get("compiled"),
        },
        "nlp": {
            "rise_time_s": list(nlp.rise_time_s),
            "t10_s": list(nlp.t10_s),
            "t90_s": list(nlp.t90_s),
            "max_rise_time_s": nlp.objective_s,
            "crossover_rad_s": list(nlp.crossover_rad_s),
            "smoothing": vars(nlp.smoothing),
            "final_error_constraint": nlp.final_error,
            "kp_lower_bound": nlp.kp_lower_bound,
        },
        "active_constraints": list(nlp.active),
        "scenarios": rows,
        "margins": margins,
    }


def _limits(study: Study, quick: bool):
    """Minimum rise time and minimum arrival time at rest, per scenario."""
    rise, arrival, rows = [], [], []
    for sc in study.scenarios:
        out = {"name": sc.name, "amplitude": sc.amplitude}
        res = {}
        for key, fn in (("rise", rise_limit), ("arrival", arrival_limit)):
            try:
                res[key] = fn(sc.params, sc.amplitude, quick=quick, raise_on_failure=False)
            except (OptimalControlError, ValueError, RuntimeError) as err:
                res[key] = None
                out[f"{key}_error"] = str(err)
        r, a = res["rise"], res["arrival"]
        out.update(
            {
                "rise_time_s": r.rise_time_s if r is not None and r.success else None,
                "t10_s": r.t10_s if r is not None and r.success else None,
                "t90_s": r.t90_s if r is not None and r.success else None,
                "arrival_time_of_rise_optimum_s": r.arrival_time_s if r is not None else None,
                "arrival_time_s": a.arrival_time_s if a is not None and a.success else None,
                "slew_bound_s": r.slew_bound_s if r is not None else None,
                "rise_solver": _ocp_solver(r),
                "arrival_solver": _ocp_solver(a),
                "exact_open_loop_replay": None
                if r is None or r.exact is None
                else r.exact.to_dict(),
                "braking_starts_s": None
                if r is None or not r.success
                else drive_reversal_time(r.t[:-1], r.u),
            }
        )
        rise.append(r if r is not None and r.success else None)
        arrival.append(a)
        rows.append(out)
    return rise, rows


def _ocp_solver(r) -> dict | None:
    if r is None:
        return None
    return {
        "success": r.success,
        "status": r.status,
        "iterations": r.iterations,
        "wall_time_s": r.wall_time_s,
    }


def run(study: Study, *, quick: bool = False, progress: Progress | None = None) -> StudyOutput:
    """Run the whole tuning study; see the module docstring.

    ``progress`` gets a line per step (NLP stages and IPOPT iterations,
    certification, baseline, limit, landscape rows); default: none.
    """
    progress = progress or Progress.off()
    wall = time.perf_counter()
    opts = given = tune_options(study, quick)
    scenarios = study.scenarios
    timing = {}

    pd, cert, opts, tightening = tune_and_certify(scenarios, opts, progress, timing)

    p_nlp = p_cert = None
    if study.p_only:
        t0 = time.perf_counter()
        p_opts = replace(opts, max_iter=P_MAX_ITER[quick])
        # a PD optimum with Kd at its lower bound 0 is a point of the P-only problem (the
        # same NLP with Kd held there) that meets its optimality conditions: the P-only
        # NLP starts from it (primal-dual, its last smoothing stage), not from scratch
        start = pd if pd.success and pd.kd == 0.0 else None
        if start is not None:
            p_opts = replace(p_opts, width_factors=p_opts.width_factors[-1:])
        progress.say("P-only baseline NLP" + (" from the PD design (Kd = 0)" if start else ""))
        p_nlp = solve_gains(
            scenarios, p_opts, p_only=True, warm_start=start, continues=False,
            raise_on_failure=False, progress=progress,
        )  # fmt: skip
        p_cert = _certify(scenarios, p_nlp, opts)
        timing["nlp_p_s"] = time.perf_counter() - t0

    limits, limit_rows = [None] * len(scenarios), []
    if study.time_optimal:
        t0 = time.perf_counter()
        progress.say("time-optimal limit per scenario")
        limits, limit_rows = _limits(study, quick)
        timing["time_optimal_s"] = time.perf_counter() - t0

    land = None
    if study.landscape:
        land = landscape(study, quick, opts, progress)
        timing["landscape_s"] = land["wall_time_s"]

    dep = None
    if study.deployable is not None and pd.success:
        t0 = time.perf_counter()
        # the study's own settings (not the tightened re-solve's): a new problem, full continuation
        dep_opts = tune_options(study, quick)
        dep = run_deployable(
            study, dep_opts, (pd.kp, pd.kd), limits, quick=quick, progress=progress
        )
        timing["deployable_s"] = time.perf_counter() - t0

    pd_block = _design("PD", pd, cert, limits, study)
    p_block = None if p_nlp is None else _design("P", p_nlp, p_cert, limits, study)
    passed = pd_block["is_design"]
    if not pd.success:
        message = (
            f"FAILED: the PD tuning NLP did not converge ({pd.status} after {pd.iterations} "
            f"iterations); last iterate kp = {pd.kp:.6g}, kd = {pd.kd:.6g} is not a design"
        )
    elif not pd_block["certified"]:
        message = "FAILED certification on the exact plant: " + "; ".join(
            pd_block["certification_reasons"]
        )
    else:
        message = (
            f"certified: kp = {pd.kp:.6g}, kd = {pd.kd:.6g}; worst exact rise "
            f"{max(c.exact.rise_time_s for c in cert.checks) * 1e3:.2f} ms, no overshoot beyond "
            f"{opts.certify_overshoot_pct:g} %, final error within {opts.final_error_pct:g} %"
        )
    if dep is not None:
        passed = passed and dep.design.certified
        word = "deployable" if dep.design.certified else "deployable FAILED"
        message += f"; {word}: {dep.design.message}"

    figures = {}
    sc_rows = [{"name": s.name, "amplitude": s.amplitude} for s in scenarios]
    designs = [
        {
            "label": "PD",
            "kp": pd.kp,
            "kd": pd.kd,
            "success": pd.success,
            "runs": [c.exact_result for c in cert.checks],
        }
    ]
    if p_nlp is not None:
        designs.append(
            {
                "label": "P",
                "kp": p_nlp.kp,
                "kd": 0.0,
                "success": p_nlp.success,
                "runs": [c.exact_result for c in p_cert.checks],
            }
        )
    if dep is not None and dep.design.runs:  # no runs: no NLP ran (no start found)
        designs.append(
            {
                "label": "deployable (as built)",
                "kp": dep.design.kp,
                "kd": dep.design.kd,
                "success": dep.design.certified,
                "runs": list(dep.design.runs),
            }
        )
    family = family_of(study.base)
    origin = float(family.reference_origin(study.base))
    figures["step_responses"] = response_figure(sc_rows, designs, limits, family, origin)
    figures["control_signals"] = control_figure(sc_rows, designs, limits)
    if dep is not None and dep.tradeoff:
        figures["sample_time_tradeoff"] = tradeoff_figure(dep.tradeoff, limits, pd_block)
    if land is not None:
        figures["landscape"] = landscape_figure(land, (pd.kp, pd.kd), opts.phase_margin_deg)

    stall = {
        "stall_voltage_V": {s.name: stall_voltage(s.params) for s in scenarios},
        "kp_lower_bound_for_tolerance": kp_lower_bound(scenarios, opts.final_error_pct),
        "formula": "|e_final| <= stall_voltage/(|Ka|*Kp*Ks) "
        f"[load {family_of(study.base).position.quantity.unit}]",
    }
    summary = {
        "study": {
            "name": study.name,
            "description": study.description,
            "source": study.source,
            "preset": study.preset,
            "quick": quick,
        },
        "params": study.base.to_dict(),
        "params_table": study.base.table(),
        "scenarios": [
            {
                "name": sc.name,
                "amplitude": sc.amplitude,
                "t_final": sc.t_final,
                "parameter_changes": spec.changes,
                "params": sc.params.to_dict(),
            }
            for sc, spec in zip(scenarios, study.scenario_specs, strict=True)
        ],
        "overshoot_tightening": tightening,
        # the options as given (continuation widths, overshoot margin); the tightening
        # rounds above re-solve at the last width with the margins listed there
        "options": _options_dict(given),
        "verdict": {"passed": passed, "message": message},
        "pd": pd_block,
        "p": p_block,
        "time_optimal": limit_rows,
        "solver": pd_block["solver"],
        "margins": {
            "pd": pd_block["margins"],
            "p": None if p_block is None else p_block["margins"],
        },
        "stall": stall,
        "deployable": None if dep is None else dep.block,
        "sample_time_tradeoff": None if dep is None else dep.tradeoff,
        "landscape": land,
        "timing": {**timing, "total_s": time.perf_counter() - wall},
    }
    if study.region is not None:
        summary["confidence_region"] = {
            **study.region.to_dict(),
            "scenarios": [
                {"name": sp.name, "scenario": sp.written_name, "point": sp.region_point}
                for sp in study.scenario_specs
            ],
        }
    return StudyOutput(summary, figures, passed, 0 if passed else 1, message)


# options newer than the rotary servo's committed summaries, written only when set
_OPTIONAL = {"modulus_margin": None, "gain_weight": 0.0}


def _options_dict(o) -> dict:
    d = {
        k: getattr(o, k)
        for k in o.__dataclass_fields__
        if k != "mesh" and not (k in _OPTIONAL and getattr(o, k) == _OPTIONAL[k])
    }
    d["mesh"] = vars(o.mesh)
    d["width_factors"] = list(o.width_factors)
    return d


def tune(
    study: Study | str | Path | None = None,
    *,
    quick: bool = False,
    progress: Progress | None = None,
) -> StudyOutput:
    """Tune Kp, Kd for a study (default: the main job's built-in study) and certify them.

    Parameters
    ----------
    study : a `Study`, the path of a study TOML file, or None for `default_study()`
    quick : coarse grids (a smoke test, not a result to quote)
    progress : progress lines (default: none)

    Returns
    -------
    StudyOutput: ``summary`` (the ``pd`` design, ``p`` baseline, limits, margins),
    ``figures``, ``passed`` and ``exit_code``; write it with `ehopt.io.write_results`.
    """
    if study is None:
        study = default_study()
    elif not isinstance(study, Study):
        study = load_study(study)
    return run(study, quick=quick, progress=progress)


def smooth_run(study: Study, kp: float, kd: float, smoothing, h: float = 5e-4) -> list:
    """The shooting integrator's smooth trajectories at given gains (for checks)."""
    return [
        simulate_fixed_step(s.params, kp, kd, s.amplitude, s.t_final, smoothing, h=h)
        for s in study.scenarios
    ]
