"""Linearisation through the family interface: Jacobians against finite differences on both
families, the cylinder's hydraulic frequency against its closed form, trims, the CLI."""

from __future__ import annotations

import json

import numpy as np
import pytest

from ehopt import cli
from ehopt.linear.family_linear import (
    FamilyTrimError,
    _functions,
    family_margins,
    linearize_family,
    trim_family,
)
from ehopt.model.families import CYLINDER, ROTARY
from ehopt.model.presets import load_preset

CYL = load_preset("cylinder")
PAPER = load_preset("paper")


@pytest.mark.parametrize("params, op", [(PAPER, "rest"), (CYL, "rest_mid"), (CYL, "slew_out"),
                                        (CYL, "slew_in")])  # fmt: skip
def test_jacobian_matches_central_differences(params, op):
    family = type(params).family
    plant = linearize_family(params, op)
    f, _, _ = _functions(family)
    p, scale = params.to_vector(), family.state_scale
    x0, u0, mode = plant.op.x, plant.op.u, plant.op.mode

    def zdot(z, u):
        return np.asarray(f(z * scale, u, mode, p), float).ravel() / scale

    z0 = x0 / scale
    # forward differences: at a valve at null (s = 0, q = 0) the model is on the opening
    # branch from the right, the side AD takes; a central difference would average two
    h = 1e-7
    fd = np.column_stack([(zdot(z0 + h * e, u0) - zdot(z0, u0)) / h for e in np.eye(len(z0))])
    tol = 1e-5 * np.max(np.abs(plant.A))
    np.testing.assert_allclose(plant.A, fd, rtol=0, atol=tol)
    fd_u = (zdot(z0, u0 + 1e-7) - zdot(z0, u0)) / 1e-7
    np.testing.assert_allclose(plant.B.ravel(), fd_u, rtol=1e-5, atol=1e-9 * np.abs(fd_u).max())


@pytest.mark.parametrize("op", ["rest_mid", "rest_retracted", "rest_extended"])
def test_cylinder_hydraulic_frequency_at_rest_is_the_closed_form(op):
    plant = linearize_family(CYL, op)
    wh, dh = plant.hydraulic_mode()
    x = plant.op.x[0]
    assert wh == pytest.approx(CYLINDER.rest_frequency(CYL, x), rel=1e-3)
    assert 0 < dh < 0.05  # a critical-centre valve at null adds no damping


def test_slewing_points_are_steady_states_in_their_direction():
    f, _, _ = _functions(CYLINDER)
    for name, sign in (("slew_out", 1), ("slew_in", -1)):
        op = trim_family(CYL, name)
        xdot = np.asarray(f(op.x, op.u, op.mode, CYL.to_vector()), float).ravel()
        assert np.sign(op.x[1]) == sign and op.mode == sign
        np.testing.assert_allclose(xdot[1:] / CYLINDER.state_scale[1:], 0.0, atol=1e-8)
        assert CYL.Pt < op.x[2] < CYL.Ps and CYL.Pt < op.x[3] < 1.1 * CYL.Ps
    # the directional asymmetry of the single-rod cylinder: not the same speed out and in
    out, back = trim_family(CYL, "slew_out").x[1], trim_family(CYL, "slew_in").x[1]
    assert abs(abs(out) - abs(back)) > 0.05 * abs(out)


def test_margins_fall_with_the_gain_and_velocity_feedback_has_a_limit():
    gm = [family_margins(CYL, kp, 0.0, "rest_mid").gain_margin_db for kp in (5.0, 10.0, 20.0)]
    assert gm[0] > gm[1] > gm[2] > 0
    assert not family_margins(CYL, 20.0, 0.5, "rest_mid").stable
    assert family_margins(PAPER, 3.0, 3.0, "rest").stable


def test_unknown_point_is_a_clear_error():
    with pytest.raises(FamilyTrimError, match="'slew_up' is not one of the cylinder family's"):
        trim_family(CYL, "slew_up")
    assert list(ROTARY.operating_points(PAPER)) == ["rest"]


def test_cli_linearize_cylinder_writes_the_study_and_report(tmp_path, capsys):
    out = tmp_path / "lin"
    assert cli.main(["linearize", "--preset", "cylinder", "--kp", "20", "--kd", "0",
                     "--op", "slew_out", "--out", str(out)]) == 0  # fmt: skip
    text = capsys.readouterr().out
    assert "rest_mid: omega_h = " in text and "closed form" in text
    s = json.loads((out / "summary.json").read_text())
    assert s["study"] == "linearize_family" and s["operating_point"] == "slew_out"
    assert {p["name"] for p in s["points"]} == set(CYLINDER.operating_points(CYL))
    assert (out / "report.md").read_text().startswith("# Linearisation: differential cylinder")
    for name in s["figures"]:
        assert (out / name).stat().st_size > 10_000
    assert cli.main(["linearize", "--preset", "cylinder", "--op", "rest",
                     "--out", str(tmp_path / "bad")]) == 2  # fmt: skip
    assert "rest_mid, rest_retracted" in capsys.readouterr().err
    assert not (tmp_path / "bad").exists()


def test_cli_linearize_cylinder_refuses_the_rotary_study_options(tmp_path, capsys):
    """--quick, --no-sweep, --scaling, --amplitudes belong to the rotary's own study
    (`Family.linear_study`): the cylinder's refuses them before anything runs."""
    out = tmp_path / "x"
    for extra in (["--quick"], ["--no-sweep"], ["--scaling", "bar_1e-4"], ["--amplitudes", "0.01"]):
        assert cli.main(["linearize", "--preset", "cylinder", "--out", str(out), *extra]) == 2
        assert f"{extra[0]}: not used with the cylinder family" in capsys.readouterr().err
    assert not out.exists()
    assert ROTARY.linear_study == "ehopt.linear.rotary.study:run" and CYLINDER.linear_study is None


@pytest.mark.parametrize("preset, kp, kd", [("paper", 6.0, 5.0), ("cylinder", 30.0, 0.05)])
def test_margins_without_bandwidth_are_the_same_margins(preset, kp, kd):
    """``bandwidth=False`` (the tuners' phase-margin and crossover calls) leaves only the
    bandwidth out: every other entry is the full call's, bit for bit."""
    from ehopt.linear.loop import rest_margins

    params = load_preset(preset)
    full = rest_margins(params, kp, kd)
    lean = rest_margins(params, kp, kd, bandwidth=False)
    assert np.isfinite(full["bandwidth_rad_s"]) and np.isnan(lean["bandwidth_rad_s"])
    assert {k: v for k, v in full.items() if k != "bandwidth_rad_s"} == {
        k: v for k, v in lean.items() if k != "bandwidth_rad_s"
    }
