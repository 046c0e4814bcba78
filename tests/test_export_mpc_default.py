"""The default NMPC export is the measured-output NMPC, and it holds its bound on the rig's sensors.

``ehopt export mpc --out DIR`` with no other option, run once from the repository
root (results/mpc_compare is there and is read as the default ``--study``) and
once from an empty directory (ehopt's defaults: `ehopt.mpc.measured_study.ROBUST`,
the deployable loop's sensors, delay 1): the header says measured-output, the
delay is 1 sample, and the compiled ``ehopt_mpc_step_measured`` keeps the
overshoot <= 0.1 % on the step up 1 rad and the step down 0.65 rad on the exact
plant through the rig's loop (12-bit converters, sensor noise, one sample of
computation delay: `ehopt.mpc.measured_study.run_measured`, 0.3 s, noise draw 1
as tests/test_mpc_measured.py), at nominal parameters and on every mismatch
case of mpc_compare (`mismatch_plants`: Le, Tc, Kh +-30 %, cold and hot oil).
Measured: 0 % in all 36 runs (the full-state settings' measured step, as the
old default export shipped it, overshoots by up to 4.7 % in the same runs, 2.7 %
at nominal parameters).
Which settings the CLI reads (study, defaults, --no-study) is checked without
generating code.
"""

import json
import shutil
from pathlib import Path

import pytest

import ehopt.export.mpc as mpc_export
from ehopt.cli import main
from ehopt.cli.app import build_parser
from ehopt.cli.common import UsageError
from ehopt.cli.export_mpc import _settings
from ehopt.export.mpc import c_compiler
from ehopt.export.mpc_runtime import CompiledNMPC
from ehopt.model import references as refs
from ehopt.model.implementation import DEPLOYABLE
from ehopt.model.presets import load_preset
from ehopt.model.uncertainty import load_uncertainty
from ehopt.mpc.measured import rig_implementation
from ehopt.mpc.measured_study import OVERSHOOT_LIMIT_PCT, STEPS, mismatch_plants, run_measured

ROOT = Path(__file__).resolve().parents[1]
PAPER = load_preset("paper")
DT = 2e-3
RIG = rig_implementation(DEPLOYABLE, DT, 1)
PLANTS = {
    "nominal": PAPER,
    **{c: p for c, (p, _) in mismatch_plants(PAPER, load_uncertainty("uncertainty")).items()},
}
FOLDERS = ("study", "defaults")


def _build_reusing(first: Path):
    """`ehopt.export.mpc.build` that starts from ``first``'s compiled ``ehopt_mpc_gen.o`` when
    the generated code is byte-identical: make then compiles the driver, the QP solver and
    the example and links (seconds instead of ~50 s for the generated code)."""
    real = mpc_export.build

    def build(folder: Path, **kwargs) -> Path:
        gen = "ehopt_mpc_gen.c"
        if (folder / gen).read_bytes() == (first / gen).read_bytes():
            shutil.copyfile(first / "ehopt_mpc_gen.o", folder / "ehopt_mpc_gen.o")  # newer
        return real(folder, **kwargs)

    return build


@pytest.fixture(scope="module")
def default_exports(tmp_path_factory):
    """``ehopt export mpc --out DIR`` from the repository root and from an empty directory.

    The second build reuses the first's object of the generated code when it is the same
    (`test_defaults_are_the_study_s_measured_nmpc` checks that it is).
    """
    if c_compiler() is None:
        pytest.skip("no gcc/make: cannot build the C folder")
    base = tmp_path_factory.mktemp("default_export")
    empty = base / "empty"
    empty.mkdir()
    out = {"study": base / "study", "defaults": base / "defaults"}
    with pytest.MonkeyPatch.context() as mp:
        mp.chdir(ROOT)
        assert main(["export", "mpc", "--out", str(out["study"])]) == 0
        mp.chdir(empty)
        mp.setattr(mpc_export, "build", _build_reusing(out["study"]))
        assert main(["export", "mpc", "--out", str(out["defaults"])]) == 0
    return out


