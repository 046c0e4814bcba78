"""Batched fixed-step closed-loop simulation of the EXACT servo model in CasADi.

Many closed loops (parameter sets x gain pairs) at once: one CasADi step
function is folded over the substeps of a sample, accumulated over the
samples of the record (``mapaccum``) and mapped over the batch
(``Function.map(n, "thread", os.cpu_count())``), so a Monte-Carlo sweep runs
in compiled CasADi code on every core with no Python in the time loop.

The time-stepping scheme (step ``h``, controller held over a step):

- controller ``u_k = Ka*(Kp*e1 + Kd*e2)`` from the state at ``t_k``, hard
  saturation ``+-u_max`` and hard deadband ``beta`` (the exact nonlinearities);
- valve lag integrated exactly for the held drive:
  ``q+ = q e^{-h/tau} + (1 - e^{-h/tau}) Kx Vx``  (the stiff -1/tau = -435 rad/s pole);
- pressure and speed by backward Euler, the loaded flow ``Q = q+ F(p)``
  linearised at ``p_k`` (``F = ssqrt(1 - sign(q) p/Ps)``), which treats the
  stiff leakage pole ``-4 Kh Le / Vc ~ -7650 rad/s`` and the load-pressure
  feedback of ``F`` implicitly: unconditionally stable;
- Coulomb friction with stiction by the Moreau (maximal-dissipation)
  projection of the same implicit step: the speed is affine and decreasing in
  the friction torque ``lam``, ``omega+(lam)``; slip forward if
  ``omega+(Tc) > 0``, slip backward if ``omega+(-Tc) < 0``, else the motor is
  stuck, ``omega+ = 0`` exactly, and the friction torque needed to hold it,
  ``J omega_k/h + Vm p+ ``, lies within ``[-Tc, Tc]``. At rest
  (``omega_k = 0``) this is the drive-torque test ``|Vm p+| <= Tc`` of the
  event-driven simulator; the three cases are mutually exclusive, so every
  step has exactly one solution;
- ``theta+ = theta_k + h omega+`` (semi-implicit: stuck means theta is fixed).

The scheme is first order; the default substep ``h = dt/10 = 1e-4 s`` was
chosen by measuring rise time, overshoot and final error against the
event-driven exact simulator `ehopt.sim.closed_loop.simulate` (see
``tests/test_robust.py`` and ``convergence_table``).
"""

from __future__ import annotations

import math
import os
import shutil
import subprocess
import tempfile
import time
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path

import casadi as ca
import numpy as np

from ehopt.model import nonlinear as nl
from ehopt.model.params import Params
from ehopt.model.references import Reference
from ehopt.model.servo import controller_voltage, param_symbols
from ehopt.sim.metrics import step_metrics

__all__ = [
    "BatchResult",
    "plant_step_expr",
    "BatchSimulator",
    "STEP_METRIC_KEYS",
    "compile_function",
    "convergence_table",
    "step_function",
]

STEP_METRIC_KEYS = ("rise_time_s", "overshoot_pct", "final_error_pct", "settling_time_s", "iae")
_N_W = len(Params.names()) + 2  # parameters, kp, kd


def plant_step_expr(
    s: ca.SX, u: ca.SX, P: dict, h: float, trapezoidal_angle: bool = False
) -> ca.SX:
    """One step of the exact plant under the held amplifier voltage ``u`` [V] (see above).

    ``s = [theta, omega, p_load, q, t]`` (SI, time last); returns ``s_next``.
    ``trapezoidal_angle``: ``theta+ = theta + h (omega + omega+)/2`` instead of
    ``theta + h omega+`` (halves the scheme's error on overshoot; stuck is still exact).
    """
    theta, omega, p_load, q, t = (s[i] for i in range(5))
    vx = nl.deadband(nl.saturation(u, P["u_max"]), P["beta"])
    decay = ca.exp(-h / P["tau"])
    q1 = decay * q + (1 - decay) * P["Kx"] * vx
    # loaded flow Q = q1*F(p), linearised at p_k; dF/dp capped where F -> 0 (p -> Ps)
    arg = 1 - nl.sign(q1) * p_load / P["Ps"]
    root = ca.sqrt(ca.fmax(ca.fabs(arg), 1e-4))
    flow = q1 * nl.signed_sqrt(arg)
    dflow_dp = -ca.fabs(q1) / (2 * P["Ps"] * root)  # <= 0: extra damping
    c_h = 4 * P["Kh"] / P["Vc"]
    a = 1 + h * c_h * (P["Le"] - dflow_dp)
    p0 = (p_load + h * c_h * (flow - dflow_dp * p_load)) / a  # p+ = p0 - b*omega+
    b = h * c_h * P["Vm"] / a
    d = 1 + h * (P["B"] + P["Vm"] * b) / P["J"]
    free = omega + h / P["J"] * P["Vm"] * p0  # J*omega+ * d/h = J*free/h - lam

    def omega_for(lam):
        return (free - h / P["J"] * lam) / d

    w_fwd, w_bwd = omega_for(P["Tc"]), omega_for(-P["Tc"])
    omega1 = ca.if_else(w_fwd > 0, w_fwd, ca.if_else(w_bwd < 0, w_bwd, 0.0))
    p1 = p0 - b * omega1
    theta1 = theta + h * (0.5 * (omega + omega1) if trapezoidal_angle else omega1)
    return ca.vertcat(theta1, omega1, p1, q1, t + h)


