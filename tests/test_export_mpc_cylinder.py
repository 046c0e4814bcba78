"""The cylinder's NMPC as C: its folder, its measurement vector, its step against the Python twin.

One C build for the module (`build_cached`, the cylinder's default export settings,
which are those of ``studies/mpc_compare_cylinder.toml``): the measured-output NMPC on
``y = {x [m], p_A [Pa], p_B [Pa]}``, run through ctypes in closed loop on the exact
sampled plant (stick/slip friction, hard saturation) with the deployable loop's
converters and noise, one sample of delay, beside `MeasuredNMPC` (the same EKF and
RTI in Python, DAQP for its QP).

Tolerances. The C step and the Python RTI build the same QP with the same generated
functions; where it is well conditioned both active-set solvers stop at its unique
minimiser and the commands agree to rounding (measured: ~1e-14 V over the retraction's
first 150 samples, the estimates to ~1e-13 scaled); 1e-6 V leaves room for the growth
of those differences through the plant's stick/slip events (as tests/test_export_mpc.py).
Both steps' first samples at full drive pass states where the condensed QP's Hessian
has a condition number ~1e15 (the smooth prediction model's chamber pressures run away
over one ROS2 step there), so the two solvers return different points from the first
such sample on (the retraction: sample 8 of draw 2 since the estimator holds the force
deviation d at the bound, `MPCSpec.hold_saturated`; before, with d jumping there, the
retraction kept clear of those states for 150 samples). The tests therefore compare
the samples up to that point (commands and estimates, the saturated stretch where the
filters hold d included), the filters' hold sample by sample within each loop, and
the outcome (overshoot and final position) after it.
"""

import ctypes
import dataclasses
import re
import subprocess
from pathlib import Path

import numpy as np
import pytest

from ehopt.cli import main
from ehopt.export.mpc import c_compiler
from ehopt.export.mpc_runtime import CompiledNMPC, build_cached, layout
from ehopt.export.mpc_settings import default_settings
from ehopt.model import references as refs
from ehopt.model.implementation import CYLINDER_DEPLOYABLE
from ehopt.model.presets import load_preset
from ehopt.mpc.controller import run_closed_loop
from ehopt.mpc.measured import MeasuredNMPC, rig_implementation, rig_sensor
from ehopt.sim.plant import SampledPlant

CYL = load_preset("cylinder")
U_TOL_V = 1e-6
T_FINAL = 0.3
needs_cc = pytest.mark.skipif(c_compiler() is None, reason="no gcc/make: cannot build the C folder")


@pytest.fixture(scope="module")
def settings():
    s = default_settings(CYL, "measured")
    return dataclasses.replace(s, config=dataclasses.replace(s.config, on_deadline="count"))


@pytest.fixture(scope="module")
def library(settings):
    """The measured-output NMPC of the cylinder, built once (make, timers compiled in)."""
    if c_compiler() is None:
        pytest.skip("no gcc/make: cannot build the C folder")
    # the per-user cache (by source digest): the benchmark's cylinder timing builds the same
    return build_cached(CYL, settings.config, None, settings.estimator)


def _loop(ctrl, amplitude: float, draw: int = 2):
    dt = ctrl.dt
    imp = rig_implementation(CYLINDER_DEPLOYABLE, dt, 1)
    n = int(round(T_FINAL / dt)) + 1
    sensor = rig_sensor(imp, CYL, n, draw=draw)
    plant = SampledPlant(CYL, dt)
    return run_closed_loop(
        ctrl, plant, refs.step(amplitude), T_FINAL, delay_samples=1, sensor=sensor
    )


def _pair(library, settings, amplitude):
    ref = refs.step(amplitude)
    c = CompiledNMPC(library, ref, measured=True, **layout(CYL))
    py = MeasuredNMPC(CYL, ref, dataclasses.replace(settings.config, jit=False), settings.estimator)
    return c, py, _loop(c, amplitude), _loop(py, amplitude)


