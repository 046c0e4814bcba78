"""The NMPC as C: the exported folder builds with make, and its step is the Python RTI's.

Every closed loop runs on the exact sampled plant (stick/slip friction, hard
saturation). The C step and the Python reference (`NMPC`, solver "rti",
qpOASES) build the same QP with the same CasADi functions (`RTIProblem.lin_fn`,
``condense_fn``, `ehopt.mpc.preview`); the QP is strictly convex, so its solution
is unique, and the two active-set solvers stop at it to ~1e-10 relative: the
commands agree to 1e-7 V at every sample (measured: at most ~1e-9 V; the margin
covers the growth of 1e-10 differences through the plant's stick/slip events).
"""

import ctypes
import json
import os
import re
import stat
import subprocess

import numpy as np
import pytest

from ehopt.cli import main
from ehopt.export.mpc import c_compiler, config_from_study
from ehopt.export.mpc_runtime import CompiledNMPC, build_cached
from ehopt.model import references as refs
from ehopt.model.presets import load_preset
from ehopt.mpc.config import OCPConfig
from ehopt.mpc.controller import NMPC, MPCConfig, run_closed_loop
from ehopt.sim.plant import SampledPlant

PAPER = load_preset("paper")
U_TOL_V = 1e-7
needs_cc = pytest.mark.skipif(c_compiler() is None, reason="no gcc/make: cannot build the C folder")


def _python_rti(ref, **kwargs) -> NMPC:
    return NMPC(PAPER, ref, MPCConfig(jit=False, on_deadline="count", **kwargs))


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    """The full-state NMPC as a user gets it: ``ehopt export mpc --nmpc full-state`` of the
    default configuration (``--no-study``: whatever the current directory), built by make.

    The default export, the measured-output NMPC, is tests/test_export_mpc_default.py's.
    """
    if c_compiler() is None:
        pytest.skip("no gcc/make: cannot build the C folder")
    out = tmp_path_factory.mktemp("export") / "nmpc"
    assert main(["export", "mpc", "--out", str(out), "--nmpc", "full-state", "--no-study"]) == 0
    return out


@needs_cc
def test_folder_is_self_contained_c99_without_allocation(exported):
    names = {p.name for p in exported.iterdir()}
    assert {"ehopt_mpc.h", "Makefile", "README.md", "libehopt_mpc.so", "example"} <= names
    own = {p.name for p in exported.glob("*.h")}
    for src in exported.glob("*.[ch]"):
        text = src.read_text()
        for header in re.findall(r'#include\s+[<"]([^>"]+)[>"]', text):
            assert header in own | {"math.h", "string.h", "stdio.h", "time.h"}, (src, header)
        assert not re.search(r"\b(malloc|calloc|realloc|free)\s*\(", text), src
    header = (exported / "ehopt_mpc.h").read_text()
    for decl in (
        "int  ehopt_mpc_init(void);",
        "int  ehopt_mpc_step(const double x[4], const double *ref, double *u);",
        "void ehopt_mpc_free(void);",
        "int  ehopt_mpc_horizon(void);",
        "double ehopt_mpc_sample_time(void);",
        "int  ehopt_mpc_delay_samples(void);",
    ):
        assert decl in header
    assert "[rad/s]" in header and "[Pa]" in header and "[m^3/s]" in header
    # the export built it with plain make; the example settles on its model
    run = subprocess.run([str(exported / "example")], capture_output=True, text=True, check=True)
    final = float(run.stdout.strip().splitlines()[-1].split()[-2])
    assert final == pytest.approx(1.0, abs=1e-3)


