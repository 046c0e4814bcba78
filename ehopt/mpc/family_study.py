"""The NMPC comparison of a servo family's step responses, from a study file.

``python studies/mpc_compare.py --study studies/mpc_compare_cylinder.toml`` runs it
(the rotary servo's own ``mpc_compare``, with its sine and ramp and compiled C steps,
is `ehopt.mpc.rotary.study`). For each step of the study file (amplitudes relative to the
family's reference origin) on the exact plant:

- ``nmpc_full``: the real-time-iteration NMPC (`ehopt.mpc.controller.NMPC`) on the
  full, noise-free state with no delay: the ideal the measured-output NMPC pays against;
- ``nmpc_measured``: the NMPC a rig runs (`ehopt.mpc.measured.MeasuredNMPC`): it reads
  the family's sensors (`MPCSpec.sensors`; the cylinder: piston position and both
  chamber pressures) through the implementation's converters and noise at its sample
  time, with one sample of computation delay compensated, estimates the rest with the
  EKF of `ehopt.mpc.estimator` (state and the family's estimated parameter) and keeps
  the no-overshoot bound tightened (``[measured]``: lead times, a weaker-braking tail
  model);
- ``pd_deployable``: the tuning study's deployable sampled PD (`ehopt.sim.sampled`);
- ``time_optimal``: the minimum 10-90 % rise time (`ehopt.limit.dispatch.rise_limit`).

Then the plant off nominal (each ``[mismatch]`` parameter at ``1 -+ factor``, and
the warm- and cold-oil ends of the family's uncertainty preset) with the models kept
nominal, and a Monte Carlo over the uncertainty preset of the measured-output NMPC
beside the deployable PD (`ehopt.mpc.measured_study.monte_carlo`). The computation
times are recorded (the Python RTI; ``on_deadline = "count"``: not acted on).

The summary states the goals (``[goals]``: overshoot at most 0.1 % on every case,
rise within 1.10x the limit nominally) and whether each is met, with the numbers.
"""

from __future__ import annotations

import json
import math
import time
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ehopt.limit.dispatch import rise_limit
from ehopt.model import references
from ehopt.model.family import Smoothing
from ehopt.model.implementation import default_implementation, implementation_from_mapping
from ehopt.model.presets import family_of, load_preset
from ehopt.model.uncertainty import default_uncertainty
from ehopt.mpc.config import OCPConfig, Weights
from ehopt.mpc.controller import NMPC, MPCConfig, run_closed_loop
from ehopt.mpc.measured import estimator_config, rig_implementation
from ehopt.mpc.measured_study import (
    OVERSHOOT_LIMIT_PCT,
    SampledPDDesign,
    mismatch_plants,
    monte_carlo,
    python_measured_factory,
    run_measured,
    run_pd_sampled,
)
from ehopt.sim.plant import SampledPlant

__all__ = ["FamilyStudy", "StudyError", "load_study", "run_study"]

SECTIONS = {
    "study": {"name", "description", "preset", "pd_study", "pd_design", "t_final"},
    "steps": None,  # free names
    "mismatch": {"parameters", "factor", "oil"},
    "nmpc": {"sample_time_s", "horizon", "qp_solver", "qp_violation_tol", "terminal_scale",
             "bound_unit", "tail_time", "tail_steps", "weights", "smoothing_speed"},
    "measured": {"delay_samples", "lead_time", "tail_lead_time", "tail_model"},
    "estimator": {"process_sigma", "initial_sigma", "leak_range"},
    "monte_carlo": {"draws", "seed", "quick_draws", "t_final"},
    "goals": {"overshoot_pct", "rise_ratio"},
}  # fmt: skip
CONTROLLERS = ("nmpc_full", "nmpc_measured", "pd_deployable")
ROW_KEYS = ("rise_time_s", "overshoot_pct", "final_error_pct", "settling_time_s", "iae")


class StudyError(ValueError):
    """A study file's value is invalid; the message names the file and the key."""


@dataclass(frozen=True)
class FamilyStudy:
    """A parsed study file (see the module docstring); ``raw`` the TOML as read."""

    path: Path
    raw: dict

    def get(self, section: str, key: str, default: Any = None) -> Any:
        return self.raw.get(section, {}).get(key, default)

    @property
    def name(self) -> str:
        return str(self.raw["study"]["name"])

    @property
    def steps(self) -> dict[str, float]:
        return {k: float(v) for k, v in self.raw["steps"].items()}


def _fail(path: Path, key: str, value, why: str):
    raise StudyError(f"{path}: {key} = {value!r}: {why}")


