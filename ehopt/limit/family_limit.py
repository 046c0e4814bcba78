"""The physical limit of any family: the minimum 10-90 % rise time of any drive within +-u_max.

With the amplifier voltage u(t) free within ``+-u_max`` (no controller), the
family's smooth twin (`Family.model` with its `Family.default_smoothing`) starts at
rest at the reference origin and must cross 10 % and then 90 % of the step; the
crossing times are decision variables (two free-time phases ``[0, t10]`` and
``[t10, t90]``, the position pinned to 10 % / 90 % of the step at their ends and
below those levels at every node before them: first crossings) and ``t90 - t10``
is minimised; the position never moves behind its start. This is the ``rise`` limit of the rotary servo's
`ehopt.limit.time_optimal` without its braking phase: a lower bound for any
controller's rise time, which is what a design's ratio is measured against.

Transcription: direct multiple shooting, ``n`` intervals per phase, each
integrated by RK4 in ``substeps`` steps on scaled states ``z = x / scale``; u
piecewise constant; IPOPT with exact derivatives. Warm start: full drive in the
step's direction, simulated on the same discretisation. A solve that does not
converge raises `FamilyLimitError` with IPOPT's status.

The optimal drive is replayed open loop on the exact plant (`ehopt.sim.openloop`:
stick/slip friction, hard nonlinearities) and the replay's rise time reported
beside the OCP's: the gap is the smoothing's, stated, not hidden.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import casadi as ca
import numpy as np

from ehopt.model.paramset import ParamSet
from ehopt.model.presets import family_of
from ehopt.sim.metrics import step_metrics
from ehopt.sim.openloop import replay_open_loop

__all__ = ["FamilyLimit", "FamilyLimitError", "family_rise_limit"]


class FamilyLimitError(RuntimeError):
    """The time-optimal OCP did not converge; the message holds IPOPT's status."""


@dataclass(frozen=True)
class FamilyLimit:
    """The minimum rise time of a step of ``amplitude`` and the drive that achieves it.

    Attributes
    ----------
    amplitude : step [the family's position unit], from the reference origin
    rise_time_s, t10_s, t90_s : of the OCP (smooth twin) [s]
    t : (2n+1,) node times [s]; u : (2n,) drive on each interval [V]
    x : (2n+1, n_states) states at the nodes [SI]
    replay_rise_time_s : the exact plant's rise time under the same u(t) [s] (NaN if it
        does not rise)
    status : IPOPT's return status; iterations; wall_time_s
    """

    amplitude: float
    rise_time_s: float
    t10_s: float
    t90_s: float
    t: np.ndarray
    u: np.ndarray
    x: np.ndarray
    replay_rise_time_s: float
    status: str
    iterations: int
    wall_time_s: float

    def to_dict(self) -> dict:
        return {
            "amplitude": self.amplitude,
            "rise_time_s": self.rise_time_s,
            "t10_s": self.t10_s,
            "t90_s": self.t90_s,
            "replay_rise_time_s": self.replay_rise_time_s,
            "status": self.status,
            "iterations": self.iterations,
            "wall_time_s": self.wall_time_s,
        }


def _step_function(family, substeps: int) -> ca.Function:
    """``F(z, u, h, p) -> z+``: RK4 over ``h`` [s] in ``substeps`` steps, scaled states."""
    model = family.model(family.default_smoothing)
    xdot = model.xdot
    if model.disturbance is not None:
        xdot = ca.substitute(xdot, model.disturbance, ca.SX(0))
    scale = family.state_scale
    z, u, h, p = ca.SX.sym("z", len(scale)), model.u, ca.SX.sym("h"), model.p
    f = ca.Function("f", [model.x, u, model.mode, p], [xdot])

    def zdot(zz):
        return f(zz * scale, u, 1.0, p) / scale  # the smooth model ignores the mode

    dt, zk = h / substeps, z
    for _ in range(substeps):
        k1 = zdot(zk)
        k2 = zdot(zk + dt / 2 * k1)
        k3 = zdot(zk + dt / 2 * k2)
        k4 = zdot(zk + dt * k3)
        zk = zk + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return ca.Function("rk4_step", [z, u, h, p], [zk])


