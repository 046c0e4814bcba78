"""The differential-cylinder family: preset, physics, exact simulation against scipy, errors.

The reference is an independent numpy/scipy implementation of the issue's equations
(`_rhs`, `_scipy_run`): `solve_ivp` (Radau) with events for the stick/slip switches,
restarted in the new friction mode at each. The exact simulator must agree with it to
the tolerances asked of both.
"""

from __future__ import annotations

import functools
import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from ehopt.model.families import CYLINDER, FAMILIES
from ehopt.model.families.cylinder import CylinderParams, effective_bulk_modulus, null_pressures
from ehopt.model.paramset import ParameterError
from ehopt.model.presets import load_preset, params_from_preset
from ehopt.model.references import step
from ehopt.sim.closed_loop import simulate
from ehopt.sim.hybrid import SimulationError
from ehopt.sim.openloop import replay_open_loop

CYL = load_preset("cylinder")


def _sqr(z):
    return np.sign(z) * np.sqrt(abs(z))


def _rhs(x, u, mode, p: CylinderParams):
    """The issue's equations, in numpy (independent of the CasADi model)."""
    pos, vel, pa, pb, s = x
    vx = min(max(u, -p.u_max), p.u_max)
    vx = 0.0 if abs(vx) <= p.beta else vx - math.copysign(p.beta, vx)
    cv = p.Qn / math.sqrt(p.dpn / 2)
    if s >= 0:
        qa, qbo = cv * s * _sqr(p.Ps - pa), cv * s * _sqr(pb - p.Pt)
    else:
        qa, qbo = cv * s * _sqr(pa - p.Pt), cv * s * _sqr(p.Ps - pb)

    def kh(pr):  # the issue's form (pressures stay positive in these runs)
        a = p.air_fraction * p.p_atm
        return p.Kh * (1 + a / pr) / (1 + a * p.Kh / pr**2)

    leak = p.Ci * (pa - pb)
    dpa = kh(pa) / (p.V0_A + p.A_A * pos) * (qa - p.A_A * vel - leak)
    dpb = kh(pb) / (p.V0_B + p.A_B * (p.stroke - pos)) * (-qbo + p.A_B * vel + leak)
    force = p.A_A * pa - p.A_B * pb - p.B * vel - p.F_ext
    dv = 0.0 if mode == 0 else (force - p.Fc * mode) / p.m
    return np.array([vel if mode else 0.0, dv, dpa, dpb, (vx / p.u_max - s) / p.tau])


def _drive(x, p):
    return p.A_A * x[2] - p.A_B * x[3] - p.F_ext


def _scipy_run(p, u_of, x0, t_grid, rtol=1e-10):
    """Exact cylinder under ``u_of(t, x)`` with stick/slip events, on ``t_grid``."""
    x, t0, mode = np.array(x0, float), float(t_grid[0]), 0
    out = np.empty((len(t_grid), 5))
    out[0] = x
    scale = np.array([0.1, 0.1, 1e6, 1e6, 1.0])
    events = []
    while t0 < t_grid[-1] - 1e-15:
        if mode == 0:

            def ev(t, z, m=mode):
                return abs(_drive(z, p)) - p.Fc
        else:

            def ev(t, z, m=mode):
                return m * z[1]

        ev.terminal, ev.direction = True, (1 if mode == 0 else -1)
        todo = t_grid[t_grid > t0]
        sol = solve_ivp(lambda t, z, m=mode: _rhs(z, u_of(t, z), m, p), (t0, t_grid[-1]), x,
                        method="Radau", t_eval=todo, events=ev, rtol=rtol,
                        atol=1e-12 * scale)  # fmt: skip
        assert sol.status >= 0, sol.message
        if len(sol.t):  # an event before the first output time leaves no samples
            out[np.searchsorted(t_grid, sol.t)] = np.asarray(sol.y).T
        if sol.status == 1:  # an event: switch mode
            t0, x = float(sol.t_events[0][0]), sol.y_events[0][0].copy()
            x[1] = 0.0
            d = _drive(x, p)
            mode = 0 if (mode != 0 and abs(d) <= p.Fc) else int(np.sign(d))
            events.append((t0, mode))
        else:
            break
    return out, events


