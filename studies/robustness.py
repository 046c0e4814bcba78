"""Robustness of the tuned PD under parameter uncertainty (Monte Carlo) and robust tuning.

Thousands of closed-loop 1 rad step responses of the EXACT model (stiction,
hard saturation, deadband) with parameters drawn from the uncertainty TOML
(oil temperature 20-60 degC moving the bulk modulus, leakage and viscous
friction; Coulomb friction, supply pressure, deadband), simulated in batches
by `ehopt.sim.batch` (CasADi ``map`` over the cores) and spread over a
`concurrent.futures` executor: processes (default), this process's threads,
a local Dask cluster or a Dask scheduler (``--scheduler tcp://host:8786``).

1. Nominal design: the tuned PD gains from ``results/tune_pd/summary.json``
   (``pd.kp``, ``pd.kd``) when that study has run, else the tuner's default
   study run here (recorded as such).
2. Robust designs, from draws of other seeds than the Monte Carlo: the
   project's tuner (`ehopt.tuning.study`, min-max NLP) on the nominal steps plus
   the pool draws where the nominal gains do worst; and a worst-case grid
   search over a scenario set grown from the pool's violators
   (`ehopt.sim.sweep.robust_gains_scenario_loop`), no overshoot and |final error|
   <= 1 % in every scenario.
3. Both designs under the same Monte-Carlo samples (common random numbers,
   not the design scenarios): distributions of rise time, overshoot and final
   error, the probability of overshoot, the worst cases, re-simulated on the
   event-driven exact simulator as a check of the batch scheme.

Usage::

    python studies/robustness.py [--quick] [--out DIR] [--samples N]
        [--scheduler threads|processes|dask-local|ADDRESS] [--workers N]
        [--uncertainty FILE.toml] [--seed N]

Writes ``DIR/summary.json``, figures and the report (``report.html`` and its
Markdown twin ``report.md``, built from the saved folder by
`ehopt.report.robustness`, as ``ehopt report DIR`` does; default
``results/robustness``).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

from ehopt.io import write_results
from ehopt.linear.linearization import loop_margins
from ehopt.model.params import load_preset
from ehopt.model.references import step
from ehopt.model.uncertainty import UncertaintyError, load_uncertainty
from ehopt.report.builders import build_report
from ehopt.report.document import write_report
from ehopt.sim.batch import convergence_table
from ehopt.sim.closed_loop import simulate
from ehopt.sim.plots import new_figure, styled
from ehopt.sim.sweep import (
    OVERSHOOT_THRESHOLD_PCT,
    SweepSpec,
    monte_carlo,
    run_sweep,
    sweep_executor,
)
from ehopt.tuning.robust_grid import robust_gains_scenario_loop

STUDY = "robustness"
ROOT = Path(__file__).resolve().parents[1]
DEFAULT_OUT = ROOT / "results" / STUDY
TUNE_SUMMARY = ROOT / "results" / "tune_pd" / "summary.json"
STEP_RAD, T_FINAL = 1.0, 2.0
FINAL_ERROR_LIMIT_PCT = 1.0  # as the tuner's default tolerance
PM_MIN_DEG = 45.0  # as the tuner's default phase-margin constraint (nominal point)
KP_RANGE, KD_RANGE = (0.5, 100.0), (0.2, 100.0)  # grid search box (log-spaced)


def phase_margin(params, kp: float, kd: float) -> float:
    """Nominal phase margin [deg] of the loop broken at the valve input (`loop_margins`)."""
    m = loop_margins(params, kp, kd)
    return m.phase_margin_deg if m.stable and math.isfinite(m.phase_margin_deg) else -math.inf


FULL = {
    "samples": 4000,
    "scenarios": 48,
    "pool": 1000,
    "rounds": 4,
    "grid": 10,
    "refine": 2,
    "critical": (4, 2, 2),  # pool draws for the tuner: worst overshoot, rise, final error
}
QUICK = {
    "samples": 200,
    "scenarios": 8,
    "pool": 64,
    "rounds": 2,
    "grid": 4,
    "refine": 1,
    "critical": (1, 1, 0),
}


def _tune(specs, quick: bool, name: str):
    """Run the project's tuner (`ehopt.tuning.study`) on these scenarios, PD design only."""
    from ehopt.tuning.study import run as tune_run
    from ehopt.tuning.study_file import default_study

    study = dataclasses.replace(
        default_study(),
        name=name,
        scenario_specs=tuple(specs),
        p_only=False,
        time_optimal=False,
        landscape=False,
    )
    out = tune_run(study, quick=quick)
    return float(out.summary["pd"]["kp"]), float(out.summary["pd"]["kd"]), out


