"""``ehopt export pd``: the generated C law, compiled and run in closed loop on the exact plant.

The C step must return what `ehopt.sim.sampled.PDLaw.step` returns, at every
sample, to 1e-12 V (compiled with -ffp-contract=off it is the same bits), with
the delay line and converters of the implementation in the loop exactly as
`ehopt.sim.sampled.simulate_sampled` runs them.
"""

from __future__ import annotations

import collections
import ctypes
import json
import re
import shutil
from pathlib import Path

import numpy as np
import pytest

from ehopt.cli import main
from ehopt.export.cbuild import C99_FLAGS, c_compiler, compile_shared, load_library
from ehopt.export.design import load_design
from ehopt.export.pd import PD_FILES, write_pd
from ehopt.model.implementation import DEPLOYABLE, quantize
from ehopt.model.references import step
from ehopt.sim.closed_loop import simulate
from ehopt.sim.plant import SampledPlant
from ehopt.sim.sampled import PDLaw, measure, noise_realisation

ROOT = Path(__file__).resolve().parents[1]
needs_cc = pytest.mark.skipif(
    c_compiler() is None, reason="no C compiler ($CC, cc, gcc): the generated C cannot be built"
)


def build(out: Path):
    """Compile the exported files in ``out``; the library with its step declared."""
    lib_path, warnings = compile_shared(
        [out / "ehopt_pd.c"], out / "libehopt_pd.so", include_dirs=[out], extra_flags=["-Werror"]
    )
    assert warnings == ""
    lib = load_library(lib_path)
    lib.ehopt_pd_init.argtypes = [ctypes.c_void_p]
    lib.ehopt_pd_init.restype = None
    lib.ehopt_pd_step.argtypes = [ctypes.c_void_p] + [ctypes.c_double] * 3
    lib.ehopt_pd_step.restype = ctypes.c_double
    return lib


class State(ctypes.Structure):
    _fields_ = [("state", ctypes.c_double * 8)]


def closed_loop(lib, design, reference, n_samples: int):
    """The C law in the loop of `simulate_sampled`: sensors, converters, delay, exact plant.

    Returns the C outputs, the Python law's outputs for the same readings, and the
    load angle after each sample.
    """
    imp, params = design.implementation, design.params
    law = PDLaw(params, design.kp, design.kd, imp)
    plant = SampledPlant(params, imp.sample_time_s)
    c = State()
    lib.ehopt_pd_init(ctypes.byref(c))
    noise = noise_realisation(imp, n_samples)
    line = collections.deque([0.0] * imp.delay_samples)
    out_step = imp.output_step_V(params.u_max)
    u_c, u_py, theta = [], [], [plant.position]
    for k in range(n_samples):
        y_theta, y_omega = measure(imp, plant.position, float(plant.x[1]), noise[k])
        ref = float(reference(k * imp.sample_time_s))
        u_c.append(lib.ehopt_pd_step(ctypes.byref(c), ref, y_theta, y_omega))
        u_py.append(law.step(ref, y_theta, y_omega)[0])
        line.append(quantize(u_c[-1], out_step, params.u_max))
        plant.step(line.popleft())
        theta.append(plant.position)
    return np.array(u_c), np.array(u_py), np.array(theta)


@pytest.fixture(scope="module")
def exported(tmp_path_factory, make_study):
    tmp = tmp_path_factory.mktemp("export_pd")
    study = make_study(tmp / "study")
    out = tmp / "c"
    out.mkdir()
    result = write_pd(load_design(study, "deployable"), out)
    return study, out, result


def test_header_has_the_interface_sample_time_and_provenance(exported):
    study, out, result = exported
    assert [p.name for p in result.files] == list(PD_FILES)
    header = (out / "ehopt_pd.h").read_text()
    for decl in (
        "typedef struct { double state[8]; } ehopt_pd_t;",
        "void   ehopt_pd_init(ehopt_pd_t *c);",
        "double ehopt_pd_step(ehopt_pd_t *c, double theta_load_ref, double theta_load, "
        "double omega);",
    ):
        assert decl in header
    prov = json.loads((study / "summary.json").read_text())["provenance"]
    flat = " ".join(header.split())
    assert prov["git_commit"] in flat and prov["date_utc"] in flat and str(study) in flat
    assert "Ts = 0.001 s" in flat and "EHOPT_PD_SAMPLE_TIME_S 0.001" in header
    source = (out / "ehopt_pd.c").read_text()
    assert "#include <" not in source  # no dependency at all (math.h not even needed)
    assert not re.search(r"\b(malloc|calloc|realloc|free)\b", source)


def test_constants_round_trip(exported):
    _, out, result = exported
    source = (out / "ehopt_pd.c").read_text()
    baked = {m[1]: float(m[2]) for m in re.finditer(r"const double (\w+) = ([^;]+);", source)}
    design = result.design
    assert baked["KP"] == design.kp and baked["KD"] == design.kd
    assert baked["KS"] == design.params.Ks and baked["U_MAX"] == design.params.u_max
    assert "ALPHA" not in baked  # no speed filter in DEPLOYABLE


