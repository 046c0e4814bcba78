"""Three-phase free-time Radau collocation of a step of any family (the NLP of `family_limit`).

The rotary servo's transcription (`ehopt.limit.rotary.collocation`) written against the family
interface only: the state count, scales, smooth model, load position and speed outputs,
friction element and rest state all come from the `Family`.

Decision vector ``[T(3), H(N), U(N), X(nx, N+1), Z(nx, d, N), u_hold]``:

- ``T``: durations of the phases ``[0, t10]``, ``[t10, t90]``, ``[t90, t_end]`` [s];
- ``H``: interval lengths [s], free within ``[H_LO, H_HI]`` times the phase mean (nodes
  can move to switching instants), a small penalty on deviations from the uniform grid;
- ``U``: amplifier voltage per interval [V], ``|U| <= u_max``;
- ``X``, ``Z``: states at the nodes and at the ``d = 3`` Radau IIA points (L-stable:
  stiff hydraulic and valve poles need no tiny steps), scaled by ``Family.state_scale``;
- ``u_hold``: the drive that holds the final state.

Constraints (``g``, in this order): collocation and continuity; ``T_i = sum(H in phase
i)``; at ``t_end`` the derivatives of every state but the friction element's position
and speed vanish under ``u_hold`` (steady), the friction drive within ``HOLD_MARGIN``
of the Coulomb level (held by stiction on the exact plant); the grid spread; ``sum(T)
<= t_max``; the progress ``s*(y - origin)`` of the load position ``y`` at every node and
collocation point within ``[0, 10 %]`` in phase 1, ``[0, 90 %]`` in phase 2, ``[0,
100 %]`` in phase 3, equal to 10 % / 90 % at the phase ends (first crossings, no
overshoot), within the final-error tolerance at ``t_end``; ``monotone``: ``s*speed >= 0``
everywhere. Bounds: start at the family's rest state, the friction speed 0 at ``t_end``.
Objective ``w_rise*T_2 + w_end*sum(T) + w_grid*|H - mean|^2`` (NLP parameters).

The warm start is a bang-bang trajectory on the same smooth model (`bang_bang`): full
drive towards the target, full reverse from the switching time at which the load comes
to rest at the target (root finding on that time).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import casadi as ca
import numpy as np
from scipy.optimize import brentq

from ehopt.limit.radau import DEGREE, Layout, ipopt_options, radau
from ehopt.model.family import Family, Smoothing
from ehopt.model.paramset import ParamSet

__all__ = ["BangBang", "Layout", "bang_bang", "bounds", "build_solver", "from_trajectory"]

H_LO, H_HI = 0.1, 4.0  # interval length bounds relative to the phase mean
HOLD_MARGIN = 0.5  # final friction drive within this fraction of the Coulomb level
T_MIN, T_MAX = 1e-5, 60.0  # s, phase duration bounds
N_WEIGHTS = 4  # NLP parameters after the family's p: w_rise, w_end, w_grid, t_unit
_SAMPLES = 400  # output samples per bang-bang arc


def smooth_rhs(family: Family, smoothing: Smoothing) -> ca.Function:
    """``f(x, u, p) -> xdot`` [SI] of the family's smooth model, disturbance and mode 0."""
    model = family.model(smoothing)
    xdot = model.xdot
    extra = [model.mode] if model.disturbance is None else [model.mode, model.disturbance]
    xdot = ca.substitute(xdot, ca.vertcat(*extra), ca.SX.zeros(len(extra)))
    return ca.Function("smooth_rhs", [model.x, model.u, model.p], [xdot])


def _held(family: Family) -> list[int]:
    """States held steady at ``t_end`` besides the friction drive: all but the sliding
    position and speed and the states the drive reads (those only keep the drive steady)."""
    fr = family.friction
    skip = {fr.speed_state, fr.position_state, *(i for i, _, _ in fr.drive_terms)}
    return [i for i in range(family.n_states) if i not in skip]


