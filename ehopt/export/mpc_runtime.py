"""The exported C NMPC built and loaded through ctypes: a controller for `run_closed_loop`.

`load_library` opens a built ``libehopt_mpc.so`` (`ehopt.export.mpc`);
`CompiledNMPC` drives it with the controller protocol of
`ehopt.mpc.controller` (``reset(x0, t0)``, ``step(t, x) -> ControlMove``): each
sample it hands the C step the measured state and the reference sampled over
the horizon, ``r(t + k Ts)``, k = 0..N, exactly what a target would. The
C library keeps one controller in static memory: `reset` re-initialises it.
`build_cached` generates the folder for a configuration and builds it once
per source digest in a per-user cache (``$TMPDIR/ehopt-cmpc-<uid>``), with the
phase timers compiled in (``-DEHOPT_MPC_TIMING``). A library built with an
estimator (the measured-output NMPC) has ``ehopt_mpc_step_measured``; one built
without (the full-state NMPC) has not, and `CompiledNMPC` refuses ``measured``
for it.
"""

from __future__ import annotations

import ctypes
import os
import shutil
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ehopt.cache import build_lock
from ehopt.export.mpc import ExportError, build, source_digest, write_sources
from ehopt.model.paramset import ParamSet as Params
from ehopt.model.presets import family_of
from ehopt.model.references import Reference
from ehopt.mpc.controller import ControlMove, MPCConfig
from ehopt.mpc.estimator import EstimatorConfig

__all__ = [
    "CompiledFactory",
    "CompiledNMPC",
    "MEASURED_FUNCTIONS",
    "QP_STATUS",
    "build_cached",
    "compiled_nmpc",
    "compiled_rti_builder",
    "has_measured_step",
    "layout",
    "load_library",
]

QP_STATUS = {
    0: "ok",
    1: "QP iteration limit",
    -1: "QP start infeasible",
    -2: "QP KKT system singular",
    -3: "QP size out of range",
    -4: "QP non-finite values",
    10: "QP point violates its constraints",
}
_DP = ctypes.POINTER(ctypes.c_double)


MEASURED_FUNCTIONS = ("ehopt_mpc_step_measured", "ehopt_mpc_estimate", "ehopt_mpc_outputs")


def load_library(path: Path) -> ctypes.CDLL:
    """Open a built ``libehopt_mpc.so`` and declare its functions' signatures.

    The measured step's functions (`MEASURED_FUNCTIONS`) are declared when the library
    has them (a measured-output export); every other function must be there.
    """
    lib = ctypes.CDLL(str(Path(path).resolve()))
    for name, res, args in (
        ("ehopt_mpc_init", ctypes.c_int, []),
        ("ehopt_mpc_step", ctypes.c_int, [_DP, _DP, _DP]),
        ("ehopt_mpc_free", None, []),
        ("ehopt_mpc_horizon", ctypes.c_int, []),
        ("ehopt_mpc_sample_time", ctypes.c_double, []),
        ("ehopt_mpc_delay_samples", ctypes.c_int, []),
        ("ehopt_mpc_qp_status", ctypes.c_int, []),
        ("ehopt_mpc_qp_iterations", ctypes.c_int, []),
        ("ehopt_mpc_timing", None, [_DP]),
        ("ehopt_mpc_prepare", ctypes.c_int, [_DP]),
        ("ehopt_mpc_feedback", ctypes.c_int, [_DP, _DP]),
        ("ehopt_mpc_step_measured", ctypes.c_int, [_DP, _DP, _DP]),
        ("ehopt_mpc_estimate", None, [_DP]),
        ("ehopt_mpc_outputs", ctypes.c_int, []),
    ):
        if name in MEASURED_FUNCTIONS and not hasattr(lib, name):
            continue  # a full-state export
        fn = getattr(lib, name)
        fn.restype, fn.argtypes = res, args
    return lib


def has_measured_step(lib: ctypes.CDLL) -> bool:
    """Whether a loaded library is a measured-output export (``ehopt_mpc_step_measured``)."""
    return all(hasattr(lib, name) for name in MEASURED_FUNCTIONS)


