"""Results on disk: JSON-safe conversion, provenance, safe writes, topic files.

Every study writes ``results/<study>/`` through `write_results`, which builds
the whole folder in a temporary sibling and swaps it into place, so a failed
run never leaves a half-written result behind.

Every file ehopt writes goes through `open_output` (or `write_file`,
`write_files`), which looks at what stands at the path first:

- a new path or a regular file: the content goes to a temporary sibling, renamed
  over the path once complete (atomic; a replaced file keeps its permission bits);
- a symbolic link: the same, at the link's resolved target; the link stays a link;
- a FIFO, character device or other non-regular file (also behind links, as the
  kernel follows them: ``/dev/stdout``): opened and written directly, never
  renamed over (``--out /dev/null`` leaves the device alone);
- a directory: `IsADirectoryError` naming the path, nothing written.

Temporary files are created with ``os.open(..., 0o666)`` under a random name
with ``O_EXCL`` and temporary folders with ``os.mkdir(..., 0o777)``, so the
kernel applies the process umask itself (no umask is read or changed): a new
file gets ``0o666 & ~umask``, a new folder ``0o777 & ~umask``, as ``open`` and
``mkdir`` would give them. A replaced file or folder keeps its old mode.
"""

from __future__ import annotations

import dataclasses
import datetime as dt
import json
import math
import os
import platform
import secrets
import shutil
import stat
import subprocess
import sys
from collections.abc import Callable, Iterator, Mapping
from contextlib import contextmanager, suppress
from pathlib import Path
from typing import IO, TypeVar

import numpy as np