def test_export_names_the_cylinder_s_measurement_vector(tmp_path):
    """``ehopt export mpc --preset cylinder``: y[3] = {x, p_A, p_B} with units, the outputs
    function, the family's words; no rotary word in the header."""
    out = tmp_path / "c"
    assert main(["export", "mpc", "--preset", "cylinder", "--out", str(out), "--no-build"]) == 0
    header = (out / "ehopt_mpc.h").read_text()
    assert (
        "int  ehopt_mpc_step_measured(const double y[3], const double *ref, double *u);" in header
    )
    assert "int  ehopt_mpc_outputs(void);" in header
    assert "int  ehopt_mpc_step(const double x[5], const double *ref, double *u);" in header
    flat = " ".join(header.replace("\n *", " ").split())
    for words in (
        "y[3] = piston position x [m], cap-side pressure p_A [Pa], rod-side pressure p_B [Pa]",
        "1 sample(s) of computation delay compensated (Ts = 1 ms)",
        "NMPC: measured-output",
        "References in [m], absolute piston positions",
    ):
        assert words in flat, words
    for rotary in ("theta", "load angle", "motor speed", "gear", "Le (1 + d)"):
        assert rotary not in header, rotary
    config = (out / "ehopt_mpc_config.h").read_text()
    assert "EHOPT_MPC_GEAR" not in config and "[V/m]" in config
    assert "#define EHOPT_MPC_TS 0.001" in config
    driver = (out / "ehopt_mpc.c").read_text()
    assert "int ehopt_mpc_outputs(void) { return 3; }" in driver
    assert not re.search(r"@[A-Z_0-9]+@", driver + header + (out / "example.c").read_text())


@needs_cc
def test_folder_builds_c99_with_libm_only_and_static_memory(library):
    folder = library.parent
    own = {p.name for p in folder.glob("*.h")}
    for src in folder.glob("*.[ch]"):
        text = src.read_text()
        for header in re.findall(r'#include\s+[<"]([^>"]+)[>"]', text):
            assert header in own | {"math.h", "string.h", "stdio.h", "time.h"}, (src, header)
        assert not re.search(r"\b(malloc|calloc|realloc|free)\s*\(", text), src
    deps = subprocess.run(["ldd", str(library)], capture_output=True, text=True).stdout
    assert "libm" in deps and "libstdc++" not in deps
    run = subprocess.run([str(folder / "example")], capture_output=True, text=True, check=True)
    assert run.stdout.splitlines()[-1].startswith("# final x ")
    lib = ctypes.CDLL(str(library))
    assert lib.ehopt_mpc_outputs() == 3 and lib.ehopt_mpc_horizon() == 20


@pytest.fixture(scope="module")
def retraction(library, settings):
    """The retraction's closed loops of the C step and of its Python twin (one run each)."""
    return _pair(library, settings, -0.05)


def _agreeing_samples(res_c, res_py) -> int:
    """Samples from the start over which the two commands agree within U_TOL_V."""
    apart = np.flatnonzero(np.abs(res_c.u - res_py.u) > U_TOL_V)
    return int(apart[0]) if apart.size else len(res_c.u)


@needs_cc
def test_retraction_matches_the_python_twin_sample_by_sample(retraction):
    c, py, res_c, res_py = retraction
    assert (c.N, c.dt, c.delay, c.n_outputs) == (20, 1e-3, 1, 3)
    # from the start at full drive (the saturated stretch where d is held) up to the
    # first sample whose QP the two solvers solve to different points (the module
    # docstring): the commands to rounding, and the estimates over the same samples
    k = _agreeing_samples(res_c, res_py)
    assert k >= 8, k
    xi_c, xi_py = np.array(c.estimates), np.array(py.estimates)
    scale = np.r_[CYL.family.state_scale, 1.0]
    # rtol: with the cylinder's ROS2 matrix (MPCSpec.w_matrix) the two agree over most of
    # the step (k ~ 160 samples, not 8), where rounding accumulates through the loop (the
    # estimate feeds the QP, its command the next prediction) to ~5e-7 relative
    np.testing.assert_allclose(xi_c[:k] / scale, xi_py[:k], rtol=2e-6, atol=1e-9)
    for res in (res_c, res_py):
        assert res.metrics["step"]["overshoot_pct"] <= 0.1 and res.metrics["step"]["rose"]
    # the outcome: both settle on the same position (0.5 % of the step)
    assert abs(res_c.x[-1, 0] - res_py.x[-1, 0]) <= 0.005 * 0.05
    assert np.max(np.abs(res_c.u)) <= CYL.u_max


