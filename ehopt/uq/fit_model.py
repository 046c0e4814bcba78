"""The discretised closed loop an identification fits: one family, smooth, in scaled states.

`identify` (`ehopt.uq.identification`) fits a family's SMOOTH model (`Family.model` with
the widths of `IdentificationSpec.smoothing`) in closed loop with the paper's controller
(`Family.controller`, known gains ``kp``, ``kd``) to a measured record. Between two
samples the reference is linearly interpolated and the states ``z = x / scale``
(`Family.state_scale`) advance by L-stable linearly implicit ROS2 substeps (Verwer et
al. 1999: a two-stage Rosenbrock-W method, 2nd order), which handle the stiff leakage
pole and the steep smooth-friction slope. Where the family names the inertia of its
friction element (`IdentificationSpec.inertia`), the model's algebraic Coulomb sign
``v/sqrt(v^2 + w^2)`` is replaced by ``erf(v/w)``: the same slope at rest, but a contact
held below breakaway (drive ``r`` times the Coulomb level) creeps at ``w erfinv(r)``
instead of ``w r/sqrt(1 - r^2)``: ~2w instead of 7-22w for r = 0.99-0.999, which is what
biases fits of exact (truly sticking) data.

The outputs at a sample are the measured channels: the load position
(`Family.position_of`), the saturated amplifier voltage, and the states of
`IdentificationSpec.measured` (all SI). The functions are cached per family, smoothing
and grid, and expanded to SX (several times faster to evaluate and differentiate).
"""

from __future__ import annotations

import math
from functools import lru_cache

import casadi as ca
import numpy as np

from ehopt.model import nonlinear as nl
from ehopt.model.family import Family, Smoothing

__all__ = ["channels", "interval_function", "output_function", "sample_function", "state_box"]


def channels(family: Family) -> tuple[str, ...]:
    """Names of the fitted channels, in the order of `output_function`'s rows."""
    return (family.position.quantity.name, "u", *family.identification.measured)


def _closed_loop(family: Family, smoothing: Smoothing):
    """``(f(x, r, p, kp, kd) -> xdot, model, P, kp, kd)``: the smooth closed loop [SI]."""
    model = family.model(smoothing)
    P = family.symbols(model.p)
    kp, kd = ca.SX.sym("kp"), ca.SX.sym("kd")
    r = ca.SX.sym("r")
    u_cmd = family.controller(model.x, r, kp, kd, P)
    if model.disturbance is None:
        xdot = ca.substitute(model.xdot, model.u, u_cmd)
    else:
        xdot = ca.substitute(
            model.xdot, ca.vertcat(model.u, model.disturbance), ca.vertcat(u_cmd, 0)
        )
    spec = family.identification
    if spec.inertia is not None:
        i, wv = family.friction.speed_state, smoothing.speed
        speed, level = model.x[i], P[family.friction.coulomb]
        xdot[i] += level * (nl.sign_smooth(speed, wv) - ca.erf(speed / wv)) / P[spec.inertia]
    f = ca.Function("f", [model.x, r, model.p, kp, kd], [xdot])
    return f, model


@lru_cache(maxsize=16)
def sample_function(
    family: Family, smoothing: Smoothing, substeps: int, method: str = "ros2"
) -> ca.Function:
    """``adv(z[n], w[n_p + 2], r0, r1, dt) -> z_next``: one sample interval in scaled states.

    ``w`` is the parameter vector (the table's order) followed by ``kp``, ``kd``; ``method``
    ``"ros2"`` (default) or ``"rk4"`` (explicit, for comparisons).
    """
    f, model = _closed_loop(family, smoothing)
    n = family.n_states
    scale = family.state_scale
    z = ca.SX.sym("z", n)
    kp, kd = ca.SX.sym("kp"), ca.SX.sym("kd")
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
        gamma = 1 + 1 / math.sqrt(2)
        zs, ss = ca.SX.sym("zs", n), ca.SX.sym("ss")
        args = [r0, r1, model.p, kp, kd]
        jac_fn = ca.Function("rhs_jacobian", [zs, ss, *args], [ca.jacobian(rhs(zs, ss), zs)])

        def jac(zz, s):
            return jac_fn(zz, s, *args)

        for i in range(substeps):
            s0 = i / substeps
            M = ca.SX.eye(n) - gamma * h * jac(zk, s0)
            k1 = ca.solve(M, rhs(zk, s0))
            k2 = ca.solve(M, rhs(zk + h * k1, s0 + 1.0 / substeps) - 2 * k1)
            zk = zk + h * (1.5 * k1 + 0.5 * k2)
    return ca.Function("adv", [z, w, r0, r1, dt], [zk])


@lru_cache(maxsize=16)
def output_function(family: Family, smoothing: Smoothing) -> ca.Function:
    """``out(z[n], w[n_p + 2], r) -> [position, u_sat, measured states...]`` [SI]."""
    n, n_p = family.n_states, len(family.params_type.names())
    z, w, r = ca.SX.sym("z", n), ca.SX.sym("w", n_p + 2), ca.SX.sym("r")
    P = family.symbols(w[:n_p])
    x = z * family.state_scale
    u = family.controller(x, r, w[n_p], w[n_p + 1], P)
    index = {name: i for i, name in enumerate(family.state_names)}
    rows = [
        family.position_of(x, P),
        nl.saturation_smooth(u, P[family.saturation], smoothing.voltage),
        *(x[index[name]] for name in family.identification.measured),
    ]
    return ca.Function("out", [z, w, r], [ca.vertcat(*rows)])


@lru_cache(maxsize=64)
def interval_function(family: Family, smoothing: Smoothing, substeps: int, k: int) -> ca.Function:
    """``run(z0, w, R0[1,k], R1[1,k], DT[1,k]) -> Z[n, k]``: states after each of k samples."""
    adv = sample_function(family, smoothing, substeps)
    acc = adv.mapaccum("acc", k)
    n, n_w = family.n_states, len(family.params_type.names()) + 2
    z0, w = ca.MX.sym("z0", n), ca.MX.sym("w", n_w)
    R0, R1, DT = ca.MX.sym("R0", 1, k), ca.MX.sym("R1", 1, k), ca.MX.sym("DT", 1, k)
    run = ca.Function("run", [z0, w, R0, R1, DT], [acc(z0, ca.repmat(w, 1, k), R0, R1, DT)])
    return run.expand()


def state_box(family: Family, params) -> np.ndarray:
    """Bounds (n,) of ``|x_i / scale_i|`` on the shooting nodes (generous, never active)."""
    box = family.identification.state_box
    return np.full(family.n_states, 1e3) if box is None else np.asarray(box(params), float)
