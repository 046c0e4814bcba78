"""Identifiability of estimated parameters: reduced Fisher information, correlations, verdicts.

At the solution of the identification NLP the residual Jacobian ``J`` and
the continuity-constraint Jacobian ``G`` give the covariance of the unknowns
as ``Z (Z^T J^T J Z)^-1 Z^T``, ``Z`` a basis of the null space of ``G``
(`reduced_covariance`). A parameter is not identifiable from the data when
its 95 % interval is wider than ``REL_CI_LIMIT`` of its value, when it ends
on its physical bound, when it is almost perfectly correlated with another
(``CORR_LIMIT``), or when the reduced Fisher information is nearly singular
along it (``COND_LIMIT``); residuals with lag-1 autocorrelation above
``MISMATCH_LAG1`` point to model mismatch.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import casadi as ca
import numpy as np
from scipy import linalg

__all__ = [
    "COND_LIMIT",
    "CORR_LIMIT",
    "MISMATCH_LAG1",
    "REL_CI_LIMIT",
    "dense",
    "identifiability",
    "lag1_autocorrelation",
    "reduced_covariance",
]

REL_CI_LIMIT = 0.5  # 95 % half-width above half the value: not identified
CORR_LIMIT = 0.98
COND_LIMIT = 1e8
MISMATCH_LAG1 = 0.5


def reduced_covariance(J: np.ndarray, G: np.ndarray, k: int) -> tuple[np.ndarray, bool]:
    """Covariance of the first ``k`` unknowns of ``min |r + J dv|^2 s.t. G dv = 0``.

    With ``Z`` an orthonormal basis of the null space of ``G`` (the directions
    the continuity constraints leave free), the Fisher information reduced to
    those directions is ``F = Z^T J^T J Z`` and ``cov(v) = Z F^-1 Z^T``; the
    leading ``k x k`` block belongs to the parameters. Returns (cov, singular).
    """
    Z = linalg.null_space(G) if G.shape[0] else np.eye(J.shape[1])
    JZ = J @ Z
    w, U = np.linalg.eigh(JZ.T @ JZ)
    if w[-1] <= 0 or w[0] <= 1e-14 * w[-1]:
        return np.full((k, k), np.inf), True
    Zk = Z[:k] @ U
    return (Zk / w) @ Zk.T, False


def lag1_autocorrelation(x: np.ndarray) -> float:
    """Lag-1 autocorrelation of a residual sequence (model mismatch when large)."""
    x = x - x.mean()
    den = float(np.dot(x, x))
    return float(np.dot(x[1:], x[:-1]) / den) if den > 0 else 0.0


def dense(m) -> np.ndarray:
    """A CasADi matrix (or an array) as a dense numpy array."""
    return np.asarray(ca.DM(m).full()) if not isinstance(m, np.ndarray) else m


def identifiability(names, est, rel, corr, A, singular, at_bound, unit: Callable[[str], str]):
    """Per parameter: identifiable or not, and the reasons in words (see the module docstring).

    ``unit(name)`` is the SI unit of a parameter (its family table's `ParamSet.unit`).
    """
    k = len(names)
    ok = np.ones(k, dtype=bool)
    issues: list[str] = []
    if singular:
        return np.zeros(k, dtype=bool), [
            "the reduced Fisher information is singular: no parameter is identifiable "
            f"from these data ({', '.join(names)})"
        ]
    for i, n in enumerate(names):
        if not np.isfinite(rel[i]) or rel[i] > REL_CI_LIMIT:
            ok[i] = False
            issues.append(
                f"{n} is not identifiable from these data: 95 % confidence half-width is "
                f"{100 * rel[i]:.3g} % of the estimate {est[i]:.4g} {unit(n)}"
            )
        if at_bound[i]:
            ok[i] = False
            issues.append(f"{n} = {est[i]:.4g} {unit(n)} ends on its physical bound")
    for i in range(k):
        for j in range(i + 1, k):
            if abs(corr[i, j]) > CORR_LIMIT:
                ok[i] = ok[j] = False
                issues.append(
                    f"{names[i]} and {names[j]} are not separately identifiable from these "
                    f"data: correlation {corr[i, j]:+.4f}"
                )
    fim = np.linalg.inv(A)
    w, vecs = np.linalg.eigh(0.5 * (fim + fim.T))
    cond = w[-1] / w[0] if w[0] > 0 else math.inf
    if not cond < COND_LIMIT:
        v = vecs[:, 0]
        parts = [f"{v[i]:+.2f}*{names[i]}" for i in np.argsort(-np.abs(v)) if abs(v[i]) > 0.1]
        for i in np.flatnonzero(np.abs(v) > 0.3):
            ok[i] = False
        issues.append(
            f"the Fisher information is nearly singular (condition {cond:.3g}): the "
            f"combination {' '.join(parts)} (scaled) is not determined by these data"
        )
    return ok, issues
