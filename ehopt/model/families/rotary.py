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

from collections.abc import Mapping

import numpy as np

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

__all__ = ["ROTARY"]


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
    operating_points=lambda p: {
        "rest": OperatingPointSpec("at rest, no load pressure, valve at null", 0.0)
    },
    derived=lambda p: {
        "breakaway_voltage_V": (p.breakaway_voltage, "V", "breakaway valve voltage Tc*Le/(Vm*|Kx|)")
    },
    # the largest no-load flow |Kx| u_max over Vm, as a load speed [rad/s]
    speed_bound=lambda p, direction: abs(p.Kx) * p.u_max / (p.Vm * p.n),
    # its own limit (the committed time-optimal results): no generic OCP
    time_optimal=(
        "ehopt.limit.time_optimal:time_optimal_step",
        "ehopt.limit.time_optimal:time_optimal_arrival",
    ),
)