@pytest.mark.parametrize("which", FOLDERS)
def test_default_export_is_the_measured_output_nmpc(default_exports, which):
    folder = default_exports[which]
    header = (folder / "ehopt_mpc.h").read_text()
    assert " * NMPC:     measured-output" in header
    assert "#define EHOPT_MPC_MEASURED 1" in header
    assert " * Delay:    1 sample(s) of computation delay compensated (Ts = 2 ms)" in header
    assert "y[2] = load angle theta_load [rad], motor speed omega [rad/s]" in header
    assert "no load-pressure sensor" in header
    settings = header[header.index(" * Settings:") : header.index(" * Delay:")]
    if which == "study":
        assert "measured-output NMPC of results/mpc_compare" in settings
        assert "read as the default --study" in settings
    else:
        assert "ehopt's default configuration" in settings and "no study" in settings
    for decl in (
        "int  ehopt_mpc_step_measured(const double y[2], const double *ref, double *u);",
        "int  ehopt_mpc_delay_samples(void);",
        "int  ehopt_mpc_horizon(void);",
    ):
        assert decl in header
    c = CompiledNMPC(folder / "libehopt_mpc.so", refs.step(1.0), measured=True)
    assert c.has_measured and (c.N, c.dt) == (20, DT)
    assert c.lib.ehopt_mpc_delay_samples() == 1 and c.delay == 1


def test_defaults_are_the_study_s_measured_nmpc(default_exports):
    """Same generated code (model, tightened bound, estimator); the PD fallback may differ."""
    gen = [(default_exports[w] / "ehopt_mpc_gen.c").read_text() for w in FOLDERS]
    assert gen[0] == gen[1], "results/mpc_compare's measured NMPC is no longer the defaults'"
    summary = json.loads((ROOT / "results/mpc_compare/summary.json").read_text())
    config = (default_exports["study"] / "ehopt_mpc_config.h").read_text()
    assert f"#define EHOPT_MPC_KP {float(summary['pd_gains']['kp'])!r}" in config


@pytest.mark.parametrize("which", FOLDERS)
@pytest.mark.parametrize("case", list(PLANTS))
def test_default_export_holds_the_bound_on_the_rig_s_sensors(default_exports, which, case):
    lib = default_exports[which] / "libehopt_mpc.so"
    for sc, amp in STEPS.items():
        ref = refs.step(amp)
        res = run_measured(CompiledNMPC(lib, ref, measured=True), PLANTS[case], ref, 0.3, RIG, 1)
        step = res.metrics["step"]
        assert res.failures == 0 and step["rose"], (which, case, sc, step)
        assert step["overshoot_pct"] <= OVERSHOOT_LIMIT_PCT, (which, case, sc, step)


def _cli_settings(*extra: str):
    return _settings(build_parser().parse_args(["export", "mpc", "--out", "unused", *extra]))


@pytest.mark.parametrize(
    "cwd, extra, study, nmpc, delay",
    [
        ("root", [], True, "measured-output", 1),
        ("root", ["--nmpc", "full-state"], True, "full-state", 0),
        ("root", ["--no-study"], False, "measured-output", 1),
        ("root", ["--set", "Tc=0"], False, "measured-output", 1),
        ("root", ["--preset", "paper"], False, "measured-output", 1),
        ("empty", [], False, "measured-output", 1),
        ("empty", ["--nmpc", "full-state", "--delay-samples", "2"], False, "full-state", 2),
    ],
)
def test_which_settings_the_export_reads(tmp_path, monkeypatch, cwd, extra, study, nmpc, delay):
    """results/mpc_compare in the current directory is the default --study, unless
    --no-study, --preset or --set says otherwise; --nmpc picks the NMPC of either."""
    monkeypatch.chdir(ROOT if cwd == "root" else tmp_path)
    settings, option = _cli_settings(*extra)
    assert settings.nmpc == nmpc and settings.config.delay_samples == delay
    assert (settings.estimator is not None) == (nmpc == "measured-output")
    assert settings.config.ocp.lead == pytest.approx(0.02 if nmpc == "measured-output" else 4e-3)
    assert bool(option) == study
    assert ("results/mpc_compare" in settings.source) == study
    if "--set" in extra:
        assert settings.params.Tc == 0.0


def test_a_default_study_folder_without_summary_is_an_error(tmp_path, monkeypatch):
    (tmp_path / "results" / "mpc_compare").mkdir(parents=True)
    monkeypatch.chdir(tmp_path)
    with pytest.raises(UsageError, match=r"results/mpc_compare \(the default.*no summary.json"):
        _cli_settings()
    settings, option = _cli_settings("--no-study")
    assert option == "" and settings.nmpc == "measured-output"


def test_a_study_without_the_measured_nmpc_is_refused_for_it(tmp_path):
    """A study from before the measured-output NMPC: its full-state NMPC only, said so."""
    summary = json.loads((ROOT / "results/mpc_compare/summary.json").read_text())
    del summary["measured"]
    (tmp_path / "summary.json").write_text(json.dumps(summary))
    with pytest.raises(UsageError, match=r"--study .*: summary.json has no 'measured' block"):
        _cli_settings("--study", str(tmp_path))
    settings, _ = _cli_settings("--study", str(tmp_path), "--nmpc", "full-state")
    assert settings.nmpc == "full-state" and settings.config.delay_samples == 0
