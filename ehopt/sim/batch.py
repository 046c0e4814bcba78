"""Batched fixed-step closed-loop simulation of a servo family's EXACT model in CasADi.

Many closed loops (parameter sets x gain pairs) at once: one CasADi step
function is folded over the substeps of a sample, accumulated over the
samples of the record (``mapaccum``) and mapped over the batch
(``Function.map(n, "thread", os.cpu_count())``), so a Monte-Carlo sweep runs
in compiled CasADi code on every core with no Python in the time loop.

Everything comes from the servo family (`ehopt.model.family.Family`): its states,
its controller law in its own units, its position output, its rest state (the
initial state of every run, at the family's reference origin plus the reference's
initial value: the cylinder's chamber pressures in force balance), its position
range (a run that leaves it, the cylinder's stroke, is not a success) and its
friction element. The step of the plant under the controller's held voltage is
the family's own scheme where it states one (`Family.fixed_step`: the rotary
servo's, `ehopt.model.families.rotary_step`, the scheme all its committed results
were computed with) and otherwise `generic_step_expr`:

- the exact model at slip with the friction force a free variable ``lam`` (the
  family's Coulomb parameter replaced by it at friction mode +1), ``f(x) + g lam``;
- a linearly implicit theta step (``THETA = 0.5``, the trapezoidal rule: no
  numerical damping of the lightly damped hydraulic mode, second order away from
  the friction events): ``(I - THETA h J) dx = h (f + g lam)`` with the exact
  model's Jacobian ``J`` at the step's start;
- Coulomb friction with stiction by the Moreau projection of that step (the
  Moreau-Jean scheme of non-smooth mechanics): the new speed is affine and
  decreasing in ``lam``; slip forward if ``v+(Fc) > 0``, backward if
  ``v+(-Fc) < 0``, else stuck, ``v+ = 0`` exactly with the friction force that
  holds it inside ``[-Fc, Fc]``;
- the position by the same rule from the old and new speed (stuck at rest: held).

The generic scheme at the default ``h = dt/10 = 1e-4 s`` matches the event-driven
exact simulator `ehopt.sim.closed_loop.simulate` on the cylinder preset to about
1e-4 s in rise time and 1e-4 % of the step in overshoot over kp 5-40, kd 0-0.3
(``tests/test_batch_families.py``); `convergence_table` measures it for any family.
"""

from __future__ import annotations

import math
import os
import subprocess
import tempfile
import time
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path

import casadi as ca
import numpy as np

from ehopt.cache import c_compiler
from ehopt.model import nonlinear as nl
from ehopt.model.families import ROTARY
from ehopt.model.families.rotary_step import plant_step_expr
from ehopt.model.family import Family
from ehopt.model.paramset import ParamSet, unchecked
from ehopt.model.presets import family_of
from ehopt.model.references import Reference
from ehopt.sim.closed_loop import absolute_reference
from ehopt.sim.metrics import step_metrics

__all__ = [
    "BatchResult",
    "BatchSimulator",
    "STEP_METRIC_KEYS",
    "THETA",
    "compile_function",
    "convergence_table",
    "generic_step_expr",
    "initial_states",
    "param_matrix",
    "plant_step_expr",
    "step_function",
]

STEP_METRIC_KEYS = ("rise_time_s", "overshoot_pct", "final_error_pct", "settling_time_s", "iae")
THETA = 0.5  # implicitness of the generic step (0.5: trapezoidal; 1: backward Euler)


def _n_params(family: Family) -> int:
    return len(family.params_type.names())


