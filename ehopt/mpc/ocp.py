"""Transcription of the servo NMPC problem: prediction model, discretisation, QP and NLP.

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

Optimal control problem over N intervals of Ts (multiple shooting, scaled):

    min   sum_k |Wz^1/2 (z_k - zr_k)|^2 + r_u (u_k - ur_k)^2 + r_du (u_k - u_{k-1})^2
          + (z_N - zr_N)' P (z_N - zr_N) + rho * sigma
    s.t.  z_{k+1} = Phi(z_k, u_k),  z_0 = measured state
          -u_max <= u_k <= u_max                       (hard input bounds)
          s_k (theta_load(z_k) + T_lead omega_load(z_k) - r_k) <= sigma, k = 1..N
                                                       (no overshoot)
          s_N (theta_load(tail_j(z_N)) - r_N) <= sigma    (terminal brake set)
          sigma >= 0  (soft, exact L-infinity penalty)  or sigma = 0 (hard)

``s_k`` is +1 / -1 on a step up / down (theta_load stays on the reference's
near side) and 0 for tracking references (no constraint).

Soft by default, with an exact penalty: the closed loop runs on the exact
plant, not on the model, and the RTI solves each problem only approximately,
so the measured state can already sit a hair past the constraint; a hard
constraint would then make the QP infeasible exactly when a controller is
most needed. With one slack for all rows (L-infinity) and a linear weight
``rho`` above the multipliers, the soft problem has the same solution as the
hard one whenever the hard one is feasible (checked in the tests), and
degrades gracefully when it is not. ``constraints="hard"`` is available; its
infeasible samples are counted as failures and handled by the fallback. Terminal
ingredients: P is the discrete-time LQR cost-to-go of the linearised model at
rest at the reference (local stability), and the terminal set is the set of
states from which full braking (valve fully reversed) stops the motor without
crossing the reference, checked along a brake "tail" predicted over a
geometric grid of 0.25 s. Full braking is the shortest stop, so this set is
the exact no-overshoot viability set of the model up to the tail's
discretisation: with a 40 ms horizon, a path constraint alone would see the
reference only when it is too late to brake.

The real-time iteration linearises this problem at a guess (Gauss-Newton
Hessian: every residual is linear in z and u, so only the dynamics and the
tail are linearised), condenses it onto the inputs and the slack (N + 1
variables) in one code-generated SX function, and solves the dense QP.
"""

from __future__ import annotations

import contextlib
import ctypes
import hashlib
import io
import math
import os
import subprocess
import sys
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import casadi as ca
import numpy as np
import scipy.linalg

from ehopt.model.params import Params
from ehopt.model.servo import STATE_SCALE, Smoothing, servo_model

GAMMA_ROS2 = 1.0 + 1.0 / math.sqrt(2.0)
INTEGRATORS = ("ros2", "rk4")
SCALE = STATE_SCALE["flow"]


@dataclass(frozen=True)
class Weights:
    """Stage and terminal weights of the least-squares NMPC cost.

    Attributes
    ----------
    theta : on the load-angle error theta_load - r [1/rad^2]
    omega : on the scaled motor-speed error (omega - n dr/dt)/100 rad/s [1]
    u : on the input deviation from its steady-state value [1/V^2]
    du : on the input increment u_k - u_{k-1} [1/V^2]
    rho : exact-penalty weight on the overshoot slack (soft constraints) [1/rad]
    """

    theta: float = 2e4
    omega: float = 1.0
    u: float = 1.0
    du: float = 1.0
    rho: float = 1e6

    def __post_init__(self) -> None:
        for name, value in vars(self).items():
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"Weights.{name} = {value} must be finite and >= 0")
        if self.theta <= 0 or self.u + self.du <= 0:
            raise ValueError(
                f"Weights.theta = {self.theta} must be > 0 and u + du = {self.u + self.du} > 0"
            )


