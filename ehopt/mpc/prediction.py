"""The NMPC's prediction model and its discretisation, brake tail and terminal cost.

Prediction model: the smooth servo model (`ehopt.model.servo.servo_model` with
`Smoothing`, flow form) on the scaled states ``z = x / STATE_SCALE``, with the
parameters folded in as constants. It is stiff (pressure mode near -7650
rad/s at rest and -11000 rad/s at full flow, valve lag -435 rad/s, and the
smoothed Coulomb friction adds ``-Tc/(w J)`` near omega = 0), so explicit RK4
needs about 16 substeps per 2 ms to be accurate (8 are at its stability
limit). The default discretisation is therefore the L-stable, linearly
implicit Rosenbrock method ROS2 (Verwer et al. 1999, gamma = 1 + 1/sqrt(2)):
explicit CasADi expressions (one 4x4 solve per stage), no Newton iterations.
RK4 is kept as the cross-check.
"""

from __future__ import annotations

import math

import casadi as ca
import numpy as np
import scipy.linalg

from ehopt.model.params import Params
from ehopt.model.servo import STATE_SCALE, Smoothing, servo_model
from ehopt.mpc.config import INTEGRATORS, OCPConfig, Weights

__all__ = [
    "SCALE",
    "brake_voltage",
    "linearised_step",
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
SCALE = STATE_SCALE["flow"]


# --- prediction model and integrators -----------------------------------------------
def scaled_ode(params: Params, smoothing: Smoothing, *, leak_input: bool = False) -> ca.Function:
    """``f(z, u) -> dz/dt`` of the smooth model on scaled states, parameters folded in.

    The amplifier saturation is the NMPC's hard input bound ``|u| <= u_max``, so
    the model's smooth saturation corner is moved out to ``10*u_max``: left at
    ``u_max`` it would put a kink of width ``smoothing.voltage`` exactly on the
    bound, where the optimal inputs sit, and Gauss-Newton SQP cycles across it.

    With ``leak_input``: ``f(z, u, delta)``, the leakage ``Le (1 + delta)`` (the
    leakage deviation an estimator tracks, `ehopt.mpc.estimator`).
    """
    model = servo_model("flow", smoothing)
    xdot = ca.substitute(model.xdot, model.t_load, ca.SX(0))
    values = params.with_(u_max=10 * params.u_max).to_vector()
    xdot = ca.substitute(xdot, model.p, ca.DM(values))
    z = ca.SX.sym("z", 4)
    zdot = ca.substitute(xdot, model.x, z * SCALE) / SCALE
    if not leak_input:
        return ca.Function("f_scaled", [z, model.u], [zdot], ["z", "u"], ["zdot"])
    delta = ca.SX.sym("delta")
    c_h = 4 * params.Kh / params.Vc
    extra = ca.vertcat(0, 0, -c_h * params.Le * delta * z[2], 0)  # scaled: p = z2 * 1 MPa
    return ca.Function(
        "f_scaled_leak", [z, model.u, delta], [zdot + extra], ["z", "u", "delta"], ["zdot"]
    )


def _ros2(f: ca.Function, jac: ca.Function, z, u, h: float, steps: int, *extra):
    for _ in range(steps):
        W = ca.SX.eye(4) - GAMMA_ROS2 * h * jac(z, u, *extra)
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


def step_function(f: ca.Function, method: str, h_total: float, steps: int) -> ca.Function:
    """``Phi(z, u) -> z_next``: ``steps`` steps of ``method`` over ``h_total`` [s], u held.

    For ``f(z, u, delta)`` (`scaled_ode` with ``leak_input``): ``Phi(z, u, delta)``.
    """
    z, u = ca.SX.sym("z", 4), ca.SX.sym("u")
    extra = [ca.SX.sym("delta")] if f.n_in() == 3 else []
    h = h_total / steps
    if method == "ros2":
        jac = ca.Function("jac_f", [z, u, *extra], [ca.jacobian(f(z, u, *extra), z)])
        z_next = _ros2(f, jac, z, u, h, steps, *extra)
    elif method == "rk4":
        z_next = _rk4(f, z, u, h, steps, *extra)
    else:
        raise ValueError(f"integrator = {method!r} must be one of {INTEGRATORS}")
    names = ["z", "u", "delta"][: 2 + len(extra)]
    return ca.Function("Phi", [z, u, *extra], [z_next], names, ["z_next"])


def brake_voltage(params: Params, side) -> object:
    """Input [V] that drives the valve flow against direction ``side`` at full opening."""
    return -side * math.copysign(1.0, params.Kx) * params.u_max


def tail_function(f: ca.Function, params: Params, grid: np.ndarray) -> ca.Function:
    """``tail(z, side) -> theta_load`` [rad] bounds along a full-braking prediction.

    Point j gives ``(theta_j + side*omega_j*h_{j+1}) / n``: an upper bound (in the
    direction ``side``) of theta_load on ``[t_j, t_{j+1}]`` while the motor brakes.
    """
    z, side = ca.SX.sym("z", 4), ca.SX.sym("side")
    jac = _jac(f)
    u_b = brake_voltage(params, side)
    zt, out = z, []
    for j, h in enumerate(grid):
        zt = _ros2(f, jac, zt, u_b, float(h), 1)
        # while braking, omega falls, so theta + omega*h bounds theta up to the next
        # point: the stopping position between two points is not missed
        h_next = float(grid[j + 1]) if j + 1 < len(grid) else float(h)
        out.append((zt[0] * SCALE[0] + side * zt[1] * SCALE[1] * h_next) / params.n)
    theta = ca.vertcat(*out) if out else ca.SX(0, 1)
    return ca.Function("tail", [z, side], [theta], ["z", "side"], ["theta_load"])


def tail_linearisation(f: ca.Function, params: Params, grid: np.ndarray) -> ca.Function:
    """``tail_lin(z, side, dist) -> (theta_load (M,), d theta_load/dz (M, 4))`` of `tail_function`.

    The same points, built as an MX chain of one SX brake step ``(z, side, h) ->
    (z+, dz+/dz)`` and its Jacobians multiplied along the grid, so that generated
    code holds the step once instead of M unrolled steps and their derivatives.
    ``f`` is ``f(z, u, delta)`` (`scaled_ode` with ``leak_input``); ``dist`` is the
    leakage deviation delta an estimator supplies (0 for the full-state NMPC).
    """
    z, side, h, d = ca.SX.sym("z", 4), ca.SX.sym("side"), ca.SX.sym("h"), ca.SX.sym("dist")
    zs, us = ca.SX.sym("z", 4), ca.SX.sym("u")
    jac = ca.Function("jac_f", [zs, us, d], [ca.jacobian(f(zs, us, d), zs)])
    z_next = _ros2(f, jac, z, brake_voltage(params, side), h, 1, d)
    brake = ca.Function(
        "rti_brake", [z, side, h, d], [z_next, ca.jacobian(z_next, z)], {"cse": True}
    )
    zm, sm, dm = ca.MX.sym("z", 4), ca.MX.sym("side"), ca.MX.sym("dist")
    zt, Jz, out, jac = zm, ca.MX.eye(4), [], []
    for j, hj in enumerate(grid):
        zt, A = brake(zt, sm, float(hj), dm)
        Jz = A @ Jz
        h_next = float(grid[j + 1]) if j + 1 < len(grid) else float(hj)
        row = ca.horzcat(SCALE[0], sm * SCALE[1] * h_next, 0, 0) / params.n
        out.append(row @ zt)
        jac.append(row @ Jz)
    theta = ca.vertcat(*out) if out else ca.MX(0, 1)
    J = ca.vertcat(*jac) if jac else ca.MX(0, 4)
    return ca.Function(
        "tail_lin", [zm, sm, dm], [theta, J], ["z", "side", "dist"], ["theta_load", "J"]
    )


def _jac(f: ca.Function) -> ca.Function:
    z, u = ca.SX.sym("z", 4), ca.SX.sym("u")
    return ca.Function("jac_f", [z, u], [ca.jacobian(f(z, u), z)])


# --- steady states and the terminal cost ---------------------------------------------------
def trim(params: Params, omega_load: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Quasi-steady scaled states (4, M) and inputs (M,) for load speeds ``omega_load`` [rad/s].

    At constant motor speed w: ``Vm p = B w + Tc sign(w)``, ``Q = Vm w + Le p``,
    ``q = Q / sqrt(1 - sign(Q) p / Ps)``, ``u = q / Kx`` (+ deadband). Exact
    signs: used only as the cost's reference, so it need not be the smooth
    model's exact equilibrium (for w = 0 it is: all zero).
    """
    P = params
    w = P.n * np.asarray(omega_load, dtype=float)
    p = (P.B * w + P.Tc * np.sign(w)) / P.Vm
    Q = P.Vm * w + P.Le * p
    q = Q / np.sqrt(np.clip(1 - np.sign(Q) * p / P.Ps, 1e-6, None))
    vx = q / P.Kx
    u = vx + P.beta * np.sign(vx)
    z = np.vstack([np.zeros_like(w), w, p, q]) / SCALE[:, None]
    return z, u


def state_weight(params: Params, weights: Weights) -> np.ndarray:
    """Diagonal stage weight (4, 4) on the scaled states: theta_load and omega terms."""
    return np.diag([weights.theta * (SCALE[0] / params.n) ** 2, weights.omega, 0.0, 0.0])


def linearised_step(phi: ca.Function, z=None, u: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Jacobians (A (4,4), B (4,1)) of the discrete map at ``(z, u)`` (default rest)."""
    z = np.zeros(4) if z is None else np.asarray(z, float)
    zs, us = ca.SX.sym("z", 4), ca.SX.sym("u")
    zn = phi(zs, us)
    jac = ca.Function("AB", [zs, us], [ca.jacobian(zn, zs), ca.jacobian(zn, us)])
    A, B = jac(z, u)
    return np.array(A), np.array(B)


def terminal_weight(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: float) -> np.ndarray:
    """LQR cost-to-go P (4, 4) of ``sum z'Qz + R u^2`` on ``z+ = A z + B u`` (DARE)."""
    P = scipy.linalg.solve_discrete_are(A, B, Q, np.array([[R]]))
    return 0.5 * (P + P.T)


def setup_model(obj, params: Params, config: OCPConfig) -> None:
    """Attach the pieces both transcriptions share: f, Phi, tail, stage and terminal weights.

    ``phi_d(z, u, delta)`` is Phi with the leakage ``Le (1 + delta)`` (the RTI's and the
    estimator's model); ``phi(z, u)`` the same at delta = 0.
    """
    obj.f = scaled_ode(params, config.smoothing)
    obj.phi = step_function(obj.f, config.integrator, config.dt, config.n_substeps)
    f_d = scaled_ode(params, config.smoothing, leak_input=True)
    obj.phi_d = step_function(f_d, config.integrator, config.dt, config.n_substeps)
    tail_params = params.with_(**{n: k * getattr(params, n) for n, k in config.tail_model})
    f_tail = scaled_ode(tail_params, config.smoothing) if config.tail_model else obj.f
    obj.tail = tail_function(f_tail, params, config.tail_grid)
    f_tail_d = scaled_ode(tail_params, config.smoothing, leak_input=True)
    obj.tail_lin = tail_linearisation(f_tail_d, params, config.tail_grid)
    obj.n_tail = len(config.tail_grid)
    w = config.weights
    obj.Wz = state_weight(params, w)
    A, B = linearised_step(obj.phi)
    obj.P = terminal_weight(A, B, obj.Wz, w.u if w.u > 0 else w.du)
