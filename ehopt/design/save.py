"""The page's **save**: a study file and the report of the current design, into a folder.

The study file is the page's study with the current gains as the NLP's starting
gains (``[gains] kp_initial, kd_initial``), the current step amplitudes and the
parameter overrides in ``[parameters]``; relative paths (a preset file, a
confidence region's file) are made absolute so the file works from its new folder.
It is checked by `ehopt.tuning.study_file.parse_study` before anything is written,
so ``ehopt tune FOLDER/study.toml`` tunes from exactly what the page showed.

The folder gets ``summary.json`` (study ``design``: gains, overrides, exact metrics
per scenario, the time-optimal limit, margins at the operating point), the figures
and ``report.html`` / ``report.md`` built from the saved folder by `ehopt.report`,
written through `ehopt.io.write_results` (atomically). An existing folder is
replaced only if it is empty or was written by a previous save.

The folder is named relative to the save root (the folder ``ehopt design`` was
started in, or its ``--save-root``), passed in by the caller: `check_folder` refuses
an absolute path, a ``~`` path and any path that leaves the root once ``..`` and
symbolic links are resolved (the root itself included), before anything is written.
"""

from __future__ import annotations

import json
import re
import threading
import tomllib
from pathlib import Path

import control as ct
import numpy as np
from matplotlib.figure import Figure

from ehopt.design import views
from ehopt.design.inputs import DesignState, FieldError
from ehopt.io import write_results
from ehopt.linear.linearization import LinearPlant
from ehopt.linear.locus import root_locus_figure
from ehopt.linear.loop import OperatingLoop, operating_margins
from ehopt.linear.rotary.plots import open_loop_bode_figure
from ehopt.report.builders import build_report
from ehopt.report.document import write_report
from ehopt.sim.plots import new_figure, styled
from ehopt.tuning.plots import control_figure, response_figure
from ehopt.tuning.study_file import StudyError, parse_study

__all__ = ["check_folder", "loop_bode_figure", "save_design", "study_toml", "toml_text"]

LIMIT_WAIT_S = 120.0  # a save waits this long for a time-optimal solve still running
_BARE = re.compile(r"[A-Za-z0-9_-]+")
_lock = threading.Lock()  # one save at a time: figures and folder swaps


def _key(k: str) -> str:
    return k if _BARE.fullmatch(k) else json.dumps(k)


def _value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if not np.isfinite(v):
            raise ValueError(f"{v} cannot be written to TOML")
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v, ensure_ascii=False)  # a JSON string is a TOML basic string
    if isinstance(v, list):
        return "[" + ", ".join(_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{_key(k)} = {_value(x)}" for k, x in v.items()) + " }"
    raise TypeError(f"cannot write {type(v).__name__} to TOML: {v!r}")


def toml_text(data: dict, header: str = "") -> str:
    """TOML of a study mapping: tables of values and the ``[[scenarios]]`` array of tables."""
    out = [header] if header else []
    tables = []
    for name, section in data.items():
        if isinstance(section, list) and section and all(isinstance(s, dict) for s in section):
            for entry in section:
                tables.append(f"\n[[{_key(name)}]]")
                tables += [f"{_key(k)} = {_value(v)}" for k, v in entry.items()]
        elif isinstance(section, dict):
            tables.append(f"\n[{_key(name)}]")
            tables += [f"{_key(k)} = {_value(v)}" for k, v in section.items()]
        else:  # top-level keys come before the first table
            out.append(f"{_key(name)} = {_value(section)}")
    return "\n".join(out + tables) + "\n"


def _absolute(raw: str, base_dir: Path | None) -> str:
    path = Path(raw)
    return str((base_dir / path).resolve()) if base_dir and not path.is_absolute() else raw