@dataclass(frozen=True)
class OCPConfig:
    """Discretisation and constraint choices of the NMPC problem.

    Attributes
    ----------
    dt : sample time Ts [s] (the plant's zero-order hold)
    horizon : number N of shooting intervals
    integrator : ``"ros2"`` (L-stable Rosenbrock, default) or ``"rk4"``
    substeps : integrator steps per interval (default: ros2 1 per ms, rk4 8 per ms)
    smoothing : widths of the smooth prediction model
    weights : cost weights
    constraints : ``"soft"`` (exact L-infinity penalty) or ``"hard"``
    tail_time : length of the terminal brake tail [s] (0: no terminal set)
    tail_steps : number of tail points (geometric grid from Ts)
    tail_model : ``((name, factor), ...)`` parameter changes of the model used for the
        brake tail only: a robust terminal set that assumes weaker braking than the
        nominal model (e.g. ``(("Le", 1.3), ("Tc", 0.7))``); empty = nominal
    lead_time : the no-overshoot rows constrain ``theta_load + lead_time*omega_load``
        [s] (default 2 Ts): a back-off proportional to the speed towards the
        reference, zero at rest (so no final error), that absorbs the one-sample
        lag of the real-time iteration when it rides the constraint while braking
    """

    dt: float = 2e-3
    horizon: int = 20
    integrator: str = "ros2"
    substeps: int | None = None
    smoothing: Smoothing = field(default_factory=Smoothing)
    weights: Weights = field(default_factory=Weights)
    constraints: str = "soft"
    tail_time: float = 0.25
    tail_steps: int = 24
    tail_model: tuple[tuple[str, float], ...] = ()
    lead_time: float | None = None

    def __post_init__(self) -> None:
        if not (math.isfinite(self.dt) and 1e-4 <= self.dt <= 0.05):
            raise ValueError(f"dt = {self.dt} s must lie in [1e-4, 0.05] s")
        if isinstance(self.horizon, bool) or not isinstance(self.horizon, int):
            raise ValueError(f"horizon = {self.horizon!r} must be an integer")
        if not 2 <= self.horizon <= 400:
            raise ValueError(f"horizon = {self.horizon} must lie in 2..400")
        if self.integrator not in INTEGRATORS:
            raise ValueError(f"integrator = {self.integrator!r} must be one of {INTEGRATORS}")
        if self.substeps is not None and not (
            isinstance(self.substeps, int) and 1 <= self.substeps <= 200
        ):
            raise ValueError(f"substeps = {self.substeps!r} must be an integer in 1..200")
        if self.constraints not in ("soft", "hard"):
            raise ValueError(f"constraints = {self.constraints!r} must be 'soft' or 'hard'")
        if not (math.isfinite(self.tail_time) and 0 <= self.tail_time <= 5):
            raise ValueError(f"tail_time = {self.tail_time} s must lie in [0, 5] s")
        for item in self.tail_model:
            if not (
                isinstance(item, tuple)
                and len(item) == 2
                and item[0] in Params.names()
                and isinstance(item[1], (int, float))
                and math.isfinite(item[1])
                and item[1] > 0
            ):
                raise ValueError(
                    f"tail_model entry {item!r} must be (parameter name, positive factor)"
                )
        if self.lead_time is not None and not (
            math.isfinite(self.lead_time) and 0 <= self.lead_time <= 1
        ):
            raise ValueError(f"lead_time = {self.lead_time} s must lie in [0, 1] s")
        if not (isinstance(self.tail_steps, int) and 1 <= self.tail_steps <= 100):
            raise ValueError(f"tail_steps = {self.tail_steps!r} must be an integer in 1..100")

    @property
    def n_substeps(self) -> int:
        """Integrator steps per interval actually used."""
        if self.substeps is not None:
            return self.substeps
        per_ms = 1 if self.integrator == "ros2" else 8
        return max(1, math.ceil(self.dt * 1e3 * per_ms - 1e-9))

    @property
    def lead(self) -> float:
        """Lead time of the no-overshoot rows actually used [s]."""
        return 2 * self.dt if self.lead_time is None else self.lead_time

    @property
    def tail_grid(self) -> np.ndarray:
        """Step lengths [s] of the brake tail: geometric from Ts, summing to tail_time."""
        if self.tail_time <= 0:
            return np.zeros(0)
        m = self.tail_steps
        ratio = _geometric_ratio(self.dt, self.tail_time, m)
        return self.dt * ratio ** np.arange(m) * (self.tail_time / (self.dt * _gsum(ratio, m)))


