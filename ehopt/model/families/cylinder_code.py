"""What the exported C NMPC asks of the cylinder family (`ehopt.model.mpc_code.MPCCode`).

The cylinder's NMPC reads the piston position and the two chamber pressures
(`MPCSpec.sensors` ``(0, 2, 3)``: ``y = {x [m], p_A [Pa], p_B [Pa]}``, no velocity
sensor), estimates the velocity, the spool position and the deviation ``d`` of the
external force (``F_ext + 1 kN d``), and falls back to the cylinder's PD law
``u = Ka (Kp Ks (x_ref - x) - Kd Kt v)`` on the estimated state. Its references are
absolute piston positions [m] (0 at the retracted end; a study's steps are relative to
``x0``, the caller adds it). These are the words and the law of its C export.
"""

from __future__ import annotations

from ehopt.model.mpc_code import MPCCode, MPCDefaults

__all__ = ["CYLINDER_CODE"]

_TEXT = (
    ("SERVO", "the valve-controlled differential cylinder"),
    ("MODEL", "the smooth cylinder model (scaled states)"),
    (
        "UNITS_NOTE",
        " * Units: SI. State x = [x, v, p_A, p_B, s]: piston position [m] (0 at the retracted\n"
        " * end), piston velocity [m/s] (+ extends), cap-side and rod-side chamber pressures\n"
        " * [Pa] (absolute), normalised spool position [1]. References in [m], absolute piston\n"
        " * positions (not relative to the initial position x0). Output u: amplifier voltage\n"
        " * [V] (before the amplifier's own saturation; always within +-u_max here; positive u\n"
        " * extends).",
    ),
    (
        "REFERENCES_NOTE",
        " * References: ref[j] = x_ref(t_k + j*Ts) [m], absolute, j = 0..N. A change of\n"
        " * more than v_max*Ts between two samples (v_max = Cv (1 - beta/u_max) sqrt(Ps) /\n"
        " * A_B, a bound of the piston speed at full drive) is a step: from it on, while the\n"
        " * reference is held, the no-overshoot bound keeps x on the near side of it (also for\n"
        " * the step a new set point makes relative to the piston position at the first call\n"
        " * after init). Otherwise the rate is taken from differences of the samples and fed\n"
        " * forward.",
    ),
    (
        "STEP_ARGS_NOTE",
        "/* x: measured state x [m], v [m/s], p_A [Pa], p_B [Pa], s [1] (SI);\n"
        "   ref: N+1 absolute piston-position references over the horizon [m], ref[0] at the\n"
        "   current sample;",
    ),
    (
        "MEASURED_NOTE",
        "/* the same iteration on the cylinder's sensors: an extended Kalman filter estimates the\n"
        "   state and the external-force deviation d (the model's external force F_ext + 1 kN d)\n"
        "   from the measured outputs, the iteration runs from the estimate, and the filter\n"
        "   predicts one sample ahead with the command the valve holds over it (this export's\n"
        "   delay: @DELAY@ sample(s)). Estimator state is kept inside; ehopt_mpc_init resets it\n"
        "   (the first call starts it from its y, at rest: v = s = d = 0).\n"
        "   y: y[0] = piston position x [m], y[1] = cap-side pressure p_A [Pa] and y[2] =\n"
        "   rod-side pressure p_B [Pa] (absolute), read at t_k (no velocity sensor);\n"
        "   ref, u and the return codes as ehopt_mpc_step (EHOPT_MPC_ERR_NONFINITE also for y). */",
    ),
    (
        "ESTIMATE_DECL",
        "void ehopt_mpc_estimate(double xhat[6]);  /* last corrected estimate: x [m], v [m/s],\n"
        "                                             p_A [Pa], p_B [Pa], s [1], external-force\n"
        "                                             deviation d [1] (F_ext + 1 kN d) */",
    ),
    (
        "C_DRIVER_NOTE",
        " * corrects its estimate of the state and of the external-force deviation d with the\n"
        " * measured piston position and chamber pressures, the iteration runs from the estimate\n"
        " * with the model's external force F_ext + 1 kN d, and the filter predicts one sample\n"
        " * ahead (ehopt_mpc_ekf_predict; the correction after a sample at the input bound keeps\n"
        " * d: MPCSpec.hold_saturated)",
    ),
    ("C_START_NOTE", "first sample: position and pressures as read, v = s = d = 0"),
    ("DEVIATION_NOUN", "external-force deviation"),
    (
        "EXAMPLE_NOTE",
        "/* example: the exported NMPC on a 50 mm extension step from x0, closed loop on its own\n"
        " * prediction model.\n"
        " *\n"
        " * A stand-in for the real cylinder (the exact plant, with stick/slip friction, lives in\n"
        " * ehopt's Python simulator): each sample the controller reads the model's outputs (a\n"
        " * measured-output export: piston position and chamber pressures,\n"
        " * ehopt_mpc_step_measured) or its whole state (a full-state export: ehopt_mpc_step),\n"
        " * and the model integrates one sample under the command (ehopt_mpc_phi, scaled states).\n"
        " * Prints the piston position and the command every 10 samples.\n"
        " */",
    ),
    ("EXAMPLE_REF_NOTE", "step of the piston to x0 + 50 mm at t = 0 (absolute [m])"),
    ("EXAMPLE_Y_NOTE", "piston position [m], chamber pressures p_A, p_B [Pa]"),
    ("EXAMPLE_COLUMNS", "# t [s]  x [m]  u [V]  status"),
    ("EXAMPLE_FINAL", "# final x %.6f m"),
)