def build_cached(
    params: Params,
    config: MPCConfig,
    cache_dir: Path | None = None,
    estimator: EstimatorConfig | None = None,
) -> Path:
    """``libehopt_mpc.so`` of ``(params, config, estimator)``, built once per source digest.

    ``estimator``: the EKF of ``ehopt_mpc_step_measured`` (a measured-output library);
    None: a full-state library (``ehopt_mpc_step`` and its split only).

    Raises ExportError if no compiler works, ValueError for a configuration the
    C step cannot implement.
    """
    root = Path(cache_dir or Path(tempfile.gettempdir()) / f"ehopt-cmpc-{os.getuid()}")
    root.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=".build.", dir=root))
    try:
        write_sources(tmp, params, config, estimator=estimator)
        final = root / source_digest(tmp)
        library = final / "libehopt_mpc.so"
        if library.is_file():
            return library
        with build_lock(final):  # a concurrent build of the same digest: wait for it
            if library.is_file():
                return library
            build(tmp, timing=True)
            try:
                os.replace(tmp, final)  # atomic: a reader never sees a partial folder
            except OSError:
                if not library.is_file():
                    raise
        return library
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


class CompiledNMPC:
    """The C step of `ehopt.export.mpc` as a controller (see the module docstring).

    Parameters
    ----------
    library : path of a built ``libehopt_mpc.so``
    reference : load-angle reference; sampled over the horizon every step
    deadline_s : computation deadline [s] for counting misses on the thread's CPU
        time (default: Ts); the C step has no deadline logic, so a late result is
        counted, not replaced
    split : call ``ehopt_mpc_prepare`` (not timed as the solve) then ``ehopt_mpc_feedback``
        (timed: the latency from measurement to u) instead of ``ehopt_mpc_step``
    measured : call ``ehopt_mpc_step_measured`` with the family's measurements
        (``step(t, y)``, y (``ehopt_mpc_outputs()``,), rotary: load angle and motor speed;
        cylinder: piston position and chamber pressures): the estimator + RTI (name
        ``nmpc_measured_c``); the library must be a measured-output export (ValueError
        otherwise)
    n_states : the family's state count n (the estimate has n + 1 entries)
    origin : the family's reference origin [position unit]: the C step takes absolute
        positions, ``reference`` is relative to it (rotary 0, cylinder x0)
    """

    name = "nmpc_rti_c"

    def __init__(
        self,
        library: Path,
        reference: Reference,
        *,
        deadline_s: float | None = None,
        split: bool = False,
        measured: bool = False,
        n_states: int = 4,
        origin: float = 0.0,
    ):
        if split and measured:
            raise ValueError("split and measured: the measured step has no prepare/feedback split")
        self.library = Path(library)
        self.split = split  # ehopt_mpc_prepare before the measurement, then _feedback
        self.measured = measured
        if measured:
            self.name = "nmpc_measured_c"
        self.n_states, self.origin = int(n_states), float(origin)
        self._xhat = (ctypes.c_double * (self.n_states + 1))()
        self.estimates: list[np.ndarray] = []
        self.lib = load_library(self.library)
        self.has_measured = has_measured_step(self.lib)
        if measured and not self.has_measured:
            raise ValueError(
                f"measured: {self.library} is a full-state export without "
                "ehopt_mpc_step_measured (build it with an estimator: the measured-output NMPC)"
            )
        self.reference = reference
        self.N = int(self.lib.ehopt_mpc_horizon())
        self.dt = float(self.lib.ehopt_mpc_sample_time())
        self.delay = int(self.lib.ehopt_mpc_delay_samples())
        self.deadline = self.dt if deadline_s is None else float(deadline_s)
        self._offsets = self.dt * np.arange(self.N + 1)
        self._u = ctypes.c_double()
        self._times = (ctypes.c_double * 3)()
        self.phase_times: list[tuple[float, float, float]] = []
        self.n_outputs = int(self.lib.ehopt_mpc_outputs()) if self.has_measured else 0
        self.reset(np.zeros(self.n_states))

    def reset(self, x0: np.ndarray, t0: float = 0.0) -> None:
        """Re-initialise the C controller (cold start at the next step)."""
        if self.lib.ehopt_mpc_init() != 0:
            raise RuntimeError(f"ehopt_mpc_init of {self.library} failed")
        self.phase_times = []
        self.prepare_times: list[float] = []  # wall time of ehopt_mpc_prepare [s] (split)
        self.estimates = []  # measured: corrected estimates (n + 1,), SI and d

    def step(self, t: float, x: np.ndarray) -> ControlMove:
        """One C real-time iteration at ``t`` [s] with the measured state ``x`` (SI), or with the
        measured outputs ``x`` = y (``n_outputs``,) [SI] for ``measured``."""
        x = np.ascontiguousarray(x, dtype=float)
        want = self.n_outputs if self.measured else self.n_states
        if x.shape != (want,):
            raise ValueError(f"x has shape {x.shape}: the C step reads {want} values")
        r = self.reference(t + self._offsets)
        ref = np.ascontiguousarray(r if self.origin == 0.0 else r + self.origin, dtype=float)
        xp, rp = x.ctypes.data_as(_DP), ref.ctypes.data_as(_DP)
        if self.split:  # preparation first (off the latency path), then the timed feedback
            prep_start = time.perf_counter()
            rc = self.lib.ehopt_mpc_prepare(rp)
            if rc < 0:
                raise RuntimeError(f"ehopt_mpc_prepare returned {rc} at t = {t:g} s")
            self.prepare_times.append(time.perf_counter() - prep_start)
        start, cpu = time.perf_counter(), time.thread_time()
        if self.split:
            rc = self.lib.ehopt_mpc_feedback(xp, ctypes.byref(self._u))
        elif self.measured:
            rc = self.lib.ehopt_mpc_step_measured(xp, rp, ctypes.byref(self._u))
        else:
            rc = self.lib.ehopt_mpc_step(xp, rp, ctypes.byref(self._u))
        elapsed, cpu = time.perf_counter() - start, time.thread_time() - cpu
        if rc < 0:
            raise RuntimeError(f"ehopt_mpc_step returned {rc} at t = {t:g} s (x = {x})")
        if self.measured:
            self.lib.ehopt_mpc_estimate(self._xhat)
            self.estimates.append(np.array(self._xhat))
        self.lib.ehopt_mpc_timing(self._times)
        self.phase_times.append(tuple(self._times))
        qp = int(self.lib.ehopt_mpc_qp_status())
        status = "ok" if rc == 0 else f"fallback: {QP_STATUS.get(qp, f'QP status {qp}')}"
        iters = int(self.lib.ehopt_mpc_qp_iterations())
        late = cpu > self.deadline
        return ControlMove(self._u.value, elapsed, cpu, status, rc == 1, rc == 1, late, iters)


