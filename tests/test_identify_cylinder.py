"""Identification of the differential cylinder from a record it did not generate.

The record comes from an independent simulator: scipy's ``solve_ivp`` (Radau) on the
family's exact right-hand side with terminal events for the stick/slip switches,
restarted in the new friction mode at each (nothing of `ehopt.sim` runs), with true
parameters away from the preset's and white sensor noise on the piston position, the
chamber pressures and the amplifier voltage. The fit (the smooth model, ROS2 multiple
shooting) must recover the parameters within its stated 95 % intervals, or say that
they understate the error. The CLI reads the cylinder's CSV columns (those `ehopt
simulate --preset cylinder --out` writes); bad CSV data is refused naming the column
and line before any solver runs.
"""

from __future__ import annotations

import csv
import functools
import json
import re
import warnings

import casadi as ca
import numpy as np
import pytest
from scipy.integrate import solve_ivp

from ehopt.model.families import CYLINDER
from ehopt.model.presets import load_preset
from ehopt.sim.data import DataError, load_measurement, measurement
from ehopt.uq.identification import Experiment, IdentifiabilityWarning, identify

NOMINAL = load_preset("cylinder")
# the plant the record is taken on: friction, leakage and oil stiffness off the preset
TRUE = NOMINAL.with_(Fc=130.0, B=380.0, Ci=2.5e-13, Kh=1.15e9)
KP, KD, STEP, T_FINAL = 20.0, 0.02, 0.05, 0.15  # a 50 mm extension from x0, 150 samples
NOISE = {"x": 5e-6, "p_A": 2e4, "p_B": 2e4, "u": 2e-3}  # m, Pa, Pa, V (rms)
FIT = ("Fc", "B", "Ci", "Kh")


# the CLI's record: only the friction off the preset (what `--estimate Fc,B` can fit alone)
FRICTION_ONLY = NOMINAL.with_(Fc=130.0, B=380.0)


def _law(p, x):
    """The paper's law in the cylinder's units, the step on from t = 0 (as `simulate`)."""
    return p.Ka * (KP * p.Ks * (p.x0 + STEP - x[0]) - KD * p.Kt * x[1])


@functools.cache
def scipy_record(p=TRUE, dt: float = 1e-3) -> tuple[np.ndarray, np.ndarray]:
    """``(t, X)``: the exact closed loop of ``p`` by scipy Radau with stick/slip events."""
    m = CYLINDER.model(None)
    f = ca.Function("f", [m.x, m.u, m.mode, m.p], [m.xdot])
    pv, fr = p.to_vector(), CYLINDER.friction
    grid = np.linspace(0.0, T_FINAL, round(T_FINAL / dt) + 1)
    x, t0, mode = CYLINDER.rest_state(p, p.x0), 0.0, 0
    out = np.empty((len(grid), CYLINDER.n_states))
    out[0] = x
    while t0 < grid[-1] - 1e-15:
        if mode == 0:

            def event(t, z):
                return abs(fr.drive(z, p)) - fr.level(p)

            event.direction = 1
        else:

            def event(t, z, s=mode):
                return s * z[fr.speed_state]

            event.direction = -1
        event.terminal = True

        def rhs(t, z, md=mode):
            return np.asarray(f(z, _law(p, z), md, pv)).ravel()

        sol = solve_ivp(rhs, (t0, grid[-1]), x, method="Radau", t_eval=grid[grid > t0],
                        events=event, rtol=1e-9, atol=1e-10 * CYLINDER.state_scale)  # fmt: skip
        assert sol.status >= 0, sol.message
        if len(sol.t):
            out[np.searchsorted(grid, sol.t)] = sol.y.T
        if sol.status != 1:
            break
        t0, x = float(sol.t_events[0][0]), sol.y_events[0][0].copy()
        x[fr.speed_state] = 0.0
        d = fr.drive(x, p)
        mode = 0 if (mode != 0 and abs(d) <= fr.level(p)) else int(np.sign(d))
    return grid, out


