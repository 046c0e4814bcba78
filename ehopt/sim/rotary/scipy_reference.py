"""Independent reference simulator: the exact closed loop on scipy ``solve_ivp``.

This module exists to cross-check `ehopt.sim.closed_loop` (CVODES, event-driven
stick/slip in `ehopt.sim.hybrid`) with a second, independently written
implementation of the same physics:

- The right-hand side is a **numpy/Python re-implementation** of the flow-form
  equations (paper eqs. 1-5 with the valve lag on the no-load flow ``q``),
  written from the equations, not from `ehopt.model.families.rotary_servo`. Chosen over evaluating
  the CasADi closed-loop Function because (a) a transcription error in the
  symbolic model would then show up as a disagreement instead of being
  copied into the "truth", and (b) a plain Python RHS (with an analytic
  Jacobian) is what a scipy user would write, so it is the fair baseline for
  the speed benchmark (``studies/benchmark.py``). Calling a CasADi Function
  from Python per RHS evaluation costs about as much as this scalar code.
- The stick/slip logic is implemented here with ``solve_ivp`` terminal
  events; nothing of `ehopt.sim.hybrid` is used:

  * slipping with sign ``s`` (friction torque ``Tc*s``): terminal event
    ``s*omega`` falling through ``-atol`` (i.e. zero to within the absolute
    tolerance on the scaled speed, see `_events`). The motor
    sticks if the hydraulic torque ``|Vm*p_load| <= Tc``, else it reverses.
  * stuck (``omega = 0`` held, ``theta`` frozen, pressure and valve still
    evolve): terminal events ``Vm*p_load - Tc`` rising and ``Vm*p_load + Tc``
    falling; it then slips in the direction of ``Vm*p_load``.
  * ``Tc = 0``: no stiction exists, so the model is run as one friction-free
    slip phase without events (the friction torque is ``Tc*s = 0`` for any s).

  Each phase is a fresh ``solve_ivp`` call; reference discontinuities (step
  times) are phase boundaries as well.

States are integrated scaled by ``scale = [1, 100, 1e6, 1e-4]`` (the same
nominal magnitudes as ``ehopt.model.families.rotary_servo.STATE_SCALE["flow"]``), so ``atol`` has
the same meaning as in `ehopt.sim.closed_loop` (absolute tolerance on scaled states).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from scipy.integrate import solve_ivp

from ehopt.model.families.rotary_params import Params
from ehopt.model.references import Reference

__all__ = ["METHODS", "ReferenceRun", "ScipyIntegrationError", "ScipyEvent", "simulate_scipy"]

METHODS = ("Radau", "BDF", "LSODA")
SCALE = np.array([1.0, 100.0, 1e6, 1e-4])  # rad, rad/s, Pa, m^3/s
_MAX_PHASES = 10_000
_MAX_EMPTY_PHASES = 20  # consecutive zero-length phases before declaring chattering


class ScipyIntegrationError(RuntimeError):
    """``solve_ivp`` failed; ``t_fail`` is the time [s] of the failing phase start."""

    def __init__(self, message: str, t_fail: float):
        super().__init__(message)
        self.t_fail = t_fail


@dataclass(frozen=True)
class ScipyEvent:
    """A stick/slip transition found by ``solve_ivp``: time [s], mode before and after."""

    t: float
    mode_before: int
    mode_after: int


@dataclass(frozen=True)
class ReferenceRun:
    """Output of `simulate_scipy` on the uniform grid ``t``.

    Attributes
    ----------
    t : (N+1,) time [s]
    x : (N+1, 4) states ``[theta, omega, p_load, q]`` in SI units
    position : (N+1,) load angle theta/n [rad]
    u_command : (N+1,) controller voltage before saturation [V]
    u : (N+1,) voltage after saturation [V]
    modes : (N+1,) friction mode at each sample (-1, 0 stuck, +1)
    events : stick/slip transitions in time order
    success : True (a failure raises `ScipyIntegrationError`)
    stats : method, tolerances, nfev, njev, nlu, phases, wall time
    """

    t: np.ndarray
    x: np.ndarray
    position: np.ndarray
    u_command: np.ndarray
    u: np.ndarray
    modes: np.ndarray
    events: tuple[ScipyEvent, ...]
    success: bool
    stats: dict


_S0, _S1, _S2, _S3 = SCALE.tolist()


def _unscale(z: np.ndarray) -> tuple[float, float, float, float]:
    """Scaled state vector -> SI Python floats (scalar math is faster than numpy here)."""
    a, b, c, d = z.tolist()
    return a * _S0, b * _S1, c * _S2, d * _S3


def _scalar_reference(ref: Reference) -> Callable[[float], float]:
    """A fast float -> float version of the reference (step uses ``t >= t_start``)."""
    a, r0, ts, f = ref.amplitude, ref.initial, ref.t_start, ref.frequency_hz
    if ref.kind == "step":
        return lambda t: r0 + a if t >= ts else r0
    if ref.kind == "sine":
        w = 2.0 * math.pi * f
        return lambda t: r0 + a * math.sin(w * t)
    if ref.kind == "ramp":
        return lambda t: r0 + a * max(t - ts, 0.0)
    times, values = np.asarray(ref.times), np.asarray(ref.values)
    return lambda t: float(np.interp(t, times, values))


class _ClosedLoop:
    """Flow-form closed loop in scaled states ``z = x / SCALE`` for one friction mode."""

    def __init__(self, p: Params, kp: float, kd: float, ref: Callable[[float], float]):
        self.p, self.ref = p, ref
        self.kp, self.kd = kp, kd
        self.c_h = 4.0 * p.Kh / p.Vc  # [Pa/m^3]
        self.mode = 0
        # A phase ending at a reference jump sees the value just before it: Radau
        # evaluates the RHS at the step end, which must not see the post-jump value.
        self.t_hi, self.t_below = math.inf, math.inf
        self.nfev = 0
        self.njev = 0

    def voltage(self, t: float, theta: float, omega: float) -> float:
        """Controller output u = Ka*(Kp*e1 + Kd*e2) [V] before saturation."""
        p = self.p
        r = self.ref(t if t < self.t_hi else self.t_below)
        e1 = p.Ks * r - p.Ks * theta / p.n
        e2 = -p.Kt * omega
        return p.Ka * (self.kp * e1 + self.kd * e2)

    def drive(self, u: float) -> tuple[float, float]:
        """Valve drive Vx [V] after saturation and deadband, and dVx/du (0 or 1)."""
        p = self.p
        if u > p.u_max:
            return p.u_max - p.beta, 0.0
        if u < -p.u_max:
            return -p.u_max + p.beta, 0.0
        if u > p.beta:
            return u - p.beta, 1.0
        if u < -p.beta:
            return u + p.beta, 1.0
        return 0.0, 0.0

    def load_factor(self, q: float, p_load: float) -> tuple[float, float]:
        """F = sgn(a) sqrt|a|, a = 1 - sgn(q) p_load/Ps (eq. 1), and dF/dp_load."""
        s = (q > 0) - (q < 0)
        a = 1.0 - s * p_load / self.p.Ps
        root = math.sqrt(abs(a))
        F = math.copysign(root, a) if a != 0 else 0.0
        dF = -s / (2.0 * self.p.Ps * root) if root > 0 else 0.0
        return F, dF

    def rhs(self, t: float, z: np.ndarray) -> np.ndarray:
        """dz/dt in scaled units."""
        self.nfev += 1
        p = self.p
        theta, omega, p_load, q = _unscale(z)
        vx, _ = self.drive(self.voltage(t, theta, omega))
        F, _ = self.load_factor(q, p_load)
        q_dot = (p.Kx * vx - q) / p.tau
        p_dot = self.c_h * (q * F - p.Vm * omega - p.Le * p_load)
        if self.mode == 0:  # stuck: omega is held at 0, theta frozen
            th_dot, om_dot = 0.0, 0.0
        else:
            th_dot = omega
            om_dot = (p.Vm * p_load - p.B * omega - p.Tc * self.mode) / p.J
        return np.array([th_dot / _S0, om_dot / _S1, p_dot / _S2, q_dot / _S3])

    def jac(self, t: float, z: np.ndarray) -> np.ndarray:
        """Analytic Jacobian d(dz/dt)/dz (4, 4) of `rhs` (piecewise: exact kinks ignored)."""
        self.njev += 1
        p = self.p
        theta, omega, p_load, q = _unscale(z)
        _, gain = self.drive(self.voltage(t, theta, omega))
        F, dF = self.load_factor(q, p_load)
        dx = np.zeros((4, 4))  # SI Jacobian d(xdot)/dx
        du_dtheta = -p.Ka * self.kp * p.Ks / p.n
        du_domega = -p.Ka * self.kd * p.Kt
        dx[3, 0] = p.Kx * gain * du_dtheta / p.tau
        dx[3, 1] = p.Kx * gain * du_domega / p.tau
        dx[3, 3] = -1.0 / p.tau
        dx[2, 1] = -self.c_h * p.Vm
        dx[2, 2] = self.c_h * (q * dF - p.Le)
        dx[2, 3] = self.c_h * F
        if self.mode != 0:
            dx[0, 1] = 1.0
            dx[1, 1] = -p.B / p.J
            dx[1, 2] = p.Vm / p.J
        return dx * SCALE[None, :] / SCALE[:, None]

    def outputs(self, t: np.ndarray, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(u_command, u after saturation) [V] on samples ``t`` (N,), ``x`` (N, 4) SI."""
        rows = zip(t.tolist(), x[:, :2].tolist(), strict=True)
        u = np.array([self.voltage(tk, th, om) for tk, (th, om) in rows])
        return u, np.clip(u, -self.p.u_max, self.p.u_max)


