"""Certification of a design by Monte Carlo on the exact loop as built, and the noise margin.

`certify_by_monte_carlo` simulates every step scenario for ``draws``
parameter sets from an uncertainty preset, each with its own sensor-noise
realisation, on the batched fixed-step exact-friction plant under the
controller as built (`ehopt.sim.batch_sampled`: sampled, delayed, converters,
noise). A draw *fails* when any of its steps overshoots by more than
``threshold_pct`` of the step. The probability of failure is estimated by
the failure fraction, with the one-sided Clopper-Pearson upper confidence
bound (exact for a binomial count, also with no failure at all); the design
is certified when that bound is at most ``max_probability``.

The batch scheme is first order and under-reads overshoot slightly (see
`ehopt.sim.batch_sampled`), so the draws whose batch overshoot lies nearest
the threshold (they decide the count) are simulated again on the
event-driven exact loop (`ehopt.sim.sampled`, the same noise): the largest
amount by which the exact overshoot exceeds the batch one is added to every
draw's batch overshoot before counting (never subtracted), and reported.

`noise_margin_pct` is the NLP's tightening for noise and converter rounding:
``z`` standard deviations of the load position of the linearised sampled loop
(at rest at the reference origin on the slip side) driven by white sensor noise and
by the rounding errors of the converters (uniform, variance ``step^2/12``), from its
stationary discrete Lyapunov equation, in % of the step. Without a speed sensor
(``speed_source = "position_difference"``) the speed is the differenced position
reading, so the position noise enters the speed too (a state holds the previous
reading). The plant is the family's linearisation (`ehopt.linear.family_linear`);
the rotary servo keeps its own (`ehopt.linear.linearization.linearize` at the
``nominal`` point, the same plant), with which its committed margins were computed.

Everything runs on any servo family: the draws spread the nominal's own table
(an uncertainty preset of its family), the batches run its model
(`ehopt.sim.sweep.SweepSpec.family`), the exact checks its event-driven loop.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import casadi as ca
import numpy as np
import scipy.linalg

from ehopt.linear.family_linear import FamilyOperatingPoint, linearize_family
from ehopt.linear.linearization import linearize
from ehopt.linear.rotary.operating_points import OperatingSpec
from ehopt.model.families import ROTARY
from ehopt.model.implementation import Implementation
from ehopt.model.paramset import ParamSet
from ehopt.model.presets import family_of
from ehopt.model.references import step
from ehopt.model.uncertainty import Uncertainty, clopper_pearson_upper
from ehopt.progress import Progress
from ehopt.sim.closed_loop import simulate
from ehopt.sim.sampled import noise_realisation, output_step, simulate_sampled
from ehopt.sim.sweep import SweepSpec, family_spec, run_sweep

__all__ = [
    "MonteCarloCertificate",
    "certify_by_monte_carlo",
    "clopper_pearson_upper",
    "noise_margin_pct",
]

EXACT_CHECKS = 6  # draws closest to failing, re-simulated on the event-driven loop
MAX_WORST = 20  # failing draws kept in the certificate


def _rotary_loop(params, kp: float, kd: float):
    """The rotary servo's linear plant and law gains, as its committed margins had them."""
    plant = linearize(params, OperatingSpec(name="nominal"))
    A, b = plant.A, plant.B[:, :1]
    c_th, c_om = plant.C[0], plant.C[1]  # theta_load [rad], omega [rad/s] from scaled states
    P = params
    k_th, k_y = -P.Ka * kp * P.Ks, -P.Ka * kd * P.Kt  # u = k_th*theta_m + k_y*y_new
    return A, b, c_th, c_om, k_th, k_y


def _family_loop(params: ParamSet, kp: float, kd: float):
    """``(A, b, c_position, c_speed, k_position, k_speed)`` of any family: its exact model
    linearised at rest at the reference origin (slip side, open valve) on scaled states,
    and the derivatives of its sampled law by the position reading and the speed."""
    family = family_of(params)
    origin = float(family.reference_origin(params))
    x = family.rest_state(params, origin)
    op = FamilyOperatingPoint("origin", "at rest at the reference origin", x, 0.0, 1)
    plant = linearize_family(params, op)
    n = family.n_states
    c_sp = np.asarray(family.speed_of(np.eye(n), params), float) * plant.scale
    if family.sampled_law is None:
        raise ValueError(f"the {family.name} family states no sampled_law")
    y, v = ca.SX.sym("y"), ca.SX.sym("v")
    u = family.sampled_law(params, kp, kd, origin, y, v)
    k_y, k_v = (float(ca.evalf(ca.jacobian(u, q))) for q in (y, v))
    return plant.A, plant.B[:, :1], plant.C[0], c_sp, k_y, k_v