def noisy_columns(seed: int = 1, p=TRUE) -> dict[str, np.ndarray]:
    """The record as `ehopt simulate --out` columns, the measured ones with sensor noise."""
    t, X = scipy_record(p)
    rng = np.random.default_rng(seed)
    u = np.clip([_law(p, x) for x in X], -p.u_max, p.u_max)
    cols = {"t": t, "ref": np.full(len(t), p.x0 + STEP)}
    cols |= {q.name: X[:, i] for i, q in enumerate(CYLINDER.states)}
    cols["u"] = np.asarray(u)
    for name, sigma in NOISE.items():
        cols[name] = cols[name] + sigma * rng.standard_normal(len(t))
    return cols


def write_csv(path, cols: dict[str, np.ndarray]) -> None:
    names = [name for name, _ in CYLINDER.csv_columns()]
    assert set(names) == set(cols)
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(names)
        for row in np.column_stack([cols[n] for n in names]):
            w.writerow([f"{v:.12g}" for v in row])


def test_the_independent_record_is_a_stick_slip_step_of_the_true_plant():
    t, X = scipy_record()
    assert X[0, 0] == TRUE.x0 and X[0, 1] == 0.0  # from rest at x0
    assert abs(X[-1, 0] - (TRUE.x0 + STEP)) < 0.01 * STEP  # landed within 1 % of the step
    assert np.all(X[:, 2:4] > 0)  # absolute pressures stay positive


@pytest.mark.slow
def test_identifies_friction_leakage_and_bulk_modulus_from_an_independent_record():
    cols = noisy_columns()
    pressures = {"p_A": cols["p_A"], "p_B": cols["p_B"]}
    data = measurement(cols["t"], cols["ref"], cols["x"], cols["u"], origin="scipy",
                       family=CYLINDER, channels=pressures)  # fmt: skip
    start = {n: 1.3 * getattr(NOMINAL, n) for n in FIT}  # 30 % off the preset
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", IdentifiabilityWarning)
        res = identify(Experiment(data, KP, KD), NOMINAL, FIT, initial=start)
    assert res.success, res.status
    assert set(res.noise_std) == {"x", "u", "p_A", "p_B"}  # the pressures are fitted
    for name, sigma in NOISE.items():  # the residuals are the sensors' noise
        assert res.noise_std[name] == pytest.approx(sigma, rel=0.25), name
    assert len(caught) == len(res.issues)  # every issue is also a warning
    for row in res.table():
        truth = getattr(TRUE, row["name"])
        assert row["unit"] == type(NOMINAL).unit(row["name"])
        assert abs(row["estimate"] / truth - 1) < 0.1, row  # within 10 % of the truth
        inside = row["ci95_low"] <= truth <= row["ci95_high"]
        said = any(row["name"] in msg and "understate" in msg for msg in res.issues)
        assert inside or said, (row, truth, res.issues)


@pytest.mark.slow
def test_cli_identify_on_a_cylinder_csv(tmp_path, capsys):
    from ehopt.cli import main

    path = tmp_path / "cyl.csv"
    write_csv(path, noisy_columns(seed=2, p=FRICTION_ONLY))
    rc = main(["identify", str(path), "--preset", "cylinder", "--kp", str(KP), "--kd", str(KD),
               "--estimate", "Fc,B", "--json"])  # fmt: skip
    out = capsys.readouterr()
    assert rc == 0, out.err
    data = json.loads(out.out)
    assert data["family"] == "cylinder" and data["success"]
    est = {r["name"]: r for r in data["parameters"]}
    assert est["Fc"]["unit"] == "N" and est["B"]["unit"] == "N s/m"
    for name in ("Fc", "B"):
        truth = getattr(FRICTION_ONLY, name)
        assert abs(est[name]["estimate"] / truth - 1) < 0.1
        inside = est[name]["ci95_low"] <= truth <= est[name]["ci95_high"]
        assert inside or "understate" in out.err, (est[name], out.err)
    assert set(data["noise_std"]) == {"x", "u", "p_A", "p_B"}