def _gsum(ratio: float, m: int) -> float:
    return float(m) if abs(ratio - 1) < 1e-12 else (ratio**m - 1) / (ratio - 1)


def _geometric_ratio(h0: float, total: float, m: int) -> float:
    """Ratio q >= 1 with h0 * (1 + q + ... + q^(m-1)) = total (q = 1 if h0*m >= total)."""
    if h0 * m >= total:
        return 1.0
    lo, hi = 1.0, 10.0
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if h0 * _gsum(mid, m) > total:
            hi = mid
        else:
            lo = mid
    return 0.5 * (lo + hi)


# --- prediction model and integrators -----------------------------------------------
def scaled_ode(params: Params, smoothing: Smoothing) -> ca.Function:
    """``f(z, u) -> dz/dt`` of the smooth model on scaled states, parameters folded in.

    The amplifier saturation is the NMPC's hard input bound ``|u| <= u_max``, so
    the model's smooth saturation corner is moved out to ``10*u_max``: left at
    ``u_max`` it would put a kink of width ``smoothing.voltage`` exactly on the
    bound, where the optimal inputs sit, and Gauss-Newton SQP cycles across it.
    """
    model = servo_model("flow", smoothing)
    xdot = ca.substitute(model.xdot, model.t_load, ca.SX(0))
    values = params.with_(u_max=10 * params.u_max).to_vector()
    xdot = ca.substitute(xdot, model.p, ca.DM(values))
    z = ca.SX.sym("z", 4)
    zdot = ca.substitute(xdot, model.x, z * SCALE) / SCALE
    return ca.Function("f_scaled", [z, model.u], [zdot], ["z", "u"], ["zdot"])


def _ros2(f: ca.Function, jac: ca.Function, z, u, h: float, steps: int):
    for _ in range(steps):
        W = ca.SX.eye(4) - GAMMA_ROS2 * h * jac(z, u)
        Wi = ca.inv(W)
        k1 = Wi @ f(z, u)
        k2 = Wi @ (f(z + h * k1, u) - 2 * k1)
        z = z + 1.5 * h * k1 + 0.5 * h * k2
    return z


def _rk4(f: ca.Function, z, u, h: float, steps: int):
    for _ in range(steps):
        k1 = f(z, u)
        k2 = f(z + h / 2 * k1, u)
        k3 = f(z + h / 2 * k2, u)
        k4 = f(z + h * k3, u)
        z = z + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return z


def step_function(f: ca.Function, method: str, h_total: float, steps: int) -> ca.Function:
    """``Phi(z, u) -> z_next``: ``steps`` steps of ``method`` over ``h_total`` [s], u held."""
    z, u = ca.SX.sym("z", 4), ca.SX.sym("u")
    h = h_total / steps
    if method == "ros2":
        jac = ca.Function("jac_f", [z, u], [ca.jacobian(f(z, u), z)])
        z_next = _ros2(f, jac, z, u, h, steps)
    elif method == "rk4":
        z_next = _rk4(f, z, u, h, steps)
    else:
        raise ValueError(f"integrator = {method!r} must be one of {INTEGRATORS}")
    return ca.Function("Phi", [z, u], [z_next], ["z", "u"], ["z_next"])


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


