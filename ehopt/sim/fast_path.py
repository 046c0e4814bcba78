"""The fast path of the event-driven integrator: one CVODES call per friction phase.

One CVODES call per friction phase over the rest of the horizon. Restarts
dominate the cost of this small stiff system (CVODES begins every call at
order 1 with tiny steps), so they are avoided where the physics allows:

* A stuck phase is integrated *armed* in the direction ``sigma`` the drive
  torque is heading: its right-hand side switches itself to slipping in
  ``sigma`` once ``sigma*D > F_c`` (the friction element's drive and Coulomb
  level; the rotary servo's ``Vm*p_load`` and ``Tc``) or the position has moved,
  a latch.
  Breakaway is continuous in the right-hand side (the acceleration is
  zero on both sides of ``|D| = F_c``), so CVODES integrates across
  it under error control like the saturation corners; its time is
  recovered afterwards from dense sub-samples (see below). A breakaway
  against ``sigma`` is an ordinary exit.
* Stick and reversal *are* discontinuous, so each restarts CVODES. The
  interval holding such an exit is integrated once more from the sample
  before it with 64 sub-samples; the switching time and state come from
  degree-5 polynomial interpolation of those (error ~1e-12 s here), and
  the next phase starts at that time.
* A phase starting between two samples still gets its outputs on the
  sample grid in one call: time is reparametrised as
  ``t(tau) = t_k + dt*tau + delta*phi(tau)`` with ``phi(0) = 1`` and
  ``phi(j) = 0`` at every integer ``j >= 1`` (a damped sinc).
* The first output interval of every call carries the same 64
  sub-samples, so an event right after a phase start (a breakaway from
  rest) needs no second call.

Chunk lengths: the rest of the horizon, then four times the last phase
length once phases have ended (bounds the work spent past an exit).
Anything unexpected (a CVODES failure, a non-finite state, a crossing the
sub-samples do not confirm) drops to the classic path from the last
accepted sample, which then reports failures with its own precise times.
"""

from __future__ import annotations

import math
import os
import shutil
import tempfile
from collections import OrderedDict
from contextlib import nullcontext
from pathlib import Path
from typing import TYPE_CHECKING

import casadi as ca
import numpy as np

from ehopt.cache import build_lock, c_compiler, jit_cache_dir, jit_compiler
from ehopt.cache import jit_name as jit_name_of
from ehopt.model.paramset import ParamSet as Params
from ehopt.sim.events import (
    MAX_EVENTS_PER_SAMPLE,
    STENCIL,
    FallbackError,
    FrictionEvent,
    SimulationError,
    interpolated_root,
    lagrange_weights,
    stencil,
)

if TYPE_CHECKING:  # the owner builds this path; no import at run time (no cycle)
    from ehopt.sim.hybrid import HybridIntegrator

__all__ = ["Buffered", "LongCalls"]

_SUB = 64  # sub-samples of the first output interval of every fast call
_SINC_WIDTH = 1.5  # phi(tau) = sinc(tau) * exp(-(tau/width)^2)
_MAX_SHIFT = 0.6  # sinc map only for delta <= 0.6*dt (dt/dtau > 0 needs delta*min(phi') > -dt)
_FREEZE = 100.0  # a slip phase freezes once s*omega < -FREEZE * (absolute omega tolerance)
_CACHE = 32  # fast-path integrators kept (one per output-grid length)
_JIT_FLAGS = ("-O1", "-ffp-contract=off")  # no FMA contraction: same bits as the interpreter
# Compile an output grid on its third use, if it is long: a compile costs ~0.3 s and
# saves ~15 % of a 2000-sample call, which repeated use (a tuning loop) pays back.
_JIT_AFTER_USES = 3
_JIT_MIN_LENGTH = 256
_THETA_BAND = 1e-12  # [rad] relative theta motion that latches an armed phase as moving
_PREDICT_DT = 1e-6  # [s] Euler look-ahead for the direction a stuck drive torque heads