def _balanced_lyapunov(F: np.ndarray, Q: np.ndarray) -> np.ndarray:
    """``X = F X F' + Q`` solved on the balanced ``D^-1 F D`` (powers of 2, exact): the
    cylinder's states span metres, pascals and volts and its slow leakage modes lie near
    1, where the plain solve's linear system is ill-conditioned (LinAlgWarning) though
    its answer holds; balanced, the same answer comes with a well-conditioned solve."""
    _, (d, _) = scipy.linalg.matrix_balance(F, permute=False, separate=True)
    fb = F / d[:, None] * d[None, :]
    qb = Q / d[:, None] / d[None, :]
    return scipy.linalg.solve_discrete_lyapunov(fb, qb) * d[:, None] * d[None, :]


def noise_margin_pct(
    params: ParamSet,
    kp: float,
    kd: float,
    implementation: Implementation,
    amplitude: float,
    z: float = 3.0,
) -> float:
    """Overshoot margin [% of the step] for sensor noise and converter rounding (see above).

    Returns 0 for a loop without noise and rounding, and inf when the linearised
    sampled loop is unstable.
    """
    imp = implementation
    if not imp.sampled:
        return 0.0
    family = family_of(params)
    diff = imp.differentiates_position
    var = np.array(
        [
            imp.position_noise_rms_rad**2 + imp.position_step_rad**2 / 12,
            0.0 if diff else imp.speed_noise_rms_rad_s**2 + imp.speed_step_rad_s**2 / 12,
            imp.output_step_V(getattr(params, family.saturation)) ** 2 / 12,
        ]
    )
    if not np.any(var > 0):
        return 0.0
    loop = _rotary_loop if family is ROTARY else _family_loop
    A, b, c_th, c_om, k_th, k_y = loop(params, kp, kd)
    ts, d = imp.sample_time_s, imp.delay_samples
    n = A.shape[0]
    M = scipy.linalg.expm(np.block([[A, b], [np.zeros((1, n + 1))]]) * ts)
    Ad, Bd = M[:n, :n], M[:n, n:]
    a = 1.0 - math.exp(-ts / imp.speed_filter_s) if imp.speed_filter_s > 0 else 1.0
    # state X = [x (n), y_f, line (d), previous position reading (position difference)];
    # noise w = [n_position, n_speed, n_u]
    nx = n + 1 + d + (1 if diff else 0)
    F, G = np.zeros((nx, nx)), np.zeros((nx, 3))
    # law from the measurement at the sample (reference 0: deviations):
    # u = k_th*position_m + k_y*y_new
    if diff:
        j = n + 1 + d  # the previous reading; speed_m = (position_m - previous)/Ts
        F[j, :n], G[j, 0] = c_th, 1.0
        F[n, :n], F[n, n], F[n, j], G[n, 0] = a * c_th / ts, 1 - a, -a / ts, a / ts
        u_x = k_th * c_th + k_y * a * c_th / ts
        u_prev = -k_y * a / ts
        u_w = np.array([k_th + k_y * a / ts, 0.0, 1.0])
    else:
        # filter: y+ = (1 - a) y + a (c_om x + n_omega)
        F[n, :n], F[n, n], G[n, 1] = a * c_om, 1 - a, a
        u_x = k_th * c_th + k_y * a * c_om
        u_w = np.array([k_th, k_y * a, 1.0])
    u_y = k_y * (1 - a)
    if d == 0:
        F[:n, :n] = Ad + Bd @ u_x[None, :]
        F[:n, n] = (Bd * u_y).ravel()
        if diff:
            F[:n, j] = (Bd * u_prev).ravel()
        G[:n] = Bd @ u_w[None, :]
    else:
        F[:n, :n] = Ad
        F[:n, n + 1] = Bd.ravel()  # the valve gets the oldest value of the line
        for i in range(d - 1):
            F[n + 1 + i, n + 2 + i] = 1.0  # shift the line
        F[n + d, :n], F[n + d, n], G[n + d] = u_x, u_y, u_w
        if diff:
            F[n + d, j] = u_prev
    if np.max(np.abs(np.linalg.eigvals(F))) >= 1:
        return math.inf
    Q = G @ np.diag(var) @ G.T
    if loop is _rotary_loop:
        cov = scipy.linalg.solve_discrete_lyapunov(F, Q)
    else:
        cov = _balanced_lyapunov(F, Q)
    sigma = math.sqrt(max(float(c_th @ cov[:n, :n] @ c_th), 0.0))
    return 100.0 * z * sigma / abs(amplitude)


