"""Transcription of the servo NMPC problem: the real-time-iteration QP and the full NLP.

The prediction model and its discretisation are `ehopt.mpc.prediction`; the
choices (weights, horizon, constraints) are `ehopt.mpc.config.OCPConfig`.

Optimal control problem over N intervals of Ts (multiple shooting, scaled):

    min   sum_k |Wz^1/2 (z_k - zr_k)|^2 + r_u (u_k - ur_k)^2 + r_du (u_k - u_{k-1})^2
          + (z_N - zr_N)' P (z_N - zr_N) + rho * sigma
    s.t.  z_{k+1} = Phi(z_k, u_k),  z_0 = measured state
          -u_max <= u_k <= u_max                       (hard input bounds)
          s_k (theta_load(z_k) + T_lead omega_load(z_k) - r_k) + b |s_k| <= sigma, k = 1..N
                                                       (no overshoot)
          s_N (theta_load(tail_j(z_N)) - r_N) + b |s_N| <= sigma    (terminal brake set)
          sigma >= 0  (soft, exact L-infinity penalty)  or sigma = 0 (hard)

``s_k`` is +1 / -1 on a step up / down (theta_load stays on the reference's
near side) and 0 for tracking references (no constraint); ``b`` is the constant
back-off ``OCPConfig.backoff_rad`` (0 by default), the margin an NMPC fed by an
estimator keeps from the bound. With an estimator, Phi also takes the estimated
leakage deviation ``dist`` [1] (the model's leakage is ``Le (1 + dist)``).

Soft by default, with an exact penalty: the closed loop runs on the exact
plant, not on the model, and the RTI solves each problem only approximately,
so the measured state can already sit a hair past the constraint; a hard
constraint would then make the QP infeasible exactly when a controller is
most needed. With one slack for all rows (L-infinity) and a linear weight
``rho`` above the multipliers, the soft problem has the same solution as the
hard one whenever the hard one is feasible (checked in the tests), and
degrades gracefully when it is not. ``constraints="hard"`` is available; its
infeasible samples are counted as failures and handled by the fallback. Terminal
ingredients: P is the discrete-time LQR cost-to-go of the linearised model at
rest at the reference (local stability), and the terminal set is the set of
states from which full braking (valve fully reversed) stops the motor without
crossing the reference, checked along a brake "tail" predicted over a
geometric grid of 0.25 s. Full braking is the shortest stop, so this set is
the exact no-overshoot viability set of the model up to the tail's
discretisation: with a 40 ms horizon, a path constraint alone would see the
reference only when it is too late to brake.

The real-time iteration linearises this problem at a guess (Gauss-Newton
Hessian: every residual is linear in z and u, so only the dynamics and the
tail are linearised), condenses it onto the inputs and the slack (N + 1
variables) in code-generated CasADi functions (the linearisation `lin_fn` and the
condensing `condense_fn`, chained as `prepare_fn`), and solves the dense QP.
"""

from __future__ import annotations

import contextlib
import ctypes
import hashlib
import io
import math
import os
import subprocess
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

import casadi as ca
import numpy as np

from ehopt.cache import build_lock
from ehopt.model.paramset import ParamSet as Params
from ehopt.mpc.ccall import CompiledFunction
from ehopt.mpc.config import OCPConfig
from ehopt.mpc.prediction import setup_model


# --- the real-time-iteration QP ---------------------------------------------------------------
@dataclass
class QPData:
    """One condensed QP ``min 1/2 v'Hv + g'v, lba <= A v <= uba, lbx <= v <= ubx``.

    ``v = [du (N), sigma]``: input corrections [V] and the overshoot slack [rad].
    ``G (N+1, 4, N)`` and ``c (N+1, 4)`` map ``du`` to the scaled state
    corrections, ``dz_k = G_k du + c_k``.
    """

    H: np.ndarray
    g: np.ndarray
    A: np.ndarray
    lba: np.ndarray
    uba: np.ndarray
    lbx: np.ndarray
    ubx: np.ndarray
    G: np.ndarray
    c: np.ndarray