def _compiled_integrator(name: str, dae: dict, tout: list[float], opts: dict):
    """``ca.integrator(..., cvodes)`` with its functions compiled to C, or None on failure.

    CasADi's jit writes the C source and objects to ``directory``, a private
    temporary folder removed as soon as the library is loaded (Linux keeps it
    mapped); ``jit_name`` derives from the integrator's content (so the object cached by
    `ehopt.cache.jit_compiler` matches; unique without that cache), and a source file
    of that name in the working directory (where CasADi writes it) is removed as well.
    """
    cc = c_compiler()
    if cc is None:
        return None
    tmp = tempfile.mkdtemp(prefix="ehopt_jit_")
    command, lead = jit_compiler(cc)  # objects cached by source (ehopt.cache)
    content = repr((name, str(dae), tout, sorted(opts.items()))) if lead else None
    jit_name = jit_name_of("ehopt_jit", content)
    jit_opts = {
        "jit": True,
        "compiler": "shell",
        "jit_name": jit_name,
        "jit_temp_suffix": False,
        # ehopt removes the files itself once the library is loaded (Linux keeps it
        # mapped); CasADi's own cleanup at unload would then warn about missing files
        "jit_cleanup": False,
        "jit_options": {
            "directory": tmp + os.sep,
            "compiler": command,
            "flags": [*lead, *_JIT_FLAGS],
            "cleanup": False,
        },
    }
    # CasADi writes the source into the working directory under jit_name: processes
    # that build the same integrator there (xdist workers) take turns, so none removes
    # or rewrites the file while another compiles it
    lock = build_lock(jit_cache_dir() / "cc" / jit_name) if lead else nullcontext()
    try:
        with lock:
            try:
                return ca.integrator(name, "cvodes", dae, 0.0, tout, {**opts, **jit_opts})
            except RuntimeError:
                return None
            finally:
                Path(jit_name + ".c").unlink(missing_ok=True)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def _start_map(tau: ca.SX) -> tuple[ca.SX, ca.SX]:
    """``phi(tau)`` and ``phi'(tau)``: phi(0) = 1, phi(j) = 0 at integers j >= 1.

    A damped sinc, ``sin(pi tau)/(pi tau) * exp(-(tau/width)^2)``: smooth, so the
    reparametrised time ``t0 + dt*tau + delta*phi`` adds nothing CVODES must resolve.
    """
    pt = ca.pi * tau
    series = 1 - pt**2 / 6 + pt**4 / 120 - pt**6 / 5040 + pt**8 / 362880
    sinc = ca.if_else(ca.fabs(tau) < 1e-2, series, ca.sin(pt) / pt)
    phi = sinc * ca.exp(-((tau / _SINC_WIDTH) ** 2))
    return phi, ca.jacobian(phi, tau)


def _frozen(Z: np.ndarray) -> bool:
    """Whether two consecutive sub-samples are identical: the armed call's freeze held them."""
    return bool(np.any(np.all(Z[1:] == Z[:-1], axis=1)))


class Buffered:
    """A CasADi Function evaluated in place on numpy buffers (no DM conversions).

    Converting a (4, 2000) DM result to numpy costs about a fifth of a whole
    2 s simulation; `Function.buffer` binds caller-owned arrays instead. For an
    integrator (default layout) ``x0`` and ``p`` are bound and ``xf`` holds the
    states, one row per output time; otherwise ``args``/``res`` are bound in order.
    """

    def __init__(self, fn: ca.Function, n_p: int, inputs: tuple | None = None, outputs=None):
        self.fn = fn
        self.uses = 0
        self.compiled = False
        self.buffer, self.evaluate = fn.buffer()
        if inputs is None:
            self.x0 = np.zeros(fn.nnz_in(0))
            self.p = np.zeros(n_p)
            self.xf = np.zeros((fn.size2_out(0), fn.size1_out(0)))  # rows: output times
            self.buffer.set_arg(0, memoryview(self.x0))
            self.buffer.set_arg(2, memoryview(self.p))
            self.buffer.set_res(0, memoryview(self.xf))
        else:
            self.args = [np.zeros(k) for k in inputs]
            self.res = np.zeros(outputs)
            for i, a in enumerate(self.args):
                self.buffer.set_arg(i, memoryview(a))
            self.buffer.set_res(0, memoryview(self.res))


