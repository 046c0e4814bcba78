"""NLP tuning of Kp and Kd: minimum 10-90 % rise time with zero overshoot.

Transcription (single shooting, exact derivatives)
--------------------------------------------------
Decision variables: the shared gains ``kp, kd`` (``kd`` fixed to 0 for the
P-only baseline), per scenario the crossing times ``t10, t90``, the epigraph
variable ``zeta`` of the min-max, and per distinct parameter set the gain
crossover frequency ``wc`` when a phase-margin constraint is asked for.
Each scenario's smooth closed loop is integrated from rest by the compiled
fixed-step RODAS3 integrator of `ehopt.sim.shooting` on three free-time
segments ``[0, t10]``, ``[t10, t90]``, ``[t90, t_final]``; every segment has
its own step (length / steps, graded in the third), so the crossing times
are exact decision variables, not read off a sampled grid. Constraints on
the normalised load position ``y = (position - origin) / A`` at every grid point
(the family's position and reference origin; the rotary servo's load angle from 0):

- ``y(t10) = 0.1``, ``y(t90) = 0.9`` and ``y < 0.1`` before t10, ``y < 0.9``
  before t90 (the *first* crossings: the metric's definition);
- ``y <= 1 + overshoot`` over the whole horizon (zero overshoot; ``A`` may be
  negative, so steps up and down are the same constraint);
- ``y(t_final) >= 1 - final_error`` (arrived within the tolerance);
- ``t90 - t10 <= zeta`` for every scenario; objective ``zeta``.

Friction makes the exact final error a *stall*: the motor or piston stops for good
once the valve drive cannot hold the breakaway pressure, ``|u| <=
stall_voltage(params)`` (the family's `Family.stall_voltage`), i.e. ``|e_final| <=
stall_voltage/(|Ka|*Kp*Ks)`` (position unit). The smooth model creeps past this, so
the NLP also bounds Kp below by that exact, smooth-in-Kp condition.

Phase margin (optional): at rest at the reference origin (`ehopt.linear.loop`,
the same plant as `rest_margins`), the loop ``L(jw) = K(kp, kd) (jwI - A)^-1
B`` is built symbolically; with ``wc`` a decision variable, ``|L(jwc)| = 1``,
``Im L(jwc) <= 0`` and ``Re L(jwc) >= -cos(PM_min)`` state ``PM >= PM_min``
exactly (for a single gain crossover, which is checked afterwards with
python-control).

Derivatives: the Jacobian and the Hessian of the Lagrangian come from first-
and second-order forward sensitivities carried through the integrator
(`ehopt.sim.shooting`), handed to IPOPT as ``jac_g`` / ``hess_lag``: exact
derivatives of the discretised problem at a fraction of the cost of AD
through the long map.

Continuation: the NLP is solved for each smoothing width factor in turn
(the family's ``default_smoothing.scaled(f)``), each stage warm-started from the previous.

Certification on the exact plant is `ehopt.tuning.certification`.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import casadi as ca
import numpy as np

from ehopt.linear.loop import rest_margins
from ehopt.model.family import Smoothing
from ehopt.model.paramset import ParamSet
from ehopt.model.presets import family_of
from ehopt.progress import Progress
from ehopt.sim.shooting import shooter, simulate_fixed_step, widths_vector
from ehopt.tuning.nlp import SEGMENT_FRACTION, TuningProblem

__all__ = [
    "Mesh",
    "NlpResult",
    "Scenario",
    "TuneError",
    "TuneOptions",
    "solve_gains",
    "stall_error_bound",
    "stall_voltage",
]

SUCCESS = ("Solve_Succeeded", "Solved_To_Acceptable_Level")
KP_MIN = 1e-3  # lower bound on Kp without the final-error constraint
# IPOPT warm start for a continuation stage on the same grid: start at the previous
# primal-dual point with a small barrier parameter instead of re-centring.
WARM_START = {
    "warm_start_init_point": "yes",
    "mu_init": 1e-6,
    "warm_start_bound_push": 1e-9,
    "warm_start_bound_frac": 1e-9,
    "warm_start_slack_bound_push": 1e-9,
    "warm_start_slack_bound_frac": 1e-9,
    "warm_start_mult_bound_push": 1e-9,
}


class TuneError(RuntimeError):
    """IPOPT did not solve a tuning NLP; ``result`` holds its status and last iterate."""

    def __init__(self, message: str, result: NlpResult):
        super().__init__(message)
        self.result = result


@dataclass(frozen=True)
class Scenario:
    """One step response the gains must satisfy.

    Attributes
    ----------
    name : label; amplitude : signed step of the load position from rest at the
        family's reference origin [the family's position unit: rad, m]
    t_final : horizon of the NLP and of the certification [s]
    params : plant parameters of this scenario (any family's, SI)
    """

    name: str
    amplitude: float
    t_final: float
    params: ParamSet


@dataclass(frozen=True)
class Mesh:
    """Step lengths of the shooting grid [s].

    Attributes
    ----------
    h_rise : target step on ``[0, t10]`` and ``[t10, t90]``
    h_fine : step on the first ``fine_span`` seconds after t90 (braking, peak)
    fine_span : length of the fine part of the third segment [s]
    growth : ratio of successive steps after it; h_max : largest step
    """

    h_rise: float = 5e-4
    h_fine: float = 5e-4
    fine_span: float = 0.2
    growth: float = 1.1
    h_max: float = 1e-2

    def segments(self, t10: float, t90: float, t_final: float) -> tuple[int, int, np.ndarray]:
        """Steps of segments 1, 2 and the fractions (sum 1) of segment 3's steps."""
        n1 = max(8, math.ceil(t10 / self.h_rise))
        n2 = max(8, math.ceil((t90 - t10) / self.h_rise))
        length = t_final - t90
        steps, covered, h = [], 0.0, self.h_fine
        while covered < length - 1e-12:
            if covered >= self.fine_span:
                h = min(h * self.growth, self.h_max)
            steps.append(min(h, length - covered))
            covered += steps[-1]
        if len(steps) > 1 and steps[-1] < 0.5 * steps[-2]:
            steps[-2] += steps.pop()  # no sliver step at the end
        return n1, n2, np.asarray(steps) / length


@dataclass(frozen=True)
class TuneOptions:
    """Settings of the tuning NLP and its certification.

    Attributes
    ----------
    final_error_pct : allowed |final error| in % of the step (NLP and certification)
    overshoot_margin_pct : the NLP keeps the smooth response at or below
        ``1 - margin`` of the step (0: at most the target; negative: an overshoot of
        up to ``-margin``, for a servo whose every step creeps a little past the target,
        below ``certify_overshoot_pct``) [% of step]
    certify_overshoot_pct : allowed overshoot of the exact model [% of step]
    phase_margin_deg : lower bound on the nominal phase margin, or None
    modulus_margin : lower bound on the nominal loop's least distance from -1 (the
        inverse sensitivity peak, 1 / Ms) over frequency, or None
    width_factors : continuation on ``Smoothing().scaled(f)``, solved in order
    tie_break : weight of the mean rise time beside the largest one in the objective
        (selects, among gains with the same worst-case rise time, the one that is
        fastest on the other scenarios; 0 for the pure min-max)
    gain_weight : cost [s per unit gain] of ``Kp + Kd`` beside the rise time: picks the
        smallest gains where the rise time is flat in them (a step that saturates the
        valve); 0: none
    kp_initial, kd_initial : starting gains
    kp_max, kd_max : upper bounds on the gains
    mesh : shooting grid; scheme, jit : integrator (see `ehopt.sim.shooting.shooter`)
    max_iter : IPOPT iterations per stage; tol : IPOPT tolerance
    print_level : IPOPT print level (0 silent, 5 one line per iteration)
    """

    final_error_pct: float = 1.0
    overshoot_margin_pct: float = 0.0
    certify_overshoot_pct: float = 0.01
    phase_margin_deg: float | None = 45.0
    modulus_margin: float | None = None
    width_factors: tuple[float, ...] = (10.0, 1.0, 0.1)
    tie_break: float = 0.0
    gain_weight: float = 0.0
    kp_initial: float = 3.0
    kd_initial: float = 3.0
    kp_max: float = 100.0
    kd_max: float = 100.0
    mesh: Mesh = field(default_factory=Mesh)
    scheme: str = "rodas3"
    jit: bool = True
    max_iter: int = 200
    tol: float = 1e-8
    print_level: int = 0


# ----------------------------------------------------------------------------- analytic facts


def stall_voltage(params: ParamSet) -> float:
    """Largest amplifier output |u| [V] at which the servo, at rest, stays stuck for good
    (the family's `ehopt.model.family.Family.stall_voltage`; 0 when it states none)."""
    fn = family_of(params).stall_voltage
    return 0.0 if fn is None else float(fn(params))


def stall_error_bound(params: ParamSet, kp: float) -> float:
    """Largest |final error| [position unit] of a P/PD loop at rest:
    stall_voltage/(|Ka|*Kp*Ks)."""
    return stall_voltage(params) / (abs(params.Ka) * kp * params.Ks) if kp > 0 else math.inf


# ----------------------------------------------------------------------------- results


@dataclass(frozen=True)
class NlpResult:
    """Outcome of `solve_gains` (the last continuation stage, or the one that failed).

    Attributes
    ----------
    kp, kd : gains (the last iterate when not ``success``)
    rise_time_s, t10_s, t90_s : per scenario, the NLP's crossing-time variables [s]
    crossover_rad_s : gain crossover frequency variables (one per parameter set)
    objective_s : zeta, the largest rise time [s]
    success, status : IPOPT outcome of the last stage run
    iterations, wall_time_s, solve_time_s : totals over the stages
    stages : per stage: width factor, status, iterations, objective, gains, mesh, times
    active : constraints active at the optimum, in words
    smoothing : widths of the last stage; p_only : Kd fixed to 0
    final_error : whether the final-error tolerance was imposed
    kp_lower_bound : the bound on Kp used (stall bound of the tolerance)
    setup : integrator and compile notes
    """

    kp: float
    kd: float
    rise_time_s: tuple[float, ...]
    t10_s: tuple[float, ...]
    t90_s: tuple[float, ...]
    crossover_rad_s: tuple[float, ...]
    objective_s: float
    success: bool
    status: str
    iterations: int
    wall_time_s: float
    solve_time_s: float
    stages: tuple[dict, ...]
    active: tuple[str, ...]
    smoothing: Smoothing
    p_only: bool
    final_error: bool
    kp_lower_bound: float
    setup: dict
    warm: dict = field(default_factory=dict, repr=False, compare=False)

    def to_dict(self) -> dict:
        skip = ("smoothing", "warm")
        d = {k: getattr(self, k) for k in self.__dataclass_fields__ if k not in skip}
        d["smoothing"] = vars(self.smoothing)
        return d


# ----------------------------------------------------------------------------- solving


def result_from_solution(
    problem,
    x,
    lam_g,
    lam_x,
    *,
    success: bool,
    status: str,
    iterations: int,
    wall_time_s: float,
    solve_time_s: float,
    stages: list[dict],
    smoothing: Smoothing,
    p_only: bool,
    final_error: bool,
    kp_lower_bound: float,
    setup: dict,
    meshes: list,
) -> NlpResult:
    """The `NlpResult` of a tuning NLP's last iterate ``x`` (multipliers ``lam_g``, ``lam_x``).

    ``problem`` unpacks ``x`` (``unpack``) and names the active constraints
    (``active``, only for a solved NLP); ``meshes`` are kept for a warm start.
    """
    vals = problem.unpack(x)
    return NlpResult(
        kp=vals["kp"],
        kd=vals["kd"],
        rise_time_s=tuple(r for _, r in vals["times"]),
        t10_s=tuple(t for t, _ in vals["times"]),
        t90_s=tuple(t + r for t, r in vals["times"]),
        crossover_rad_s=tuple(vals["crossovers"]),
        objective_s=vals["zeta"],
        success=success,
        status=status,
        iterations=iterations,
        wall_time_s=wall_time_s,
        solve_time_s=solve_time_s,
        stages=tuple(stages),
        active=tuple(problem.active(x, lam_g, lam_x)) if success else (),
        smoothing=smoothing,
        p_only=p_only,
        final_error=final_error,
        kp_lower_bound=kp_lower_bound,
        setup=setup,
        warm={"x": x, "lam_g": lam_g, "lam_x": lam_x, "meshes": meshes},
    )


def _first_crossings(t: np.ndarray, y: np.ndarray) -> tuple[float, float] | None:
    """Interpolated first crossings of 10 % and 90 % of the normalised response ``y``."""
    out = []
    for level in (0.1, 0.9):
        k = np.flatnonzero(y >= level)
        if k.size == 0 or k[0] == 0:
            return None
        i = int(k[0])
        out.append(float(t[i - 1] + (level - y[i - 1]) * (t[i] - t[i - 1]) / (y[i] - y[i - 1])))
    return out[0], out[1]


def _initial_times(scenarios, kp, kd, smoothing, h) -> list[tuple[float, float]]:
    """``(t10, rise)`` per scenario of the smooth loop at the starting gains."""
    times = []
    for sc in scenarios:
        r = simulate_fixed_step(sc.params, kp, kd, sc.amplitude, sc.t_final, smoothing, h=h)
        cross = _first_crossings(r.t, r.response / sc.amplitude)
        if cross is None:
            unit = family_of(sc.params).position.quantity.unit
            raise ValueError(
                f"scenario {sc.name!r}: the starting gains kp = {kp:g}, kd = {kd:g} do not "
                f"reach 90 % of the {sc.amplitude:g} {unit} step within t_final = "
                f"{sc.t_final:g} s on the smooth model; choose other initial gains"
            )
        t10, t90 = cross
        cap = 0.95 * SEGMENT_FRACTION * sc.t_final
        times.append((min(t10, cap), min(t90 - t10, cap)))
    return times


def _similar(old, new, rel: float = 0.4) -> bool:
    """Whether two meshes have step counts within ``rel`` of each other, segment by segment.

    Keeping the old grid when the segments moved less than that only changes the
    steps by the same ratio (accuracy barely moves) and lets the next stage start
    from the previous primal-dual point.
    """
    for (a1, a2, a3), (b1, b2, b3) in zip(old, new, strict=True):
        for m, n in ((a1, b1), (a2, b2), (len(a3), len(b3))):
            if abs(m - n) > rel * max(m, n):
                return False
    return True


def kp_lower_bound(scenarios, final_error_pct: float) -> float:
    """Smallest Kp whose stall-error bound meets the final-error tolerance on every scenario."""
    fe = final_error_pct / 100
    bound = max(
        stall_voltage(sc.params) / (abs(sc.params.Ka) * sc.params.Ks * fe * abs(sc.amplitude))
        for sc in scenarios
    )
    return bound if bound > 0 else KP_MIN  # a family without friction bound: any Kp > 0


def solve_gains(
    scenarios: list[Scenario] | tuple[Scenario, ...],
    options: TuneOptions | None = None,
    *,
    p_only: bool = False,
    final_error: bool = True,
    warm_start: NlpResult | None = None,
    continues: bool = True,
    raise_on_failure: bool = True,
    progress: Progress | None = None,
) -> NlpResult:
    """Minimum-rise-time gains with zero overshoot over all scenarios (the NLP).

    Parameters
    ----------
    scenarios : step scenarios sharing the gains (min-max of their rise times)
    options : NLP settings (default `TuneOptions()`)
    p_only : P-control: Kd fixed to 0
    final_error : impose the final-error tolerance (smooth ``y(t_final)`` and the
        exact stall bound on Kp); False: the fastest no-overshoot design whatever
        its final error
    warm_start : a previous result on the same scenarios: start from its primal-dual
        point and grid (e.g. to re-solve with a tightened overshoot margin)
    continues : the result continues ``warm_start`` (a re-solve: its stages, iterations
        and times are included); False: a problem of its own that only starts there
    raise_on_failure : raise `TuneError` (carrying the result with IPOPT's status
        and last iterate) when a stage fails; else return it with ``success=False``
    progress : a line per continuation stage and every 10 IPOPT iterations (default: none)

    Returns
    -------
    NlpResult
    """
    options = options or TuneOptions()
    progress = progress or Progress.off()
    scenarios = tuple(scenarios)
    if not scenarios:
        raise ValueError("no scenarios: the NLP needs at least one step")
    wall = time.perf_counter()
    families = {family_of(sc.params).name: family_of(sc.params) for sc in scenarios}
    if len(families) != 1:
        raise ValueError(f"the scenarios mix servo families: {sorted(families)}")
    family = next(iter(families.values()))
    sh = shooter(options.scheme, options.jit, family=family)
    setup = {
        "scheme": options.scheme,
        "compiled": sh.compiled,
        "build": {k: v for k, v in sh.build_info.items() if k != "compile"},
        "shooter_time_s": time.perf_counter() - wall,
    }
    base = family.default_smoothing
    kp_min = kp_lower_bound(scenarios, options.final_error_pct) if final_error else KP_MIN
    kp, kd = max(options.kp_initial, kp_min), 0.0 if p_only else options.kd_initial
    crossovers: list[float] = []
    use_warm = warm_start is not None and bool(warm_start.warm)
    if not use_warm:
        first = base.scaled(options.width_factors[0])
        times = _initial_times(scenarios, kp, kd, first, options.mesh.h_rise)
    if not use_warm and options.phase_margin_deg is not None:
        for params in dict.fromkeys(sc.params for sc in scenarios):
            wc = rest_margins(params, kp, kd, bandwidth=False)["gain_crossover_rad_s"]
            crossovers.append(wc if math.isfinite(wc) and wc > 1 else 50.0)
    x = lam_g = lam_x = None
    stages: list[dict] = []
    status, success, iters, solve_time = "not run", False, 0, 0.0
    meshes = problem = None
    if use_warm:
        w = warm_start.warm
        x, lam_g, lam_x, meshes = w["x"], w["lam_g"], w["lam_x"], w["meshes"]
        times = list(zip(warm_start.t10_s, warm_start.rise_time_s, strict=True))
        if continues:  # its stages, iterations and times are included
            stages = [{**st, "continued": True} for st in warm_start.stages]
            iters, solve_time = warm_start.iterations, warm_start.solve_time_s
            wall -= warm_start.wall_time_s
    for stage, factor in enumerate(options.width_factors):
        t_stage = time.perf_counter()
        new = [
            options.mesh.segments(t10, t10 + r, sc.t_final)
            for sc, (t10, r) in zip(scenarios, times, strict=True)
        ]
        # keep the grid (and warm-start the multipliers) unless the segments moved a lot
        continued = use_warm and stage == 0
        warm = meshes is not None and (continued or _similar(meshes, new))
        meshes = meshes if warm else new
        widths = widths_vector(base.scaled(factor))
        problem = TuningProblem(scenarios, options, sh, meshes, widths, p_only, final_error, kp_min)
        nlp, fns, lbg, ubg = problem.build()
        lbx, ubx = problem.bounds()
        if x is None:
            x = problem.pack(kp, kd, times, crossovers)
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
        if warm:
            ipopt.update(WARM_START)
            args = {"lam_g0": lam_g, "lam_x0": lam_x}
        opts = {
            **fns,
            "print_time": False,
            "error_on_fail": False,
            "calc_lam_p": False,
            "no_nlp_grad": True,  # the shooting maps have no CasADi derivatives
            "ipopt": ipopt,
        }
        n_stages = len(options.width_factors)
        what = f"stage {stage + 1}/{n_stages} (width factor {factor:g})"
        callback = progress.ipopt_callback(what, len(lbx), len(lbg))
        if callback is not None:
            opts["iteration_callback"] = callback
        solver = ca.nlpsol(f"tune_{'p' if p_only else 'pd'}", "ipopt", nlp, opts)
        t_built = time.perf_counter()
        sol = solver(x0=x, lbx=lbx, ubx=ubx, lbg=lbg, ubg=ubg, **args)
        t_solved = time.perf_counter()
        st = solver.stats()
        status, n_it = st["return_status"], int(st["iter_count"])
        success = status in SUCCESS
        iters += n_it
        solve_time += t_solved - t_built
        x = np.asarray(sol["x"]).ravel()
        # IPOPT relaxes bounds by ~1e-8: a gain at its lower bound 0 can come back as
        # -1e-8, which no simulator accepts; a gain is never negative
        x[:2] = np.maximum(x[:2], 0.0)
        lam_g, lam_x = np.asarray(sol["lam_g"]).ravel(), np.asarray(sol["lam_x"]).ravel()
        vals = problem.unpack(x)
        kp, kd, times = vals["kp"], vals["kd"], vals["times"]
        progress.say(
            f"{what}: {status}, {n_it} iterations, {t_solved - t_built:.1f} s; "
            f"Kp {kp:.4g}, Kd {kd:.4g}, rise {1e3 * vals['zeta']:.2f} ms"
        )
        stages.append(
            {
                "width_factor": factor,
                "status": status,
                "iterations": n_it,
                "objective_s": vals["zeta"],
                "kp": kp,
                "kd": kd,
                "steps": [int(m[0] + m[1] + len(m[2])) for m in meshes],
                "warm_start": warm,
                "setup_time_s": t_built - t_stage,
                "solve_time_s": t_solved - t_built,
            }
        )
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
        p_only=p_only,
        final_error=final_error,
        kp_lower_bound=kp_min,
        setup=setup,
        meshes=meshes,
    )
    if not success and raise_on_failure:
        raise TuneError(
            f"IPOPT did not solve the {'P' if p_only else 'PD'} tuning NLP at width factor "
            f"{stages[-1]['width_factor']:g}: {status} after {iters} iterations; last iterate "
            f"kp = {result.kp:.6g}, kd = {result.kd:.6g}",
            result,
        )
    return result
