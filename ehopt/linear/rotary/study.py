"""The linearisation study: one call from parameters + operating point to results.

Used by ``studies/linearize.py`` and ``ehopt linearize``: trims the point,
linearises, runs the analyses and the nonlinear sine sweep, and returns the
summary, figures and ``linearization.json`` text for `ehopt.io.write_results`.
Nothing is written here, so a bad request (untrimmable point, bad gains)
fails before any file exists.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from ehopt.io import dumps
from ehopt.linear.frequency import SineSweep, closed_loop_sweep
from ehopt.linear.linearization import DEFAULT_SCALING, SCALINGS, Scaling, linearize, margins_of
from ehopt.linear.locus import root_locus_figure
from ehopt.linear.rotary.analysis import (
    gain_locus,
    hydraulics,
    linearization_record,
    step_comparison,
)
from ehopt.linear.rotary.operating_points import OperatingSpec, trim
from ehopt.linear.rotary.plots import (
    closed_loop_bode_figure,
    open_loop_bode_figure,
    pole_zero_figure,
    step_comparison_figure,
)
from ehopt.model.families.rotary_params import Params

QUICK_SWEEP = {"amplitudes": (0.01, 1.0), "frequencies": (0.5, 3.0, 20.0), "periods": 2}
FULL_SWEEP = {
    "amplitudes": (0.005, 0.01, 0.03, 0.1, 1.0),
    "frequencies": tuple(float(f) for f in np.round(np.geomspace(0.2, 40.0, 14), 4)),
    "periods": 3,
}
BODE_W = np.geomspace(0.1, 3e4, 500)  # open loop: up to the phase crossover and beyond
BODE_W_CLOSED = np.geomspace(0.5, 2e3, 400)  # closed loop: where the sweep is


@dataclass(frozen=True)
class StudyOutput:
    """What `run` hands to `write_results`: summary dict, figures, extra files."""

    summary: dict
    figures: dict
    files: dict


def _check_gains(kp: float, kd: float) -> None:
    for name, g in (("kp", kp), ("kd", kd)):
        if (
            isinstance(g, bool)
            or not isinstance(g, (int, float, np.number))
            or not math.isfinite(g)
        ):
            raise ValueError(f"{name} = {g!r} must be a finite number")
    if kp <= 0:
        raise ValueError(f"kp = {kp} must be > 0 (the closed loop needs position feedback)")
    if kd < 0:
        raise ValueError(f"kd = {kd} must be >= 0")


def _gains(mark: float) -> np.ndarray:
    return np.unique(np.concatenate([[0.0], np.geomspace(1e-2, 1e2, 400), [mark]]))


def scaling_check(params: Params, op, kp: float, kd: float) -> dict:
    """Poles and margins under every built-in scaling; max relative spread (should be ~1e-12)."""
    rows = {}
    for name, sc in SCALINGS.items():
        plant = linearize(params, op, sc)
        m = margins_of(plant, kp, kd)
        poles = np.sort_complex(np.linalg.eigvals(plant.A))
        rows[name] = {"poles": poles, "margins": m}
    ref = rows[DEFAULT_SCALING.name]
    spread = 0.0
    for row in rows.values():
        scale = np.maximum(np.abs(ref["poles"]), 1.0)
        spread = max(spread, float(np.max(np.abs(row["poles"] - ref["poles"]) / scale)))
        for k in ("gain_margin", "phase_margin_deg", "gain_crossover_rad_s", "bandwidth_rad_s"):
            a, b = getattr(row["margins"], k), getattr(ref["margins"], k)
            if math.isfinite(a) and math.isfinite(b):
                spread = max(spread, abs(a - b) / max(abs(b), 1e-300))
    return {"scalings": list(rows), "max_relative_difference": spread}


def run(
    params: Params,
    spec: OperatingSpec | None = None,
    kp: float = 3.0,
    kd: float = 3.0,
    *,
    quick: bool = False,
    sweep: bool = True,
    amplitudes: Sequence[float] | None = None,
    frequencies: Sequence[float] | None = None,
    scaling: Scaling = DEFAULT_SCALING,
    extra_points: Sequence[OperatingSpec] = (),
) -> StudyOutput:
    """Linearise at ``spec`` and analyse; see the module doc.

    Parameters
    ----------
    params : plant parameters
    spec : operating point (None: at rest, valve at null, no load)
    kp, kd : controller gains for closed loops, margins and the sweep
    quick : small sweep (few amplitudes and frequencies), short simulations
    sweep : run the nonlinear sine sweep
    amplitudes, frequencies : override the sweep grid [rad], [Hz]
    scaling : state units of the linear model
    extra_points : further operating points tabulated in the summary
        (regime, poles, hydraulics, margins)

    Raises
    ------
    TrimError (untrimmable point), ValueError (bad gains or sweep grid),
    SimulationError (a simulation failed) -- always before anything is written.
    """
    _check_gains(kp, kd)
    grid = dict(QUICK_SWEEP if quick else FULL_SWEEP)
    if amplitudes is not None:
        grid["amplitudes"] = tuple(amplitudes)
    if frequencies is not None:
        grid["frequencies"] = tuple(frequencies)
    op = trim(params, spec)
    others = [trim(params, s) for s in extra_points]  # fail early on any bad point
    plant = linearize(params, op, scaling)
    record = linearization_record(plant, kp, kd)
    margins = margins_of(plant, kp, kd)
    hyd = hydraulics(plant)
    loci = {
        "kp": gain_locus(plant, "kp", kd, _gains(kp)),
        "kd": gain_locus(plant, "kd", kp, _gains(kd)),
    }
    comparisons, labels = [], []
    t_step = 0.3 if quick else 0.6
    skipped = None
    if op.t_load != 0.0:
        skipped = "the exact simulator has no load-torque input (t_load != 0 at this point)"
    elif op.regime.valve in ("saturated", "saturation edge"):
        skipped = "the amplifier is saturated at this point: a small step has no linear response"
    else:
        comparisons.append(step_comparison(params, kp, kd, 0.01, t_step, op))
        labels.append(f"{op.spec.name}, Tc = {params.Tc:g} N m")
    rest = OperatingSpec(name="rest")
    comparisons.append(step_comparison(params.with_(Tc=0.0), kp, kd, 0.01, t_step, rest))
    labels.append("rest, Tc = 0")
    sw: SineSweep | None = None
    if sweep:
        sw = closed_loop_sweep(
            params, kp, kd, grid["amplitudes"], grid["frequencies"], periods=grid["periods"]
        )
    figures = {
        "bode_open_loop": open_loop_bode_figure(plant, margins, BODE_W),
        "bode_closed_loop": closed_loop_bode_figure(plant, kp, kd, BODE_W_CLOSED, sw),
        "root_locus_kp": root_locus_figure(loci["kp"], kp),
        "root_locus_kd": root_locus_figure(loci["kd"], kd),
        "pole_zero": pole_zero_figure(plant, kp, kd),
        "step_linear_vs_exact": step_comparison_figure(comparisons, labels),
    }
    summary = {
        "study": "linearize",
        "success": True,
        "quick": quick,
        "params": params.to_dict(),
        "kp": kp,
        "kd": kd,
        "operating_point": record["operating_point"],
        "regime": record["regime"],
        "linearization_notes": record["linearization_notes"],
        "scaling": scaling.name,
        "poles_rad_s": record["poles_rad_s"],
        "zeros_u_to_theta_load": record["zeros_u_to_theta_load"],
        "omega_h_rad_s": hyd.omega_h_rad_s,
        "delta_h": hyd.delta_h,
        "hydraulics": hyd,
        "theory_check": _theory_check(params, hyd),
        "scaling_check": scaling_check(params, op, kp, kd),
        "margins": margins,
        "root_locus": {
            k: {
                "vary": v.vary,
                "fixed": v.fixed,
                "gain_range": [float(v.gains[0]), float(v.gains[-1])],
                "n_gains": int(v.gains.size),
                "first_unstable_gain": _first_unstable(v),
            }
            for k, v in loci.items()
        },
        "step_comparison_at_point_skipped": skipped,
        "sine_sweep_about": "rest (x0 = 0, reference A*sin(2*pi*f*t) from t = 0)",
        "step_comparisons": [
            dict(c.to_dict(), label=lab) for c, lab in zip(comparisons, labels, strict=True)
        ],
        "sine_sweep": sw,
        "other_operating_points": [_point_row(params, o, kp, kd, scaling) for o in others],
        "figures": [f"{k}.png" for k in figures],
        "files": ["linearization.json"],
    }
    return StudyOutput(summary, figures, {"linearization.json": dumps(record)})


def _theory_check(params: Params, hyd) -> dict:
    """Jacobian-derived quadratic vs Merritt's closed forms (relative errors)."""
    a0_theory = hyd.omega_h_rad_s**2 * (1 + params.B * hyd.kce_m3_s_pa / params.Vm**2)
    a1_theory = 2 * hyd.delta_h * hyd.omega_h_rad_s
    return {
        "a0_jacobian": hyd.a0_rad2_s2,
        "a0_merritt": a0_theory,
        "a0_rel_error": abs(hyd.a0_rad2_s2 - a0_theory) / a0_theory,
        "a1_jacobian": hyd.a1_rad_s,
        "a1_merritt": a1_theory,
        "a1_rel_error": abs(hyd.a1_rad_s - a1_theory) / a1_theory,
    }


def _first_unstable(locus) -> float | None:
    bad = np.flatnonzero(np.max(locus.loci.real, axis=1) > 0)
    return float(locus.gains[bad[0]]) if bad.size else None


def _point_row(params: Params, op, kp: float, kd: float, scaling: Scaling) -> dict:
    plant = linearize(params, op, scaling)
    hyd = hydraulics(plant)
    m = margins_of(plant, kp, kd)
    return {
        "operating_point": op.to_dict(),
        "regime": op.regime.describe(),
        "linearization_notes": list(plant.kinks),
        "poles_rad_s": [[float(p.real), float(p.imag)] for p in np.sort_complex(plant.sys.poles())],
        "omega_h_rad_s": hyd.omega_h_rad_s,
        "delta_h": hyd.delta_h,
        "mechanical_pole_rad_s": hyd.mechanical_pole_rad_s,
        "kq_m3_s_v": hyd.kq_m3_s_v,
        "kc_m3_s_pa": hyd.kc_m3_s_pa,
        "margins": m,
    }
