"""What the page draws, computed: exact step responses, the limit, linear views, landscape.

Each function takes plain inputs (scenarios, gains, a linearised plant) and returns a
JSON-able dict of arrays and numbers; nothing here holds state or caches (see
`ehopt.design.session`). Methods:

- step responses: `ehopt.sim.closed_loop.simulate` on the exact plant (stick/slip
  friction, hard saturation, deadband; the family's own exact integrator: CVODES with
  events for the rotary servo, the compiled event-driven run for the cylinder), one per
  scenario, metrics by `SimResult.step_metrics` (10-90 % rise, overshoot and final error
  in % of the step, 2 % settling), exactly what ``ehopt simulate`` prints. The series
  are in the family's display units (`Quantity.display_factor`: rad for the rotary
  servo's load angle, mm and bar for the cylinder), the position under its own name
  (``theta_load``, ``x``), the states `Family.page_states` beside it;
- the zero-overshoot bound is the target ``origin + A`` itself (no overshoot: the
  position stays on the start side of it); the time-optimal trajectory is the
  minimum-rise-time OCP of `ehopt.limit.dispatch.rise_limit` (the family's own solver or
  the generic one) resampled on the response grid (held after its arrival);
- root locus over Kp at the current Kd with the current closed-loop poles, and the
  open-loop Bode of the loop broken at the valve input with its gain and phase margins,
  on `ehopt.linear.loop.OperatingLoop` (the family's named operating point);
- the landscape: the worst exact rise time over the scenarios on a log (Kp, Kd) grid,
  blank where any scenario overshoots beyond the tolerance, never rises or leaves the
  family's position range.
"""

from __future__ import annotations

import base64
import math
from collections.abc import Sequence

import control as ct
import numpy as np

from ehopt.linear.locus import Locus
from ehopt.linear.loop import OperatingLoop
from ehopt.model.presets import family_of
from ehopt.model.references import step
from ehopt.sim.closed_loop import SimResult, SimulationError, simulate
from ehopt.tuning.gains import Scenario

__all__ = [
    "DT",
    "kp_locus",
    "landscape_grid",
    "loop_locus",
    "limit_on_grid",
    "packed",
    "unpacked",
    "linear_view",
    "step_runs",
    "step_view",
]

DT = 1e-3  # output step of the page's responses [s] (as `ehopt simulate --dt`)
BODE_W = np.geomspace(1.0, 3e4, 320)  # rad/s
LOCUS_FAR = 3000.0  # rad/s: poles faster than this are listed, not zoomed to
_DIGITS = 7


def _arr(a) -> list:
    """Rounded list with NaN/inf as None (strict JSON)."""
    a = np.round(np.asarray(a, dtype=float), _DIGITS)
    out = a.tolist()
    if not np.all(np.isfinite(a)):
        out = [v if math.isfinite(v) else None for v in out]
    return out


def packed(a) -> str:
    """A float array as base64 of little-endian float32 (the page decodes it to a
    Float32Array): a 1000-sample series costs 0.1 ms instead of 1.5 ms as JSON numbers."""
    return base64.b64encode(np.asarray(a, dtype="<f4").tobytes()).decode("ascii")


def unpacked(text: str) -> np.ndarray:
    """The inverse of `packed` (float32 values as float64)."""
    return np.frombuffer(base64.b64decode(text), dtype="<f4").astype(float)


def _num(v) -> float | None:
    v = float(v)
    return v if math.isfinite(v) else None


def step_runs(
    scenarios: Sequence[Scenario], kp: float, kd: float, implementation=None
) -> list[SimResult]:
    """Exact closed-loop step response of every scenario at (kp, kd), output step `DT`.

    ``implementation``: an `ehopt.model.implementation.Implementation` (sampled, delayed
    controller on the exact plant) or None for the analog loop.
    """
    return [
        simulate(
            sc.params, kp, kd, step(sc.amplitude), sc.t_final, dt=DT, implementation=implementation
        )  # fmt: skip
        for sc in scenarios
    ]


