"""NMPC: exact sampled plant, discretisation, LQR limit, constraints, failures, closed loop."""

import json
import math
import os
import shutil

import casadi as ca
import control
import numpy as np
import pytest

from ehopt.model import references as refs
from ehopt.model.families import ROTARY
from ehopt.model.families.rotary_servo import servo_model
from ehopt.model.presets import load_preset
from ehopt.mpc.config import OCPConfig, Weights
from ehopt.mpc.controller import (
    NMPC,
    MPCConfig,
    SampledPD,
    closed_loop_cost,
    reference_rate,
    run_closed_loop,
)
from ehopt.mpc.ocp import NLPProblem, RTIProblem
from ehopt.mpc.prediction import SCALE, scaled_ode, step_function, tail_function, trim
from ehopt.mpc.preview import preview_function
from ehopt.sim.closed_loop import simulate
from ehopt.sim.hybrid import HybridIntegrator
from ehopt.sim.plant import SampledPlant

PAPER = load_preset("paper")


def _mpc(**kwargs) -> MPCConfig:
    """Test options: CasADi's virtual machine (no C compiler), deadlines counted, not acted on."""
    return MPCConfig(**{"jit": False, "on_deadline": "count", **kwargs})


def _rti(**ocp):
    return RTIProblem(PAPER, OCPConfig(**ocp), jit=False)


# --- exact sampled plant ---------------------------------------------------------------------
def test_plant_matches_one_hybrid_run_under_constant_input():
    """Stepping sample by sample (mode carried) = one event-driven run of the same ODE."""
    dt, n, u = 2e-3, 150, -0.3
    model = servo_model("flow", None)
    t = ca.SX.sym("t")
    w = ca.vertcat(model.p, model.u)
    rhs = ca.Function(
        "rhs", [model.x, t, model.mode, w], [ca.substitute(model.xdot, model.t_load, 0)]
    )
    integ = HybridIntegrator(rhs, 17, model.state_scale, family=ROTARY)
    grid = dt * np.arange(n + 1)
    run = integ.run(np.zeros(4), grid, np.concatenate([PAPER.to_vector(), [u]]), PAPER)
    plant = SampledPlant(PAPER, dt)
    xs = np.array([plant.x] + [plant.step(u).x for _ in range(n)])
    assert run.events, "the test should cross a stick/slip event (breakaway from rest)"
    # two CVODES runs (restarted every sample vs every 50) at rtol 1e-8: global error
    # of a few 1e-7 of the state scales each, so agreement to 1e3 rtol
    err = np.max(np.abs(xs - run.x) / SCALE)
    assert err < 1e3 * 1e-8
    assert plant.mode == run.modes[-1]
    assert len(plant.events) == len(run.events)


def test_plant_holds_stuck_motor_and_breaks_away_above_threshold():
    dt = 2e-3
    plant = SampledPlant(PAPER, dt)
    below = 0.5 * PAPER.breakaway_voltage
    for _ in range(100):
        step = plant.step(-below)  # holds pressure below breakaway: stays stuck
    assert step.mode == 0 and step.x[0] == 0.0 and step.x[1] == 0.0
    for _ in range(100):
        step = plant.step(-3 * PAPER.breakaway_voltage)
    assert step.mode == 1 and step.x[0] > 0


def test_plant_rejects_bad_input():
    with pytest.raises(ValueError, match="dt"):
        SampledPlant(PAPER, 0.0)
    with pytest.raises(ValueError, match="not finite"):
        SampledPlant(PAPER, 1e-3).step(float("nan"))


def test_sampled_pd_converges_to_the_continuous_pd_loop():
    """ZOH PD at 0.25 ms on the exact plant ~ the analog PD of `simulate` (error O(Ts))."""
    ref, t_final = refs.step(1.0), 0.4
    cont = simulate(PAPER, 3.0, 3.0, ref, t_final, dt=1e-3)
    errors = []
    for dt in (1e-3, 2.5e-4):
        res = run_closed_loop(
            SampledPD(PAPER, ref, 3.0, 3.0, dt), SampledPlant(PAPER, dt), ref, t_final
        )
        errors.append(np.max(np.abs(np.interp(cont.t, res.t, res.position) - cont.position)))
    assert errors[1] < 5e-3
    assert errors[1] < 0.5 * errors[0]  # shrinks with the sample time