def compiled_nmpc(
    params: Params,
    reference: Reference,
    config: MPCConfig,
    *,
    cache_dir: Path | None = None,
) -> CompiledNMPC:
    """`CompiledNMPC` of ``(params, config)`` through `build_cached`.

    Raises ExportError if the C folder cannot be built (e.g. no compiler).
    """
    library = build_cached(params, config, cache_dir)
    if not library.is_file():
        raise ExportError(f"{library} was not built")
    return CompiledNMPC(library, reference, deadline_s=config.deadline_s, **layout(params))


def layout(params: Params) -> dict:
    """``{"n_states", "origin"}`` of `CompiledNMPC` for the family of ``params``."""
    family = family_of(params)
    return {
        "n_states": family.n_states,
        "origin": float(family.reference_origin(params)),
    }


@dataclass(frozen=True)
class CompiledFactory:
    """``factory(reference, split=False, measured=False) -> CompiledNMPC`` of one built library.

    Picklable (worker processes load the library themselves).
    """

    library: Path
    deadline_s: float | None = None
    n_states: int = 4
    origin: float = 0.0

    def __call__(
        self, reference: Reference, split: bool = False, measured: bool = False
    ) -> CompiledNMPC:
        return CompiledNMPC(
            self.library,
            reference,
            deadline_s=self.deadline_s,
            split=split,
            measured=measured,
            n_states=self.n_states,
            origin=self.origin,
        )


def compiled_rti_builder(
    params: Params, config: MPCConfig, estimator: EstimatorConfig | None = None
):
    """``(controller(reference, split=False, measured=False) -> CompiledNMPC, description)``,
    or ``(None, why not)``.

    For studies that run the RTI as C when they can (`ehopt.mpc.rotary.study.run`,
    `ehopt.mpc.bench.benchmark_mpc`): builds once, returns a factory per reference;
    with ``estimator`` (a measured-output library) ``measured=True`` gives the estimator
    + RTI step (``ehopt_mpc_step_measured``), without it only the full-state step exists.
    """
    from ehopt.export.mpc import EXPAND_MAX_HORIZON, c_compiler

    if c_compiler() is None:
        return None, "Python RTI (no C compiler: gcc and make not on PATH)"
    try:
        library = build_cached(params, config, estimator=estimator)
    except (ExportError, ValueError) as err:
        return None, f"Python RTI (the C step could not be built: {err})"

    make = CompiledFactory(library, config.deadline_s, **layout(params))

    form = (
        "scalar condensing code"
        if config.ocp.horizon <= EXPAND_MAX_HORIZON
        else f"matrix-form condensing (scalar code only up to N = {EXPAND_MAX_HORIZON})"
    )
    return make, (
        "compiled C step (ehopt export mpc: generated linearisation and condensing, "
        f"dense active-set QP; {form}), called through ctypes"
    )