@needs_cc
def test_c_law_in_closed_loop_matches_python_law_and_simulator(exported):
    """Deployable loop (1 ms, 1-sample delay, 12-bit converters, noise) on the exact plant."""
    study, out, result = exported
    lib = build(out)
    design = result.design
    ref = step(1.0)
    n = 500  # the deployable design settles within 1 % by 0.4 s
    u_c, u_py, theta = closed_loop(lib, design, ref, n)
    assert np.max(np.abs(u_c - u_py)) <= 1e-12
    assert np.array_equal(u_c, u_py)  # the same bits, in fact
    assert np.any(np.abs(u_c) == design.params.u_max) and np.any(np.abs(u_c) < 0.5)
    # the loop with the C law is the library's sampled simulation, sample by sample
    sim = simulate(
        design.params, design.kp, design.kd, ref, n * 1e-3, implementation=design.implementation
    )
    np.testing.assert_array_equal(theta, sim.position)
    assert abs(theta[-1] - 1.0) < 0.02  # it did its job: within 2 % of the step


@needs_cc
def test_speed_filter_path(tmp_path, make_study):
    imp = DEPLOYABLE.with_(speed_filter_s=2e-3, delay_samples=2).to_dict()
    study = make_study(tmp_path / "study", imp)
    out = tmp_path / "c"
    assert main(["export", "pd", "--study", str(study), "--out", str(out)]) == 0
    source = (out / "ehopt_pd.c").read_text()
    assert "ALPHA" in source
    design = load_design(study, "deployable")
    u_c, u_py, _ = closed_loop(build(out), design, step(-0.65), 250)
    assert np.max(np.abs(u_c - u_py)) <= 1e-12


@needs_cc
def test_analog_design_needs_a_sample_time(tmp_path, capsys, make_study):
    study = make_study(tmp_path / "study")
    out = tmp_path / "c"
    assert main(["export", "pd", "--study", str(study), "--design", "pd", "--out", str(out)]) == 2
    assert "--sample-time" in capsys.readouterr().err
    assert not out.exists()
    args = ["export", "pd", "--study", str(study), "--design", "pd", "--sample-time", "2e-3"]
    assert main([*args, "--out", str(out)]) == 0
    assert "Ts = 0.002 s" in " ".join((out / "ehopt_pd.h").read_text().split())
    design = load_design(study, "pd")
    import dataclasses

    design = dataclasses.replace(design, implementation=DEPLOYABLE.with_(sample_time_s=2e-3))
    u_c, u_py, _ = closed_loop(build(out), design, step(1.0), 100)
    assert np.max(np.abs(u_c - u_py)) <= 1e-12


def test_bad_input_is_refused_and_writes_nothing(tmp_path, capsys, make_study):
    study = make_study(tmp_path / "study")
    only_pd = tmp_path / "only_pd"  # a study run without an [implementation] table
    only_pd.mkdir()
    summary = json.loads((ROOT / "results" / "tune_pd" / "summary.json").read_text())
    summary.pop("deployable", None)
    (only_pd / "summary.json").write_text(json.dumps(summary))
    cases = [
        (["--study", str(tmp_path / "none")], "no summary.json"),
        (["--study", str(only_pd)], "'deployable' is not in"),
        (["--study", str(study), "--sample-time", "1e-3"], "already sampled"),
        (["--study", str(study), "--design", "pd", "--sample-time", "5"], "--sample-time 5"),
        (["--study", str(study), "--design", "p"], "invalid choice: 'p'"),
    ]
    for extra, message in cases:
        out = tmp_path / "out"
        assert main(["export", "pd", *extra, "--out", str(out)]) == 2, extra
        assert message in capsys.readouterr().err, extra
        assert not out.exists()
    missing = tmp_path / "no" / "such" / "dir"
    assert main(["export", "pd", "--study", str(study), "--out", str(missing)]) == 2
    assert "does not exist" in capsys.readouterr().err
    assert not (tmp_path / "no").exists()
    shutil.rmtree(study)


def test_an_uncertified_design_is_exported_with_a_warning(tmp_path, capsys, make_study):
    study = make_study(tmp_path / "study")
    summary = json.loads((study / "summary.json").read_text())
    summary["deployable"]["certified"] = False
    (study / "summary.json").write_text(json.dumps(summary))
    assert main(["export", "pd", "--study", str(study), "--out", str(tmp_path / "c")]) == 0
    assert "NOT certified" in capsys.readouterr().err
    assert "on the exact plant: NOT certified" in " ".join(
        (tmp_path / "c" / "ehopt_pd.h").read_text().replace(" * ", " ").split()
    )


def test_c_flags_are_c99_without_contraction():
    assert "-std=c99" in C99_FLAGS and "-ffp-contract=off" in C99_FLAGS


def test_every_export_option_has_help():
    from ehopt.cli.app import build_parser

    parser = build_parser()
    sub = next(a for a in parser._actions if a.dest == "command")
    kinds = next(a for a in sub.choices["export"]._actions if a.dest == "kind")
    assert "pd" in kinds.choices
    for name, subparser in kinds.choices.items():
        for action in subparser._actions:
            assert action.help, f"export {name} {action.option_strings} has no help"
