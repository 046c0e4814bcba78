"""Closed-loop parameter identification from measured step / sine responses.

Chosen parameters (e.g. ``Le, Tc, B, beta, Kh, tau``) are estimated by a
CasADi NLP: the closed loop (the paper's controller, known gains) on the
SMOOTH model (`ehopt.model.servo.servo_model` with `Smoothing` widths, the Coulomb
sign taken as ``erf(omega/w)``: see `_sample_function`), discretised by
multiple shooting (one node every ``interval`` samples, L-stable linearly
implicit ROS2 substeps in scaled states for the stiff leakage pole and the
steep friction slope, the reference linearly interpolated between samples),
weighted least squares on the measured load angle (and the amplifier voltage
``u`` when measured, each channel weighted by its model-free noise estimate),
parameters scaled to O(1) and bounded by physics, solved by IPOPT with the
constrained Gauss-Newton Hessian ``J^T J``.

Uncertainty: at the solution the residual Jacobian ``J`` (whitened by the
noise levels re-estimated from the residuals) and the continuity-constraint
Jacobian ``G`` give the covariance of the unknowns as ``Z (Z^T J^T J Z)^-1
Z^T``, ``Z`` a basis of the null space of ``G`` (the Fisher information
reduced to the directions the constraints leave free); 95 % confidence
intervals follow. A parameter is flagged *not identifiable from these data*
(Python `IdentifiabilityWarning` and ``identifiable = False``) when its
interval is wider than half its value, when it is almost perfectly
correlated with another (|r| > 0.98), or when the reduced Fisher information
is nearly singular along it; strongly correlated residuals (lag-1
autocorrelation > 0.5) are flagged as model mismatch.

Model mismatch: the data come from a plant with true stiction and hard
corners, the fit uses smooth ones; `DEFAULT_SMOOTHING` keeps the resulting
bias below the confidence intervals for records without long stalls (fast
step, slow sine: ``tests/test_identify.py``, ``studies/identify.py``). While
the exact motor sticks, the smooth one creeps; over a long stall this biases
Tc and B beyond their (then very narrow) intervals: trim stalled tails or
read the intervals as lower bounds there.
"""

from __future__ import annotations

import math
import time
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field
from functools import lru_cache

import casadi as ca
import numpy as np

from ehopt.model import nonlinear as nl
from ehopt.model.params import PHYSICAL_BOUNDS, Params
from ehopt.model.servo import STATE_SCALE, Smoothing, controller_voltage, param_symbols, servo_model
from ehopt.progress import Progress
from ehopt.sim.data import Measurement
from ehopt.uq.identifiability import (
    MISMATCH_LAG1,
    dense,
    identifiability,
    lag1_autocorrelation,
    reduced_covariance,
)

__all__ = [
    "DEFAULT_SMOOTHING",
    "Experiment",
    "IdentifiabilityWarning",
    "IdentificationError",
    "IdentificationResult",
    "PHYSICAL_BOUNDS",
    "identify",
]

# Narrow corners (saturation, deadband, flow sign, pressure root); for the
# Coulomb sign, erf(omega/w) (see `_sample_function`) with w = 2e-3 rad/s: the
# smooth model creeps while the exact one sticks, and at this width the
# load-angle mismatch after a stalled step is ~5e-5 rad rms (measured), a
# tenth of a 12-bit sensor's noise; the friction slope ~1.1 Tc/(w J) ~ 4e4 1/s
# is why the integrator is implicit.
DEFAULT_SMOOTHING = Smoothing(voltage=1e-3, flow=1e-7, pressure_ratio=1e-3, speed=2e-3)

# Scale for parameters whose nominal value is 0 (decision variable = value / scale).
_TYPICAL = {"beta": 0.01, "Tc": 0.2, "B": 3e-3, "Le": 3e-11}


class IdentificationError(ValueError):
    """Bad identification input (parameter names, gains, options); names the field."""


class IdentifiabilityWarning(UserWarning):
    """A parameter is not identifiable from the data given."""


@dataclass(frozen=True)
class Experiment:
    """A measured closed-loop record and the controller gains it was taken with."""

    data: Measurement
    kp: float
    kd: float
    name: str = ""


