"""The NMPC as standalone C: ``ehopt export mpc`` writes a folder that ``make`` builds.

Method: the real-time iteration of `ehopt.mpc.controller.NMPC` (solver "rti")
split into CasADi-generated pieces and a hand-written C driver:

- ``ehopt_mpc_gen.c`` (CasADi code generation, ``casadi_int = int``): the
  model's one-sample step ``ehopt_mpc_phi`` (shift, delay compensation), the
  reference preview ``ehopt_mpc_preview`` (`ehopt.mpc.preview`), the
  linearisation ``ehopt_mpc_lin`` and the condensing ``ehopt_mpc_condense``
  (`ehopt.mpc.ocp.RTIProblem.lin_fn` / ``condense_fn``: the very functions the
  Python RTI chains, the condensing expanded to scalar code up to
  `EXPAND_MAX_HORIZON`), so both solve the same QP;
- ``ehopt_qp.c``: a dense primal active-set QP solver with range-space linear
  algebra (qpOASES, the Python reference's solver, is C++ and not generated),
  started from ``du = 0`` and the smallest feasible slack, warm-started by the
  previous solution's working set shifted one sample (its minimiser, repaired by
  the constraints it violates, when feasible) or else by the bounds the shifted
  plan sits on;
- ``ehopt_mpc_sens`` (generated): the Jacobians of the QP's gradient, row
  bounds and state corrections with respect to the measured state, in which
  they are affine: the preparation/feedback split (``ehopt_mpc_prepare`` builds
  the QP at the predicted state before the measurement, ``ehopt_mpc_feedback``
  shifts it to the measurement and solves);
- ``ehopt_mpc_ekf_correct`` / ``ehopt_mpc_ekf_predict`` (generated, measured-output
  NMPC only): the extended Kalman filter of `ehopt.mpc.estimator` (the state and
  the leakage deviation from the measured load angle and motor speed), which
  ``ehopt_mpc_step_measured`` runs around the same real-time iteration;
- ``ehopt_mpc.c``: the driver (shift, fallback to the shifted plan, then the
  saturated PD law; the estimator's thin driver), static memory only;
  ``ehopt_mpc.h`` its documented interface; ``example.c`` a closed loop on the
  model; ``Makefile``, ``README``.

Which NMPC a folder holds (`ehopt.export.mpc_settings`): given an estimator, the
measured-output NMPC (``EHOPT_MPC_MEASURED 1``: ``ehopt_mpc_step_measured`` and,
with the same settings, ``ehopt_mpc_step``); without one, the full-state NMPC
(``EHOPT_MPC_MEASURED 0``: ``ehopt_mpc_step`` only; the estimator's functions are
neither generated nor compiled). The header says which, the delay it
compensates, the sensors it expects and where the settings come from.

The soft no-overshoot formulation only (``constraints="soft"``): its QP
always has the feasible start above. Horizons up to `MAX_HORIZON`: the dense
QP's cost grows as N^3.
"""

from __future__ import annotations

import datetime as dt
import hashlib
import os
import re
import shutil
import subprocess
import textwrap
import time
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import casadi as ca

from ehopt.export.mpc_settings import (
    config_from_study,
    default_estimator,
    measured_from_study,
    nmpc_name,
)
from ehopt.io import output_folder
from ehopt.model.params import Params
from ehopt.mpc.controller import MPCConfig
from ehopt.mpc.estimator import EstimatorConfig, ekf_functions
from ehopt.mpc.ocp import RTIProblem
from ehopt.mpc.prediction import SCALE
from ehopt.mpc.preview import preview_function

__all__ = [
    "MAX_HORIZON",
    "ExportError",
    "MPCExport",
    "build",
    "c_compiler",
    "check_config",
    "check_out_dir",
    "config_from_study",
    "default_estimator",
    "export_mpc",
    "measured_from_study",
    "nmpc_name",
    "source_digest",
    "write_sources",
]