@needs_cc
def test_full_state_folder_has_no_measured_step(exported):
    """The full-state export says what it is and leaves the measured step and its EKF out."""
    header = (exported / "ehopt_mpc.h").read_text()
    assert " * NMPC:     full-state" in header
    assert "#define EHOPT_MPC_MEASURED 0" in header
    flat = " ".join(header.replace("\n *", " ").split())  # the comment's text, unwrapped
    assert "The measured-output step (ehopt_mpc_step_measured, with its estimator) is NOT" in flat
    assert "ehopt_mpc_step needs the whole state x[4]" in flat
    assert "int  ehopt_mpc_step_measured" not in header
    assert "ehopt_mpc_estimate(double" not in header
    assert "ehopt_mpc_ekf" not in (exported / "ehopt_mpc_gen.c").read_text()  # not generated
    assert "EHOPT_MPC_EKF_P0" not in (exported / "ehopt_mpc_config.h").read_text()
    lib = exported / "libehopt_mpc.so"
    symbols = subprocess.run(["nm", "-D", str(lib)], capture_output=True, text=True, check=True)
    for name in ("ehopt_mpc_step_measured", "ehopt_mpc_estimate", "ehopt_mpc_ekf_correct"):
        assert name not in symbols.stdout
    for name in ("ehopt_mpc_step", "ehopt_mpc_delay_samples", "ehopt_mpc_feedback"):
        assert f" T {name}\n" in symbols.stdout
    c = CompiledNMPC(lib, refs.step(1.0))
    assert not c.has_measured and not hasattr(c.lib, "ehopt_mpc_step_measured")
    assert c.lib.ehopt_mpc_delay_samples() == 0
    with pytest.raises(ValueError, match="full-state export without ehopt_mpc_step_measured"):
        CompiledNMPC(lib, refs.step(1.0), measured=True)


@needs_cc
@pytest.mark.parametrize(
    "ref, t_final",
    [(refs.step(1.0), 0.3), (refs.step(-0.65), 0.3), (refs.sine(1.0, 0.5), 0.6)],
    ids=["step_up", "step_down", "sine"],
)
def test_c_step_matches_the_python_rti_sample_by_sample(exported, ref, t_final):
    c = CompiledNMPC(exported / "libehopt_mpc.so", ref)
    assert (c.N, c.dt, c.delay) == (20, 2e-3, 0)
    res_c = run_closed_loop(c, SampledPlant(PAPER, c.dt), ref, t_final)
    res_py = run_closed_loop(_python_rti(ref), SampledPlant(PAPER, c.dt), ref, t_final)
    assert res_c.failures == res_py.failures == 0
    np.testing.assert_allclose(res_c.u, res_py.u, rtol=0, atol=U_TOL_V)
    assert np.max(np.abs(res_c.u)) <= PAPER.u_max
    if ref.kind == "step":
        assert res_c.metrics["step"]["overshoot_pct"] <= 0.1


@needs_cc
def test_prepare_feedback_split_gives_the_step_s_commands(exported):
    """Preparation at the predicted state + exact affine shift to the measurement = the step."""
    ref = refs.step(1.0)
    lib = exported / "libehopt_mpc.so"
    runs = [
        run_closed_loop(CompiledNMPC(lib, ref, split=s), SampledPlant(PAPER, 2e-3), ref, 0.2)
        for s in (False, True)
    ]
    assert runs[1].failures == 0
    np.testing.assert_allclose(runs[1].u, runs[0].u, rtol=0, atol=1e-9)
    c = CompiledNMPC(lib, ref)
    x, u = np.zeros(4), ctypes.c_double()
    dp = ctypes.POINTER(ctypes.c_double)
    assert c.lib.ehopt_mpc_feedback(x.ctypes.data_as(dp), ctypes.byref(u)) == -4  # unprepared


def test_delay_compensation_keeps_the_bound_on_a_delayed_plant():
    """One sample of computation delay: uncompensated overshoots, compensated does not."""
    ref = refs.step(1.0)
    runs = {
        d: run_closed_loop(
            _python_rti(ref, delay_samples=d), SampledPlant(PAPER, 2e-3), ref, 0.3, delay_samples=1
        )
        for d in (0, 1)
    }
    over = {d: r.metrics["step"]["overshoot_pct"] for d, r in runs.items()}
    assert over[0] > 1.0  # measured 2.3 %
    assert over[1] <= 0.1
    # the plant got each command one sample late: u[0] is the 0 V the line started with
    assert runs[1].u[0] == 0.0


