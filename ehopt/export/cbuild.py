"""Compiling exported C with the system compiler, and loading the result.

Every C artefact of `ehopt.export` is built the same way: C99, warnings on,
floating-point contraction off (``-ffp-contract=off``: no fused multiply-add,
so the C computes the same bits as the Python it mirrors), position
independent, into a shared library. The FMU builder ships the library in the
FMU; the tests load libraries with `load_library` (ctypes) and run them in
closed loop against the exact plant.

`cached_objects` and `store_objects` keep the objects a ``make`` compiles in the
JIT cache folder (`ehopt.cache.jit_cache_dir`, ``c_objects``), keyed by a digest of
what the object is compiled from, so an identical source (the NMPC's generated
code, tens of seconds of compiler time) is compiled once per machine: ``make`` finds
the object newer than its sources and only links.
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import shutil
import subprocess
import tempfile
from collections.abc import Sequence
from pathlib import Path

from ehopt.cache import c_compiler, jit_cache_dir

__all__ = [
    "C99_FLAGS",
    "CompileError",
    "c_compiler",
    "cached_objects",
    "compile_shared",
    "load_library",
    "object_cache_dir",
    "store_objects",
]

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


def object_cache_dir() -> Path:
    """The folder of cached objects: ``c_objects`` in `ehopt.cache.jit_cache_dir`."""
    return jit_cache_dir() / "c_objects"


def _tool_identity(name: str) -> bytes:
    """The program ``name`` on PATH as resolved: its path, size and modification time."""
    path = shutil.which(name)
    if path is None:
        return b"none"
    real = os.path.realpath(path)
    st = os.stat(real)
    return f"{real}:{st.st_size}:{st.st_mtime_ns}".encode()


def _object_key(folder: Path, source: Path, make_args: Sequence[str], compiler: str) -> str:
    """SHA-256 of what ``make`` compiles ``source`` from: the compiler, the make arguments,
    the Makefile, every header of ``folder`` (names and bytes) and the source itself."""
    h = hashlib.sha256()
    for part in (_tool_identity(compiler), "\0".join(make_args).encode()):
        h.update(part + b"\0")
    for path in [folder / "Makefile", *sorted(folder.glob("*.h")), source]:
        h.update(path.name.encode() + b"\0")
        h.update(path.read_bytes() if path.is_file() else b"absent")
        h.update(b"\0")
    return h.hexdigest()


def cached_objects(
    folder: Path, make_args: Sequence[str] = (), compiler: str = "gcc"
) -> list[tuple[Path, Path]]:
    """Put the cached object of each ``X.c`` of ``folder`` in place as ``X.o``, before ``make``.

    Parameters
    ----------
    folder : a C folder with a Makefile that compiles each ``X.c`` into ``X.o`` with
        ``compiler`` (the name ``make`` runs)
    make_args : the arguments ``make`` gets besides the folder (``EXTRA_CFLAGS=...``)
    compiler : the compiler's name on PATH (part of the key: its path, size, mtime)

    Returns
    -------
    ``(object in folder, cache entry)`` of the objects not in the cache yet, for
    `store_objects` once ``make`` succeeded. A cached object is copied in with the
    current time, so ``make`` sees it newer than the sources just written. Without a
    usable cache folder nothing is copied or returned (``make`` compiles everything).
    """
    folder = Path(folder)
    try:
        cache = object_cache_dir()
        cache.mkdir(parents=True, exist_ok=True)
        pending = []
        for source in sorted(folder.glob("*.c")):
            entry = cache / f"{_object_key(folder, source, make_args, compiler)}.o"
            target = source.with_suffix(".o")
            if entry.is_file():
                shutil.copyfile(entry, target)
                os.utime(target)  # now: newer than the sources
            else:
                pending.append((target, entry))
        return pending
    except OSError:
        return []


def store_objects(pending: Sequence[tuple[Path, Path]]) -> None:
    """Copy the objects ``make`` compiled into the cache (see `cached_objects`).

    Each is written under a temporary name in the cache folder and renamed onto its
    entry, so a concurrent reader finds a whole object or none; a failure to store
    is ignored (the next build compiles again).
    """
    for target, entry in pending:
        if not target.is_file():
            continue
        try:
            fd, tmp = tempfile.mkstemp(prefix=".obj.", dir=entry.parent)
            try:
                with os.fdopen(fd, "wb") as fh:
                    fh.write(target.read_bytes())
                os.replace(tmp, entry)
            finally:
                if os.path.exists(tmp):
                    os.unlink(tmp)
        except OSError:
            continue