def _setup_model(obj, params: Params, config: OCPConfig) -> None:
    """Attach the pieces both transcriptions share: f, Phi, tail, stage and terminal weights."""
    obj.f = scaled_ode(params, config.smoothing)
    obj.phi = step_function(obj.f, config.integrator, config.dt, config.n_substeps)
    tail_params = params.with_(**{n: k * getattr(params, n) for n, k in config.tail_model})
    f_tail = scaled_ode(tail_params, config.smoothing) if config.tail_model else obj.f
    obj.tail = tail_function(f_tail, params, config.tail_grid)
    obj.n_tail = len(config.tail_grid)
    w = config.weights
    obj.Wz = state_weight(params, w)
    A, B = linearised_step(obj.phi)
    obj.P = terminal_weight(A, B, obj.Wz, w.u if w.u > 0 else w.du)


# --- the real-time-iteration QP ---------------------------------------------------------------
@dataclass
class QPData:
    """One condensed QP ``min 1/2 v'Hv + g'v, lba <= A v <= uba, lbx <= v <= ubx``.

    ``v = [du (N), sigma]``: input corrections [V] and the overshoot slack [rad].
    ``G (N+1, 4, N)`` and ``c (N+1, 4)`` map ``du`` to the scaled state
    corrections, ``dz_k = G_k du + c_k``.
    """

    H: np.ndarray
    g: np.ndarray
    A: np.ndarray
    lba: np.ndarray
    uba: np.ndarray
    lbx: np.ndarray
    ubx: np.ndarray
    G: np.ndarray
    c: np.ndarray