@needs_cc
def test_c_step_with_delay_compensation_matches_python(tmp_path):
    """A short horizon (N = 10) keeps this second build quick; the driver is the same."""
    ref = refs.step(-0.65)
    ocp = OCPConfig(horizon=10)
    cfg = MPCConfig(ocp=ocp, on_deadline="count", delay_samples=1)
    c = CompiledNMPC(build_cached(PAPER, cfg, tmp_path), ref)
    assert (c.N, c.delay) == (10, 1)
    res_c = run_closed_loop(c, SampledPlant(PAPER, c.dt), ref, 0.2, delay_samples=1)
    py = _python_rti(ref, ocp=ocp, delay_samples=1)
    res_py = run_closed_loop(py, SampledPlant(PAPER, c.dt), ref, 0.2, delay_samples=1)
    np.testing.assert_allclose(res_c.u, res_py.u, rtol=0, atol=U_TOL_V)
    assert res_c.failures == 0 and res_c.metrics["step"]["overshoot_pct"] <= 0.1
    phases = np.array(c.phase_times)  # linearisation, condensing, QP [s]
    assert phases.shape == (len(res_c.u), 3) and np.all(phases > 0)  # timers compiled in


@pytest.mark.committed
def test_config_from_the_committed_study_is_its_nmpc():
    from pathlib import Path

    summary = json.loads(
        (Path(__file__).resolve().parents[1] / "results/mpc_compare/summary.json").read_text()
    )
    params, ocp, kp, kd = config_from_study(summary)
    assert params.to_dict() == summary["params"]
    cfg = summary["mpc_config"]
    assert (ocp.dt, ocp.horizon) == (cfg["dt_s"], cfg["horizon"])
    assert (kp, kd) == (summary["pd_gains"]["kp"], summary["pd_gains"]["kd"])
    _, ocp40, _, _ = config_from_study(summary, horizon=40, dt=1e-3)
    assert (ocp40.horizon, ocp40.dt, ocp40.lead) == (40, 1e-3, 2e-3)


@needs_cc
def test_measured_step_matches_the_python_estimator_and_rti_under_mismatch(tmp_path):
    """ehopt_mpc_step_measured vs `MeasuredNMPC` (the same EKF and RTI), hot oil, noisy sensors.

    The tightened NMPC of mpc_compare at N = 10 (a quick build), one sample of delay,
    the rig's converters and noise on the measurements; no output converter, so the
    commands are compared unrounded: they agree to 1e-6 V at every sample (measured
    ~1e-9 V), the C estimate to the Python one to 1e-9 relative, and the bound holds.
    """
    from ehopt.model.implementation import DEPLOYABLE
    from ehopt.model.uncertainty import load_uncertainty
    from ehopt.mpc.measured import MeasuredNMPC, estimator_config, rig_implementation, rig_sensor
    from ehopt.mpc.measured_study import mismatch_plants, robust_ocp

    ref = refs.step(-0.65)
    cfg = MPCConfig(ocp=robust_ocp(2e-3, 10), on_deadline="count", delay_samples=1)
    imp = rig_implementation(DEPLOYABLE, 2e-3, 1)
    est = estimator_config(imp)
    plant = mismatch_plants(PAPER, load_uncertainty("uncertainty"))["hot_oil"][0]
    c = CompiledNMPC(build_cached(PAPER, cfg, tmp_path, est), ref, measured=True)
    py = MeasuredNMPC(PAPER, ref, MPCConfig(**{**vars(cfg), "jit": False}), est)
    runs = [
        run_closed_loop(
            ctrl,
            SampledPlant(plant, 2e-3),
            ref,
            0.3,
            delay_samples=1,
            sensor=rig_sensor(imp, PAPER, 150, draw=2),
        )
        for ctrl in (c, py)
    ]
    np.testing.assert_allclose(runs[0].u, runs[1].u, rtol=0, atol=1e-6)
    xi_c, xi_py = np.array(c.estimates), np.array(py.estimates)
    from ehopt.mpc.prediction import SCALE

    np.testing.assert_allclose(xi_c[:, :4] / SCALE, xi_py[:, :4], rtol=0, atol=1e-7)
    assert runs[0].failures == 0 and runs[0].metrics["step"]["overshoot_pct"] <= 0.1
    assert abs(xi_c[-1, 4]) > 0.5  # the hot oil's leakage (x2.46) is being found
    dp = ctypes.POINTER(ctypes.c_double)
    u = ctypes.c_double()
    bad = np.array([np.nan, 0.0])
    r = np.zeros(11)
    assert (
        c.lib.ehopt_mpc_step_measured(bad.ctypes.data_as(dp), r.ctypes.data_as(dp), ctypes.byref(u))
        == -3
    )