@dataclass(frozen=True)
class MonteCarloCertificate:
    """Outcome of `certify_by_monte_carlo`.

    Attributes
    ----------
    kp, kd : the design; draws : parameter draws (each runs every scenario)
    threshold_pct : an overshoot above this fails a draw [% of step]
    failures : draws failing after the batch-scheme correction
    failures_batch : draws failing on the batch overshoot alone
    probability_of_overshoot : failures / draws; upper_95 : its one-sided upper bound
    confidence : of the bound; max_probability : the bound certified against
    certified : ``upper_95 <= max_probability`` and every simulation succeeded
    correction_pct : added to each batch overshoot (largest exact - batch difference
        of the re-simulated draws, >= 0)
    quantile_pct : the ``1 - max_probability`` quantile of the corrected worst overshoot
        of a draw over its scenarios [% of step] (what must lie below the threshold)
    exact_checks : per re-simulated draw: scenario, draw, batch and exact overshoot
    worst_draws : the failing draws, worst first: scenario, draw, corrected overshoot,
        parameters (SI, canonical order)
    per_scenario : per scenario: failures, worst overshoot, median rise time and final error
    stats : simulations, wall times, uncertainty, implementation
    """

    kp: float
    kd: float
    draws: int
    threshold_pct: float
    failures: int
    failures_batch: int
    probability_of_overshoot: float
    upper_95: float
    confidence: float
    max_probability: float
    certified: bool
    correction_pct: float
    quantile_pct: float
    exact_checks: tuple[dict, ...]
    worst_draws: tuple[dict, ...]
    per_scenario: tuple[dict, ...]
    stats: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        return {
            "draws": self.draws,
            "threshold_pct": self.threshold_pct,
            "probability_of_overshoot": self.probability_of_overshoot,
            "upper_95": self.upper_95,
            "confidence": self.confidence,
            "max_probability": self.max_probability,
            "certified": self.certified,
            "failures": self.failures,
            "failures_batch_only": self.failures_batch,
            "batch_correction_pct": self.correction_pct,
            "overshoot_quantile_pct": self.quantile_pct,
            "exact_checks": list(self.exact_checks),
            "worst_draws": [
                {k: v for k, v in row.items() if k != "values"} for row in self.worst_draws
            ],
            "per_scenario": list(self.per_scenario),
            "stats": self.stats,
        }


