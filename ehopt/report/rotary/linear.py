"""Report of the ``linearize`` study (``results/linearize``), from its saved results.

Reads ``summary.json``, ``linearization.json`` (when the study wrote it) and
the PNG figures; classifies the saved poles by comparing them with the saved
hydraulic roots. Nothing is linearised, trimmed or simulated here.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from pathlib import Path

from ehopt.report.document import Bullets, Figure, Report, Section, Table, Text
from ehopt.report.sections import (
    assumptions_section,
    figure,
    model_section,
    parameters_section,
    provenance_section,
    summary_family,
)

_UNDEFINED = (
    "– = not defined: no crossover (the phase never reaches -180 deg or |L| never 1), or the "
    "loop is open at the point (shaft stuck or amplifier saturated)"
)
_FIGURE_CAPTIONS = {
    "bode_open_loop": "Open-loop Bode diagram of the loop broken at the valve input, with margins",
    "bode_closed_loop": (
        "Closed-loop Bode diagram ref -> theta_load of the linear model, overlaid with the first "
        "harmonic of exact-model sine sweeps at each amplitude"
    ),
    "root_locus_kp": "Root locus over Kp (Kd fixed); the marker is the design gain",
    "root_locus_kd": "Root locus over Kd (Kp fixed); the marker is the design gain",
    "pole_zero": "Open- and closed-loop poles and zeros",
    "step_linear_vs_exact": "Small reference step: linear model vs exact nonlinear model",
}


def _c(pair: Sequence[float]) -> complex:
    return complex(pair[0], pair[1])


def _cstr(z: complex) -> str:
    z = complex(z.real + 0.0, z.imag + 0.0)  # no "-0"
    if z.imag == 0:
        return f"{z.real:.4g}"
    return f"{z.real:.4g} {'+' if z.imag > 0 else '-'} {abs(z.imag):.4g}j"


def _close(a: float | None, b: float | None, rel: float = 1e-6) -> bool:
    if a is None or b is None:
        return False
    return abs(a - b) <= rel * max(abs(a), abs(b), 1e-9)


def _pole_role(z: complex, hyd: Mapping) -> str:
    """Which part of the plant a saved open-loop pole belongs to (by the saved roots)."""
    if z == 0:
        return "integrator (theta)"
    if z.imag == 0:
        for key, role in (
            ("valve_pole_rad_s", "valve lag -1/tau"),
            ("mechanical_pole_rad_s", "mechanical (slow root of the omega, p_load block)"),
            ("hydraulic_pole_rad_s", "hydraulic (fast root of the omega, p_load block)"),
        ):
            if _close(z.real, hyd.get(key)):
                return role
    return ""


def _load_linearization(results_dir: Path, s: Mapping) -> dict | None:
    if "linearization.json" not in s.get("files", []):
        return None
    path = results_dir / "linearization.json"
    if not path.is_file():
        raise FileNotFoundError(
            f"linearization.json listed in summary.json but missing from {str(results_dir)!r}"
        )
    return json.loads(path.read_text())


def _saturation_onsets(sw: Mapping) -> list[tuple[float, float, float]]:
    """(amplitude, first frequency with saturation, largest saturated fraction) per amplitude."""
    out = []
    for a, row in zip(sw["amplitudes_rad"], sw["saturated_fraction"], strict=True):
        hits = [(f, x) for f, x in zip(sw["frequencies_hz"], row, strict=True) if x and x > 0]
        if hits:
            out.append((a, hits[0][0], max(x for _, x in hits)))
    return out


def _never_moved(sw: Mapping) -> list[float]:
    """Amplitudes at which the shaft stayed stuck over the whole sweep."""
    return [
        a
        for a, row in zip(sw["amplitudes_rad"], sw["stuck_fraction"], strict=True)
        if all(x is not None and x >= 1.0 for x in row)
    ]


def _findings(s: Mapping) -> Section:
    m, hyd, op = s["margins"], s["hydraulics"], s["operating_point"]
    items = [f"Operating point {op['name']}: {op.get('description', '')}; regime: {s['regime']}."]
    items += [f"Linearised at a kink: {note}." for note in s["linearization_notes"]]
    poles = [_c(p) for p in s["poles_rad_s"]]
    items.append(
        "Open-loop poles [rad/s]: "
        + ", ".join(
            _cstr(z) + (f" ({role})" if (role := _pole_role(z, hyd)) else "") for z in poles
        )
        + "."
    )
    dh = s["delta_h"]
    kind = (
        "overdamped: the hydraulic mode is two real poles, no resonance peak"
        if dh > 1
        else "underdamped: a hydraulic resonance near omega_h"
    )
    kce, le = hyd["kce_m3_s_pa"], s["params"]["Le"]
    share = f"; leakage Le is {100 * le / kce:.3g} % of Kce = Le + Kc" if kce else ""
    items.append(
        f"Merritt's hydraulic natural frequency omega_h = {s['omega_h_rad_s']:.4g} rad/s and "
        f"damping ratio delta_h = {dh:.4g} ({kind}{share})."
    )
    if m["stable"]:
        items.append(
            f"Kp = {s['kp']:g}, Kd = {s['kd']:g}: stable; gain margin "
            f"{_db(m['gain_margin_db'])} at {_num(m['phase_crossover_rad_s'], 'rad/s')}, phase "
            f"margin {_num(m['phase_margin_deg'], 'deg', 3)} at "
            f"{_num(m['gain_crossover_rad_s'], 'rad/s')}, closed-loop bandwidth "
            f"{_num(m['bandwidth_rad_s'], 'rad/s')}."
        )
    else:
        items.append(
            f"Kp = {s['kp']:g}, Kd = {s['kd']:g}: the linearised closed loop is not "
            "asymptotically stable at this point (closed-loop poles: "
            + ", ".join(_cstr(_c(p)) for p in m["closed_loop_poles"])
            + ")."
        )
    for key, rl in s["root_locus"].items():
        lo, hi = rl["gain_range"]
        other = "Kd" if key == "kp" else "Kp"
        if rl["first_unstable_gain"] is None:
            items.append(
                f"Root locus over {key.capitalize()} ({other} = {rl['fixed']:g}): stable for "
                f"every gain in [{lo:g}, {hi:g}]."
            )
        else:
            items.append(
                f"Root locus over {key.capitalize()} ({other} = {rl['fixed']:g}): first unstable "
                f"at {key.capitalize()} = {rl['first_unstable_gain']:.4g} (of [{lo:g}, {hi:g}])."
            )
    for c in s["step_comparisons"]:
        items.append(
            f"{c['amplitude']:g} rad step, {c['label']}: linear model off by at most "
            f"{c['max_abs_error']:.3g} rad ({100 * c['relative_error']:.3g} % of the step)."
        )
    if s.get("step_comparison_at_point_skipped"):
        items.append(
            f"No small-step check at the point itself: {s['step_comparison_at_point_skipped']}."
        )
    sw = s.get("sine_sweep")
    if sw:
        for a in _never_moved(sw):
            items.append(
                f"Sine sweep at {a:g} rad: the shaft never broke away (stuck on every sample at "
                "every frequency; first-harmonic gain 0): friction hides the linear response."
            )
        for a, f, x in _saturation_onsets(sw):
            items.append(
                f"Sine sweep at {a:g} rad: the amplifier saturates from {f:.3g} Hz (up to "
                f"{x:.0%} of the samples), which the linear model does not see."
            )
    others = s.get("other_operating_points", [])
    if others:
        open_at = [o["operating_point"]["name"] for o in others if not o["margins"]["stable"]]
        pms = [o["margins"]["phase_margin_deg"] for o in others]
        pms = [x for x in pms if x is not None]
        if pms:
            items.append(
                f"Over the other {len(others)} operating points the phase margin ranges "
                f"{min(pms):.3g}..{max(pms):.3g} deg"
                + (f"; not asymptotically stable at {', '.join(open_at)}" if open_at else "")
                + "."
            )
    return Section("findings", "Findings", (Bullets(tuple(items)),))


def _num(x: float | None, unit: str = "", digits: int = 4) -> str:
    if x is None:
        return "n/a"
    return f"{x:.{digits}g}" + (f" {unit}" if unit else "")


def _db(x: float | None) -> str:
    return "infinite (no phase crossover)" if x is None else f"{x:.3g} dB"


def _assumptions(s: Mapping, lin: Mapping | None) -> Section:
    extra = [f"Kink side: {note}" for note in s["linearization_notes"]]
    if s.get("sine_sweep"):
        extra.append(f"Sine sweep about {s['sine_sweep_about']}.")
    effects = []
    if lin is not None:
        effects.append(
            f"beta = {s['params']['beta']:g} V: valve linearised with dVx/du = "
            f"{lin['valve_slope_dVx_du']:g} (deadband side "
            f"{s['operating_point']['sides']['deadband']})."
        )
    sw = s.get("sine_sweep")
    if sw:
        onsets = _saturation_onsets(sw)
        effects.append(
            f"u_max = {s['params']['u_max']:g} V: "
            + (
                "; ".join(
                    f"saturated in the sweep at {a:g} rad from {f:.3g} Hz "
                    f"(up to {x:.0%} of samples)"
                    for a, f, x in onsets
                )
                if onsets
                else "never reached in the sine sweep"
            )
            + "."
        )
    regime = s["operating_point"]["regime"]
    if regime.get("saturated"):
        effects.append("The operating point itself is saturated: the valve input has no effect.")
    return assumptions_section(s, effects, extra)


def _operating_point(s: Mapping) -> Section:
    op = s["operating_point"]
    rows = [
        ("theta (motor shaft)", op["theta_rad"], "rad"),
        ("theta_load", op.get("theta_load_rad"), "rad"),
        ("omega (motor)", op["omega_rad_s"], "rad/s"),
        ("p_load", op["p_load_Pa"], "Pa"),
        ("q (valve flow)", op["q_m3_s"], "m^3/s"),
        ("u (amplifier, before saturation)", op["u_V"], "V"),
        ("Vx (valve voltage)", op["vx_V"], "V"),
        ("t_load (external torque)", op["t_load_Nm"], "N m"),
    ]
    reg = op["regime"]
    reg_rows = [(_label(k), v) for k, v in reg.items()]
    reg_rows += [(f"kink side: {k}", v) for k, v in op.get("sides", {}).items()]
    cond = ", ".join(f"{k} = {v:g}" for k, v in op.get("conditions", {}).items())
    stats = op.get("stats", {})
    trim_text = (
        f"Trim: given {cond or 'nothing'}; residual {op['residual']:.3g}, success "
        f"{'yes' if op['success'] else 'no'}"
        + "".join(f", {k.replace('_', ' ')} {v}" for k, v in stats.items())
        + f". Linear states scaled as {s['scaling']}."
    )
    return Section(
        "operating_point",
        "Operating point and regime",
        (
            Text(f"{op['name']}: {op.get('description', '')}"),
            Table(("quantity", "value", "unit"), tuple(rows), "Trimmed equilibrium (SI units)"),
            Table(("regime", "value"), tuple(reg_rows), f"Regime: {s['regime']}"),
            Bullets(tuple(s["linearization_notes"]) or ("no kink at this point",)),
            Text(trim_text),
        ),
    )


def _label(key: str) -> str:
    """``friction_torque_Nm`` -> ``friction torque [N m]``."""
    for suffix, unit in (("_Nm", "N m"), ("_V", "V"), ("_Pa", "Pa"), ("_rad_s", "rad/s")):
        if key.endswith(suffix):
            return key.removesuffix(suffix).replace("_", " ") + f" [{unit}]"
    return key.replace("_", " ")


def _linear_model(lin: Mapping | None) -> Section | None:
    if lin is None:
        return None
    states = [f"{n} [{u}]" for n, u in zip(lin["states"], lin["state_units"], strict=True)]
    inputs = [f"{n} [{u}]" for n, u in zip(lin["inputs"], lin["input_units"], strict=True)]
    outputs = [f"{n} [{u}]" for n, u in zip(lin["outputs"], lin["output_units"], strict=True)]

    def mat(name: str, rows: Sequence[str], cols: Sequence[str]) -> Table:
        return Table(
            (f"{name}: row \\ column", *cols),
            tuple((r, *vals) for r, vals in zip(rows, lin[name], strict=True)),
        )

    return Section(
        "linear_model",
        "Linear model (scaled states)",
        (
            Text(
                f"{lin['model']}; scaling {lin['scaling']} (SI factors "
                f"{', '.join(f'{f:g}' for f in lin['scale_factors_SI'])}). "
                f"Controller: {lin['controller']['law']}. DC gain u -> omega: "
                f"{_num(lin.get('dc_gain_u_to_omega_rad_s_per_V'), 'rad/s/V')}."
            ),
            mat("A", [f"d{x}/dt" for x in lin["states"]], states),
            mat("B", [f"d{x}/dt" for x in lin["states"]], inputs),
            mat("C", outputs, states),
            mat("D", outputs, inputs),
        ),
    )


def _poles(s: Mapping, figs: dict[str, Figure]) -> Section:
    hyd = s["hydraulics"]
    open_rows = tuple(
        (_cstr(z), abs(z), _pole_role(z, hyd)) for z in (_c(p) for p in s["poles_rad_s"])
    )
    closed = tuple((_cstr(_c(p)), abs(_c(p))) for p in s["margins"]["closed_loop_poles"])
    zeros = s.get("zeros_u_to_theta_load", [])
    blocks = [
        Table(("open-loop pole [rad/s]", "|pole| [rad/s]", "role"), open_rows, "Plant poles"),
        Table(
            ("closed-loop pole [rad/s]", "|pole| [rad/s]"),
            closed,
            f"Closed loop with Kp = {s['kp']:g}, Kd = {s['kd']:g}",
        ),
        Text(
            "Zeros u -> theta_load: "
            + (", ".join(_cstr(_c(z)) for z in zeros) if zeros else "none")
            + "."
        ),
    ]
    if "pole_zero" in figs:
        blocks.append(figs["pole_zero"])
    return Section("poles", "Poles and zeros", tuple(blocks))


def _hydraulics(s: Mapping) -> Section:
    h, th = s["hydraulics"], s["theory_check"]
    rows = (
        ("omega_h = sqrt(4 Kh Vm^2/(Vc J))", h["omega_h_rad_s"], None, "rad/s"),
        ("delta_h (Merritt, this point's Kce)", h["delta_h"], None, "1"),
        ("a0 of s^2 + a1 s + a0", th["a0_jacobian"], th["a0_merritt"], "rad^2/s^2"),
        ("a1 of s^2 + a1 s + a0", th["a1_jacobian"], th["a1_merritt"], "rad/s"),
        ("omega_n = sqrt(a0)", h["omega_n_rad_s"], None, "rad/s"),
        ("zeta = a1/(2 sqrt(a0))", h["zeta"], None, "1"),
        ("Kq = dQ/dVx", h["kq_m3_s_v"], None, "m^3/s/V"),
        ("Kc = -dQ/dp_load", h["kc_m3_s_pa"], None, "m^3/s/Pa"),
        ("Kce = Le + Kc", h["kce_m3_s_pa"], None, "m^3/s/Pa"),
        ("mechanical pole", h["mechanical_pole_rad_s"], None, "rad/s"),
        ("hydraulic pole", h["hydraulic_pole_rad_s"], None, "rad/s"),
        ("valve pole -1/tau", h["valve_pole_rad_s"], None, "rad/s"),
    )
    return Section(
        "hydraulics",
        "Hydraulics vs Merritt",
        (
            Table(
                ("quantity", "from the Jacobian / formula", "Merritt's closed form", "unit"),
                rows,
                f"Relative differences Jacobian vs Merritt: a0 {th['a0_rel_error']:.2g}, "
                f"a1 {th['a1_rel_error']:.2g}",
            ),
        ),
    )


def _margins(s: Mapping, figs: dict[str, Figure]) -> Section:
    m = s["margins"]
    rows = (
        ("gain margin", m["gain_margin"], "1"),
        ("gain margin", m["gain_margin_db"], "dB"),
        ("phase crossover (gain margin measured)", m["phase_crossover_rad_s"], "rad/s"),
        ("phase margin", m["phase_margin_deg"], "deg"),
        ("gain crossover (phase margin measured)", m["gain_crossover_rad_s"], "rad/s"),
        ("stability margin min |1 + L(jw)|", m["stability_margin"], "1"),
        ("closed-loop bandwidth (-3 dB, ref -> theta_load)", m["bandwidth_rad_s"], "rad/s"),
        ("closed loop stable", m["stable"], ""),
    )
    blocks = [
        Text(f"Loop broken at the valve input, Kp = {m['kp']:g}, Kd = {m['kd']:g}."),
        Table(("margin", "value", "unit"), rows, _UNDEFINED),
    ]
    if "bode_open_loop" in figs:
        blocks.append(figs["bode_open_loop"])
    return Section("margins", "Stability margins", tuple(blocks))


def _root_locus(s: Mapping, figs: dict[str, Figure]) -> Section:
    rows = tuple(
        (
            rl["vary"],
            rl["fixed"],
            f"[{rl['gain_range'][0]:g}, {rl['gain_range'][1]:g}]",
            rl["n_gains"],
            rl["first_unstable_gain"],
        )
        for rl in s["root_locus"].values()
    )
    blocks = [
        Table(
            ("varied gain", "other gain fixed at", "range", "gains", "first unstable gain"),
            tuple(rows),
            "– = stable over the whole range",
        )
    ]
    blocks += [figs[k] for k in ("root_locus_kp", "root_locus_kd") if k in figs]
    return Section("root_locus", "Root loci", tuple(blocks))


def _grid_table(sw: Mapping, key: str, caption: str, scale: float = 1.0) -> Table:
    cols = ("amplitude [rad]", *(f"{f:.3g} Hz" for f in sw["frequencies_hz"]))
    rows = tuple(
        (a, *("–" if v is None else f"{scale * v:.3g}" for v in row))
        for a, row in zip(sw["amplitudes_rad"], sw[key], strict=True)
    )
    return Table(cols, rows, caption)


def _sweep(s: Mapping, figs: dict[str, Figure]) -> Section:
    sw = s.get("sine_sweep")
    blocks: list = []
    if "bode_closed_loop" in figs:
        blocks.append(figs["bode_closed_loop"])
    if not sw:
        blocks.insert(0, Text("No nonlinear sine sweep in this run (--no-sweep)."))
        return Section("sweep", "Closed-loop Bode and nonlinear sine sweep", tuple(blocks))
    st = sw["stats"]
    blocks[:0] = [
        Text(
            f"Exact model, Kp = {sw['kp']:g}, Kd = {sw['kd']:g}, about "
            f"{s['sine_sweep_about']}; first harmonic over {sw['periods']} periods after a "
            f"settling time of {min(sw['settle_s']):.3g}..{max(sw['settle_s']):.3g} s; "
            f"{st.get('simulations')} simulations, {st.get('friction_events')} stick/slip "
            f"events, {_num(st.get('wall_time_s'), 's', 3)}; all succeeded: "
            f"{'yes' if sw['success'] else 'no'}."
        )
    ]
    blocks += [
        _grid_table(sw, "gain", "First-harmonic gain |theta_load_1 / ref_1|"),
        _grid_table(sw, "phase_deg", "Phase [deg] (– where the gain is 0)"),
        _grid_table(sw, "u_amplitude_v", "First-harmonic amplitude of u after saturation [V]"),
        _grid_table(sw, "distortion", "Distortion: rms not explained by the first harmonic"),
        _grid_table(sw, "stuck_fraction", "Samples with the shaft stuck [%]", 100.0),
        _grid_table(sw, "saturated_fraction", "Samples with |u| > u_max [%]", 100.0),
    ]
    return Section("sweep", "Closed-loop Bode and nonlinear sine sweep", tuple(blocks))


def _step(s: Mapping, figs: dict[str, Figure]) -> Section:
    rows = tuple(
        (
            c["label"],
            c["operating_point"],
            c["amplitude"],
            c["max_abs_error"],
            100 * c["relative_error"],
            c["friction_events"],
            c["max_abs_du"],
        )
        for c in s["step_comparisons"]
    )
    blocks: list = [
        Table(
            (
                "run",
                "about",
                "step [rad]",
                "max |error| [rad]",
                "error [% of step]",
                "stick/slip events",
                "max |u - u_op| [V]",
            ),
            rows,
            "Linear model vs exact model, same small reference step",
        )
    ]
    if s.get("step_comparison_at_point_skipped"):
        blocks.append(Text(f"Not run at the point: {s['step_comparison_at_point_skipped']}."))
    if "step_linear_vs_exact" in figs:
        blocks.append(figs["step_linear_vs_exact"])
    return Section("step", "Linear vs exact: small step", tuple(blocks))


def _others(s: Mapping) -> Section | None:
    others = s.get("other_operating_points", [])
    if not others:
        return None
    rows = []
    for o in others:
        op, m = o["operating_point"], o["margins"]
        rows.append(
            (
                op["name"],
                o["regime"],
                op["omega_rad_s"],
                op["p_load_Pa"],
                op["u_V"],
                op["t_load_Nm"],
                ", ".join(_cstr(_c(p)) for p in o["poles_rad_s"]),
                o["delta_h"],
                m["gain_margin_db"],
                m["phase_margin_deg"],
                m["bandwidth_rad_s"],
                m["stable"],
            )
        )
    notes = [
        f"{o['operating_point']['name']}: {o['operating_point'].get('description', '')}"
        + ("; " + "; ".join(o["linearization_notes"]) if o["linearization_notes"] else "")
        for o in others
    ]
    return Section(
        "operating_points",
        "Other operating points",
        (
            Table(
                (
                    "point",
                    "regime",
                    "omega [rad/s]",
                    "p_load [Pa]",
                    "u [V]",
                    "t_load [N m]",
                    "open-loop poles [rad/s]",
                    "delta_h",
                    "GM [dB]",
                    "PM [deg]",
                    "bandwidth [rad/s]",
                    "stable",
                ),
                tuple(rows),
                f"Same gains Kp = {s['kp']:g}, Kd = {s['kd']:g}; {_UNDEFINED}",
            ),
            Bullets(tuple(notes)),
        ),
    )


def _checks(s: Mapping) -> Section:
    th, sc = s["theory_check"], s["scaling_check"]
    return Section(
        "checks",
        "Numerical checks",
        (
            Bullets(
                (
                    f"Jacobian quadratic vs Merritt's closed forms: relative error a0 "
                    f"{th['a0_rel_error']:.2g}, a1 {th['a1_rel_error']:.2g}.",
                    f"Poles and margins under the scalings {', '.join(sc['scalings'])}: largest "
                    f"relative difference {sc['max_relative_difference']:.2g}.",
                )
            ),
        ),
    )


def build(results_dir: Path, s: Mapping) -> Report:
    """The ``linearize`` report; figures and ``linearization.json`` read from ``results_dir``."""
    lin = _load_linearization(results_dir, s)
    stems = [name.removesuffix(".png") for name in s["figures"]]
    figs = {st: figure(results_dir, st, _FIGURE_CAPTIONS.get(st, st)) for st in stems}
    placed = {
        "pole_zero",
        "bode_open_loop",
        "root_locus_kp",
        "root_locus_kd",
        "bode_closed_loop",
        "step_linear_vs_exact",
    }
    rest = [f for st, f in figs.items() if st not in placed]
    mode = "--quick run (small sweep, short simulations)" if s["quick"] else "full run"
    sections = [
        _findings(s),
        model_section(summary_family(s)),
        parameters_section(s),
        _assumptions(s, lin),
        _operating_point(s),
        _linear_model(lin),
        _poles(s, figs),
        _hydraulics(s),
        _margins(s, figs),
        _root_locus(s, figs),
        _sweep(s, figs),
        _step(s, figs),
        _others(s),
        _checks(s),
        Section("figures", "Other figures", tuple(rest)) if rest else None,
        provenance_section(s),
    ]
    return Report(
        f"Linearisation at '{s['operating_point']['name']}': poles, margins, Bode, root loci",
        f"Study linearize, {mode}; Kp = {s['kp']:g}, Kd = {s['kd']:g}. Every number below is "
        "read from the saved summary.json and linearization.json.",
        tuple(sec for sec in sections if sec is not None),
    )
