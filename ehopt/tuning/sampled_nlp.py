"""The PD tuning NLP for a sampled controller: the held control fits single shooting directly.

The same problem as `ehopt.tuning.gains` (min-max 10-90 % rise time over the
scenarios, no overshoot, final error, phase margin), transcribed on the
smooth *sampled* loop of `ehopt.sim.sampled_shooting`: the controller acts at
``t_k = k Ts``, its output reaches the valve ``d`` samples later and is held.
The grid follows the samples: each interval ``[k Ts, (k+1) Ts]`` is cut into
``m`` RODAS3 steps (``Ts/m <= h_max``), fixed in time. The crossing times stay
exact decision variables as in the analog NLP: ``y(t10)`` is found by a side
integration from the sample node ``k10 Ts`` (the controller update there, then
``2m`` steps of ``(t10 - k10 Ts)/(2m)`` with the held output), likewise
``y(t90)`` from ``k90 Ts``; their lengths are affine in the crossing-time
variables, so every row keeps exact first and second derivatives. The
sample ``k`` of a crossing is an active set: the side integration is exact
for ``t`` in ``[k Ts, (k+1) Ts]`` and extends smoothly one sample further
(the next update ignored), bounds keep ``t`` in ``(k Ts, (k+2) Ts]``, the
first-crossing and no-overshoot rows skip the grid nodes within a sample of
the crossings, and when a crossing ends outside its sample interval the
interval moves and the NLP is solved again from the last point
(`solve_sampled_gains`): the problem stays feasible while the crossings
travel, and the answer is exact once both lie inside.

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
from dataclasses import dataclass

import casadi as ca
import numpy as np

from ehopt.linear.linearization import loop_margins
from ehopt.model.implementation import Implementation
from ehopt.model.servo import Smoothing
from ehopt.progress import Progress
from ehopt.sim.metrics import step_metrics
from ehopt.sim.sampled_shooting import (
    SCALE,
    SampledShooter,
    sampled_shooter,
    simulate_smooth_sampled,
)
from ehopt.sim.shooting import PAIRS, widths_vector
from ehopt.tuning.gains import (
    KP_MIN,
    SUCCESS,
    WARM_START,
    NlpResult,
    Scenario,
    TuneError,
    TuneOptions,
    kp_lower_bound,
)
from ehopt.tuning.nlp import FREQ_SCALE, GAIN_SCALE, TIME_SCALE, TuningProblem, loop_response

__all__ = ["SampledMesh", "SampledTuningProblem", "filter_coefficient", "solve_sampled_gains"]

MAX_SHIFTS = 12  # active-set moves of the crossing intervals per solve
CAPPED_ITER = 40  # IPOPT iterations of a solve while the crossing samples may still move
EDGE = 1e-3  # a crossing within this fraction of Ts of its interval's edge has hit it


def filter_coefficient(implementation: Implementation) -> float:
    """``a = 1 - exp(-Ts/tau_f)`` of the speed filter (1: no filter)."""
    tau = implementation.speed_filter_s
    return 1.0 - math.exp(-implementation.sample_time_s / tau) if tau > 0 else 1.0


def delay_time(implementation: Implementation) -> float:
    """Equivalent pure delay of the hold and the computation delay, ``(d + 1/2) Ts`` [s]."""
    return (implementation.delay_samples + 0.5) * implementation.sample_time_s


@dataclass(frozen=True)
class SampledMesh:
    """The grid of one scenario: samples, substeps and the samples of the two crossings.

    Attributes
    ----------
    ts : sample time [s]; n_samples : samples in the record; m : steps per sample
    k10, k90 : samples whose intervals hold t10 and t90 (``k10 + 3 <= k90``)
    peak_span : the overshoot margin applies up to this long after t90 [s]; later
        nodes keep ``y <= 1`` (the smooth model creeps towards the target at rest,
        where the exact one sticks: a margin there would forbid small final errors)
    """

    ts: float
    n_samples: int
    m: int
    k10: int
    k90: int
    peak_span: float = 0.2

    def steps(self) -> tuple[np.ndarray, np.ndarray, list[str]]:
        """Main grid: step lengths (n,), sample flags (n,) and the kind of each node (n,)."""
        n = self.n_samples * self.m
        h = np.full(n, self.ts / self.m)
        flag = np.zeros(n)
        flag[:: self.m] = 1.0
        kinds = []
        for i in range(n):
            k = (i + 1) / self.m  # node time in samples
            if k <= self.k10 - 1 + 1e-9:
                kinds.append("before10")
            elif k < self.k10 + 2 - 1e-9:
                kinds.append("window")
            elif k <= self.k90 - 1 + 1e-9:
                kinds.append("before90")
            elif k < self.k90 + 2 - 1e-9:
                kinds.append("window")
            elif k <= self.k90 + 2 + self.peak_span / self.ts + 1e-9:
                kinds.append("peak")
            else:
                kinds.append("tail")
        return h, flag, kinds

    def side(self, which: int) -> tuple[int, np.ndarray, np.ndarray, np.ndarray]:
        """Side integration to a crossing: start node, h0 (2m,), dh (4, 2m), flags (2m,).

        ``h = (t_cross - k Ts)/(2m)`` per step, ``t_cross = t10`` or ``t10 + rise``.
        """
        k = self.k10 if which == 10 else self.k90
        coef = np.array((0, 0, 1, 0) if which == 10 else (0, 0, 1, 1), dtype=float)
        n = 2 * self.m
        h0 = np.full(n, -k * self.ts / n)
        dh = np.tile(coef[:, None] / n, (1, n))
        flag = np.zeros(n)
        flag[0] = 1.0
        return k * self.m - 1, h0, dh, flag  # main-grid node at k Ts (-1: the start)


def _mesh(ts: float, t_final: float, h_max: float, t10: float, t90: float) -> SampledMesh:
    n = round(t_final / ts)
    m = max(1, math.ceil(ts / h_max - 1e-9))
    k10 = min(max(int(t10 // ts), 1), n - 6)
    k90 = min(max(int(t90 // ts), k10 + 3), n - 3)
    return SampledMesh(ts, n, m, k10, k90)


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
        self.alpha = filter_coefficient(implementation)
        self._steps = [mesh.steps() for mesh in meshes]  # before super(): _y_rows reads it
        super().__init__(
            scenarios, options, sh, meshes, widths, p_only, final_error, kp_min, pm_params
        )
        self.s_rows = [sh.rows(1, a) for a in range(4)]
        self.q_rows = [sh.rows(2, k) for k in range(len(PAIRS))]

    # --- variables --------------------------------------------------------------------
    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        lbx, ubx = super().bounds()
        for s, mesh in enumerate(self.meshes):
            eps = EDGE * mesh.ts
            lbx[2 + 2 * s] = (mesh.k10 * mesh.ts + eps) / TIME_SCALE
            ubx[2 + 2 * s] = (mesh.k10 + 2) * mesh.ts / TIME_SCALE
            lbx[3 + 2 * s] = eps / TIME_SCALE
            ubx[3 + 2 * s] = mesh.n_samples * mesh.ts / TIME_SCALE
        return lbx, ubx

    def _linear_rows(self):
        """The epigraph rows, then ``k90 Ts < t10 + rise <= (k90 + 2) Ts`` per scenario.

        The epigraph rows of scenarios past `nominal_scenarios` are left free.
        """
        rows, lb, ub = super()._linear_rows()
        ub = [u if s < self.nominal_scenarios else np.inf for s, u in enumerate(ub)]
        extra = np.zeros((self.n_s, self.n_v))
        lo, hi = [], []
        for s, mesh in enumerate(self.meshes):
            extra[s, 2 + 2 * s] = extra[s, 3 + 2 * s] = TIME_SCALE
            lo.append(mesh.k90 * mesh.ts + EDGE * mesh.ts)
            hi.append((mesh.k90 + 2) * mesh.ts)
        return np.vstack([rows, extra]), lb + lo, ub + hi

    def _margin_rows(self):
        """Phase margin of ``L(jw) e^{-jw tau}``, tau = (d + 1/2) Ts (see the module docstring)."""
        if not self.pm_sets:
            return ca.MX(0, 1), [], []
        tau = delay_time(self.implementation)
        cos_pm = math.cos(math.radians(self.options.phase_margin_deg))
        kp, kd = GAIN_SCALE * self.v[0], GAIN_SCALE * self.v[1]
        rows, lb, ub = [], [], []
        for j, params in enumerate(self.pm_sets):
            wc = FREQ_SCALE * self.v[self.i_zeta + 1 + j]
            re0, im0 = loop_response(params)(wc, kp, kd)
            c, s = ca.cos(wc * tau), ca.sin(wc * tau)
            re, im = re0 * c + im0 * s, im0 * c - re0 * s
            rows += [re**2 + im**2 - 1, re + cos_pm, im]
            lb += [0.0, 0.0, -np.inf]
            ub += [0.0, np.inf, 0.0]
        return ca.vertcat(*rows), lb, ub

    # --- shooting -----------------------------------------------------------------------
    def _grid(self, s: int, order: int) -> ca.MX:
        """Main-grid carried states, then the two side integrations (10 %, 90 %)."""
        sc, mesh = self.scenarios[s], self.meshes[s]
        h, flag, _ = self._steps[s]
        theta = ca.mtimes(ca.DM(self.P[s]), self.v)
        kp, kd, t10, rise = theta[0], theta[1], theta[2], theta[3]
        p, w = ca.DM(sc.params.to_vector()), ca.DM(self.widths)
        za0 = ca.DM.zeros(self.sh.state_size(order))
        common = (sc.amplitude, kp, kd, self.alpha, p, w)
        main = self.sh.trajectory(order, len(h))
        dh0 = [] if order == 0 else [ca.DM.zeros(4, len(h))]
        Z = main(za0, ca.DM(h).T, *dh0, ca.DM(flag).T, *common)
        blocks = [Z]
        for which in (10, 90):
            start, h0, dh, sflag = mesh.side(which)
            hs = ca.DM(h0).T + t10 * ca.DM(dh[2]).T + rise * ca.DM(dh[3]).T
            side = self.sh.trajectory(order, len(h0))
            dhs = [] if order == 0 else [ca.DM(dh)]
            z_start = za0 if start < 0 else Z[:, start]
            blocks.append(side(z_start, hs, *dhs, ca.DM(sflag).T, *common))
        return ca.horzcat(*blocks)

    def _y_rows(self, s: int):
        o = self.options
        mesh = self.meshes[s]
        _, _, kinds = self._steps[s]
        bounds = {
            "before10": (-np.inf, 0.1, "first crossing"),
            "before90": (-np.inf, 0.9, "first crossing"),
            "peak": (-np.inf, 1 - o.overshoot_margin_pct / 100, "no overshoot"),
            "tail": (-np.inf, 1.0, "no overshoot"),
        }
        rows = [(i, *bounds[k]) for i, k in enumerate(kinds) if k in bounds]
        n, n_side = len(kinds), 2 * mesh.m
        rows.append((n + n_side - 1, 0.1, 0.1, "y(t10) = 10 %"))
        rows.append((n + 2 * n_side - 1, 0.9, 0.9, "y(t90) = 90 %"))
        if self.final_error and s < self.nominal_scenarios:
            rows.append((n - 1, 1 - o.final_error_pct / 100, np.inf, "final error"))
        idx, lb, ub, kind = (list(c) for c in zip(*rows, strict=True))
        return idx, lb, ub, kind

    def grid_times(self, s: int, x: np.ndarray) -> np.ndarray:
        mesh = self.meshes[s]
        h, _, _ = self._steps[s]
        t10, rise = self.unpack(x)["times"][s]
        n_side = 2 * mesh.m
        side10 = mesh.k10 * mesh.ts + (t10 - mesh.k10 * mesh.ts) * np.arange(1, n_side + 1) / n_side
        t90 = t10 + rise
        side90 = mesh.k90 * mesh.ts + (t90 - mesh.k90 * mesh.ts) * np.arange(1, n_side + 1) / n_side
        return np.concatenate([np.cumsum(h), side10, side90])

    def crossings(self, x: np.ndarray) -> list[tuple[float, float] | None]:
        """First 10 % and 90 % crossings of the main grid at the point x, per scenario [s]."""
        out = []
        for s, sc in enumerate(self.scenarios):
            Z = np.asarray(ca.Function("z", [self.v], [self._grid(s, 0)[0, :]])(x)).ravel()
            n = len(self._steps[s][0])
            t = np.concatenate([[0.0], np.cumsum(self._steps[s][0])])
            y = np.concatenate([[0.0], Z[:n]]) * SCALE[0] / (sc.params.n * sc.amplitude)
            m = step_metrics(t, y, 1.0)
            out.append((m.t10_s, m.t90_s) if m.rose else None)
        return out


def _shifted(mesh: SampledMesh, which: int, shift: int) -> SampledMesh:
    k10, k90 = mesh.k10, mesh.k90
    if which == 10:
        k10 = min(max(k10 + shift, 1), k90 - 3)
    else:
        k90 = min(max(k90 + shift, k10 + 3), mesh.n_samples - 3)
    return SampledMesh(mesh.ts, mesh.n_samples, mesh.m, k10, k90, mesh.peak_span)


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
    sh = sampled_shooter(implementation.delay_samples, options.jit)
    setup = {
        "scheme": "rodas3, zero-order hold, sampled PD update",
        "compiled": sh.compiled,
        "shooter_time_s": time.perf_counter() - wall,
        "h_max_s": h_max,
    }
    base = Smoothing()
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
            _mesh(ts, sc.t_final, h_max, *tt) for sc, tt in zip(scenarios, times, strict=True)
        ]
        x = lam_g = lam_x = None
        factors = options.width_factors
    stages: list[dict] = []
    iters, solve_time = 0, 0.0
    status, success, problem = "not run", False, None
    for stage, factor in enumerate(factors):
        widths = widths_vector(base.scaled(factor))
        capped = True  # short solves while the crossing samples still move
        for shift in range(MAX_SHIFTS + 1):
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
                    wc = loop_margins(params, kp, kd).gain_crossover_rad_s
                    crossovers.append(wc if math.isfinite(wc) and wc > 1 else 50.0)
                t_pairs = [(t10, t90 - t10) for t10, t90 in times]
                x = problem.pack(kp, kd, t_pairs, crossovers)
            x = np.clip(x, lbx, ubx)
            ipopt = {
                "print_level": options.print_level,
                "sb": "yes",
                "max_iter": min(options.max_iter, CAPPED_ITER) if capped else options.max_iter,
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
            lam_g, lam_x = np.asarray(sol["lam_g"]).ravel(), np.asarray(sol["lam_x"]).ravel()
            vals = problem.unpack(x)
            # the crossings of the main grid at this point: their samples are the next
            # active set (unchanged: the crossings lie where the side integrations are exact)
            moved = []
            for s, cross in enumerate(problem.crossings(x)):
                if cross is None:
                    continue
                new_mesh = _mesh(ts, scenarios[s].t_final, h_max, *cross)
                # a crossing held at its window's start wants an earlier sample (the
                # main grid's interpolated crossing cannot tell it lies before)
                t10, rise = vals["times"][s]
                low = 2 * EDGE * ts
                if t10 <= meshes[s].k10 * ts + low:
                    new_mesh = _shifted(new_mesh, 10, meshes[s].k10 - 1 - new_mesh.k10)
                if t10 + rise <= meshes[s].k90 * ts + low:
                    new_mesh = _shifted(new_mesh, 90, meshes[s].k90 - 1 - new_mesh.k90)
                if (new_mesh.k10, new_mesh.k90) != (meshes[s].k10, meshes[s].k90):
                    moved.append(s)
                    meshes[s] = new_mesh
                    x[2 + 2 * s] = cross[0] / TIME_SCALE
                    x[3 + 2 * s] = (cross[1] - cross[0]) / TIME_SCALE
            progress.say(
                f"{what}: {status}, {n_it} iterations, {t_solved - t_built:.1f} s; Kp "
                f"{vals['kp']:.4g}, Kd {vals['kd']:.4g}, rise {1e3 * vals['zeta']:.2f} ms"
                + (f"; crossing samples moved in {len(moved)} scenario(s)" if moved else "")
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
                    "crossing_samples": [[m.k10, m.k90] for m in meshes],
                    "warm_start": warm,
                    "setup_time_s": t_built - t_stage,
                    "solve_time_s": t_solved - t_built,
                }
            )
            if not moved:
                if success or not capped:
                    break
                capped = False  # settled samples, unsolved: once more, all iterations
            elif shift == MAX_SHIFTS - 1:
                capped = False
        if not success:
            break
    vals = problem.unpack(x)
    result = NlpResult(
        kp=vals["kp"],
        kd=vals["kd"],
        rise_time_s=tuple(r for _, r in vals["times"]),
        t10_s=tuple(t for t, _ in vals["times"]),
        t90_s=tuple(t + r for t, r in vals["times"]),
        crossover_rad_s=tuple(vals["crossovers"]),
        objective_s=vals["zeta"],
        success=success,
        status=status,
        iterations=iters,
        wall_time_s=time.perf_counter() - wall,
        solve_time_s=solve_time,
        stages=tuple(stages),
        active=tuple(problem.active(x, lam_g, lam_x)) if success else (),
        smoothing=base.scaled(stages[-1]["width_factor"]),
        p_only=False,
        final_error=True,
        kp_lower_bound=kp_min,
        setup={**setup, "meshes": [vars(m) for m in meshes]},
        warm={"x": x, "lam_g": lam_g, "lam_x": lam_x, "meshes": list(meshes)},
    )
    if not success and raise_on_failure:
        raise TuneError(
            f"IPOPT did not solve the sampled PD tuning NLP: {status} after {iters} "
            f"iterations; last iterate kp = {result.kp:.6g}, kd = {result.kd:.6g}",
            result,
        )
    return result
