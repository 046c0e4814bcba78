"""End-to-end tests of the ``ehopt`` command line (in-process and via a subprocess)."""

from __future__ import annotations

import csv
import io
import json
import subprocess
import sys

import numpy as np
import pytest

from ehopt import cli
from ehopt.cli import simulate as cli_simulate
from ehopt.model import references
from ehopt.model.families.rotary_params import Params
from ehopt.model.families.rotary_servo import flow_to_eq8
from ehopt.model.presets import load_preset
from ehopt.sim.closed_loop import CSV_COLUMNS, SimulationError, simulate

BASE = ["simulate", "--kp", "3", "--kd", "3", "--t-final", "1.5"]


def read_csv(path):
    with open(path, newline="") as fh:
        rows = list(csv.reader(fh))
    return rows[0], np.array(rows[1:], dtype=float)


def run_cli(capsys, args):
    code = cli.main([str(a) for a in args])
    out, err = capsys.readouterr()
    return code, out, err


def test_simulate_step_writes_csv_matching_the_api(tmp_path, capsys):
    out = tmp_path / "run.csv"
    code, stdout, stderr = run_cli(capsys, [*BASE, "--amplitude", "1.0", "--out", out])
    assert code == 0, stderr
    header, data = read_csv(out)
    assert tuple(header) == CSV_COLUMNS
    assert data.shape == (1501, 7)  # 1.5 s at dt = 1 ms, both ends included
    t, ref, theta_load, omega, p_load, q, u = data.T
    np.testing.assert_allclose(t, np.arange(1501) * 1e-3, atol=1e-12)
    assert np.all(ref == 1.0)

    params = load_preset("paper")
    direct = simulate(params, 3.0, 3.0, references.step(1.0), 1.5)
    # the CSV keeps 10 significant digits
    assert theta_load[-1] == pytest.approx(direct.position[-1], rel=1e-9)
    np.testing.assert_allclose(u, direct.u, atol=1e-9)

    # units: omega is the motor speed [rad/s] = d(n*theta_load)/dt; u [V] within ±u_max;
    # q [m^3/s] bounded by the valve's flow at full drive; p_load [Pa] below the supply
    speed = np.gradient(params.n * theta_load, t)
    assert np.max(np.abs(speed - omega)) < 0.02 * np.max(np.abs(omega))
    assert np.max(np.abs(u)) <= params.u_max + 1e-12
    assert np.max(np.abs(q)) <= abs(params.Kx) * params.u_max * (1 + 1e-6)
    assert 1e4 < np.max(np.abs(p_load)) < params.Ps

    metrics = direct.step_metrics()
    assert "rise time (10-90 %)" in stdout
    assert f"{metrics.rise_time_s:.4g} s" in stdout
    assert "beta = 0 V (assumption" in stdout
    assert "u_max = 1 V (assumption" in stdout
    assert stderr == ""


def test_json_output_parses_and_matches(tmp_path, capsys):
    out = tmp_path / "run.csv"
    code, stdout, _ = run_cli(capsys, [*BASE, "--out", out, "--json", "--set", "u_max=0.8"])
    assert code == 0
    data = json.loads(stdout)
    params = load_preset("paper").with_(u_max=0.8)
    direct = simulate(params, 3.0, 3.0, references.step(1.0), 1.5)
    expected = direct.step_metrics().to_dict()
    assert data["metrics_kind"] == "step"
    assert set(data["metrics"]) == set(expected)
    for key, value in expected.items():
        if isinstance(value, float):
            assert data["metrics"][key] == pytest.approx(value, rel=1e-9, abs=1e-12), key
        else:
            assert data["metrics"][key] == value, key
    assert data["gains"] == {"kp": 3.0, "kd": 3.0}
    assert data["reference"]["kind"] == "step"
    assert data["reference"]["amplitude_rad"] == 1.0
    assert set(data["params"]) == set(Params.names())
    assert data["params"]["u_max"]["value"] == 0.8
    assert data["params"]["u_max"]["source"] == "user"
    assert data["params"]["beta"]["source"] == "assumption"
    assert data["params"]["Tc"]["source"] == "table1"
    assert data["final_theta_load_rad"] == pytest.approx(direct.position[-1], rel=1e-12)
    _, csv_data = read_csv(out)
    assert np.max(np.abs(csv_data[:, 6])) <= 0.8 + 1e-12


