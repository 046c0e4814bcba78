"""Speed benchmarks of the simulators (topics ``"simulate"`` and ``"robustness"``).

Measures, in one run on this machine:

- the wall time of a 2 s closed-loop step simulation of the exact model
  (kp = 3, kd = 3, 1 rad step, dt = 1 ms, rtol = 1e-8, atol = 1e-9 on scaled
  states) with `ehopt.sim.closed_loop.simulate`: the first call (which builds the
  CasADi integrators) and the median of repeated calls;
- the same simulation with scipy ``solve_ivp`` LSODA, BDF and Radau on the same
  equations, tolerances and stick/slip events (`ehopt.sim.rotary.scipy_reference`), the
  max difference in theta_load against ehopt, and the ratio of the fastest
  scipy method to ehopt (target in issue 2: at least 20x);
- where ehopt's time goes (cProfile of repeated calls: CVODES calls on the
  output grid, event location, output evaluation);
- batched throughput: many (kp, kd) pairs, serially and with a
  ``concurrent.futures.ProcessPoolExecutor`` over ``os.cpu_count()`` workers.

Topic ``"robustness"`` (`benchmark_sweep`): closed-loop simulations per
second of the batched Monte Carlo, in this process and on a process pool.

``studies/benchmark.py`` merges each topic into ``results/benchmark.json``.
Timings are wall-clock on a possibly shared machine: the load average before
and after is recorded with them.
"""

from __future__ import annotations

import cProfile
import functools
import os
import platform
import pstats
import statistics
import time
from concurrent.futures import ProcessPoolExecutor

import numpy as np

from ehopt.io import provenance
from ehopt.model import references
from ehopt.model.presets import load_preset
from ehopt.model.uncertainty import load_uncertainty
from ehopt.sim.batch import BatchSimulator
from ehopt.sim.closed_loop import simulate
from ehopt.sim.rotary.scipy_reference import METHODS, simulate_scipy
from ehopt.sim.sweep import SweepSpec, run_sweep, sweep_executor

__all__ = ["TARGET_RATIO", "benchmark_simulate", "benchmark_sweep"]

TARGET_RATIO = 20.0  # issue 2: ehopt at least 20x faster than the fastest scipy method

# The benchmark case (issue 2).
KP, KD = 3.0, 3.0
STEP_RAD = 1.0
T_FINAL = 2.0
DT = 1e-3
RTOL, ATOL = 1e-8, 1e-9


def _case_kwargs() -> dict:
    return {"t_final": T_FINAL, "dt": DT, "rtol": RTOL, "atol": ATOL}


def _timed(fn, repeats: int) -> tuple[list[float], list[float], object]:
    """Wall and CPU times [s] of ``repeats`` calls of ``fn()``, and the last result."""
    walls, cpus, out = [], [], None
    for _ in range(repeats):
        w, c = time.perf_counter(), time.process_time()
        out = fn()
        cpus.append(time.process_time() - c)
        walls.append(time.perf_counter() - w)
    return walls, cpus, out


def _summary(walls: list[float], cpus: list[float]) -> dict:
    return {
        "repeats": len(walls),
        "wall_median_s": statistics.median(walls),
        "wall_min_s": min(walls),
        "wall_max_s": max(walls),
        "cpu_median_s": statistics.median(cpus),
    }


