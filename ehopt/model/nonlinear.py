"""Static nonlinearities of the servo, each in an exact and a smooth form.

The exact forms are what the plant does; the smooth forms (width ``w`` > 0,
same units as the argument) are for gradient-based work, because in CasADi
the derivative of ``sign`` is 0 everywhere and the derivative of
``sqrt(fabs(x))`` at 0 is NaN. Every smooth form tends to its exact form as
``w -> 0``. All functions accept CasADi SX/MX expressions or floats.
"""

from __future__ import annotations

import casadi as ca

Expr = ca.SX | ca.MX | ca.DM | float


def sign(x: Expr) -> Expr:
    """Exact sign: -1, 0 or +1."""
    return ca.sign(x)


def sign_smooth(x: Expr, w: float) -> Expr:
    """Smooth sign ``x / sqrt(x^2 + w^2)``: slope 1/w at 0, error < w^2/(2 x^2) far out."""
    return x / ca.sqrt(x**2 + w**2)


def saturation(x: Expr, limit: Expr) -> Expr:
    """Exact saturation of ``x`` to ``[-limit, +limit]``."""
    return ca.fmin(ca.fmax(x, -limit), limit)


def saturation_smooth(x: Expr, limit: Expr, w: float) -> Expr:
    """Smooth saturation: half the difference of two hyperbolas, exact as w -> 0."""
    return 0.5 * (ca.sqrt((x + limit) ** 2 + w**2) - ca.sqrt((x - limit) ** 2 + w**2))


def deadband(x: Expr, beta: Expr) -> Expr:
    """Exact deadband of half-width ``beta``: 0 inside, ``x -/+ beta`` outside (paper eq. 1)."""
    return x - saturation(x, beta)


def deadband_smooth(x: Expr, beta: Expr, w: float) -> Expr:
    """Smooth deadband ``x - saturation_smooth(x, beta, w)``; the identity when beta = 0."""
    return x - saturation_smooth(x, beta, w)


def signed_sqrt(x: Expr) -> Expr:
    """Exact ``sign(x) * sqrt(|x|)`` (the paper's ``sgn[.] sqrt(|.|)`` factor)."""
    return ca.sign(x) * ca.sqrt(ca.fabs(x))


def signed_sqrt_smooth(x: Expr, w: float) -> Expr:
    """Smooth signed square root ``x / (x^2 + w^2)^(1/4)``: linear near 0, slope w^-1/2."""
    return x / (x**2 + w**2) ** 0.25


def coulomb(omega: Expr, Tc: Expr) -> Expr:
    """Exact Coulomb friction torque ``Tc * sign(omega)`` (zero at rest: see the stiction model)."""
    return Tc * ca.sign(omega)


def coulomb_smooth(omega: Expr, Tc: Expr, w: float) -> Expr:
    """Smooth Coulomb friction ``Tc * sign_smooth(omega, w)``; lets the motor creep at rest."""
    return Tc * sign_smooth(omega, w)