def test_sine_and_ramp_print_tracking_metrics(tmp_path, capsys):
    out = tmp_path / "sine.csv"
    args = [*BASE, "--reference", "sine", "--amplitude", "0.5", "--frequency", "0.5"]
    code, stdout, _ = run_cli(capsys, [*args, "--out", out, "--json"])
    assert code == 0
    data = json.loads(stdout)
    direct = simulate(load_preset(), 3.0, 3.0, references.sine(0.5, 0.5), 1.5)
    assert data["metrics_kind"] == "tracking"
    assert data["metrics"]["iae"] == pytest.approx(direct.tracking_metrics().iae, rel=1e-9)

    args = [*BASE, "--reference", "ramp", "--amplitude", "0.4", "--t-step", "0.2"]
    code, stdout, _ = run_cli(capsys, [*args, "--out", tmp_path / "ramp.csv"])
    assert code == 0
    assert "tracking metrics:" in stdout and "RMS error" in stdout
    _, ramp = read_csv(tmp_path / "ramp.csv")
    expected = 0.4 * np.maximum(ramp[:, 0] - 0.2, 0)  # slope [rad/s] from t-step
    np.testing.assert_allclose(ramp[:, 1], expected, atol=1e-9)


def test_step_with_initial_value_starts_at_rest_there(tmp_path, capsys):
    out = tmp_path / "down.csv"
    args = [*BASE, "--amplitude", "-0.65", "--initial", "0.2", "--t-step", "0.1", "--out", out]
    code, stdout, _ = run_cli(capsys, [*args, "--json"])
    assert code == 0
    _, data = read_csv(out)
    assert data[0, 2] == pytest.approx(0.2)  # theta_load starts at the initial value
    np.testing.assert_allclose(data[data[:, 0] < 0.1, 2], 0.2, atol=1e-12)  # at rest
    p = load_preset()
    ref = references.step(-0.65, t_step=0.1, initial=0.2)
    direct = simulate(p, 3, 3, ref, 1.5, x0=np.array([0.2 * p.n, 0, 0, 0]))
    assert json.loads(stdout)["metrics"]["final_error_pct"] == pytest.approx(
        direct.step_metrics().final_error_pct, rel=1e-9
    )


def test_csv_reference(tmp_path, capsys):
    ref_file = tmp_path / "ref.csv"
    ref_file.write_text("t,ref\n0,0.1\n0.5,0.1\n1.0,0.6\n1.5,0.6\n")
    out = tmp_path / "run.csv"
    args = [*BASE, "--reference", "csv", "--reference-csv", ref_file, "--out", out]
    code, _, _ = run_cli(capsys, args)
    assert code == 0
    _, data = read_csv(out)
    np.testing.assert_allclose(
        data[:, 1], np.interp(data[:, 0], [0, 0.5, 1, 1.5], [0.1, 0.1, 0.6, 0.6])
    )
    p = load_preset()
    direct = simulate(
        p, 3, 3, references.from_csv(ref_file), 1.5, x0=np.array([0.1 * p.n, 0, 0, 0])
    )
    assert data[-1, 2] == pytest.approx(direct.position[-1], rel=1e-9)


def test_eq8_form_recovers_the_valve_flow(tmp_path, capsys):
    out = tmp_path / "eq8.csv"
    code, _, stderr = run_cli(capsys, [*BASE, "--form", "eq8", "--out", out])
    assert code == 0, stderr
    header, data = read_csv(out)
    assert tuple(header) == CSV_COLUMNS
    p = load_preset()
    direct = simulate(p, 3, 3, references.step(1.0), 1.5, form="eq8")
    assert data[-1, 2] == pytest.approx(direct.position[-1], rel=1e-9)
    # the model's own flow -> eq8 map, applied to the CSV's q, gives back the eq8 state p_load'
    flow_state = np.column_stack([data[:, 2] * p.n, data[:, 3], data[:, 4], data[:, 5]])
    dp = flow_to_eq8(flow_state, p)[:, 3]
    scale = np.max(np.abs(direct.x[:, 3]))
    assert np.max(np.abs(dp - direct.x[:, 3])) < 1e-7 * scale


def test_params_command(capsys):
    code, stdout, _ = run_cli(capsys, ["params"])
    assert code == 0
    for name in Params.names():
        assert any(line.split()[:1] == [name] for line in stdout.splitlines()), name
    assert "assumption" in stdout and "table1" in stdout and "m^3/rad" in stdout
    code, stdout, _ = run_cli(capsys, ["params", "--set", "Tc=0", "--json"])
    data = json.loads(stdout)
    assert data["params"]["Tc"] == {
        "value": 0.0,
        "unit": "N m",
        "description": Params.description("Tc"),
        "source": "user",
        "note": "set to 0.0 N m",
    }
    assert data["params"]["Ps"]["value"] == 7e6
    assert data["derived"]["breakaway_voltage_V"] == 0.0


