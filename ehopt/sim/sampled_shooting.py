"""Compiled fixed-step integrator of the smooth *sampled* loop, for single shooting.

The sampled counterpart of `ehopt.sim.shooting`: the PD tuning NLP of a
sampled controller (`ehopt.tuning.sampled_nlp`) integrates the smooth servo
model under the held output of the sampled PD law. The carried state is

    za = [z (4, scaled plant states), u_valve (V), y_f (scaled speed), line (d values, V)]

and one step of the grid is: if the step starts a controller sample (input
``flag = 1``), the update of `ehopt.sim.sampled.PDLaw` without converters or
noise (speed filter ``y_f += a (omega - y_f)``, law, *smooth* saturation of
width ``w[0]``, delay line: the valve gets the value of ``d`` samples ago);
then one RODAS3 step of length ``h`` of the plant with ``u_valve`` held (the
same scheme and 4x4 elimination as `ehopt.sim.shooting`). Every step of a
sample interval has ``flag = 0`` but the first, so a grid may split an
interval into steps of any lengths (the NLP puts its free crossing times
t10 and t90 on grid nodes inside their intervals).

Derivatives: exactly as `ehopt.sim.shooting`, first- and second-order forward
sensitivities of the discrete map with respect to ``theta = (kp, kd, t3,
t4)`` by Taylor-mode differentiation of one step, the step length affine in
theta (``h + dh.d``). The functions are compiled to C once per delay ``d``
(cached on disk by a hash of their source).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from functools import lru_cache

import casadi as ca
import numpy as np

from ehopt.model import nonlinear as nl
from ehopt.model.params import Params
from ehopt.model.servo import STATE_SCALE, param_symbols, servo_model
from ehopt.sim.shooting import (
    _RODAS3,
    N_SYM,
    N_THETA,
    PAIRS,
    _compile,
    _solve_no_pivot,
    _SymbolicWidths,
    widths_vector,
)

__all__ = [
    "SampledShooter",
    "sampled_grid",
    "sampled_shooter",
    "simulate_smooth_sampled",
    "state_size",
]

SCALE = STATE_SCALE["flow"]
N_P = len(Params.names())


def state_size(delay_samples: int) -> int:
    """Length of the carried (order-0) state for a delay of ``delay_samples``."""
    return 6 + delay_samples


def _symbols(d: int):
    za = ca.SX.sym("za", state_size(d))
    h, flag, amp, kp, kd, alpha = (ca.SX.sym(n) for n in ("h", "flag", "amp", "kp", "kd", "a"))
    p, w = ca.SX.sym("p", N_P), ca.SX.sym("w", 4)
    return za, h, flag, amp, kp, kd, alpha, p, w


def _plant_rhs() -> tuple[ca.Function, ca.Function]:
    """``f(z, u, p, w) -> dz/dt`` of the smooth plant on scaled states (u held [V]), and df/dz."""
    z, u, p, w = ca.SX.sym("z", 4), ca.SX.sym("u"), ca.SX.sym("p", N_P), ca.SX.sym("w", 4)
    model = servo_model("flow", _SymbolicWidths(*(w[i] for i in range(4))))
    xdot = ca.substitute(
        model.xdot, ca.vertcat(model.x, model.u, model.t_load), ca.vertcat(z * SCALE, u, 0)
    )
    zdot = ca.substitute(xdot, model.p, p) / SCALE
    jac = ca.densify(ca.jacobian(zdot, z))
    return ca.Function("f_hold", [z, u, p, w], [zdot]), ca.Function("j_hold", [z, u, p, w], [jac])


def _update_expr(za, flag, amp, kp, kd, alpha, p, w, d: int):
    """The controller sample at the start of a step (identity when ``flag = 0``)."""
    P = param_symbols(p)
    z, y_f = za[:4], za[5]
    line = [za[6 + i] for i in range(d)]
    theta_load = z[0] * SCALE[0] / P["n"]
    omega = z[1] * SCALE[1]
    y_new = y_f + alpha * (omega / SCALE[1] - y_f)
    e1 = P["Ks"] * amp - P["Ks"] * theta_load
    e2 = -P["Kt"] * y_new * SCALE[1]
    u = nl.saturation_smooth(P["Ka"] * (kp * e1 + kd * e2), P["u_max"], w[0])
    if d:
        valve_new, line_new = line[0], [*line[1:], u]
    else:
        valve_new, line_new = u, []
    updated = ca.vertcat(z, valve_new, y_new, *line_new)
    return flag * updated + (1 - flag) * za


def _step_expr(za, h, flag, amp, kp, kd, alpha, p, w, d: int):
    za = _update_expr(za, flag, amp, kp, kd, alpha, p, w, d)
    f_hold, j_hold = _plant_rhs()
    z, u = za[:4], za[4]

    def f(zz, uu):
        return f_hold(zz, uu, p, w)

    tab = _RODAS3
    jac = j_hold(z, u, p, w)
    M = ca.SX.eye(4) / (tab["gamma"] * h) - jac
    stages: list[ca.SX] = []
    for i in range(4):
        zi, corr = z, ca.SX.zeros(4)
        for j in range(i):
            zi = zi + tab["a"][i][j] * stages[j]
            corr = corr + tab["c"][i][j] / h * stages[j]
        stages.append(_solve_no_pivot(M, f(zi, u) + corr))
    z_next = z + sum((tab["m"][i] * stages[i] for i in range(4)), ca.SX.zeros(4))
    return ca.vertcat(z_next, za[4:])


def _build_functions(d: int) -> dict[str, ca.Function]:
    """The step and its first- and second-order sensitivity versions, for delay ``d``."""
    za, h, flag, amp, kp, kd, alpha, p, w = _symbols(d)
    na = state_size(d)
    ins = [h, flag, amp, kp, kd, alpha, p, w]
    names = ["h", "flag", "amp", "kp", "kd", "alpha", "p", "w"]
    step = ca.Function(
        f"zoh_step_d{d}",
        [za, *ins],
        [_step_expr(za, h, flag, amp, kp, kd, alpha, p, w, d)],
        ["za", *names],
        ["za_next"],
    )
    funcs = {"step": step}
    dd = ca.SX.sym("d", N_THETA)
    S = ca.SX.sym("S", na, N_THETA)
    Q = ca.SX.sym("Q", na, N_SYM)
    dh = ca.SX.sym("dh", N_THETA)
    for order in (1, 2):
        z_d = za + ca.mtimes(S, dd)
        if order == 2:
            for k, (a, b) in enumerate(PAIRS):
                z_d = z_d + (0.5 if a == b else 1.0) * Q[:, k] * dd[a] * dd[b]
        nxt = step(z_d, h + ca.dot(dh, dd), flag, amp, kp + dd[0], kd + dd[1], alpha, p, w)
        outs = [nxt, ca.jacobian(nxt, dd)]
        if order == 2:
            hess = [ca.hessian(nxt[i], dd)[0] for i in range(na)]
            outs.append(ca.horzcat(*[ca.vertcat(*[H[a, b] for H in hess]) for a, b in PAIRS]))
        carried = [za, S] + ([Q] if order == 2 else [])
        taylor = ca.Function("taylor", [dd, *carried, dh, *ins], outs)
        at_zero = taylor(ca.DM.zeros(N_THETA), *carried, dh, *ins)
        flat = ca.vertcat(*[ca.vec(v) for v in carried])
        funcs[f"sens{order}"] = ca.Function(
            f"zoh_sens{order}_d{d}",
            [flat, h, dh, flag, amp, kp, kd, alpha, p, w],
            [ca.vertcat(*[ca.vec(v) for v in at_zero])],
            ["za", "h", "dh", "flag", "amp", "kp", "kd", "alpha", "p", "w"],
            ["za_next"],
        )
    return funcs


@dataclass
class SampledShooter:
    """Compiled one-step functions of the smooth sampled loop for one delay, and their maps.

    Attributes
    ----------
    delay_samples : d; compiled : whether the functions run as compiled C
    functions : ``step`` ``(za, h, flag, amp, kp, kd, alpha, p, w) -> za_next``;
        ``sens1`` / ``sens2`` ``(za, h, dh, flag, amp, kp, kd, alpha, p, w) -> za_next``
        with ``za = [z; vec(S); (vec(Q))]``, ``S = dza/dtheta`` (na x 4), ``Q`` (na x 10)
    build_info : build and compile times
    """

    delay_samples: int
    compiled: bool
    functions: dict[str, ca.Function]
    build_info: dict
    _maps: dict = field(default_factory=dict, repr=False)

    @property
    def n_states(self) -> int:
        return state_size(self.delay_samples)

    def state_size(self, order: int) -> int:
        """Length of the carried state for sensitivity order 0, 1 or 2."""
        na = self.n_states
        return {0: na, 1: na * (1 + N_THETA), 2: na * (1 + N_THETA + N_SYM)}[order]

    def rows(self, order: int, a: int) -> int:
        """Row of ``d z[0] / d theta_a`` (order 1) or of the pair ``a`` (order 2) in za."""
        na = self.n_states
        return na + na * a if order == 1 else na + na * N_THETA + na * a

    def trajectory(self, order: int, n_steps: int) -> ca.Function:
        """``mapaccum`` of the order-``order`` step over ``n_steps`` steps (cached).

        Inputs ``(za0, h (1 x n), [dh (4 x n),] flag (1 x n), amp, kp, kd, alpha, p, w)``.
        """
        key = (order, n_steps)
        if key not in self._maps:
            base = self.functions["step" if order == 0 else f"sens{order}"]
            self._maps[key] = base.mapaccum(f"{base.name()}_x{n_steps}", n_steps)
        return self._maps[key]


@lru_cache(maxsize=8)
def sampled_shooter(delay_samples: int, jit: bool = True) -> SampledShooter:
    """Build (and with ``jit`` compile, cached on disk) the functions for delay ``d``."""
    wall = time.perf_counter()
    funcs = _build_functions(delay_samples)
    info: dict = {"build_time_s": time.perf_counter() - wall, "jit_requested": jit}
    compiled = False
    if jit:
        out, notes = {}, {}
        for name, fn in funcs.items():
            out[name], notes[name] = _compile(fn, ("-O1",))
        compiled = all(n["compiled"] for n in notes.values())
        info["compile"] = notes
        info["compile_time_s"] = sum(n["compile_time_s"] for n in notes.values())
        funcs = out if compiled else funcs
    return SampledShooter(delay_samples, compiled, funcs, info)


def sampled_grid(ts: float, t_final: float, h_max: float) -> tuple[np.ndarray, np.ndarray]:
    """Uniform grid of a sampled record: steps (n,) [s] and flags (n,) (1 starts a sample)."""
    m = max(1, int(np.ceil(ts / h_max - 1e-9)))
    k = int(round(t_final / ts))
    h = np.full(k * m, ts / m)
    flag = np.zeros(k * m)
    flag[::m] = 1.0
    return h, flag


def simulate_smooth_sampled(
    params: Params,
    kp: float,
    kd: float,
    amplitude: float,
    t_final: float,
    smoothing,
    ts: float,
    delay_samples: int,
    alpha: float = 1.0,
    *,
    h_max: float = 1e-3,
    jit: bool = False,
) -> tuple[np.ndarray, np.ndarray]:
    """Step response from rest of the smooth sampled loop: times (n+1,) and theta_load (n+1,)."""
    sh = sampled_shooter(delay_samples, jit)
    h, flag = sampled_grid(ts, t_final, h_max)
    p, w = params.to_vector(), widths_vector(smoothing)
    za0 = np.zeros(sh.n_states)
    Z = np.asarray(
        sh.trajectory(0, len(h))(za0, h[None, :], flag[None, :], amplitude, kp, kd, alpha, p, w)
    )
    t = np.concatenate([[0.0], np.cumsum(h)])
    theta = np.concatenate([[0.0], Z[0] * SCALE[0] / params.n])
    return t, theta
