"""The texts of the C NMPC folder (`ehopt.export.mpc`): header, config headers, driver, README.

Method: the templates ``ehopt/export/c/{ehopt_mpc.h,ehopt_mpc.c,example.c}.in`` hold
``@TOKEN@`` placeholders and ``@IF_MEASURED@``/``@IF_FULL_STATE@`` blocks. Three kinds
of tokens are filled:

- the family's words (`ehopt.model.mpc_code.MPCCode.text`: comment paragraphs, names);
- code generated from the family's data: the state and measurement counts, the
  position map (`MPCCode.to_load`), the estimator's start from the first measurement
  (the rest state at the measured position, the sensors' states as read:
  `ehopt.mpc.estimator.initial_estimate` in C), the finite-value check of ``y``, the
  fallback law (`MPCCode.fallback`) and the example's start and step;
- this export's numbers (horizon, Ts, delay, input bound, settings' source).

A token left over after filling is an error (a family's words incomplete), never
written. The rotary servo's words are `MPCCode`'s defaults, so its folder is what it
has always been (plus ``ehopt_mpc_outputs``).
"""

from __future__ import annotations

import datetime as dt
import re
import textwrap
from importlib import resources

from ehopt.export.mpc_settings import nmpc_name
from ehopt.model.family import Family, MPCSpec
from ehopt.model.mpc_code import MPCCode, family_code
from ehopt.model.paramset import ParamSet
from ehopt.model.presets import family_of
from ehopt.mpc.controller import MPCConfig
from ehopt.mpc.estimator import EstimatorConfig, hold_threshold

__all__ = [
    "code_of",
    "config_header",
    "header",
    "readme",
    "render_template",
]

_TOKEN = re.compile(r"@[A-Z][A-Z0-9_]*@")
QP_MAX_ITER = 200


def code_of(params: ParamSet) -> tuple[Family, MPCSpec, MPCCode]:
    """The family of ``params``, its `MPCSpec` and its `MPCCode`; ValueError naming the
    field when the family has no NMPC or its words do not describe its sensors."""
    family = family_of(params)
    code = family_code(family)  # ValueError naming the field when there is none
    spec = family.mpc
    if len(code.sensors) != len(spec.sensors):
        raise ValueError(
            f"MPCSpec.code.sensors of the {family.name} family describes {len(code.sensors)} "
            f"sensors, MPCSpec.sensors reads {len(spec.sensors)}: declare its MPCCode"
        )
    return family, spec, code


def _num(x: float) -> str:
    return repr(float(x))


def _ms(seconds: float) -> str:
    return f"{1e3 * seconds:g} ms"


def _and(items: list[str]) -> str:
    return items[0] if len(items) == 1 else ", ".join(items[:-1]) + " and " + items[-1]


def comment_wrap(text: str, width: int = 92, indent: int = 0) -> str:
    """``text`` as comment lines `` * ...`` of at most ``width`` characters, for a template
    place after `` * `` and ``indent`` more characters (the continuation lines' indent)."""
    pad = " " * indent
    lines = textwrap.wrap(
        text, width - 3, initial_indent=pad, subsequent_indent=pad, break_on_hyphens=False
    )
    return "\n * ".join([lines[0][indent:], *lines[1:]])


def select(text: str, measured: bool) -> str:
    """Keep the template's ``@IF_MEASURED@`` or ``@IF_FULL_STATE@`` blocks, drop the other."""
    keep, drop = ("MEASURED", "FULL_STATE") if measured else ("FULL_STATE", "MEASURED")
    text = re.sub(rf"@IF_{drop}@\n.*?@END_{drop}@\n", "", text, flags=re.S)
    return text.replace(f"@IF_{keep}@\n", "").replace(f"@END_{keep}@\n", "")


def _fill(name: str, text: str, values: dict[str, str]) -> str:
    for key, value in values.items():
        text = text.replace(f"@{key}@", value)
    left = sorted(set(_TOKEN.findall(text)))
    if left:
        raise ValueError(f"{name}: template tokens {', '.join(left)} have no value")
    return text


