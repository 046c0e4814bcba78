"""Closed-loop simulation of the servo under the paper's P / PD controller.

The exact model (stiction, hard saturation, deadband) runs on the
event-driven CVODES integrator of `ehopt.sim.hybrid`, or, for a family whose
``exact_integrator`` is ``"dopri5"`` (the differential cylinder), as one compiled
event-driven run (`ehopt.sim.compiled_hybrid`), CVODES being its fallback; a smooth
model (given `Smoothing`) runs on the CVODES integrator without friction events.
"""

from __future__ import annotations

import math
import threading
from functools import lru_cache

import casadi as ca
import numpy as np

from ehopt.model import nonlinear as nl
from ehopt.model.family import EXACT_INTEGRATORS, Family, Smoothing
from ehopt.model.implementation import Implementation
from ehopt.model.paramset import ParamSet as Params
from ehopt.model.presets import family_of
from ehopt.model.references import Reference
from ehopt.sim.compiled_hybrid import (
    N_Q,
    CompiledHybrid,
    reference_inputs,
    reference_key,
    symbolic_reference,
)
from ehopt.sim.events import initial_mode
from ehopt.sim.hybrid import HybridIntegrator, HybridRun, SimulationError
from ehopt.sim.result import (
    CSV_COLUMNS,
    CSV_UNITS,
    MAX_OUTPUT_SAMPLES,
    SimResult,
    output_samples,
    time_grid,
)
from ehopt.sim.sampled import check_position_range, simulate_sampled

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
                bufs = (
                    np.zeros((n, x.shape[1])),
                    np.zeros(n),
                    np.zeros(len(w)),
                    np.zeros(n),
                    np.zeros(n),
                )
                fb, evaluate = fmap.buffer()
                for i in range(3):
                    fb.set_arg(i, memoryview(bufs[i]))
                fb.set_res(0, memoryview(bufs[3]))
                fb.set_res(1, memoryview(bufs[4]))
                entry = self._maps[n] = (fmap, fb, evaluate, bufs)
            _, fb, evaluate, (xb, tb, wb, ucb, usb) = entry
            xb[:], tb[:], wb[:] = x, t, w  # (n, n_states) C-order = x.T column-major, as map wants
            evaluate()
            if fb.ret() != 0:
                raise RuntimeError(f"output evaluation failed (code {fb.ret()})")
            return ucb.copy(), usb.copy()


def absolute_reference(family: Family, P, r):
    """The absolute position reference ``origin + r`` of the relative reference ``r``.

    A family whose references start at 0 (the rotary servo) gets ``r`` itself, the
    same expression as before families existed.
    """
    origin = family.reference_origin(P)
    if isinstance(origin, float) and origin == 0.0:
        return r
    return origin + r


def _affine_voltage(family: Family, model, kp, kd, P, w) -> ca.Function | None:
    """``w -> (u0, du/dx, du/dref, u_max)`` if the controller is affine in (x, ref), else None."""
    r = ca.SX.sym("ref")
    u = family.controller(model.x, absolute_reference(family, P, r), kp, kd, P)
    du_dx, du_dr = ca.jacobian(u, model.x), ca.jacobian(u, r)
    if ca.depends_on(ca.vertcat(du_dx.T, du_dr), ca.vertcat(model.x, r)):
        return None
    u0 = ca.substitute(u, ca.vertcat(model.x, r), ca.SX.zeros(model.x.numel() + 1))
    dense = [ca.densify(v) for v in (u0, du_dx.T, du_dr, P[family.saturation])]
    return ca.Function("u_affine", [w], dense)


def closed_loop_inputs(model, u_cmd) -> tuple[ca.SX, ca.SX]:
    """``(symbols, values)`` to substitute in the open-loop model: u, and a disturbance at 0."""
    if model.disturbance is None:
        return model.u, u_cmd
    return ca.vertcat(model.u, model.disturbance), ca.vertcat(u_cmd, 0)


@lru_cache(maxsize=32)
def _closed_loop(
    family: Family, form: str, smoothing: Smoothing | None, reference: Reference, rtol, atol
):
    """Build (integrator, output function) for one family, model form and reference."""
    model = family.model(smoothing, form)
    P = family.symbols(model.p)
    t, kp, kd = ca.SX.sym("t"), ca.SX.sym("kp"), ca.SX.sym("kd")
    w = ca.vertcat(model.p, kp, kd)
    r = absolute_reference(family, P, reference.expr(t))
    u_cmd = family.controller(model.x, r, kp, kd, P)
    xdot = ca.substitute(model.xdot, *closed_loop_inputs(model, u_cmd))
    rhs = ca.Function("closed_loop", [model.x, t, model.mode, w], [xdot])
    u_max = P[family.saturation]
    if smoothing is None:
        u_sat = nl.saturation(u_cmd, u_max)
        affine = _affine_voltage(family, model, kp, kd, P, w)
    else:
        u_sat = nl.saturation_smooth(u_cmd, u_max, smoothing.voltage)
        affine = None
    out = _Outputs(ca.Function("outputs", [model.x, t, w], [u_cmd, u_sat]), affine)
    integ = HybridIntegrator(
        rhs,
        w.numel(),
        model.state_scale,
        family=family,
        rtol=rtol,
        atol=atol,
        breakpoints=reference.breakpoints,
        events=smoothing is None,
    )
    return model, integ, out


