"""``ehopt export fmu``: FMPy validates the FMUs and simulates them against the library.

The closed-loop FMU's steps (up 1 rad, down 0.65 rad) must match ``ehopt
simulate`` for the same gains (rise time within 1 %, overshoot and final error
within 0.1 percentage points), analog and sampled (the deployable design); the
plant FMU driven by the u(t) of a saved simulation must reproduce its states;
a parameter changed through FMPy must change the response as the library
predicts. Both interfaces are run: Co-Simulation (the FMU's RK4) and Model
Exchange (FMPy's CVODE with the FMU's event indicators).
"""

from __future__ import annotations

import collections
import json

import numpy as np
import pytest
from fmpy import read_model_description, simulate_fmu
from fmpy.validation import validate_fmu

from ehopt.cli import main
from ehopt.export.cbuild import c_compiler
from ehopt.export.fmu_variables import FMI_UNITS
from ehopt.model.families.rotary_params import Params
from ehopt.model.implementation import DEPLOYABLE, quantize
from ehopt.model.presets import load_preset
from ehopt.model.references import step
from ehopt.sim.closed_loop import simulate
from ehopt.sim.metrics import step_metrics
from ehopt.sim.openloop import replay_open_loop
from ehopt.sim.sampled import PDLaw, measure

pytestmark = pytest.mark.skipif(
    c_compiler() is None, reason="no C compiler ($CC, cc, gcc): the FMU cannot be built here"
)
T_FINAL = 1.0
DT = 1e-3
NO_NOISE = {"position_noise_rms_rad": 0.0, "speed_noise_rms_rad_s": 0.0}


@pytest.fixture(scope="module")
def fmus(tmp_path_factory, make_study):
    """The three FMUs, built through the CLI: plant, analog closed loop, deployable loop."""
    tmp = tmp_path_factory.mktemp("fmu")
    study = make_study(tmp / "study")
    paths = {name: tmp / f"{name}.fmu" for name in ("plant", "pd", "deployable")}
    assert main(["export", "fmu", "--kind", "plant", "--out", str(paths["plant"])]) == 0
    for design in ("pd", "deployable"):
        args = ["--kind", "closed-loop", "--study", str(study), "--design", design]
        assert main(["export", "fmu", *args, "--out", str(paths[design])]) == 0
    summary = json.loads((study / "summary.json").read_text())
    return paths, summary, tmp


def reference_input(name: str, value: float) -> np.ndarray:
    return np.array([(0.0, value)], dtype=[("time", float), (name, float)])


def run(path, fmi_type, *, ref=None, u=None, start_values=None, stop=T_FINAL):
    """FMPy simulation on the 1 ms grid (rtol 1e-8 for Model Exchange's CVODE)."""
    signal = reference_input("theta_load_ref", ref) if ref is not None else u
    return simulate_fmu(
        str(path),
        stop_time=stop,
        output_interval=DT,
        fmi_type=fmi_type,
        input=signal,
        start_values=start_values or {},
        record_events=False,
        relative_tolerance=1e-8,
        output=["theta_load", "omega", "p_load", "q", "u"] if ref is not None else None,
    )


def assert_metrics_match(t, theta, amplitude, expected):
    """The issue's tolerances: rise time 1 %, overshoot and final error 0.1 points."""
    m = step_metrics(t, theta, amplitude)
    assert m.rose and expected.rose
    assert abs(m.rise_time_s / expected.rise_time_s - 1) <= 0.01
    assert abs(m.overshoot_pct - expected.overshoot_pct) <= 0.1
    assert abs(m.final_error_pct - expected.final_error_pct) <= 0.1
    return m