def jsonable(obj):
    """Convert dataclasses, numpy arrays/scalars and NaN/inf (-> None) to plain JSON types."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        if hasattr(obj, "to_dict"):
            return jsonable(obj.to_dict())
        return {f.name: jsonable(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, Mapping):
        return {str(k): jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return jsonable(obj.tolist())
    if isinstance(obj, (np.bool_, bool)):
        return bool(obj)
    if isinstance(obj, (np.integer, int)):
        return int(obj)
    if isinstance(obj, (np.floating, float)):
        value = float(obj)
        return value if math.isfinite(value) else None
    if obj is None or isinstance(obj, str):
        return obj
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"cannot store {type(obj).__name__} in JSON: {obj!r}")


def _git(*args: str) -> str | None:
    """Output of ``git args`` run at the repository holding this package (None outside git)."""
    root = Path(__file__).resolve().parents[1]
    try:
        out = subprocess.run(
            ["git", "-C", str(root), *args], capture_output=True, text=True, timeout=5, check=True
        )
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip()


def _git_commit() -> str | None:
    return _git("rev-parse", "HEAD") or None


def _git_dirty() -> bool | None:
    """Whether the package or study code differs from the commit (None outside git)."""
    status = _git("status", "--porcelain", "--", "ehopt", "studies")
    return None if status is None else bool(status)


def provenance(study: str | None = None, study_file: str | Path | None = None) -> dict:
    """Versions, git commit, command line and date of the run that made a result."""
    import casadi
    import control
    import matplotlib
    import scipy

    import ehopt

    return {
        "study": study,
        "ehopt_version": ehopt.__version__,
        "git_commit": _git_commit(),
        # code changed since that commit: the commit alone does not reproduce the result
        "git_dirty": _git_dirty(),
        "python": platform.python_version(),
        "casadi": casadi.__version__,
        "numpy": np.__version__,
        "scipy": scipy.__version__,
        "control": control.__version__,
        "matplotlib": matplotlib.__version__,
        "command_line": " ".join([Path(sys.argv[0]).name, *sys.argv[1:]]),
        "study_file": None if study_file is None else str(study_file),
        "date_utc": dt.datetime.now(dt.UTC).isoformat(timespec="seconds"),
    }


def dumps(data) -> str:
    """Strict JSON text (no NaN), indented, of `jsonable(data)`."""
    return json.dumps(jsonable(data), indent=2, allow_nan=False) + "\n"


def write_results(
    out_dir: str | Path,
    summary: Mapping,
    figures: Mapping[str, object] | None = None,
    files: Mapping[str, str | bytes] | None = None,
    *,
    study: str | None = None,
    study_file: str | Path | None = None,
) -> Path:
    """Write ``summary.json`` (with a ``provenance`` block), figures and files atomically.

    Parameters
    ----------
    out_dir : target folder; replaced as a whole (its old contents are removed). A
        symbolic link to a folder stays a link: its target is replaced.
    summary : JSON-able mapping (dataclasses, numpy and NaN are converted)
    figures : ``{stem: matplotlib Figure}``, saved as ``<stem>.png`` (then closed)
    files : ``{file name: text or bytes}`` written beside the summary
    study, study_file : recorded in the provenance block

    Returns
    -------
    Path of the written folder (the resolved target).

    Raises
    ------
    NotADirectoryError : something other than a folder stands at ``out_dir``
        (nothing is written)
    """
    target = resolved(out_dir)
    data = {**summary, "provenance": provenance(study, study_file)}
    text = dumps(data)  # fails before anything touches the disk
    target.parent.mkdir(parents=True, exist_ok=True)
    with output_folder(out_dir) as tmp:
        (tmp / "summary.json").write_text(text)
        for stem, fig in (figures or {}).items():
            fig.savefig(tmp / f"{stem}.png", dpi=110, bbox_inches="tight")
            _close(fig)
        for name, content in (files or {}).items():
            mode = "wb" if isinstance(content, bytes) else "w"
            with open(tmp / name, mode) as fh:
                fh.write(content)
    return target


def _close(fig) -> None:
    import matplotlib.pyplot as plt

    plt.close(fig)


def read_summary(out_dir: str | Path) -> dict:
    """Read ``summary.json`` from a results folder."""
    path = Path(out_dir) / "summary.json"
    if not path.is_file():
        raise FileNotFoundError(f"no summary.json in {str(out_dir)!r}")
    return json.loads(path.read_text())


def read_topics(path: str | Path) -> dict:
    """Topics already in the JSON file at ``path`` ({} if absent).

    Raises ValueError (naming the file) for a folder, invalid JSON or a
    non-object, so a caller refuses to overwrite it.
    """
    path = Path(path)
    if not path.exists():
        return {}
    if not path.is_file():
        raise ValueError(f"{path} exists and is not a file")
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise ValueError(f"{path} is not valid JSON ({err}); not overwriting it") from None
    if not isinstance(data, dict):
        raise ValueError(f"{path} does not hold a JSON object; not overwriting it")
    return data


def merge_topic(path: str | Path, topic: str, block: Mapping) -> Path:
    """Replace ``topic`` in the JSON file at ``path`` (keeping other keys), via `write_file`."""
    path = Path(path)
    resolved(path).parent.mkdir(parents=True, exist_ok=True)
    data = read_topics(path)  # re-read right before writing: other topics may have landed
    data[topic] = block
    write_file(path, dumps(data))
    return resolved(path)


# ----------------------------------------------------------------------------- safe writes

T = TypeVar("T")
_TRIES = 100  # random temporary names tried before giving up (a clash is ~impossible)


def resolved(path: str | Path) -> Path:
    """``path`` with every symbolic link resolved (also a dangling last one), absolute."""
    return Path(os.path.realpath(path))


def _temp_name(folder: Path, name: str, suffix: str) -> Path:
    return folder / f".{name}.{secrets.token_hex(6)}{suffix}"


def _exclusive(folder: Path, name: str, suffix: str, create: Callable[[Path], T]) -> tuple[Path, T]:
    """``create(tmp)`` on a fresh random hidden name in ``folder``; returns (tmp, result)."""
    for _ in range(_TRIES):
        tmp = _temp_name(folder, name, suffix)
        try:
            return tmp, create(tmp)
        except FileExistsError:
            continue
    raise FileExistsError(f"no free temporary name for {name!r} in {str(folder)!r}")


def _stat(path: str | Path) -> os.stat_result | None:
    """What ``path`` leads to, following links as the kernel does (None: nothing yet).

    Following the path itself (not `resolved`) matters for magic links such as
    ``/dev/stdout`` -> ``/proc/self/fd/1`` -> ``pipe:[...]``, which only the kernel
    can follow.
    """
    try:
        return os.stat(path)
    except FileNotFoundError:
        return None


def output_file_problem(path: str | Path) -> str | None:
    """Why no file can be written at ``path`` (a phrase, without the path), or None.

    A new path or a regular file (also through a symbolic link) needs an existing,
    writable folder for the temporary sibling; a FIFO or device must be writable;
    a directory is refused.
    """
    try:
        st = _stat(path)
    except OSError as err:
        return f"cannot be examined ({err.strerror})"
    if st is not None and stat.S_ISDIR(st.st_mode):
        return "is a directory, expected a file name"
    if st is not None and not stat.S_ISREG(st.st_mode):
        return None if os.access(path, os.W_OK) else "is not writable"
    target = resolved(path)
    if not target.parent.is_dir():
        return f"folder {str(target.parent)!r} does not exist"
    if not os.access(target.parent, os.W_OK | os.X_OK):
        return f"folder {str(target.parent)!r} is not writable"
    return None


class PendingFile:
    """A file being written by `begin_file`: `commit` publishes it, `discard` drops it.

    Attributes
    ----------
    path : the path as given
    target : ``path`` with symbolic links resolved (what is written); ``path`` itself
        for a direct write
    handle : the open file object to write the content to
    direct : True when ``handle`` writes ``target`` itself (FIFO, device); False
        when it writes a temporary sibling renamed over ``target`` by `commit`
    """

    def __init__(self, path: Path, target: Path, handle: IO, temp: Path | None) -> None:
        self.path, self.target, self.handle, self._temp = path, target, handle, temp
        self.direct = temp is None

    def commit(self) -> Path:
        """Close the handle and put the content in place; returns ``target``."""
        self.handle.close()
        if self._temp is not None:
            try:
                old = os.stat(self.target)
            except FileNotFoundError:
                old = None  # new: the temporary file already has the umask's mode
            try:
                if old is not None and stat.S_ISREG(old.st_mode):
                    if (old.st_uid, old.st_gid) != (os.geteuid(), os.getegid()):
                        with suppress(PermissionError):  # only root may give files away
                            os.chown(self._temp, old.st_uid, old.st_gid)
                    os.chmod(self._temp, stat.S_IMODE(old.st_mode))  # after chown (clears suid)
                os.replace(self._temp, self.target)
            except BaseException:
                self._temp.unlink(missing_ok=True)
                raise
            self._temp = None
        return self.target

    def discard(self) -> None:
        """Close the handle and remove the temporary file (a direct write stays as written)."""
        self.handle.close()
        if self._temp is not None:
            self._temp.unlink(missing_ok=True)
            self._temp = None


def begin_file(
    path: str | Path,
    mode: str = "w",
    *,
    encoding: str | None = None,
    newline: str | None = None,
) -> PendingFile:
    """Open the file that will stand at ``path`` (rules in the module docstring).

    Parameters
    ----------
    path : the output path
    mode : ``"w"`` (text) or ``"wb"`` (bytes)
    encoding, newline : as for `open` (text mode only)

    Raises
    ------
    IsADirectoryError : a directory stands at ``path`` (nothing is written)
    OSError : the file or its temporary sibling cannot be created (naming ``path``)
    """
    if mode not in ("w", "wb"):
        raise ValueError(f"mode {mode!r}: must be 'w' or 'wb'")
    path = Path(path)
    st = _stat(path)
    if st is not None and stat.S_ISDIR(st.st_mode):
        raise IsADirectoryError(f"{path}: is a directory, expected a file name; nothing written")
    if st is not None and not stat.S_ISREG(st.st_mode):  # FIFO, device, ...: write it in place
        handle = open(path, mode, encoding=encoding, newline=newline)  # noqa: SIM115
        return PendingFile(path, path, handle, None)
    target = resolved(path)
    flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_CLOEXEC", 0)
    try:
        tmp, fd = _exclusive(target.parent, target.name, ".tmp", lambda t: os.open(t, flags, 0o666))
    except OSError as err:
        raise type(err)(err.errno, f"cannot write {path}: {err.strerror}", str(path)) from None
    try:
        handle = os.fdopen(fd, mode, encoding=encoding, newline=newline)
    except BaseException:
        os.close(fd)
        tmp.unlink(missing_ok=True)
        raise
    return PendingFile(path, target, handle, tmp)


@contextmanager
def open_output(
    path: str | Path,
    mode: str = "w",
    *,
    encoding: str | None = None,
    newline: str | None = None,
) -> Iterator[IO]:
    """``with open_output(path) as fh:`` write a whole file safely (see `begin_file`).

    The content is published when the block ends normally; an exception drops it
    (the old file, if any, is untouched, unless ``path`` is a FIFO or device).
    """
    pending = begin_file(path, mode, encoding=encoding, newline=newline)
    try:
        yield pending.handle
    except BaseException:
        pending.discard()
        raise
    pending.commit()


def write_file(path: str | Path, content: str | bytes) -> Path:
    """Write ``content`` (text or bytes) to ``path`` by `open_output`; returns the target."""
    with open_output(path, "wb" if isinstance(content, bytes) else "w") as fh:
        fh.write(content)
    return resolved(path)


def write_files(folder: str | Path, files: Mapping[str, str | bytes]) -> list[Path]:
    """Write ``{name: content}`` into ``folder``: every file complete, or none of them.

    Each file is written in full (to its temporary sibling) before any is renamed
    into place, so a failure while writing leaves nothing new behind (a FIFO or
    device among them is written directly). Returns ``folder / name`` per file.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise FileNotFoundError(f"folder {str(folder)!r} does not exist")
    pending: list[PendingFile] = []
    try:
        for name, content in files.items():
            pending.append(begin_file(folder / name, "wb" if isinstance(content, bytes) else "w"))
            pending[-1].handle.write(content)
        while pending:
            pending[0].commit()
            pending.pop(0)
    except BaseException:
        for p in pending:
            p.discard()
        raise
    return [folder / name for name in files]