def limit_on_grid(limit, t: np.ndarray, name: str, factor: float = 1.0) -> dict:
    """A time-optimal result on the grid ``t``: position interpolated, drive held.

    After its arrival time the trajectory holds the final position at the hold drive.
    ``name`` is the key of the position series (the family's position name), ``factor``
    its display factor.
    """
    pos = np.interp(t, limit.t, limit.position)  # held at the last node after t_end
    k = np.searchsorted(limit.t, t, side="right") - 1
    u = np.where(k < len(limit.u), limit.u[np.clip(k, 0, len(limit.u) - 1)], limit.u_hold)
    return {
        name: packed(pos if factor == 1.0 else factor * pos),
        "u": packed(u),
        "rise_time_s": _num(limit.rise_time_s),
        "arrival_time_s": _num(limit.arrival_time_s),
    }


def step_view(
    scenarios: Sequence[Scenario], runs: Sequence[SimResult], limits: Sequence[dict | None]
) -> list[dict]:
    """Per scenario: time grid, exact position, drive and page states, metrics, bound, limit.

    The series (``t``, the position under the family's name, ``u``, ``states`` and the
    limit's) are `packed` float32, in the family's display units; ``bound`` too.

    ``limits`` holds per scenario ``{"status": "ready", "result": <time-optimal result>}``,
    ``{"status": "failed", "message": ...}``, ``{"status": "pending"}`` or None (off).
    """
    out = []
    for sc, r, lim in zip(scenarios, runs, limits, strict=True):
        family = family_of(sc.params)
        q = family.position.quantity
        f = q.display_factor
        origin = float(family.reference_origin(sc.params))
        m = r.step_metrics().to_dict()
        block = {
            "name": sc.name,
            "amplitude": sc.amplitude,
            "t_final": sc.t_final,
            "n": len(r.t),
            "t": packed(r.t),
            q.name: packed(r.position if f == 1.0 else f * r.position),
            "u": packed(r.u),
            "u_max": getattr(sc.params, family.saturation),
            "bound": f * (origin + sc.amplitude) if origin or f != 1.0 else sc.amplitude,
            "metrics": m,
            "friction_events": len(r.events),
            "limit": {"status": "off"},
        }
        if family.page_states:
            block["states"] = {
                family.states[i].name: packed(family.states[i].display_factor * r.x[:, i])
                for i in family.page_states
            }
        if lim is not None:
            block["limit"] = {"status": lim["status"], "message": lim.get("message")}
            if lim["status"] == "ready":
                res = lim["result"]
                block["limit"] |= limit_on_grid(res, r.t, q.name, f)
                rise = m["rise_time_s"]
                block["ratio_to_limit"] = None if rise is None else rise / res.rise_time_s
        out.append(block)
    return out


def _view(points: np.ndarray) -> dict:
    """Axis box around the poles slower than `LOCUS_FAR` (the fast ones are listed)."""
    pts = points[np.isfinite(points)]
    near = pts[np.abs(pts) < LOCUS_FAR]
    near = near if near.size else pts
    re_lo = min(float(np.min(near.real)), -1.0)
    im = max(float(np.max(np.abs(near.imag))), 0.3 * abs(re_lo))
    far = sorted({round(float(p.real)) for p in pts if abs(p) >= LOCUS_FAR})
    return {"x": [1.15 * re_lo, 0.15 * abs(re_lo)], "y": [-1.15 * im, 1.15 * im], "far": far}


def _complex(values) -> list[list[float | None]]:
    values = np.asarray(values, dtype=complex).ravel()
    return [_arr(values.real), _arr(values.imag)]


def kp_locus(loop: OperatingLoop, kd: float, kp_range: tuple[float, float]) -> Locus:
    """Closed-loop poles over Kp on ``kp_range`` (240 log-spaced gains) at a fixed Kd."""
    return loop_locus(loop, kd, np.geomspace(*kp_range, 240))


def loop_locus(loop: OperatingLoop, kd: float, gains: np.ndarray) -> Locus:
    """Root locus over Kp (Kd fixed) of the loop: ``1 + kp L0(s) = 0`` with the velocity
    loop closed inside ``L0`` (as `ehopt.linear.rotary.analysis.locus_system`, on any
    family's loop)."""
    gains = np.asarray(gains, dtype=float)
    if gains.ndim != 1 or gains.size == 0 or np.any(gains < 0) or not np.all(np.isfinite(gains)):
        raise ValueError(f"gains must be a non-empty 1-D array of numbers >= 0, got {gains}")
    L0 = ct.ss(loop.A - loop.b @ loop.feedback(0.0, kd), loop.b, loop.feedback(1.0, 0.0), 0.0,
               name="L0_kp")  # fmt: skip
    data = ct.root_locus_map(L0, gains)
    return Locus("kp", float(kd), gains, np.asarray(data.loci), L0.poles(), L0.zeros())


