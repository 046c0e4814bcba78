"""The prediction's ROS2 matrix W (`MPCSpec.w_matrix`, `ehopt.mpc.prediction.w_jacobian`).

The cylinder's entrained-air modulus stiffens with pressure, so a chamber compressed from
near cavitation has ``d p'/d p > 0`` of thousands of 1/s; with the exact Jacobian in
``W = I - gamma h J`` such an entry near ``1/(gamma h)`` makes W singular and the one-step
map explode (the real-time iteration's QP then fails). The cylinder builds W without the
positive diagonal (ROS2 is a W-method: still second order); the rotary servo keeps the
Jacobian, so its functions and C exports are unchanged.
"""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from ehopt.model.family_stages import MPCSpec
from ehopt.model.presets import load_preset
from ehopt.mpc.family_study import load_study, ocp_config
from ehopt.mpc.prediction import mpc_spec, scaled_ode, step_function, w_jacobian
from tests.test_mpc_cylinder import STUDY

CYL = load_preset("cylinder")
# a state of a failed QP of the extension (scaled: x/0.1 m, v/0.1 m/s, p/1 MPa, spool):
# p_A 2.7 bar compressed by the supply at full retracting drive
NEAR_CAVITATION = np.array([1.93, -2.464, 0.272, 7.845, -0.171])


def test_families_declare_their_w_matrix():
    assert mpc_spec(CYL)[1].w_matrix == "stable_diagonal"
    assert mpc_spec(load_preset("paper"))[1].w_matrix == "jacobian"
    spec = mpc_spec(CYL)[1]
    with pytest.raises(ValueError, match="w_matrix = 'lu'"):
        MPCSpec(spec.trim, spec.brake_voltage, spec.disturbance, spec.sensors, w_matrix="lu")


def test_w_jacobian_drops_only_the_positive_diagonal():
    J = ca.DM([[3.0, -2.0], [5.0, -7.0]])
    assert np.array_equal(np.asarray(w_jacobian(J, "jacobian")), np.asarray(J))
    assert np.array_equal(np.asarray(w_jacobian(J, "stable_diagonal")), [[0, -2], [5, -7]])
    with pytest.raises(ValueError, match="w_matrix"):
        w_jacobian(J, "exact")


def _phis():
    ocp = ocp_config(load_study(STUDY), CYL, measured=True)
    f = scaled_ode(CYL, ocp.smoothing)
    args = (f, ocp.integrator, ocp.dt, ocp.n_substeps)
    return {w: step_function(*args, w_matrix=w) for w in ("jacobian", "stable_diagonal")}


def test_near_cavitation_the_exact_w_explodes_and_the_stable_one_does_not():
    phis = _phis()
    z, u = ca.SX.sym("z", 5), ca.SX.sym("u")
    radius = {}
    for w, phi in phis.items():
        jac = ca.Function("j", [z, u], [ca.jacobian(phi(z, u), z)])
        radius[w] = max(abs(np.linalg.eigvals(np.asarray(jac(NEAR_CAVITATION, -10.0)))))
    # one sample of 1 ms: the exact W amplifies ~30x per step (1e29 over the horizon);
    # the stable one ~3.7x, the recovering pressure's own growth (~1300 1/s over 1 ms)
    assert radius["jacobian"] > 10 and radius["stable_diagonal"] < 5, radius


def test_away_from_cavitation_both_steps_agree():
    phis = _phis()
    z0 = np.array([0.5, 0.5, 8.0, 6.0, 0.3])  # mid stroke, moving, pressures well above 0
    zj, zs = (np.asarray(phi(z0, 3.0)).ravel() for phi in phis.values())
    assert np.all(np.isfinite(zs)) and np.max(np.abs(zj - zs)) < 0.05 * np.max(np.abs(zj - z0))
