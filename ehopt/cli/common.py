"""Helpers every command shares: the error type, the parser class, parameter and reference options.

A command module (``ehopt.cli.<name>``) declares ``NAME``, ``register(subparsers)``
and ``run(args) -> int``; it validates every option before any solver runs and
raises `UsageError` naming the option and its value (exit 2).

Output: a single-file ``--out`` is checked by `check_out` and written by
`write_output`; ``-`` means standard output, and the command's own lines then go
to standard error (`info_stream`), ``--json`` being refused with it
(`check_json_with_stdout`). Commands writing a folder or a binary file refuse
``-`` (`reject_stdout`).
"""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Callable
from pathlib import Path
from typing import TextIO

from ehopt.io import open_output, output_file_problem
from ehopt.model import references
from ehopt.model.families import FAMILIES
from ehopt.model.implementation import (
    Implementation,
    ImplementationError,
    default_implementation,
)
from ehopt.model.paramset import ParameterError, ParamSet
from ehopt.model.presets import list_presets, load_preset
from ehopt.model.references import Reference, ReferenceError
from ehopt.progress import Progress

PROG = "ehopt"
REFERENCE_KINDS = ("step", "sine", "ramp", "csv")
STDOUT = "-"  # an --out value: standard output


class UsageError(Exception):
    """Bad command-line input; the message names the option and its value (exit 2)."""


class Parser(argparse.ArgumentParser):
    """ArgumentParser that reports errors as one line (no usage dump) via `UsageError`."""

    def error(self, message: str):  # type: ignore[override]
        raise UsageError(f"{self.prog}: error: {message} (see '{self.prog} --help')")


# ----------------------------------------------------------------------------- shared options


def param_names_help() -> str:
    """``family: name [unit], ...; ...`` of each shipped family's parameter table, for
    ``--set`` help texts."""
    return "; ".join(
        f"{f.name}: " + ", ".join(f"{n} [{f.params_type.unit(n)}]" for n in f.params_type.names())
        for f in FAMILIES.values()
    )


def add_param_options(
    parser: argparse.ArgumentParser,
    *,
    default: str | None = "paper",
    preset_help: str | None = None,
    set_help: str | None = None,
) -> None:
    """Declare ``--preset`` and ``--set`` (read by `params_from_args`).

    ``default``: the preset without the option (None: the command decides, e.g. a
    study's plant); ``preset_help``, ``set_help``: a command's own wording of them.
    """
    parser.add_argument(
        "--preset",
        default=default,
        metavar="NAME|FILE.toml",
        help=preset_help
        or (
            "parameter preset: a shipped name (%(default)s = Table 1 of the paper, Ps = 70 bar, "
            "beta = 0 V and u_max = 1 V assumed; cylinder = a 50/36 mm x 300 mm differential "
            "cylinder with a 40 L/min valve at 140 bar) or a TOML file with the same layout "
            f"(shipped: {', '.join(list_presets())}; default: %(default)s)"
        ),
    )
    parser.add_argument(
        "--set",
        dest="sets",
        action="append",
        default=[],
        metavar="NAME=VALUE",
        help=set_help
        or (
            "override one parameter in SI units (repeatable), e.g. --set u_max=1.0 --set Tc=0; "
            "names of each family's table: "
            + param_names_help()
            + " (ehopt params --preset NAME lists each preset's)"
        ),
    )


def params_from_args(args: argparse.Namespace) -> ParamSet:
    """Preset plus ``--set`` overrides; every error names the option and value."""
    try:
        params = load_preset(args.preset)
    except ParameterError as err:
        raise UsageError(f"--preset {args.preset}: {err}") from None
    changes: dict[str, float] = {}
    for text in args.sets:
        name, sep, raw = text.partition("=")
        name = name.strip()
        if not sep:
            raise UsageError(f"--set {text!r}: expected NAME=VALUE, e.g. u_max=1.0")
        names = type(params).names()
        if name not in names:
            raise UsageError(
                f"--set {text!r}: unknown parameter name {name!r} of the "
                f"{type(params).family.name} family; known names: {', '.join(names)}"
            )
        try:
            value = float(raw)
        except ValueError:
            raise UsageError(f"--set {text!r}: value {raw!r} of {name} is not a number") from None
        changes[name] = value
    if changes:
        try:
            params = params.with_(**changes)
        except ParameterError as err:
            shown = " ".join(f"--set {n}={v:g}" for n, v in changes.items())
            raise UsageError(f"{shown}: {err}") from None
    return params


