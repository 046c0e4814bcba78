"""The linearisation study of any family: every named operating point, margins, Bode, root locus.

For each of the family's operating points (`ehopt.linear.family_linear`): the trimmed
state, the open-loop poles, the hydraulic mode (omega_h, delta_h) and the margins of
the paper's PD loop at the given gains; at the chosen point also the open-loop and
closed-loop Bode diagrams and the root locus over Kp. Where the family states a closed
form of its hydraulic frequency at rest (`Family.rest_frequency`), the summary records
it beside the Jacobian's at every point at rest.
"""

from __future__ import annotations

from dataclasses import dataclass

import control as ct
import matplotlib.pyplot as plt
import numpy as np

from ehopt.linear.family_linear import family_margins, feedback, linearize_family, trim_family
from ehopt.model.paramset import ParamSet
from ehopt.model.presets import family_of

__all__ = ["FamilyLinearStudy", "run_family_study"]


@dataclass(frozen=True)
class FamilyLinearStudy:
    """``summary`` (JSON-able) and ``figures`` ({stem: Figure}) of the study."""

    summary: dict
    figures: dict


def _point_record(params: ParamSet, name: str, kp: float, kd: float) -> dict:
    op = trim_family(params, name)
    plant = linearize_family(params, op)
    wh, dh = plant.hydraulic_mode()
    m = family_margins(params, kp, kd, name)
    rec = {
        "name": name,
        "description": op.description,
        "x": op.x.tolist(),
        "u_V": op.u,
        "friction_mode": op.mode,
        "open_loop_poles_rad_s": [[p.real, p.imag] for p in plant.poles()],
        "omega_h_rad_s": wh,
        "delta_h": dh,
        "margins": m.to_dict(),
    }
    closed_form = family_of(params).rest_frequency
    if closed_form is not None and op.u == 0.0:
        pos_state = family_of(params).friction.position_state
        rec["omega_h_closed_form_rad_s"] = closed_form(params, float(op.x[pos_state]))
    return rec


def run_family_study(params: ParamSet, op: str | None, kp: float, kd: float) -> FamilyLinearStudy:
    """Linearise at every operating point of the family; figures at ``op`` (default the first)."""
    family = family_of(params)
    names = list(family.operating_points(params))
    op = names[0] if op is None else op
    if op not in names:
        raise ValueError(f"--op {op}: the {family.name} family's points are {', '.join(names)}")
    points = [_point_record(params, n, kp, kd) for n in names]
    plant = linearize_family(params, op)
    K, k_r = feedback(plant, kp, kd)
    loop = ct.ss(plant.A, plant.B, K, 0.0)
    cl = ct.ss(plant.A - plant.B @ K, plant.B * k_r, plant.C, 0.0)
    w = np.geomspace(1e-1, 1e5, 600)
    figures = {"bode_open_loop": _bode(loop, w, "open loop L(jw), broken at the valve input"),
               "bode_closed_loop": _bode(cl, w, "closed loop: reference -> position"),
               "root_locus_kp": _locus(params, op, kd, kp)}  # fmt: skip
    pos = family.position.quantity
    summary = {
        "study": "linearize_family",
        "family": family.name,
        "family_title": family.title,
        "params": params.to_dict(),
        "units": {name: params.unit(name) for name in params.names()},
        "kp": kp,
        "kd": kd,
        "operating_point": op,
        "position": {"name": pos.name, "unit": pos.unit},
        "states": [{"name": q.name, "unit": q.unit, "scale": q.scale} for q in family.states],
        "linearization": {
            "A": plant.A.tolist(),
            "B": plant.B.tolist(),
            "C": plant.C.tolist(),
            "K": K.tolist(),
            "k_r": k_r,
        },  # fmt: skip
        "points": points,
        "figures": sorted(f"{k}.png" for k in figures),
    }
    return FamilyLinearStudy(summary, figures)


def _bode(sys: ct.StateSpace, w: np.ndarray, title: str):
    resp = ct.frequency_response(sys, w)
    mag, phase = np.abs(resp.complex).ravel(), np.unwrap(np.angle(resp.complex).ravel())
    fig, (a1, a2) = plt.subplots(2, 1, sharex=True, figsize=(7, 5))
    a1.semilogx(w, 20 * np.log10(mag))
    a1.axhline(0.0, color="0.6", lw=0.8)
    a1.set_ylabel("magnitude [dB]")
    a1.set_title(title)
    a2.semilogx(w, np.degrees(phase))
    a2.axhline(-180.0, color="0.6", lw=0.8)
    a2.set_ylabel("phase [deg]")
    a2.set_xlabel("frequency [rad/s]")
    for a in (a1, a2):
        a.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    return fig


def _locus(params: ParamSet, op: str, kd: float, kp_now: float):
    plant = linearize_family(params, op)
    fig, ax = plt.subplots(figsize=(6, 5))
    kps = np.geomspace(max(kp_now, 1e-3) / 100, max(kp_now, 1e-3) * 100, 200)
    poles = np.array([np.linalg.eigvals(plant.A - plant.B @ feedback(plant, k, kd)[0])
                      for k in kps])  # fmt: skip
    for j in range(poles.shape[1]):
        ax.plot(poles[:, j].real, poles[:, j].imag, ".", ms=2, color="C0")
    now = np.linalg.eigvals(plant.A - plant.B @ feedback(plant, kp_now, kd)[0])
    ax.plot(now.real, now.imag, "x", color="C3", ms=8, label=f"Kp = {kp_now:g}")
    ax.axvline(0.0, color="0.5", lw=0.8)
    ax.set_xlabel("real [1/s]")
    ax.set_ylabel("imaginary [rad/s]")
    ax.set_title(f"root locus over Kp (Kd = {kd:g}) at {op}")
    ax.legend()
    ax.grid(True, alpha=0.3)
    fig.tight_layout()
    return fig