def _drive(family: Family) -> ca.Function:
    """``(x, xdot, p) -> (drive, rate)``: the friction drive [1] and its rate [1/s], both
    over the drive's nominal size ``sum |coefficient| * state scale`` [N or N m]."""
    n_p = len(family.params_type.names())
    x, xdot = ca.SX.sym("x", family.n_states), ca.SX.sym("xdot", family.n_states)
    p = ca.SX.sym("p", n_p)
    P = family.symbols(p)
    fr = family.friction
    drive = fr.drive_expr(x, P.__getitem__)
    size = sum(ca.fabs(P[name]) * family.state_scale[i] for i, name, _ in fr.drive_terms)
    rate = ca.jtimes(drive, x, xdot) / size
    return ca.Function("friction_drive", [x, xdot, p], [drive / size, rate])


def _outputs(family: Family, x, p):
    """Load position and speed expressions of SI states ``x`` with parameters ``p``."""
    P = family.symbols(p)
    return family.position_of(x, P), family.speed_of(x, P)


@lru_cache(maxsize=16)
def build_solver(
    family: Family, n: tuple[int, int, int], smoothing: Smoothing, max_iter: int, warm: bool
) -> ca.Function:
    """IPOPT solver (exact Hessian) for ``Layout(n, family.n_states)``.

    Its parameter vector is ``[p (the family's table), w_rise, w_end, w_grid, t_unit]``;
    ``T`` and ``H`` are in units of ``t_unit`` [s] (a mean interval of the warm start, so
    they are of order one like the scaled states);
    ``warm``: for starts from a previous solution (a small initial barrier and bound
    push keep IPOPT near it).
    """
    nx = family.n_states
    lay = Layout(n, nx)
    N, d = lay.N, DEGREE
    _, C, D, _ = radau()
    f = smooth_rhs(family, smoothing)
    n_p = len(family.params_type.names())
    scale = ca.DM(family.state_scale)

    xk, zk = ca.SX.sym("xk", nx), ca.SX.sym("zk", nx, d)
    uk, hk, pk = ca.SX.sym("uk"), ca.SX.sym("hk"), ca.SX.sym("p", n_p)  # hk [s]
    pts = [xk] + [zk[:, j] for j in range(d)]
    res, outs = [], []
    for j in range(1, d + 1):
        slope = sum(C[r, j] * pts[r] for r in range(d + 1))
        res.append(slope - hk * f(pts[j] * scale, uk, pk) / scale)
        outs.append(ca.vertcat(*_outputs(family, pts[j] * scale, pk)))
    x_end = sum(D[r] * pts[r] for r in range(d + 1))
    interval = ca.Function(
        "interval", [xk, zk, uk, hk, pk], [ca.vertcat(*res), x_end, ca.horzcat(*outs)]
    )
    node_out = ca.Function("node_out", [xk, pk], [ca.vertcat(*_outputs(family, xk * scale, pk))])

    v = ca.SX.sym("v", lay.size)
    par = ca.SX.sym("par", n_p + N_WEIGHTS)
    p = par[:n_p]
    sl = lay.slices()
    T, H, U, u_hold = v[sl["T"]], v[sl["H"]], v[sl["U"]], v[sl["hold"]]
    X = ca.reshape(v[sl["X"]], nx, N + 1)
    Z = ca.reshape(v[sl["Z"]], nx * d, N)
    Zblocks = ca.horzcat(*[ca.reshape(Z[:, k], nx, d) for k in range(N)])
    t_unit = par[n_p + 3]
    res_all, ends, col_out = interval.map(N)(
        X[:, :N], Zblocks, U.T, t_unit * H.T, ca.repmat(p, 1, N)
    )
    nodes = node_out.map(N + 1)(X, ca.repmat(p, 1, N + 1))  # (2, N+1): position, speed
    col_out = ca.reshape(col_out, 2, N * d)  # interval-major, point-minor
    first = np.concatenate([[0], np.cumsum(n)])
    phase_sum = ca.vertcat(*[T[i] - ca.sum1(H[first[i] : first[i + 1]]) for i in range(3)])
    mean_h = ca.vertcat(*[ca.repmat(T[i] / n[i], n[i], 1) for i in range(3)])
    spread = ca.vertcat(H - H_LO * mean_h, H_HI * mean_h - H)  # >= 0, linear in H and T
    x_end = X[:, N] * scale
    xdot_end = f(x_end, u_hold, p)
    drive, drive_rate = _drive(family)(x_end, xdot_end, p)  # both over the drive's size
    steady = ca.vertcat(drive_rate, (xdot_end / scale)[_held(family)])
    g = ca.vertcat(
        ca.vec(res_all), ca.vec(ends - X[:, 1:]), phase_sum, steady, drive, spread, ca.sum1(T),
        nodes[0, :].T, col_out[0, :].T, nodes[1, :].T, col_out[1, :].T,
    )  # fmt: skip
    w_rise, w_end, w_grid = par[n_p], par[n_p + 1], par[n_p + 2]
    # [s] / t_unit: the grid term's weight is per second, as the rotary servo's
    obj = w_rise * T[1] + w_end * ca.sum1(T) + w_grid * t_unit * ca.sumsqr(H - mean_h)
    opts = ipopt_options(max_iter, warm)
    return ca.nlpsol("family_time_optimal", "ipopt", {"x": v, "p": par, "f": obj, "g": g}, opts)


