"""What the exported C NMPC (`ehopt.export.mpc`) asks of a servo family beyond its model.

The generated CasADi functions (model step, preview, linearisation, condensing,
filter) come from the family's expressions; the hand-written driver and the
documented header around them need a few things more, which a family declares as an
`MPCCode` (`ehopt.model.family.MPCSpec.code`):

- the PD fallback law as C99 statements (the family's `Family.controller` written
  out, with the constants it reads and their units), and the map of the position
  state to the load position as a C expression (rotary: ``theta / n``);
- how the header, the README and the example speak of the servo: its states, its
  sensors (in the order of `MPCSpec.sensors`, with units), what the estimator
  estimates, the references (absolute or relative, in which unit) and the example's step.

The defaults are the rotary servo's: the words and the law its C exports have always
been generated with (so that those stay byte-identical); another family declares its
own (the cylinder's: `ehopt.model.families.cylinder_code`). Placeholders ``@NAME@``
of ``text`` entries are the template tokens of ``ehopt/export/c/*.in``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

__all__ = ["ROTARY_TEXT", "TEXT_KEYS", "MPCCode", "MPCDefaults"]


@dataclass(frozen=True)
class MPCDefaults:
    """The export's NMPC settings when no study is given (``ehopt export mpc`` without
    ``--study``; `ehopt.export.mpc_settings.default_settings`); defaults: the rotary servo's.

    Attributes
    ----------
    dt, horizon : sample time Ts [s] and horizon N [intervals]
    tightening : ``(OCPConfig field, value)`` of the measured-output NMPC's tightened bound
        (None: the rotary servo's `ehopt.mpc.measured_study.ROBUST`)
    ocp : further ``(OCPConfig field, value)`` of both NMPCs (e.g. ``terminal_scale``)
    weights : ``(Weights field, value)`` changes of the cost weights
    implementation : name of the loop in `ehopt.model.implementation` whose converters and
        noise the estimator assumes (at Ts, the compensated delay)
    estimator : ``(EstimatorConfig field, value)`` changes (its process noise per state)
    qp_violation_tol : relative primal violation accepted from the QP (`MPCConfig`)
    qp_solver : the Python twin's dense QP solver (`MPCConfig`; the C step has its own)
    fallback_kp, fallback_kd : the PD fallback's gains [1]
    study : the ``results/<study>`` folder of the family's ``mpc_compare`` study
    """

    dt: float = 2e-3
    horizon: int = 20
    tightening: tuple[tuple[str, Any], ...] | None = None
    ocp: tuple[tuple[str, Any], ...] = ()
    weights: tuple[tuple[str, float], ...] = ()
    implementation: str = "DEPLOYABLE"
    estimator: tuple[tuple[str, Any], ...] = ()
    qp_violation_tol: float = 1e-6
    qp_solver: str = "qpoases"
    fallback_kp: float = 3.0
    fallback_kd: float = 3.0
    study: str = "mpc_compare"

    def __post_init__(self) -> None:
        if not (self.dt > 0 and self.horizon >= 2):
            raise ValueError(f"MPCDefaults: dt = {self.dt} s must be > 0, horizon = "
                             f"{self.horizon} >= 2")  # fmt: skip


# the header's, driver's and example's words of the rotary servo (template token -> text)
ROTARY_TEXT: tuple[tuple[str, str], ...] = (
    ("SERVO", "the electro-hydraulic rotary servo"),
    ("MODEL", "the smooth servo model (flow form, scaled states)"),
    (
        "UNITS_NOTE",
        " * Units: SI. State x = [theta, omega, p_load, q]: motor shaft angle [rad], motor speed\n"
        " * [rad/s], load pressure [Pa], valve no-load flow [m^3/s]. References and theta_load =\n"
        " * theta / n (n = @GEAR@) in [rad]. Output u: amplifier voltage [V] (before the\n"
        " * amplifier's own saturation; always within +-u_max here).",
    ),
    (
        "REFERENCES_NOTE",
        " * References: ref[j] = theta_load_ref(t_k + j*Ts), j = 0..N. A change of more than\n"
        " * omega_max*Ts between two samples (omega_max = |Kx| u_max / (Vm n), the load's no-load\n"
        " * speed) is a step: from it on, while the reference is held, the no-overshoot bound\n"
        " * keeps theta_load on the near side of it (also for the step a new set point makes\n"
        " * relative to the load angle at the first call after init). Otherwise the rate is taken\n"
        " * from differences of the samples and fed forward.",
    ),
    (
        "STEP_ARGS_NOTE",
        "/* x: measured state theta [rad], omega [rad/s], p_load [Pa], q [m^3/s] (SI, flow form);\n"
        "   ref: N+1 load-angle references over the horizon [rad], ref[0] at the current sample;",
    ),
    (
        "MEASURED_NOTE",
        "/* the same iteration on the rig's sensors: an extended Kalman filter estimates the state "
        "and\n"
        "   the leakage deviation d (the model's leakage Le (1 + d)) from the measured outputs, "
        "the\n"
        "   iteration runs from the estimate, and the filter predicts one sample ahead with the "
        "command\n"
        "   the valve holds over it (this export's delay: @DELAY@ sample(s)). Estimator state is "
        "kept\n"
        "   inside; ehopt_mpc_init resets it (the first call starts it from its y, at rest).\n"
        "   y: measured load angle theta_load [rad] and motor speed omega [rad/s] at t_k;\n"
        "   ref, u and the return codes as ehopt_mpc_step (EHOPT_MPC_ERR_NONFINITE also for y). */",
    ),
    (
        "ESTIMATE_DECL",
        "void ehopt_mpc_estimate(double xhat[5]);  /* last corrected estimate: theta [rad], "
        "omega [rad/s],\n"
        "                                             p_load [Pa], q [m^3/s], leakage deviation "
        "d [1] */",
    ),
    (
        "C_DRIVER_NOTE",
        " * corrects its estimate of the state and of the leakage deviation d with the measured\n"
        " * load angle and motor speed, the iteration runs from the estimate with the model's\n"
        " * leakage Le (1 + d), and the filter predicts one sample ahead (ehopt_mpc_ekf_predict)",
    ),
    ("C_START_NOTE", "first sample: angle and speed as read, p = q = d = 0"),
    ("DEVIATION_NOUN", "leakage deviation"),
    (
        "EXAMPLE_NOTE",
        "/* example: the exported NMPC on a 1 rad step, closed loop on its own prediction model.\n"
        " *\n"
        " * A stand-in for the real servo (the exact plant, with stick/slip friction, lives in\n"
        " * ehopt's Python simulator): each sample the controller reads the model's outputs (a\n"
        " * measured-output export: load angle and motor speed, ehopt_mpc_step_measured) or its\n"
        " * whole state (a full-state export: ehopt_mpc_step), and the model integrates one\n"
        " * sample under the command (ehopt_mpc_phi, scaled states).\n"
        " * Prints the load angle and the command every 10 samples.\n"
        " */",
    ),
    ("EXAMPLE_REF_NOTE", "step of the load angle to 1 rad at t = 0"),
    ("EXAMPLE_Y_NOTE", "load angle [rad], motor speed"),
    ("EXAMPLE_COLUMNS", "# t [s]  theta_load [rad]  u [V]  status"),
    ("EXAMPLE_FINAL", "# final theta_load %.6f rad"),
)
TEXT_KEYS = tuple(key for key, _ in ROTARY_TEXT)


@dataclass(frozen=True)
class MPCCode:
    """What the C NMPC export needs of a family (see the module docstring); rotary defaults.

    Attributes
    ----------
    text : ``(token, text)`` for every key of `TEXT_KEYS`: comment paragraphs (already
        laid out as comment lines), names and notes of the templates
    fallback : C99 statements computing ``const double u`` [V] before saturation from the
        state ``x[]`` [SI] and the absolute position reference ``ref0``, with the macros
        ``EHOPT_MPC_KP``, ``EHOPT_MPC_KD`` and those of ``constants``
    fallback_doc : the config header's comment on the fallback law
    constants : ``(macro, parameter, comment)`` written as ``EHOPT_MPC_<macro>``: the fallback
        law's constants, in the config header's order
    position_constants : the same for the constants of ``to_load`` (after the input bound)
    to_load : C format of the load position from the position state's value ``{}`` [SI]
    from_load : the inverse, from a load position ``{}``
    state_doc : the states with units, as the scale comment lists them
    state_list : the state names, as the notes list them
    sensors : ``(description with unit, short name, unit)`` of each sensor, in the order
        of `MPCSpec.sensors` (the measurement vector ``y``)
    sensors_remark : appended to the header's "Sensors:" line of a measured-output export
    sensors_words : the sensors in a few words (the notes)
    estimates : what the estimator estimates besides the measured states (the header)
    sensor_note : a sentence on sensors the C step does not read ("" if none)
    position_symbol, speed_symbol, position_unit : the load position's and speed's
        symbols and the position's unit in the notes
    nominal : what ``ehopt_mpc_step``'s nominal model assumes of the estimated parameter
    deviation_words : the estimated deviation in a few words (README)
    example_step : the example's step [load position unit], relative to the reference origin
    example_words : the example's step in words (README)
    clip_doc : the config header's comment on the clip range of ``1 + d``
    readme_servo, readme_y : the README's servo and its measurement vector in words
    filter_restart : the C step restarts a diverged filter (a non-finite estimate) from
        the measurement, as `ehopt.mpc.measured.MeasuredNMPC` does (False: the rotary
        servo's C step, as its exports have been generated, has no such branch)
    defaults : the export's settings without a study (`MPCDefaults`)
    """

    text: tuple[tuple[str, str], ...] = ROTARY_TEXT
    fallback: tuple[str, ...] = (
        "    const double e1 = EHOPT_MPC_KS * ref0 - EHOPT_MPC_KS * x[0] / EHOPT_MPC_GEAR;",
        "    const double e2 = -EHOPT_MPC_KT * x[1];",
        "    const double u = EHOPT_MPC_KA * (EHOPT_MPC_KP * e1 + EHOPT_MPC_KD * e2);",
    )
    fallback_doc: str = "fallback: the paper's PD law u = Ka (Kp e1 + Kd e2), saturated"
    constants: tuple[tuple[str, str, str], ...] = (
        ("KA", "Ka", "[1]"),
        ("KS", "Ks", "[V/rad]"),
        ("KT", "Kt", "[V s/rad]"),
    )
    position_constants: tuple[tuple[str, str, str], ...] = (("GEAR", "n", "gear ratio n [1]"),)
    to_load: str = "{} / EHOPT_MPC_GEAR"
    from_load: str = "{} * EHOPT_MPC_GEAR"
    state_doc: str = "theta [rad], omega [rad/s], p_load [Pa], q [m^3/s]"
    state_list: str = "theta, omega, p_load, q"
    sensors: tuple[tuple[str, str, str], ...] = (
        ("load angle theta_load [rad]", "angle", "rad"),
        ("motor speed omega [rad/s]", "speed", "rad/s"),
    )
    sensors_remark: str = "; no load-pressure sensor"
    sensors_words: str = "load angle and motor speed"
    estimates: str = (
        "the load pressure, the valve flow and the leakage deviation d (the model's leakage "
        "Le (1 + d))"
    )
    sensor_note: str = (
        "No load-pressure sensor: ehopt's Python estimator takes one as an optional third "
        "output [Pa], this C step reads y[2] = {angle, speed} only."
    )
    position_symbol: str = "theta_load"
    speed_symbol: str = "omega_load"
    position_unit: str = "rad"
    nominal: str = "nominal leakage"
    deviation_words: str = "the leakage deviation"
    example_step: float = 1.0
    example_words: str = "a 1 rad step"
    clip_doc: str = "leakage factor 1 + d used by the NMPC"
    readme_servo: str = "the electro-hydraulic servo"
    readme_y: str = "load angle [rad] and motor speed [rad/s]"
    filter_restart: bool = False
    defaults: MPCDefaults = field(default_factory=MPCDefaults)

    def __post_init__(self) -> None:
        keys = [key for key, _ in self.text]
        missing = [key for key in TEXT_KEYS if key not in keys]
        if missing or len(set(keys)) != len(keys):
            raise ValueError(
                f"MPCCode.text: needs each of {', '.join(TEXT_KEYS)} once (missing: "
                f"{', '.join(missing) or 'none'})"
            )
        for name in ("to_load", "from_load"):
            if getattr(self, name).count("{}") != 1:
                raise ValueError(f"MPCCode.{name} = {getattr(self, name)!r}: one '{{}}' needed")
        if not self.fallback or not any("const double u =" in s for s in self.fallback):
            raise ValueError("MPCCode.fallback: the statements must define 'const double u'")

    def words(self) -> dict[str, str]:
        """``text`` as a dict (token -> text)."""
        return dict(self.text)
