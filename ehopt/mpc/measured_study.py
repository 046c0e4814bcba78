"""The measured-output NMPC on the rig: its robust configuration, mismatch cases, Monte Carlo.

Part of the ``mpc_compare`` study (`ehopt.mpc.rotary.study`). The NMPC a user can
deploy reads the load angle and the motor speed through the deployable loop's
converters and noise at its own sample time, with one sample of computation
delay (`ehopt.mpc.measured`), and estimates the rest (`ehopt.mpc.estimator`).
Its bound is made to survive model mismatch by tightening the no-overshoot
rows (`robust_ocp`), sized on the mismatch cases of `mismatch_plants`:

- ``lead_time`` 20 ms (nominal NMPC: 2 Ts = 4 ms): the horizon rows keep
  ``theta_load + 20 ms * omega_load`` on the near side of the reference, a
  back-off proportional to the speed that vanishes at rest (no final error);
- ``tail_lead_time`` 20 ms: the brake tail's predicted stopping points keep
  ``20 ms * omega_load(z_N)`` from the reference (the same form for the
  terminal set);
- ``tail_model`` Tc x0.7, Kh x0.7: the terminal set brakes with the weakest
  friction and stiffness of the mismatch cases (the leakage, the parameter
  that moves most, is estimated instead: `ehopt.mpc.estimator`).

Without them the measured-output NMPC overshoots by 0.5-1 % on the nominal
plant (the estimate's noise makes the real-time iteration ride the bound
inconsistently from one sample to the next) and by 1-2 % with Tc -30 %; with
them, every case of `mismatch_plants` stays below 0.1 % (the study records
the numbers). The price is paid in rise time (the study reports it against
the full-state NMPC and the time-optimal limit).

The Monte Carlo draws the plant from the uncertainty preset
(`ehopt.model.uncertainty`), runs the step up and the step down of each draw
with the measured-output NMPC (the compiled C step when available) and with
the deployable sampled PD (`ehopt.sim.sampled.simulate_sampled`), each with the
noise realisation of its draw (`noise_realisation(implementation, n, draw)`:
the same stream for both), and reports the probability that the overshoot
exceeds 0.1 % with its exact (Clopper-Pearson) 95 % upper bound.
"""

from __future__ import annotations

import concurrent.futures
import functools
import math
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from ehopt.model import references
from ehopt.model.families.rotary_params import Params as RotaryParams
from ehopt.model.implementation import Implementation
from ehopt.model.paramset import ParamSet as Params
from ehopt.model.presets import family_of
from ehopt.model.uncertainty import Uncertainty, clopper_pearson_upper
from ehopt.mpc.config import OCPConfig
from ehopt.mpc.controller import MPCConfig, run_closed_loop
from ehopt.mpc.estimator import EstimatorConfig
from ehopt.mpc.measured import MeasuredNMPC, output_converter, rig_sensor
from ehopt.sim.plant import SampledPlant
from ehopt.sim.sampled import noise_realisation, simulate_sampled

__all__ = [
    "OVERSHOOT_LIMIT_PCT",
    "ROBUST",
    "SampledPDDesign",
    "clopper_pearson_upper",
    "mismatch_plants",
    "monte_carlo",
    "python_measured_factory",
    "robust_ocp",
    "run_measured",
    "run_pd_sampled",
]

OVERSHOOT_LIMIT_PCT = 0.1
ROBUST = {"lead_time": 0.02, "tail_lead_time": 0.02, "tail_model": (("Tc", 0.7), ("Kh", 0.7))}
PCT_MISMATCH = {
    f"{n}{'+' if f > 1 else '-'}30%": (n, f) for n in ("Le", "Tc", "Kh") for f in (0.7, 1.3)
}
STEPS = {"step_up": 1.0, "step_down": -0.65}


def robust_ocp(dt: float, horizon: int) -> OCPConfig:
    """The measured-output NMPC's OCP: the nominal one with the tightening `ROBUST`."""
    return OCPConfig(dt=dt, horizon=horizon, **ROBUST)


@dataclass(frozen=True)
class SampledPDDesign:
    """The deployable PD: gains, the controller as built, where they come from."""

    kp: float
    kd: float
    implementation: Implementation
    source: str


