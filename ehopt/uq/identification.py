"""Closed-loop parameter identification from measured step / sine responses, any family.

Chosen parameters (rotary: ``Le, Tc, B, beta, Kh, tau``; cylinder: ``Fc, B, Ci, Kh``, ...)
are estimated by a CasADi NLP: the closed loop (the paper's controller in the family's
units, known gains) on the family's SMOOTH model (`ehopt.uq.fit_model`: the widths of
`IdentificationSpec.smoothing`, the Coulomb sign taken as ``erf(speed/w)``), discretised
by multiple shooting (one node every ``interval`` samples, L-stable linearly implicit
ROS2 substeps in scaled states for the stiff leakage pole and the steep friction slope,
the reference linearly interpolated between samples), weighted least squares on the
measured load position (and the amplifier voltage ``u``, and the family's measured
states such as the cylinder's chamber pressures, when the record has them; each channel
weighted by its model-free noise estimate), parameters scaled to O(1) and bounded by
physics (the table's ``PHYSICAL_BOUNDS`` and the family's caps), solved by IPOPT with
the constrained Gauss-Newton Hessian ``J^T J``. Each record starts at rest (the
family's rest state) at an estimated position.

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
corners, the fit uses smooth ones; the family's identification smoothing keeps
the resulting bias below the confidence intervals for records without long
stalls (rotary: fast step, slow sine, ``tests/test_identify.py``,
``studies/identify.py``; cylinder: ``tests/test_identify_cylinder.py`` on a record of
an independent scipy simulation). While the exact contact sticks, the smooth one
creeps; over a long stall this biases the friction beyond its (then very narrow)
interval: trim stalled tails or read the intervals as lower bounds there.
"""

from __future__ import annotations

import math
import time
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field

import casadi as ca
import numpy as np

from ehopt.model.families import ROTARY
from ehopt.model.family import Family, Smoothing
from ehopt.model.paramset import ParamSet
from ehopt.model.presets import family_of
from ehopt.progress import Progress
from ehopt.sim.data import Measurement
from ehopt.uq.fit_check import BIAS_LIMIT, Layout, integration_bias
from ehopt.uq.fit_model import channels, interval_function, output_function, state_box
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
    "fit_smoothing",
    "identify",
]


def fit_smoothing(family: Family) -> Smoothing:
    """The smoothing widths a fit of ``family`` uses by default (its identification's)."""
    return family.identification.smoothing or family.default_smoothing


