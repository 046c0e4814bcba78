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

import hashlib
import os
import shutil
import subprocess
import time
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import casadi as ca

from ehopt.export.cbuild import cached_objects, store_objects
from ehopt.export.mpc_settings import (
    config_from_study,
    default_estimator,
    measured_from_study,
    nmpc_name,
)
from ehopt.export.mpc_text import code_of, config_header, header, readme, render_template
from ehopt.io import output_folder
from ehopt.model.paramset import ParamSet as Params
from ehopt.mpc.controller import MPCConfig
from ehopt.mpc.estimator import EstimatorConfig, ekf_functions
from ehopt.mpc.ocp import RTIProblem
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
STATIC_FILES = ("ehopt_qp.c", "ehopt_qp.h", "Makefile")
TEMPLATES = ("ehopt_mpc.c", "example.c")  # from c/<name>.in (`ehopt.export.mpc_text`)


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
    family, spec, code = code_of(params)
    prob = RTIProblem(params, config.ocp, jit=False)
    z, u, d = ca.SX.sym("z", family.n_states), ca.SX.sym("u"), ca.SX.sym("dist")
    phi = ca.Function(
        "ehopt_mpc_phi",
        [z, u, d],
        [ca.densify(prob.phi_d(z, u, d))],
        ["z", "u", "dist"],
        ["z_next"],
    )
    ekf: list[ca.Function] = []
    if estimator is not None:
        ny = len(spec.sensors)
        if estimator.n_outputs != ny:
            raise ValueError(
                f"estimator: the C step reads y[{ny}] ({code.sensors_words}, the {family.name} "
                f"family's MPCSpec.sensors), the estimator {estimator.n_outputs} outputs"
                + (
                    "; a load-pressure sensor (pressure_sigma_pa) is Python-only"
                    if estimator.pressure_sigma_pa is not None
                    else ""
                )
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


def _qp_config(prob: RTIProblem) -> str:
    return (
        "/* ehopt_qp_config.h: QP sizes of this export (generated by ehopt). */\n"
        "#ifndef EHOPT_QP_CONFIG_H\n#define EHOPT_QP_CONFIG_H\n"
        f"#define EHOPT_QP_NMAX {prob.nv}  /* N + 1: input corrections and the slack */\n"
        f"#define EHOPT_QP_MMAX {max(prob.nc, 1)}  /* no-overshoot rows: N + tail points */\n"
        "#endif\n"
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
        "ehopt_mpc_config.h": config_header(params, config, prob, fns, estimator),
        "ehopt_qp_config.h": _qp_config(prob),
        "ehopt_mpc.h": header(params, config, provenance, estimator),
        "README.md": readme(params, config, provenance, estimator),
        **{name: render_template(name, params, config, estimator) for name in TEMPLATES},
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
    args = ["EXTRA_CFLAGS=-DEHOPT_MPC_TIMING"] if timing else []
    cmd = ["make", "-s", "-C", str(folder), *args]
    pending = cached_objects(Path(folder), args)  # objects of identical sources: linked only
    try:
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)
    except (OSError, subprocess.SubprocessError) as err:
        raise ExportError(f"make in {folder} failed: {err}") from None
    if proc.returncode != 0:
        tail = "\n".join((proc.stderr or proc.stdout).strip().splitlines()[-15:])
        raise ExportError(f"make in {folder} failed (exit {proc.returncode}):\n{tail}")
    store_objects(pending)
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