def test_help_explains_every_option(capsys):
    code, stdout, _ = run_cli(capsys, ["--help"])
    assert code == 0
    assert "simulate" in stdout and "params" in stdout
    code, stdout, _ = run_cli(capsys, ["simulate", "--help"])
    assert code == 0
    for unit in ("[rad]", "[rad/s]", "[Hz]", "[s]", "[V]", "[Pa]", "[m^3/s]"):
        assert unit in stdout, unit
    parser = cli.build_parser()
    sub = next(a for a in parser._actions if a.dest == "command")
    for name, subparser in sub.choices.items():
        for action in subparser._actions:
            assert action.help, f"{name} {action.option_strings} has no help"


BAD = [
    (["--kp", "-1"], "--kp", "-1"),
    (["--kp", "abc"], "--kp", "abc"),
    (["--kd", "nan"], "--kd", "nan"),
    (["--set", "foo=1"], "--set", "foo"),
    (["--set", "u_max=abc"], "--set", "abc"),
    (["--set", "u_max=-1"], "--set", "u_max=-1"),
    (["--set", "beta=2"], "--set", "beta=2"),
    (["--set", "u_max"], "--set", "u_max"),
    (["--t-final", "1.5005"], "--t-final", "1.5005"),
    (["--t-final", "-1"], "--t-final", "-1"),
    (["--t-final", "1e6"], "--t-final", "1e+06"),  # 1e9 samples: refused before allocating
    (["--dt", "0"], "--dt", "0"),
    (["--preset", "nope"], "--preset", "nope"),
    (["--preset", "missing.toml"], "--preset", "missing.toml"),
    (["--reference", "bogus"], "--reference", "bogus"),
    (["--reference", "csv"], "--reference-csv", "csv"),
    (["--reference", "csv", "--reference-csv", "{nocols}"], "--reference-csv", "ref"),
    (["--reference", "csv", "--reference-csv", "{absent}"], "--reference-csv", "absent.csv"),
    (["--amplitude", "0"], "--amplitude", "0"),
    (["--amplitude", "inf"], "--amplitude", "inf"),
    (["--frequency", "2"], "--frequency", "2"),
    (["--reference", "sine", "--frequency", "-1"], "--frequency", "-1"),
    (["--t-step", "2"], "--t-step", "2"),
    (["--form", "eq9"], "--form", "eq9"),
    (["--out", "{nodir}"], "--out", "nodir"),
]


@pytest.mark.parametrize(("extra", "option", "value"), BAD, ids=[" ".join(b[0]) for b in BAD])
def test_bad_input_exits_2_naming_the_option(tmp_path, capsys, monkeypatch, extra, option, value):
    nocols = tmp_path / "nocols.csv"
    nocols.write_text("t,x\n0,1\n1,2\n")
    files = {"nocols": nocols, "absent": tmp_path / "absent.csv", "nodir": tmp_path / "nodir/x.csv"}
    extra = [a.format(**files) for a in extra]
    monkeypatch.chdir(tmp_path)
    before = sorted(tmp_path.iterdir())
    out = tmp_path / "run.csv"
    code, stdout, stderr = run_cli(capsys, [*BASE, "--out", out, *extra])
    assert code == 2
    assert stdout == ""
    lines = stderr.strip().splitlines()
    assert len(lines) == 1, stderr
    assert option in lines[0] and value in lines[0], lines[0]
    assert "Traceback" not in stderr
    assert sorted(tmp_path.iterdir()) == before  # nothing written, not even a temp file


def test_missing_required_options_exit_2(capsys, tmp_path):
    code, _, stderr = run_cli(capsys, ["simulate", "--kp", "1", "--t-final", "1"])
    assert code == 2 and "--out" in stderr and len(stderr.strip().splitlines()) == 1
    code, _, stderr = run_cli(capsys, [])
    assert code == 2 and "command" in stderr


def test_simulation_failure_exits_1_and_writes_nothing(tmp_path, capsys, monkeypatch):
    def failing(*args, **kwargs):
        raise SimulationError("CVODES flag -4 (convergence failure)", 0.25)

    monkeypatch.setattr(cli_simulate, "simulate", failing)
    out = tmp_path / "run.csv"
    code, _, stderr = run_cli(capsys, [*BASE, "--out", out])
    assert code == 1
    assert "t = 0.25 s" in stderr and "CVODES flag -4" in stderr
    assert list(tmp_path.iterdir()) == []


