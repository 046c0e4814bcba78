"""Robustness of the tuned PD under parameter uncertainty (Monte Carlo) and robust tuning.

Any servo family: the rotary servo by default (its 1 rad step, 2 s, the tuner's default
study), or the family of a tuning study given as ``study`` (its preset, its first
scenario's step and horizon, its tolerances, margins and gain box, and the uncertainty
its deployable design is certified over; the cylinder: ``studies/tune_pd_cylinder.toml``
with the designs of ``results/tune_pd_cylinder``).

Thousands of closed-loop step responses of the EXACT model (stiction,
hard saturation, deadband) with parameters drawn from the uncertainty TOML
(rotary: oil temperature 20-60 degC moving the bulk modulus, leakage and viscous
friction; Coulomb friction, supply pressure, deadband; cylinder: mass, friction,
leakage, bulk modulus, air content, oil temperature, supply), simulated in batches
by `ehopt.sim.batch` (CasADi ``map`` over the cores) and spread over a
`concurrent.futures` executor: processes (default), this process's threads,
a local Dask cluster or a Dask scheduler (``--scheduler tcp://host:8786``).

1. Nominal design: the tuned PD gains of a saved ``tune_pd`` summary
   (``pd.kp``, ``pd.kd``) when given, else the tuning study (the tuner's default
   study for the rotary servo) run here (recorded as such).
2. Robust designs, from draws of other seeds than the Monte Carlo: the
   project's tuner (`ehopt.tuning.study`, min-max NLP) on the nominal steps plus
   the pool draws where the nominal gains do worst; and a worst-case grid
   search over a scenario set grown from the pool's violators
   (`ehopt.tuning.robust_grid.robust_gains_scenario_loop`), no overshoot and |final error|
   <= 1 % in every scenario.
3. Both designs under the same Monte-Carlo samples (common random numbers,
   not the design scenarios): distributions of rise time, overshoot and final
   error, the probability of overshoot, the worst cases, re-simulated on the
   event-driven exact simulator as a check of the batch scheme.

`run` returns the summary and figures; ``studies/robustness.py`` writes them
and the report built from the saved folder (``results/robustness``).
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ehopt.linear.loop import rest_margins
from ehopt.model.presets import family_of, load_preset
from ehopt.model.references import step
from ehopt.model.uncertainty import (
    Uncertainty,
    UncertaintyError,
    load_uncertainty,
    uncertainty_preset,
)
from ehopt.progress import Progress
from ehopt.sim.batch import convergence_table
from ehopt.sim.closed_loop import simulate
from ehopt.sim.sweep import (
    OVERSHOOT_THRESHOLD_PCT,
    SweepSpec,
    family_spec,
    monte_carlo,
    run_sweep,
    sweep_executor,
)
from ehopt.tuning.robust_grid import robust_gains_scenario_loop
from ehopt.tuning.study import run as tune_run
from ehopt.tuning.study_file import ScenarioSpec, Study, default_study
from ehopt.uq.plots import grid_figure, histogram_figure, scatter_figure, worst_case_figure

__all__ = ["STUDY", "StudyInputError", "StudyOutput", "run"]

STUDY = "robustness"
STEP_RAD, T_FINAL = 1.0, 2.0  # the rotary default's step [rad] and record [s]
# The grid search box (log-spaced) is the tuning study's gain box from its kp_max, kd_max
# divided by these down to them (the rotary default study: Kp 0.5-100, Kd 0.2-100); the
# final-error limit and the phase-margin constraint (nominal point) are the study's.
KP_RANGE_RATIO, KD_RANGE_RATIO = 200.0, 500.0  # kp_max / low, kd_max / low


class StudyInputError(ValueError):
    """A study input (uncertainty file, saved tune summary) is unusable."""


@dataclass(frozen=True)
class StudyOutput:
    """What `run` hands to `ehopt.io.write_results`: the summary and the figures."""

    summary: dict
    figures: dict


def phase_margin(params, kp: float, kd: float) -> float:
    """Nominal phase margin [deg] of the loop at rest broken at the valve input
    (`ehopt.linear.loop.rest_margins`, any family); -inf if unstable."""
    m = rest_margins(params, kp, kd, bandwidth=False)
    pm = m["phase_margin_deg"]
    return pm if m["stable"] and math.isfinite(pm) else -math.inf


@dataclass(frozen=True)
class Setting:
    """What the study takes from its tuning study: the base study, the Monte-Carlo step.

    Attributes
    ----------
    base : the tuning study (the tuner's default study for the rotary default run)
    study : the tuning study given, or None (the rotary default run)
    amplitude : step of the Monte Carlo and the design draws [the family's position unit]
    t_final : Monte-Carlo record length [s]
    draw_t_final : record length of the robust NLP's draw scenarios [s]
    """

    base: Study
    study: Study | None
    amplitude: float
    t_final: float
    draw_t_final: float

    @classmethod
    def of(cls, study: Study | None) -> Setting:
        if study is None:
            return cls(default_study(), None, STEP_RAD, T_FINAL, 1.0)
        first = study.scenario_specs[0]
        return cls(study, study, first.amplitude, first.t_final, first.t_final)

    @property
    def kp_range(self) -> tuple[float, float]:
        kp_max = self.base.options.kp_max
        return (kp_max / KP_RANGE_RATIO, kp_max)

    @property
    def kd_range(self) -> tuple[float, float]:
        kd_max = self.base.options.kd_max
        return (kd_max / KD_RANGE_RATIO, kd_max)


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


def _tune(specs, quick: bool, name: str, base: Study | None = None):
    """Run the project's tuner (`ehopt.tuning.study`) on these scenarios, PD design only.

    ``base``: the tuning study (None: the tuner's default study). ``quick``, or a ``base``
    given: the analog PD design and its certification on the exact plant only, without
    the study's deployable (sampled-loop) design, which this study does not use (it runs
    the analog gains); the rotary default's full run keeps the tuner's whole default study.
    """
    study = dataclasses.replace(
        default_study() if base is None else base,
        name=name,
        scenario_specs=tuple(specs),
        p_only=False,
        time_optimal=False,
        landscape=False,
    )
    if quick or base is not None:
        study = dataclasses.replace(study, deployable=None)
    out = tune_run(study, quick=quick)
    return float(out.summary["pd"]["kp"]), float(out.summary["pd"]["kd"]), out


def nominal_gains(
    quick: bool,
    tune_summary: Path | None,
    shown_as: str | None = None,
    study: Study | None = None,
) -> tuple[float, float, str]:
    """The tuned PD gains: a saved tune_pd summary if given and present, else tuned here.

    ``shown_as`` is how the source is recorded (default: the summary's path); ``study``
    the tuning study run here without one (None: the tuner's default study).
    """
    if tune_summary is not None and tune_summary.is_file():
        try:
            pd = json.loads(tune_summary.read_text())["pd"]
            return float(pd["kp"]), float(pd["kd"]), shown_as or str(tune_summary)
        except (KeyError, TypeError, ValueError, json.JSONDecodeError) as err:
            raise StudyInputError(f"{tune_summary}: no usable pd.kp / pd.kd ({err})") from None

    base = default_study() if study is None else study
    kp, kd, out = _tune(base.scenario_specs, quick, base.name, study)
    verdict = "certified on the exact model" if out.passed else f"NOT certified: {out.message}"
    if study is None:
        return (
            kp,
            kd,
            (
                "tuned by ehopt.tuning.study's default study (steps up 1 rad, down 0.65 rad; "
                f"no saved results/tune_pd), {verdict}"
            ),
        )
    return kp, kd, f"tuned here by the study {study.source} (no saved summary), {verdict}"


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


def tuner_robust(params, pool, draws, quick: bool, setting: Setting | None = None) -> dict:
    """Robust gains from the tuner: min-max over the nominal steps and critical draws."""
    setting = setting or Setting.of(None)
    specs = list(setting.base.scenario_specs)
    for i in draws:
        changes = {n: float(pool.column(n)[i]) for n in pool.varied}
        specs.append(ScenarioSpec(f"draw_{i}", setting.amplitude, setting.draw_t_final, changes))
    kp, kd, out = _tune(specs, quick, f"{setting.base.name}_robust", setting.study)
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


def run(
    *,
    quick: bool = False,
    samples: int | None = None,
    scheduler: str = "processes",
    workers: int | None = None,
    uncertainty: str | Uncertainty | None = None,
    preset: str = "paper",
    seed: int = 0,
    tune_summary: Path | None = None,
    tune_summary_shown_as: str | None = None,
    study: Study | None = None,
    progress: Progress | None = None,
) -> StudyOutput:
    """Run the study (nothing is written here).

    Parameters
    ----------
    quick : few samples and a coarse gain grid
    samples : Monte-Carlo draws per design (default: 4000, quick 200)
    scheduler, workers : where the batches run (`ehopt.sim.sweep.sweep_executor`)
    uncertainty : the distributions (a name, a TOML path or an `Uncertainty`; default: the
        study's deployable uncertainty when ``study`` has one, else the family's shipped
        preset, `ehopt.model.uncertainty.uncertainty_preset`)
    preset : the nominal parameters (name or TOML) without ``study`` (with it: its base)
    seed : Monte-Carlo seed (scenarios: seed + 1000, pool: seed + 2000)
    tune_summary : a saved ``tune_pd`` summary.json with the nominal design (else tuned here)
    tune_summary_shown_as : how that source is recorded in the summary
    study : a tuning study (`ehopt.tuning.study_file.load_study`) of any family: its
        preset, first scenario (the Monte-Carlo step), tolerances, margins and gain box
        (None: the rotary default, the tuner's default study with a 1 rad step over 2 s)
    progress : progress lines (default: none)

    Raises
    ------
    StudyInputError : bad uncertainty file or unusable tune summary
    """
    progress = progress or Progress.off()
    cfg = QUICK if quick else FULL
    n = samples or cfg["samples"]
    setting = Setting.of(study)
    opts = setting.base.options
    params = load_preset(preset) if study is None else study.base
    family = family_of(params)
    if uncertainty is None:
        has = study is not None and study.deployable is not None
        uncertainty = study.deployable.uncertainty if has else uncertainty_preset(family)
    try:
        unc = uncertainty if isinstance(uncertainty, Uncertainty) else load_uncertainty(uncertainty)
        if unc.params_type is not type(params):
            raise UncertaintyError(
                f"its parameters are the {unc.params_type.family.name} family's, the plant is "
                f"a {family.name} one"
            )
        draws_mc = unc.sample(params, n, seed=seed)
        scenarios = unc.sample(params, cfg["scenarios"], seed=seed + 1000)
        pool = unc.sample(params, cfg["pool"], seed=seed + 2000)
    except UncertaintyError as err:
        shown = uncertainty.origin if isinstance(uncertainty, Uncertainty) else uncertainty
        raise StudyInputError(f"uncertainty {shown}: {err}") from None
    progress.say("nominal design")
    kp0, kd0, source = nominal_gains(quick, tune_summary, tune_summary_shown_as, study)
    pm_min = opts.phase_margin_deg
    wall = time.perf_counter()
    with sweep_executor(scheduler, workers) as (executor, info):
        # the sweeps of the plant's family (the rotary default: as None meant before)
        reference = step(setting.amplitude)
        spec = SweepSpec(reference, setting.t_final, threads=info["threads_per_task"])
        spec = family_spec(spec, params)
        mc = functools.partial(
            monte_carlo,
            params,
            uncertainty=unc,
            n_samples=n,
            spec=spec,
            samples=draws_mc,
            executor=executor,
        )
        nominal = mc(kp0, kd0, progress=progress.child("nominal"))
        draws = critical_draws(pool, kp0, kd0, spec, executor, cfg["critical"])
        progress.say(f"robust NLP over the nominal steps and {len(draws)} critical draws")
        tuned = tuner_robust(params, pool, draws, quick, setting)
        robust_nlp = mc(tuned["kp"], tuned["kd"], progress=progress.child("robust_nlp"))
        progress.say("robust grid search")
        rg, rounds = robust_gains_scenario_loop(
            scenarios.values,
            pool.values,
            spec,
            rounds=cfg["rounds"],
            kp_range=setting.kp_range,
            kd_range=setting.kd_range,
            n_grid=cfg["grid"],
            refine=cfg["refine"],
            final_error_limit_pct=opts.final_error_pct,
            admissible=lambda kp, kd: phase_margin(params, kp, kd) >= pm_min,
            executor=executor,
        )
        robust = mc(rg.kp, rg.kd, progress=progress.child("robust_grid"))
    wall = time.perf_counter() - wall
    designs = [(nominal, "nominal"), (robust_nlp, "robust_nlp"), (robust, "robust_grid")]
    progress.say("worst cases re-simulated on the exact simulator")
    checks = {name: _exact_check(d, draws_mc, spec) for d, name in designs}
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
    sims = sum(d.n for d, _ in designs) + rg.stats["simulations"]
    sweep_time = sum(d.stats["wall_time_s"] for d, _ in designs) + rg.stats["sweep_wall_time_s"]
    summary = {
        "study": STUDY,
        "quick": quick,
        "samples": n,
        "seed": seed,
        "scenario_seed": seed + 1000,
        "reference": spec.reference.describe(family.position.quantity.unit),
        "t_final_s": setting.t_final,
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
            f"step_{family.position.quantity.unit}": setting.amplitude,
            "phase_margin_min_deg": pm_min,
            "overshoot_limit_pct": OVERSHOOT_THRESHOLD_PCT,
            "final_error_limit_pct": opts.final_error_pct,
            "kp_range": setting.kp_range,
            "kd_range": setting.kd_range,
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
        "robust_tuning": {**rg.to_dict(), "scenario_rounds": rounds, "pool_seed": seed + 2000},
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
    if study is not None:  # the rotary default's summary has no such key
        summary["tune_study"] = {
            "name": study.name,
            "source": study.source,
            "preset": study.preset,
            "family": family.name,
            "monte_carlo_scenario": study.scenario_specs[0].name,
        }
    figures = {
        "histograms": histogram_figure(designs),
        "scatter": scatter_figure(designs, draws_mc),
        "worst_cases": worst_case_figure(designs, draws_mc, spec, params, setting.amplitude),
        "robust_grid": grid_figure(rg, pm_min),
    }
    return StudyOutput(summary, figures)