class RTIProblem:
    """Condensed Gauss-Newton QP of the NMPC problem at a guess.

    Two functions build the QP: ``lin_fn`` (SX) the integrator steps and
    their Jacobians at the N nodes and the brake tail with its Jacobian, and
    ``condense_fn`` (MX) the condensing recursion onto ``v = [du (N), sigma]``
    and the dense QP data; ``prepare_fn`` chains them and with ``jit`` is
    generated to C and compiled (the C export generates both pieces apart).
    A second MX function chains it with the dense QP solver (a CasADi conic
    plugin), so one real-time iteration is one call from Python.

    Parameters
    ----------
    params : parameters of the prediction model (SI)
    config : discretisation, weights and constraint options
    jit : compile the QP-building function to C (gcc -O2, cached on disk by source hash)
    qp_solver : CasADi conic plugin for the dense QP (``"qpoases"``, ``"daqp"``, ...)
    """

    def __init__(
        self, params: Params, config: OCPConfig, *, jit: bool = False, qp_solver: str = "qpoases"
    ):
        if not ca.has_conic(qp_solver):
            raise ValueError(f"qp_solver = {qp_solver!r} is not available in this CasADi build")
        self.params, self.config = params, config
        setup_model(self, params, config)
        N = config.horizon
        self.nv, self.nc = N + 1, N + self.n_tail
        # separate pieces (the C export generates each), chained for Python
        self.lin_fn = self._build_lin()
        self.condense_fn = self._build_condense()
        self.prepare_fn = self._build_prepare()
        if jit:
            self.prepare_fn = compile_function(self.prepare_fn)
            self.phi_d = compile_function(_named(self.phi_d, "rti_phi_d"))
        sp_h, sp_a = ca.Sparsity.dense(self.nv, self.nv), ca.Sparsity.dense(self.nc, self.nv)
        with _quiet_stdout():  # qpOASES prints its licence banner on construction
            self.qp = ca.conic("rti_qp", qp_solver, {"h": sp_h, "a": sp_a}, _qp_options(qp_solver))
        self.qp_solver = qp_solver
        self.step_fn = self._build_step()
        N = config.horizon
        with _quiet_stdout():  # the first evaluation creates the QP solver's memory (banner)
            nx = self.nx
            zeros = [np.zeros((nx, N + 1)), np.zeros(N), np.zeros(nx), np.zeros((nx, N + 1))]
            self.step_fn(*zeros, np.zeros(N), np.zeros(N + 1), 0.0, 0.0)

    # inputs of the condensing, in order; ``prepare_fn`` and ``step_fn`` take ``dist`` after them
    ARGS = ("zbar", "ubar", "zmeas", "zref", "uref", "side", "uprev")

    def _symbols(self):
        N = self.config.horizon
        nx = self.nx
        shapes = [(nx, N + 1), (N, 1), (nx, 1), (nx, N + 1), (N, 1), (N + 1, 1), (1, 1)]
        return [ca.MX.sym(n, *sh) for n, sh in zip(self.ARGS, shapes, strict=True)]

    # outputs of the linearisation, inputs of the condensing (before the ARGS)
    LIN = ("gaps", "Acat", "Bcat", "th_tail", "J_tail")

    def _build_lin(self) -> ca.Function:
        """``lin(zbar, ubar, side_N, dist) -> LIN``: the model linearised at the guess (MX).

        ``gaps (4, N)`` = Phi(zbar_k, ubar_k, dist) - zbar_{k+1}; ``Acat (4, 4N)``,
        ``Bcat (4, N)`` the Jacobians of Phi per node; ``th_tail (n_tail,)`` the brake
        tail's bounds from ``zbar_N`` towards ``side_N`` and ``J_tail (n_tail, 4)`` their
        Jacobian. ``dist`` [1] is the leakage deviation an estimator supplies (the
        model's leakage is ``Le (1 + dist)``; 0 for the full-state NMPC).
        """
        N = self.config.horizon
        # MX around SX pieces: the node function is generated once and looped (map),
        # not inlined N times
        nx = self.nx
        zbar, ubar = ca.MX.sym("zbar", nx, N + 1), ca.MX.sym("ubar", N)
        side_n, dist = ca.MX.sym("side_N"), ca.MX.sym("dist")
        zs, us, ds = ca.SX.sym("z", nx), ca.SX.sym("u"), ca.SX.sym("dist")
        zn = self.phi_d(zs, us, ds)
        node = ca.Function(
            "rti_node",
            [zs, us, ds],
            [zn, ca.jacobian(zn, zs), ca.jacobian(zn, us)],
            {"cse": True},
        )
        znext, Acat, Bcat = node.map(N)(zbar[:, :N], ubar.T, ca.repmat(dist, 1, N))
        th_t, Jt_t = self.tail_lin(zbar[:, N], side_n, dist)
        # dense outputs: generated C reads and writes plain column-major arrays
        outs = [ca.densify(o) for o in (znext - zbar[:, 1:], Acat, Bcat, th_t, Jt_t)]
        names = ["zbar", "ubar", "side_N", "dist"]
        return ca.Function("ehopt_mpc_lin", [zbar, ubar, side_n, dist], outs, names, list(self.LIN))

    def _build_condense(self) -> ca.Function:
        """``condense(LIN..., ARGS...) -> (H, g, A, uba, lbx, ubx, G, c)``: the dense QP."""
        cfg, w = self.config, self.config.weights
        N, nt, nx, ip, iv = cfg.horizon, self.n_tail, self.nx, self.ip, self.iv
        gaps, Acat = ca.MX.sym("gaps", nx, N), ca.MX.sym("Acat", nx, nx * N)
        Bcat = ca.MX.sym("Bcat", nx, N)
        th_t, Jt = ca.MX.sym("th_tail", nt), ca.MX.sym("J_tail", nt, nx)
        zbar, ubar, zmeas, zref, uref, side, uprev = args = self._symbols()
        # condensing: dz_k = G_k du + c_k
        Gk, ck = ca.MX.zeros(nx, N), zmeas - zbar[:, 0]
        Gs, cs = [Gk], [ck]
        for k in range(N):
            Ak = Acat[:, nx * k : nx * k + nx]
            Gk = Ak @ Gk + Bcat[:, k] @ ca.DM(np.eye(N)[k : k + 1, :])
            ck = Ak @ ck + gaps[:, k]
            Gs.append(Gk)
            cs.append(ck)
        e = zbar + ca.horzcat(*cs) - zref  # (nx, N+1) error of the rolled-out guess
        rows = slice(0, 2) if (ip, iv) == (0, 1) else [ip, iv]  # weighted: position, speed
        lz = np.sqrt(np.diag(self.Wz)[rows])
        Lp = np.linalg.cholesky(self.P + 1e-12 * np.eye(nx)).T
        eye, diff = np.eye(N), np.eye(N) - np.eye(N, k=-1)
        J = ca.vertcat(
            *[ca.DM(np.diag(lz)) @ Gs[k][rows, :] for k in range(N)],
            ca.DM(math.sqrt(w.u) * eye),
            ca.DM(math.sqrt(w.du) * diff),
            ca.DM(Lp) @ Gs[N],
        )
        u_before = ca.vertcat(uprev, ubar[: N - 1])
        r0 = ca.vertcat(
            ca.vec(ca.DM(np.diag(lz)) @ e[rows, :N]),
            math.sqrt(w.u) * (ubar - uref),
            math.sqrt(w.du) * (ubar - u_before),
            ca.DM(Lp) @ e[:, N],
        )
        Huu = J.T @ J
        H = ca.blockcat([[Huu, ca.MX.zeros(N, 1)], [ca.MX.zeros(1, N), ca.DM(1e-8)]])
        g = ca.vertcat(J.T @ r0, ca.DM(w.rho))  # the slack enters the cost linearly
        # constraints side*(position - r) - sigma <= 0 on the horizon and the tail
        ls, ll, lt = bound_factors(self)
        unit = cfg.bound_unit  # the rows (and the slack) in this unit of the load position
        if unit != 1.0:
            ls, ll, lt = ls / unit, ll / unit, lt / unit
            th_u, Jt_u = th_t / unit, Jt / unit
        else:
            th_u, Jt_u = th_t, Jt
        G_theta = ca.vertcat(*[ls * Gs[k][ip, :] + ll * Gs[k][iv, :] for k in range(1, N + 1)])
        A_rows = [ca.diag(side[1:]) @ G_theta]
        omega_lin = e[iv, 1:] + zref[iv, 1:]
        b = cfg.backoff_rad if unit == 1.0 else cfg.backoff_rad / unit  # rows with a side
        uba = [-side[1:] * (ls * e[ip, 1:] + ll * omega_lin).T - b * side[1:] ** 2]
        if nt:
            # the tail's stopping points keep tail_lead * load speed(z_N) from the bound
            A_rows.append(side[N] * (Jt_u @ Gs[N] + lt * ca.repmat(Gs[N][iv, :], nt, 1)))
            th_lead = th_u + Jt_u @ cs[N] + lt * (zbar[iv, N] + cs[N][iv])
            uba.append(-side[N] * (th_lead - zref[ip, N] * ls) - b * side[N] ** 2)
        A = ca.horzcat(ca.vertcat(*A_rows), -ca.MX.ones(self.nc, 1))
        u_max = self.u_max
        s_hi = 0.0 if cfg.constraints == "hard" else np.inf
        lbx = ca.vertcat(-u_max - ubar, 0.0)
        ubx = ca.vertcat(u_max - ubar, s_hi)
        G = ca.vertcat(*Gs)  # (4(N+1), N), node-major
        c = ca.vertcat(*cs)
        outs = [ca.densify(o) for o in (H, g, A, ca.vertcat(*uba), lbx, ubx, G, c)]
        names = ["H", "g", "A", "uba", "lbx", "ubx", "G", "c"]
        ins = [gaps, Acat, Bcat, th_t, Jt, *args]
        return ca.Function("ehopt_mpc_condense", ins, outs, [*self.LIN, *self.ARGS], names)

    def _build_prepare(self) -> ca.Function:
        """Linearisation and condensing chained: ``prepare(ARGS..., dist) -> QP``."""
        args = self._symbols()
        dist = ca.MX.sym("dist")
        zbar, ubar, side = args[0], args[1], args[5]
        lin = self.lin_fn(zbar, ubar, side[self.config.horizon], dist)
        # scalar (SX) condensing skips the condensed matrices' structural zeros (as the C
        # export does); its code grows as N^3, so long horizons keep the matrix form
        condense = self.condense_fn.expand() if self.config.horizon <= 30 else self.condense_fn
        outs = condense(*lin, *args)
        names = ["H", "g", "A", "uba", "lbx", "ubx", "G", "c"]
        return ca.Function("rti_prepare", [*args, dist], outs, [*self.ARGS, "dist"], names)

    def _restart_qp(self) -> None:
        """A fresh QP solver and step function (no memory of the failed QP)."""
        sp_h, sp_a = ca.Sparsity.dense(self.nv, self.nv), ca.Sparsity.dense(self.nc, self.nv)
        with _quiet_stdout():
            self.qp = ca.conic(
                "rti_qp", self.qp_solver, {"h": sp_h, "a": sp_a}, _qp_options(self.qp_solver)
            )
        self.step_fn = self._build_step()
        N, nx = self.config.horizon, self.nx
        with _quiet_stdout():  # the first evaluation creates the solver's memory (banner)
            zeros = [np.zeros((nx, N + 1)), np.zeros(N), np.zeros(nx), np.zeros((nx, N + 1))]
            self.step_fn(*zeros, np.zeros(N), np.zeros(N + 1), 0.0, 0.0)

    def _build_step(self) -> ca.Function:
        args = self._symbols()
        dist = ca.MX.sym("dist")
        H, g, A, uba, lbx, ubx, G, c = self.prepare_fn(*args, dist)
        lba = -np.inf * ca.DM.ones(self.nc, 1)
        sol = self.qp(h=H, g=g, a=A, lba=lba, uba=uba, lbx=lbx, ubx=ubx)
        v = sol["x"]
        N = self.config.horizon
        dz = ca.reshape(G @ v[:N] + c, self.nx, N + 1)
        # primal infeasibility of the returned point: the QP's own success flag is not
        # reachable through an MX call, and this check does not trust the solver anyway
        viol = ca.mmax(ca.vertcat(A @ v - uba, lbx - v, v - ubx, 0))
        names = [*self.ARGS, "dist"]
        return ca.Function("rti_step", [*args, dist], [v, dz, viol], names, ["v", "dz", "viol"])

    def prepare(self, zbar, ubar, zmeas, zref, uref, side, uprev, dist=0.0) -> QPData:
        """Condensed QP at the guess ``zbar (4, N+1)``, ``ubar (N,)`` (for inspection/tests).

        Parameters
        ----------
        zmeas : (4,) measured scaled state
        zref : (4, N+1) scaled state reference; uref : (N,) input reference [V]
        side : (N+1,) overshoot side per node (+1, -1 or 0 for none)
        uprev : input applied in the previous sample [V]
        dist : estimated leakage deviation [1] (the model's leakage is Le (1 + dist))
        """
        N = self.config.horizon
        H, g, A, uba, lbx, ubx, G, c = (
            np.asarray(o) for o in self.prepare_fn(zbar, ubar, zmeas, zref, uref, side, uprev, dist)
        )
        G = G.reshape(N + 1, self.nx, N)
        return QPData(
            H,
            g.ravel(),
            A,
            np.full(self.nc, -np.inf),
            uba.ravel(),
            lbx.ravel(),
            ubx.ravel(),
            G,
            c.reshape(N + 1, self.nx),
        )

    def solve_qp(self, qp: QPData) -> tuple[np.ndarray, bool, str]:
        """Solve one condensed QP: ``(v = [du, sigma], success, status)``; never raises."""
        try:
            sol = self.qp(h=qp.H, g=qp.g, a=qp.A, lba=qp.lba, uba=qp.uba, lbx=qp.lbx, ubx=qp.ubx)
        except RuntimeError as err:
            return np.zeros(self.nv), False, f"QP error: {str(err).strip().splitlines()[-1]}"
        stats = self.qp.stats()
        ok = bool(stats.get("success", False))
        v = np.asarray(sol["x"]).ravel()
        if not np.all(np.isfinite(v)):
            return np.zeros(self.nv), False, "QP returned non-finite values"
        return v, ok, str(stats.get("return_status", "success" if ok else "failed"))

    def iterate(
        self, zbar, ubar, zmeas, zref, uref, side, uprev, dist=0.0, tol: float = 1e-6,
        restart: bool = False,
    ):  # fmt: skip
        """One real-time iteration: ``(du (N,), sigma, dz (n, N+1), ok, status)``; never raises.

        ``dist`` [1]: estimated deviation of the family's parameter (rotary: the model's
        leakage is Le (1 + dist)). ``restart``: after a QP error, build the QP solver anew
        (qpOASES keeps a failed homotopy in its memory and fails every later hot start).
        """
        try:
            v, dz, viol = self.step_fn(zbar, ubar, zmeas, zref, uref, side, uprev, dist)
        except RuntimeError as err:
            if restart:
                self._restart_qp()
            return None, 0.0, None, False, f"QP error: {str(err).strip().splitlines()[-1]}"
        v, dz, viol = np.asarray(v).ravel(), np.asarray(dz), float(viol)
        if not (np.all(np.isfinite(v)) and np.all(np.isfinite(dz))):
            return None, 0.0, None, False, "QP returned non-finite values"
        if viol > tol * (1 + np.max(np.abs(v))):
            return None, 0.0, None, False, f"QP infeasible (violation {viol:.3g})"
        N = self.config.horizon
        return v[:N], float(v[N]), dz, True, "ok"


