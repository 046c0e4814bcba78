"""Speed benchmark of the NMPC (topic ``"mpc"`` of ``results/benchmark.json``).

Per-sample solve time in closed loop on the exact plant, 1 rad step, Ts = 2 ms,
N = 20, wall clock (``time.perf_counter`` around the controller call):

- ``full_problem``: the NMPC of the comparison study (brake-tail terminal set,
  LQR terminal cost, soft no-overshoot rows): real-time iteration (compiled QP
  builder + qpOASES) against Gauss-Newton SQP to convergence, and their
  closed-loop costs. Goal: RTI p50 <= 0.6 ms, p99 <= 1 ms, cost within 10 %.
- ``compiled_c``: the same NMPC as the C step of ``ehopt export mpc`` (built by
  the builder the benchmark script passes, ``ehopt.export.mpc_runtime``),
  called through ctypes in the same closed loop, at N = 20 and N = 40 beside
  the Python RTI at the same N, with the C step's own split (linearisation,
  condensing, QP; ``clock_gettime`` inside the step) and the largest command
  difference to the Python RTI. Goal: p50 <= 0.3 ms, p99 <= 0.5 ms at N = 20
  over >= 1000 samples.
- ``measured``: the NMPC on the rig's sensors (`ehopt.mpc.measured`: EKF + RTI,
  the tightened bound of `ehopt.mpc.measured_study`, one sample of delay, the
  deployable loop's converters and noise at Ts): the compiled
  ``ehopt_mpc_step_measured`` beside the full-state C step of the same
  configuration and beside the Python EKF + RTI, the same closed loop repeated
  (p50 and p99 of each repeat: the spread), against the same goals (C: p50 <=
  0.3 ms, p99 <= 0.5 ms; Python: p99 <= Ts = 2 ms).
- ``measured_cylinder`` (`benchmark_measured_family`, given settings): the
  cylinder's ``ehopt_mpc_step_measured`` (EKF on x, p_A, p_B + RTI) at its study's
  horizon and sample time, extend and retract steps on the exact plant with the
  deployable loop's converters and noise, repeated; the same goals (C: p50 <= 0.3 ms,
  p99 <= 0.5 ms over >= 1000 samples), beside the rotary servo's ``measured``.
- ``same_problem_as_do_mpc``: a problem do-mpc can state (no terminal set:
  do-mpc has no terminal nonlinear constraints), i.e. the same model (smooth
  servo, scaled states), horizon, sample time, input bounds, cost (stage,
  terminal P, input-increment term) and soft no-overshoot path constraint
  (single slack, linear penalty), solved by ehopt's RTI, by IPOPT on ehopt's
  multiple-shooting NLP, and by do-mpc (orthogonal collocation, IPOPT), each
  in its own closed loop. do-mpc is optional (``pip install ehopt[bench]``);
  without it that entry says it was skipped and why.
"""

from __future__ import annotations

import functools
import importlib
import os
import time
import warnings

import numpy as np

from ehopt.io import provenance
from ehopt.model import references
from ehopt.model.families.rotary_params import Params
from ehopt.model.implementation import DEPLOYABLE
from ehopt.model.presets import load_preset
from ehopt.mpc.config import OCPConfig
from ehopt.mpc.controller import NMPC, MPCConfig, closed_loop_cost, run_closed_loop
from ehopt.mpc.measured import MeasuredNMPC, estimator_config, rig_implementation
from ehopt.mpc.measured_study import robust_ocp, run_measured
from ehopt.mpc.ocp import RTIProblem
from ehopt.mpc.prediction import SCALE
from ehopt.sim.plant import SampledPlant

DT, HORIZON, STEP_RAD = 2e-3, 20, 1.0
GOAL = {"p50_ms": 0.6, "p99_ms": 1.0, "cost_ratio": 1.10}
GOAL_C = {"p50_ms": 0.3, "p99_ms": 0.5, "min_samples": 1000}


def _times(ms: np.ndarray, dt: float) -> dict:
    return {
        "p50_ms": float(np.percentile(ms, 50)),
        "p99_ms": float(np.percentile(ms, 99)),
        "max_ms": float(np.max(ms)),
        "mean_ms": float(np.mean(ms)),
        "samples": int(len(ms)),
        "over_sample_time": int(np.sum(ms > 1e3 * dt)),
    }