def test_fmus_validate_and_describe_the_model(fmus):
    paths, summary, _ = fmus
    preset = load_preset("paper")
    for name, path in paths.items():
        assert validate_fmu(str(path)) == [], name
        md = read_model_description(str(path))
        assert md.fmiVersion == "2.0" and md.coSimulation and md.modelExchange
        assert md.numberOfEventIndicators == 2
        variables = {v.name: v for v in md.modelVariables}
        for p in Params.names():
            v = variables[p]
            assert (v.causality, v.variability) == ("parameter", "tunable"), p
            assert float(v.start) == getattr(preset, p), p
            assert Params.description(p) in v.description, p
            assert v.unit == (FMI_UNITS[Params.unit(p)] or (None,))[0], p
        outputs = (("theta_load", "rad"), ("omega", "rad/s"), ("p_load", "Pa"), ("q", "m3/s"))
        for out, unit in outputs:
            assert (variables[out].causality, variables[out].unit) == ("output", unit)
        inputs = [v.name for v in md.modelVariables if v.causality == "input"]
        assert inputs == (["u"] if name == "plant" else ["theta_load_ref"])
        assert len(md.derivatives) == 4
    md = read_model_description(str(paths["pd"]))
    variables = {v.name: v for v in md.modelVariables}
    assert float(variables["Kp"].start) == summary["pd"]["kp"]
    assert float(variables["Kd"].start) == summary["pd"]["kd"]
    assert variables["u"].causality == "output" and variables["u"].unit == "V"
    dep = {v.name: v for v in read_model_description(str(paths["deployable"])).modelVariables}
    assert float(dep["Kp"].start) == summary["deployable"]["kp"]
    assert float(dep["sample_time_s"].start) == DEPLOYABLE.sample_time_s
    assert int(dep["delay_samples"].start) == DEPLOYABLE.delay_samples
    # the plant has no direct feedthrough: Simulink sees no algebraic loop around it
    plant = read_model_description(str(paths["plant"]))
    u_index = 1 + [v.name for v in plant.modelVariables].index("u")
    assert all(u_index not in [plant.modelVariables.index(d) + 1 for d in o.dependencies]
               for o in plant.outputs)  # fmt: skip


@pytest.fixture(scope="module")
def cli_runs(fmus):
    """``ehopt simulate`` for the pd design's gains, both steps: CSV and metrics (--json)."""
    _, summary, tmp = fmus
    pd = summary["pd"]
    out = {}
    for amplitude in (1.0, -0.65):
        csv = tmp / f"sim_{amplitude}.csv"
        args = ["simulate", "--kp", repr(pd["kp"]), "--kd", repr(pd["kd"]), "--amplitude"]
        assert main([*args, repr(amplitude), "--t-final", "1", "--out", str(csv), "--json"]) == 0
        out[amplitude] = np.genfromtxt(csv, delimiter=",", names=True)
    return out


@pytest.mark.parametrize("fmi_type", ["CoSimulation", "ModelExchange"])
@pytest.mark.parametrize("amplitude", [1.0, -0.65])
def test_closed_loop_steps_match_ehopt_simulate(fmus, cli_runs, amplitude, fmi_type):
    paths, _, _ = fmus
    sim = cli_runs[amplitude]
    res = run(paths["pd"], fmi_type, ref=amplitude)
    np.testing.assert_allclose(res["time"], sim["t"], atol=1e-12)
    expected = step_metrics(sim["t"], sim["theta_load"], amplitude)
    assert_metrics_match(res["time"], res["theta_load"], amplitude, expected)
    # far inside the tolerances: the same trajectory to 1e-5 rad
    assert np.max(np.abs(res["theta_load"] - sim["theta_load"])) < 1e-5
    assert np.max(np.abs(res["u"][1:] - sim["u"][1:])) < 1e-3


@pytest.mark.parametrize(
    ("amplitude", "fmi_type"),
    [(1.0, "CoSimulation"), (-0.65, "CoSimulation"), (1.0, "ModelExchange")],
)
def test_deployable_loop_matches_the_sampled_simulation(fmus, amplitude, fmi_type):
    """The FMU runs the controller as built; noise off on both sides (its realisation differs).

    The metrics match with the converters as built and without them; the trajectory is
    compared to 1e-5 rad without them: the FMU's integrator (RK4 at 1e-5 s, or FMPy's
    CVODE for Model Exchange) and the event-driven simulator differ by ~1e-7 rad, enough
    to flip a 12-bit reading (one step 1.5e-3 rad) at some sample and move the stop point
    by ~1e-5 rad. The held voltage must be the law applied to the FMU's own samples.
    """
    paths, summary, _ = fmus
    design = summary["deployable"]
    no_converters = {"position_bits": 0, "speed_bits": 0, "output_bits": 0}
    runs = []
    for changes in (NO_NOISE, {**NO_NOISE, **no_converters}):
        sim = simulate(
            load_preset("paper"),
            design["kp"],
            design["kd"],
            step(amplitude),
            T_FINAL,
            implementation=DEPLOYABLE.with_(**changes),
        )
        res = run(paths["deployable"], fmi_type, ref=amplitude, start_values=changes)
        assert_metrics_match(res["time"], res["theta_load"], amplitude, sim.step_metrics())
        runs.append((res, sim))
    (res, sim), (res_ideal, sim_ideal) = runs
    assert np.max(np.abs(res_ideal["theta_load"] - sim_ideal.position)) < 1e-5
    # the controller as built, sample by sample: the law (converters, delay line, output
    # converter) applied to the FMU's own sampled outputs gives the voltage it holds; a
    # co-simulation output at t_k is the value held over the step that ends there,
    # model exchange records it after t_k
    imp, params = DEPLOYABLE.with_(**NO_NOISE), load_preset("paper")
    law = PDLaw(params, design["kp"], design["kd"], imp)
    line = collections.deque([0.0] * imp.delay_samples)
    held = []
    for theta_k, omega_k in zip(res["theta_load"][:-1], res["omega"][:-1], strict=True):
        reading = measure(imp, theta_k, omega_k, np.zeros(2))
        u_k = law.step(amplitude, *reading)[0]
        line.append(quantize(u_k, imp.output_step_V(params.u_max), params.u_max))
        held.append(line.popleft())
    u_fmu = res["u"][1:] if fmi_type == "CoSimulation" else res["u"][:-1]
    assert np.max(np.abs(u_fmu - np.array(held))) <= 1e-12


