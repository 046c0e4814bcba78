"""Closed-loop simulation of the servo under the paper's P / PD controller.

The exact model (stiction, hard saturation, deadband) runs on the
event-driven CVODES integrator of `ehopt.sim.hybrid`; a smooth model (given
`Smoothing`) runs on the same integrator without friction events.
"""

from __future__ import annotations

import csv
import math
import threading
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import casadi as ca
import numpy as np

from ehopt.model import nonlinear as nl
from ehopt.model.params import Params
from ehopt.model.references import Reference
from ehopt.model.servo import Smoothing, controller_voltage, param_symbols, servo_model
from ehopt.sim.hybrid import FrictionEvent, HybridIntegrator, SimulationError
from ehopt.sim.metrics import StepMetrics, TrackingMetrics, step_metrics, tracking_metrics

__all__ = ["CSV_COLUMNS", "MAX_OUTPUT_SAMPLES", "SimResult", "SimulationError", "simulate"]

CSV_COLUMNS = ("t", "ref", "theta_load", "omega", "p_load", "q", "u")
CSV_UNITS = ("s", "rad", "rad", "rad/s", "Pa", "m^3/s", "V")
# Output samples one simulation may return: 2 million (e.g. 2000 s at 1 ms) is ~0.2 GB of
# arrays and CSV; longer records need a coarser output step.
MAX_OUTPUT_SAMPLES = 2_000_000


@dataclass(frozen=True)
class SimResult:
    """One closed-loop simulation on a uniform time grid.

    Attributes
    ----------
    t : (N+1,) time [s]
    x : (N+1, 4) states in SI units, named by `state_names`
    ref : (N+1,) load-angle reference [rad]
    theta_load : (N+1,) load angle theta/n [rad]
    u : (N+1,) amplifier voltage after saturation [V]
    u_command : (N+1,) controller output before saturation [V]
    modes : (N+1,) friction mode at each sample (-1, 0 stuck, +1)
    events : stick/slip transitions, in time order
    success : True; a failed integration raises `SimulationError` instead
    stats : integrator statistics (calls, events, wall time, tolerances)
    """

    t: np.ndarray
    x: np.ndarray
    ref: np.ndarray
    theta_load: np.ndarray
    u: np.ndarray
    u_command: np.ndarray
    modes: np.ndarray
    events: tuple[FrictionEvent, ...]
    state_names: tuple[str, ...]
    state_units: tuple[str, ...]
    kp: float
    kd: float
    params: Params
    reference: Reference
    form: str
    smoothing: Smoothing | None
    success: bool
    message: str
    stats: dict

    def step_metrics(self, **kwargs) -> StepMetrics:
        """Step metrics of theta_load against the step reference (see `metrics.step_metrics`)."""
        ref = self.reference
        return step_metrics(
            self.t, self.theta_load, ref.target, y_start=ref.initial, t_step=ref.t_start, **kwargs
        )

    def tracking_metrics(self) -> TrackingMetrics:
        """Tracking error metrics of theta_load against the reference."""
        return tracking_metrics(self.t, self.ref, self.theta_load)

    def to_csv(self, path: str | Path) -> None:
        """Write columns `CSV_COLUMNS` (units `CSV_UNITS`); flow form only."""
        if self.form != "flow":
            raise ValueError(f"CSV export needs the flow form, this result is {self.form!r}")
        table = np.column_stack([self.t, self.ref, self.theta_load, self.x[:, 1:], self.u])
        with Path(path).open("w", newline="") as fh:
            writer = csv.writer(fh)
            writer.writerow(CSV_COLUMNS)
            for row in table:
                writer.writerow([f"{v:.10g}" for v in row])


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


def output_samples(t_final: float, dt: float) -> int:
    """Number of output samples ``t_final/dt + 1``, checked before anything is allocated.

    Raises ValueError for a non-positive or non-finite ``dt`` or ``t_final``, a
    ``t_final`` that is not a multiple of ``dt``, or more than
    `MAX_OUTPUT_SAMPLES` samples (each sample holds the states, the reference
    and the controller output: 10 million would need gigabytes).
    """
    if not (math.isfinite(dt) and dt > 0):
        raise ValueError(f"dt = {dt} s must be positive and finite")
    if not (math.isfinite(t_final) and t_final > 0):
        raise ValueError(f"t_final = {t_final} s must be positive and finite")
    ratio = t_final / dt
    if ratio + 1 > MAX_OUTPUT_SAMPLES:
        raise ValueError(
            f"t_final = {t_final:g} s with dt = {dt:g} s gives {ratio + 1:.4g} output samples; "
            f"at most {MAX_OUTPUT_SAMPLES:,} are allowed (shorten t_final or coarsen dt)"
        )
    n = round(ratio)
    if n < 1 or abs(n * dt - t_final) > 1e-9 * t_final:
        raise ValueError(f"t_final = {t_final} s must be a positive multiple of dt = {dt} s")
    return n + 1


def time_grid(t_final: float, dt: float) -> np.ndarray:
    """Uniform grid ``0, dt, ..., t_final`` (checked by `output_samples`)."""
    return np.arange(output_samples(t_final, dt)) * dt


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

    Returns
    -------
    SimResult

    Raises
    ------
    ValueError for bad arguments; SimulationError if the integration fails.
    """
    kp, kd = _check_gain("kp", kp), _check_gain("kd", kd)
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
    )