def study_toml(source_text: str, base_dir: Path | None, state: DesignState) -> str:
    """The study file of the current design (see the module docstring)."""
    data = tomllib.loads(source_text)
    overrides = dict(state.overrides)
    meta = data.setdefault("study", {})
    note = f"saved by ehopt design at Kp = {state.kp:.6g}, Kd = {state.kd:.6g}"
    meta["description"] = f"{meta.get('description', '')} ({note})".strip()
    preset = meta.get("preset")
    if isinstance(preset, str) and preset.endswith(".toml"):
        meta["preset"] = _absolute(preset, base_dir)
    if overrides:
        data["parameters"] = {**data.get("parameters", {}), **overrides}
    for i, sc in enumerate(data.get("scenarios", [])):
        sc["amplitude"] = state.amplitudes[i]
        own = {k: v for k, v in sc.get("parameters", {}).items() if k not in overrides}
        if own:
            sc["parameters"] = own
        else:
            sc.pop("parameters", None)
    data.setdefault("gains", {}).update(kp_initial=state.kp, kd_initial=state.kd)
    region = data.get("confidence_region")
    if isinstance(region, dict) and isinstance(region.get("file"), str):
        region["file"] = _absolute(region["file"], base_dir)
    # `study` first, so the file reads like the shipped ones
    ordered = {"study": data.pop("study"), **data}
    return toml_text(ordered, f"# Tuning study saved by `ehopt design` ({note}).")


def check_folder(raw: object, root: Path) -> Path:
    """The folder a save may write, resolved; FieldError ``folder`` otherwise.

    Parameters
    ----------
    raw : the folder named on the page, relative to ``root``
    root : the save root (an existing folder); the result lies strictly inside it,
        after ``..`` and symbolic links are resolved

    Returns
    -------
    The resolved folder (nothing is written here).
    """
    if not isinstance(raw, str) or not raw.strip():
        raise FieldError("folder", raw, "name a folder to save into, e.g. designs/kp26")
    text = raw.strip()
    base = Path(root).resolve()
    if Path(text).is_absolute() or text.startswith("~"):
        raise FieldError("folder", raw, f"name a folder relative to the save root {str(base)!r} "
                         "(e.g. designs/kp26), not an absolute path")  # fmt: skip
    try:
        path = (base / text).resolve()
    except (OSError, ValueError, RuntimeError) as err:  # a NUL byte, a symlink loop
        raise FieldError("folder", raw, f"not a usable folder name ({err})") from None
    if path == base:
        raise FieldError("folder", raw, f"{text!r} is the save root {str(base)!r} itself: name "
                         "a folder inside it, e.g. designs/kp26")  # fmt: skip
    if not path.is_relative_to(base):
        raise FieldError("folder", raw, f"{text!r} leads to {str(path)!r}, outside the save root "
                         f"{str(base)!r}: name a folder inside it")  # fmt: skip
    parent = path.parent
    if not parent.is_dir():
        raise FieldError("folder", raw, f"folder {str(parent)!r} (the parent) does not exist")
    if path.exists():
        if not path.is_dir():
            raise FieldError("folder", raw, f"{str(path)!r} exists and is not a folder")
        summary = path / "summary.json"
        written_here = False
        if summary.is_file():
            try:
                written_here = json.loads(summary.read_text())["provenance"]["study"] == "design"
            except (OSError, ValueError, KeyError, TypeError):
                written_here = False
        if any(path.iterdir()) and not written_here:
            raise FieldError(
                "folder", raw, f"{str(path)!r} holds other files; save replaces a folder only if "
                "it is empty or was written by a previous save: name a new one",
            )  # fmt: skip
    return path


def _verdict(block: dict, tol: dict) -> list[str]:
    m, reasons = block["metrics"], []
    if not m["rose"]:
        reasons.append("never reaches 90 % of the step")
    if m["overshoot_pct"] > tol["overshoot_pct"]:
        reasons.append(f"overshoot {m['overshoot_pct']:.4g} % > {tol['overshoot_pct']:g} %")
    if abs(m["final_error_pct"]) > tol["final_error_pct"]:
        reasons.append(
            f"final error {m['final_error_pct']:.4g} % outside +/-{tol['final_error_pct']:g} %"
        )
    return reasons


