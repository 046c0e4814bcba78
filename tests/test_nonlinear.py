"""Exact and smooth nonlinearities: values, convergence w -> 0, derivatives."""

import casadi as ca
import numpy as np
import pytest

from ehopt.model import nonlinear as nl

X = np.linspace(-3.0, 3.0, 601)


def _eval(fn, *args):
    x = ca.SX.sym("x")
    f = ca.Function("f", [x], [fn(x, *args)])
    return np.array([float(f(v)) for v in X])


def _slope(fn, x0, *args):
    x = ca.SX.sym("x")
    return float(ca.Function("d", [x], [ca.jacobian(fn(x, *args), x)])(x0))


def test_exact_forms():
    assert np.array_equal(_eval(nl.sign), np.sign(X))
    assert np.allclose(_eval(nl.saturation, 1.0), np.clip(X, -1, 1))
    expected_db = np.where(X > 0.5, X - 0.5, np.where(X < -0.5, X + 0.5, 0.0))
    assert np.allclose(_eval(nl.deadband, 0.5), expected_db)
    assert np.allclose(_eval(nl.signed_sqrt), np.sign(X) * np.sqrt(np.abs(X)))
    assert np.allclose(_eval(nl.coulomb, 0.2), 0.2 * np.sign(X))


@pytest.mark.parametrize(
    ("exact", "smooth", "args"),
    [
        (nl.sign, nl.sign_smooth, ()),
        (nl.saturation, nl.saturation_smooth, (1.0,)),
        (nl.deadband, nl.deadband_smooth, (0.5,)),
        (nl.signed_sqrt, nl.signed_sqrt_smooth, ()),
        (nl.coulomb, nl.coulomb_smooth, (0.2,)),
    ],
)
def test_smooth_converges_to_exact(exact, smooth, args):
    ref = _eval(exact, *args)
    errors = []
    for w in (1e-1, 1e-2, 1e-3):
        err = np.abs(_eval(smooth, *args, w) - ref)
        errors.append(err.max())
        far = np.abs(X) > 0.6 + 20 * w  # away from every corner (0, +/-0.5, +/-1)
        assert err[far].max() < 0.05 * w ** (1 / 2) + 1e-12
    assert errors[2] < errors[1] < errors[0]


def test_deadband_smooth_is_identity_without_deadband():
    assert np.allclose(_eval(nl.deadband_smooth, 0.0, 1e-3), X)


def test_casadi_derivatives_of_exact_forms_are_useless_at_zero():
    # The reason smooth forms exist: d sign/dx = 0 everywhere, d sqrt|x|/dx at 0 is NaN.
    assert _slope(nl.sign, 0.0) == 0.0
    assert _slope(nl.sign, 0.3) == 0.0
    assert np.isnan(_slope(nl.signed_sqrt, 0.0))
    # The smooth forms have finite, informative slopes at 0.
    assert _slope(nl.sign_smooth, 0.0, 1e-2) == pytest.approx(100.0)
    assert _slope(nl.signed_sqrt_smooth, 0.0, 1e-2) == pytest.approx(10.0)
    assert _slope(nl.saturation_smooth, 0.0, 1.0, 1e-3) == pytest.approx(1.0, abs=1e-6)
    assert _slope(nl.deadband_smooth, 0.0, 0.5, 1e-3) == pytest.approx(0.0, abs=1e-5)