def bounds(
    lay: Layout,
    family: Family,
    params: ParamSet,
    amplitude: float,
    tol: float,
    t_final: float | None,
    monotone: bool,
    t_unit: float,
    h_max: float | None = None,
):
    """``(lbx, ubx, lbg, ubg)`` for a step of signed size ``amplitude`` from the origin
    (times in units of ``t_unit`` [s]; ``h_max`` [s] caps every interval, None: no cap)."""
    N, nx, d = lay.N, lay.nx, DEGREE
    n1, n2, _ = lay.n
    s, a = math.copysign(1.0, amplitude), abs(amplitude)
    origin = float(family.reference_origin(params))
    u_max = float(getattr(params, family.saturation))
    scale = family.state_scale
    fr = family.friction
    lb = lay.split(np.full(lay.size, -np.inf))  # views into the flat arrays
    ub = lay.split(np.full(lay.size, np.inf))
    lb["T"][:], ub["T"][:] = T_MIN / t_unit, T_MAX / t_unit
    lb["H"][:], ub["H"][:] = 0.0, (T_MAX if h_max is None else h_max) / t_unit
    lb["U"][:], ub["U"][:] = -u_max, u_max
    lb["hold"][:], ub["hold"][:] = -u_max, u_max
    rest = family.rest_state(params, origin) / scale
    lb["X"][0], ub["X"][0] = rest, rest  # start at rest at the origin
    lb["X"][N, fr.speed_state], ub["X"][N, fr.speed_state] = 0.0, 0.0  # end at rest
    # progress s*(y - origin) at nodes and collocation points
    lo_node, hi_node = np.zeros(N + 1), np.full(N + 1, a)
    hi_node[: n1 + 1] = 0.1 * a  # first crossings: below 10 % before t10, 90 % before t90
    hi_node[n1 + 1 : n1 + n2 + 1] = 0.9 * a
    lo_node[n1], lo_node[n1 + n2] = 0.1 * a, 0.9 * a
    lo_node[N] = a * (1 - tol)
    lo_col, hi_col = np.zeros(N * d), np.repeat([0.1 * a, 0.9 * a, a], np.array(lay.n) * d)
    y_lo, y_hi = _position_bounds(s, origin, np.append(lo_node, lo_col), np.append(hi_node, hi_col))
    v_lo, v_hi = np.full(N * (d + 1) + 1, -np.inf), np.full(N * (d + 1) + 1, np.inf)
    if monotone:  # the load never moves away from the target: s*speed >= 0
        (v_lo if s > 0 else v_hi)[:] = 0.0
    n_eq = nx * d * N + nx * N + 3 + 1 + len(_held(family))
    terms, _ = fr.coefficients(params)
    hold = HOLD_MARGIN * fr.level(params) / sum(abs(c) * scale[i] for i, c in terms)
    t_max = np.inf if t_final is None else t_final / t_unit
    lbg = np.concatenate([np.zeros(n_eq), [-hold], np.zeros(2 * N), [0.0], y_lo, v_lo])
    ubg = np.concatenate([np.zeros(n_eq), [hold], np.full(2 * N, np.inf), [t_max], y_hi, v_hi])
    return lay.join(lb), lay.join(ub), lbg, ubg


