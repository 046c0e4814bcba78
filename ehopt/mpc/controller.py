"""Nonlinear MPC of the servo, run in closed loop on the exact sampled plant.

Controllers share one protocol: ``reset(x0, t0)`` then, every sample,
``step(t, x) -> ControlMove`` with the full measured state ``x`` (SI; state
estimation is out of scope: the tachogenerator and position transducer
measure theta and omega, pressure transducers would give p_load, and q is
the valve's lagged flow, which an observer would reconstruct from u).

- `NMPC` with ``solver="rti"``: one Gauss-Newton SQP iteration per sample
  (real-time iteration), warm-started by shifting; QP built by a compiled
  CasADi function and solved by a dense active-set solver (`ehopt.mpc.ocp`).
- `NMPC` with ``solver="ipopt"``: the same problem solved to convergence by
  IPOPT every sample (the reference the RTI is measured against).
- `SampledPD`: the paper's PD law sampled with a zero-order hold, saturated;
  also the last-resort fallback of the NMPC.

The reference reaches the controller as N+1 samples over its horizon, as
it reaches a deployed one; `ehopt.mpc.preview` turns them into the OCP's
state and input references and no-overshoot sides (the same CasADi function
as the generated C step of `ehopt.export.mpc`).

Computation delay (``MPCConfig.delay_samples = d``): the command computed from
the measurement at t_k reaches the valve at t_(k+d). The controller then
predicts the state d samples ahead with the model and the d commands already
on their way, and solves the OCP from there (nodes at t_(k+d+j); the
reference samples from index d on, the last one held for the d nodes past the
caller's preview). `run_closed_loop` drives a plant with that delay.

A sample whose solve fails, or (``on_deadline="fallback"``) takes longer than
the deadline (default Ts), is counted and the controller falls back: first
to its previous plan shifted by one sample, then, once that plan is used up,
to the saturated PD. Nothing a solver does escapes as an exception.
`run_closed_loop` drives any controller against a `SampledPlant` (the exact
model: stiction, hard saturation, deadband), never against the prediction
model.
"""

from __future__ import annotations

import contextlib
import math
import time
from dataclasses import dataclass, field

import numpy as np

from ehopt.model.paramset import ParamSet as Params
from ehopt.model.presets import family_of
from ehopt.model.references import Reference
from ehopt.mpc.closed_loop import (
    ClosedLoopResult,
    absolute,
    closed_loop_cost,
    reference_origin,
    reference_rate,
    run_closed_loop,
)
from ehopt.mpc.config import OCPConfig
from ehopt.mpc.ocp import NLPProblem, RTIProblem, compile_function
from ehopt.mpc.prediction import load_rows, mpc_spec, scale_of
from ehopt.mpc.preview import preview_function

__all__ = [
    "ClosedLoopResult",
    "ControlMove",
    "MPCConfig",
    "NMPC",
    "SampledPD",
    "run_closed_loop",
    "reference_rate",
    "closed_loop_cost",
]

SOLVERS = ("rti", "ipopt", "sqp")


@dataclass(frozen=True)
class ControlMove:
    """What a controller did in one sample.

    Attributes
    ----------
    u : valve command applied over the next sample [V]
    solve_time_s : wall time of the computation [s]
    cpu_time_s : CPU time of the computing thread [s] (excludes time the OS gave to
        other jobs: on a shared machine the wall time includes preemptions)
    status : solver status text
    failed : the solver failed (no usable solution)
    fallback : ``u`` came from a fallback (shifted plan or PD), not this sample's solve
    deadline_miss : the computation took longer than the deadline
    iterations : solver iterations (QPs or IPOPT iterations)
    """

    u: float
    solve_time_s: float = 0.0
    cpu_time_s: float = 0.0
    status: str = "ok"
    failed: bool = False
    fallback: bool = False
    deadline_miss: bool = False
    iterations: int = 0