@lru_cache(maxsize=16)
def _generic_pieces(family: Family) -> ca.Function:
    """``(x, u, p) -> (f, g, J)``: the exact model at slip with friction force ``lam``,
    ``xdot = f + g lam``, and ``J = df/dx`` (NaN entries, a derivative of sqrt|z| at
    z = 0, taken as 0)."""
    model = family.model(None)
    x, u, mode, p = model.x, model.u, model.mode, model.p
    xdot = model.xdot
    if model.disturbance is not None:
        xdot = ca.substitute(xdot, model.disturbance, ca.SX.zeros(model.disturbance.shape))
    fr = family.friction
    names = family.params_type.names()
    lam = ca.SX.sym("lam")
    coulomb = p[names.index(fr.coulomb)]
    slip = ca.substitute(xdot, ca.vertcat(mode, coulomb), ca.vertcat(ca.SX(1.0), lam))
    g = ca.jacobian(slip, lam)
    if ca.depends_on(g, lam) or ca.depends_on(g[fr.position_state], ca.vertcat(x, u, p)):
        raise ValueError(
            f"the {family.name} family's exact model is not affine in its friction force "
            f"{fr.coulomb} at slip: the generic batch step needs it (or a Family.fixed_step)"
        )
    f = ca.substitute(slip, lam, ca.SX(0.0))
    J = ca.jacobian(f, x)
    J = ca.if_else(J != J, 0.0, J)  # NaN != NaN
    return ca.Function("slip_pieces", [x, u, p], [f, ca.densify(g), ca.densify(J)])


def generic_step_expr(family: Family, s: ca.SX, u: ca.SX, p: ca.SX, h: float) -> ca.SX:
    """One step of the generic scheme (module docstring) of ``family``'s exact plant.

    ``s = [x (n), t]`` (SI, time last), ``u`` the held amplifier voltage [V], ``p`` the
    parameter vector (the table's order), ``h`` the step [s]; returns ``s_next``.
    """
    n = family.n_states
    fr = family.friction
    iv, ip = fr.speed_state, fr.position_state
    x = s[:n]
    f, g, J = _generic_pieces(family)(x, u, p)
    M = ca.SX.eye(n) - THETA * h * J
    D = ca.solve(M, h * ca.horzcat(f, g))
    d0, dg = D[:, 0], D[:, 1]
    fc = p[family.params_type.names().index(fr.coulomb)]
    v = x[iv]
    free = v + d0[iv]  # v+(lam) = free + lam*dg[iv], dg[iv] < 0
    w_fwd, w_bwd = free + fc * dg[iv], free - fc * dg[iv]
    lam = ca.if_else(w_fwd > 0, fc, ca.if_else(w_bwd < 0, -fc, -free / dg[iv]))
    v1 = ca.if_else(w_fwd > 0, w_fwd, ca.if_else(w_bwd < 0, w_bwd, 0.0))
    x1 = x + d0 + lam * dg
    out = [x1[i] for i in range(n)]
    out[iv] = v1
    out[ip] = x[ip] + h * ((1 - THETA) * v + THETA * v1)
    return ca.vertcat(*out, s[n] + h)


def _plant_step(family: Family, s, u, P: dict, p, h: float, trapezoidal: bool = False):
    """The family's own step (`Family.fixed_step`) or the generic one."""
    if family.fixed_step is not None:
        return family.fixed_step(s, u, P, h, trapezoidal)
    return generic_step_expr(family, s, u, p, h)


def _controller(family: Family, reference: Reference, s, kp, kd, P):
    """The family's law at the state ``s = [x, t]`` against the reference at ``t``."""
    n = family.n_states
    r = absolute_reference(family, P, reference.expr(s[n]))
    return family.controller(s[:n], r, kp, kd, P)


def step_function(reference: Reference, h: float, family: Family | None = None) -> ca.Function:
    """One time step of the exact closed loop (the controller evaluated at the step's start).

    Parameters
    ----------
    reference : position reference relative to the family's origin (at the step's start)
    h : step length [s]
    family : the servo family (default: the rotary servo)

    Returns
    -------
    CasADi Function ``step(s[n+1], w[n_p+2]) -> s_next[n+1]`` with ``s`` the family's
    states (SI) and the time [s], and ``w = [params (SI, the table's order), kp, kd]``
    (rotary: ``s = [theta, omega, p_load, q, t]``, ``w`` 18 entries).
    """
    family = family or ROTARY
    n, n_p = family.n_states, _n_params(family)
    s = ca.SX.sym("s", n + 1)
    w = ca.SX.sym("w", n_p + 2)
    p = w[:n_p]
    P = family.symbols(p)
    kp, kd = w[n_p], w[n_p + 1]
    u = _controller(family, reference, s, kp, kd, P)
    s1 = _plant_step(family, s, u, P, p, h)
    return ca.Function("servo_step", [s, w], [s1], ["s", "w"], ["s_next"])