def nominal_gains(quick: bool) -> tuple[float, float, str]:
    """The tuned PD gains: the saved tune_pd result, else the tuner's default study."""
    if TUNE_SUMMARY.is_file():
        try:
            pd = json.loads(TUNE_SUMMARY.read_text())["pd"]
            return float(pd["kp"]), float(pd["kd"]), str(TUNE_SUMMARY.relative_to(ROOT))
        except (KeyError, TypeError, ValueError, json.JSONDecodeError) as err:
            raise SystemExit(f"{TUNE_SUMMARY}: no usable pd.kp / pd.kd ({err})") from None
    from ehopt.tuning.study_file import default_study

    kp, kd, out = _tune(default_study().scenario_specs, quick, "tune_pd")
    verdict = "certified on the exact model" if out.passed else f"NOT certified: {out.message}"
    return (
        kp,
        kd,
        (
            "tuned by ehopt.tuning.study's default study (steps up 1 rad, down 0.65 rad; "
            f"no saved results/tune_pd), {verdict}"
        ),
    )


def critical_draws(pool, kp, kd, spec, executor, counts=(4, 2, 2)) -> list[int]:
    """Pool draws where the nominal gains do worst: overshoot, rise time, |final error|."""
    out = run_sweep(spec, pool.values, kp, kd, executor=executor)
    over = np.nan_to_num(out["overshoot_pct"], nan=-np.inf)
    rise = np.where(out["rose"], out["rise_time_s"], np.inf)
    fin = np.nan_to_num(np.abs(out["final_error_pct"]), nan=np.inf)
    picked: list[int] = []
    for values, k in zip((over, rise, fin), counts, strict=True):
        fresh = [int(i) for i in np.argsort(-values) if int(i) not in picked]
        picked += fresh[:k]
    return picked


def tuner_robust(params, pool, draws, quick: bool) -> dict:
    """Robust gains from the tuner: min-max over the nominal steps and critical draws."""
    from ehopt.tuning.study_file import ScenarioSpec, default_study

    specs = list(default_study().scenario_specs)
    for i in draws:
        changes = {n: float(pool.column(n)[i]) for n in pool.varied}
        specs.append(ScenarioSpec(f"draw_{i}", STEP_RAD, 1.0, changes))
    kp, kd, out = _tune(specs, quick, "tune_pd_robust")
    return {
        "kp": kp,
        "kd": kd,
        "certified": out.passed,
        "message": out.message,
        "scenarios": [
            {"name": sp.name, "amplitude": sp.amplitude, "changes": sp.changes} for sp in specs
        ],
        "pool_draws": draws,
        "exit_code": out.exit_code,
    }


def _design_block(mc, label: str) -> dict:
    s = mc.summary
    return {
        "label": label,
        "kp": mc.kp,
        "kd": mc.kd,
        "overshoot_threshold_pct": s["overshoot_threshold_pct"],
        "probability_of_overshoot": s["probability_of_overshoot"],
        "probability_of_overshoot_std_error": s["probability_of_overshoot_std_error"],
        "probability_of_no_rise": s["probability_of_no_rise"],
        "failed_simulations": s["failed_simulations"],
        "distributions": s["distributions"],
        "worst_case": s["worst_case"],
        "stats": mc.stats,
    }


