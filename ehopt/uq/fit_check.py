"""Self-check of an identification: how far the fit's own integrator error moves the estimate.

The fit (`ehopt.uq.identification`) integrates the smooth closed loop with ROS2 (2nd
order) at ``substeps`` steps per sample. At the solution the channels are predicted
again from the fitted shooting nodes with twice the substeps; Richardson's estimate of
the integration error of the fit's predictions is ``e = (Y_h - Y_h/2) * 4/3``. A
systematic residual ``e`` moves the least-squares solution by ``dv = -Z (J Z)^+ e`` (the
Gauss-Newton step in the directions the continuity constraints leave free, ``J`` the
whitened residual Jacobian, ``Z`` the null space of the constraint Jacobian): the part
belonging to the parameters is the bias the integrator puts into the estimates, which
the confidence intervals (noise only) do not contain. `identify` reports it where it
exceeds `BIAS_LIMIT` standard deviations.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import linalg

from ehopt.model.family import Family, Smoothing
from ehopt.uq.fit_model import channels as fit_channels
from ehopt.uq.fit_model import interval_function, output_function

__all__ = ["BIAS_LIMIT", "Layout", "integration_bias", "predictions"]

BIAS_LIMIT = 0.5  # integrator bias beyond half a standard deviation: the intervals understate


@dataclass(frozen=True)
class Layout:
    """Where one experiment's unknowns sit in the NLP's decision vector.

    Attributes
    ----------
    offset : index of its initial position state (scaled); its m - 1 node states follow
    cuts : sample indices of the shooting nodes (m + 1 of them, the last the final sample)
    rest : (n,) scaled rest state it starts in (the position entry replaced by the unknown)
    w : (n_p + 2,) parameters (estimates substituted), kp, kd
    """

    offset: int
    cuts: tuple[int, ...]
    rest: np.ndarray
    w: np.ndarray


def predictions(family: Family, smoothing: Smoothing, substeps: int, v, layout, data):
    """The fitted channels (n_channels, N) of one experiment from the decision vector ``v``
    (the rows of `ehopt.uq.fit_model.output_function`), the intervals started from the
    fitted nodes as in the fit."""
    n_x, i_pos = family.n_states, family.friction.position_state
    out = output_function(family, smoothing)
    cuts, m = layout.cuts, len(layout.cuts) - 1
    z0 = layout.rest.copy()
    z0[i_pos] = v[layout.offset]
    nodes = v[layout.offset + 1 : layout.offset + 1 + n_x * (m - 1)].reshape(m - 1, n_x)
    cols = []
    for j in range(m):
        a, b = cuts[j], cuts[j + 1]
        run = interval_function(family, smoothing, substeps, b - a)
        start = z0 if j == 0 else nodes[j - 1]
        r0, r1 = data.ref[a:b][None, :], data.ref[a + 1 : b + 1][None, :]
        Z = np.asarray(run(start, layout.w, r0, r1, np.diff(data.t[a : b + 1])[None, :]))
        cols.append(np.column_stack([start, Z[:, :-1] if j < m - 1 else Z]))
    X = np.hstack(cols)
    n = X.shape[1]
    return np.asarray(out.map(n)(X, np.repeat(layout.w[:, None], n, axis=1), data.ref[None, :]))


def integration_bias(
    family, smoothing, substeps, v, layouts, experiments, channels, weights, J, G, k
) -> np.ndarray:
    """Estimated integrator bias (k,) of the scaled parameters (see the module docstring).

    ``channels``: per experiment, the names of its fitted channels in the residual
    vector's order, ``weights``: the whitening 1/sigma per residual, ``J``, ``G``: the
    residual and the constraint Jacobians at the solution (dense), ``k``: the number of
    parameters (the first k unknowns).
    """
    rows = {name: i for i, name in enumerate(fit_channels(family))}
    errors = []
    for layout, e, used in zip(layouts, experiments, channels, strict=True):
        fine = predictions(family, smoothing, 2 * substeps, v, layout, e.data)
        coarse = predictions(family, smoothing, substeps, v, layout, e.data)
        diff = 4.0 / 3.0 * (coarse - fine)
        errors += [diff[rows[c]] for c in used]
    ew = np.concatenate(errors) * weights
    Z = linalg.null_space(G) if G.shape[0] else np.eye(J.shape[1])
    dy, *_ = np.linalg.lstsq(J @ Z, ew, rcond=None)
    return -(Z @ dy)[:k]
