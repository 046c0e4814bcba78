"""Compiled fixed-step integrator of the smooth closed loop, for single shooting.

The PD tuning NLP (`ehopt.tuning.gains`) integrates a family's *smooth* closed-loop
model (`ehopt.model.family.Family.model` with smoothing widths, under the family's
``controller``, a step reference from rest at the reference origin) on fixed grids
whose step lengths are decision variables. This module builds that integrator once
per family, as CasADi SX functions of one step on the scaled states
``z = x / Family.state_scale``, with the smoothing widths, parameters, amplitude and
gains as *inputs* (so one compiled function serves every scenario, continuation
stage and design); the start state (the family's rest state) is an input too.
The stiffness figures below are the rotary servo's (Table 1); the cylinder's
pressure modes are of the same kind, and the same scheme serves both.

Scheme, chosen by measurement (see ``results/benchmark.json`` and
``tests/test_tune.py``): the closed loop is stiff. The pressure mode relaxes
at ``4*Kh*(Le + dQ/dp)/Vc`` = 7.6e3 rad/s at rest and 1.1e4 rad/s at half
the supply pressure (the sqrt flow law adds to the leakage), the valve lag
at 1/tau = 435 rad/s, and the smooth Coulomb friction adds ``Tc/(w*J)``
(6.6e3 rad/s for w = 0.01 rad/s) near zero speed. Explicit RK4 is stable
only for h < 2.8/|lambda|, i.e. below ~0.25 ms at Table 1 and lower for
lower Ps or narrower friction widths (measured: RK4 at 0.2 ms diverges at
Ps = 40 bar). The default is therefore RODAS3 (Sandu et al. / Hairer-Wanner
form, 4 stages, order 3, L-stable and stiffly accurate): one n x n linear solve
per stage with the exact Jacobian, eliminated symbolically without pivoting
(the matrix ``I/(gamma*h) - J`` has positive pivots for this loop). At
h = 0.5 ms it matches CVODES (rtol 1e-11) to ~1e-5 rad and its step is stable
for any stiffness. RK4 stays available for comparison.

Derivatives for the NLP are *exact derivatives of the discrete map*, carried
forward through the steps (no AD through the long MX graph, which CasADi
evaluates 20-100x slower than the map itself): the first-order step also
returns ``S = dz/dtheta`` and the second-order step ``Q = d2z/dtheta2`` for
``theta = (kp, kd, theta_3, theta_4)``, where the step length ``h`` is an
affine function of theta given per step by ``dh = dh/dtheta``. Each step is
built by Taylor-mode differentiation: ``z(d) = z + S d + Q[d, d]/2`` is
pushed through one step and differentiated at ``d = 0``.
"""

from __future__ import annotations

import hashlib
import math
import os
import shutil
import subprocess
import tempfile
import time
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path

import casadi as ca
import numpy as np

from ehopt.cache import build_lock, jit_cache_dir
from ehopt.model import nonlinear as nl
from ehopt.model.families import ROTARY
from ehopt.model.family import Family, Smoothing
from ehopt.model.paramset import ParamSet
from ehopt.model.presets import family_of

__all__ = [
    "N_THETA",
    "SCHEMES",
    "FixedStepResult",
    "Shooter",
    "shooter",
    "simulate_fixed_step",
    "widths_vector",
]

SCHEMES = ("rodas3", "rk4")
N_THETA = 4  # sensitivity directions: kp, kd and two segment-time variables
N_SYM = N_THETA * (N_THETA + 1) // 2  # upper-triangle entries of a symmetric 4x4
PAIRS = tuple((a, b) for a in range(N_THETA) for b in range(a, N_THETA))
WIDTH_NAMES = ("voltage", "flow", "pressure_ratio", "speed")