def _exact_check(mc, samples, spec) -> dict:
    """Re-simulate each worst case on the event-driven exact simulator."""
    out = {}
    for key, worst in mc.summary["worst_case"].items():
        i = worst["sample"]
        res = simulate(samples.params(i), mc.kp, mc.kd, spec.reference, spec.t_final)
        m = res.step_metrics()
        batch = {
            "rise_time_s": mc.metrics["rise_time_s"][i],
            "overshoot_pct": mc.metrics["overshoot_pct"][i],
            "final_error_pct": mc.metrics["final_error_pct"][i],
        }
        out[key] = {
            "sample": i,
            "batch": batch,
            "exact": {k: getattr(m, k) for k in batch},
            "difference": {k: batch[k] - getattr(m, k) for k in batch},
        }
    return out


def _histograms(designs):
    fig, axes = new_figure(1, 3, size=(12.0, 3.8), sharex=False)
    keys = (
        ("rise_time_s", "rise time 10-90 % [s]", 1.0),
        ("overshoot_pct", "overshoot [% of step]", 1.0),
        ("final_error_pct", "final error [% of step]", 1.0),
    )
    with styled():
        for ax, (key, label, _) in zip(axes[0], keys, strict=True):
            data = [mc.metrics[key][np.isfinite(mc.metrics[key])] for mc, _ in designs]
            lo = min(d.min() for d in data if d.size)
            hi = max(d.max() for d in data if d.size)
            bins = np.linspace(lo, hi if hi > lo else lo + 1e-9, 40)
            for d, (mc, name) in zip(data, designs, strict=True):
                ax.hist(d, bins=bins, alpha=0.55, label=f"{name} (Kp {mc.kp:.3g}, Kd {mc.kd:.3g})")
            ax.set_xlabel(label)
            ax.set_ylabel("samples")
        axes[0, 0].legend(fontsize=8)
    return fig


def _scatter(designs, samples):
    fig, axes = new_figure(1, 2, size=(11.0, 3.8), sharex=False)
    with styled():
        for mc, name in designs:
            axes[0, 0].scatter(samples.temperature, mc.metrics["overshoot_pct"], s=4, label=name)
            axes[0, 1].scatter(samples.column("Tc"), mc.metrics["final_error_pct"], s=4, label=name)
        axes[0, 0].set_xlabel("oil temperature [degC]")
        axes[0, 0].set_ylabel("overshoot [% of step]")
        axes[0, 1].set_xlabel("Coulomb friction Tc [N m]")
        axes[0, 1].set_ylabel("final error [% of step]")
        axes[0, 0].legend(fontsize=8, markerscale=3)
    return fig


def _worst_figure(designs, samples, spec, nominal_params):
    fig, axes = new_figure(1, len(designs), size=(4.6 * len(designs), 3.8), sharex=False)
    with styled():
        for ax, (mc, name) in zip(axes[0], designs, strict=True):
            res = simulate(nominal_params, mc.kp, mc.kd, spec.reference, spec.t_final)
            ax.plot(res.t, res.theta_load, "k--", lw=1.0, label="nominal parameters")
            worst: dict[int, list[str]] = {}
            for key, label in (
                ("overshoot_pct", "max overshoot"),
                ("rise_time_s", "slowest rise"),
                ("abs_final_error_pct", "largest |final error|"),
            ):
                worst.setdefault(mc.summary["worst_case"][key]["sample"], []).append(label)
            for i, labels in worst.items():
                res = simulate(samples.params(i), mc.kp, mc.kd, spec.reference, spec.t_final)
                T = samples.temperature[i]
                ax.plot(res.t, res.theta_load, label=f"{', '.join(labels)}: draw {i}, {T:.0f} degC")
            ax.axhline(STEP_RAD, color="k", lw=0.6)
            ax.set_title(f"{name}: Kp {mc.kp:.3g}, Kd {mc.kd:.3g} (exact simulator)")
            ax.set_xlabel("t [s]")
            ax.set_ylabel("theta_load [rad]")
            ax.set_xlim(0, 0.8)
            ax.legend(fontsize=7)
    return fig