@contextmanager
def output_folder(out_dir: str | Path, *, only_empty: bool = False) -> Iterator[Path]:
    """``with output_folder(out) as tmp:`` fill ``tmp``; it then replaces the folder ``out``.

    ``tmp`` is a new hidden sibling of ``out`` (resolved through symbolic links),
    made with ``os.mkdir(..., 0o777)`` so it has the umask's mode, or the mode of
    the folder it replaces. When the block ends normally the old folder (if any) is
    moved aside, ``tmp`` renamed to ``out`` and the old one removed; an exception
    removes ``tmp`` and leaves ``out`` as it was.

    Parameters
    ----------
    out_dir : the folder to write
    only_empty : replace an existing folder only while it is empty (one rename onto
        it, which the kernel refuses for a folder holding anything: nothing of it is
        ever removed)

    Raises
    ------
    NotADirectoryError : something other than a folder stands at ``out``
    OSError : (``only_empty``) the existing folder is not empty at the swap
    """
    out_dir = Path(out_dir)
    target = resolved(out_dir)
    if target.exists() and not target.is_dir():
        raise NotADirectoryError(f"{out_dir}: exists and is not a folder; not replacing it")
    tmp, _ = _exclusive(target.parent, target.name, "", lambda t: os.mkdir(t, 0o777))
    try:
        yield tmp
        _swap_in(tmp, target, only_empty)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def _swap_in(tmp: Path, target: Path, only_empty: bool) -> None:
    """Rename the folder ``tmp`` to ``target``, replacing a folder there (keeping its mode)."""
    try:
        old_mode = stat.S_IMODE(os.stat(target).st_mode)
    except FileNotFoundError:
        os.replace(tmp, target)
        return
    if not target.is_dir():
        raise NotADirectoryError(f"{target}: exists and is not a folder; not replacing it")
    os.chmod(tmp, old_mode)
    if only_empty:
        os.replace(tmp, target)  # rename(2) replaces an empty folder only (else ENOTEMPTY)
        return
    old = _temp_name(target.parent, target.name, ".old")
    os.replace(target, old)
    try:
        os.replace(tmp, target)
    except BaseException:
        os.replace(old, target)
        raise
    shutil.rmtree(old, ignore_errors=True)