def _events(p: Params, mode: int, atol: float) -> list[Callable]:
    """Terminal event functions (scaled states) that end a phase in ``mode``.

    The slip phase ends when ``mode*omega`` falls below ``-atol`` (scaled), not
    below 0: a speed that small is under the integrator's own error control,
    and a slip phase that starts at ``omega = 0`` would otherwise begin on its
    own event surface (``solve_ivp`` then locates a spurious root at the start,
    or fails in ``brentq``). It moves the switching time by about
    ``atol*100/|omega'|`` (~1e-9 s with Table 1 values), far below ``dt``.
    """
    if mode == 0:

        def breakaway_pos(t, z):
            return p.Vm * z[2] * SCALE[2] - p.Tc

        def breakaway_neg(t, z):
            return p.Vm * z[2] * SCALE[2] + p.Tc

        breakaway_pos.terminal, breakaway_pos.direction = True, 1.0
        breakaway_neg.terminal, breakaway_neg.direction = True, -1.0
        return [breakaway_pos, breakaway_neg]

    def speed_zero(t, z):
        return mode * z[1] + atol

    speed_zero.terminal, speed_zero.direction = True, -1.0
    return [speed_zero]


def _mode_at_rest(p: Params, p_load: float) -> int:
    """Karnopp rule at omega = 0: stuck while the hydraulic torque cannot beat Tc."""
    torque = p.Vm * p_load
    if abs(torque) <= p.Tc:
        return 0
    return 1 if torque > 0 else -1


