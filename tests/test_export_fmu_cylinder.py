"""``ehopt export fmu --preset cylinder``: the cylinder's FMUs, validated and run by FMPy.

The same C core as the rotary servo's FMUs, with the cylinder's model, names and units
from its family: input ``u`` [V] (plant) or ``x_ref`` [m, absolute] (closed loop), outputs
``x``, ``v``, ``p_A``, ``p_B``, ``s`` (and ``u``), its 24 parameters tunable.

Tolerances. The closed-loop steps (+-50 mm from mid-stroke) must match ``ehopt simulate
--preset cylinder`` as the rotary servo's do (rise time within 1 %, overshoot and final
error within 0.1 percentage points) and, far inside that, as trajectories: Co-Simulation
(RK4 at 1e-5 s with every stick/slip switch located) to 1e-7 m, i.e. the CSV's 10
significant digits and the simulators' tolerances (observed ~1e-9 m); Model Exchange
(FMPy's CVODE at rtol 1e-8, the switches located by its root finder) to 2e-5 m, 0.04 %
of the step: the analog loop with Kd = 0 sticks and slips some 30 times while it settles,
and the point where it stops for good follows each switch's location (observed 5e-6 m);
in the sampled loop an integration error of ~1e-8 m can move one 16-bit position reading
(9.2 um) at some sample (observed 2e-5 m; 5e-5 m allowed). The deployable FMU's held
voltage is the Python law (`PDLaw`, the position difference, its filter, the converters,
the delay) applied to the FMU's own samples, to the bit.

Issue 21's gaps, each tested through FMPy in both interfaces: the start follows x0 and
the rest state's parameters as set at initialisation (the same step as ``ehopt simulate
--set``, to the same tolerances); a table the Python preset refuses is refused at
initialisation (or, a sign rule, when set) with the parameter and its value, and the
generated rules reject exactly the tables Python rejects; leaving the stroke stops Model
Exchange too (a state event on its ends) at the time Co-Simulation names.
"""

from __future__ import annotations

import collections
import json
import re
from pathlib import Path

import numpy as np
import pytest
from fmpy import read_model_description, simulate_fmu
from fmpy.validation import validate_fmu

from ehopt.cli import main
from ehopt.export.cbuild import c_compiler
from ehopt.export.design import load_design
from ehopt.export.fmu_variables import FMI_UNITS
from ehopt.model.families.cylinder import CylinderParams
from ehopt.model.implementation import quantize
from ehopt.model.paramset import ParameterError
from ehopt.model.presets import load_preset
from ehopt.sim.metrics import step_metrics
from ehopt.sim.sampled import PDLaw, measure

pytestmark = [
    pytest.mark.skipif(
        c_compiler() is None, reason="no C compiler ($CC, cc, gcc): the FMU cannot be built here"
    ),
    pytest.mark.committed,  # the designs of results/tune_pd_cylinder
]
ROOT = Path(__file__).resolve().parents[1]
STUDY = ROOT / "results" / "tune_pd_cylinder"
T_FINAL, DT, X0 = 0.4, 1e-3, 0.15
OUTPUTS = ["x", "v", "p_A", "p_B", "s", "u"]
DEPLOYABLE_CLI = [  # the cylinder's deployable loop as `ehopt simulate` options, noise off
    "--sample-time", "1e-3", "--delay-samples", "1", "--position-bits", "16",
    "--output-bits", "16", "--position-range", "0.3", "--speed-filter", "1e-3",
    "--speed-source", "position_difference",
]  # fmt: skip


@pytest.fixture(scope="module")
def fmus(tmp_path_factory):
    """Plant, analog closed loop (pd) and deployable loop, built through the CLI."""
    tmp = tmp_path_factory.mktemp("fmu_cylinder")
    paths = {name: tmp / f"{name}.fmu" for name in ("plant", "pd", "deployable")}
    plant = ["export", "fmu", "--kind", "plant", "--preset", "cylinder"]
    assert main([*plant, "--out", str(paths["plant"])]) == 0
    for design in ("pd", "deployable"):
        args = ["--kind", "closed-loop", "--study", str(STUDY), "--design", design]
        assert main(["export", "fmu", *args, "--out", str(paths[design])]) == 0
    summary = json.loads((STUDY / "summary.json").read_text())
    return paths, summary, tmp