# --- discretisation -------------------------------------------------------------------------------
def test_ros2_and_rk4_agree_with_cvodes_on_the_smooth_model():
    """RK4 (16 substeps) ~ exact; ROS2 close on theta and omega, and better with more steps."""
    cfg = OCPConfig()
    f = scaled_ode(PAPER, cfg.smoothing)
    z, u = ca.SX.sym("z", 4), ca.SX.sym("u")
    cv = ca.integrator(
        "cv",
        "cvodes",
        {"x": z, "p": u, "ode": f(z, u)},
        0,
        cfg.dt,
        {"abstol": 1e-12, "reltol": 1e-12},
    )
    rk4 = step_function(f, "rk4", cfg.dt, 16)
    ros2 = {m: step_function(f, "ros2", cfg.dt, m) for m in (4, 8)}
    rng = np.random.default_rng(1)
    for _ in range(5):
        # random states are far from the slow manifold: fast p and q transients
        z0 = np.array(
            [rng.uniform(-5, 5), rng.uniform(-1, 1), rng.uniform(-3, 3), rng.uniform(-1, 1)]
        )
        u0 = rng.uniform(-1, 1)
        exact = np.asarray(cv(x0=z0, p=u0)["xf"]).ravel()
        assert np.max(np.abs(np.asarray(rk4(z0, u0)).ravel() - exact)) < 1e-4
        err = {m: np.abs(np.asarray(fn(z0, u0)).ravel() - exact) for m, fn in ros2.items()}
        assert np.max(err[4][:2]) < 1e-3 and np.max(err[4]) < 0.1
        assert np.max(err[8][:2]) < np.max(err[4][:2])


def test_brake_tail_bounds_the_exact_stopping_position():
    """Terminal set check: the tail's bound is never below where the exact plant stops."""
    cfg = OCPConfig()
    tail = tail_function(scaled_ode(PAPER, cfg.smoothing), PAPER, cfg.tail_grid)
    for x0 in ([5.0, 60.0, 3.0e6, 1.2e-4], [5.0, 25.0, 1.0e6, 0.6e-4], [5.0, 65.0, -3e6, -1.2e-4]):
        x0 = np.array(x0)
        bound = float(np.max(np.asarray(tail(x0 / SCALE, 1.0))))
        plant, peak = SampledPlant(PAPER, 2e-4, x0), x0[0]
        for _ in range(1500):
            peak = max(peak, plant.step(1.0).x[0])  # full reverse valve (Kx < 0)
        exact = peak / PAPER.n
        assert exact <= bound <= exact + 0.01  # conservative by less than 10 mrad


# --- LQR limit ---------------------------------------------------------------------------------
def _lqr_setup():
    weights = Weights(theta=2e4, omega=1.0, u=1.0, du=0.0)
    cfg = OCPConfig(weights=weights, tail_time=0.0)
    return cfg, RTIProblem(PAPER, cfg, jit=False)


def _discrete_jacobians(cfg):
    """A, B of the NMPC's own discrete map at rest, by casadi.jacobian (independent of mpc_ocp)."""
    f = scaled_ode(PAPER, cfg.smoothing)
    phi = step_function(f, cfg.integrator, cfg.dt, cfg.n_substeps)
    z, u = ca.SX.sym("z", 4), ca.SX.sym("u")
    jac = ca.Function("j", [z, u], [ca.jacobian(phi(z, u), z), ca.jacobian(phi(z, u), u)])
    A, B = (np.asarray(m) for m in jac(np.zeros(4), 0.0))
    return A, B


