"""``ehopt export pd`` of the cylinder's deployable design: no velocity sensor, so the step
is ``ehopt_pd_step(c, x_ref, x)`` with the position difference and its filter inside.

The C must return what `ehopt.sim.sampled.PDLaw.step` returns, bit for bit (compiled
with -ffp-contract=off), in the order `ehopt.sim.sampled.simulate_sampled` runs a
sample: converters (noise, clipping, 16-bit rounding) -> difference over Ts -> filter ->
the family's law -> saturation -> output converter -> one sample of delay -> hold. Run in
that loop on the exact plant, the C law gives the library's sampled simulation exactly.
"""

from __future__ import annotations

import collections
import ctypes
import re
from pathlib import Path

import numpy as np
import pytest

from ehopt.cli import main
from ehopt.export.cbuild import c_compiler, compile_shared, load_library
from ehopt.export.design import load_design
from ehopt.export.pd import write_pd
from ehopt.model.implementation import quantize
from ehopt.model.references import step
from ehopt.sim.closed_loop import simulate
from ehopt.sim.plant import SampledPlant
from ehopt.sim.sampled import PDLaw, measure, noise_realisation

ROOT = Path(__file__).resolve().parents[1]
STUDY = ROOT / "results" / "tune_pd_cylinder"
pytestmark = pytest.mark.committed  # the deployable design of results/tune_pd_cylinder
needs_cc = pytest.mark.skipif(
    c_compiler() is None, reason="no C compiler ($CC, cc, gcc): the generated C cannot be built"
)


class State(ctypes.Structure):
    _fields_ = [("state", ctypes.c_double * 8)]


def build(out: Path, n_args: int):
    lib_path, warnings = compile_shared(
        [out / "ehopt_pd.c"], out / "libehopt_pd.so", include_dirs=[out], extra_flags=["-Werror"]
    )
    assert warnings == ""
    lib = load_library(lib_path)
    lib.ehopt_pd_init.argtypes = [ctypes.c_void_p]
    lib.ehopt_pd_init.restype = None
    lib.ehopt_pd_step.argtypes = [ctypes.c_void_p] + [ctypes.c_double] * n_args
    lib.ehopt_pd_step.restype = ctypes.c_double
    return lib


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    out = tmp_path_factory.mktemp("export_pd_cylinder")
    assert main(["export", "pd", "--study", str(STUDY), "--out", str(out)]) == 0
    return out, load_design(STUDY, "deployable")


def test_header_states_the_cylinder_interface_and_units(exported):
    out, design = exported
    assert design.implementation.differentiates_position
    header = (out / "ehopt_pd.h").read_text()
    assert "double ehopt_pd_step(ehopt_pd_t *c, double x_ref, double x);" in header
    assert "#define EHOPT_PD_SPEED_FROM_POSITION 1" in header
    flat = " ".join(header.replace(" * ", " ").split())
    for text in ("x_ref, x [m]", "no velocity sensor", "KS = 33.329999999999998 V/m",
                 "KT = 10.0 V s/m", "u [V]", "TS = 0.001 s", "(the piston at rest)"):  # fmt: skip
        assert text in flat, text
    assert "theta" not in header and "rad" not in header
    source = (out / "ehopt_pd.c").read_text()
    assert "#include <" not in source
    assert not re.search(r"\b(malloc|calloc|realloc|free|static double)\b", source)
    baked = {m[1]: float(m[2]) for m in re.finditer(r"const double (\w+) = ([^;]+);", source)}
    assert baked["KP"] == design.kp and baked["KD"] == design.kd
    assert baked["KS"] == design.params.Ks and baked["TS"] == design.implementation.sample_time_s
    assert baked["ALPHA"] == PDLaw(design.params, design.kp, design.kd, design.implementation).alpha