MAX_HORIZON = 100
EXPAND_MAX_HORIZON = 30
STATIC_FILES = ("ehopt_mpc.c", "ehopt_qp.c", "ehopt_qp.h", "example.c", "Makefile")
QP_MAX_ITER = 200
VIOLATION_TOL = 1e-6  # as `RTIProblem.iterate`'s acceptance test


class ExportError(RuntimeError):
    """The export cannot be written or built; the message says why."""


@dataclass(frozen=True)
class MPCExport:
    """A written (and possibly built) C folder.

    Attributes
    ----------
    folder : the output folder
    files : the files written (names)
    horizon, dt, delay_samples : N, Ts [s], compensated delay [samples]
    nmpc : ``"measured-output"`` (``ehopt_mpc_step_measured`` and ``ehopt_mpc_step``) or
        ``"full-state"`` (``ehopt_mpc_step`` only)
    library : the built ``libehopt_mpc.so`` (None if not built)
    success : written (and built, if asked)
    message : what happened
    stats : ``generate_s``, ``build_s`` wall times [s]
    """

    folder: Path
    files: tuple[str, ...]
    horizon: int
    dt: float
    delay_samples: int
    nmpc: str
    library: Path | None
    success: bool
    message: str
    stats: dict


def c_compiler() -> str | None:
    """Path of the C compiler the Makefile uses (gcc) and make, or None if either is missing."""
    cc, make = shutil.which("gcc"), shutil.which("make")
    return cc if cc and make else None


def check_config(config: MPCConfig) -> None:
    """Raise ValueError naming the option if the C step cannot implement ``config``."""
    ocp = config.ocp
    if not 2 <= ocp.horizon <= MAX_HORIZON:
        raise ValueError(
            f"horizon = {ocp.horizon} must lie in 2..{MAX_HORIZON} for the C export "
            "(the dense condensed QP's cost grows as N^3)"
        )
    if ocp.constraints != "soft":
        raise ValueError(
            f"constraints = {ocp.constraints!r}: the C step implements the soft no-overshoot "
            "bound only (its QP always has a feasible start)"
        )


def _functions(
    params: Params, config: MPCConfig, estimator: EstimatorConfig | None
) -> tuple[RTIProblem, list[ca.Function]]:
    prob = RTIProblem(params, config.ocp, jit=False)
    z, u, d = ca.SX.sym("z", 4), ca.SX.sym("u"), ca.SX.sym("dist")
    phi = ca.Function(
        "ehopt_mpc_phi",
        [z, u, d],
        [ca.densify(prob.phi_d(z, u, d))],
        ["z", "u", "dist"],
        ["z_next"],
    )
    ekf: list[ca.Function] = []
    if estimator is not None:
        if estimator.n_outputs != 2:
            raise ValueError(
                "estimator: the C step reads y[2] (load angle, motor speed); a load-pressure "
                "sensor (pressure_sigma_pa) is Python-only"
            )
        ekf = list(ekf_functions(params, config.ocp, estimator))
    preview = preview_function(params, config.ocp.dt, config.ocp.horizon, leak_input=True)
    # scalar (SX) condensing skips the structural zeros of the condensed matrices: 12 us
    # instead of 56 us per step at N = 20; its code grows as N^3, so long horizons keep
    # the matrix (MX) form
    expand = config.ocp.horizon <= EXPAND_MAX_HORIZON
    condense = prob.condense_fn.expand() if expand else prob.condense_fn
    # the preparation/feedback split: g, uba and c are affine in the measured state
    ins = condense.sx_in() if expand else condense.mx_in()
    outs = condense(*ins)
    zmeas = ins[condense.index_in("zmeas")]
    names = ("g", "uba", "c")
    jac = [ca.densify(ca.jacobian(outs[condense.index_out(n)], zmeas)) for n in names]
    sens = ca.Function(
        "ehopt_mpc_sens", ins, jac, condense.name_in(), [f"d{n}_dzmeas" for n in names]
    )
    return prob, [phi, preview, prob.lin_fn, condense, sens, *ekf]


