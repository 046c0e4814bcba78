"""Operating points of the servo: trim (steady state) for user-given conditions.

A steady state of the open-loop plant (flow form, states theta, omega,
p_load, q) has ``omega' = p_load' = q' = 0``; theta is free (it ramps when
omega != 0) and is set by the ``theta`` condition. With five unknowns
(omega, p_load, q, valve drive Vx, load torque t_load) and three balance
equations, two conditions fix a point. Conditions are any two of

- ``u`` amplifier voltage [V] (before saturation; sets the valve opening),
- ``omega`` steady motor speed [rad/s],
- ``p_load`` load pressure [Pa],
- ``t_load`` external load torque [N m] (defaults to 0 when only one other
  condition is given; with none at all the point is at rest, valve at null).

The equations are smooth on each *branch* (flow direction sign(q), friction
stuck or slipping forward/backward). `trim` solves every admissible branch
with CasADi's Newton rootfinder on scaled unknowns, keeps the solutions that
are consistent with their own branch and reports the regime: inside/outside
the valve deadband, amplifier saturated or not, friction stuck or slipping.

At rest with friction the stuck set is an interval (any load pressure with
``|Vm*p_load - t_load| <= Tc`` is at rest); when the conditions leave it
open (``omega = 0`` given), the point with zero friction torque is taken.

The kink sides (which one-sided derivative the linearisation uses) are part
of the `OperatingSpec` and are reported by `ehopt.linear.linearization`.
"""

from __future__ import annotations

import math
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from functools import lru_cache
from importlib import resources
from pathlib import Path

import casadi as ca
import numpy as np

from ehopt.model.families.rotary_params import Params
from ehopt.model.families.rotary_servo import param_symbols

CONDITIONS = ("u", "omega", "p_load", "t_load")
CONDITION_UNITS = {"u": "V", "omega": "rad/s", "p_load": "Pa", "t_load": "N m", "theta": "rad"}
SIDES = {
    "deadband": ("outside", "inside"),
    "saturation": ("inside", "outside"),
    "friction": ("slip", "stuck"),
    "flow": ("+", "-"),
}
# Scales of the trim unknowns [omega, p_load, q, Vx, t_load]: all O(1) in the solver.
_Z_SCALE = np.array([100.0, 1e6, 1e-4, 1.0, 1.0])
_REL_TOL = 1e-12


class TrimError(ValueError):
    """The requested operating point does not exist or is ill-posed (says why)."""


@dataclass(frozen=True)
class OperatingSpec:
    """A requested operating point: conditions plus the kink sides to linearise on.

    Attributes
    ----------
    name, description : label for reports
    u, omega, p_load, t_load : conditions (SI, see module doc); None = free
    theta : motor shaft angle [rad] of the point (does not affect the plant)
    deadband : side used when ``|u| <= beta`` (beta > 0): ``"outside"`` (valve
        open, dVx/du = 1) or ``"inside"`` (dVx/du = 0)
    saturation : side used at the saturation edge ``|u| = u_max``: ``"inside"``
        (dVx/du = 1) or ``"outside"`` (0); beyond the edge the slope is 0
    friction : side used at omega = 0: ``"slip"`` (Coulomb torque held
        constant at its slip value, derivative 0, the motor is free to move) or
        ``"stuck"`` (omega' = 0, the shaft does not move)
    flow : flow-direction side used at q = 0 with p_load != 0, where the
        pressure-drop factor sqrt(1 -/+ p_load/Ps) jumps: ``"+"`` or ``"-"``
    """

    name: str = "custom"
    description: str = ""
    u: float | None = None
    omega: float | None = None
    p_load: float | None = None
    t_load: float | None = None
    theta: float = 0.0
    deadband: str = "outside"
    saturation: str = "inside"
    friction: str = "slip"
    flow: str = "+"

    def __post_init__(self) -> None:
        for key in (*CONDITIONS, "theta"):
            value = getattr(self, key)
            if value is None and key != "theta":
                continue
            if isinstance(value, bool) or not isinstance(value, (int, float, np.number)):
                raise TrimError(f"operating point {self.name!r}: {key} = {value!r} is not a number")
            if not math.isfinite(value):
                raise TrimError(f"operating point {self.name!r}: {key} = {value} is not finite")
            object.__setattr__(self, key, float(value))
        for key, allowed in SIDES.items():
            if getattr(self, key) not in allowed:
                raise TrimError(
                    f"operating point {self.name!r}: {key} = {getattr(self, key)!r} "
                    f"must be one of {allowed}"
                )
        given = self.given
        if len(given) > 2:
            raise TrimError(
                f"operating point {self.name!r}: over-determined, {sorted(given)} given; "
                f"a steady state is fixed by at most two of {CONDITIONS}"
            )

    @property
    def given(self) -> dict[str, float]:
        """The conditions that are set, ``{name: value}`` (SI)."""
        return {k: getattr(self, k) for k in CONDITIONS if getattr(self, k) is not None}

    def completed(self) -> dict[str, float]:
        """Exactly two conditions after the defaults (t_load = 0, then omega = 0)."""
        given = self.given
        if "t_load" not in given and len(given) < 2:
            given["t_load"] = 0.0
        if len(given) < 2:
            given["omega"] = 0.0
        return given

    def describe(self) -> str:
        """One line, e.g. ``slew: omega = 30 rad/s, t_load = 0 N m``."""
        conds = ", ".join(f"{k} = {v:g} {CONDITION_UNITS[k]}" for k, v in self.completed().items())
        return f"{self.name}: {conds}" + (f" ({self.description})" if self.description else "")


