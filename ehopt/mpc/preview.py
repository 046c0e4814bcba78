"""The NMPC's view of the reference: N+1 sampled positions -> state and input references, sides.

A deployed controller receives the reference as samples over its horizon,
``r_k = theta_load_ref(t + k Ts)``, k = 0..N, not as a formula. This module
turns those samples into what the OCP needs, the same way in Python and in the
generated C step (one CasADi function, evaluated by both):

- rates: slopes ``s_k = (r_{k+1} - r_k) / Ts`` between samples, 0 across a
  jump; node rates are central (``(s_{k-1} + s_k) / 2``), the last node extrapolates
  the slopes to second order (``(3 s_{N-1} - s_{N-2}) / 2``), and the first uses
  the previous sample's ``r_0`` (on the first call, the slopes extrapolated
  backwards). Exact for ramps; O(Ts^2) for smooth references.
- jumps: a change of more than ``omega_max Ts`` between two samples, with
  ``omega_max`` the family's bound of the load speed at full drive
  (`Family.slew_speed`, the larger of the two directions; rotary: ``|Kx| u_max /
  (Vm n)``, the load's no-load speed at full valve opening), is a step: no
  reference can be followed faster.
- sides (the no-overshoot rows of `ehopt.mpc.ocp`): ``sign(jump)`` from a jump
  on, carried while the reference is held (changes <= 1e-12 rad), 0 while it
  moves. The side before node 0 is the previous call's; on the first call the
  jump is measured from the load angle at node 0 (a new set point relative to
  where the load is).
- state and input references: the family's quasi-steady trim (`MPCSpec.trim`) at
  the node rates, with the position set to the reference.

For steps (also previewed ones, ``t_step > 0``), ramps and sines this gives
the same sides as the reference's own kind, and rates equal to its derivative
up to O(Ts^2).
"""

from __future__ import annotations

import casadi as ca

from ehopt.model.paramset import ParamSet as Params
from ehopt.mpc.prediction import load_rows, mpc_spec, scale_of

__all__ = ["HELD_TOL_RAD", "jump_threshold", "preview_function", "trim_expr"]

HELD_TOL_RAD = 1e-12


def jump_threshold(params: Params, dt: float) -> float:
    """Largest reference change per sample [load unit] still read as motion, not a jump."""
    family = mpc_spec(params)[0]
    if family.slew_speed is None:
        raise ValueError(f"the {family.name} family states no slew_speed: no jump threshold")
    speed = family.slew_speed(params, 1)
    down = family.slew_speed(params, -1)
    return (speed if down == speed else max(speed, down)) * dt


def trim_expr(params: Params, omega_load, dist=0.0):
    """Symbolic trim (`MPCSpec.trim`): the scaled non-position states and u at load speed.

    ``dist``: the estimated deviation of the family's parameter (rotary: the leakage
    ``Le (1 + dist)``): the target the NMPC tracks is the steady state of the model it
    predicts with (offset-free tracking). Returns the scaled states other than the
    position, in state order, then u [V].
    """
    states, u = mpc_spec(params)[1].trim(params, omega_load, dist)
    scale, ip = scale_of(params), load_rows(params)[0]
    return (*(x / scale[i] for i, x in enumerate(states) if i != ip), u)


def preview_function(
    params: Params, dt: float, horizon: int, *, leak_input: bool = False
) -> ca.Function:
    """``preview(r (N+1), r_prev, side_prev, first) -> (zref (4, N+1), uref (N), side (N+1))``.

    With ``leak_input`` a fifth input ``dist``: the leakage deviation of the model
    (`trim_expr`), 0 for the full-state NMPC.

    Parameters
    ----------
    params : prediction-model parameters (trim, jump threshold)
    dt : sample time Ts [s]
    horizon : N

    Notes
    -----
    Inputs: ``r`` the load-position references at the nodes [rad or m, absolute];
    ``r_prev`` the previous call's ``r_0`` (on the first call: the position at node 0);
    ``side_prev`` the previous call's side at node 0; ``first`` 1 on the first
    call after a reset, else 0.
    """
    N = horizon
    r = ca.SX.sym("r", N + 1)
    r_prev, side_prev, first = ca.SX.sym("r_prev"), ca.SX.sym("side_prev"), ca.SX.sym("first")
    jump = jump_threshold(params, dt)

    def slope(delta):
        return ca.if_else(ca.fabs(delta) > jump, 0, delta / dt)

    s = [slope(r[k + 1] - r[k]) for k in range(N)]
    s_back = (2 * s[0] - s[1]) if N >= 2 else s[0]
    s_before = ca.if_else(first, s_back, slope(r[0] - r_prev))
    rates = [(s_before + s[0]) / 2]
    rates += [(s[k - 1] + s[k]) / 2 for k in range(1, N)]
    rates.append((3 * s[N - 1] - s[N - 2]) / 2 if N >= 2 else s[N - 1])
    sides, previous = [], side_prev
    for k in range(N + 1):
        delta = r[k] - (r_prev if k == 0 else r[k - 1])
        held = ca.if_else(ca.fabs(delta) <= HELD_TOL_RAD, previous, 0)
        previous = ca.if_else(ca.fabs(delta) > jump, ca.sign(delta), held)
        sides.append(previous)
    rate = ca.vertcat(*rates)
    dist = ca.SX.sym("dist")
    *rest, u = trim_expr(params, rate, dist if leak_input else 0.0)
    spec, scale, ip = mpc_spec(params)[1], scale_of(params), load_rows(params)[0]
    rest.insert(ip, spec.from_load(params, r) / scale[ip])
    zref = ca.horzcat(*rest).T
    ins, names = [r, r_prev, side_prev, first], ["r", "r_prev", "side_prev", "first"]
    if leak_input:
        ins, names = [*ins, dist], [*names, "dist"]
    return ca.Function(
        "ehopt_mpc_preview",
        ins,
        [ca.densify(zref), ca.densify(u[:N]), ca.densify(ca.vertcat(*sides))],
        names,
        ["zref", "uref", "side"],
    )
