"""The PD tuning NLP for a sampled controller: the held control fits single shooting directly.

The same problem as `ehopt.tuning.gains` (min-max 10-90 % rise time over the
scenarios, no overshoot, final error, phase margin), transcribed on the
smooth *sampled* loop of `ehopt.sim.sampled_shooting`: the controller acts at
``t_k = k Ts``, its output reaches the valve ``d`` samples later and is held.
The grid follows the samples, fixed in time: each interval ``[k Ts, (k+1) Ts]``
is cut into ``m`` RODAS3 steps (``Ts/m <= h_max``), and every row keeps exact
first and second derivatives from the carried sensitivities.

Crossing times: ``t10`` and ``t90`` stay decision variables, tied to the
trajectory by the metric's own definition, the linear interpolation between
the two grid nodes that bracket the first crossing of the level ``L``:
``((t - t_a)/h)(y_b - y_a) = L - y_a``, a bilinear row. The brackets are an
active set: with the crossing off its bracket the row extrapolates the local
slope (smooth, feasible), and after each solve the brackets move to the main
grid's crossings and the NLP is solved again from its last point until they
stay (`solve_sampled_gains`). The first-crossing rows skip the nodes up to
20 samples before a bracket (so a crossing may travel that far in one solve)
and, with the no-overshoot rows, two samples after it.

Phase margin of the sampled loop: the zero-order hold and the computation
delay are taken as a pure delay ``tau = (d + 1/2) Ts`` on the analog loop,
``L_s(jw) = L(jw) e^{-jw tau}`` (the standard first-order account of a hold),
so the margin rows of `ehopt.tuning.nlp.TuningProblem` constrain
``Re, Im`` of ``L(jwc)`` rotated by ``-wc tau``.

Sensor noise and converter rounding are not in the NLP (they are not smooth);
the deployable design (`ehopt.tuning.deployable`) accounts for them with an
overshoot margin and certifies the result by Monte Carlo on the exact plant.
"""

from __future__ import annotations

import math
import time

import casadi as ca
import numpy as np

from ehopt.linear.loop import rest_margins
from ehopt.model.implementation import Implementation
from ehopt.model.presets import family_of
from ehopt.progress import Progress
from ehopt.sim.metrics import step_metrics
from ehopt.sim.sampled_shooting import (
    GAIN_DIRECTIONS,
    GAIN_PAIRS,
    SampledShooter,
    sampled_shooter,
    simulate_smooth_sampled,
)
from ehopt.sim.shooting import N_THETA, PAIRS, widths_vector
from ehopt.tuning.gains import (
    KP_MIN,
    SUCCESS,
    WARM_START,
    NlpResult,
    Scenario,
    TuneError,
    TuneOptions,
    kp_lower_bound,
    result_from_solution,
)
from ehopt.tuning.nlp import (
    FREQ_SCALE,
    GAIN_SCALE,
    MODULUS_GRID,
    TIME_SCALE,
    TuningProblem,
    loop_response,
)
from ehopt.tuning.sampled_loop import (
    SampledMesh,
    alpha_input,
    delay_time,
    differentiates,
    filter_coefficient,
    lowest_crossover,
    mesh_for,
    speed_path,
)

__all__ = [
    "SampledMesh",
    "SampledTuningProblem",
    "delay_time",
    "filter_coefficient",
    "solve_sampled_gains",
    "speed_path",
]

MAX_MOVES = 12  # re-solves while the crossing brackets still move
MAX_STALLS = 2  # of them, resumed after the iteration limit