def load_study(path: str | Path) -> FamilyStudy:
    """Read and check a study file (unknown sections or keys are errors naming them)."""
    path = Path(path)
    try:
        raw = tomllib.loads(path.read_text())
    except (OSError, tomllib.TOMLDecodeError) as err:
        raise StudyError(f"{path}: cannot be read as TOML ({err})") from None
    for section, table in raw.items():
        if section not in SECTIONS:
            _fail(path, f"[{section}]", "...", f"unknown section; known: {', '.join(SECTIONS)}")
        allowed = SECTIONS[section]
        if allowed is not None:
            unknown = sorted(set(table) - allowed)
            if unknown:
                _fail(path, f"[{section}].{unknown[0]}", table[unknown[0]],
                      f"unknown key; known: {', '.join(sorted(allowed))}")  # fmt: skip
    for key in ("name", "preset"):
        if not isinstance(raw.get("study", {}).get(key), str):
            _fail(path, f"[study].{key}", raw.get("study", {}).get(key), "a string is required")
    steps = raw.get("steps", {})
    if not steps:
        _fail(path, "[steps]", steps, "at least one step (name = amplitude)")
    for name, amp in steps.items():
        if not (isinstance(amp, (int, float)) and math.isfinite(amp) and amp != 0):
            _fail(path, f"[steps].{name}", amp, "a finite non-zero amplitude")
    factor = raw.get("mismatch", {}).get("factor", 0.3)
    if not (isinstance(factor, (int, float)) and 0 < factor < 1):
        _fail(path, "[mismatch].factor", factor, "a number in (0, 1)")
    return FamilyStudy(path, raw)


def ocp_config(study: FamilyStudy, params, *, measured: bool) -> OCPConfig:
    """The NMPC's OCP from ``[nmpc]`` (and for the measured-output NMPC ``[measured]``)."""
    family = family_of(params)
    nm = study.raw.get("nmpc", {})
    smoothing = family.default_smoothing
    if "smoothing_speed" in nm:
        smoothing = Smoothing(**{**vars(smoothing), "speed": float(nm["smoothing_speed"])})
    kw = dict(
        dt=float(nm.get("sample_time_s", 2e-3)),
        horizon=int(nm.get("horizon", 20)),
        smoothing=smoothing,
        weights=Weights(**nm.get("weights", {})),
        tail_time=float(nm.get("tail_time", 0.25)),
        tail_steps=int(nm.get("tail_steps", 24)),
        bound_unit=float(nm.get("bound_unit", 1.0)),
    )
    if "terminal_scale" in nm:
        kw["terminal_scale"] = float(nm["terminal_scale"])
    if measured:
        me = study.raw.get("measured", {})
        for key in ("lead_time", "tail_lead_time"):
            if key in me:
                kw[key] = float(me[key])
        kw["tail_model"] = tuple((str(n), float(f)) for n, f in me.get("tail_model", ()))
    try:
        return OCPConfig(**kw)
    except (TypeError, ValueError) as err:
        raise StudyError(f"{study.path}: [nmpc]/[measured]: {err}") from None


def mpc_config(study: FamilyStudy, ocp: OCPConfig, pd: SampledPDDesign, delay: int) -> MPCConfig:
    nm = study.raw.get("nmpc", {})
    return MPCConfig(
        ocp=ocp,
        qp_solver=str(nm.get("qp_solver", "qpoases")),
        qp_violation_tol=float(nm.get("qp_violation_tol", 1e-6)),
        fallback_kp=pd.kp,
        fallback_kd=pd.kd,
        on_deadline="count",  # Python RTI: times recorded, not acted on (stated)
        delay_samples=delay,
    )


def deployable_pd(study: FamilyStudy, root: Path, params) -> SampledPDDesign:
    """The tuning study's design (``[study].pd_study``, ``pd_design``), read from its summary
    (its gains and its loop as built; the summary's parameters must be ``params``')."""
    folder = root / str(study.get("study", "pd_study", "results/tune_pd"))
    name = str(study.get("study", "pd_design", "deployable"))
    path = folder / "summary.json"
    try:
        summary = json.loads(path.read_text())
        entry = summary[name]
        kp, kd = float(entry["kp"]), float(entry["kd"])
        imp = implementation_from_mapping(entry["implementation"], f"{path}: {name}.implementation")
    except (OSError, ValueError, KeyError, TypeError) as err:
        raise StudyError(f"{study.path}: [study].pd_study: {path}: {name}: {err!r}") from None
    if summary.get("params") != params.to_dict():
        raise StudyError(
            f"{study.path}: [study].pd_study: {path} was tuned for other parameters than "
            f"preset {study.raw['study']['preset']!r}"
        )
    certified = {True: "certified", False: "NOT certified", None: "certification not stated"}
    prov = summary.get("provenance", {})
    rel = folder.relative_to(root) if folder.is_relative_to(root) else folder
    return SampledPDDesign(
        kp, kd, imp,
        f"the tuning study's design {name!r}, read from {rel}/summary.json "
        f"({certified[entry.get('certified')]} there; study run {prov.get('date_utc') or '?'}, "
        f"commit {prov.get('git_commit') or '?'})",
    )  # fmt: skip