def _position_bounds(s: float, origin: float, lo: np.ndarray, hi: np.ndarray):
    """Position bounds from progress bounds ``lo <= s*(y - origin) <= hi``."""
    if s > 0:
        return origin + lo, origin + hi
    return origin - hi, origin - lo


def from_trajectory(
    lay: Layout, scale: np.ndarray, t_s, x_s, u_s, T, u_max: float, t_unit: float
) -> np.ndarray:
    """Decision vector from a sampled trajectory (t (M,) [s], x (M, nx) SI, u (M,)) and
    phases T [s]; its times in units of ``t_unit`` [s]."""
    tau = radau()[0]
    t_s = np.asarray(t_s, dtype=float) / t_unit
    T = np.clip(np.asarray(T, dtype=float), 10 * T_MIN, T_MAX) / t_unit
    H = np.repeat(T / np.array(lay.n), lay.n)
    t_nodes = np.concatenate([[0.0], np.cumsum(H)])
    t_col = (t_nodes[:-1, None] + H[:, None] * tau[None, 1:]).ravel()
    X = np.stack([np.interp(t_nodes, t_s, x_s[:, i]) for i in range(lay.nx)], axis=-1) / scale
    Z = np.stack([np.interp(t_col, t_s, x_s[:, i]) for i in range(lay.nx)], axis=-1) / scale
    U = np.clip(np.interp(t_nodes[:-1] + H / 2, t_s, u_s), -u_max, u_max)
    return lay.join({"T": T, "H": H, "U": U, "X": X, "Z": Z, "hold": [0.0]})


def oscillation_frequency(family: Family, params: ParamSet, x: np.ndarray, u: np.ndarray) -> float:
    """Fastest oscillation [rad/s] of the smooth model linearised along states ``x`` (M, nx)
    [SI] under drives ``u`` (M,): the largest imaginary part of the Jacobian's eigenvalues
    (0 if none oscillates). Radau IIA damps the stiff real modes by itself; an oscillating
    mode must be resolved by the grid, or the optimiser exploits the integration error."""
    f = smooth_rhs(family, family.default_smoothing)
    xs, us = ca.SX.sym("x", family.n_states), ca.SX.sym("u")
    jac = ca.Function("smooth_jacobian", [xs, us], [ca.jacobian(f(xs, us, params.to_vector()), xs)])
    w = 0.0
    for xk, uk in zip(x, u, strict=True):
        ev = np.linalg.eigvals(np.array(jac(xk, uk)))
        w = max(w, float(np.max(np.abs(ev.imag))))
    return w


# -- warm start: bang-bang on the smooth model ------------------------------------------


@dataclass(frozen=True)
class BangBang:
    """Full drive towards the target, full reverse from ``t_switch``, at rest at ``t_stop``.

    Attributes
    ----------
    t : (M,) time [s]; x : (M, nx) states [SI]; u : (M,) drive [V]
    t_switch, t_stop : switching instant, first rest of the load after it [s]
    position_stop : load position at the stop [position unit]
    """

    t: np.ndarray
    x: np.ndarray
    u: np.ndarray
    t_switch: float
    t_stop: float
    position_stop: float


@lru_cache(maxsize=8)
def _arc(family: Family, smoothing: Smoothing) -> ca.Function:
    """CVODES over ``[0, h]`` at constant u on scaled states, ``_SAMPLES`` uniform outputs."""
    f = smooth_rhs(family, smoothing)
    scale = ca.DM(family.state_scale)
    n_p = len(family.params_type.names())
    z, u, h = ca.SX.sym("z", family.n_states), ca.SX.sym("u"), ca.SX.sym("h")
    p = ca.SX.sym("p", n_p)
    dae = {"x": z, "p": ca.vertcat(p, u, h), "ode": h * f(z * scale, u, p) / scale}
    grid = [k / _SAMPLES for k in range(1, _SAMPLES + 1)]
    opts = {"abstol": 1e-9, "reltol": 1e-8, "max_num_steps": 100_000}
    return ca.integrator("family_bang_arc", "cvodes", dae, 0.0, grid, opts)