def run(path, fmi_type, *, ref=None, u=None, start_values=None, stop=T_FINAL):
    """FMPy on the 1 ms grid; ``ref`` an absolute position [m], ``u`` an input table."""
    if ref is not None:
        u = np.array([(0.0, ref)], dtype=[("time", float), ("x_ref", float)])
    return simulate_fmu(
        str(path),
        stop_time=stop,
        output_interval=DT,
        fmi_type=fmi_type,
        input=u,
        start_values=start_values or {},
        record_events=False,
        relative_tolerance=1e-8,
        output=OUTPUTS if ref is not None else OUTPUTS[:-1],
    )


_SIMULATED: dict[tuple, np.ndarray] = {}


def cli_simulate(tmp: Path, kp: float, kd: float, amplitude: float, extra=()) -> np.ndarray:
    """``ehopt simulate --preset cylinder`` of a step ``amplitude`` [m] from x0, its CSV read
    back (each run once per session)."""
    key = (str(tmp), kp, kd, amplitude, tuple(extra))
    if key in _SIMULATED:
        return _SIMULATED[key]
    csv = tmp / f"sim_{kp}_{amplitude}_{len(extra)}.csv"
    args = ["simulate", "--preset", "cylinder", "--kp", repr(kp), "--kd", repr(kd)]
    args += ["--amplitude", repr(amplitude), "--t-final", repr(T_FINAL), *extra]
    assert main([*args, "--out", str(csv)]) == 0
    _SIMULATED[key] = np.genfromtxt(csv, delimiter=",", names=True)
    return _SIMULATED[key]


def assert_metrics_match(t, x, amplitude, expected):
    m = step_metrics(t, x - X0, amplitude)
    assert m.rose and expected.rose
    assert abs(m.rise_time_s / expected.rise_time_s - 1) <= 0.01
    assert abs(m.overshoot_pct - expected.overshoot_pct) <= 0.1
    assert abs(m.final_error_pct - expected.final_error_pct) <= 0.1


def test_fmus_validate_and_describe_the_cylinder(fmus):
    paths, summary, _ = fmus
    preset = load_preset("cylinder")
    for name, path in paths.items():
        assert validate_fmu(str(path)) == [], name
        md = read_model_description(str(path))
        assert md.fmiVersion == "2.0" and md.coSimulation and md.modelExchange
        assert md.coSimulation.modelIdentifier == "ehopt_cylinder_" + (
            "plant" if name == "plant" else "closed_loop"
        )
        variables = {v.name: v for v in md.modelVariables}
        for p in CylinderParams.names():
            v = variables[p]
            assert (v.causality, v.variability) == ("parameter", "tunable"), p
            assert float(v.start) == getattr(preset, p), p
            assert CylinderParams.description(p) in v.description, p
            assert v.unit == (FMI_UNITS[CylinderParams.unit(p)] or (None,))[0], p
        units = {"x": "m", "v": "m/s", "p_A": "Pa", "p_B": "Pa", "s": None}
        if name != "plant":
            units["u"] = "V"
        outputs = {v.name: v.unit for v in md.modelVariables if v.causality == "output"}
        assert outputs == units, name
        inputs = [(v.name, v.unit) for v in md.modelVariables if v.causality == "input"]
        assert inputs == ([("u", "V")] if name == "plant" else [("x_ref", "m")])
        # the friction switches and the two ends of the stroke
        assert len(md.derivatives) == 5 and md.numberOfEventIndicators == 4
        # x0 is the start position: no second start variable that could disagree with it
        assert "x_start" not in variables and "starts at rest there" in variables["x0"].description
        assert not any(w in v.name for v in md.modelVariables for w in ("theta", "omega"))
        assert "cylinder" in md.description
    dep = {v.name: v for v in read_model_description(str(paths["deployable"])).modelVariables}
    assert float(dep["Kp"].start) == summary["deployable"]["kp"]
    assert float(dep["x_ref"].start) == X0  # at rest where it starts: no step unless asked
    for present in ("position_range_m", "position_noise_rms_m", "x_measured", "v_measured"):
        assert present in dep, present
    for absent in ("speed_range_m_s", "speed_noise_rms_m_s", "speed_bits"):
        assert absent not in dep, absent  # no velocity sensor: the speed is differenced