def save_design(session, state: DesignState, folder: object, *, root: Path) -> dict:
    """Write the study file, summary, figures and report of ``state`` into ``folder``.

    Parameters
    ----------
    session : the `ehopt.design.session.DesignSession`
    state : the validated page state
    folder : the folder named on the page, relative to ``root`` (checked by `check_folder`)
    root : the save root: nothing is written outside it

    Returns
    -------
    ``{"folder": path, "files": [...], "verdict": ...}``
    """
    path = check_folder(folder, root)
    study = session.study
    text = study_toml(session.study_text, session.study_dir, state)
    try:  # the file must load back to the page's design, or nothing is written
        saved = parse_study(text, str(path / "study.toml"), base_dir=path)
    except StudyError as err:
        raise FieldError("folder", folder, f"the study file would not load: {err}") from None
    if (saved.options.kp_initial, saved.options.kd_initial) != (state.kp, state.kd):
        raise RuntimeError("the saved study file does not hold the page's gains")
    scenarios = session.scenarios(state)
    runs = views.step_runs(scenarios, state.kp, state.kd, state.implementation)
    limits = [session.limit(sc, wait=LIMIT_WAIT_S) if study.time_optimal else None
              for sc in scenarios]  # fmt: skip
    params = session.params(state)
    plant = session.plant(params, state.op)  # FieldError "op" if it does not trim
    margins = operating_margins(params, state.kp, state.kd, state.op)
    gains = np.unique(np.r_[np.geomspace(0.01, 1000.0, 240), state.kp])
    locus = views.loop_locus(plant, state.kd, gains)
    o = study.options
    tol = {
        "overshoot_pct": o.certify_overshoot_pct,
        "final_error_pct": o.final_error_pct,
        "phase_margin_deg": o.phase_margin_deg,
    }
    rows = []
    for sc, r, lim in zip(scenarios, runs, limits, strict=True):
        res = lim["result"] if lim is not None and lim["status"] == "ready" else None
        m = r.step_metrics().to_dict()
        row = {
            "name": sc.name,
            "amplitude": sc.amplitude,
            "t_final": sc.t_final,
            "metrics": m,
            "friction_events": len(r.events),
            "params": sc.params.to_dict(),
            "time_optimal": None if lim is None else {
                "status": lim["status"],
                "message": lim.get("message"),
                "rise_time_s": None if res is None else res.rise_time_s,
            },
            "ratio_to_time_optimal": None if res is None or m["rise_time_s"] is None
            else m["rise_time_s"] / res.rise_time_s,
        }  # fmt: skip
        row["reasons"] = _verdict(row, tol)
        rows.append(row)
    reasons = [f"{r['name']}: {x}" for r in rows for x in r["reasons"]]
    pm_ok = tol["phase_margin_deg"] is None or margins.phase_margin_deg >= tol["phase_margin_deg"]
    verdict = {
        "meets_tolerances": not reasons,
        "phase_margin_ok": bool(pm_ok),
        "message": ("meets the study's tolerances on the exact plant (overshoot, final error)"
                    if not reasons else "misses the study's tolerances: " + "; ".join(reasons)),
    }  # fmt: skip
    summary = {
        "study": {
            "name": "design",
            "from_study": study.name,
            "source": study.source,
            "description": study.description,
        },
        "family": {"name": session.family.name, "title": session.family.title},
        "gains": {"kp": state.kp, "kd": state.kd},
        "implementation": None if state.implementation is None else state.implementation.to_dict(),
        "implementation_text": "analog loop (the paper's)"
        if state.implementation is None
        else state.implementation.describe(),
        "overrides": dict(state.overrides),
        "operating_point": {
            "name": state.op,
            "description": f"{plant.description}; {plant.regime}",
            "notes": list(plant.notes),
        },
        "params": params.to_dict(),
        "params_table": params.table(),
        "tolerances": tol,
        "scenarios": rows,
        "margins": margins.to_dict(),
        "verdict": verdict,
        "study_file": "study.toml",
        "markers": session.markers(),
    }
    design = {"label": "design", "kp": state.kp, "kd": state.kd, "success": True, "runs": runs}
    sc_rows = [{"name": sc.name, "amplitude": sc.amplitude} for sc in scenarios]
    lim_res = [lim["result"] if lim and lim["status"] == "ready" else None for lim in limits]
    family = session.family
    figures = {
        "step_responses": response_figure(
            sc_rows, [design], lim_res, family, float(family.reference_origin(params))
        ),  # fmt: skip
        "control_signals": control_figure(sc_rows, [design], lim_res),
        "root_locus": root_locus_figure(locus, state.kp),
    }
    if not plant.loop_open:
        figures["bode_open_loop"] = (
            open_loop_bode_figure(plant.plant, margins, views.BODE_W)  # the rotary servo's own
            if isinstance(plant.plant, LinearPlant)
            else loop_bode_figure(plant, margins, views.BODE_W, family)
        )
    with _lock:
        out = write_results(path, summary, figures, files={"study.toml": text}, study="design")
        write_report(build_report(out), out)
    return {
        "folder": str(out),
        "files": sorted(p.name for p in out.iterdir()),
        "verdict": verdict,
    }


