"""The NMPC's prediction model and its discretisation, brake tail and terminal cost.

Prediction model: the family's smooth model (`ehopt.model.family.Family.model` with
`Smoothing`, in the form `MPCSpec.form` names) on the scaled states ``z = x / scale``
(the family's state scales), with the parameters folded in as constants. The rotary
servo's is stiff (pressure mode near -7650 rad/s at rest and -11000 rad/s at full
flow, valve lag -435 rad/s, and the smoothed Coulomb friction adds ``-Tc/(w J)`` near
omega = 0), so explicit RK4 needs about 16 substeps per 2 ms to be accurate (8 are
at its stability limit). The default discretisation is therefore the L-stable,
linearly implicit Rosenbrock method ROS2 (Verwer et al. 1999, gamma = 1 + 1/sqrt(2)):
explicit CasADi expressions (one n x n solve per stage), no Newton iterations.
RK4 is kept as the cross-check. ROS2 is a W-method (second order for any matrix in W):
a family may build W without its Jacobian's positive diagonal (`MPCSpec.w_matrix`; the
cylinder's air law near cavitation, where the exact W turns singular).

What the family declares for the NMPC (`ehopt.model.family.MPCSpec`): the trim at a
load speed, the brake voltage of the terminal tail, the parameter an estimator
tracks, the sensors, and the map from its position state to the load position.
"""

from __future__ import annotations

import math

import casadi as ca
import numpy as np
import scipy.linalg

from ehopt.model.families.rotary_servo import STATE_SCALE
from ehopt.model.family import Family, MPCSpec, Smoothing
from ehopt.model.paramset import ParamSet
from ehopt.model.presets import family_of
from ehopt.mpc.config import INTEGRATORS, OCPConfig, Weights

__all__ = [
    "SCALE",
    "brake_voltage",
    "linearised_step",
    "load_rows",
    "mpc_spec",
    "rest_scaled",
    "scale_of",
    "scaled_ode",
    "setup_model",
    "state_weight",
    "step_function",
    "tail_function",
    "tail_linearisation",
    "terminal_weight",
    "trim",
]

GAMMA_ROS2 = 1.0 + 1.0 / math.sqrt(2.0)
SCALE = STATE_SCALE["flow"]  # the rotary servo's state scales (its family's)


def mpc_spec(params: ParamSet) -> tuple[Family, MPCSpec]:
    """The family of ``params`` and what it declares for the NMPC (ValueError if nothing)."""
    family = family_of(params)
    if family.mpc is None:
        raise ValueError(f"the {family.name} family declares no MPCSpec (Family.mpc): no NMPC")
    return family, family.mpc


def scale_of(params: ParamSet) -> np.ndarray:
    """State scales (n,) of the family of ``params`` [SI]: z = x / scale."""
    return family_of(params).state_scale


def load_rows(params: ParamSet) -> tuple[int, int]:
    """State indices of the position and of its speed (the friction element's)."""
    fr = family_of(params).friction
    return fr.position_state, fr.speed_state


def rest_scaled(params: ParamSet, position: float) -> np.ndarray:
    """Scaled rest state (n,) at load position ``position``."""
    family = family_of(params)
    return family.rest_state(params, position) / family.state_scale


# --- prediction model and integrators -----------------------------------------------
def scaled_ode(params: ParamSet, smoothing: Smoothing, *, leak_input: bool = False) -> ca.Function:
    """``f(z, u) -> dz/dt`` of the smooth model on scaled states, parameters folded in.

    The amplifier saturation is the NMPC's hard input bound ``|u| <= u_max``, so
    the model's smooth saturation corner is moved out to ``10*u_max``
    (`MPCSpec.saturation_factor`; the cylinder keeps it, its spool is ``Vx/u_max``): left at
    ``u_max`` it would put a kink of width ``smoothing.voltage`` exactly on the
    bound, where the optimal inputs sit, and Gauss-Newton SQP cycles across it.
    A load input of the model (the rotary servo's load torque) is 0.

    With ``leak_input``: ``f(z, u, delta)``, the family's estimated parameter with its
    deviation ``delta`` [1] (`MPCSpec.disturbance`; the rotary servo's leakage
    ``Le (1 + delta)``, the deviation an estimator tracks, `ehopt.mpc.estimator`).
    """
    family, spec = mpc_spec(params)
    scale = family.state_scale
    model = family.model(smoothing, spec.form)
    xdot = model.xdot
    if model.disturbance is not None:
        xdot = ca.substitute(xdot, model.disturbance, ca.SX(0))
    sat, factor = family.saturation, spec.saturation_factor
    moved = params if factor == 1.0 else params.with_(**{sat: factor * getattr(params, sat)})
    values = moved.to_vector()
    n = family.n_states
    z = ca.SX.sym("z", n)
    delta = ca.SX.sym("delta")
    if leak_input and spec.disturbed_ode is None:
        name, kind, dscale = spec.disturbance
        i = type(params).names().index(name)
        folded = [ca.SX(float(v)) for v in values]
        folded[i] = values[i] * (1 + delta) if kind == "relative" else values[i] + dscale * delta
        xdot = ca.substitute(xdot, model.p, ca.vertcat(*folded))
    else:
        xdot = ca.substitute(xdot, model.p, ca.DM(values))
    zdot = ca.substitute(xdot, model.x, z * scale) / scale
    if not leak_input:
        return ca.Function("f_scaled", [z, model.u], [zdot], ["z", "u"], ["zdot"])
    if spec.disturbed_ode is not None:
        zdot = spec.disturbed_ode(params, zdot, z, delta)
    return ca.Function("f_scaled_leak", [z, model.u, delta], [zdot], ["z", "u", "delta"], ["zdot"])


