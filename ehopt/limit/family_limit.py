"""The physical limit of any servo family: minimum rise time and minimum arrival time.

The rotary servo's time-optimal problems (`ehopt.limit.time_optimal`) asked of any
`Family` through its interface only. With the amplifier voltage u(t) free within
``+-u_max`` (no controller structure), the family's smooth twin (`Family.model` with
its `Family.default_smoothing`) starts at rest at the reference origin
(`Family.reference_origin`, `Family.rest_state`) and steps by ``amplitude``:

``objective="rise"``
    minimise the 10-90 % rise time ``t90 - t10``; the crossing times are decision
    variables (three free-time phases ``[0, t10]``, ``[t10, t90]``, ``[t90, t_end]``,
    the position pinned to 10 % / 90 % at the phase ends and below those levels
    before them: first crossings); a weight ``REG_END_TIME`` on ``t_end`` picks the
    quickest of equally fast rises;
``objective="arrival"``
    minimise ``t_end``, the time to arrive at rest at the target.

In both, no overshoot (the position stays between start and target at every node and
collocation point), ``monotone``: the load never moves away from the target, and at
``t_end`` the load is at rest within ``final_error_tol`` of the target, its friction
drive within half the Coulomb level (stiction holds it on the exact plant) and every
other state steady under a hold drive ``u_hold``. The amplifier saturation is the
input bound; the model's own smooth saturation corner (width ``smoothing.voltage``)
stays in place (the cylinder's spool is normalised by ``u_max``, so the rotary's trick
of lifting it is not generic) and shaves at most ``smoothing.voltage / 2`` off the
bound.

Transcription: three-phase Radau collocation with free interval lengths
(`ehopt.limit.family_ocp`), IPOPT with exact Hessians on the family's scaled states,
times in units of the warm start's mean interval (so that they are of order one like
the states: in seconds the KKT matrix is badly conditioned and IPOPT wanders). Warm
start: bang-bang (full drive, full reverse from the switching time that comes to rest
at the target). Every interval is capped so that it spans at most `RESOLUTION` rad of
the fastest oscillation of the smooth model along the warm start (the cylinder's
hydraulic mode, ~840 rad/s in motion): free intervals stretched over a hydraulic period
let the optimiser exploit the integration error (an uncapped fine grid gave a rise 7 %
below its own exact replay). The full solve runs on half the grid first, then on a grid
grown until the cap holds, and keeps the better local optimum, a resolved one first;
``quick`` solves the coarse grid only, its cap relaxed to what it can hold (check its
exact replay). IPOPT finds local optima: the limit is the best found, an upper estimate
of the infimum (different starts land within ~1 % on the cylinder), that the exact
replay certifies achievable.

A solve that fails raises `OptimalControlError` (with the result: ``success=False``,
IPOPT's status, the last iterate) or, with ``raise_on_failure=False``, returns that
result; it is never reported as a limit. The optimal u is replayed open loop on the
exact plant (`ehopt.sim.openloop`: stick/slip friction, hard nonlinearities) and the
replay reported beside the OCP's (`ExactCheck`): the gap is the smoothing's.

``slew_bound_s`` is ``0.8*|amplitude| / Family.slew_speed(params, direction)``, the
rise at the largest speed the family states any drive can reach (the rotary servo's
slew-rate bound); None when the family states no speed bound.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from ehopt.limit import family_ocp as ocp
from ehopt.limit.radau import refine
from ehopt.limit.time_optimal import OBJECTIVES, ExactCheck, OptimalControlError
from ehopt.model.family import Family, Smoothing
from ehopt.model.paramset import ParamSet
from ehopt.model.presets import family_of
from ehopt.sim.hybrid import SimulationError
from ehopt.sim.metrics import StepMetrics, step_metrics
from ehopt.sim.openloop import replay_open_loop

__all__ = [
    "FamilyLimitResult",
    "OptimalControlError",
    "check_step",
    "family_arrival_limit",
    "family_rise_limit",
    "family_slew_bound",
    "family_time_optimal",
]

N_INTERVALS = {False: (16, 32, 32), True: (8, 16, 16)}  # (phase 1, 2, 3), by quick
MAX_ITER = 1000
REG_END_TIME = 1e-3  # weight of t_end in the rise objective (trades 1 s for 1 ms of rise)
REG_GRID = 10.0  # 1/s, weight of |H - phase mean|^2 (selects among equivalent grids)
RESOLUTION = 2.0  # rad of the fastest oscillation per interval at most (~3 per period)
GRID_MARGIN = 1.25  # capped intervals per phase: this many times the warm start's phase


@dataclass(frozen=True)
class FamilyLimitResult:
    """Solution of one minimum-time OCP of a family (see the module docstring).

    Attributes
    ----------
    family : the family's name
    amplitude : signed step [the family's position unit], relative to the origin
    origin : absolute position of reference 0 [position unit]
    objective : ``"rise"`` or ``"arrival"``
    rise_time_s, t10_s, t90_s : the crossing-time decision variables [s]
    arrival_time_s : t_end, at rest at the target from then on [s]
    t : (N+1,) node times [s]; x : (N+1, nx) states at the nodes [SI]
    position : (N+1,) absolute load position at the nodes [position unit]
    u : (N,) amplifier voltage on ``[t_k, t_k+1)`` [V], ``|u| <= u_max``
    u_hold : drive holding the final state [V]
    phase : (N,) phase index 0, 1, 2 of each interval
    n_intervals : intervals per phase of the returned grid
    smoothing : widths of the smooth model used
    final_error_tol : allowed ``(A - progress(t_end)) / A``
    t_final : upper bound on t_end [s] or None
    monotone : whether ``s*speed >= 0`` was imposed
    slew_bound_s : 80 % of the step at the family's speed bound [s], None if it has none
    ocp_metrics : `step_metrics` of the node trajectory (cross-check of t10/t90); None for
        a failed iterate whose grid is not increasing
    exact : open-loop replay on the exact plant, or None if not run / not solved
    success : an IPOPT solve succeeded and its solution is returned
    status : IPOPT return status of the returned stage, or of the stage that failed
    iterations : IPOPT iterations summed over the stages
    wall_time_s : total (build, warm start, all stages, replay) [s]
    solve_time_s : time inside IPOPT over all stages [s]
    stages : per stage: grid, status, iterations, objective, kept, interval cap
        ``h_max_s`` [s] (None: none), ``resolved`` (the cap resolves the fastest
        oscillation: preferred when kept), setup and solve times
    """

    family: str
    amplitude: float
    origin: float
    objective: str
    rise_time_s: float
    t10_s: float
    t90_s: float
    arrival_time_s: float
    t: np.ndarray
    x: np.ndarray
    position: np.ndarray
    u: np.ndarray
    u_hold: float
    phase: np.ndarray
    n_intervals: tuple[int, int, int]
    smoothing: Smoothing
    final_error_tol: float
    t_final: float | None
    monotone: bool
    slew_bound_s: float | None
    ocp_metrics: StepMetrics | None
    exact: ExactCheck | None
    success: bool
    status: str
    iterations: int
    wall_time_s: float
    solve_time_s: float
    stages: tuple[dict, ...] = field(default=())

    @property
    def ratio_to_slew_bound(self) -> float | None:
        """Rise time over the slew bound (>= 1), None without a bound."""
        return None if self.slew_bound_s is None else self.rise_time_s / self.slew_bound_s

    def to_dict(self, arrays: bool = False) -> dict:
        """Summary for JSON; the node trajectory too if ``arrays``."""
        d = {
            "family": self.family,
            "amplitude": self.amplitude,
            "origin": self.origin,
            "objective": self.objective,
            "rise_time_s": self.rise_time_s,
            "t10_s": self.t10_s,
            "t90_s": self.t90_s,
            "arrival_time_s": self.arrival_time_s,
            "slew_bound_s": self.slew_bound_s,
            "ratio_to_slew_bound": self.ratio_to_slew_bound,
            "u_hold": self.u_hold,
            "n_intervals": list(self.n_intervals),
            "smoothing": vars(self.smoothing),
            "final_error_tol": self.final_error_tol,
            "t_final": self.t_final,
            "monotone": self.monotone,
            "ocp_metrics": None if self.ocp_metrics is None else self.ocp_metrics.to_dict(),
            "exact_open_loop": None if self.exact is None else self.exact.to_dict(),
            "solver": {
                "success": self.success,
                "status": self.status,
                "iterations": self.iterations,
                "wall_time_s": self.wall_time_s,
                "solve_time_s": self.solve_time_s,
                "stages": list(self.stages),
            },
        }
        if arrays:
            d["trajectory"] = {"t": self.t, "position": self.position, "u": self.u}
        return d


def family_slew_bound(params: ParamSet, amplitude: float) -> float | None:
    """``0.8*|amplitude| / Family.slew_speed(params, sign(amplitude))`` [s], or None.

    A lower bound of any 10-90 % rise time when the family's speed bound holds (see
    its documentation for what it neglects); None when the family states none.
    """
    family = family_of(params)
    if family.slew_speed is None:
        return None
    v = float(family.slew_speed(params, 1 if amplitude > 0 else -1))
    return math.inf if v <= 0 else 0.8 * abs(amplitude) / v


def check_step(params: ParamSet, amplitude) -> Family:
    """The family of ``params``; ValueError naming the field for a step it cannot take."""
    family = family_of(params)
    ok = isinstance(amplitude, (int, float, np.floating)) and not isinstance(amplitude, bool)
    unit = family.position.quantity.unit
    if not (ok and math.isfinite(amplitude) and amplitude != 0):
        raise ValueError(f"amplitude = {amplitude!r} {unit} must be a finite non-zero number")
    span = family.limits(params).position
    if span is not None:
        origin = float(family.reference_origin(params))
        target = origin + float(amplitude)
        lo, hi = span
        if not lo < target < hi:
            raise ValueError(
                f"amplitude = {amplitude!r} {unit}: the target {target:g} {unit} (origin "
                f"{origin:g} + amplitude) leaves the {family.name} family's position range "
                f"Family.limits(params).position = ({lo:g}, {hi:g}) {unit}"
            )
    return family


def _check_options(objective, final_error_tol, t_final, n_intervals, quick):
    if objective not in OBJECTIVES:
        raise ValueError(f"objective = {objective!r} must be one of {OBJECTIVES}")
    if not (math.isfinite(final_error_tol) and 0 < final_error_tol < 0.1):
        raise ValueError(f"final_error_tol = {final_error_tol} must lie in (0, 0.1)")
    if t_final is not None and not (math.isfinite(t_final) and t_final > 0):
        raise ValueError(f"t_final = {t_final} s must be positive and finite (or None)")
    if n_intervals is None:
        return N_INTERVALS[bool(quick)]
    try:
        n = tuple(int(k) for k in n_intervals)
    except (TypeError, ValueError):
        raise ValueError(f"n_intervals = {n_intervals!r} must be 3 ints") from None
    if len(n) != 3 or min(n) < 2:
        raise ValueError(f"n_intervals = {n_intervals!r} must give >= 2 intervals to each phase")
    return n


def _guess(family: Family, params: ParamSet, amplitude: float, smoothing: Smoothing):
    """``(t, x, u, T)`` of the bang-bang warm start, a rest node appended after the stop."""
    bb = ocp.bang_bang(family, params, amplitude, smoothing)
    origin = float(family.reference_origin(params))
    prog = (np.asarray(family.position_of(bb.x, params), float) - origin) / amplitude
    k = int(np.argmax(prog)) + 1  # rising part only
    t10, t90 = (float(np.interp(level, prog[:k], bb.t[:k])) for level in (0.1, 0.9))
    t_end = bb.t_stop + max(5e-3, 0.1 * bb.t_stop)  # then settle the pressures and valve
    t = np.append(bb.t, t_end)
    x = np.vstack([bb.x, family.rest_state(params, origin + amplitude)[None, :]])
    return t, x, np.append(bb.u, 0.0), (t10, t90 - t10, t_end - t90)


def _grid(family, params, t_s, x_s, u_s, T, n, quick: bool, grow: bool):
    """``(cap, n)``: ``cap(grid)``, the interval cap [s] of a stage on ``grid``, and the
    final grid.

    The cap resolves the fastest oscillation of the smooth model along the warm start
    with `RESOLUTION` rad per interval (without it the free intervals stretch over a
    hydraulic period and the optimiser exploits the integration error). A full solve
    with the default grid grows its final grid so that every phase of the warm start
    (phase 3 at least half a rise long) fits `GRID_MARGIN` times over in capped
    intervals. A grid that cannot hold that (``quick``, a full solve's coarse stage, a
    grid of the caller's) gets the cap relaxed to what it holds. No oscillation: no cap.
    """
    k = np.linspace(0, len(t_s) - 1, 25).astype(int)
    w = ocp.oscillation_frequency(family, params, np.asarray(x_s)[k], np.asarray(u_s)[k])
    span = (T[0], T[1], max(T[2], 0.5 * T[1]))
    if w <= 0:
        return (lambda grid: None), n
    h_res = RESOLUTION / w

    def cap(grid) -> float:
        """The cap on ``grid`` [s]; ``grid`` None: the resolving cap itself."""
        if grid is None:
            return h_res
        return max(h_res, *(GRID_MARGIN * t / g for t, g in zip(span, grid, strict=True)))

    if grow and not quick:
        need = [math.ceil(GRID_MARGIN * t / h_res) for t in span]
        n = tuple(max(a, b) for a, b in zip(n, need, strict=True))
    return cap, n


def _from_result(r: FamilyLimitResult, A: float):
    """``(t, x, u, T)`` of a warm start from a solved result of the same step."""
    if not (isinstance(r, FamilyLimitResult) and r.success and r.amplitude == A):
        raise ValueError(f"warm_start must be a solved FamilyLimitResult of the step {A:g}")
    T = (r.t10_s, r.rise_time_s, r.arrival_time_s - r.t90_s)
    return r.t, r.x, np.append(r.u, r.u_hold), T


def _metrics(t, position, origin: float, A: float) -> StepMetrics | None:
    """`step_metrics` of the nodes; None for a failed iterate whose grid folds back."""
    if not np.all(np.diff(t) > 0):
        return None
    return step_metrics(t, position, origin + A, y_start=origin)


def _exact_check(params, family, origin, A, t, u, u_hold) -> ExactCheck:
    """Replay u on the exact plant over the horizon, then hold ``u_hold``."""
    hold = max(0.1, 0.5 * float(t[-1]))
    t_nodes = np.concatenate([t, t[-1] + hold * np.arange(1, 5) / 4])
    try:
        run = replay_open_loop(params, t_nodes, np.concatenate([u, np.full(4, u_hold)]))
    except SimulationError as err:
        nan, empty = math.nan, np.zeros(0)
        return ExactCheck(
            empty, np.zeros((0, family.n_states)), empty, empty, None, nan, nan, nan, nan,
            hold, 0, False, str(err), {},
        )  # fmt: skip
    m = step_metrics(run.t, run.position, origin + A, y_start=origin)
    i_end = int(np.searchsorted(run.t, t[-1] - 1e-12))
    return ExactCheck(
        t=run.t,
        x=run.x,
        position=run.position,
        u=run.u,
        metrics=m,
        rise_time_s=m.rise_time_s,
        overshoot_pct=m.overshoot_pct,
        error_at_t_end_pct=float(100 * (origin + A - run.position[i_end]) / A),
        final_error_pct=m.final_error_pct,
        hold_s=hold,
        friction_events=len(run.events),
        success=True,
        message="integration successful",
        stats=run.stats,
    )


def family_time_optimal(
    params: ParamSet,
    amplitude: float,
    *,
    objective: str = "rise",
    quick: bool = False,
    n_intervals: tuple[int, int, int] | None = None,
    final_error_tol: float = 1e-3,
    t_final: float | None = None,
    monotone: bool = True,
    exact_check: bool = True,
    raise_on_failure: bool = True,
    warm_start: FamilyLimitResult | None = None,
    max_iter: int = MAX_ITER,
) -> FamilyLimitResult:
    """Solve the minimum-time OCP of a step of any family (see the module docstring).

    Parameters
    ----------
    params : a parameter table of a family (`ehopt.model.presets.family_of`), SI
    amplitude : signed step of the load position [the family's position unit], relative
        to `Family.reference_origin`; the target must lie inside `Family.limits` position
    objective : ``"rise"`` (min t90 - t10) or ``"arrival"`` (min t_end at rest)
    quick : one solve on the coarse grid (8, 16, 16) instead of it then (16, 32, 32)
    n_intervals : intervals per phase of the final grid (the full solve runs on half first)
    final_error_tol : allowed shortfall at arrival, as a fraction of the step
    t_final : upper bound on t_end [s] (None: free)
    monotone : the load never moves away from the target
    exact_check : replay the optimal u open loop on the exact plant
    raise_on_failure : raise `OptimalControlError` (carrying the result) if IPOPT fails;
        False: return the result with ``success=False`` and IPOPT's status
    warm_start : a solved result of the same step (e.g. the other objective's) to start
        from instead of the bang-bang trajectory
    max_iter : IPOPT iteration limit per stage

    Raises
    ------
    ValueError for bad arguments, naming the field (before any solver runs);
    `ehopt.model.paramset.ParameterError` if ``params`` belongs to no family;
    OptimalControlError if IPOPT fails and ``raise_on_failure`` (``.result`` the failed
    result), and whatever ``raise_on_failure`` if no warm start exists (``.result`` None:
    full drive never covers the step, or no switching time stops the load at the target).
    """
    family = check_step(params, amplitude)
    n = _check_options(objective, final_error_tol, t_final, n_intervals, quick)
    A = float(amplitude)
    wall = time.perf_counter()
    sm = family.default_smoothing
    scale = family.state_scale
    origin = float(family.reference_origin(params))
    u_max = float(getattr(params, family.saturation))
    weights = [1.0, REG_END_TIME] if objective == "rise" else [0.0, 1.0]
    v = lam_x = lam_g = lay = None
    stages: list[dict] = []
    best = None  # (objective, layout, solution, stage index)
    if not (isinstance(max_iter, int) and max_iter >= 1):
        raise ValueError(f"max_iter = {max_iter!r} must be a positive int")
    try:
        if warm_start is not None:
            t_s, x_s, u_s, T = _from_result(warm_start, A)
        else:
            t_s, x_s, u_s, T = _guess(family, params, A, sm)
    except (ValueError, RuntimeError) as err:  # no IPOPT status to report: always raised
        raise OptimalControlError(f"no warm start for a {A:g} step: {err}", None) from err
    cap, n = _grid(family, params, t_s, x_s, u_s, T, n, quick, n_intervals is None)
    h_res = cap(None)

    def resolved(grid) -> bool:
        return h_res is None or cap(grid) <= h_res

    coarse = n if quick else tuple(max(2, k // 2) for k in n)
    plan = [coarse] if quick else [coarse, n]
    t_unit = float(sum(T)) / sum(coarse)  # the warm start's mean interval [s]
    par = np.concatenate([params.to_vector(), weights, [REG_GRID, t_unit]])
    for grid in plan:
        t0 = time.perf_counter()
        h_max = cap(grid)
        solver = ocp.build_solver(family, grid, sm, max_iter, v is not None)
        new = ocp.Layout(grid, family.n_states)
        lbx, ubx, lbg, ubg = ocp.bounds(
            new, family, params, A, final_error_tol, t_final, monotone, t_unit, h_max
        )
        if v is None:
            v = ocp.from_trajectory(new, scale, t_s, x_s, u_s, T, u_max, t_unit)
        elif new != lay:
            v, lam_x, lam_g = refine(lay, v, new), None, None
        lay = new
        kw = {"x0": np.clip(v, lbx, ubx), "p": par, "lbx": lbx, "ubx": ubx, "lbg": lbg, "ubg": ubg}
        if lam_x is not None:
            kw.update(lam_x0=lam_x, lam_g0=lam_g)
        t1 = time.perf_counter()
        sol = solver(**kw)
        t2 = time.perf_counter()
        stats = solver.stats()
        v = np.asarray(sol["x"]).ravel()
        lam_x, lam_g = np.asarray(sol["lam_x"]).ravel(), np.asarray(sol["lam_g"]).ravel()
        Tv = lay.split(v)["T"] * t_unit
        phys = float(weights[0] * Tv[1] + weights[1] * Tv.sum())
        stages.append(
            {
                "n_intervals": list(grid),
                "status": stats["return_status"],
                "success": bool(stats["success"]),
                "iterations": int(stats["iter_count"]),
                "objective": phys,
                "kept": False,
                "h_max_s": h_max,
                "resolved": resolved(grid),
                "setup_s": t1 - t0,
                "solve_time_s": t2 - t1,
            }
        )
        if not stats["success"]:
            break
        # the better local optimum, a stage on a grid that resolves the oscillation first
        rank = (not resolved(grid), phys)
        if best is None or rank < best[0]:
            best = (rank, lay, v, len(stages) - 1)
    success = best is not None
    if success:
        _, lay, v, kept = best
        stages[kept]["kept"] = True
        status = stages[kept]["status"]
    else:
        status = stages[-1]["status"]
    parts = lay.split(v)
    # IPOPT may leave a bound by its relaxation (1e-8 relative): the drive is clipped to it
    T, U = parts["T"] * t_unit, np.clip(parts["U"], -u_max, u_max)
    u_hold = float(np.clip(parts["hold"][0], -u_max, u_max))
    t = np.concatenate([[0.0], np.cumsum(parts["H"] * t_unit)])
    x = parts["X"] * scale
    position = np.asarray(family.position_of(x, params), float)
    exact = None
    if exact_check and success:
        exact = _exact_check(params, family, origin, A, t, U, u_hold)
    result = FamilyLimitResult(
        family=family.name,
        amplitude=A,
        origin=origin,
        objective=objective,
        rise_time_s=float(T[1]),
        t10_s=float(T[0]),
        t90_s=float(T[0] + T[1]),
        arrival_time_s=float(T.sum()),
        t=t,
        x=x,
        position=position,
        u=U,
        u_hold=u_hold,
        phase=lay.phase_of_interval(),
        n_intervals=lay.n,
        smoothing=sm,
        final_error_tol=final_error_tol,
        t_final=t_final,
        monotone=monotone,
        slew_bound_s=family_slew_bound(params, A),
        ocp_metrics=_metrics(t, position, origin, A),
        exact=exact,
        success=success,
        status=status,
        iterations=sum(s["iterations"] for s in stages),
        wall_time_s=time.perf_counter() - wall,
        solve_time_s=sum(s["solve_time_s"] for s in stages),
        stages=tuple(stages),
    )
    if not success and raise_on_failure:
        raise OptimalControlError(
            f"time-optimal OCP ({objective}, {family.name} family, amplitude = {A:g}) failed: "
            f"IPOPT status {status!r} after {result.iterations} iterations (last iterate in "
            ".result)",
            result,
        )
    return result


def family_rise_limit(params: ParamSet, amplitude: float, **kwargs) -> FamilyLimitResult:
    """Minimum 10-90 % rise time of a step of ``amplitude``: `family_time_optimal`, rise."""
    return family_time_optimal(params, amplitude, objective="rise", **kwargs)


def family_arrival_limit(params: ParamSet, amplitude: float, **kwargs) -> FamilyLimitResult:
    """Minimum time to arrive at rest at the target: `family_time_optimal`, arrival."""
    return family_time_optimal(params, amplitude, objective="arrival", **kwargs)