def certify_by_monte_carlo(
    scenarios,
    kp: float,
    kd: float,
    implementation: Implementation,
    uncertainty: Uncertainty | None,
    nominal: ParamSet,
    *,
    draws: int = 2000,
    seed: int = 0,
    threshold_pct: float = 0.1,
    max_probability: float = 0.01,
    confidence: float = 0.95,
    exact_checks: int = EXACT_CHECKS,
    executor=None,
    progress: Progress | None = None,
) -> MonteCarloCertificate:
    """Monte-Carlo certification of ``(kp, kd)`` on the loop as built (module docstring).

    Parameters
    ----------
    scenarios : step scenarios (amplitude, t_final); the draws spread around ``nominal``
    kp, kd : the design; implementation : the controller as built
    uncertainty : parameter distributions (None: the nominal plant, noise only), for the
        nominal's family (e.g. `ehopt.model.uncertainty.default_uncertainty`)
    nominal : the parameters the draws spread around; their family (rotary, cylinder,
        yours) is the plant of every draw
    draws, seed : number of parameter draws and their seed (noise: draw index)
    threshold_pct, max_probability, confidence : the certification criterion
    exact_checks : draws nearest the threshold re-simulated on the event-driven loop
    executor : where the batches run (`ehopt.sim.sweep.sweep_executor`; default here)
    progress : simulations done (default: none)
    """
    if isinstance(draws, bool) or not isinstance(draws, int) or draws < 1:
        raise ValueError(f"draws = {draws!r} must be an integer >= 1")
    progress = progress or Progress.off()
    wall = time.perf_counter()
    if uncertainty is None:
        values = np.tile(nominal.to_vector(), (draws, 1))
    else:
        values = uncertainty.sample(nominal, draws, seed=seed).values
    over_all = np.zeros((len(scenarios), draws))
    rows, sims = [], 0
    outs = []
    for s, sc in enumerate(scenarios):
        imp = implementation if implementation.sampled else None
        spec = family_spec(SweepSpec(step(sc.amplitude), sc.t_final, implementation=imp), nominal)
        out = run_sweep(
            spec,
            values,
            kp,
            kd,
            executor=executor,
            progress=progress.child(sc.name),
            first_draw=s * draws,
        )
        outs.append(out)
        sims += draws
        over_all[s] = np.where(out["success"], out["overshoot_pct"], np.inf)
    ok = np.all(np.isfinite(over_all))
    # the draws whose batch overshoot is nearest the threshold decide the count: again on
    # the event-driven exact loop (same noise)
    checks, correction = [], 0.0
    flat = np.argsort(np.abs(over_all - threshold_pct), axis=None)[:exact_checks]
    for s, i in zip(*np.unravel_index(flat, over_all.shape), strict=True):
        sc = scenarios[int(s)]
        cls = type(nominal)
        params = cls(**dict(zip(cls.names(), values[i].tolist(), strict=True)))
        exact = _exact_overshoot(params, kp, kd, sc, implementation, int(s) * draws + int(i))
        batch = float(over_all[s, i])
        checks.append(
            {
                "scenario": sc.name,
                "draw": int(i),
                "batch_overshoot_pct": batch,
                "exact_overshoot_pct": exact,
            }
        )
        if math.isfinite(batch):
            correction = max(correction, exact - batch)
    corrected = over_all + correction
    fail_batch = int(np.sum(np.any(over_all > threshold_pct, axis=0)))
    fail = int(np.sum(np.any(corrected > threshold_pct, axis=0)))
    upper = clopper_pearson_upper(fail, draws, confidence)
    worst = []
    for s, i in zip(*np.nonzero(corrected > threshold_pct), strict=True):
        worst.append(
            {
                "scenario": scenarios[int(s)].name,
                "draw": int(i),
                "overshoot_pct": float(corrected[s, i]),
                "values": values[i].tolist(),
            }
        )
    worst.sort(key=lambda row: -row["overshoot_pct"])
    for s, sc in enumerate(scenarios):
        out = outs[s]
        rise = out["rise_time_s"][np.isfinite(out["rise_time_s"])]
        rows.append(
            {
                "name": sc.name,
                "amplitude": sc.amplitude,
                "failures": int(np.sum(corrected[s] > threshold_pct)),
                "worst_overshoot_pct": float(np.max(over_all[s])),
                "median_rise_time_s": float(np.median(rise)) if rise.size else None,
                "p95_rise_time_s": float(np.percentile(rise, 95)) if rise.size else None,
                "max_abs_final_error_pct": float(np.nanmax(np.abs(out["final_error_pct"]))),
                "no_rise": int(np.sum(~out["rose"])),
            }
        )
    return MonteCarloCertificate(
        kp=float(kp),
        kd=float(kd),
        draws=draws,
        threshold_pct=threshold_pct,
        failures=fail,
        failures_batch=fail_batch,
        probability_of_overshoot=fail / draws,
        upper_95=upper,
        confidence=confidence,
        max_probability=max_probability,
        certified=bool(ok and upper <= max_probability),
        correction_pct=correction,
        quantile_pct=float(np.quantile(np.max(corrected, axis=0), 1 - max_probability)),
        exact_checks=tuple(checks),
        worst_draws=tuple(worst[:MAX_WORST]),
        per_scenario=tuple(rows),
        stats={
            "simulations": sims,
            "wall_time_s": time.perf_counter() - wall,
            "seed": seed,
            "uncertainty": None if uncertainty is None else uncertainty.origin,
            "implementation": implementation.to_dict(),
            "simulator": "ehopt.sim.batch_sampled (fixed step ~0.1 ms, exact friction)",
            "all_simulations_succeeded": bool(ok),
        },
    )


def _exact_overshoot(params, kp, kd, scenario, implementation: Implementation, draw: int) -> float:
    """Overshoot [% of step] of one draw on the event-driven exact loop, with its noise."""
    ref = step(scenario.amplitude)
    if not implementation.sampled:
        return simulate(params, kp, kd, ref, scenario.t_final).step_metrics().overshoot_pct
    k = round(scenario.t_final / implementation.sample_time_s)
    noise = noise_realisation(implementation, k, draw=draw)
    dt = output_step(implementation.sample_time_s)
    res = simulate_sampled(
        params, kp, kd, ref, scenario.t_final, implementation, dt=dt, noise=noise
    )
    return res.step_metrics().overshoot_pct
