"""The README's two commands in order, on a fresh copy of the repository.

The main job (``python studies/tune_pd.py``) rewrites ``results/tune_pd``; every test
that reads a committed result (marker ``committed``) must still pass after it, since a
new user runs the main job first and the tests second. The copy is a ``git clone`` with
the work tree's files laid over it (tracked and new, not ignored), so the check covers
the code under test, uncommitted edits included, with the git metadata a clone has;
``PYTHONPATH`` points the study and the tests at the copy's package.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _clone_worktree(dest: Path) -> None:
    """``git clone`` of the repository, then its work tree as it stands laid over it."""
    subprocess.run(["git", "clone", "-q", "--no-hardlinks", str(ROOT), str(dest)], check=True)
    listed = subprocess.run(
        ["git", "-C", str(ROOT), "ls-files", "-z", "--cached", "--others", "--exclude-standard"],
        capture_output=True,
        check=True,
    ).stdout.decode()
    for rel in filter(None, listed.split("\0")):
        src, dst = ROOT / rel, dest / rel
        if src.is_file():
            dst.parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src, dst)
        elif dst.is_file():  # deleted in the work tree, not yet committed
            dst.unlink()


def _files_with_committed_tests(session: pytest.Session) -> list[str]:
    """The test files (relative paths) that hold this session's ``committed`` tests; all of
    ``tests`` when the session collected none (this file run alone, say)."""
    files = {
        item.path.relative_to(ROOT).as_posix()
        for item in session.items
        if item.get_closest_marker("committed") is not None
    }
    return sorted(files) or ["tests"]


@pytest.mark.slow
def test_main_job_then_the_committed_result_tests_pass(tmp_path, request):
    if shutil.which("git") is None or not (ROOT / ".git").exists():
        pytest.skip("needs the repository's git metadata to list its files")
    clone = tmp_path / "clone"
    _clone_worktree(clone)
    env = {**os.environ, "PYTHONPATH": str(clone), "MPLBACKEND": "Agg"}
    before = json.loads((clone / "results" / "tune_pd" / "summary.json").read_text())
    job = subprocess.run(
        [sys.executable, "studies/tune_pd.py", "--quiet"],
        cwd=clone, env=env, capture_output=True, text=True, timeout=1200,
    )  # fmt: skip
    assert job.returncode == 0, job.stdout + job.stderr
    after = json.loads((clone / "results" / "tune_pd" / "summary.json").read_text())
    assert after["provenance"]["date_utc"] != before["provenance"]["date_utc"]  # it did rewrite
    # the committed tests only, so only the files that hold them are collected
    files = _files_with_committed_tests(request.session)
    suite = subprocess.run(
        [sys.executable, "-m", "pytest", "-q", "-m", "committed", "-n", "0", "-p",
         "no:cacheprovider", *files],
        cwd=clone, env=env, capture_output=True, text=True, timeout=1800,
    )  # fmt: skip
    tail = suite.stdout[-3000:]
    assert suite.returncode == 0, tail + suite.stderr[-2000:]
    assert " passed" in tail and " failed" not in tail, tail
    committed = sum(item.get_closest_marker("committed") is not None
                    for item in request.session.items)  # fmt: skip
    passed = re.search(r"(\d+) passed", tail)
    assert passed and int(passed.group(1)) >= committed, tail  # this session's, at least