def loop_bode_figure(loop: OperatingLoop, margins, w: np.ndarray, family) -> Figure:
    """Bode of the plant u -> position [display unit/V] and of the loop L at the valve input
    at a family's operating point, the margins marked (`open_loop_bode_figure`'s layout).

    Parameters
    ----------
    loop : the loop at the operating point; margins : its `operating_margins` (``kp``,
        ``kd``, crossovers and margins); w : (m,) frequencies [rad/s]; family : the servo
        family (the position's name and display unit)
    """
    q = family.position.quantity
    fig, axes = new_figure(2, 1, size=(7.2, 6.0))
    ax_m, ax_p = axes[0, 0], axes[1, 0]
    kp, kd = margins.kp, margins.kd
    curves = (
        (ct.ss(loop.A, loop.b, q.display_factor * loop.C, 0.0),
         f"plant u → {q.name} [{q.shown_unit}/V]"),
        (ct.ss(loop.A, loop.b, loop.feedback(kp, kd), 0.0),
         f"loop L at valve input (Kp = {kp:g}, Kd = {kd:g})"),
    )  # fmt: skip
    with styled():
        for sys, label in curves:
            h = np.asarray(ct.frequency_response(sys, w).complex).ravel()
            ax_m.semilogx(w, 20 * np.log10(np.abs(h)), label=label)
            ax_p.semilogx(w, np.degrees(np.unwrap(np.angle(h))), label=label)
        ax_m.axhline(0, color="grey", lw=0.8)
        ax_p.axhline(-180, color="grey", lw=0.8)
        if np.isfinite(margins.gain_crossover_rad_s):
            ax_p.axvline(margins.gain_crossover_rad_s, color="C1", ls=":", lw=1)
            ax_p.annotate(f"PM = {margins.phase_margin_deg:.1f}°\n@ "
                          f"{margins.gain_crossover_rad_s:.3g} rad/s",
                          (margins.gain_crossover_rad_s, -180 + margins.phase_margin_deg),
                          fontsize=8, xytext=(5, 5), textcoords="offset points")  # fmt: skip
        if np.isfinite(margins.phase_crossover_rad_s):
            ax_m.axvline(margins.phase_crossover_rad_s, color="C1", ls=":", lw=1)
            ax_m.annotate(f"GM = {margins.gain_margin_db:.1f} dB\n@ "
                          f"{margins.phase_crossover_rad_s:.3g} rad/s",
                          (margins.phase_crossover_rad_s, -margins.gain_margin_db),
                          fontsize=8, xytext=(5, -25), textcoords="offset points")  # fmt: skip
        ax_m.set_ylabel("magnitude [dB]")
        ax_p.set_ylabel("phase [deg]")
        ax_p.set_xlabel("frequency ω [rad/s]")
        ax_m.legend(loc="lower left")
        fig.suptitle(f"Open loop at {loop.description};\n{loop.regime}", fontsize=10)
    return fig
