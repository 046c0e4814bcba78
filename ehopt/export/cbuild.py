"""Compiling exported C with the system compiler, and loading the result.

Every C artefact of `ehopt.export` is built the same way: C99, warnings on,
floating-point contraction off (``-ffp-contract=off``: no fused multiply-add,
so the C computes the same bits as the Python it mirrors), position
independent, into a shared library. The FMU builder ships the library in the
FMU; the tests load libraries with `load_library` (ctypes) and run them in
closed loop against the exact plant.
"""

from __future__ import annotations

import ctypes
import subprocess
from collections.abc import Sequence
from pathlib import Path

from ehopt.sim.batch import c_compiler

__all__ = ["C99_FLAGS", "CompileError", "c_compiler", "compile_shared", "load_library"]

C99_FLAGS = (
    "-std=c99",
    "-O2",
    "-Wall",
    "-Wextra",
    "-pedantic",
    "-ffp-contract=off",
)


class CompileError(RuntimeError):
    """No C compiler was found, or the compiler rejected the sources."""


def compile_shared(
    sources: Sequence[str | Path],
    out: str | Path,
    *,
    include_dirs: Sequence[str | Path] = (),
    flags: Sequence[str] = C99_FLAGS,
    extra_flags: Sequence[str] = (),
    defines: Sequence[str] = (),
) -> tuple[Path, str]:
    """Compile and link C sources into the shared library ``out``.

    Parameters
    ----------
    sources : C files
    out : path of the shared library to write (``.so``)
    include_dirs : folders searched for headers (``-I``)
    flags : compiler flags (default `C99_FLAGS`)
    extra_flags : appended after ``flags`` (e.g. ``-Werror``, ``-fvisibility=hidden``)
    defines : preprocessor definitions ``NAME`` or ``NAME=VALUE`` (``-D``)

    Returns
    -------
    (library path, the compiler's diagnostics on stderr; empty when clean)

    Raises
    ------
    CompileError if no compiler is found or compilation fails (with its messages).
    """
    cc = c_compiler()
    if cc is None:
        raise CompileError("no C compiler found ($CC, cc, gcc): install one (e.g. gcc)")
    out = Path(out)
    cmd = [
        cc,
        *flags,
        *extra_flags,
        "-fPIC",
        "-shared",
        *(f"-I{d}" for d in include_dirs),
        *(f"-D{d}" for d in defines),
        *(str(s) for s in sources),
        "-o",
        str(out),
        "-lm",
    ]
    done = subprocess.run(cmd, capture_output=True, text=True, check=False)
    if done.returncode != 0:
        raise CompileError(f"compiling {out.name} failed ({' '.join(cmd)}):\n{done.stderr[-4000:]}")
    return out, done.stderr


def load_library(path: str | Path) -> ctypes.CDLL:
    """Load a shared library with ctypes (the caller declares argument and result types)."""
    return ctypes.CDLL(str(Path(path).resolve()))