class RTIProblem:
    """Condensed Gauss-Newton QP of the NMPC problem at a guess.

    One MX function builds the QP: the integrator steps and their Jacobians
    at the N nodes (a mapped SX function), the brake tail and its Jacobian,
    and the condensing recursion onto ``v = [du (N), sigma]``; with ``jit``
    it is generated to C and compiled. A second MX function chains it with
    the dense QP solver (a CasADi conic plugin), so one real-time iteration
    is one call from Python.

    Parameters
    ----------
    params : parameters of the prediction model (SI)
    config : discretisation, weights and constraint options
    jit : compile the QP-building function to C (gcc -O2, cached on disk by source hash)
    qp_solver : CasADi conic plugin for the dense QP (``"qpoases"``, ``"daqp"``, ...)
    """

    def __init__(
        self, params: Params, config: OCPConfig, *, jit: bool = False, qp_solver: str = "qpoases"
    ):
        if not ca.has_conic(qp_solver):
            raise ValueError(f"qp_solver = {qp_solver!r} is not available in this CasADi build")
        self.params, self.config = params, config
        _setup_model(self, params, config)
        N = config.horizon
        self.nv, self.nc = N + 1, N + self.n_tail
        self.prepare_fn = self._build_prepare()
        if jit:
            self.prepare_fn = compile_function(self.prepare_fn)
        sp_h, sp_a = ca.Sparsity.dense(self.nv, self.nv), ca.Sparsity.dense(self.nc, self.nv)
        with _quiet_stdout():  # qpOASES prints its licence banner on construction
            self.qp = ca.conic("rti_qp", qp_solver, {"h": sp_h, "a": sp_a}, _qp_options(qp_solver))
        self.qp_solver = qp_solver
        self.step_fn = self._build_step()
        N = config.horizon
        with _quiet_stdout():  # the first evaluation creates the QP solver's memory (banner)
            zeros = [np.zeros((4, N + 1)), np.zeros(N), np.zeros(4), np.zeros((4, N + 1))]
            self.step_fn(*zeros, np.zeros(N), np.zeros(N + 1), 0.0)

    # inputs of both functions, in order
    ARGS = ("zbar", "ubar", "zmeas", "zref", "uref", "side", "uprev")

    def _symbols(self):
        N = self.config.horizon
        shapes = [(4, N + 1), (N, 1), (4, 1), (4, N + 1), (N, 1), (N + 1, 1), (1, 1)]
        return [ca.MX.sym(n, *sh) for n, sh in zip(self.ARGS, shapes, strict=True)]

    def _build_prepare(self) -> ca.Function:
        cfg, w, p = self.config, self.config.weights, self.params
        N = cfg.horizon
        zbar, ubar, zmeas, zref, uref, side, uprev = args = self._symbols()
        zs, us, sd = ca.SX.sym("z", 4), ca.SX.sym("u"), ca.SX.sym("side")
        zn = self.phi(zs, us)
        lin = ca.Function("rti_lin", [zs, us], [zn, ca.jacobian(zn, zs), ca.jacobian(zn, us)])
        znext, Acat, Bcat = lin.map(N)(zbar[:, :N], ubar.T)
        gaps = znext - zbar[:, 1:]
        # condensing: dz_k = G_k du + c_k
        Gk, ck = ca.MX.zeros(4, N), zmeas - zbar[:, 0]
        Gs, cs = [Gk], [ck]
        for k in range(N):
            Ak = Acat[:, 4 * k : 4 * k + 4]
            Gk = Ak @ Gk + Bcat[:, k] @ ca.DM(np.eye(N)[k : k + 1, :])
            ck = Ak @ ck + gaps[:, k]
            Gs.append(Gk)
            cs.append(ck)
        e = zbar + ca.horzcat(*cs) - zref  # (4, N+1) error of the rolled-out guess
        lz = np.sqrt(np.diag(self.Wz)[:2])
        Lp = np.linalg.cholesky(self.P + 1e-12 * np.eye(4)).T
        eye, diff = np.eye(N), np.eye(N) - np.eye(N, k=-1)
        J = ca.vertcat(
            *[ca.DM(np.diag(lz)) @ Gs[k][0:2, :] for k in range(N)],
            ca.DM(math.sqrt(w.u) * eye),
            ca.DM(math.sqrt(w.du) * diff),
            ca.DM(Lp) @ Gs[N],
        )
        u_before = ca.vertcat(uprev, ubar[: N - 1])
        r0 = ca.vertcat(
            ca.vec(ca.DM(np.diag(lz)) @ e[0:2, :N]),
            math.sqrt(w.u) * (ubar - uref),
            math.sqrt(w.du) * (ubar - u_before),
            ca.DM(Lp) @ e[:, N],
        )
        Huu = J.T @ J
        H = ca.blockcat([[Huu, ca.MX.zeros(N, 1)], [ca.MX.zeros(1, N), ca.DM(1e-8)]])
        g = ca.vertcat(J.T @ r0, ca.DM(w.rho))  # the slack enters the cost linearly
        # constraints side*(theta_load - r) - sigma <= 0 on the horizon and the tail
        ls, ll = SCALE[0] / p.n, cfg.lead * SCALE[1] / p.n
        G_theta = ca.vertcat(*[ls * Gs[k][0, :] + ll * Gs[k][1, :] for k in range(1, N + 1)])
        A_rows = [ca.diag(side[1:]) @ G_theta]
        omega_lin = e[1, 1:] + zref[1, 1:]
        uba = [-side[1:] * (ls * e[0, 1:] + ll * omega_lin).T]
        if self.n_tail:
            zs2 = ca.SX.sym("z", 4)
            th = self.tail(zs2, sd)
            tail_lin = ca.Function("rti_tail", [zs2, sd], [th, ca.jacobian(th, zs2)])
            th_t, Jt = tail_lin(zbar[:, N], side[N])
            A_rows.append(side[N] * (Jt @ Gs[N]))
            uba.append(-side[N] * (th_t + Jt @ cs[N] - zref[0, N] * ls))
        A = ca.horzcat(ca.vertcat(*A_rows), -ca.MX.ones(self.nc, 1))
        u_max = p.u_max
        s_hi = 0.0 if cfg.constraints == "hard" else np.inf
        lbx = ca.vertcat(-u_max - ubar, 0.0)
        ubx = ca.vertcat(u_max - ubar, s_hi)
        G = ca.vertcat(*Gs)  # (4(N+1), N), node-major
        c = ca.vertcat(*cs)
        outs = [H, g, A, ca.vertcat(*uba), lbx, ubx, G, c]
        names = ["H", "g", "A", "uba", "lbx", "ubx", "G", "c"]
        return ca.Function("rti_prepare", args, outs, list(self.ARGS), names)

    def _build_step(self) -> ca.Function:
        args = self._symbols()
        H, g, A, uba, lbx, ubx, G, c = self.prepare_fn(*args)
        lba = -np.inf * ca.DM.ones(self.nc, 1)
        sol = self.qp(h=H, g=g, a=A, lba=lba, uba=uba, lbx=lbx, ubx=ubx)
        v = sol["x"]
        N = self.config.horizon
        dz = ca.reshape(G @ v[:N] + c, 4, N + 1)
        # primal infeasibility of the returned point: the QP's own success flag is not
        # reachable through an MX call, and this check does not trust the solver anyway
        viol = ca.mmax(ca.vertcat(A @ v - uba, lbx - v, v - ubx, 0))
        return ca.Function("rti_step", args, [v, dz, viol], list(self.ARGS), ["v", "dz", "viol"])

    def prepare(self, zbar, ubar, zmeas, zref, uref, side, uprev) -> QPData:
        """Condensed QP at the guess ``zbar (4, N+1)``, ``ubar (N,)`` (for inspection/tests).

        Parameters
        ----------
        zmeas : (4,) measured scaled state
        zref : (4, N+1) scaled state reference; uref : (N,) input reference [V]
        side : (N+1,) overshoot side per node (+1, -1 or 0 for none)
        uprev : input applied in the previous sample [V]
        """
        N = self.config.horizon
        H, g, A, uba, lbx, ubx, G, c = (
            np.asarray(o) for o in self.prepare_fn(zbar, ubar, zmeas, zref, uref, side, uprev)
        )
        G = G.reshape(N + 1, 4, N)
        return QPData(
            H,
            g.ravel(),
            A,
            np.full(self.nc, -np.inf),
            uba.ravel(),
            lbx.ravel(),
            ubx.ravel(),
            G,
            c.reshape(N + 1, 4),
        )

    def solve_qp(self, qp: QPData) -> tuple[np.ndarray, bool, str]:
        """Solve one condensed QP: ``(v = [du, sigma], success, status)``; never raises."""
        try:
            sol = self.qp(h=qp.H, g=qp.g, a=qp.A, lba=qp.lba, uba=qp.uba, lbx=qp.lbx, ubx=qp.ubx)
        except RuntimeError as err:
            return np.zeros(self.nv), False, f"QP error: {str(err).strip().splitlines()[-1]}"
        stats = self.qp.stats()
        ok = bool(stats.get("success", False))
        v = np.asarray(sol["x"]).ravel()
        if not np.all(np.isfinite(v)):
            return np.zeros(self.nv), False, "QP returned non-finite values"
        return v, ok, str(stats.get("return_status", "success" if ok else "failed"))

    def iterate(self, zbar, ubar, zmeas, zref, uref, side, uprev, tol: float = 1e-6):
        """One real-time iteration: ``(du (N,), sigma, dz (4, N+1), ok, status)``; never raises."""
        try:
            v, dz, viol = self.step_fn(zbar, ubar, zmeas, zref, uref, side, uprev)
        except RuntimeError as err:
            return None, 0.0, None, False, f"QP error: {str(err).strip().splitlines()[-1]}"
        v, dz, viol = np.asarray(v).ravel(), np.asarray(dz), float(viol)
        if not (np.all(np.isfinite(v)) and np.all(np.isfinite(dz))):
            return None, 0.0, None, False, "QP returned non-finite values"
        if viol > tol * (1 + np.max(np.abs(v))):
            return None, 0.0, None, False, f"QP infeasible (violation {viol:.3g})"
        N = self.config.horizon
        return v[:N], float(v[N]), dz, True, "ok"


