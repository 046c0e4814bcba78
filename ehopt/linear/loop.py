"""The PD loop at rest, broken at the valve input, for any servo family.

Tuning and reports need the loop at the nominal point (at rest at the reference
origin, valve at null, friction on its slip side): its matrices for the phase-margin
rows of the NLPs, its margins for the summaries, its delayed phase margins for the
sample-time trade-off. This module is the one place that chooses how it is
linearised: the rotary servo keeps its own linearisation
(`ehopt.linear.linearization`, whose numbers its committed results carry); every
other family goes through the family-generic one (`ehopt.linear.family_linear`:
CasADi AD of the family's exact model on its scaled states).

The loop is ``L(s) = K (sI - A)^-1 b`` with ``K = kp ka + kd kb``: the paper's law is
linear in the gains, so ``ka``, ``kb`` are the feedback rows of unit Kp and unit Kd.

The design page asks for the loop at any of a family's named operating points
(`operating_points`, `operating_loop`): the rotary servo's are the shipped
``operating_points.toml`` linearised by its own `ehopt.linear.linearization`, every
other family's are `Family.operating_points` trimmed and linearised by
`ehopt.linear.family_linear`.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from functools import lru_cache, partial
from typing import Any

import numpy as np

from ehopt.linear import family_linear as fl
from ehopt.linear import linearization as lin
from ehopt.linear.rotary.operating_points import OperatingSpec, load_operating_points
from ehopt.model.paramset import ParamSet
from ehopt.model.presets import family_of

__all__ = [
    "OperatingLoop",
    "RestLoop",
    "operating_loop",
    "operating_margins",
    "operating_points",
    "rest_delayed_phase_margins",
    "rest_loop",
    "rest_margins",
    "rest_modulus_margins",
    "rest_point",
]

# families with a linearisation of their own (the seed servo's, with its scaling)
_OWN = ("rotary",)


@dataclass(frozen=True)
class RestLoop:
    """The loop at rest: ``A`` (n, n), ``b`` (n, 1) from the valve input [V], and the
    feedback rows ``ka``, ``kb`` (n,) of unit Kp and Kd, on the linearisation's states."""

    A: np.ndarray
    b: np.ndarray
    ka: np.ndarray
    kb: np.ndarray


def rest_point(params: ParamSet) -> fl.FamilyOperatingPoint:
    """The family's rest state at its reference origin, slipping side of the friction."""
    family = family_of(params)
    origin = float(family.reference_origin(params))
    x = np.asarray(family.rest_state(params, origin), float)
    return fl.FamilyOperatingPoint(
        "rest", "at rest at the reference origin, valve at null", x, 0.0, 1
    )


@lru_cache(maxsize=64)
def rest_loop(params: ParamSet) -> RestLoop:
    """The linear loop at rest of ``params``' family (see the module docstring)."""
    if family_of(params).name in _OWN:
        plant = lin.linearize(params, OperatingSpec(name="nominal"))
        ka = lin.feedback_gain(plant, 1.0, 0.0).ravel()
        kb = lin.feedback_gain(plant, 0.0, 1.0).ravel()
        return RestLoop(plant.A, plant.B[:, :1], ka, kb)
    plant = fl.linearize_family(params, rest_point(params))
    ka = fl.feedback(plant, 1.0, 0.0)[0].ravel()
    kb = fl.feedback(plant, 0.0, 1.0)[0].ravel()
    return RestLoop(plant.A, plant.B[:, :1], ka, kb)


def rest_margins(params: ParamSet, kp: float, kd: float, *, bandwidth: bool = True) -> dict:
    """Margins, bandwidth and closed-loop poles of the PD loop at rest, as a dict;
    ``bandwidth=False``: the bandwidth NaN (for callers after a margin or a crossover:
    python-control's bandwidth search costs more than the rest)."""
    if family_of(params).name in _OWN:
        return lin.loop_margins(params, kp, kd, bandwidth=bandwidth).to_dict()
    return fl.family_margins(params, kp, kd, rest_point(params), bandwidth=bandwidth).to_dict()


def rest_delayed_phase_margins(
    params: ParamSet,
    kp: np.ndarray,
    kd: np.ndarray,
    delay_s: float = 0.0,
    w: np.ndarray | None = None,
    first_only: bool = False,
) -> np.ndarray:
    """Phase margins [deg] of many gains at once, the loop at rest delayed by ``delay_s``
    (`ehopt.linear.linearization.loop_phase_margins`; ``first_only``: at the lowest gain
    crossover); (m,) for (m,) gains."""
    if family_of(params).name in _OWN and not first_only:
        return lin.delayed_phase_margins(params, kp, kd, delay_s, w)
    loop = rest_loop(params)
    return lin.loop_phase_margins(
        loop.A, loop.b, loop.ka, loop.kb, kp, kd, delay_s, w, first_only=first_only
    )