def _template(name: str) -> str:
    return resources.files("ehopt.export").joinpath("c", f"{name}.in").read_text()


def _position_values(params: ParamSet, code: MPCCode) -> dict[str, str]:
    return {m: f"{getattr(params, p):g}" for m, p, _ in code.position_constants}


def _start_lines(params: ParamSet, family: Family, spec: MPCSpec, code: MPCCode) -> str:
    """C lines that start the estimate from the first ``y`` (`initial_estimate`): the rest
    state's entries other than the sensors' (constants: ValueError if one depends on the
    position), then each sensor's state as read."""
    ip = family.friction.position_state
    origin = float(family.reference_origin(params))
    scale = family.state_scale
    rest = [family.rest_state(params, origin + s) / scale for s in (0.0, code.example_step)]
    lines = []
    for i in range(family.n_states):
        if i == ip or i in spec.sensors:
            continue
        a, b = float(rest[0][i]), float(rest[1][i])
        if abs(a - b) > 1e-12 * max(1.0, abs(a)):
            raise ValueError(
                f"the {family.name} family's rest state {family.state_names[i]} depends on the "
                "position: the C estimator's start reads it as a constant"
            )
        if a != 0.0:
            lines.append(f"        xi[{i}] = {_num(a)};")
    for j, i in enumerate(spec.sensors):
        value = code.from_load.format(f"y[{j}]") if i == ip else f"y[{j}]"
        lines.append(f"        xi[{i}] = {value} / scale[{i}];")
    if hold_threshold(params) is not None:  # the first correction follows no held command
        lines.append("        ekf_hold = 0.0;")
    return "\n".join(lines)


def _hold_values(params: ParamSet) -> dict[str, str]:
    """Template values of the estimator's hold of ``d`` after a saturated sample
    (`MPCSpec.hold_saturated`, `ehopt.mpc.estimator.hold_threshold`): the flag, its use as
    the correction's fourth argument and its update after the prediction, with the same
    comparison as the Python filter; empty for a family without it (the rotary servo's
    driver as its exports have always been generated)."""
    threshold = hold_threshold(params)
    if threshold is None:
        return {"C_EKF_HOLD_DECL": "", "C_EKF_HOLD_ARG": "", "C_EKF_HOLD_SET": ""}
    return {
        "C_EKF_HOLD_DECL": (
            "/* 1: the command held over the last sample was saturated (|u| >= "
            f"{_num(threshold)} V):\n"
            "   this correction keeps the deviation d (its gain row is zero) */\n"
            "static double ekf_hold = 0.0;\n"
        ),
        "C_EKF_HOLD_ARG": "    cg_arg[3] = &ekf_hold;\n",
        "C_EKF_HOLD_SET": f"    ekf_hold = fabs(held) >= {_num(threshold)} ? 1.0 : 0.0;\n",
    }


def _restart_lines(params: ParamSet, family: Family, spec: MPCSpec, code: MPCCode) -> str:
    """With `MPCCode.filter_restart`: C lines after the correction that restart a diverged
    filter (a non-finite estimate) from this measurement, as `MeasuredNMPC` does."""
    if not code.filter_restart:
        return ""
    start = _start_lines(params, family, spec, code)
    return (
        "    int finite = 1;\n"
        "    for (int i = 0; i < NXI; ++i)\n"
        "        finite = finite && isfinite(xi[i]);\n"
        "    if (!finite) { /* a diverged filter restarts from this measurement */\n"
        "        memset(xi, 0, sizeof xi);\n"
        "        memset(Pxi, 0, sizeof Pxi);\n"
        f"{start}\n"
        "        for (int i = 0; i < NXI; ++i)\n"
        "            Pxi[i * (NXI + 1)] = ekf_p0[i];\n"
        "        memcpy(xi_in, xi, sizeof xi);\n"
        "        memcpy(P_in, Pxi, sizeof Pxi);\n"
        "        ehopt_mpc_ekf_correct(cg_arg, cg_res, cg_iw, cg_w, 0);\n"
        "    }\n"
    )