def bench_single(params, repeats_ehopt: int, repeats_scipy: int) -> dict:
    """ehopt vs scipy on the benchmark case."""
    ref = references.step(STEP_RAD)
    run = lambda: simulate(params, KP, KD, ref, **_case_kwargs())  # noqa: E731
    w0 = time.perf_counter()
    first = run()  # builds (and caches) the CasADi integrators
    first_s = time.perf_counter() - w0
    walls, cpus, res = _timed(run, repeats_ehopt)
    ehopt = _summary(walls, cpus)
    ehopt.update(
        first_call_s=first_s,
        build_s=max(first_s - ehopt["wall_median_s"], 0.0),
        integrator_calls=res.stats["integrator_calls"],
        friction_events=len(res.events),
        step_metrics=res.step_metrics().to_dict(),
    )
    assert np.array_equal(first.position, res.position)  # repeatable to the bit

    scipy = {}
    for method in METHODS:
        call = lambda m=method: simulate_scipy(params, KP, KD, ref, method=m, **_case_kwargs())  # noqa: E731
        call()  # warm-up (imports, first-call caches)
        walls, cpus, sres = _timed(call, repeats_scipy)
        entry = _summary(walls, cpus)
        entry.update(
            max_abs_theta_load_diff_rad=float(np.max(np.abs(sres.position - res.position))),
            max_abs_theta_load_diff_over_rtol=float(
                np.max(np.abs(sres.position - res.position)) / (RTOL * np.max(np.abs(res.position)))
            ),
            friction_events=len(sres.events),
            event_times_max_diff_s=(
                float(max(abs(a.t - b.t) for a, b in zip(sres.events, res.events, strict=True)))
                if len(sres.events) == len(res.events)
                else None
            ),
            nfev=sres.stats["nfev"],
            njev=sres.stats["njev"],
            phases=sres.stats["phases"],
            ratio_to_ehopt=entry["wall_median_s"] / ehopt["wall_median_s"],
        )
        scipy[method] = entry
    fastest = min(scipy, key=lambda m: scipy[m]["wall_median_s"])
    ratio = scipy[fastest]["wall_median_s"] / ehopt["wall_median_s"]
    return {
        "ehopt": ehopt,
        "scipy": scipy,
        "fastest_scipy_method": fastest,
        "speedup_vs_fastest_scipy": ratio,
        # CPU-time ratio of the same pair: less sensitive to other jobs on a shared machine
        "speedup_vs_fastest_scipy_cpu_time": (
            scipy[fastest]["cpu_median_s"] / ehopt["cpu_median_s"]
        ),
        "target_speedup": TARGET_RATIO,
        "target_met": bool(ratio >= TARGET_RATIO),
    }


def profile_ehopt(params, repeats: int) -> dict:
    """Where ehopt's time goes, from cProfile over ``repeats`` benchmark calls.

    cProfile adds overhead per Python call; the shares are what matter.
    """
    ref = references.step(STEP_RAD)
    simulate(params, KP, KD, ref, **_case_kwargs())
    prof = cProfile.Profile()
    prof.enable()
    for _ in range(repeats):
        simulate(params, KP, KD, ref, **_case_kwargs())
    prof.disable()
    stats = pstats.Stats(prof).stats  # {(file, line, name): (cc, nc, tt, ct, callers)}

    def cumulative(name: str, file_end: str | tuple[str, ...] = "") -> tuple[float, int]:
        hits = [(v[3], v[1]) for k, v in stats.items() if k[2] == name and k[0].endswith(file_end)]
        return (sum(h[0] for h in hits), sum(h[1] for h in hits)) if hits else (0.0, 0)

    total, _ = cumulative("simulate", "closed_loop.py")
    parts = {
        # the classic path's calls (hybrid.py) and the fast path's (fast_path.py)
        "cvodes_calls": cumulative("_call", ("hybrid.py", "fast_path.py")),
        "event_handling": cumulative("_through_sample", "hybrid.py"),
        "event_location_root_finding": cumulative("_locate", "hybrid.py"),
        "output_map_build": cumulative("map", "casadi.py"),
    }
    out = {"repeats": repeats, "profiled_ms_per_sim": 1e3 * total / repeats, "parts": {}}
    for key, (cum, calls) in parts.items():
        out["parts"][key] = {
            "ms_per_sim": 1e3 * cum / repeats,
            "share": cum / total if total else None,
            "calls_per_sim": calls / repeats,
        }
    out["note"] = (
        "cvodes_calls includes the calls made during event handling; event_handling "
        "includes event_location. Shares are of the profiled simulate() time."
    )
    return out


# --- batched throughput -------------------------------------------------------------


