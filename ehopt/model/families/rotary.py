"""The rotary family: the seed paper's servovalve-driven axial-piston motor.

Its equations are `ehopt.model.families.rotary_servo` (flow form, states ``[theta,
omega, p_load, q]``) and its parameter table is `ehopt.model.families.rotary_params.Params`
(Table 1); this module states them through the family interface: the motor shaft slides
against the Coulomb torque ``Tc`` driven by ``Vm*p_load``, the load angle is ``theta/n``
read by the position transducer ``Ks`` [V/rad], the motor speed by the tachogenerator
``Kt`` [V s/rad], the controller is the paper's ``u = Ka*(Kp*(Ks*r - Ks*theta/n) - Kd*Kt*omega)``.
References are absolute load angles (origin 0); the servo rests with no pressure.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import casadi as ca
import numpy as np

from ehopt.model.families.rotary_mpc import ROTARY_MPC
from ehopt.model.families.rotary_params import Params
from ehopt.model.families.rotary_servo import (
    FORMS,
    STATE_SCALE,
    controller_voltage,
    eq8_to_flow,
    servo_model,
)
from ehopt.model.families.rotary_step import plant_step_expr
from ehopt.model.family import (
    CLaw,
    ExportText,
    Family,
    FrictionElement,
    IdentificationSpec,
    Limits,
    ModelText,
    OperatingPointSpec,
    Output,
    PageOverride,
    Quantity,
    Smoothing,
    state_output,
)

__all__ = ["MODEL_TEXT", "ROTARY", "stall_voltage"]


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


def _rest_expr(P, position):
    """`_rest` as a CasADi expression (``P`` the ``{name: SX}`` parameters)."""
    return ca.vertcat(P["n"] * position, 0, 0, 0)


# the paper's law as the exported C computes it (ehopt.export.pd, the sampled FMU)
C_LAW = CLaw(
    statements=(
        "e1 = {Ks} * {ref} - {Ks} * {pos};",
        "e2 = -{Kt} * {speed};",
        "u = {Ka} * ({kp} * e1 + {kd} * e2);",
    ),
    temporaries=("e1", "e2"),
    constants=("Ks", "Kt", "Ka"),
    shown=("e1 = {Ks}*{ref} - {Ks}*{pos}", "e2 = -{Kt}*{speed}", "u  = {Ka}*({kp}*e1 + {kd}*e2)"),
)

EXPORT_TEXT = ExportText(
    about=(
        "ehopt_pd: the paper's PD law with velocity feedback for the electro-hydraulic",
        "rotary servo (A. A. Aly, Velocity Feedback Control of a Mechatronics System).",
    ),
    units=(
        "Units: theta_load_ref, theta_load [rad] (load side, theta_load = theta_motor/n);",
        "omega [rad/s] (motor speed, as the tachogenerator measures it); return value u [V]",
        "(the amplifier voltage, Ka included, saturated at +-u_max).",
    ),
    formula="u = Ka*(Kp*e1 + Kd*e2)",
    plant=(
        "Electro-hydraulic rotary servo of Aly's paper (Moog servovalve, axial-piston motor, "
        "inertia, Coulomb friction with stiction), ehopt's exact model"
    ),
    position_noun="load angle",
    speed_noun="motor speed",
    rest="omega, p_load, q = 0",
    model_name="ehopt_servo",  # the FMUs' identifiers since before families
    state_notes=(("q", "valve no-load flow, lagged"),),
)

# the reports' model section and parameter table (ehopt.report.sections), as every
# rotary report has printed them since before families
MODEL_TEXT = ModelText(
    equations=(
        r"$V_x = \mathrm{db}_\beta(\mathrm{sat}_{u_{max}}(u)),\quad"
        r" u = K_a\,(K_p e_1 + K_d e_2),\quad e_1 = K_s\theta_{ref} - K_s\theta/n,"
        r"\quad e_2 = -K_t\,\omega$",
        r"$\tau\,\dot q + q = K_x V_x\qquad$ (valve lag, eq. 2)",
        r"$Q = q\;\mathrm{sgn}(1 - \mathrm{sgn}(q)\,p_L/P_s)\,"
        r"\sqrt{|1 - \mathrm{sgn}(q)\,p_L/P_s|}\qquad$ (flow law, eq. 1)",
        r"$\frac{V_c}{4K_h}\,\dot p_L = Q - V_m\,\omega - L_e\,p_L\qquad$ (continuity, eq. 4)",
        r"$J\,\dot\omega = V_m\,p_L - B\,\omega - T_f,\quad \dot\theta = \omega\qquad$ (eq. 5)",
        r"$T_f = T_c\,\mathrm{sgn}(\omega)$ if $\omega \neq 0$;"
        r"  stuck ($\dot\omega = 0$) while $|V_m\,p_L| \leq T_c$",
    ),
    caption="Closed-loop servo model, states [theta, omega, p_L, q]",
    notes=(
        "theta is the motor shaft angle; the load angle is theta/n.",
        "q is the valve no-load flow lagged by tau; the paper's eq. (8) form lags "
        "the loaded flow instead and drops the derivative of the sqrt factor.",
        "Table 1 has Kx < 0 and Ka < 0, so the pressure-drop factor uses the sign "
        "of the flow direction (the printed eq. (1) with sgn(Vx) would let flow "
        "grow against the load).",
        "Friction with stiction is simulated exactly by stick/slip events; smooth "
        "forms of every nonlinearity are used only inside optimisers.",
    ),
    params_caption=(
        "SI units; source: table1 = Table 1 of the paper, text = stated in the paper's "
        "text, assumption = not given by the paper, user = set for this run"
    ),
    assumptions_title="Assumptions the paper leaves open",
    speed_sensor="tachogenerator",
)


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

# Identification of the rotary servo (`ehopt.uq.identification`): the load angle and u are
# fitted. Narrow corners (saturation, deadband, flow sign, pressure root); for the Coulomb
# sign, erf(omega/w) with w = 2e-3 rad/s: the smooth model creeps while the exact one
# sticks, and at this width the load-angle mismatch after a stalled step is ~5e-5 rad rms
# (measured), a tenth of a 12-bit sensor's noise; the friction slope ~1.1 Tc/(w J) ~ 4e4
# 1/s is why the fit's integrator is implicit. Caps: no Coulomb torque beyond the largest
# motor torque Vm*Ps, no deadband beyond 0.9 u_max. Typical scales for parameters that
# may be 0; a generous box on the scaled states of the shooting nodes.
IDENTIFICATION = IdentificationSpec(
    measured=(),
    estimate=("Le", "Tc", "B"),
    known=("Ka", "Kt", "Ks", "n", "u_max"),
    smoothing=Smoothing(voltage=1e-3, flow=1e-7, pressure_ratio=1e-3, speed=2e-3),
    inertia="J",
    typical=(("beta", 0.01), ("Tc", 0.2), ("B", 3e-3), ("Le", 3e-11)),
    upper=lambda p: {"Tc": p.Vm * p.Ps, "beta": 0.9 * p.u_max},
    state_box=lambda p: np.array([1e3, 50.0, 3 * p.Ps / 1e6, 30.0]),
    substeps=8,
    # off: its committed identification results (results/identify) predate the check, and
    # its noise-free fits (intervals of a noise floor) would all be flagged by it
    integration_check=False,
)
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
    position=Output(
        Quantity("theta_load", "rad", 1.0, "load angle theta/n", symbol="θ_load"), "Ks"
    ),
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
    form_states=lambda form, x, params: eq8_to_flow(x, params),  # eq8 -> flow (its q)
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
    rest_state_expr=_rest_expr,
    c_law=C_LAW,
    export_text=EXPORT_TEXT,
    model_text=MODEL_TEXT,
    identification=IDENTIFICATION,
    fixed_step=plant_step_expr,  # the batch scheme its committed results were computed with
    # its own limit (the committed time-optimal results): no generic OCP
    time_optimal=(
        "ehopt.limit.time_optimal:time_optimal_step",
        "ehopt.limit.time_optimal:time_optimal_arrival",
    ),
    # its own linearisation (operating points as conditions, sine sweeps, scalings: the
    # committed results/linearize), not the generic study of named points
    linear_study="ehopt.linear.rotary.study:run",
    # the design page's overrides: the parameters users doubt most. u_max has no physical
    # bound in Params: 0.05 V barely opens the valve past the breakaway drive, 10 V is the
    # operational amplifier's output range; Tc stays below the largest motor torque Vm*Ps
    page_overrides=(
        PageOverride("Tc", slider=(0.0, 1.0), cap=lambda p: p.Vm * p.Ps),
        PageOverride("Le", slider=(1e-12, 1e-9), scale="log"),
        PageOverride("Kh", slider=(1e8, 3e9), scale="log"),
        PageOverride("B", slider=(0.0, 0.05)),
        PageOverride("u_max", bounds=(0.05, 10.0), slider=(0.1, 5.0)),
    ),
    mpc=ROTARY_MPC,  # the NMPC's trim, brake, estimated leakage and the rig's sensors
)