def step_function(reference: Reference, h: float) -> ca.Function:
    """One time step of the exact closed loop (the controller evaluated at the step's start).

    Parameters
    ----------
    reference : load-angle reference (evaluated at the start of the step)
    h : step length [s]

    Returns
    -------
    CasADi Function ``step(s[5], w[18]) -> s_next[5]`` with
    ``s = [theta (rad), omega (rad/s), p_load (Pa), q (m^3/s), t (s)]`` and
    ``w = [params (16, SI, canonical order), kp, kd]``.
    """
    s = ca.SX.sym("s", 5)
    w = ca.SX.sym("w", _N_W)
    P = param_symbols(w[: _N_W - 2])
    kp, kd = w[_N_W - 2], w[_N_W - 1]
    u = controller_voltage(s, reference.expr(s[4]), kp, kd, P)
    s1 = plant_step_expr(s, u, P, h)
    return ca.Function("servo_step", [s, w], [s1], ["s", "w"], ["s_next"])


def c_compiler() -> str | None:
    """Path of the C compiler used by `compile_function` (``$CC``, cc or gcc), or None."""
    for name in (os.environ.get("CC"), "cc", "gcc"):
        if name and (path := shutil.which(name)):
            return path
    return None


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


@lru_cache(maxsize=16)
def _trajectory_function(
    reference: Reference, dt: float, n_samples: int, substeps: int, jit: bool
) -> ca.Function:
    """``traj(s0[5], w[18]) -> (theta_load[1, N+1], u_sat[1, N+1], s_final[5])``."""
    step = step_function(reference, dt / substeps)
    # Unroll the substeps of one sample into one SX expression: a CasADi call
    # costs ~1 us, more than the ~60 flops of a step, so calls per sample matter.
    s, w = ca.SX.sym("s", 5), ca.SX.sym("w", _N_W)
    s_k = s
    for _ in range(substeps):
        s_k = step(s_k, w)
    sample = ca.Function("servo_sample", [s, w], [s_k])
    if jit:
        sample = compile_function(sample)
    accum = sample.mapaccum("accum", n_samples)
    s0 = ca.MX.sym("s0", 5)
    w = ca.MX.sym("w", _N_W)
    states = ca.horzcat(s0, accum(s0, w))  # (5, N+1)
    xs = ca.SX.sym("x", 5)
    ws = ca.SX.sym("w", _N_W)
    P = param_symbols(ws[: _N_W - 2])
    u = controller_voltage(xs, reference.expr(xs[4]), ws[_N_W - 2], ws[_N_W - 1], P)
    out = ca.Function("out", [xs, ws], [xs[0] / P["n"], nl.saturation(u, P["u_max"])])
    theta_load, u_sat = out.map(n_samples + 1)(states, w)
    return ca.Function(
        "trajectory", [s0, w], [theta_load, u_sat, states[:, -1]], ["s0", "w"], ["y", "u", "sf"]
    )