def test_simulate_csv_of_the_cylinder_is_a_measurement(tmp_path):
    from ehopt.cli import main

    path = tmp_path / "r.csv"
    args = ["simulate", "--preset", "cylinder", "--kp", "20", "--amplitude", "0.05",
            "--t-final", "0.05", "--out", str(path)]  # fmt: skip
    assert main(args) == 0
    m = load_measurement(path, family=CYLINDER)
    assert m.position_name == "x" and set(m.channels) == {"p_A", "p_B"} and m.u is not None
    assert m.position[0] == pytest.approx(NOMINAL.x0)
    with pytest.raises(DataError, match=r"missing column\(s\) \['theta_load'\]"):
        load_measurement(path)  # a cylinder record is no rotary one


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (
            lambda rows: [r[:2] + r[3:] for r in rows],
            r"missing column\(s\) \['x'\]; .* required for the cylinder family: "
            r"\['t', 'ref', 'x'\] \(t \[s\], ref \[m\], x \[m\]\)",
        ),
        (
            lambda rows: rows[:6] + [rows[6][:4] + ["nan"] + rows[6][5:]] + rows[7:],
            r"column 'p_A' is not finite \(NaN, inf or empty\) at line 7",
        ),
        (
            lambda rows: rows[:9] + [[rows[8][0]] + rows[9][1:]] + rows[10:],
            r"time column 't' must be strictly increasing; line 10",
        ),
    ],
    ids=["missing-x", "nan-p_A", "time-back"],
)
def test_cli_identify_refuses_bad_cylinder_csv_before_solving(tmp_path, capsys, edit, message):
    from ehopt.cli import main

    cols = noisy_columns()
    path = tmp_path / "good.csv"
    write_csv(path, cols)
    with path.open(newline="") as fh:
        rows = list(csv.reader(fh))
    bad = tmp_path / "bad.csv"
    with bad.open("w", newline="") as fh:
        csv.writer(fh).writerows(edit(rows))
    rc = main(["identify", str(bad), "--preset", "cylinder", "--kp", "20"])
    assert rc == 2
    assert re.search(message, capsys.readouterr().err)


def test_bad_cylinder_identification_input_is_named():
    cols = noisy_columns()
    data = measurement(cols["t"], cols["ref"], cols["x"], cols["u"], family=CYLINDER)
    with pytest.raises(ValueError, match="Ks is an electronics or geometry constant"):
        identify(Experiment(data, KP, KD), NOMINAL, ("Fc", "Ks"))
    with pytest.raises(ValueError, match="unknown parameter 'Tc' of the cylinder family"):
        identify(Experiment(data, KP, KD), NOMINAL, ("Tc",))
    rotary = measurement(cols["t"], cols["ref"], cols["x"], cols["u"])
    with pytest.raises(ValueError, match="the record measures 'theta_load'"):
        identify(Experiment(rotary, KP, KD), NOMINAL, ("Fc",))
    with pytest.raises(DataError, match=r"channel\(s\) \['v'\] are not measured states"):
        measurement(cols["t"], cols["ref"], cols["x"], family=CYLINDER, channels={"v": cols["v"]})


def test_an_identification_report_of_the_cylinder_states_the_cylinders_model(tmp_path):
    """The identify report's model section and parameter table are the summary's family's
    (its ``params`` table): a summary of the cylinder's fit states the cylinder's equations
    and its parameters' units; the rotary study's committed summary (no ``params``) keeps
    the rotary servo's (its committed report is byte-checked by test_report_builders)."""
    from pathlib import Path

    from ehopt.model.families import ROTARY
    from ehopt.report import identify as report
    from ehopt.report.sections import model_section

    committed = Path(__file__).resolve().parents[1] / "results" / "identify"
    rotary = json.loads((committed / "summary.json").read_text())
    sections = {sec.key: sec for sec in report.build(tmp_path, rotary).sections}
    assert sections["model"] == model_section(ROTARY)
    cylinder = {**rotary, "params": NOMINAL.to_dict(), "truth": {n: getattr(TRUE, n) for n in FIT}}
    sections = {sec.key: sec for sec in report.build(tmp_path, cylinder).sections}
    assert sections["model"] == model_section(CYLINDER) != model_section(ROTARY)
    assert CYLINDER.report_text().caption in str(sections["model"])
    rows = sections["parameters"].blocks[0].rows
    assert [(r[0], r[2]) for r in rows] == [("Fc", "N"), ("B", "N s/m"), ("Ci", "m^3/s/Pa"),
                                            ("Kh", "Pa")]  # fmt: skip
