"""Closed-loop simulation of the servo under the paper's P / PD controller.

The exact model (stiction, hard saturation, deadband) runs on the
event-driven CVODES integrator of `ehopt.sim.hybrid`; a smooth model (given
`Smoothing`) runs on the same integrator without friction events.
"""

from __future__ import annotations

import math
import threading
from functools import lru_cache

import casadi as ca
import numpy as np

from ehopt.model import nonlinear as nl
from ehopt.model.implementation import Implementation
from ehopt.model.params import Params
from ehopt.model.references import Reference
from ehopt.model.servo import Smoothing, controller_voltage, param_symbols, servo_model
from ehopt.sim.hybrid import HybridIntegrator, SimulationError
from ehopt.sim.result import (
    CSV_COLUMNS,
    CSV_UNITS,
    MAX_OUTPUT_SAMPLES,
    SimResult,
    output_samples,
    time_grid,
)
from ehopt.sim.sampled import simulate_sampled

__all__ = [
    "CSV_COLUMNS",
    "CSV_UNITS",
    "MAX_OUTPUT_SAMPLES",
    "SimResult",
    "SimulationError",
    "output_samples",
    "simulate",
    "time_grid",
]


class _Outputs:
    """``outputs(x, t, w) -> (u_cmd, u_sat)`` on a whole trajectory, without DM conversions.

    The controller voltage is affine in the state and the reference, so for the
    exact model (hard saturation) it is evaluated in numpy from coefficients
    taken off the same symbolic expression, ``u = u0(w) + x @ du_dx(w) +
    du_dr(w) * ref(t)``: one small CasADi call per simulation. Otherwise (a
    smooth saturation, or a controller that is not affine) one mapped Function
    per trajectory length is evaluated in place on numpy buffers
    (`Function.buffer`); building the map and converting DMs each call cost more
    than a 2 s simulation itself.
    """

    def __init__(self, fn: ca.Function, affine: ca.Function | None):
        self.fn = fn
        self.affine = affine
        self._maps: dict[int, tuple] = {}
        self._lock = threading.Lock()
        if affine is not None:
            self._w = np.zeros(affine.nnz_in(0))
            self._coef = [np.zeros(affine.nnz_out(i)) for i in range(affine.n_out())]
            self._affine_buffer, self._affine_eval = affine.buffer()
            self._affine_buffer.set_arg(0, memoryview(self._w))
            for i, c in enumerate(self._coef):
                self._affine_buffer.set_res(i, memoryview(c))

    def __call__(self, x: np.ndarray, t: np.ndarray, w: np.ndarray, ref_t: np.ndarray):
        if self.affine is not None:
            with self._lock:
                self._w[:] = w
                self._affine_eval()
                u0, du_dx, du_dr, u_max = (c.copy() for c in self._coef)
            u_cmd = u0[0] + x @ du_dx + du_dr[0] * ref_t
            return u_cmd, np.minimum(np.maximum(u_cmd, -u_max[0]), u_max[0])
        n = len(t)
        with self._lock:
            entry = self._maps.get(n)
            if entry is None:
                if len(self._maps) >= 16:
                    self._maps.pop(next(iter(self._maps)))
                fmap = self.fn.map(f"outputs_{n}", "serial", n, [2], [])  # w shared
                bufs = (np.zeros((n, 4)), np.zeros(n), np.zeros(len(w)), np.zeros(n), np.zeros(n))
                fb, evaluate = fmap.buffer()
                for i in range(3):
                    fb.set_arg(i, memoryview(bufs[i]))
                fb.set_res(0, memoryview(bufs[3]))
                fb.set_res(1, memoryview(bufs[4]))
                entry = self._maps[n] = (fmap, fb, evaluate, bufs)
            _, fb, evaluate, (xb, tb, wb, ucb, usb) = entry
            xb[:], tb[:], wb[:] = x, t, w  # (n, 4) C-order = x.T column-major, as map wants
            evaluate()
            if fb.ret() != 0:
                raise RuntimeError(f"output evaluation failed (code {fb.ret()})")
            return ucb.copy(), usb.copy()


def _affine_voltage(model, kp, kd, P, w) -> ca.Function | None:
    """``w -> (u0, du/dx, du/dref, u_max)`` if the controller is affine in (x, ref), else None."""
    r = ca.SX.sym("ref")
    u = controller_voltage(model.x, r, kp, kd, P)
    du_dx, du_dr = ca.jacobian(u, model.x), ca.jacobian(u, r)
    if ca.depends_on(ca.vertcat(du_dx.T, du_dr), ca.vertcat(model.x, r)):
        return None
    u0 = ca.substitute(u, ca.vertcat(model.x, r), ca.SX.zeros(5))
    dense = [ca.densify(v) for v in (u0, du_dx.T, du_dr, P["u_max"])]
    return ca.Function("u_affine", [w], dense)