def test_deployable_noise_is_the_stated_white_noise(fmus):
    """Gains 0 (the motor stays at rest), ideal converters: the readings are the noise."""
    paths, _, _ = fmus
    start = {"Kp": 0.0, "Kd": 0.0, "position_bits": 0, "speed_bits": 0}
    out = ["theta_load", "theta_load_measured", "omega_measured"]
    res = simulate_fmu(str(paths["deployable"]), stop_time=2.0, output_interval=DT,
                       start_values=start, output=out)  # fmt: skip
    assert np.all(res["theta_load"] == 0.0)
    for name, rms in (
        ("theta_load_measured", DEPLOYABLE.position_noise_rms_rad),
        ("omega_measured", DEPLOYABLE.speed_noise_rms_rad_s),
    ):
        y = res[name][1:]  # 2000 readings
        assert abs(np.std(y) / rms - 1) < 0.08, name
        assert abs(np.mean(y)) < 4 * rms / np.sqrt(len(y)), name
    again = simulate_fmu(str(paths["deployable"]), stop_time=0.1, output_interval=DT,
                         start_values=start, output=out)  # fmt: skip
    np.testing.assert_array_equal(again["omega_measured"], res["omega_measured"][:101])
    other = simulate_fmu(str(paths["deployable"]), stop_time=0.1, output_interval=DT,
                         start_values={**start, "noise_seed": 7}, output=out)  # fmt: skip
    assert not np.array_equal(other["omega_measured"], again["omega_measured"])


@pytest.fixture(scope="module")
def saved_run(fmus):
    """A saved simulation whose u(t) is piecewise constant: ``ehopt simulate`` sampled at 1 ms."""
    _, _, tmp = fmus
    csv = tmp / "sampled.csv"
    args = ["simulate", "--kp", "20", "--kd", "15", "--sample-time", "1e-3"]
    args += ["--delay-samples", "1", "--output-bits", "12", "--amplitude", "0.8"]
    assert main([*args, "--t-final", "0.6", "--out", str(csv)]) == 0
    return np.genfromtxt(csv, delimiter=",", names=True)


def held_input(t: np.ndarray, u: np.ndarray) -> np.ndarray:
    """FMPy input table holding u[k] on [t_k, t_k+1): each change as an event at t_k."""
    times = np.repeat(t, 2)[1:]
    values = np.repeat(u, 2)[:-1]
    return np.array(list(zip(times, values, strict=True)), dtype=[("time", float), ("u", float)])


@pytest.mark.parametrize("fmi_type", ["CoSimulation", "ModelExchange"])
def test_plant_reproduces_a_saved_simulation(fmus, saved_run, fmi_type):
    paths, _, _ = fmus
    d = saved_run
    res = run(paths["plant"], fmi_type, u=held_input(d["t"], d["u"]), stop=float(d["t"][-1]))
    assert len(res) == len(d)
    assert np.ptp(d["theta_load"]) > 0.5  # the record has a real step in it
    for name in ("theta_load", "omega", "p_load", "q"):
        error = np.max(np.abs(res[name] - d[name])) / np.max(np.abs(d[name]))
        assert error < 1e-5, (name, error)


