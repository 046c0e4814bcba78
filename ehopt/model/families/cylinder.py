"""The cylinder family: a servovalve driving a double-acting single-rod (differential) cylinder.

States ``[x, v, p_A, p_B, s]``: piston position [m, 0 at the retracted end], velocity
[m/s, + extends], absolute pressures [Pa] of the cap side A and the rod side B, and
the normalised spool position [1]. The equations::

    Vx        = deadband(saturation(u, u_max), beta)               # valve drive [V]
    tau s'    = Vx/u_max - s                                        # spool, first-order lag
    Cv        = Qn / sqrt(dpn/2)                                    # matched lands, dpn over both
    s >= 0:  Q_A = Cv s sqr(Ps - p_A),   Q_Bo = Cv s sqr(p_B - Pt)  # sqr(z) = sign(z) sqrt|z|
    s <  0:  Q_A = Cv s sqr(p_A - Pt),   Q_Bo = Cv s sqr(Ps - p_B)
    (V0_A + A_A x) p_A'          = Kh_e(p_A) (Q_A - A_A v - Ci (p_A - p_B))
    (V0_B + A_B (stroke - x)) p_B' = Kh_e(p_B) (-Q_Bo + A_B v + Ci (p_A - p_B))
    m v'      = A_A p_A - A_B p_B - B v - F_ext - F_friction        # Coulomb Fc with stiction
    x'        = v

with the isothermal entrained-air bulk modulus ``Kh_e(p) = Kh (1 + a p_atm/p) /
(1 + a p_atm Kh/p^2)`` (``a = air_fraction``), written ``Kh (p^2 + a p_atm |p|) /
(p^2 + a p_atm Kh)`` so that it tends to 0 with the pressure: no chamber pressure
crosses zero, and braking cannot pull on a vacuum. The controller is the paper's
law in the cylinder's units, ``u = Ka (Kp Ks (x_ref - x) - Kd Kt v)``; positive u
extends. References are relative to the initial position ``x0``.

The rest state at a position holds the piston still with the valve at null and the
chamber pressures in force balance, ``A_A p_A = A_B p_B + F_ext``. The pressure level
is the one a critical-centre valve with matched lands settles to at null: a slow
motion through null draws ``Q_A / Q_Bo = A_A / A_B`` through two equal openings, so
``(Ps - p_A) / (p_B - Pt) = (A_A / A_B)^2`` (the classic null pressures of a
differential cylinder; Merritt, *Hydraulic Control Systems*, 1967, sec. 5.4; Jelali and
Kroll, *Hydraulic Servo-systems*, 2003, sec. 3.4).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from types import MappingProxyType
from typing import ClassVar

import casadi as ca
import numpy as np

from ehopt.model import nonlinear as nl
from ehopt.model.families.cylinder_mpc import CYLINDER_MPC
from ehopt.model.family import (
    CLaw,
    ExportText,
    Family,
    FrictionElement,
    IdentificationSpec,
    Limits,
    ModelText,
    OperatingPointSpec,
    Output,
    PageOverride,
    ParamRule,
    Quantity,
    Smoothing,
    state_output,
)
from ehopt.model.paramset import ParameterError, ParamSet, param

__all__ = [
    "CYLINDER",
    "CylinderModel",
    "CylinderParams",
    "MODEL_TEXT",
    "cylinder_model",
    "null_pressures",
    "slew_speed",
]

STATES = ("x", "v", "p_A", "p_B", "s")
UNITS = ("m", "m/s", "Pa", "Pa", "1")
SCALE = np.array([0.1, 0.1, 1e6, 1e6, 1.0])


@dataclass(frozen=True)
class CylinderParams(ParamSet):
    """Physical parameters of a valve-controlled differential cylinder (SI units)."""

    A_A: float = param("m^2", "piston area (cap side A)", "positive", cm2=1e-4)
    A_B: float = param("m^2", "annulus area (rod side B)", "positive", cm2=1e-4)
    stroke: float = param("m", "stroke", "positive", mm=1e-3)
    x0: float = param("m", "initial piston position (0 at the retracted end)", "nonnegative",
                      mm=1e-3)  # fmt: skip
    V0_A: float = param("m^3", "dead volume of side A incl. hoses", "positive", cm3=1e-6)
    V0_B: float = param("m^3", "dead volume of side B incl. hoses", "positive", cm3=1e-6)
    Kh: float = param("Pa", "bulk modulus of the oil (no air)", "positive", bar=1e5, GPa=1e9)
    air_fraction: float = param("1", "entrained air volume fraction at p_atm", "nonnegative")
    p_atm: float = param("Pa", "atmospheric pressure (absolute)", "positive", bar=1e5)
    Ci: float = param("m^3/s/Pa", "internal leakage coefficient A to B", "nonnegative")
    m: float = param("kg", "moving mass (piston, rod and load)", "positive")
    B: float = param("N s/m", "viscous friction coefficient", "nonnegative")
    Fc: float = param("N", "Coulomb friction force (stiction at the same level)", "nonnegative")
    F_ext: float = param("N", "constant external force against extension", "any")
    Qn: float = param("m^3/s", "valve rated flow at the rated pressure drop", "positive",
                      L_per_min=1.0 / 60000.0)  # fmt: skip
    dpn: float = param("Pa", "rated pressure drop over both lands", "positive", bar=1e5)
    tau: float = param("s", "spool time constant", "positive", ms=1e-3)
    Ps: float = param("Pa", "supply pressure (absolute)", "positive", bar=1e5, MPa=1e6)
    Pt: float = param("Pa", "tank pressure (absolute)", "nonnegative", bar=1e5)
    u_max: float = param("V", "amplifier saturation", "positive")
    beta: float = param("V", "valve deadband half-width", "nonnegative")
    Ka: float = param("1", "amplifier gain", "nonzero")
    Ks: float = param("V/m", "position transducer constant", "positive", V_per_mm=1e3)
    Kt: float = param("V s/m", "velocity feedback constant", "positive")

    PHYSICAL_BOUNDS: ClassVar[Mapping[str, tuple[float, float]]] = MappingProxyType(
        {
            "tau": (1e-4, 0.1),
            "Kh": (1e7, 3e9),
            "Ci": (0.0, 1e-10),
            "B": (0.0, 1e5),
            "Fc": (0.0, 1e5),
            "m": (1e-2, 1e5),
            "air_fraction": (0.0, 0.2),
            "beta": (0.0, 10.0),
        }
    )

    def check(self) -> None:
        if self.A_B >= self.A_A:
            raise ParameterError(
                f"A_B = {self.A_B} m^2 must be below A_A = {self.A_A} m^2 "
                "(the annulus is the piston area less the rod's)"
            )
        if not 0.0 < self.x0 < self.stroke:
            raise ParameterError(
                f"x0 = {self.x0} m must lie inside the stroke (0, {self.stroke}) m"
            )
        if self.Pt >= self.Ps:
            raise ParameterError(f"Pt = {self.Pt} Pa must be below Ps = {self.Ps} Pa")
        if self.beta >= self.u_max:
            raise ParameterError(
                f"beta = {self.beta} V must be below u_max = {self.u_max} V, "
                "otherwise the saturated drive can never open the valve"
            )
        if self.air_fraction >= 1.0:
            raise ParameterError(f"air_fraction = {self.air_fraction} must be below 1")
        pa, pb = null_pressures(self)
        if not (self.Pt < pa < self.Ps and self.Pt < pb < self.Ps):
            raise ParameterError(
                f"F_ext = {self.F_ext} N cannot be held at rest: the null pressures "
                f"p_A = {pa:.4g} Pa, p_B = {pb:.4g} Pa leave ({self.Pt:g}, {self.Ps:g}) Pa"
            )


# `CylinderParams.check` for the FMU's C (beta < u_max is the deadband rule every FMU
# checks); tests/test_export_fmu_cylinder.py checks that both reject the same tables
PARAM_RULES = (
    ParamRule("A_B", hi="A_A", why="the annulus is the piston area less the rod's"),
    ParamRule("x0", lo=0.0, hi="stroke", why="the piston starts inside the stroke"),
    ParamRule("Pt", hi="Ps", why="the supply pressure must be above the tank's"),
    ParamRule("air_fraction", hi=1.0, why="a volume fraction"),
    *(
        ParamRule(
            name,
            lo="Pt",
            hi="Ps",
            expr=lambda P, i=i: _null(*(P[n] for n in ("A_A", "A_B", "Ps", "Pt", "F_ext")))[i],
            unit="Pa",
            blame="F_ext",
            why="F_ext cannot be held at rest: the null pressure leaves the supply's range",
        )
        for i, name in enumerate(("p_A", "p_B"))
    ),
)


def null_pressures(params: CylinderParams) -> tuple[float, float]:
    """Chamber pressures [Pa] at rest with the valve at null (see the module docstring).

    Solves ``A_A p_A = A_B p_B + F_ext`` with ``(Ps - p_A) = (A_A/A_B)^2 (p_B - Pt)``.
    """
    p_a, p_b = _null(params.A_A, params.A_B, params.Ps, params.Pt, params.F_ext)
    return float(p_a), float(p_b)


def _null(A_A, A_B, Ps, Pt, F_ext):  # noqa: N803 (the table's names)
    """`null_pressures` of numbers or CasADi expressions."""
    r2 = (A_A / A_B) ** 2
    alpha = A_B / A_A
    p_b = (Ps - F_ext / A_A + r2 * Pt) / (r2 + alpha)
    return alpha * p_b + F_ext / A_A, p_b


def effective_bulk_modulus(p, Kh, air_fraction, p_atm):
    """Isothermal entrained-air bulk modulus [Pa] at absolute pressure ``p`` [Pa].

    ``Kh (1 + a p_atm/p) / (1 + a p_atm Kh/p^2)`` written as ``Kh (p^2 + a p_atm |p|) /
    (p^2 + a p_atm Kh)``: the same for p > 0, finite at p = 0, never negative.
    """
    ap = air_fraction * p_atm
    absp = ca.fabs(p) if isinstance(p, (ca.SX, ca.MX)) else np.abs(p)
    return Kh * (p * p + ap * absp) / (p * p + ap * Kh)


@dataclass(frozen=True)
class CylinderModel:
    """Frozen container of CasADi symbols for the open-loop cylinder servo.

    Attributes
    ----------
    x : SX (5, 1) states ``[x, v, p_A, p_B, s]`` in SI units
    u : SX (1, 1) amplifier voltage before saturation [V]
    mode : SX (1, 1) friction mode -1, 0 (stuck), +1 (exact model only)
    p : SX (24, 1) parameters in `CylinderParams.names()` order
    xdot : SX (5, 1) state derivative [SI]
    smoothing : widths of the smooth model, or None for the exact model
    """

    x: ca.SX
    u: ca.SX
    mode: ca.SX
    p: ca.SX
    xdot: ca.SX
    smoothing: Smoothing | None
    form: str = "cylinder"

    state_names = STATES
    state_units = UNITS

    @property
    def state_scale(self) -> np.ndarray:
        return SCALE

    @property
    def disturbance(self) -> None:
        return None

    def function(self) -> ca.Function:
        """``f(x, u, mode, p) -> xdot`` as a CasADi Function."""
        return ca.Function(
            "cylinder", [self.x, self.u, self.mode, self.p], [self.xdot],
            ["x", "u", "mode", "p"], ["xdot"],
        )  # fmt: skip


def _sqr(z, P, smoothing: Smoothing | None):
    """``sign(z) sqrt(|z|)`` of a pressure drop [Pa] (smooth: on z/Ps, width pressure_ratio)."""
    if smoothing is None:
        return nl.signed_sqrt(z)
    return ca.sqrt(P["Ps"]) * nl.signed_sqrt_smooth(z / P["Ps"], smoothing.pressure_ratio)


def valve_flows(s, p_a, p_b, P, smoothing: Smoothing | None):
    """Flow into A and out of B [m^3/s] of the critical-centre valve at spool position ``s``."""
    cv = P["Qn"] / ca.sqrt(P["dpn"] / 2)
    fwd_a, fwd_b = _sqr(P["Ps"] - p_a, P, smoothing), _sqr(p_b - P["Pt"], P, smoothing)
    rev_a, rev_b = _sqr(p_a - P["Pt"], P, smoothing), _sqr(P["Ps"] - p_b, P, smoothing)
    if smoothing is None:
        return (cv * s * ca.if_else(s >= 0, fwd_a, rev_a),
                cv * s * ca.if_else(s >= 0, fwd_b, rev_b))  # fmt: skip
    up = 0.5 * (1 + nl.sign_smooth(s, smoothing.flow))
    return cv * s * (up * fwd_a + (1 - up) * rev_a), cv * s * (up * fwd_b + (1 - up) * rev_b)


def cylinder_model(smoothing: Smoothing | None = None, form: str = "cylinder") -> CylinderModel:
    """Build the open-loop cylinder model (exact with friction modes, or smooth)."""
    x = ca.SX.sym("x", 5)
    u, mode = ca.SX.sym("u"), ca.SX.sym("mode")
    names = CylinderParams.names()
    p = ca.SX.sym("p", len(names))
    P = {name: p[i] for i, name in enumerate(names)}
    pos, vel, p_a, p_b, s = (x[i] for i in range(5))
    if smoothing is None:
        vx = nl.deadband(nl.saturation(u, P["u_max"]), P["beta"])
    else:
        w = smoothing.voltage
        vx = nl.deadband_smooth(nl.saturation_smooth(u, P["u_max"], w), P["beta"], w)
    q_a, q_bo = valve_flows(s, p_a, p_b, P, smoothing)
    leak = P["Ci"] * (p_a - p_b)
    v_a = P["V0_A"] + P["A_A"] * pos
    v_b = P["V0_B"] + P["A_B"] * (P["stroke"] - pos)
    kh_a = effective_bulk_modulus(p_a, P["Kh"], P["air_fraction"], P["p_atm"])
    kh_b = effective_bulk_modulus(p_b, P["Kh"], P["air_fraction"], P["p_atm"])
    pa_dot = kh_a / v_a * (q_a - P["A_A"] * vel - leak)
    pb_dot = kh_b / v_b * (-q_bo + P["A_B"] * vel + leak)
    force = P["A_A"] * p_a - P["A_B"] * p_b - P["B"] * vel - P["F_ext"]
    if smoothing is None:
        v_dot = mode**2 * (force - P["Fc"] * mode) / P["m"]  # stuck (mode 0): v' = 0
    else:
        v_dot = (force - nl.coulomb_smooth(vel, P["Fc"], smoothing.speed)) / P["m"]
    s_dot = (vx / P["u_max"] - s) / P["tau"]
    xdot = ca.vertcat(vel, v_dot, pa_dot, pb_dot, s_dot)
    return CylinderModel(x, u, mode, p, xdot, smoothing)


def controller_voltage(x, x_ref, kp, kd, P):
    """``u = Ka (Kp Ks (x_ref - x) - Kd Kt v)`` [V] before saturation (positive extends)."""
    return P["Ka"] * (kp * P["Ks"] * (x_ref - x[0]) - kd * P["Kt"] * x[1])


def sampled_law(p: CylinderParams, kp: float, kd: float, r: float, y: float, v: float) -> float:
    """``Ka (Kp Ks (r - y) - Kd Kt v)`` [V] from the position reading y [m] and speed v [m/s]."""
    return p.Ka * (kp * p.Ks * (r - y) - kd * p.Kt * v)


def rest_state(params: CylinderParams, position: float) -> np.ndarray:
    """At rest at ``position`` [m]: no speed, valve at null, the null pressures."""
    p_a, p_b = null_pressures(params)
    return np.array([float(position), 0.0, p_a, p_b, 0.0])


def rest_state_expr(P, position):
    """`rest_state` as a CasADi expression of the ``{name: SX}`` parameters ``P``."""
    p_a, p_b = _null(*(P[n] for n in ("A_A", "A_B", "Ps", "Pt", "F_ext")))
    return ca.vertcat(position, 0, p_a, p_b, 0)


# the law of `sampled_law` as the exported C computes it (ehopt.export.pd, the sampled FMU)
C_LAW = CLaw(
    statements=("u = {Ka} * ({kp} * {Ks} * ({ref} - {pos}) - {kd} * {Kt} * {speed});",),
    constants=("Ks", "Kt", "Ka"),
    shown=("u  = {Ka}*({kp}*{Ks}*({ref} - {pos}) - {kd}*{Kt}*{speed})",),
)

EXPORT_TEXT = ExportText(
    about=(
        "ehopt_pd: the paper's PD law (A. A. Aly, Velocity Feedback Control of a Mechatronics",
        "System) in the units of a valve-controlled differential cylinder; positive u extends.",
    ),
    units=(
        "Units: x_ref, x [m] (absolute piston positions, 0 at the retracted end; x_ref is not",
        "relative to x0); v [m/s] (piston velocity, + extends, as the velocity sensor measures",
        "it); return value u [V] (the amplifier voltage, Ka included, saturated at +-u_max).",
    ),
    units_from_position=(
        "Units: x_ref, x [m] (absolute piston positions, 0 at the retracted end; x_ref is not",
        "relative to x0); no velocity sensor: the speed [m/s] is the difference of two",
        "position readings over Ts, filtered, inside the step; return value u [V] (the",
        "amplifier voltage, Ka included, saturated at +-u_max).",
    ),
    formula="u = Ka*(Kp*Ks*(x_ref - x) - Kd*Kt*v)",
    plant=(
        "Valve-controlled differential cylinder (critical-centre servovalve with a first-order "
        "spool, single-rod double-acting cylinder with entrained air in the oil, moving mass, "
        "Coulomb friction with stiction), ehopt's exact model; positions absolute, 0 at the "
        "retracted end"
    ),
    position_noun="piston position",
    speed_noun="piston velocity",
    rest="v = 0, valve at null, p_A and p_B at the null pressures in force balance",
)

# the reports' model section (ehopt.report.sections): the equations of `cylinder_model`,
# `controller_voltage` and the friction element, in the table's symbols
MODEL_TEXT = ModelText(
    equations=(
        r"$V_x = \mathrm{db}_\beta(\mathrm{sat}_{u_{max}}(u)),\quad"
        r" u = K_a\,(K_p K_s\,(x_{ref} - x) - K_d K_t\,v),\quad x_{ref} = x_0 + r$",
        r"$\tau\,\dot s + s = V_x/u_{max}\qquad$ (spool lag)",
        r"$C_v = Q_n/\sqrt{\Delta p_n/2},\quad \mathrm{sqr}(z) = \mathrm{sgn}(z)\sqrt{|z|}$",
        r"$s \geq 0$: $Q_A = C_v\,s\,\mathrm{sqr}(P_s - p_A),\quad"
        r" Q_{Bo} = C_v\,s\,\mathrm{sqr}(p_B - P_t)\qquad$ (critical-centre valve)",
        r"$s < 0$: $Q_A = C_v\,s\,\mathrm{sqr}(p_A - P_t),\quad"
        r" Q_{Bo} = C_v\,s\,\mathrm{sqr}(P_s - p_B)$",
        r"$(V_{0A} + A_A x)\,\dot p_A = K_{he}(p_A)\,(Q_A - A_A v - C_i\,(p_A - p_B))\qquad$"
        r" (chamber A)",
        r"$(V_{0B} + A_B\,(\mathrm{stroke} - x))\,\dot p_B = K_{he}(p_B)\,"
        r"(-Q_{Bo} + A_B v + C_i\,(p_A - p_B))\qquad$ (chamber B)",
        r"$K_{he}(p) = K_h\,\frac{p^2 + a\,p_{atm}|p|}{p^2 + a\,p_{atm}K_h}\qquad$"
        r" (entrained air, isothermal)",
        r"$m\,\dot v = A_A p_A - A_B p_B - B\,v - F_{ext} - F_f,\quad \dot x = v$",
        r"$F_f = F_c\,\mathrm{sgn}(v)$ if $v \neq 0$;"
        r"  stuck ($\dot v = 0$) while $|A_A p_A - A_B p_B - F_{ext}| \leq F_c$",
    ),
    caption="Closed-loop cylinder servo model, states [x, v, p_A, p_B, s]",
    notes=(
        "x is the piston position (0 at the retracted end, at most the stroke), v its "
        "velocity (+ extends); p_A and p_B are the absolute pressures of the cap side A and "
        "the rod side B; s is the spool position normalised to its travel at u_max.",
        "References r are relative to the initial position x0; positive u extends.",
        "Symbols are the parameter table's: V_0A = V0_A, V_0B = V0_B, K_h = Kh, "
        "a = air_fraction, C_i = Ci, F_c = Fc, Q_n = Qn, dp_n = dpn (the "
        "rated drop over both lands), P_s = Ps, P_t = Pt; K_he is the effective bulk modulus "
        "of the oil with its air, Q_Bo the flow out of B.",
        "For p > 0 the entrained-air modulus equals Kh (1 + a p_atm/p) / (1 + a p_atm Kh/p^2); "
        "it tends to 0 with the pressure, so no chamber pressure crosses zero and braking "
        "cannot pull on a vacuum.",
        "At rest the valve is at null and the chamber pressures balance the force, "
        "A_A p_A = A_B p_B + F_ext, at the null pressures of matched lands: "
        "(Ps - p_A)/(p_B - Pt) = (A_A/A_B)^2.",
        "Friction with stiction is simulated exactly by stick/slip events; smooth "
        "forms of every nonlinearity are used only inside optimisers.",
    ),
    params_caption=(
        "SI units; source: assumption = a typical catalogue value (no paper gives this "
        "servo), user = set for this run"
    ),
    assumptions_title="Assumptions: the values no source gives",
    speed_sensor="velocity sensor",
)


def hydraulic_frequency(params: CylinderParams, position: float) -> float:
    """Hydraulic natural frequency [rad/s] at rest at ``position`` [m] (null pressures):
    ``sqrt((Kh_e(p_A) A_A^2/V_A + Kh_e(p_B) A_B^2/V_B) / m)``."""
    p_a, p_b = null_pressures(params)
    kh = [float(effective_bulk_modulus(p, params.Kh, params.air_fraction, params.p_atm))
          for p in (p_a, p_b)]  # fmt: skip
    v_a = params.V0_A + params.A_A * position
    v_b = params.V0_B + params.A_B * (params.stroke - position)
    return math.sqrt((kh[0] * params.A_A**2 / v_a + kh[1] * params.A_B**2 / v_b) / params.m)


def _derived(p: CylinderParams) -> dict[str, tuple[float, str, str]]:
    p_a, p_b = null_pressures(p)
    cv = p.Qn / math.sqrt(p.dpn / 2)
    return {
        "p_A_rest_Pa": (p_a, "Pa", "cap-side pressure at rest (null pressures, x0)"),
        "p_B_rest_Pa": (p_b, "Pa", "rod-side pressure at rest (null pressures, x0)"),
        "omega_h_rad_s": (hydraulic_frequency(p, p.x0), "rad/s",
                          "hydraulic natural frequency at rest at x0"),
        "v_extend_max_m_s": (cv * math.sqrt(p.Ps - p_a) / p.A_A, "m/s",
                             "no-load extension speed bound: full spool, rest pressure drop"),
    }  # fmt: skip


def _operating_points(p: CylinderParams) -> dict[str, OperatingPointSpec]:
    """At rest mid-stroke and near each end (10 % of the stroke from it), slewing at half drive."""
    half = 0.5 * p.u_max
    return {
        "rest_mid": OperatingPointSpec("at rest mid-stroke, valve at null", 0.5 * p.stroke),
        "rest_retracted": OperatingPointSpec("at rest near the retracted end", 0.1 * p.stroke),
        "rest_extended": OperatingPointSpec("at rest near the extended end", 0.9 * p.stroke),
        "slew_out": OperatingPointSpec(f"extending at u = {half:g} V, at x0", p.x0, half, 1),
        "slew_in": OperatingPointSpec(f"retracting at u = {-half:g} V, at x0", p.x0, -half, -1),
    }


def slew_speed(params: CylinderParams, direction: int) -> float:
    """Largest piston speed [m/s] extending (``direction`` +1) or retracting (-1): the
    full spool opening ``1 - beta/u_max`` with the whole supply pressure over the inlet
    land (the inlet chamber at zero absolute pressure) filling the inlet side,
    ``Cv (1 - beta/u_max) sqrt(Ps) / A`` with ``A = A_A`` out, ``A_B`` in. It neglects
    the compressibility release of the chambers, as the rotary servo's no-load flow bound
    does, and is loose retracting (the outlet land on the cap side, not the inlet, limits
    that direction: the time-optimal retraction is slower than the extension)."""
    cv = params.Qn / math.sqrt(params.dpn / 2)
    area = params.A_A if direction > 0 else params.A_B
    return cv * (1 - params.beta / params.u_max) * math.sqrt(params.Ps) / area


def _limits(params: CylinderParams) -> Limits:
    return Limits(position=(0.0, params.stroke), pressure=(0.0, params.Ps), pressure_states=(2, 3))


# Identification of the cylinder (`ehopt.uq.identification`): the piston position, u and,
# when the record has them, the two chamber pressures (what a cylinder servo measures:
# position and pressure transducers, no velocity sensor) are fitted. The Coulomb sign is
# erf(v/w) with w = 2e-5 m/s (creep of the smooth piston while the exact one sticks: a
# few um over a record, below a 16-bit transducer's count over the stroke); the spool
# sign within 1e-3 of its travel. Caps: no Coulomb force beyond the largest piston force
# A_A Ps, no deadband beyond 0.9 u_max. The stroke and x0 (the reference origin) are
# geometry known from the set-up. 16 ROS2 steps per 1 ms sample: the fit's integration
# error is 2nd order, dominated by the opening transient (a 50 mm step at Kp 20: chamber
# pressures 12 kPa rms off the exact plant at 8 steps, 3 kPa at 16, 0.8 kPa at 32, against
# a 0.2 bar pressure transducer's noise), and its bias on the estimates is checked.
IDENTIFICATION = IdentificationSpec(
    measured=("p_A", "p_B"),
    estimate=("Fc", "B", "Ci", "Kh"),
    known=("Ka", "Ks", "Kt", "u_max", "stroke", "x0"),
    smoothing=Smoothing(voltage=1e-3, flow=1e-6, pressure_ratio=1e-3, speed=2e-5),
    inertia="m",
    typical=(("beta", 0.01), ("Fc", 100.0), ("B", 500.0), ("Ci", 1e-13), ("F_ext", 100.0)),
    upper=lambda p: {"Fc": p.A_A * p.Ps, "beta": 0.9 * p.u_max},
    substeps=16,
)

CYLINDER = Family(
    name="cylinder",
    title="differential cylinder: servovalve and single-rod double-acting cylinder",
    params_type=CylinderParams,
    states=(
        Quantity("x", "m", SCALE[0], "piston position (0 retracted)", "mm", 1e3),
        Quantity("v", "m/s", SCALE[1], "piston velocity (+ extends)", "mm/s", 1e3),
        Quantity("p_A", "Pa", SCALE[2], "cap-side pressure (absolute)", "bar", 1e-5),
        Quantity("p_B", "Pa", SCALE[3], "rod-side pressure (absolute)", "bar", 1e-5),
        Quantity("s", "1", SCALE[4], "normalised spool position"),
    ),
    position=Output(Quantity("x", "m", 0.1, "piston position", "mm", 1e3), "Ks"),
    speed=Output(Quantity("v", "m/s", 0.1, "piston velocity", "mm/s", 1e3), "Kt"),
    friction=FrictionElement(
        speed_state=1,
        position_state=0,
        drive_terms=((2, "A_A", 1.0), (3, "A_B", -1.0)),
        drive_offset=(("F_ext", -1.0),),
        coulomb="Fc",
        kind="force",
        unit="N",
    ),
    build=cylinder_model,
    position_of=state_output(0),  # piston position [m]
    speed_of=state_output(1),  # piston velocity [m/s]
    controller=controller_voltage,
    sampled_law=sampled_law,
    reference_origin=lambda P: P["x0"] if isinstance(P, Mapping) else P.x0,
    rest_state=rest_state,
    rest_state_expr=rest_state_expr,
    c_law=C_LAW,
    param_rules=PARAM_RULES,
    export_text=EXPORT_TEXT,
    model_text=MODEL_TEXT,
    limits=_limits,
    # speed width in m/s (1 mm/s), sign of the spool within 1e-3 of its travel
    default_smoothing=Smoothing(voltage=1e-3, flow=1e-3, pressure_ratio=1e-3, speed=1e-3),
    forms=("cylinder",),
    derived=_derived,
    operating_points=_operating_points,
    rest_frequency=hydraulic_frequency,
    # no static stall band: at equal pressures the cap side's larger area pushes
    # (A_A - A_B) p >> Fc, so any valve opening (and even the internal leakage at null)
    # breaks the piston away in the end; the final error is the exact plant's at t_final
    stall_voltage=None,
    slew_speed=slew_speed,
    moving_part="piston",
    # not stiff at a servo's operating points (fastest: the hydraulic mode, ~900 rad/s);
    # the compiled explicit run takes a 1 s step in a few ms (issue 20's speed goal)
    exact_integrator="dopri5",
    # the design page: what the mismatch studies vary (mass, friction, oil stiffness,
    # leakage, damping, air), the chamber pressures beside the position, and steps of
    # 1 mm up to 140 mm (inside the stroke from x0, which the page checks as well)
    page_overrides=(
        PageOverride("m", slider=(2.0, 200.0), scale="log"),
        PageOverride("Fc", slider=(0.0, 1000.0)),
        PageOverride("Kh", slider=(1e8, 3e9), scale="log"),
        PageOverride("Ci", slider=(1e-15, 1e-11), scale="log"),
        PageOverride("B", slider=(0.0, 5000.0)),
        PageOverride("air_fraction", slider=(0.0, 0.05)),
    ),
    page_states=(2, 3),
    page_amplitude=(1e-3, 0.14),
    mpc=CYLINDER_MPC,  # the NMPC's declarations (ehopt.model.families.cylinder_mpc)
    identification=IDENTIFICATION,
)