def bound_factors(problem) -> tuple[float, float, float]:
    """``(ls, ll, lt)``: the no-overshoot rows' factors on the scaled position and speed
    states, ``ls z_x + ll z_v`` = load position + lead time * load speed [load unit],
    ``lt`` the tail's lead factor (`MPCSpec.to_load` of the scales; rotary: ``/ n``)."""
    cfg, p, spec = problem.config, problem.params, problem.spec
    sx, sv = problem.scale[problem.ip], problem.scale[problem.iv]
    ls, ll = spec.to_load(p, sx), spec.to_load(p, cfg.lead * sv)
    return ls, ll, spec.to_load(p, cfg.tail_lead_time * sv)


def _named(fn: ca.Function, name: str) -> ca.Function:
    """``fn`` under another name (generated C files and caches are named after it)."""
    return ca.Function(name, fn.sx_in(), fn.call(fn.sx_in()), fn.name_in(), fn.name_out())


@contextlib.contextmanager
def _quiet_stdout():
    """Silence stdout for the duration: Python's (CasADi routes C++ messages there) and fd 1."""
    sys.stdout.flush()
    libc = ctypes.CDLL(None)
    saved = os.dup(1)
    try:
        with open(os.devnull, "w") as devnull, contextlib.redirect_stdout(io.StringIO()):
            os.dup2(devnull.fileno(), 1)
            yield
            libc.fflush(None)  # C stdio buffers still hold the text: flush it to /dev/null
    finally:
        os.dup2(saved, 1)
        os.close(saved)