def test_preset_is_the_issues_cylinder_with_its_sources():
    assert type(CYL).family is CYLINDER and FAMILIES["cylinder"] is CYLINDER
    assert pytest.approx(math.pi / 4 * 0.05**2, rel=1e-4) == CYL.A_A
    assert pytest.approx(math.pi / 4 * (0.05**2 - 0.036**2), rel=1e-3) == CYL.A_B
    expected = {"stroke": 0.3, "x0": 0.15, "Kh": 1.4e9, "air_fraction": 0.005, "m": 20.0,
                "Fc": 100.0, "Qn": 6.667e-4, "dpn": 70e5, "tau": 3e-3, "Ps": 140e5, "Pt": 1e5,
                "u_max": 10.0, "Ks": 33.33, "Kt": 10.0, "Ci": 1e-13, "B": 500.0}  # fmt: skip
    for name, value in expected.items():
        assert getattr(CYL, name) == value, name
    rows = CYL.table()
    assert len(rows) == 24 and all(r["source"] == "assumption" for r in rows)
    assert all("typical catalogue value" in r["note"] for r in rows)


def test_rest_state_is_in_force_balance_at_the_null_pressures():
    for f_ext in (0.0, 2000.0, -1500.0):
        p = CYL.with_(F_ext=f_ext)
        x = CYLINDER.rest_state(p, p.x0)
        assert x[1] == 0 and x[4] == 0 and x[0] == p.x0
        assert p.A_A * x[2] == pytest.approx(p.A_B * x[3] + f_ext, rel=1e-12)
        ratio = (p.Ps - x[2]) / (x[3] - p.Pt)
        assert ratio == pytest.approx((p.A_A / p.A_B) ** 2, rel=1e-12)
        assert (x[2], x[3]) == null_pressures(p)
    # and the exact model holds it: at rest with the valve at null and a tight seal nothing
    # moves (with Ci > 0 the seal leaks B to A and the piston creeps out, as real ones do)
    sealed = CYL.with_(Ci=0.0)
    run = replay_open_loop(sealed, np.array([0.0, 0.1]), np.array([0.0]), samples_per_interval=10)
    assert np.all(run.x == CYLINDER.rest_state(sealed, sealed.x0)) and np.all(run.modes == 0)
    creep = replay_open_loop(CYL, np.array([0.0, 0.2]), np.array([0.0]), samples_per_interval=10)
    assert creep.x[-1, 0] > CYL.x0 and creep.events[0].mode_after == 1


def test_bad_presets_name_the_field():
    base = {name: {"value": getattr(CYL, name), "unit": CYL.unit(name)} for name in CYL.names()}
    cases = [
        ({**base, "family": "linear_motor"}, "family = 'linear_motor'"),
        ({k: v for k, v in base.items() if k != "Fc"} | {"family": "cylinder"}, "missing"),
        ({**base, "family": "cylinder", "m": {"value": -1.0, "unit": "kg"}}, "m = -1.0"),
        ({**base, "family": "cylinder", "A_B": {"value": 3e-3, "unit": "m^2"}}, "A_B = 0.003"),
        ({**base, "family": "cylinder", "x0": {"value": 0.4, "unit": "m"}}, "x0 = 0.4"),
        ({**base, "family": "cylinder", "Pt": {"value": 2e7, "unit": "Pa"}}, "Pt = 2"),
    ]
    for data, words in cases:
        with pytest.raises(ParameterError, match=words.replace("(", r"\(")):
            params_from_preset(data, "test.toml")


def test_effective_bulk_modulus_falls_to_zero_with_the_pressure():
    kh = np.asarray(effective_bulk_modulus(np.array([1e3, 1e5, 1e6, 1e7, 1e8]), 1.4e9, 0.005, 1e5))
    # near zero Kh_e ~ p (1 + p/(a p_atm)): the oil-air mix is as soft as the gas
    assert np.all(np.diff(kh) > 0) and kh[0] < 1e4 and kh[-1] == pytest.approx(1.4e9, rel=1e-3)
    # the issue's formula for p > 0
    a = 0.005 * 1e5
    assert kh[2] == pytest.approx(1.4e9 * (1 + a / 1e6) / (1 + a * 1.4e9 / 1e6**2), rel=1e-12)
    assert float(effective_bulk_modulus(0.0, 1.4e9, 0.005, 1e5)) == 0.0