@pytest.mark.parametrize("fmi_type", ["CoSimulation", "ModelExchange"])
@pytest.mark.parametrize("amplitude", [0.05, -0.05])
def test_closed_loop_steps_match_ehopt_simulate(fmus, amplitude, fmi_type):
    paths, summary, tmp = fmus
    pd = summary["pd"]
    sim = cli_simulate(tmp, pd["kp"], pd["kd"], amplitude)
    res = run(paths["pd"], fmi_type, ref=X0 + amplitude)
    np.testing.assert_allclose(res["time"], sim["t"], atol=1e-12)
    assert_metrics_match(res["time"], res["x"], amplitude, step_metrics(sim["t"], sim["x"] - X0,
                                                                       amplitude))  # fmt: skip
    tol = 1e-7 if fmi_type == "CoSimulation" else 2e-5
    assert np.max(np.abs(res["x"] - sim["x"])) < tol
    for name in ("p_A", "p_B"):  # the directional asymmetry in the chambers, as simulated
        assert np.max(np.abs(res[name] - sim[name])) < 1e-4 * np.max(sim[name])


@pytest.mark.parametrize(
    ("amplitude", "fmi_type"),
    [(0.05, "CoSimulation"), (-0.05, "CoSimulation"), (0.05, "ModelExchange")],
)
def test_deployable_loop_matches_the_sampled_simulation(fmus, amplitude, fmi_type):
    """The controller as built, noise off on both sides (the FMU has its own realisation)."""
    paths, summary, tmp = fmus
    dep = summary["deployable"]
    sim = cli_simulate(tmp, dep["kp"], dep["kd"], amplitude, DEPLOYABLE_CLI)
    res = run(paths["deployable"], fmi_type, ref=X0 + amplitude,
              start_values={"position_noise_rms_m": 0.0})  # fmt: skip
    assert_metrics_match(res["time"], res["x"], amplitude, step_metrics(sim["t"], sim["x"] - X0,
                                                                       amplitude))  # fmt: skip
    tol = 1e-7 if fmi_type == "CoSimulation" else 5e-5
    assert np.max(np.abs(res["x"] - sim["x"])) < tol
    # the held voltage: the Python law on the FMU's own samples (the position difference,
    # its filter, the 16-bit converters, one sample of delay), to the bit
    design = load_design(STUDY, "deployable")
    imp, params = design.implementation.with_(position_noise_rms_rad=0.0), design.params
    law = PDLaw(params, design.kp, design.kd, imp)
    line = collections.deque([0.0] * imp.delay_samples)
    held = []
    for x_k, v_k in zip(res["x"][:-1], res["v"][:-1], strict=True):
        u_k = law.step(X0 + amplitude, *measure(imp, x_k, v_k, np.zeros(2)))[0]
        line.append(quantize(u_k, imp.output_step_V(params.u_max), params.u_max))
        held.append(line.popleft())
    u_fmu = res["u"][1:] if fmi_type == "CoSimulation" else res["u"][:-1]
    assert np.array_equal(u_fmu, np.array(held))
    assert np.any(np.abs(u_fmu) == params.u_max)


def held_input(t: np.ndarray, u: np.ndarray) -> np.ndarray:
    """FMPy input table holding u[k] on [t_k, t_k+1): each change as an event at t_k."""
    times = np.repeat(t, 2)[1:]
    values = np.repeat(u, 2)[:-1]
    return np.array(list(zip(times, values, strict=True)), dtype=[("time", float), ("u", float)])


@pytest.mark.parametrize("fmi_type", ["CoSimulation", "ModelExchange"])
def test_plant_reproduces_a_saved_sampled_simulation(fmus, fmi_type):
    """The plant FMU driven by the held u(t) of a sampled `ehopt simulate` run, retracting."""
    paths, summary, tmp = fmus
    dep = summary["deployable"]
    d = cli_simulate(tmp, dep["kp"], dep["kd"], -0.05, DEPLOYABLE_CLI)
    res = run(paths["plant"], fmi_type, u=held_input(d["t"], d["u"]), stop=float(d["t"][-1]))
    assert len(res) == len(d) and np.ptp(d["x"]) > 0.04
    for name in ("x", "v", "p_A", "p_B", "s"):
        error = np.max(np.abs(res[name] - d[name])) / np.max(np.abs(d[name]))
        assert error < 1e-5, (name, error)


