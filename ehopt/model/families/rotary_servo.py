"""Symbolic CasADi model of the electro-hydraulic rotary servo (paper eqs. 1-8).

Two state forms:

``flow`` (default), states ``[theta, omega, p_load, q]``::

    Vx      = deadband(saturation(u, u_max), beta)           # valve drive [V]
    tau q'  = Kx*Vx - q                                       # eq. 2: lag on the no-load flow
    Q       = q * ssqrt(1 - sign(q) p_load/Ps)                # eq. 1: flow into the motor
    Vc/(4Kh) p_load' = Q - Vm*omega - Le*p_load               # eq. 4
    J omega' = Vm*p_load - B*omega - T_friction - t_load      # eq. 5
    theta'  = omega

``eq8``, states ``[theta, omega, p_load, p_load']``: the paper's literal
eq. (8), which lags the loaded flow (eq. 3) instead of the no-load flow, and
so drops the term ``q * dF/dp_load * p_load'`` of the exact derivative of
``Q = q F(p_load)``. The two agree while p_load << Ps.

Sign convention: Table 1 has Kx < 0 and Ka < 0. Eq. (1) written with
``sgn(Vx)`` would then give ``sqrt(1 + p_load/Ps)`` for positive flow (flow
growing against the load), so the pressure-drop factor uses the sign of the
flow direction (``q``, or ``Kx*Vx`` in eq8), which equals eq. (1) for Kx > 0.

Friction: the exact model takes a friction mode ``m`` in {-1, 0, +1}: slipping
forward/backward with ``T_friction = Tc*m``, or stuck (m = 0: omega' = 0). The
hybrid simulator decides the mode (stick/slip events). The smooth model uses
``Tc*sign_smooth(omega)`` instead and ignores ``m``.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

import ehopt.model.nonlinear as nl
from ehopt.model.families.rotary_params import Params
from ehopt.model.family import Smoothing

FORMS = ("flow", "eq8")
STATE_NAMES = {
    "flow": ("theta", "omega", "p_load", "q"),
    "eq8": ("theta", "omega", "p_load", "dp_load"),
}
STATE_UNITS = {"flow": ("rad", "rad/s", "Pa", "m^3/s"), "eq8": ("rad", "rad/s", "Pa", "Pa/s")}
# Nominal magnitudes: solvers work on x / STATE_SCALE so every state is O(1).
STATE_SCALE = {"flow": np.array([1.0, 100.0, 1e6, 1e-4]), "eq8": np.array([1.0, 100.0, 1e6, 1e8])}


@dataclass(frozen=True)
class ServoModel:
    """Frozen container of CasADi symbols for the open-loop servo.

    Attributes
    ----------
    form : ``"flow"`` or ``"eq8"``
    x : SX (4, 1), states in SI units (see `state_names`)
    u : SX (1, 1), amplifier output voltage before saturation [V]
    t_load : SX (1, 1), external load torque opposing the motor [N m]
    mode : SX (1, 1), friction mode -1, 0 (stuck), +1 (exact model only)
    p : SX (16, 1), parameters in `Params.names()` order, SI units
    xdot : SX (4, 1), state derivative in SI units
    smoothing : widths of the smooth model, or None for the exact model
    """

    form: str
    x: ca.SX
    u: ca.SX
    t_load: ca.SX
    mode: ca.SX
    p: ca.SX
    xdot: ca.SX
    smoothing: Smoothing | None

    @property
    def state_names(self) -> tuple[str, ...]:
        return STATE_NAMES[self.form]

    @property
    def state_units(self) -> tuple[str, ...]:
        return STATE_UNITS[self.form]

    @property
    def state_scale(self) -> np.ndarray:
        return STATE_SCALE[self.form]

    @property
    def disturbance(self) -> ca.SX:
        """The extra input set to zero in closed loop: the load torque."""
        return self.t_load

    def function(self) -> ca.Function:
        """``f(x, u, t_load, mode, p) -> xdot`` as a CasADi Function."""
        return ca.Function(
            f"servo_{self.form}",
            [self.x, self.u, self.t_load, self.mode, self.p],
            [self.xdot],
            ["x", "u", "t_load", "mode", "p"],
            ["xdot"],
        )


def param_symbols(p: ca.SX) -> dict[str, ca.SX]:
    """Name each entry of the parameter vector ``p`` (canonical order)."""
    return {name: p[i] for i, name in enumerate(Params.names())}


def valve_drive(u: ca.SX, P: dict[str, ca.SX], smoothing: Smoothing | None) -> ca.SX:
    """Valve drive voltage Vx [V]: amplifier saturation then valve deadband."""
    if smoothing is None:
        return nl.deadband(nl.saturation(u, P["u_max"]), P["beta"])
    w = smoothing.voltage
    return nl.deadband_smooth(nl.saturation_smooth(u, P["u_max"], w), P["beta"], w)


def load_factor(direction: ca.SX, p_load: ca.SX, P: dict[str, ca.SX], smoothing, w_dir: float):
    """Pressure-drop factor ``ssqrt(1 - sign(direction)*p_load/Ps)`` of eq. (1)."""
    if smoothing is None:
        return nl.signed_sqrt(1 - nl.sign(direction) * p_load / P["Ps"])
    s = nl.sign_smooth(direction, w_dir)
    return nl.signed_sqrt_smooth(1 - s * p_load / P["Ps"], smoothing.pressure_ratio)


def _omega_dot(omega, p_load, t_load, mode, P, smoothing):
    drive = P["Vm"] * p_load - P["B"] * omega - t_load
    if smoothing is None:
        # mode**2 is 0 when stuck (omega' = 0) and 1 when slipping.
        return mode**2 * (drive - P["Tc"] * mode) / P["J"]
    return (drive - nl.coulomb_smooth(omega, P["Tc"], smoothing.speed)) / P["J"]


def servo_model(form: str = "flow", smoothing: Smoothing | None = None) -> ServoModel:
    """Build the open-loop servo model.

    Parameters
    ----------
    form : ``"flow"`` (states theta, omega, p_load, q) or ``"eq8"`` (paper eq. 8)
    smoothing : None for the exact nonlinearities (hybrid friction via `mode`),
        or `Smoothing` widths for a differentiable model

    Returns
    -------
    ServoModel
    """
    if form not in FORMS:
        raise ValueError(f"form = {form!r} must be one of {FORMS}")
    x = ca.SX.sym("x", 4)
    u = ca.SX.sym("u")
    t_load = ca.SX.sym("t_load")
    mode = ca.SX.sym("mode")
    p = ca.SX.sym("p", len(Params.names()))
    P = param_symbols(p)
    omega, p_load, x4 = x[1], x[2], x[3]
    vx = valve_drive(u, P, smoothing)
    omega_dot = _omega_dot(omega, p_load, t_load, mode, P, smoothing)
    c_h = 4 * P["Kh"] / P["Vc"]  # hydraulic capacitance inverse [Pa/m^3]
    if form == "flow":
        w_dir = smoothing.flow if smoothing else 0.0
        Q = x4 * load_factor(x4, p_load, P, smoothing, w_dir)
        p_dot = c_h * (Q - P["Vm"] * omega - P["Le"] * p_load)
        x4_dot = (P["Kx"] * vx - x4) / P["tau"]
    else:
        w_dir = smoothing.voltage if smoothing else 0.0
        F = load_factor(P["Kx"] * vx / ca.fabs(P["Kx"]), p_load, P, smoothing, w_dir)
        q_now = x4 / c_h + P["Vm"] * omega + P["Le"] * p_load  # eq. 4 solved for Q
        p_dot = x4
        x4_dot = c_h * ((P["Kx"] * vx * F - q_now) / P["tau"] - P["Vm"] * omega_dot - P["Le"] * x4)
    xdot = ca.vertcat(omega, omega_dot, p_dot, x4_dot)
    return ServoModel(form, x, u, t_load, mode, p, xdot, smoothing)


def controller_voltage(x: ca.SX, theta_load_ref: ca.SX, kp, kd, P: dict[str, ca.SX]) -> ca.SX:
    """Paper Section III controller, ``u = Ka*(Kp*e1 + Kd*e2)`` [V], before saturation.

    ``Vi = Ks*theta_load_ref``, ``e1 = Vi - Ks*theta/n``, ``e2 = -Kt*omega``
    (K_theta = K_omega = 1). Kd = 0 is P-control.
    """
    e1 = P["Ks"] * theta_load_ref - P["Ks"] * x[0] / P["n"]
    e2 = -P["Kt"] * x[1]
    return P["Ka"] * (kp * e1 + kd * e2)


def flow_to_eq8(x: np.ndarray, params: Params) -> np.ndarray:
    """Map flow-form states (..., 4) to eq8-form states: q -> p_load' by eq. 4."""
    x = np.asarray(x, dtype=float)
    theta, omega, p_load, q = np.moveaxis(x, -1, 0)
    factor = np.sign(1 - np.sign(q) * p_load / params.Ps) * np.sqrt(
        np.abs(1 - np.sign(q) * p_load / params.Ps)
    )
    dp = 4 * params.Kh / params.Vc * (q * factor - params.Vm * omega - params.Le * p_load)
    return np.stack([theta, omega, p_load, dp], axis=-1)


def eq8_to_flow(x: np.ndarray, params: Params) -> np.ndarray:
    """Map eq8-form states (..., 4) to flow-form states: p_load' -> q by eqs. 4 and 1.

    eq. (4) gives the loaded flow ``Q = Vc/(4 Kh) p_load' + Vm omega + Le p_load``;
    eq. (1) gives ``Q = q ssqrt(1 - sign(q) p_load/Ps)`` with ``sign(q) = sign(Q)``.
    ``q`` is NaN where it cannot be recovered (``p_load`` reaches ``Ps``).
    """
    x = np.asarray(x, dtype=float)
    theta, omega, p_load, dp = np.moveaxis(x, -1, 0)
    flow = params.Vc / (4 * params.Kh) * dp + params.Vm * omega + params.Le * p_load
    arg = 1 - np.sign(flow) * p_load / params.Ps
    factor = np.sign(arg) * np.sqrt(np.abs(arg))
    with np.errstate(divide="ignore", invalid="ignore"):
        q = np.where(flow == 0, 0.0, flow / factor)
    q = np.where(np.isfinite(q), q, np.nan)
    return np.stack([theta, omega, p_load, q], axis=-1)