def param_rows(params: ParamSet) -> dict[str, dict]:
    return {row["name"]: {k: v for k, v in row.items() if k != "name"} for row in params.table()}


def format_param(params: ParamSet, name: str) -> str:
    src = params.provenance[name]
    note = f": {src.note}" if src.note else ""
    return f"{name} = {getattr(params, name):g} {params.unit(name)} ({src.kind}{note})"


def is_stdout(path: Path | str | None) -> bool:
    """Whether an ``--out`` value is ``-``: standard output."""
    return path is not None and str(path) == STDOUT


def reject_stdout(option: str, path: Path | str | None, what: str) -> None:
    """`UsageError` for ``option -`` where the command writes ``what`` (a folder, binary)."""
    if is_stdout(path):
        raise UsageError(f"{option} -: standard output takes one text file; {what}")


def write_output(path: Path, write: Callable[[TextIO], None]) -> None:
    """Write a text file through ``write(handle)``: standard output for ``-``.

    Any other path goes through `ehopt.io.open_output` (atomic onto a regular
    file or a new path, the target of a symbolic link, a FIFO or device written
    in place); ``write`` gets a handle opened with ``newline=""`` (for `csv`).
    """
    if is_stdout(path):
        write(sys.stdout)
        sys.stdout.flush()
        return
    with open_output(path, "w", newline="") as fh:
        write(fh)


def info_stream(out: Path | None) -> TextIO:
    """Where a command prints its human-readable lines: stderr when the CSV goes to stdout."""
    return sys.stderr if is_stdout(out) else sys.stdout


def check_json_with_stdout(out: Path | None, json_flag: bool) -> None:
    """`UsageError` for ``--out -`` with ``--json``: both would go to standard output."""
    if json_flag and is_stdout(out):
        raise UsageError(
            "--out - with --json: both would go to standard output; write the CSV to a "
            "file (--out FILE.csv) or drop --json"
        )


def check_finite(option: str, value: float | None) -> None:
    if value is not None and not math.isfinite(value):
        raise UsageError(f"{option} {value}: must be a finite number")


def add_reference_options(p: argparse.ArgumentParser) -> None:
    """Declare the position reference options read by `reference_from_args`.

    Positions are the family's load position in its unit (rotary: the load angle [rad];
    cylinder: the piston position [m], relative to x0)."""
    p.add_argument(
        "--reference",
        choices=REFERENCE_KINDS,
        default="step",
        help="position reference shape (default: %(default)s)",
    )
    p.add_argument(
        "--amplitude",
        type=float,
        default=None,
        metavar="VALUE",
        help=(
            "step: signed step size; sine: amplitude; ramp: slope [per s], in the family's "
            "position unit (rotary: load angle [rad]; cylinder: piston position [m], "
            "relative to x0) (default 1.0; not used with csv)"
        ),
    )
    p.add_argument(
        "--frequency",
        type=float,
        default=None,
        metavar="HZ",
        help="sine frequency [Hz] (sine only; default 1.0)",
    )
    p.add_argument(
        "--t-step",
        type=float,
        default=None,
        metavar="SECONDS",
        help="time of the step / start of the ramp [s], >= 0 (step, ramp; default 0)",
    )
    p.add_argument(
        "--initial",
        type=float,
        default=None,
        metavar="VALUE",
        help=(
            "value before the step or ramp, offset of the sine [position unit]; also the "
            "plant's initial position (step, sine, ramp; default 0)"
        ),
    )
    p.add_argument(
        "--reference-csv",
        type=Path,
        default=None,
        metavar="FILE",
        help=(
            "CSV with header columns t [s] and ref [position unit] (required with --reference csv)"
        ),
    )