def _ros2(f: ca.Function, jac: ca.Function, z, u, h: float, steps: int, *extra):
    for _ in range(steps):
        W = ca.SX.eye(z.numel()) - GAMMA_ROS2 * h * jac(z, u, *extra)
        Wi = ca.inv(W)
        k1 = Wi @ f(z, u, *extra)
        k2 = Wi @ (f(z + h * k1, u, *extra) - 2 * k1)
        z = z + 1.5 * h * k1 + 0.5 * h * k2
    return z


def _rk4(f: ca.Function, z, u, h: float, steps: int, *extra):
    for _ in range(steps):
        k1 = f(z, u, *extra)
        k2 = f(z + h / 2 * k1, u, *extra)
        k3 = f(z + h / 2 * k2, u, *extra)
        k4 = f(z + h * k3, u, *extra)
        z = z + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return z


def step_function(
    f: ca.Function, method: str, h_total: float, steps: int, *, w_matrix: str = "jacobian"
) -> ca.Function:
    """``Phi(z, u) -> z_next``: ``steps`` steps of ``method`` over ``h_total`` [s], u held.

    For ``f(z, u, delta)`` (`scaled_ode` with ``leak_input``): ``Phi(z, u, delta)``.
    ``w_matrix``: the Jacobian ROS2 builds its matrix W from (`MPCSpec.w_matrix`).
    """
    z, u = ca.SX.sym("z", f.size1_in(0)), ca.SX.sym("u")
    extra = [ca.SX.sym("delta")] if f.n_in() == 3 else []
    h = h_total / steps
    if method == "ros2":
        J = w_jacobian(ca.jacobian(f(z, u, *extra), z), w_matrix)
        jac = ca.Function("jac_f", [z, u, *extra], [J])
        z_next = _ros2(f, jac, z, u, h, steps, *extra)
    elif method == "rk4":
        z_next = _rk4(f, z, u, h, steps, *extra)
    else:
        raise ValueError(f"integrator = {method!r} must be one of {INTEGRATORS}")
    names = ["z", "u", "delta"][: 2 + len(extra)]
    return ca.Function("Phi", [z, u, *extra], [z_next], names, ["z_next"])


def brake_voltage(params: ParamSet, side) -> object:
    """Input [V] that brakes a motion in direction ``side`` at full drive (the family's)."""
    return mpc_spec(params)[1].brake_voltage(params, side)


def tail_function(
    f: ca.Function, params: ParamSet, grid: np.ndarray, *, w_matrix: str = "jacobian"
) -> ca.Function:
    """``tail(z, side) -> position`` bounds [load unit] along a full-braking prediction.

    Point j gives ``to_load(x_j + side*v_j*h_{j+1})`` (rotary: ``(theta_j +
    side*omega_j*h_{j+1}) / n``): an upper bound (in the direction ``side``) of the load
    position on ``[t_j, t_{j+1}]`` while the servo brakes.
    """
    spec, scale, (ip, iv) = mpc_spec(params)[1], scale_of(params), load_rows(params)
    n = f.size1_in(0)
    z, side = ca.SX.sym("z", n), ca.SX.sym("side")
    jac = _jac(f, w_matrix)
    u_b = brake_voltage(params, side)
    zt, out = z, []
    for j, h in enumerate(grid):
        zt = _ros2(f, jac, zt, u_b, float(h), 1)
        # while braking, the speed falls, so x + v*h bounds x up to the next
        # point: the stopping position between two points is not missed
        h_next = float(grid[j + 1]) if j + 1 < len(grid) else float(h)
        out.append(spec.to_load(params, zt[ip] * scale[ip] + side * zt[iv] * scale[iv] * h_next))
    theta = ca.vertcat(*out) if out else ca.SX(0, 1)
    return ca.Function("tail", [z, side], [theta], ["z", "side"], ["theta_load"])


