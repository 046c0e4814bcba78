"""What the NMPC asks of the rotary servo (`ehopt.model.family.MPCSpec`).

The quasi-steady state at a load speed, the brake voltage of the terminal tail, the
estimated parameter (the leakage ``Le (1 + d)``: oil viscosity moves it most, and its
error weakens the braking exactly when the motor brakes) and the sensors of the seed's
rig (the load angle and the motor speed). These are the expressions the committed
``results/mpc_compare`` and the exported C NMPC were computed with, moved here from
`ehopt.mpc` unchanged.
"""

from __future__ import annotations

import math

import casadi as ca
import numpy as np

from ehopt.model.families.rotary_code import ROTARY_CODE
from ehopt.model.families.rotary_params import Params
from ehopt.model.family import MPCSpec

__all__ = ["ROTARY_MPC", "brake_voltage", "leak_ode", "trim"]


def _symbolic(value) -> bool:
    return isinstance(value, (ca.SX, ca.MX, ca.DM))


def trim(params: Params, omega_load, dist=0.0):
    """Quasi-steady ``(theta, omega, p_load, q)`` [SI] and ``u`` [V] at load speed [rad/s].

    At constant motor speed w: ``Vm p = B w + Tc sign(w)``, ``Q = Vm w + Le (1 + dist) p``,
    ``q = Q / sqrt(1 - sign(Q) p / Ps)``, ``u = q / Kx`` (+ deadband). Exact signs: used
    only as the cost's reference (for w = 0 it is the smooth model's equilibrium: all
    zero). ``omega_load``: an SX expression or a numpy array (then numpy arithmetic).
    """
    P = params
    if _symbolic(omega_load):
        w = P.n * omega_load
        p = (P.B * w + P.Tc * ca.sign(w)) / P.Vm
        Q = P.Vm * w + P.Le * (1 + dist) * p
        q = Q / ca.sqrt(ca.fmax(1 - ca.sign(Q) * p / P.Ps, 1e-6))
        vx = q / P.Kx
        return (0 * w, w, p, q), vx + P.beta * ca.sign(vx)
    w = P.n * np.asarray(omega_load, dtype=float)
    p = (P.B * w + P.Tc * np.sign(w)) / P.Vm
    Q = P.Vm * w + P.Le * p if dist == 0.0 else P.Vm * w + P.Le * (1 + dist) * p
    q = Q / np.sqrt(np.clip(1 - np.sign(Q) * p / P.Ps, 1e-6, None))
    vx = q / P.Kx
    return (np.zeros_like(w), w, p, q), vx + P.beta * np.sign(vx)


def brake_voltage(params: Params, side):
    """Input [V] that drives the valve flow against direction ``side`` at full opening."""
    return -side * math.copysign(1.0, params.Kx) * params.u_max


def leak_ode(params: Params, zdot, z, delta):
    """``zdot`` with the leakage ``Le (1 + delta)``: the extra flow ``-4 Kh/Vc Le delta p``
    on the scaled load pressure (p = z2 * 1 MPa)."""
    c_h = 4 * params.Kh / params.Vc
    extra = ca.vertcat(0, 0, -c_h * params.Le * delta * z[2], 0)
    return zdot + extra


ROTARY_MPC = MPCSpec(
    trim=trim,
    brake_voltage=brake_voltage,
    disturbance=("Le", "relative", 1.0),
    sensors=(0, 1),  # load angle (position transducer), motor speed (tachogenerator)
    to_load=lambda p, value: value / p.n,
    from_load=lambda p, value: p.n * value,
    form="flow",
    disturbed_ode=leak_ode,
    code=ROTARY_CODE,
)