def _num(x: float) -> str:
    return repr(float(x))


def _config_header(
    params: Params, config: MPCConfig, prob: RTIProblem, fns, estimator: EstimatorConfig | None
) -> str:
    ocp, N = config.ocp, config.ocp.horizon
    sizes = {k: max(getattr(f, f"sz_{k}")() for f in fns) for k in ("arg", "res", "iw", "w")}
    ekf = []
    if estimator is not None:
        p0 = [float(v) ** 2 for v in estimator.initial_sigma]
        lo, hi = estimator.leak_range
        ekf = [
            "/* estimator (ehopt.mpc.estimator): initial covariance diagonal of xi = [z, d] */",
            "#define EHOPT_MPC_EKF_P0 {" + ", ".join(_num(v) for v in p0) + "}",
            f"#define EHOPT_MPC_LEAK_LO {_num(lo)}  /* leakage factor 1 + d used by the NMPC */",
            f"#define EHOPT_MPC_LEAK_HI {_num(hi)}",
        ]
    lines = [
        "/* ehopt_mpc_config.h: the constants of this export (generated by ehopt). */",
        "#ifndef EHOPT_MPC_CONFIG_H",
        "#define EHOPT_MPC_CONFIG_H",
        f"#define EHOPT_MPC_N {N}  /* horizon [intervals] */",
        f"#define EHOPT_MPC_NT {prob.n_tail}  /* brake-tail points */",
        f"#define EHOPT_MPC_TS {_num(ocp.dt)}  /* sample time [s] */",
        f"#define EHOPT_MPC_DELAY {config.delay_samples}  /* compensated delay [samples] */",
        f"#define EHOPT_MPC_U_MAX {_num(params.u_max)}  /* input bound [V] */",
        f"#define EHOPT_MPC_GEAR {_num(params.n)}  /* gear ratio n [1] */",
        "/* state scales: z = x / scale (theta [rad], omega [rad/s], p_load [Pa], q [m^3/s]) */",
        "#define EHOPT_MPC_SCALE {" + ", ".join(_num(s) for s in SCALE) + "}",
        "/* fallback: the paper's PD law u = Ka (Kp e1 + Kd e2), saturated */",
        f"#define EHOPT_MPC_KA {_num(params.Ka)}  /* [1] */",
        f"#define EHOPT_MPC_KS {_num(params.Ks)}  /* [V/rad] */",
        f"#define EHOPT_MPC_KT {_num(params.Kt)}  /* [V s/rad] */",
        f"#define EHOPT_MPC_KP {_num(config.fallback_kp)}  /* [1] */",
        f"#define EHOPT_MPC_KD {_num(config.fallback_kd)}  /* [1] */",
        f"#define EHOPT_MPC_QP_MAX_ITER {QP_MAX_ITER}",
        f"#define EHOPT_MPC_VIOL_TOL {_num(VIOLATION_TOL)}  /* QP point acceptance, relative */",
        *ekf,
        "/* CasADi work arrays: the largest of the generated functions */",
        *(f"#define EHOPT_MPC_SZ_{k.upper()} {v}" for k, v in sizes.items()),
        "#endif",
        "",
    ]
    return "\n".join(lines)


def _qp_config(prob: RTIProblem) -> str:
    return (
        "/* ehopt_qp_config.h: QP sizes of this export (generated by ehopt). */\n"
        "#ifndef EHOPT_QP_CONFIG_H\n#define EHOPT_QP_CONFIG_H\n"
        f"#define EHOPT_QP_NMAX {prob.nv}  /* N + 1: input corrections and the slack */\n"
        f"#define EHOPT_QP_MMAX {max(prob.nc, 1)}  /* no-overshoot rows: N + tail points */\n"
        "#endif\n"
    )


def _ms(seconds: float) -> str:
    return f"{1e3 * seconds:g} ms"


