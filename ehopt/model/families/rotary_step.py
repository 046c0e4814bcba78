"""The rotary servo's own fixed-step scheme for the batch simulators (`Family.fixed_step`).

One step ``h`` of the exact plant under a held amplifier voltage, written in the
rotary servo's states ``[theta, omega, p_load, q]`` (time appended):

- hard saturation ``+-u_max`` and hard deadband ``beta`` (the exact nonlinearities);
- valve lag integrated exactly for the held drive:
  ``q+ = q e^{-h/tau} + (1 - e^{-h/tau}) Kx Vx``  (the stiff -1/tau = -435 rad/s pole);
- pressure and speed by backward Euler, the loaded flow ``Q = q+ F(p)``
  linearised at ``p_k`` (``F = ssqrt(1 - sign(q) p/Ps)``), which treats the
  stiff leakage pole ``-4 Kh Le / Vc ~ -7650 rad/s`` and the load-pressure
  feedback of ``F`` implicitly: unconditionally stable;
- Coulomb friction with stiction by the Moreau (maximal-dissipation)
  projection of the same implicit step: the speed is affine and decreasing in
  the friction torque ``lam``, ``omega+(lam)``; slip forward if
  ``omega+(Tc) > 0``, slip backward if ``omega+(-Tc) < 0``, else the motor is
  stuck, ``omega+ = 0`` exactly, and the friction torque needed to hold it,
  ``J omega_k/h + Vm p+ ``, lies within ``[-Tc, Tc]``. At rest
  (``omega_k = 0``) this is the drive-torque test ``|Vm p+| <= Tc`` of the
  event-driven simulator; the three cases are mutually exclusive, so every
  step has exactly one solution;
- ``theta+ = theta_k + h omega+`` (semi-implicit: stuck means theta is fixed).

The scheme (and this code) is the one `ehopt.sim.batch` always ran for the rotary
servo: its committed results are computed with exactly these expressions.
"""

from __future__ import annotations

import casadi as ca

from ehopt.model import nonlinear as nl

__all__ = ["plant_step_expr"]


def plant_step_expr(
    s: ca.SX, u: ca.SX, P: dict, h: float, trapezoidal_angle: bool = False
) -> ca.SX:
    """One step of the exact plant under the held amplifier voltage ``u`` [V] (see above).

    ``s = [theta, omega, p_load, q, t]`` (SI, time last); returns ``s_next``.
    ``trapezoidal_angle``: ``theta+ = theta + h (omega + omega+)/2`` instead of
    ``theta + h omega+`` (halves the scheme's error on overshoot; stuck is still exact).
    """
    theta, omega, p_load, q, t = (s[i] for i in range(5))
    vx = nl.deadband(nl.saturation(u, P["u_max"]), P["beta"])
    decay = ca.exp(-h / P["tau"])
    q1 = decay * q + (1 - decay) * P["Kx"] * vx
    # loaded flow Q = q1*F(p), linearised at p_k; dF/dp capped where F -> 0 (p -> Ps)
    arg = 1 - nl.sign(q1) * p_load / P["Ps"]
    root = ca.sqrt(ca.fmax(ca.fabs(arg), 1e-4))
    flow = q1 * nl.signed_sqrt(arg)
    dflow_dp = -ca.fabs(q1) / (2 * P["Ps"] * root)  # <= 0: extra damping
    c_h = 4 * P["Kh"] / P["Vc"]
    a = 1 + h * c_h * (P["Le"] - dflow_dp)
    p0 = (p_load + h * c_h * (flow - dflow_dp * p_load)) / a  # p+ = p0 - b*omega+
    b = h * c_h * P["Vm"] / a
    d = 1 + h * (P["B"] + P["Vm"] * b) / P["J"]
    free = omega + h / P["J"] * P["Vm"] * p0  # J*omega+ * d/h = J*free/h - lam

    def omega_for(lam):
        return (free - h / P["J"] * lam) / d

    w_fwd, w_bwd = omega_for(P["Tc"]), omega_for(-P["Tc"])
    omega1 = ca.if_else(w_fwd > 0, w_fwd, ca.if_else(w_bwd < 0, w_bwd, 0.0))
    p1 = p0 - b * omega1
    theta1 = theta + h * (0.5 * (omega + omega1) if trapezoidal_angle else omega1)
    return ca.vertcat(theta1, omega1, p1, q1, t + h)