@pytest.mark.parametrize(
    "extra, match",
    [
        (["--horizon", "1"], "--horizon 1"),
        (["--horizon", "101"], "--horizon 101"),
        (["--sample-time", "0"], "--sample-time 0"),
        (["--sample-time", "0.5"], "--sample-time 0.5"),
        (["--delay-samples", "20"], "--delay-samples 20"),
        (["--kp", "nan"], "--kp nan"),
        (["--set", "Le=-1"], "Le"),
        (["--study", "no/such/folder"], "no summary.json"),
        (["--study", "results/mpc_compare", "--set", "Tc=0"], "drop --preset/--set"),
        (["--study", "results/mpc_compare", "--preset", "cylinder"], "--preset cylinder"),
        (["--study", "results/mpc_compare", "--no-study"], "not allowed with argument"),
        (["--nmpc", "observer"], "--nmpc"),
    ],
)
def test_bad_input_exits_2_and_writes_nothing(tmp_path, capsys, extra, match):
    out = tmp_path / "c"
    assert main(["export", "mpc", "--out", str(out), "--no-build", *extra]) == 2
    assert match in capsys.readouterr().err
    assert not out.exists() and list(tmp_path.iterdir()) == []


def test_non_empty_out_and_missing_compiler_are_refused(tmp_path, capsys, monkeypatch):
    busy = tmp_path / "busy"
    busy.mkdir()
    (busy / "keep.txt").write_text("mine")
    assert main(["export", "mpc", "--out", str(busy), "--no-build"]) == 2
    assert "not empty" in capsys.readouterr().err
    assert [p.name for p in busy.iterdir()] == ["keep.txt"]
    monkeypatch.setenv("PATH", str(tmp_path / "empty-bin"))
    out = tmp_path / "c"
    assert main(["export", "mpc", "--out", str(out)]) == 2
    assert "no C compiler" in capsys.readouterr().err
    assert not out.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["busy"]


def test_sources_only_without_a_compiler(tmp_path, monkeypatch):
    monkeypatch.setenv("PATH", str(tmp_path / "empty-bin"))
    out = tmp_path / "src"
    old_mask = os.umask(0o022)
    try:
        assert main(["export", "mpc", "--out", str(out), "--no-build", "--horizon", "8"]) == 0
    finally:
        os.umask(old_mask)
    assert "#define EHOPT_MPC_HORIZON 8" in (out / "ehopt_mpc.h").read_text()
    assert not (out / "libehopt_mpc.so").exists()
    assert [p.name for p in tmp_path.iterdir()] == ["src"]  # no temporary folder left
    assert stat.S_IMODE(out.stat().st_mode) == 0o755  # the umask's mode, not mkdtemp's 0o700
    assert {stat.S_IMODE(p.stat().st_mode) for p in out.iterdir() if p.is_file()} == {0o644}
