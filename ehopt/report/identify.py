"""Report of the ``identify`` study (``results/identify``), from its saved summary.

Estimates with 95 % intervals against the truth, the model-mismatch bias,
identifiability flags, interval coverage and solver statistics, all read from
``summary.json``; the measured records are the CSV files beside it. Nothing is
fitted or simulated here. The model section and the parameter table are the summary's
family's (`summary_family`: the family of its ``params`` table, the rotary servo for
the summaries the rotary study writes, which have none); the rest of the wording
(noise on the load angle, Table 1) is the rotary study's, the only one written so far.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

from ehopt.report.document import Bullets, Report, Section, Table, Text
from ehopt.report.sections import figure, model_section, provenance_section, summary_family

_Z95 = 1.96  # the study's 95 % interval: estimate +- 1.96 std
_FIGURE_CAPTIONS = {
    "fits": "Measured records (exact simulation + noise) and the fitted smooth model; residuals",
    "confidence": (
        "Estimate errors with 95 % intervals (noisy fits) and the noise-free fit (bias), "
        "% of the truth"
    ),
}


def _setup(s: Mapping) -> Section:
    noise, g = s["noise_std"], s["gains"]
    text = (
        "Synthetic closed-loop records from the exact simulator (Table 1 parameters, "
        f"Kp = {g['kp']:g}, Kd = {g['kd']:g}) with white noise "
        f"{1e3 * noise['theta_load_rad']:g} mrad on the load angle and {1e3 * noise['u_V']:g} mV "
        f"on u; the smooth model (friction width {s['smoothing']['speed']:g} rad/s) is fitted "
        f"from a start {100 * (s['start_factor'] - 1):.0f} % off the truth. Bias = the same fit "
        "on noise-free data (smooth-vs-exact model mismatch)."
    )
    rows = tuple(
        (name, b["description"], b["samples"], f"{name}.csv")
        for name, b in s["experiments"].items()
    )
    return Section(
        "setup",
        "Experiments",
        (
            Text(text),
            Table(
                ("experiment", "record", "samples", "file"),
                rows,
                "CSV columns t [s], ref [rad], theta_load [rad], u [V]: fit them with "
                f"'ehopt identify FILE.csv --kp {g['kp']:g} --kd {g['kd']:g}'",
            ),
        ),
    )


def _parameters(s: Mapping) -> Section:
    table = summary_family(s).params_type  # units and descriptions of the family's table
    rows = tuple(
        (name, value, table.unit(name), table.description(name))
        for name, value in s["truth"].items()
    )
    return Section(
        "parameters",
        "Parameters",
        (
            Table(
                ("name", "truth", "unit", "description"),
                rows,
                "True values of the parameters this study fits (SI units); the summary does not "
                "record the rest of the parameter vector",
            ),
        ),
    )


def _assumptions(s: Mapping) -> Section:
    sm = ", ".join(f"{k} {v:g}" for k, v in s["smoothing"].items())
    items = [
        f"Measurement noise (assumed, white): {1e3 * s['noise_std']['theta_load_rad']:g} mrad on "
        f"the load angle, {1e3 * s['noise_std']['u_V']:g} mV on u.",
        f"Smooth model inside the fit, smoothing widths: {sm}.",
        f"Start of every fit: {s['start_factor']:g} x the truth."
        if not any("start" in b["noise_free"] for b in s["experiments"].values())
        else f"Start of the noisy fits: {s['start_factor']:g} x the truth; of the noise-free "
        "fits (quick run): the noisy fit's estimates.",
        "beta and u_max are not recorded in this summary (the records come from the study's "
        "preset).",
    ]
    effects = [
        f"{name}: model-mismatch bias (noise-free fit) up to "
        f"{b['max_bias_over_ci_half_width']:.2f} of the 95 % interval half-width"
        for name, b in s["experiments"].items()
    ]
    return Section(
        "assumptions",
        "Assumptions",
        (
            Bullets(tuple(items)),
            Text("Effect of the smooth model, from runs of this study:"),
            Bullets(tuple(effects)),
        ),
    )


def _estimates(s: Mapping) -> Section:
    rows = []
    for name, b in s["experiments"].items():
        for r, c in zip(b["noisy"]["parameters"], b["noise_free"]["parameters"], strict=True):
            half = _Z95 * r["std"]
            rows.append(
                (
                    name,
                    f"{r['name']} [{r['unit']}]",
                    r["truth"],
                    r["estimate"],
                    half,
                    r["z"],
                    r["truth_in_ci95"],
                    c["error"],
                    abs(c["error"]) / half if half else None,
                )
            )
    return Section(
        "estimates",
        "Estimates vs truth",
        (
            Table(
                (
                    "experiment",
                    "parameter",
                    "truth",
                    "estimate",
                    "95 % CI half-width",
                    "z",
                    "truth in CI",
                    "bias",
                    "bias / CI half-width",
                ),
                tuple(rows),
                "z = (estimate - truth)/std of the noisy fit; bias = error of the noise-free fit",
            ),
        ),
    )


def _identifiability(s: Mapping) -> Section:
    blocks: list = [Text("Flags raised by identify, per set of fitted parameters:")]
    for key, blk in s["identifiability"].items():
        flags = ", ".join(
            f"{r['name']} {'ok' if r['identifiable'] else 'NOT identifiable'} "
            f"(+-{100 * r['relative_ci95']:.3g} %)"
            for r in blk["parameters"]
        )
        blocks.append(Bullets((f"{key}: {flags}", *blk["issues"])))
        names = [r["name"] for r in blk["parameters"]]
        blocks.append(
            Table(
                ("correlation", *names),
                tuple((n, *row) for n, row in zip(names, blk["correlation"], strict=True)),
                f"{key}: correlation of the estimates; solver success "
                f"{'yes' if blk['success'] else 'no'}",
            )
        )
    return Section("identifiability", "Identifiability", tuple(blocks))


def _coverage(s: Mapping) -> Section | None:
    cov = s.get("coverage")
    if not cov:
        return None
    rows = tuple((n, cov["z_std"][n], cov["inside_ci95_fraction"][n] * 100) for n in cov["z_std"])
    return Section(
        "coverage",
        "Coverage of the stated intervals",
        (
            Table(
                ("parameter", "std of (estimate - truth)/std", "truth inside the 95 % CI [%]"),
                rows,
                f"{cov['fits']} fits of the fast step, noise seeds {cov['seeds'][0]}.."
                f"{cov['seeds'][-1]}; exact intervals give 1 and 95 %",
            ),
        ),
    )


def _solver(s: Mapping) -> Section:
    rows = []
    for name, b in s["experiments"].items():
        for kind in ("noisy", "noise_free"):
            f = b[kind]
            st = f["stats"]
            ac = st.get("residual_lag1_autocorrelation", {})
            rows.append(
                (
                    name,
                    kind.replace("_", "-"),
                    f["status"],
                    f["success"],
                    st.get("iterations"),
                    st.get("variables"),
                    st.get("residuals"),
                    st.get("shooting_intervals"),
                    ac.get("theta_load"),
                    st.get("wall_time_s"),
                )
            )
    solver = next(iter(s["experiments"].values()))["noisy"]["stats"]
    issues = [
        f"{name} ({kind}): {msg}"
        for name, b in s["experiments"].items()
        for kind in ("noisy", "noise_free")
        for msg in (*b[kind]["issues"], *b[kind].get("warnings", []))
    ]
    blocks: list = [
        Text(f"{solver.get('solver')}; integrator {solver.get('integrator')}."),
        Table(
            (
                "experiment",
                "data",
                "status",
                "success",
                "iterations",
                "variables",
                "residuals",
                "shooting intervals",
                "residual lag-1 autocorr. theta_load",
                "wall time [s]",
            ),
            tuple(rows),
            "White residuals give a lag-1 autocorrelation near 0",
        ),
        Text(
            f"All fits succeeded: {'yes' if s['success'] else 'no'}; the study took "
            f"{s['wall_time_s']:.3g} s."
        ),
    ]
    if issues:
        blocks.append(Bullets(tuple(issues)))
    return Section("solver", "Solver statistics", tuple(blocks))


def build(results_dir: Path, s: Mapping) -> Report:
    """The ``identify`` report; figures read from ``results_dir``."""
    stems = [p.stem for p in sorted(Path(results_dir).glob("*.png"))]
    figs = [figure(results_dir, st, _FIGURE_CAPTIONS.get(st, st)) for st in stems]
    mode = (
        "--quick run (shorter sine, no stalled step, coarser fit grid)"
        if s["quick"]
        else "full run"
    )
    sections = [
        Section("findings", "Findings", (Bullets(tuple(s["findings"])),)),
        _setup(s),
        model_section(summary_family(s)),
        _parameters(s),
        _assumptions(s),
        _estimates(s),
        _identifiability(s),
        _coverage(s),
        _solver(s),
        Section("figures", "Figures", tuple(figs)),
        provenance_section(s),
    ]
    return Report(
        "Parameter identification from closed-loop records",
        f"Study identify, {mode}. Every number below is read from the saved summary.json.",
        tuple(sec for sec in sections if sec is not None),
    )