def render_template(
    name: str, params: ParamSet, config: MPCConfig, estimator: EstimatorConfig | None
) -> str:
    """``ehopt_mpc.c`` or ``example.c`` of this export from its template."""
    family, spec, code = code_of(params)
    ip = family.friction.position_state
    nx, ny = family.n_states, len(spec.sensors)
    origin = float(family.reference_origin(params))
    x0 = family.rest_state(params, origin)
    values = {
        **code.words(),
        "NX": str(nx),
        "NX2": str(nx * nx),
        "NXI": str(nx + 1),
        "NY": str(ny),
        "C_FALLBACK": "\n".join(code.fallback),
        "C_POSITION_OF_ZMEAS": code.to_load.format(f"zmeas[{ip}] * scale[{ip}]"),
        "C_Y_NONFINITE": " || ".join(f"!isfinite(y[{j}])" for j in range(ny)),
        "C_EKF_START": _start_lines(params, family, spec, code),
        "C_EKF_RESTART": _restart_lines(params, family, spec, code),
        **_hold_values(params),
        "EXAMPLE_X0": "{" + ", ".join(_num(v) for v in x0) + "}",
        "EXAMPLE_REF": _num(origin + code.example_step),
        "EXAMPLE_Y": "{"
        + ", ".join(code.to_load.format(f"x[{i}]") if i == ip else f"x[{i}]" for i in spec.sensors)
        + "}",
        "EXAMPLE_POSITION": code.to_load.format(f"x[{ip}]"),
        **_position_values(params, code),
    }
    return _fill(name, _template(name), values)


def config_header(params: ParamSet, config: MPCConfig, prob, fns, estimator) -> str:
    """``ehopt_mpc_config.h``: the constants of this export."""
    family, _, code = code_of(params)
    ocp, N = config.ocp, config.ocp.horizon
    sizes = {k: max(getattr(f, f"sz_{k}")() for f in fns) for k in ("arg", "res", "iw", "w")}
    ekf = []
    if estimator is not None:
        p0 = [float(v) ** 2 for v in estimator.initial_sigma]
        lo, hi = estimator.leak_range
        ekf = [
            "/* estimator (ehopt.mpc.estimator): initial covariance diagonal of xi = [z, d] */",
            "#define EHOPT_MPC_EKF_P0 {" + ", ".join(_num(v) for v in p0) + "}",
            f"#define EHOPT_MPC_LEAK_LO {_num(lo)}  /* {code.clip_doc} */",
            f"#define EHOPT_MPC_LEAK_HI {_num(hi)}",
        ]
    u_max = getattr(params, family.saturation)

    def define(macro: str, name: str, comment: str, value: float | None = None) -> str:
        v = getattr(params, name) if value is None else value
        return f"#define EHOPT_MPC_{macro} {_num(v)}  /* {comment} */"

    lines = [
        "/* ehopt_mpc_config.h: the constants of this export (generated by ehopt). */",
        "#ifndef EHOPT_MPC_CONFIG_H",
        "#define EHOPT_MPC_CONFIG_H",
        f"#define EHOPT_MPC_N {N}  /* horizon [intervals] */",
        f"#define EHOPT_MPC_NT {prob.n_tail}  /* brake-tail points */",
        f"#define EHOPT_MPC_TS {_num(ocp.dt)}  /* sample time [s] */",
        f"#define EHOPT_MPC_DELAY {config.delay_samples}  /* compensated delay [samples] */",
        f"#define EHOPT_MPC_U_MAX {_num(u_max)}  /* input bound [V] */",
        *(define(m, p, c) for m, p, c in code.position_constants),
        f"/* state scales: z = x / scale ({code.state_doc}) */",
        "#define EHOPT_MPC_SCALE {" + ", ".join(_num(s) for s in family.state_scale) + "}",
        f"/* {code.fallback_doc} */",
        *(define(m, p, c) for m, p, c in code.constants),
        define("KP", "", "[1]", config.fallback_kp),
        define("KD", "", "[1]", config.fallback_kd),
        f"#define EHOPT_MPC_QP_MAX_ITER {QP_MAX_ITER}",
        f"#define EHOPT_MPC_VIOL_TOL {_num(config.qp_violation_tol)}  /* QP point acceptance, "
        "relative */",
        *ekf,
        "/* CasADi work arrays: the largest of the generated functions */",
        *(f"#define EHOPT_MPC_SZ_{k.upper()} {v}" for k, v in sizes.items()),
        "#endif",
        "",
    ]
    return "\n".join(lines)


