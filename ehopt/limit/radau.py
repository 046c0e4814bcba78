"""Three-phase free-time Radau IIA collocation: points, decision-vector layout, interpolation.

The transcription both minimum-time NLPs share, the rotary servo's
(`ehopt.limit.rotary.collocation`) and any family's (`ehopt.limit.family_ocp`): the
decision vector ``[T(3), H(N), U(N), X(nx, N+1), Z(nx, d, N), u_hold]`` of three
free-time phases, ``N`` intervals of free length, ``nx`` states at the nodes and at the
``d = 3`` Radau IIA points of each interval. `Layout` maps the vector, `radau` gives the
points and weights, `evaluate` interpolates a solution's collocation polynomials,
`refine` carries a solution onto a finer layout and `ipopt_options` are the solver
settings both NLPs use.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

__all__ = ["DEGREE", "Layout", "evaluate", "ipopt_options", "radau", "refine"]

DEGREE = 3


def ipopt_options(max_iter: int, warm: bool) -> dict:
    """``nlpsol`` options of a minimum-time NLP: IPOPT to 1e-8, silent; ``warm``: a start
    from a solution (a small barrier and bound push, so IPOPT stays near it)."""
    opts = {
        "ipopt.max_iter": max_iter,
        "ipopt.tol": 1e-8,
        "ipopt.print_level": 0,
        "ipopt.sb": "yes",
        "ipopt.mu_strategy": "adaptive",
        "print_time": False,
    }
    if warm:
        opts.update({"ipopt.mu_init": 1e-6, "ipopt.bound_push": 1e-8, "ipopt.bound_frac": 1e-8})
    return opts


def radau() -> tuple[np.ndarray, np.ndarray, np.ndarray, list[np.poly1d]]:
    """Points tau (d+1,), derivative matrix C, end weights D, Lagrange basis polynomials."""
    tau = np.append(0.0, ca.collocation_points(DEGREE, "radau"))
    C = np.zeros((DEGREE + 1, DEGREE + 1))
    D = np.zeros(DEGREE + 1)
    basis = []
    for j in range(DEGREE + 1):
        poly = np.poly1d([1.0])
        for r in range(DEGREE + 1):
            if r != j:
                poly *= np.poly1d([1.0, -tau[r]]) / (tau[j] - tau[r])
        basis.append(poly)
        D[j] = poly(1.0)
        C[j] = [np.polyder(poly)(tau[r]) for r in range(DEGREE + 1)]
    return tau, C, D, basis


@dataclass(frozen=True)
class Layout:
    """Index map of the decision vector: ``n = (n1, n2, n3)`` intervals per phase, ``nx``
    states (the rotary servo's 4; a family's OCP, `ehopt.limit.family_ocp`, its own)."""

    n: tuple[int, int, int]
    nx: int = 4

    @property
    def N(self) -> int:
        return sum(self.n)

    @property
    def sizes(self) -> dict[str, int]:
        N, nx = self.N, self.nx
        return {"T": 3, "H": N, "U": N, "X": nx * (N + 1), "Z": nx * DEGREE * N, "hold": 1}

    @property
    def size(self) -> int:
        return sum(self.sizes.values())

    def slices(self) -> dict[str, slice]:
        out, i = {}, 0
        for name, k in self.sizes.items():
            out[name] = slice(i, i + k)
            i += k
        return out

    def split(self, v: np.ndarray) -> dict[str, np.ndarray]:
        """Views: T (3,), H (N,), U (N,), X (N+1, nx), Z (N, d, nx) scaled, hold (1,)."""
        sl = self.slices()
        return {
            "T": v[sl["T"]],
            "H": v[sl["H"]],
            "U": v[sl["U"]],
            "X": v[sl["X"]].reshape(self.N + 1, self.nx),
            "Z": v[sl["Z"]].reshape(self.N, DEGREE, self.nx),
            "hold": v[sl["hold"]],
        }

    def join(self, parts: dict[str, np.ndarray]) -> np.ndarray:
        return np.concatenate([np.ravel(parts[k]) for k in self.sizes])

    def phase_of_interval(self) -> np.ndarray:
        return np.repeat([0, 1, 2], self.n)


def evaluate(lay: Layout, v: np.ndarray, t_query: np.ndarray) -> np.ndarray:
    """Scaled states (M, nx) of the collocation polynomials of solution ``v`` at ``t_query``."""
    tau, _, _, basis = radau()
    parts = lay.split(v)
    t_nodes = np.concatenate([[0.0], np.cumsum(parts["H"])])
    k = np.clip(np.searchsorted(t_nodes, t_query, side="right") - 1, 0, lay.N - 1)
    s = (t_query - t_nodes[k]) / parts["H"][k]
    pts = np.concatenate([parts["X"][:-1, None, :], parts["Z"]], axis=1)  # (N, d+1, nx)
    weights = np.stack([b(s) for b in basis], axis=-1)  # (M, d+1)
    return np.einsum("mj,mji->mi", weights, pts[k])


def refine(coarse: Layout, v: np.ndarray, fine: Layout) -> np.ndarray:
    """Interpolate a solution onto a finer layout, keeping its non-uniform node pattern."""
    tau = radau()[0]
    c = coarse.split(v)
    t_c = np.concatenate([[0.0], np.cumsum(c["H"])])
    first_c = np.concatenate([[0], np.cumsum(coarse.n)])
    t_f = [0.0]
    for i in range(3):
        nodes = t_c[first_c[i] : first_c[i + 1] + 1]
        pos = np.arange(1, fine.n[i] + 1) * coarse.n[i] / fine.n[i]
        t_f.extend(np.interp(pos, np.arange(coarse.n[i] + 1), nodes))
    t_f = np.asarray(t_f)
    H = np.diff(t_f)
    t_col = (t_f[:-1, None] + H[:, None] * tau[None, 1:]).ravel()
    k = np.clip(np.searchsorted(t_c, t_f[:-1] + H / 2, side="right") - 1, 0, coarse.N - 1)
    return fine.join(
        {
            "T": c["T"],
            "H": H,
            "U": c["U"][k],
            "X": evaluate(coarse, v, t_f),
            "Z": evaluate(coarse, v, t_col),
            "hold": c["hold"],
        }
    )