def _closed_loop(params, cfg: MPCConfig, t_final: float, repeats: int, make=None, keep=None):
    ref = references.step(STEP_RAD)
    ctrl = NMPC(params, ref, cfg) if make is None else make(ref)
    runs = [
        run_closed_loop(ctrl, SampledPlant(params, cfg.dt), ref, t_final) for _ in range(repeats)
    ]
    if keep is not None:
        keep.extend([ctrl, runs[-1]])
    ms = 1e3 * np.concatenate([r.solve_times_s for r in runs])
    out = _times(ms, cfg.dt)
    cpu = _times(1e3 * np.concatenate([r.cpu_times_s for r in runs]), cfg.dt)
    out["cpu"] = {k: v for k, v in cpu.items() if k != "samples"}
    out["closed_loop_cost"] = closed_loop_cost(runs[-1], params, cfg.ocp)
    out["failures"] = sum(r.failures for r in runs)
    out["rise_time_s"] = runs[-1].metrics["step"]["rise_time_s"]
    out["overshoot_pct"] = runs[-1].metrics["step"]["overshoot_pct"]
    return out


def _do_mpc_closed_loop(params: Params, ocp: OCPConfig, t_final: float) -> dict:
    """do-mpc on the same problem (see the module docstring), closed loop on the exact plant."""
    with warnings.catch_warnings():  # do-mpc warns about optional features and numpy modes
        warnings.simplefilter("ignore")
        do_mpc = importlib.import_module("do_mpc")
        return _do_mpc_run(do_mpc, params, ocp, t_final)


def _do_mpc_run(do_mpc, params: Params, ocp: OCPConfig, t_final: float) -> dict:
    import casadi as ca

    prob = RTIProblem(params, ocp, jit=False)  # model function, weights, terminal P
    w = ocp.weights
    model = do_mpc.model.Model("continuous")
    z = model.set_variable("_x", "z", shape=(4, 1))
    u = model.set_variable("_u", "u")
    model.set_rhs("z", prob.f(z, u))
    model.setup()
    mpc = do_mpc.controller.MPC(model)
    mpc.settings.n_horizon = ocp.horizon
    mpc.settings.t_step = ocp.dt
    mpc.settings.store_full_solution = False
    mpc.settings.nl_cons_single_slack = True
    mpc.settings.nlpsol_opts = {"ipopt.print_level": 0, "ipopt.sb": "yes", "print_time": 0}
    zr = ca.DM([params.n * STEP_RAD / SCALE[0], 0, 0, 0])
    Wz = ca.DM(np.diag(prob.Wz))
    lterm = ca.sum1(Wz * (z - zr) ** 2) + w.u * u**2
    mterm = ca.bilin(ca.DM(prob.P), z - zr, z - zr)
    mpc.set_objective(lterm=lterm, mterm=mterm)
    mpc.set_rterm(u=w.du)
    mpc.bounds["lower", "_u", "u"] = -params.u_max
    mpc.bounds["upper", "_u", "u"] = params.u_max
    ls, ll = SCALE[0] / params.n, ocp.lead * SCALE[1] / params.n
    over = ls * z[0] + ll * z[1] - STEP_RAD
    mpc.set_nl_cons("overshoot", over, ub=0, soft_constraint=True, penalty_term_cons=w.rho)
    mpc.setup()
    plant = SampledPlant(params, ocp.dt)
    mpc.x0 = plant.x / SCALE
    mpc.set_initial_guess()
    k_max = round(t_final / ocp.dt)
    ms, cpu_ms, thetas = [], [], [plant.position]
    for _ in range(k_max):
        start, cpu = time.perf_counter(), time.thread_time()
        u_k = float(np.asarray(mpc.make_step(plant.x / SCALE)).ravel()[0])
        ms.append(1e3 * (time.perf_counter() - start))
        cpu_ms.append(1e3 * (time.thread_time() - cpu))
        plant.step(u_k)
        thetas.append(plant.position)
    out = _times(np.asarray(ms), ocp.dt)
    cpu_t = _times(np.asarray(cpu_ms), ocp.dt)
    out["cpu"] = {k: v for k, v in cpu_t.items() if k != "samples"}
    out["discretisation"] = (
        f"do-mpc orthogonal collocation ({mpc.settings.collocation_type}, degree "
        f"{mpc.settings.collocation_deg}, {mpc.settings.collocation_ni} element per interval), "
        "IPOPT, warm-started by do-mpc"
    )
    out["do_mpc_version"] = getattr(do_mpc, "__version__", None)
    out["final_theta_load_rad"] = thetas[-1]
    return out