def test_unconstrained_nmpc_qp_is_the_lqr_of_the_linearised_model():
    cfg, prob = _lqr_setup()
    N = cfg.horizon
    A, B = _discrete_jacobians(cfg)
    Q = np.diag([cfg.weights.theta * (SCALE[0] / PAPER.n) ** 2, cfg.weights.omega, 0, 0])
    K, _, _ = control.dlqr(A, B, Q, cfg.weights.u)
    zref, uref = np.zeros((4, N + 1)), np.zeros(N)
    side = np.zeros(N + 1)  # no overshoot rows
    for delta in (np.array([1e-3, 0, 0, 0]), np.array([0, 1e-2, 1e-2, -1e-2])):
        qp = prob.prepare(np.zeros((4, N + 1)), np.zeros(N), delta, zref, uref, side, 0.0)
        v, ok, _ = prob.solve_qp(qp)
        assert ok
        u0 = v[0]
        u_lqr = float(-(K @ delta)[0])
        assert abs(u0 - u_lqr) <= 1e-6 * max(1.0, abs(u_lqr)) + 1e-9
        assert abs(u0) < 0.5  # the input bound is not active


def test_converged_nmpc_first_move_matches_finite_horizon_lqr_on_a_ramp():
    """Nonlinear model tracking a ramp (smooth regime: friction saturated at Tc):
    the converged NMPC's first move, differentiated by central differences, is the
    first gain of the finite-horizon Riccati recursion on the linearisation about
    the ramp's steady motion, with the NMPC's terminal weight."""
    cfg, prob = _lqr_setup()
    N = cfg.horizon
    slope = 1.0  # load rad/s
    z_ss, u_ss = trim(PAPER, np.array([slope]))
    z_ss, u_ss = z_ss[:, 0], float(u_ss[0])
    f = scaled_ode(PAPER, cfg.smoothing)
    phi = step_function(f, cfg.integrator, cfg.dt, cfg.n_substeps)
    z, u = ca.SX.sym("z", 4), ca.SX.sym("u")
    jac = ca.Function("j", [z, u], [ca.jacobian(phi(z, u), z), ca.jacobian(phi(z, u), u)])
    A, B = (np.asarray(m) for m in jac(z_ss, u_ss))
    Q = np.diag([cfg.weights.theta * (SCALE[0] / PAPER.n) ** 2, cfg.weights.omega, 0, 0])
    R = cfg.weights.u
    P = prob.P  # the NMPC's terminal weight (DARE at rest)
    for _ in range(N):
        K = np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)
        P = Q + A.T @ P @ (A - B @ K)
    ref = refs.ramp(slope)
    ctrl = NMPC(PAPER, ref, _mpc(ocp=cfg, solver="sqp", sqp_tol=1e-10))
    delta = np.array([1e-4, 1e-3, 1e-3, -1e-3])
    moves = []
    for sgn in (1.0, -1.0):
        x = (z_ss + sgn * delta) * SCALE
        ctrl.reset(x)
        move = ctrl.step(0.0, x)
        assert not move.failed and not move.fallback, move.status
        moves.append(move.u)
    du_nmpc = 0.5 * (moves[0] - moves[1])
    du_lqr = float(-(K @ delta)[0])
    assert du_nmpc == pytest.approx(du_lqr, rel=1e-3)


# --- the same problem, three ways -------------------------------------------------------------
def _mid_step_state():
    return np.array([4.0, 50.0, 2.5e6, 1.0e-4])  # accelerating towards a 1 rad step


def test_gauss_newton_sqp_converges_to_the_ipopt_solution():
    cfg = OCPConfig()
    ref = refs.step(1.0)
    sqp = NMPC(PAPER, ref, _mpc(ocp=cfg, solver="sqp"))
    x = _mid_step_state()
    sqp.reset(x)
    move = sqp.step(0.0, x)
    assert not move.failed
    nlp = NLPProblem(PAPER, cfg)
    zref, uref, side = sqp.horizon_data(0.0)
    z0 = x / SCALE
    Z, U, _, ok, status, _ = nlp.solve(
        np.tile(z0[:, None], (1, cfg.horizon + 1)), np.zeros(cfg.horizon), z0, zref, uref, side, 0.0
    )
    assert ok, status
    assert move.u == pytest.approx(U[0], abs=1e-4)


