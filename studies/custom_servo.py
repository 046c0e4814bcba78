"""Bring your own servo: an electric linear position drive as a third family, outside the package.

A DC motor on a ball screw (states: carriage position x [m], speed v [m/s], motor
current i [A]) driven by a voltage amplifier, with viscous and Coulomb friction
(stiction at the same level) and the paper's P + velocity-feedback law in its units,
``u = Ka (Kp Ks (x_ref - x) - Kd Kt v)``. Everything ehopt needs is stated through
the public family interface (`ehopt.model.family`); the script then simulates steps
on the exact event-driven simulator, linearises at the family's operating points
(margins, Bode, root locus) and writes the linearisation study's folder and report.

Usage::

    python studies/custom_servo.py [--out DIR] [--kp KP] [--kd KD]
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import casadi as ca
import matplotlib.pyplot as plt
import numpy as np

from ehopt.io import write_results
from ehopt.linear.family_study import run_family_study
from ehopt.model import nonlinear as nl
from ehopt.model.family import (
    Family,
    FrictionElement,
    Limits,
    OperatingPointSpec,
    Output,
    Quantity,
    state_output,
)
from ehopt.model.paramset import ParamSet, Source, param
from ehopt.model.references import step
from ehopt.report.builders import build_report
from ehopt.report.document import write_report
from ehopt.sim.closed_loop import simulate
from ehopt.tuning.gains import TuneOptions
from ehopt.tuning.study import tune
from ehopt.tuning.study_file import ScenarioSpec, Study


@dataclass(frozen=True)
class DriveParams(ParamSet):
    """An electric linear drive (SI units)."""

    m: float = param("kg", "moving mass", "positive")
    B: float = param("N s/m", "viscous friction", "nonnegative")
    Fc: float = param("N", "Coulomb friction (stiction at the same level)", "nonnegative")
    Kf: float = param(
        "N/A", "force constant (motor torque constant over the screw lead)", "positive"
    )
    R: float = param("ohm", "winding resistance", "positive")
    L: float = param("H", "winding inductance", "positive")
    Kamp: float = param("1", "power amplifier gain (motor volts per command volt)", "positive")
    u_max: float = param("V", "command saturation", "positive")
    beta: float = param("V", "command deadband", "nonnegative")
    Ka: float = param("1", "controller output gain", "nonzero")
    Ks: float = param("V/m", "position transducer", "positive")
    Kt: float = param("V s/m", "speed feedback constant", "positive")
    x0: float = param("m", "initial position", "nonnegative")
    stroke: float = param("m", "travel", "positive")


@dataclass(frozen=True)
class DriveModel:
    """The drive's symbols, as every family model holds them."""

    x: ca.SX
    u: ca.SX
    mode: ca.SX
    p: ca.SX
    xdot: ca.SX
    smoothing: object
    state_names = ("x", "v", "i")
    state_units = ("m", "m/s", "A")
    state_scale = np.array([0.1, 0.1, 1.0])
    disturbance = None


def build(smoothing, form: str) -> DriveModel:
    x, u, mode = ca.SX.sym("x", 3), ca.SX.sym("u"), ca.SX.sym("mode")
    p = ca.SX.sym("p", len(DriveParams.names()))
    P = dict(zip(DriveParams.names(), ca.vertsplit(p), strict=True))
    if smoothing is None:  # exact: hard saturation, deadband, stick/slip by the friction mode
        vx = nl.deadband(nl.saturation(u, P["u_max"]), P["beta"])
        force = P["Kf"] * x[2] - P["B"] * x[1]
        v_dot = mode**2 * (force - P["Fc"] * mode) / P["m"]
    else:
        w = smoothing.voltage
        vx = nl.deadband_smooth(nl.saturation_smooth(u, P["u_max"], w), P["beta"], w)
        coulomb = nl.coulomb_smooth(x[1], P["Fc"], smoothing.speed)
        v_dot = (P["Kf"] * x[2] - P["B"] * x[1] - coulomb) / P["m"]
    i_dot = (P["Kamp"] * vx - P["R"] * x[2] - P["Kf"] * x[1]) / P["L"]  # back-EMF = Kf v
    return DriveModel(x, u, mode, p, ca.vertcat(x[1], v_dot, i_dot), smoothing)


