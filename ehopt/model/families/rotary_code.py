"""What the exported C NMPC asks of the rotary servo (`ehopt.model.mpc_code.MPCCode`).

The seed's rig reads the load angle and the motor speed (`MPCSpec.sensors` ``(0, 1)``),
the NMPC estimates the load pressure, the valve flow and the leakage deviation ``d``,
and falls back to the paper's PD law on the load angle ``theta / n``. These are the
words, the law and the defaults its C exports have always been generated with (moved
here from `ehopt.model.mpc_code` unchanged, so that those exports stay byte-identical).
"""

from __future__ import annotations

from ehopt.model.mpc_code import MPCCode, MPCDefaults

__all__ = ["ROTARY_CODE", "ROTARY_DEFAULTS", "ROTARY_TEXT"]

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

# Ts 2 ms, N = 20, the PD fallback Kp = Kd = 3, the measured-output NMPC's tightening the
# rotary servo's `ehopt.mpc.measured_study.ROBUST` (tightening None), the deployable loop's
# sensors, the study results/mpc_compare
ROTARY_DEFAULTS = MPCDefaults(
    dt=2e-3,
    horizon=20,
    implementation="DEPLOYABLE",
    fallback_kp=3.0,
    fallback_kd=3.0,
    study="mpc_compare",
)

ROTARY_CODE = MPCCode(
    text=ROTARY_TEXT,
    fallback=(
        "    const double e1 = EHOPT_MPC_KS * ref0 - EHOPT_MPC_KS * x[0] / EHOPT_MPC_GEAR;",
        "    const double e2 = -EHOPT_MPC_KT * x[1];",
        "    const double u = EHOPT_MPC_KA * (EHOPT_MPC_KP * e1 + EHOPT_MPC_KD * e2);",
    ),
    fallback_doc="fallback: the paper's PD law u = Ka (Kp e1 + Kd e2), saturated",
    constants=(
        ("KA", "Ka", "[1]"),
        ("KS", "Ks", "[V/rad]"),
        ("KT", "Kt", "[V s/rad]"),
    ),
    position_constants=(("GEAR", "n", "gear ratio n [1]"),),
    to_load="{} / EHOPT_MPC_GEAR",
    from_load="{} * EHOPT_MPC_GEAR",
    state_doc="theta [rad], omega [rad/s], p_load [Pa], q [m^3/s]",
    state_list="theta, omega, p_load, q",
    sensors=(
        ("load angle theta_load [rad]", "angle", "rad"),
        ("motor speed omega [rad/s]", "speed", "rad/s"),
    ),
    sensors_remark="; no load-pressure sensor",
    sensors_words="load angle and motor speed",
    estimates=(
        "the load pressure, the valve flow and the leakage deviation d (the model's leakage "
        "Le (1 + d))"
    ),
    sensor_note=(
        "No load-pressure sensor: ehopt's Python estimator takes one as an optional third "
        "output [Pa], this C step reads y[2] = {angle, speed} only."
    ),
    position_symbol="theta_load",
    speed_symbol="omega_load",
    position_unit="rad",
    nominal="nominal leakage",
    deviation_words="the leakage deviation",
    example_step=1.0,
    example_words="a 1 rad step",
    clip_doc="leakage factor 1 + d used by the NMPC",
    readme_servo="the electro-hydraulic servo",
    readme_y="load angle [rad] and motor speed [rad/s]",
    filter_restart=False,
    defaults=ROTARY_DEFAULTS,
)
