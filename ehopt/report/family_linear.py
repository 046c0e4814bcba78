"""Report of the linearisation study of a family (``ehopt linearize --preset cylinder``).

Reads the folder's ``summary.json`` (written by `ehopt.linear.family_study`) and its
figures: the operating points with their trimmed states, the hydraulic mode of each
(from the Jacobian, and the family's closed form at rest where it states one), the
margins of the PD loop at every point, and the Bode and root-locus figures at the
chosen point. Nothing is solved here.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from pathlib import Path

from ehopt.report.document import Bullets, Figure, Report, Section, Table, Text

_CAPTIONS = {
    "bode_open_loop": "Open loop L(jw), broken at the valve input",
    "bode_closed_loop": "Closed loop from the position reference to the position",
    "root_locus_kp": "Closed-loop poles over Kp at the chosen Kd; the current gains marked",
}


def build(results_dir: str | Path, summary: Mapping) -> Report:
    """The report of a ``linearize_family`` results folder."""
    folder = Path(results_dir)
    s = summary
    pos = s["position"]
    rows, findings = [], []
    for p in s["points"]:
        m = p["margins"]
        rows.append((p["name"], p["description"], p["omega_h_rad_s"],
                     p.get("omega_h_closed_form_rad_s"), p["delta_h"], m["gain_margin_db"],
                     m["phase_margin_deg"], m["bandwidth_rad_s"], m["stable"]))  # fmt: skip
        if not m["stable"]:
            findings.append(f"At {p['name']} the PD loop (Kp = {s['kp']:g}, Kd = {s['kd']:g}) "
                            "is unstable in the linearisation.")  # fmt: skip

    def gm(p) -> float:  # JSON has no infinity: None is a loop whose phase never crosses -180
        value = p["margins"]["gain_margin_db"]
        return math.inf if value is None else value

    worst = min(s["points"], key=gm)
    shown = "infinite (no phase crossover)" if gm(worst) == math.inf else f"{gm(worst):.3g} dB"
    findings.insert(0, f"Smallest gain margin at {worst['name']}: {shown}.")
    modes = [p for p in s["points"] if p["delta_h"] is not None]  # None: no complex pair
    if modes:
        lightest = min(modes, key=lambda p: p["delta_h"])
        findings.append(f"Lightest-damped oscillatory mode at {lightest['name']}: "
                        f"omega_h = {lightest['omega_h_rad_s']:.4g} rad/s, "
                        f"delta_h = {lightest['delta_h']:.3g}.")  # fmt: skip
    else:
        findings.append("No operating point has an oscillatory open-loop mode.")
    figures = tuple(
        Figure((folder / name).read_bytes(), name, _CAPTIONS.get(name[:-4], name))
        for name in s["figures"]
        if (folder / name).is_file()
    )
    state_rows = tuple((p["name"], *p["x"], p["u_V"]) for p in s["points"])
    states = [f"{q['name']} [{q['unit']}]" for q in s["states"]]
    params = tuple((n, v, s["units"][n]) for n, v in s["params"].items())
    sections = (
        Section("findings", "Findings", (Bullets(tuple(findings)),)),
        Section(
            "margins",
            "Operating points and margins",
            (
                Table(
                    (
                        "point",
                        "description",
                        "omega_h [rad/s]",
                        "closed form [rad/s]",
                        "delta_h",
                        "gain margin [dB]",
                        "phase margin [deg]",
                        "bandwidth [rad/s]",
                        "stable",
                    ),
                    tuple(rows),
                ),
                Text(
                    f"Loop broken at the valve input; the paper's law in {s['family']} units at "
                    f"Kp = {s['kp']:g}, Kd = {s['kd']:g}; position {pos['name']} [{pos['unit']}]."
                ),
            ),
        ),  # fmt: skip
        Section(
            "states", "Trimmed states", (Table(("point", *states, "u [V]"), state_rows),)
        ),  # fmt: skip
        Section(
            "figures", f"Frequency response and root locus at {s['operating_point']}", figures
        ),  # fmt: skip
        Section("parameters", "Parameters", (Table(("name", "value", "unit"), params),)),
        Section(
            "provenance",
            "Provenance",
            (
                Table(
                    ("key", "value"), tuple((k, str(v)) for k, v in s.get("provenance", {}).items())
                ),
            ),
        ),  # fmt: skip
    )
    return Report(f"Linearisation: {s['family_title']}",
                  f"{len(s['points'])} operating points; Kp = {s['kp']:g}, Kd = {s['kd']:g}",
                  sections)  # fmt: skip