def _nmpc_note(config: MPCConfig, estimator: EstimatorConfig | None) -> str:
    """The header's paragraph on which NMPC this is, its sensors and its bound."""
    ocp = config.ocp
    if estimator is None:
        text = (
            "This folder holds the FULL-STATE NMPC (mpc_compare's ideal reference): ehopt_mpc_step "
            "needs the whole state x[4] = theta, omega, p_load, q measured every sample, without "
            f"noise; its no-overshoot bound is the nominal one (lead {_ms(ocp.lead)}), not "
            "tightened for model mismatch or sensor noise. The measured-output step "
            "(ehopt_mpc_step_measured, with its estimator) is NOT in this folder: for the rig's "
            "sensors (load angle and motor speed) export the measured-output NMPC "
            "(`ehopt export mpc`, its default, or --nmpc measured)."
        )
    else:
        tail = ", ".join(f"{n} x{f:g}" for n, f in ocp.tail_model) or "the nominal model"
        text = (
            "This folder holds the MEASURED-OUTPUT NMPC, the one to run on the rig: call "
            "ehopt_mpc_step_measured once per sample with the sensors' readings at t_k, "
            "y[0] = load angle theta_load [rad] and y[1] = motor speed omega [rad/s] (nothing "
            "else is measured). An extended Kalman filter (ehopt.mpc.estimator) estimates the "
            "load pressure, the valve flow and the leakage deviation d (the model's leakage "
            "Le (1 + d)); it assumes measurement noise of rms "
            f"{estimator.position_sigma_rad:.3g} rad (angle) and "
            f"{estimator.speed_sigma_rad_s:.3g} rad/s (speed), sensor noise and converter "
            "rounding together. No load-pressure sensor: ehopt's Python estimator takes one "
            "as an optional third output [Pa], this C step reads y[2] = {angle, speed} only. "
            "The no-overshoot bound is tightened for model mismatch and noise: the horizon's "
            f"rows keep theta_load + {_ms(ocp.lead)} * omega_load, the brake tail's stopping "
            f"points {_ms(ocp.tail_lead_time)} * omega_load on the near side of the reference, "
            f"and the brake tail brakes with {tail}"
            + (f", back-off {ocp.backoff_rad:g} rad" if ocp.backoff_rad else "")
            + ". ehopt_mpc_step (the full state measured, nominal leakage) is here too, with "
            "the same settings."
        )
    return _comment_wrap(text)


def _comment_wrap(text: str, width: int = 92, indent: int = 0) -> str:
    """``text`` as comment lines `` * ...`` of at most ``width`` characters, for a template
    place after `` * `` and ``indent`` more characters (the continuation lines' indent)."""
    pad = " " * indent
    lines = textwrap.wrap(
        text, width - 3, initial_indent=pad, subsequent_indent=pad, break_on_hyphens=False
    )
    return "\n * ".join([lines[0][indent:], *lines[1:]])


def _select(text: str, measured: bool) -> str:
    """Keep the template's ``@IF_MEASURED@`` or ``@IF_FULL_STATE@`` blocks, drop the other."""
    keep, drop = ("MEASURED", "FULL_STATE") if measured else ("FULL_STATE", "MEASURED")
    text = re.sub(rf"@IF_{drop}@\n.*?@END_{drop}@\n", "", text, flags=re.S)
    return text.replace(f"@IF_{keep}@\n", "").replace(f"@END_{keep}@\n", "")


