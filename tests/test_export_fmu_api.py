"""The FMU's FMI functions, its memory discipline, its sources, and the CLI's refusals.

- fmi2GetReal/SetReal/DoStep/Reset through FMPy's low-level API: tunable values change
  the run, invalid values and calls are refused with a message naming the variable;
- the C core and the CasADi code, compiled with AddressSanitizer and UBSan, run a
  whole life cycle without one invalid read or write (the instance lives in the block
  the importer's allocateMemory gave it);
- FMPy's generic CMake project rebuilds the binary from the FMU's ``sources/``;
- bad CLI input (kind, design, output folder) exits 2 and writes nothing.
"""

from __future__ import annotations

import json
import os
import shutil
import stat
import subprocess
import zipfile
from pathlib import Path

import numpy as np
import pytest
from fmpy import extract, read_model_description, simulate_fmu
from fmpy.fmi1 import FMICallException
from fmpy.fmi2 import FMU2Slave
from fmpy.validation import validate_fmu

from ehopt.cli import main
from ehopt.export.cbuild import c_compiler
from ehopt.export.fmu import FMU_KINDS, build_fmu
from ehopt.model.presets import load_preset

pytestmark = pytest.mark.skipif(
    c_compiler() is None, reason="no C compiler ($CC, cc, gcc): the FMU cannot be built here"
)
ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def pd_fmu(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("fmu_api")
    path = tmp / "pd.fmu"
    study = ROOT / "results" / "tune_pd"
    args = ["export", "fmu", "--kind", "closed-loop", "--study", str(study), "--design", "pd"]
    assert main([*args, "--out", str(path)]) == 0
    return path, tmp


def slave(path: Path, tmp: Path) -> tuple[FMU2Slave, dict]:
    md = read_model_description(str(path))
    unzipped = extract(str(path), unzipdir=str(tmp / f"x{np.random.default_rng().integers(1e9)}"))
    fmu = FMU2Slave(
        guid=md.guid,
        unzipDirectory=unzipped,
        modelIdentifier=md.coSimulation.modelIdentifier,
        instanceName="servo",
    )
    refs = {v.name: v.valueReference for v in md.modelVariables}
    return fmu, refs


def test_get_set_step_reset(pd_fmu, capsys):
    path, tmp = pd_fmu
    fmu, vr = slave(path, tmp)
    fmu.instantiate()
    fmu.setupExperiment(startTime=0.0)
    fmu.enterInitializationMode()
    fmu.exitInitializationMode()
    kp0 = fmu.getReal([vr["Kp"]])[0]
    fmu.setReal([vr["theta_load_ref"]], [1.0])
    t = 0.0
    for _ in range(100):
        fmu.doStep(currentCommunicationPoint=t, communicationStepSize=1e-3)
        t += 1e-3
    theta_a = fmu.getReal([vr["theta_load"]])[0]
    assert 0.05 < theta_a < 1.0
    # invalid values are refused, named, and change nothing
    with pytest.raises(FMICallException):
        fmu.setReal([vr["J"]], [-1.0])
    assert "J = -1 must be positive" in capsys.readouterr().out
    assert fmu.getReal([vr["J"]])[0] == 3.4e-3
    with pytest.raises(FMICallException):
        fmu.setReal([vr["h_internal"]], [1e-6])  # fixed: only before initialisation
    assert "h_internal cannot be set after initialization" in capsys.readouterr().out
    with pytest.raises(FMICallException):
        fmu.setReal([vr["theta_load"]], [0.0])
    assert "computed by the FMU" in capsys.readouterr().out
    with pytest.raises(FMICallException):
        fmu.doStep(currentCommunicationPoint=t + 0.5, communicationStepSize=1e-3)
    assert "is not the FMU's time" in capsys.readouterr().out
    # a tunable gain takes effect at the next step: Kp = 0 holds the servo back
    fmu.setReal([vr["Kp"]], [0.0])
    for _ in range(50):
        fmu.doStep(currentCommunicationPoint=t, communicationStepSize=1e-3)
        t += 1e-3
    assert fmu.getReal([vr["theta_load"]])[0] < 1.0
    # reset: start values and the state at rest
    fmu.reset()
    assert fmu.getReal([vr["Kp"]])[0] == kp0
    fmu.setupExperiment(startTime=0.0)
    fmu.enterInitializationMode()
    fmu.exitInitializationMode()
    assert fmu.getReal([vr["theta_load"], vr["omega"]]) == [0.0, 0.0]
    fmu.setReal([vr["theta_load_ref"]], [1.0])
    t = 0.0
    for _ in range(100):
        fmu.doStep(currentCommunicationPoint=t, communicationStepSize=1e-3)
        t += 1e-3
    assert fmu.getReal([vr["theta_load"]])[0] == theta_a  # the same run, to the bit
    assert fmu.getInteger([vr["friction_mode"]])[0] in (-1, 0, 1)
    fmu.terminate()
    fmu.freeInstance()


def test_wrong_guid_is_refused(pd_fmu):
    path, tmp = pd_fmu
    fmu, _ = slave(path, tmp)
    fmu.guid = "{00000000-0000-0000-0000-000000000000}"
    with pytest.raises(Exception, match="Failed to instantiate"):
        fmu.instantiate()
    fmu.freeLibrary()


HARNESS = r"""
#include <stdio.h>
#include <stdlib.h>
#include "fmi2Functions.h"
#include "ehopt_fmu_config.h"

static void logger(fmi2ComponentEnvironment env, fmi2String name, fmi2Status status,
                   fmi2String category, fmi2String message, ...)
{
    (void) env; (void) name; (void) status; (void) category; (void) message;
}

int main(void)
{
    fmi2CallbackFunctions cb = {logger, calloc, free, NULL, NULL};
    fmi2ValueReference ref = VR_THETA_LOAD_REF, out = VR_THETA_LOAD, bad = EHOPT_N_REAL;
    fmi2ValueReference params[EHOPT_N_PARAMS];
    fmi2Real value, ps[EHOPT_N_PARAMS];
    int run, k, i;
    fmi2Component c = fmi2Instantiate("asan", fmi2CoSimulation, "{wrong}", "", &cb, 0, 0);
    if (c != NULL) return 1;
    for (run = 0; run < 2; ++run) {
        c = fmi2Instantiate("asan", fmi2CoSimulation, EHOPT_GUID, "", &cb, 0, 1);
        if (c == NULL) return 2;
        if (fmi2SetupExperiment(c, 0, 0.0, 0.0, 0, 0.0) != fmi2OK) return 3;
        if (fmi2EnterInitializationMode(c) != fmi2OK) return 4;
        if (fmi2ExitInitializationMode(c) != fmi2OK) return 5;
        for (k = 0; k < 400; ++k) {
            value = (k / 100) % 2 ? -0.65 : 1.0;
            fmi2SetReal(c, &ref, 1, &value);
            if (fmi2DoStep(c, k * 1e-3, 1e-3, 1) != fmi2OK) return 6;
            fmi2GetReal(c, &out, 1, &value);
        }
        for (i = 0; i < EHOPT_N_PARAMS; ++i) params[i] = (fmi2ValueReference) i;
        fmi2GetReal(c, params, EHOPT_N_PARAMS, ps);
        if (fmi2GetReal(c, &bad, 1, &value) != fmi2Error) return 7;
        value = -1.0;
        if (fmi2SetReal(c, &params[8], 1, &value) != fmi2Error) return 8;  /* J < 0 */
        fmi2Terminate(c);
        fmi2Reset(c);
        fmi2FreeInstance(c);
    }
    printf("ok %.17g\n", value);
    return 0;
}
"""


def test_no_invalid_memory_access_under_sanitizers(tmp_path):
    """AddressSanitizer and UBSan on the FMU's own sources, one harness, a whole life cycle."""
    cc = c_compiler()
    probe = tmp_path / "probe.c"
    probe.write_text("int main(void) { return 0; }\n")
    flags = ["-fsanitize=address,undefined", "-fno-sanitize-recover=all"]
    if subprocess.run([cc, *flags, str(probe), "-o", str(tmp_path / "probe")]).returncode:
        pytest.skip("the C compiler has no AddressSanitizer/UBSan runtime")
    path = tmp_path / "deployable.fmu"
    from ehopt.export.design import design_from_gains
    from ehopt.model.implementation import DEPLOYABLE

    params = load_preset("paper")
    design = design_from_gains(20.0, 15.0, params, DEPLOYABLE)
    build_fmu("closed-loop", path, params=params, design=design)
    src = tmp_path / "src"
    with zipfile.ZipFile(path) as zf:
        for name in zf.namelist():
            if name.startswith("sources/"):
                zf.extract(name, src)
    src = src / "sources"
    (src / "harness.c").write_text(HARNESS)
    headers = ROOT / "ehopt" / "export" / "fmi2"
    exe = tmp_path / "harness"
    sources = [str(p) for p in sorted(src.glob("*.c"))]  # the harness and the FMU's own
    cmd = [cc, "-std=c99", "-g", *flags, f"-I{src}", f"-I{headers}", *sources, "-o", str(exe)]
    cmd.append("-lm")
    subprocess.run(cmd, check=True, capture_output=True)
    done = subprocess.run([str(exe)], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-3000:]
    assert done.stdout.startswith("ok") and "ERROR" not in done.stderr


@pytest.mark.skipif(shutil.which("cmake") is None, reason="cmake not found: FMPy builds with it")
def test_fmpy_rebuilds_the_binary_from_the_sources(pd_fmu, tmp_path):
    """Another platform's route: FMPy's generic CMake project compiles sources/ to a binary."""
    from fmpy.build import build_platform_binary

    path, _ = pd_fmu
    unzipped = tmp_path / "unzipped"
    with zipfile.ZipFile(path) as zf:
        zf.extractall(unzipped)
    shutil.rmtree(unzipped / "binaries")
    (tmp_path / "build").mkdir()
    build_platform_binary(unzipped, build_dir=tmp_path / "build")
    assert (unzipped / "binaries" / "linux64" / "ehopt_servo_closed_loop.so").is_file()
    signal = np.array([(0.0, 1.0)], dtype=[("time", float), ("theta_load_ref", float)])
    kw = {"stop_time": 0.3, "output_interval": 1e-3, "input": signal, "output": ["theta_load"]}
    rebuilt = simulate_fmu(str(unzipped), **kw)
    shipped = simulate_fmu(str(path), **kw)
    np.testing.assert_allclose(rebuilt["theta_load"], shipped["theta_load"], rtol=0, atol=1e-12)


def test_bad_input_is_refused_and_writes_nothing(tmp_path, capsys, make_study):
    study = make_study(tmp_path / "study")
    (tmp_path / "only_pd").mkdir()  # a study run without an [implementation] table
    summary = json.loads((ROOT / "results" / "tune_pd" / "summary.json").read_text())
    summary.pop("deployable", None)
    (tmp_path / "only_pd" / "summary.json").write_text(json.dumps(summary))
    out = tmp_path / "servo.fmu"
    cl = ["--kind", "closed-loop"]
    cases = [
        (["--kind", "loop"], "invalid choice: 'loop'"),
        ([*cl, "--study", str(tmp_path / "only_pd"), "--design", "deployable"], "is not in"),
        ([*cl, "--study", str(tmp_path / "nowhere"), "--design", "pd"], "no summary.json"),
        ([*cl, "--study", str(study)], "needs --design"),
        ([*cl], "needs the gains"),
        ([*cl, "--kp", "3", "--study", str(study), "--design", "pd"], "give the gains by"),
        ([*cl, "--kp", "-1"], "--kp -1.0: must be a finite number >= 0"),
        (["--kind", "plant", "--kp", "3"], "not used with --kind plant"),
        (["--kind", "plant", "--set", "Tc=-1"], "Tc = -1.0 N m must be nonnegative"),
        ([*cl, "--kp", "3", "--delay-samples", "1"], "needs --sample-time"),
    ]  # fmt: skip
    for extra, message in cases:
        assert main(["export", "fmu", *extra, "--out", str(out)]) == 2, extra
        assert message in capsys.readouterr().err, extra
    for bad_out, message in (
        (tmp_path / "missing" / "servo.fmu", "does not exist"),
        (tmp_path / "servo.zip", "must end in .fmu"),
        (tmp_path, "is a directory"),
    ):
        assert main(["export", "fmu", "--kind", "plant", "--out", str(bad_out)]) == 2
        assert message in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["only_pd", "study"]  # nothing left
    assert set(FMU_KINDS) == {"plant", "closed-loop"}


def test_co_simulation_only(tmp_path):
    out = tmp_path / "cs.fmu"
    args = ["export", "fmu", "--kind", "plant", "--co-simulation-only"]
    old_mask = os.umask(0o022)
    try:
        assert main([*args, "--out", str(out)]) == 0
    finally:
        os.umask(old_mask)
    assert stat.S_IMODE(out.stat().st_mode) == 0o644  # the umask's mode, not mkstemp's 0o600

    md = read_model_description(str(out))
    assert md.coSimulation is not None and md.modelExchange is None
    assert validate_fmu(str(out)) == []


def test_a_failed_build_leaves_nothing_behind(tmp_path, monkeypatch, capsys):
    """A compiler that fails: exit 1 with its message, no FMU and no temporary file."""
    monkeypatch.setenv("CC", str(tmp_path / "no-such-compiler"))
    (tmp_path / "no-such-compiler").write_text("#!/bin/sh\necho 'broken compiler' >&2\nexit 1\n")
    (tmp_path / "no-such-compiler").chmod(0o755)
    out = tmp_path / "out"
    out.mkdir()
    assert main(["export", "fmu", "--kind", "plant", "--out", str(out / "p.fmu")]) == 1
    assert "broken compiler" in capsys.readouterr().err
    assert list(out.iterdir()) == []