# RODAS3 in the Hairer-Wanner form: (I/(gamma h) - J) U_i = f(z + sum a_ij U_j) + sum c_ij/h U_j,
# z+ = z + sum m_i U_i.
_RODAS3 = {
    "gamma": 0.5,
    "a": ((0, 0, 0), (0, 0, 0), (2, 0, 0), (2, 0, 1)),
    "c": ((0, 0, 0), (4, 0, 0), (1, -1, 0), (1, -1, -8 / 3)),
    "m": (2.0, 0.0, 1.0, 1.0),
}


@dataclass(frozen=True)
class _SymbolicWidths:
    """Smoothing widths as CasADi symbols (duck-types `Smoothing` for a family's ``build``)."""

    voltage: ca.SX
    flow: ca.SX
    pressure_ratio: ca.SX
    speed: ca.SX


def widths_vector(smoothing: Smoothing) -> np.ndarray:
    """Widths of ``smoothing`` in the order `WIDTH_NAMES`, shape (4,)."""
    return np.array([getattr(smoothing, name) for name in WIDTH_NAMES], dtype=float)


def _symbols(family: Family):
    z = ca.SX.sym("z", family.n_states)
    h, amp, kp, kd = (ca.SX.sym(n) for n in ("h", "amp", "kp", "kd"))
    p, w = ca.SX.sym("p", len(family.params_type.names())), ca.SX.sym("w", 4)
    return z, h, amp, kp, kd, p, w


def _closed_loop_expr(family: Family, z, amp, kp, kd, p, w):
    """Scaled state derivative and amplifier output of the smooth closed loop.

    The model is the family's first state form with symbolic widths; the reference is
    the step ``amp`` from the family's reference origin (a rotary origin of 0 adds
    nothing to the expression).
    """
    model = family.model(_SymbolicWidths(*(w[i] for i in range(4))))
    P = family.symbols(model.p)
    scale = family.state_scale
    x = z * scale
    origin = family.reference_origin(P)
    r = amp if isinstance(origin, (int, float)) and origin == 0 else origin + amp
    u_cmd = family.controller(x, r, kp, kd, P)
    if model.disturbance is not None:  # e.g. the rotary servo's load torque: none in closed loop
        inputs, values = ca.vertcat(model.x, model.u, model.disturbance), ca.vertcat(x, u_cmd, 0)
    else:
        inputs, values = ca.vertcat(model.x, model.u), ca.vertcat(x, u_cmd)
    xdot = ca.substitute(model.xdot, inputs, values)
    xdot = ca.substitute(xdot, model.p, p)
    u_sat = nl.saturation_smooth(u_cmd, P[family.saturation], w[0])
    u_sat = ca.substitute(u_sat, model.p, p)
    return xdot / scale, u_sat


def _solve_no_pivot(M: ca.SX, b: ca.SX) -> ca.SX:
    """Solve ``M x = b`` (n x n) by Gaussian elimination without pivoting.

    Structural zeros of M stay out of the expression (CasADi folds ``0*x``),
    so this is several times smaller than ``ca.solve`` on SX, and so are its
    derivatives. Valid here because ``I/(gamma*h) - J`` has positive pivots
    (checked for each family's loop in ``tests/test_tune.py``).
    """
    n = M.shape[0]
    A = [[M[i, j] for j in range(n)] for i in range(n)]
    r = [b[i] for i in range(n)]
    for k in range(n):
        for i in range(k + 1, n):
            if ca.SX(A[i][k]).is_zero():
                continue
            factor = A[i][k] / A[k][k]
            for j in range(k + 1, n):
                A[i][j] = A[i][j] - factor * A[k][j]
            r[i] = r[i] - factor * r[k]
    x = [None] * n
    for i in reversed(range(n)):
        acc = r[i]
        for j in range(i + 1, n):
            if not ca.SX(A[i][j]).is_zero():
                acc = acc - A[i][j] * x[j]
        x[i] = acc / A[i][i]
    return ca.vertcat(*x)


