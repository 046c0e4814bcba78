"""On-disk caches of compiled code: where they live, and one builder per artefact.

Compiled artefacts (JIT libraries of CasADi functions, the compiled exact simulator,
the NMPC's libraries) are cached by a digest of their source, so a second run loads
what the first built. Several processes (the test suite's workers, a study beside the
design page) often need the same artefact at the same moment: without coordination
each compiles it, which on a cold cache doubles minutes of compiler time. `build_lock`
is an advisory ``flock`` on a sibling ``.lock`` file: the first process compiles, the
others wait for it and then find the artefact in place. Publishing stays atomic (a
rename), so a process that does not take the lock still never loads a partial file.
Where ``fcntl`` does not exist (Windows) the lock is a no-op and builds may repeat.

CasADi's jit (the exact simulator's compiled CVODES integrators) compiles through
`jit_compiler`: a small shell script in ``jit_cache_dir() / "cc"`` that keeps each
object by a digest of the compiler, its arguments and the C source, so a source
compiled once (by name and content: `jit_name` derives the name from the content)
is copied, not compiled, in every later process.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import tempfile
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

try:
    import fcntl
except ImportError:  # pragma: no cover - not POSIX
    fcntl = None

__all__ = ["build_lock", "c_compiler", "jit_cache_dir", "jit_compiler", "jit_name"]

# $1: the real compiler, $2: its identity, then its arguments (... -c SRC.c -o OUT.o).
_CC_SCRIPT = r"""#!/bin/sh
# ehopt (ehopt/cache.py, jit_compiler): compile SRC.c, or copy the object this folder
# holds for the same compiler, arguments and source; a new object is stored under a
# temporary name and renamed. Anything unexpected: the compiler runs as asked.
cc=$1; id=$2; shift 2
src=; out=; prev=
for a in "$@"; do
  [ "$prev" = "-o" ] && out=$a
  case $a in *.c) src=$a ;; esac
  prev=$a
done
dir=$(dirname "$0")
if [ -z "$src" ] || [ -z "$out" ] || [ ! -f "$src" ] || ! command -v sha256sum >/dev/null 2>&1; then
  exec "$cc" "$@"
fi
key=$({ printf '%s\n' "$cc" "$id"; for a in "$@"; do [ "$a" = "$out" ] || printf '%s\n' "$a"; done
       cat "$src"; } | sha256sum | cut -d ' ' -f 1)
case $key in ????????????????*) ;; *) exec "$cc" "$@" ;; esac
if [ -f "$dir/$key.o" ] && cp "$dir/$key.o" "$out" 2>/dev/null; then exit 0; fi
"$cc" "$@" || exit $?
tmp="$dir/.tmp.$$.$key.o"
cp "$out" "$tmp" 2>/dev/null && mv -f "$tmp" "$dir/$key.o" 2>/dev/null
rm -f "$tmp" 2>/dev/null
exit 0
"""


def c_compiler() -> str | None:
    """Path of the C compiler ehopt's builds and CasADi's jit use (``$CC``, cc or gcc),
    or None."""
    for name in (os.environ.get("CC"), "cc", "gcc"):
        if name and (path := shutil.which(name)):
            return path
    return None


def jit_cache_dir() -> Path:
    """The JIT cache folder: ``$EHOPT_CACHE/jit``, else ``$XDG_CACHE_HOME/ehopt/jit``, else
    ``~/.cache/ehopt/jit`` (not created here)."""
    root = os.environ.get("EHOPT_CACHE") or os.environ.get("XDG_CACHE_HOME")
    base = Path(root) if root else Path.home() / ".cache"
    return (base if os.environ.get("EHOPT_CACHE") else base / "ehopt") / "jit"


@contextmanager
def build_lock(target: str | Path) -> Iterator[None]:
    """Hold the build of ``target`` (a file or folder path) for this process.

    Another process asking for the same ``target`` waits until the holder leaves the
    block; the caller checks, inside the block, whether the artefact already exists.
    The lock file ``<target>.lock`` is created in the target's folder (which must exist)
    and left there (removing it could let two builders hold different files).
    """
    if fcntl is None:  # pragma: no cover - not POSIX
        yield
        return
    lock = Path(f"{target}.lock")
    fd = os.open(lock, os.O_RDWR | os.O_CREAT, 0o666)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)  # closing the descriptor releases the lock


def jit_compiler(cc: str) -> tuple[str, list[str]]:
    """``(compiler, leading flags)`` for CasADi's jit: the caching script and
    ``[cc, identity]``, or ``(cc, [])`` where the script cannot be installed (no POSIX
    shell, a read-only cache folder).

    The script is written once per content into ``jit_cache_dir() / "cc"`` (a
    temporary name, then a rename in that folder); the identity is a digest of the
    resolved compiler's path, size and modification time.
    """
    if os.name != "posix" or shutil.which("sh") is None:
        return cc, []
    try:
        real = os.path.realpath(shutil.which(cc) or cc)
        st = os.stat(real)
        folder = jit_cache_dir() / "cc"
        script = folder / f"jitcc-{hashlib.sha256(_CC_SCRIPT.encode()).hexdigest()[:12]}.sh"
        if not script.is_file():
            folder.mkdir(parents=True, exist_ok=True)
            fd, tmp = tempfile.mkstemp(prefix=".jitcc.", dir=folder)
            try:
                with os.fdopen(fd, "w") as fh:
                    fh.write(_CC_SCRIPT)
                os.chmod(tmp, 0o755)
                os.replace(tmp, script)
            finally:
                if os.path.exists(tmp):
                    os.unlink(tmp)
    except OSError:
        return cc, []
    identity = hashlib.sha256(f"{real}:{st.st_size}:{st.st_mtime_ns}".encode()).hexdigest()
    return str(script), [cc, identity[:16]]


def jit_name(prefix: str, content: str | None) -> str:
    """A jit library's name: ``prefix`` and a digest of ``content`` (the same code in
    every process, so its compiled object can be reused), or a unique one (None)."""
    if content is None:
        return f"{prefix}_{os.getpid()}_{uuid.uuid4().hex[:12]}"
    return f"{prefix}_{hashlib.sha256(content.encode()).hexdigest()[:24]}"