def measured_loop(pd: SampledPDDesign, params, dt: float, delay: int):
    """The deployable loop's converters and noise at the NMPC's sample time and delay; its
    pressure transducers those of the family's default implementation when the design's
    loop states none (a P/PD design reads no pressure)."""
    imp = pd.implementation
    if not imp.has_pressure_sensors:
        base = default_implementation(family_of(params))
        imp = imp.with_(
            pressure_bits=base.pressure_bits,
            pressure_range_pa=base.pressure_range_pa,
            pressure_noise_rms_pa=base.pressure_noise_rms_pa,
        )
    return rig_implementation(imp, dt, delay)


def _row(metrics: dict, res=None) -> dict:
    row = {k: metrics.get(k) for k in ROW_KEYS}
    if res is not None:
        row.update(
            failures=res.failures,
            fallbacks=res.fallbacks,
            cpu_ms_p50=res.metrics["cpu_time_ms"]["p50"],
            cpu_ms_p99=res.metrics["cpu_time_ms"]["p99"],
            max_abs_u_v=float(np.max(np.abs(res.u))),
        )
    return row


def _trace(t, position, u, origin: float) -> dict:
    return {"t": np.asarray(t).tolist(), "position_rel": (np.asarray(position) - origin).tolist(),
            "u": np.asarray(u).tolist()}  # fmt: skip