def compile_function(fn: ca.Function, flags: tuple[str, ...] = ("-O2",)) -> ca.Function:
    """Compile ``fn`` to C in a private temporary folder and load it back.

    CasADi's own ``jit`` option leaves its source and library files in the
    working directory; here everything lives in a temporary folder that is
    removed once the library is loaded (Linux keeps the mapped library alive).

    Raises
    ------
    RuntimeError if no C compiler is found or compilation fails.
    """
    cc = c_compiler()
    if cc is None:
        raise RuntimeError("no C compiler found ($CC, cc, gcc): use jit=False")
    name = fn.name()
    with tempfile.TemporaryDirectory(prefix="ehopt_cc_") as tmp:
        gen = ca.CodeGenerator(f"{name}.c", {"with_header": False})
        gen.add(fn)
        gen.generate(f"{tmp}/")
        lib = Path(tmp) / f"lib{name}.so"
        cmd = [cc, *flags, "-fPIC", "-shared", str(Path(tmp) / f"{name}.c"), "-o", str(lib)]
        done = subprocess.run(cmd, capture_output=True, text=True, check=False)
        if done.returncode != 0:
            raise RuntimeError(f"compiling {name} failed ({' '.join(cmd)}): {done.stderr[-500:]}")
        return ca.external(name, str(lib))


def _sample_function(family: Family, reference: Reference, dt: float, substeps: int):
    """``sample(s, w) -> s`` over one output sample ``dt`` (``substeps`` steps)."""
    n, n_p = family.n_states, _n_params(family)
    step = step_function(reference, dt / substeps, family)
    s, w = ca.SX.sym("s", n + 1), ca.SX.sym("w", n_p + 2)
    if family.fixed_step is not None:
        # Unroll the substeps of one sample into one SX expression: a CasADi call
        # costs ~1 us, more than the ~60 flops of a rotary step, so calls per sample
        # matter (and the rotary servo's generated C stays what it always was).
        s_k = s
        for _ in range(substeps):
            s_k = step(s_k, w)
        return ca.Function("servo_sample", [s, w], [s_k])
    # the generic step (a linear solve, ~500 operations) is folded: its C is a loop,
    # compiled in well under a second, where the unrolled sample takes several
    return step.fold(substeps)


@lru_cache(maxsize=16)
def _trajectory_function(
    family: Family, reference: Reference, dt: float, n_samples: int, substeps: int, jit: bool
) -> ca.Function:
    """``traj(s0[n+1], w[n_p+2]) -> (position[1, N+1], u_sat[1, N+1], s_final[n+1])``."""
    n, n_p = family.n_states, _n_params(family)
    sample = _sample_function(family, reference, dt, substeps)
    if jit:
        sample = compile_function(sample)
    accum = sample.mapaccum("accum", n_samples)
    s0 = ca.MX.sym("s0", n + 1)
    w = ca.MX.sym("w", n_p + 2)
    states = ca.horzcat(s0, accum(s0, w))  # (n+1, N+1)
    xs = ca.SX.sym("x", n + 1)
    ws = ca.SX.sym("w", n_p + 2)
    P = family.symbols(ws[:n_p])
    u = _controller(family, reference, xs, ws[n_p], ws[n_p + 1], P)
    out = ca.Function(
        "out", [xs, ws], [family.position_of(xs, P), nl.saturation(u, P[family.saturation])]
    )
    position, u_sat = out.map(n_samples + 1)(states, w)
    return ca.Function(
        "trajectory", [s0, w], [position, u_sat, states[:, -1]], ["s0", "w"], ["y", "u", "sf"]
    )