# the start (issue 21: x0 was tunable but inert) and the rest state's other parameters
START = {"x0": 0.1, "F_ext": 3000.0, "Ps": 120e5, "m": 40.0}
START_CLI = [a for k, v in START.items() for a in ("--set", f"{k}={v!r}")]
ZERO_U = np.array([(0.0, 0.0)], dtype=[("time", float), ("u", float)])


@pytest.mark.parametrize("fmi_type", ["CoSimulation", "ModelExchange"])
def test_start_follows_x0_and_the_parameters_set_at_initialisation(fmus, fmi_type):
    """x0 = 100 mm, F_ext = 3 kN against extension, Ps = 120 bar and m = 40 kg set through
    FMPy: plant and closed loop start at the family's rest state of those values (at x0,
    the null pressures in force balance), the loop holds it, and its 80 mm step out,
    against the load, is ``ehopt simulate --preset cylinder --set`` of the same values."""
    paths, summary, tmp = fmus
    params = load_preset("cylinder").with_(**START)
    rest = params.family.rest_state(params, 0.1)
    assert rest[2] != pytest.approx(load_preset("cylinder").family.rest_state(
        load_preset("cylinder"), 0.1)[2], rel=1e-3)  # fmt: skip
    for name, kw in (("plant", {"u": ZERO_U}), ("pd", {"ref": 0.1})):
        res = run(paths[name], fmi_type, start_values=START, stop=0.05, **kw)
        first = [float(res[n][0]) for n in ("x", "v", "p_A", "p_B", "s")]
        np.testing.assert_allclose(first, rest, rtol=1e-12, atol=0, err_msg=name)
        if name == "pd":  # at rest: stuck, no error, no drive
            assert np.all(res["x"] == 0.1) and np.all(res["u"] == 0.0)
    pd = summary["pd"]
    sim = cli_simulate(tmp, pd["kp"], pd["kd"], 0.08, START_CLI)
    assert sim["x"][0] == 0.1 and sim["p_A"][0] == pytest.approx(rest[2], rel=1e-9)
    res = run(paths["pd"], fmi_type, ref=0.18, start_values=START)
    expected = step_metrics(sim["t"], sim["x"] - 0.1, 0.08)
    m = step_metrics(res["time"], res["x"] - 0.1, 0.08)
    assert m.rose and expected.rose and abs(m.rise_time_s / expected.rise_time_s - 1) <= 0.01
    assert abs(m.overshoot_pct - expected.overshoot_pct) <= 0.1
    tol = 1e-7 if fmi_type == "CoSimulation" else 2e-5
    assert np.max(np.abs(res["x"] - sim["x"])) < tol
    nominal = run(paths["pd"], fmi_type, ref=0.18, start_values={"x0": 0.1})
    assert np.max(np.abs(nominal["x"] - res["x"])) > 1e-3  # the load and mass show


def stroke_exit_time(path, fmi_type, capsys, **kw) -> float:
    """Run until the FMU stops at the end of the stroke; the time its error names [s]."""
    failing = {"CoSimulation": "fmi2DoStep", "ModelExchange": "fmi2NewDiscreteStates"}[fmi_type]
    with pytest.raises(Exception, match=failing):
        run(path, fmi_type, stop=1.0, **kw)
    out = capsys.readouterr().out
    found = re.search(r"x = (\S+) m leaves its range \[0, 0.3\] m at t = (\S+) s", out)
    assert found, out
    assert abs(float(found.group(1)) - 0.3) < 1e-5  # stopped at the end, not somewhere past it
    return float(found.group(2))