def linear_view(
    loop: OperatingLoop,
    kp: float,
    kd: float,
    kp_range: tuple[float, float],
    locus: Locus | None = None,
) -> dict:
    """Root locus over Kp (Kd fixed), current poles, open-loop Bode and margins.

    Parameters
    ----------
    loop : the loop linearised at the chosen operating point
    kp, kd : current gains
    kp_range : (lo, hi) of the locus gains
    locus : `kp_locus` of this loop and Kd, if cached (it does not depend on Kp)
    """
    if locus is None:
        locus = kp_locus(loop, kd, kp_range)
    branches = [_complex(locus.loci[:, j]) for j in range(locus.loci.shape[1])]
    K = loop.feedback(kp, kd)
    L = ct.ss(loop.A, loop.b, K, 0.0, name="L")
    # the margins as `ehopt.linear.linearization.margins_of` has them (same python-control
    # call), without its closed-loop bandwidth, which costs more than all the rest here
    gm, pm, _, wpc, wgc, _ = ct.stability_margins(L)
    poles = np.linalg.eigvals(loop.A - loop.b @ K)
    bode = None
    if not loop.loop_open:
        h = np.asarray(ct.frequency_response(L, BODE_W).complex).ravel()
        bode = {
            "w": _arr(BODE_W),
            "mag_db": _arr(20 * np.log10(np.abs(h))),
            "phase_deg": _arr(np.degrees(np.unwrap(np.angle(h)))),
        }
    pts = np.concatenate([locus.loci.ravel(), locus.open_loop_poles, poles])
    return {
        "operating_point": loop.description,
        "regime": loop.regime,
        "notes": list(loop.notes),
        "loop_open": loop.loop_open,
        "margins": {
            "gain_margin_db": _num(20 * math.log10(gm)) if gm > 0 else None,
            "phase_margin_deg": _num(pm),
            "gain_crossover_rad_s": _num(wgc),
            "phase_crossover_rad_s": _num(wpc),
            "stable": bool(np.all(poles.real < 0)),
        },
        "poles": _complex(poles),
        "locus": {
            "kd": kd,
            "kp": [float(locus.gains[0]), float(locus.gains[-1])],
            "branches": branches,
            "open_loop_poles": _complex(locus.open_loop_poles),
            "zeros": _complex(locus.zeros),
        },
        "view": _view(pts),
        "bode": bode,
    }


def landscape_grid(
    scenarios: Sequence[Scenario], kp: np.ndarray, kd: np.ndarray, overshoot_tol_pct: float
) -> dict:
    """Worst exact rise time and overshoot over the scenarios on the grid (rows Kd, cols Kp).

    ``rise_ok_s`` is the rise time where no scenario overshoots beyond
    ``overshoot_tol_pct`` and all rise; NaN elsewhere.
    """
    rise = np.full((len(kd), len(kp)), np.nan)
    over = np.full_like(rise, np.nan)
    for i, d in enumerate(kd):
        for j, p in enumerate(kp):
            worst_r, worst_o = 0.0, 0.0
            for sc in scenarios:
                try:
                    m = simulate(sc.params, p, d, step(sc.amplitude), sc.t_final).step_metrics()
                except SimulationError:  # an unstable loop leaving the stroke: no design
                    worst_r, worst_o = math.inf, math.inf
                    break
                worst_r = max(worst_r, m.rise_time_s if m.rose else math.inf)
                worst_o = max(worst_o, m.overshoot_pct)
            rise[i, j], over[i, j] = worst_r, worst_o
    return landscape_payload(kp, kd, rise, over, overshoot_tol_pct)


def landscape_payload(kp, kd, rise, over, overshoot_tol_pct: float) -> dict:
    """The page's landscape from worst-case rise [s] and overshoot [%] grids."""
    rise = np.asarray(rise, dtype=float)
    over = np.asarray(over, dtype=float)
    ok = np.isfinite(rise) & np.isfinite(over) & (over <= overshoot_tol_pct)
    rise_ok = np.where(ok, rise, np.nan)
    return {
        "kp": _arr(kp),
        "kd": _arr(kd),
        "rise_ok_s": [_arr(row) for row in rise_ok],
        "overshoot_pct": [_arr(row) for row in over],
        "overshoot_tol_pct": overshoot_tol_pct,
    }
