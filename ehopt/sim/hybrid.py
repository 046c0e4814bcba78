"""Event-driven stick/slip integration of a family's exact servo model with CVODES.

Coulomb friction with stiction is a discontinuity no smooth integrator
should step across. The exact model runs in one friction mode at a time; the
family's friction element (`ehopt.model.family.FrictionElement`) names the
sliding speed v, the driving force or torque D (the rotary servo's ``Vm*p_load``,
a cylinder's ``A_A p_A - A_B p_B - F_ext``) and the Coulomb level F_c:

- slipping with sign s: exits when ``s*v`` turns negative; at ``v = 0``
  the load sticks if ``|D| <= F_c``, else it reverses.
- stuck (v = 0, position fixed): breaks away when ``|D| > F_c``.

All other nonlinearities (saturation, deadband, sqrt flow law) are
continuous and handled by CVODES's error control. Exits are checked on the
output samples, as the classic path always did.

Two paths compute the same trajectories (to the integrator tolerance):

``fast`` (default, `ehopt.sim.fast_path`)
    One CVODES call per friction phase over the rest of the horizon; the
    switching times come from dense sub-samples (`ehopt.sim.events`). Anything
    unexpected drops to the classic path from the last accepted sample.

``classic``
    Output grid in calls of 50 samples; the mode's exit condition is checked
    after each call, the switching time is located by root finding on a
    time-scaled integrator, and the integration restarts in the new mode. A
    subclass that overrides `HybridIntegrator._call` (fault injection) always
    gets this path, since the hook is defined per classic call.

A family whose ``exact_integrator`` is ``"dopri5"`` (the differential cylinder) runs
its exact closed loop as one compiled C call instead (`ehopt.sim.compiled_hybrid`);
this module is then its fallback.
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass

import casadi as ca
import numpy as np
from scipy.optimize import brentq

from ehopt.cache import c_compiler
from ehopt.model.family import Family
from ehopt.model.paramset import ParamSet as Params
from ehopt.sim.events import (
    MAX_EVENTS_PER_SAMPLE,
    FallbackError,
    FrictionEvent,
    SimulationError,
    initial_mode,
)
from ehopt.sim.fast_path import Buffered, LongCalls

__all__ = ["FrictionEvent", "HybridIntegrator", "HybridRun", "SimulationError"]

_CHUNK = 50  # classic path: output samples per CVODES call


@dataclass(frozen=True)
class HybridRun:
    """Raw output of `HybridIntegrator.run`: states (N+1, n) in SI units on ``t``."""

    t: np.ndarray
    x: np.ndarray
    modes: np.ndarray
    events: tuple[FrictionEvent, ...]
    stats: dict


class HybridIntegrator:
    """Integrates ``x' = rhs(x, t, mode, w)`` with stick/slip events.

    Parameters
    ----------
    rhs : CasADi Function ``(x[n], t, mode, w) -> xdot[n]``, SI units
    n_w : length of the run-time parameter vector ``w`` (the family's parameters first)
    scale : (n,) nominal state magnitudes; CVODES integrates ``x / scale``
    family : the servo family: its friction element decides the stick/slip events
    rtol, atol : CVODES tolerances (atol on the scaled states)
    breakpoints : times where the input is discontinuous (integration restarts there)
    events : False for a smooth model (no friction modes)
    max_steps : CVODES step limit per call
    fast : True for the long-call path, False for the classic 50-sample calls;
        None (default): fast, unless a subclass overrides `_call`
    jit : compile a fast-path integrator to C (CasADi's jit, ~0.3 s once) when
        its output grid (>= 256 samples) is used a third time: ~15 % faster calls,
        the same results to the bit; None (default): whenever a C compiler is found
    """

    def __init__(
        self,
        rhs: ca.Function,
        n_w: int,
        scale: np.ndarray,
        *,
        family: Family,
        rtol: float = 1e-8,
        atol: float = 1e-9,
        breakpoints: tuple[float, ...] = (),
        events: bool = True,
        max_steps: int = 100_000,
        fast: bool | None = None,
        jit: bool | None = None,
    ):
        if not (0 < rtol < 1) or not (0 < atol < 1):
            raise ValueError(f"rtol = {rtol}, atol = {atol} must lie in (0, 1)")
        self.scale = np.asarray(scale, dtype=float)
        self.friction = family.friction
        self.param_names = family.params_type.names()
        self.breakpoints = tuple(sorted(breakpoints))
        self.events = events
        self.rtol, self.atol = rtol, atol
        if fast is None:
            fast = type(self)._call is HybridIntegrator._call
        self.fast = bool(fast)
        self.jit = (c_compiler() is not None) if jit is None else bool(jit)
        self._lock = threading.Lock()
        z, tau = ca.SX.sym("z", len(self.scale)), ca.SX.sym("tau")
        mode, w = ca.SX.sym("mode"), ca.SX.sym("w", n_w)
        t0, h = ca.SX.sym("t0"), ca.SX.sym("h")
        xdot = rhs(z * self.scale, t0 + h * tau, mode, w)
        dae = {"x": z, "t": tau, "p": ca.vertcat(mode, w, t0, h), "ode": h * xdot / self.scale}
        # CVODES's own stderr messages are off: a failed call raises SimulationError
        # with the time it failed at, which the caller reports (or records, in sweeps)
        self._opts = {
            "abstol": atol,
            "reltol": rtol,
            "max_num_steps": max_steps,
            "disable_internal_warnings": True,
        }
        self._opts_fast = {**self._opts, "record_time": False}
        grid = [float(k) for k in range(1, _CHUNK + 1)]
        self._grid = ca.integrator("grid", "cvodes", dae, 0.0, grid, self._opts)
        self._one = ca.integrator("one", "cvodes", dae, 0.0, 1.0, self._opts)
        # evaluated in place on numpy buffers: a DM call costs ~3x the CVODES work of one
        # sample; the same computation, so the same bits. The lock guards the buffers
        # (one integrator is shared by every sampled plant of a tolerance pair).
        n_p = int(dae["p"].numel())
        self._buffered = {id(f): Buffered(f, n_p) for f in (self._grid, self._one)}
        self._call_lock = threading.Lock()
        self._long = LongCalls(self, rhs, n_w, dae) if self.fast else None
        self.calls = 0

    # --- integrator calls (classic path) -----------------------------------------
    def _call(self, fn: ca.Function, z, t0: float, h: float, mode: int, w) -> np.ndarray:
        self.calls += 1
        buf = self._buffered.get(id(fn))
        failed: str | None = None
        if buf is None:  # another callable (a subclass injecting faults): the plain call
            try:
                out = np.asarray(fn(x0=z, p=np.concatenate([[mode], w, [t0, h]]))["xf"], float)
            except RuntimeError as err:
                failed = str(err).splitlines()[-1]
        else:
            with self._call_lock:
                buf.x0[:] = z
                buf.p[0], buf.p[1:-2], buf.p[-2], buf.p[-1] = mode, w, t0, h
                try:
                    buf.evaluate()
                    if buf.buffer.ret() != 0:
                        failed = f"return code {buf.buffer.ret()}"
                except RuntimeError as err:
                    failed = str(err).splitlines()[-1]
                out = buf.xf.T.copy()  # (n, output times)
        if failed is not None:
            raise SimulationError(
                f"CVODES failed integrating from t = {t0:.6g} s over {h:.3g} s "
                f"(friction mode {mode}): {failed}",
                t0,
            )
        if not np.all(np.isfinite(out)):
            raise SimulationError(f"non-finite state after t = {t0:.6g} s (mode {mode})", t0)
        if mode == 0 and self.events:
            # stuck: position' = speed = 0 exactly; CVODES's Newton solve leaves ~1e-20 of
            # rounding in both, which would make a motor that never moves look like it crept
            out[self.friction.position_state, :] = z[self.friction.position_state]
            out[self.friction.speed_state, :] = 0.0
        return out

    def _to(self, z, t0: float, t1: float, mode: int, w) -> np.ndarray:
        return self._call(self._one, z, t0, t1 - t0, mode, w)[:, 0]

    # --- friction logic ------------------------------------------------------
    def _exited(self, mode: int, x: np.ndarray, params: Params) -> np.ndarray:
        """Boolean per sample: the mode's exit condition holds (x: (..., n) SI)."""
        fr = self.friction
        if mode == 0:
            return np.abs(fr.drive(x, params)) > fr.level(params)
        return mode * x[..., fr.speed_state] < 0

    def _next_mode(self, mode: int, x: np.ndarray, params: Params) -> int:
        drive = self.friction.drive(x, params)
        if mode != 0 and abs(drive) <= self.friction.level(params):
            return 0
        return int(np.sign(drive))

    def initial_mode(self, x0: np.ndarray, params: Params) -> int:
        """Friction mode at the initial state: slipping if moving or if it breaks away."""
        return initial_mode(self.friction, x0, params)

    def _locate(self, z_a, t_a: float, t_b: float, mode: int, w, params: Params) -> float:
        """Earliest time in (t_a, t_b] at which the mode's exit condition holds."""

        def exited(t: float) -> bool:
            return bool(self._exited(mode, self._to(z_a, t_a, t, mode, w) * self.scale, params))

        fr = self.friction

        def margin_at(x: np.ndarray) -> float:
            if mode == 0:
                return abs(fr.drive(x, params)) - fr.level(params)
            return -mode * x[fr.speed_state]

        def margin(t: float) -> float:
            return margin_at(self._to(z_a, t_a, t, mode, w) * self.scale)

        start = margin_at(z_a * self.scale)
        lo, hi = t_a, t_b
        if start < 0:
            t_root = brentq(margin, t_a, t_b, xtol=1e-14, rtol=4 * np.finfo(float).eps)
            # brentq may land a hair before the crossing: nudge to the exited side.
            lo = t_root
            for nudge in (1e-14, 1e-12, 1e-10):
                t_try = min(t_root + nudge * max(1.0, abs(t_root)), t_b)
                if exited(t_try):
                    return t_try
        # fresh mode change (start == 0) or no nudge sufficed: bisect on the condition
        for _ in range(60):
            if exited(lo) or hi - lo <= 1e-14 * max(1.0, abs(hi)):
                break
            mid = 0.5 * (lo + hi)
            if exited(mid):
                hi = mid
            else:
                lo = mid
        return lo if exited(lo) else hi

    # --- main loop -------------------------------------------------------------
    def run(self, x0: np.ndarray, t: np.ndarray, w: np.ndarray, params: Params) -> HybridRun:
        """Integrate from ``x0`` (SI, (n,)) over the uniform grid ``t`` (N+1,)."""
        with self._lock:  # the integrators' work buffers and call counters are shared
            return self._run(x0, t, w, params)

    def _run(self, x0, t, w, params: Params) -> HybridRun:
        wall = time.perf_counter()
        self.calls = 0
        n = len(t) - 1
        t = np.asarray(t, float)
        w = np.asarray(w, dtype=float)
        z = np.asarray(x0, dtype=float) / self.scale
        mode = self.initial_mode(np.asarray(x0, float), params) if self.events else 1
        if mode == 0:
            z[self.friction.speed_state] = 0.0
        zs = np.empty((n + 1, len(self.scale)))
        zs[0] = z
        modes = np.empty(n + 1, dtype=int)
        modes[0] = mode
        events: list[FrictionEvent] = []
        path, reason = "classic", None
        if self._long is not None:
            path = "fast"
            try:
                self._long.run(t, w, params, zs, modes, events)
            except FallbackError as fb:
                k = self._long.accepted
                path, reason = "fast, then classic", f"from t = {t[k]:.6g} s: {fb.reason}"
                del events[self._long.events_at_accept :]
                self._run_classic(t, w, params, zs, modes, events, k)
        else:
            self._run_classic(t, w, params, zs, modes, events, 0)
        stats = {
            "integrator": "cvodes (BDF), event-driven stick/slip",
            "path": path,
            "rtol": self.rtol,
            "atol_scaled": self.atol,
            "integrator_calls": self.calls,
            "friction_events": len(events),
            "wall_time_s": time.perf_counter() - wall,
        }
        if reason is not None:
            stats["fallback"] = reason
        return HybridRun(t, zs * self.scale, modes, tuple(events), stats)

    def _run_classic(self, t, w, params, zs, modes, events, k: int) -> None:
        """Classic path from sample ``k`` (state ``zs[k]``, mode ``modes[k]``) to the end."""
        n = len(t) - 1
        dt = float(t[1] - t[0])
        z, mode = zs[k].copy(), int(modes[k])
        while k < n:
            m = min(_CHUNK, n - k)
            t_k = float(t[k])
            bps = [b for b in self.breakpoints if t_k < b <= t_k + m * dt]
            block = self._call(self._grid, z, t_k, dt, mode, w).T[:m]
            exited = self._exited(mode, block * self.scale, params) if self.events else np.zeros(m)
            hits = np.flatnonzero(exited)
            j = m if hits.size == 0 else int(hits[0]) + 1  # first sample past an event
            if bps:
                j = max(1, min(j, math.ceil((bps[0] - t_k) / dt - 1e-9)))
            if j == m and hits.size == 0 and not bps:
                zs[k + 1 : k + m + 1] = block
                modes[k + 1 : k + m + 1] = mode
                k += m
                z = block[-1]
                continue
            # keep the samples before the interval holding the event, then step through it
            zs[k + 1 : k + j] = block[: j - 1]
            modes[k + 1 : k + j] = mode
            k += j - 1
            z, mode = self._through_sample(
                zs[k], float(t[k]), float(t[k + 1]), mode, w, params, events
            )
            k += 1
            zs[k], modes[k] = z, mode

    def _through_sample(self, z, t_a: float, t_b: float, mode: int, w, params, events):
        """Integrate one output interval, handling every event and breakpoint inside it."""
        for _ in range(MAX_EVENTS_PER_SAMPLE):
            bps = [b for b in self.breakpoints if t_a < b < t_b]
            t_end = bps[0] if bps else t_b
            z_end = self._to(z, t_a, t_end, mode, w)
            if self.events and self._exited(mode, z_end * self.scale, params):
                t_e = self._locate(z, t_a, t_end, mode, w, params)
                z_e = self._to(z, t_a, t_e, mode, w) if t_e < t_end else z_end
                new = self._next_mode(mode, z_e * self.scale, params)
                z_e = z_e.copy()
                z_e[self.friction.speed_state] = 0.0  # every transition at zero sliding speed
                events.append(FrictionEvent(t_e, mode, new))
                z, t_a, mode = z_e, t_e, new
                continue
            if t_end == t_b:
                return z_end, mode
            z, t_a = z_end, t_end
        raise SimulationError(
            f"more than {MAX_EVENTS_PER_SAMPLE} friction events between t = {t_a:.6g} s "
            f"and {t_b:.6g} s (stick-slip chattering)",
            t_a,
        )
