"""Exact linearisation of the servo at an operating point, in scaled states.

The Jacobians come from CasADi AD on the flow-form equations *restricted to
one branch* of every nonlinearity (valve slope dVx/du, flow-direction sign in
the pressure-drop factor, friction slipping or stuck). On a branch the
equations are smooth, so the derivative is exact; the branch is the one the
operating point lies on, and at a kink (deadband edge, zero speed with
Coulomb friction, saturation edge, q = 0 with p_load != 0) the side chosen in
the `OperatingSpec` -- never the 0.5-weighted tie CasADi's AD returns for
``fmin``/``fmax`` at a corner. Each such choice is written in `LinearPlant.kinks`.

Scaling: in SI the A matrix spans ~1e-3 .. 3e14 (4*Kh/Vc) and python-control's
ss -> tf conversion (used by ``margin``) returns nonsense on it. States are
therefore expressed in the units of a `Scaling` (default: rad, rad/s, MPa,
L/min), i.e. ``z = x / factors``; the unit of every named state is recorded.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import casadi as ca
import control as ct
import numpy as np

from ehopt.linear.rotary.operating_points import OperatingPoint, OperatingSpec, trim
from ehopt.model.families.rotary_params import Params
from ehopt.model.families.rotary_servo import param_symbols

STATE_NAMES = ("theta", "omega", "p_load", "q")
INPUT_NAMES = ("u", "t_load")
INPUT_UNITS = ("V", "N m")
OUTPUT_NAMES = ("theta_load", "omega", "p_load")


@dataclass(frozen=True)
class Scaling:
    """State units for linear analysis: one scaled unit of state i is ``factors[i]`` SI."""

    name: str
    factors: tuple[float, float, float, float]
    units: tuple[str, str, str, str]

    def __post_init__(self) -> None:
        if len(self.factors) != 4 or not all(math.isfinite(f) and f > 0 for f in self.factors):
            raise ValueError(f"Scaling {self.name!r}: factors {self.factors} must be 4 positive")


SCALINGS = {
    "MPa_Lmin": Scaling("MPa_Lmin", (1.0, 1.0, 1e6, 1e-3 / 60), ("rad", "rad/s", "MPa", "L/min")),
    "bar_1e-4": Scaling(
        "bar_1e-4", (1.0, 100.0, 1e5, 1e-4), ("rad", "100 rad/s", "bar", "1e-4 m^3/s")
    ),
}
DEFAULT_SCALING = SCALINGS["MPa_Lmin"]


@dataclass(frozen=True)
class LinearPlant:
    """Open-loop plant linearised at an operating point.

    Attributes
    ----------
    sys : `control.StateSpace`, states `STATE_NAMES` in `state_units`, inputs
        ``u`` (amplifier output = valve drive voltage before saturation, V) and
        ``t_load`` (N m), outputs ``theta_load`` (rad), ``omega`` (rad/s),
        ``p_load`` (unit of the scaled pressure state)
    A, B, C, D : (4,4), (4,2), (3,4), (3,2) matrices of ``sys``
    state_units, output_units : units of the scaled states and outputs
    valve_slope : dVx/du used (1 on the open valve, 0 inside deadband/saturation)
    flow_sign : flow-direction sign used in sqrt(1 - sign*p_load/Ps)
    friction : ``"slip"`` (Coulomb torque constant) or ``"stuck"`` (omega' = 0)
    kinks : one note per kink met, naming the one-sided linearisation used
    """

    sys: ct.StateSpace
    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    D: np.ndarray
    state_units: tuple[str, ...]
    output_units: tuple[str, ...]
    scaling: Scaling
    op: OperatingPoint
    params: Params
    valve_slope: float
    flow_sign: int
    friction: str
    kinks: tuple[str, ...]

    def siso(self) -> ct.StateSpace:
        """Valve drive voltage u [V] -> load angle theta_load [rad]."""
        return ct.ss(self.A, self.B[:, :1], self.C[:1], self.D[:1, :1], **_names("u", "theta_load"))

    def describe(self) -> str:
        return f"{self.op.spec.describe()}; {self.op.regime.describe()}"


def _names(inp, out, states=STATE_NAMES) -> dict:
    return {"inputs": inp, "outputs": out, "states": list(states)}


@lru_cache(maxsize=4)
def _jacobian_function() -> ca.Function:
    """(z, u, t_load, u0, vx0, slope, flow_sign, slip, m, p, scale) -> (A, B, zdot).

    Flow-form equations on one branch: Vx = vx0 + slope*(u - u0); pressure-drop
    factor with a fixed flow sign; friction torque Tc*m held constant when
    slipping (slip = 1) or omega' = 0 when stuck (slip = 0).
    """
    z, u, t = ca.SX.sym("z", 4), ca.SX.sym("u"), ca.SX.sym("t_load")
    u0, vx0, slope, s, slip, m = (ca.SX.sym(n) for n in ("u0", "vx0", "slope", "s", "slip", "m"))
    par, scale = ca.SX.sym("p", len(Params.names())), ca.SX.sym("scale", 4)
    P = param_symbols(par)
    x = z * scale
    omega, p_load, q = x[1], x[2], x[3]
    vx = vx0 + slope * (u - u0)
    flow = q * ca.sqrt(1 - s * p_load / P["Ps"])
    xdot = ca.vertcat(
        omega,
        slip * (P["Vm"] * p_load - P["B"] * omega - t - P["Tc"] * m) / P["J"],
        4 * P["Kh"] / P["Vc"] * (flow - P["Vm"] * omega - P["Le"] * p_load),
        (P["Kx"] * vx - q) / P["tau"],
    )
    zdot = xdot / scale
    w = ca.vertcat(u, t)
    return ca.Function(
        "servo_branch_jac",
        [z, u, t, u0, vx0, slope, s, slip, m, par, scale],
        [ca.jacobian(zdot, z), ca.jacobian(zdot, w), zdot],
    )


def _branch(params: Params, op: OperatingPoint) -> tuple[float, int, str, list[str]]:
    """Valve slope, flow sign, friction side and kink notes for an operating point."""
    spec, reg, notes = op.spec, op.regime, []
    u, beta, umax = op.u, params.beta, params.u_max
    if reg.valve in ("deadband", "deadband edge"):
        slope = 1.0 if spec.deadband == "outside" else 0.0
        where = "inside" if reg.valve == "deadband" else "at the edge of"
        notes.append(
            f"valve {where} the deadband (|u| = {abs(u):.4g} V, beta = {beta:g} V): linearised on "
            f"the {spec.deadband} branch, dVx/du = {slope:g} (deadband='{spec.deadband}')"
        )
    elif reg.valve == "saturation edge":
        slope = 1.0 if spec.saturation == "inside" else 0.0
        notes.append(
            f"amplifier at the saturation edge (|u| = u_max = {umax:g} V): linearised on the "
            f"{spec.saturation} side, dVx/du = {slope:g} (saturation='{spec.saturation}')"
        )
    elif reg.valve == "saturated":
        slope = 0.0
        notes.append(
            f"amplifier saturated (|u| = {abs(u):.4g} V > u_max = {umax:g} V): dVx/du = 0, "
            "the valve input has no small-signal effect (loop through the valve is open)"
        )
    else:
        slope = 1.0
    omega, p_load, q = op.x[1], op.x[2], op.x[3]
    if omega == 0.0:
        friction = spec.friction
        if friction == "slip":
            notes.append(
                "zero speed with Coulomb friction: linearised on the slip side, friction torque "
                "held constant (d(Tc*sign(omega))/domega = 0), the shaft free to move "
                "(friction='stuck' gives omega' = 0 instead)"
            )
        else:
            notes.append(
                "zero speed with Coulomb friction: linearised on the stuck side, omega' = 0 "
                "(the shaft does not move for small inputs; friction='slip' frees it)"
            )
    else:
        friction = "slip"
        if spec.friction == "stuck":
            notes.append(f"friction='stuck' not applicable: the point slips at {omega:.4g} rad/s")
    if q != 0.0:
        flow_sign = 1 if q > 0 else -1
    else:
        flow_sign = 1 if spec.flow == "+" else -1
        if p_load != 0.0:
            notes.append(
                f"valve at null flow with p_load = {p_load:.4g} Pa: the pressure-drop factor "
                f"sqrt(1 -/+ p_load/Ps) jumps with the flow direction; linearised on the "
                f"'{spec.flow}' side (flow='{spec.flow}')"
            )
    return slope, flow_sign, friction, notes


def linearize(
    params: Params,
    op: OperatingPoint | OperatingSpec | None = None,
    scaling: Scaling = DEFAULT_SCALING,
) -> LinearPlant:
    """Linearise the open-loop plant (exact CasADi Jacobians) at an operating point.

    Parameters
    ----------
    params : plant parameters
    op : a trimmed `OperatingPoint`, a spec to trim, or None (at rest, see `trim`)
    scaling : units of the linear states

    Returns
    -------
    LinearPlant
    """
    if not isinstance(op, OperatingPoint):
        op = trim(params, op)
    slope, flow_sign, friction, notes = _branch(params, op)
    slip = 1.0 if friction == "slip" else 0.0
    m = float(np.sign(op.x[1])) if op.x[1] != 0 else 0.0
    f = np.asarray(scaling.factors)
    A, B, _ = (
        np.asarray(v, dtype=float)
        for v in _jacobian_function()(
            op.x / f, op.u, op.t_load, op.u, op.vx, slope, flow_sign, slip, m,
            params.to_vector(), f,
        )
    )  # fmt: skip
    if not (np.all(np.isfinite(A)) and np.all(np.isfinite(B))):
        raise ValueError(f"linearisation at {op.spec.describe()!r} is not finite: A = {A}")
    C = np.zeros((3, 4))
    C[0, 0] = f[0] / params.n
    C[1, 1] = f[1]
    C[2, 2] = 1.0
    D = np.zeros((3, 2))
    out_units = ("rad", "rad/s", scaling.units[2])
    sys = ct.ss(A, B, C, D, **_names(list(INPUT_NAMES), list(OUTPUT_NAMES)), name="plant")
    return LinearPlant(
        sys, A, B, C, D, scaling.units, out_units, scaling, op, params, slope, flow_sign,
        friction, tuple(notes),
    )  # fmt: skip


def feedback_gain(plant: LinearPlant, kp: float, kd: float) -> np.ndarray:
    """Row K (1, 4) on scaled states with ``u = -K z + Ka*Kp*Ks*ref`` (paper controller)."""
    P, f = plant.params, plant.scaling.factors
    return P.Ka * np.array([[kp * P.Ks / P.n * f[0], kd * P.Kt * f[1], 0.0, 0.0]])


def loop_transfer(plant: LinearPlant, kp: float, kd: float) -> ct.StateSpace:
    """Loop transfer L(s) = K (sI - A)^-1 B_u, loop broken at the valve input.

    Input: voltage injected at the valve input [V]; output: the controller's
    return, sign-flipped so that the closed loop is ``1 + L`` (negative feedback).
    """
    K = feedback_gain(plant, kp, kd)
    return ct.ss(plant.A, plant.B[:, :1], K, 0.0, **_names("u_injected", "u_return"), name="L")


def closed_loop(plant: LinearPlant, kp: float, kd: float) -> ct.StateSpace:
    """P (kd = 0) or PD closed loop: inputs ref (load angle, rad) and t_load (N m).

    Outputs ``theta_load`` [rad] and ``u`` [V], the amplifier output (deviations
    from the operating point).
    """
    P = plant.params
    K = feedback_gain(plant, kp, kd)
    A = plant.A - plant.B[:, :1] @ K
    b_ref = plant.B[:, :1] * (P.Ka * kp * P.Ks)
    B = np.hstack([b_ref, plant.B[:, 1:]])
    C = np.vstack([plant.C[:1], -K])
    D = np.array([[0.0, 0.0], [P.Ka * kp * P.Ks, 0.0]])
    return ct.ss(A, B, C, D, **_names(["ref", "t_load"], ["theta_load", "u"]), name="closed_loop")


def reference_path(plant: LinearPlant, kp: float, kd: float) -> ct.StateSpace:
    """SISO closed loop ref [rad] -> theta_load [rad]."""
    cl = closed_loop(plant, kp, kd)
    return ct.ss(cl.A, cl.B[:, :1], cl.C[:1], cl.D[:1, :1], **_names("ref", "theta_load"))


@dataclass(frozen=True)
class Margins:
    """Stability margins of the loop broken at the valve input, and closed-loop facts.

    Attributes
    ----------
    kp, kd : gains
    gain_margin : ratio (inf when the phase never crosses -180 deg)
    gain_margin_db : 20*log10(gain_margin)
    phase_margin_deg : deg (inf when |L| never crosses 1)
    gain_crossover_rad_s : where |L| = 1 (phase margin measured), NaN if none
    phase_crossover_rad_s : where arg L = -180 deg (gain margin measured), NaN if none
    stability_margin : min |1 + L(jw)| (distance of the Nyquist curve from -1)
    bandwidth_rad_s : -3 dB bandwidth of ref -> theta_load (closed loop); NaN when
        kp = 0 or the loop is open at the point (shaft stuck or amplifier saturated)
    stable : all closed-loop poles in the open left half plane
    closed_loop_poles : rad/s
    operating_point, regime : text of the point and its regime
    linearization : notes on the one-sided linearisations used at kinks
    scaling : name of the state scaling
    """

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
    regime: str
    linearization: tuple[str, ...]
    scaling: str

    def to_dict(self) -> dict:
        d = {k: getattr(self, k) for k in self.__dataclass_fields__}
        d["closed_loop_poles"] = [[p.real, p.imag] for p in self.closed_loop_poles]
        d["linearization"] = list(self.linearization)
        return d


def margins_of(plant: LinearPlant, kp: float, kd: float, *, bandwidth: bool = True) -> Margins:
    """`Margins` of the paper controller on a linearised plant; ``bandwidth=False`` leaves
    ``bandwidth_rad_s`` NaN (python-control's bandwidth search costs ~60 ms, more than
    the margins, and callers after a phase margin or a crossover do not need it)."""
    L = loop_transfer(plant, kp, kd)
    gm, pm, sm, wpc, wgc, _ = ct.stability_margins(L)
    poles = np.linalg.eigvals(closed_loop(plant, kp, kd).A)
    loop_open = plant.valve_slope == 0 or plant.friction == "stuck"
    skip = loop_open or kp == 0 or not bandwidth
    bw = math.nan if skip else float(ct.bandwidth(reference_path(plant, kp, kd)))
    gm = float(gm)
    return Margins(
        kp=float(kp),
        kd=float(kd),
        gain_margin=gm,
        gain_margin_db=20 * math.log10(gm) if gm > 0 else -math.inf,
        phase_margin_deg=float(pm),
        gain_crossover_rad_s=float(wgc),
        phase_crossover_rad_s=float(wpc),
        stability_margin=float(sm),
        bandwidth_rad_s=bw,
        stable=bool(np.all(poles.real < 0)),
        closed_loop_poles=tuple(complex(p) for p in sorted(poles, key=lambda c: c.real)),
        operating_point=plant.op.spec.describe(),
        regime=plant.op.regime.describe(),
        linearization=plant.kinks,
        scaling=plant.scaling.name,
    )


@lru_cache(maxsize=64)
def _plant_cached(params: Params, op, scaling: Scaling) -> LinearPlant:
    return linearize(params, op, scaling)


def loop_margins(
    params: Params, kp: float, kd: float, op: OperatingSpec | OperatingPoint | None = None, *,
    scaling: Scaling = DEFAULT_SCALING, bandwidth: bool = True,
) -> Margins:  # fmt: skip
    """Margins of the loop broken at the valve input (amplifier output).

    The default operating point is the nominal one: at rest, p_load = 0,
    valve at null, no load torque; zero speed is a friction kink and the
    slip-side linearisation is used (Coulomb friction acts as a constant
    torque, its derivative is 0), so the plant is the frictionless one. With a
    deadband (beta > 0) the outside (open-valve, dVx/du = 1) branch is used.
    Computed with python-control on scaled states.

    Parameters
    ----------
    params : plant parameters
    kp, kd : position and velocity-feedback gains (kd = 0: P-control)
    op : operating-point spec or trimmed point (None: nominal, see above)
    scaling : state units used for the linear analysis
    bandwidth : compute the closed-loop bandwidth (False: NaN, see `margins_of`)

    Returns
    -------
    Margins
    """
    for name, g in (("kp", kp), ("kd", kd)):
        if isinstance(g, bool) or not isinstance(g, (int, float, np.number)) or not g >= 0:
            raise ValueError(f"{name} = {g!r} must be a finite number >= 0")
        if not math.isfinite(g):
            raise ValueError(f"{name} = {g!r} must be finite")
    if isinstance(op, OperatingPoint):
        plant = linearize(params, op, scaling)
    else:
        plant = _plant_cached(
            params, op if op is not None else OperatingSpec(name="nominal"), scaling
        )
    return margins_of(plant, kp, kd, bandwidth=bandwidth)


def delayed_phase_margins(
    params: Params,
    kp: np.ndarray,
    kd: np.ndarray,
    delay_s: float = 0.0,
    w: np.ndarray | None = None,
) -> np.ndarray:
    """Phase margins [deg] of many PD gains at once, the loop delayed by ``delay_s``.

    The loop of `loop_margins` (nominal operating point, broken at the valve input)
    is linear in the gains, ``L0(jw) = kp La(jw) + kd Lb(jw)``: ``La`` and ``Lb`` are
    evaluated once on the frequency grid ``w`` (default 4000 points, log-spaced over
    1e-2 to 1e5 rad/s). The gain crossovers are where ``|L0|`` crosses 1 between grid
    points (interpolated linearly in log w); the margin is the smallest
    ``180 + arg L0 - w delay`` there [deg], the phase unwrapped along w (no wrapping:
    a delay that eats more than the margin gives a negative number, as
    ``loop_margins(...).phase_margin_deg - degrees(wc * delay)`` does). Where ``|L0|``
    never crosses 1, the margin is inf. It does not check closed-loop stability.

    Parameters
    ----------
    params : plant parameters; kp, kd : (n,) gains; delay_s : pure delay [s]
    w : frequency grid [rad/s], increasing

    Returns
    -------
    (n,) phase margins [deg]
    """
    plant = _plant_cached(params, OperatingSpec(name="nominal"), DEFAULT_SCALING)
    ka = feedback_gain(plant, 1.0, 0.0).ravel()
    kb = feedback_gain(plant, 0.0, 1.0).ravel()
    return loop_phase_margins(plant.A, plant.B[:, :1], ka, kb, kp, kd, delay_s, w)


def loop_phase_margins(
    A: np.ndarray,
    b: np.ndarray,
    ka: np.ndarray,
    kb: np.ndarray,
    kp: np.ndarray,
    kd: np.ndarray,
    delay_s: float = 0.0,
    w: np.ndarray | None = None,
    first_only: bool = False,
) -> np.ndarray:
    """Phase margins [deg] of the loop ``(kp ka + kd kb) (jwI - A)^-1 b`` delayed by ``delay_s``.

    The computation of `delayed_phase_margins` on a given linear loop: ``A`` (n, n),
    ``b`` (n, 1) from the valve input, ``ka``, ``kb`` (n,) the feedback rows of unit Kp
    and unit Kd (any family's, on its scaled states). ``first_only``: the margin at the
    lowest gain crossover only (the crossings a resonance adds above it are a modulus
    margin's to bound: there the unwrapped phase has turned by more than a revolution).
    """
    w = np.geomspace(1e-2, 1e5, 4000) if w is None else np.asarray(w, dtype=float)
    n = A.shape[0]
    g = np.stack([np.linalg.solve(1j * wk * np.eye(n) - A, b)[:, 0] for wk in w])  # (m, n)
    la = g @ ka
    lb = g @ kb
    kp, kd = np.atleast_1d(np.asarray(kp, float)), np.atleast_1d(np.asarray(kd, float))
    L = kp[:, None] * la[None, :] + kd[:, None] * lb[None, :]
    mag = np.log(np.abs(L))
    phase = np.degrees(np.unwrap(np.angle(L), axis=1) - w[None, :] * delay_s)
    out = np.full(len(kp), np.inf)
    cross = np.signbit(mag[:, :-1]) != np.signbit(mag[:, 1:])
    seen = np.zeros(len(kp), dtype=bool)
    for i, k in zip(*np.nonzero(cross), strict=True):  # row-major: each row's lowest first
        if first_only and seen[i]:
            continue
        seen[i] = True
        f = mag[i, k] / (mag[i, k] - mag[i, k + 1])  # where log|L0| = 0 between k and k+1
        out[i] = min(out[i], 180.0 + phase[i, k] + f * (phase[i, k + 1] - phase[i, k]))
    return out