def _compiled(params, base: dict, builder, horizons, t_final: float, repeats: int) -> dict:
    """The C step beside the Python RTI at each horizon (see the module docstring)."""
    out = {}
    for N in horizons:
        cfg = MPCConfig(**{**base, "ocp": OCPConfig(dt=DT, horizon=N)}, solver="rti")
        start = time.perf_counter()
        make, impl = builder(params, cfg)
        if make is None:
            out[f"N{N}"] = {"skipped": impl}
            continue
        build_s = time.perf_counter() - start
        c_keep, py_keep = [], []
        entry = {"implementation": impl, "build_or_cache_s": build_s}
        entry["c"] = _closed_loop(params, cfg, t_final, repeats, make, c_keep)
        entry["python_rti"] = _closed_loop(params, cfg, t_final, repeats, keep=py_keep)
        split_keep = []
        entry["c_feedback_only"] = _closed_loop(
            params, cfg, t_final, repeats, functools.partial(make, split=True), split_keep
        )
        entry["c_feedback_only"]["timed"] = (
            "ehopt_mpc_feedback alone (latency from measurement to u); ehopt_mpc_prepare "
            "runs before the measurement, untimed here"
        )
        entry["c_feedback_only"]["max_abs_du_vs_step_v"] = float(
            np.max(np.abs(split_keep[1].u - c_keep[1].u))
        )
        ctrl, run_c = c_keep
        phases = 1e3 * np.asarray(ctrl.phase_times)  # last run: lin, condense, QP [ms]
        entry["c_split_ms"] = {
            name: {"p50": float(np.percentile(col, 50)), "mean": float(np.mean(col))}
            for name, col in zip(("linearisation", "condensing", "qp"), phases.T, strict=True)
        }
        entry["c_split_ms"]["clock"] = "CLOCK_MONOTONIC inside the C step, last run"
        entry["max_abs_du_c_vs_python_v"] = float(np.max(np.abs(run_c.u - py_keep[1].u)))
        entry["speedup_p50"] = entry["python_rti"]["p50_ms"] / entry["c"]["p50_ms"]
        out[f"N{N}"] = entry
    c20 = out.get("N20", {}).get("c")
    if c20 is not None:
        out["goal"] = {
            **GOAL_C,
            "samples": c20["samples"],
            "samples_met": c20["samples"] >= GOAL_C["min_samples"],
            "p50_met": c20["p50_ms"] <= GOAL_C["p50_ms"],
            "p99_met": c20["p99_ms"] <= GOAL_C["p99_ms"],
            "p50_met_cpu": c20["cpu"]["p50_ms"] <= GOAL_C["p50_ms"],
            "p99_met_cpu": c20["cpu"]["p99_ms"] <= GOAL_C["p99_ms"],
            "clock_of_met": "wall clock around the ctypes call; *_met_cpu: the thread's CPU time",
        }
    return out


def _repeat_stats(runs) -> dict:
    """Pooled timing of repeated runs plus each repeat's p50 and p99 (the spread) [ms]."""
    wall = 1e3 * np.concatenate([r.solve_times_s for r in runs])
    cpu = 1e3 * np.concatenate([r.cpu_times_s for r in runs])
    out = _times(wall, runs[0].t[1] - runs[0].t[0])
    out["cpu"] = {k: v for k, v in _times(cpu, runs[0].t[1] - runs[0].t[0]).items()}
    out["repeats"] = {
        "wall_p50_ms": [float(np.percentile(1e3 * r.solve_times_s, 50)) for r in runs],
        "wall_p99_ms": [float(np.percentile(1e3 * r.solve_times_s, 99)) for r in runs],
        "cpu_p50_ms": [float(np.percentile(1e3 * r.cpu_times_s, 50)) for r in runs],
        "cpu_p99_ms": [float(np.percentile(1e3 * r.cpu_times_s, 99)) for r in runs],
    }
    out["overshoot_pct"] = runs[-1].metrics["step"]["overshoot_pct"]
    out["rise_time_s"] = runs[-1].metrics["step"]["rise_time_s"]
    out["failures"] = sum(r.failures for r in runs)
    return out


