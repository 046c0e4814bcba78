"""Trim: steady states, regimes, kink sides, named points and bad input."""

from __future__ import annotations

import math

import numpy as np
import pytest

from ehopt.linear.linearization import linearize
from ehopt.linear.rotary.operating_points import (
    OperatingSpec,
    TrimError,
    load_operating_points,
    parse_op,
    trim,
)
from ehopt.model.presets import load_preset


@pytest.fixture(scope="module")
def paper():
    return load_preset("paper")


def _statics(p, op):
    """Residuals of the steady-state equations, recomputed by hand (SI)."""
    omega, pl, q = op.x[1:]
    s = np.sign(q)
    Q = q * math.sqrt(1 - s * pl / p.Ps)
    flow = Q - p.Vm * omega - p.Le * pl
    valve = q - p.Kx * op.vx
    torque = p.Vm * pl - p.B * omega - op.t_load - op.regime.friction_torque
    return flow, valve, torque


def test_rest_is_the_origin(paper):
    op = trim(paper)
    np.testing.assert_array_equal(op.x, 0.0)
    assert op.u == 0 and op.t_load == 0
    assert op.regime.stuck and op.regime.valve == "linear" and op.residual == 0


@pytest.mark.parametrize(
    ("cond", "valve", "friction"),
    [
        ({"omega": 30.0}, "linear", "slipping +"),
        ({"omega": -30.0, "t_load": -1.0}, "linear", "slipping -"),
        ({"u": 0.3}, "linear", "slipping -"),  # Kx < 0: positive voltage runs backwards
        ({"u": 0.06}, "linear", "stuck"),  # below the ~0.065 V breakaway voltage
        ({"u": 1.5}, "saturated", "slipping -"),
        ({"u": 1.0}, "saturation edge", "slipping -"),
        ({"t_load": 2.0}, "linear", "stuck"),
        ({"p_load": 1e6, "u": -0.3}, "linear", "slipping +"),
        ({"p_load": 2e6, "omega": 0.0}, "linear", "stuck"),
    ],
)
def test_trim_regimes_and_statics(paper, cond, valve, friction):
    op = trim(paper, **cond)
    assert op.success
    assert op.regime.valve == valve
    assert op.regime.friction == friction
    flow, vbal, torque = _statics(paper, op)
    assert abs(flow) < 1e-15 and abs(vbal) < 1e-15 and abs(torque) < 1e-9
    if op.regime.stuck:
        assert op.x[1] == 0 and abs(op.regime.friction_torque) <= paper.Tc
    else:
        assert op.regime.friction_torque == pytest.approx(np.sign(op.x[1]) * paper.Tc)
    for key, value in cond.items():  # the conditions hold exactly
        got = {"omega": op.x[1], "p_load": op.x[2], "u": op.u, "t_load": op.t_load}[key]
        assert got == value
    assert op.residual < 1e-6


def test_speed_condition_gives_the_steady_valve_voltage(paper):
    # slipping at omega: Vm*p = B*omega + Tc; flow Kx*Vx*sqrt(1 - p/Ps) = Vm*omega + Le*p
    w = 30.0
    op = trim(paper, omega=w)
    p = (paper.B * w + paper.Tc) / paper.Vm
    vx = (paper.Vm * w + paper.Le * p) / (paper.Kx * math.sqrt(1 - p / paper.Ps))
    assert op.x[2] == pytest.approx(p, rel=1e-12)
    assert op.vx == pytest.approx(vx, rel=1e-12)


def test_deadband_regimes_and_sides(paper):
    p = paper.with_(beta=0.05)
    inside = trim(p, u=0.02)
    assert inside.regime.valve == "deadband" and inside.vx == 0 and inside.regime.in_deadband
    lin_out = linearize(p, inside)
    assert lin_out.valve_slope == 1.0 and "deadband" in lin_out.kinks[0]
    lin_in = linearize(p, OperatingSpec(u=0.02, deadband="inside"))
    assert lin_in.valve_slope == 0.0 and np.all(lin_in.B[:, 0] == 0)
    edge = trim(p, u=0.05)
    assert edge.regime.valve == "deadband edge"
    # one-sided finite differences of the exact drive agree with the chosen side
    from ehopt.linear.rotary.operating_points import valve_drive_value

    h = 1e-7
    assert (valve_drive_value(0.05 + h, p) - valve_drive_value(0.05, p)) / h == pytest.approx(1.0)
    assert (valve_drive_value(0.05, p) - valve_drive_value(0.05 - h, p)) / h == 0.0
    assert linearize(p, edge).valve_slope == 1.0
    assert linearize(p, OperatingSpec(u=0.05, deadband="inside")).valve_slope == 0.0
    # a speed needs the drive beyond the deadband: u = Vx - beta (Vx < 0)
    op = trim(p, omega=30.0)
    assert op.u == pytest.approx(op.vx - 0.05)


