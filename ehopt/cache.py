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
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

try:
    import fcntl
except ImportError:  # pragma: no cover - not POSIX
    fcntl = None

__all__ = ["build_lock", "jit_cache_dir"]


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