@contextlib.contextmanager
def _quiet_stdout():
    """Silence stdout for the duration: Python's (CasADi routes C++ messages there) and fd 1."""
    sys.stdout.flush()
    libc = ctypes.CDLL(None)
    saved = os.dup(1)
    try:
        with open(os.devnull, "w") as devnull, contextlib.redirect_stdout(io.StringIO()):
            os.dup2(devnull.fileno(), 1)
            yield
            libc.fflush(None)  # C stdio buffers still hold the text: flush it to /dev/null
    finally:
        os.dup2(saved, 1)
        os.close(saved)


def _qp_options(name: str) -> dict:
    if name == "qpoases":
        return {"printLevel": "none", "error_on_fail": False, "sparse": False}
    if name == "daqp":
        return {"error_on_fail": False}
    if name == "osqp":
        return {
            "error_on_fail": False,
            "osqp": {"verbose": False, "eps_abs": 1e-8, "eps_rel": 1e-8},
        }
    if name == "hpipm":
        return {"error_on_fail": False, "hpipm": {"warm_start": 0}}
    if name == "qrqp":
        return {"error_on_fail": False, "print_iter": False, "print_header": False}
    return {"error_on_fail": False}


def compile_function(fn: ca.Function) -> ca.Function:
    """``fn`` generated to C, compiled with gcc -O2 and loaded back (cached by source hash).

    Raises RuntimeError if no C compiler works; callers may fall back to ``fn``.
    """
    with tempfile.TemporaryDirectory(prefix="ehopt_cg_") as tmp:
        name = fn.name()
        gen = ca.CodeGenerator(f"{name}.c")
        gen.add(fn)
        gen.generate(tmp + os.sep)
        source = Path(tmp, f"{name}.c").read_bytes()
        digest = hashlib.sha256(source).hexdigest()[:16]
        cache = os.path.join(tempfile.gettempdir(), f"ehopt-jit-{os.getuid()}")
        os.makedirs(cache, exist_ok=True)
        so_file = os.path.join(cache, f"{name}_{digest}.so")
        if not os.path.isfile(so_file):
            part = so_file + f".{os.getpid()}.part"
            cmd = ["gcc", "-O2", "-fPIC", "-shared", "-o", part, os.path.join(tmp, f"{name}.c")]
            try:
                subprocess.run(cmd, check=True, capture_output=True, timeout=600)
            except (OSError, subprocess.SubprocessError) as err:
                raise RuntimeError(f"compiling {name}.c with gcc failed: {err}") from None
            os.replace(part, so_file)  # atomic: concurrent runs never load a partial file
    return ca.external(name, so_file)