def _y_list(code: MPCCode) -> str:
    return _and([f"y[{j}] = {desc}" for j, (desc, _, _) in enumerate(code.sensors)])


def nmpc_note(params: ParamSet, config: MPCConfig, estimator: EstimatorConfig | None) -> str:
    """The header's paragraph on which NMPC this is, its sensors and its bound."""
    family, _, code = code_of(params)
    ocp, nx = config.ocp, family.n_states
    pos, speed = code.position_symbol, code.speed_symbol
    if estimator is None:
        text = (
            "This folder holds the FULL-STATE NMPC (mpc_compare's ideal reference): ehopt_mpc_step "
            f"needs the whole state x[{nx}] = {code.state_list} measured every sample, without "
            f"noise; its no-overshoot bound is the nominal one (lead {_ms(ocp.lead)}), not "
            "tightened for model mismatch or sensor noise. The measured-output step "
            "(ehopt_mpc_step_measured, with its estimator) is NOT in this folder: for the rig's "
            f"sensors ({code.sensors_words}) export the measured-output NMPC "
            "(`ehopt export mpc`, its default, or --nmpc measured)."
        )
    else:
        tail = ", ".join(f"{n} x{f:g}" for n, f in ocp.tail_model) or "the nominal model"
        pairs = zip(estimator.sigmas(), code.sensors, strict=True)
        noise = _and([f"{s:.3g} {unit} ({short})" for s, (_, short, unit) in pairs])
        text = (
            "This folder holds the MEASURED-OUTPUT NMPC, the one to run on the rig: call "
            "ehopt_mpc_step_measured once per sample with the sensors' readings at t_k, "
            f"{_y_list(code)} (nothing else is measured). An extended Kalman filter "
            f"(ehopt.mpc.estimator) estimates {code.estimates}; it assumes measurement noise "
            f"of rms {noise}, sensor noise and converter rounding together. "
            + (f"{code.sensor_note} " if code.sensor_note else "")
            + "The no-overshoot bound is tightened for model mismatch and noise: the horizon's "
            f"rows keep {pos} + {_ms(ocp.lead)} * {speed}, the brake tail's stopping "
            f"points {_ms(ocp.tail_lead_time)} * {speed} on the near side of the reference, "
            f"and the brake tail brakes with {tail}"
            + (f", back-off {ocp.backoff_rad:g} {code.position_unit}" if ocp.backoff_rad else "")
            + f". ehopt_mpc_step (the full state measured, {code.nominal}) is here too, with "
            "the same settings."
        )
    return comment_wrap(text)


