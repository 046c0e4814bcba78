"""Speed benchmark of the NMPC (topic ``"mpc"`` of ``results/benchmark.json``).

Per-sample solve time in closed loop on the exact plant, 1 rad step, Ts = 2 ms,
N = 20, wall clock (``time.perf_counter`` around the controller call):

- ``full_problem``: the NMPC of the comparison study (brake-tail terminal set,
  LQR terminal cost, soft no-overshoot rows): real-time iteration (compiled QP
  builder + qpOASES) against Gauss-Newton SQP to convergence, and their
  closed-loop costs. Goal: RTI p50 <= 0.6 ms, p99 <= 1 ms, cost within 10 %.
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

import importlib
import os
import time
import warnings

import numpy as np

from ehopt.io import provenance
from ehopt.model import references
from ehopt.model.params import Params, load_preset
from ehopt.mpc.config import OCPConfig
from ehopt.mpc.controller import NMPC, MPCConfig, closed_loop_cost, run_closed_loop
from ehopt.mpc.ocp import RTIProblem
from ehopt.mpc.prediction import SCALE
from ehopt.sim.plant import SampledPlant

DT, HORIZON, STEP_RAD = 2e-3, 20, 1.0
GOAL = {"p50_ms": 0.6, "p99_ms": 1.0, "cost_ratio": 1.10}


def _times(ms: np.ndarray, dt: float) -> dict:
    return {
        "p50_ms": float(np.percentile(ms, 50)),
        "p99_ms": float(np.percentile(ms, 99)),
        "max_ms": float(np.max(ms)),
        "mean_ms": float(np.mean(ms)),
        "samples": int(len(ms)),
        "over_sample_time": int(np.sum(ms > 1e3 * dt)),
    }


def _closed_loop(params, cfg: MPCConfig, t_final: float, repeats: int):
    ref = references.step(STEP_RAD)
    ctrl = NMPC(params, ref, cfg)
    runs = [
        run_closed_loop(ctrl, SampledPlant(params, cfg.dt), ref, t_final) for _ in range(repeats)
    ]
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
    ms, cpu_ms, thetas = [], [], [plant.theta_load]
    for _ in range(k_max):
        start, cpu = time.perf_counter(), time.thread_time()
        u_k = float(np.asarray(mpc.make_step(plant.x / SCALE)).ravel()[0])
        ms.append(1e3 * (time.perf_counter() - start))
        cpu_ms.append(1e3 * (time.thread_time() - cpu))
        plant.step(u_k)
        thetas.append(plant.theta_load)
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


def benchmark_mpc(quick: bool = False, jit: bool = True) -> dict:
    """Measure the NMPC solve times (see the module docstring); returns the ``"mpc"`` block."""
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
    verdict = (
        f"NMPC RTI at N = {HORIZON}, Ts = {1e3 * DT:g} ms, wall clock: p50 {rti['p50_ms']:.3g} ms "
        f"(goal {GOAL['p50_ms']}), p99 {rti['p99_ms']:.3g} ms (goal {GOAL['p99_ms']}), "
        f"max {rti['max_ms']:.3g} ms (CPU time p50 {rti['cpu']['p50_ms']:.3g}, p99 "
        f"{rti['cpu']['p99_ms']:.3g} ms); closed-loop cost {ratio:.4f} x converged (goal <= "
        f"{GOAL['cost_ratio']})"
    )
    if "p50_ms" in same["do_mpc"]:
        verdict += f"; do-mpc on the same problem: p50 {same['do_mpc']['p50_ms']:.3g} ms"
    return {
        "quick": quick,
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