def rest_modulus_margins(
    params: ParamSet,
    kp: np.ndarray,
    kd: np.ndarray,
    w: np.ndarray,
    delay_s: float = 0.0,
    speed_path: tuple[np.ndarray, np.ndarray] | None = None,
) -> np.ndarray:
    """Least ``|1 + L(jw)|`` over the grid ``w`` [rad/s] of many gains at once, (m,).

    ``L = kp L_kp + kd L_kd`` of `rest_loop_per_gain`: the rows the tuning NLPs impose.
    """
    l_kp, l_kd = rest_loop_per_gain(params, w, delay_s, speed_path)
    kp, kd = np.atleast_1d(np.asarray(kp, float)), np.atleast_1d(np.asarray(kd, float))
    L = kp[:, None] * l_kp[None, :] + kd[:, None] * l_kd[None, :]
    return np.min(np.abs(1 + L), axis=1)


def rest_loop_per_gain(
    params: ParamSet,
    w: np.ndarray,
    delay_s: float = 0.0,
    speed_path: tuple[np.ndarray, np.ndarray] | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """The loop at rest (`rest_loop`) per unit gain on the grid ``w`` [rad/s]: complex
    ``(L_kp, L_kd)``, each (len(w),), with ``L(jw) = kp L_kp + kd L_kd`` (the law is
    linear in the gains).

    ``L = (kp La + kd H Lb) e^{-jw delay}``, with ``H`` the speed reading's response
    ``speed_path = (Re, Im)`` on ``w`` (a filter, a position difference; None: the
    speed itself).
    """
    loop = rest_loop(params)
    w = np.asarray(w, dtype=float)
    n = loop.A.shape[0]
    g = np.stack([np.linalg.solve(1j * wk * np.eye(n) - loop.A, loop.b)[:, 0] for wk in w])
    la, lb = g @ loop.ka, g @ loop.kb
    if speed_path is not None:
        lb = lb * (np.asarray(speed_path[0]) + 1j * np.asarray(speed_path[1]))
    delay = np.exp(-1j * w * delay_s)
    return la * delay, lb * delay


@dataclass(frozen=True)
class OperatingLoop:
    """The PD loop at a named operating point, broken at the valve input.

    Attributes
    ----------
    name : the operating point's name
    A : (n, n), b : (n, 1) from the valve input [V], C : (1, n) to the load position, on
        the linearisation's (scaled) states
    feedback : ``(kp, kd) -> K`` (1, n), the paper's law ``u = -K z`` (plus the reference)
    description : one line, ``"name: ..."``; regime : one line on the nonlinearities' sides
    notes : the one-sided linearisations used at kinks
    loop_open : no small-signal path at the point (valve inside its deadband or
        saturation, or the friction stuck): margins and Bode mean nothing there
    plant : the underlying plant (`ehopt.linear.linearization.LinearPlant` of the rotary
        servo, else `ehopt.linear.family_linear.FamilyPlant`)
    """

    name: str
    A: np.ndarray
    b: np.ndarray
    C: np.ndarray
    feedback: Callable[[float, float], np.ndarray]
    description: str
    regime: str
    notes: tuple[str, ...]
    loop_open: bool
    plant: Any


def operating_points(params: ParamSet) -> dict[str, str]:
    """``{name: description}`` of the family's named operating points (the first: default)."""
    if family_of(params).name in _OWN:
        return {name: spec.description for name, spec in load_operating_points().items()}
    return {n: s.description for n, s in family_of(params).operating_points(params).items()}


def _family_feedback(plant: fl.FamilyPlant, kp: float, kd: float) -> np.ndarray:
    return fl.feedback(plant, kp, kd)[0]


def operating_loop(params: ParamSet, name: str) -> OperatingLoop:
    """The loop of ``params`` at its family's operating point ``name`` (see the module
    docstring); ValueError (a `TrimError` or `FamilyTrimError`) if it does not trim."""
    if family_of(params).name in _OWN:
        ops = load_operating_points()
        if name not in ops:
            raise ValueError(f"operating point {name!r} is not one of {', '.join(ops)}")
        plant = lin.linearize(params, ops[name])
        return OperatingLoop(
            name, plant.A, plant.B[:, :1], plant.C[:1], partial(lin.feedback_gain, plant),
            plant.op.spec.describe(), plant.op.regime.describe(), plant.kinks,
            plant.valve_slope == 0 or plant.friction == "stuck", plant,
        )  # fmt: skip
    plant = fl.linearize_family(params, name)
    op = plant.op
    regime = (f"valve drive u = {op.u:g} V, friction "
              + ("slipping" if op.mode else "stuck"))  # fmt: skip
    notes = (
        "linearised by CasADi AD of the exact model, the Coulomb friction a constant "
        "force or torque (slip side)",
    ) if op.u == 0.0 else ()  # fmt: skip
    return OperatingLoop(
        name, plant.A, plant.B[:, :1], plant.C, partial(_family_feedback, plant),
        f"{name}: {op.description}", regime, notes, op.mode == 0, plant,
    )  # fmt: skip


def operating_margins(params: ParamSet, kp: float, kd: float, name: str):
    """Margins, bandwidth and closed-loop poles at the operating point ``name``:
    `ehopt.linear.linearization.Margins` (rotary) or `~ehopt.linear.family_linear.FamilyMargins`,
    both with ``to_dict()``."""
    loop = operating_loop(params, name)
    if family_of(params).name in _OWN:
        return lin.margins_of(loop.plant, kp, kd)
    return fl.family_margins(params, kp, kd, loop.plant.op)