@dataclass(frozen=True)
class BatchResult:
    """Closed-loop responses of a batch of ``n`` parameter/gain sets.

    Attributes
    ----------
    t : (N+1,) sample times [s]
    theta_load : (n, N+1) load angle [rad]
    u : (n, N+1) amplifier voltage after saturation [V]
    stuck_at_end : (n,) the motor is at rest (omega = 0 exactly) at the end
    success : (n,) every sample finite
    reference : the reference of the whole batch
    stats : wall time, simulations per second, threads, step size
    """

    t: np.ndarray
    theta_load: np.ndarray
    u: np.ndarray
    stuck_at_end: np.ndarray
    success: np.ndarray
    reference: Reference
    stats: dict = field(default_factory=dict)

    def step_metrics(self, **kwargs) -> dict[str, np.ndarray]:
        """Step metrics of every response: ``{key: (n,) array}`` for `STEP_METRIC_KEYS`.

        Undefined values (no rise, no settling) are NaN; ``rose`` and
        ``settled`` are boolean arrays. ``kwargs`` go to `ehopt.sim.metrics.step_metrics`.
        """
        ref = self.reference
        rows = [
            step_metrics(self.t, y, ref.target, y_start=ref.initial, t_step=ref.t_start, **kwargs)
            if ok
            else None
            for y, ok in zip(self.theta_load, self.success, strict=True)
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
    reference : load-angle reference shared by the batch
    t_final : end time [s], a multiple of ``dt``
    dt : output sample time [s]
    substeps : integration steps per sample (``h = dt/substeps``)
    threads : CasADi map threads (default ``os.cpu_count()``)
    jit : compile the sample function to C (about 3x faster); None (default):
        whenever a C compiler is found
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
    ):
        if not (math.isfinite(dt) and dt > 0):
            raise ValueError(f"dt = {dt} s must be positive and finite")
        n = round(t_final / dt)
        if not math.isfinite(t_final) or n < 1 or abs(n * dt - t_final) > 1e-9 * t_final:
            raise ValueError(f"t_final = {t_final} s must be a positive multiple of dt = {dt} s")
        if isinstance(substeps, bool) or not isinstance(substeps, int) or substeps < 1:
            raise ValueError(f"substeps = {substeps!r} must be an integer >= 1")
        self.reference = reference
        self.t_final, self.dt, self.substeps = float(t_final), float(dt), substeps
        self.n_samples = n
        self.threads = threads or os.cpu_count() or 1
        self.jit = c_compiler() is not None if jit is None else bool(jit)
        self._traj = _trajectory_function(reference, self.dt, n, substeps, self.jit)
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
        params: Params | np.ndarray | list,
        kp: float | np.ndarray,
        kd: float | np.ndarray,
        x0: np.ndarray | None = None,
    ) -> BatchResult:
        """Simulate every parameter set / gain pair of the batch.

        Parameters
        ----------
        params : a `Params`, a list of `Params`, or an array (n, 16) of SI
            values in `Params.names()` order (values are not re-validated)
        kp, kd : scalars or (n,) gains; broadcast against the parameter sets
        x0 : (4,) or (n, 4) initial states [theta, omega, p_load, q], SI
            (default: at rest at the reference's initial angle)

        Returns
        -------
        BatchResult
        """
        P = _param_matrix(params)
        kp = np.asarray(kp, dtype=float)
        kd = np.asarray(kd, dtype=float)
        n = max(P.shape[0], kp.size, kd.size)
        P = np.broadcast_to(P, (n, P.shape[1]))
        kp, kd = np.broadcast_to(kp.ravel(), (n,)), np.broadcast_to(kd.ravel(), (n,))
        if not (np.all(np.isfinite(kp)) and np.all(np.isfinite(kd))):
            raise ValueError("kp, kd must be finite")
        if np.any(kp < 0) or np.any(kd < 0):
            raise ValueError("kp, kd must be >= 0")
        if x0 is None:
            X0 = np.zeros((n, 4))
            X0[:, 0] = self.reference.initial * P[:, 12]  # theta = n * theta_load
        else:
            X0 = np.broadcast_to(np.asarray(x0, dtype=float), (n, 4))
        S0 = np.column_stack([X0, np.zeros(n)]).T  # (5, n)
        W = np.column_stack([P, kp, kd]).T  # (18, n)
        wall = time.perf_counter()
        y, u, sf = self._map(n)(S0, W)
        wall = time.perf_counter() - wall
        y = np.asarray(y).reshape(n, self.n_samples + 1)
        u = np.asarray(u).reshape(n, self.n_samples + 1)
        sf = np.asarray(sf)
        success = np.all(np.isfinite(y), axis=1) & np.all(np.isfinite(u), axis=1)
        stats = {
            "simulator": "fixed-step semi-implicit Euler, Moreau stick/slip projection",
            "n": n,
            "dt_s": self.dt,
            "substeps": self.substeps,
            "h_s": self.dt / self.substeps,
            "threads": min(self.threads, n),
            "jit": self.jit,
            "wall_time_s": wall,
            "simulations_per_s": n / wall if wall > 0 else math.inf,
        }
        return BatchResult(self.t, y, u, sf[1] == 0, success, self.reference, stats)


def _param_matrix(params) -> np.ndarray:
    if isinstance(params, Params):
        return params.to_vector()[None, :]
    if isinstance(params, (list, tuple)) and params and isinstance(params[0], Params):
        return np.array([p.to_vector() for p in params])
    P = np.atleast_2d(np.asarray(params, dtype=float))
    if P.ndim != 2 or P.shape[1] != len(Params.names()):
        raise ValueError(f"params array must have shape (n, {len(Params.names())}), got {P.shape}")
    if not np.all(np.isfinite(P)):
        raise ValueError("params array has non-finite entries")
    return P


def convergence_table(
    params: Params,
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
    [% of the step]) and the largest load-angle difference [rad].
    """
    from ehopt.sim.closed_loop import simulate  # the reference solution, not used by the scheme

    if x0 is None:
        x0 = np.array([reference.initial * params.n, 0.0, 0.0, 0.0])
    exact = simulate(params, kp, kd, reference, t_final, dt=dt, x0=x0)
    me = exact.step_metrics()
    rows = []
    for m in substeps:
        res = BatchSimulator(reference, t_final, dt=dt, substeps=m).run(params, kp, kd, x0=x0)
        mb = res.step_metrics()
        row = {"substeps": m, "h_s": dt / m}
        for key in ("rise_time_s", "overshoot_pct", "final_error_pct"):
            row[key] = float(mb[key][0])
            row[f"exact_{key}"] = float(getattr(me, key))
            row[f"error_{key}"] = float(mb[key][0] - getattr(me, key))
        row["max_abs_theta_load_error_rad"] = float(
            np.max(np.abs(res.theta_load[0] - exact.theta_load))
        )
        rows.append(row)
    return rows