def test_saturation_sides(paper):
    edge = trim(paper, u=1.0)
    assert linearize(paper, edge).valve_slope == 1.0
    assert linearize(paper, OperatingSpec(u=1.0, saturation="outside")).valve_slope == 0.0
    sat = linearize(paper, OperatingSpec(u=1.5))
    assert sat.valve_slope == 0.0 and any("saturated" in k for k in sat.kinks)


def test_friction_sides_at_rest(paper):
    slip = linearize(paper)
    stuck = linearize(paper, OperatingSpec(friction="stuck"))
    assert slip.friction == "slip" and stuck.friction == "stuck"
    assert np.all(stuck.A[1] == 0) and np.all(stuck.B[1] == 0)  # omega' = 0
    assert slip.A[1, 2] > 0  # pressure accelerates the shaft
    # Coulomb friction is a constant torque on the slip side: Tc drops out of the Jacobian
    np.testing.assert_array_equal(linearize(paper.with_(Tc=0.0)).A, slip.A)
    moving = linearize(paper, OperatingSpec(omega=30.0, friction="stuck"))
    assert moving.friction == "slip" and "not applicable" in moving.kinks[0]


def test_flow_side_at_null_flow_with_pressure(paper):
    # Without leakage the valve holds pressure at q = 0, where sqrt(1 -/+ p/Ps) jumps.
    p = paper.with_(Le=0.0)
    op = trim(p, t_load=2.0)
    assert op.x[3] == 0 and op.x[2] > 0
    plus, minus = linearize(p, op), linearize(p, OperatingSpec(t_load=2.0, flow="-"))
    ratio = plus.A[2, 3] / minus.A[2, 3]
    pl = op.x[2]
    assert ratio == pytest.approx(math.sqrt((1 - pl / p.Ps) / (1 + pl / p.Ps)), rel=1e-12)
    assert any("flow direction" in k for k in plus.kinks)


@pytest.mark.parametrize(
    ("cond", "match"),
    [
        ({"t_load": 6.0}, r"stall torque Ps\*Vm = 5.012 N m"),
        ({"t_load": 5.1}, "beyond Ps"),
        ({"omega": 200.0}, "saturated valve's reach"),
        ({"omega": 30.0, "t_load": 3.0}, "beyond the saturated drive"),
        ({"p_load": 8e6, "omega": 0.0}, "below the supply pressure"),
        ({"p_load": 2e6}, "cannot be trimmed"),
    ],
)
def test_untrimmable_points_say_why(paper, cond, match):
    with pytest.raises(TrimError, match=match):
        trim(paper, **cond)


def test_bad_specs(paper):
    with pytest.raises(TrimError, match="over-determined"):
        OperatingSpec(u=0.1, omega=3.0, t_load=0.0)
    with pytest.raises(TrimError, match="friction = 'glued'"):
        OperatingSpec(friction="glued")
    with pytest.raises(TrimError, match="omega = nan is not finite"):
        OperatingSpec(omega=math.nan)
    with pytest.raises(TrimError, match="is not a number"):
        OperatingSpec(u="0.3")


def test_named_points_all_trim(paper):
    specs = load_operating_points()
    assert {"rest", "slew_30", "hold_2Nm", "saturated"} <= set(specs)
    for name, spec in specs.items():
        op = trim(paper, spec)
        assert op.spec.name == name and op.success


def test_parse_op(paper, tmp_path):
    assert parse_op(["rest"]).name == "rest"
    spec = parse_op(["omega=30", "t_load=0.5"])
    assert spec.omega == 30.0 and spec.t_load == 0.5
    spec = parse_op(["slew_30", "friction=stuck", "theta=0.2"])
    assert spec.omega == 30.0 and spec.friction == "stuck" and spec.theta == 0.2
    with pytest.raises(TrimError, match="unknown operating point"):
        parse_op(["nowhere"])
    with pytest.raises(TrimError, match="unknown key 'speed'"):
        parse_op(["speed=3"])
    with pytest.raises(TrimError, match="value 'fast' of omega is not a number"):
        parse_op(["omega=fast"])
    with pytest.raises(TrimError, match="over-determined"):
        parse_op(["slew_30", "u=0.1", "p_load=1e5"])
    bad = tmp_path / "ops.toml"
    bad.write_text("[a]\nspeed = 3\n")
    with pytest.raises(TrimError, match=r"\[a\] unknown key\(s\) \['speed'\]"):
        load_operating_points(bad)