@dataclass(frozen=True)
class MPCConfig:
    """NMPC options on top of the OCP (`ehopt.mpc.config.OCPConfig`).

    Attributes
    ----------
    ocp : discretisation, horizon, weights, constraints
    solver : ``"rti"`` (one SQP iteration per sample), ``"sqp"`` (Gauss-Newton
        SQP iterated to ``tol``) or ``"ipopt"`` (converged NLP)
    qp_solver : CasADi conic plugin for the RTI's dense QP
    jit : compile the RTI's QP-building function to C (needs gcc)
    deadline_s : computation deadline per sample [s] (default: the sample time)
    deadline_clock : ``"cpu"`` (default: the computing thread's CPU time, what the
        computation costs on a dedicated core) or ``"wall"`` (wall clock, which on
        this shared 2-core machine also counts other jobs' time slices); both are
        recorded either way
    on_deadline : ``"fallback"`` (real time: a late result is not applied, the
        shifted plan is) or ``"count"`` (offline ideal: count, apply anyway)
    fallback_kp, fallback_kd : gains of the saturated PD fallback
    sqp_max_iter, sqp_tol : limits of the ``"sqp"`` solver (max |du| [V]); a sample
        where it does not converge is finished by IPOPT on the same NLP
    delay_samples : computation delay d [samples] the controller compensates (0: none):
        it predicts the state d samples ahead with the commands already sent
    qp_violation_tol : relative primal violation above which an RTI's QP solution counts
        as failed (`RTIProblem.iterate`'s ``tol``)
    qp_restart : build the QP solver anew after a QP error (qpOASES fails every hot
        start after a failed one; default False, as the committed rotary results ran)
    """

    ocp: OCPConfig = field(default_factory=OCPConfig)
    solver: str = "rti"
    qp_solver: str = "qpoases"
    jit: bool = True
    deadline_s: float | None = None
    deadline_clock: str = "cpu"
    on_deadline: str = "fallback"
    fallback_kp: float = 3.0
    fallback_kd: float = 3.0
    sqp_max_iter: int = 30
    sqp_tol: float = 1e-6
    delay_samples: int = 0
    qp_violation_tol: float = 1e-6
    qp_restart: bool = False

    def __post_init__(self) -> None:
        d = self.delay_samples
        if isinstance(d, bool) or not isinstance(d, int) or not 0 <= d < self.ocp.horizon:
            raise ValueError(
                f"delay_samples = {d!r} must be an integer in 0..{self.ocp.horizon - 1} "
                "(less than the horizon)"
            )
        if self.solver not in SOLVERS:
            raise ValueError(f"solver = {self.solver!r} must be one of {SOLVERS}")
        if self.deadline_clock not in ("cpu", "wall"):
            raise ValueError(f"deadline_clock = {self.deadline_clock!r} must be 'cpu' or 'wall'")
        if self.on_deadline not in ("fallback", "count"):
            raise ValueError(f"on_deadline = {self.on_deadline!r} must be 'fallback' or 'count'")
        if self.deadline_s is not None and not (
            math.isfinite(self.deadline_s) and self.deadline_s > 0
        ):
            raise ValueError(f"deadline_s = {self.deadline_s} s must be positive")
        if not (math.isfinite(self.qp_violation_tol) and self.qp_violation_tol > 0):
            raise ValueError(f"qp_violation_tol = {self.qp_violation_tol} must be positive")
        for name in ("fallback_kp", "fallback_kd"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"{name} = {value} must be finite and >= 0")

    @property
    def dt(self) -> float:
        return self.ocp.dt

    @property
    def deadline(self) -> float:
        return self.ocp.dt if self.deadline_s is None else self.deadline_s


def pd_voltage(
    params: Params, kp: float, kd: float, ref: float, x: np.ndarray, values: dict | None = None
) -> float:
    """Paper's PD law in the family's units (`Family.controller`, rotary ``u = Ka (Kp e1 +
    Kd e2)``) [V] on the full state ``x`` and the absolute position reference ``ref``,
    saturated at ±u_max; ``values``: ``{name: value}`` of ``params`` (built if None)."""
    family = family_of(params)
    if values is None:
        values = {name: getattr(params, name) for name in type(params).names()}
    u = family.controller(x, ref, kp, kd, values)
    u_max = values[family.saturation]
    return float(np.clip(u, -u_max, u_max))