class SampledTuningProblem(TuningProblem):
    """`TuningProblem` on the sampled grid (see the module docstring).

    Extra parameters: ``implementation`` (a sampled one) and the shooter of its delay;
    ``meshes`` are `SampledMesh` per scenario; ``pm_params`` as `TuningProblem`;
    ``nominal_scenarios``: only the first that many scenarios count in the
    objective and carry the final-error tolerance (default all); the others
    (parameter draws added for robustness) carry the no-overshoot bound only.
    """

    def __init__(
        self,
        scenarios,
        options: TuneOptions,
        sh: SampledShooter,
        meshes: list[SampledMesh],
        widths,
        p_only: bool,
        final_error: bool,
        kp_min: float,
        implementation: Implementation,
        pm_params=None,
        nominal_scenarios: int | None = None,
    ):
        self.implementation = implementation
        self.nominal_scenarios = (
            len(scenarios) if nominal_scenarios is None else int(nominal_scenarios)
        )
        self.alpha = alpha_input(implementation)
        self._steps = [mesh.steps() for mesh in meshes]  # before super(): _y_rows reads it
        super().__init__(
            scenarios, options, sh, meshes, widths, p_only, final_error, kp_min, pm_params
        )
        k = self.readouts[0][0]
        # the shooter carries the gains' sensitivities only (the grid is fixed in time):
        # theta's crossing-time directions have none, the rows below fill them with zeros
        self.s_rows = sh.sensitivity_rows(k, 1)
        self.q_rows = sh.sensitivity_rows(k, 2)

    # --- variables and rows -------------------------------------------------------------
    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """t10 within the window of its bracket, the rise positive (t90: `_linear_rows`)."""
        lbx, ubx = super().bounds()
        for s, mesh in enumerate(self.meshes):
            lo, hi = mesh.window(mesh.a10)
            lbx[2 + 2 * s], ubx[2 + 2 * s] = lo / TIME_SCALE, hi / TIME_SCALE
            lbx[3 + 2 * s] = mesh.h / TIME_SCALE
            ubx[3 + 2 * s] = mesh.n_samples * mesh.ts / TIME_SCALE
        return lbx, ubx

    def _linear_rows(self):
        """The epigraph rows (free past `nominal_scenarios`), then t90 within its window.

        The windows bound how far the crossing rows extrapolate off their brackets.
        """
        rows, lb, ub = super()._linear_rows()
        ub = [u if s < self.nominal_scenarios else np.inf for s, u in enumerate(ub)]
        extra = np.zeros((self.n_s, self.n_v))
        lo, hi = [], []
        for s, mesh in enumerate(self.meshes):
            extra[s, 2 + 2 * s] = extra[s, 3 + 2 * s] = TIME_SCALE
            a, b = mesh.window(mesh.a90)
            lo.append(a)
            hi.append(b)
        return np.vstack([rows, extra]), lb + lo, ub + hi

    def _margin_rows(self):
        """Phase margin of ``L(jw) e^{-jw tau}``, tau = (d + 1/2) Ts (see the module docstring),
        then the modulus margin of the same delayed loop."""
        tau = delay_time(self.implementation)
        imp = self.implementation
        filtered = differentiates(imp) or filter_coefficient(imp) < 1.0
        h = speed_path(imp, MODULUS_GRID) if filtered else None
        mod, mod_lb, mod_ub = self._modulus_rows(tau, h)
        if not self.pm_sets:
            return mod, mod_lb, mod_ub
        cos_pm = math.cos(math.radians(self.options.phase_margin_deg))
        kp, kd = GAIN_SCALE * self.v[0], GAIN_SCALE * self.v[1]
        rows, lb, ub = [], [], []
        filtered = (
            differentiates(self.implementation) or filter_coefficient(self.implementation) < 1.0
        )
        for j, params in enumerate(self.pm_sets):
            wc = FREQ_SCALE * self.v[self.i_zeta + 1 + j]
            if filtered:  # the Kd path sees the speed reading, not the speed
                ra, ia = loop_response(params)(wc, kp, 0.0)
                rb, ib = loop_response(params)(wc, 0.0, kd)
                hr, hi = speed_path(self.implementation, wc)
                re0, im0 = ra + rb * hr - ib * hi, ia + rb * hi + ib * hr
            else:
                re0, im0 = loop_response(params)(wc, kp, kd)
            c, s = ca.cos(wc * tau), ca.sin(wc * tau)
            re, im = re0 * c + im0 * s, im0 * c - re0 * s
            rows += [re**2 + im**2 - 1, re + cos_pm, im]
            lb += [0.0, 0.0, -np.inf]
            ub += [0.0, np.inf, 0.0]
        return ca.vertcat(*rows, mod), lb + mod_lb, ub + mod_ub

    def _grid(self, s: int, order: int) -> ca.MX:
        """Carried states after every step of the main grid, ``(state_size, n)``."""
        sc = self.scenarios[s]
        h, flag, _ = self._steps[s]
        theta = ca.mtimes(ca.DM(self.P[s]), self.v)
        kp, kd = theta[0], theta[1]
        p, w = ca.DM(sc.params.to_vector()), ca.DM(self.widths)
        za0 = ca.DM(self.sh.start(sc.params, order))
        fn = self.sh.trajectory(order, len(h))
        return fn(za0, ca.DM(h).T, ca.DM(flag).T, sc.amplitude, kp, kd, self.alpha, p, w)

    def _y_rows(self, s: int):
        o = self.options
        _, _, kinds = self._steps[s]
        bounds = {
            "before10": (-np.inf, 0.1, "first crossing"),
            "before90": (-np.inf, 0.9, "first crossing"),
            "peak": (-np.inf, 1 - o.overshoot_margin_pct / 100, "no overshoot"),
            # a negative margin (an allowed creep past the target) holds in the tail too
            "tail": (-np.inf, 1 - min(o.overshoot_margin_pct, 0.0) / 100, "no overshoot"),
        }
        rows = [(i, *bounds[k]) for i, k in enumerate(kinds) if k in bounds]
        if self.final_error and s < self.nominal_scenarios:
            rows.append((len(kinds) - 1, 1 - o.final_error_pct / 100, np.inf, "final error"))
        idx, lb, ub, kind = (list(c) for c in zip(*rows, strict=True))
        return idx, lb, ub, kind

    def grid_times(self, s: int, x: np.ndarray) -> np.ndarray:
        return np.cumsum(self._steps[s][0])

    @property
    def row_offsets(self) -> dict[str, int]:
        offsets = super().row_offsets
        crossing = offsets["margin"] + 3 * len(self.pm_sets) + self.n_modulus
        return {**offsets, "crossing": crossing}

    # --- the NLP ------------------------------------------------------------------------
    def build(self):
        """As `TuningProblem.build`, plus two crossing rows per scenario (see below).

        The crossing of level ``L`` between nodes ``a`` and ``b = a + 1`` (times ``t_a``,
        ``t_b = t_a + h``) is the metric's linear interpolation; its row is
        ``r = ((t - t_a)/h)(y_b - y_a) - (L - y_a) = 0``, bilinear in ``t`` and the
        ``y``: exact first and second derivatives from the carried sensitivities.
        With ``t`` off the bracket, ``r = 0`` extrapolates the local slope: the
        problem stays smooth and feasible while the brackets travel.
        """
        lin, lin_lb, lin_ub = self._linear_rows()
        marg, m_lb, m_ub = self._margin_rows()
        n_cross = 2 * self.n_s
        lbg = [b for r in self.y_rows for b in r[1]] + lin_lb + m_lb + [0.0] * n_cross
        ubg = [b for r in self.y_rows for b in r[2]] + lin_ub + m_ub + [0.0] * n_cross
        lam = ca.MX.sym("lam_g", len(lbg))
        lam_f = ca.MX.sym("lam_f")
        g0, g1, jac, cross0, cross1, cross_jac = [], [], [], [], [], []
        H = ca.MX.zeros(self.n_v, self.n_v)
        offset, c0 = 0, self.row_offsets["crossing"]
        for s, (idx, _, _, _) in enumerate(self.y_rows):
            sc = self.scenarios[s]
            k, scale_k, divisor = self.readouts[s]
            c = scale_k / (divisor * sc.amplitude)
            # y = (position - origin)/amplitude; the rotary servo's origin is 0
            shift = float(self.sh.family.reference_origin(sc.params)) / sc.amplitude
            Ps = ca.DM(self.P[s])
            Z0, Z1, Z2 = (self._grid(s, order) for order in (0, 1, 2))
            y0, y1 = c * Z0[k, :], c * Z1[k, :]
            if shift:
                y0, y1 = y0 - shift, y1 - shift
            S, Q = _theta_sensitivities(c * Z1[self.s_rows, :], c * Z2[self.q_rows, :])
            g0.append(y0[0, idx].T)
            g1.append(y1[0, idx].T)
            jac.append(ca.mtimes(S[:, idx].T, Ps))
            Hs = _sym(ca.mtimes(Q[:, idx], lam[offset : offset + len(idx)]))
            theta = ca.mtimes(Ps, self.v)
            mesh = self.meshes[s]
            for k, (level, a, dt) in enumerate(((0.1, mesh.a10, (0, 0, 1, 0)),
                                                 (0.9, mesh.a90, (0, 0, 1, 1)))):  # fmt: skip
                t_cross = ca.dot(ca.DM(dt), theta)
                u = (t_cross - a * mesh.h) / mesh.h  # position in the bracket [1]
                ya, yb = y0[0, a - 1], y0[0, a]  # nodes a, a+1 are columns a-1, a
                cross0.append(u * (yb - ya) - (level - ya))
                ya1, yb1 = y1[0, a - 1], y1[0, a]
                cross1.append(u * (yb1 - ya1) - (level - ya1))
                Sa, Sb = S[:, a - 1], S[:, a]
                grad = u * (Sb - Sa) + Sa + (yb1 - ya1) / mesh.h * ca.DM(dt)
                cross_jac.append(ca.mtimes(grad.T, Ps))
                mu = lam[c0 + 2 * s + k]
                Hs = Hs + mu * (_sym(u * (Q[:, a] - Q[:, a - 1]) + Q[:, a - 1]))
                outer = ca.mtimes(ca.DM(dt), (Sb - Sa).T) / mesh.h
                Hs = Hs + mu * (outer + outer.T)
            H = H + ca.mtimes([Ps.T, Hs, Ps])
            offset += len(idx)
        lin_g = ca.mtimes(ca.DM(lin), self.v)
        if marg.shape[0]:
            m0 = self.row_offsets["margin"]
            H = H + ca.hessian(ca.dot(lam[m0 : m0 + marg.shape[0]], marg), self.v)[0]
        tie = self.options.tie_break * sum(self.v[3 + 2 * s] for s in range(self.n_s)) / self.n_s
        nlp = {
            "x": self.v,
            "f": TIME_SCALE * (self.v[self.i_zeta] + tie) + self._gain_cost(),
            "g": ca.vertcat(*g0, lin_g, marg, *cross0),
        }
        p = ca.MX.sym("p", 0)
        jac_g = ca.vertcat(*jac, ca.DM(lin), ca.jacobian(marg, self.v), *cross_jac)
        g1_all = ca.vertcat(*g1, lin_g, marg, *cross1)
        fns = {
            "jac_g": ca.Function("tune_s_jac_g", [self.v, p], [g1_all, jac_g]),
            "hess_lag": ca.Function("tune_s_hess_l", [self.v, p, lam_f, lam], [ca.triu(H)]),
        }
        return nlp, fns, lbg, ubg

    def crossings(self, x: np.ndarray) -> list[tuple[float, float] | None]:
        """First 10 % and 90 % crossings of the main grid at the point x, per scenario [s]."""
        out = []
        for s, sc in enumerate(self.scenarios):
            k, scale_k, divisor = self.readouts[s]
            Z = np.asarray(ca.Function("z", [self.v], [self._grid(s, 0)[k, :]])(x)).ravel()
            t = np.concatenate([[0.0], self.grid_times(s, x)])
            z0 = float(self.sh.start(sc.params)[k])
            y = np.concatenate([[z0], Z]) * scale_k / (divisor * sc.amplitude)
            shift = float(self.sh.family.reference_origin(sc.params)) / sc.amplitude
            y = y - shift if shift else y
            m = step_metrics(t, y, 1.0)
            out.append((m.t10_s, m.t90_s) if m.rose else None)
        return out