@dataclass(frozen=True)
class Regime:
    """Where an operating point lies relative to the nonlinearities.

    Attributes
    ----------
    valve : ``"deadband"``, ``"deadband edge"``, ``"linear"``, ``"saturation edge"``
        or ``"saturated"`` (amplifier voltage u against beta and u_max)
    friction : ``"stuck"``, ``"slipping +"`` or ``"slipping -"``
    flow_direction : ``"+"``, ``"-"`` or ``"none"`` (q = 0)
    in_deadband, saturated, stuck : the three flags in short
    friction_torque : friction torque at the point [N m] (|.| <= Tc when stuck)
    """

    valve: str
    friction: str
    flow_direction: str
    in_deadband: bool
    saturated: bool
    stuck: bool
    friction_torque: float

    def describe(self) -> str:
        return f"valve {self.valve}, friction {self.friction}, flow direction {self.flow_direction}"


@dataclass(frozen=True)
class OperatingPoint:
    """A trimmed steady state.

    Attributes
    ----------
    spec : the request (conditions and kink sides)
    x : (4,) state [theta rad, omega rad/s, p_load Pa, q m^3/s], SI
    u : amplifier voltage before saturation [V]
    vx : valve drive voltage after saturation and deadband [V]
    t_load : load torque [N m]
    regime : `Regime`
    residual : max |xdot / STATE_SCALE| of the exact model in its friction
        mode at the point (omega' and theta' excluded when slipping at speed)
    success : True (a failed trim raises `TrimError` instead)
    stats : solver details (branch, Newton iterations)
    """

    spec: OperatingSpec
    x: np.ndarray
    u: float
    vx: float
    t_load: float
    regime: Regime
    residual: float
    success: bool
    stats: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        """JSON-able summary with units."""
        theta, omega, p_load, q = (float(v) for v in self.x)
        return {
            "name": self.spec.name,
            "description": self.spec.description,
            "conditions": self.spec.completed(),
            "theta_rad": theta,
            "omega_rad_s": omega,
            "p_load_Pa": p_load,
            "q_m3_s": q,
            "u_V": self.u,
            "vx_V": self.vx,
            "t_load_Nm": self.t_load,
            "regime": {
                "valve": self.regime.valve,
                "friction": self.regime.friction,
                "flow_direction": self.regime.flow_direction,
                "in_deadband": self.regime.in_deadband,
                "saturated": self.regime.saturated,
                "stuck": self.regime.stuck,
                "friction_torque_Nm": self.regime.friction_torque,
            },
            "sides": {k: getattr(self.spec, k) for k in SIDES},
            "residual": self.residual,
            "success": self.success,
            "stats": self.stats,
        }


# --- parsing -------------------------------------------------------------------
def load_operating_points(path: str | Path | None = None) -> dict[str, OperatingSpec]:
    """Named operating points from TOML (default: shipped ``presets/operating_points.toml``).

    Each table ``[name]`` holds optional ``description``, conditions (SI numbers,
    see `CONDITIONS`, plus ``theta``) and kink sides (see `SIDES`).
    """
    if path is None:
        text = (resources.files("ehopt") / "presets" / "operating_points.toml").read_text()
        origin = "operating_points.toml"
    else:
        path = Path(path)
        if not path.is_file():
            raise TrimError(f"operating-point file {str(path)!r} does not exist")
        text, origin = path.read_text(), str(path)
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise TrimError(f"{origin}: invalid TOML: {err}") from None
    allowed = {"description", "theta", *CONDITIONS, *SIDES}
    specs = {}
    for name, entry in data.items():
        if not isinstance(entry, Mapping):
            raise TrimError(f"{origin}: [{name}] must be a table")
        unknown = set(entry) - allowed
        if unknown:
            raise TrimError(
                f"{origin}: [{name}] unknown key(s) {sorted(unknown)}; allowed: {sorted(allowed)}"
            )
        specs[name] = OperatingSpec(name=name, **entry)
    return specs


