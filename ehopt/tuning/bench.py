"""The ``"tune"`` benchmark: wall time of the PD tuning NLP, the full study, and baselines.

Measured in one run on this machine (`benchmark_tune`):

- the full default ``tune_pd`` study (`ehopt.tuning.study.run` on the built-in
  study: PD NLP, certification, P baseline, time-optimal limits, landscape);
- the PD NLP alone (`ehopt.tuning.gains.solve_gains`, compiled integrator cached),
  repeated, and with CasADi's virtual machine instead of compiled C (does the
  JIT pay for its compile time?), and the cold compile time (fresh cache, in a
  subprocess);
- a derivative-free baseline on the same problem: Nelder-Mead over
  simulations of the same smooth model and integrator with penalties
  (`ehopt.tuning.baseline`), and both optima certified on the exact plant;
- the same Nelder-Mead restarted until it matches the NLP's optimum (worst
  rise within 0.1 %): one run stops early in the flat valley of this problem,
  so the time to an equal optimum is the fair comparison.

Goal (issue 4): NLP alone < 5 s and >= 10x faster than the baseline at an
equal or better optimum. The verdict states what was measured.
"""

from __future__ import annotations

import math
import os
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import asdict, replace

from ehopt.tuning.baseline import (
    PENALTY,
    nelder_mead_gains,
    nelder_mead_to_target,
    penalised_objective,
)
from ehopt.tuning.certification import certify
from ehopt.tuning.gains import solve_gains
from ehopt.tuning.study_file import default_study

GOAL_NLP_S = 5.0
GOAL_SPEEDUP = 10.0
RACE_REL_TOL = 1e-3  # 'equal optimum': worst rise within 0.1 % of the NLP's


def load_average() -> list[float]:
    """The 1, 5 and 15 minute load averages, rounded (empty where the OS has none)."""
    try:
        return [round(v, 2) for v in os.getloadavg()]
    except OSError:
        return []