def _header(
    params: Params, config: MPCConfig, provenance: str, estimator: EstimatorConfig | None
) -> str:
    import ehopt

    ocp = config.ocp
    text = resources.files("ehopt.export").joinpath("c", "ehopt_mpc.h.in").read_text()
    measured = estimator is not None
    text = _select(text, measured)
    values = {
        "VERSION": ehopt.__version__,
        "DATE": dt.date.today().isoformat() if provenance else "(cached build)",
        "PROVENANCE": _comment_wrap(
            provenance or "a build for ehopt's own closed loops", indent=10
        ),
        "NMPC": nmpc_name(estimator),
        "NMPC_NOTE": _nmpc_note(config, estimator),
        "MEASURED": "1" if measured else "0",
        "SENSORS": _comment_wrap(
            "y[2] = load angle theta_load [rad], motor speed omega [rad/s] "
            "(ehopt_mpc_step_measured); no load-pressure sensor"
            if measured
            else "the full state x[4] = theta [rad], omega [rad/s], p_load [Pa], q [m^3/s] "
            "(ehopt_mpc_step); no estimator in this folder",
            indent=10,
        ),
        "N": str(ocp.horizon),
        "TS": _num(ocp.dt),
        "TS_MS": f"{1e3 * ocp.dt:g}",
        "HORIZON_MS": f"{1e3 * ocp.dt * ocp.horizon:g}",
        "U_MAX": f"{params.u_max:g}",
        "GEAR": f"{params.n:g}",
        "DELAY": str(config.delay_samples),
    }
    for key, value in values.items():
        text = text.replace(f"@{key}@", value)
    return text


def _readme(
    params: Params, config: MPCConfig, provenance: str, estimator: EstimatorConfig | None
) -> str:
    ocp = config.ocp
    if estimator is None:
        use = (
            "- The full-state NMPC: `ehopt_mpc_step(x, ref, &u)` needs the measured state "
            "x = theta [rad], omega [rad/s], p_load [Pa], q [m^3/s]. There is no "
            "`ehopt_mpc_step_measured` in this folder: export the measured-output NMPC "
            "(`ehopt export mpc`, the default) for the rig's sensors.\n"
        )
    else:
        use = (
            "- The measured-output NMPC, for the rig's sensors: "
            "`ehopt_mpc_step_measured(y, ref, &u)` with y = measured load angle [rad] and motor "
            "speed [rad/s]: the generated extended Kalman filter (`ehopt_mpc_ekf_correct`, "
            "`ehopt_mpc_ekf_predict`) estimates the state and the leakage deviation, the "
            "iteration runs from the estimate (`ehopt_mpc_estimate` reads it). "
            "`ehopt_mpc_step(x, ref, &u)` runs the same settings from a measured full state.\n"
        )
    return (
        "# ehopt_mpc: the servo NMPC as C\n\n"
        f"Nonlinear MPC of the electro-hydraulic servo ({nmpc_name(estimator)}), "
        f"N = {ocp.horizon}, Ts = {1e3 * ocp.dt:g} ms, compensated delay "
        f"{config.delay_samples} sample(s); settings: {provenance or 'generated by ehopt'}.\n\n"
        "- `make` builds `libehopt_mpc.so` and `example` (C99, gcc, libm only); "
        "`./example` runs a 1 rad step on the prediction model.\n"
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


def write_sources(
    folder: Path,
    params: Params,
    config: MPCConfig,
    *,
    provenance: str = "",
    estimator: EstimatorConfig | None = None,
) -> tuple[str, ...]:
    """Write every source of the C folder into the existing folder ``folder``; returns the names.

    ``provenance``: where the settings come from, one line for the header and README
    (empty: a cache build). ``estimator``: the EKF of ``ehopt_mpc_step_measured``: the
    measured-output NMPC (`ehopt.export.mpc_settings.default_estimator` for the
    deployable loop's sensors); None: the full-state NMPC, whose folder has no
    ``ehopt_mpc_step_measured``, no ``ehopt_mpc_estimate`` and no estimator code.
    """
    check_config(config)
    prob, fns = _functions(params, config, estimator)
    gen = ca.CodeGenerator("ehopt_mpc_gen.c", {"with_header": True, "casadi_int": "int"})
    for f in fns:
        gen.add(f)
    gen.generate(str(folder) + os.sep)
    written = {
        "ehopt_mpc_config.h": _config_header(params, config, prob, fns, estimator),
        "ehopt_qp_config.h": _qp_config(prob),
        "ehopt_mpc.h": _header(params, config, provenance, estimator),
        "README.md": _readme(params, config, provenance, estimator),
    }
    for name, text in written.items():
        (folder / name).write_text(text)
    source = resources.files("ehopt.export").joinpath("c")
    for name in STATIC_FILES:
        (folder / name).write_text(source.joinpath(name).read_text())
    return tuple(sorted(["ehopt_mpc_gen.c", "ehopt_mpc_gen.h", *written, *STATIC_FILES]))


def build(folder: Path, *, timing: bool = False, timeout: float = 900.0) -> Path:
    """Run ``make`` in ``folder``; returns ``libehopt_mpc.so``. Raises ExportError on failure."""
    if c_compiler() is None:
        raise ExportError("no C compiler: gcc and make must be on PATH to build the C folder")
    cmd = ["make", "-s", "-C", str(folder)]
    if timing:
        cmd.append("EXTRA_CFLAGS=-DEHOPT_MPC_TIMING")
    try:
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)
    except (OSError, subprocess.SubprocessError) as err:
        raise ExportError(f"make in {folder} failed: {err}") from None
    if proc.returncode != 0:
        tail = "\n".join((proc.stderr or proc.stdout).strip().splitlines()[-15:])
        raise ExportError(f"make in {folder} failed (exit {proc.returncode}):\n{tail}")
    return folder / "libehopt_mpc.so"


