"""Linearisation of any servo family at a named operating point, through the family interface.

The family's exact model (`ehopt.model.family.Family.model`) is differentiated by
CasADi AD with the friction mode held: slipping (mode = sign of the speed, or +1
at rest, where the Coulomb force acts as a constant and its derivative is 0, the
load free to move) or stuck. States are scaled by the family's nominal magnitudes
(``z = x / scale``) so the matrices stay well conditioned for python-control. The
input matrix is taken on the open-valve branch (dVx/du = 1 at rest, where the
deadband's corner would give AD's 0.5-weighted tie).

Operating points are the family's own (`Family.operating_points`): at rest at a
position (the family's rest state) or slewing at a constant valve drive, trimmed
here by Newton's method on the non-position states (speed, pressures, valve
state) with the position held, started from where the exact open loop settles.
The paper's controller closes the loop through its Jacobian: ``u = -K z + k_r r``
with ``K = -du/dz`` and ``k_r = du/dr``.

Margins are those of the loop broken at the valve input, as for the rotary servo
(`ehopt.linear.linearization.loop_margins`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import casadi as ca
import control as ct
import numpy as np
from scipy.optimize import fsolve

from ehopt.model.family import Family
from ehopt.model.paramset import ParamSet
from ehopt.model.presets import family_of
from ehopt.sim.openloop import replay_open_loop

__all__ = [
    "FamilyMargins",
    "FamilyOperatingPoint",
    "FamilyPlant",
    "FamilyTrimError",
    "family_margins",
    "linearize_family",
    "trim_family",
]


SETTLE_S = 0.1  # [s] open-loop run whose end state starts the trim's Newton iterations


class FamilyTrimError(ValueError):
    """No steady state at the requested operating point (the message says why)."""


@dataclass(frozen=True)
class FamilyOperatingPoint:
    """A trimmed operating point: state (n,) [SI], valve drive u [V], friction mode."""

    name: str
    description: str
    x: np.ndarray
    u: float
    mode: int


@dataclass(frozen=True)
class FamilyPlant:
    """The open-loop plant linearised at an operating point, in scaled states.

    ``A`` (n, n), ``B`` (n, 1) from the valve drive u [V], ``C`` (1, n) to the load
    position [the family's position unit], on states ``z = x / scale``.
    """

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    scale: np.ndarray
    op: FamilyOperatingPoint
    params: ParamSet
    state_names: tuple[str, ...]

    @property
    def family(self) -> Family:
        return family_of(self.params)

    def poles(self) -> np.ndarray:
        """Open-loop eigenvalues [rad/s], sorted."""
        return np.sort_complex(np.linalg.eigvals(self.A))

    def hydraulic_mode(self) -> tuple[float, float]:
        """``(omega_h [rad/s], delta_h [1])`` of the lightest-damped complex pole pair."""
        lam = self.poles()
        pairs = lam[lam.imag > 0]
        if pairs.size == 0:
            return math.nan, math.nan
        wn = np.abs(pairs)
        zeta = -pairs.real / wn
        k = int(np.argmax(wn))  # the hydraulic resonance is the fastest oscillating pair
        return float(wn[k]), float(zeta[k])


@lru_cache(maxsize=8)
def _functions(family: Family):
    """``f(x, u, mode, p) -> xdot`` and ``(A, B)`` on scaled states, and the law's Jacobian."""
    model = family.model(None)
    x, u, mode, p = model.x, model.u, model.mode, model.p
    xdot = model.xdot
    if model.disturbance is not None:
        xdot = ca.substitute(xdot, model.disturbance, ca.SX(0))
    scale = ca.SX.sym("scale", x.numel())
    z = ca.SX.sym("z", x.numel())
    zdot = ca.substitute(xdot, x, z * scale) / scale
    f = ca.Function("family_rhs", [x, u, mode, p], [xdot])
    jac = ca.Function("family_jacobian", [z, u, mode, p, scale],
                      [ca.jacobian(zdot, z), ca.jacobian(zdot, u)])  # fmt: skip
    P = family.symbols(p)
    r, kp, kd = ca.SX.sym("r"), ca.SX.sym("kp"), ca.SX.sym("kd")
    law = family.controller(x, r, kp, kd, P)
    law_jac = ca.Function("law_jacobian", [x, r, kp, kd, p],
                          [ca.jacobian(law, x), ca.jacobian(law, r)])  # fmt: skip
    return f, jac, law_jac


def trim_family(params: ParamSet, name: str) -> FamilyOperatingPoint:
    """The family's operating point ``name`` trimmed (FamilyTrimError if it has no steady state)."""
    family = family_of(params)
    points = family.operating_points(params)
    if name not in points:
        raise FamilyTrimError(
            f"operating point {name!r} is not one of the {family.name} family's: "
            f"{', '.join(points)}"
        )
    spec = points[name]
    x0 = family.rest_state(params, spec.position)
    if spec.u == 0.0:
        return FamilyOperatingPoint(name, spec.description, x0, 0.0, 1)
    f, _, _ = _functions(family)
    p = params.to_vector()
    fr = family.friction
    scale = family.state_scale
    free = [i for i in range(family.n_states) if i != fr.position_state]
    mode = 1 if spec.direction > 0 else -1

    def residual(zf: np.ndarray) -> np.ndarray:
        x = x0.copy()
        x[free] = zf * scale[free]
        return np.asarray(f(x, spec.u, mode, p), float).ravel()[free] / scale[free]

    # start Newton where the exact plant itself settles: the open loop at this drive for
    # SETTLE_S from rest (a guess from rest can fall on the degenerate root at an empty
    # chamber, where the air-laden bulk modulus vanishes and every flow looks balanced)
    run = replay_open_loop(params, np.array([0.0, SETTLE_S]), np.array([spec.u]))
    guess = run.x[-1, free] / scale[free]
    sol, info, ok, msg = fsolve(residual, guess, full_output=True, xtol=1e-12)
    x = x0.copy()
    x[free] = sol * scale[free]
    if ok != 1 or np.max(np.abs(residual(sol))) > 1e-8 or mode * x[fr.speed_state] <= 0:
        raise FamilyTrimError(f"operating point {name!r} ({spec.description}) did not trim: {msg}")
    return FamilyOperatingPoint(name, spec.description, x, float(spec.u), mode)


def _open_valve(params: ParamSet, u: float) -> float:
    """Where dVx/du is taken: on the open-valve branch next to ``u``.

    The drive ``deadband(saturation(u))`` has corners at 0 (+-beta) and +-u_max where
    CasADi's AD returns a 0.5-weighted tie; at rest (inside the deadband or at its
    edge) the open-valve side, slope 1, is the one a moving loop sees, as for the
    rotary servo's linearisation. Only the input matrix B depends on it.
    """
    family = family_of(params)
    u_max = float(getattr(params, family.saturation))
    beta = 0.0 if family.deadband is None else float(getattr(params, family.deadband))
    eps = 1e-9 * u_max
    if abs(u) <= beta + eps:
        return beta + eps if u >= 0 else -(beta + eps)
    return u


def linearize_family(params: ParamSet, op: FamilyOperatingPoint | str) -> FamilyPlant:
    """Linearise the family's exact model at ``op`` (a trimmed point or a name)."""
    family = family_of(params)
    if isinstance(op, str):
        op = trim_family(params, op)
    _, jac, _ = _functions(family)
    scale = family.state_scale
    p = params.to_vector()
    A, _ = (np.asarray(v, float) for v in jac(op.x / scale, op.u, op.mode, p, scale))
    _, B = (np.asarray(v, float) for v in jac(op.x / scale, _open_valve(params, op.u),
                                             op.mode, p, scale))  # fmt: skip
    if not (np.all(np.isfinite(A)) and np.all(np.isfinite(B))):
        raise FamilyTrimError(f"the linearisation at {op.name!r} is not finite")
    C = np.zeros((1, family.n_states))
    pos = family.position_of(np.eye(family.n_states), params)  # d position / d x, (n,)
    C[0] = np.asarray(pos, float) * scale
    return FamilyPlant(A, B, C, scale, op, params, family.state_names)


def feedback(plant: FamilyPlant, kp: float, kd: float) -> tuple[np.ndarray, float]:
    """``(K, k_r)`` with ``u = -K z + k_r r`` on scaled states: the paper's law, linearised."""
    _, _, law_jac = _functions(plant.family)
    du_dx, du_dr = law_jac(plant.op.x, 0.0, kp, kd, plant.params.to_vector())
    K = -np.asarray(du_dx, float).ravel() * plant.scale
    return K[None, :], float(du_dr)


@dataclass(frozen=True)
class FamilyMargins:
    """Margins of the loop broken at the valve input, and the closed loop's poles."""

    kp: float
    kd: float
    gain_margin: float
    gain_margin_db: float
    phase_margin_deg: float
    gain_crossover_rad_s: float
    phase_crossover_rad_s: float
    stability_margin: float
    bandwidth_rad_s: float
    stable: bool
    closed_loop_poles: tuple[complex, ...]
    operating_point: str
    regime: str = ""
    scaling: str = "the family's state scales"
    linearization: tuple[str, ...] = ()

    def to_dict(self) -> dict:
        d = {k: getattr(self, k) for k in self.__dataclass_fields__}
        d["closed_loop_poles"] = [[p.real, p.imag] for p in self.closed_loop_poles]
        d["linearization"] = list(self.linearization)
        return d


def family_margins(
    params: ParamSet,
    kp: float,
    kd: float,
    op: str | FamilyOperatingPoint,
    *,
    bandwidth: bool = True,
) -> FamilyMargins:
    """Gain and phase margins, bandwidth and closed-loop poles of the PD loop at ``op``
    (a trimmed point or the name of one of the family's operating points);
    ``bandwidth=False``: ``bandwidth_rad_s`` NaN (its search costs more than the margins)."""
    for name, g in (("kp", kp), ("kd", kd)):
        if not (isinstance(g, (int, float)) and math.isfinite(g) and g >= 0):
            raise ValueError(f"{name} = {g!r} must be a finite number >= 0")
    plant = linearize_family(params, op)
    K, k_r = feedback(plant, kp, kd)
    loop = ct.ss(plant.A, plant.B, K, 0.0)
    gm, pm, sm, wpc, wgc, _ = ct.stability_margins(loop)
    a_cl = plant.A - plant.B @ K
    poles = np.sort_complex(np.linalg.eigvals(a_cl))
    cl = ct.ss(a_cl, plant.B * k_r, plant.C, 0.0)
    stable = bool(np.all(poles.real < 0))
    bw = float(ct.bandwidth(cl)) if stable and kp > 0 and bandwidth else math.nan
    return FamilyMargins(
        kp=float(kp), kd=float(kd),
        gain_margin=float(gm),
        gain_margin_db=float(20 * np.log10(gm)) if np.isfinite(gm) and gm > 0 else math.inf,
        stability_margin=float(sm),
        phase_margin_deg=float(pm), gain_crossover_rad_s=float(wgc),
        phase_crossover_rad_s=float(wpc), bandwidth_rad_s=bw, stable=stable,
        closed_loop_poles=tuple(complex(p) for p in poles),
        operating_point=op if isinstance(op, str) else op.name,
        regime="slipping" if plant.op.mode else "stuck",
        linearization=(
            "CasADi AD of the family's exact model with the friction mode held: slipping, "
            "Coulomb friction a constant force or torque (derivative 0)",
            "valve input slope on the open-valve branch (dVx/du = 1, outside any deadband)",
        ),
    )  # fmt: skip