class LongCalls:
    """The fast path of `HybridIntegrator`: one CVODES call per friction phase.

    Integrator parameters ``p = [mode, sigma, theta0, band, w, t_base, dt, delta]``:
    ``mode = +-1`` slips, ``mode = 0`` with ``sigma = +-1`` is a stuck phase armed
    to break away in ``sigma``, ``mode = 0, sigma = 0`` is purely stuck.
    """

    def __init__(self, owner: HybridIntegrator, rhs: ca.Function, n_w: int, dae: dict):
        self.owner = owner
        self.scale = owner.scale
        self.rhs = rhs
        fr = self.friction = owner.friction
        names = owner.param_names
        self.i_tc = names.index(fr.coulomb)
        self.ip, self.iv = fr.position_state, fr.speed_state
        n_x = len(self.scale)
        z, tau = ca.SX.sym("z", n_x), ca.SX.sym("tau")
        mode, sigma, theta0, band = (ca.SX.sym(s) for s in ("mode", "sigma", "theta0", "band"))
        w = ca.SX.sym("w", n_w)
        t_base, dt, delta = ca.SX.sym("t_base"), ca.SX.sym("dt"), ca.SX.sym("delta")
        phi, dphi = _start_map(tau)
        x = z * self.scale
        if owner.events:
            drive = fr.drive_expr(x, lambda name: w[names.index(name)])
            moving = ca.logic_or(sigma * drive > w[self.i_tc], sigma * (x[self.ip] - theta0) > band)
            m_eff = ca.if_else(mode == 0, ca.if_else(moving, sigma, 0), mode)
            # Past a slip exit the solution is discarded; continuing it (the motor
            # reversing with the wrong friction sign) costs CVODES more than the whole
            # useful run, so freeze it: x' = 0 once s*omega is clearly negative. The
            # margin (100x the absolute omega tolerance) keeps Newton iterates of a motor
            # creeping to rest (omega -> 0+) away from the switch.
            # A breakaway against sigma (an ordinary stuck exit) freezes as well, so that it
            # still shows at the next sample if the drive torque falls back meanwhile.
            reverse = ca.logic_and(mode == 0, -sigma * drive > w[self.i_tc])
            live = ca.logic_and(
                m_eff * x[self.iv] >= -_FREEZE * owner.atol * float(self.scale[self.iv]),
                ca.logic_not(ca.logic_and(reverse, ca.logic_not(moving))),
            )
        else:
            m_eff, live = mode, 1
        p_all = ca.vertcat(mode, sigma, theta0, band, w, t_base, dt, delta)
        # two families: calls starting on a sample (delta = 0) skip the time map, which
        # costs ~15 % of a call in the right-hand side and its Jacobian
        self._dae = {
            False: {
                "x": z,
                "t": tau,
                "p": p_all,
                "ode": live * dt * rhs(x, t_base + dt * tau, m_eff, w) / self.scale,
            },
            True: {
                "x": z,
                "t": tau,
                "p": p_all,
                "ode": live
                * (dt + delta * dphi)
                * rhs(x, t_base + dt * tau + delta * phi, m_eff, w)
                / self.scale,
            },
        }
        self._n_p = int(p_all.numel())
        self._fns: OrderedDict[tuple[int, bool], Buffered] = OrderedDict()
        # the model's right-hand side on numpy buffers, for the direction predictor
        self._rhs_buf = Buffered(rhs, 0, inputs=(n_x, 1, 1, n_w), outputs=n_x)
        self._tau_sub = np.arange(1, _SUB + 1) / _SUB
        # plain modes (classic DAE, p = [mode, w, t0, h]) on SUB sub-samples of one interval
        sub = ca.integrator("sub", "cvodes", dae, 0.0, self._tau_sub.tolist(), owner._opts_fast)
        self._sub = Buffered(sub, int(dae["p"].numel()))
        phi_fn = ca.Function("phi", [tau], [phi])
        self._phi_sub = np.array([float(phi_fn(v)) for v in self._tau_sub])
        self._ladder = sorted({math.ceil(64 * 2 ** (j / 4)) for j in range(60)})
        # A slip exit counts once omega is past zero by more than the absolute tolerance:
        # a motor creeping to rest (omega -> 0+) must not stick on integration noise.
        self.omega_noise = owner.atol * float(self.scale[self.iv])
        self.accepted = 0  # last sample index handed over as final
        self.events_at_accept = 0

    # --- integrators -------------------------------------------------------------
    def _fn(self, length: int, shifted: bool) -> Buffered:
        """Integrator with outputs at tau = 1/SUB, ..., 1 (sub-samples), 2, ..., length.

        Built interpreted; compiled to C on its second use (see `HybridIntegrator`).
        """
        key = (length, shifted)
        entry = self._fns.get(key)
        if entry is None:
            tout = self._tout(length)
            fn = ca.integrator(
                f"long{length}", "cvodes", self._dae[shifted], 0.0, tout, self.owner._opts_fast
            )
            entry = self._fns[key] = Buffered(fn, self._n_p)
            if len(self._fns) > _CACHE:
                self._fns.popitem(last=False)
        else:
            self._fns.move_to_end(key)
        entry.uses += 1
        if entry.uses == _JIT_AFTER_USES and length >= _JIT_MIN_LENGTH and self.owner.jit:
            fn = _compiled_integrator(
                f"long{length}", self._dae[shifted], self._tout(length), self.owner._opts_fast
            )
            if fn is not None:
                entry = self._fns[key] = Buffered(fn, self._n_p)
                entry.uses, entry.compiled = _JIT_AFTER_USES, True
        return entry

    def _tout(self, length: int) -> list[float]:
        return [*self._tau_sub.tolist(), *[float(j) for j in range(2, length + 1)]]

    def _call(self, length, z, mode, sigma, theta0, t_base, dt, delta, w) -> np.ndarray:
        """One CVODES call; (SUB + length - 1, 4) scaled states. FallbackError on failure."""
        self.owner.calls += 1
        entry = self._fn(length, delta != 0.0)
        p = entry.p
        p[0], p[1], p[2], p[3] = mode, sigma, theta0, _THETA_BAND * max(1.0, abs(theta0))
        p[4:-3] = w
        p[-3], p[-2], p[-1] = t_base, dt, delta
        entry.x0[:] = z
        try:
            entry.evaluate()
        except RuntimeError as err:
            raise FallbackError(f"CVODES: {str(err).splitlines()[-1]}") from None
        out = entry.xf.copy()
        if entry.buffer.ret() != 0 or not np.all(np.isfinite(out)):
            raise FallbackError("non-finite state")
        return out

    def _length(self, wanted: int, exact: bool) -> int:
        """Output-grid length to build/use for ``wanted`` samples (ladder unless exact)."""
        if exact or (wanted, False) in self._fns:
            return wanted
        return next(v for v in self._ladder if v >= wanted)

    # --- helpers -----------------------------------------------------------------------
    def _xdot(self, x: np.ndarray, t: float, w) -> np.ndarray:
        """Stuck-mode right-hand side (SI) at ``x``."""
        buf = self._rhs_buf
        buf.args[0][:] = x
        buf.args[1][0], buf.args[2][0] = t, 0.0
        buf.args[3][:] = w
        buf.evaluate()
        return buf.res.copy()

    def _direction(self, z, t: float, w, params: Params) -> int:
        """Sign the drive torque is heading in while stuck (two Euler steps ahead)."""
        x0 = z * self.scale
        x1 = x0 + _PREDICT_DT * self._xdot(x0, t, w)
        x2 = x1 + _PREDICT_DT * self._xdot(x1, t + _PREDICT_DT, w)
        d0 = self.friction.drive(x0, params)
        for v in (self.friction.drive(x2, params) - d0, d0):
            if np.isfinite(v) and v != 0:
                return int(np.sign(v))
        return 1

    def _resolve(self, z_a, t_a: float, t_b: float, mode: int, w) -> tuple[np.ndarray, np.ndarray]:
        """Sub-samples of (t_a, t_b] from (t_a, z_a) in the plain friction ``mode``.

        Integrated without the armed switch and the freeze (the model's modes as the
        classic path has them), so the crossing is a smooth zero of the nodes.
        Returns times (SUB+1,) and scaled states (SUB+1, 4).
        """
        self.owner.calls += 1
        buf = self._sub
        buf.x0[:] = z_a
        buf.p[0], buf.p[1:-2], buf.p[-2], buf.p[-1] = mode, w, t_a, t_b - t_a
        try:
            buf.evaluate()
        except RuntimeError as err:
            raise FallbackError(f"CVODES: {str(err).splitlines()[-1]}") from None
        Z = np.vstack([z_a, buf.xf])
        if buf.buffer.ret() != 0 or not np.all(np.isfinite(Z)):
            raise FallbackError("non-finite state")
        T = np.concatenate([[t_a], t_a + (t_b - t_a) * self._tau_sub])
        T[-1] = t_b
        return T, Z

    @staticmethod
    def _crossing(T: np.ndarray, Z: np.ndarray, g: np.ndarray) -> tuple:
        """First crossing of ``g`` (exited where > 0) between the nodes.

        Returns ``(t_e, z_e)``, ``(None, i)`` when interpolation cannot be trusted
        in the bracket ``(T[i-1], T[i]]``, or ``(None, None)`` without a crossing.
        """
        hits = np.flatnonzero(g > 0)
        if hits.size == 0:
            return None, None
        i = int(hits[0])
        if i == 0:
            return float(T[0]), Z[0].copy()
        t_e = interpolated_root(T, g, i)
        if t_e is None:
            return None, i
        sl = stencil(i, len(T), STENCIL)
        z_e = lagrange_weights(T[sl] - T[i - 1], t_e - T[i - 1]) @ Z[sl]
        return float(t_e), z_e

    def _locate_in(self, T, Z, margin, mode: int, w, depth: int = 0):
        """Crossing of ``margin(Z)`` on the nodes; a doubtful bracket is re-solved finer.

        ``mode`` is the plain friction mode valid on the nodes before the crossing.
        Returns ``(t_e, z_e)`` or None (no crossing).
        """
        t_e, found = self._crossing(T, Z, margin(Z))
        if t_e is not None:
            return t_e, found
        if found is None or depth >= 3:
            return None
        i = found
        T2, Z2 = self._resolve(Z[i - 1], float(T[i - 1]), float(T[i]), mode, w)
        return self._locate_in(T2, Z2, margin, mode, w, depth + 1)

    # --- main loop ---------------------------------------------------------------------
    def run(self, t, w, params: Params, zs, modes, events: list) -> None:
        """Fill ``zs`` (scaled) and ``modes`` from sample 0; FallbackError hands over."""
        owner = self.owner
        n = len(t) - 1
        dt = float(t[1] - t[0])
        tc = self.friction.level(params)
        ip, iv = self.ip, self.iv
        self.accepted, self.events_at_accept = 0, len(events)
        # breakpoints: on the grid (restart there) or inside an interval (classic there)
        bp_grid, bp_inside = [], []
        for b in owner.breakpoints:
            j = (b - t[0]) / dt
            if not (0 < j < n + 1):
                continue
            if abs(j - round(j)) <= 1e-9:
                if 0 < round(j) < n:
                    bp_grid.append(round(j))
            else:
                bp_inside.append(math.floor(j))
        k = 0
        t_s, z_s = float(t[0]), zs[0].copy()
        mode = int(modes[0])
        sigma = self._direction(z_s, t_s, w, params) if (owner.events and mode == 0) else 0
        last_event_interval, same_interval = -1, 0

        def accept(j_last: int, block: np.ndarray, mode_of) -> None:
            # samples k+1 .. k+j_last from block rows 0 .. j_last-1
            zs[k + 1 : k + j_last + 1] = block[:j_last]
            modes[k + 1 : k + j_last + 1] = mode_of

        while k < n:
            end, exact = n, False
            for kb in bp_grid:
                if kb > k and kb < end:
                    end, exact = kb, True
            for ki in bp_inside:
                if ki >= k and ki < end:
                    end, exact = ki, True
            if end == k:
                # the interval (t_k, t_k+1] holds a breakpoint: classic step through it
                z_next, mode = owner._through_sample(
                    z_s, t_s, float(t[k + 1]), mode, w, params, events
                )
                k += 1
                zs[k], modes[k] = z_next, mode
                self.accepted, self.events_at_accept = k, len(events)
                t_s, z_s = float(t[k]), zs[k].copy()
                sigma = self._direction(z_s, t_s, w, params) if mode == 0 else 0
                continue
            limit = end - k  # samples to the next breakpoint (hard) or the horizon end
            wanted = limit
            delta = t_s - float(t[k])
            if delta > _MAX_SHIFT * dt:
                # phase starts late in its interval: one sub-sampled call to the next sample
                length, t_base, h, delta = 1, t_s, float(t[k + 1]) - t_s, 0.0
            else:
                length = self._length(wanted, wanted == n)
                if exact and length > limit:
                    length = limit  # never integrate across a breakpoint
                t_base, h = float(t[k]), dt
                wanted = min(wanted, length)
            # the position held while stuck: scaled (the integrator's state) and in SI (what
            # the armed latch compares x with); the same number where the scale is 1
            theta0_z = float(z_s[ip])
            theta0 = theta0_z * float(self.scale[ip])
            out = self._call(length, z_s, mode, sigma, theta0, t_base, h, delta, w)
            sub_t = t_base + h * self._tau_sub + delta * self._phi_sub
            sub_t[-1] = t[k + 1]
            T0 = np.concatenate([[t_s], sub_t])
            Z0 = np.vstack([z_s, out[:_SUB]])
            block = out[_SUB - 1 : _SUB - 1 + (1 if length == 1 else wanted)]
            m = len(block)
            x = block * self.scale
            # --- scan the samples for exits ---------------------------------------------
            event = None  # (t_e, z_e, mode_before, mode_after, j): exit in interval j
            if not owner.events:
                accept(m, block, mode)
            elif mode != 0:
                hits = np.flatnonzero(mode * x[:, iv] < -self.omega_noise)
                je = int(hits[0]) + 1 if hits.size else None
                if je is None:
                    accept(m, block, mode)
                else:
                    accept(je - 1, block, mode)
                    event = self._exit(je, mode, k, t, t_s, z_s, T0, Z0, block, w, params)
            else:
                drive = self.friction.drive(x, params)
                band = _THETA_BAND * max(1.0, abs(theta0))
                moved = (sigma * drive > tc) | (sigma * (x[:, ip] - theta0) > band)
                reverse = (-sigma * drive > tc) & ~moved
                hb, hr = np.flatnonzero(moved), np.flatnonzero(reverse)
                jb = int(hb[0]) + 1 if hb.size else None
                jr = int(hr[0]) + 1 if hr.size else None
                stuck_end = min(v for v in (jb, jr, m + 1) if v is not None) - 1
                held = block[:stuck_end].copy()
                held[:, ip], held[:, iv] = z_s[ip], 0.0  # exactly at rest (drop CVODES rounding)
                accept(stuck_end, held, 0)
                if jr is not None and (jb is None or jr < jb):
                    # breaks away against sigma: an ordinary stuck exit
                    event = self._exit(jr, 0, k, t, t_s, z_s, T0, Z0, held, w, params)
                elif jb is not None:
                    t_b, z_b = self._breakaway(jb, sigma, k, t, t_s, z_s, T0, Z0, held, w, params)
                    events.append(FrictionEvent(t_b, 0, sigma))
                    slip = x[jb - 1 :, iv] * sigma
                    hits = np.flatnonzero(slip < -self.omega_noise)
                    if hits.size and hits[0] == 0:
                        # it broke away and its slip ended within one output interval
                        # (the freeze kept that exit visible at the sample)
                        event = self._exit(
                            jb, sigma, k, t, t_s, z_s, T0, Z0, held, w, params, left=(t_b, z_b)
                        )
                        hits = hits[:0]
                        mode = sigma
                    je = jb + int(hits[0]) if hits.size else None
                    top = (m if je is None else je - 1) if event is None else jb - 1
                    zs[k + jb : k + top + 1] = block[jb - 1 : top]
                    modes[k + jb : k + top + 1] = sigma
                    mode = sigma
                    if je is not None:
                        event = self._exit(je, sigma, k, t, t_s, z_s, T0, Z0, block, w, params)
            if event is None:
                k += m
                self.accepted, self.events_at_accept = k, len(events)
                t_s, z_s = float(t[k]), zs[k].copy()
                if mode == 0:
                    z_s[ip], z_s[iv] = theta0_z, 0.0
                continue
            # --- an exit: restart at the switching time ------------------------------------
            t_e, z_e, before, after, j = event
            interval = k + j - 1
            same_interval = same_interval + 1 if interval == last_event_interval else 1
            last_event_interval = interval
            if same_interval > MAX_EVENTS_PER_SAMPLE:
                raise SimulationError(
                    f"more than {MAX_EVENTS_PER_SAMPLE} friction events between "
                    f"t = {t[interval]:.6g} s and {t[interval + 1]:.6g} s (stick-slip chattering)",
                    float(t[interval]),
                )
            events.append(FrictionEvent(t_e, before, after))
            k = interval
            if t_e >= t[k + 1]:
                k += 1
                zs[k], modes[k] = z_e, after
            elif t_e <= t[k]:
                zs[k], modes[k] = z_e, after  # crossed within the noise band by sample k
            self.accepted = k
            self.events_at_accept = sum(1 for e in events if e.t <= t[k])
            t_s, z_s, mode = float(max(t_e, t[k])), z_e, after
            sigma = self._direction(z_s, t_s, w, params) if mode == 0 else 0

    def _left(self, j, k, t, t_s, z_s, block) -> tuple[float, np.ndarray]:
        """Time and state at the start of the interval ending at sample k+j."""
        if j == 1:
            return t_s, z_s
        return float(t[k + j - 1]), block[j - 2]

    def _exit(self, j, mode, k, t, t_s, z_s, T0, Z0, block, w, params, left=None):
        """Locate the exit of ``mode`` in the interval ending at sample k+j.

        ``left``: (time, scaled state) to integrate from instead of the interval start.
        """
        t_a, z_a = self._left(j, k, t, t_s, z_s, block) if left is None else left
        if mode == 0:
            z_a = z_a.copy()
            z_a[self.ip], z_a[self.iv] = z_s[self.ip], 0.0
            fr, tc, scale = self.friction, self.friction.level(params), self.scale

            def margin(Z):
                return np.abs(fr.drive(Z, params, scale)) - tc
        else:
            s1, iv = self.scale[self.iv], self.iv

            def margin(Z):
                return -mode * s1 * Z[:, iv]

        found = None
        if j == 1 and mode == 0 and left is None and not _frozen(Z0):
            # the first interval's sub-samples of a stuck phase are plain stuck dynamics,
            # unless the armed call froze them at a breakaway against sigma: a kink there
            # the interpolation must not straddle (a leak moving the drive at rest, as in a
            # differential cylinder, can point the two-step prediction the wrong way)
            found = self._locate_in(T0, Z0, margin, 0, w)
        if found is None:
            T, Z = self._resolve(z_a, t_a, float(t[k + j]), mode, w)
            found = self._locate_in(T, Z, margin, mode, w)
        if found is None:
            raise FallbackError(f"exit of mode {mode} not confirmed by sub-samples")
        t_e, z_e = found
        z_e = z_e.copy()
        z_e[self.iv] = 0.0  # every transition happens at zero sliding speed
        if mode == 0:
            z_e[self.ip] = z_s[self.ip]
        after = self.owner._next_mode(mode, z_e * self.scale, params)
        return t_e, z_e, mode, after, j

    def _breakaway(self, j, sigma, k, t, t_s, z_s, T0, Z0, block, w, params):
        """Time and (scaled) state at which the armed phase broke away in sigma.

        The breakaway lies inside the interval ending at sample k+j; at it the motor
        is still at rest (theta held, omega = 0).
        """
        fr, tc, scale = self.friction, self.friction.level(params), self.scale

        def margin(Z):
            return sigma * fr.drive(Z, params, scale) - tc

        found = None
        if j == 1:
            # sub-samples of the armed call: stuck, then slipping, across a C1 kink;
            # a doubtful bracket is re-solved in plain stuck mode from before the crossing
            found = self._locate_in(T0, Z0, margin, 0, w)
        if found is None:
            t_a, z_a = self._left(j, k, t, t_s, z_s, block)
            T, Z = self._resolve(z_a, t_a, float(t[k + j]), 0, w)
            found = self._locate_in(T, Z, margin, 0, w)
        if found is None:
            raise FallbackError("breakaway not confirmed by sub-samples")
        t_b, z_b = found
        z_b = z_b.copy()
        z_b[self.ip], z_b[self.iv] = z_s[self.ip], 0.0
        return t_b, z_b
