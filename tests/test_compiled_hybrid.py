"""The compiled event-driven run (`ehopt.sim.compiled_hybrid`) against the CVODES paths.

The differential cylinder's exact closed loop runs as one compiled C call (explicit
Dormand-Prince 5(4), stick/slip exits located on its dense output); the CVODES
path of `ehopt.sim.hybrid` integrates the same model. Both must agree to the
tolerances the scipy-with-events reference is held to in ``test_cylinder.py``, on
states, the stick/slip sequence and its times. The rotary servo keeps its CVODES
path (its committed results), and a compiled run that cannot finish hands over to
CVODES.
"""

from __future__ import annotations

import numpy as np
import pytest

import ehopt.sim.closed_loop as cl
from ehopt.model import references as refs
from ehopt.model.families import CYLINDER
from ehopt.model.presets import load_preset
from ehopt.sim import compiled_hybrid

CYL = load_preset("cylinder")
ATOL = np.array([2e-7, 2e-5, 2e3, 2e3, 1e-5])  # m, m/s, Pa, Pa, 1: test_cylinder's bounds


def _both(params, kp, kd, ref, t_final):
    fast = cl.simulate(params, kp, kd, ref, t_final)
    slow = cl.simulate(params, kp, kd, ref, t_final, integrator="cvodes")
    return fast, slow


def _agree(fast, slow):
    assert fast.stats["path"] == "compiled" and slow.stats["path"].startswith("fast")
    assert np.all(np.abs(fast.x - slow.x) <= ATOL), np.max(np.abs(fast.x - slow.x), axis=0)
    assert [(e.mode_before, e.mode_after) for e in fast.events] == [
        (e.mode_before, e.mode_after) for e in slow.events
    ]
    t_fast, t_slow = (np.array([e.t for e in r.events]) for r in (fast, slow))
    np.testing.assert_allclose(t_fast, t_slow, rtol=0, atol=2e-5)  # s
    changed = np.flatnonzero(fast.modes != slow.modes)  # only next to a switch
    near = np.min(np.abs(fast.t[changed, None] - t_fast[None, :]), axis=1) if changed.size else []
    assert np.all(np.asarray(near) <= 2e-3)


@pytest.mark.parametrize(
    "kp, kd, ref, t_final",
    [
        (20.0, 0.05, refs.step(0.05), 0.3),  # breakaway, then stick-slip while it settles
        (10.0, 0.1, refs.step(-0.05, 0.0123), 0.2),  # retracts; the step lies between samples
        (10.0, 0.1, refs.sine(0.01, 5.0), 0.25),  # reversals: slip -> stuck -> slip back
    ],
)
def test_compiled_run_matches_the_cvodes_path(kp, kd, ref, t_final):
    _agree(*_both(CYL, kp, kd, ref, t_final))


def test_compiled_run_matches_on_other_parameters():
    heavy = CYL.with_(m=200.0, F_ext=2000.0, beta=0.3, Fc=400.0)
    fast, slow = _both(heavy, 10.0, 0.1, refs.step(0.03), 0.3)
    _agree(fast, slow)
    assert len(fast.events) >= 2


def test_one_library_per_reference_kind_and_numbers_as_inputs():
    a = cl.simulate(CYL, 10.0, 0.1, refs.step(0.02), 0.05)
    b = cl.simulate(CYL, 10.0, 0.1, refs.step(-0.03), 0.05)
    parts = cl._compiled_loop(CYLINDER, "cylinder", "step")
    assert parts is not None and a.stats["path"] == b.stats["path"] == "compiled"
    assert np.all(a.ref == CYL.x0 + 0.02) and np.all(b.ref == CYL.x0 - 0.03)
    assert a.x[-1, 0] > CYL.x0 > b.x[-1, 0]
    # the same inputs twice: the same bits (no state kept between runs)
    again = cl.simulate(CYL, 10.0, 0.1, refs.step(0.02), 0.05)
    assert np.array_equal(a.x, again.x) and a.events == again.events


def test_rotary_servo_stays_on_cvodes():
    paper = load_preset("paper")
    res = cl.simulate(paper, 3.0, 3.0, refs.step(1.0), 0.2)
    assert res.stats["path"] == "fast" and "compiled_fallback" not in res.stats


def test_a_compiled_run_that_stops_hands_over_to_cvodes(monkeypatch):
    parts = cl._compiled_loop(CYLINDER, "cylinder", "step")
    compiled = parts[1]
    x0 = CYLINDER.rest_state(CYL, CYL.x0)
    t = np.linspace(0.0, 0.05, 51)
    w = np.concatenate([CYL.to_vector(), [10.0, 0.1]])
    q = compiled_hybrid.reference_inputs(refs.step(0.05))
    res, reason = compiled.run(x0, t, w, q, CYL, mode0=0, rtol=1e-8, atol=1e-9, max_steps=20)
    assert res is None and "step limit" in reason

    def stopped(self, *args, **kwargs):
        return None, "compiled run stopped at t = 0 s: test"

    monkeypatch.setattr(compiled_hybrid.CompiledHybrid, "run", stopped)
    out = cl.simulate(CYL, 10.0, 0.1, refs.step(0.05), 0.05)
    assert out.stats["path"] == "fast" and out.stats["compiled_fallback"].endswith("test")
    monkeypatch.undo()
    _agree(cl.simulate(CYL, 10.0, 0.1, refs.step(0.05), 0.05), out)


def test_no_c_compiler_means_no_compiled_run(monkeypatch):
    monkeypatch.setattr(compiled_hybrid.shutil, "which", lambda name: None)
    model = CYLINDER.model(None)
    import casadi as ca

    t, q = ca.SX.sym("t"), ca.SX.sym("q", compiled_hybrid.N_Q)
    w = ca.SX.sym("w", model.p.numel() + 2)
    rhs = ca.Function("f", [model.x, t, model.mode, w, q], [model.x * 0])
    assert compiled_hybrid.CompiledHybrid.build(rhs, model.state_scale, CYLINDER) is None


def test_integrator_choice_is_checked():
    with pytest.raises(ValueError, match="integrator = 'rk4'"):
        cl.simulate(CYL, 10.0, 0.1, refs.step(0.05), 0.01, integrator="rk4")
