"""Shared test fixtures."""

from __future__ import annotations

import json
import os
import re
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


# Work units of the parallel run (``--dist loadgroup``, see pyproject.toml): a test file goes
# whole to one worker (its module fixtures and in-process caches are built once), except the
# tests named in SOLO, each a unit of its own, so that one file's slow tests do not queue
# behind each other on one core. A SOLO test uses no module fixture of its file.
SOLO = frozenset(
    {
        "test_identify.py::test_identify_study_quick",
        "test_identify.py::test_recovers_parameters_from_a_slow_sine",
        "test_identify.py::test_warns_when_friction_is_not_separable_from_a_fast_step",
        "test_identify.py::test_no_warning_escapes_when_disabled",
        "test_identify.py::test_cli_identify_on_a_csv",
        "test_mpc.py::test_mpc_compare_study_quick",
        "test_frequency.py::test_study_quick",
        "test_robust.py::test_robustness_study_quick",
        "test_tune.py::test_quick_study_smoke",
        "test_export_mpc.py::test_c_step_with_delay_compensation_matches_python",
        "test_export_mpc.py::test_measured_step_matches_the_python_estimator_and_rti_under_mismatch",
        "test_cli_linearize.py::test_linearize_writes_linearization_json",
        "test_tune_region.py::test_quick_robust_tuning_over_the_identified_region",
        "test_cylinder.py::test_closed_loop_step_matches_scipy_with_events",
        "test_tune_family.py::test_cylinder_nlp_is_solved_certified_and_stable",
        "test_custom_servo.py::test_custom_servo_study_simulates_linearises_and_reports",
        "test_design_cylinder.py::test_tune_from_here_on_the_cylinder_is_certified",
        "test_design_cylinder.py::test_the_pages_limit_without_quick_is_the_committed_studys",
        "test_mpc_cylinder.py::test_cylinder_study_quick",
        "test_identify_cylinder.py::test_identifies_friction_leakage_and_bulk_modulus_from_an_independent_record",  # noqa: E501
        "test_identify_cylinder.py::test_cli_identify_on_a_cylinder_csv",
        "test_robust_cylinder.py::test_robustness_study_quick_on_the_cylinder",
    }
)

