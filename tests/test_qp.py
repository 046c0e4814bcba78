"""The range-space QP solver of the C export gives the previous LU solver's answers.

``ehopt/export/c/ehopt_qp.c`` (H factorised once per solve, the working set's QR
updated by Givens rotations) against ``tests/c/ref_qp.c`` (the previous solver: the
same primal active-set method with an LU of the whole KKT system every iteration),
both compiled into one library, on QPs recorded from the measured-output NMPC's
closed loop (tightened no-overshoot rows active during the approach, saturated
inputs at their bounds) and on edge cases: a duplicated (degenerate) row (which the
previous solver stops at as singular), a fixed
variable, an infeasible start, the iteration limit; and ``ehopt_qp_solve_guess`` from
the previous solution's working set shifted (as the C step calls it) and from bad
guesses. The QPs are strictly convex, so all must stop at the same x (to 1e-10
relative).
"""

import ctypes
import subprocess
from pathlib import Path

import numpy as np
import pytest

from ehopt.export.mpc import c_compiler
from ehopt.model import references
from ehopt.model.implementation import DEPLOYABLE
from ehopt.model.presets import load_preset
from ehopt.mpc.controller import MPCConfig
from ehopt.mpc.measured import MeasuredNMPC, estimator_config, rig_implementation
from ehopt.mpc.measured_study import robust_ocp, run_measured

ROOT = Path(__file__).resolve().parents[1]
C_DIR = ROOT / "ehopt" / "export" / "c"
OK, MAX_ITER, INFEASIBLE_START, SINGULAR = 0, 1, -1, -2
REL_TOL = 1e-10
N = 20
D = np.ctypeslib.ndpointer(np.float64, flags="C")
INT = np.ctypeslib.ndpointer(np.int32, flags="C")

pytestmark = pytest.mark.skipif(c_compiler() is None, reason="no gcc: cannot build the solvers")


@pytest.fixture(scope="module")
def lib(tmp_path_factory):
    out = tmp_path_factory.mktemp("qp")
    (out / "ehopt_qp_config.h").write_text("#define EHOPT_QP_NMAX 24\n#define EHOPT_QP_MMAX 48\n")
    so = out / "libqpc.so"
    cmd = ["gcc", "-std=c99", "-O2", "-Wall", "-Werror", "-fPIC", "-shared", f"-I{out}"]
    cmd += [f"-I{C_DIR}", f"-I{ROOT / 'tests' / 'c'}", "-o", str(so)]
    cmd += [str(ROOT / "tests" / "c" / "qp_compare.c"), str(C_DIR / "ehopt_qp.c"), "-lm"]
    subprocess.run(cmd, check=True, capture_output=True)
    lib = ctypes.CDLL(str(so))
    for f in (lib.qp_new, lib.qp_old):
        f.argtypes = [ctypes.c_int] * 2 + [D] * 7 + [ctypes.c_int, ctypes.POINTER(ctypes.c_int)]
    lib.qp_new_guess.argtypes = (
        [ctypes.c_int] * 2
        + [D] * 6
        + [INT, INT, D, ctypes.c_int]
        + [ctypes.POINTER(ctypes.c_int)] * 2
        + [INT, INT]
    )
    return lib


@pytest.fixture(scope="module")
def recorded():
    """The condensed QPs of 0.3 s of the measured-output NMPC's closed loop (1 rad step)."""
    params = load_preset("paper")
    cfg = MPCConfig(ocp=robust_ocp(2e-3, 20), jit=True, on_deadline="count", delay_samples=1)
    imp = rig_implementation(DEPLOYABLE, 2e-3, 1)
    ref = references.step(1.0)
    ctl = MeasuredNMPC(params, ref, cfg, estimator_config(imp))
    prob, qps = ctl.nmpc.problem, []
    iterate = prob.iterate

    def record(*args):
        qps.append(prob.prepare(*args))
        return iterate(*args)

    prob.iterate = record
    run_measured(ctl, params, ref, 0.3, imp, draw=0)
    return [(q.H, q.g, q.A, q.uba, q.lbx, q.ubx) for q in qps]


