"""Radau collocation of the rotary servo's step: the NLP of `ehopt.limit.time_optimal`.

Decision vector ``[T(3), H(N), U(N), X(4, N+1), Z(4, d, N), u_hold]`` (its `Layout` and
the Radau IIA points: `ehopt.limit.radau`, which any family's NLP shares):

- ``T``: durations of the phases ``[0, t10]``, ``[t10, t90]``, ``[t90, t_end]`` [s];
- ``H``: interval lengths [s], free within ``[H_LO, H_HI]`` times the phase mean,
  so nodes can move to switching instants (bang-bang arcs) and idle intervals
  can shrink; a small penalty on deviations from the uniform grid removes the
  flat directions of equivalent grids;
- ``U``: amplifier voltage per interval [V] (piecewise constant), ``|U| <= u_max``;
- ``X``, ``Z``: states at nodes and at the ``d = 3`` Radau IIA points of each
  interval, scaled by ``STATE_SCALE["flow"]``. Radau IIA is L-stable, so the
  stiff hydraulic (-7650 rad/s) and valve (-435 rad/s) poles need no tiny steps;
- ``u_hold``: the drive that holds the final state (valve flow steady).

Constraints: collocation and continuity equations; ``T_i = sum(H in phase i)``;
the progress ``sign(A)*theta_load`` in ``[0, 10 %]`` in phase 1, ``[0, 90 %]``
in phase 2, ``[0, 100 %]`` in phase 3 at every node and collocation point, with
equality to 10 % / 90 % at the phase ends (first crossings, no overshoot, no
undershoot); start at rest; at ``t_end``: ``omega = 0``, ``|Vm*p_load|`` within
``HOLD_MARGIN*Tc`` (held by stiction), ``p_load' = q' = 0`` under ``u_hold``
(steady valve flow), ``theta_load`` within the final-error tolerance.
Objective ``w_rise*T_2 + w_end*sum(T) + w_grid*|H - mean|^2`` (parameters).
"""

from __future__ import annotations

import math
from functools import lru_cache

import casadi as ca
import numpy as np

from ehopt.limit.radau import DEGREE, Layout, ipopt_options, radau
from ehopt.model.families.rotary_params import Params
from ehopt.model.families.rotary_servo import STATE_SCALE, servo_model
from ehopt.model.family import Smoothing

SCALE = STATE_SCALE["flow"]
H_LO, H_HI = 0.1, 4.0  # interval length bounds relative to the phase mean
HOLD_MARGIN = 0.5  # end pressure within this fraction of the stiction band
T_MIN, T_MAX = 1e-4, 60.0  # s, phase duration bounds
N_PAR = len(Params.names()) + 3  # NLP parameters: p(16), w_rise, w_end, w_grid


@lru_cache(maxsize=16)
def build_solver(
    n: tuple[int, int, int], smoothing: Smoothing, max_iter: int, warm: bool = False
) -> ca.Function:
    """IPOPT solver (exact Hessian) for the layout ``Layout(n)``; parameters of size N_PAR.

    ``warm``: for starts from a previous solution (refined grid, narrower smoothing):
    a small initial barrier and bound push keep IPOPT near that solution instead of
    pushing every active bound (bang-bang arcs, rests) into the interior first.
    """
    lay = Layout(n)
    N, d = lay.N, DEGREE
    _, C, D, _ = radau()
    model = servo_model("flow", smoothing)
    f = model.function()
    n_p = model.p.numel()

    xk, zk = ca.SX.sym("xk", 4), ca.SX.sym("zk", 4, d)
    uk, hk, pk = ca.SX.sym("uk"), ca.SX.sym("hk"), ca.SX.sym("p", n_p)
    pts = [xk] + [zk[:, j] for j in range(d)]
    res = []
    for j in range(1, d + 1):
        slope = sum(C[r, j] * pts[r] for r in range(d + 1))
        res.append(slope - hk * f(pts[j] * SCALE, uk, 0, 0, pk) / SCALE)
    x_end = sum(D[r] * pts[r] for r in range(d + 1))
    interval = ca.Function("interval", [xk, zk, uk, hk, pk], [ca.vertcat(*res), x_end])

    v = ca.SX.sym("v", lay.size)
    par = ca.SX.sym("par", N_PAR)
    sl = lay.slices()
    T, H, U, u_hold = v[sl["T"]], v[sl["H"]], v[sl["U"]], v[sl["hold"]]
    X = ca.reshape(v[sl["X"]], 4, N + 1)
    Z = ca.reshape(v[sl["Z"]], 4 * d, N)
    Zblocks = ca.horzcat(*[ca.reshape(Z[:, k], 4, d) for k in range(N)])
    res_all, ends = interval.map(N)(X[:, :N], Zblocks, U.T, H.T, ca.repmat(par[:n_p], 1, N))
    first = np.concatenate([[0], np.cumsum(n)])
    phase_sum = ca.vertcat(*[T[i] - ca.sum1(H[first[i] : first[i + 1]]) for i in range(3)])
    mean_h = ca.vertcat(*[ca.repmat(T[i] / n[i], n[i], 1) for i in range(3)])
    spread = ca.vertcat(H - H_LO * mean_h, H_HI * mean_h - H)  # >= 0, linear in H and T
    # at rest and steady from t_end on under the hold drive: p_load' = q' = 0 (omega = 0
    # and the stiction band are bounds), so the exact plant stays where it stopped
    steady = (f(X[:, N] * SCALE, u_hold, 0, 0, par[:n_p]) / SCALE)[2:]
    g = ca.vertcat(ca.vec(res_all), ca.vec(ends - X[:, 1:]), phase_sum, steady, spread, ca.sum1(T))
    w_rise, w_end, w_grid = par[n_p], par[n_p + 1], par[n_p + 2]
    obj = w_rise * T[1] + w_end * ca.sum1(T) + w_grid * ca.sumsqr(H - mean_h)
    opts = ipopt_options(max_iter, warm)
    return ca.nlpsol("time_optimal", "ipopt", {"x": v, "p": par, "f": obj, "g": g}, opts)