# --- the full NLP (converged NMPC) ---------------------------------------------------------------
class NLPProblem:
    """The same OCP as a multiple-shooting NLP for IPOPT (exact Hessian), solved to convergence.

    Parameters
    ----------
    params, config : as for `RTIProblem`
    tol : IPOPT tolerance
    max_iter : IPOPT iteration limit
    """

    def __init__(
        self, params: Params, config: OCPConfig, *, tol: float = 1e-8, max_iter: int = 200
    ):
        self.params, self.config = params, config
        _setup_model(self, params, config)
        w = config.weights
        N = config.horizon
        Z = ca.MX.sym("Z", 4, N + 1)
        U = ca.MX.sym("U", N, 1)
        sigma = ca.MX.sym("sigma")
        zmeas, zref = ca.MX.sym("zmeas", 4), ca.MX.sym("zref", 4, N + 1)
        uref, side, uprev = ca.MX.sym("uref", N), ca.MX.sym("side", N + 1), ca.MX.sym("uprev")
        E = Z - zref
        cost = ca.sum2(ca.sum1(ca.DM(np.diag(self.Wz)) * E[:, :N] ** 2))
        cost += w.u * ca.sumsqr(U - uref)
        cost += w.du * ca.sumsqr(U - ca.vertcat(uprev, U[: N - 1]))
        cost += ca.bilin(ca.DM(self.P), E[:, N], E[:, N])
        cost += w.rho * sigma + 0.5e-8 * sigma**2
        ls, ll = SCALE[0] / params.n, config.lead * SCALE[1] / params.n
        dyn = self.phi.map(N)(Z[:, :N], U.T) - Z[:, 1:]
        over = side[1:] * (E[0, 1:].T * ls + Z[1, 1:].T * ll) - sigma
        g = [Z[:, 0] - zmeas, ca.vec(dyn), over]
        if self.n_tail:
            th_tail = self.tail(Z[:, N], side[N])
            g.append(side[N] * (th_tail - zref[0, N] * ls) - sigma)
        g = ca.vertcat(*g)
        n_eq = 4 * (N + 1)
        self.lbg = np.concatenate([np.zeros(n_eq), np.full(g.numel() - n_eq, -np.inf)])
        self.ubg = np.zeros(g.numel())
        x = ca.vertcat(ca.vec(Z), U, sigma)
        p = ca.vertcat(zmeas, ca.vec(zref), uref, side, uprev)
        opts = {
            "ipopt.print_level": 0,
            "print_time": False,
            "ipopt.sb": "yes",
            "ipopt.tol": tol,
            "ipopt.acceptable_tol": 1e-6,
            "ipopt.max_iter": max_iter,
            "ipopt.warm_start_init_point": "yes",
            "ipopt.mu_init": 1e-3,
            "expand": True,  # SX evaluation: ~10x faster than the MX graph here
        }
        self.solver = ca.nlpsol("nmpc_ipopt", "ipopt", {"x": x, "p": p, "f": cost, "g": g}, opts)
        u_max = params.u_max
        s_hi = 0.0 if config.constraints == "hard" else np.inf
        self.lbx = np.concatenate([np.full(4 * (N + 1), -np.inf), np.full(N, -u_max), [0.0]])
        self.ubx = np.concatenate([np.full(4 * (N + 1), np.inf), np.full(N, u_max), [s_hi]])
        self._lam_g = None
        self._lam_x = None

    def solve(self, zbar, ubar, zmeas, zref, uref, side, uprev):
        """Solve from the guess; ``(Z (4, N+1), U (N,), sigma, ok, status, iterations)``."""
        N = self.config.horizon
        x0 = np.concatenate([np.asarray(zbar).T.ravel(), ubar, [0.0]])
        p = np.concatenate([zmeas, np.asarray(zref).T.ravel(), uref, side, [uprev]])
        args = {
            "x0": x0,
            "p": p,
            "lbx": self.lbx,
            "ubx": self.ubx,
            "lbg": self.lbg,
            "ubg": self.ubg,
        }
        if self._lam_g is not None:
            args["lam_g0"], args["lam_x0"] = self._lam_g, self._lam_x
        try:
            sol = self.solver(**args)
        except RuntimeError as err:
            return None, None, 0.0, False, f"IPOPT error: {str(err).strip().splitlines()[-1]}", 0
        stats = self.solver.stats()
        status = str(stats.get("return_status", "unknown"))
        ok = bool(stats.get("success", False))
        iters = int(stats.get("iter_count", 0))
        x = np.asarray(sol["x"]).ravel()
        if not np.all(np.isfinite(x)):
            return None, None, 0.0, False, "IPOPT returned non-finite values", iters
        if ok:
            self._lam_g, self._lam_x = np.asarray(sol["lam_g"]), np.asarray(sol["lam_x"])
        Z = x[: 4 * (N + 1)].reshape(N + 1, 4).T
        return Z, x[4 * (N + 1) : 4 * (N + 1) + N], float(x[-1]), ok, status, iters
