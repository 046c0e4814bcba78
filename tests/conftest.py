"""Shared test fixtures."""

from __future__ import annotations

import json
import os
import stat
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="session")
def make_study():
    """``make_study(folder, implementation=None) -> folder``: a copy of the saved tuning study.

    The committed ``results/tune_pd`` summary (both designs, ``pd`` and ``deployable``),
    with the deployable design's implementation table replaced by ``implementation``
    when one is given (the gains kept).
    """

    def make(folder: Path, implementation: dict | None = None) -> Path:
        summary = json.loads((ROOT / "results" / "tune_pd" / "summary.json").read_text())
        if implementation is not None:
            summary["deployable"]["implementation"] = implementation
        folder.mkdir(parents=True, exist_ok=True)
        (folder / "summary.json").write_text(json.dumps(summary))
        return folder

    return make


# The files that take longest (measured, seconds on the 2-core machine), run first: with
# ``--dist loadfile`` each file goes whole to the next free worker in collection order, so
# starting the long ones first keeps both cores busy to the end (longest-first scheduling).
# The order decides only which worker runs a file, never a result.
SLOW_FILES = (
    "test_mpc.py",
    "test_identify.py",
    "test_tune.py",
    "test_fresh_clone.py",
    "test_robust.py",
    "test_export_mpc.py",
    "test_design_browser.py",
    "test_export_mpc_default.py",
    "test_benchmark.py",
    "test_reproduce_paper.py",
    "test_tune_region.py",
    "test_design.py",
)


def pytest_collection_modifyitems(config, items):
    """Mark tests that read ``results/``; put the slowest files first (see `SLOW_FILES`).

    A test that copies the committed tuning study (``make_study``) reads ``results/``.
    """
    for item in items:
        if "make_study" in getattr(item, "fixturenames", ()):
            item.add_marker(pytest.mark.committed)
    rank = {name: i for i, name in enumerate(SLOW_FILES)}
    items.sort(key=lambda item: rank.get(item.path.name, len(SLOW_FILES)))  # stable


def _null_is_the_device() -> bool:
    return stat.S_ISCHR(os.stat(os.devnull).st_mode)


def pytest_sessionfinish(session, exitstatus):
    """Fail the run if anything replaced the null device (writing a result over it as root
    once left a regular file there, which broke apt and every later ``> /dev/null``)."""
    if hasattr(session.config, "workerinput"):  # an xdist worker: the controller checks
        return
    if not _null_is_the_device():
        session.exitstatus = 1
        print(f"\nERROR: {os.devnull} is no longer a character device after the tests")