def tail_linearisation(
    f: ca.Function, params: ParamSet, grid: np.ndarray, *, w_matrix: str = "jacobian"
) -> ca.Function:
    """``tail_lin(z, side, dist) -> (position (M,), d position/dz (M, n))`` of `tail_function`.

    The same points, built as an MX chain of one SX brake step ``(z, side, h) ->
    (z+, dz+/dz)`` and its Jacobians multiplied along the grid, so that generated
    code holds the step once instead of M unrolled steps and their derivatives.
    ``f`` is ``f(z, u, delta)`` (`scaled_ode` with ``leak_input``); ``dist`` is the
    deviation delta an estimator supplies (0 for the full-state NMPC).
    """
    spec, scale, (ip, iv) = mpc_spec(params)[1], scale_of(params), load_rows(params)
    n = f.size1_in(0)
    z, side, h, d = ca.SX.sym("z", n), ca.SX.sym("side"), ca.SX.sym("h"), ca.SX.sym("dist")
    zs, us = ca.SX.sym("z", n), ca.SX.sym("u")
    jac = ca.Function("jac_f", [zs, us, d], [w_jacobian(ca.jacobian(f(zs, us, d), zs), w_matrix)])
    z_next = _ros2(f, jac, z, brake_voltage(params, side), h, 1, d)
    brake = ca.Function(
        "rti_brake", [z, side, h, d], [z_next, ca.jacobian(z_next, z)], {"cse": True}
    )
    zm, sm, dm = ca.MX.sym("z", n), ca.MX.sym("side"), ca.MX.sym("dist")
    zt, Jz, out, jac = zm, ca.MX.eye(n), [], []
    for j, hj in enumerate(grid):
        zt, A = brake(zt, sm, float(hj), dm)
        Jz = A @ Jz
        h_next = float(grid[j + 1]) if j + 1 < len(grid) else float(hj)
        entries = [0] * n
        entries[ip], entries[iv] = scale[ip], sm * scale[iv] * h_next
        row = spec.to_load(params, ca.horzcat(*entries))
        out.append(row @ zt)
        jac.append(row @ Jz)
    theta = ca.vertcat(*out) if out else ca.MX(0, 1)
    J = ca.vertcat(*jac) if jac else ca.MX(0, n)
    return ca.Function(
        "tail_lin", [zm, sm, dm], [theta, J], ["z", "side", "dist"], ["theta_load", "J"]
    )


def _jac(f: ca.Function, w_matrix: str = "jacobian") -> ca.Function:
    z, u = ca.SX.sym("z", f.size1_in(0)), ca.SX.sym("u")
    return ca.Function("jac_f", [z, u], [w_jacobian(ca.jacobian(f(z, u), z), w_matrix)])


W_MATRICES = ("jacobian", "stable_diagonal")


def w_jacobian(J: ca.SX, w_matrix: str) -> ca.SX:
    """The matrix ROS2 takes for the Jacobian in ``W = I - gamma h J`` (`MPCSpec.w_matrix`).

    ``"jacobian"``: ``J`` itself. ``"stable_diagonal"``: ``J - diag(max(J_ii, 0))``, the
    positive diagonal entries removed. Why this is allowed: ROS2 (Verwer et al. 1999) is
    a W-method, of order 2 for any matrix in W, so the step stays second order; only its
    stability is that of the matrix used. Why it is needed: a positive entry
    ``J_ii h`` near ``1/gamma ~ 0.59`` makes W (nearly) singular and the one-step map and
    its Jacobian explode (the cylinder: the entrained-air modulus stiffens with pressure,
    so a chamber compressed from near cavitation has ``d p' / d p > 0`` of thousands of
    1/s), which condenses into an ill-conditioned QP (``|G| ~ 1e25``) that fails.
    """
    if w_matrix == "jacobian":
        return J
    if w_matrix == "stable_diagonal":
        return J - ca.diag(ca.fmax(ca.diag(J), 0))
    raise ValueError(f"w_matrix = {w_matrix!r} must be one of {W_MATRICES}")