def parse_op(items: Sequence[str], path: str | Path | None = None) -> OperatingSpec:
    """Build a spec from CLI ``--op`` items: a preset name and/or ``key=value`` pairs.

    Examples: ``["rest"]``, ``["omega=30"]``, ``["loaded_hold", "friction=stuck"]``.
    Values of conditions are SI numbers; ``key=value`` overrides the preset.
    """
    presets = load_operating_points(path)
    spec = OperatingSpec(name="rest")
    changes: dict[str, object] = {}
    names = []
    for item in items:
        key, sep, raw = (s.strip() for s in item.partition("="))
        if not sep:
            if key not in presets:
                raise TrimError(
                    f"--op {item!r}: unknown operating point; named points: {sorted(presets)}"
                )
            spec = presets[key]
            names.append(key)
            continue
        if key in SIDES:
            changes[key] = raw
        elif key in (*CONDITIONS, "theta"):
            try:
                changes[key] = float(raw)
            except ValueError:
                raise TrimError(f"--op {item!r}: value {raw!r} of {key} is not a number") from None
        else:
            raise TrimError(
                f"--op {item!r}: unknown key {key!r}; use one of "
                f"{[*CONDITIONS, 'theta', *SIDES]} or a named point {sorted(presets)}"
            )
    if len(names) > 1:
        raise TrimError(f"--op: more than one named operating point given: {names}")
    if changes:
        label = ",".join(f"{k}={v}" for k, v in changes.items())
        if not names:
            spec = OperatingSpec(name="custom")
        spec = replace(spec, name=f"{spec.name}+{label}" if names else label, **changes)
    return spec


# --- solving ---------------------------------------------------------------------
@lru_cache(maxsize=64)
def _branch_solver(friction: str, flow_sign: int, conds: tuple[str, ...]) -> ca.Function:
    """Newton rootfinder for one branch: unknowns z = [omega, p, q, Vx, t] / _Z_SCALE.

    ``friction`` is ``"stuck"``, ``"slip+"`` or ``"slip-"``; ``conds`` names the
    two conditions (``"u"`` means Vx is given; ``"zero_friction"`` fixes the
    stuck point with Vm*p = t_load).
    """
    z = ca.SX.sym("z", 5)
    par = ca.SX.sym("p", len(Params.names()))
    vals = ca.SX.sym("vals", 2)
    linear = ca.SX.sym("linear")  # 1: pressure-drop factor set to 1 (start-up solve)
    P = param_symbols(par)
    omega, p, q, vx, t = (z[i] * _Z_SCALE[i] for i in range(5))
    factor = ca.sqrt(1 - flow_sign * p / P["Ps"])
    factor = linear + (1 - linear) * factor
    eqs = [(q * factor - P["Vm"] * omega - P["Le"] * p) / _Z_SCALE[2], (q - P["Kx"] * vx) / 1e-4]
    if friction == "stuck":
        eqs.append(omega / _Z_SCALE[0])
    else:
        m = 1.0 if friction == "slip+" else -1.0
        eqs.append(P["Vm"] * p - P["B"] * omega - P["Tc"] * m - t)
    index = {"omega": 0, "p_load": 1, "u": 3, "t_load": 4}
    for k, name in enumerate(conds):
        if name == "zero_friction":
            eqs.append(P["Vm"] * p - t)
        else:
            eqs.append(z[index[name]] - vals[k] / _Z_SCALE[index[name]])
    g = ca.vertcat(*eqs)
    return ca.rootfinder(
        "trim",
        "newton",
        {"x": z, "p": ca.vertcat(par, vals, linear), "g": g},
        {"error_on_fail": False, "abstol": 1e-13, "max_iter": 50, "show_eval_warnings": False},
    )


def valve_drive_value(u: float, params: Params) -> float:
    """Exact valve drive Vx [V] = deadband(saturation(u, u_max), beta)."""
    s = min(max(u, -params.u_max), params.u_max)
    return s - min(max(s, -params.beta), params.beta)