def _measured(params, jit: bool, builder, t_final: float, repeats: int) -> dict:
    """The measured-output NMPC (see the module docstring), C and Python, repeated."""
    cfg = MPCConfig(ocp=robust_ocp(DT, HORIZON), jit=jit, on_deadline="count", delay_samples=1)
    imp = rig_implementation(DEPLOYABLE, DT, 1)
    est = estimator_config(imp)
    ref = references.step(STEP_RAD)
    py = MeasuredNMPC(params, ref, cfg, est)
    py_runs = [run_measured(py, params, ref, t_final, imp, draw=i) for i in range(repeats)]
    out = {
        "config": "robust_ocp (tightened bound), delay 1 sample, " + imp.describe(),
        "python": {"implementation": "Python EKF + RTI (MeasuredNMPC)", **_repeat_stats(py_runs)},
    }
    out["python"]["p99_within_sample_time_cpu"] = out["python"]["cpu"]["p99_ms"] <= 1e3 * DT
    if builder is None:
        out["c"] = {"skipped": "no compiled-step builder given (Python only)"}
        return out
    make, impl = builder(params, cfg, est)
    if make is None:
        out["c"] = {"skipped": impl}
        return out
    c = make(ref, measured=True)
    c_runs = [run_measured(c, params, ref, t_final, imp, draw=i) for i in range(repeats)]
    out["c"] = {"implementation": impl + ", ehopt_mpc_step_measured", **_repeat_stats(c_runs)}
    phases = 1e3 * np.asarray(c.phase_times)  # last run: lin, condense, QP [ms] (EKF apart)
    out["c"]["split_ms"] = {
        name: {q: float(np.percentile(col, v)) for q, v in (("p50", 50), ("p99", 99))}
        for name, col in zip(("linearisation", "condensing", "qp"), phases.T, strict=True)
    }
    out["c"]["split_ms"]["clock"] = "CLOCK_MONOTONIC inside the C step, last run"
    full = make(ref)
    f_runs = [
        run_closed_loop(full, SampledPlant(params, DT), ref, t_final, delay_samples=1)
        for _ in range(repeats)
    ]
    out["c_full_state_same_config"] = {
        "implementation": impl + ", ehopt_mpc_step (true state, no noise)",
        **_repeat_stats(f_runs),
    }
    out["max_abs_du_c_vs_python_v"] = float(np.max(np.abs(c_runs[0].u - py_runs[0].u)))
    c_cpu = out["c"]["cpu"]
    out["goal"] = {
        **GOAL_C,
        "samples": out["c"]["samples"],
        "samples_met": out["c"]["samples"] >= GOAL_C["min_samples"],
        "p50_met_cpu": c_cpu["p50_ms"] <= GOAL_C["p50_ms"],
        "p99_met_cpu": c_cpu["p99_ms"] <= GOAL_C["p99_ms"],
        "p50_met": out["c"]["p50_ms"] <= GOAL_C["p50_ms"],
        "p99_met": out["c"]["p99_ms"] <= GOAL_C["p99_ms"],
        "python_p99_within_ts_cpu": out["python"]["p99_within_sample_time_cpu"],
    }
    return out


def benchmark_measured_family(
    settings, implementation, steps: dict, builder, *, t_final: float, repeats: int
) -> dict:
    """The C ``ehopt_mpc_step_measured`` of a family's measured-output NMPC, timed.

    ``settings``: an export's settings (``params``, ``config``, ``estimator``, ``source``;
    `ehopt.export.mpc_settings.ExportSettings`), ``implementation`` the loop whose
    sensors it reads (at the NMPC's Ts, one sample of delay), ``steps`` ``{name:
    amplitude}`` [position unit, relative], each run ``repeats`` times for ``t_final`` [s].
    Returns the timing block (wall and CPU percentiles, each repeat's p50/p99, the goal).
    """
    params, cfg = settings.params, settings.config
    family = type(params).family
    out: dict = {
        "family": family.name,
        "settings": settings.source,
        "horizon": cfg.ocp.horizon,
        "dt_s": cfg.ocp.dt,
        "delay_samples": cfg.delay_samples,
    }
    make, impl = builder(params, cfg, settings.estimator)
    if make is None:
        return {**out, "skipped": impl}
    imp = rig_implementation(implementation, cfg.ocp.dt, cfg.delay_samples)
    runs, per_step = [], {}
    for name, amp in steps.items():
        ref = references.step(amp)
        c = make(ref, measured=True)
        mine = [run_measured(c, params, ref, t_final, imp, draw=i) for i in range(repeats)]
        per_step[name] = {
            "overshoot_pct": mine[-1].metrics["step"]["overshoot_pct"],
            "fallbacks": sum(r.fallbacks for r in mine),
        }
        runs += mine
    stats = _repeat_stats(runs)
    del stats["overshoot_pct"], stats["rise_time_s"]
    out["c"] = {"implementation": impl + ", ehopt_mpc_step_measured", **stats, "steps": per_step}
    c_cpu = stats["cpu"]
    out["goal"] = {
        **GOAL_C,
        "samples": stats["samples"],
        "samples_met": stats["samples"] >= GOAL_C["min_samples"],
        "p50_met_cpu": c_cpu["p50_ms"] <= GOAL_C["p50_ms"],
        "p99_met_cpu": c_cpu["p99_ms"] <= GOAL_C["p99_ms"],
        "p50_met": stats["p50_ms"] <= GOAL_C["p50_ms"],
        "p99_met": stats["p99_ms"] <= GOAL_C["p99_ms"],
    }
    return out