def _cold_compile_s() -> dict:
    """Compile the shooting functions into an empty cache, in a fresh interpreter."""
    code = (
        "import time; t = time.perf_counter(); from ehopt.sim.shooting import shooter; "
        "sh = shooter('rodas3', True); print(time.perf_counter() - t, sh.compiled, "
        "sh.build_info.get('compile_time_s'))"
    )
    with tempfile.TemporaryDirectory(prefix="ehopt_cold_cache_") as tmp:
        env = {**os.environ, "EHOPT_CACHE": tmp}
        out = subprocess.run(
            [sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=900
        )
    if out.returncode != 0:
        return {"error": out.stderr.strip().splitlines()[-1:]}
    wall, compiled, compile_s = out.stdout.split()[-3:]
    return {"wall_s": float(wall), "compiled": compiled == "True", "compile_s": float(compile_s)}


def _certified(study, kp, kd, smoothing) -> dict:
    o = study.options
    cert = certify(
        study.scenarios,
        kp,
        kd,
        final_error_pct=o.final_error_pct,
        certify_overshoot_pct=o.certify_overshoot_pct,
        smoothing=smoothing,
    )
    return {
        "passed": cert.passed,
        "reasons": cert.reasons,
        "max_exact_rise_s": max(c.exact.rise_time_s for c in cert.checks),
        "exact_rise_s": [c.exact.rise_time_s for c in cert.checks],
        "exact_overshoot_pct": [c.exact.overshoot_pct for c in cert.checks],
    }


def benchmark_tune(quick: bool = False) -> dict:
    """Run the measurements above; returns the ``"tune"`` block of ``benchmark.json``."""
    from ehopt.tuning.study import run as run_study

    study = default_study()
    load_before = load_average()
    cold = _cold_compile_s()
    solve_gains(study.scenarios, study.options)  # loads the cached libraries
    repeats = 1 if quick else 3
    walls, res = [], None
    for _ in range(repeats):
        t = time.perf_counter()
        res = solve_gains(study.scenarios, study.options)
        walls.append(time.perf_counter() - t)
    nlp = {
        "wall_s": walls,
        "median_wall_s": statistics.median(walls),
        "ipopt_time_s": res.solve_time_s,
        "iterations": res.iterations,
        "status": res.status,
        "kp": res.kp,
        "kd": res.kd,
        "max_rise_s_smooth": res.objective_s,
        "stages": list(res.stages),
        "exact": _certified(study, res.kp, res.kd, res.smoothing),
    }
    vm = None
    if not quick:
        t = time.perf_counter()
        r_vm = solve_gains(study.scenarios, replace(study.options, jit=False))
        w = time.perf_counter() - t
        vm = {
            "wall_s": w,
            "iterations": r_vm.iterations,
            "kp": r_vm.kp,
            "kd": r_vm.kd,
            "jit_speedup": w / nlp["median_wall_s"],
            "jit_pays_off_in_one_run": w > nlp["median_wall_s"] + cold.get("compile_s", 0.0),
        }
    t = time.perf_counter()
    nm = nelder_mead_gains(study.scenarios, study.options, smoothing=res.smoothing)
    nm_wall = time.perf_counter() - t
    baseline = {
        "method": "scipy Nelder-Mead on log(kp), log(kd); penalties "
        f"{PENALTY:g} s per unit of overshoot / final-error / stall / phase-margin violation",
        "wall_s": nm_wall,
        "nfev": nm.nfev,
        "nit": nm.nit,
        "eval_time_s": nm.eval_time_s,
        "success": nm.success,
        "message": nm.message,
        "kp": nm.kp,
        "kd": nm.kd,
        "max_rise_s_smooth": nm.max_rise_s,
        "violation": nm.violation,
        "exact": _certified(study, nm.kp, nm.kd, res.smoothing),
    }
    # Nelder-Mead restarted until it matches the NLP's optimum (the goal compares
    # times at an equal optimum): the target is the NLP's worst rise on the
    # baseline's own grid, matched within RACE_REL_TOL by a feasible point.
    target = penalised_objective(study.scenarios, study.options, res.smoothing)(res.kp, res.kd)[1]
    race = nelder_mead_to_target(
        study.scenarios,
        study.options,
        target,
        smoothing=res.smoothing,
        rel_tol=RACE_REL_TOL,
        max_restarts=3 if quick else 20,
        maxfev=300 if quick else 4000,
    )
    race_block = {
        "method": "Nelder-Mead as above, restarted from its last result plus a seeded "
        "normal kick (0.5 on log gains) until a feasible point's worst rise is within "
        f"{RACE_REL_TOL:.1%} of the NLP's (on the baseline's grid), or the budget ends",
        **asdict(race),
        "exact": _certified(study, race.kp, race.kd, res.smoothing)
        if math.isfinite(race.kp)
        else None,
    }
    t = time.perf_counter()
    full = run_study(study, quick=quick)
    full_wall = time.perf_counter() - t
    speedup = nm_wall / nlp["median_wall_s"]
    better = nlp["exact"]["max_exact_rise_s"] <= baseline["exact"]["max_exact_rise_s"] + 1e-9
    nm_worse = baseline["exact"]["max_exact_rise_s"] > nlp["exact"]["max_exact_rise_s"] + 1e-9
    nm_quality = "a worse" if nm_worse else "an equal or better"
    if race.reached:
        equal_speedup = race.time_to_target_s / nlp["median_wall_s"]
        race_text = (
            f"at an equal optimum (within {RACE_REL_TOL:.1%}): Nelder-Mead needs "
            f"{race.time_to_target_s:.1f} s, {race.nfev_to_target} simulations, "
            f"{race.restarts} runs = {equal_speedup:.1f}x the NLP (goal {GOAL_SPEEDUP:g}x: "
            f"{'met' if equal_speedup >= GOAL_SPEEDUP else 'NOT met'})"
        )
    else:
        equal_speedup = None
        race_text = (
            f"Nelder-Mead did not reach the NLP's optimum within {race.nfev} simulations "
            f"({race.wall_time_s:.1f} s, {race.restarts} runs; best worst rise "
            f"{race.max_rise_s * 1e3:.3f} ms): at least "
            f"{race.wall_time_s / nlp['median_wall_s']:.1f}x"
        )
    verdict = (
        f"NLP alone {nlp['median_wall_s']:.2f} s "
        f"({'<' if nlp['median_wall_s'] < GOAL_NLP_S else '>='} {GOAL_NLP_S:g} s goal); "
        f"one Nelder-Mead run stops after {nm_wall:.2f} s ({nm.nfev} simulations, "
        f"{speedup:.2f}x the NLP) at {nm_quality} optimum: "
        f"worst exact rise {nlp['exact']['max_exact_rise_s'] * 1e3:.3f} ms (NLP) vs "
        f"{baseline['exact']['max_exact_rise_s'] * 1e3:.3f} ms (Nelder-Mead); {race_text}"
    )
    return {
        "quick": quick,
        "case": "default tune_pd study: steps +1 rad and -0.65 rad, PM >= 45 deg, 1 % final error",
        "full_study": {
            "wall_s": full_wall,
            "timing": full.summary["timing"],
            "passed": full.passed,
        },
        "nlp": nlp,
        "nlp_vm": vm,
        "cold_compile": cold,
        "nelder_mead": baseline,
        "speedup_vs_nelder_mead": speedup,
        "nelder_mead_to_equal_optimum": race_block,
        "speedup_vs_nelder_mead_at_equal_optimum": equal_speedup,
        "nlp_optimum_equal_or_better": better,
        "goal": {"nlp_wall_s_below": GOAL_NLP_S, "speedup_at_least": GOAL_SPEEDUP},
        "verdict": verdict,
        "load_average": {"before": load_before, "after": load_average()},
        "cpu_count": os.cpu_count(),
    }