def test_existing_output_is_replaced_whole(tmp_path, capsys):
    out = tmp_path / "run.csv"
    out.write_text("old content\n")
    code, _, _ = run_cli(capsys, [*BASE, "--out", out])
    assert code == 0
    header, data = read_csv(out)
    assert tuple(header) == CSV_COLUMNS and len(data) == 1501
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run.csv"]


def test_python_m_ehopt_cli_subprocess(tmp_path):
    out = tmp_path / "run.csv"
    args = [sys.executable, "-m", "ehopt.cli", *BASE, "--out", str(out), "--json"]
    proc = subprocess.run(args, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    data = json.loads(proc.stdout)
    header, rows = read_csv(out)
    assert tuple(header) == CSV_COLUMNS and len(rows) == data["samples"] == 1501
    assert rows[-1, 2] == pytest.approx(data["final_theta_load_rad"], rel=1e-9)

    bad = subprocess.run(
        [sys.executable, "-m", "ehopt.cli", *BASE, "--out", str(tmp_path / "b.csv"), "--kp", "-2"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert bad.returncode == 2
    assert bad.stderr.count("\n") == 1 and "--kp" in bad.stderr
    assert not (tmp_path / "b.csv").exists()


def test_closed_output_pipe_ends_quietly(monkeypatch):
    """`ehopt params | head -1`: the reader closes the pipe; no traceback, exit 0."""

    def closed_pipe(*args, **kwargs):
        raise BrokenPipeError(32, "Broken pipe")

    monkeypatch.setattr("builtins.print", closed_pipe)
    monkeypatch.setattr(sys, "stderr", io.StringIO())  # main closes it
    assert cli.main(["params"]) == 0


def test_cylinder_runs_speak_in_its_units(tmp_path, capsys):
    """``ehopt simulate --preset cylinder``: the reference, the metrics and the sampled
    controller in metres (relative to x0), no rotary unit or name."""
    cyl = ["simulate", "--preset", "cylinder", "--kp", "20", "--t-final", "0.1"]
    code, stdout, _ = run_cli(capsys, [*cyl, "--amplitude", "0.01", "--json",
                                       "--out", tmp_path / "a.csv"])  # fmt: skip
    assert code == 0
    ref = json.loads(stdout)["reference"]
    assert ref.pop("description") == "step 0 -> 0.01 m at t = 0 s from x0 = 0.15 m"
    assert ref == {"kind": "step", "origin_m": 0.15, "amplitude_m": 0.01, "initial_m": 0.0,
                   "t_step_s": 0.0}  # fmt: skip
    sampled = ["--sample-time", "0.001", "--speed-source", "position_difference",
               "--position-noise", "5e-6"]  # fmt: skip
    code, stdout, _ = run_cli(capsys, [*cyl, "--reference", "ramp", "--amplitude", "0.1",
                                       *sampled, "--out", tmp_path / "b.csv"])  # fmt: skip
    assert code == 0 and "ramp 0.1 m/s from t = 0 s from x0 = 0.15 m" in stdout
    assert "IAE" in stdout and " m s\n" in stdout and " m^2 s\n" in stdout and "um" in stdout
    assert "rad" not in stdout.replace("rad/s", "").replace("omega_h", "")


def test_converter_ranges_default_to_the_familys_deployable_loop(tmp_path, capsys):
    """A converter's range belongs to the servo's sensors: --position-bits on the cylinder
    quantises over its deployable loop's +-0.3 m (not the rotary servo's +-pi rad, which
    would be a 1.5 mm step at 12 bits); the rotary servo keeps pi rad and 200 rad/s, and a
    range given on the command line wins."""
    sampled = ["--t-final", "0.05", "--sample-time", "1e-3", "--position-bits", "12", "--json"]
    runs = {
        "cylinder": ["--preset", "cylinder", "--kp", "20", "--amplitude", "0.01"],
        "rotary": ["--kp", "3", "--kd", "3"],
        "given": [
            "--preset",
            "cylinder",
            "--kp",
            "20",
            "--amplitude",
            "0.01",
            "--position-range",
            "0.5",
        ],  # fmt: skip
    }
    ranges = {}
    for name, extra in runs.items():
        args = ["simulate", *extra, *sampled, "--out", tmp_path / f"{name}.csv"]
        code, stdout, _ = run_cli(capsys, args)
        assert code == 0
        imp = json.loads(stdout)["implementation"]
        ranges[name] = (imp["position_range_rad"], imp["speed_range_rad_s"])
    assert ranges == {"cylinder": (0.3, 1.0), "rotary": (np.pi, 200.0), "given": (0.5, 1.0)}
