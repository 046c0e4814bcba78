"""Bang-bang step trajectories: valve fully open, then fully reversed, stop at the target.

The classic guess for a minimum-time problem: accelerate with the largest
drive, switch to the largest reverse drive at the one instant for which the
motor comes to rest exactly at the target, found by root finding on the
switching time. Integrated on the smoothed model (CVODES, scaled states)
with the amplifier limit as the drive level. It is a warm start for
`ehopt.limit.time_optimal`, not an optimum: it ignores the pressure and valve-flow
transients needed to be truly at rest (p_load = q = 0) at the stop.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import casadi as ca
import numpy as np
from scipy.optimize import brentq

from ehopt.model.families.rotary_params import Params
from ehopt.model.families.rotary_servo import STATE_SCALE, servo_model
from ehopt.model.family import Smoothing

__all__ = ["BangBang", "bang_bang_step"]

_SCALE = STATE_SCALE["flow"]
_SAMPLES = 400  # output samples per arc


@dataclass(frozen=True)
class BangBang:
    """One bang-bang step trajectory on the smoothed model.

    Attributes
    ----------
    t : (M,) time [s], from 0 to the stop
    x : (M, 4) flow-form states, SI
    u : (M,) amplifier voltage [V] (``u_acc`` before ``t_switch``, ``-u_acc`` after)
    t_switch, t_stop : switching instant and first rest (omega = 0) after it [s]
    theta_load_stop : load angle at the stop [rad]
    """

    t: np.ndarray
    x: np.ndarray
    u: np.ndarray
    t_switch: float
    t_stop: float
    theta_load_stop: float


@lru_cache(maxsize=8)
def _arc(smoothing: Smoothing) -> ca.Function:
    """CVODES over ``[0, h]`` at constant u, outputs on ``_SAMPLES`` uniform points."""
    model = servo_model("flow", smoothing)
    z, h = ca.SX.sym("z", 4), ca.SX.sym("h")
    xdot = ca.substitute(model.xdot, ca.vertcat(model.x, model.t_load), ca.vertcat(z * _SCALE, 0))
    ode = h * xdot / _SCALE
    dae = {"x": z, "p": ca.vertcat(model.p, model.u, h), "ode": ode}
    grid = [k / _SAMPLES for k in range(1, _SAMPLES + 1)]
    opts = {"abstol": 1e-9, "reltol": 1e-8, "max_num_steps": 100_000}
    return ca.integrator("bang_arc", "cvodes", dae, 0.0, grid, opts)


def _run(F: ca.Function, z0, p_vec, u: float, h: float) -> np.ndarray:
    out = F(x0=z0, p=np.concatenate([p_vec, [u, h]]))["xf"]
    return np.asarray(out).T * _SCALE  # (_SAMPLES, 4) SI


def bang_bang_step(
    params: Params, amplitude: float, smoothing: Smoothing, stop_fraction: float = 1.0
) -> BangBang:
    """Bang-bang trajectory from rest that stops at ``stop_fraction * amplitude``.

    Parameters
    ----------
    params : plant parameters (SI)
    amplitude : signed load-angle step [rad]
    smoothing : widths of the smooth model
    stop_fraction : where to stop, as a fraction of the step (0 < f <= 1)

    Returns
    -------
    BangBang

    Raises
    ------
    ValueError if no switching time reaches the target (never expected for a
    stable plant); RuntimeError from CVODES on integration failure.
    """
    if not (0 < stop_fraction <= 1):
        raise ValueError(f"stop_fraction = {stop_fraction} must lie in (0, 1]")
    F = _arc(smoothing)
    p_vec = params.to_vector()
    p_vec[Params.names().index("u_max")] = 10 * params.u_max  # the drive level is the bound
    s = math.copysign(1.0, amplitude)
    u_acc = s * math.copysign(params.u_max, params.Kx)  # Kx*Vx moves theta towards the target
    goal = abs(amplitude) * stop_fraction * params.n  # motor radians
    # horizon long enough to cover the goal at full drive, doubling until it does
    h_acc = 4 * goal * params.Vm / (abs(params.Kx) * params.u_max) + 0.05
    for _ in range(8):
        acc = _run(F, np.zeros(4), p_vec, u_acc, h_acc)
        if s * acc[-1, 0] >= goal:
            break
        h_acc *= 2
    else:
        raise ValueError(f"full drive never covers {goal:g} motor rad")
    t_acc = h_acc * np.arange(1, _SAMPLES + 1) / _SAMPLES
    h_brake = 0.3

    def braked(t_sw: float):
        z0 = np.array([np.interp(t_sw, t_acc, acc[:, i], left=0.0) for i in range(4)]) / _SCALE
        arc = _run(F, z0, p_vec, -u_acc, h_brake)
        w = s * np.concatenate([[z0[1] * _SCALE[1]], arc[:, 1]])
        k = np.flatnonzero(w <= 0)
        k = int(k[0]) if k.size else len(w) - 1
        t_b = h_brake * np.arange(_SAMPLES + 1) / _SAMPLES
        if k == 0:
            return z0 * _SCALE, arc[:0], 0.0, s * z0[0]
        frac = w[k - 1] / (w[k - 1] - w[k]) if w[k] <= 0 else 1.0
        t_stop = t_b[k - 1] + frac * (t_b[k] - t_b[k - 1])
        th = np.concatenate([[z0[0]], arc[:, 0]])
        return z0 * _SCALE, arc[:k], t_stop, s * (th[k - 1] + frac * (th[k] - th[k - 1]))

    t_hi = float(t_acc[np.flatnonzero(s * acc[:, 0] >= goal)[0]])
    t_sw = brentq(lambda t: braked(t)[3] - goal, 0.0, t_hi, xtol=1e-7)
    x_sw, arc, t_stop, theta_stop = braked(t_sw)
    keep = t_acc < t_sw
    t_b = t_sw + h_brake * np.arange(1, len(arc) + 1) / _SAMPLES
    t = np.concatenate([[0.0], t_acc[keep], [t_sw], t_b])
    x = np.vstack([np.zeros((1, 4)), acc[keep], x_sw[None, :], arc])
    u = np.where(t < t_sw, u_acc, -u_acc)
    return BangBang(t, x, u, float(t_sw), float(t_sw + t_stop), s * theta_stop / params.n)