@pytest.mark.parametrize("kind", ["plant", "pd"])
def test_leaving_the_stroke_stops_both_interfaces_naming_the_time(fmus, kind, capsys):
    """Full drive out (plant: u = 10 V; closed loop: a reference 50 mm past the stroke's
    end): the piston reaches the end of the 300 mm stroke. Co-Simulation stops in the
    internal step where it leaves; Model Exchange at the state event of the range's
    indicator (FMPy never calls fmi2CompletedIntegratorStep: the model description says
    it is not needed), at the same time to within 1e-4 s."""
    paths, _, _ = fmus
    kw = {"u": np.array([(0.0, 10.0)], dtype=[("time", float), ("u", float)])}
    if kind == "pd":
        kw = {"ref": 0.35}
    cs = stroke_exit_time(paths[kind], "CoSimulation", capsys, **kw)
    me = stroke_exit_time(paths[kind], "ModelExchange", capsys, **kw)
    assert 0.0 < cs < 1.0 and abs(me - cs) < 1e-4, (cs, me)


# a table the Python preset refuses, the message the FMU's refusal logs
REFUSED = [
    ({"A_B": 0.0019635}, "A_B", "A_B = 0.0019635 m^2 must be below A_A = 0.0019635 m^2"),
    ({"x0": 0.3}, "x0", "x0 = 0.3 m must lie inside (0, stroke = 0.3) m"),
    ({"x0": 0.0}, "x0", "x0 = 0 m must lie inside (0, stroke = 0.3) m"),
    ({"stroke": 0.12}, "x0", "x0 = 0.15 m must lie inside (0, stroke = 0.12) m"),
    ({"Ps": 1e5}, "Pt", "Pt = 1e+05 Pa must be below Ps = 1e+05 Pa"),
    ({"air_fraction": 1.0}, "air_fraction", "air_fraction = 1 must be below 1"),
    ({"F_ext": 1e5}, "F_ext", "F_ext = 1e+05 N: p_A = 47262411.28592047 Pa must lie inside "
     "(Pt = 1e+05, Ps = 1.4e+07) Pa (F_ext cannot be held at rest"),
    ({"F_ext": -1e5}, "F_ext", "F_ext = -1e+05 N: p_A = -44362558.718912415 Pa must lie"),
    ({"beta": 10.0}, "beta", "beta = 10 V must be below u_max = 10 V"),
    ({"A_A": -1e-3}, "A_A", "A_A = -0.001 must be positive"),
    ({"x0": -0.01}, "x0", "x0 = -0.01 must be nonnegative"),
]  # fmt: skip


@pytest.mark.parametrize(("bad", "field", "message"), REFUSED, ids=lambda v: str(v)[:24])
def test_the_fmu_refuses_what_the_preset_refuses_naming_the_parameter(
    fmus, bad, field, message, capsys
):
    """The cylinder table's rules (its sign rules, A_B < A_A, 0 < x0 < stroke, Pt < Ps,
    beta < u_max, air_fraction < 1, null pressures inside (Pt, Ps)): the Python table
    refuses the values naming the field, the FMU refuses them when set (a sign rule) or
    when initialisation ends, logging the parameter and its value; both interfaces."""
    with pytest.raises(ParameterError, match=field):
        load_preset("cylinder").with_(**bad)
    paths, _, _ = fmus
    # a sign rule is the value's own, checked when set; the others when initialisation ends
    sign_rule = message.endswith(("positive", "nonnegative"))
    when = "fmi2SetReal" if sign_rule else "fmi2ExitInitializationMode"
    for fmi_type in ("CoSimulation", "ModelExchange"):
        with pytest.raises(Exception, match=when):
            run(paths["plant"], fmi_type, u=ZERO_U, start_values=bad, stop=0.01)
        out = capsys.readouterr().out
        assert f"[ERROR] {message}" in out, out