def test_soft_constraints_equal_hard_ones_when_feasible():
    """The L-infinity penalty is exact: same solution as hard constraints, zero slack."""
    x = _mid_step_state()
    moves = {}
    for kind in ("soft", "hard"):
        ctrl = NMPC(PAPER, refs.step(1.0), _mpc(ocp=OCPConfig(constraints=kind), solver="sqp"))
        ctrl.reset(x)
        moves[kind] = ctrl.step(0.0, x)
        assert not moves[kind].failed
    assert moves["soft"].u == pytest.approx(moves["hard"].u, abs=1e-5)


# --- closed loop ---------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def rti_step():
    ref = refs.step(1.0)
    ctrl = NMPC(PAPER, ref, _mpc(solver="rti"))
    res = run_closed_loop(ctrl, SampledPlant(PAPER, ctrl.dt), ref, 0.4)
    return ctrl, res


def test_rti_closed_loop_respects_the_input_bound_and_does_not_overshoot(rti_step):
    ctrl, res = rti_step
    assert np.max(np.abs(res.u)) <= PAPER.u_max + 1e-9
    assert np.all(res.cpu_times_s > 0) and np.all(res.solve_times_s > 0)
    assert res.failures == 0 and res.fallbacks == 0
    step = res.metrics["step"]
    assert step["overshoot_pct"] <= 0.1
    assert abs(step["final_error_pct"]) < 0.1
    pd = simulate(PAPER, 3.0, 3.0, refs.step(1.0), 0.4).step_metrics()
    assert step["rise_time_s"] < pd.rise_time_s  # faster than the kp = kd = 3 PD


def test_rti_closed_loop_cost_is_close_to_converged_nmpc(rti_step):
    ctrl, res = rti_step
    ref = refs.step(1.0)
    conv = NMPC(PAPER, ref, _mpc(solver="sqp"))
    res_c = run_closed_loop(conv, SampledPlant(PAPER, conv.dt), ref, 0.4)
    cost_rti = closed_loop_cost(res, PAPER, ctrl.config.ocp)
    cost_conv = closed_loop_cost(res_c, PAPER, conv.config.ocp)
    assert cost_rti == pytest.approx(cost_conv, rel=0.1)


def test_infeasible_hard_constraints_fall_back_without_escaping():
    """Moving fast 0.1 rad short of the target: no input can stop it in time."""
    ref = refs.step(1.0)
    x0 = np.array([0.9 * PAPER.n, 120.0, 3e6, 1.3e-4])
    cfg = _mpc(ocp=OCPConfig(constraints="hard"), solver="rti")
    ctrl = NMPC(PAPER, ref, cfg)
    res = run_closed_loop(ctrl, SampledPlant(PAPER, ctrl.dt, x0), ref, 0.1)
    assert res.failures > 0
    assert res.fallbacks >= res.failures
    assert any("infeasible" in s or "QP" in s for s in res.statuses)
    assert np.all(np.isfinite(res.x)) and np.max(np.abs(res.u)) <= PAPER.u_max + 1e-9


def test_missed_deadlines_are_counted_and_use_the_fallback():
    ref = refs.step(0.3)
    cfg = _mpc(solver="rti", deadline_s=1e-9, on_deadline="fallback")
    ctrl = NMPC(PAPER, ref, cfg)
    res = run_closed_loop(ctrl, SampledPlant(PAPER, ctrl.dt), ref, 0.06)
    assert res.deadline_misses == len(res.u)
    assert res.fallbacks == len(res.u)
    assert res.failures == 0