def test_parameter_change_through_fmpy_changes_the_response_as_predicted(fmus):
    """Tc = 0 set through FMPy: a drive below breakaway now moves the motor, as replay predicts."""
    paths, summary, _ = fmus
    u = 0.05  # V, below the breakaway drive Tc*Le/(Vm*|Kx|) = 0.065 V of Table 1
    params = load_preset("paper")
    assert u < params.breakaway_voltage
    signal = reference_input("u", u)
    nominal = run(paths["plant"], "CoSimulation", u=signal, stop=0.5)
    assert np.all(nominal["theta_load"] == 0.0)  # stuck: the shaft never moves
    free = run(paths["plant"], "CoSimulation", u=signal, start_values={"Tc": 0.0}, stop=0.5)
    t = np.arange(501) * DT
    replay = replay_open_loop(params.with_(Tc=0.0), t, np.full(500, u), samples_per_interval=1)
    for i, name in enumerate(("theta", "omega", "p_load", "q")):
        got = free["theta_load"] * params.n if name == "theta" else free[name]
        error = np.max(np.abs(got - replay.x[:, i])) / np.max(np.abs(replay.x[:, i]))
        assert error < 1e-5, (name, error)
    assert abs(free["theta_load"][-1]) > 0.01  # it moved
    # the closed loop with Tc = 0: the library's prediction, not the nominal response
    pd = summary["pd"]
    sim = simulate(params.with_(Tc=0.0), pd["kp"], pd["kd"], step(-0.65), T_FINAL)
    res = run(paths["pd"], "CoSimulation", ref=-0.65, start_values={"Tc": 0.0})
    m = assert_metrics_match(res["time"], res["theta_load"], -0.65, sim.step_metrics())
    nominal_fe = simulate(params, pd["kp"], pd["kd"], step(-0.65), T_FINAL).step_metrics()
    assert m.final_error_pct < 0.01 < nominal_fe.final_error_pct  # no friction, no stall


@pytest.mark.parametrize("fmi_type", ["CoSimulation", "ModelExchange"])
def test_the_rest_state_follows_the_parameters_set_at_initialisation(fmus, fmi_type):
    """theta_load_start = 0.2 rad and n = 1.5 set through FMPy: the motor angle starts at
    n * 0.2 rad, the family's rest state of those values, in both kinds."""
    paths, _, _ = fmus
    params = load_preset("paper").with_(n=1.5)
    rest = params.family.rest_state(params, 0.2)
    start = {"theta_load_start": 0.2, "n": 1.5}
    outputs = ["theta", "omega", "p_load", "q", "theta_load"]  # theta: a local (the state)
    inputs = {"plant": reference_input("u", 0.0), "pd": reference_input("theta_load_ref", 0.2)}
    for name, signal in inputs.items():
        res = simulate_fmu(str(paths[name]), stop_time=0.01, output_interval=DT, fmi_type=fmi_type,
                           input=signal, start_values=start, output=outputs)  # fmt: skip
        first = [float(res[n][0]) for n in ("theta", "omega", "p_load", "q")]
        np.testing.assert_array_equal(first, rest, err_msg=name)
        assert res["theta_load"][0] == pytest.approx(0.2, rel=1e-15)


def test_start_angle_and_communication_steps_that_are_not_the_sample_time(fmus):
    """From rest at 1 rad down to 0.35 rad; the sampled FMU at 0.7 ms and 0.25 ms steps."""
    paths, summary, _ = fmus
    pd, params = summary["pd"], load_preset("paper")
    ref = step(-0.65, initial=1.0)
    x0 = np.array([params.n * 1.0, 0.0, 0.0, 0.0])
    sim = simulate(params, pd["kp"], pd["kd"], ref, T_FINAL, x0=x0)
    res = run(paths["pd"], "CoSimulation", ref=0.35, start_values={"theta_load_start": 1.0})
    assert res["theta_load"][0] == 1.0
    assert np.max(np.abs(res["theta_load"] - sim.position)) < 1e-5
    # the controller samples at k*Ts whatever the importer's steps: same response
    signal = reference_input("theta_load_ref", 1.0)
    kw = {"stop_time": 0.7, "input": signal, "start_values": NO_NOISE}
    finals = [
        simulate_fmu(str(paths["deployable"]), output_interval=h, **kw)["theta_load"][-1]
        for h in (1e-3, 7e-4, 2.5e-4)
    ]
    assert np.ptp(finals) < 1e-9 and abs(finals[0] - 1.0) < 0.02