@needs_cc
def test_c_step_is_the_python_law_bit_for_bit_on_arbitrary_readings(exported):
    """Random readings (steps, noise, saturation both ways), reset in the middle."""
    out, design = exported
    lib = build(out, 2)
    law = PDLaw(design.params, design.kp, design.kd, design.implementation)
    rng = np.random.default_rng(3)
    c = State()
    lib.ehopt_pd_init(ctypes.byref(c))
    x = 0.15 + np.cumsum(rng.normal(0, 2e-4, 2000))
    ref = np.where(rng.random(2000) < 0.5, 0.2, 0.1)
    for k in range(2000):
        if k == 1000:
            lib.ehopt_pd_init(ctypes.byref(c))
            law.reset()
        u_c = lib.ehopt_pd_step(ctypes.byref(c), ref[k], x[k])
        u_py = law.step(ref[k], x[k], 0.0)[0]
        assert u_c == u_py, k  # the same double, bit for bit
    assert c.state[0] == law.filtered and c.state[1] == law.previous


@needs_cc
@pytest.mark.parametrize("amplitude", [0.05, -0.05])
def test_c_law_in_the_sampled_loop_is_the_librarys_sampled_simulation(exported, amplitude):
    """The deployable loop as built (16-bit converters, 5 um noise, 1 ms, one sample delay)."""
    out, design = exported
    lib = build(out, 2)
    imp, params = design.implementation, design.params
    law = PDLaw(params, design.kp, design.kd, imp)
    plant = SampledPlant(params, imp.sample_time_s)
    c = State()
    lib.ehopt_pd_init(ctypes.byref(c))
    n = 250
    noise = noise_realisation(imp, n)
    line = collections.deque([0.0] * imp.delay_samples)
    out_step = imp.output_step_V(params.u_max)
    u_c, u_py, x = [], [], [plant.position]
    for k in range(n):
        y_x, y_v = measure(imp, plant.position, float(plant.x[1]), noise[k])
        ref = params.x0 + amplitude  # the step, from t = 0 (absolute, as PDLaw takes it)
        u_c.append(lib.ehopt_pd_step(ctypes.byref(c), ref, y_x))
        u_py.append(law.step(ref, y_x, y_v)[0])
        line.append(quantize(u_c[-1], out_step, params.u_max))
        plant.step(line.popleft())
        x.append(plant.position)
    assert np.array_equal(np.array(u_c), np.array(u_py))
    assert np.any(np.abs(u_c) == params.u_max)  # the step saturates the valve command
    sim = simulate(params, design.kp, design.kd, step(amplitude), n * 1e-3, implementation=imp)
    np.testing.assert_array_equal(np.array(x), sim.position)
    assert abs(x[-1] - (params.x0 + amplitude)) < 0.02 * abs(amplitude)


@needs_cc
def test_a_cylinder_with_a_velocity_sensor_takes_the_speed(tmp_path):
    """The same design with speed_source = sensor: ehopt_pd_step(c, x_ref, x, v)."""
    design = load_design(STUDY, "deployable")
    import dataclasses

    imp = design.implementation.with_(speed_source="sensor", speed_bits=16)
    design = dataclasses.replace(design, implementation=imp)
    write_pd(design, tmp_path)
    header = (tmp_path / "ehopt_pd.h").read_text()
    assert "double ehopt_pd_step(ehopt_pd_t *c, double x_ref, double x, double v);" in header
    assert "SPEED_FROM_POSITION" not in header
    lib = build(tmp_path, 3)
    law = PDLaw(design.params, design.kp, design.kd, imp)
    c = State()
    lib.ehopt_pd_init(ctypes.byref(c))
    rng = np.random.default_rng(5)
    for x, v in zip(0.15 + rng.normal(0, 0.01, 300), rng.normal(0, 0.3, 300), strict=True):
        assert lib.ehopt_pd_step(ctypes.byref(c), 0.2, x, v) == law.step(0.2, x, v)[0]


def test_analog_cylinder_design_needs_a_sample_time(tmp_path, capsys):
    out = tmp_path / "c"
    assert main(["export", "pd", "--study", str(STUDY), "--design", "pd", "--out", str(out)]) == 2
    assert "--sample-time" in capsys.readouterr().err and not out.exists()