def _theta_sensitivities(s_gains: ca.MX, q_gains: ca.MX) -> tuple[ca.MX, ca.MX]:
    """The gains' sensitivities (2 x n and 3 x n over `GAIN_PAIRS`) laid out over theta's
    four directions (4 x n) and `PAIRS` (10 x n), zero for the crossing times."""
    n = s_gains.shape[1]
    S = ca.vertcat(s_gains, ca.MX.zeros(N_THETA - GAIN_DIRECTIONS, n))
    rows = [
        q_gains[GAIN_PAIRS.index((a, b)), :] if b < GAIN_DIRECTIONS else ca.MX.zeros(1, n)
        for a, b in PAIRS
    ]
    return S, ca.vertcat(*rows)


def _sym(q: ca.MX) -> ca.MX:
    """The symmetric 4x4 matrix of the upper-triangle entries ``q`` over `PAIRS`."""
    Hs = ca.MX.zeros(4, 4)
    for k, (a, b) in enumerate(PAIRS):
        Hs[a, b] = Hs[b, a] = q[k]
    return Hs


def _initial_times(scenarios, kp, kd, smoothing, implementation, h_max):
    times = []
    imp = implementation
    for sc in scenarios:
        t, th = simulate_smooth_sampled(
            sc.params,
            kp,
            kd,
            sc.amplitude,
            sc.t_final,
            smoothing,
            imp.sample_time_s,
            imp.delay_samples,
            filter_coefficient(imp),
            h_max=h_max,
            jit=True,
            difference=differentiates(imp),
        )
        m = step_metrics(t, th, sc.amplitude)
        if not m.rose:
            raise ValueError(
                f"scenario {sc.name!r}: the starting gains kp = {kp:g}, kd = {kd:g} do not reach "
                f"90 % of the {sc.amplitude:g} rad step within {sc.t_final:g} s on the smooth "
                "sampled loop; choose other initial gains"
            )
        times.append((m.t10_s, m.t90_s))
    return times