def _qp_options(name: str) -> dict:
    if name == "qpoases":
        return {"printLevel": "none", "error_on_fail": False, "sparse": False}
    if name == "daqp":
        return {"error_on_fail": False}
    if name == "osqp":
        return {
            "error_on_fail": False,
            "osqp": {"verbose": False, "eps_abs": 1e-8, "eps_rel": 1e-8},
        }
    if name == "hpipm":
        return {"error_on_fail": False, "hpipm": {"warm_start": 0}}
    if name == "qrqp":
        return {"error_on_fail": False, "print_iter": False, "print_header": False}
    return {"error_on_fail": False}


def compile_function(fn: ca.Function) -> CompiledFunction:
    """``fn`` generated to C, compiled with gcc -O2 and loaded back (cached by source hash).

    Numeric calls go straight to the generated code through ctypes (`CompiledFunction`:
    the same numbers as ``casadi.external``, without its ~50 us per call); symbolic calls
    to ``casadi.external``. Raises RuntimeError if no C compiler works; callers may fall
    back to ``fn``.
    """
    with tempfile.TemporaryDirectory(prefix="ehopt_cg_") as tmp:
        name = fn.name()
        gen = ca.CodeGenerator(f"{name}.c")
        gen.add(fn)
        gen.generate(tmp + os.sep)
        source = Path(tmp, f"{name}.c").read_bytes()
        digest = hashlib.sha256(source).hexdigest()[:16]
        cache = os.path.join(tempfile.gettempdir(), f"ehopt-jit-{os.getuid()}")
        os.makedirs(cache, exist_ok=True)
        so_file = os.path.join(cache, f"{name}_{digest}.so")
        if not os.path.isfile(so_file):
            with build_lock(so_file):  # a concurrent run compiling it: wait for its build
                if not os.path.isfile(so_file):
                    part = so_file + f".{os.getpid()}.part"
                    src = os.path.join(tmp, f"{name}.c")
                    cmd = ["gcc", "-O2", "-fPIC", "-shared", "-o", part, src]
                    try:
                        subprocess.run(cmd, check=True, capture_output=True, timeout=600)
                    except (OSError, subprocess.SubprocessError) as err:
                        raise RuntimeError(f"compiling {name}.c with gcc failed: {err}") from None
                    os.replace(part, so_file)  # atomic: a reader never loads a partial file
    return CompiledFunction(ca.external(name, so_file), so_file)


