"""The rotary family: the seed paper's servovalve-driven axial-piston motor.

Its equations are `ehopt.model.servo` (flow form, states ``[theta, omega, p_load, q]``)
and its parameter table is `ehopt.model.params.Params` (Table 1); this module states
them through the family interface: the motor shaft slides against the Coulomb torque
``Tc`` driven by ``Vm*p_load``, the load angle is ``theta/n`` read by the position
transducer ``Ks`` [V/rad], the motor speed by the tachogenerator ``Kt`` [V s/rad],
the controller is the paper's ``u = Ka*(Kp*(Ks*r - Ks*theta/n) - Kd*Kt*omega)``.
References are absolute load angles (origin 0); the servo rests with no pressure.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import numpy as np

from ehopt.model.families.rotary_mpc import ROTARY_MPC
from ehopt.model.families.rotary_step import plant_step_expr
from ehopt.model.family import (
    Family,
    FrictionElement,
    Limits,
    OperatingPointSpec,
    Output,
    Quantity,
    Smoothing,
    state_output,
)
from ehopt.model.params import Params
from ehopt.model.servo import FORMS, STATE_SCALE, controller_voltage, servo_model

__all__ = ["ROTARY", "stall_voltage"]


def _build(smoothing: Smoothing | None, form: str):
    return servo_model(form, smoothing)


def _position(x, P):
    """Load angle theta/n [rad]."""
    if isinstance(P, Mapping):
        return x[0] / P["n"]
    return np.asarray(x)[..., 0] / P.n


def _sampled_law(p: Params, kp: float, kd: float, r: float, y: float, v: float) -> float:
    """``Ka*(kp*e1 + kd*e2)`` from the load-angle reading y [rad] and motor speed v [rad/s]."""
    e1 = p.Ks * r - p.Ks * y
    e2 = -p.Kt * v
    return p.Ka * (kp * e1 + kd * e2)


def _rest(params: Params, position: float) -> np.ndarray:
    """At rest at load angle ``position`` [rad]: no speed, no load pressure, no flow."""
    return np.array([position * params.n, 0.0, 0.0, 0.0])


def stall_voltage(params: Params) -> float:
    """Largest amplifier output |u| [V] at which the motor, at rest, stays stuck for good.

    At rest the valve flow ``Kx*Vx*sqrt(1 - p/Ps)`` feeds only the leakage
    ``Le*p``; the motor breaks away once ``Vm*|p| > Tc``. So it stays stuck
    while ``|Vx| <= Tc*Le / (Vm*|Kx|*sqrt(1 - Tc/(Vm*Ps)))``, plus the
    deadband ``beta`` between u and Vx.
    """
    p_break = params.Tc / params.Vm
    if p_break >= params.Ps:
        return math.inf  # the supply cannot move the motor at all
    vx = params.Tc * params.Le / (params.Vm * abs(params.Kx) * math.sqrt(1 - p_break / params.Ps))
    return params.beta + vx


def slew_speed(params: Params, direction: int) -> float:
    """Largest load speed [rad/s] at full valve flow: ``|Kx| u_max / (Vm n)`` (no leakage,
    no compressibility release, no assisting load), the same either way."""
    return abs(params.Kx) * params.u_max / (params.Vm * params.n)


def _limits(params: Params) -> Limits:
    return Limits(position=None, pressure=(-params.Ps, params.Ps), pressure_states=(2,))


_scale = STATE_SCALE["flow"]
ROTARY = Family(
    name="rotary",
    title="rotary servo: servovalve and axial-piston motor (seed paper, Table 1)",
    params_type=Params,
    states=(
        Quantity("theta", "rad", _scale[0], "motor shaft angle"),
        Quantity("omega", "rad/s", _scale[1], "motor speed"),
        Quantity("p_load", "Pa", _scale[2], "load pressure", "bar", 1e-5),
        Quantity("q", "m^3/s", _scale[3], "valve no-load flow", "L/min", 6e4),
    ),
    position=Output(Quantity("theta_load", "rad", 1.0, "load angle theta/n"), "Ks"),
    speed=Output(Quantity("omega", "rad/s", 100.0, "motor speed"), "Kt"),
    friction=FrictionElement(
        speed_state=1,
        position_state=0,
        drive_terms=((2, "Vm", 1.0),),
        coulomb="Tc",
        kind="torque",
        unit="N m",
    ),
    build=_build,
    position_of=_position,
    speed_of=state_output(1),  # motor speed omega [rad/s], what the tachogenerator reads
    controller=controller_voltage,
    reference_origin=lambda P: 0.0,
    rest_state=_rest,
    limits=_limits,
    default_smoothing=Smoothing(),
    forms=FORMS,
    sampled_law=_sampled_law,
    stall_voltage=stall_voltage,
    slew_speed=slew_speed,
    moving_part="motor",
    operating_points=lambda p: {
        "rest": OperatingPointSpec("at rest, no load pressure, valve at null", 0.0)
    },
    derived=lambda p: {
        "breakaway_voltage_V": (p.breakaway_voltage, "V", "breakaway valve voltage Tc*Le/(Vm*|Kx|)")
    },
    fixed_step=plant_step_expr,  # the batch scheme its committed results were computed with
    # its own limit (the committed time-optimal results): no generic OCP
    time_optimal=(
        "ehopt.limit.time_optimal:time_optimal_step",
        "ehopt.limit.time_optimal:time_optimal_arrival",
    ),
    mpc=ROTARY_MPC,  # the NMPC's trim, brake, estimated leakage and the rig's sensors
)