def header(
    params: ParamSet, config: MPCConfig, provenance: str, estimator: EstimatorConfig | None
) -> str:
    """``ehopt_mpc.h``: the documented interface."""
    import ehopt

    family, spec, code = code_of(params)
    ocp, nx = config.ocp, family.n_states
    measured = estimator is not None
    descs = ", ".join(desc for desc, _, _ in code.sensors)
    values = {
        **code.words(),
        "VERSION": ehopt.__version__,
        "DATE": dt.date.today().isoformat() if provenance else "(cached build)",
        "PROVENANCE": comment_wrap(provenance or "a build for ehopt's own closed loops", indent=10),
        "NMPC": nmpc_name(estimator),
        "NMPC_NOTE": nmpc_note(params, config, estimator),
        "MEASURED": "1" if measured else "0",
        "SENSORS": comment_wrap(
            f"y[{len(spec.sensors)}] = {descs} (ehopt_mpc_step_measured){code.sensors_remark}"
            if measured
            else f"the full state x[{nx}] = {code.state_doc} "
            "(ehopt_mpc_step); no estimator in this folder",
            indent=10,
        ),
        "N": str(ocp.horizon),
        "TS": _num(ocp.dt),
        "TS_MS": f"{1e3 * ocp.dt:g}",
        "HORIZON_MS": f"{1e3 * ocp.dt * ocp.horizon:g}",
        "U_MAX": f"{getattr(params, family.saturation):g}",
        "DELAY": str(config.delay_samples),
        "TERMINAL": "LQR terminal cost"
        if ocp.terminal_scale is None
        else f"terminal cost {ocp.terminal_scale:g} x the stage weight",
        "NX": str(nx),
        "NY": str(len(spec.sensors)),
        **_position_values(params, code),
    }
    text = select(_template("ehopt_mpc.h"), measured)
    # the family's words first (they may hold the numbers' tokens), then the numbers
    text = _fill("ehopt_mpc.h", _fill_words(text, code), values)
    return text


def _fill_words(text: str, code: MPCCode) -> str:
    for key, value in code.text:
        text = text.replace(f"@{key}@", value)
    return text


def readme(
    params: ParamSet, config: MPCConfig, provenance: str, estimator: EstimatorConfig | None
) -> str:
    """``README.md`` of the folder."""
    family, spec, code = code_of(params)
    ocp = config.ocp
    state = code.state_doc
    if estimator is None:
        use = (
            "- The full-state NMPC: `ehopt_mpc_step(x, ref, &u)` needs the measured state "
            f"x = {state}. There is no "
            "`ehopt_mpc_step_measured` in this folder: export the measured-output NMPC "
            "(`ehopt export mpc`, the default) for the rig's sensors.\n"
        )
    else:
        use = (
            "- The measured-output NMPC, for the rig's sensors: "
            f"`ehopt_mpc_step_measured(y, ref, &u)` with y = measured {code.readme_y}: the "
            "generated extended Kalman filter (`ehopt_mpc_ekf_correct`, "
            f"`ehopt_mpc_ekf_predict`) estimates the state and {code.deviation_words}, the "
            "iteration runs from the estimate (`ehopt_mpc_estimate` reads it). "
            "`ehopt_mpc_step(x, ref, &u)` runs the same settings from a measured full state.\n"
        )
        use += f"- `ehopt_mpc_outputs()` returns the length of y ({len(spec.sensors)}).\n"
    return (
        "# ehopt_mpc: the servo NMPC as C\n\n"
        f"Nonlinear MPC of {code.readme_servo} ({nmpc_name(estimator)}), "
        f"N = {ocp.horizon}, Ts = {1e3 * ocp.dt:g} ms, compensated delay "
        f"{config.delay_samples} sample(s); settings: {provenance or 'generated by ehopt'}.\n\n"
        "- `make` builds `libehopt_mpc.so` and `example` (C99, gcc, libm only); "
        f"`./example` runs {code.example_words} on the prediction model.\n"
        "- Interface and units: `ehopt_mpc.h` (`ehopt_mpc_init`, then one step per sample "
        "with the measurements and N+1 references, `ehopt_mpc_free`).\n"
        f"{use}"
        "- `ehopt_mpc_gen.c` is CasADi-generated (model step, reference preview, "
        "linearisation, condensing), `ehopt_qp.c` the dense active-set QP solver, "
        "`ehopt_mpc.c` the driver; all memory is static.\n"
        "- Lower latency for the full-state step: `ehopt_mpc_prepare(ref)` before the sample, "
        "`ehopt_mpc_feedback(x, &u)` at it (same u as `ehopt_mpc_step`).\n"
        "- Timers: `make EXTRA_CFLAGS=-DEHOPT_MPC_TIMING`, then `ehopt_mpc_timing` "
        "(linearisation, condensing, QP of the last step).\n"
    )