# --- the full NLP (converged NMPC) ---------------------------------------------------------------
class NLPProblem:
    """The same OCP as a multiple-shooting NLP for IPOPT (exact Hessian), solved to convergence.

    Parameters
    ----------
    params, config : as for `RTIProblem`
    tol : IPOPT tolerance
    max_iter : IPOPT iteration limit
    """

    def __init__(
        self, params: Params, config: OCPConfig, *, tol: float = 1e-8, max_iter: int = 200
    ):
        self.params, self.config = params, config
        setup_model(self, params, config)
        w = config.weights
        N = config.horizon
        nx, ip, iv = self.nx, self.ip, self.iv
        Z = ca.MX.sym("Z", nx, N + 1)
        U = ca.MX.sym("U", N, 1)
        sigma = ca.MX.sym("sigma")
        zmeas, zref = ca.MX.sym("zmeas", nx), ca.MX.sym("zref", nx, N + 1)
        uref, side, uprev = ca.MX.sym("uref", N), ca.MX.sym("side", N + 1), ca.MX.sym("uprev")
        E = Z - zref
        cost = ca.sum2(ca.sum1(ca.DM(np.diag(self.Wz)) * E[:, :N] ** 2))
        cost += w.u * ca.sumsqr(U - uref)
        cost += w.du * ca.sumsqr(U - ca.vertcat(uprev, U[: N - 1]))
        cost += ca.bilin(ca.DM(self.P), E[:, N], E[:, N])
        cost += w.rho * sigma + 0.5e-8 * sigma**2
        ls, ll, lt = bound_factors(self)
        unit = config.bound_unit
        dyn = self.phi.map(N)(Z[:, :N], U.T) - Z[:, 1:]
        b = config.backoff_rad if unit == 1.0 else config.backoff_rad / unit
        if unit != 1.0:
            ls, ll, lt = ls / unit, ll / unit, lt / unit
        over = side[1:] * (E[ip, 1:].T * ls + Z[iv, 1:].T * ll) + b * side[1:] ** 2 - sigma
        g = [Z[:, 0] - zmeas, ca.vec(dyn), over]
        if self.n_tail:
            th_tail = self.tail(Z[:, N], side[N])
            th_tail = (th_tail if unit == 1.0 else th_tail / unit) + lt * Z[iv, N]
            g.append(side[N] * (th_tail - zref[ip, N] * ls) + b * side[N] ** 2 - sigma)
        g = ca.vertcat(*g)
        n_eq = nx * (N + 1)
        self.lbg = np.concatenate([np.zeros(n_eq), np.full(g.numel() - n_eq, -np.inf)])
        self.ubg = np.zeros(g.numel())
        x = ca.vertcat(ca.vec(Z), U, sigma)
        p = ca.vertcat(zmeas, ca.vec(zref), uref, side, uprev)
        opts = {
            "ipopt.print_level": 0,
            "print_time": False,
            "ipopt.sb": "yes",
            "ipopt.tol": tol,
            "ipopt.acceptable_tol": 1e-6,
            "ipopt.max_iter": max_iter,
            "ipopt.warm_start_init_point": "yes",
            "ipopt.mu_init": 1e-3,
            "expand": True,  # SX evaluation: ~10x faster than the MX graph here
        }
        self.solver = ca.nlpsol("nmpc_ipopt", "ipopt", {"x": x, "p": p, "f": cost, "g": g}, opts)
        u_max = self.u_max
        s_hi = 0.0 if config.constraints == "hard" else np.inf
        self.lbx = np.concatenate([np.full(nx * (N + 1), -np.inf), np.full(N, -u_max), [0.0]])
        self.ubx = np.concatenate([np.full(nx * (N + 1), np.inf), np.full(N, u_max), [s_hi]])
        self._lam_g = None
        self._lam_x = None

    def solve(self, zbar, ubar, zmeas, zref, uref, side, uprev):
        """Solve from the guess; ``(Z (4, N+1), U (N,), sigma, ok, status, iterations)``."""
        N = self.config.horizon
        x0 = np.concatenate([np.asarray(zbar).T.ravel(), ubar, [0.0]])
        p = np.concatenate([zmeas, np.asarray(zref).T.ravel(), uref, side, [uprev]])
        args = {
            "x0": x0,
            "p": p,
            "lbx": self.lbx,
            "ubx": self.ubx,
            "lbg": self.lbg,
            "ubg": self.ubg,
        }
        if self._lam_g is not None:
            args["lam_g0"], args["lam_x0"] = self._lam_g, self._lam_x
        try:
            sol = self.solver(**args)
        except RuntimeError as err:
            return None, None, 0.0, False, f"IPOPT error: {str(err).strip().splitlines()[-1]}", 0
        stats = self.solver.stats()
        status = str(stats.get("return_status", "unknown"))
        ok = bool(stats.get("success", False))
        iters = int(stats.get("iter_count", 0))
        x = np.asarray(sol["x"]).ravel()
        if not np.all(np.isfinite(x)):
            return None, None, 0.0, False, "IPOPT returned non-finite values", iters
        if ok:
            self._lam_g, self._lam_x = np.asarray(sol["lam_g"]), np.asarray(sol["lam_x"])
        nx = self.nx
        Z = x[: nx * (N + 1)].reshape(N + 1, nx).T
        return Z, x[nx * (N + 1) : nx * (N + 1) + N], float(x[-1]), ok, status, iters