def test_a_parameter_broken_in_step_mode_stops_the_next_step(fmus, capsys):
    """A tunable parameter changed between steps to a value its rules refuse (A_B = A_A):
    the next fmi2DoStep is refused with the message, and a corrected value steps on."""
    from fmpy import extract
    from fmpy.fmi2 import FMU2Slave

    paths, _, tmp = fmus
    md = read_model_description(str(paths["plant"]))
    vr = {v.name: v.valueReference for v in md.modelVariables}
    folder = extract(str(paths["plant"]), str(tmp / "unzipped"))
    ident = md.coSimulation.modelIdentifier
    fmu = FMU2Slave(guid=md.guid, unzipDirectory=folder, modelIdentifier=ident, instanceName="cs")
    fmu.instantiate()
    try:
        fmu.setupExperiment(startTime=0.0)
        fmu.enterInitializationMode()
        fmu.exitInitializationMode()
        fmu.doStep(0.0, 1e-3)
        fmu.setReal([vr["A_B"]], [0.0019635])
        with pytest.raises(Exception, match="fmi2DoStep"):
            fmu.doStep(1e-3, 1e-3)
        assert "A_B = 0.0019635 m^2 must be below A_A = 0.0019635 m^2" in capsys.readouterr().out
        fmu.setReal([vr["A_B"]], [0.0009456])
        fmu.doStep(1e-3, 1e-3)
        assert fmu.getReal([vr["x"]]) == [0.15]
    finally:
        fmu.terminate()
        fmu.freeInstance()


def test_cli_refuses_what_does_not_apply_naming_the_option(tmp_path, capsys):
    out = tmp_path / "c.fmu"
    cl = ["--kind", "closed-loop"]
    cases = [
        (["--kind", "plant", "--preset", "cylinder", "--study", str(STUDY), "--design",
          "deployable"], "--design deployable: not used with --kind plant"),
        (["--kind", "plant", "--preset", "nosuch"], "--preset nosuch"),
        ([*cl, "--study", str(STUDY), "--design", "pd", "--preset", "paper"],
         "--preset paper: a rotary preset, but the study's design is for the cylinder family"),
        ([*cl, "--preset", "cylinder", "--kp", "-1"], "--kp -1.0: must be a finite number >= 0"),
        (["--kind", "plant", "--preset", "cylinder", "--set", "A_B=0.003"], "A_B"),
        (["--kind", "plant", "--preset", "cylinder", "--set", "Tc=1"], "unknown parameter"),
    ]  # fmt: skip
    for extra, message in cases:
        assert main(["export", "fmu", *extra, "--out", str(out)]) == 2, extra
        assert message in capsys.readouterr().err, extra
    assert not out.exists()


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

