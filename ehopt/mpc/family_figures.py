"""Figures of the family NMPC study (`ehopt.mpc.family_study`), in the family's units.

Every curve is one the study has just simulated (its ``traces``); positions are drawn
relative to the family's reference origin in the position's display unit (the
cylinder's mm), times in ms.
"""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from ehopt.model.family import Family  # noqa: E402

__all__ = ["figures"]

LABELS = {
    "nmpc_full": "NMPC, full state",
    "nmpc_measured": "NMPC, measured outputs",
    "pd_deployable": "deployable PD",
}


def figures(family: Family, steps: dict, traces: dict, limits: dict) -> dict:
    """``{stem: Figure}``: each step's responses, its mismatch cases, the Monte Carlo."""
    pos = family.position.quantity
    f, unit = pos.display_factor, pos.shown_unit
    out = {}
    for sc, amp in steps.items():
        fig, (ax, au) = plt.subplots(2, 1, figsize=(7, 5.5), sharex=True)
        for name, tr in traces["nominal"][sc].items():
            t = 1e3 * np.asarray(tr["t"])
            ax.plot(t, f * np.asarray(tr["position_rel"]), label=LABELS[name])
            au.step(t, tr["u"], where="post", label=LABELS[name])
        ax.axhline(f * amp, color="k", lw=0.8, ls="--", label="reference")
        lim = limits[sc]["rise_time_s"]
        title = f"{sc}: {family.name}, step {f * amp:+g} {unit}"
        if lim:
            title += f" (time-optimal rise {1e3 * lim:.4g} ms)"
        ax.set_title(title)
        ax.set_ylabel(f"{pos.name} - origin [{unit}]")
        au.set_ylabel("valve command u [V]")
        au.set_xlabel("t [ms]")
        ax.legend(fontsize=8)
        ax.grid(alpha=0.3)
        au.grid(alpha=0.3)
        out[f"response_{sc}"] = fig
        fig, ax = plt.subplots(figsize=(7, 4))
        for case, per in traces["mismatch"].items():
            tr = per[sc]
            ax.plot(1e3 * np.asarray(tr["t"]), f * np.asarray(tr["position_rel"]), lw=1, label=case)
        tr = traces["nominal"][sc]["nmpc_measured"]
        ax.plot(1e3 * np.asarray(tr["t"]), f * np.asarray(tr["position_rel"]), "k", lw=1.5,
                label="nominal")  # fmt: skip
        ax.axhline(f * amp, color="k", lw=0.8, ls="--")
        ax.set_title(f"{sc}: measured-output NMPC on the mismatch plants")
        ax.set_xlabel("t [ms]")
        ax.set_ylabel(f"{pos.name} - origin [{unit}]")
        ax.legend(fontsize=7, ncol=2)
        ax.grid(alpha=0.3)
        out[f"mismatch_{sc}"] = fig
    mc = traces["mc"]
    rows = mc["draws_table"]
    fig, axes = plt.subplots(1, len(steps), figsize=(4 * len(steps), 3.5), squeeze=False)
    for ax, sc in zip(axes[0], steps, strict=True):
        for ctrl, label in (("nmpc", "measured NMPC"), ("pd", "deployable PD")):
            over = [r[f"{ctrl}_{sc}"]["overshoot_pct"] or 0.0 for r in rows]
            ax.hist(over, bins=30, alpha=0.6, label=label)
        ax.set_title(f"{sc}: overshoot over {mc['draws']} draws")
        ax.set_xlabel("overshoot [%]")
        ax.legend(fontsize=8)
    fig.tight_layout()
    out["monte_carlo"] = fig
    return out
