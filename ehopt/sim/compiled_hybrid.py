"""The exact closed loop as one compiled C call: Dormand-Prince 5(4) with stick/slip events.

The CVODES paths of `ehopt.sim.hybrid` spend their time in the integrator's per-step
overhead (about 4 us a step through CasADi's interface on a 5-state model) and in
Python between the calls around each friction event; a differential cylinder sits
on a lightly damped hydraulic mode (~850 rad/s) for the whole second and sticks and
slips dozens of times while it settles. Here the whole event-driven run is C: the
closed-loop right-hand side is CasADi-generated code, appended to a small driver
(``c/hybrid_rk.c``) that integrates with the explicit Dormand-Prince 5(4) pair under
the same tolerances (``rtol``, ``atol`` on the scaled states), locates every exit of
the friction mode on the step's dense output and restarts there, and writes the
output samples. The model is not stiff at the operating points of a servo (its
fastest eigenvalue is the hydraulic mode, within the explicit method's stability
region at the steps its accuracy asks for); where it becomes so, the step limit
stops the run and the caller falls back to CVODES.

The library depends on the family, the model form and the reference *kind* only:
parameters, gains, the reference's numbers (``q = [initial, amplitude, t_start,
frequency_hz]``), tolerances and the time grid are inputs. It is compiled once with
the system C compiler and cached by a hash of its source under ``$EHOPT_CACHE``
(the same folder as `ehopt.sim.shooting`'s compiled functions). A time-series
reference is compiled with its samples.
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import shutil
import subprocess
import tempfile
import threading
import time
from pathlib import Path

import casadi as ca
import numpy as np

from ehopt.cache import build_lock, jit_cache_dir
from ehopt.model.family import Family
from ehopt.model.paramset import ParamSet as Params
from ehopt.model.references import Reference
from ehopt.sim.events import MAX_EVENTS_PER_SAMPLE, FrictionEvent

__all__ = ["CompiledHybrid", "reference_inputs", "reference_key", "symbolic_reference"]

_DRIVER = Path(__file__).with_name("c") / "hybrid_rk.c"
_FLAGS = ("-O2", "-fPIC", "-shared")
_STATUS = {
    1: "step limit reached (the model turned stiff?)",
    2: "step size underflow (a failing or non-finite right-hand side)",
    3: f"more than {MAX_EVENTS_PER_SAMPLE} friction events in one output interval",
    4: "event buffer full",
}
N_Q = 4  # reference inputs: initial, amplitude, t_start, frequency_hz


def reference_key(reference: Reference):
    """What the compiled library depends on: the kind, or a time series itself."""
    return reference if reference.kind == "series" else reference.kind


def reference_inputs(reference: Reference) -> np.ndarray:
    """``q = [initial, amplitude, t_start, frequency_hz]`` of a step, sine or ramp."""
    return np.array(
        [reference.initial, reference.amplitude, reference.t_start, reference.frequency_hz]
    )


def symbolic_reference(key, t: ca.SX, q: ca.SX) -> ca.SX:
    """`Reference.expr` with the numbers of a step, sine or ramp read from ``q``."""
    if key == "step":
        return q[0] + q[1] * (t >= q[2])
    if key == "sine":
        return q[0] + q[1] * ca.sin(2 * np.pi * q[3] * t)
    if key == "ramp":
        return q[0] + q[1] * ca.fmax(t - q[2], 0)
    return key.expr(t)  # a time series: its samples in the expression


def _library(fn: ca.Function, n_x: int) -> Path | None:
    """Shared library of ``fn`` (the scaled right-hand side) and the driver, or None."""
    compiler = shutil.which(os.environ.get("CC", "cc")) or shutil.which("gcc")
    if compiler is None:
        return None
    with tempfile.TemporaryDirectory(prefix="ehopt_hybrid_") as tmp:
        gen = ca.CodeGenerator("ehopt_f.c", {"with_header": False})
        gen.add(fn)
        gen.generate(tmp + os.sep)
        sizes = (
            f"#define EHOPT_NX {n_x}\n#define EHOPT_SZ_ARG {fn.sz_arg()}\n"
            f"#define EHOPT_SZ_RES {fn.sz_res()}\n#define EHOPT_SZ_IW {fn.sz_iw()}\n"
            f"#define EHOPT_SZ_W {fn.sz_w()}\n"
        )
        source = (Path(tmp) / "ehopt_f.c").read_text() + "\n" + sizes + _DRIVER.read_text()
        key = hashlib.sha256((source + " ".join(_FLAGS) + ca.__version__).encode())
        folder = jit_cache_dir()
        lib = folder / f"ehopt_hybrid_{key.hexdigest()[:16]}.so"
        if lib.is_file():
            return lib
        folder.mkdir(parents=True, exist_ok=True)
        with build_lock(lib):  # a concurrent run compiling it: wait, then load its build
            if lib.is_file():
                return lib
            src = Path(tmp) / "hybrid.c"
            src.write_text(source)
            part = Path(tmp) / lib.name
            try:
                subprocess.run([compiler, *_FLAGS, str(src), "-o", str(part), "-lm"],
                               check=True, capture_output=True, timeout=600)  # fmt: skip
            except (OSError, subprocess.SubprocessError):
                return None
            fd, staged = tempfile.mkstemp(dir=folder, suffix=".so.part")  # atomic publish
            os.close(fd)
            shutil.copyfile(part, staged)
            os.replace(staged, lib)
    return lib


_P = ctypes.c_void_p
_ARGTYPES = [
    _P, _P, ctypes.c_int, _P, _P, ctypes.c_int, ctypes.c_int, ctypes.c_int, _P,
    ctypes.c_double, ctypes.c_double, ctypes.c_double, ctypes.c_double, _P, ctypes.c_int,
    ctypes.c_double, ctypes.c_double, ctypes.c_long, ctypes.c_int,
    _P, _P, _P, _P, _P, ctypes.c_int, _P, _P,
]  # fmt: skip


class CompiledHybrid:
    """The exact closed loop ``x' = rhs(x, t, mode, w, q)`` as one compiled event-driven run.

    Parameters
    ----------
    rhs : CasADi Function ``(x[n], t, mode, w, q[4]) -> xdot[n]`` in SI units
    scale : (n,) nominal state magnitudes; the integrator works on ``x / scale``
    family : the servo family (its friction element decides the stick/slip events)

    Build with `CompiledHybrid.build`, which returns None without a working C compiler.
    """

    def __init__(self, lib: Path, scale: np.ndarray, family: Family, build_time_s: float):
        self.scale = np.asarray(scale, dtype=float)
        self.friction = family.friction
        self.library = lib
        self.build_time_s = build_time_s
        self._run = ctypes.CDLL(str(lib)).ehopt_hybrid_run
        self._run.argtypes = _ARGTYPES
        self._run.restype = ctypes.c_int
        self._local = threading.local()  # the C run is reentrant; buffers are per thread

    @classmethod
    def build(cls, rhs: ca.Function, scale: np.ndarray, family: Family) -> CompiledHybrid | None:
        wall = time.perf_counter()
        scale = np.asarray(scale, dtype=float)
        n = len(scale)
        z, t, mode = ca.SX.sym("z", n), ca.SX.sym("t"), ca.SX.sym("mode")
        w, q = ca.SX.sym("w", rhs.nnz_in(3)), ca.SX.sym("q", rhs.nnz_in(4))
        f = ca.Function("ehopt_f", [z, t, mode, w, q], [rhs(z * scale, t, mode, w, q) / scale])
        lib = _library(f, n)
        if lib is None:
            return None
        try:
            return cls(lib, scale, family, time.perf_counter() - wall)
        except (OSError, AttributeError):
            return None

    def run(self, x0, t, w, q, params: Params, *, mode0: int, rtol: float, atol: float,
            breakpoints: tuple[float, ...] = (), max_steps: int | None = None):  # fmt: skip
        """Integrate from ``x0`` (SI) over the uniform grid ``t`` (N+1,).

        Returns ``(t, x (N+1, n) SI, modes, events, stats)``, or ``(None, reason)``
        when the run stopped (step limit, chattering): the caller falls back to CVODES.
        """
        wall = time.perf_counter()
        n_x = len(self.scale)
        t = np.ascontiguousarray(t, dtype=float)
        n = len(t) - 1
        z0 = np.asarray(x0, dtype=float) / self.scale
        if mode0 == 0:
            z0[self.friction.speed_state] = 0.0
        terms, offset = self.friction.coefficients(params)
        dcoef = np.zeros(n_x)
        for i, c in terms:
            dcoef[i] += c * self.scale[i]
        iv = self.friction.speed_state
        zs = np.empty((n + 1, n_x))
        modes = np.empty(n + 1, dtype=np.intc)
        cap = 4 * n + 1000  # events; a fuller buffer stops the run (CVODES takes over)
        buf = getattr(self._local, "events", None)
        if buf is None or len(buf[0]) < cap:
            buf = self._local.events = (np.empty(cap), np.empty(cap, np.intc),
                                        np.empty(cap, np.intc))  # fmt: skip
        ev_t, ev_b, ev_a = buf
        n_ev = np.zeros(1, dtype=np.intc)
        info = np.zeros(4)
        w = np.ascontiguousarray(w, dtype=float)
        q = np.ascontiguousarray(q, dtype=float)
        bps = np.ascontiguousarray(sorted(breakpoints), dtype=float)
        steps = max_steps if max_steps is not None else 100_000 + 200 * n
        code = self._run(
            z0.ctypes.data, t.ctypes.data, n, w.ctypes.data, q.ctypes.data, int(mode0), 1, iv,
            dcoef.ctypes.data, float(offset or 0.0), self.friction.level(params),
            float(self.scale[iv]), atol * float(self.scale[iv]), bps.ctypes.data, len(bps),
            rtol, atol, steps, MAX_EVENTS_PER_SAMPLE, zs.ctypes.data, modes.ctypes.data,
            ev_t.ctypes.data, ev_b.ctypes.data, ev_a.ctypes.data, cap, n_ev.ctypes.data,
            info.ctypes.data,
        )  # fmt: skip
        if code != 0:
            return None, f"compiled run stopped at t = {info[0]:.6g} s: {_STATUS[code]}"
        m = int(n_ev[0])
        events = tuple(FrictionEvent(float(ev_t[j]), int(ev_b[j]), int(ev_a[j])) for j in range(m))
        stats = {
            "integrator": "Dormand-Prince 5(4) (compiled C), event-driven stick/slip",
            "path": "compiled",
            "rtol": rtol,
            "atol_scaled": atol,
            "steps": int(info[1]),
            "rhs_evaluations": int(info[2]),
            "rejected_steps": int(info[3]),
            "friction_events": m,
            "wall_time_s": time.perf_counter() - wall,
        }
        return (t, zs * self.scale, modes.astype(int), events, stats), None
