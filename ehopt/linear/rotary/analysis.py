"""Analyses on the rotary servo's `LinearPlant`: hydraulic theory, root loci, step checks.

Everything here works on the scaled linear model of `ehopt.linear.linearization`; the
numbers returned are in SI / rad/s. The root locus itself (`Locus`) is any family's
(`ehopt.linear.locus`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import control as ct
import numpy as np

from ehopt.linear.linearization import (
    LinearPlant,
    closed_loop,
    feedback_gain,
    linearize,
    margins_of,
    reference_path,
)
from ehopt.linear.locus import Locus
from ehopt.linear.rotary.operating_points import OperatingPoint, OperatingSpec, trim
from ehopt.model.families.rotary_params import Params
from ehopt.model.references import ramp, step
from ehopt.sim.closed_loop import simulate


@dataclass(frozen=True)
class Hydraulics:
    """Hydro-mechanical characteristics of the linearised plant vs Merritt's formulas.

    Merritt (Hydraulic Control Systems, sec. 6.2) for a valve-controlled motor
    with inertia load: omega_h = sqrt(4*Kh*Vm^2/(Vc*J)),
    delta_h = Kce/Vm*sqrt(Kh*J/Vc) + B/(4*Vm)*sqrt(Vc/(Kh*J)), where
    Kce = Le + Kc (Kc = -dQ/dp_load of the valve at the point). The exact
    quadratic of the (omega, p_load) block is
    ``s^2 + 2*delta_h*omega_h*s + omega_h^2*(1 + B*Kce/Vm^2)``.

    Attributes
    ----------
    omega_h_rad_s, delta_h : Merritt's formulas with this point's Kce
    kq_m3_s_v : valve flow gain dQ/dVx at the point [m^3/s/V]
    kc_m3_s_pa : valve flow-pressure coefficient -dQ/dp_load [m^3/s/Pa]
    kce_m3_s_pa : Le + Kc
    a1_rad_s, a0_rad2_s2 : coefficients of the (omega, p_load) block's
        characteristic polynomial s^2 + a1*s + a0, from the Jacobian
    omega_n_rad_s, zeta : sqrt(a0) and a1/(2*sqrt(a0)) (NaN when stuck)
    mechanical_pole_rad_s, hydraulic_pole_rad_s : the two roots (slow, fast)
    valve_pole_rad_s : -1/tau
    """

    omega_h_rad_s: float
    delta_h: float
    kq_m3_s_v: float
    kc_m3_s_pa: float
    kce_m3_s_pa: float
    a1_rad_s: float
    a0_rad2_s2: float
    omega_n_rad_s: float
    zeta: float
    mechanical_pole_rad_s: float
    hydraulic_pole_rad_s: float
    valve_pole_rad_s: float

    def to_dict(self) -> dict:
        return {k: getattr(self, k) for k in self.__dataclass_fields__}


def hydraulics(plant: LinearPlant) -> Hydraulics:
    """`Hydraulics` of a linearised plant (from its Jacobian and from theory)."""
    P, f, A = plant.params, plant.scaling.factors, plant.A
    c_h = 4 * P.Kh / P.Vc
    # A is in scaled units: dp'/dp is scale-free, dp'/dq carries f[3]/f[2].
    kce = -A[2, 2] / c_h
    kc = kce - P.Le
    dq_flow = A[2, 3] * f[2] / (f[3] * c_h)  # dQ/dq (pressure-drop factor)
    block = A[1:3, 1:3]
    a1, a0 = -float(np.trace(block)), float(np.linalg.det(block))
    roots = np.sort(np.roots([1.0, a1, a0]).real) if a0 > 0 else (math.nan, math.nan)
    omega_h = math.sqrt(4 * P.Kh * P.Vm**2 / (P.Vc * P.J))
    delta_h = kce / P.Vm * math.sqrt(P.Kh * P.J / P.Vc) + P.B / (4 * P.Vm) * math.sqrt(
        P.Vc / (P.Kh * P.J)
    )
    wn = math.sqrt(a0) if a0 > 0 else math.nan
    return Hydraulics(
        omega_h_rad_s=omega_h,
        delta_h=delta_h,
        kq_m3_s_v=dq_flow * P.Kx * plant.valve_slope,
        kc_m3_s_pa=kc,
        kce_m3_s_pa=kce,
        a1_rad_s=a1,
        a0_rad2_s2=a0,
        omega_n_rad_s=wn,
        zeta=a1 / (2 * wn) if a0 > 0 else math.nan,
        mechanical_pole_rad_s=float(roots[1]),
        hydraulic_pole_rad_s=float(roots[0]),
        valve_pole_rad_s=-1.0 / P.tau,
    )


def locus_system(plant: LinearPlant, vary: str, fixed: float) -> ct.StateSpace:
    """L0 with closed-loop characteristic ``1 + gain*L0(s) = 0`` for the varied gain.

    ``vary="kp"``: the velocity loop (Kd = fixed) is closed inside L0 and the
    position path per unit Kp is the output; ``vary="kd"`` the other way round.
    """
    if vary not in ("kp", "kd"):
        raise ValueError(f"vary = {vary!r} must be 'kp' or 'kd'")
    kp, kd = (0.0, fixed) if vary == "kp" else (fixed, 0.0)
    K_fixed = feedback_gain(plant, kp, kd)
    K_unit = feedback_gain(plant, 1.0, 0.0) if vary == "kp" else feedback_gain(plant, 0.0, 1.0)
    b = plant.B[:, :1]
    return ct.ss(plant.A - b @ K_fixed, b, K_unit, 0.0, name=f"L0_{vary}")


def gain_locus(plant: LinearPlant, vary: str, fixed: float, gains: np.ndarray) -> Locus:
    """Root locus over Kp (Kd fixed) or over Kd (Kp fixed), with python-control."""
    gains = np.asarray(gains, dtype=float)
    if gains.ndim != 1 or gains.size == 0 or np.any(gains < 0) or not np.all(np.isfinite(gains)):
        raise ValueError(f"gains must be a non-empty 1-D array of numbers >= 0, got {gains}")
    L0 = locus_system(plant, vary, fixed)
    data = ct.root_locus_map(L0, gains)
    return Locus(vary, float(fixed), gains, np.asarray(data.loci), L0.poles(), L0.zeros())


def hold_reference(op: OperatingPoint, params: Params, kp: float, kd: float) -> float:
    """Load-angle reference [rad] at which the P/PD loop holds ``op`` (u = op.u).

    From ``u = Ka*(Kp*Ks*(ref - theta/n) - Kd*Kt*omega)``; at a slewing point
    the reference must ramp at omega/n from this value.
    """
    if kp <= 0:
        raise ValueError(f"kp = {kp} must be > 0 to hold an operating point in closed loop")
    theta, omega = op.x[0], op.x[1]
    return theta / params.n + (op.u / params.Ka + kd * params.Kt * omega) / (kp * params.Ks)


@dataclass(frozen=True)
class StepComparison:
    """Linear vs exact nonlinear closed-loop response to a small step about a point.

    Attributes
    ----------
    t : (N+1,) [s]; y_linear, y_nonlinear : (N+1,) load-angle deviation [rad]
    amplitude : step size [rad]; max_abs_error : max |y_nonlinear - y_linear| [rad]
    relative_error : max_abs_error / |amplitude|
    operating_point : description; friction_events : stick/slip events in the run
    max_abs_du : largest |u - u_op| reached [V]
    """

    t: np.ndarray
    y_linear: np.ndarray
    y_nonlinear: np.ndarray
    amplitude: float
    max_abs_error: float
    relative_error: float
    operating_point: str
    friction_events: int
    max_abs_du: float

    def to_dict(self) -> dict:
        d = {k: getattr(self, k) for k in self.__dataclass_fields__}
        for k in ("t", "y_linear", "y_nonlinear"):
            d.pop(k)
        return d


def step_comparison(
    params: Params,
    kp: float,
    kd: float,
    amplitude: float,
    t_final: float,
    op: OperatingPoint | OperatingSpec | None = None,
    *,
    dt: float = 1e-3,
) -> StepComparison:
    """Small reference step about an operating point: linear model vs exact `simulate`.

    At rest the reference steps from the holding value; at a slewing point the
    reference ramps at omega/n and steps by ``amplitude`` on top. The
    nonlinear deviation is theta_load minus the steady motion of the point.
    `simulate` has no load-torque input, so the point must have t_load = 0.
    """
    if not isinstance(op, OperatingPoint):
        op = trim(params, op)
    if op.t_load != 0.0:
        raise ValueError(
            f"step_comparison needs t_load = 0 (simulate has no load input), got {op.t_load:g} N m"
        )
    r0 = hold_reference(op, params, kp, kd)
    omega0 = float(op.x[1])
    ref = (
        step(amplitude, initial=r0)
        if omega0 == 0
        else ramp(omega0 / params.n, initial=r0 + amplitude)
    )
    res = simulate(params, kp, kd, ref, t_final, dt=dt, x0=op.x)
    y_nl = res.position - (op.x[0] + omega0 * res.t) / params.n
    T = reference_path(linearize(params, op), kp, kd)
    y_lin = np.asarray(ct.forced_response(T, res.t, amplitude * np.ones_like(res.t)).outputs)
    err = float(np.max(np.abs(y_nl - y_lin)))
    return StepComparison(
        t=res.t,
        y_linear=y_lin,
        y_nonlinear=y_nl,
        amplitude=float(amplitude),
        max_abs_error=err,
        relative_error=err / abs(amplitude),
        operating_point=op.spec.describe(),
        friction_events=len(res.events),
        max_abs_du=float(np.max(np.abs(res.u - op.u))),
    )


def linearization_record(plant: LinearPlant, kp: float, kd: float) -> dict:
    """Everything ``linearization.json`` holds about one linearisation (JSON-able)."""
    siso = plant.siso()
    cl = closed_loop(plant, kp, kd)
    hyd = hydraulics(plant)
    P = plant.params
    return {
        "model": "flow form: states theta, omega, p_load, q; x_SI = scale_factors * x_scaled",
        "operating_point": {**plant.op.to_dict(), "theta_load_rad": float(plant.op.x[0] / P.n)},
        "regime": plant.op.regime.describe(),
        "linearization_notes": list(plant.kinks),
        "valve_slope_dVx_du": plant.valve_slope,
        "flow_sign": plant.flow_sign,
        "friction_side": plant.friction,
        "scaling": plant.scaling.name,
        "scale_factors_SI": list(plant.scaling.factors),
        "states": list(plant.sys.state_labels),
        "state_units": list(plant.state_units),
        "inputs": list(plant.sys.input_labels),
        "input_units": ["V", "N m"],
        "outputs": list(plant.sys.output_labels),
        "output_units": list(plant.output_units),
        "A": plant.A,
        "B": plant.B,
        "C": plant.C,
        "D": plant.D,
        "poles_rad_s": _complex_list(np.linalg.eigvals(plant.A)),
        "zeros_u_to_theta_load": _complex_list(siso.zeros()),
        "dc_gain_u_to_omega_rad_s_per_V": _dc_omega(plant),
        "omega_h_rad_s": hyd.omega_h_rad_s,
        "delta_h": hyd.delta_h,
        "hydraulics": hyd.to_dict(),
        "controller": {"kp": kp, "kd": kd, "law": "u = Ka*(Kp*Ks*(ref - theta/n) - Kd*Kt*omega)"},
        "closed_loop": {
            "A": cl.A,
            "B": cl.B,
            "C": cl.C,
            "D": cl.D,
            "inputs": list(cl.input_labels),
            "outputs": list(cl.output_labels),
            "poles_rad_s": _complex_list(np.linalg.eigvals(cl.A)),
        },
        "margins": margins_of(plant, kp, kd).to_dict(),
    }


def _dc_omega(plant: LinearPlant) -> float | None:
    """Steady speed per volt (finite unless stuck or B = Le = 0)."""
    sub = plant.A[1:, 1:]
    if abs(np.linalg.det(sub)) < 1e-300:
        return None
    x = -np.linalg.solve(sub, plant.B[1:, :1])
    return float(x[0, 0] * plant.scaling.factors[1])


def _complex_list(values) -> list[list[float]]:
    """Sorted by real part, as [re, im] pairs."""
    return [[float(v.real), float(v.imag)] for v in sorted(np.atleast_1d(values), key=_key)]


def _key(c: complex) -> tuple[float, float]:
    return (float(np.real(c)), float(np.imag(c)))