def _step_expr(family: Family, scheme: str, z, h, amp, kp, kd, p, w):
    n = family.n_states
    f = ca.Function(
        "f", [z, amp, kp, kd, p, w], [_closed_loop_expr(family, z, amp, kp, kd, p, w)[0]]
    )

    def rhs(zz):
        return f(zz, amp, kp, kd, p, w)

    if scheme == "rk4":
        k1 = rhs(z)
        k2 = rhs(z + h / 2 * k1)
        k3 = rhs(z + h / 2 * k2)
        k4 = rhs(z + h * k3)
        return z + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    tab = _RODAS3
    jac = ca.densify(ca.jacobian(rhs(z), z))
    M = ca.SX.eye(n) / (tab["gamma"] * h) - jac
    stages: list[ca.SX] = []
    for i in range(4):
        zi, corr = z, ca.SX.zeros(n)
        for j in range(i):
            zi = zi + tab["a"][i][j] * stages[j]
            corr = corr + tab["c"][i][j] / h * stages[j]
        stages.append(_solve_no_pivot(M, rhs(zi) + corr))
    return z + sum((tab["m"][i] * stages[i] for i in range(4)), ca.SX.zeros(n))


def _prefix(family: Family) -> str:
    """Function-name prefix: ``cl`` for the rotary servo (its cached libraries keep their
    names), ``cl_<family>`` for any other family."""
    return "cl" if family is ROTARY else f"cl_{family.name}"


def _build_functions(family: Family, scheme: str) -> dict[str, ca.Function]:
    """The step, its first- and second-order sensitivity versions, the output map."""
    if scheme not in SCHEMES:
        raise ValueError(f"scheme = {scheme!r} must be one of {SCHEMES}")
    n = family.n_states
    pre = _prefix(family)
    z, h, amp, kp, kd, p, w = _symbols(family)
    step = ca.Function(
        f"{pre}_step_{scheme}",
        [z, h, amp, kp, kd, p, w],
        [_step_expr(family, scheme, z, h, amp, kp, kd, p, w)],
        ["z", "h", "amp", "kp", "kd", "p", "w"],
        ["z_next"],
    )
    _, u_sat = _closed_loop_expr(family, z, amp, kp, kd, p, w)
    out = ca.Function(f"{pre}_u", [z, amp, kp, kd, p, w], [u_sat])
    funcs = {"step": step, "u": out}
    # Taylor-mode sensitivities w.r.t. theta = (kp, kd, t3, t4): kp, kd enter
    # directly, the step length as h + dh.d.
    d = ca.SX.sym("d", N_THETA)
    S = ca.SX.sym("S", n, N_THETA)
    Q = ca.SX.sym("Q", n, N_SYM)
    dh = ca.SX.sym("dh", N_THETA)
    for order in (1, 2):
        z_d = z + ca.mtimes(S, d)
        if order == 2:
            for k, (a, b) in enumerate(PAIRS):
                z_d = z_d + (0.5 if a == b else 1.0) * Q[:, k] * d[a] * d[b]
        z_next = step(z_d, h + ca.dot(dh, d), amp, kp + d[0], kd + d[1], p, w)
        outs = [z_next, ca.jacobian(z_next, d)]
        if order == 2:
            hess = [ca.hessian(z_next[i], d)[0] for i in range(n)]
            outs.append(ca.horzcat(*[ca.vertcat(*[H[a, b] for H in hess]) for a, b in PAIRS]))
        ins = [z, S] + ([Q] if order == 2 else [])
        taylor = ca.Function("taylor", [d, *ins, h, dh, amp, kp, kd, p, w], outs)
        at_zero = taylor(ca.DM.zeros(N_THETA), *ins, h, dh, amp, kp, kd, p, w)
        za = ca.vertcat(*[ca.vec(v) for v in ins])
        funcs[f"sens{order}"] = ca.Function(
            f"{pre}_sens{order}_{scheme}",
            [za, h, dh, amp, kp, kd, p, w],
            [ca.vertcat(*[ca.vec(v) for v in at_zero])],
            ["za", "h", "dh", "amp", "kp", "kd", "p", "w"],
            ["za_next"],
        )
    return funcs


