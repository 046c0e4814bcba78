"""Benchmark topic ``"families"``: a 1 s exact closed-loop step of each shipped family.

For the rotary servo (paper preset, kp = kd = 3, 1 rad) and the differential cylinder
(cylinder preset, extend and retract 50 mm from x0 at kp = 20, kd = 0.05 and kp = 10,
kd = 0.1), all on `ehopt.sim.closed_loop.simulate` with the same tolerances in the
same run: the first call in the process (``first_call_s``: the one-off build of the
symbolic model and its integrators, for the cylinder its compiled library, loaded
from the disk cache when it is there, plus one run), then the steady-state wall
time of repeated calls (min, median, max: the machine is shared) and their CPU time
(``cpu_*``: this process's, less disturbed by other jobs on the machine), the integrator
that ran, the friction events and the step metrics; for a family on the compiled
run (the cylinder), the CVODES path timed on the same step (``cvodes``) and the
largest state difference between the two. The cylinder's compiled library
is also built once in an empty cache (``compiled_build``: ``cold_s`` generates and
compiles the C, ``disk_cache_s`` loads the same library again), since a first call
may or may not find it on disk. The goal of the servo-families issue, a 1 s exact
cylinder step in under 10 ms, is checked against the median of the repeated calls
and stated in the verdict.
"""

from __future__ import annotations

import os
import statistics
import tempfile
import time

import numpy as np

from ehopt.io import provenance
from ehopt.model import references
from ehopt.model.presets import family_of, load_preset
from ehopt.sim.closed_loop import _compiled_loop, simulate

__all__ = ["GOAL_S", "benchmark_families"]

GOAL_S = 0.010  # a 1 s exact cylinder step
T_FINAL, DT = 1.0, 1e-3
CASES = (
    ("rotary", "paper", 3.0, 3.0, 1.0),
    ("cylinder", "cylinder", 20.0, 0.05, 0.05),
    ("cylinder", "cylinder", 20.0, 0.05, -0.05),
    ("cylinder", "cylinder", 10.0, 0.1, 0.05),
    ("cylinder", "cylinder", 10.0, 0.1, -0.05),
)


def _timed(params, kp: float, kd: float, ref, repeats: int, **kwargs) -> tuple[dict, object]:
    """First call and ``repeats`` warm calls of one 1 s step; the last result."""
    w0 = time.perf_counter()
    simulate(params, kp, kd, ref, T_FINAL, dt=DT, **kwargs)  # builds the integrators
    first = time.perf_counter() - w0
    walls, cpus = [], []
    for _ in range(repeats):  # the third call of a long grid compiles it (fast path's JIT)
        w, c = time.perf_counter(), time.process_time()
        res = simulate(params, kp, kd, ref, T_FINAL, dt=DT, **kwargs)
        walls.append(time.perf_counter() - w)
        cpus.append(time.process_time() - c)
    timing = {
        "first_call_s": first,
        "repeats": repeats,
        "wall_min_s": min(walls),
        "wall_median_s": statistics.median(walls),
        "wall_max_s": max(walls),
        "cpu_min_s": min(cpus),
        "cpu_median_s": statistics.median(cpus),
        "cpu_max_s": max(cpus),
        "integrator": res.stats["integrator"],
        "path": res.stats["path"],
        "friction_events": len(res.events),
    }
    return timing, res


def _case(preset: str, kp: float, kd: float, amplitude: float, repeats: int) -> dict:
    params = load_preset(preset)
    ref = references.step(amplitude)
    timing, res = _timed(params, kp, kd, ref, repeats)
    entry = {
        "preset": preset,
        "kp": kp,
        "kd": kd,
        "reference": ref.describe(family_of(params).position.quantity.unit),
        **timing,
        "step_metrics": res.step_metrics().to_dict(),
    }
    if family_of(params).exact_integrator != "cvodes":
        # the CVODES path on the same step in the same run: its time and the difference
        cvodes, other = _timed(params, kp, kd, ref, repeats, integrator="cvodes")
        diff = np.max(np.abs(res.x - other.x), axis=0)
        names = family_of(params).state_names
        cvodes["max_abs_state_diff"] = dict(zip(names, diff.tolist(), strict=True))
        entry["cvodes"] = cvodes
    return entry


def _compiled_build(preset: str) -> dict:
    """Build time of a family's compiled closed loop in an empty cache, then from disk."""
    params = load_preset(preset)
    family = family_of(params)
    before = os.environ.get("EHOPT_CACHE")
    times = {}
    with tempfile.TemporaryDirectory(prefix="ehopt_bench_cache_") as tmp:
        os.environ["EHOPT_CACHE"] = tmp
        try:
            for label in ("cold_s", "disk_cache_s"):
                w = time.perf_counter()
                parts = _compiled_loop.__wrapped__(family, family.forms[0], "step")
                times[label] = time.perf_counter() - w
        finally:
            if before is None:
                del os.environ["EHOPT_CACHE"]
            else:
                os.environ["EHOPT_CACHE"] = before
    return {"family": family.name, "compiled": parts is not None, **times}


def benchmark_families(quick: bool = False) -> dict:
    """Topic ``"families"`` (see the module docstring)."""
    load_before = os.getloadavg()
    repeats = 5 if quick else 25
    cases = [{"family": fam, **_case(preset, kp, kd, a, repeats)}
             for fam, preset, kp, kd, a in CASES]  # fmt: skip
    build = _compiled_build("cylinder")
    load_after = os.getloadavg()
    cyl = [c for c in cases if c["family"] == "cylinder"]
    worst = max(cyl, key=lambda c: c["wall_median_s"])
    met = worst["wall_median_s"] <= GOAL_S
    verdict = (
        f"1 s exact step: rotary {1e3 * cases[0]['wall_median_s']:.1f} ms; cylinder "
        + ", ".join(
            f"{1e3 * c['wall_median_s']:.1f} ms ({c['reference']}, kp {c['kp']:g}, "
            f"{c['friction_events']} events"
            + (f"; CVODES {1e3 * c['cvodes']['wall_median_s']:.1f} ms)" if "cvodes" in c else ")")
            for c in cyl
        )  # fmt: skip
        + f"; goal {1e3 * GOAL_S:g} ms {'met' if met else 'NOT met'} (median of {repeats} "
        f"warm calls, {1e3 * worst['cpu_median_s']:.1f} ms of CPU in the slowest; the cylinder's "
        f"compiled library builds once in {build['cold_s']:.2f} s, "
        f"{1e3 * build['disk_cache_s']:.0f} ms from the disk cache)"
    )
    return {
        "quick": quick,
        "t_final_s": T_FINAL,
        "dt_s": DT,
        "cases": cases,
        "compiled_build": build,
        "goal_cylinder_step_s": GOAL_S,
        "goal_met": met,
        "verdict": verdict,
        "machine": {
            "os_cpu_count": os.cpu_count(),
            "load_average_before": list(load_before),
            "load_average_after": list(load_after),
        },  # fmt: skip
        "provenance": provenance(study="benchmark", study_file=None),
    }
