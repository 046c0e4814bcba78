"""The physical limit: minimum-time optimal control of the servo step.

With the valve drive u(t) free within ``+/-u_max`` (no controller structure)
and the same model and constraints as the PD tuning (no overshoot, start at
rest, end at rest at the reference), two optimal control problems are solved:

``objective="rise"``
    minimise the 10-90 % rise time ``t90 - t10`` itself. The crossing times
    are decision variables: three free-time phases ``[0, t10]``,
    ``[t10, t90]``, ``[t90, t_end]``, the load angle pinned to 10 % / 90 % of
    the step at the phase ends and below those levels before them (first
    crossings). The trajectory may run up before t10 and brake after t90;
    the braking phase is otherwise free, so a tiny weight
    ``REG_END_TIME * t_end`` picks the quickest of equally fast rises.
``objective="arrival"``
    minimise the time ``t_end`` to arrive at rest at the reference (same
    phases, so t10 and t90 are reported too).

Model: `servo_model("flow", Smoothing)` (smooth friction sign, flow-direction
sign and sqrt factor); the amplifier saturation is the input bound (the
model's smooth saturation corner is moved to 10*u_max so it cannot shave the
bound); the smooth deadband acts on u. "At rest at the reference" at t_end:
``omega = 0``, ``|Vm*p_load| <= HOLD_MARGIN*Tc`` (stiction holds the motor
on the exact plant), ``p_load' = q' = 0`` under a hold drive ``u_hold``
(steady valve flow). "No overshoot": the load angle stays between start and
target at every node and collocation point. ``monotone=True`` (default) also
keeps ``sign(A)*omega >= 0``: the load never moves away from the target.

Transcription and solver: `ehopt.limit.rotary.collocation` (Radau IIA collocation, free
interval lengths, IPOPT with exact Hessians on scaled states). Warm start: a
bang-bang trajectory (full drive, full reverse at the switching time that
stops at the target, `ehopt.limit.rotary.bangbang`), else the saturated PD loop. The full
solve runs on a grid of half the intervals first, then refines it (the
coarse solution interpolated, IPOPT started close to it); IPOPT finds local
optima, and the better of the two is returned, so the reported limit is the
best found: an upper estimate of the true infimum, certified achievable by
the exact open-loop replay.

The optimal u is then replayed open loop on the exact plant (stick/slip
friction, hard nonlinearities; `ehopt.sim.openloop`), and its rise time and
overshoot are reported beside the OCP's. Without feedback the replay drifts
somewhat: that gap is reported, not hidden.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import brentq

from ehopt.limit.radau import Layout, refine
from ehopt.limit.rotary import collocation as col
from ehopt.limit.rotary.bangbang import bang_bang_step
from ehopt.model.families.rotary_params import Params
from ehopt.model.family import Smoothing
from ehopt.model.references import step
from ehopt.sim.closed_loop import simulate
from ehopt.sim.hybrid import SimulationError
from ehopt.sim.metrics import StepMetrics, step_metrics
from ehopt.sim.openloop import replay_open_loop

__all__ = [
    "OBJECTIVES",
    "ExactCheck",
    "OptimalControlError",
    "TimeOptimalResult",
    "full_drive_speed",
    "slew_rate_bound",
    "steady_speed_bound",
    "time_optimal_arrival",
    "time_optimal_step",
]

OBJECTIVES = ("rise", "arrival")
N_INTERVALS = {False: (16, 32, 32), True: (8, 16, 16)}  # (phase 1, 2, 3), by quick
MAX_ITER = 1000
REG_END_TIME = 1e-3  # weight of t_end in the rise objective (trades 1 s for 1 ms of rise)
REG_GRID = 10.0  # 1/s, weight of |H - phase mean|^2 (selects among equivalent grids)
WARM_KP, WARM_KD = 3.0, 3.0  # PD loop for the fallback warm start
_I_UMAX = Params.names().index("u_max")


class OptimalControlError(RuntimeError):
    """IPOPT did not solve the OCP; ``result`` holds the status and the last iterate."""

    def __init__(self, message: str, result: TimeOptimalResult):
        super().__init__(message)
        self.result = result


@dataclass(frozen=True)
class ExactCheck:
    """Open-loop replay of the optimal u(t) on the exact plant.

    Attributes
    ----------
    t : (M+1,) time [s]: the OCP horizon, then a hold of ``hold_s`` at ``u_hold``
    x : (M+1, 4) states, SI; position : (M+1,) load angle [rad]; u : (M+1,) [V]
    metrics : step metrics of the replay against the target (whole record)
    rise_time_s, overshoot_pct : of the replay (NaN rise if it never reaches 90 %)
    error_at_t_end_pct : ``(A - theta_load(t_end)) / A`` in %
    final_error_pct : the same at the end of the hold
    hold_s : length of the hold [s]
    friction_events : stick/slip transitions in the replay
    success, message : False with the reason if the integration failed
    stats : integrator statistics
    """

    t: np.ndarray
    x: np.ndarray
    position: np.ndarray
    u: np.ndarray
    metrics: StepMetrics | None
    rise_time_s: float
    overshoot_pct: float
    error_at_t_end_pct: float
    final_error_pct: float
    hold_s: float
    friction_events: int
    success: bool
    message: str
    stats: dict

    def to_dict(self) -> dict:
        """Scalars only (NaN stays float; `ehopt.io` writes it as null)."""
        return {
            "rise_time_s": self.rise_time_s,
            "overshoot_pct": self.overshoot_pct,
            "error_at_t_end_pct": self.error_at_t_end_pct,
            "final_error_pct": self.final_error_pct,
            "hold_s": self.hold_s,
            "friction_events": self.friction_events,
            "success": self.success,
            "message": self.message,
            "metrics": None if self.metrics is None else self.metrics.to_dict(),
            "stats": self.stats,
        }


@dataclass(frozen=True)
class TimeOptimalResult:
    """Solution of one minimum-time OCP (see the module docstring).

    Attributes
    ----------
    amplitude : signed step of the load angle [rad]
    objective : ``"rise"`` or ``"arrival"``
    rise_time_s, t10_s, t90_s : the crossing-time decision variables [s]
    arrival_time_s : t_end, at rest at the reference from then on [s]
    t : (N+1,) node times [s]; x : (N+1, 4) flow-form states, SI
    position : (N+1,) load angle [rad]
    u : (N,) amplifier voltage on ``[t_k, t_k+1)`` [V], ``|u| <= u_max``
    u_hold : drive holding the final state [V]
    phase : (N,) phase index 0, 1, 2 of each interval
    n_intervals : intervals per phase of the final grid
    smoothing : widths of the smooth model used
    final_error_tol : allowed ``(A - theta_load(t_end))/A``
    t_final : upper bound on t_end [s] or None
    monotone : whether ``sign(A)*omega >= 0`` was imposed
    slew_bound_s : ``slew_rate_bound(params, amplitude)`` [s]
    steady_speed_bound_s : ``steady_speed_bound(params, amplitude)`` [s]
    ocp_metrics : `step_metrics` of the node trajectory (cross-check of t10/t90)
    exact : open-loop replay on the exact plant, or None if not run / not solved
    success : an IPOPT solve at the target smoothing succeeded (its solution is returned)
    status : IPOPT return status of the returned stage, or of the stage that failed
    iterations : IPOPT iterations summed over the stages
    wall_time_s : total (build, warm start, all stages, replay) [s]
    solve_time_s : time inside IPOPT over all stages [s]
    stages : per stage: grid, width factor, status, iterations, objective (without the
        grid term), ``kept`` (the returned one), setup and solve times
    """

    amplitude: float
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
    slew_bound_s: float
    steady_speed_bound_s: float
    ocp_metrics: StepMetrics
    exact: ExactCheck | None
    success: bool
    status: str
    iterations: int
    wall_time_s: float
    solve_time_s: float
    stages: tuple[dict, ...] = field(default=())

    @property
    def ratio_to_slew_bound(self) -> float:
        """Rise time over the slew-rate lower bound (>= 1)."""
        return self.rise_time_s / self.slew_bound_s

    def to_dict(self, arrays: bool = False) -> dict:
        """Summary for JSON; the node trajectory too if ``arrays``."""
        d = {
            "amplitude": self.amplitude,
            "objective": self.objective,
            "rise_time_s": self.rise_time_s,
            "t10_s": self.t10_s,
            "t90_s": self.t90_s,
            "arrival_time_s": self.arrival_time_s,
            "slew_bound_s": self.slew_bound_s,
            "ratio_to_slew_bound": self.ratio_to_slew_bound,
            "steady_speed_bound_s": self.steady_speed_bound_s,
            "u_hold": self.u_hold,
            "n_intervals": list(self.n_intervals),
            "smoothing": vars(self.smoothing),
            "final_error_tol": self.final_error_tol,
            "t_final": self.t_final,
            "monotone": self.monotone,
            "ocp_metrics": self.ocp_metrics.to_dict(),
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
            d["trajectory"] = {
                "t": self.t,
                "theta_load": self.position,
                "omega": self.x[:, 1],
                "p_load": self.x[:, 2],
                "q": self.x[:, 3],
                "u": self.u,
            }
        return d


def slew_rate_bound(params: Params, amplitude: float) -> float:
    """Lower bound [s] of any 10-90 % rise time: 80 % of the step at the largest no-load flow.

    Without leakage, compressibility release or an assisting load pressure the
    motor speed is at most ``|Kx|*u_max/Vm``, so covering ``0.8*|A|*n`` motor
    radians takes at least ``0.8*|A|*n*Vm/(|Kx|*u_max)``.
    """
    return 0.8 * abs(amplitude) * params.n * params.Vm / (abs(params.Kx) * params.u_max)


def full_drive_speed(params: Params) -> float:
    """Steady motor speed [rad/s] with the valve held fully open, slipping.

    Solves ``Vm*w = |Kx|*(u_max - beta)*sqrt(1 - p_load/Ps) - Le*p_load`` with the
    torque balance ``Vm*p_load = Tc + B*w`` (eqs. 1, 4, 5 at steady state).
    """
    q = abs(params.Kx) * (params.u_max - params.beta)

    def excess_flow(w: float) -> float:
        p_load = (params.Tc + params.B * w) / params.Vm
        return q * math.sqrt(max(1 - p_load / params.Ps, 0.0)) - params.Le * p_load - params.Vm * w

    if excess_flow(0.0) <= 0:
        return 0.0  # full drive cannot overcome friction and leakage
    return float(brentq(excess_flow, 0.0, q / params.Vm, xtol=1e-12))


def steady_speed_bound(params: Params, amplitude: float) -> float:
    """Rise time [s] of 80 % of the step at `full_drive_speed` (inf if it is 0).

    The limit tends to it for large steps, where the acceleration transient
    (time constant ~ J/(Vm^2/Le + B), 0.16 s for Table 1) is short against the slew.
    """
    w = full_drive_speed(params)
    return math.inf if w == 0 else 0.8 * abs(amplitude) * params.n / w


def _guess(params: Params, A: float, smoothing: Smoothing):
    """``(t, x, u, T)`` of a guess: bang-bang if it solves, else the saturated PD loop."""
    try:
        bb = bang_bang_step(params, A, smoothing)
    except (ValueError, RuntimeError):
        bb = None
    if bb is not None:
        k = int(np.argmax(bb.x[:, 0] / A)) + 1  # rising part only
        y = bb.x[:k, 0] / (params.n * A)
        t10, t90 = (float(np.interp(level, y, bb.t[:k])) for level in (0.1, 0.9))
        t_end = bb.t_stop + 5e-3  # then 5 ms to unload the pressure and close the valve
        t = np.append(bb.t, t_end)
        x = np.vstack([bb.x, [A * params.n, 0.0, 0.0, 0.0]])
        return t, x, np.append(bb.u, 0.0), (t10, t90 - t10, t_end - t90)
    t_sim = round(0.4 + 10 * slew_rate_bound(params, A) / 0.8, 2)
    sim = simulate(params, WARM_KP, WARM_KD, step(A), t_sim, smoothing=smoothing)
    m = sim.step_metrics()
    if not m.rose:
        raise ValueError(f"no warm start: neither bang-bang nor the PD loop reach {A:g} rad")
    t_end = m.settling_time_s if m.settled else t_sim
    return sim.t, sim.x, sim.u, (m.t10_s, m.rise_time_s, max(t_end - m.t90_s, m.rise_time_s))


def _exact_check(params: Params, A: float, t: np.ndarray, u: np.ndarray, u_hold: float):
    """Replay u on the exact plant over the horizon, then hold ``u_hold``."""
    hold = max(0.1, 0.5 * float(t[-1]))
    t_nodes = np.concatenate([t, t[-1] + hold * np.arange(1, 5) / 4])
    try:
        run = replay_open_loop(params, t_nodes, np.concatenate([u, np.full(4, u_hold)]))
    except SimulationError as err:
        nan, empty = math.nan, np.zeros(0)
        return ExactCheck(
            empty, np.zeros((0, 4)), empty, empty, None, nan, nan, nan, nan, hold, 0, False,
            str(err), {},
        )  # fmt: skip
    m = step_metrics(run.t, run.position, A, y_start=0.0)
    i_end = int(np.searchsorted(run.t, t[-1] - 1e-12))
    return ExactCheck(
        t=run.t,
        x=run.x,
        position=run.position,
        u=run.u,
        metrics=m,
        rise_time_s=m.rise_time_s,
        overshoot_pct=m.overshoot_pct,
        error_at_t_end_pct=float(100 * (A - run.position[i_end]) / A),
        final_error_pct=m.final_error_pct,
        hold_s=hold,
        friction_events=len(run.events),
        success=True,
        message="integration successful",
        stats=run.stats,
    )


def _grid(n_intervals, quick: bool) -> tuple[int, int, int]:
    if n_intervals is None:
        return N_INTERVALS[bool(quick)]
    if isinstance(n_intervals, (int, np.integer)) and not isinstance(n_intervals, bool):
        total = int(n_intervals)
        n1 = max(2, total // 5)
        n_intervals = (n1, (total - n1) // 2, total - n1 - (total - n1) // 2)
    try:
        n = tuple(int(k) for k in n_intervals)
    except (TypeError, ValueError):
        raise ValueError(f"n_intervals = {n_intervals!r} must be an int or 3 ints") from None
    if len(n) != 3 or min(n) < 2:
        raise ValueError(f"n_intervals = {n_intervals!r} must give >= 2 intervals to each phase")
    return n


def _check_args(params, amplitude, objective, final_error_tol, t_final, width_factors):
    if not isinstance(params, Params):
        raise TypeError(f"params must be a Params instance, got {type(params).__name__}")
    ok = isinstance(amplitude, (int, float, np.floating)) and not isinstance(amplitude, bool)
    if not (ok and math.isfinite(amplitude) and amplitude != 0):
        raise ValueError(f"amplitude = {amplitude!r} rad must be a finite non-zero number")
    if objective not in OBJECTIVES:
        raise ValueError(f"objective = {objective!r} must be one of {OBJECTIVES}")
    if not (math.isfinite(final_error_tol) and 0 < final_error_tol < 0.1):
        raise ValueError(f"final_error_tol = {final_error_tol} must lie in (0, 0.1)")
    if t_final is not None and not (math.isfinite(t_final) and t_final > 0):
        raise ValueError(f"t_final = {t_final} s must be positive and finite (or None)")
    if not width_factors or any(not (math.isfinite(f) and f >= 1) for f in width_factors):
        raise ValueError(f"width_factors = {width_factors!r} must be numbers >= 1")


def time_optimal_step(
    params: Params,
    amplitude: float,
    *,
    objective: str = "rise",
    quick: bool = False,
    smoothing: Smoothing | None = None,
    n_intervals: int | tuple[int, int, int] | None = None,
    final_error_tol: float = 1e-3,
    t_final: float | None = None,
    monotone: bool = True,
    width_factors: tuple[float, ...] = (1.0,),
    exact_check: bool = True,
    raise_on_failure: bool = True,
) -> TimeOptimalResult:
    """Solve the minimum-time OCP for a step of the load angle (the physical limit).

    Parameters
    ----------
    params : plant parameters (SI); ``u_max`` bounds the drive, ``beta`` is the deadband
    amplitude : signed step of the load angle [rad], from rest at 0
    objective : ``"rise"`` (min t90 - t10) or ``"arrival"`` (min t_end, at rest at the target)
    quick : one solve on the coarse grid (8, 16, 16) instead of coarse then (16, 32, 32)
    smoothing : widths of the smooth model (default ``Smoothing()``)
    n_intervals : intervals per phase ``(n1, n2, n3)`` or a total (split 1:2:2) of the
        final grid; the full solve runs on half of it first
    final_error_tol : allowed shortfall ``(A - theta_load(t_end))/A`` at arrival
    t_final : upper bound on t_end [s] (None: free)
    monotone : True: the load never moves away from the target (``sign(A)*omega >= 0``),
        as in a no-overshoot closed-loop step; False: any motion between start and
        target (admits back-and-forth run-ups before t10)
    width_factors : smoothing continuation on the first grid: solve with the widths
        scaled by each factor in turn (e.g. ``(10, 1)``), then the target widths
    exact_check : replay the optimal u open loop on the exact plant
    raise_on_failure : raise `OptimalControlError` (carrying the result) if IPOPT
        fails; if False, return the result with ``success=False``, the IPOPT status
        and the last iterate

    Returns
    -------
    TimeOptimalResult

    Raises
    ------
    ValueError, TypeError for bad arguments (before any solver runs);
    OptimalControlError if IPOPT fails and ``raise_on_failure``.
    """
    _check_args(params, amplitude, objective, final_error_tol, t_final, width_factors)
    n = _grid(n_intervals, quick)
    A = float(amplitude)
    target = smoothing or Smoothing()
    wall = time.perf_counter()
    factors = [float(f) for f in width_factors if f != 1.0] + [1.0]
    coarse = n if quick else tuple(max(2, k // 2) for k in n)
    plan = [(coarse, f) for f in factors] + ([] if quick else [(n, 1.0)])
    weights = [1.0, REG_END_TIME] if objective == "rise" else [0.0, 1.0]
    p_vec = params.to_vector()
    p_vec[_I_UMAX] = 10.0 * params.u_max  # lift the model's saturation: u is bounded instead
    par = np.concatenate([p_vec, weights, [REG_GRID]])
    v = lam_x = lam_g = None
    lay = None
    stages: list[dict] = []
    best = None  # (physical objective, layout, solution) of the best target-smoothing stage
    for grid, factor in plan:
        sm = target.scaled(factor) if factor != 1.0 else target
        t0 = time.perf_counter()
        solver = col.build_solver(grid, sm, MAX_ITER, warm=v is not None)
        new = Layout(grid)
        lbx, ubx, lbg, ubg = col.bounds(new, A, params, final_error_tol, t_final, monotone)
        if v is None:
            t_s, x_s, u_s, T = _guess(params, A, sm)
            v = col.from_trajectory(new, t_s, x_s, u_s, T, params.u_max)
        elif new != lay:
            v, lam_x, lam_g = refine(lay, v, new), None, None
        lay = new
        kw = {"x0": np.clip(v, lbx, ubx), "p": par, "lbx": lbx, "ubx": ubx}
        kw.update(lbg=lbg, ubg=ubg)
        if lam_x is not None:
            kw.update(lam_x0=lam_x, lam_g0=lam_g)
        t1 = time.perf_counter()
        sol = solver(**kw)
        t2 = time.perf_counter()
        stats = solver.stats()
        v = np.asarray(sol["x"]).ravel()
        lam_x, lam_g = np.asarray(sol["lam_x"]).ravel(), np.asarray(sol["lam_g"]).ravel()
        T = lay.split(v)["T"]
        phys = weights[0] * T[1] + weights[1] * T.sum()  # objective without the grid term
        stages.append(
            {
                "n_intervals": list(grid),
                "width_factor": factor,
                "status": stats["return_status"],
                "success": bool(stats["success"]),
                "iterations": int(stats["iter_count"]),
                "objective": float(phys),
                "kept": False,
                "setup_s": t1 - t0,
                "solve_time_s": t2 - t1,
            }
        )
        if not stats["success"]:
            break
        # a refined grid is a new local solve: keep whichever local optimum is better
        if factor == 1.0 and (best is None or phys < best[0]):
            best = (phys, lay, v, len(stages) - 1)
    success = best is not None
    if success:
        _, lay, v, kept = best
        stages[kept]["kept"] = True
        sm = target
    status = stages[kept]["status"] if success else stages[-1]["status"]
    parts = lay.split(v)
    T, U, u_hold = parts["T"], parts["U"].copy(), float(parts["hold"][0])
    t = np.concatenate([[0.0], np.cumsum(parts["H"])])
    x = parts["X"] * col.SCALE
    theta_load = x[:, 0] / params.n
    exact = _exact_check(params, A, t, U, u_hold) if (exact_check and success) else None
    result = TimeOptimalResult(
        amplitude=A,
        objective=objective,
        rise_time_s=float(T[1]),
        t10_s=float(T[0]),
        t90_s=float(T[0] + T[1]),
        arrival_time_s=float(T.sum()),
        t=t,
        x=x,
        position=theta_load,
        u=U,
        u_hold=u_hold,
        phase=lay.phase_of_interval(),
        n_intervals=lay.n,
        smoothing=sm,
        final_error_tol=final_error_tol,
        t_final=t_final,
        monotone=monotone,
        slew_bound_s=slew_rate_bound(params, A),
        steady_speed_bound_s=steady_speed_bound(params, A),
        ocp_metrics=step_metrics(t, theta_load, A, y_start=0.0),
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
            f"time-optimal OCP ({objective}, A = {A:g} rad) failed: IPOPT status "
            f"{result.status!r} after {result.iterations} iterations (last iterate in .result)",
            result,
        )
    return result


def time_optimal_arrival(params: Params, amplitude: float, **kwargs) -> TimeOptimalResult:
    """Minimum time to arrive at rest at the reference.

    `time_optimal_step` with ``objective="arrival"``; same keyword arguments.
    """
    return time_optimal_step(params, amplitude, objective="arrival", **kwargs)