def test_tracking_preview_beats_pd_on_a_ramp():
    ref = refs.ramp(1.0)
    ctrl = NMPC(PAPER, ref, _mpc(solver="rti"))
    res = run_closed_loop(ctrl, SampledPlant(PAPER, ctrl.dt), ref, 0.4)
    pd = simulate(PAPER, 3.0, 3.0, ref, 0.4)
    assert res.metrics["tracking"]["iae"] < 0.5 * pd.tracking_metrics().iae


def test_trim_is_an_equilibrium_of_the_exact_flow_law():
    z, u = trim(PAPER, np.array([0.0, 1.0, -2.0]))
    assert np.all(z[:, 0] == 0) and u[0] == 0
    omega = z[1] * SCALE[1]
    p, q = z[2] * SCALE[2], z[3] * SCALE[3]
    # motor torque balance and flow continuity at the trim
    assert np.allclose(PAPER.Vm * p, PAPER.B * omega + PAPER.Tc * np.sign(omega), rtol=1e-12)
    Q = q * np.sqrt(1 - np.sign(q) * p / PAPER.Ps)
    assert np.allclose(Q, PAPER.Vm * omega + PAPER.Le * p, rtol=1e-9)
    assert np.allclose(u, q / PAPER.Kx)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"dt": 0.0}, "dt"),
        ({"horizon": 1}, "horizon"),
        ({"integrator": "euler"}, "integrator"),
        ({"constraints": "maybe"}, "constraints"),
        ({"tail_time": -1.0}, "tail_time"),
        ({"lead_time": math.inf}, "lead_time"),
        ({"tail_model": (("Lx", 1.3),)}, "tail_model"),
        ({"tail_model": (("Le", -1.0),)}, "tail_model"),
    ],
)
def test_bad_ocp_options_are_rejected(kwargs, match):
    with pytest.raises(ValueError, match=match):
        OCPConfig(**kwargs)


def test_reference_preview_reads_samples_as_the_reference_kinds():
    """Sides as the reference's kind says; rates = its derivative to O(Ts^2) (ramps exactly)."""
    dt, N = 2e-3, 20
    f = preview_function(PAPER, dt, N)
    t = 0.3 + dt * np.arange(N + 1)

    def preview(ref, r_prev, side_prev=0.0, first=0.0):
        zref, uref, side = f(ref(t), r_prev, side_prev, first)
        return np.asarray(zref), np.asarray(uref).ravel(), np.asarray(side).ravel()

    for ref, tol in ((refs.sine(1.0, 0.5), 1e-5), (refs.ramp(1.0), 1e-12)):
        zref, uref, side = preview(ref, float(ref(t[0] - dt)))
        z_ss, u_ss = trim(PAPER, reference_rate(ref, t, dt))
        scale = np.max(np.abs(z_ss[1:]))
        assert np.max(np.abs(zref[1:] - z_ss[1:])) <= tol * scale
        assert np.allclose(zref[0], PAPER.n * ref(t) / SCALE[0], rtol=1e-15)
        assert np.all(side == 0)  # tracking: no overshoot rows
    step_later = refs.step(-0.5, t_step=t[6] - 1e-9)
    _, uref, side = preview(step_later, 0.0)
    assert np.all(side[:6] == 0) and np.all(side[6:] == -1) and np.all(uref == 0)
    _, _, side = preview(refs.step(1.0), 0.0, first=1.0)  # new set point from the load angle
    assert np.all(side == 1)
    _, _, side = preview(refs.step(1.0), 1.0, side_prev=1.0)  # held: the side carries on
    assert np.all(side == 1)


def test_bad_mpc_options_are_rejected():
    for bad in (-1, 20, 1.5, True):
        with pytest.raises(ValueError, match="delay_samples"):
            MPCConfig(delay_samples=bad)
    with pytest.raises(ValueError, match="delay_samples"):
        run_closed_loop(
            SampledPD(PAPER, refs.step(1.0), 3, 3, 2e-3),
            SampledPlant(PAPER, 2e-3),
            refs.step(1.0),
            0.01,
            delay_samples=-1,
        )
    with pytest.raises(ValueError, match="solver"):
        MPCConfig(solver="magic")
    with pytest.raises(ValueError, match="rho"):
        Weights(rho=-1.0)
    with pytest.raises(ValueError, match="qp_solver"):
        RTIProblem(PAPER, OCPConfig(), qp_solver="no-such-solver")