def bang_bang(family: Family, params: ParamSet, amplitude: float, smoothing: Smoothing) -> BangBang:
    """Bang-bang trajectory from rest at the origin that comes to rest at the target.

    The drive sign that moves the load towards the target is found by a probe (the
    rotary servo's gains are negative). Raises ValueError if full drive never covers
    the step or the switching time cannot be bracketed; RuntimeError from CVODES.
    """
    F = _arc(family, smoothing)
    scale = family.state_scale
    p_vec = params.to_vector()
    u_max = float(getattr(params, family.saturation))
    origin = float(family.reference_origin(params))
    x_rest = family.rest_state(params, origin)
    s = math.copysign(1.0, amplitude)

    def run(x0, u, h):
        out = F(x0=x0 / scale, p=np.concatenate([p_vec, [u, h]]))["xf"]
        return np.asarray(out).T * scale  # (_SAMPLES, nx) SI

    def progress(x):
        return s * (np.asarray(family.position_of(x, params), float) - origin)

    def speed(x):
        return s * np.asarray(family.speed_of(x, params), float)

    probe = run(x_rest, u_max, 0.01)
    u_acc = u_max if progress(probe[-1:])[0] > 0 else -u_max  # the drive towards the target
    goal = abs(amplitude)
    h_acc = 0.05
    for _ in range(10):
        acc = run(x_rest, u_acc, h_acc)
        if progress(acc[-1:])[0] >= goal:
            break
        h_acc *= 2
    else:
        raise ValueError(f"full drive never covers the step {amplitude:g} within {h_acc:g} s")
    t_acc = h_acc * np.arange(1, _SAMPLES + 1) / _SAMPLES
    t_hi = float(t_acc[np.flatnonzero(progress(acc) >= goal)[0]])
    h_brake = max(2 * t_hi, 0.02)

    def state_at(t_sw):
        return np.array([np.interp(t_sw, np.append(0, t_acc), np.append(x_rest[i], acc[:, i]))
                         for i in range(len(scale))])  # fmt: skip

    def braked(t_sw: float):
        x_sw = state_at(t_sw)
        arc = run(x_sw, -u_acc, h_brake)
        w = np.concatenate([speed(x_sw[None, :]), speed(arc)])
        y = np.concatenate([progress(x_sw[None, :]), progress(arc)])
        k = np.flatnonzero(w <= 0)
        k = int(k[0]) if k.size else len(w) - 1
        t_b = h_brake * np.arange(_SAMPLES + 1) / _SAMPLES
        if k == 0:
            return x_sw, arc[:0], 0.0, y[0]
        frac = w[k - 1] / (w[k - 1] - w[k]) if w[k] <= 0 else 1.0
        return (
            x_sw,
            arc[:k],
            t_b[k - 1] + frac * (t_b[k] - t_b[k - 1]),
            y[k - 1] + frac * (y[k] - y[k - 1]),
        )

    try:
        t_sw = brentq(lambda t: braked(t)[3] - goal, 0.0, t_hi, xtol=1e-7)
    except ValueError:
        raise ValueError(f"no switching time brings the load to rest at {amplitude:g}") from None
    x_sw, arc, t_stop, y_stop = braked(t_sw)
    keep = t_acc < t_sw
    t_b = t_sw + h_brake * np.arange(1, len(arc) + 1) / _SAMPLES
    t = np.concatenate([[0.0], t_acc[keep], [t_sw], t_b])
    x = np.vstack([x_rest[None, :], acc[keep], x_sw[None, :], arc])
    u = np.where(t < t_sw, u_acc, -u_acc)
    return BangBang(t, x, u, float(t_sw), float(t_sw + t_stop), float(origin + s * y_stop))