@dataclass(frozen=True)
class IdentificationResult:
    """Estimated parameters with confidence intervals and identifiability flags.

    Attributes
    ----------
    names : estimated parameters, in the order of all per-parameter arrays
    estimate, initial : values [SI]
    std : standard deviations [SI] (from the reduced Gauss-Newton covariance)
    ci95 : (k, 2) 95 % confidence intervals [SI]
    relative_ci : 95 % half-width / |estimate| (scale used where the estimate is ~0)
    correlation : (k, k) parameter correlation matrix
    fim_eigenvalues : eigenvalues of the reduced Fisher information in scaled parameters
    identifiable : (k,) per-parameter flag; ``all_identifiable`` their conjunction
    issues : human-readable reasons for every flag (also issued as warnings)
    at_bound : (k,) estimate on a physical bound (the interval is then unreliable)
    noise_std : estimated noise standard deviation per channel (rad, V)
    params : the nominal parameters with the estimates substituted
    fits : per experiment, model load angle (and voltage) at the samples
    success, status : solver outcome (IPOPT return status)
    stats : iterations, wall time, problem size, smoothing
    """

    names: tuple[str, ...]
    estimate: np.ndarray
    initial: np.ndarray
    std: np.ndarray
    ci95: np.ndarray
    relative_ci: np.ndarray
    correlation: np.ndarray
    fim_eigenvalues: np.ndarray
    identifiable: np.ndarray
    issues: tuple[str, ...]
    at_bound: np.ndarray
    noise_std: dict[str, float]
    params: Params
    fits: tuple[dict, ...]
    success: bool
    status: str
    stats: dict = field(default_factory=dict)

    @property
    def all_identifiable(self) -> bool:
        return bool(np.all(self.identifiable))

    def value(self, name: str) -> float:
        return float(self.estimate[self.names.index(name)])

    def interval(self, name: str) -> tuple[float, float]:
        lo, hi = self.ci95[self.names.index(name)]
        return float(lo), float(hi)

    def table(self) -> list[dict]:
        """One row per parameter (JSON-able)."""
        return [
            {
                "name": n,
                "unit": Params.unit(n),
                "initial": float(self.initial[i]),
                "estimate": float(self.estimate[i]),
                "std": float(self.std[i]),
                "ci95_low": float(self.ci95[i, 0]),
                "ci95_high": float(self.ci95[i, 1]),
                "relative_ci95": float(self.relative_ci[i]),
                "identifiable": bool(self.identifiable[i]),
                "at_bound": bool(self.at_bound[i]),
            }
            for i, n in enumerate(self.names)
        ]

    def to_dict(self) -> dict:
        return {
            "success": self.success,
            "status": self.status,
            "parameters": self.table(),
            "correlation": self.correlation.tolist(),
            "fim_eigenvalues": self.fim_eigenvalues.tolist(),
            "all_identifiable": self.all_identifiable,
            "issues": list(self.issues),
            "noise_std": self.noise_std,
            "stats": self.stats,
        }


# ----------------------------------------------------------------------------- model pieces


@lru_cache(maxsize=16)
def _sample_function(smoothing: Smoothing, substeps: int, method: str = "ros2") -> ca.Function:
    """``adv(z[4], w[18], r0, r1, dt) -> z_next``: one sample interval in scaled states."""
    model = servo_model("flow", smoothing)
    P = param_symbols(model.p)
    kp, kd = ca.SX.sym("kp"), ca.SX.sym("kd")
    r = ca.SX.sym("r")
    u_cmd = controller_voltage(model.x, r, kp, kd, P)
    xdot = ca.substitute(model.xdot, ca.vertcat(model.u, model.t_load), ca.vertcat(u_cmd, 0))
    omega, wv = model.x[1], smoothing.speed
    # Replace the model's algebraic smooth sign x/sqrt(x^2 + w^2) of the Coulomb
    # torque by erf(x/w): same steepness at rest, but a motor held below
    # breakaway (drive torque r*Tc) creeps at w*erfinv(r) instead of
    # w*r/sqrt(1 - r^2): ~2w instead of 7-22w for r = 0.99-0.999, which is
    # what biases fits of exact (truly sticking) data.
    xdot[1] += P["Tc"] * (nl.sign_smooth(omega, wv) - ca.erf(omega / wv)) / P["J"]
    scale = STATE_SCALE["flow"]
    f = ca.Function("f", [model.x, r, model.p, kp, kd], [xdot])
    z = ca.SX.sym("z", 4)
    w = ca.vertcat(model.p, kp, kd)
    r0, r1, dt = ca.SX.sym("r0"), ca.SX.sym("r1"), ca.SX.sym("dt")
    h = dt / substeps

    def rhs(zz, s):  # s in [0, 1]: position in the sample interval (reference FOH)
        return f(zz * scale, r0 + (r1 - r0) * s, model.p, kp, kd) / scale

    zk = z
    if method == "rk4":
        for i in range(substeps):
            s0 = i / substeps
            k1 = rhs(zk, s0)
            k2 = rhs(zk + h / 2 * k1, s0 + 0.5 / substeps)
            k3 = rhs(zk + h / 2 * k2, s0 + 0.5 / substeps)
            k4 = rhs(zk + h * k3, s0 + 1.0 / substeps)
            zk = zk + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    else:
        # ROS2 (Verwer et al. 1999): two-stage L-stable linearly implicit
        # Rosenbrock-W method, 2nd order; the 4x4 Jacobian solve handles the
        # stiff leakage pole and the steep smooth-friction slope Tc/(w J).
        gamma = 1 + 1 / math.sqrt(2)
        zs, ss = ca.SX.sym("zs", 4), ca.SX.sym("ss")
        args = [r0, r1, model.p, kp, kd]
        jac_fn = ca.Function("rhs_jacobian", [zs, ss, *args], [ca.jacobian(rhs(zs, ss), zs)])

        def jac(zz, s):
            return jac_fn(zz, s, *args)

        for i in range(substeps):
            s0 = i / substeps
            M = ca.SX.eye(4) - gamma * h * jac(zk, s0)
            k1 = ca.solve(M, rhs(zk, s0))
            k2 = ca.solve(M, rhs(zk + h * k1, s0 + 1.0 / substeps) - 2 * k1)
            zk = zk + h * (1.5 * k1 + 0.5 * k2)
    return ca.Function("adv", [z, w, r0, r1, dt], [zk])