def run_study(
    study: FamilyStudy, root: Path, *, quick: bool = False, workers: int = 1, progress=None,
    draws: int | None = None,
) -> tuple[dict, dict]:  # fmt: skip
    """Run the study; returns ``(summary, traces)`` (traces: the curves the figures draw)."""
    start = time.perf_counter()
    say = (lambda msg: progress.say(msg)) if progress is not None else (lambda msg: None)
    params = load_preset(study.raw["study"]["preset"])
    family = family_of(params)
    if family.mpc is None:
        raise StudyError(f"{study.path}: the {family.name} family declares no MPCSpec")
    origin = float(family.reference_origin(params))
    t_final = float(study.get("study", "t_final", 0.3))
    pd = deployable_pd(study, root, params)
    ocp_full = ocp_config(study, params, measured=False)
    ocp_meas = ocp_config(study, params, measured=True)
    delay = int(study.get("measured", "delay_samples", 1))
    cfg_full, cfg_meas = mpc_config(study, ocp_full, pd, 0), mpc_config(study, ocp_meas, pd, delay)
    imp = measured_loop(pd, params, ocp_meas.dt, delay)
    est_kw = {k: tuple(v) for k, v in study.raw.get("estimator", {}).items()}
    estimator = estimator_config(imp, params, **est_kw)
    unc = default_uncertainty(family)
    problems: dict = {}
    steps = study.steps
    if quick:
        t_final = min(t_final, 0.2)
    ctrl_full = {sc: NMPC(params, references.step(a), cfg_full, problems=problems)
                 for sc, a in steps.items()}  # fmt: skip
    factory = python_measured_factory(params, cfg_meas, estimator, problems)
    ctrl_meas = {sc: factory(references.step(a)) for sc, a in steps.items()}

    def run_case(plant, draw=None) -> tuple[dict, dict]:
        rows, traces = {}, {}
        for sc, amp in steps.items():
            ref = references.step(amp)
            full = run_closed_loop(ctrl_full[sc], SampledPlant(plant, ocp_full.dt), ref, t_final)
            meas = run_measured(ctrl_meas[sc], plant, ref, t_final, imp, draw=draw)
            sim = run_pd_sampled(pd, plant, ref, t_final, draw=draw)
            rows[sc] = {
                "nmpc_full": _row(full.metrics["step"], full),
                "nmpc_measured": _row(meas.metrics["step"], meas),
                "pd_deployable": _row(sim.step_metrics().to_dict()),
            }
            traces[sc] = {
                "nmpc_full": _trace(full.t, full.position, np.append(full.u, full.u[-1]), origin),
                "nmpc_measured": _trace(
                    meas.t, meas.position, np.append(meas.u, meas.u[-1]), origin
                ),  # fmt: skip
                "pd_deployable": _trace(sim.t, family.position_of(sim.x, plant), sim.u, origin),
            }
        return rows, traces

    say("time-optimal limits")
    limits = {}
    for sc, amp in steps.items():
        lim = rise_limit(params, amp, quick=quick)
        limits[sc] = {
            "amplitude": amp,
            "rise_time_s": float(lim.rise_time_s) if lim.success else None,
            "success": bool(lim.success),
            "status": str(lim.status),
        }
    say("nominal plant")
    nominal, traces = run_case(params)
    say("mismatch cases")
    factor = float(study.get("mismatch", "factor", 0.3))
    names = list(study.get("mismatch", "parameters", []))
    for n in names:
        if n not in type(params).names():
            raise StudyError(f"{study.path}: [mismatch].parameters: {n!r} is not a parameter")
    pct = round(100 * factor)
    cases = {f"{n}{s}{pct}%": (n, 1 + f * factor) for n in names for s, f in (("-", -1), ("+", 1))}
    plants = mismatch_plants(params, unc, cases)
    if not study.get("mismatch", "oil", True):
        plants = {k: v for k, v in plants.items() if k in cases}
    if quick:
        plants = dict(list(plants.items())[:2])
    mismatch, mismatch_traces = {}, {}
    for case, (plant, description) in plants.items():
        say(f"mismatch {case}")
        rows, tr = run_case(plant)
        mismatch[case] = {"description": description, "results": rows}
        mismatch_traces[case] = {sc: tr[sc]["nmpc_measured"] for sc in steps}
    mc_cfg = study.raw.get("monte_carlo", {})
    n_draws = draws or int(mc_cfg.get("quick_draws", 2) if quick else mc_cfg.get("draws", 500))
    say(f"Monte Carlo, {n_draws} draws")
    mc = monte_carlo(
        params, unc, n_draws, int(mc_cfg.get("seed", 2024)), factory if workers == 1 else
        python_measured_factory(params, cfg_meas, estimator), imp, pd,
        t_final=min(float(mc_cfg.get("t_final", t_final)), t_final), workers=workers,
        progress=progress, steps=steps,
    )  # fmt: skip
    summary = _summary(study, params, family, pd, imp, estimator, cfg_full, cfg_meas, limits,
                       nominal, mismatch, mc, quick, t_final)  # fmt: skip
    summary["wall_time_s"] = time.perf_counter() - start
    return summary, {"nominal": traces, "mismatch": mismatch_traces, "mc": mc}


def _ratio(a, b):
    return None if a is None or b is None or b <= 0 else a / b