def bounds(lay: Layout, A: float, params: Params, tol: float, t_final, monotone: bool):
    """``(lbx, ubx, lbg, ubg)`` for a step of signed size ``A`` [rad]."""
    N = lay.N
    n1, n2, _ = lay.n
    s, a = math.copysign(1.0, A), abs(A)
    lb = lay.split(np.full(lay.size, -np.inf))  # views into the flat arrays
    ub = lay.split(np.full(lay.size, np.inf))
    lb["T"][:], ub["T"][:] = T_MIN, T_MAX
    lb["H"][:], ub["H"][:] = 0.0, T_MAX
    lb["U"][:], ub["U"][:] = -params.u_max, params.u_max
    lb["hold"][:], ub["hold"][:] = -params.u_max, params.u_max
    # progress y = s*theta_load in [lo, hi] at each node (k = 0..N) and collocation point
    lo_node, hi_node = np.zeros(N + 1), np.full(N + 1, a)
    hi_node[: n1 + 1] = 0.1 * a  # first crossings: below 10 % before t10, 90 % before t90
    hi_node[n1 + 1 : n1 + n2 + 1] = 0.9 * a
    lo_node[n1], lo_node[n1 + n2] = 0.1 * a, 0.9 * a
    lo_node[N] = a * (1 - tol)
    hi_col = np.repeat([0.1 * a, 0.9 * a, a], lay.n)
    lb["X"][:, 0], ub["X"][:, 0] = _theta_bounds(s, lo_node, hi_node, params.n)
    th_lo, th_hi = _theta_bounds(s, np.zeros(N), hi_col, params.n)
    lb["Z"][:, :, 0], ub["Z"][:, :, 0] = th_lo[:, None], th_hi[:, None]
    if monotone:  # the load never moves away from the target: s*omega >= 0
        for part in ("X", "Z"):
            (lb if s > 0 else ub)[part][..., 1] = 0.0
    lb["X"][0], ub["X"][0] = 0.0, 0.0  # start at rest
    lb["X"][N, 1], ub["X"][N, 1] = 0.0, 0.0  # end at rest, held by stiction
    p_hold = HOLD_MARGIN * params.Tc / params.Vm / SCALE[2]
    lb["X"][N, 2], ub["X"][N, 2] = -p_hold, p_hold
    n_eq = 4 * DEGREE * N + 4 * N + 3 + 2
    lbg = np.concatenate([np.zeros(n_eq), np.zeros(2 * N), [0.0]])
    t_max = np.inf if t_final is None else t_final
    ubg = np.concatenate([np.zeros(n_eq), np.full(2 * N, np.inf), [t_max]])
    return lay.join(lb), lay.join(ub), lbg, ubg


def _theta_bounds(s: float, lo: np.ndarray, hi: np.ndarray, n: float):
    """Scaled motor-angle bounds from progress bounds ``lo <= s*theta/n <= hi``."""
    if s > 0:
        return lo * n / SCALE[0], hi * n / SCALE[0]
    return -hi * n / SCALE[0], -lo * n / SCALE[0]


def from_trajectory(lay: Layout, t_s, x_s, u_s, T, u_max: float) -> np.ndarray:
    """Decision vector from a sampled trajectory (t (M,), x (M, 4) SI, u (M,)) and phases T."""
    tau = radau()[0]
    T = np.clip(np.asarray(T, dtype=float), 10 * T_MIN, T_MAX)
    H = np.repeat(T / np.array(lay.n), lay.n)
    t_nodes = np.concatenate([[0.0], np.cumsum(H)])
    t_col = (t_nodes[:-1, None] + H[:, None] * tau[None, 1:]).ravel()
    X = np.stack([np.interp(t_nodes, t_s, x_s[:, i]) for i in range(4)], axis=-1) / SCALE
    Z = np.stack([np.interp(t_col, t_s, x_s[:, i]) for i in range(4)], axis=-1) / SCALE
    U = np.clip(np.interp(t_nodes[:-1] + H / 2, t_s, u_s), -u_max, u_max)
    return lay.join({"T": T, "H": H, "U": U, "X": X, "Z": Z, "hold": [0.0]})