def reference_from_args(args: argparse.Namespace) -> tuple[Reference, float]:
    """Build the reference; returns it and the plant's initial position [position unit]."""
    kind = args.reference
    unused = {
        "step": ("--frequency", "--reference-csv"),
        "sine": ("--t-step", "--reference-csv"),
        "ramp": ("--frequency", "--reference-csv"),
        "csv": ("--amplitude", "--frequency", "--t-step", "--initial"),
    }[kind]
    for option in unused:
        value = getattr(args, option[2:].replace("-", "_"))
        if value is not None:
            raise UsageError(f"{option} {value}: not used with --reference {kind}")
    if kind == "csv":
        if args.reference_csv is None:
            raise UsageError("--reference csv needs --reference-csv FILE")
        try:
            ref = references.from_csv(args.reference_csv)
        except ReferenceError as err:
            raise UsageError(f"--reference-csv {args.reference_csv}: {err}") from None
        return ref, ref.values[0]
    amplitude = 1.0 if args.amplitude is None else args.amplitude
    initial = 0.0 if args.initial is None else args.initial
    t_step = 0.0 if args.t_step is None else args.t_step
    frequency = 1.0 if args.frequency is None else args.frequency
    for option, value in (
        ("--amplitude", amplitude),
        ("--initial", initial),
        ("--t-step", t_step),
        ("--frequency", frequency),
    ):
        check_finite(option, value)
    if t_step < 0:
        raise UsageError(f"--t-step {t_step}: must be >= 0 s")
    if t_step >= args.t_final:
        raise UsageError(f"--t-step {t_step}: must be before --t-final {args.t_final} s")
    if kind == "step" and amplitude == 0:
        raise UsageError("--amplitude 0: a step needs a non-zero size")
    if kind == "sine" and frequency <= 0:
        raise UsageError(f"--frequency {frequency}: must be > 0 Hz")
    try:
        if kind == "step":
            ref = references.step(amplitude, t_step=t_step, initial=initial)
        elif kind == "sine":
            ref = references.sine(amplitude, frequency, offset=initial)
        else:
            ref = references.ramp(amplitude, t_start=t_step, initial=initial)
    except ReferenceError as err:  # checked above; kept so no traceback can escape
        raise UsageError(f"--reference {kind}: {err}") from None
    return ref, initial


def check_out(path: Path) -> Path:
    """A single-file ``--out``: ``-`` (standard output) or a path a file can be written at."""
    if is_stdout(path):
        return path
    problem = output_file_problem(path)
    if problem is not None:
        raise UsageError(f"--out {path}: {problem}")
    return path