def _branches(cond: dict[str, float]) -> list[tuple[str, tuple[str, ...]]]:
    """(friction branch, condition names) pairs admissible for these conditions."""
    names = tuple(cond)
    if "omega" in cond:
        if cond["omega"] > 0:
            return [("slip+", names)]
        if cond["omega"] < 0:
            return [("slip-", names)]
        other = tuple(k for k in names if k != "omega")
        return [("stuck", (*other, "zero_friction"))]
    slips = [("slip+", names), ("slip-", names)]
    if {"u", "p_load"} <= set(cond):
        # At rest the valve opening alone fixes the load pressure (Q = Le*p_load):
        # giving both leaves the stuck branch over-determined, only slipping fits.
        return slips
    return [("stuck", names), *slips]


def trim(params: Params, spec: OperatingSpec | None = None, **conditions: float) -> OperatingPoint:
    """Find the steady state for a spec (or keyword conditions, SI units).

    Parameters
    ----------
    params : plant parameters
    spec : `OperatingSpec`; None builds one from ``conditions``
        (e.g. ``trim(p, omega=30.0)``); both given: conditions override spec

    Returns
    -------
    OperatingPoint

    Raises
    ------
    TrimError saying why when no consistent steady state exists (load beyond
    the stall torque Ps*Vm, speed beyond the saturated valve's reach, ...).
    """
    if spec is None:
        spec = OperatingSpec(**conditions)
    elif conditions:
        spec = replace(spec, **conditions)
    cond = spec.completed()
    _precheck(params, spec, cond)
    vx_given = valve_drive_value(cond["u"], params) if "u" in cond else None
    solutions, reasons, iters = [], [], 0
    for friction, names in _branches(cond):
        vals = [vx_given if k == "u" else cond.get(k, 0.0) for k in names if k != "zero_friction"]
        vals = (vals + [0.0, 0.0])[:2]
        for flow_sign in (1, -1):
            solver = _branch_solver(friction, flow_sign, names)
            w = np.concatenate([params.to_vector(), vals])
            z0 = np.asarray(solver(np.zeros(5), np.append(w, 1.0))).ravel()
            z = np.asarray(solver(z0, np.append(w, 0.0))).ravel()
            iters += solver.stats()["iter_count"]
            if not solver.stats()["success"] or not np.all(np.isfinite(z)):
                reasons.append(
                    f"{friction}/flow {flow_sign:+d}: Newton {solver.stats()['return_status']}"
                )
                continue
            why = _inconsistent(z * _Z_SCALE, friction, flow_sign, params)
            if why:
                reasons.append(f"{friction}/flow {flow_sign:+d}: {why}")
            else:
                solutions.append((z * _Z_SCALE, friction, flow_sign))
    unique = _dedupe(solutions)
    if not unique:
        raise TrimError(
            f"operating point {spec.describe()!r} cannot be trimmed: no steady state is "
            f"consistent with its own regime ({'; '.join(reasons)})"
        )
    if len(unique) > 1:
        raise TrimError(
            f"operating point {spec.describe()!r} is ambiguous: {len(unique)} steady states "
            f"({[s[1] for s in unique]}); add a condition"
        )
    (omega, p, q, vx, t), friction, flow_sign = unique[0]
    # Put the given values back exactly (Newton leaves ~1e-16 relative noise on them).
    omega = 0.0 if friction == "stuck" else cond.get("omega", omega)
    p, t = cond.get("p_load", p), cond.get("t_load", t)
    vx = vx_given if vx_given is not None else vx
    u = cond["u"] if "u" in cond else _voltage_for(vx, params, spec)
    x = np.array([spec.theta, omega, p, q])
    regime = _regime(params, u, x, t, friction)
    stats = {"branch": friction, "flow_sign": flow_sign, "newton_iterations": iters}
    return OperatingPoint(
        spec,
        x,
        float(u),
        float(vx),
        float(t),
        regime,
        _residual(params, x, vx, t, regime),
        True,
        stats,
    )


def _precheck(params: Params, spec: OperatingSpec, cond: dict[str, float]) -> None:
    """Clear errors for requests no branch can meet, before any solver runs."""
    stall = params.Ps * params.Vm
    if "p_load" in cond and abs(cond["p_load"]) >= params.Ps:
        raise TrimError(
            f"operating point {spec.name!r}: p_load = {cond['p_load']:g} Pa must be below the "
            f"supply pressure Ps = {params.Ps:g} Pa in magnitude"
        )
    if "t_load" in cond:
        t = cond["t_load"]
        # Slipping against the load needs Vm*p = t + B*omega + Tc*m with |p| < Ps; at best
        # friction helps hold it (stuck), so beyond Ps*Vm + Tc nothing can hold the load.
        if abs(t) >= stall + params.Tc:
            raise TrimError(
                f"operating point {spec.name!r}: load torque t_load = {t:g} N m is beyond what "
                f"the motor can hold: stall torque Ps*Vm = {stall:.4g} N m plus Coulomb "
                f"friction Tc = {params.Tc:g} N m (Ps = {params.Ps:g} Pa, "
                f"Vm = {params.Vm:g} m^3/rad)"
            )
    if "omega" in cond:
        vx_max = params.u_max - params.beta
        q_max = abs(params.Kx) * vx_max
        w_max = q_max / params.Vm  # no-load, no-leakage bound
        if abs(cond["omega"]) >= w_max:
            raise TrimError(
                f"operating point {spec.name!r}: omega = {cond['omega']:g} rad/s is beyond the "
                f"saturated valve's reach |Kx|*(u_max - beta)/Vm = {w_max:.4g} rad/s"
            )


