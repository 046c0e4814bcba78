"""Compiled fixed-step integrator of the smooth *sampled* loop, for single shooting.

The sampled counterpart of `ehopt.sim.shooting`, for any servo family: the PD
tuning NLP of a sampled controller (`ehopt.tuning.sampled_nlp`) integrates the
family's smooth model under the held output of the sampled PD law. The carried
state is

    za = [z (n, scaled plant states), u_valve (V), y_f (scaled speed), line (d values, V),
          (y_prev, the last position reading, with a position-difference speed)]

and one step of the grid is: if the step starts a controller sample (input
``flag = 1``), the update of `ehopt.sim.sampled.PDLaw` without converters or
noise (speed filter ``y_f += a (v - y_f)`` on the family's speed reading, or on
``(y - y_prev)/Ts`` when the loop has no speed sensor, the family's
``sampled_law``, *smooth* saturation of width ``w[0]``, delay line: the valve gets
the value of ``d`` samples ago); then one RODAS3 step of length ``h`` of the plant
with ``u_valve`` held (the same scheme and elimination as `ehopt.sim.shooting`). Every step of a
sample interval has ``flag = 0`` but the first, so a grid may split an
interval into steps of any lengths (the NLP puts its free crossing times
t10 and t90 on grid nodes inside their intervals).

Derivatives: as `ehopt.sim.shooting`, first- and second-order forward
sensitivities of the discrete map by Taylor-mode differentiation of one step,
but with respect to the gains ``(kp, kd)`` only (`GAIN_DIRECTIONS`, the pairs
`GAIN_PAIRS`): the grid is fixed in time (the samples), so unlike the analog
NLP's moving mesh no step length depends on the crossing times, and their
sensitivities would be zeros carried at full cost (the second-order step is
about half the size, which also lets it compile with optimisation). The
functions are compiled to C once per delay ``d`` (cached on disk by a hash of
their source).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from functools import lru_cache
from types import SimpleNamespace

import casadi as ca
import numpy as np

from ehopt.model import nonlinear as nl
from ehopt.model.families import ROTARY
from ehopt.model.family import Family
from ehopt.model.paramset import ParamSet
from ehopt.model.presets import family_of
from ehopt.sim.shooting import (
    _RODAS3,
    _compile,
    _solve_no_pivot,
    _SymbolicWidths,
    compile_flags,
    widths_vector,
)

__all__ = [
    "GAIN_DIRECTIONS",
    "GAIN_PAIRS",
    "SampledShooter",
    "sampled_grid",
    "sampled_shooter",
    "simulate_smooth_sampled",
    "state_size",
]


# the sensitivity directions: (kp, kd); the second-order pairs (a <= b) in carried order
GAIN_DIRECTIONS = 2
GAIN_PAIRS = tuple((a, b) for a in range(GAIN_DIRECTIONS) for b in range(a, GAIN_DIRECTIONS))


def state_size(delay_samples: int, family: Family = ROTARY, difference: bool = False) -> int:
    """Length of the carried (order-0) state for a delay of ``delay_samples``."""
    return family.n_states + 2 + delay_samples + (1 if difference else 0)


def _symbols(family: Family, d: int, difference: bool):
    za = ca.SX.sym("za", state_size(d, family, difference))
    h, flag, amp, kp, kd = (ca.SX.sym(n) for n in ("h", "flag", "amp", "kp", "kd"))
    # the filter coefficient, and 1/Ts with a position-difference speed
    alpha = ca.SX.sym("a", 2) if difference else ca.SX.sym("a")
    p, w = ca.SX.sym("p", len(family.params_type.names())), ca.SX.sym("w", 4)
    return za, h, flag, amp, kp, kd, alpha, p, w


def _plant_rhs(family: Family) -> tuple[ca.Function, ca.Function]:
    """``f(z, u, p, w) -> dz/dt`` of the smooth plant on scaled states (u held [V]), and df/dz."""
    n = family.n_states
    z, u = ca.SX.sym("z", n), ca.SX.sym("u")
    p, w = ca.SX.sym("p", len(family.params_type.names())), ca.SX.sym("w", 4)
    scale = family.state_scale
    model = family.model(_SymbolicWidths(*(w[i] for i in range(4))))
    inputs, values = ca.vertcat(model.x, model.u), ca.vertcat(z * scale, u)
    if model.disturbance is not None:  # e.g. the rotary servo's load torque: none in closed loop
        inputs, values = ca.vertcat(inputs, model.disturbance), ca.vertcat(values, 0)
    xdot = ca.substitute(model.xdot, inputs, values)
    zdot = ca.substitute(xdot, model.p, p) / scale
    jac = ca.densify(ca.jacobian(zdot, z))
    return ca.Function("f_hold", [z, u, p, w], [zdot]), ca.Function("j_hold", [z, u, p, w], [jac])


def _update_expr(family: Family, za, flag, amp, kp, kd, alpha, p, w, d: int, difference: bool):
    """The controller sample at the start of a step (identity when ``flag = 0``)."""
    n = family.n_states
    P = family.symbols(p)
    scale = family.state_scale
    v_scale = family.speed.quantity.scale
    z, y_f = za[:n], za[n + 1]
    line = [za[n + 2 + i] for i in range(d)]
    x = z * scale
    position = family.position_of(x, P)
    if difference:
        y_prev = za[n + 2 + d]
        speed = (position - y_prev) * alpha[1]
        a = alpha[0]
    else:
        speed = family.speed_of(x, P)
        a = alpha
    y_new = y_f + a * (speed / v_scale - y_f)
    origin = family.reference_origin(P)
    r = amp if isinstance(origin, (int, float)) and origin == 0 else origin + amp
    if "Ka" in P:
        # the paper's law in the family's units, u = Ka (Kp e1 + Kd e2), written on the
        # scaled filter state as the rotary servo's committed designs were computed
        e1 = P[family.position.gain] * r - P[family.position.gain] * position
        e2 = -P[family.speed.gain] * y_new * v_scale
        law = P["Ka"] * (kp * e1 + kd * e2)
    else:  # a family with a law of its own
        law = family.sampled_law(SimpleNamespace(**P), kp, kd, r, position, y_new * v_scale)
    u = nl.saturation_smooth(law, P[family.saturation], w[0])
    if d:
        valve_new, line_new = line[0], [*line[1:], u]
    else:
        valve_new, line_new = u, []
    tail = [position] if difference else []
    updated = ca.vertcat(z, valve_new, y_new, *line_new, *tail)
    return flag * updated + (1 - flag) * za


def _step_expr(family: Family, za, h, flag, amp, kp, kd, alpha, p, w, d: int, difference: bool):
    n = family.n_states
    za = _update_expr(family, za, flag, amp, kp, kd, alpha, p, w, d, difference)
    f_hold, j_hold = _plant_rhs(family)
    z, u = za[:n], za[n]

    def f(zz, uu):
        return f_hold(zz, uu, p, w)

    tab = _RODAS3
    jac = j_hold(z, u, p, w)
    M = ca.SX.eye(n) / (tab["gamma"] * h) - jac
    stages: list[ca.SX] = []
    for i in range(4):
        zi, corr = z, ca.SX.zeros(n)
        for j in range(i):
            zi = zi + tab["a"][i][j] * stages[j]
            corr = corr + tab["c"][i][j] / h * stages[j]
        stages.append(_solve_no_pivot(M, f(zi, u) + corr))
    z_next = z + sum((tab["m"][i] * stages[i] for i in range(4)), ca.SX.zeros(n))
    return ca.vertcat(z_next, za[n:])


def _build_functions(family: Family, d: int, difference: bool) -> dict[str, ca.Function]:
    """The step and its first- and second-order sensitivity versions, for delay ``d``."""
    za, h, flag, amp, kp, kd, alpha, p, w = _symbols(family, d, difference)
    na = state_size(d, family, difference)
    ins = [h, flag, amp, kp, kd, alpha, p, w]
    names = ["h", "flag", "amp", "kp", "kd", "alpha", "p", "w"]
    # the rotary servo's libraries keep their names (and cache entries)
    pre = "zoh" if family is ROTARY else f"zoh_{family.name}"
    pre += "_diff" if difference else ""
    step = ca.Function(
        f"{pre}_step_d{d}",
        [za, *ins],
        [_step_expr(family, za, h, flag, amp, kp, kd, alpha, p, w, d, difference)],
        ["za", *names],
        ["za_next"],
    )
    funcs = {"step": step}
    dd = ca.SX.sym("d", GAIN_DIRECTIONS)
    S = ca.SX.sym("S", na, GAIN_DIRECTIONS)
    Q = ca.SX.sym("Q", na, len(GAIN_PAIRS))
    for order in (1, 2):
        z_d = za + ca.mtimes(S, dd)
        if order == 2:
            for k, (a, b) in enumerate(GAIN_PAIRS):
                z_d = z_d + (0.5 if a == b else 1.0) * Q[:, k] * dd[a] * dd[b]
        nxt = step(z_d, h, flag, amp, kp + dd[0], kd + dd[1], alpha, p, w)
        outs = [nxt, ca.jacobian(nxt, dd)]
        if order == 2:
            hess = [ca.hessian(nxt[i], dd)[0] for i in range(na)]
            outs.append(ca.horzcat(*[ca.vertcat(*[H[a, b] for H in hess]) for a, b in GAIN_PAIRS]))
        carried = [za, S] + ([Q] if order == 2 else [])
        taylor = ca.Function("taylor", [dd, *carried, *ins], outs)
        at_zero = taylor(ca.DM.zeros(GAIN_DIRECTIONS), *carried, *ins)
        flat = ca.vertcat(*[ca.vec(v) for v in carried])
        funcs[f"sens{order}"] = ca.Function(
            f"{pre}_sens{order}_d{d}",
            [flat, *ins],
            [ca.vertcat(*[ca.vec(v) for v in at_zero])],
            ["za", *names],
            ["za_next"],
        )
    return funcs


@dataclass
class SampledShooter:
    """Compiled one-step functions of the smooth sampled loop for one delay, and their maps.

    Attributes
    ----------
    delay_samples : d; compiled : whether the functions run as compiled C
    family : the servo family; difference : the speed is the difference of the sampled
        position (``alpha`` is then ``[a, 1/Ts]``), not a speed sensor's reading
    functions : ``step`` ``(za, h, flag, amp, kp, kd, alpha, p, w) -> za_next``;
        ``sens1`` / ``sens2`` the same with ``za = [z; vec(S); (vec(Q))]``,
        ``S = dza/d(kp, kd)`` (na x 2), ``Q`` (na x 3) the second derivatives over
        `GAIN_PAIRS`
    build_info : build and compile times
    """

    delay_samples: int
    compiled: bool
    functions: dict[str, ca.Function]
    build_info: dict
    family: Family = ROTARY
    difference: bool = False
    _maps: dict = field(default_factory=dict, repr=False)

    @property
    def n_states(self) -> int:
        return state_size(self.delay_samples, self.family, self.difference)

    @property
    def scale(self) -> np.ndarray:
        """Plant state scales (n,)."""
        return self.family.state_scale

    def state_size(self, order: int) -> int:
        """Length of the carried state for sensitivity order 0, 1 or 2."""
        na = self.n_states
        n_s, n_q = GAIN_DIRECTIONS, len(GAIN_PAIRS)
        return {0: na, 1: na * (1 + n_s), 2: na * (1 + n_s + n_q)}[order]

    def rows(self, order: int, a: int, state: int = 0) -> int:
        """Row of ``d z[state] / d gain_a`` (order 1) or of the pair ``a`` of `GAIN_PAIRS`
        (order 2) in za."""
        na = self.n_states
        return na + na * a + state if order == 1 else na + na * GAIN_DIRECTIONS + na * a + state

    def sensitivity_rows(self, state: int, order: int) -> list[int]:
        """Rows of ``d z[state]/d gain_a`` (order 1, per a) or over `GAIN_PAIRS` (order 2)."""
        count = GAIN_DIRECTIONS if order == 1 else len(GAIN_PAIRS)
        return [self.rows(order, a, state) for a in range(count)]

    def start(self, params: ParamSet, order: int = 0) -> np.ndarray:
        """Carried start state at rest at the reference origin, (state_size(order),)."""
        family = self.family
        n = family.n_states
        origin = float(family.reference_origin(params))
        x0 = np.asarray(family.rest_state(params, origin), float)
        za = np.zeros(self.state_size(order))
        za[:n] = x0 / family.state_scale
        if self.difference:  # the previous reading starts at the first one (at rest)
            za[self.n_states - 1] = float(family.position_of(x0, params))
        return za

    def trajectory(self, order: int, n_steps: int) -> ca.Function:
        """``mapaccum`` of the order-``order`` step over ``n_steps`` steps (cached).

        Inputs ``(za0, h (1 x n), flag (1 x n), amp, kp, kd, alpha, p, w)``.
        """
        key = (order, n_steps)
        if key not in self._maps:
            base = self.functions["step" if order == 0 else f"sens{order}"]
            self._maps[key] = base.mapaccum(f"{base.name()}_x{n_steps}", n_steps)
        return self._maps[key]


def sampled_shooter(
    delay_samples: int, jit: bool = True, family: Family = ROTARY, difference: bool = False
) -> SampledShooter:
    """Build (and with ``jit`` compile, cached on disk) the functions for delay ``d``.

    ``family``: the servo family (default the rotary servo); ``difference``: the loop
    has no speed sensor and differentiates the sampled position.
    """
    return _sampled_shooter(delay_samples, jit, family, difference)


@lru_cache(maxsize=8)
def _sampled_shooter(delay_samples: int, jit: bool, family: Family, difference: bool):
    if family.sampled_law is None:
        raise ValueError(f"the {family.name} family states no sampled_law")
    wall = time.perf_counter()
    funcs = _build_functions(family, delay_samples, difference)
    info: dict = {"build_time_s": time.perf_counter() - wall, "jit_requested": jit}
    compiled = False
    if jit:
        out, notes = {}, {}
        for name, fn in funcs.items():
            out[name], notes[name] = _compile(fn, compile_flags(fn, ("-O1",)))
        compiled = all(n["compiled"] for n in notes.values())
        info["compile"] = notes
        info["compile_time_s"] = sum(n["compile_time_s"] for n in notes.values())
        funcs = out if compiled else funcs
    return SampledShooter(delay_samples, compiled, funcs, info, family, difference)


def sampled_grid(ts: float, t_final: float, h_max: float) -> tuple[np.ndarray, np.ndarray]:
    """Uniform grid of a sampled record: steps (n,) [s] and flags (n,) (1 starts a sample)."""
    m = max(1, int(np.ceil(ts / h_max - 1e-9)))
    k = int(round(t_final / ts))
    h = np.full(k * m, ts / m)
    flag = np.zeros(k * m)
    flag[::m] = 1.0
    return h, flag


def simulate_smooth_sampled(
    params: ParamSet,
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
    difference: bool = False,
) -> tuple[np.ndarray, np.ndarray]:
    """Step response from rest of the smooth sampled loop: times (n+1,) and the load
    position relative to the reference origin (n+1,) [position unit]."""
    family = family_of(params)
    sh = sampled_shooter(delay_samples, jit, family, difference)
    h, flag = sampled_grid(ts, t_final, h_max)
    p, w = params.to_vector(), widths_vector(smoothing)
    za0 = sh.start(params)
    a = np.array([alpha, 1.0 / ts]) if difference else alpha
    Z = np.asarray(
        sh.trajectory(0, len(h))(za0, h[None, :], flag[None, :], amplitude, kp, kd, a, p, w)
    )
    t = np.concatenate([[0.0], np.cumsum(h)])
    n = family.n_states
    x = np.hstack([za0[:n, None], Z[:n]]).T * family.state_scale
    origin = float(family.reference_origin(params))
    position = np.asarray(family.position_of(x, params), float)
    return t, position - origin if origin else position