def check_out_dir(out: Path) -> Path:
    """``out`` may be created (parent exists, writable) and is absent or an empty folder."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {out}: exists and is not a folder")
    if out.is_dir() and any(out.iterdir()):
        raise ValueError(f"--out {out}: folder exists and is not empty")
    parent = out.resolve().parent
    if not parent.is_dir():
        raise ValueError(f"--out {out}: parent folder {str(parent)!r} does not exist")
    if not os.access(parent, os.W_OK):
        raise ValueError(f"--out {out}: parent folder {str(parent)!r} is not writable")
    return out


def export_mpc(
    out: Path,
    params: Params,
    config: MPCConfig,
    *,
    provenance: str = "",
    build_it: bool = True,
    estimator: EstimatorConfig | None = None,
) -> MPCExport:
    """Write the C folder ``out`` (absent or empty) and build it; atomic: all or nothing.

    The sources are written and built in a temporary sibling folder
    (`ehopt.io.output_folder`: the umask's mode), which is renamed to ``out`` only
    once everything succeeded; a symbolic link at ``out`` stays a link (its target
    folder is written). ``estimator``: as `write_sources` (None: the full-state NMPC,
    without ``ehopt_mpc_step_measured``).

    Raises
    ------
    ValueError : bad ``out`` or a configuration the C step cannot implement
    ExportError : no compiler (with ``build_it``), or the build failed
    """
    out = check_out_dir(Path(out))
    check_config(config)
    if build_it and c_compiler() is None:
        raise ExportError(
            "no C compiler: gcc and make must be on PATH to build the folder "
            "(write the sources only with --no-build)"
        )
    # an empty folder at ``out`` (checked) is replaced by the finished one, never a full one
    with output_folder(out, only_empty=True) as tmp:
        start = time.perf_counter()
        files = write_sources(tmp, params, config, provenance=provenance, estimator=estimator)
        generated = time.perf_counter()
        library = build(tmp) if build_it else None
        built = time.perf_counter()
    lib = None if library is None else out / library.name
    return MPCExport(
        out.resolve(),
        files,
        config.ocp.horizon,
        config.ocp.dt,
        config.delay_samples,
        nmpc_name(estimator),
        lib,
        True,
        "written and built with make" if build_it else "written (not built)",
        {"generate_s": generated - start, "build_s": built - generated},
    )


def source_digest(folder: Path) -> str:
    """SHA-256 (16 hex digits) of every file in ``folder``, names included."""
    h = hashlib.sha256()
    for path in sorted(Path(folder).iterdir()):
        if path.is_file():
            h.update(path.name.encode())
            h.update(path.read_bytes())
    return h.hexdigest()[:16]
