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


def pytest_collection_modifyitems(config, items):
    """A test that copies the committed tuning study (``make_study``) reads ``results/``."""
    for item in items:
        if "make_study" in getattr(item, "fixturenames", ()):
            item.add_marker(pytest.mark.committed)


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
