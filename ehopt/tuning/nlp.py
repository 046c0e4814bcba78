"""Assembly of the PD tuning NLP for IPOPT (used by `ehopt.tuning.gains`; see its docstring).

Variables (scaled to O(1) by `GAIN_SCALE`, `TIME_SCALE`, `FREQ_SCALE`)::

    v = [kp, kd, (t10_s, rise_s) for each scenario s, zeta, (wc_j) for each parameter set j]

Scenario s uses ``theta_s = (kp, kd, t10_s, rise_s) = P_s v`` (physical units):
segment 1 ``[0, t10]`` has steps ``t10/N1``, segment 2 ``[t10, t10 + rise]``
steps ``rise/N2``, segment 3 ``[t90, t_final]`` steps ``(t_final - t10 - rise)*c_k``
(graded fractions ``c``). The segment lengths are kept positive by simple
bounds (``t10, rise <= SEGMENT_FRACTION*t_final``), which IPOPT never violates,
so no iterate integrates backwards.

The y rows (normalised load angle at grid points) carry exact first and
second derivatives from the sensitivity integrator; the few linear rows and
the phase-margin rows get theirs from CasADi AD (small expressions).
"""

from __future__ import annotations

import math

import casadi as ca
import numpy as np

from ehopt.linear.loop import rest_loop, rest_loop_per_gain
from ehopt.model.paramset import ParamSet
from ehopt.sim.shooting import N_THETA, PAIRS, position_readout, rest_start

GAIN_SCALE, TIME_SCALE, FREQ_SCALE = 10.0, 0.1, 100.0
SEGMENT_FRACTION = 0.4  # t10 and the rise each at most this share of t_final
# frequencies [rad/s] where the modulus margin is imposed: 200 points per decade (1.2 %
# apart), fine enough for a lightly damped hydraulic resonance's peak; the rows are
# quadratic in (kp, kd) and cost little
MODULUS_GRID = np.geomspace(0.1, 1e5, 1201)


def loop_response(params: ParamSet) -> ca.Function:
    """``(w [rad/s], kp, kd) -> (Re L, Im L)`` of the nominal loop ``K (jwI - A)^-1 B``.

    Same plant and loop break (valve input, at rest) as `ehopt.linear.loop.rest_margins`.
    """
    loop = rest_loop(params)
    A, b = loop.A, loop.b
    ka, kb = loop.ka, loop.kb  # K is linear: K = kp*ka + kd*kb
    w, kp, kd = ca.SX.sym("w"), ca.SX.sym("kp"), ca.SX.sym("kd")
    n = A.shape[0]
    # (jwI - A)(gr + j gi) = b  <=>  [[-A, -wI], [wI, -A]] [gr; gi] = [b; 0]
    M = ca.blockcat([[ca.DM(-A), -w * ca.SX.eye(n)], [w * ca.SX.eye(n), ca.DM(-A)]])
    g = ca.solve(M, ca.vertcat(ca.DM(b), ca.DM.zeros(n)))
    k = kp * ca.DM(ka) + kd * ca.DM(kb)
    return ca.Function("loop_response", [w, kp, kd], [ca.dot(k, g[:n]), ca.dot(k, g[n:])])