def simulate_scipy(
    params: Params,
    kp: float,
    kd: float,
    reference: Reference,
    t_final: float,
    *,
    dt: float = 1e-3,
    x0: np.ndarray | None = None,
    method: str = "Radau",
    rtol: float = 1e-8,
    atol: float = 1e-9,
    jac: bool = True,
) -> ReferenceRun:
    """Simulate the exact flow-form closed loop with ``scipy.integrate.solve_ivp``.

    Parameters
    ----------
    params : plant parameters (SI)
    kp, kd : controller gains (>= 0)
    reference : load-angle reference (its numeric value and step time are used)
    t_final : end time [s]; the output grid is ``0, dt, ..., t_final``
    dt : output sample time [s]
    x0 : (4,) initial state ``[theta, omega, p_load, q]`` SI (default zeros)
    method : ``"Radau"``, ``"BDF"`` or ``"LSODA"``
    rtol, atol : solve_ivp tolerances (atol on the scaled states)
    jac : pass the analytic Jacobian (otherwise solve_ivp uses finite differences)

    Returns
    -------
    ReferenceRun

    Raises
    ------
    ValueError for bad arguments; ScipyIntegrationError if solve_ivp fails.
    """
    if method not in METHODS:
        raise ValueError(f"method = {method!r} must be one of {METHODS}")
    for name, value in (("kp", kp), ("kd", kd)):
        if not (math.isfinite(value) and value >= 0):
            raise ValueError(f"{name} = {value} must be finite and >= 0")
    n = round(t_final / dt)
    if n < 1 or abs(n * dt - t_final) > 1e-9 * t_final:
        raise ValueError(f"t_final = {t_final} s must be a positive multiple of dt = {dt} s")
    t_grid = np.arange(n + 1) * dt
    x0 = np.zeros(4) if x0 is None else np.asarray(x0, dtype=float)
    if x0.shape != (4,) or not np.all(np.isfinite(x0)):
        raise ValueError(f"x0 = {x0!r} must be 4 finite numbers")

    wall = time.perf_counter()
    loop = _ClosedLoop(params, float(kp), float(kd), _scalar_reference(reference))
    friction = params.Tc > 0
    if not friction:
        mode = 1
    elif x0[1] != 0:
        mode = 1 if x0[1] > 0 else -1
    else:
        mode = _mode_at_rest(params, x0[2])
    z = x0 / SCALE
    if mode == 0:
        z[1] = 0.0
    stops = sorted({b for b in reference.breakpoints if 0 < b < t_final} | {t_grid[-1]})

    xs = np.full((n + 1, 4), np.nan)
    modes = np.zeros(n + 1, dtype=int)
    events: list[ScipyEvent] = []
    stats = {"nfev": 0, "njev": 0, "nlu": 0, "phases": 0}
    t_a, k, empty = 0.0, 0, 0
    xs[0], modes[0] = z * SCALE, mode
    for t_stop in stops:
        loop.t_hi, loop.t_below = t_stop, float(np.nextafter(t_stop, -math.inf))
        while t_a < t_stop:
            stats["phases"] += 1
            if stats["phases"] > _MAX_PHASES:
                raise ScipyIntegrationError(f"more than {_MAX_PHASES} phases by t = {t_a}", t_a)
            loop.mode = mode
            try:
                sol = solve_ivp(
                    loop.rhs,
                    (t_a, t_stop),
                    z,
                    method=method,
                    rtol=rtol,
                    atol=atol,
                    jac=loop.jac if jac else None,
                    events=_events(params, mode, atol) if friction else None,
                    dense_output=True,
                )
            except ValueError as err:  # e.g. brentq cannot bracket an event root
                raise ScipyIntegrationError(
                    f"solve_ivp {method} failed from t = {t_a:.6g} s (mode {mode}): {err}", t_a
                ) from None
            stats["nfev"] += sol.nfev
            stats["njev"] += sol.njev
            stats["nlu"] += sol.nlu
            if sol.status == -1:
                raise ScipyIntegrationError(
                    f"solve_ivp {method} failed from t = {t_a:.6g} s (mode {mode}): {sol.message}",
                    t_a,
                )
            t_b = float(sol.t[-1])
            hit = sol.status == 1
            # samples inside this phase: t_a < t_k <= t_b (t_k == t_b at an event: old mode)
            k_end = int(np.searchsorted(t_grid, t_b, side="right")) - 1
            if k_end > k:
                block = sol.sol(t_grid[k + 1 : k_end + 1]).T
                if not np.all(np.isfinite(block)):
                    raise ScipyIntegrationError(f"non-finite state after t = {t_a:.6g} s", t_a)
                xs[k + 1 : k_end + 1] = block * SCALE
                modes[k + 1 : k_end + 1] = mode
                k = k_end
            if not hit:
                z, t_a = sol.y[:, -1], t_b
                break
            z_e = next(y[0] for y in sol.y_events if len(y))
            z = np.array(z_e, dtype=float)
            z[1] = 0.0  # every transition happens at omega = 0
            new = _mode_at_rest(params, z[2] * SCALE[2])
            if mode == 0 and new == 0:
                # exit at the band edge |Vm p| = Tc to rounding: slip in the drive direction
                new = 1 if z[2] > 0 else -1
            events.append(ScipyEvent(t_b, mode, new))
            empty = empty + 1 if t_b - t_a <= 1e-13 * max(1.0, t_b) else 0
            if empty > _MAX_EMPTY_PHASES:
                raise ScipyIntegrationError(f"stick-slip chattering at t = {t_b:.6g} s", t_b)
            mode, t_a = new, t_b
        if k < n and t_grid[k + 1] <= t_stop:  # sample exactly at a breakpoint
            xs[k + 1], modes[k + 1] = z * SCALE, mode
            k += 1
    if k != n or not np.all(np.isfinite(xs)):
        raise ScipyIntegrationError(f"output incomplete: {k} of {n} samples", t_a)
    xs[modes == 0, 1] = 0.0  # the dense output of a stuck phase keeps omega = 0 exactly
    loop.t_hi = loop.t_below = math.inf
    u_cmd, u = loop.outputs(t_grid, xs)
    stats.update(
        method=method,
        rtol=rtol,
        atol_scaled=atol,
        analytic_jacobian=jac,
        friction_events=len(events),
        rhs_calls=loop.nfev,
        wall_time_s=time.perf_counter() - wall,
    )
    return ReferenceRun(
        t=t_grid,
        x=xs,
        position=xs[:, 0] / params.n,
        u_command=u_cmd,
        u=u,
        modes=modes,
        events=tuple(events),
        success=True,
        stats=stats,
    )