@needs_cc
def test_both_filters_keep_d_after_a_saturated_sample(retraction):
    """`MPCSpec.hold_saturated` in C as in Python: the correction after a sample over which
    the valve held +-u_max leaves the force deviation d as it was (the retraction's full
    drive: a saturated stretch), the others move it; the two estimates of d are equal."""
    c, py, res_c, res_py = retraction
    assert CYL.family.mpc.hold_saturated == 0.999
    for ctrl, res in ((c, res_c), (py, res_py)):
        d = np.array(ctrl.estimates)[:, -1]
        # estimates[k] is corrected with y_k, after the sample [t_(k-1), t_k) under u[k-1]
        held = np.abs(res.u[: len(d) - 1]) >= 0.999 * CYL.u_max
        assert held.sum() >= 10 and (~held).sum() >= 10
        step = np.diff(d)
        assert np.all(step[held] == 0.0)
        assert np.count_nonzero(step[~held]) >= 0.9 * (~held).sum()
    k = _agreeing_samples(res_c, res_py)  # the two loops' common samples (module docstring)
    d_c, d_py = np.array(c.estimates)[:k, -1], np.array(py.estimates)[:k, -1]
    # the estimates' rounding (see the test above): ~2e-7 relative by the end of the stretch
    np.testing.assert_allclose(d_c, d_py, rtol=2e-6, atol=1e-9)


@needs_cc
def test_extension_holds_the_bound_like_the_python_twin(library, settings):
    _, _, res_c, res_py = _pair(library, settings, 0.05)
    for res in (res_c, res_py):
        step = res.metrics["step"]
        assert step["overshoot_pct"] <= 0.1 and step["rose"], step
    # both end within 1 % of the step of the reference, within 1 % of each other
    target = CYL.x0 + 0.05
    assert abs(res_c.x[-1, 0] - target) <= 0.01 * 0.05
    assert abs(res_c.x[-1, 0] - res_py.x[-1, 0]) <= 0.01 * 0.05


@needs_cc
def test_bad_measurements_are_refused(library):
    c = CompiledNMPC(library, refs.step(0.05), measured=True, **layout(CYL))
    dp = ctypes.POINTER(ctypes.c_double)
    u = ctypes.c_double()
    r = np.full(21, CYL.x0)
    for bad in ([np.nan, 2e6, 2e6], [0.15, np.inf, 2e6], [0.15, 2e6, np.nan]):
        y = np.array(bad)
        rc = c.lib.ehopt_mpc_step_measured(
            y.ctypes.data_as(dp), r.ctypes.data_as(dp), ctypes.byref(u)
        )
        assert rc == -3, bad
    with pytest.raises(ValueError, match="reads 3 values"):
        c.step(0.0, np.zeros(2))


@pytest.mark.parametrize(
    "extra, match",
    [
        (["--preset", "cylinder", "--study", "results/mpc_compare"], "--preset cylinder"),
        (["--preset", "nosuch"], "--preset nosuch"),
        (["--preset", "cylinder", "--set", "Fc=-1"], "Fc"),
    ],
)
def test_bad_cylinder_input_exits_2_and_writes_nothing(tmp_path, capsys, extra, match):
    out = tmp_path / "c"
    assert main(["export", "mpc", "--out", str(out), "--no-build", *extra]) == 2
    assert match in capsys.readouterr().err
    assert not out.exists() and list(tmp_path.iterdir()) == []


STUDY = Path(__file__).resolve().parents[1] / "results" / "mpc_compare_cylinder"