@lru_cache(maxsize=16)
def _output_function(smoothing: Smoothing) -> ca.Function:
    """``out(z[4], w[18], r) -> [theta_load, u_sat]`` from scaled states."""
    z, w, r = ca.SX.sym("z", 4), ca.SX.sym("w", 18), ca.SX.sym("r")
    P = param_symbols(w[:16])
    x = z * STATE_SCALE["flow"]
    u = controller_voltage(x, r, w[16], w[17], P)
    return ca.Function(
        "out",
        [z, w, r],
        [ca.vertcat(x[0] / P["n"], nl.saturation_smooth(u, P["u_max"], smoothing.voltage))],
    )


@lru_cache(maxsize=64)
def _interval_function(smoothing: Smoothing, substeps: int, k: int) -> ca.Function:
    """``run(z0, w, R0[1,k], R1[1,k], DT[1,k]) -> Z[4, k]``: states after each of k samples."""
    adv = _sample_function(smoothing, substeps)
    acc = adv.mapaccum("acc", k)
    z0, w = ca.MX.sym("z0", 4), ca.MX.sym("w", 18)
    R0, R1, DT = ca.MX.sym("R0", 1, k), ca.MX.sym("R1", 1, k), ca.MX.sym("DT", 1, k)
    run = ca.Function("run", [z0, w, R0, R1, DT], [acc(z0, ca.repmat(w, 1, k), R0, R1, DT)])
    return run.expand()  # SX: several times faster to evaluate and differentiate


# ----------------------------------------------------------------------------- validation


def _check_inputs(experiments, nominal: Params, estimate: Sequence[str]) -> tuple[str, ...]:
    names = tuple(estimate)
    if not names:
        raise IdentificationError("estimate: name at least one parameter to identify")
    for name in names:
        if name not in Params.names():
            raise IdentificationError(
                f"estimate: unknown parameter {name!r}; known: {', '.join(Params.names())}"
            )
        if name in ("Ka", "Kt", "Ks", "n", "u_max"):
            raise IdentificationError(
                f"estimate: {name} is an electronics or geometry constant of the controller "
                "loop, known from the set-up, not identifiable from closed-loop data"
            )
    dups = sorted({n for n in names if names.count(n) > 1})
    if dups:
        raise IdentificationError(f"estimate: parameter(s) {dups} named twice")
    if not experiments:
        raise IdentificationError("no experiment given")
    for i, e in enumerate(experiments):
        for g in ("kp", "kd"):
            v = getattr(e, g)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise IdentificationError(f"experiment {i}: {g} = {v!r} is not a finite number")
            if v < 0:
                raise IdentificationError(f"experiment {i}: {g} = {v} must be >= 0")
    return names