def solve_sampled_gains(
    scenarios: list[Scenario] | tuple[Scenario, ...],
    implementation: Implementation,
    options: TuneOptions | None = None,
    *,
    h_max: float = 1e-3,
    warm_start: NlpResult | None = None,
    raise_on_failure: bool = True,
    progress: Progress | None = None,
    pm_params=None,
    nominal_scenarios: int | None = None,
) -> NlpResult:
    """Minimum-rise-time PD gains with zero overshoot for a sampled controller.

    Parameters
    ----------
    scenarios : step scenarios sharing the gains (min-max of their rise times)
    implementation : the sampled controller (Ts, delay, speed filter; converters and
        noise are not in the NLP)
    options : NLP settings (``kp_initial``, ``kd_initial`` start it; default `TuneOptions()`)
    h_max : largest shooting step [s] (each sample gets ``ceil(Ts/h_max)`` steps)
    warm_start : a previous result of this function on the same scenarios and
        implementation: its gains, crossing intervals and multipliers start this one
    raise_on_failure : raise `TuneError` when a stage fails (else return ``success=False``)
    progress : a line per stage and active-set move, IPOPT iterations (default: none)
    pm_params : parameter sets the phase margin holds for (default: every scenario's)
    nominal_scenarios : only the first that many scenarios count in the objective and
        carry the final-error tolerance with its stall bound on Kp (default: all); the
        others only bound the overshoot

    Returns
    -------
    NlpResult (``setup["meshes"]`` holds the final crossing intervals)
    """
    if not implementation.sampled:
        raise ValueError("solve_sampled_gains needs a sampled implementation")
    options = options or TuneOptions()
    progress = progress or Progress.off()
    scenarios = tuple(scenarios)
    if not scenarios:
        raise ValueError("no scenarios: the NLP needs at least one step")
    ts = implementation.sample_time_s
    for sc in scenarios:
        if abs(round(sc.t_final / ts) * ts - sc.t_final) > 1e-9 * sc.t_final:
            raise ValueError(
                f"scenario {sc.name!r}: t_final = {sc.t_final} s is not a multiple of Ts = {ts} s"
            )
    wall = time.perf_counter()
    families = {family_of(sc.params).name: family_of(sc.params) for sc in scenarios}
    if len(families) != 1:
        raise ValueError(f"the scenarios mix servo families: {sorted(families)}")
    family = next(iter(families.values()))
    sh = sampled_shooter(
        implementation.delay_samples, options.jit, family, differentiates(implementation)
    )
    setup = {
        "scheme": "rodas3, zero-order hold, sampled PD update",
        "compiled": sh.compiled,
        "shooter_time_s": time.perf_counter() - wall,
        "h_max_s": h_max,
    }
    base = family.default_smoothing
    n_fe = len(scenarios) if nominal_scenarios is None else nominal_scenarios
    kp_min = kp_lower_bound(scenarios[:n_fe], options.final_error_pct) if n_fe else KP_MIN
    kp_min = max(kp_min, KP_MIN)
    if warm_start is not None and warm_start.warm:
        w = warm_start.warm
        x, lam_g, lam_x, meshes = w["x"], w["lam_g"], w["lam_x"], w["meshes"]
        kp, kd = warm_start.kp, warm_start.kd
        factors = options.width_factors[-1:]
    else:
        kp, kd = max(options.kp_initial, kp_min), options.kd_initial
        first = base.scaled(options.width_factors[0])
        times = _initial_times(scenarios, kp, kd, first, implementation, h_max)
        meshes = [
            mesh_for(ts, sc.t_final, h_max, *tt) for sc, tt in zip(scenarios, times, strict=True)
        ]
        x = lam_g = lam_x = None
        factors = options.width_factors
    stages: list[dict] = []
    iters, solve_time = 0, 0.0
    status, success, problem = "not run", False, None
    for stage, factor in enumerate(factors):
        widths = widths_vector(base.scaled(factor))
        stalls = 0
        for move in range(MAX_MOVES + 1):
            t_stage = time.perf_counter()
            problem = SampledTuningProblem(
                scenarios,
                options,
                sh,
                meshes,
                widths,
                False,
                True,
                kp_min,
                implementation,
                pm_params,
                n_fe,
            )
            nlp, fns, lbg, ubg = problem.build()
            lbx, ubx = problem.bounds()
            if x is None:
                crossovers = []
                for params in problem.pm_sets:
                    # with a modulus margin the phase margin is the lowest crossover's
                    # (`_margin_rows`): start there, not at a resonance's crossing
                    if options.modulus_margin is not None:
                        wc = lowest_crossover(params, kp, kd, implementation)
                    else:
                        wc = rest_margins(params, kp, kd, bandwidth=False)["gain_crossover_rad_s"]
                    crossovers.append(wc if math.isfinite(wc) and wc > 1 else 50.0)
                t_pairs = [(t10, t90 - t10) for t10, t90 in times]
                x = problem.pack(kp, kd, t_pairs, crossovers)
            x = np.clip(x, lbx, ubx)
            ipopt = {
                "print_level": options.print_level,
                "sb": "yes",
                "max_iter": options.max_iter,
                "tol": options.tol,
                "acceptable_tol": 1e-6,
                "mu_strategy": "adaptive",
            }
            args = {}
            warm = lam_g is not None and len(lam_g) == len(lbg)
            if warm:
                ipopt.update(WARM_START)
                args = {"lam_g0": lam_g, "lam_x0": lam_x}
            opts = {
                **fns,
                "print_time": False,
                "error_on_fail": False,
                "calc_lam_p": False,
                "no_nlp_grad": True,
                "ipopt": ipopt,
            }
            what = f"sampled stage {stage + 1}/{len(factors)} (width factor {factor:g})"
            callback = progress.ipopt_callback(what, len(lbx), len(lbg))
            if callback is not None:
                opts["iteration_callback"] = callback
            solver = ca.nlpsol("tune_sampled", "ipopt", nlp, opts)
            t_built = time.perf_counter()
            sol = solver(x0=x, lbx=lbx, ubx=ubx, lbg=lbg, ubg=ubg, **args)
            t_solved = time.perf_counter()
            st = solver.stats()
            status, n_it = st["return_status"], int(st["iter_count"])
            success = status in SUCCESS
            iters += n_it
            solve_time += t_solved - t_built
            x = np.asarray(sol["x"]).ravel()
            x[:2] = np.maximum(x[:2], 0.0)  # IPOPT's ~1e-8 bound relaxation: a gain is >= 0
            lam_g, lam_x = np.asarray(sol["lam_g"]).ravel(), np.asarray(sol["lam_x"]).ravel()
            vals = problem.unpack(x)
            # the brackets of the main grid's crossings at this point are the next active
            # set; unchanged, the crossing rows are the metric's interpolation itself
            moved = []
            for s, cross in enumerate(problem.crossings(x)):
                if cross is None:
                    continue
                new_mesh = mesh_for(ts, scenarios[s].t_final, h_max, *cross)
                if (new_mesh.a10, new_mesh.a90) != (meshes[s].a10, meshes[s].a90):
                    moved.append(s)
                    meshes[s] = new_mesh
            progress.say(
                f"{what}: {status}, {n_it} iterations, {t_solved - t_built:.1f} s; Kp "
                f"{vals['kp']:.4g}, Kd {vals['kd']:.4g}, rise {1e3 * vals['zeta']:.2f} ms"
                + (f"; crossing brackets moved in {len(moved)} scenario(s)" if moved else "")
            )
            stages.append(
                {
                    "width_factor": factor,
                    "status": status,
                    "iterations": n_it,
                    "objective_s": vals["zeta"],
                    "kp": vals["kp"],
                    "kd": vals["kd"],
                    "steps": [len(problem._steps[s][0]) for s in range(len(scenarios))],
                    "crossing_nodes": [[m.a10, m.a90] for m in meshes],
                    "warm_start": warm,
                    "setup_time_s": t_built - t_stage,
                    "solve_time_s": t_solved - t_built,
                }
            )
            # an iteration limit with the brackets moved: IPOPT was chasing crossings off
            # their brackets; re-solve from its last point with the brackets moved there
            stalled = status == "Maximum_Iterations_Exceeded" and bool(moved)
            stalls += stalled
            if stalls > MAX_STALLS:
                break
            if not moved or (not success and not stalled) or move == MAX_MOVES:
                break
        if not success:
            break
    result = result_from_solution(
        problem,
        x,
        lam_g,
        lam_x,
        success=success,
        status=status,
        iterations=iters,
        wall_time_s=time.perf_counter() - wall,
        solve_time_s=solve_time,
        stages=stages,
        smoothing=base.scaled(stages[-1]["width_factor"]),
        p_only=False,
        final_error=True,
        kp_lower_bound=kp_min,
        setup={**setup, "meshes": [vars(m) for m in meshes]},
        meshes=list(meshes),
    )
    if not success and raise_on_failure:
        raise TuneError(
            f"IPOPT did not solve the sampled PD tuning NLP: {status} after {iters} "
            f"iterations; last iterate kp = {result.kp:.6g}, kd = {result.kd:.6g}",
            result,
        )
    return result