@pytest.mark.committed
@pytest.mark.skipif(not (STUDY / "summary.json").is_file(), reason="no committed cylinder study")
def test_study_export_is_the_tested_nmpc(tmp_path):
    """``--preset cylinder --study results/mpc_compare_cylinder``: the study's measured-output
    NMPC, whose generated functions are those of the defaults this module builds and runs
    (the defaults are the study file's settings; the fallback gains differ in rounding)."""
    out, ref = tmp_path / "study", tmp_path / "defaults"
    args = ["export", "mpc", "--preset", "cylinder", "--no-build", "--out"]
    assert main([*args, str(out), "--study", str(STUDY)]) == 0
    assert main([*args, str(ref)]) == 0
    for name in ("ehopt_mpc_gen.c", "ehopt_mpc.c", "ehopt_qp_config.h"):
        assert (out / name).read_bytes() == (ref / name).read_bytes(), name
    header = (out / "ehopt_mpc.h").read_text()
    assert "Settings: the measured-output NMPC of" in header and "mpc_compare_cylinder" in header


def test_a_family_s_words_must_be_complete():
    """An `MPCCode` states every field (no family's words stand in for another's), its text
    every template token, its maps one placeholder, its fallback the command; a family
    without one has no C export and says so."""
    import dataclasses
    from types import SimpleNamespace

    from ehopt.model.families.rotary_code import ROTARY_CODE, ROTARY_TEXT
    from ehopt.model.mpc_code import TEXT_KEYS, MPCCode, family_code

    assert tuple(key for key, _ in ROTARY_TEXT) == TEXT_KEYS
    with pytest.raises(TypeError, match="missing"):
        MPCCode(text=ROTARY_TEXT)
    with pytest.raises(ValueError, match="MPCCode.text: needs each of .*missing: SERVO"):
        dataclasses.replace(ROTARY_CODE, text=tuple(p for p in ROTARY_TEXT if p[0] != "SERVO"))
    with pytest.raises(ValueError, match="MPCCode.to_load"):
        dataclasses.replace(ROTARY_CODE, to_load="x")
    with pytest.raises(ValueError, match="MPCCode.fallback"):
        dataclasses.replace(ROTARY_CODE, fallback=("    const double v = 0.0;",))
    assert len(CYL.family.mpc.code.sensors) == len(CYL.family.mpc.sensors) == 3
    # (a stand-in: a Family built here would register itself as its parameters' family)
    bare = SimpleNamespace(name="bare", mpc=dataclasses.replace(CYL.family.mpc, code=None))
    with pytest.raises(ValueError, match="bare family declares no MPCCode \\(MPCSpec.code\\)"):
        family_code(bare)
    with pytest.raises(ValueError, match="bare family declares no MPCSpec"):
        family_code(SimpleNamespace(name="bare", mpc=None))


def test_default_settings_are_the_study_files():
    """``ehopt export mpc --preset cylinder`` without ``--study`` exports the settings of
    ``studies/mpc_compare_cylinder.toml`` (the README says so): the measured-output OCP, the
    QP options, the estimator's noise, the delay; the PD fallback is the committed
    deployable design to the 4 digits the defaults keep."""
    import json

    from ehopt.mpc import family_study as fs

    root = Path(__file__).resolve().parents[1]
    study = fs.load_study(root / "studies" / "mpc_compare_cylinder.toml")
    ocp = fs.ocp_config(study, CYL, measured=True)
    s = default_settings(CYL, "measured")
    assert s.config.ocp == ocp
    nm = study.raw["nmpc"]
    assert s.config.qp_solver == nm["qp_solver"]
    assert s.config.qp_violation_tol == nm["qp_violation_tol"]
    assert s.config.delay_samples == study.raw["measured"]["delay_samples"]
    for key, value in study.raw["estimator"].items():
        assert tuple(getattr(s.estimator, key)) == tuple(value), key
    tuned = json.loads((root / "results" / "tune_pd_cylinder" / "summary.json").read_text())
    pd = tuned["deployable"]
    assert s.config.fallback_kp == pytest.approx(pd["kp"], rel=5e-4)
    assert s.config.fallback_kd == pytest.approx(pd["kd"], rel=5e-4, abs=1e-4)