def _start(qp):
    """The C step's start: du = 0 within the bounds, sigma = the largest row violation."""
    H, g, A, b, lb, ub = qp
    x = np.clip(np.zeros(len(g)), lb, ub)
    x[-1] = np.clip(max(0.0, np.max(A[:, :-1] @ x[:-1] - b)), lb[-1], ub[-1])
    return x


def _solve(fn, qp, x0, max_iter=200):
    H, g, A, b, lb, ub = (np.ascontiguousarray(a, dtype=float) for a in qp)
    x, it = np.array(x0, dtype=float), ctypes.c_int()
    Hf, Af = np.ravel(H, order="F").copy(), np.ravel(A, order="F").copy()
    rc = fn(len(g), len(b), Hf, g, Af, b, lb, ub, x, max_iter, ctypes.byref(it))
    return rc, x, it.value


def _solve_guess(lib, qp, x0, guess_bound, guess_row, max_iter=200):
    """ehopt_qp_solve_guess: (rc, x, iterations, warm, working-set bounds, rows)."""
    H, g, A, b, lb, ub = (np.ascontiguousarray(a, dtype=float) for a in qp)
    x, it, warm = np.array(x0, dtype=float), ctypes.c_int(), ctypes.c_int()
    bound, row = np.zeros(len(g), np.int32), np.zeros(len(b), np.int32)
    Hf, Af = np.ravel(H, order="F").copy(), np.ravel(A, order="F").copy()
    gb, gr = (np.ascontiguousarray(a, dtype=np.int32) for a in (guess_bound, guess_row))
    rc = lib.qp_new_guess(
        len(g),
        len(b),
        Hf,
        g,
        Af,
        b,
        lb,
        ub,
        gb,
        gr,
        x,
        max_iter,
        ctypes.byref(it),
        ctypes.byref(warm),
        bound,
        row,
    )
    return rc, x, it.value, warm.value, bound, row


def _shifted(bound, row):
    """The C step's guess for the next sample (ehopt_mpc.c, solve_qp)."""
    last = [min(j + 1, N - 1) for j in range(N)]
    gb = np.concatenate([bound[last], bound[N:]])
    gb[gb == 2] = 0
    return gb, np.concatenate([row[last], row[N:]])


def _rel(x, y):
    return float(np.max(np.abs(x - y)) / (1.0 + np.max(np.abs(y))))


def test_same_solution_as_the_lu_solver_on_the_closed_loop_qps(lib, recorded):
    rows_active = bounds_active = 0
    iters_new, iters_old = [], []
    for qp in recorded:
        x0 = _start(qp)
        rc_new, x_new, it_new = _solve(lib.qp_new, qp, x0)
        rc_old, x_old, it_old = _solve(lib.qp_old, qp, x0)
        assert rc_new == rc_old == OK
        assert _rel(x_new, x_old) <= REL_TOL
        _, g, A, b, lb, ub = qp
        rows_active += np.any(A @ x_new - b > -1e-9 * (1 + np.abs(b)))
        bounds_active += np.any((x_new[:-1] == lb[:-1]) | (x_new[:-1] == ub[:-1]))
        iters_new.append(it_new)
        iters_old.append(it_old)
    # the recorded loop covers both kinds of active constraint
    assert rows_active > 10 and bounds_active > 10
    # the same method: the same path, a vertex step fewer where the LU solver took a null step
    assert np.all(np.asarray(iters_new) <= np.asarray(iters_old))
    assert max(iters_old) > 20