def _grid_figure(rg):
    fig, axes = new_figure(1, 1, size=(6.0, 4.5))
    g = rg.grid
    with styled():
        ax = axes[0, 0]
        adm = g["admissible"].astype(bool)
        ok = (g["worst_overshoot_pct"] <= OVERSHOOT_THRESHOLD_PCT) & adm
        sc = ax.scatter(
            g["kp"][ok], g["kd"][ok], c=g["worst_rise_time_s"][ok], s=30, cmap="viridis"
        )
        over = (g["worst_overshoot_pct"] > OVERSHOOT_THRESHOLD_PCT) & adm
        ax.scatter(g["kp"][over], g["kd"][over], marker="x", c="tab:red", s=20, label="overshoots")
        ax.scatter(
            g["kp"][~adm],
            g["kd"][~adm],
            marker=".",
            c="0.6",
            s=20,
            label=f"phase margin < {PM_MIN_DEG:g} deg",
        )
        ax.scatter([rg.kp], [rg.kd], marker="*", s=200, c="k", label="robust gains")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("Kp")
        ax.set_ylabel("Kd")
        fig.colorbar(sc, ax=ax, label="worst-case rise time [s]")
        ax.legend(fontsize=8)
    return fig


def _fmt(v, f=".3g"):
    return "n/a" if v is None or (isinstance(v, float) and not np.isfinite(v)) else format(v, f)


