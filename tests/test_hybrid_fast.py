"""The fast path of `ehopt.sim.hybrid` (one CVODES call per friction phase) against the classic one.

Both paths integrate the same exact model; they must agree to the integrator
tolerance on states, stick/slip sequence, switching times and modes. The fast
path's own mechanics are tested directly: the reparametrised start time map,
the sub-sample root interpolation, the fallback to the classic path, the
dispatch for `_call` overrides, and the compiled integrators (same bits, no
files left behind).
"""

import functools

import casadi as ca
import numpy as np
import pytest

import ehopt.sim.closed_loop as sim
from ehopt.cache import c_compiler
from ehopt.model import references as refs
from ehopt.model.families import ROTARY
from ehopt.model.family import Smoothing
from ehopt.model.presets import load_preset
from ehopt.sim import events, fast_path
from ehopt.sim.hybrid import HybridIntegrator


@pytest.fixture(scope="module")
def paper():
    return load_preset("paper")


@pytest.fixture
def fresh_cache():
    sim._closed_loop.cache_clear()
    yield
    sim._closed_loop.cache_clear()


def simulate_with(path_kwargs: dict, *args, **kwargs):
    """`simulate` with the integrator built by ``HybridIntegrator(..., **path_kwargs)``."""
    sim._closed_loop.cache_clear()
    orig = sim.HybridIntegrator
    sim.HybridIntegrator = functools.partial(HybridIntegrator, **path_kwargs)
    try:
        return sim.simulate(*args, **kwargs)
    finally:
        sim.HybridIntegrator = orig
        sim._closed_loop.cache_clear()


def sequence(res):
    return [(e.mode_before, e.mode_after) for e in res.events]


CASES = {
    "pd_step": (3.0, 3.0, refs.step(1.0), 1.0, {}),  # one breakaway inside the call
    "p_step": (1.0, 0.0, refs.step(1.0), 1.2, {}),  # reversals and a final stick
    "stall": (0.3, 0.0, refs.step(1.0), 1.0, {}),
    "never_moves": (0.005, 0.0, refs.step(1.0), 0.5, {}),
    "late_step_on_grid": (1.0, 0.0, refs.step(1.0, t_step=0.2), 1.2, {}),
    "late_step_off_grid": (3.0, 3.0, refs.step(1.0, t_step=0.1005), 0.6, {}),
    "sine_small": (2.0, 0.0, refs.sine(0.02, 2.0), 1.2, {}),  # stick/slip every half period
    "eq8": (1.0, 0.0, refs.step(1.0), 1.0, {"form": "eq8"}),
    "coarse_dt": (1.0, 0.0, refs.step(1.0), 1.2, {"dt": 0.02}),
    "moving_start": (2.0, 1.0, refs.step(0.5), 0.6, {"x0": np.array([0.1, -20.0, 1e5, 0.0])}),
}


@pytest.mark.parametrize("case", list(CASES))
def test_fast_matches_classic(paper, case):
    kp, kd, ref, t_final, kw = CASES[case]
    classic = simulate_with({"fast": False}, paper, kp, kd, ref, t_final, **kw)
    fast = simulate_with({"fast": True, "jit": False}, paper, kp, kd, ref, t_final, **kw)
    assert classic.stats["path"] == "classic"
    assert fast.stats["path"] == "fast"  # no fallback needed in any of these
    assert sequence(fast) == sequence(classic)
    for a, b in zip(fast.events, classic.events, strict=True):
        assert a.t == pytest.approx(b.t, abs=3e-7)  # measured <= 6e-8 s
    np.testing.assert_array_equal(fast.modes, classic.modes)
    scale = np.maximum(np.max(np.abs(classic.x), axis=0), 1e-30)
    rel = np.max(np.abs(fast.x - classic.x), axis=0) / scale
    assert np.all(rel < 100 * 1e-8), rel  # measured <= 7e-7 (coarse dt), mostly ~1e-7
    stuck = fast.modes == 0
    assert np.all(fast.x[stuck, 1] == 0.0)  # at rest exactly, as the classic path holds it
    assert fast.stats["integrator_calls"] <= classic.stats["integrator_calls"]


@pytest.mark.parametrize(
    ("params", "kp", "kd"),
    [("beta", 3.0, 3.0), ("tc0", 1.0, 0.0)],
)
def test_fast_matches_classic_other_params(paper, params, kp, kd):
    p = paper.with_(beta=0.05) if params == "beta" else paper.with_(Tc=0.0)
    ref = refs.step(1.0)
    classic = simulate_with({"fast": False}, p, kp, kd, ref, 1.0)
    fast = simulate_with({"fast": True, "jit": False}, p, kp, kd, ref, 1.0)
    assert sequence(fast) == sequence(classic)
    assert max(abs(a.t - b.t) for a, b in zip(fast.events, classic.events, strict=True)) < 3e-7
    assert np.max(np.abs(fast.position - classic.position)) < 20 * 1e-8


def test_smooth_model_single_call(paper):
    fast = simulate_with(
        {"jit": False}, paper, 3.0, 3.0, refs.step(1.0), 1.0, smoothing=Smoothing()
    )
    classic = simulate_with(
        {"fast": False}, paper, 3.0, 3.0, refs.step(1.0), 1.0, smoothing=Smoothing()
    )
    assert fast.stats["integrator_calls"] == 1 and fast.events == ()
    assert np.max(np.abs(fast.position - classic.position)) < 20 * 1e-8


