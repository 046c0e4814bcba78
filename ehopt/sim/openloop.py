"""Exact open-loop replay of a piecewise-constant valve drive on the servo.

An optimal control problem is solved on the smoothed model; what the real
plant does with the same input signal u(t) is a different question. This
module integrates the exact model (stick/slip friction events, hard
saturation, exact deadband and flow law) interval by interval with the
event-driven CVODES integrator of `ehopt.sim.hybrid`, holding u constant on each
interval. There is no feedback, so model differences accumulate (drift).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from functools import lru_cache

import casadi as ca
import numpy as np

from ehopt.model.family import Family
from ehopt.model.paramset import ParamSet as Params
from ehopt.model.presets import family_of
from ehopt.sim.hybrid import FrictionEvent, HybridIntegrator

__all__ = ["OpenLoopRun", "replay_open_loop"]


@dataclass(frozen=True)
class OpenLoopRun:
    """Exact-model response to a piecewise-constant drive.

    Attributes
    ----------
    t : (M+1,) time [s]
    x : (M+1, n) states of the family's exact model, SI units
    position : (M+1,) load position (the family's position output) [rad or m]
    u : (M+1,) amplifier voltage applied on [t_i, t_i+1) (last entry repeated) [V]
    modes : (M+1,) friction mode (-1, 0 stuck, +1)
    events : stick/slip transitions in time order
    stats : integrator calls, event count, wall time
    """

    t: np.ndarray
    x: np.ndarray
    position: np.ndarray
    u: np.ndarray
    modes: np.ndarray
    events: tuple[FrictionEvent, ...]
    stats: dict


@lru_cache(maxsize=8)
def open_loop_integrator(rtol: float, atol: float, family: Family) -> HybridIntegrator:
    """The family's exact servo (no disturbance) driven by the amplifier voltage ``u``.

    Its run-time vector is ``w = [params, u]``; stick/slip events on. One cached
    integrator per tolerance pair and family, shared by the open-loop replay and
    `ehopt.sim.plant`.
    """
    model = family.model(None)
    t = ca.SX.sym("t")
    w = ca.vertcat(model.p, model.u)
    xdot = model.xdot
    if model.disturbance is not None:
        xdot = ca.substitute(xdot, model.disturbance, ca.SX(0))
    rhs = ca.Function("open_loop", [model.x, t, model.mode, w], [xdot])
    return HybridIntegrator(
        rhs, w.numel(), model.state_scale, family=family, rtol=rtol, atol=atol, events=True
    )


def replay_open_loop(
    params: Params,
    t_nodes: np.ndarray,
    u: np.ndarray,
    *,
    x0: np.ndarray | None = None,
    samples_per_interval: int = 8,
    rtol: float = 1e-8,
    atol: float = 1e-9,
) -> OpenLoopRun:
    """Integrate the exact servo under ``u = u[k]`` on ``[t_nodes[k], t_nodes[k+1])``.

    Parameters
    ----------
    params : plant parameters (SI)
    t_nodes : (N+1,) strictly increasing interval boundaries [s]
    u : (N,) amplifier voltage per interval [V] (saturated at ``u_max`` by the plant)
    x0 : (n,) initial state, SI (default: the family's rest state at its reference origin)
    samples_per_interval : output samples per interval (>= 1)
    rtol, atol : CVODES tolerances (atol on scaled states)

    Returns
    -------
    OpenLoopRun

    Raises
    ------
    ValueError for inconsistent shapes; `ehopt.sim.hybrid.SimulationError` if CVODES fails.
    """
    t_nodes = np.asarray(t_nodes, dtype=float)
    u = np.asarray(u, dtype=float).ravel()
    if t_nodes.ndim != 1 or len(t_nodes) != len(u) + 1 or len(u) < 1:
        raise ValueError(f"t_nodes {t_nodes.shape} must have one entry more than u {u.shape}")
    if not np.all(np.diff(t_nodes) > 0) or not np.all(np.isfinite(u)):
        raise ValueError("t_nodes must be strictly increasing and u finite")
    if samples_per_interval < 1:
        raise ValueError(f"samples_per_interval = {samples_per_interval} must be >= 1")
    family = family_of(params)
    if x0 is None:
        x = family.rest_state(params, family.reference_origin(params))
    else:
        x = np.asarray(x0, dtype=float)
    wall = time.perf_counter()
    integ = open_loop_integrator(rtol, atol, family)
    p_vec = params.to_vector()
    ts, xs, us, modes, events = [t_nodes[:1]], [x[None, :]], [], [], []
    calls = 0
    for k, u_k in enumerate(u):
        grid = np.linspace(t_nodes[k], t_nodes[k + 1], samples_per_interval + 1)
        run = integ.run(x, grid, np.concatenate([p_vec, [u_k]]), params)
        calls += run.stats["integrator_calls"]
        if k == 0:
            modes.append(run.modes[:1])
        ts.append(run.t[1:])
        xs.append(run.x[1:])
        modes.append(run.modes[1:])
        us.append(np.full(samples_per_interval, u_k))
        events.extend(run.events)
        x = run.x[-1]
    x_all = np.concatenate(xs)
    u_all = np.concatenate([*us, u[-1:]])
    stats = {
        "integrator": "cvodes (BDF), event-driven stick/slip, interval by interval",
        "rtol": rtol,
        "atol_scaled": atol,
        "integrator_calls": calls,
        "friction_events": len(events),
        "wall_time_s": time.perf_counter() - wall,
    }
    return OpenLoopRun(
        t=np.concatenate(ts),
        x=x_all,
        position=family.position_of(x_all, params),
        u=u_all,
        modes=np.concatenate(modes),
        events=tuple(events),
        stats=stats,
    )
