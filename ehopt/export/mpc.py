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
- ``ehopt_mpc_ekf_correct`` / ``ehopt_mpc_ekf_predict`` (generated): the
  extended Kalman filter of `ehopt.mpc.estimator` (the state and the leakage
  deviation from the measured load angle and motor speed), which
  ``ehopt_mpc_step_measured`` runs around the same real-time iteration;
- ``ehopt_mpc.c``: the driver (shift, fallback to the shifted plan, then the
  saturated PD law; the estimator's thin driver), static memory only;
  ``ehopt_mpc.h`` its documented interface; ``example.c`` a closed loop on the
  model; ``Makefile``, ``README``.

The soft no-overshoot formulation only (``constraints="soft"``): its QP
always has the feasible start above. Horizons up to `MAX_HORIZON`: the dense
QP's cost grows as N^3.
"""

from __future__ import annotations

import datetime as dt
import hashlib
import os
import shutil
import subprocess
import time
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import casadi as ca

from ehopt.io import output_folder
from ehopt.model.implementation import DEPLOYABLE
from ehopt.model.params import Params, load_preset
from ehopt.model.servo import Smoothing
from ehopt.mpc.config import OCPConfig, Weights
from ehopt.mpc.controller import MPCConfig
from ehopt.mpc.estimator import EstimatorConfig, ekf_functions
from ehopt.mpc.measured import estimator_config, rig_implementation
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


def default_estimator(config: MPCConfig) -> EstimatorConfig:
    """The EKF of a C folder when none is given: the deployable loop's sensors at Ts."""
    return estimator_config(rig_implementation(DEPLOYABLE, config.ocp.dt, config.delay_samples))


def _functions(
    params: Params, config: MPCConfig, estimator: EstimatorConfig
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
    if estimator.n_outputs != 2:
        raise ValueError(
            "estimator: the C step reads y[2] (load angle, motor speed); a load-pressure "
            "sensor (pressure_sigma_pa) is Python-only"
        )
    correct, predict = ekf_functions(params, config.ocp, estimator)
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
    return prob, [phi, preview, prob.lin_fn, condense, sens, correct, predict]


def _num(x: float) -> str:
    return repr(float(x))


def _config_header(
    params: Params, config: MPCConfig, prob: RTIProblem, fns, estimator: EstimatorConfig
) -> str:
    ocp, N = config.ocp, config.ocp.horizon
    p0 = [float(v) ** 2 for v in estimator.initial_sigma]
    lo, hi = estimator.leak_range
    sizes = {k: max(getattr(f, f"sz_{k}")() for f in fns) for k in ("arg", "res", "iw", "w")}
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
        "/* estimator (ehopt.mpc.estimator): initial covariance diagonal of xi = [z, d] */",
        "#define EHOPT_MPC_EKF_P0 {" + ", ".join(_num(v) for v in p0) + "}",
        f"#define EHOPT_MPC_LEAK_LO {_num(lo)}  /* leakage factor 1 + d used by the NMPC */",
        f"#define EHOPT_MPC_LEAK_HI {_num(hi)}",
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


def _header(params: Params, config: MPCConfig, provenance: str) -> str:
    import ehopt

    ocp = config.ocp
    text = resources.files("ehopt.export").joinpath("c", "ehopt_mpc.h.in").read_text()
    values = {
        "VERSION": ehopt.__version__,
        "DATE": dt.date.today().isoformat() if provenance else "(cached build)",
        "PROVENANCE": provenance or "a build for ehopt's own closed loops.",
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


def _readme(params: Params, config: MPCConfig, provenance: str) -> str:
    ocp = config.ocp
    return (
        "# ehopt_mpc: the servo NMPC as C\n\n"
        f"Nonlinear MPC of the electro-hydraulic servo, N = {ocp.horizon}, "
        f"Ts = {1e3 * ocp.dt:g} ms, compensated delay {config.delay_samples} sample(s); "
        f"{provenance or 'generated by ehopt'}.\n\n"
        "- `make` builds `libehopt_mpc.so` and `example` (C99, gcc, libm only); "
        "`./example` runs a 1 rad step on the prediction model.\n"
        "- Interface and units: `ehopt_mpc.h` (`ehopt_mpc_init`, then one `ehopt_mpc_step` "
        "per sample with the measured state and N+1 references, `ehopt_mpc_free`).\n"
        "- `ehopt_mpc_gen.c` is CasADi-generated (model step, reference preview, "
        "linearisation, condensing), `ehopt_qp.c` the dense active-set QP solver, "
        "`ehopt_mpc.c` the driver; all memory is static.\n"
        "- On the rig's sensors: `ehopt_mpc_step_measured(y, ref, &u)` with y = measured load "
        "angle [rad] and motor speed [rad/s]: the generated extended Kalman filter "
        "(`ehopt_mpc_ekf_correct`, `ehopt_mpc_ekf_predict`) estimates the state and the "
        "leakage deviation, the same iteration runs from the estimate "
        "(`ehopt_mpc_estimate` reads it).\n"
        "- Lower latency: `ehopt_mpc_prepare(ref)` before the sample, "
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

    ``provenance``: one line for the header and README (empty: a cache build).
    ``estimator``: the EKF of ``ehopt_mpc_step_measured`` (default `default_estimator`).
    """
    check_config(config)
    estimator = estimator or default_estimator(config)
    prob, fns = _functions(params, config, estimator)
    gen = ca.CodeGenerator("ehopt_mpc_gen.c", {"with_header": True, "casadi_int": "int"})
    for f in fns:
        gen.add(f)
    gen.generate(str(folder) + os.sep)
    written = {
        "ehopt_mpc_config.h": _config_header(params, config, prob, fns, estimator),
        "ehopt_qp_config.h": _qp_config(prob),
        "ehopt_mpc.h": _header(params, config, provenance),
        "README.md": _readme(params, config, provenance),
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
    folder is written).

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


def config_from_study(
    summary: dict, *, dt: float | None = None, horizon: int | None = None
) -> tuple[Params, OCPConfig, float, float]:
    """Model parameters, OCP and fallback PD gains of a saved ``mpc_compare`` summary.

    ``dt`` [s] and ``horizon`` override the study's; the integrator substeps and
    the lead time then follow their defaults for the new sample time. Raises
    ValueError naming the summary key and its value.
    """
    if summary.get("study") != "mpc_compare":
        raise ValueError(f"study = {summary.get('study')!r}: expected 'mpc_compare'")
    try:
        cfg, values, gains = summary["mpc_config"], summary["params"], summary["pd_gains"]
    except KeyError as err:
        raise ValueError(f"summary.json has no {err.args[0]!r}") from None
    if not isinstance(values, dict) or set(values) != set(Params.names()):
        raise ValueError(f"params: expected every parameter of {', '.join(Params.names())}")
    try:
        params = load_preset("paper").with_(**values)
    except (TypeError, ValueError) as err:
        raise ValueError(f"params: {err}") from None
    same_dt = dt is None or dt == cfg.get("dt_s")
    try:
        ocp = OCPConfig(
            dt=float(cfg["dt_s"]) if dt is None else dt,
            horizon=int(cfg["horizon"]) if horizon is None else horizon,
            integrator=cfg["integrator"],
            substeps=int(cfg["substeps"]) if same_dt else None,
            smoothing=Smoothing(**cfg["smoothing"]),
            weights=Weights(**cfg["weights"]),
            constraints=cfg["constraints"],
            tail_time=float(cfg["tail_time_s"]),
            tail_steps=int(cfg["tail_steps"]),
            tail_model=tuple((str(n), float(f)) for n, f in cfg.get("tail_model", ())),
            lead_time=float(cfg["lead_time_s"]) if same_dt else None,
            tail_lead_time=float(cfg.get("tail_lead_time_s", 0.0)),
            backoff_rad=float(cfg.get("backoff_rad", 0.0)),
        )
    except KeyError as err:
        raise ValueError(f"mpc_config has no {err.args[0]!r}") from None
    except (TypeError, ValueError) as err:
        raise ValueError(f"mpc_config: {err}") from None
    kp, kd = gains.get("kp"), gains.get("kd")
    for name, value in (("kp", kp), ("kd", kd)):
        if not isinstance(value, (int, float)) or not (value >= 0 and value < float("inf")):
            raise ValueError(f"pd_gains.{name} = {value!r} must be a finite number >= 0")
    return params, ocp, float(kp), float(kd)


def measured_from_study(summary: dict) -> tuple[dict, EstimatorConfig, int]:
    """The measured-output NMPC of a saved ``mpc_compare`` summary (its ``measured`` block).

    Returns ``(tightening, estimator, delay_samples)``: the OCP fields ``lead_time``,
    ``tail_lead_time``, ``tail_model``, ``backoff_rad``, the EKF's noise levels and the
    compensated delay. Raises ValueError naming the key.
    """
    m = summary.get("measured")
    if not isinstance(m, dict):
        raise ValueError("has no 'measured' block (a study run before the measured-output NMPC)")
    try:
        t, e = m["tightening"], m["estimator"]
        tightening = {
            "lead_time": float(t["lead_time_s"]),
            "tail_lead_time": float(t["tail_lead_time_s"]),
            "tail_model": tuple((str(n), float(f)) for n, f in t["tail_model"]),
            "backoff_rad": float(t["backoff_rad"]),
        }
        estimator = EstimatorConfig(
            position_sigma_rad=float(e["position_sigma_rad"]),
            speed_sigma_rad_s=float(e["speed_sigma_rad_s"]),
            pressure_sigma_pa=None,
            process_sigma=tuple(float(v) for v in e["process_sigma"]),
            initial_sigma=tuple(float(v) for v in e["initial_sigma"]),
            leak_range=tuple(float(v) for v in e["leak_range"]),
        )
        delay = int(m["delay_samples"])
    except KeyError as err:
        raise ValueError(f"measured has no {err.args[0]!r}") from None
    except (TypeError, ValueError) as err:
        raise ValueError(f"measured: {err}") from None
    return tightening, estimator, delay