def mismatch_plants(
    params: Params, uncertainty: Uncertainty, cases: dict | None = None
) -> dict[str, tuple[Params, str]]:
    """Plants off the model: ``cases`` (``{case: (parameter, factor)}``; default the rotary
    servo's Le, Tc, Kh at +-30 %) and the hot- and cold-oil ends.

    The oil ends are the uncertainty preset's temperature laws at the ends of its
    temperature range, every other spread at its nominal value
    (`Uncertainty.at_temperature`). Returns ``{case: (plant params, description)}``.
    """
    out = {}
    for case, (name, factor) in (PCT_MISMATCH if cases is None else cases).items():
        out[case] = (params.with_(**{name: factor * getattr(params, name)}), f"{name} x{factor}")
    for case, temp in uncertainty.temperature_ends().items():
        plant = uncertainty.at_temperature(params, temp)
        moved = ", ".join(
            f"{n} x{getattr(plant, n) / getattr(params, n):.3g}"
            for n in type(params).names()
            if getattr(plant, n) != getattr(params, n)
        )
        out[case] = (plant, f"oil at {temp:g} degC: {moved}")
    return out


def _step_row(metrics: dict) -> dict:
    return {k: metrics.get(k) for k in ("rise_time_s", "overshoot_pct", "final_error_pct", "iae")}


def run_measured(
    controller,
    plant_params: Params,
    reference: references.Reference,
    t_final: float,
    implementation: Implementation,
    draw: int | None = None,
):
    """One closed loop of the measured-output NMPC on the rig's sampled, delayed, noisy loop.

    ``controller``: `MeasuredNMPC` or the compiled measured step; ``implementation``: its
    converters and noise at its sample time. Returns the `ClosedLoopResult`.
    """
    dt = implementation.sample_time_s
    n = round(t_final / dt)
    return run_closed_loop(
        controller,
        SampledPlant(plant_params, dt),
        reference,
        t_final,
        delay_samples=implementation.delay_samples,
        sensor=rig_sensor(implementation, plant_params, n, draw),
        output=output_converter(
            implementation, getattr(plant_params, family_of(plant_params).saturation)
        ),
    )


def run_pd_sampled(
    pd: SampledPDDesign,
    plant_params: Params,
    reference: references.Reference,
    t_final: float,
    draw: int | None = None,
):
    """The deployable PD on the exact plant with the noise realisation of ``draw``."""
    imp = pd.implementation
    n = math.ceil(round(t_final / imp.sample_time_s, 9))
    return simulate_sampled(
        plant_params,
        pd.kp,
        pd.kd,
        reference,
        t_final,
        imp,
        dt=imp.sample_time_s,
        noise=noise_realisation(imp, n, draw),
    )


def python_measured_factory(
    params: Params, config: MPCConfig, estimator: EstimatorConfig, problems: dict | None = None
) -> Callable:
    """``factory(reference) -> MeasuredNMPC`` (picklable, for worker processes, without
    ``problems``: the built OCPs the controllers share, `MeasuredNMPC`'s)."""
    if problems is None:
        return functools.partial(_python_measured, params, config, estimator)
    return functools.partial(_python_measured, params, config, estimator, problems=problems)


def _python_measured(params, config, estimator, reference, problems=None):
    return MeasuredNMPC(params, reference, config, estimator, problems=problems)


def _mc_chunk(args) -> list[dict]:
    """Worker: draws ``ids`` of ``values`` (rows of plant parameters) for both controllers."""
    ids, values, factory, imp, pd, t_final, *rest = args
    steps, cls = rest if rest else (STEPS, None)
    ctrls = {sc: factory(references.step(a)) for sc, a in steps.items()}
    return _mc_rows(ids, values, ctrls, imp, pd, t_final, steps, cls)


def _mc_rows(
    ids, values, ctrls: dict, imp: Implementation, pd, t_final: float, steps=None, cls=None
) -> list[dict]:
    """Draws ``ids`` with the measured-output NMPCs ``ctrls`` (one per step) and the PD;
    ``steps`` ``{name: amplitude}`` (default the rotary `STEPS`), ``cls`` the parameter
    table (default the rotary servo's)."""
    steps = STEPS if steps is None else steps
    cls = RotaryParams if cls is None else cls
    rows = []
    for i, row in zip(ids, values, strict=True):
        plant = cls(**dict(zip(cls.names(), row.tolist(), strict=True)))
        out = {"draw": int(i)}
        for sc, amp in steps.items():
            ref = references.step(amp)
            res = run_measured(ctrls[sc], plant, ref, t_final, imp, draw=int(i))
            out[f"nmpc_{sc}"] = _step_row(res.metrics["step"])
            out[f"nmpc_{sc}"]["fallbacks"] = res.fallbacks
            out[f"nmpc_{sc}"]["cpu_ms_p99"] = res.metrics["cpu_time_ms"]["p99"]
            sim = run_pd_sampled(pd, plant, ref, t_final, draw=int(i))
            out[f"pd_{sc}"] = _step_row(sim.step_metrics().to_dict())
        rows.append(out)
    return rows


