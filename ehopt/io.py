"""Results on disk: JSON-safe conversion, provenance, atomic writes, topic files.

Every study writes ``results/<study>/`` through `write_results`, which builds
the whole folder in a temporary sibling and swaps it into place, so a failed
run never leaves a half-written result behind.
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
import subprocess
import sys
import tempfile
from collections.abc import Mapping
from pathlib import Path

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
    out_dir : target folder; replaced as a whole (its old contents are removed)
    summary : JSON-able mapping (dataclasses, numpy and NaN are converted)
    figures : ``{stem: matplotlib Figure}``, saved as ``<stem>.png`` (then closed)
    files : ``{file name: text or bytes}`` written beside the summary
    study, study_file : recorded in the provenance block

    Returns
    -------
    Path of the written folder.
    """
    out_dir = Path(out_dir).resolve()
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    data = {**summary, "provenance": provenance(study, study_file)}
    text = dumps(data)  # fails before anything touches the disk
    tmp = _new_folder(out_dir.parent, f".{out_dir.name}.")
    try:
        (tmp / "summary.json").write_text(text)
        for stem, fig in (figures or {}).items():
            fig.savefig(tmp / f"{stem}.png", dpi=110, bbox_inches="tight")
            _close(fig)
        for name, content in (files or {}).items():
            mode = "wb" if isinstance(content, bytes) else "w"
            with open(tmp / name, mode) as fh:
                fh.write(content)
        if out_dir.exists():
            old = out_dir.with_name(f".{out_dir.name}.old")
            shutil.rmtree(old, ignore_errors=True)
            os.replace(out_dir, old)
            os.replace(tmp, out_dir)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, out_dir)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out_dir


def _new_folder(parent: Path, prefix: str) -> Path:
    """A new empty folder ``parent/prefix<random>`` with the umask's permissions.

    (`tempfile.mkdtemp` makes it 0o700, and the results folder it becomes would keep
    that: unreadable to the user's group, unlike every folder they make themselves.)
    """
    for _ in range(100):
        path = parent / f"{prefix}{secrets.token_hex(6)}"
        try:
            path.mkdir()  # mode 0o777 minus the umask
        except FileExistsError:
            continue
        return path
    raise FileExistsError(f"no free temporary folder name {prefix}* in {parent}")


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
    """Replace ``topic`` in the JSON file at ``path`` (keeping other keys), atomically."""
    path = Path(path).resolve()
    path.parent.mkdir(parents=True, exist_ok=True)
    data = read_topics(path)  # re-read right before writing: other topics may have landed
    data[topic] = block
    text = dumps(data)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    try:
        with os.fdopen(fd, "w") as fh:
            fh.write(text)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path