def test_coarse_samples_do_not_hide_events(paper):
    """Exits between samples latch (armed breakaway, frozen slip): dt = 0.25 s finds the
    same stick/slip sequence as dt = 1 ms, where sample-based detection misses reversals."""
    ref = refs.step(1.0)
    fine = simulate_with({"jit": False}, paper, 1.0, 0.0, ref, 2.0)
    coarse = simulate_with({"jit": False}, paper, 1.0, 0.0, ref, 2.0, dt=0.25)
    classic_coarse = simulate_with({"fast": False}, paper, 1.0, 0.0, ref, 2.0, dt=0.25)
    assert sequence(coarse) == sequence(fine)
    assert max(abs(a.t - b.t) for a, b in zip(coarse.events, fine.events, strict=True)) < 1e-6
    assert coarse.position[-1] == pytest.approx(fine.position[-1], abs=1e-6)
    assert len(classic_coarse.events) < len(fine.events)  # measured 3 of 6


def test_fallback_to_classic_on_failure(paper, monkeypatch):
    """A failing fast call hands over to the classic path from the last accepted sample."""
    calls = {"n": 0}
    orig = fast_path.LongCalls._call

    def failing_second(self, *args):
        calls["n"] += 1
        if calls["n"] == 2:
            raise events.FallbackError("injected")
        return orig(self, *args)

    monkeypatch.setattr(fast_path.LongCalls, "_call", failing_second)
    res = simulate_with({"jit": False}, paper, 1.0, 0.0, refs.step(1.0), 1.0)
    monkeypatch.undo()
    classic = simulate_with({"fast": False}, paper, 1.0, 0.0, refs.step(1.0), 1.0)
    assert res.stats["path"] == "fast, then classic" and "injected" in res.stats["fallback"]
    assert sequence(res) == sequence(classic)
    # the classic part restarted from a sample the fast path had accepted
    assert np.max(np.abs(res.position - classic.position)) < 20 * 1e-8


def test_call_override_selects_classic(paper):
    class Hooked(HybridIntegrator):
        def _call(self, fn, z, t0, h, mode, w):
            return super()._call(fn, z, t0, h, mode, w)

    x, t, mode, w = ca.SX.sym("x", 4), ca.SX.sym("t"), ca.SX.sym("m"), ca.SX.sym("w", 18)
    rhs = ca.Function("f", [x, t, mode, w], [-x])
    assert not Hooked(rhs, 18, np.ones(4), family=ROTARY).fast
    assert HybridIntegrator(rhs, 18, np.ones(4), family=ROTARY, jit=False).fast
    assert not HybridIntegrator(rhs, 18, np.ones(4), family=ROTARY, fast=False).fast


def test_start_map():
    """phi(0) = 1, phi(j) = 0 at integers j >= 1, and dt + delta*phi' > 0 for delta <= 0.6 dt."""
    tau = ca.SX.sym("tau")
    phi, dphi = fast_path._start_map(tau)
    f = ca.Function("f", [tau], [phi, dphi])
    assert float(f(0.0)[0]) == 1.0
    for j in range(1, 12):
        assert abs(float(f(float(j))[0])) < 1e-16
    grid = np.linspace(0.0, 10.0, 4001)
    slopes = np.array([float(f(v)[1]) for v in grid])
    assert 1.0 + fast_path._MAX_SHIFT * slopes.min() > 0.1  # measured min phi' = -1.40


def test_interpolated_root():
    """Degree-5 interpolation finds a smooth root to ~1e-12; a kink is flagged."""
    T = np.linspace(0.0, 1e-3, 65)
    g = np.exp(4000 * T) - 2.0  # root at ln 2 / 4000
    i = int(np.flatnonzero(g > 0)[0])
    assert events.interpolated_root(T, g, i) == pytest.approx(np.log(2) / 4000, abs=1e-13)
    # slope x20 at 5.05e-4, just after the root at 5.04e-4, inside the same bracket
    kinked = np.where(T < 5.05e-4, T - 5.04e-4, 20 * (T - 5.05e-4) + 1e-6)
    i = int(np.flatnonzero(kinked > 0)[0])
    assert events.interpolated_root(T, kinked, i) is None


@pytest.mark.skipif(c_compiler() is None, reason="no C compiler")
def test_compiled_integrator_same_bits(paper, tmp_path, monkeypatch, fresh_cache):
    """The third use of a long grid compiles it; results do not change; no files remain."""
    monkeypatch.chdir(tmp_path)
    ref = refs.step(1.0)
    runs = [sim.simulate(paper, 3.0, 3.0, ref, 1.0) for _ in range(4)]
    _, integ, _ = sim._closed_loop(ROTARY, "flow", None, ref, 1e-8, 1e-9)
    if integ.jit:
        assert any(e.compiled for e in integ._long._fns.values())
    for r in runs[1:]:
        np.testing.assert_array_equal(r.x, runs[0].x)
        assert [e.t for e in r.events] == [e.t for e in runs[0].events]
    assert list(tmp_path.iterdir()) == []