@dataclass(frozen=True)
class BatchResult:
    """Closed-loop responses of a batch of ``n`` parameter/gain sets.

    Attributes
    ----------
    t : (N+1,) sample times [s]
    position : (n, N+1) the family's load position, absolute (the rotary servo's load
        angle [rad]; the cylinder's piston position [m])
    u : (n, N+1) amplifier voltage after saturation [V]
    stuck_at_end : (n,) the load is at rest (its sliding speed = 0 exactly) at the end
    success : (n,) every sample finite and the position inside the family's range
    reference : the reference of the whole batch (relative to the origin)
    stats : wall time, simulations per second, threads, step size
    origin : (n,) reference origin of each run [position unit] (None: 0, the rotary servo)
    left_range : (n,) the position left the family's range (the cylinder's stroke)
    """

    t: np.ndarray
    position: np.ndarray
    u: np.ndarray
    stuck_at_end: np.ndarray
    success: np.ndarray
    reference: Reference
    stats: dict = field(default_factory=dict)
    origin: np.ndarray | None = None
    left_range: np.ndarray | None = None

    def step_metrics(self, **kwargs) -> dict[str, np.ndarray]:
        """Step metrics of every response: ``{key: (n,) array}`` for `STEP_METRIC_KEYS`.

        Undefined values (no rise, no settling) are NaN; ``rose`` and
        ``settled`` are boolean arrays. ``kwargs`` go to `ehopt.sim.metrics.step_metrics`.
        """
        ref = self.reference
        n = len(self.success)
        origin = np.zeros(n) if self.origin is None else self.origin

        def metrics(y, o):
            if o == 0.0:
                return step_metrics(
                    self.t, y, ref.target, y_start=ref.initial, t_step=ref.t_start, **kwargs
                )
            return step_metrics(
                self.t, y, o + ref.target, y_start=o + ref.initial, t_step=ref.t_start, **kwargs
            )

        rows = [
            metrics(y, float(o)) if ok else None
            for y, ok, o in zip(self.position, self.success, origin, strict=True)
        ]
        out = {
            key: np.array([math.nan if r is None else getattr(r, key) for r in rows])
            for key in STEP_METRIC_KEYS
        }
        out["rose"] = np.array([r is not None and r.rose for r in rows])
        out["settled"] = np.array([r is not None and r.settled for r in rows])
        return out