# ----------------------------------------------------------------------------- compilation


def _cache_dir() -> Path:
    return jit_cache_dir()


# GCC's -O1 takes minutes on one function of ~1e5 instructions (the cylinder's second-
# order step: 176 s, against 14 s at -O0, measured on the 2-core machine) for a 3x faster
# evaluation; above this size an -O1 request compiles at -O0 (the rotary servo's
# functions, 4.4e4 instructions at most, keep -O1)
LARGE_FUNCTION = 60_000


def compile_flags(fn: ca.Function, flags: tuple[str, ...]) -> tuple[str, ...]:
    """The flags ``fn`` is compiled with: ``flags``, with -O1 lowered to -O0 for a function
    of more than `LARGE_FUNCTION` instructions."""
    if fn.n_instructions() > LARGE_FUNCTION and "-O1" in flags:
        return tuple("-O0" if f == "-O1" else f for f in flags)
    return flags


def _compile(fn: ca.Function, flags: tuple[str, ...]) -> tuple[ca.Function, dict]:
    """C code of ``fn`` compiled to a shared library, cached by a hash of the source.

    Returns the external Function and stats (``compiled``, ``cached``,
    ``compile_time_s``, ``library``); on any compiler failure the original
    (virtual-machine) Function and the reason.
    """
    info: dict = {"compiled": False, "cached": False, "compile_time_s": 0.0}
    compiler = shutil.which(os.environ.get("CC", "gcc")) or shutil.which("cc")
    if compiler is None:
        info["reason"] = "no C compiler found"
        return fn, info
    wall = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="ehopt_jit_") as tmp:
        cname = f"{fn.name()}.c"
        gen = ca.CodeGenerator(cname, {"with_header": False})
        gen.add(fn)
        gen.generate(tmp + os.sep)
        source = (Path(tmp) / cname).read_bytes()
        key = hashlib.sha256(source + " ".join(flags).encode() + ca.__version__.encode())
        folder = _cache_dir()
        lib = folder / f"{fn.name()}_{key.hexdigest()[:16]}.so"
        if lib.is_file():
            info["cached"] = True
        else:
            folder.mkdir(parents=True, exist_ok=True)
            with build_lock(lib):  # a concurrent run compiling it: wait, then load its build
                if lib.is_file():
                    info["cached"] = True
                else:
                    part = Path(tmp) / lib.name
                    src = str(Path(tmp) / cname)
                    cmd = [compiler, *flags, "-fPIC", "-shared", src, "-o", str(part)]
                    try:
                        subprocess.run(cmd, check=True, capture_output=True, timeout=600)
                    except (OSError, subprocess.SubprocessError) as err:
                        info["reason"] = f"compiler failed: {err}"
                        return fn, info
                    # atomic publish: a reader never loads a partial library
                    fd, staged = tempfile.mkstemp(dir=folder, suffix=".so.part")
                    os.close(fd)
                    shutil.copyfile(part, staged)
                    os.replace(staged, lib)
    info.update(compiled=True, library=str(lib), compile_time_s=time.perf_counter() - wall)
    return ca.external(fn.name(), str(lib)), info


# ----------------------------------------------------------------------------- shooter