def run(args) -> Path:
    cfg = QUICK if args.quick else FULL
    n = args.samples or cfg["samples"]
    params = load_preset(args.preset)
    try:
        unc = load_uncertainty(args.uncertainty)
        samples = unc.sample(params, n, seed=args.seed)
        scenarios = unc.sample(params, cfg["scenarios"], seed=args.seed + 1000)
        pool = unc.sample(params, cfg["pool"], seed=args.seed + 2000)
    except UncertaintyError as err:
        raise SystemExit(f"--uncertainty {args.uncertainty}: {err}") from None
    kp0, kd0, source = nominal_gains(args.quick)
    wall = time.perf_counter()
    with sweep_executor(args.scheduler, args.workers) as (executor, info):
        spec = SweepSpec(step(STEP_RAD), T_FINAL, threads=info["threads_per_task"])
        nominal = monte_carlo(params, kp0, kd0, unc, n, spec, samples=samples, executor=executor)
        draws = critical_draws(pool, kp0, kd0, spec, executor, cfg["critical"])
        tuned = tuner_robust(params, pool, draws, args.quick)
        robust_nlp = monte_carlo(
            params, tuned["kp"], tuned["kd"], unc, n, spec, samples=samples, executor=executor
        )
        rg, rounds = robust_gains_scenario_loop(
            scenarios.values,
            pool.values,
            spec,
            rounds=cfg["rounds"],
            kp_range=KP_RANGE,
            kd_range=KD_RANGE,
            n_grid=cfg["grid"],
            refine=cfg["refine"],
            final_error_limit_pct=FINAL_ERROR_LIMIT_PCT,
            admissible=lambda kp, kd: phase_margin(params, kp, kd) >= PM_MIN_DEG,
            executor=executor,
        )
        robust = monte_carlo(params, rg.kp, rg.kd, unc, n, spec, samples=samples, executor=executor)
    wall = time.perf_counter() - wall
    designs = [(nominal, "nominal"), (robust_nlp, "robust_nlp"), (robust, "robust_grid")]
    checks = {name: _exact_check(mc, samples, spec) for mc, name in designs}
    max_diff = {
        k: max(
            abs(c[w]["difference"][k])
            for c in checks.values()
            for w in c
            if np.isfinite(c[w]["difference"][k])
        )
        for k in ("rise_time_s", "overshoot_pct", "final_error_pct")
    }
    conv = convergence_table(
        params, kp0, kd0, spec.reference, spec.t_final, substeps=(2, 5, 10, 20)
    )
    # the three Monte Carlos and the grid search (not the tuner's certification runs)
    sims = sum(mc.n for mc, _ in designs) + rg.stats["simulations"]
    sweep_time = sum(mc.stats["wall_time_s"] for mc, _ in designs) + rg.stats["sweep_wall_time_s"]
    summary = {
        "study": STUDY,
        "quick": args.quick,
        "samples": n,
        "seed": args.seed,
        "scenario_seed": args.seed + 1000,
        "reference": spec.reference.describe(),
        "t_final_s": T_FINAL,
        "params": params.to_dict(),
        "params_table": params.table(),
        "uncertainty": unc.to_dict(),
        "uncertainty_lines": unc.describe(),
        "nominal_gains_source": source,
        "designs": {
            "nominal": _design_block(nominal, "tuned PD (nominal parameters)"),
            "robust_nlp": _design_block(
                robust_nlp, "the tuner's min-max NLP over the nominal steps and critical draws"
            ),
            "robust_grid": _design_block(
                robust, "worst-case grid search over scenarios grown from a pool"
            ),
        },
        "design_settings": {
            "step_rad": STEP_RAD,
            "phase_margin_min_deg": PM_MIN_DEG,
            "overshoot_limit_pct": OVERSHOOT_THRESHOLD_PCT,
            "final_error_limit_pct": FINAL_ERROR_LIMIT_PCT,
            "kp_range": KP_RANGE,
            "kd_range": KD_RANGE,
            "grid": cfg["grid"],
            "refine": cfg["refine"],
            "rounds": cfg["rounds"],
            "scenarios": cfg["scenarios"],
            "pool": cfg["pool"],
            "critical_draws": dict(
                zip(("overshoot", "rise_time", "final_error"), cfg["critical"], strict=True)
            ),
        },
        "robust_nlp_tuning": tuned,
        "robust_tuning": {**rg.to_dict(), "scenario_rounds": rounds, "pool_seed": args.seed + 2000},
        "exact_check": checks,
        "exact_check_max_abs_difference": max_diff,
        "batch": {"dt_s": spec.dt, "substeps": spec.substeps, "h_s": spec.dt / spec.substeps},
        "batch_convergence_vs_exact": conv,
        "executor": info,
        "throughput": {
            "counted": "the Monte Carlo of each design and the robust grid search's sweeps",
            "simulations": sims,
            "sweep_wall_time_s": sweep_time,
            "simulations_per_s": sims / sweep_time,
            "study_wall_time_s": wall,
        },
        "success": nominal.ok and robust.ok and robust_nlp.ok,
    }
    figures = {
        "histograms": _histograms(designs),
        "scatter": _scatter(designs, samples),
        "worst_cases": _worst_figure(designs, samples, spec, params),
        "robust_grid": _grid_figure(rg),
    }
    path = write_results(args.out, summary, figures, study=STUDY)
    write_report(build_report(path), path)  # from the saved folder only, as `ehopt report`
    return path, summary


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="few samples and a coarse gain grid")
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT, help=f"output folder ({DEFAULT_OUT})")
    ap.add_argument("--samples", type=int, default=None, help="Monte-Carlo samples per design")
    ap.add_argument(
        "--scheduler",
        default="processes",
        metavar="NAME|ADDRESS",
        help="threads, processes (default), dask-local, or a Dask scheduler address tcp://host:port",
    )
    ap.add_argument("--workers", type=int, default=None, help="processes / Dask workers (cores)")
    ap.add_argument("--uncertainty", default="uncertainty", help="uncertainty preset or TOML file")
    ap.add_argument("--preset", default="paper", help="nominal parameter preset or TOML file")
    ap.add_argument("--seed", type=int, default=0, help="Monte-Carlo seed (scenarios: seed + 1000)")
    args = ap.parse_args(argv)
    if args.samples is not None and args.samples < 1:
        ap.error(f"--samples {args.samples}: must be >= 1")
    if args.workers is not None and args.workers < 1:
        ap.error(f"--workers {args.workers}: must be >= 1")
    path, s = run(args)
    for name, b in s["designs"].items():
        print(
            f"{name}: Kp {b['kp']:.3g} Kd {b['kd']:.3g}: P(overshoot) "
            f"{b['probability_of_overshoot']:.3f}, worst overshoot "
            f"{b['worst_case']['overshoot_pct']['value']:.3g} %, median rise "
            f"{_fmt(b['distributions']['rise_time_s'].get('median'))} s"
        )
    print(f"{s['throughput']['simulations_per_s']:.0f} simulations/s; wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