def monte_carlo(
    params: Params,
    uncertainty: Uncertainty,
    n: int,
    seed: int,
    factory: Callable,
    implementation: Implementation,
    pd: SampledPDDesign,
    *,
    t_final: float = 0.4,
    workers: int = 1,
    progress=None,
    steps: dict | None = None,
) -> dict:
    """The Monte Carlo of the module docstring: ``n`` draws, both steps, both controllers.

    ``factory(reference)`` builds the measured-output NMPC (picklable with
    ``workers > 1``: the draws are split over that many processes). Returns the
    summary block (per controller and step: overshoot statistics, the probability
    of overshoot > 0.1 % with its 95 % upper bound, rise time and final error
    percentiles, the worst draws) and the per-draw rows.
    """
    start = time.perf_counter()
    full_steps = steps is not None
    steps = STEPS if steps is None else steps
    cls = type(params)
    samples = uncertainty.sample(params, n, seed)
    # several chunks per worker balance the load (each worker builds its controllers per
    # chunk); serially the controllers are built once and the chunks only pace the progress
    chunks = np.array_split(np.arange(n), workers * 4 if workers > 1 else max(1, n // 25))
    chunks = [ids for ids in chunks if len(ids)]
    rows: list[dict] = []

    def done(part: list[dict]) -> None:
        rows.extend(part)
        if progress is not None:
            progress.say(f"Monte Carlo: {len(rows)} of {n} draws")

    if workers > 1:
        extra = (steps, cls) if full_steps else ()
        jobs = [
            (ids, samples.values[ids], factory, implementation, pd, t_final, *extra)
            for ids in chunks
        ]
        with concurrent.futures.ProcessPoolExecutor(workers) as pool:
            for part in pool.map(_mc_chunk, jobs):
                done(part)
    else:
        ctrls = {sc: factory(references.step(a)) for sc, a in steps.items()}
        for ids in chunks:
            done(_mc_rows(ids, samples.values[ids], ctrls, implementation, pd, t_final, steps, cls))
    rows.sort(key=lambda r: r["draw"])
    block = {
        "draws": n,
        "seed": seed,
        "uncertainty": uncertainty.to_dict(),
        "t_final_s": t_final,
        "overshoot_limit_pct": OVERSHOOT_LIMIT_PCT,
        "noise": "draw i: noise_realisation(implementation, samples, i) for both controllers",
        "controllers": {},
        "wall_time_s": None,
        "workers": workers,
    }
    for ctrl in ("nmpc", "pd"):
        per = {}
        for sc in steps:
            per[sc] = _stats([r[f"{ctrl}_{sc}"] for r in rows], [r["draw"] for r in rows])
        either = [
            any((r[f"{ctrl}_{sc}"]["overshoot_pct"] or 0) > OVERSHOOT_LIMIT_PCT for sc in steps)
            for r in rows
        ]
        k = int(sum(either))
        per["either_step"] = {
            "violations": k,
            "probability": k / n,
            "upper_95": clopper_pearson_upper(k, n),
        }
        block["controllers"][ctrl] = per
    block["wall_time_s"] = time.perf_counter() - start
    block["draws_table"] = rows
    return block


def _pct(values, q) -> float | None:
    vals = [v for v in values if v is not None and math.isfinite(v)]
    return float(np.percentile(vals, q)) if vals else None


def _stats(rows: list[dict], draws: list[int]) -> dict:
    over = np.array([r["overshoot_pct"] if r["overshoot_pct"] is not None else 0.0 for r in rows])
    n = len(rows)
    k = int(np.sum(over > OVERSHOOT_LIMIT_PCT))
    worst = np.argsort(-over)[:5]
    rise = [r["rise_time_s"] for r in rows]
    final = [abs(r["final_error_pct"]) if r["final_error_pct"] is not None else None for r in rows]
    return {
        "violations": k,
        "probability": k / n,
        "upper_95": clopper_pearson_upper(k, n),
        "overshoot_pct": {"p50": _pct(over, 50), "p99": _pct(over, 99), "max": float(over.max())},
        "rise_time_s": {"p5": _pct(rise, 5), "p50": _pct(rise, 50), "p95": _pct(rise, 95)},
        "abs_final_error_pct": {"p50": _pct(final, 50), "p95": _pct(final, 95)},
        "not_risen": int(sum(r is None for r in rise)),
        "worst_draws": [{"draw": draws[i], "overshoot_pct": float(over[i])} for i in worst],
    }