@lru_cache(maxsize=32)
def _closed_loop(form: str, smoothing: Smoothing | None, reference: Reference, rtol, atol):
    """Build (integrator, output function) for one model form and reference."""
    model = servo_model(form, smoothing)
    P = param_symbols(model.p)
    t, kp, kd = ca.SX.sym("t"), ca.SX.sym("kp"), ca.SX.sym("kd")
    w = ca.vertcat(model.p, kp, kd)
    u_cmd = controller_voltage(model.x, reference.expr(t), kp, kd, P)
    xdot = ca.substitute(model.xdot, ca.vertcat(model.u, model.t_load), ca.vertcat(u_cmd, 0))
    rhs = ca.Function("closed_loop", [model.x, t, model.mode, w], [xdot])
    if smoothing is None:
        u_sat = nl.saturation(u_cmd, P["u_max"])
        affine = _affine_voltage(model, kp, kd, P, w)
    else:
        u_sat = nl.saturation_smooth(u_cmd, P["u_max"], smoothing.voltage)
        affine = None
    out = _Outputs(ca.Function("outputs", [model.x, t, w], [u_cmd, u_sat]), affine)
    integ = HybridIntegrator(
        rhs,
        w.numel(),
        model.state_scale,
        rtol=rtol,
        atol=atol,
        breakpoints=reference.breakpoints,
        events=smoothing is None,
    )
    return model, integ, out


def _check_gain(name: str, value: float) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.floating, np.integer)):
        raise ValueError(f"{name} = {value!r} is not a number")
    if not math.isfinite(value) or value < 0:
        raise ValueError(f"{name} = {value} must be finite and >= 0")
    return float(value)


def simulate(
    params: Params,
    kp: float,
    kd: float,
    reference: Reference,
    t_final: float,
    *,
    dt: float = 1e-3,
    x0: np.ndarray | None = None,
    form: str = "flow",
    smoothing: Smoothing | None = None,
    rtol: float = 1e-8,
    atol: float = 1e-9,
    implementation: Implementation | None = None,
) -> SimResult:
    """Simulate the closed loop ``u = Ka*(Kp*e1 + Kd*e2)`` on the servo model.

    Parameters
    ----------
    params : plant parameters (SI)
    kp, kd : position and velocity-feedback gains (>= 0; kd = 0 is P-control)
    reference : load-angle reference, see `ehopt.model.references`
    t_final : end time [s], a multiple of ``dt``
    dt : output sample time [s] (the integrator's own steps are adaptive)
    x0 : (4,) initial state of the chosen form, SI units (default: at rest, zero)
    form : ``"flow"`` or ``"eq8"``
    smoothing : None for the exact model, or widths for the smooth model
    rtol, atol : CVODES relative tolerance and absolute tolerance on scaled states
    implementation : the controller as built; None or analog: the paper's continuous
        loop; sampled: `ehopt.sim.sampled.simulate_sampled` (sampled, delayed, converted,
        noisy; exact model, flow form only)

    Returns
    -------
    SimResult

    Raises
    ------
    ValueError for bad arguments; SimulationError if the integration fails.
    """
    kp, kd = _check_gain("kp", kp), _check_gain("kd", kd)
    if implementation is not None and implementation.sampled:
        if form != "flow" or smoothing is not None:
            raise ValueError("a sampled controller runs on the exact model in the flow form")
        return simulate_sampled(
            params, kp, kd, reference, t_final, implementation, dt=dt, x0=x0, rtol=rtol, atol=atol
        )
    t = time_grid(t_final, dt)
    x0 = np.zeros(4) if x0 is None else np.asarray(x0, dtype=float)
    if x0.shape != (4,) or not np.all(np.isfinite(x0)):
        raise ValueError(f"x0 = {x0!r} must be 4 finite numbers")
    model, integ, out = _closed_loop(form, smoothing, reference, rtol, atol)
    w = np.concatenate([params.to_vector(), [kp, kd]])
    run = integ.run(x0, t, w, params)
    ref_t = reference(t)
    u_cmd, u_sat = out(run.x, t, w, ref_t)
    return SimResult(
        t=t,
        x=run.x,
        ref=ref_t,
        theta_load=run.x[:, 0] / params.n,
        u=u_sat,
        u_command=u_cmd,
        modes=run.modes,
        events=run.events,
        state_names=model.state_names,
        state_units=model.state_units,
        kp=kp,
        kd=kd,
        params=params,
        reference=reference,
        form=form,
        smoothing=smoothing,
        success=True,
        message="integration successful",
        stats=run.stats,
        implementation=implementation,
    )