@functools.cache
def _scipy_step(kp: float, kd: float, amplitude: float, t_final: float):
    """The scipy reference of a step from rest at x0 on the 1 ms grid (computed once)."""
    p = CYL

    def u_of(t, x):
        ref = p.x0 + (amplitude if t > 0 else 0.0)
        return p.Ka * (kp * p.Ks * (ref - x[0]) - kd * p.Kt * x[1])

    grid = np.linspace(0.0, t_final, round(t_final / 1e-3) + 1)
    return _scipy_run(p, u_of, CYLINDER.rest_state(p, p.x0), grid)


@pytest.mark.parametrize("integrator", ["dopri5", "cvodes"])  # the family's, the other
@pytest.mark.parametrize("kp, kd, amplitude", [(5.0, 0.5, 0.05), (8.0, 0.3, -0.05)])
def test_closed_loop_step_matches_scipy_with_events(kp, kd, amplitude, integrator):
    t_final = 0.2
    res = simulate(CYL, kp, kd, step(amplitude), t_final, dt=1e-3, integrator=integrator)
    assert res.stats["path"] == ("compiled" if integrator == "dopri5" else "fast")
    assert np.array_equal(res.t, np.linspace(0.0, t_final, len(res.t)))
    p = CYL
    ref_x, events = _scipy_step(kp, kd, amplitude, t_final)
    assert events and events[0][1] == np.sign(amplitude)  # breaks away in the step's direction
    np.testing.assert_allclose(res.x[:, 0], ref_x[:, 0], rtol=0, atol=2e-7)  # m
    np.testing.assert_allclose(res.x[:, 1], ref_x[:, 1], rtol=0, atol=2e-5)  # m/s
    np.testing.assert_allclose(res.x[:, 2:4], ref_x[:, 2:4], rtol=0, atol=2e3)  # Pa of ~3 MPa
    assert np.all(res.ref == p.x0 + amplitude)  # absolute [m]: the step is on from t = 0
    assert np.sign(res.x[-1, 0] - p.x0) == np.sign(amplitude)
    m = res.step_metrics()  # in metres from x0: 10 % of the step is reached
    assert m.t10_s == pytest.approx(
        np.interp(
            p.x0 + 0.1 * amplitude,
            *((res.x[:, 0], res.t) if amplitude > 0 else (res.x[::-1, 0], res.t[::-1])),
        ),
        abs=1e-3,
    )


def test_stiction_holds_a_small_drive():
    """A drive whose pressure force stays below Fc leaves the piston exactly where it is;
    a larger one breaks it away, in its direction, when the force reaches Fc."""
    sealed = CYL.with_(Ci=0.0)  # no creep through the piston seal
    t_nodes = np.array([0.0, 0.02])
    run = replay_open_loop(sealed, t_nodes, np.array([1e-4]), samples_per_interval=20)
    drive = sealed.A_A * run.x[:, 2] - sealed.A_B * run.x[:, 3] - sealed.F_ext
    assert 0 < np.max(np.abs(drive)) < sealed.Fc  # the valve did push
    assert np.all(run.x[:, 0] == sealed.x0) and np.all(run.x[:, 1] == 0)
    assert np.all(run.modes == 0) and not run.events
    run = replay_open_loop(sealed, t_nodes, np.array([0.5]), samples_per_interval=200)
    assert run.x[-1, 0] > sealed.x0 and run.events[0].mode_after == 1
    k = np.searchsorted(run.t, run.events[0].t)  # first sample after the breakaway
    assert sealed.A_A * run.x[k - 1, 2] - sealed.A_B * run.x[k - 1, 3] <= sealed.Fc