/* a whole life cycle through the role macros: steps out and in, a reset, the stroke's end */
int main(void)
{
    fmi2CallbackFunctions cb = {logger, calloc, free, NULL, NULL};
    fmi2ValueReference ref = VRR_REF, out = VRR_POSITION, kp = VR_KP;
    fmi2Real value, x = 0.0;
    int run, k;
    fmi2Component c;
    for (run = 0; run < 2; ++run) {
        c = fmi2Instantiate("asan", fmi2CoSimulation, EHOPT_GUID, "", &cb, 0, 1);
        if (c == NULL) return 2;
        if (fmi2SetupExperiment(c, 0, 0.0, 0.0, 0, 0.0) != fmi2OK) return 3;
        if (fmi2EnterInitializationMode(c) != fmi2OK) return 4;
        if (fmi2ExitInitializationMode(c) != fmi2OK) return 5;
        for (k = 0; k < 300; ++k) {
            value = (k / 100) % 2 ? 0.10 : 0.20;
            fmi2SetReal(c, &ref, 1, &value);
            if (fmi2DoStep(c, k * 1e-3, 1e-3, 1) != fmi2OK) return 6;
            fmi2GetReal(c, &out, 1, &x);
        }
        value = 1e3;                      /* a gain that drives the piston into its end */
        fmi2SetReal(c, &kp, 1, &value);
        value = 0.35;
        fmi2SetReal(c, &ref, 1, &value);
        for (k = 300; k < 2000; ++k) {
            if (fmi2DoStep(c, k * 1e-3, 1e-3, 1) != fmi2OK) break;
        }
        if (k == 2000) return 7;          /* it must stop at the end of the stroke */
        fmi2Terminate(c);
        fmi2Reset(c);
        fmi2FreeInstance(c);
    }
    printf("ok %.17g\n", x);
    return 0;
}
"""


def test_no_invalid_memory_access_under_sanitizers(fmus, tmp_path):
    """AddressSanitizer and UBSan on the deployable FMU's sources (the position difference,
    the range check): a life cycle through the role macros ``VRR_*``."""
    import subprocess
    import zipfile

    cc = c_compiler()
    probe = tmp_path / "probe.c"
    probe.write_text("int main(void) { return 0; }\n")
    flags = ["-fsanitize=address,undefined", "-fno-sanitize-recover=all"]
    if subprocess.run([cc, *flags, str(probe), "-o", str(tmp_path / "probe")]).returncode:
        pytest.skip("the C compiler has no AddressSanitizer/UBSan runtime")
    paths, _, _ = fmus
    src = tmp_path / "src"
    with zipfile.ZipFile(paths["deployable"]) as zf:
        for name in zf.namelist():
            if name.startswith("sources/"):
                zf.extract(name, src)
    src = src / "sources"
    (src / "harness.c").write_text(HARNESS)
    headers = ROOT / "ehopt" / "export" / "fmi2"
    exe = tmp_path / "harness"
    sources = [str(p) for p in sorted(src.glob("*.c"))]
    cmd = [cc, "-std=c99", "-g", *flags, f"-I{src}", f"-I{headers}", *sources, "-o", str(exe)]
    subprocess.run([*cmd, "-lm"], check=True, capture_output=True)
    done = subprocess.run([str(exe)], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, (done.returncode, done.stderr[-3000:])
    assert done.stdout.startswith("ok") and "ERROR" not in done.stderr
    x = float(done.stdout.split()[1])
    assert abs(x - 0.20) < 5e-4  # the last of the steps (out to 200 mm) arrived


def test_a_cylinder_with_a_velocity_sensor_gets_its_speed_converter_variables():
    """The variable table alone (no build): a sampled cylinder loop reading a velocity sensor."""
    from ehopt.export.fmu_variables import fmu_variables
    from ehopt.model.implementation import CYLINDER_DEPLOYABLE

    imp = CYLINDER_DEPLOYABLE.with_(
        speed_source="sensor", speed_bits=12, speed_noise_rms_rad_s=1e-3
    )
    reals, integers = fmu_variables("closed-loop", load_preset("cylinder"), 30.0, 0.1, imp)
    by_name = {v.name: v for v in reals + integers}
    assert (by_name["speed_range_m_s"].unit, by_name["speed_range_m_s"].start) == ("m/s", 1.0)
    assert by_name["speed_noise_rms_m_s"].start == 1e-3 and by_name["speed_bits"].start == 12
    assert by_name["v_measured"].description == (
        "piston velocity as the controller read it at the last sample"
    )
    assert by_name["u"].depends == () and by_name["x"].depends == ("x",)


def test_the_fmus_rules_reject_exactly_the_tables_python_rejects():
    """`ehopt_rules`, the CasADi function the FMU's C evaluates, on 2000 tables around the
    preset (areas, stroke, x0, pressures, load, air): a rule is broken exactly when the
    Python table (`CylinderParams.check`) refuses the table; no build needed."""
    import casadi as ca

    from ehopt.export.fmu import model_functions
    from ehopt.model.families import CYLINDER

    rules = next(f for f in model_functions(CYLINDER) if f.name() == "ehopt_rules")
    preset = load_preset("cylinder")
    rng = np.random.default_rng(21)
    spread = {"A_B": (5e-4, 2.5e-3), "stroke": (0.1, 0.4), "x0": (0.0, 0.4), "Pt": (0.0, 2e6),
              "Ps": (5e5, 2e7), "F_ext": (-4e4, 4e4), "air_fraction": (0.0, 1.2)}  # fmt: skip
    refused = 0
    for _ in range(2000):
        values = {**preset.to_dict(), **{k: rng.uniform(*b) for k, b in spread.items()}}
        try:
            CylinderParams(**values)
            python_refuses = False
        except ParameterError:
            python_refuses = True
        vector = ca.DM([values[n] for n in CylinderParams.names()])
        value, lo, hi = (v.full().ravel() for v in rules(vector))
        has_lo = np.array([r.lo is not None for r in CYLINDER.param_rules])
        has_hi = np.array([r.hi is not None for r in CYLINDER.param_rules])
        broken = np.any((has_lo & ~(value > lo)) | (has_hi & ~(value < hi)))
        assert broken == python_refuses, values
        refused += python_refuses
    assert 200 < refused < 1800  # both outcomes well represented
