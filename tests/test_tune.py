"""PD tuning: shooting integrator, exact sensitivities, the NLP, certification, study files."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import casadi as ca
import control as ct
import numpy as np
import pytest
from scipy.optimize import brentq

from ehopt.linear.linearization import closed_loop, linearize, loop_margins, reference_path
from ehopt.linear.rotary.operating_points import OperatingSpec
from ehopt.model.family import Smoothing
from ehopt.model.implementation import Implementation
from ehopt.model.presets import load_preset
from ehopt.model.references import step
from ehopt.sim.closed_loop import simulate
from ehopt.sim.metrics import step_metrics
from ehopt.sim.shooting import N_THETA, PAIRS, shooter, simulate_fixed_step, widths_vector
from ehopt.tuning.certification import certify
from ehopt.tuning.gains import (
    Scenario,
    TuneError,
    TuneOptions,
    solve_gains,
    stall_error_bound,
    stall_voltage,
)
from ehopt.tuning.study import QUICK_MESH
from ehopt.tuning.study_file import (
    DEFAULT_STUDY_TOML,
    StudyError,
    default_study,
    load_study,
    parse_study,
)

ROOT = Path(__file__).resolve().parents[1]
PAPER = load_preset("paper")


# ----------------------------------------------------------------------------- integrator


@pytest.mark.parametrize(
    ("kp", "kd", "amp", "factor", "tol", "rise_tol"),
    [(3.0, 2.5, 1.0, 1.0, 2e-5, 2e-6), (30.0, 19.0, -0.65, 0.1, 2e-4, 2e-5)],
)
def test_rodas3_matches_cvodes_on_the_smooth_model(kp, kd, amp, factor, tol, rise_tol):
    """Fixed-step RODAS3 at 0.5 ms against CVODES (rtol 1e-11) on the same smooth model."""
    sm = Smoothing().scaled(factor)
    ref = simulate(PAPER, kp, kd, step(amp), 1.0, dt=5e-4, smoothing=sm, rtol=1e-11, atol=1e-12)
    r = simulate_fixed_step(PAPER, kp, kd, amp, 1.0, sm, h=5e-4)
    assert np.allclose(r.t, ref.t)
    assert np.max(np.abs(r.position - ref.position)) < tol * abs(amp)
    m, mr = step_metrics(r.t, r.position, amp), ref.step_metrics()
    assert m.rise_time_s == pytest.approx(mr.rise_time_s, abs=rise_tol)
    assert m.overshoot_pct == pytest.approx(mr.overshoot_pct, abs=0.01)


def test_rodas3_stays_stable_where_rk4_diverges():
    """Stiffness (pressure mode ~1e4 rad/s, more at Ps = 40 bar): the reason for RODAS3.

    RK4 is stable for h < 2.8/|lambda|; at 0.25 ms it blows up, RODAS3 is fine at 1 ms.
    """
    params, sm = PAPER.with_(Ps=4e6), Smoothing()
    ref = simulate(params, 8.0, 6.0, step(1.0), 0.5, dt=5e-4, smoothing=sm, rtol=1e-10, atol=1e-11)
    rk4 = simulate_fixed_step(params, 8.0, 6.0, 1.0, 0.5, sm, h=2.5e-4, scheme="rk4")
    ros = simulate_fixed_step(params, 8.0, 6.0, 1.0, 0.5, sm, h=1e-3, scheme="rodas3")
    with np.errstate(invalid="ignore", over="ignore"):
        err_rk4 = np.max(np.abs(rk4.position[::2] - ref.position))
    err_ros = np.max(np.abs(ros.position - ref.position[::2]))
    assert not (err_rk4 < 1e-3)  # diverged (or NaN) at 0.2 ms
    assert err_ros < 2e-4  # fine at 1 ms


def _theta_step(sh, z, h, dh, kp, kd, amp, p, w, d):
    """Plain step with theta = (kp, kd, *) perturbed by d (h moves as h + dh.d)."""
    return np.asarray(
        sh.functions["step"](z, h + float(dh @ d), amp, kp + d[0], kd + d[1], p, w)
    ).ravel()


def test_sensitivity_steps_are_exact_derivatives_of_the_map():
    """First and second derivatives carried by sens1/sens2 vs central differences (20 steps)."""
    sh = shooter("rodas3", jit=False)
    p, w = PAPER.to_vector(), widths_vector(Smoothing())
    kp, kd, amp, h, n = 20.0, 12.0, 1.0, 4e-4, 20
    dh = np.array([0.0, 0.0, 1.0, 0.5]) * h  # h depends on two time-like directions

    def run(d):
        z = np.zeros(4)
        for _ in range(n):
            z = _theta_step(sh, z, h, dh, kp, kd, amp, p, w, d)
        return z

    za = np.zeros(sh.state_size(2))
    for _ in range(n):
        za = np.asarray(sh.functions["sens2"](za, h, dh, amp, kp, kd, p, w)).ravel()
    za1 = np.zeros(sh.state_size(1))
    for _ in range(n):
        za1 = np.asarray(sh.functions["sens1"](za1, h, dh, amp, kp, kd, p, w)).ravel()
    S = za[4 : 4 + 4 * N_THETA].reshape(N_THETA, 4).T
    Q = za[4 + 4 * N_THETA :].reshape(len(PAIRS), 4).T
    assert np.allclose(za1[4:], za[4 : 4 + 4 * N_THETA], rtol=1e-12, atol=1e-14)
    assert np.allclose(run(np.zeros(4)), za[:4], rtol=1e-13, atol=1e-15)
    eps = np.array([1e-4, 1e-4, 1e-4, 1e-4])
    for a in range(N_THETA):
        e = np.zeros(4)
        e[a] = eps[a]
        fd = (run(e) - run(-e)) / (2 * eps[a])
        assert np.allclose(S[:, a], fd, rtol=1e-5, atol=1e-9 * np.max(np.abs(S)))
    for k, (a, b) in enumerate(PAIRS):
        ea, eb = np.zeros(4), np.zeros(4)
        ea[a], eb[b] = eps[a], eps[b]
        fd = (run(ea + eb) - run(ea - eb) - run(-ea + eb) + run(-ea - eb)) / (4 * eps[a] * eps[b])
        assert np.allclose(Q[:, k], fd, rtol=2e-3, atol=1e-6 * np.max(np.abs(Q)))


# ----------------------------------------------------------------------------- analytic facts


@pytest.mark.parametrize(("kp", "kd"), [(3.0, 3.0), (10.0, 10.0), (26.0, 17.0)])
def test_exact_final_error_never_exceeds_the_stall_bound(kp, kd):
    """At rest the exact plant stays stuck iff |u| <= stall_voltage: |e_rest| <= the bound.

    At t_final the motor may still creep towards that point (slip mode, drive
    torque just above Tc), so the error there may exceed the bound by a hair.
    """
    for amp in (1.0, -0.65):
        m = simulate(PAPER, kp, kd, step(amp), 1.0).step_metrics()
        bound = 100 * stall_error_bound(PAPER, kp) / abs(amp)
        assert 0 <= m.final_error_pct <= bound * (1 + 1e-3)
    # a slow approach stops right at the bound: the motor sticks as soon as it can
    m = simulate(PAPER, 3.0, 3.0, step(1.0), 1.0).step_metrics()
    assert m.final_error_pct == pytest.approx(100 * stall_error_bound(PAPER, 3.0), rel=0.02)


def test_stall_voltage_formula():
    """Tc*Le/(Vm*|Kx|*sqrt(1 - Tc/(Vm*Ps))) + beta; zero without friction."""
    p = PAPER
    expect = p.Tc * p.Le / (p.Vm * abs(p.Kx) * math.sqrt(1 - p.Tc / (p.Vm * p.Ps)))
    assert stall_voltage(p) == pytest.approx(expect, rel=1e-14)
    assert stall_voltage(p) > p.breakaway_voltage  # the sqrt load factor
    assert stall_voltage(p.with_(Tc=0.0, beta=0.05)) == pytest.approx(0.05)


# ----------------------------------------------------------------------------- the NLP

LINEAR = PAPER.with_(Tc=0.0, u_max=100.0)  # friction-free; 0.01 rad never saturates


def _critical_kd(params, kp: float, guess: float) -> float:
    """Kd at which the dominant closed-loop pair of the linearised loop is a double pole."""

    def gap(kd):
        poles = np.linalg.eigvals(closed_loop(plant, kp, kd).A)
        a, b = sorted(poles, key=lambda z: -z.real)[:2]
        imag = max(abs(a.imag), abs(b.imag))
        return abs(a.real - b.real) if imag < 1e-9 else -imag

    plant = linearize(params, OperatingSpec(name="nominal"))
    return brentq(gap, 0.7 * guess, 1.3 * guess, xtol=1e-12)


def test_nlp_recovers_critical_damping_on_the_linear_loop():
    """Linear, friction-free, unsaturated loop with Kp <= 1: fastest no-overshoot Kd.

    Rise time falls with Kp, so Kp sits at its bound; for fixed Kp the dominant
    pair moves from real to complex as Kd decreases, and the fastest response
    without overshoot is at critical damping. Dominant-pair model (valve lag
    and compressibility neglected, leakage dominant): omega = Kv*Vx/(1 + Tm s)
    with Kv = |Kx|*Vm/(Vm^2 + Le*B), Tm = Le*J/(Vm^2 + Le*B); characteristic
    ``Tm s^2 + (1 + |Ka| Kd Kt Kv) s + |Ka| Kp Ks Kv/n``, critical at
    ``Kd = (2 sqrt(Tm |Ka| Kp Ks Kv/n) - 1)/(|Ka| Kt Kv)``. The full linearised
    4th-order loop moves that by ~2 % (the valve lag); the NLP must land on the
    full model's critical Kd from the underdamped side by at most the width over
    which exp(-pi zeta/sqrt(1-zeta^2)) is below the integrator's resolution.
    """
    p = LINEAR
    kv = abs(p.Kx) * p.Vm / (p.Vm**2 + p.Le * p.B)
    tm = p.Le * p.J / (p.Vm**2 + p.Le * p.B)
    k_loop = abs(p.Ka) * 1.0 * p.Ks * kv / p.n
    kd_2nd = (2 * math.sqrt(tm * k_loop) - 1) / (abs(p.Ka) * p.Kt * kv)
    kd_crit = _critical_kd(p, 1.0, kd_2nd)
    assert kd_crit == pytest.approx(kd_2nd, rel=0.05)
    opts = TuneOptions(
        phase_margin_deg=None,
        width_factors=(1.0,),
        kp_initial=0.5,
        kd_initial=2.0,
        kp_max=1.0,
        kd_max=10.0,
        tie_break=0.0,
        mesh=QUICK_MESH,
    )
    r = solve_gains([Scenario("linear", 0.01, 1.5, p)], opts)
    assert r.success
    assert r.kp == pytest.approx(1.0, rel=1e-6)
    assert 0.96 * kd_crit <= r.kd <= kd_crit * (1 + 1e-6)
    # independent check on the linear model (python-control): no overshoot, same rise time
    t = np.linspace(0.0, 1.5, 15001)
    y = ct.step_response(reference_path(linearize(p, OperatingSpec(name="nominal")), r.kp, r.kd), t)
    m = step_metrics(t, np.asarray(y.outputs).ravel(), 1.0)
    assert m.overshoot_pct < 1e-3
    assert r.rise_time_s[0] == pytest.approx(m.rise_time_s, rel=5e-3)
    assert any("no overshoot" in a for a in r.active)


def test_phase_margin_constraint_holds_at_the_optimum():
    """PM >= 60 deg in the NLP is the PM python-control finds on the same linearisation."""
    opts = TuneOptions(phase_margin_deg=60.0, width_factors=(1.0,), mesh=QUICK_MESH, tol=1e-7)
    r = solve_gains([Scenario("up", 1.0, 1.0, PAPER)], opts)
    m = loop_margins(PAPER, r.kp, r.kd)
    assert m.phase_margin_deg >= 60.0 - 1e-3
    if any("phase margin" in a for a in r.active):
        assert m.phase_margin_deg == pytest.approx(60.0, abs=1e-3)
        assert r.crossover_rad_s[0] == pytest.approx(m.gain_crossover_rad_s, rel=1e-5)


def test_solver_failure_reports_status_and_last_iterate():
    opts = TuneOptions(width_factors=(1.0,), mesh=QUICK_MESH, max_iter=2)
    sc = [Scenario("up", 1.0, 1.0, PAPER)]
    with pytest.raises(TuneError, match="Maximum_Iterations_Exceeded") as info:
        solve_gains(sc, opts)
    res = info.value.result
    assert not res.success and res.status == "Maximum_Iterations_Exceeded"
    assert res.iterations == 2 and math.isfinite(res.kp) and res.active == ()
    assert not solve_gains(sc, opts, raise_on_failure=False).success


# ----------------------------------------------------------------------------- certification


def test_certification_catches_an_overshooting_design():
    sc = [Scenario("up", 1.0, 1.0, PAPER), Scenario("down", -0.65, 1.0, PAPER)]
    cert = certify(
        sc, 5.0, 3.0, final_error_pct=1.0, certify_overshoot_pct=0.01, smoothing=Smoothing()
    )
    assert not cert.passed
    up = cert.checks[0]
    assert not up.passed and up.exact.overshoot_pct > 3.0
    assert any("exact overshoot" in r for r in cert.reasons)


def test_certification_catches_the_stall_and_passes_a_good_design():
    sc = [Scenario("down", -0.65, 1.0, PAPER)]
    kw = {"final_error_pct": 1.0, "certify_overshoot_pct": 0.01, "smoothing": Smoothing()}
    bad = certify(sc, 1.5, 2.0, **kw)  # stall bound 2 % of the 0.65 rad step
    assert not bad.passed and any("final error" in r for r in bad.reasons)
    good = certify(sc, 10.0, 10.0, **kw)
    assert good.passed and good.reasons == []


# ----------------------------------------------------------------------------- study files


def test_default_study_is_the_example_file():
    assert (ROOT / "studies" / "tune_pd.toml").read_text() == DEFAULT_STUDY_TOML
    a, b = default_study(), load_study(ROOT / "studies" / "tune_pd.toml")
    assert a.scenarios == b.scenarios and a.options == b.options
    assert [s.amplitude for s in a.scenarios] == [1.0, -0.65]


_OK = """
[[scenarios]]
name = "up"
amplitude = 1.0
t_final = 1.0
"""


@pytest.mark.parametrize(
    ("text", "needle"),
    [
        (_OK + "\n[tolerances]\nfinal_error_pct = -1.0\n", "tolerances.final_error_pct = -1"),
        (_OK + "\n[tolerances]\novershoot_pct = -0.1\n", "tolerances.overshoot_pct = -0.1"),
        (
            _OK + "\n[tolerances]\nfinal_errror_pct = 1.0\n",
            "unknown key tolerances.final_errror_pct",
        ),
        (_OK + "\n[solver]\nx = 1\n", "unknown section [solver]"),
        (_OK.replace("t_final = 1.0", "t_final = 0.05"), "scenarios[0].t_final = 0.05"),
        (_OK.replace("t_final = 1.0", "t_final = 1.0\ncolour = 3"), "scenarios[0].colour"),
        (_OK.replace("amplitude = 1.0", "amplitude = 0.0"), "scenarios[0].amplitude = 0"),
        (_OK.replace("amplitude = 1.0", 'amplitude = "big"'), "scenarios[0].amplitude = 'big'"),
        (_OK + "parameters = { Kh = 1e9, Kz = 2 }\n", "scenarios[0].parameters.Kz = 2"),
        (_OK + "parameters = { Tc = -1.0 }\n", "Tc = -1.0"),
        (_OK + "\n[margins]\nphase_margin_deg = 120\n", "margins.phase_margin_deg = 120"),
        (_OK + "\n[continuation]\nwidth_factors = [1.0, 0.0]\n", "width_factors[1] = 0"),
        (_OK + _OK, "scenarios[1].name = 'up' is used twice"),
        ("[study]\nname = 'x'\n", "no [[scenarios]]"),
        ("[[scenarios]]\nname = 'a'\n", "scenarios[0].amplitude is missing"),
        (_OK + "\n[gains]\nkp_initial = 500\n", "gains.kp_initial = 500 exceeds gains.kp_max"),
        ("[[scenarios]\n", "invalid TOML"),
    ],
)
def test_bad_study_files_get_clear_errors(text, needle):
    with pytest.raises(StudyError) as info:
        parse_study(text, "bad.toml")
    assert needle in str(info.value)
    assert str(info.value).startswith("bad.toml: ")


def test_t_final_error_names_the_slew_bound():
    with pytest.raises(StudyError, match=r"slew-rate bound") as info:
        parse_study(_OK.replace("t_final = 1.0", "t_final = 0.05"), "s.toml")
    assert "0.03159 s" in str(info.value)  # 0.8*|A|*n*Vm/(|Kx|*u_max) for 1 rad, Table 1


def test_scenario_parameter_variation_and_missing_file(tmp_path):
    s = parse_study(_OK + "parameters = { Kh = 1.2e9 }\n", "v.toml")
    assert s.scenarios[0].params.Kh == 1.2e9 and s.base.Kh == PAPER.Kh
    assert s.scenarios[0].params.provenance["Kh"].kind == "user"
    with pytest.raises(StudyError, match="does not exist"):
        load_study(tmp_path / "none.toml")


def test_cli_rejects_a_bad_study_before_solving(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text(_OK + "\n[tolerances]\nfinal_error_pct = -2\n")
    out = subprocess.run(
        [sys.executable, "-m", "ehopt.cli", "tune", str(bad), "--out", str(tmp_path / "o")],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode == 2, out.stderr
    assert "tolerances.final_error_pct = -2" in out.stderr
    assert not (tmp_path / "o").exists()


# ----------------------------------------------------------------------------- the study


@pytest.mark.slow
def test_quick_study_smoke(tmp_path):
    """``studies/tune_pd.py --quick --progress`` end to end into a temp folder."""
    out = tmp_path / "tune"
    script = str(ROOT / "studies" / "tune_pd.py")
    proc = subprocess.run(
        [sys.executable, script, "--quick", "--out", str(out), "--progress"],
        capture_output=True,
        text=True,
        timeout=600,
        env={**__import__("os").environ, "MPLBACKEND": "Agg"},
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    # progress on stderr, asked for with --progress (stderr is a pipe here)
    for line in ("tune_pd: PD tuning NLP", "tune_pd: stage 1/", "IPOPT iteration", "landscape"):
        assert line in proc.stderr, line
    assert "tune_pd: certification on the exact plant" in proc.stderr
    s = json.loads((out / "summary.json").read_text())
    assert set(s["params"]) == set(PAPER.names())
    for key in ("pd", "p", "time_optimal", "solver", "margins", "provenance"):
        assert s[key] is not None, key
    pd = s["pd"]
    assert pd["certified"] and pd["success"] and pd["kp"] > 0
    for row in pd["scenarios"]:
        for key in ("name", "amplitude", "t_final", "rise_time_s", "overshoot_pct"):
            assert key in row
        assert row["overshoot_pct"] <= 0.01 and abs(row["final_error_pct"]) <= 1.0
        assert row["smooth"]["rise_time_s"] == pytest.approx(row["rise_time_s"], rel=1e-2)
    # re-simulate the reported design: the summary is what the exact plant does
    m = simulate(PAPER, pd["kp"], pd["kd"], step(1.0), 1.0, dt=5e-4).step_metrics()
    assert m.rise_time_s == pytest.approx(pd["scenarios"][0]["rise_time_s"], rel=1e-9)
    assert [r["amplitude"] for r in s["time_optimal"]] == [1.0, -0.65]
    assert all(r["rise_time_s"] > 0 and r["arrival_time_s"] > 0 for r in s["time_optimal"])
    assert s["p"]["kd"] == 0.0
    # the deployable design: the study's sampled loop, certified by Monte Carlo (quick: 300)
    dep = s["deployable"]
    assert dep["certified"] and s["verdict"]["passed"]
    assert dep["implementation"]["sample_time_s"] == 1e-3
    assert dep["implementation"]["delay_samples"] == 1
    mc = dep["monte_carlo"]
    assert mc["draws"] == 300 and mc["threshold_pct"] == 0.1
    assert mc["upper_95"] <= 0.01 and 0 <= mc["probability_of_overshoot"] <= mc["upper_95"]
    imp = Implementation(**dep["implementation"])
    quiet = imp.with_(position_noise_rms_rad=0.0, speed_noise_rms_rad_s=0.0)
    for row in dep["scenarios"]:
        res = simulate(
            PAPER, dep["kp"], dep["kd"], step(row["amplitude"]), 1.0, dt=1e-3,
            implementation=quiet,
        )  # fmt: skip
        assert res.step_metrics().rise_time_s == pytest.approx(row["rise_time_s"], rel=1e-9)
        assert row["ratio_to_time_optimal"] > 1.0
    ts = [r["sample_time_s"] for r in s["sample_time_tradeoff"]]
    assert ts == [1e-3, 5e-3]  # quick: the design's own Ts and the longest
    own = s["sample_time_tradeoff"][0]
    assert (own["kp"], own["kd"], own["certified"]) == (dep["kp"], dep["kd"], True)
    assert "sample_time_tradeoff.png" in {p.name for p in out.iterdir()}
    for name in ("step_responses.png", "control_signals.png", "landscape.png"):
        assert (out / name).is_file(), name
    # the report is built from the saved folder by ehopt.report.tune (HTML + Markdown twin)
    md, page = (out / "report.md").read_text(), (out / "report.html").read_text()
    assert f"Kp = {pd['kp']:.6g}, Kd = {pd['kd']:.6g}" in md
    assert "verdict PASSED" in md and "](landscape.png)" in md
    assert f"Kp = {dep['kp']:.6g}, Kd = {dep['kd']:.6g}" in md
    assert "How fast must the controller run?" in md
    assert page.count("data:image/png;base64,") >= 3  # the three figures embedded


def test_widths_are_inputs_of_one_compiled_function():
    """The same step function evaluates any smoothing (continuation without recompiling)."""
    sh = shooter("rodas3", jit=False)
    z = np.array([0.1, 0.5, 0.3, 0.2])
    args = (1e-3, 1.0, 3.0, 3.0, PAPER.to_vector())
    a = np.asarray(sh.functions["step"](z, *args, widths_vector(Smoothing()))).ravel()
    b = np.asarray(sh.functions["step"](z, *args, widths_vector(Smoothing().scaled(10)))).ravel()
    assert not np.allclose(a, b)
    assert isinstance(sh.functions["step"], ca.Function)
