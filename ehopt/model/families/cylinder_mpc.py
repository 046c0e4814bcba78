"""What the NMPC asks of the differential cylinder (`ehopt.model.family.MPCSpec`).

The quasi-steady state at a piston speed (the cost's target), the brake voltage of the
terminal tail, the estimated parameter (an external force ``F_ext + 1 kN d``, which
absorbs a mass, friction or load error as the force it acts as), the sensors of a usual
cylinder servo (the piston position and both chamber pressures, no velocity sensor),
and the two choices the cylinder needs of the estimator and the prediction model
(`MPCSpec.hold_saturated`, `MPCSpec.w_matrix`, each explained where it is set). Moved
here from `ehopt.model.families.cylinder` unchanged, as the rotary servo's are in
`ehopt.model.families.rotary_mpc`.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import casadi as ca
import numpy as np

from ehopt.model.families.cylinder_code import CYLINDER_CODE
from ehopt.model.family import MPCSpec

if TYPE_CHECKING:  # the family module imports this one
    from ehopt.model.families.cylinder import CylinderParams

__all__ = ["CYLINDER_MPC", "MPC_FORCE_SCALE", "mpc_trim"]


def _ops(value):
    """(sign, sqrt, fmax, where) of CasADi for an SX/MX/DM ``value``, else of numpy."""
    if isinstance(value, (ca.SX, ca.MX, ca.DM)):
        return ca.sign, ca.sqrt, ca.fmax, ca.if_else
    return np.sign, np.sqrt, np.maximum, np.where


def mpc_trim(params: CylinderParams, speed, dist=0.0):
    """Quasi-steady states ``(x, v, p_A, p_B, s)`` [SI] and drive ``u`` [V] at piston speed
    ``speed`` [m/s] (SX or numpy), the NMPC's cost target (`MPCSpec.trim`).

    At constant speed the piston force balances ``B v + Fc sign(v) + F``, ``F = F_ext +
    F_SCALE dist`` (the estimated external force), and each land passes its side's flow,
    ``Q_A = A_A v``, ``Q_Bo = A_B v`` (the internal leakage, ~1e-7 m^3/s at the chamber
    pressure differences, is left out): extending, ``(Ps - p_A) = (A_A/A_B)^2 (p_B -
    Pt)``; retracting, ``(p_A - Pt) = (A_A/A_B)^2 (Ps - p_B)``. Then ``s = A_A v / (Cv
    sqrt(dp))`` over the inlet land and ``u = u_max s`` (+ deadband). At rest: the null
    pressures of `rest_state`. The position entry is 0 (the caller sets it).
    """
    sign, sqrt, fmax, where = _ops(speed)
    P = params
    r2 = (P.A_A / P.A_B) ** 2
    force = P.B * speed + P.Fc * sign(speed) + P.F_ext + MPC_FORCE_SCALE * dist
    den = P.A_A * r2 + P.A_B
    pb_out = (P.A_A * (P.Ps + r2 * P.Pt) - force) / den
    pb_in = (P.A_A * (P.Pt + r2 * P.Ps) - force) / den
    p_b = where(speed >= 0, pb_out, pb_in)
    p_a = where(speed >= 0, P.Ps - r2 * (pb_out - P.Pt), P.Pt + r2 * (P.Ps - pb_in))
    cv = P.Qn / math.sqrt(P.dpn / 2)
    drop = where(speed >= 0, P.Ps - p_a, p_a - P.Pt)
    spool = P.A_A * speed / (cv * sqrt(fmax(drop, 1e-6 * P.Ps)))
    u = P.u_max * spool + P.beta * sign(spool)
    return (0 * speed, speed, p_a, p_b, spool), u


MPC_FORCE_SCALE = 1000.0  # N: scale of the estimated external force (MPCSpec.disturbance)


def _brake_voltage(params: CylinderParams, side):
    """Full reverse drive [V] against a motion in direction ``side`` (positive u extends)."""
    return -side * params.u_max


# NMPC on the cylinder's usual sensors: the piston position and both chamber
# pressures (no velocity sensor); the estimator tracks an external force (F_ext +
# 1 kN d), which absorbs a mass, friction or load error as the force it acts as
CYLINDER_MPC = MPCSpec(
    trim=mpc_trim,
    brake_voltage=_brake_voltage,
    disturbance=("F_ext", "additive", MPC_FORCE_SCALE),
    sensors=(0, 2, 3),
    saturation_factor=1.0,  # u_max also normalises the spool drive (Vx/u_max)
    # the force d is not updated after a sample at the input bound: there the
    # drive does not respond to the command and the acceleration error of a full
    # drive (mass, friction, the air near cavitation) would be taken for a force;
    # "at the bound" is within 0.1 % of it, since the QP reaches the bound only to
    # rounding (a command of -9.99999999999997 V is saturated as much as -10 V)
    hold_saturated=0.999,
    # ROS2's W without the positive diagonal: the air law's d p'/d p > 0 near
    # cavitation (h J_ii past 1/gamma) made W singular and the QP explode
    w_matrix="stable_diagonal",
    code=CYLINDER_CODE,  # the C export's law and words (ehopt.model.families.cylinder_code)
)