# --- command line and study ---------------------------------------------------------------------
def test_cli_mpc_writes_csv_and_json(tmp_path, capsys):
    from ehopt.cli import main

    out = tmp_path / "run.csv"
    args = ["mpc", "--t-final", "0.1", "--no-jit", "--amplitude", "0.3", "--out", str(out)]
    assert main([*args, "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert data["metrics_kind"] == "step" and data["samples"] == 50
    assert data["failures"] == 0
    header = out.read_text().splitlines()[0].split(",")
    assert header == ["t", "ref", "theta_load", "omega", "p_load", "q", "u", "solve_ms"]
    assert len(out.read_text().splitlines()) == 52


@pytest.mark.parametrize(
    "extra, match",
    [
        (["--dt", "0"], "--dt"),
        (["--t-final", "0.1001"], "multiple"),
        (["--horizon", "1"], "horizon"),
        (["--set", "Le=-1"], "Le"),
        (["--kp", "nan"], "--kp"),
    ],
)
def test_cli_mpc_bad_input_exits_2_and_writes_nothing(tmp_path, capsys, extra, match):
    from ehopt.cli import main

    out = tmp_path / "run.csv"
    args = ["mpc", "--t-final", "0.1", "--no-jit", "--out", str(out), *extra]
    assert main(args) == 2
    assert match in capsys.readouterr().err
    assert not out.exists()


@pytest.mark.slow
def test_mpc_compare_study_quick(tmp_path):
    import subprocess
    import sys
    from pathlib import Path

    script = Path(__file__).resolve().parents[1] / "studies" / "mpc_compare.py"
    out = tmp_path / "mpc"
    cmd = [
        sys.executable,
        str(script),
        "--quick",
        "--no-jit",
        "--kp",
        "3",
        "--kd",
        "3",
        "--out",
        str(out),
    ]
    proc = subprocess.run(
        cmd, capture_output=True, text=True, timeout=600, env={**os.environ, "MPLBACKEND": "Agg"}
    )
    assert proc.returncode == 0, proc.stderr
    summary = json.loads((out / "summary.json").read_text())
    rows = summary["results"]["nominal"]["step_up"]
    for name in ("pd", "nmpc_converged", "nmpc_rti"):
        for key in ("rise_time_s", "overshoot_pct", "final_error_pct", "iae"):
            assert rows[name][key] is not None
    assert rows["nmpc_rti"]["solve_time_ms_p50"] > 0
    assert rows["nmpc_rti"]["rise_time_s"] < rows["pd"]["rise_time_s"]
    assert (out / "report.md").is_file() and (out / "response_step_up.png").is_file()
    impl = summary["mpc_config"]["rti_implementation"]
    if shutil.which("gcc") and shutil.which("make"):  # the compiled C step, checked
        assert impl.startswith("compiled C step")
        for check in summary["rti_c_vs_python"].values():
            assert check["max_abs_du_v"] < 1e-7
    else:
        assert impl.startswith("Python RTI")
    assert impl in (out / "report.md").read_text()
    meas = summary["results"]["nominal"]["step_up"]["nmpc_measured"]  # the main NMPC
    assert meas["rise_time_s"] is not None and meas["samples"] == 200
    mc = summary["measured"]["monte_carlo"]
    assert mc["draws"] == 2 and len(summary["measured"]["monte_carlo_draws"]) == 2
    assert set(summary["results"]["mismatch"]) == {"Le+30%", "Tc-30%", "hot_oil"}
    for case in summary["results"]["mismatch"].values():  # quick: no converged NMPC there
        assert set(case) == {"step_up", "step_down"}
        for rows in case.values():
            assert set(rows) == {"pd", "nmpc_rti", "nmpc_measured", "pd_deployable"}
