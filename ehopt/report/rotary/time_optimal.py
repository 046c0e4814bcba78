"""Report of the ``time_optimal`` study (``results/time_optimal``), from its saved summary.

The physical limit (minimum rise time, minimum arrival at rest) of each step,
each design's ratio to it, which bounds the optimum sits on (read off the
saved optimal trajectories), solver statistics. Nothing is solved here.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

from ehopt.report.document import Bullets, Report, Section, Table, Text
from ehopt.report.sections import (
    assumptions_section,
    figure,
    model_section,
    parameters_section,
    provenance_section,
    summary_family,
)

_AT_BOUND = 1e-6  # |u| >= u_max*(1 - this) counts as on the saturation bound
_SAME_REL = 1e-3  # relative difference below which two optimal times are "the same"
_FIGURE_CAPTIONS = {
    "trajectories": (
        "Time-optimal trajectories (min rise, min arrival), the exact open-loop replay of the "
        "min-rise drive and the PD design: load angle, drive u, load pressure"
    ),
    "amplitude_sweep": (
        "Time-optimal rise time vs step size against the two flow bounds, and their ratios"
    ),
}


def _arcs(t: Sequence[float], u: Sequence[float], u_max: float) -> list[tuple[str, float]]:
    """Consecutive intervals grouped as +u_max / -u_max / interior, with their durations [s]."""
    arcs: list[tuple[str, float]] = []
    for k, uk in enumerate(u):
        if abs(uk) >= u_max * (1 - _AT_BOUND):
            kind = "+u_max" if uk > 0 else "-u_max"
        else:
            kind = "interior"
        dt = t[k + 1] - t[k]
        if arcs and arcs[-1][0] == kind:
            arcs[-1] = (kind, arcs[-1][1] + dt)
        else:
            arcs.append((kind, dt))
    return arcs


def _bound_share(t: Sequence[float], u: Sequence[float], u_max: float) -> float:
    """Fraction of the horizon with |u| on the saturation bound."""
    on = sum(d for kind, d in _arcs(t, u, u_max) if kind != "interior")
    return on / (t[-1] - t[0])


def _peak_pct(sol: Mapping) -> float:
    """Largest motion past the target of the OCP trajectory, % of the step (<= 0: none)."""
    a = sol["amplitude"]
    theta = sol["trajectory"]["theta_load"]
    return 100 * (max(x * (1 if a > 0 else -1) for x in theta) - abs(a)) / abs(a)


def _active(sc: Mapping, u_max: float, tol: float) -> list[str]:
    lines = []
    for key, label in (("rise", "min rise"), ("arrival", "min arrival")):
        sol = sc[key]
        tr = sol.get("trajectory")
        if not tr:
            continue
        arcs = _arcs(tr["t"], tr["u"], u_max)
        share = _bound_share(tr["t"], tr["u"], u_max)
        seq = " -> ".join(f"{k} {1e3 * d:.3g} ms" for k, d in arcs)
        lines.append(
            f"{sc['name']}, {label}: |u| = u_max on {share:.1%} of the {tr['t'][-1]:.4g} s "
            f"horizon (saturation bound active); drive arcs: {seq}."
        )
        peak = _peak_pct(sol)  # % of the step past the target (negative: short of it)
        if abs(peak) <= 100 * tol * _SAME_REL:
            text = f"at its bound (peak {peak:+.2g} % of the step from the target): active."
        elif abs(-peak - 100 * tol) <= 100 * tol * 0.01:
            text = (
                f"not reached: the load stops {-peak:.3g} % short of the target, at the final "
                f"error tolerance ({100 * tol:g} %), which is the active bound instead."
            )
        else:
            text = f"not reached (the load stays {-peak:.3g} % short of the target): inactive."
        lines.append(f"{sc['name']}, {label}: no-overshoot constraint {text}")
    free, mono = sc.get("rise_non_monotone"), sc["rise"]
    if free and free["solver"]["success"]:
        same = free["rise_time_s"] >= mono["rise_time_s"] * (1 - _SAME_REL)
        change = 100 * (free["rise_time_s"] / mono["rise_time_s"] - 1)
        fm, mm = free["ocp_metrics"], mono["ocp_metrics"]
        lines.append(
            f"{sc['name']}: without the monotone constraint the minimum rise is "
            f"{free['rise_time_s']:.5g} s (grid {_grid(free)}) vs {mono['rise_time_s']:.5g} s "
            f"with it (grid {_grid(mono)}), {change:+.2g} %: "
            + (
                "dropping it does not shorten the rise, so it is not binding."
                if same
                else f"dropping it shortens the rise, so it is binding (t10 moves from "
                f"{mm['t10_s']:.4g} s to {fm['t10_s']:.4g} s)."
            )
        )
    elif free:
        lines.append(
            f"{sc['name']}: the problem without the monotone constraint did not solve "
            f"({free['solver']['status']}): its activity is not known."
        )
    return lines


def _rel_pct(new: float, ref: float) -> str:
    return f"{100 * (new / ref - 1):+.2g} %"


def _grid(sol: Mapping) -> str:
    return "/".join(str(n) for n in sol["n_intervals"])


def _findings(s: Mapping) -> Section:
    items = []
    for sc in s["scenarios"]:
        r, a, pd = sc["rise"], sc["arrival"], sc["pd"]
        e = r["exact_open_loop"]
        pm = pd["exact_metrics"]
        items.append(
            f"{sc['name']}: the physical limit is a 10-90 % rise of {r['rise_time_s']:.4g} s "
            f"and arrival at rest at {a['arrival_time_s']:.4g} s. PD Kp = {pd['kp']:g}, "
            f"Kd = {pd['kd']:g} on the exact plant rises in {pm['rise_time_s']:.4g} s = "
            f"{pd['rise_time_ratio_to_limit']:.3g} x the limit (its t90 is "
            f"{pd['t90_ratio_to_arrival_limit']:.3g} x the minimum arrival time)."
        )
        if e:
            items.append(
                f"{sc['name']}: the min-rise drive replayed open loop on the exact plant rises "
                f"in {e['rise_time_s']:.5g} s ({_rel_pct(e['rise_time_s'], r['rise_time_s'])} "
                f"vs the smooth OCP), overshoot {e['overshoot_pct']:.2g} %, final error "
                f"{e['final_error_pct']:.2g} % (no feedback corrects it)."
            )
    sw = s.get("amplitude_sweep") or []
    if sw:
        lo, hi = sw[0], sw[-1]
        items.append(
            f"Step size sweep: the limit is {lo['ratio_to_slew_bound']:.3g} x the no-load flow "
            f"bound at {lo['amplitude']:g} rad and {hi['ratio_to_slew_bound']:.3g} x at "
            f"{hi['amplitude']:g} rad; against the full-drive steady-speed bound "
            f"{lo['ratio_to_steady_speed_bound']:.3g} x and "
            f"{hi['ratio_to_steady_speed_bound']:.3g} x."
        )
    sv = s["solver"]
    items.append(f"{sv['solves'] - sv['failures']} of {sv['solves']} OCP solves succeeded.")
    return Section("findings", "Findings", (Bullets(tuple(items)),))


def _assumptions(s: Mapping) -> Section:
    st = s["settings"]
    sm = ", ".join(f"{k} {v:g}" for k, v in st["smoothing"].items())
    extra = [
        f"The OCPs use the smooth model (smoothing widths: {sm}); every optimal drive is "
        "replayed on the exact model.",
        f"Final error tolerance of the OCPs: {st['final_error_tol']:g} (fraction of the step); "
        f"collocation grid {'/'.join(str(n) for n in st['n_intervals'])} intervals per phase; "
        f"monotone motion imposed: {'yes' if st['monotone'] else 'no'}.",
        f"Regularisation: end-time weight {st['reg_end_time']:g}, grid weight "
        f"{st['reg_grid_per_s']:g} per s.",
        *(f"{k}: {v}" for k, v in s["definitions"].items() if k == "pd"),
    ]
    u_max = s["params"]["u_max"]
    effects = []
    for sc in s["scenarios"]:
        tr = sc["rise"].get("trajectory")
        if tr:
            effects.append(
                f"u_max = {u_max:g} V: the min-rise drive of the {sc['name']} sits on the bound "
                f"{_bound_share(tr['t'], tr['u'], u_max):.0%} of the time, so the limit scales "
                "with the assumed saturation (this study did not vary u_max)."
            )
        e = sc["rise"].get("exact_open_loop")
        if e:
            effects.append(
                f"Smoothing: exact replay vs smooth OCP rise of the {sc['name']}: "
                f"{e['rise_time_s']:.5g} s vs {sc['rise']['rise_time_s']:.5g} s."
            )
    if s["params"]["beta"] == 0:
        effects.append("beta = 0 V: no deadband; its effect on the limit is not computed here.")
    return assumptions_section(s, effects, extra)


def _limit(s: Mapping) -> Section:
    rows = []
    for sc in s["scenarios"]:
        r, a, pd = sc["rise"], sc["arrival"], sc["pd"]
        lim = r["rise_time_s"]
        designs = [
            ("time-optimal min rise (smooth OCP)", r["ocp_metrics"], r["arrival_time_s"]),
            ("min rise: exact open-loop replay", r["exact_open_loop"]["metrics"], None),
            ("time-optimal min arrival (smooth OCP)", a["ocp_metrics"], a["arrival_time_s"]),
            ("min arrival: exact open-loop replay", a["exact_open_loop"]["metrics"], None),
        ]
        if sc.get("rise_non_monotone") and sc["rise_non_monotone"]["solver"]["success"]:
            f = sc["rise_non_monotone"]
            designs.append(("min rise, no monotone constraint", f["ocp_metrics"], None))
        designs.append(
            (f"PD Kp = {pd['kp']:g}, Kd = {pd['kd']:g} (exact)", pd["exact_metrics"], None)
        )
        for label, m, arrival in designs:
            if m is None:
                continue
            rows.append(
                (
                    sc["name"],
                    label,
                    m["rise_time_s"],
                    m["t10_s"],
                    m["t90_s"],
                    m["overshoot_pct"],
                    m["settling_time_s"],
                    m["final_error_pct"],
                    arrival,
                    None if m["rise_time_s"] is None else m["rise_time_s"] / lim,
                )
            )
    return Section(
        "limit",
        "The time-optimal limit and each design's ratio to it",
        (
            Text(
                "Definitions: "
                + "; ".join(f"{k}: {v}" for k, v in s["definitions"].items() if k != "pd")
                + "."
            ),
            Table(
                (
                    "step",
                    "design",
                    "rise [s]",
                    "t10 [s]",
                    "t90 [s]",
                    "overshoot [%]",
                    "settling [s]",
                    "final error [%]",
                    "arrival at rest [s]",
                    "rise / min rise",
                ),
                tuple(rows),
                "Rise 10-90 %, settling into a 2 % band, errors in % of the step; the last "
                "column divides each rise time by the time-optimal limit of its step",
            ),
            Bullets(
                (
                    f"Largest no-load speed |Kx| u_max / Vm = {s['no_load_speed_rad_s']:.4g} "
                    "rad/s (motor).",
                    f"Steady speed at full drive = {s['full_drive_speed_rad_s']:.4g} rad/s "
                    "(motor).",
                )
            ),
        ),
    )


def _constraints(s: Mapping) -> Section:
    u_max, tol = s["params"]["u_max"], s["settings"]["final_error_tol"]
    lines = [line for sc in s["scenarios"] for line in _active(sc, u_max, tol)]
    return Section(
        "constraints",
        "Constraints at the optimum",
        (
            Text(
                "Read off the saved optimal trajectories: the drive bound |u| <= u_max is at its "
                f"bound where |u| >= u_max (1 - {_AT_BOUND:g}); the no-overshoot constraint where "
                f"the peak reaches the target to within {100 * tol * _SAME_REL:g} % of the step; "
                "the monotone constraint by re-solving without it (no multipliers are saved)."
            ),
            Bullets(tuple(lines)),
        ),
    )


def _sweep(s: Mapping, figs: dict) -> Section:
    rows = tuple(
        (
            r["amplitude"],
            r["rise_time_s"],
            r["arrival_time_s"],
            r["slew_bound_s"],
            r["steady_speed_bound_s"],
            r["ratio_to_slew_bound"],
            r["ratio_to_steady_speed_bound"],
            r["status"],
            r["iterations"],
        )
        for r in s.get("amplitude_sweep") or []
    )
    blocks: list = [
        Table(
            (
                "step [rad]",
                "min rise [s]",
                "arrival [s]",
                "no-load flow bound [s]",
                "steady-speed bound [s]",
                "rise / flow bound",
                "rise / speed bound",
                "status",
                "iterations",
            ),
            rows,
            "Bounds: "
            + "; ".join(
                f"{k}: {s['definitions'][k]}" for k in ("slew_bound_s", "steady_speed_bound_s")
            ),
        )
    ]
    if "amplitude_sweep" in figs:
        blocks.append(figs["amplitude_sweep"])
    return Section("sweep", "Limit vs step size", tuple(blocks))


def _solver(s: Mapping) -> Section:
    rows = []
    for sc in s["scenarios"]:
        for key in ("rise", "arrival", "rise_non_monotone"):
            sol = sc.get(key)
            if not sol:
                continue
            sv = sol["solver"]
            rows.append(
                (
                    sc["name"],
                    key.replace("_", " "),
                    _grid(sol),
                    sv["status"],
                    sv["success"],
                    sv["iterations"],
                    len(sv.get("stages", [])),
                    sv["solve_time_s"],
                    sv["wall_time_s"],
                )
            )
    sv = s["solver"]
    return Section(
        "solver",
        "Solver statistics",
        (
            Table(
                (
                    "step",
                    "problem",
                    "grid",
                    "status",
                    "success",
                    "iterations",
                    "stages",
                    "solve time [s]",
                    "wall time [s]",
                ),
                tuple(rows),
                "IPOPT on the collocated OCP; iterations and times summed over the grid "
                "refinement stages",
            ),
            Text(
                f"{sv['solves']} solves (including the step size sweep), {sv['failures']} "
                f"failures; the whole study took {sv['study_wall_time_s']:.3g} s."
            ),
        ),
    )


def build(results_dir: Path, s: Mapping) -> Report:
    """The ``time_optimal`` report; figures read from ``results_dir``."""
    stems = [p.stem for p in sorted(Path(results_dir).glob("*.png"))]
    figs = {st: figure(results_dir, st, _FIGURE_CAPTIONS.get(st, st)) for st in stems}
    rest = [f for st, f in figs.items() if st not in ("trajectories", "amplitude_sweep")]
    mode = "--quick run (coarse grids, fewer step sizes)" if s["quick"] else "full run"
    traj = [figs["trajectories"]] if "trajectories" in figs else []
    return Report(
        "The physical limit: time-optimal steps of the servo",
        f"Study time_optimal, {mode}. Every number below is read from the saved summary.json.",
        (
            _findings(s),
            model_section(summary_family(s)),
            parameters_section(s),
            _assumptions(s),
            _limit(s),
            _constraints(s),
            Section("trajectories", "Optimal trajectories", tuple(traj)),
            _sweep(s, figs),
            _solver(s),
            *([Section("figures", "Other figures", tuple(rest))] if rest else []),
            provenance_section(s),
        ),
    )