def float_list(option: str, text: str | None) -> tuple[float, ...] | None:
    """Parse ``--amplitudes 0.01,1`` style lists of positive numbers."""
    if text is None:
        return None
    try:
        values = tuple(float(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise UsageError(f"{option} {text!r}: expected comma-separated numbers") from None
    if not values or not all(math.isfinite(v) and v > 0 for v in values):
        raise UsageError(f"{option} {text!r}: every value must be a positive finite number")
    return values


def check_gain(option: str, value: float) -> float:
    """A controller gain option: finite and >= 0."""
    if not math.isfinite(value) or value < 0:
        raise UsageError(f"{option} {value}: must be a finite number >= 0")
    return float(value)


def check_samples(t_final: float, dt: float, dt_option: str = "--dt") -> int:
    """Output samples of ``--t-final`` over ``--dt``: a multiple, and not too many to hold."""
    from ehopt.sim.closed_loop import MAX_OUTPUT_SAMPLES, output_samples

    try:
        return output_samples(t_final, dt)
    except ValueError:
        ratio = t_final / dt
        if ratio + 1 > MAX_OUTPUT_SAMPLES:
            raise UsageError(
                f"--t-final {t_final:g} with {dt_option} {dt:g}: {ratio + 1:.4g} output samples, "
                f"at most {MAX_OUTPUT_SAMPLES:,} (shorten --t-final or coarsen {dt_option})"
            ) from None
        raise UsageError(f"--t-final {t_final}: must be a multiple of {dt_option} {dt} s") from None


def add_progress_options(p: argparse.ArgumentParser) -> None:
    """``--quiet`` / ``--progress``: progress lines on stderr (default: only on a terminal)."""
    group = p.add_mutually_exclusive_group()
    group.add_argument("--quiet", action="store_true", help="no progress lines on stderr")
    group.add_argument(
        "--progress",
        action="store_true",
        help="progress lines on stderr even when it is not a terminal (default: only on one)",
    )


def progress_from_args(args: argparse.Namespace, label: str) -> Progress:
    """The `Progress` the ``--quiet`` / ``--progress`` options ask for."""
    return Progress.from_flags(label, args.quiet, args.progress)


# option -> (Implementation field, type, metavar, help)
_IMPLEMENTATION_OPTIONS = (
    ("--delay-samples", "delay_samples", int, "N", "computation delay [samples] (default 0)"),
    ("--position-bits", "position_bits", int, "BITS", "position converter bits (default 0: ideal)"),
    ("--speed-bits", "speed_bits", int, "BITS", "speed converter bits (default 0: ideal)"),
    ("--output-bits", "output_bits", int, "BITS", "output converter bits over +-u_max (default 0)"),
    # positions and speeds in the family's units (the fields' names say the rotary's)
    (
        "--position-range",
        "position_range_rad",
        float,
        "VALUE",
        "position converter +-range [position unit: rad, m] (default: the family's "
        "deployable loop's, pi rad rotary, 0.3 m cylinder)",
    ),
    (
        "--speed-range",
        "speed_range_rad_s",
        float,
        "VALUE",
        "speed converter +-range [speed unit: rad/s, m/s] (default: the family's "
        "deployable loop's, 200 rad/s rotary, 1 m/s cylinder)",
    ),
    (
        "--position-noise",
        "position_noise_rms_rad",
        float,
        "VALUE",
        "position sensor noise rms [position unit] (0)",
    ),
    (
        "--speed-noise",
        "speed_noise_rms_rad_s",
        float,
        "VALUE",
        "speed sensor noise rms [speed unit] (0)",
    ),
    ("--speed-filter", "speed_filter_s", float, "SECONDS", "speed filter time constant [s] (0)"),
    ("--seed", "noise_seed", int, "N", "seed of the sensor noise (default 0)"),
    (
        "--speed-source",
        "speed_source",
        str,
        "sensor|position_difference",
        "speed from its sensor, or the position differenced over Ts (default sensor)",
    ),
)


def _dest(option: str) -> str:
    return option.removeprefix("--").replace("-", "_")


def add_implementation_options(p: argparse.ArgumentParser) -> None:
    """Options of a sampled controller (`ehopt.model.implementation.Implementation`).

    Without ``--sample-time`` the loop is the paper's analog one and the other
    options are refused; with it, every option not given is ideal (no delay,
    ideal converters, no noise, no filter).
    """
    group = p.add_argument_group(
        "sampled controller (default: the analog loop; every option needs --sample-time)"
    )
    group.add_argument(
        "--sample-time",
        type=float,
        default=None,
        metavar="SECONDS",
        help="run the PD law as a sampled controller with this sample time Ts [s]",
    )
    for option, _, kind, metavar, text in _IMPLEMENTATION_OPTIONS:
        group.add_argument(option, type=kind, default=None, metavar=metavar, help=text)


def _converter_ranges(family) -> dict[str, float]:
    """The converter ranges of ``family``'s deployable loop (a range belongs to the servo's
    sensors: the rotary servo's pi rad would be a +-3 m range on a 0.3 m stroke); {} for a
    family without one (the `Implementation` defaults then hold)."""
    if family is None:
        return {}
    try:
        base = default_implementation(family)
    except ImplementationError:
        return {}
    return {
        "position_range_rad": base.position_range_rad,
        "speed_range_rad_s": base.speed_range_rad_s,
    }


def implementation_from_args(args: argparse.Namespace, family=None) -> Implementation | None:
    """The `Implementation` the options describe, or None for the analog loop.

    ``family``: the servo family the loop is for; the converter ranges not given are its
    deployable loop's (`ehopt.model.implementation.default_implementation`).
    """
    given = {
        (option, field): getattr(args, _dest(option))
        for option, field, *_ in _IMPLEMENTATION_OPTIONS
        if getattr(args, _dest(option)) is not None
    }
    if args.sample_time is None:
        if given:
            (option, _), value = next(iter(given.items()))
            raise UsageError(f"{option} {value}: needs --sample-time (a sampled controller)")
        return None
    values = {**_converter_ranges(family), **{field: value for (_, field), value in given.items()}}
    try:
        return Implementation(controller="sampled", sample_time_s=args.sample_time, **values)
    except ImplementationError as err:
        # "field = value: reason" -> "--option value: reason"
        field, _, rest = str(err).partition(" = ")
        value, _, reason = rest.partition(": ")
        options = {f: o for o, f, *_ in _IMPLEMENTATION_OPTIONS}
        option = options.get(field, "--sample-time" if field == "sample_time_s" else field)
        raise UsageError(f"{option} {value}: {reason}") from None
