"""Closed-loop parameter identification on synthetic measurements with known truth.

Measured records are made by the EXACT simulator (stick/slip friction, hard
saturation) with the Table 1 parameters, plus white noise on the load angle
(0.5 mrad, ~ a 12-bit position channel) and on the amplifier voltage
(2 mV). `ehopt.uq.identification.identify` fits the SMOOTH model to them by
multiple-shooting least squares, from a start 30 % off the truth. For each
experiment the study reports the estimates with 95 % confidence intervals
against the truth, the model-mismatch bias (the same fit on noise-free data)
against the interval, and which parameters the experiment cannot identify:

- ``fast_step``: 2 rad step, 0.3 s (saturated slew and landing);
- ``slow_sine``: 0.2 rad sine at 0.5 Hz, 2 s (speed reversals, stiction);
- ``stalled_step``: 1 rad step, 1 s, 0.7 s of it stalled by friction: here
  the smooth model's creep biases the fit beyond the interval (shown, not hidden);
- identifiability: (Le, Tc, B, Kh, tau) from the fast step, and (Tc, B, Kh,
  tau) with the leakage known from the fast step (Tc and B then merge into one
  torque Tc + B*omega of the slew) and from the slow sine (which separates them).

The records are returned as CSV files (``<name>.csv``, columns t, ref,
theta_load, u) so ``ehopt identify results/identify/fast_step.csv --kp 3 --kd 3``
can be run on them; ``studies/identify.py`` writes everything.
"""

from __future__ import annotations

import tempfile
import time
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ehopt.model import references
from ehopt.model.presets import load_preset
from ehopt.progress import Progress
from ehopt.sim.closed_loop import simulate
from ehopt.sim.data import measurement
from ehopt.uq.identification import DEFAULT_SMOOTHING, Experiment, IdentifiabilityWarning, identify
from ehopt.uq.plots import confidence_figure, fit_figure

__all__ = ["STUDY", "StudyOutput", "run"]

STUDY = "identify"
SIGMA_THETA, SIGMA_U = 5e-4, 2e-3
KP, KD = 3.0, 3.0
FIT = ("Le", "Tc", "B")
WIDE = ("Le", "Tc", "B", "Kh", "tau")
FRICTION_HYDRAULICS = ("Tc", "B", "Kh", "tau")  # leakage known
START_FACTOR = 1.3
# quick: the coarser fit grid, 5 ROS2 steps per sample (the full run: identify's default, 8)
QUICK_FIT = {"substeps": 5}


@dataclass(frozen=True)
class StudyOutput:
    """What `run` hands to `ehopt.io.write_results`: summary, figures, CSV files."""

    summary: dict
    figures: dict
    files: dict


def experiments(quick: bool) -> dict[str, tuple]:
    """name -> (reference, record length [s], description).

    ``quick``: the sine one period at 4 Hz (two speed reversals, 251 samples), no stalled step.
    """
    sine = (references.sine(0.2, 4.0), 0.25) if quick else (references.sine(0.2, 0.5), 2.0)
    out = {
        "fast_step": (references.step(2.0), 0.3, "2 rad step, first 0.3 s"),
        "slow_sine": (*sine, f"0.2 rad sine at {sine[0].frequency_hz:g} Hz, {sine[1]:g} s"),
    }
    if not quick:
        out["stalled_step"] = (references.step(1.0), 1.0, "1 rad step, 1 s (stalls at 0.3 s)")
    return out


def record(params, ref, t_final, seed, noise=True) -> Experiment:
    sim = simulate(params, KP, KD, ref, t_final)
    rng = np.random.default_rng(seed)
    s_th, s_u = (SIGMA_THETA, SIGMA_U) if noise else (1e-7, 1e-6)
    y = sim.position + s_th * rng.standard_normal(len(sim.t))
    u = sim.u + s_u * rng.standard_normal(len(sim.t))
    return Experiment(measurement(sim.t, sim.ref, y, u, origin="synthetic"), KP, KD)


def fit(exp, params, names, warn=True, progress: Progress | None = None, start=None, **opts):
    """``identify`` from ``start`` (default: `START_FACTOR` x the truth): (result, warnings).

    ``opts``: more options of `identify` (the quick run's `QUICK_FIT`).
    """
    if start is None:
        start = {n: getattr(params, n) * START_FACTOR for n in names}
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", IdentifiabilityWarning)
        res = identify(exp, params, names, initial=start, warn=warn, progress=progress, **opts)
    return res, [str(w.message) for w in caught]


def rows(res, params) -> list[dict]:
    out = []
    for row in res.table():
        truth = getattr(params, row["name"])
        row |= {
            "truth": truth,
            "error": row["estimate"] - truth,
            "z": (row["estimate"] - truth) / row["std"] if row["std"] > 0 else None,
            "truth_in_ci95": row["ci95_low"] <= truth <= row["ci95_high"],
        }
        out.append(row)
    return out


def coverage_check(params, seeds) -> dict:
    """Fit the fast step for several noise draws: is (estimate - truth)/std ~ N(0, 1)?"""
    ref, t_final, _ = experiments(False)["fast_step"]
    z = {n: [] for n in FIT}
    for seed in seeds:
        res, _ = fit(record(params, ref, t_final, seed=seed), params, FIT, warn=False)
        if not res.success:
            continue
        for n in FIT:
            z[n].append((res.value(n) - getattr(params, n)) / res.std[res.names.index(n)])
    return {
        "fits": len(z[FIT[0]]),
        "seeds": list(seeds),
        "z": z,
        "z_std": {n: float(np.std(v, ddof=1)) for n, v in z.items()},
        "inside_ci95_fraction": {n: float(np.mean(np.abs(v) <= 1.96)) for n, v in z.items()},
    }