def _inconsistent(zs: np.ndarray, friction: str, flow_sign: int, params: Params) -> str:
    """Why a branch solution contradicts its own branch ('' if it does not)."""
    omega, p, q, vx, t = zs
    if abs(p) >= params.Ps or 1 - flow_sign * p / params.Ps <= 0:
        return f"load pressure {p:.4g} Pa at or beyond Ps = {params.Ps:g} Pa"
    if flow_sign * q < -_REL_TOL * 1e-4:
        return f"flow q = {q:.3g} m^3/s against the assumed direction"
    if friction == "stuck":
        tf = params.Vm * p - t
        if abs(tf) > params.Tc * (1 + 1e-12):
            return f"friction torque {tf:.4g} N m exceeds Tc = {params.Tc:g} N m (it slips)"
    else:
        m = 1 if friction == "slip+" else -1
        if m * omega <= 0:
            return f"speed {omega:.4g} rad/s against the assumed slip direction"
    vx_max = params.u_max - params.beta
    if abs(vx) > vx_max * (1 + 1e-12):
        w_hint = ""
        if friction != "stuck":
            w_hint = f" (needed for omega = {omega:.4g} rad/s)"
        return (
            f"valve drive Vx = {vx:.4g} V{w_hint} beyond the saturated drive u_max - beta = "
            f"{vx_max:g} V"
        )
    return ""


def _dedupe(solutions):
    unique = []
    for zs, fr, fs in solutions:
        if all(not np.allclose(zs / _Z_SCALE, u[0] / _Z_SCALE, atol=1e-9) for u in unique):
            unique.append((zs, fr, fs))
    return unique


def _voltage_for(vx: float, params: Params, spec: OperatingSpec) -> float:
    """Amplifier voltage giving Vx (u = 0 when Vx = 0: the middle of the deadband)."""
    if vx == 0.0:
        return 0.0
    return vx + math.copysign(params.beta, vx)


def _regime(params: Params, u: float, x: np.ndarray, t: float, friction: str) -> Regime:
    au, beta, umax = abs(u), params.beta, params.u_max
    if beta > 0 and au < beta * (1 - _REL_TOL):
        valve = "deadband"
    elif beta > 0 and au <= beta * (1 + _REL_TOL):
        valve = "deadband edge"
    elif au < umax * (1 - _REL_TOL):
        valve = "linear"
    elif au <= umax * (1 + _REL_TOL):
        valve = "saturation edge"
    else:
        valve = "saturated"
    omega, p, q = x[1], x[2], x[3]
    tf = params.Vm * p - params.B * omega - t
    fr = {"stuck": "stuck", "slip+": "slipping +", "slip-": "slipping -"}[friction]
    flow = "none" if q == 0 else ("+" if q > 0 else "-")
    return Regime(
        valve=valve,
        friction=fr,
        flow_direction=flow,
        in_deadband=valve == "deadband",
        saturated=valve == "saturated",
        stuck=friction == "stuck",
        friction_torque=float(tf),
    )


def _residual(params: Params, x: np.ndarray, vx: float, t: float, regime: Regime) -> float:
    """Max scaled |xdot| of the exact equations (theta' = omega excluded)."""
    omega, p, q = x[1], x[2], x[3]
    s = np.sign(q)
    Q = q * np.sign(1 - s * p / params.Ps) * math.sqrt(abs(1 - s * p / params.Ps))
    pdot = 4 * params.Kh / params.Vc * (Q - params.Vm * omega - params.Le * p)
    qdot = (params.Kx * vx - q) / params.tau
    if regime.stuck:
        wdot = 0.0
    else:
        m = 1.0 if omega > 0 else -1.0
        wdot = (params.Vm * p - params.B * omega - params.Tc * m - t) / params.J
    return float(max(abs(wdot) / 100.0, abs(pdot) / 1e6, abs(qdot) / 1e-4))