@functools.cache
def _worker_params():
    """Per-process: the preset, with the integrators built once by a first simulation."""
    params = load_preset("paper")
    simulate(params, KP, KD, references.step(STEP_RAD), **_case_kwargs())
    return params


def _worker_init() -> None:
    _worker_params()


def _worker_sim(gains: tuple[float, float]) -> np.ndarray:
    kp, kd = gains
    return simulate(_worker_params(), kp, kd, references.step(STEP_RAD), **_case_kwargs()).position


def gain_grid(n_side: int) -> list[tuple[float, float]]:
    """``n_side**2`` (kp, kd) pairs over the range the tuning studies explore."""
    kps = np.linspace(0.5, 8.0, n_side)
    kds = np.linspace(0.0, 6.0, n_side)
    return [(float(a), float(b)) for a in kps for b in kds]


def bench_batch(params, n_side: int) -> dict:
    """Throughput of many exact simulations: serial loop vs a process pool."""
    pairs = gain_grid(n_side)
    ref = references.step(STEP_RAD)
    simulate(params, KP, KD, ref, **_case_kwargs())  # integrators built before timing
    w = time.perf_counter()
    serial = [simulate(params, kp, kd, ref, **_case_kwargs()).position for kp, kd in pairs]
    serial_s = time.perf_counter() - w

    workers = os.cpu_count() or 1
    w = time.perf_counter()
    with ProcessPoolExecutor(max_workers=workers, initializer=_worker_init) as pool:
        list(pool.map(_worker_sim, [(KP, KD)] * workers))  # every worker up and warm
        startup_s = time.perf_counter() - w
        w = time.perf_counter()
        pooled = list(pool.map(_worker_sim, pairs, chunksize=max(1, len(pairs) // (4 * workers))))
        pool_s = time.perf_counter() - w
    diff = max(float(np.max(np.abs(a - b))) for a, b in zip(serial, pooled, strict=True))
    return {
        "n_simulations": len(pairs),
        "kp_range": [pairs[0][0], pairs[-1][0]],
        "kd_range": [pairs[0][1], pairs[-1][1]],
        "serial": {"wall_s": serial_s, "sims_per_s": len(pairs) / serial_s},
        "process_pool": {
            "executor": "concurrent.futures.ProcessPoolExecutor",
            "workers": workers,
            "os_cpu_count": os.cpu_count(),
            "startup_and_warmup_s": startup_s,
            "wall_s": pool_s,
            "sims_per_s": len(pairs) / pool_s,
            "sims_per_s_including_startup": len(pairs) / (pool_s + startup_s),
            "speedup_vs_serial": serial_s / pool_s,
        },
        "max_abs_theta_load_diff_serial_vs_pool_rad": diff,
    }


# --- topics ------------------------------------------------------------------------


def benchmark_simulate(quick: bool = False) -> dict:
    """Topic ``"simulate"``: one exact simulation against scipy, its profile, batches."""
    params = load_preset("paper")
    load_before = os.getloadavg()
    single = bench_single(params, repeats_ehopt=5 if quick else 30, repeats_scipy=1 if quick else 5)
    prof = profile_ehopt(params, repeats=3 if quick else 20)
    batch = bench_batch(params, n_side=3 if quick else 8)
    load_after = os.getloadavg()
    ratio = single["speedup_vs_fastest_scipy"]
    verdict = (
        f"ehopt {single['ehopt']['wall_median_s'] * 1e3:.2f} ms vs scipy "
        f"{single['fastest_scipy_method']} "
        f"{single['scipy'][single['fastest_scipy_method']]['wall_median_s'] * 1e3:.1f} ms: "
        f"{ratio:.1f}x faster (CPU time: "
        f"{single['speedup_vs_fastest_scipy_cpu_time']:.1f}x); target {TARGET_RATIO:g}x "
        f"{'met' if single['target_met'] else 'NOT met'}"
    )
    return {
        "quick": quick,
        "case": {
            "model": "exact (stick/slip events, hard saturation), flow form, paper preset",
            "kp": KP,
            "kd": KD,
            "reference": references.step(STEP_RAD).describe(),
            "t_final_s": T_FINAL,
            "dt_s": DT,
            "rtol": RTOL,
            "atol_scaled_states": ATOL,
            "params_assumptions": {"beta_V": params.beta, "u_max_V": params.u_max},
        },
        "single_simulation": single,
        "profile": prof,
        "batch": batch,
        "verdict": verdict,
        "machine": {
            "platform": platform.platform(),
            "processor": platform.processor() or None,
            "os_cpu_count": os.cpu_count(),
            "load_average_before": list(load_before),
            "load_average_after": list(load_after),
            "note": "wall-clock timings on a machine possibly shared with other jobs",
        },
        "provenance": provenance(study="benchmark", study_file=None),
    }


def benchmark_sweep(quick: bool = False) -> dict:
    """Closed-loop simulations per second of the batched Monte Carlo (`ehopt.sim.sweep`).

    Topic ``"robustness"``. The sweep of the robustness study: 1 rad steps, 2 s,
    kp = kd = 3, parameters drawn from the shipped uncertainty preset, exact
    friction/saturation/deadband on the fixed-step batched simulator
    (`ehopt.sim.batch`), chunks of 64 as one CasADi map each; in this process
    (map threads over all cores) and on a process pool. The event-driven
    simulator on the same draws gives the per-simulation reference rate.
    """
    params = load_preset("paper")
    n = 128 if quick else 2000
    samples = load_uncertainty().sample(params, n, seed=0)
    ref = references.step(STEP_RAD)
    load_before = os.getloadavg()
    t0 = time.perf_counter()
    sim = BatchSimulator(ref, T_FINAL, dt=DT)  # build + compile (cached for the sweeps)
    sim.run(params, KP, KD)
    build = time.perf_counter() - t0
    spec = SweepSpec(ref, T_FINAL, dt=DT)
    threads = run_sweep(spec, samples.values, KP, KD)
    with sweep_executor("processes", os.cpu_count()) as (pool, info):
        spec1 = SweepSpec(ref, T_FINAL, dt=DT, threads=1)
        run_sweep(spec1, samples.values[: 2 * info["workers"]], KP, KD, pool, chunk_size=1)
        procs = run_sweep(spec1, samples.values, KP, KD, pool)
    m = min(n, 20 if quick else 50)
    t0 = time.perf_counter()
    for i in range(m):
        simulate(samples.params(i), KP, KD, ref, **_case_kwargs())
    exact_rate = m / (time.perf_counter() - t0)
    best = max(threads["simulations_per_s"], procs["simulations_per_s"])
    return {
        "quick": quick,
        "case": {
            "reference": ref.describe(),
            "t_final_s": T_FINAL,
            "kp": KP,
            "kd": KD,
            "samples": n,
            "uncertainty": "ehopt/presets/uncertainty.toml",
            "model": "exact friction (Moreau stick/slip), hard saturation, deadband",
            "step_s": DT / spec.substeps,
            "compiled_c": sim.jit,
        },
        "build_and_first_run_s": build,
        "threads": {
            "sims_per_s": threads["simulations_per_s"],
            "wall_s": threads["wall_time_s"],
            "map_threads": os.cpu_count(),
        },
        "processes": {
            "sims_per_s": procs["simulations_per_s"],
            "wall_s": procs["wall_time_s"],
            "workers": info["workers"],
        },
        "closed_loop_simulations_per_s": best,
        "event_driven_exact_serial_sims_per_s": exact_rate,
        "speedup_vs_event_driven_serial": best / exact_rate,
        "machine": {
            "os_cpu_count": os.cpu_count(),
            "load_average_before": list(load_before),
            "load_average_after": list(os.getloadavg()),
            "note": "wall-clock timings on a machine possibly shared with other jobs",
        },
        "provenance": provenance(study="benchmark", study_file=None),
    }