def benchmark_mpc(quick: bool = False, jit: bool = True, compiled_builder=None) -> dict:
    """Measure the NMPC solve times (see the module docstring); returns the ``"mpc"`` block.

    ``compiled_builder``: `ehopt.export.mpc_runtime.compiled_rti_builder` (or None: no
    ``compiled_c`` entry measured).
    """
    params = load_preset("paper")
    load_before = os.getloadavg()
    t_final = 0.2 if quick else 0.4
    repeats = 1 if quick else 3
    ocp = OCPConfig(dt=DT, horizon=HORIZON)
    base = {"ocp": ocp, "jit": jit, "on_deadline": "count"}
    full = {
        "nmpc_rti": _closed_loop(params, MPCConfig(solver="rti", **base), t_final, repeats),
        "nmpc_converged_sqp": _closed_loop(params, MPCConfig(solver="sqp", **base), t_final, 1),
    }
    ratio = full["nmpc_rti"]["closed_loop_cost"] / full["nmpc_converged_sqp"]["closed_loop_cost"]
    rti = full["nmpc_rti"]
    goal = {
        **GOAL,
        "p50_met": rti["p50_ms"] <= GOAL["p50_ms"],
        "p99_met": rti["p99_ms"] <= GOAL["p99_ms"],
        "clock_of_met": "wall clock per sample; *_met_cpu: the thread's CPU time",
        "p50_met_cpu": rti["cpu"]["p50_ms"] <= GOAL["p50_ms"],
        "p99_met_cpu": rti["cpu"]["p99_ms"] <= GOAL["p99_ms"],
        "cost_ratio_rti_over_converged": ratio,
        "cost_met": ratio <= GOAL["cost_ratio"],
    }
    same_ocp = OCPConfig(dt=DT, horizon=HORIZON, tail_time=0.0)
    base_same = {"ocp": same_ocp, "jit": jit, "on_deadline": "count"}
    t_ipopt = 0.06 if quick else 0.2
    same = {
        "ehopt_rti": _closed_loop(params, MPCConfig(solver="rti", **base_same), t_final, 1),
        "ehopt_ipopt_same_nlp": _closed_loop(
            params, MPCConfig(solver="ipopt", **base_same), t_ipopt, 1
        ),
    }
    try:
        same["do_mpc"] = _do_mpc_closed_loop(params, same_ocp, t_ipopt if quick else t_final)
    except ImportError as err:
        same["do_mpc"] = {"skipped": f"do-mpc not importable ({err}); pip install 'ehopt[bench]'"}
    compiled: dict = {"skipped": "no compiled-step builder given (Python only)"}
    if compiled_builder is not None:
        horizons = (HORIZON,) if quick else (HORIZON, 2 * HORIZON)
        t_c = 0.2 if quick else 0.8  # full: 3 runs of 400 samples
        compiled = _compiled(params, base, compiled_builder, horizons, t_c, repeats)
        if not quick:
            make, impl = compiled_builder(params, MPCConfig(solver="rti", **base_same))
            same["ehopt_rti_c"] = (
                {"skipped": impl}
                if make is None
                else {
                    "implementation": impl,
                    **_closed_loop(params, MPCConfig(solver="rti", **base_same), t_final, 1, make),
                }
            )
    # >= 1000 samples of the measured step in the full run (5 repeats of 0.4 s at 2 ms)
    measured = _measured(
        params, jit, compiled_builder, 0.2 if quick else 0.4, repeats if quick else 5
    )
    verdict = (
        f"NMPC RTI at N = {HORIZON}, Ts = {1e3 * DT:g} ms, wall clock: p50 {rti['p50_ms']:.3g} ms "
        f"(goal {GOAL['p50_ms']}), p99 {rti['p99_ms']:.3g} ms (goal {GOAL['p99_ms']}), "
        f"max {rti['max_ms']:.3g} ms (CPU time p50 {rti['cpu']['p50_ms']:.3g}, p99 "
        f"{rti['cpu']['p99_ms']:.3g} ms); closed-loop cost {ratio:.4f} x converged (goal <= "
        f"{GOAL['cost_ratio']})"
    )
    if "p50_ms" in same["do_mpc"]:
        verdict += f"; do-mpc on the same problem: p50 {same['do_mpc']['p50_ms']:.3g} ms"
    for key, entry in compiled.items():
        if isinstance(entry, dict) and "c" in entry:
            c, split = entry["c"], entry["c_split_ms"]
            verdict += (
                f"; C step at {key}: p50 {c['p50_ms']:.3g} ms, p99 {c['p99_ms']:.3g} ms (CPU "
                f"{c['cpu']['p50_ms']:.3g} / {c['cpu']['p99_ms']:.3g} ms) over {c['samples']} "
                f"samples, split lin/cond/QP p50 {split['linearisation']['p50']:.3g}/"
                f"{split['condensing']['p50']:.3g}/{split['qp']['p50']:.3g} ms"
            )
    if "goal" in compiled:
        g = compiled["goal"]
        verdict += (
            f" (C goal p50 <= {g['p50_ms']} ms: {'met' if g['p50_met'] else 'NOT met'}, "
            f"p99 <= {g['p99_ms']} ms: {'met' if g['p99_met'] else 'NOT met'} on the wall clock; "
            f"CPU: {'met' if g['p50_met_cpu'] else 'NOT met'} / "
            f"{'met' if g['p99_met_cpu'] else 'NOT met'}; {g['samples']} samples"
            f"{'' if g['samples_met'] else ' < ' + str(g['min_samples'])})"
        )
    mc, mp = measured.get("c", {}), measured["python"]
    if "cpu" in mc:
        g, qp = measured["goal"], mc["split_ms"]["qp"]
        verdict += (
            f"; measured-output step (EKF + RTI) in C: CPU p50 {mc['cpu']['p50_ms']:.3g} ms "
            f"({'met' if g['p50_met_cpu'] else 'NOT met'}), p99 {mc['cpu']['p99_ms']:.3g} ms "
            f"({'met' if g['p99_met_cpu'] else 'NOT met'}; repeats p99 "
            f"{', '.join(f'{v:.3g}' for v in mc['repeats']['cpu_p99_ms'])}; its QP p50 "
            f"{qp['p50']:.3g} ms, p99 {qp['p99']:.3g} ms), full-state step of the same "
            f"configuration p99 {measured['c_full_state_same_config']['cpu']['p99_ms']:.3g} ms"
        )
    verdict += (
        f"; in Python: CPU p50 {mp['cpu']['p50_ms']:.3g} ms, p99 {mp['cpu']['p99_ms']:.3g} ms "
        f"(Ts {1e3 * DT:g} ms)"
    )
    return {
        "quick": quick,
        "measured": measured,
        "case": {
            "reference": references.step(STEP_RAD).describe(),
            "t_final_s": t_final,
            "repeats_rti": repeats,
            "dt_s": DT,
            "horizon": HORIZON,
            "plant": "exact (stick/slip friction, hard saturation, deadband), ZOH",
            "model": "smooth servo model, scaled states; ROS2 multiple shooting",
            "qp_solver": "qpoases",
            "jit": jit,
            "timing": (
                "wall clock per sample around the controller call (perf_counter); 'cpu': the "
                "computing thread's CPU time (thread_time), free of other jobs' time slices"
            ),
        },
        "full_problem": full,
        "goal": goal,
        "compiled_c": compiled,
        "same_problem_as_do_mpc": same,
        "verdict": verdict,
        "machine": {
            "os_cpu_count": os.cpu_count(),
            "load_average_before": list(load_before),
            "load_average_after": list(os.getloadavg()),
            "note": "wall-clock timings on a 2-core machine shared with other jobs",
        },
        "provenance": provenance(study="benchmark", study_file=None),
    }