@dataclass
class Shooter:
    """Compiled one-step functions of a family's smooth closed loop and their maps.

    Attributes
    ----------
    scheme : ``"rodas3"`` or ``"rk4"``
    compiled : whether the step functions run as compiled C (else CasADi's VM)
    functions : ``step`` ``(z, h, amp, kp, kd, p, w) -> z_next`` (scaled states, n);
        ``sens1`` / ``sens2`` ``(za, h, dh, amp, kp, kd, p, w) -> za_next`` with
        ``za = [z; vec(S)]`` (n (1 + 4)) or ``[z; vec(S); vec(Q)]`` (n (1 + 4 + 10)),
        ``S = dz/dtheta`` (n x 4, column-major), ``Q`` (n x 10) the second derivatives
        over `PAIRS`; ``u`` ``(z, amp, kp, kd, p, w) -> u`` amplifier output after
        saturation [V]
    build_info : build and compile times, compiler notes
    family : the servo family whose loop this is
    """

    scheme: str
    compiled: bool
    functions: dict[str, ca.Function]
    build_info: dict
    family: Family = ROTARY
    _maps: dict = field(default_factory=dict, repr=False)

    @property
    def n_states(self) -> int:
        return self.family.n_states

    @property
    def scale(self) -> np.ndarray:
        """State scales, (n,): ``x = z * scale``."""
        return self.family.state_scale

    def state_size(self, order: int) -> int:
        """Length of the carried state for sensitivity order 0, 1 or 2."""
        n = self.n_states
        return {0: n, 1: n + n * N_THETA, 2: n + n * N_THETA + n * N_SYM}[order]

    def sensitivity_rows(self, state: int, order: int) -> list[int]:
        """Rows of ``d z[state]/d theta_a`` (order 1, per a) or of the second derivatives
        over `PAIRS` (order 2) in the carried state."""
        n = self.n_states
        if order == 1:
            return [n + n * a + state for a in range(N_THETA)]
        return [n + n * N_THETA + n * k + state for k in range(len(PAIRS))]

    def trajectory(self, order: int, n_steps: int) -> ca.Function:
        """``mapaccum`` of the order-``order`` step over ``n_steps`` steps (cached).

        Inputs ``(za0, h (1 x n), [dh (4 x n),] amp, kp, kd, p, w)``; output
        the carried state after each step, ``(state_size, n)``.
        """
        key = (order, n_steps)
        if key not in self._maps:
            base = self.functions["step" if order == 0 else f"sens{order}"]
            self._maps[key] = base.mapaccum(f"{base.name()}_x{n_steps}", n_steps)
        return self._maps[key]


def shooter(
    scheme: str = "rodas3",
    jit: bool = True,
    flags: tuple[str, ...] = ("-O1",),
    family: Family = ROTARY,
) -> Shooter:
    """Build (and with ``jit`` compile, cached on disk) the shooting functions of a family.

    Parameters
    ----------
    scheme : integration scheme, one of `SCHEMES`
    jit : compile the step functions to C with the system compiler; the
        libraries are cached under ``$EHOPT_CACHE`` (default
        ``~/.cache/ehopt/jit``) by a hash of their source, so only the first
        run pays the compile time. Falls back to CasADi's VM without a compiler.
    flags : compiler flags
    family : the servo family (default: the rotary servo)

    Returns
    -------
    Shooter
    """
    return _shooter(scheme, jit, tuple(flags), family)


@lru_cache(maxsize=8)
def _shooter(scheme: str, jit: bool, flags: tuple[str, ...], family: Family) -> Shooter:
    wall = time.perf_counter()
    funcs = _build_functions(family, scheme)
    info: dict = {
        "build_time_s": time.perf_counter() - wall,
        "jit_requested": jit,
        "n_instructions": {name: fn.n_instructions() for name, fn in funcs.items()},
    }
    compiled = False
    if jit:
        out = {}
        notes = {}
        for name, fn in funcs.items():
            out[name], notes[name] = _compile(fn, compile_flags(fn, flags))
        compiled = all(n["compiled"] for n in notes.values())
        info["compile"] = notes
        info["compile_time_s"] = sum(n["compile_time_s"] for n in notes.values())
        funcs = out if compiled else funcs
    return Shooter(scheme, compiled, funcs, info, family)