def test_degenerate_row_and_fixed_variable(lib, recorded):
    worst = max(recorded, key=lambda qp: _solve(lib.qp_old, qp, _start(qp))[2])
    H, g, A, b, lb, ub = worst
    _, x_ref, _ = _solve(lib.qp_old, worst, _start(worst))
    active = int(np.argmax(A @ x_ref - b))  # a row the solution sits on, twice
    dup = (H, g, np.vstack([A, A[active]]), np.append(b, b[active]), lb, ub)
    rc_new, x_new, _ = _solve(lib.qp_new, dup, _start(dup))
    rc_old, _, _ = _solve(lib.qp_old, dup, _start(dup))
    # the duplicate never blocks a step in the working set's null space: the same x; the
    # LU solver may add both copies and find its KKT matrix singular (measured: it does)
    assert rc_new == OK and _rel(x_new, x_ref) <= REL_TOL
    assert rc_old in (OK, SINGULAR)
    lb2, ub2 = lb.copy(), ub.copy()
    lb2[3] = ub2[3] = 0.0  # a fixed variable (lb = ub) at the start's value
    fixed = (H, g, A, b, lb2, ub2)
    rc_new, x_new, _ = _solve(lib.qp_new, fixed, _start(fixed))
    rc_old, x_old, _ = _solve(lib.qp_old, fixed, _start(fixed))
    assert rc_new == rc_old == OK and _rel(x_new, x_old) <= REL_TOL and x_new[3] == 0.0


def test_infeasible_start_and_iteration_limit(lib, recorded):
    qp = max(recorded, key=lambda q: _solve(lib.qp_old, q, _start(q))[2])
    H, g, A, b, lb, ub = qp
    bad = _start(qp)
    bad[-1] = 0.0  # no slack: the start violates its rows
    assert np.max(A @ bad - b) > 1e-6
    assert _solve(lib.qp_new, qp, bad)[0] == _solve(lib.qp_old, qp, bad)[0] == INFEASIBLE_START
    rc_new, x_new, it_new = _solve(lib.qp_new, qp, _start(qp), max_iter=6)
    rc_old, x_old, it_old = _solve(lib.qp_old, qp, _start(qp), max_iter=6)
    assert rc_new == rc_old == MAX_ITER and it_new == it_old == 6
    assert _rel(x_new, x_old) <= REL_TOL  # the same feasible, not optimal, iterate
    assert np.max(A @ x_new - b) <= 1e-9 and np.all(x_new >= lb) and np.all(x_new <= ub)


def test_working_set_guess_same_solution_fewer_iterations(lib, recorded):
    """The previous solution's working set, shifted, as the C step passes it."""
    gb, gr = np.zeros(N + 1, np.int32), np.zeros(len(recorded[0][3]), np.int32)
    warm, iters_new, iters_old = 0, [], []
    for qp in recorded:
        x0 = _start(qp)
        rc_old, x_old, it_old = _solve(lib.qp_old, qp, x0)
        rc, x, it, w, bound, row = _solve_guess(lib, qp, x0, gb, gr)
        assert rc == rc_old == OK and _rel(x, x_old) <= REL_TOL
        warm += w
        iters_new.append(it)
        iters_old.append(it_old)
        gb, gr = _shifted(bound, row)
    assert warm > len(recorded) // 2  # the guess's minimiser is the start in most samples
    assert np.median(iters_new) < np.median(iters_old)
    assert np.percentile(iters_new, 99) < np.percentile(iters_old, 99)


def test_bad_guesses_still_give_the_solution(lib, recorded):
    """Every row and the opposite bounds guessed, none, at the iteration limit: same x."""
    for qp in recorded[::10]:
        x0 = _start(qp)
        _, x_old, _ = _solve(lib.qp_old, qp, x0)
        m = len(qp[3])
        cases = [
            (np.ones(N + 1), np.ones(m)),
            (np.zeros(N + 1), np.zeros(m)),
            (np.where(np.arange(N + 1) % 2, 1, -1), (np.arange(m) % 3 == 0)),
        ]
        for gb, gr in cases:
            rc, x, *_ = _solve_guess(lib, qp, x0, gb, gr)
            assert rc == OK and _rel(x, x_old) <= REL_TOL
        rc, x, it, *_ = _solve_guess(lib, qp, x0, np.ones(N + 1), np.ones(m), max_iter=1)
        H, g, A, b, lb, ub = qp
        assert rc in (OK, MAX_ITER) and it <= 1
        assert np.max(A @ x - b) <= 1e-9 and np.all(x >= lb - 1e-12) and np.all(x <= ub + 1e-12)