class BatchSimulator:
    """Fixed-step exact-friction closed-loop simulator for batches of parameter sets.

    Parameters
    ----------
    reference : position reference shared by the batch, relative to the family's origin
    t_final : end time [s], a multiple of ``dt``
    dt : output sample time [s]
    substeps : integration steps per sample (``h = dt/substeps``)
    threads : CasADi map threads (default ``os.cpu_count()``)
    jit : compile the sample function to C (about 3x faster); None (default):
        whenever a C compiler is found
    family : the servo family of every run (default: the rotary servo)
    """

    def __init__(
        self,
        reference: Reference,
        t_final: float,
        *,
        dt: float = 1e-3,
        substeps: int = 10,
        threads: int | None = None,
        jit: bool | None = None,
        family: Family | None = None,
    ):
        if not (math.isfinite(dt) and dt > 0):
            raise ValueError(f"dt = {dt} s must be positive and finite")
        n = round(t_final / dt)
        if not math.isfinite(t_final) or n < 1 or abs(n * dt - t_final) > 1e-9 * t_final:
            raise ValueError(f"t_final = {t_final} s must be a positive multiple of dt = {dt} s")
        if isinstance(substeps, bool) or not isinstance(substeps, int) or substeps < 1:
            raise ValueError(f"substeps = {substeps!r} must be an integer >= 1")
        self.family = family or ROTARY
        self.reference = reference
        self.t_final, self.dt, self.substeps = float(t_final), float(dt), substeps
        self.n_samples = n
        self.threads = threads or os.cpu_count() or 1
        self.jit = c_compiler() is not None if jit is None else bool(jit)
        self._traj = _trajectory_function(self.family, reference, self.dt, n, substeps, self.jit)
        self._mapped: dict[int, ca.Function] = {}

    @property
    def t(self) -> np.ndarray:
        """Sample times (N+1,) [s]."""
        return np.arange(self.n_samples + 1) * self.dt

    def _map(self, n: int) -> ca.Function:
        if n not in self._mapped:
            self._mapped[n] = self._traj.map(n, "thread", min(self.threads, n))
        return self._mapped[n]

    def run(
        self,
        params: ParamSet | np.ndarray | list,
        kp: float | np.ndarray,
        kd: float | np.ndarray,
        x0: np.ndarray | None = None,
    ) -> BatchResult:
        """Simulate every parameter set / gain pair of the batch.

        Parameters
        ----------
        params : a parameter set of the simulator's family, a list of them, or an array
            (n, n_p) of SI values in the table's order (rotary: (n, 16) in
            `Params.names()` order; values are not re-validated)
        kp, kd : scalars or (n,) gains; broadcast against the parameter sets
        x0 : (n_x,) or (n, n_x) initial states, SI (default: the family's rest state at
            its origin plus the reference's initial value; the rotary servo:
            ``[theta, omega, p_load, q]`` at rest at the initial load angle)

        Returns
        -------
        BatchResult
        """
        P, kp, kd = _broadcast(param_matrix(params, self.family), kp, kd)
        n = P.shape[0]
        X0, origin, limits = initial_states(self.family, P, self.reference.initial, x0)
        S0 = np.column_stack([X0, np.zeros(n)]).T  # (n_x + 1, n)
        W = np.column_stack([P, kp, kd]).T  # (n_p + 2, n)
        wall = time.perf_counter()
        y, u, sf = self._map(n)(S0, W)
        wall = time.perf_counter() - wall
        y = np.asarray(y).reshape(n, self.n_samples + 1)
        u = np.asarray(u).reshape(n, self.n_samples + 1)
        sf = np.asarray(sf)
        success, left = _success(y, u, limits)
        stats = {
            "simulator": (
                "fixed-step semi-implicit Euler, Moreau stick/slip projection"
                if self.family.fixed_step is not None
                else f"fixed-step linearly implicit theta = {THETA}, Moreau stick/slip projection"
            ),
            "n": n,
            "dt_s": self.dt,
            "substeps": self.substeps,
            "h_s": self.dt / self.substeps,
            "threads": min(self.threads, n),
            "jit": self.jit,
            "wall_time_s": wall,
            "simulations_per_s": n / wall if wall > 0 else math.inf,
        }
        stuck = sf[self.family.friction.speed_state] == 0
        return BatchResult(self.t, y, u, stuck, success, self.reference, stats, origin, left)