class SampledPD:
    """The paper's PD law, sampled with a zero-order hold and saturated.

    Parameters
    ----------
    params : controller's parameter values (its family's controller law)
    reference : load-position reference (relative to the family's reference origin)
    kp, kd : gains
    dt : sample time [s]
    """

    name = "pd_sampled"

    def __init__(self, params: Params, reference: Reference, kp: float, kd: float, dt: float):
        self.params, self.reference, self.kp, self.kd, self.dt = params, reference, kp, kd, dt
        self._values = {name: getattr(params, name) for name in type(params).names()}
        self._origin = reference_origin(params)

    def reset(self, x0: np.ndarray, t0: float = 0.0) -> None:
        """Nothing to reset (static law)."""

    def step(self, t: float, x: np.ndarray) -> ControlMove:
        start, cpu = time.perf_counter(), time.thread_time()
        ref = absolute(float(self.reference(t)), self._origin)
        u = pd_voltage(self.params, self.kp, self.kd, ref, x, self._values)
        return ControlMove(u, time.perf_counter() - start, time.thread_time() - cpu)


class NMPC:
    """Nonlinear MPC of the servo (see the module docstring).

    Parameters
    ----------
    params : parameters of the prediction model (nominal; the plant may differ)
    reference : load-angle reference; the controller previews it over the horizon
    config : options
    problems : a dict that shares the built OCPs (`RTIProblem`, `NLPProblem`, ~0.3-1 s
        each to build) between the controllers given the same dict, keyed by the model
        parameters and OCP options (default None: this controller builds its own); a
        shared `NLPProblem` carries its IPOPT multipliers from one controller to the next
    """

    def __init__(
        self,
        params: Params,
        reference: Reference,
        config: MPCConfig | None = None,
        *,
        problems: dict | None = None,
    ):
        self.params, self.reference = params, reference
        self.config = config or MPCConfig()
        cfg = self.config
        self.N = cfg.ocp.horizon
        self.dt = cfg.ocp.dt
        self._problems = problems
        if cfg.solver == "ipopt":
            self.problem = self._shared(("nlp", params, cfg.ocp), NLPProblem, params, cfg.ocp)
        else:
            self.problem = self._shared(
                ("rti", params, cfg.ocp, cfg.jit, cfg.qp_solver),
                RTIProblem,
                params,
                cfg.ocp,
                jit=cfg.jit,
                qp_solver=cfg.qp_solver,
            )
        self.name = {"rti": "nmpc_rti", "ipopt": "nmpc_ipopt", "sqp": "nmpc_sqp"}[cfg.solver]
        self._ipopt: NLPProblem | None = None  # backup of the "sqp" solver, built on demand
        self._pd = SampledPD(params, reference, cfg.fallback_kp, cfg.fallback_kd, self.dt)
        self.delay = cfg.delay_samples
        family = family_of(params)
        self._spec, self._scale = mpc_spec(params)[1], scale_of(params)
        self._ip = load_rows(params)[0]
        self._u_max = float(getattr(params, family.saturation))
        self._origin = reference_origin(params)
        self._preview = preview_function(params, self.dt, self.N, leak_input=True)
        if cfg.jit and cfg.solver == "rti":
            # one call per sample: compiled, called through ctypes (ehopt.mpc.ccall); without
            # a compiler the same function, interpreted
            with contextlib.suppress(RuntimeError):
                self._preview = compile_function(self._preview)
        self.reset(family.rest_state(params, self._origin))

    def _shared(self, key: tuple, build, *args, **kwargs):
        """``build(*args, **kwargs)``, or the one in ``problems`` under ``key`` (stored there)."""
        if self._problems is None:
            return build(*args, **kwargs)
        if key not in self._problems:
            self._problems[key] = build(*args, **kwargs)
        return self._problems[key]

    # --- horizon data ---------------------------------------------------------------
    def reference_samples(self, t: float) -> np.ndarray:
        """The caller's preview at ``t``: ``r(t + k Ts)``, k = 0..N, absolute load positions
        [rad or m] (what the C step gets)."""
        return absolute(self.reference(t + self.dt * np.arange(self.N + 1)), self._origin)

    def horizon_data(self, t: float, theta_load0: float | None = None):
        """Scaled state reference (n, N+1), input reference (N,), sides (N+1,) at time ``t``.

        From the reference samples by `ehopt.mpc.preview`, with the memory of the
        previous sample (not updated here); ``theta_load0`` [rad] is the load angle
        at node 0, which a first call after `reset` measures a jump from (default:
        no jump).
        """
        return self._horizon(t, theta_load0)[:3]

    def _horizon(self, t: float, theta_load0: float | None):
        samples = self.reference_samples(t)
        d = self.delay
        r = np.concatenate([samples[d:], np.full(d, samples[-1])])  # nodes at t + (d + j) Ts
        if self._memory is None:
            r_prev = r[0] if theta_load0 is None else theta_load0
            side_prev, first = 0.0, 1.0
        else:
            (r_prev, side_prev), first = self._memory, 0.0
        zref, uref, side = self._preview(r, r_prev, side_prev, first, self._dist)
        side = np.asarray(side).ravel()
        return np.asarray(zref), np.asarray(uref).ravel(), side, (float(r[0]), float(side[0]))

    def reset(self, x0: np.ndarray, t0: float = 0.0) -> None:
        """Cold start at state ``x0`` (SI): the first sample's guess is its state held, inputs 0."""
        z0 = np.asarray(x0, dtype=float) / self._scale
        self.zbar = np.tile(z0[:, None], (1, self.N + 1))
        self.ubar = np.zeros(self.N)
        self.plan: np.ndarray | None = None  # last successful input plan
        self.plan_age = 0
        self.u_prev = 0.0
        self.prediction: np.ndarray | None = None  # last predicted scaled states
        self._memory: tuple[float, float] | None = None  # (r_0, side_0) of the last sample
        self._pending = [0.0] * self.delay  # commands sent, not yet at the valve
        self._dist = 0.0  # leakage deviation of the current sample [1]
        self._cold = True

    # --- one sample ---------------------------------------------------------------------
    def step(self, t: float, x: np.ndarray, dist: float = 0.0) -> ControlMove:
        """Measure ``x`` (SI) at time ``t`` [s], return the command for the next sample.

        ``dist`` [1]: the leakage deviation an estimator supplies (`ehopt.mpc.estimator`):
        the model's leakage is ``Le (1 + dist)`` in the delay compensation, the OCP and
        the shift (RTI only; 0: the nominal model).
        """
        cfg = self.config
        start, cpu = time.perf_counter(), time.thread_time()
        self._dist = float(dist)
        zmeas = np.asarray(x, dtype=float) / self._scale
        for u_sent in self._pending:  # delay compensation: where the state will be
            zmeas = self._phi(zmeas, u_sent)
        if self._cold:  # cold start from the (predicted) state, as the C step does
            self.zbar = np.tile(zmeas[:, None], (1, self.N + 1))
            self.ubar = np.zeros(self.N)
            self._cold = False
        ip = self._ip
        at = self._spec.to_load(self.params, zmeas[ip] * self._scale[ip])
        zref, uref, side, self._memory = self._horizon(t, at)
        try:
            ok, status, iters = self._solve(zmeas, zref, uref, side)
        except Exception as err:  # noqa: BLE001 - a controller bug must not crash the loop
            ok, status, iters = False, f"{type(err).__name__}: {err}", 0
        elapsed, cpu = time.perf_counter() - start, time.thread_time() - cpu
        late = (cpu if cfg.deadline_clock == "cpu" else elapsed) > cfg.deadline
        use_fallback = (not ok) or (late and cfg.on_deadline == "fallback")
        if ok:
            plan = self.ubar.copy()
        if use_fallback:
            u = self._fallback(t, x)
        else:
            u = float(plan[0])
            self.plan, self.plan_age = plan, 1  # plan[0] is applied now: the next is plan[1]
        if ok and use_fallback:  # late: keep the (finished) plan for the next samples
            self.plan, self.plan_age = plan, 1
        self.u_prev = u
        if self.delay:
            self._pending = [*self._pending[1:], u]
        self._shift(ok, zmeas)
        move = ControlMove(u, elapsed, cpu, status, not ok, use_fallback, late, iters)
        return move

    def _solve(self, zmeas, zref, uref, side) -> tuple[bool, str, int]:
        cfg = self.config
        if cfg.solver == "ipopt":
            Z, U, _, ok, status, iters = self.problem.solve(
                self.zbar, self.ubar, zmeas, zref, uref, side, self.u_prev
            )
            if ok:
                self.zbar, self.ubar = Z, U
            return ok, status, iters
        max_iter = 1 if cfg.solver == "rti" else cfg.sqp_max_iter
        for it in range(1, max_iter + 1):
            # the options only when set: the call stays the one wrappers of iterate know
            extra = {}
            if cfg.qp_violation_tol != 1e-6 or cfg.qp_restart:
                extra = {"tol": cfg.qp_violation_tol, "restart": cfg.qp_restart}
            du, _, dz, ok, status = self.problem.iterate(
                self.zbar, self.ubar, zmeas, zref, uref, side, self.u_prev, self._dist, **extra
            )
            if not ok:
                return False, status, it
            self.zbar = self.zbar + dz
            self.ubar = np.clip(self.ubar + du, -self._u_max, self._u_max)
            if cfg.solver == "sqp" and np.max(np.abs(du)) < cfg.sqp_tol:
                return True, f"converged in {it} iterations", it
        if cfg.solver == "sqp":
            # full-step Gauss-Newton SQP has no globalisation and can cycle between
            # active sets: finish this sample with IPOPT on the same NLP
            if self._ipopt is None:
                self._ipopt = self._shared(
                    ("nlp", self.params, cfg.ocp), NLPProblem, self.params, cfg.ocp
                )
            Z, U, _, ok, status, iters = self._ipopt.solve(
                self.zbar, self.ubar, zmeas, zref, uref, side, self.u_prev
            )
            if ok:
                self.zbar, self.ubar = Z, U
            return (
                ok,
                f"SQP not converged in {max_iter} iterations; IPOPT: {status}",
                max_iter + iters,
            )
        return True, status, 1

    def _fallback(self, t: float, x: np.ndarray) -> float:
        """Shifted previous plan while it lasts, then the saturated PD."""
        if self.plan is not None and self.plan_age < len(self.plan):
            u = float(self.plan[self.plan_age])
            self.plan_age += 1
            return u
        return self._pd.step(t, x).u

    def _shift(self, ok: bool, zmeas: np.ndarray) -> None:
        """Warm start for the next sample: the trajectory shifted by one interval."""
        self.prediction = self.zbar.copy() if ok else None
        if not ok:  # restart the guess from the measurement: the old one led nowhere
            self.zbar = np.tile(zmeas[:, None], (1, self.N + 1))
            self.ubar = np.zeros(self.N) if self.plan is None else self._shifted_plan()
            return
        # last node: one more interval of the model under the last input held
        z_end = self._phi(self.zbar[:, -1], self.ubar[-1])
        self.zbar = np.concatenate([self.zbar[:, 1:], z_end[:, None]], axis=1)
        self.ubar = np.concatenate([self.ubar[1:], self.ubar[-1:]])

    def _phi(self, z: np.ndarray, u: float) -> np.ndarray:
        if self._dist == 0.0:
            return np.asarray(self.problem.phi(z, u)).ravel()
        return np.asarray(self.problem.phi_d(z, u, self._dist)).ravel()

    def _shifted_plan(self) -> np.ndarray:
        k = min(self.plan_age, len(self.plan) - 1)
        rest = self.plan[k:]
        return np.concatenate([rest, np.full(self.N - len(rest), rest[-1])])
