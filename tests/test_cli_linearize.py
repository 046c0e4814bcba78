"""``ehopt linearize``: outputs, and bad input rejected before anything is written."""

from __future__ import annotations

import json

import numpy as np
import pytest

from ehopt import cli


@pytest.mark.parametrize(
    ("args", "match"),
    [
        (["--op", "t_load=6"], "stall torque"),
        (["--op", "omega=300"], "saturated valve's reach"),
        (["--op", "speed=3"], "unknown key 'speed'"),
        (["--op", "nowhere"], "unknown operating point"),
        (["--kp", "0"], "--kp 0"),
        (["--kd", "-1"], "--kd -1"),
        (["--amplitudes", "0,1"], "--amplitudes"),
        (["--set", "Tc=-1"], "Tc"),
    ],
)
def test_bad_input_exits_2_and_writes_nothing(tmp_path, capsys, args, match):
    out = tmp_path / "lin"
    code = cli.main(["linearize", *args, "--no-sweep", "--out", str(out)])
    assert code == 2
    assert match in capsys.readouterr().err
    assert not out.exists()
    assert list(tmp_path.iterdir()) == []  # no temp folder left behind either


def test_linearize_writes_linearization_json(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("MPLBACKEND", "Agg")
    out = tmp_path / "lin"
    code = cli.main(
        ["linearize", "--op", "slew_30", "--kp", "2", "--kd", "1", "--no-sweep", "--out", str(out)]
    )
    assert code == 0
    text = capsys.readouterr().out
    assert "slipping +" in text and "phase margin" in text
    lin = json.loads((out / "linearization.json").read_text())
    summary = json.loads((out / "summary.json").read_text())
    assert lin["states"] == ["theta", "omega", "p_load", "q"]
    assert lin["state_units"] == ["rad", "rad/s", "MPa", "L/min"]
    assert lin["inputs"] == ["u", "t_load"] and lin["outputs"][0] == "theta_load"
    assert np.array(lin["A"]).shape == (4, 4) and np.array(lin["B"]).shape == (4, 2)
    assert lin["operating_point"]["omega_rad_s"] == 30.0
    assert lin["operating_point"]["regime"]["friction"] == "slipping +"
    assert lin["margins"]["kp"] == 2.0 and lin["margins"]["stable"] is True
    assert summary["sine_sweep"] is None and summary["provenance"]["study"] == "linearize"
    # the written A reproduces the poles it lists
    poles = np.sort_complex(np.linalg.eigvals(np.array(lin["A"])))
    listed = np.sort_complex(np.array([complex(*p) for p in lin["poles_rad_s"]]))
    np.testing.assert_allclose(poles, listed, rtol=1e-12, atol=1e-12)