def _broadcast(P: np.ndarray, kp, kd) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Parameter rows and gains broadcast to one length n, the gains checked."""
    kp = np.asarray(kp, dtype=float)
    kd = np.asarray(kd, dtype=float)
    n = max(P.shape[0], kp.size, kd.size)
    P = np.broadcast_to(P, (n, P.shape[1]))
    kp, kd = np.broadcast_to(kp.ravel(), (n,)), np.broadcast_to(kd.ravel(), (n,))
    if not (np.all(np.isfinite(kp)) and np.all(np.isfinite(kd))):
        raise ValueError("kp, kd must be finite")
    if np.any(kp < 0) or np.any(kd < 0):
        raise ValueError("kp, kd must be >= 0")
    return P, kp, kd


def param_matrix(params, family: Family | None = None) -> np.ndarray:
    """Parameter rows (n, n_p) [SI, the table's order] of a parameter set, a list of them
    or an array; a parameter set of another family than ``family`` is an error."""
    family = family or ROTARY
    cls = family.params_type
    names = cls.names()
    sets = [params] if isinstance(params, ParamSet) else None
    if isinstance(params, (list, tuple)) and params and isinstance(params[0], ParamSet):
        sets = list(params)
    if sets is not None:
        for p in sets:
            if not isinstance(p, cls):
                raise ValueError(
                    f"a {family_of(p).name} parameter set given to a simulator of the "
                    f"{family.name} family (pass family=...)"
                )
        return np.array([p.to_vector() for p in sets])
    P = np.atleast_2d(np.asarray(params, dtype=float))
    if P.ndim != 2 or P.shape[1] != len(names):
        raise ValueError(
            f"params array must have shape (n, {len(names)}) (the {family.name} family's "
            f"table), got {P.shape}"
        )
    if not np.all(np.isfinite(P)):
        raise ValueError("params array has non-finite entries")
    return P


_param_matrix = param_matrix  # the name the sampled batch and older callers import


def initial_states(family: Family, P: np.ndarray, initial: float, x0=None):
    """``(X0 (n, n_x), origin (n,) or None, limits (n, 2) or None)`` of parameter rows ``P``.

    ``X0``: ``x0`` broadcast, or the family's rest state at its reference origin plus
    ``initial`` (the reference's initial value) for each row; ``origin`` None where every
    row's origin is 0 (the rotary servo); ``limits`` the position range of each row.
    """
    n = P.shape[0]
    n_x = family.n_states
    unique, index = np.unique(P, axis=0, return_inverse=True)
    index = index.ravel()
    cls, names = family.params_type, family.params_type.names()
    sets = [_param_set(cls, names, row) for row in unique]
    origins = np.array([float(family.reference_origin(p)) for p in sets])
    ranges = [family.limits(p).position for p in sets]
    limits = None
    if any(r is not None for r in ranges):
        limits = np.array([(-np.inf, np.inf) if r is None else r for r in ranges])[index]
    if x0 is None:
        rest = np.array(
            [
                family.rest_state(p, initial if o == 0.0 else o + initial)
                for p, o in zip(sets, origins, strict=True)
            ]
        )
        X0 = rest[index]
    else:
        X0 = np.broadcast_to(np.asarray(x0, dtype=float), (n, n_x))
    origin = origins[index]
    return X0, (None if np.all(origin == 0.0) else origin), limits


def _param_set(cls, names, row: np.ndarray) -> ParamSet:
    """The row as a table for the family's rest state, origin and limits (values are not
    re-validated, as the rows themselves are not)."""
    return unchecked(cls, dict(zip(names, row.tolist(), strict=True)))


def _success(y: np.ndarray, u: np.ndarray, limits) -> tuple[np.ndarray, np.ndarray | None]:
    """``(success, left_range)``: every sample finite and inside the position range."""
    finite = np.all(np.isfinite(y), axis=1) & np.all(np.isfinite(u), axis=1)
    if limits is None:
        return finite, None
    left = np.any((y < limits[:, :1]) | (y > limits[:, 1:]), axis=1)
    return finite & ~left, left


def convergence_table(
    params: ParamSet,
    kp: float,
    kd: float,
    reference: Reference,
    t_final: float,
    substeps: tuple[int, ...] = (1, 2, 5, 10, 20),
    dt: float = 1e-3,
    x0: np.ndarray | None = None,
) -> list[dict]:
    """Step-metric errors of the fixed-step scheme against the event-driven exact simulator.

    Returns one row per substep count: ``h_s``, the batch metrics, the exact
    metrics and their differences (rise time [s], overshoot and final error
    [% of the step]) and the largest position difference [position unit].
    """
    from ehopt.sim.closed_loop import simulate  # the reference solution, not used by the scheme

    family = family_of(params)
    if x0 is None:
        origin = float(family.reference_origin(params))
        start = reference.initial if origin == 0.0 else origin + reference.initial
        x0 = family.rest_state(params, start)
    exact = simulate(params, kp, kd, reference, t_final, dt=dt, x0=x0)
    me = exact.step_metrics()
    rows = []
    for m in substeps:
        sim = BatchSimulator(reference, t_final, dt=dt, substeps=m, family=family)
        res = sim.run(params, kp, kd, x0=x0)
        mb = res.step_metrics()
        row = {"substeps": m, "h_s": dt / m}
        for key in ("rise_time_s", "overshoot_pct", "final_error_pct"):
            row[key] = float(mb[key][0])
            row[f"exact_{key}"] = float(getattr(me, key))
            row[f"error_{key}"] = float(mb[key][0] - getattr(me, key))
        row["max_abs_theta_load_error_rad"] = float(
            np.max(np.abs(res.position[0] - exact.position))
        )
        rows.append(row)
    return rows