class TuningProblem:
    """The NLP for given scenarios, grids and smoothing widths (rebuilt per stage).

    Parameters
    ----------
    scenarios : `ehopt.tuning.gains.Scenario` sequence; options : `ehopt.tuning.gains.TuneOptions`
    sh : `ehopt.sim.shooting.Shooter`; meshes : per scenario ``(N1, N2, fractions3)``
    widths : (4,) smoothing widths; p_only : Kd fixed to 0 (by its bounds)
    final_error : impose the final-error tolerance
    kp_min : lower bound on Kp (the stall bound, or a tiny positive number)
    pm_params : parameter sets the phase margin must hold for (default: every scenario's)
    """

    def __init__(
        self, scenarios, options, sh, meshes, widths, p_only, final_error, kp_min, pm_params=None
    ):
        self.scenarios, self.options, self.sh = tuple(scenarios), options, sh
        self.meshes, self.widths = meshes, np.asarray(widths, float)
        self.p_only, self.final_error, self.kp_min = p_only, final_error, kp_min
        self.n_s = len(self.scenarios)
        self.pm_sets: list[ParamSet] = []
        if options.phase_margin_deg is not None:
            # the margin holds for every distinct parameter set of the scenarios, or for
            # the given ones (e.g. the nominal plant only)
            for params in pm_params or [sc.params for sc in self.scenarios]:
                if not any(params == q for q in self.pm_sets):
                    self.pm_sets.append(params)
        self.mm_sets: list[ParamSet] = []
        if getattr(options, "modulus_margin", None) is not None:
            for params in pm_params or [sc.params for sc in self.scenarios]:
                if not any(params == q for q in self.mm_sets):
                    self.mm_sets.append(params)
        self.i_zeta = 2 + 2 * self.n_s
        self.n_v = self.i_zeta + 1 + len(self.pm_sets)
        self.v = ca.MX.sym("v", self.n_v)
        self.P = []
        for s in range(self.n_s):
            P = np.zeros((N_THETA, self.n_v))
            P[0, 0] = P[1, 1] = GAIN_SCALE
            P[2, 2 + 2 * s] = P[3, 3 + 2 * s] = TIME_SCALE
            self.P.append(P)
        self.y_rows = [self._y_rows(s) for s in range(self.n_s)]
        # the load position is scale_k * z[k] / divisor (the family's readout); its
        # rows of d z_k/d theta and d2 z_k/d theta2 in the carried state of the shooter
        self.readouts = [position_readout(sc.params) for sc in self.scenarios]
        if len({k for k, _, _ in self.readouts}) != 1:
            raise ValueError("the scenarios read the position from different states")
        k = self.readouts[0][0]
        self.s_rows = sh.sensitivity_rows(k, 1)
        self.q_rows = sh.sensitivity_rows(k, 2)

    # --- variables -----------------------------------------------------------------------
    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Scaled simple bounds ``(lbx, ubx)``."""
        o = self.options
        lbx, ubx = np.full(self.n_v, -np.inf), np.full(self.n_v, np.inf)
        lbx[0], ubx[0] = self.kp_min / GAIN_SCALE, o.kp_max / GAIN_SCALE
        lbx[1], ubx[1] = (0.0, 0.0) if self.p_only else (0.0, o.kd_max / GAIN_SCALE)
        for s, sc in enumerate(self.scenarios):
            lbx[2 + 2 * s : 4 + 2 * s] = 1e-4 / TIME_SCALE
            ubx[2 + 2 * s : 4 + 2 * s] = SEGMENT_FRACTION * sc.t_final / TIME_SCALE
        lbx[self.i_zeta] = 0.0
        lbx[self.i_zeta + 1 :] = 1e-2  # crossover frequency > 1 rad/s
        return lbx, ubx

    def pack(self, kp, kd, times, crossovers) -> np.ndarray:
        """Scaled vector from gains, ``[(t10, rise)]`` per scenario [s] and crossovers [rad/s]."""
        x = np.zeros(self.n_v)
        x[0], x[1] = kp / GAIN_SCALE, kd / GAIN_SCALE
        for s, (t10, rise) in enumerate(times):
            x[2 + 2 * s], x[3 + 2 * s] = t10 / TIME_SCALE, rise / TIME_SCALE
        x[self.i_zeta] = max(r for _, r in times) / TIME_SCALE
        x[self.i_zeta + 1 :] = np.asarray(crossovers, float) / FREQ_SCALE
        return x

    def unpack(self, x: np.ndarray) -> dict:
        """Physical values of a scaled vector."""
        times = [
            (float(x[2 + 2 * s] * TIME_SCALE), float(x[3 + 2 * s] * TIME_SCALE))
            for s in range(self.n_s)
        ]
        return {
            "kp": float(x[0] * GAIN_SCALE),
            "kd": float(x[1] * GAIN_SCALE),
            "times": times,
            "zeta": float(x[self.i_zeta] * TIME_SCALE),
            "crossovers": [float(w * FREQ_SCALE) for w in x[self.i_zeta + 1 :]],
        }

    # --- shooting ----------------------------------------------------------------------
    def _grid(self, s: int, order: int) -> ca.MX:
        """Carried states after every step of scenario s, ``(state_size, N1 + N2 + N3)``."""
        sc, (n1, n2, frac3) = self.scenarios[s], self.meshes[s]
        theta = ca.mtimes(ca.DM(self.P[s]), self.v)
        kp, kd, t10, rise = theta[0], theta[1], theta[2], theta[3]
        p, w = ca.DM(sc.params.to_vector()), ca.DM(self.widths)
        segments = (
            (t10, (0, 0, 1, 0), np.full(n1, 1 / n1)),
            (rise, (0, 0, 0, 1), np.full(n2, 1 / n2)),
            (sc.t_final - t10 - rise, (0, 0, -1, -1), frac3),
        )
        za = ca.DM(rest_start(sc.params, self.sh, order))
        blocks = []
        for length, dlength, frac in segments:
            h = length * ca.DM(frac).T
            fn = self.sh.trajectory(order, len(frac))
            if order == 0:
                Z = fn(za, h, sc.amplitude, kp, kd, p, w)
            else:
                Z = fn(za, h, ca.DM(np.outer(dlength, frac)), sc.amplitude, kp, kd, p, w)
            blocks.append(Z)
            za = Z[:, -1]
        return ca.horzcat(*blocks)

    def _y_rows(self, s: int):
        """Grid indices and bounds of the y rows of scenario s, with each row's kind."""
        n1, n2, frac3 = self.meshes[s]
        n3 = len(frac3)
        o = self.options
        idx = [n1 - 1, n1 + n2 - 1]
        lb, ub, kind = [0.1, 0.9], [0.1, 0.9], ["y(t10) = 10 %", "y(t90) = 90 %"]
        before = list(range(n1 - 1)) + list(range(n1, n1 + n2 - 1))
        idx += before
        lb += [-np.inf] * len(before)
        ub += [0.1] * (n1 - 1) + [0.9] * (n2 - 1)
        kind += ["first crossing"] * len(before)
        idx += list(range(n1 + n2, n1 + n2 + n3))
        lb += [-np.inf] * n3
        ub += [1 - o.overshoot_margin_pct / 100] * n3
        kind += ["no overshoot"] * n3
        idx.append(n1 + n2 + n3 - 1)
        lb.append(1 - o.final_error_pct / 100 if self.final_error else -np.inf)
        ub.append(np.inf)
        kind.append("final error")
        return idx, lb, ub, kind

    def grid_times(self, s: int, x: np.ndarray) -> np.ndarray:
        """Times [s] of the grid points of scenario s at the scaled point x."""
        n1, n2, frac3 = self.meshes[s]
        t10, rise = self.unpack(x)["times"][s]
        t1 = t10 * np.arange(1, n1 + 1) / n1
        t2 = t10 + rise * np.arange(1, n2 + 1) / n2
        t3 = t10 + rise + (self.scenarios[s].t_final - t10 - rise) * np.cumsum(frac3)
        return np.concatenate([t1, t2, t3])

    # --- other rows ----------------------------------------------------------------------
    def _linear_rows(self):
        """``rise_s - zeta <= 0`` (the epigraph of the min-max)."""
        rows = np.zeros((self.n_s, self.n_v))
        for s in range(self.n_s):
            rows[s, 3 + 2 * s], rows[s, self.i_zeta] = 1.0, -1.0
        return rows, [-np.inf] * self.n_s, [0.0] * self.n_s

    @property
    def n_linear(self) -> int:
        """Number of linear rows (the epigraph rows first, one per scenario)."""
        return self._linear_rows()[0].shape[0]

    def _margin_rows(self):
        """``|L|^2 - 1 = 0``, ``Re L + cos(PM) >= 0``, ``Im L <= 0`` per parameter set."""
        if not self.pm_sets:
            return ca.MX(0, 1), [], []
        cos_pm = math.cos(math.radians(self.options.phase_margin_deg))
        kp, kd = GAIN_SCALE * self.v[0], GAIN_SCALE * self.v[1]
        rows, lb, ub = [], [], []
        for j, params in enumerate(self.pm_sets):
            re, im = loop_response(params)(FREQ_SCALE * self.v[self.i_zeta + 1 + j], kp, kd)
            rows += [re**2 + im**2 - 1, re + cos_pm, im]
            lb += [0.0, 0.0, -np.inf]
            ub += [0.0, np.inf, 0.0]
        mod, mod_lb, mod_ub = self._modulus_rows()
        return ca.vertcat(*rows, mod), lb + mod_lb, ub + mod_ub

    def _modulus_rows(self, delay_s: float = 0.0, speed_path=None):
        """``|1 + L(jw) e^{-jw delay}|^2 >= s_min^2`` on `MODULUS_GRID`, per parameter set.

        The modulus margin ``s_min`` (the Nyquist curve's least distance from -1, the
        inverse of the sensitivity peak) bounds the gain margin (``>= 1/(1 - s_min)``)
        and the phase margin (``>= 2 asin(s_min/2)``) at *every* crossing, where the
        phase-margin rows follow one gain crossover only: a lightly damped hydraulic
        resonance (the cylinder's) can cross again far above it. ``speed_path``:
        ``(Re, Im)`` on the grid of what the Kd term reads per unit speed (a sampled
        loop's filter and position difference; None: the speed itself).
        """
        s_min = getattr(self.options, "modulus_margin", None)
        if s_min is None or not self.mm_sets:
            return ca.MX(0, 1), [], []
        kp, kd = GAIN_SCALE * self.v[0], GAIN_SCALE * self.v[1]
        rows = []
        for params in self.mm_sets:
            # L is linear in the gains: its parts per unit gain are numbers, computed once
            # (differentiating the frequency responses' solves instead cost most of an
            # iteration on the grid's 1201 frequencies)
            l_kp, l_kd = rest_loop_per_gain(params, MODULUS_GRID, delay_s, speed_path)
            a_re, a_im, b_re, b_im = (
                ca.DM(v) for v in (l_kp.real, l_kp.imag, l_kd.real, l_kd.imag)
            )
            rows.append((1 + kp * a_re + kd * b_re) ** 2 + (kp * a_im + kd * b_im) ** 2)
        n = MODULUS_GRID.size * len(self.mm_sets)
        return ca.vertcat(*rows), [s_min**2] * n, [np.inf] * n

    def _gain_cost(self):
        """``gain_weight (Kp + Kd)`` [s]: among gains of the same rise time (a saturated
        step's plateau), the smallest; 0 (no term) by default."""
        weight = getattr(self.options, "gain_weight", 0.0)
        if not weight:
            return 0
        return weight * GAIN_SCALE * (self.v[0] + self.v[1])

    @property
    def n_modulus(self) -> int:
        """Number of modulus-margin rows (after the phase-margin rows)."""
        return MODULUS_GRID.size * len(self.mm_sets)

    @property
    def row_offsets(self) -> dict[str, int]:
        """Start index of the linear and the margin rows in g."""
        n_y = sum(len(r[0]) for r in self.y_rows)
        return {"linear": n_y, "margin": n_y + self.n_linear}

    # --- IPOPT functions -------------------------------------------------------------------
    def build(self):
        """``(nlp, {"jac_g", "hess_lag"}, lbg, ubg)`` for `casadi.nlpsol`."""
        lin, lin_lb, lin_ub = self._linear_rows()
        marg, m_lb, m_ub = self._margin_rows()
        lbg = [b for r in self.y_rows for b in r[1]] + lin_lb + m_lb
        ubg = [b for r in self.y_rows for b in r[2]] + lin_ub + m_ub
        lam = ca.MX.sym("lam_g", len(lbg))
        lam_f = ca.MX.sym("lam_f")
        g0, g1, jac = [], [], []
        H = ca.MX.zeros(self.n_v, self.n_v)
        offset = 0
        for s, (idx, _, _, _) in enumerate(self.y_rows):
            sc = self.scenarios[s]
            k, scale_k, divisor = self.readouts[s]
            c = scale_k / (divisor * sc.amplitude)
            # y = (position - origin)/amplitude; the rotary servo's origin is 0
            origin = float(self.sh.family.reference_origin(sc.params))
            shift = origin / sc.amplitude
            Ps = ca.DM(self.P[s])
            y0 = c * self._grid(s, 0)[k, idx].T
            Z1 = self._grid(s, 1)
            y1 = c * Z1[k, idx].T
            g0.append(y0 - shift if shift else y0)
            g1.append(y1 - shift if shift else y1)
            jac.append(ca.mtimes((c * Z1[self.s_rows, :][:, idx]).T, Ps))
            q = ca.mtimes(
                c * self._grid(s, 2)[self.q_rows, :][:, idx], lam[offset : offset + len(idx)]
            )
            Hs = ca.MX.zeros(N_THETA, N_THETA)
            for k, (a, b) in enumerate(PAIRS):
                Hs[a, b] = Hs[b, a] = q[k]
            H = H + ca.mtimes([Ps.T, Hs, Ps])
            offset += len(idx)
        lin_g = ca.mtimes(ca.DM(lin), self.v)
        if marg.shape[0]:
            H = H + ca.hessian(ca.dot(lam[self.row_offsets["margin"] :], marg), self.v)[0]
        tie = self.options.tie_break * sum(self.v[3 + 2 * s] for s in range(self.n_s)) / self.n_s
        nlp = {
            "x": self.v,
            "f": TIME_SCALE * (self.v[self.i_zeta] + tie) + self._gain_cost(),
            "g": ca.vertcat(*g0, lin_g, marg),
        }
        p = ca.MX.sym("p", 0)
        jac_g = ca.vertcat(*jac, ca.DM(lin), ca.jacobian(marg, self.v))
        fns = {
            "jac_g": ca.Function("tune_jac_g", [self.v, p], [ca.vertcat(*g1, lin_g, marg), jac_g]),
            "hess_lag": ca.Function("tune_hess_l", [self.v, p, lam_f, lam], [ca.triu(H)]),
        }
        return nlp, fns, lbg, ubg

    # --- reading the solution ----------------------------------------------------------------
    def active(self, x: np.ndarray, lam_g: np.ndarray, lam_x: np.ndarray) -> list[str]:
        """The constraints with non-negligible multipliers, in words."""
        scale = max(1.0, float(np.max(np.abs(lam_g))) if lam_g.size else 1.0)
        thr = 1e-6 * scale
        notes, offset = [], 0
        for s, sc in enumerate(self.scenarios):
            idx, _, _, kind = self.y_rows[s]
            lam = lam_g[offset : offset + len(idx)]
            t = self.grid_times(s, x)[idx]
            for name in ("no overshoot", "first crossing", "final error"):
                sel = [i for i, k in enumerate(kind) if k == name and abs(lam[i]) > thr]
                if sel:
                    worst = max(sel, key=lambda i: abs(lam[i]))
                    notes.append(f"{sc.name}: {name} (binding at t = {t[worst]:.4f} s)")
            offset += len(idx)
        lin0 = self.row_offsets["linear"]
        for s, sc in enumerate(self.scenarios):
            if lam_g[lin0 + s] > thr:
                notes.append(f"{sc.name}: the largest rise time (min-max epigraph)")
        m0 = self.row_offsets["margin"]
        for j in range(len(self.pm_sets)):
            if abs(lam_g[m0 + 3 * j + 1]) > thr:
                notes.append(f"phase margin >= {self.options.phase_margin_deg:g} deg (set {j})")
        k0 = m0 + 3 * len(self.pm_sets)
        for j in range(len(self.mm_sets)):
            lam = lam_g[k0 + j * MODULUS_GRID.size : k0 + (j + 1) * MODULUS_GRID.size]
            if lam.size and np.max(np.abs(lam)) > thr:
                w = MODULUS_GRID[int(np.argmax(np.abs(lam)))]
                s_min = self.options.modulus_margin
                notes.append(f"modulus margin >= {s_min:g} (set {j}, binding at {w:.4g} rad/s)")
        lbx, ubx = self.bounds()
        names = ["Kp", "Kd"] + [
            f"{'t10' if i % 2 == 0 else 'rise'} of {self.scenarios[i // 2].name}"
            for i in range(2 * self.n_s)
        ]
        for i, name in enumerate(names):
            if name == "Kd" and self.p_only:
                continue
            if lam_x[i] < -thr:
                what = " (stall-error bound)" if i == 0 and self.final_error else ""
                notes.append(f"{name} at its lower bound{what}")
            elif lam_x[i] > thr:
                notes.append(f"{name} at its upper bound")
        return notes
