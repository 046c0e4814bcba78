"""ehopt.mpc.ccall: the ctypes call of a compiled function gives casadi.external's numbers."""

import casadi as ca
import numpy as np
import pytest

from ehopt.model.presets import load_preset
from ehopt.mpc.ccall import CompiledFunction
from ehopt.mpc.config import OCPConfig
from ehopt.mpc.estimator import EKF
from ehopt.mpc.ocp import compile_function
from ehopt.mpc.preview import preview_function

PAPER = load_preset("paper")


@pytest.fixture(scope="module")
def compiled():
    try:
        ekf = EKF(PAPER, OCPConfig(dt=2e-3, horizon=8), jit=True)
        preview = compile_function(preview_function(PAPER, 2e-3, 8, leak_input=True))
    except RuntimeError as err:
        pytest.skip(f"no C compiler: {err}")
    return ekf, preview


def test_same_numbers_as_casadi_external_bit_for_bit(compiled):
    ekf, preview = compiled
    rng = np.random.default_rng(3)
    assert isinstance(ekf.step_fn, CompiledFunction)
    for _ in range(5):
        xi, y = rng.normal(size=5), rng.normal(size=2)
        P = np.diag(rng.uniform(0.1, 1.0, 5))
        fast = ekf.step_fn(xi, P, 0.3, y)
        slow = ekf.step_fn.function(xi, P, 0.3, y)
        assert len(fast) == len(slow) == 2
        for a, b in zip(fast, slow, strict=True):
            assert a.shape == np.asarray(b).shape and np.array_equal(a, np.asarray(b))
        r = np.concatenate([np.zeros(3), np.full(6, rng.uniform(0.5, 1.5))])
        for a, b in zip(
            preview(r, 0.0, 0.0, 1.0, 0.01),
            preview.function(r, 0.0, 0.0, 1.0, 0.01),
            strict=True,
        ):
            assert np.array_equal(a, np.asarray(b))
    # DM arguments as numbers, a transposed vector, one output as one array
    one = compile_function(ca.Function("ehopt_ccall_t", [s := ca.SX.sym("v", 3)], [2 * s.T]))
    out = one(ca.DM([1.0, 2.0, 3.0]).T)
    assert isinstance(out, np.ndarray) and out.shape == (1, 3)
    assert np.array_equal(out, [[2.0, 4.0, 6.0]])


def test_symbolic_calls_and_bad_shapes(compiled):
    ekf, _ = compiled
    xi, P = ca.MX.sym("xi", 5), ca.MX.sym("P", 5, 5)
    sym = ekf.correct_fn(xi, P, ca.MX.sym("y", 2))
    assert isinstance(sym[0], ca.MX)
    assert ekf.correct_fn.name() == ekf.correct_fn.function.name()
    with pytest.raises(ValueError, match=r"shape \(5, 4\)"):
        ekf.correct_fn(np.zeros(5), np.zeros((5, 4)), np.zeros(2))
    with pytest.raises(ValueError, match=r"shape \(2, 5\)"):
        ekf.correct_fn(np.zeros(5), np.zeros((2, 5)) @ np.zeros((5, 5)), np.zeros(2))