# Seconds of the longest units (SOLO tests by node name, other files whole) from the suite's
# durations on the shared 2-core machine under a load of about 5 (relative figures: only
# their order is used; the test_identify and test_design_browser entries are those files'
# own runs after their tests were made cheaper). The units start longest first, so
# both cores stay busy to the end; xdist's own order (by test count) is off in pyproject.toml
# (``--no-loadscope-reorder``). Units not listed follow in collection order. The order
# decides only which worker runs a unit, never a result.
UNIT_SECONDS = {
    # re-measured 2026-12-20 (full run, load ~4, warm caches): the entries marked "(12-20)"
    "test_fresh_clone.py": 140,  # (12-20) only the tune_pd tests run again after the main job
    "test_design_browser.py": 80,  # (12-20)
    "test_identify.py::test_identify_study_quick": 25,  # (12-20)
    "test_export_mpc_cylinder.py": 80,  # one C build (module fixture) and four closed loops
    "test_mpc.py::test_mpc_compare_study_quick": 47,
    "test_export_mpc_default.py": 45,
    "test_benchmark.py": 44,
    "test_frequency.py::test_study_quick": 43,
    "test_design_server.py": 40,
    "test_export_mpc.py": 38,
    "test_robust.py::test_robustness_study_quick": 35,
    "test_mpc_measured.py": 34,
    "test_tune.py::test_quick_study_smoke": 60,  # (12-20)
    "test_identify.py": 32,
    "test_reproduce_paper.py": 32,
    "test_export_fmu.py": 31,
    "test_export_fmu_cylinder.py": 28,  # its three FMUs built once (module fixture): 11 s
    "test_export_mpc.py::test_measured_step_matches_the_python_estimator_and_rti_under_mismatch": 25,  # noqa: E501
    "test_identify.py::test_warns_when_friction_is_not_separable_from_a_fast_step": 24,
    "test_export_mpc.py::test_c_step_with_delay_compensation_matches_python": 24,
    "test_identify.py::test_recovers_parameters_from_a_slow_sine": 20,
    "test_export_fmu_api.py": 20,
    "test_deployable.py": 20,
    "test_report_builders.py": 18,
    "test_design.py": 18,
    "test_cli_linearize.py::test_linearize_writes_linearization_json": 18,
    "test_tune_region.py::test_quick_robust_tuning_over_the_identified_region": 17,
    "test_identify.py::test_no_warning_escapes_when_disabled": 16,
    "test_identify.py::test_cli_identify_on_a_csv": 16,
    "test_optimal.py": 16,
    # the family work's files (single-file runs on the same machine, load ~4)
    "test_tune_family.py::test_cylinder_nlp_is_solved_certified_and_stable": 45,
    "test_custom_servo.py::test_custom_servo_study_simulates_linearises_and_reports": 40,
    "test_family_limit.py": 20,
    "test_tune_family.py": 15,
    "test_batch_families.py": 13,
    "test_tune_cylinder_results.py": 10,
    "test_compiled_hybrid.py": 4,
    # the cylinder's design page (single-file run, load ~2; the tune job alone ~12-20 s)
    "test_design_cylinder.py::test_tune_from_here_on_the_cylinder_is_certified": 20,
    "test_design_cylinder.py::test_the_pages_limit_without_quick_is_the_committed_studys": 12,
    "test_design_cylinder.py": 12,
    # the cylinder NMPC (single-file run at a load of about 6)
    "test_mpc_cylinder.py::test_cylinder_study_quick": 42,
    "test_mpc_cylinder.py": 8,
    "test_cylinder.py::test_closed_loop_step_matches_scipy_with_events[5.0-0.5-0.05]": 15,
    "test_family_linear.py": 13,
    "test_design_security.py": 13,
    "test_robust.py": 11,
    "test_readme.py": 11,
    "test_cli.py": 10,
    "test_mpc.py": 10,
    "test_tune.py": 9,
    "test_time_optimal_study.py": 9,
    "test_frequency.py": 9,
    "test_hybrid.py": 8,
    "test_layout.py": 8,
    "test_simulate.py": 6,
    "test_tune_baseline.py": 6,
    "test_report.py": 5,
    "test_cylinder.py": 4,
    "test_metrics.py": 4,
    "test_qp.py": 4,
    "test_export_pd.py": 4,
    "test_export_pd_cylinder.py": 4,
    "test_hybrid_fast.py": 4,
    "test_cylinder.py::test_closed_loop_step_matches_scipy_with_events[8.0-0.3--0.05]": 4,
    # the cylinder's identification and robustness (single-file runs at a load of about 8,
    # scaled to the table's load of about 5)
    "test_identify_cylinder.py::test_identifies_friction_leakage_and_bulk_modulus_from_an_independent_record": 38,  # noqa: E501
    "test_robust_cylinder.py::test_robustness_study_quick_on_the_cylinder": 68,  # (12-20)
    "test_identify_cylinder.py::test_cli_identify_on_a_cylinder_csv": 48,  # (12-20)
    "test_identify_cylinder.py": 8,
    "test_robust_cylinder.py": 4,
}


def _unit(item) -> str:
    """The work unit of a test: its SOLO name (node name, parameters included) or its file."""
    file = item.path.name
    if f"{file}::{item.originalname}" in SOLO:
        return f"{file}::{item.name}"
    return file


# ``results/tune_pd`` named in a test module's source: the folder, not the cylinder's
# (``tune_pd_cylinder``), the region's or the study files (``tune_pd.py``, ``tune_pd.toml``).
TUNE_PD_NAMED = re.compile(r"(?<!\w)tune_pd(?![\w.])")


def names_tune_pd(path: Path) -> bool:
    """Whether the test module at ``path`` names the folder ``results/tune_pd``."""
    return TUNE_PD_NAMED.search(path.read_text()) is not None


def pytest_collection_modifyitems(config, items):
    """Mark tests that read ``results/``; group the tests into work units, longest first.

    A test that copies the committed tuning study (``make_study``) reads ``results/``. A
    ``committed`` test that uses ``make_study`` or whose module names ``results/tune_pd``
    is marked ``tune_pd`` too: the tests the main job can affect (run again after it by
    tests/test_fresh_clone.py). A test outside SOLO gets its file as its ``xdist_group``
    (see `SOLO`, `UNIT_SECONDS`).
    """
    named: dict[Path, bool] = {}
    for item in items:
        copies = "make_study" in getattr(item, "fixturenames", ())
        if copies:
            item.add_marker(pytest.mark.committed)
        if item.get_closest_marker("committed") is not None:
            if item.path not in named:
                named[item.path] = names_tune_pd(item.path)
            if copies or named[item.path]:
                item.add_marker(pytest.mark.tune_pd)
        unit = _unit(item)
        if unit == item.path.name:
            item.add_marker(pytest.mark.xdist_group(unit))
    items.sort(key=lambda item: -UNIT_SECONDS.get(_unit(item), 0))  # stable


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