def family_rise_limit(
    params: ParamSet, amplitude: float, *, n: int = 30, substeps: int = 4, max_iter: int = 500
) -> FamilyLimit:
    """Minimum 10-90 % rise time of a step of ``amplitude`` (see the module docstring)."""
    if not (math.isfinite(amplitude) and amplitude != 0):
        raise ValueError(f"amplitude = {amplitude!r} must be a finite non-zero step")
    if n < 4 or substeps < 1:
        raise ValueError(f"n = {n}, substeps = {substeps}: need n >= 4 and substeps >= 1")
    wall = time.perf_counter()
    family = family_of(params)
    origin = float(family.reference_origin(params))
    scale = family.state_scale
    x0 = family.rest_state(params, origin)
    u_max = float(getattr(params, family.saturation))
    sign = 1.0 if amplitude > 0 else -1.0
    pos_row = np.asarray(family.position_of(np.eye(len(scale)), params), float) * scale  # dy/dz
    step_fn = _step_function(family, substeps)
    p = params.to_vector()
    levels = (origin + 0.1 * amplitude, origin + 0.9 * amplitude)

    # warm start: full drive towards the target (the sign of u that moves the load that way
    # is the family's: the rotary servo's Ka and Kx are negative), each phase's length from
    # the same discretisation
    h_probe = 5e-4
    drive = sign * u_max
    probe = x0 / scale
    for _ in range(20):
        probe = np.asarray(step_fn(probe, drive, h_probe, p)).ravel()
    if sign * (float(pos_row @ probe) - origin) < 0:
        drive = -drive
    t_guess, z = [], x0 / scale
    path_t, path_z, t_now = [0.0], [z], 0.0
    for target in levels:
        while sign * (float(pos_row @ z) - target) < 0:
            z = np.asarray(step_fn(z, drive, h_probe, p)).ravel()
            t_now += h_probe
            path_t.append(t_now)
            path_z.append(z)
            if t_now > 10.0:
                raise FamilyLimitError("full drive does not reach 90 % of the step within 10 s")
        t_guess.append(t_now)
    t1, t2 = t_guess[0], t_guess[1] - t_guess[0]
    node_t = np.concatenate([np.linspace(0, t1, n + 1), t1 + np.linspace(0, t2, n + 1)[1:]])
    path_z = np.array(path_z)
    guess = np.column_stack([np.interp(node_t, path_t, path_z[:, i]) for i in range(len(scale))])

    opti = ca.Opti()
    T = opti.variable(2)
    U = opti.variable(2 * n)
    Z = opti.variable(len(scale), 2 * n + 1)
    opti.subject_to(Z[:, 0] == x0 / scale)
    for k in range(2 * n):
        h = T[0] / n if k < n else T[1] / n
        opti.subject_to(Z[:, k + 1] == step_fn(Z[:, k], U[k], h, p))
    y = ca.mtimes(ca.DM(pos_row).T, Z)  # (1, 2n+1) positions
    opti.subject_to(y[n] == levels[0])
    opti.subject_to(y[2 * n] == levels[1])
    # first crossings: before t10 the position stays below 10 %, before t90 below 90 %
    # (in the step's direction), and never behind the start
    g = sign * (y - origin)  # progress towards the target [position unit]
    opti.subject_to(g >= -1e-9)
    opti.subject_to(g[:n] <= 0.1 * abs(amplitude))
    opti.subject_to(g[n : 2 * n] <= 0.9 * abs(amplitude))
    opti.subject_to(opti.bounded(-u_max, U, u_max))
    opti.subject_to(opti.bounded(1e-4, T, 10.0))
    opti.minimize(T[1] + 1e-3 * T[0])  # the rise; a little weight on t10 picks the quickest
    opti.set_initial(T, [t1, t2])
    opti.set_initial(U, drive * np.ones(2 * n))
    opti.set_initial(Z, guess.T)
    opti.solver("ipopt", {"print_time": False},
                {"print_level": 0, "max_iter": max_iter, "tol": 1e-9})  # fmt: skip
    try:
        sol = opti.solve()
    except RuntimeError:
        stats = opti.stats()
        raise FamilyLimitError(
            f"time-optimal OCP of a {amplitude:g} step did not converge: IPOPT "
            f"{stats.get('return_status')} after {stats.get('iter_count')} iterations"
        ) from None
    stats = sol.stats()
    t10, rise = (float(v) for v in sol.value(T))
    u = np.asarray(sol.value(U), float).ravel()
    x = (np.asarray(sol.value(Z), float) * scale[:, None]).T
    t_nodes = np.concatenate([np.linspace(0, t10, n + 1), t10 + np.linspace(0, rise, n + 1)[1:]])
    # the exact plant under the same drive, held on for half a rise past t90 so a replay
    # that lags the smooth twin still shows its 90 % crossing
    replay = replay_open_loop(params, np.append(t_nodes, t_nodes[-1] + 0.5 * rise),
                              np.append(u, u[-1]), samples_per_interval=4)  # fmt: skip
    m = step_metrics(replay.t, replay.theta_load, origin + amplitude, y_start=origin)
    return FamilyLimit(
        amplitude=float(amplitude), rise_time_s=rise, t10_s=t10, t90_s=t10 + rise, t=t_nodes,
        u=u, x=x, replay_rise_time_s=float(m.rise_time_s), status=str(stats["return_status"]),
        iterations=int(stats["iter_count"]), wall_time_s=time.perf_counter() - wall,
    )  # fmt: skip