# The rotary servo's widths (see `ehopt.model.families.rotary`), for its study and callers.
DEFAULT_SMOOTHING = fit_smoothing(ROTARY)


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
    noise_std : estimated noise standard deviation per channel [the channel's SI unit]
    params : the nominal parameters with the estimates substituted
    fits : per experiment, the model's channels (position, voltage, measured states) at
        the samples, by name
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
    params: ParamSet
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
                "unit": type(self.params).unit(n),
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


# ----------------------------------------------------------------------------- validation


def _check_inputs(experiments, nominal: ParamSet, estimate: Sequence[str]) -> tuple[str, ...]:
    family = family_of(nominal)
    table = type(nominal).names()
    names = tuple(estimate)
    if not names:
        raise IdentificationError("estimate: name at least one parameter to identify")
    for name in names:
        if name not in table:
            raise IdentificationError(
                f"estimate: unknown parameter {name!r} of the {family.name} family; "
                f"known: {', '.join(table)}"
            )
        if name in family.identification.known:
            raise IdentificationError(
                f"estimate: {name} is an electronics or geometry constant of the controller "
                "loop, known from the set-up, not identifiable from closed-loop data"
            )
    dups = sorted({n for n in names if names.count(n) > 1})
    if dups:
        raise IdentificationError(f"estimate: parameter(s) {dups} named twice")
    if not experiments:
        raise IdentificationError("no experiment given")
    pos = family.position.quantity.name
    for i, e in enumerate(experiments):
        for g in ("kp", "kd"):
            v = getattr(e, g)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise IdentificationError(f"experiment {i}: {g} = {v!r} is not a finite number")
            if v < 0:
                raise IdentificationError(f"experiment {i}: {g} = {v} must be >= 0")
        if e.data.position_name != pos:
            raise IdentificationError(
                f"experiment {i}: the record measures {e.data.position_name!r}, the "
                f"{family.name} family's position is {pos!r} (load it with family={family.name})"
            )
    return names


def _bounds(name: str, nominal: ParamSet) -> tuple[float, float]:
    lo, hi = type(nominal).PHYSICAL_BOUNDS.get(name, (None, None))
    value = getattr(nominal, name)
    if lo is None:  # geometry/valve constants: within a factor 10, sign kept
        lo, hi = sorted((value / 10, value * 10))
    cap = family_of(nominal).identification.upper(nominal).get(name)
    if cap is not None:
        hi = min(hi, cap)
    return lo, hi


def _scale(name: str, nominal: ParamSet) -> float:
    value = abs(getattr(nominal, name))
    return value if value > 0 else dict(family_of(nominal).identification.typical).get(name, 1.0)


# ----------------------------------------------------------------------------- the NLP


def identify(
    experiments: Experiment | Sequence[Experiment],
    nominal: ParamSet,
    estimate: Sequence[str] | None = None,
    *,
    initial: dict[str, float] | None = None,
    smoothing: Smoothing | None = None,
    interval: int = 20,
    substeps: int | None = None,
    use_u: bool = True,
    measured: Sequence[str] | None = None,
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
        the parameters, each starts at rest (the family's rest state) at an estimated
        load position
    nominal : known parameters of any family (its `ParamSet`); the estimated ones start
        from here (or ``initial``); the records must be of its family
    estimate : names of the parameters to estimate (default: the family's
        `IdentificationSpec.estimate`)
    initial : starting values [SI] for some estimated parameters
    smoothing : widths of the smooth model used in the fit (default: `fit_smoothing`)
    interval : samples per shooting interval
    substeps : ROS2 steps per sample (default: the family's `IdentificationSpec.substeps`)
    use_u : fit the measured amplifier voltage too, when the record has ``u``
    measured : which of the family's measured states to fit where the records have them
        (default: all of `IdentificationSpec.measured`; () : none)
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
    family = family_of(nominal)
    spec = family.identification
    if estimate is None:
        estimate = spec.estimate
    smoothing = fit_smoothing(family) if smoothing is None else smoothing
    substeps = spec.substeps if substeps is None else substeps
    names = _check_inputs(experiments, nominal, estimate)
    measured = tuple(spec.measured if measured is None else measured)
    stray = [c for c in measured if c not in spec.measured]
    if stray:
        raise IdentificationError(
            f"measured: {stray} are not measured states of the {family.name} family "
            f"(those are {list(spec.measured)})"
        )
    for opt, v, least in (("interval", interval, 1), ("substeps", substeps, 1)):
        if isinstance(v, bool) or not isinstance(v, int) or v < least:
            raise IdentificationError(f"{opt} = {v!r} must be an integer >= {least}")
    initial = dict(initial or {})
    unknown = sorted(set(initial) - set(names))
    if unknown:
        raise IdentificationError(f"initial: {unknown} are not among the estimated {list(names)}")
    wall = time.perf_counter()
    table = type(nominal)
    idx = [table.names().index(n) for n in names]
    scales = np.array([_scale(n, nominal) for n in names])
    bounds = np.array([_bounds(n, nominal) for n in names])
    start = np.array([initial.get(n, getattr(nominal, n)) for n in names], dtype=float)
    for n, v, (lo, hi) in zip(names, start, bounds, strict=True):
        if not (math.isfinite(v) and lo <= v <= hi):
            raise IdentificationError(
                f"initial {n} = {v:g} {table.unit(n)} outside the physical range [{lo:g}, {hi:g}]"
            )
    out_fn = output_function(family, smoothing)
    n_x, n_p = family.n_states, len(table.names())
    scale_x = family.state_scale
    i_pos = family.friction.position_state  # the state the estimated start position sets
    chan = channels(family)  # position, u, measured states: rows of out_fn
    pos_name = chan[0]
    started = nominal.with_(**dict(zip(names, start.tolist(), strict=True)))
    theta = ca.MX.sym("theta", len(names))  # scaled parameters
    pvec = ca.MX(ca.DM(nominal.to_vector()))
    for j, i in enumerate(idx):
        pvec[i] = theta[j] * scales[j]

    # Noise level per channel: model-free first guess; refined from residuals below.
    # Floors: 1e-7 of the channel's scale (1e-6 V for u) for noise-free records.
    floor = {pos_name: 1e-7 * family.position.quantity.scale, "u": 1e-6}
    floor |= {c: 1e-7 * scale_x[family.state_names.index(c)] for c in measured}
    sig0: dict[str, list[float]] = {c: [] for c in (pos_name, "u", *measured)}
    for e in experiments:
        sig0[pos_name].append(max(e.data.noise_estimate(pos_name), floor[pos_name]))
        if use_u and e.data.u is not None:
            sig0["u"].append(max(e.data.noise_estimate("u"), floor["u"]))
        for c in measured:
            if e.data.column(c) is not None:
                sig0[c].append(max(e.data.noise_estimate(c), floor[c]))
    sigma = {k: float(np.sqrt(np.mean(np.square(v)))) for k, v in sig0.items() if v}

    V_parts, lbv, ubv, v0 = [theta], list(bounds[:, 0] / scales), list(bounds[:, 1] / scales), []
    v0 += list(start / scales)
    g_parts, res_parts, chan_parts, fit_builders = [], [], [], []
    w_num = np.concatenate([nominal.to_vector(), [0.0, 0.0]])
    lim = state_box(family, nominal)  # generous state box (scaled)
    w_num[idx] = start
    n_nodes_total = 0
    layouts, exp_channels, offset = [], [], len(names)
    for e in experiments:
        d = e.data
        w = ca.vertcat(pvec, e.kp, e.kd)
        w_e = w_num.copy()
        w_e[n_p:] = [e.kp, e.kd]
        n = d.n
        cuts = list(range(0, n - 1, interval)) + [n - 1]
        m = len(cuts) - 1
        # at rest at the first reading: the position state (scaled) is estimated, the
        # others are the family's rest state there (the rotary servo: all 0)
        rest = np.asarray(family.rest_state(started, float(d.position[0])), float) / scale_x
        th0 = ca.MX.sym("th0")  # initial position state (scaled)
        Z = ca.MX.sym("Z", n_x, m - 1) if m > 1 else ca.MX(n_x, 0)
        z_init = ca.vertcat(*(th0 if i == i_pos else rest[i] for i in range(n_x)))
        V_parts += [th0, ca.vec(Z)]
        layouts.append((offset, tuple(cuts), rest, e))
        offset += 1 + n_x * (m - 1)
        th_start = float(rest[i_pos])
        lbv += [th_start - 10.0]
        ubv += [th_start + 10.0]
        v0 += [th_start]
        # consistent initial guess: simulate the discretised model from rest
        znum = rest.copy()
        guesses = []
        preds, ys = [], []
        for j in range(m):
            a, b = cuts[j], cuts[j + 1]
            k = b - a
            run = interval_function(family, smoothing, substeps, k)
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
        lbv += list(np.tile(-lim, m - 1))
        ubv += list(np.tile(lim, m - 1))
        Y = ca.horzcat(*preds)  # (len(chan), n)
        cols = np.concatenate(ys)
        res_parts.append((Y[0, :] - d.position[cols][None, :]).T)
        chan_parts.append((pos_name, n))
        used = [pos_name]
        for row, c in enumerate(chan[1:], start=1):
            y_c = d.column(c)
            if c in sigma and y_c is not None:
                res_parts.append((Y[row, :] - y_c[cols][None, :]).T)
                chan_parts.append((c, n))
                used.append(c)
        exp_channels.append(used)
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
    ident, issues = identifiability(names, est, rel, corr, A, singular, at_bound, table.unit)
    if spec.integration_check and success and not singular:
        p_est = nominal.to_vector()
        p_est[idx] = est
        lays = [
            Layout(off, cuts, rest, np.concatenate([p_est, [e.kp, e.kd]]))
            for off, cuts, rest, e in layouts
        ]
        bias = scales * integration_bias(
            family, smoothing, substeps, x_opt, lays, experiments, exp_channels, wts, Jn, Gn, k
        )
        for i, n in enumerate(names):
            if abs(bias[i]) > BIAS_LIMIT * std[i]:
                issues.append(
                    f"the fit's integrator error (ROS2, {substeps} steps per sample, estimated "
                    f"against {2 * substeps}) moves {n} by about {bias[i]:+.3g} "
                    f"{table.unit(n)}, {abs(bias[i]) / std[i]:.1f} standard deviations: the "
                    "confidence interval understates the error (fit with more substeps)"
                )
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
        fit = {"name": e.name, "t": e.data.t}
        fit |= {c: fitvals[row, col : col + e.data.n] for row, c in enumerate(chan)}
        fits.append(fit)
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
