"""The README's two commands in order, on a fresh copy of the repository.

The main job (``python studies/tune_pd.py``) rewrites ``results/tune_pd``; every test
that reads it must still pass after it, since a new user runs the main job first and the
tests second. The copy is a ``git clone`` with the work tree's files laid over it
(tracked and new, not ignored), so the check covers the code under test, uncommitted
edits included, with the git metadata a clone has; ``PYTHONPATH`` points the study and
the tests at the copy's package.

Only the tests marked ``tune_pd`` run again on the copy, not every ``committed`` one:
the main job writes nothing but ``results/tune_pd`` (checked here: no other tracked
file changes), so a committed test of another folder (the cylinder's, the NMPC's C
export, the design pages' latency records) reads the same bytes on the copy as in this
session, which runs it anyway. tests/conftest.py marks ``tune_pd`` every committed test
that copies the tuning study (``make_study``) or whose module names the folder, which
covers reading it directly and comparing another result with it (results/mpc_compare's
and results/robustness's deployable gains are cited from it; the tests that compare
them, in tests/test_mpc_measured.py and tests/test_report_builders.py, name the
folder). `test_every_test_that_names_the_tuning_results_is_run_again` scans the
sources again, independently of that rule, so that none escapes it.
"""

from __future__ import annotations

import hashlib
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
    for rel in _listed(ROOT):
        src, dst = ROOT / rel, dest / rel
        if src.is_file():
            dst.parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src, dst)
        elif dst.is_file():  # deleted in the work tree, not yet committed
            dst.unlink()


def _listed(root: Path) -> list[str]:
    """The files of the work tree at ``root`` that git lists (tracked and new, not ignored)."""
    listed = subprocess.run(
        ["git", "-C", str(root), "ls-files", "-z", "--cached", "--others", "--exclude-standard"],
        capture_output=True,
        check=True,
    ).stdout.decode()
    return list(filter(None, listed.split("\0")))


def _digests(root: Path) -> dict[str, str]:
    """SHA-256 of each listed file of the work tree at ``root`` (by relative path)."""
    return {
        rel: hashlib.sha256((root / rel).read_bytes()).hexdigest()
        for rel in _listed(root)
        if (root / rel).is_file()
    }


def _files_with_tune_pd_tests(session: pytest.Session) -> list[str]:
    """The test files (relative paths) that hold this session's ``tune_pd`` tests; all of
    ``tests`` when the session collected none (this file run alone, say)."""
    files = {
        item.path.relative_to(ROOT).as_posix()
        for item in session.items
        if item.get_closest_marker("tune_pd") is not None
    }
    return sorted(files) or ["tests"]


def _mentions_the_folder(source: str) -> bool:
    """Whether ``source`` has ``tune_pd`` other than in the names of other studies' files
    and folders (a second reading of the rule in tests/conftest.py, by substitution)."""
    return "tune_pd" in re.sub(r"tune_pd(_cylinder|_region|\.py|\.toml)", "", source)


def test_every_test_that_names_the_tuning_results_is_run_again(request):
    """Every committed test whose module mentions ``tune_pd`` or that copies the tuning
    study is marked ``tune_pd``; those of the cylinder's results are not."""
    items = [i for i in request.session.items if i.get_closest_marker("committed") is not None]
    sources = {i.path: i.path.read_text() for i in items}
    for item in items:
        reads = _mentions_the_folder(sources[item.path]) or "make_study" in item.fixturenames
        assert (item.get_closest_marker("tune_pd") is not None) == reads, item.nodeid
    assert _mentions_the_folder('ROOT / "results" / "tune_pd" / "summary.json"')
    assert _mentions_the_folder("results/tune_pd/summary.json")
    assert not _mentions_the_folder('"results/tune_pd_cylinder", "studies/tune_pd.py"')
    conftest = (ROOT / "tests" / "conftest.py").read_text()
    assert 'ROOT / "results" / "tune_pd"' in conftest.split("def make_study")[1][:800]


@pytest.mark.slow
def test_main_job_then_the_committed_result_tests_pass(tmp_path, request):
    if shutil.which("git") is None or not (ROOT / ".git").exists():
        pytest.skip("needs the repository's git metadata to list its files")
    clone = tmp_path / "clone"
    _clone_worktree(clone)
    env = {**os.environ, "PYTHONPATH": str(clone), "MPLBACKEND": "Agg"}
    before = json.loads((clone / "results" / "tune_pd" / "summary.json").read_text())
    tree = _digests(clone)
    job = subprocess.run(
        [sys.executable, "studies/tune_pd.py", "--quiet"],
        cwd=clone, env=env, capture_output=True, text=True, timeout=1200,
    )  # fmt: skip
    assert job.returncode == 0, job.stdout + job.stderr
    after = json.loads((clone / "results" / "tune_pd" / "summary.json").read_text())
    assert after["provenance"]["date_utc"] != before["provenance"]["date_utc"]  # it did rewrite
    changed = sorted(set(tree.items()) ^ set(_digests(clone).items()))
    assert changed and all(rel.startswith("results/tune_pd/") for rel, _ in changed), changed
    # the tests of results/tune_pd only, so only the files that hold them are collected
    files = _files_with_tune_pd_tests(request.session)
    suite = subprocess.run(
        [sys.executable, "-m", "pytest", "-q", "-m", "tune_pd", "-n", "0", "-p",
         "no:cacheprovider", *files],
        cwd=clone, env=env, capture_output=True, text=True, timeout=1800,
    )  # fmt: skip
    tail = suite.stdout[-3000:]
    assert suite.returncode == 0, tail + suite.stderr[-2000:]
    assert " passed" in tail and " failed" not in tail, tail
    marked = sum(item.get_closest_marker("tune_pd") is not None
                 for item in request.session.items)  # fmt: skip
    passed = re.search(r"(\d+) passed", tail)
    assert passed and int(passed.group(1)) >= marked, tail  # this session's, at least