def _summary(study, params, family, pd, imp, estimator, cfg_full, cfg_meas, limits, nominal,
             mismatch, mc, quick, t_final) -> dict:  # fmt: skip
    goals = study.raw.get("goals", {})
    over_goal = float(goals.get("overshoot_pct", OVERSHOOT_LIMIT_PCT))
    rise_goal = float(goals.get("rise_ratio", 1.10))
    ratios = {sc: {c: _ratio(nominal[sc][c]["rise_time_s"], limits[sc]["rise_time_s"])
                   for c in CONTROLLERS} for sc in nominal}  # fmt: skip
    worst = {}
    for sc in nominal:
        cases = {"nominal": nominal[sc]["nmpc_measured"]["overshoot_pct"] or 0.0}
        for case, block in mismatch.items():
            cases[case] = block["results"][sc]["nmpc_measured"]["overshoot_pct"] or 0.0
        name = max(cases, key=cases.get)
        worst[sc] = {"case": name, "overshoot_pct": cases[name]}
    over_ok = all(w["overshoot_pct"] <= over_goal for w in worst.values())
    rise_ok = all(r["nmpc_measured"] is not None and r["nmpc_measured"] <= rise_goal
                  for r in ratios.values())  # fmt: skip
    pos = family.position.quantity
    f, unit = pos.display_factor, pos.shown_unit
    findings = [
        f"Main NMPC: nmpc_measured (the {family.name} family's sensors "
        f"{', '.join(family.state_names[i] for i in family.mpc.sensors)}, EKF, one sample "
        "of delay compensated, tightened bound)."
    ]
    for sc, amp in study.steps.items():
        lim = limits[sc]["rise_time_s"]
        row = nominal[sc]
        findings.append(
            f"{sc} ({f * amp:+g} {unit}): rise time limit "
            + (f"{1e3 * lim:.4g} ms" if lim else "n/a (the limit's solver failed)")
            + "; "
            + ", ".join(
                f"{c} {1e3 * (row[c]['rise_time_s'] or float('nan')):.4g} ms "
                f"({_fmt(ratios[sc][c])}x, overshoot {_fmt(row[c]['overshoot_pct'])} %)"
                for c in CONTROLLERS
            )
            + "."
        )
    findings.append(
        f"Goal overshoot <= {over_goal:g} % on every mismatch case (measured NMPC): "
        + ("MET" if over_ok else "NOT MET")
        + " (worst: "
        + "; ".join(f"{sc} {w['case']} {w['overshoot_pct']:.3g} %" for sc, w in worst.items())
        + ")."
    )
    findings.append(
        f"Goal rise within {rise_goal:g}x the time-optimal limit nominally (measured NMPC): "
        + ("MET" if rise_ok else "NOT MET")
        + " ("
        + "; ".join(f"{sc} {_fmt(r['nmpc_measured'])}x" for sc, r in ratios.items())
        + ")."
    )
    mcn = mc["controllers"]["nmpc"]["either_step"]
    mcp = mc["controllers"]["pd"]["either_step"]
    findings.append(
        f"Monte Carlo ({mc['draws']} draws): P(overshoot > {OVERSHOOT_LIMIT_PCT:g} %) measured "
        f"NMPC {100 * mcn['probability']:.3g} % (95 % bound {100 * mcn['upper_95']:.3g} %), "
        f"deployable PD {100 * mcp['probability']:.3g} % "
        f"(95 % bound {100 * mcp['upper_95']:.3g} %)."
    )
    return {
        "study": {"name": study.name, "description": study.get("study", "description", ""),
                  "source": str(study.path.name), "preset": study.raw["study"]["preset"]},
        "family": family.name,
        "family_title": family.title,
        "quick": quick,
        "t_final_s": t_final,
        "params": params.to_dict(),
        "params_table": params.table(),
        "steps": study.steps,
        "pd": {"kp": pd.kp, "kd": pd.kd, "source": pd.source,
               "implementation": pd.implementation.to_dict()},
        "mpc_config": _config_block(cfg_full, family),
        "measured": {
            "config": _config_block(cfg_meas, family),
            "loop": imp.to_dict(),
            "loop_description": imp.describe(family) + (
                f"; pressures {imp.pressure_bits}-bit over +-{imp.pressure_range_pa / 1e5:g} "
                f"bar, noise {imp.pressure_noise_rms_pa / 1e5:g} bar rms"
                if imp.has_pressure_sensors else ""),
            "sensors": [family.state_names[i] for i in family.mpc.sensors],
            "estimator": {"output_sigma": estimator.sigmas(),
                          "process_sigma": list(estimator.process_sigma),
                          "initial_sigma": list(estimator.initial_sigma),
                          "leak_range": list(estimator.leak_range),
                          "disturbance": list(family.mpc.disturbance)},
        },
        "time_optimal": limits,
        "results": {"nominal": nominal},
        "rise_time_over_time_optimal": ratios,
        "mismatch_cases": mismatch,
        "goals": {
            "overshoot_pct": over_goal, "rise_ratio": rise_goal,
            "overshoot_met": over_ok, "rise_met": rise_ok, "worst_overshoot": worst,
        },
        "monte_carlo": mc,
        "findings": findings,
    }  # fmt: skip


def _fmt(v, spec=".3g") -> str:
    return "n/a" if v is None else format(v, spec)


def _config_block(cfg: MPCConfig, family) -> dict:
    o = cfg.ocp
    return {
        "dt_s": o.dt, "horizon": o.horizon, "horizon_s": o.dt * o.horizon,
        "integrator": o.integrator, "substeps": o.n_substeps, "qp_solver": cfg.qp_solver,
        "qp_violation_tol": cfg.qp_violation_tol, "weights": vars(o.weights),
        "smoothing": vars(o.smoothing), "tail_time_s": o.tail_time, "tail_steps": o.tail_steps,
        "tail_model": [list(t) for t in o.tail_model], "lead_time_s": o.lead,
        "tail_lead_time_s": o.tail_lead_time, "terminal_scale": o.terminal_scale,
        "bound_unit": o.bound_unit, "delay_samples": cfg.delay_samples,
        "fallback_kp": cfg.fallback_kp, "fallback_kd": cfg.fallback_kd,
        "on_deadline": cfg.on_deadline, "family": family.name,
    }  # fmt: skip