DRIVE = Family(
    name="linear_drive",
    title="electric linear drive: DC motor on a ball screw",
    params_type=DriveParams,
    states=(
        Quantity("x", "m", 0.1, "carriage position", "mm", 1e3),
        Quantity("v", "m/s", 0.1, "carriage speed", "mm/s", 1e3),
        Quantity("i", "A", 1.0, "motor current"),
    ),  # fmt: skip
    position=Output(Quantity("x", "m", 0.1, "carriage position", "mm", 1e3), "Ks"),
    speed=Output(Quantity("v", "m/s", 0.1, "carriage speed", "mm/s", 1e3), "Kt"),
    friction=FrictionElement(
        speed_state=1,
        position_state=0,
        drive_terms=((2, "Kf", 1.0),),
        coulomb="Fc",
        kind="force",
        unit="N",
    ),  # fmt: skip
    build=build,
    position_of=state_output(0),
    speed_of=state_output(1),
    controller=lambda x, r, kp, kd, P: P["Ka"] * (kp * P["Ks"] * (r - x[0]) - kd * P["Kt"] * x[1]),
    reference_origin=lambda P: P["x0"] if isinstance(P, Mapping) else P.x0,
    rest_state=lambda p, position: np.array([position, 0.0, 0.0]),
    limits=lambda p: Limits(position=(0.0, p.stroke)),
    operating_points=lambda p: {
        "rest": OperatingPointSpec("at rest mid-travel", 0.5 * p.stroke),
        "moving_out": OperatingPointSpec(
            "moving out at a quarter of full command", 0.5 * p.stroke, 0.25 * p.u_max, 1
        ),  # fmt: skip
    },
)

VALUES = {"m": 5.0, "B": 20.0, "Fc": 15.0, "Kf": 30.0, "R": 2.0, "L": 5e-3, "Kamp": 4.8,
          "u_max": 10.0, "beta": 0.0, "Ka": 1.0, "Ks": 20.0, "Kt": 5.0, "x0": 0.25,
          "stroke": 0.5}  # fmt: skip
NOTE = Source("assumption", "illustrative values of a small ball-screw axis")


def _study(params: DriveParams) -> Study:
    """The drive's tuning study, built in code (a study file names a shipped preset)."""
    specs = tuple(ScenarioSpec(f"step_{d}_50mm", a, 0.5) for d, a in (("out", 0.05), ("in", -0.05)))
    options = TuneOptions(kp_initial=20.0, kd_initial=1.0, kp_max=100.0, kd_max=10.0)
    return Study("custom_servo_tune", "linear drive: Kp, Kd for minimum rise time", "in code",
                 params, specs, options, p_only=False, time_optimal=True, landscape=False,
                 source="studies/custom_servo.py")  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--out", type=Path, default=Path("custom_servo"), help="output folder")
    parser.add_argument("--kp", type=float, default=20.0, help="position gain Kp [1]")
    parser.add_argument("--kd", type=float, default=0.5, help="velocity gain Kd [1]")
    parser.add_argument("--quick", action="store_true", help="coarse tuning grids (a smoke test)")
    args = parser.parse_args(argv)
    params = DriveParams(**VALUES, provenance={n: NOTE for n in VALUES})
    study = run_family_study(params, "rest", args.kp, args.kd)
    fig, ax = plt.subplots(figsize=(7, 4))
    steps = {}
    for amplitude in (0.05, -0.05):  # metres from x0, out and back
        res = simulate(params, args.kp, args.kd, step(amplitude), 0.5)
        m = res.step_metrics()
        steps[f"{amplitude:+g} m"] = m.to_dict()
        ax.plot(res.t, 1e3 * (res.position - params.x0), label=f"step {1e3 * amplitude:+g} mm")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("x - x0 [mm]")
    ax.legend()
    ax.grid(True, alpha=0.3)
    summary = {**study.summary, "steps": steps}
    path = write_results(args.out, summary, {**study.figures, "steps": fig},
                         study="linearize_family")  # fmt: skip
    write_report(build_report(path), path)
    for name, m in steps.items():
        print(f"custom_servo: step {name}: rise {1e3 * m['rise_time_s']:.1f} ms, "
              f"overshoot {m['overshoot_pct']:.2f} %")  # fmt: skip
    # the tuning study of the drive: min-max rise of a 50 mm step out and back, no
    # overshoot, the drive's time-optimal limit, certified on its exact plant
    tuned = tune(_study(params), quick=args.quick)
    tune_path = write_results(args.out / "tune", tuned.summary, tuned.figures, study="tune_pd")
    write_report(build_report(tune_path), tune_path)
    print(f"custom_servo: tune: {tuned.message}; wrote {tune_path}")
    rest = next(p for p in summary["points"] if p["name"] == "rest")["margins"]
    gm = (
        "inf" if rest["gain_margin_db"] in (None, float("inf")) else f"{rest['gain_margin_db']:.3g}"
    )
    print(f"custom_servo: at rest gain margin {gm} dB, phase margin "
          f"{rest['phase_margin_deg']:.3g} deg; wrote {path}")  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