# --- steady states and the terminal cost ---------------------------------------------------
def trim(params: ParamSet, omega_load: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Quasi-steady scaled states (n, M) and inputs (M,) at load speeds ``omega_load``
    [load unit/s] (`MPCSpec.trim`; the position entry 0).

    Used only as the cost's reference, so it need not be the smooth model's exact
    equilibrium (the rotary servo's is at rest: all zero).
    """
    spec, scale = mpc_spec(params)[1], scale_of(params)
    speed = np.asarray(omega_load, dtype=float)
    states, u = spec.trim(params, speed)
    if isinstance(u, (ca.SX, ca.MX, ca.DM)):  # a family with a symbolic trim only
        states = [np.broadcast_to(np.asarray(ca.DM(s)).ravel(), speed.shape) for s in states]
        u = np.asarray(ca.DM(u)).ravel().reshape(speed.shape)
    z = np.vstack([np.broadcast_to(np.asarray(s, float), speed.shape) for s in states])
    return z / scale[:, None], u


def state_weight(params: ParamSet, weights: Weights) -> np.ndarray:
    """Diagonal stage weight (n, n) on the scaled states: load position and speed terms."""
    spec, scale, (ip, iv) = mpc_spec(params)[1], scale_of(params), load_rows(params)
    diag = [0.0] * len(scale)
    diag[ip] = weights.theta * spec.to_load(params, scale[ip]) ** 2
    diag[iv] = weights.omega
    return np.diag(diag)


def linearised_step(phi: ca.Function, z=None, u: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Jacobians (A (n,n), B (n,1)) of the discrete map at ``(z, u)`` (default z = 0)."""
    n = phi.size1_in(0)
    z = np.zeros(n) if z is None else np.asarray(z, float)
    zs, us = ca.SX.sym("z", n), ca.SX.sym("u")
    zn = phi(zs, us)
    jac = ca.Function("AB", [zs, us], [ca.jacobian(zn, zs), ca.jacobian(zn, us)])
    A, B = jac(z, u)
    return np.array(A), np.array(B)


def terminal_weight(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: float) -> np.ndarray:
    """LQR cost-to-go P (n, n) of ``sum z'Qz + R u^2`` on ``z+ = A z + B u`` (DARE)."""
    P = scipy.linalg.solve_discrete_are(A, B, Q, np.array([[R]]))
    return 0.5 * (P + P.T)


def setup_model(obj, params: ParamSet, config: OCPConfig) -> None:
    """Attach the pieces both transcriptions share: f, Phi, tail, stage and terminal weights.

    ``phi_d(z, u, delta)`` is Phi with the estimated parameter's deviation delta (the
    rotary servo's leakage ``Le (1 + delta)``; the RTI's and the estimator's model);
    ``phi(z, u)`` the same at delta = 0. Also ``nx`` (states), ``scale`` (n,), ``ip``,
    ``iv`` (position and speed rows), ``u_max`` [V] and ``z_rest`` (scaled rest state at
    the family's reference origin, where the terminal cost is linearised).
    """
    family = family_of(params)
    obj.nx, obj.scale = family.n_states, family.state_scale
    obj.ip, obj.iv = load_rows(params)
    obj.spec = mpc_spec(params)[1]
    obj.u_max = float(getattr(params, family.saturation))
    obj.z_rest = rest_scaled(params, family.reference_origin(params))
    obj.f = scaled_ode(params, config.smoothing)
    w = {"w_matrix": obj.spec.w_matrix}  # the family's ROS2 matrix (MPCSpec.w_matrix)
    obj.phi = step_function(obj.f, config.integrator, config.dt, config.n_substeps, **w)
    f_d = scaled_ode(params, config.smoothing, leak_input=True)
    obj.phi_d = step_function(f_d, config.integrator, config.dt, config.n_substeps, **w)
    tail_params = params.with_(**{n: k * getattr(params, n) for n, k in config.tail_model})
    f_tail = scaled_ode(tail_params, config.smoothing) if config.tail_model else obj.f
    obj.tail = tail_function(f_tail, params, config.tail_grid, **w)
    f_tail_d = scaled_ode(tail_params, config.smoothing, leak_input=True)
    obj.tail_lin = tail_linearisation(f_tail_d, params, config.tail_grid, **w)
    obj.n_tail = len(config.tail_grid)
    w = config.weights
    obj.Wz = state_weight(params, w)
    if config.terminal_scale is None:
        A, B = linearised_step(obj.phi, obj.z_rest)
        obj.P = terminal_weight(A, B, obj.Wz, w.u if w.u > 0 else w.du)
    else:  # a multiple of the stage weight (positive definite: the Cholesky of condensing)
        obj.P = config.terminal_scale * obj.Wz