def _bounds(name: str, nominal: Params) -> tuple[float, float]:
    lo, hi = PHYSICAL_BOUNDS.get(name, (None, None))
    value = getattr(nominal, name)
    if lo is None:  # geometry/valve constants: within a factor 10, sign kept
        lo, hi = sorted((value / 10, value * 10))
    if name == "Tc":
        hi = min(hi, nominal.Vm * nominal.Ps)
    if name == "beta":
        hi = min(hi, 0.9 * nominal.u_max)
    return lo, hi


def _scale(name: str, nominal: Params) -> float:
    value = abs(getattr(nominal, name))
    return value if value > 0 else _TYPICAL.get(name, 1.0)


# ----------------------------------------------------------------------------- the NLP


def identify(
    experiments: Experiment | Sequence[Experiment],
    nominal: Params,
    estimate: Sequence[str] = ("Le", "Tc", "B"),
    *,
    initial: dict[str, float] | None = None,
    smoothing: Smoothing = DEFAULT_SMOOTHING,
    interval: int = 20,
    substeps: int = 8,
    use_u: bool = True,
    max_iter: int = 200,
    tol: float = 1e-8,
    warn: bool = True,
    verbose: bool = False,
    progress: Progress | None = None,
) -> IdentificationResult:
    """Estimate parameters from closed-loop records by multiple-shooting least squares.

    Parameters
    ----------
    experiments : one or more `Experiment` (record + gains kp, kd); all share
        the parameters, each starts at rest at an estimated load angle
    nominal : known parameters; the estimated ones start from here (or ``initial``)
    estimate : names of the parameters to estimate
    initial : starting values [SI] for some estimated parameters
    smoothing : widths of the smooth model used in the fit
    interval : samples per shooting interval
    substeps : ROS2 steps per sample
    use_u : fit the measured amplifier voltage too, when the record has ``u``
    max_iter, tol : IPOPT limits
    warn : issue `IdentifiabilityWarning` for each identifiability issue
    verbose : print the IPOPT iterations
    progress : a line per IPOPT iteration (default: none)

    Returns
    -------
    IdentificationResult (``success`` False with the IPOPT status if it failed)

    Raises
    ------
    IdentificationError for bad names, gains, starting values or options.
    """
    if isinstance(experiments, Experiment):
        experiments = [experiments]
    experiments = list(experiments)
    names = _check_inputs(experiments, nominal, estimate)
    for opt, v, least in (("interval", interval, 1), ("substeps", substeps, 1)):
        if isinstance(v, bool) or not isinstance(v, int) or v < least:
            raise IdentificationError(f"{opt} = {v!r} must be an integer >= {least}")
    initial = dict(initial or {})
    unknown = sorted(set(initial) - set(names))
    if unknown:
        raise IdentificationError(f"initial: {unknown} are not among the estimated {list(names)}")
    wall = time.perf_counter()
    idx = [Params.names().index(n) for n in names]
    scales = np.array([_scale(n, nominal) for n in names])
    bounds = np.array([_bounds(n, nominal) for n in names])
    start = np.array([initial.get(n, getattr(nominal, n)) for n in names], dtype=float)
    for n, v, (lo, hi) in zip(names, start, bounds, strict=True):
        if not (math.isfinite(v) and lo <= v <= hi):
            raise IdentificationError(
                f"initial {n} = {v:g} {Params.unit(n)} outside the physical range [{lo:g}, {hi:g}]"
            )
    out_fn = _output_function(smoothing)
    theta = ca.MX.sym("theta", len(names))  # scaled parameters
    pvec = ca.MX(ca.DM(nominal.to_vector()))
    for j, i in enumerate(idx):
        pvec[i] = theta[j] * scales[j]

    # Noise level per channel: model-free first guess; refined from residuals below.
    sig0 = {"theta_load": [], "u": []}
    for e in experiments:
        sig0["theta_load"].append(max(e.data.noise_estimate("theta_load"), 1e-7))
        if use_u and e.data.u is not None:
            sig0["u"].append(max(e.data.noise_estimate("u"), 1e-6))
    sigma = {k: float(np.sqrt(np.mean(np.square(v)))) for k, v in sig0.items() if v}

    V_parts, lbv, ubv, v0 = [theta], list(bounds[:, 0] / scales), list(bounds[:, 1] / scales), []
    v0 += list(start / scales)
    g_parts, res_parts, chan_parts, fit_builders = [], [], [], []
    w_num = np.concatenate([nominal.to_vector(), [0.0, 0.0]])
    w_num[idx] = start
    n_nodes_total = 0
    for e in experiments:
        d = e.data
        w = ca.vertcat(pvec, e.kp, e.kd)
        w_e = w_num.copy()
        w_e[16:] = [e.kp, e.kd]
        n = d.n
        cuts = list(range(0, n - 1, interval)) + [n - 1]
        m = len(cuts) - 1
        th0 = ca.MX.sym("th0")  # initial motor angle (scaled by 1 rad)
        Z = ca.MX.sym("Z", 4, m - 1) if m > 1 else ca.MX(4, 0)
        z_init = ca.vertcat(th0, 0, 0, 0)
        V_parts += [th0, ca.vec(Z)]
        th_start = float(d.theta_load[0] * nominal.n)
        lbv += [th_start - 10.0]
        ubv += [th_start + 10.0]
        v0 += [th_start]
        # consistent initial guess: simulate the discretised model from rest
        znum = np.array([th_start, 0, 0, 0])
        guesses = []
        preds, ys = [], []
        for j in range(m):
            a, b = cuts[j], cuts[j + 1]
            k = b - a
            run = _interval_function(smoothing, substeps, k)
            r0, r1 = d.ref[a:b][None, :], d.ref[a + 1 : b + 1][None, :]
            dts = np.diff(d.t[a : b + 1])[None, :]
            z_node = z_init if j == 0 else Z[:, j - 1]
            Zk = run(z_node, w, r0, r1, dts)
            zz = np.asarray(run(znum, w_e, r0, r1, dts))
            if j < m - 1:
                g_parts.append(Zk[:, -1] - Z[:, j])
                guesses.append(zz[:, -1])
            znum = zz[:, -1]
            states = ca.horzcat(z_node, Zk[:, :-1]) if j < m - 1 else ca.horzcat(z_node, Zk)
            cols = np.arange(a, b) if j < m - 1 else np.arange(a, b + 1)
            preds.append(
                out_fn.map(len(cols))(states, ca.repmat(w, 1, len(cols)), d.ref[cols][None, :])
            )
            ys.append(cols)
        for gz in guesses:
            v0 += list(gz)
        lim = np.array([1e3, 50.0, 3 * nominal.Ps / 1e6, 30.0])  # generous state box (scaled)
        lbv += list(np.tile(-lim, m - 1))
        ubv += list(np.tile(lim, m - 1))
        Y = ca.horzcat(*preds)  # (2, n)
        cols = np.concatenate(ys)
        res_parts.append((Y[0, :] - d.theta_load[cols][None, :]).T)
        chan_parts.append(("theta_load", n))
        if "u" in sigma and d.u is not None:
            res_parts.append((Y[1, :] - d.u[cols][None, :]).T)
            chan_parts.append(("u", n))
        fit_builders.append(Y)
        n_nodes_total += m
    V = ca.vertcat(*V_parts)
    G = ca.vertcat(*g_parts) if g_parts else ca.MX(0, 1)
    R = ca.vertcat(*res_parts)  # unweighted residuals
    wvec = ca.MX.sym("wts", R.numel())  # weights 1/sigma per residual (NLP parameter)
    Rw = R * wvec
    J = ca.jacobian(Rw, V)
    lam_f = ca.MX.sym("lam_f")
    hess = ca.Function(
        "nlp_hess_l",
        {"x": V, "p": wvec, "lam_f": lam_f, "hess_gamma_x_x": lam_f * ca.triu(J.T @ J)},
        ["x", "p", "lam_f", "lam_g"],
        ["hess_gamma_x_x"],
    )
    nlp = {"x": V, "p": wvec, "f": 0.5 * ca.sumsqr(Rw), "g": G}
    opts = {
        "hess_lag": hess,
        "ipopt.print_level": 5 if verbose else 0,
        "print_time": False,
        "ipopt.max_iter": max_iter,
        "ipopt.tol": tol,
        "ipopt.sb": "yes",
    }
    callback = (progress or Progress.off()).ipopt_callback(
        f"fit of {', '.join(names)}", V.numel(), G.numel(), R.numel(), every=1
    )
    if callback is not None:
        opts["iteration_callback"] = callback
    solver = ca.nlpsol("identify", "ipopt", nlp, opts)
    aux = ca.Function("aux", [V, wvec], [R, J, ca.jacobian(G, V), ca.horzcat(*fit_builders)])

    def weights(sig: dict) -> np.ndarray:
        return np.concatenate([np.full(nn, 1 / sig[c]) for c, nn in chan_parts])

    # The model-free noise levels set the relative channel weights of the fit;
    # the covariance below uses the levels re-estimated from the residuals.
    sol = solver(x0=np.array(v0, dtype=float), p=weights(sigma), lbx=lbv, ubx=ubv, lbg=0, ubg=0)
    st = solver.stats()
    iterations = int(st.get("iter_count", 0))
    success = bool(st["success"])
    status = str(st["return_status"])
    x_opt = np.asarray(sol["x"]).ravel()
    r = np.asarray(aux(x_opt, weights(sigma))[0]).ravel()
    dof_factor = len(r) / max(len(r) - len(names) - len(experiments), 1)
    by_channel: dict[str, list[np.ndarray]] = {}
    pos = 0
    for c, nn in chan_parts:
        by_channel.setdefault(c, []).append(r[pos : pos + nn])
        pos += nn
    sigma = {
        c: float(np.sqrt(np.mean(np.concatenate(v) ** 2) * dof_factor))
        for c, v in by_channel.items()
    }
    # lag-1 autocorrelation of the residuals: white noise gives ~0 (+-2/sqrt(N));
    # a model that cannot follow the data leaves slow, correlated residuals.
    lag1 = {c: float(np.mean([lag1_autocorrelation(x) for x in v])) for c, v in by_channel.items()}
    wts = weights(sigma)
    r, Jn, Gn, fitvals = (np.asarray(v) for v in aux(x_opt, wts))
    Jn, Gn = dense(Jn), dense(Gn)
    n_v = len(x_opt)
    k = len(names)
    A, singular = reduced_covariance(Jn, Gn, k)
    A = 0.5 * (A + A.T)
    est = x_opt[:k] * scales
    cov = A * np.outer(scales, scales)  # SI
    std = np.sqrt(np.clip(np.diag(cov), 0, None)) if not singular else np.full(k, np.inf)
    ci = np.column_stack([est - 1.96 * std, est + 1.96 * std])
    denom = np.maximum(np.abs(est), 1e-3 * scales)
    rel = 1.96 * std / denom
    with np.errstate(invalid="ignore", divide="ignore"):
        corr = A / np.sqrt(np.outer(np.diag(A), np.diag(A)))
    eig = np.full(k, 0.0) if singular else np.linalg.eigvalsh(np.linalg.inv(A))
    at_bound = (np.abs(est - bounds[:, 0]) <= 1e-6 * scales) | (
        np.abs(est - bounds[:, 1]) <= 1e-6 * scales
    )
    ident, issues = identifiability(names, est, rel, corr, A, singular, at_bound)
    n_min = min(e.data.n for e in experiments)
    mismatch = {c: v for c, v in lag1.items() if v > MISMATCH_LAG1}
    for c, v in mismatch.items():
        issues.append(
            f"residuals of {c} are correlated (lag-1 autocorrelation {v:.2f}, white noise "
            f"gives 0 +- {2 / math.sqrt(n_min):.2f}): the model does not follow these data "
            "to within the noise, so the confidence intervals understate the error"
        )
    if not success:
        issues.insert(0, f"the solver did not converge ({status}): the estimates are not valid")
    if warn:
        for msg in issues:
            warnings.warn(msg, IdentifiabilityWarning, stacklevel=2)
    fitted = nominal.with_(**dict(zip(names, est.tolist(), strict=True))) if success else nominal
    fits, col = [], 0
    for e in experiments:
        fits.append(
            {
                "name": e.name,
                "t": e.data.t,
                "theta_load": fitvals[0, col : col + e.data.n],
                "u": fitvals[1, col : col + e.data.n],
            }
        )
        col += e.data.n
    stats = {
        "solver": "ipopt, constrained Gauss-Newton Hessian, multiple shooting",
        "iterations": iterations,
        "variables": n_v,
        "constraints": int(Gn.shape[0]),
        "residuals": len(r),
        "shooting_intervals": n_nodes_total,
        "interval_samples": interval,
        "integrator": f"ROS2 (L-stable Rosenbrock-W), {substeps} steps per sample",
        "smoothing": vars(smoothing),
        "objective_chi2": float(np.sum((r * wts) ** 2)),
        "residual_lag1_autocorrelation": lag1,
        "wall_time_s": time.perf_counter() - wall,
    }
    return IdentificationResult(
        names=names,
        estimate=est,
        initial=start,
        std=std,
        ci95=ci,
        relative_ci=rel,
        correlation=corr,
        fim_eigenvalues=eig,
        identifiable=ident,
        issues=tuple(issues),
        at_bound=at_bound,
        noise_std=sigma,
        params=fitted,
        fits=tuple(fits),
        success=success,
        status=status,
        stats=stats,
    )