def test_hard_braking_of_a_retraction_keeps_every_pressure_above_zero():
    """Full speed in, then the valve reversed: the rod side, open to tank and expanding
    behind a 1 t load, falls below tank pressure onto its entrained air, never below 0."""
    heavy = CYL.with_(m=1000.0)
    t_nodes = np.array([0.0, 0.05, 0.15])
    run = replay_open_loop(heavy, t_nodes, np.array([-10.0, 10.0]), samples_per_interval=500)
    assert run.x[:, 1].min() < -0.35  # it did retract fast
    assert 0.0 < run.x[:, 3].min() < heavy.Pt and run.x[:, 2:4].min() > 0.0
    # the same braking on air-free oil asks for a negative absolute pressure
    pure = replay_open_loop(heavy.with_(air_fraction=0.0), t_nodes, np.array([-10.0, 10.0]),
                            samples_per_interval=500)  # fmt: skip
    assert pure.x[:, 3].min() < 0.0


def test_leaving_the_stroke_names_the_time():
    with pytest.raises(SimulationError, match=r"leaves its range \[0, 0.3\] m at t = ") as info:
        simulate(CYL, 5.0, 0.5, step(0.2), 1.0)  # 0.15 + 0.2 m is past the end stop
    assert 0 < info.value.t_fail < 1.0


# ----------------------------------------------------------------------------- sampled loop


def test_sampled_loop_without_a_speed_sensor_converges_to_the_analog_loop():
    """Speed from the differenced position, ideal converters: the error falls like Ts."""
    from ehopt.model.implementation import Implementation

    analog = simulate(CYL, 20.0, 0.05, step(0.05), 0.2)
    errors = []
    for ts in (2e-4, 1e-4):
        imp = Implementation(controller="sampled", sample_time_s=ts,
                             speed_source="position_difference")  # fmt: skip
        res = simulate(CYL, 20.0, 0.05, step(0.05), 0.2, implementation=imp)
        assert res.x.shape == analog.x.shape and res.state_names == CYLINDER.state_names
        errors.append(np.max(np.abs(res.x[:, 0] - analog.x[:, 0])))
    assert errors[1] < 2e-5 and errors[1] == pytest.approx(errors[0] / 2, rel=0.2)  # O(Ts)


def test_position_difference_feeds_the_law_the_differenced_readings():
    from ehopt.model.implementation import Implementation
    from ehopt.sim.sampled import PDLaw

    imp = Implementation(controller="sampled", sample_time_s=1e-3,
                         speed_source="position_difference")  # fmt: skip
    law = PDLaw(CYL, 20.0, 0.5, imp)
    ref = CYL.x0 + 0.05
    for y_prev, y in ((CYL.x0, CYL.x0), (CYL.x0, CYL.x0 + 1e-4), (CYL.x0 + 1e-4, CYL.x0 + 3e-4)):
        u, u_law = law.step(ref, y, 123.0)  # a speed reading, unused without a sensor
        v = (y - y_prev) / 1e-3
        assert u_law == pytest.approx(CYL.Ka * (20.0 * CYL.Ks * (ref - y) - 0.5 * CYL.Kt * v))
        assert u == min(max(u_law, -CYL.u_max), CYL.u_max)


def test_speed_source_is_validated():
    from ehopt.model.implementation import Implementation, ImplementationError

    with pytest.raises(ImplementationError, match="speed_source = 'tacho'"):
        Implementation(controller="sampled", sample_time_s=1e-3, speed_source="tacho")
    with pytest.raises(ImplementationError, match="speed_source"):
        Implementation(speed_source="position_difference")  # only a sampled loop differences
    imp = Implementation(controller="sampled", sample_time_s=1e-3)
    assert "speed_source" not in imp.to_dict()  # tables saved before the option read back equal
    assert imp.with_(speed_source="position_difference").to_dict()["speed_source"] == (
        "position_difference"
    )


def test_parameter_sets_pickle_for_worker_processes():
    import pickle

    for params in (CYL.with_(m=30.0), load_preset("paper")):
        back = pickle.loads(pickle.dumps(params))
        assert back == params and type(back) is type(params)
        assert dict(back.provenance) == dict(params.provenance)