@lru_cache(maxsize=32)
def _compiled_loop(family: Family, form: str, ref_key):
    """``(model, CompiledHybrid, outputs)`` of the exact closed loop, or None (no C compiler,
    or a controller that is not affine). Parameters, gains and the reference's numbers
    are inputs: one library per family, form and reference kind."""
    model = family.model(None, form)
    P = family.symbols(model.p)
    t, kp, kd, q = ca.SX.sym("t"), ca.SX.sym("kp"), ca.SX.sym("kd"), ca.SX.sym("q", N_Q)
    w = ca.vertcat(model.p, kp, kd)
    affine = _affine_voltage(family, model, kp, kd, P, w)
    if affine is None:
        return None
    r = absolute_reference(family, P, symbolic_reference(ref_key, t, q))
    u_cmd = family.controller(model.x, r, kp, kd, P)
    xdot = ca.substitute(model.xdot, *closed_loop_inputs(model, u_cmd))
    rhs = ca.Function("closed_loop", [model.x, t, model.mode, w, q], [xdot])
    compiled = CompiledHybrid.build(rhs, model.state_scale, family)
    return None if compiled is None else (model, compiled, _Outputs(None, affine))


def _compiled_run(family, form, reference, x0, t, w, params, rtol, atol):
    """``((model, HybridRun, outputs), None)`` of the compiled run, or ``(None, reason)``:
    take the CVODES path."""
    parts = _compiled_loop(family, form, reference_key(reference))
    if parts is None:
        return None, "no compiled run (no C compiler, or a controller not affine)"
    model, compiled, out = parts
    mode0 = initial_mode(family.friction, x0, params)
    res, reason = compiled.run(x0, t, w, reference_inputs(reference), params, mode0=mode0,
                               rtol=rtol, atol=atol, breakpoints=reference.breakpoints)  # fmt: skip
    return (None, reason) if res is None else ((model, HybridRun(*res), out), None)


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
    form: str | None = None,
    smoothing: Smoothing | None = None,
    rtol: float = 1e-8,
    atol: float = 1e-9,
    implementation: Implementation | None = None,
    integrator: str | None = None,
) -> SimResult:
    """Simulate the paper's closed loop (the family's controller law) on the servo model.

    Parameters
    ----------
    params : plant parameters (SI); their family (rotary, cylinder, yours) sets the model
    kp, kd : position and velocity-feedback gains (>= 0; kd = 0 is P-control)
    reference : position reference relative to the family's origin (the rotary servo:
        the load angle; the cylinder: the piston position less ``x0``), see
        `ehopt.model.references`
    t_final : end time [s], a multiple of ``dt``
    dt : output sample time [s] (the integrator's own steps are adaptive)
    x0 : (n,) initial state of the chosen form, SI units (default: the family's rest
        state at its origin: zero for the rotary servo)
    form : one of the family's forms (default its first: ``"flow"`` for the rotary
        servo, which also has ``"eq8"``)
    smoothing : None for the exact model, or widths for the smooth model
    rtol, atol : CVODES relative tolerance and absolute tolerance on scaled states
    implementation : the controller as built; None or analog: the paper's continuous
        loop; sampled: `ehopt.sim.sampled.simulate_sampled` (sampled, delayed, converted,
        noisy; exact model, flow form only)
    integrator : the exact model's integrator, ``"cvodes"`` or ``"dopri5"`` (see
        `Family.exact_integrator`; a smooth model always runs on CVODES); None: the
        family's choice. ``rtol``, ``atol`` are its tolerances either way. A compiled
        run that cannot finish (no C compiler, a step limit on a stiff model,
        chattering) is run again on CVODES, which then reports any failure

    Returns
    -------
    SimResult

    Raises
    ------
    ValueError for bad arguments; SimulationError if the integration fails or the
    load leaves the family's position range (the cylinder's stroke), naming the time.
    """
    kp, kd = _check_gain("kp", kp), _check_gain("kd", kd)
    family = family_of(params)
    form = family.forms[0] if form is None else form
    if implementation is not None and implementation.sampled:
        if form != family.forms[0] or smoothing is not None:
            raise ValueError(
                f"a sampled controller runs on the exact model in the {family.forms[0]} form"
            )
        return simulate_sampled(
            params, kp, kd, reference, t_final, implementation, dt=dt, x0=x0, rtol=rtol, atol=atol
        )
    t = time_grid(t_final, dt)
    origin = float(family.reference_origin(params))
    n = family.n_states
    x0 = family.rest_state(params, origin) if x0 is None else np.asarray(x0, dtype=float)
    if x0.shape != (n,) or not np.all(np.isfinite(x0)):
        raise ValueError(f"x0 = {x0!r} must be {n} finite numbers")
    w = np.concatenate([params.to_vector(), [kp, kd]])
    integrator = family.exact_integrator if integrator is None else integrator
    if integrator not in EXACT_INTEGRATORS:
        raise ValueError(f"integrator = {integrator!r}: one of {EXACT_INTEGRATORS}")
    done, reason = None, None
    if smoothing is None and integrator == "dopri5":
        done, reason = _compiled_run(family, form, reference, x0, t, w, params, rtol, atol)
    if done is None:
        model, integ, out = _closed_loop(family, form, smoothing, reference, rtol, atol)
        run = integ.run(x0, t, w, params)
        if reason is not None:
            run.stats["compiled_fallback"] = reason
    else:
        model, run, out = done
    position = family.position_of(run.x, params)
    check_position_range(family, params, t, position)
    ref_t = reference(t)
    u_cmd, u_sat = out(run.x, t, w, ref_t)
    return SimResult(
        t=t,
        x=run.x,
        ref=ref_t if origin == 0.0 else origin + ref_t,
        position=position,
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
        reference_origin=origin,
    )