# without a study: the settings of studies/mpc_compare_cylinder.toml (ehopt.mpc.family_study):
# Ts 1 ms (the deployable loop's 1 kHz), N = 20 (20 ms, past the ~5 ms full-drive stop),
# position weight 2e5 / m^2, inputs 1e-2 / V^2, terminal cost 10 stage weights (the LQR
# cost-to-go at null is ill-conditioned), the rows and slack in mm, a 15 ms brake tail;
# the tightening: leads 3 ms, the tail braking with m x1.3, Fc x0.7, Kh x0.7; the
# deployable loop's converters with the pressure transducers; the PD fallback the
# deployable design of results/tune_pd_cylinder (Kp 36.45, Kd 0, rounded). Speed weight
# 0.5 and a QP violation tolerance of 1e-2: the study's (see its comments); a test keeps
# these defaults equal to studies/mpc_compare_cylinder.toml
DEFAULTS = MPCDefaults(
    dt=1e-3,
    horizon=20,
    tightening=(
        ("lead_time", 0.003),
        ("tail_lead_time", 0.003),
        ("tail_model", (("m", 1.3), ("Fc", 0.7), ("Kh", 0.7))),
    ),
    ocp=(("terminal_scale", 10.0), ("bound_unit", 1e-3), ("tail_time", 0.015), ("tail_steps", 10)),
    weights=(("theta", 2e5), ("omega", 0.5), ("u", 1e-2), ("du", 1e-2), ("rho", 1e3)),
    implementation="CYLINDER_DEPLOYABLE",
    estimator=(
        ("process_sigma", (1e-5, 5e-3, 0.05, 0.05, 0.02, 1e-3)),
        ("initial_sigma", (1e-3, 0.01, 0.5, 0.5, 0.05, 0.05)),
        ("leak_range", (0.01, 1.99)),
    ),
    qp_violation_tol=1e-2,
    qp_solver="daqp",
    fallback_kp=36.45,
    fallback_kd=0.0,
    study="mpc_compare_cylinder",
)

CYLINDER_CODE = MPCCode(
    text=_TEXT,
    fallback=(
        "    const double u = EHOPT_MPC_KA * (EHOPT_MPC_KP * EHOPT_MPC_KS * (ref0 - x[0]) -"
        " EHOPT_MPC_KD * EHOPT_MPC_KT * x[1]);",
    ),
    fallback_doc="fallback: the cylinder's PD law u = Ka (Kp Ks (x_ref - x) - Kd Kt v), saturated",
    constants=(("KA", "Ka", "[1]"), ("KS", "Ks", "[V/m]"), ("KT", "Kt", "[V s/m]")),
    position_constants=(),
    to_load="{}",
    from_load="{}",
    state_doc="x [m], v [m/s], p_A [Pa], p_B [Pa], s [1]",
    state_list="x, v, p_A, p_B, s",
    sensors=(
        ("piston position x [m]", "position", "m"),
        ("cap-side pressure p_A [Pa]", "p_A", "Pa"),
        ("rod-side pressure p_B [Pa]", "p_B", "Pa"),
    ),
    sensors_remark="; absolute pressures, no velocity sensor",
    sensors_words="piston position and chamber pressures",
    estimates=(
        "the piston velocity, the spool position and the external-force deviation d (the "
        "model's external force F_ext + 1 kN d, which absorbs a mass, friction or load error "
        "as the force it acts as)"
    ),
    sensor_note="",
    position_symbol="x",
    speed_symbol="v",
    position_unit="m",
    nominal="nominal external force",
    deviation_words="the external-force deviation",
    example_step=0.05,
    example_words="a 50 mm extension step from x0",
    clip_doc="factor 1 + d clipped as the Python estimator clips it (F_ext + 1 kN d)",
    readme_servo="the valve-controlled differential cylinder",
    readme_y="piston position x [m], cap-side and rod-side pressures p_A, p_B [Pa] (absolute)",
    filter_restart=True,
    defaults=DEFAULTS,
)