def position_readout(params: ParamSet) -> tuple[int, float, float]:
    """``(k, scale_k, divisor)``: the load position is ``scale_k * z[k] / divisor``.

    The tuning rows are written on this readout (the rotary servo's ``theta/n``: k = 0,
    divisor n); a family whose position is not a linear function of a single state
    cannot be tuned by this integrator (an error naming its gradient).
    """
    family = family_of(params)
    n = family.n_states
    probe = ca.SX.sym("x", n)
    values = {name: getattr(params, name) for name in family.params_type.names()}
    pos = family.position_of(probe, values)
    grad = np.asarray(ca.evalf(ca.jacobian(pos, probe)), float).ravel()
    nonzero = np.flatnonzero(grad)
    curved = np.any(np.asarray(ca.evalf(ca.hessian(pos, probe)[0])) != 0)
    if nonzero.size != 1 or curved:
        raise ValueError(
            f"the {family.name} family's position_of must read one state linearly for the "
            f"shooting integrator; its gradient is {grad.tolist()}"
        )
    k = int(nonzero[0])
    return k, float(family.state_scale[k]), float(1.0 / grad[k])


def rest_start(params: ParamSet, sh: Shooter, order: int = 0) -> np.ndarray:
    """Carried start state at rest at the reference origin (no sensitivity), (state_size,)."""
    family = sh.family
    origin = float(family.reference_origin(params))
    z0 = np.asarray(family.rest_state(params, origin), float) / family.state_scale
    za = np.zeros(sh.state_size(order))
    za[: family.n_states] = z0
    return za


# ----------------------------------------------------------------------------- plain simulation


@dataclass(frozen=True)
class FixedStepResult:
    """A fixed-step simulation of the smooth closed loop (for checks and plots).

    Attributes
    ----------
    t : (N+1,) time [s]; x : (N+1, n) states of the family's first form, SI
    position : (N+1,) load position [the family's position unit, absolute]
    u : (N+1,) amplifier output [V]
    scheme, h : integration scheme and step [s]; smoothing : widths used
    origin : the reference origin [position unit]: the step is ``position - origin``
    """

    t: np.ndarray
    x: np.ndarray
    position: np.ndarray
    u: np.ndarray
    scheme: str
    h: float
    smoothing: Smoothing
    origin: float = 0.0

    @property
    def response(self) -> np.ndarray:
        """Position relative to the reference origin, (N+1,)."""
        return self.position - self.origin if self.origin else self.position


def simulate_fixed_step(
    params: ParamSet,
    kp: float,
    kd: float,
    amplitude: float,
    t_final: float,
    smoothing: Smoothing,
    *,
    h: float = 5e-4,
    scheme: str = "rodas3",
    jit: bool = False,
) -> FixedStepResult:
    """Step response from rest on the smooth model with the shooting integrator.

    Parameters
    ----------
    params : plant parameters (any family's); kp, kd : gains
    amplitude : signed step from the reference origin [position unit]
    t_final : horizon [s], rounded to a whole number of steps of about ``h``
    smoothing : smoothing widths; h : target step [s]; scheme : one of `SCHEMES`
    jit : use the compiled functions

    Returns
    -------
    FixedStepResult
    """
    if not (math.isfinite(h) and h > 0 and math.isfinite(t_final) and t_final > 0):
        raise ValueError(f"h = {h} s and t_final = {t_final} s must be positive and finite")
    family = family_of(params)
    sh = shooter(scheme, jit, family=family)
    n = max(1, round(t_final / h))
    h = t_final / n
    p, w = params.to_vector(), widths_vector(smoothing)
    z0 = rest_start(params, sh)
    z = np.asarray(sh.trajectory(0, n)(z0, h, amplitude, kp, kd, p, w))
    z = np.hstack([z0[:, None], z])
    u = np.asarray(sh.functions["u"].map(n + 1)(z, amplitude, kp, kd, p, w)).ravel()
    x = (z * sh.scale[:, None]).T
    t = np.arange(n + 1) * h
    position = np.asarray(family.position_of(x, params), float)
    origin = float(family.reference_origin(params))
    return FixedStepResult(t, x, position, u, scheme, h, smoothing, origin)
