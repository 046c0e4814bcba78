"""Exact open-loop replay and collocation helpers against independent implementations."""

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from ehopt.limit import radau as col
from ehopt.model.presets import load_preset
from ehopt.sim.openloop import replay_open_loop

P = load_preset("paper")


def _numpy_rhs(x, u, stuck):
    """Paper eqs. 1-5 written out again in numpy (flow form), stuck or slipping forward."""
    theta, omega, p_load, q = x
    vx = np.clip(u, -P.u_max, P.u_max)
    arg = 1 - np.sign(q) * p_load / P.Ps
    Q = q * np.sign(arg) * np.sqrt(abs(arg))
    p_dot = 4 * P.Kh / P.Vc * (Q - P.Vm * omega - P.Le * p_load)
    q_dot = (P.Kx * vx - q) / P.tau
    omega_dot = 0.0 if stuck else (P.Vm * p_load - P.B * omega - P.Tc) / P.J
    return np.array([omega, omega_dot, p_dot, q_dot])


def test_replay_matches_scipy_with_breakaway_event():
    # full drive towards +theta from rest: stuck until Vm*p_load > Tc, then slipping
    u = np.sign(P.Kx) * P.u_max
    t_nodes = np.linspace(0.0, 0.06, 7)
    run = replay_open_loop(P, t_nodes, np.full(6, u), samples_per_interval=10)
    assert len(run.events) == 1 and run.events[0].mode_after == 1

    def breakaway(t, x):
        return P.Vm * x[2] - P.Tc

    breakaway.terminal = True
    opts = {"method": "Radau", "rtol": 1e-10, "atol": [1e-12, 1e-10, 1e-4, 1e-16]}
    stuck = solve_ivp(lambda t, x: _numpy_rhs(x, u, True), (0, 0.06), np.zeros(4),
                      events=breakaway, **opts)  # fmt: skip
    t_b = stuck.t_events[0][0]
    assert run.events[0].t == pytest.approx(t_b, rel=1e-6)
    slip = solve_ivp(lambda t, x: _numpy_rhs(x, u, False), (t_b, 0.06), stuck.y_events[0][0],
                     t_eval=run.t[run.t > t_b], **opts)  # fmt: skip
    mine = run.x[run.t > t_b]
    np.testing.assert_allclose(mine[:, 0], slip.y[0], rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(mine[:, 1], slip.y[1], rtol=1e-5, atol=1e-5)
    assert run.position == pytest.approx(run.x[:, 0] / P.n)


def test_replay_rejects_inconsistent_input():
    with pytest.raises(ValueError, match="one entry more"):
        replay_open_loop(P, np.linspace(0, 1, 4), np.zeros(4))
    with pytest.raises(ValueError, match="increasing"):
        replay_open_loop(P, np.array([0.0, 0.2, 0.1]), np.zeros(2))


def test_collocation_polynomials_interpolate_and_refine_exactly():
    lay = col.Layout((2, 3, 2))
    rng = np.random.default_rng(0)
    v = rng.normal(size=lay.size)
    parts = lay.split(v)
    parts["H"][:] = rng.uniform(0.5, 1.5, lay.N)
    parts["T"][:] = [parts["H"][:2].sum(), parts["H"][2:5].sum(), parts["H"][5:].sum()]
    parts["Z"][:, -1] = parts["X"][1:]  # Radau: the last point is the next node
    t_nodes = np.concatenate([[0.0], np.cumsum(parts["H"])])
    np.testing.assert_allclose(col.evaluate(lay, v, t_nodes), parts["X"], atol=1e-12)
    fine = col.Layout((4, 6, 4))
    w = col.refine(lay, v, fine)
    f = fine.split(w)
    assert f["T"] == pytest.approx(parts["T"])
    t_fine = np.concatenate([[0.0], np.cumsum(f["H"])])
    assert t_fine[::2] == pytest.approx(t_nodes)  # coarse nodes are kept
    probe = np.linspace(0, t_nodes[-1], 57)
    np.testing.assert_allclose(col.evaluate(fine, w, probe), col.evaluate(lay, v, probe),
                               atol=1e-10)  # fmt: skip