def run(quick: bool = False, progress: Progress | None = None) -> StudyOutput:
    """Record, fit and check every experiment (nothing is written here)."""
    progress = progress or Progress.off()
    params = load_preset("paper")
    wall = time.perf_counter()
    blocks, fits, files, findings = {}, [], {}, []
    opts = QUICK_FIT if quick else {}
    cases = experiments(quick)
    for k, (name, (ref, t_final, desc)) in enumerate(cases.items()):
        progress.say(f"experiment {k + 1}/{len(cases)}: {name} ({desc}): noisy and noise-free fits")
        exp = record(params, ref, t_final, seed=k)
        noisy, msgs = fit(exp, params, FIT, progress=progress, **opts)
        # quick: the noise-free fit starts at the noisy fit's estimates (the same optimum in
        # fewer iterations); the full run starts it START_FACTOR off the truth as well
        start = {n: noisy.value(n) for n in FIT} if quick and noisy.success else None
        clean, _ = fit(
            record(params, ref, t_final, seed=k, noise=False),
            params, FIT, False, progress, start, **opts,
        )  # fmt: skip
        nr, cr = rows(noisy, params), rows(clean, params)
        ratio = max(abs(c["error"]) / (1.96 * r["std"]) for r, c in zip(nr, cr, strict=True))
        blocks[name] = {
            "description": desc,
            "samples": exp.data.n,
            "noisy": {**noisy.to_dict(), "parameters": nr, "warnings": msgs},
            "noise_free": {**clean.to_dict(), "parameters": cr},
            "all_truths_in_ci95": all(r["truth_in_ci95"] for r in nr),
            "max_bias_over_ci_half_width": ratio,
        }
        if start is not None:  # quick only: the full summary has no such key
            blocks[name]["noise_free"]["start"] = start
        findings.append(
            f"{name}: truth inside the 95 % interval for "
            f"{sum(r['truth_in_ci95'] for r in nr)}/{len(nr)} parameters; model-mismatch bias "
            f"up to {ratio:.2f} of the interval half-width"
            + (
                " (below it)"
                if ratio < 1
                else " (ABOVE it: the smooth model's creep during the stall)"
            )
        )
        fits.append((name, exp, noisy))
        with tempfile.TemporaryDirectory() as tmp:
            exp.data.to_csv(Path(tmp) / "data.csv")
            files[f"{name}.csv"] = (Path(tmp) / "data.csv").read_text()
    ident = {}
    cases = [
        ("fast_step", WIDE),
        ("fast_step", FRICTION_HYDRAULICS),
        ("slow_sine", FRICTION_HYDRAULICS),
    ]
    if quick:
        cases = [cases[1]]
    for k, (name, names) in enumerate(cases):
        progress.say(f"identifiability {k + 1}/{len(cases)}: {', '.join(names)} from {name}")
        ref, t_final, _ = experiments(quick)[name]
        res, msgs = fit(
            record(params, ref, t_final, seed=10 + k), params, names, True, progress, **opts
        )
        ident[f"{name}: {', '.join(names)}"] = {
            "parameters": rows(res, params),
            "issues": list(res.issues),
            "warnings": msgs,
            "correlation": res.correlation.tolist(),
            "success": res.success,
        }
    if not quick:
        progress.say("coverage: 10 noise draws of the fast step")
    coverage = None if quick else coverage_check(params, seeds=range(100, 110))
    if coverage:
        spread = coverage["z_std"].values()
        verdict = (
            "consistent with the stated intervals"
            if all(0.7 <= v <= 1.4 for v in spread)
            else "the stated intervals are off by this factor"
        )
        findings.append(
            f"coverage over {coverage['fits']} noise draws of the fast step: the standard "
            "deviation of (estimate - truth)/std is "
            + ", ".join(f"{n} {v:.2f}" for n, v in coverage["z_std"].items())
            + f" (1 for exact intervals): {verdict}; truth inside the 95 % interval in "
            + ", ".join(f"{n} {100 * v:.0f} %" for n, v in coverage["inside_ci95_fraction"].items())
            + " of the draws"
        )
    summary = {
        "study": STUDY,
        "coverage": coverage,
        "quick": quick,
        "truth": {n: getattr(params, n) for n in WIDE},
        "noise_std": {"theta_load_rad": SIGMA_THETA, "u_V": SIGMA_U},
        "gains": {"kp": KP, "kd": KD},
        "start_factor": START_FACTOR,
        "smoothing": vars(DEFAULT_SMOOTHING),
        "experiments": blocks,
        "identifiability": ident,
        "findings": findings,
        "success": all(
            b["noisy"]["success"] and b["noise_free"]["success"] for b in blocks.values()
        ),
        "wall_time_s": time.perf_counter() - wall,
    }
    if quick:  # the full summary has no such key: identify's defaults
        summary["fit_options"] = dict(QUICK_FIT)
    figures = {"fits": fit_figure(fits), "confidence": confidence_figure(blocks)}
    return StudyOutput(summary, figures, files)
