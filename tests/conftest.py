"""Shared test fixtures."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from ehopt.model.implementation import DEPLOYABLE

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="session")
def make_study():
    """``make_study(folder, implementation=None) -> folder``: a tuning study with both designs.

    The saved ``results/tune_pd`` summary plus a ``deployable`` design (0.8 Kp, the same
    Kd, `DEPLOYABLE` or the given implementation table), as ``summary["deployable"]``
    will hold it once the tuning study writes one.
    """

    def make(folder: Path, implementation: dict | None = None) -> Path:
        summary = json.loads((ROOT / "results" / "tune_pd" / "summary.json").read_text())
        summary["deployable"] = {
            "kp": 0.8 * summary["pd"]["kp"],
            "kd": summary["pd"]["kd"],
            "implementation": implementation or DEPLOYABLE.to_dict(),
            "certified": True,
        }
        folder.mkdir(parents=True, exist_ok=True)
        (folder / "summary.json").write_text(json.dumps(summary))
        return folder

    return make
