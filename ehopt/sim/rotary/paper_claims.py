"""The seed paper's claims (Section IV and the Conclusions) judged on the exact model.

Each claim becomes a row ``{claim, paper_value, model_value, reproduced,
note}`` computed from the runs of `ehopt.sim.rotary.paper_study`: what "no
overshoot", "zero error" and "about" mean is fixed by the thresholds below
and stated in the summary. The friction section explains the P loop's stall:
at rest the motor breaks away only above the valve voltage Tc*Le/(Vm*|Kx|).
"""

from __future__ import annotations

import numpy as np

from ehopt.model.families.rotary_params import Params
from ehopt.sim.closed_loop import SimResult
from ehopt.sim.metrics import tracking_metrics

# Judging thresholds (stated in summary.json): what "no overshoot", "zero error"
# and "about" mean when a claim is compared with the model.
OVERSHOOT_TOL_PCT = 0.1  # "no overshoot": at most 0.1 % of the step
ZERO_ERROR_PCT = 0.5  # "zero steady-state error": |final error| at most 0.5 % of the step
RISE_REL_TOL = 0.25  # "rise time about X": within +-25 % of X
FASTER_FACTOR = 2.0  # "if we improve the rise time": Kp multiplied by this factor
LOWER_FACTOR = 0.9  # robustness of "zero error": the P gain 10 % lower
STEADY_WINDOW = 0.1  # last fraction of the horizon checked for a steady final value
STEADY_SPAN_PCT = 0.1  # peak-to-peak change in that window, % of the step, for "steady"

# Paper numbers (Section IV).
PAPER_P_RISE_S = 1.5
PAPER_PD_RISE_S = 0.3
STEP_UP_RAD = 1.0
STEP_DOWN_RAD = -0.65
# The paper gives neither the sine nor the ramp; these are assumptions (stated in the summary).
SINE_AMPLITUDE_RAD = 1.0
SINE_FREQUENCY_HZ = 0.5
RAMP_SLOPE_RAD_S = 1.0


def stall_band_rad(params: Params, kp: float) -> float:
    """Position error [rad] below which the P action cannot break the motor away.

    |u| = |Ka|*Kp*Ks*|e| must exceed the breakaway voltage Tc*Le/(Vm*|Kx|).
    """
    return params.breakaway_voltage / (abs(params.Ka) * kp * params.Ks)


def friction_section(p: Params, sims, kp_p, kp_p0, kp_slow) -> dict:
    def pair(name_t1: str, name_t0: str, kp: float, what: str) -> dict:
        m1, m0 = sims[name_t1].step_metrics(), sims[name_t0].step_metrics()
        return {
            "kp": kp,
            "gain": what,
            "final_error_pct_table1": m1.final_error_pct,
            "final_error_pct_tc0": m0.final_error_pct,
            "overshoot_pct_table1": m1.overshoot_pct,
            "overshoot_pct_tc0": m0.overshoot_pct,
            "rise_time_s_table1": m1.rise_time_s,
            "rise_time_s_tc0": m0.rise_time_s,
            "stall_band_rad": stall_band_rad(p, kp),
            "initial_drive_V": abs(p.Ka) * kp * p.Ks * abs(STEP_UP_RAD),
        }

    return {
        "explanation": (
            "At rest the motor breaks away only when the valve voltage exceeds "
            "Tc*Le/(Vm*|Kx|); under P-control |u| = |Ka|*Kp*Ks*|error|, so the motor sticks "
            "anywhere inside the stall band |error| < breakaway_voltage/(|Ka|*Kp*Ks). "
            "With Tc = 0 the band vanishes and the final error goes to zero."
        ),
        "breakaway_voltage_V": p.breakaway_voltage,
        "at_p_gain": pair("p_step", "p_step_tc0", kp_p, "P gain chosen on the Table 1 plant"),
        "at_p_gain_tc0": pair(
            "p0_step", "p0_step_tc0", kp_p0, "P gain chosen by the same rule on the Tc = 0 plant"
        ),
        "at_paper_rise_gain": pair(
            "p_slow", "p_slow_tc0", kp_slow, f"P gain giving {PAPER_P_RISE_S} s rise with Tc = 0"
        ),
    }


def _claim(claim, paper_value, model_value, reproduced, note) -> dict:
    return {
        "claim": claim,
        "paper_value": paper_value,
        "model_value": model_value,
        "reproduced": bool(reproduced),
        "note": note,
    }


def judge_claims(p: Params, sims, pd_sel, kp_p, kp_slow, friction) -> list[dict]:
    mp = sims["p_step"].step_metrics()
    mdown = sims["p_step_down"].step_metrics()
    mlow = sims["p_step_lower"].step_metrics()
    mfast = sims["p_step_faster"].step_metrics()
    mpd = sims["pd_step"].step_metrics()
    f_p, f_slow, f_p0 = (friction[k] for k in ("at_p_gain", "at_paper_rise_gain", "at_p_gain_tc0"))
    claims = []

    rise_ok = abs(mp.rise_time_s - PAPER_P_RISE_S) <= RISE_REL_TOL * PAPER_P_RISE_S
    claims.append(
        _claim(
            "P-control: rise time about 1.5 s with no overshoot (Fig. 3)",
            f"{PAPER_P_RISE_S} s",
            f"{mp.rise_time_s:.3g} s at the largest no-overshoot Kp = {kp_p:.4g} "
            f"(overshoot {mp.overshoot_pct:.2g} %)",
            rise_ok,
            (
                f"With Table 1 friction the fastest P loop without overshoot rises in "
                f"{mp.rise_time_s:.3g} s; a 1.5 s rise needs Kp = {kp_slow:.4g} (found on the "
                f"Tc = 0 plant), whose initial drive |Ka|*Kp*Ks*1 rad = "
                f"{f_slow['initial_drive_V']:.3g} V is "
                f"{'below' if f_slow['initial_drive_V'] < p.breakaway_voltage else 'above'} the "
                f"breakaway voltage {p.breakaway_voltage:.3g} V: with Table 1 friction it ends "
                f"with a final error of {f_slow['final_error_pct_table1']:.3g} %. "
                f"'About' means within {RISE_REL_TOL:.0%}."
            ),
        )
    )
    errors = {
        f"{STEP_UP_RAD:g} rad step": mp.final_error_pct,
        f"{STEP_DOWN_RAD:g} rad step (Fig. 7)": mdown.final_error_pct,
        f"{STEP_UP_RAD:g} rad step, {LOWER_FACTOR:g} x Kp": mlow.final_error_pct,
    }
    claims.append(
        _claim(
            "P-control: zero steady-state error (Fig. 3)",
            "0 %",
            "final error "
            + ", ".join(f"{v:.3g} % ({k})" for k, v in errors.items())
            + f" at Kp = {kp_p:.4g}, Table 1 friction; {f_p['final_error_pct_tc0']:.2g} % "
            "with Tc = 0",
            all(abs(v) <= ZERO_ERROR_PCT for v in errors.values()),
            (
                f"Coulomb friction stalls the P loop: it sticks anywhere in the band |error| < "
                f"breakaway_voltage/(|Ka|*Kp*Ks) = {f_p['stall_band_rad']:.3g} rad, so a small "
                "error at the chosen gain (whose response just reaches the target, the onset of "
                "overshoot) is a coincidence that neither a 10 % lower gain nor the step "
                "decrease repeats; judged on all three. With Tc = 0 "
                f"the same Kp ends at {f_p['final_error_pct_tc0']:.2g} %; the no-overshoot gain of "
                f"the Tc = 0 plant, Kp = {f_p0['kp']:.4g}, ends at "
                f"{f_p0['final_error_pct_tc0']:.2g} % without friction but "
                f"{f_p0['final_error_pct_table1']:.3g} % with it. 'Zero' means within "
                f"{ZERO_ERROR_PCT} % of the step (figure p_final_error_vs_kp)."
            ),
        )
    )
    faster = mfast.rise_time_s < mp.rise_time_s and mfast.overshoot_pct > OVERSHOOT_TOL_PCT
    claims.append(
        _claim(
            "P-control: improving the rise time makes an overshoot appear",
            "qualitative",
            f"Kp x {FASTER_FACTOR:g} = {FASTER_FACTOR * kp_p:.4g}: rise {mp.rise_time_s:.3g} -> "
            f"{mfast.rise_time_s:.3g} s, overshoot {mp.overshoot_pct:.2g} -> "
            f"{mfast.overshoot_pct:.3g} %",
            faster,
            "By the gain rule, any Kp above the chosen one overshoots (on the grid and bisection).",
        )
    )
    closest = pd_sel["closest_to_paper_rise"]
    claims.append(
        _claim(
            "Velocity feedback (PD): rise time 0.3 s with zero overshoot (Fig. 5)",
            f"{PAPER_PD_RISE_S} s, 0 %",
            f"fastest no-overshoot grid pair Kp = {pd_sel['kp']:.3g}, Kd = {pd_sel['kd']:.3g}: "
            f"rise {mpd.rise_time_s:.3g} s, overshoot {mpd.overshoot_pct:.2g} %",
            mpd.rise_time_s <= PAPER_PD_RISE_S and mpd.overshoot_pct <= OVERSHOOT_TOL_PCT,
            (
                f"The model reaches the paper's performance and more; the grid pair closest to "
                f"0.3 s (Kp = {closest['kp']:.3g}, Kd = {closest['kd']:.3g}) rises in "
                f"{closest['rise_time_s']:.3g} s without overshoot. The fastest rise is limited "
                f"by the saturation u_max = {p.u_max:g} V (an assumption): u is saturated "
                f"{_saturated(sims['pd_step']):.0%} of the {sims['pd_step'].t[-1]:g} s run."
                + (" The best pair lies on the grid edge." if pd_sel["on_grid_edge"] else "")
            ),
        )
    )
    claims.append(
        _claim(
            "Velocity feedback improves the rise time over P-control at zero overshoot",
            f"{PAPER_P_RISE_S} s -> {PAPER_PD_RISE_S} s",
            f"{mp.rise_time_s:.3g} s -> {mpd.rise_time_s:.3g} s",
            mpd.rise_time_s < mp.rise_time_s,
            "Both gains chosen for no overshoot on the Table 1 plant.",
        )
    )
    pd_errors = {
        f"{STEP_UP_RAD:g} rad step": mpd.final_error_pct,
        f"{STEP_DOWN_RAD:g} rad step (Fig. 8)": sims["pd_step_down"].step_metrics().final_error_pct,
    }
    claims.append(
        _claim(
            "Velocity feedback: no steady-state error (the design aim of Section IV)",
            "0 %",
            "final error " + ", ".join(f"{v:.2g} % ({k})" for k, v in pd_errors.items()),
            all(abs(v) <= ZERO_ERROR_PCT for v in pd_errors.values()),
            (
                f"The stall band shrinks with Kp: {stall_band_rad(p, pd_sel['kp']):.3g} rad at "
                f"Kp = {pd_sel['kp']:.3g}; with Tc = 0 the final error is "
                f"{sims['pd_step_tc0'].step_metrics().final_error_pct:.2g} %."
            ),
        )
    )
    for name, fig in (("sine", "Figs. 9-10"), ("ramp", "Figs. 11-12")):
        tp, tpd = sims[f"p_{name}"].tracking_metrics(), sims[f"pd_{name}"].tracking_metrics()
        claims.append(
            _claim(
                f"Velocity feedback tracks the {name} better than P-control ({fig})",
                "qualitative",
                f"IAE {tp.iae:.3g} -> {tpd.iae:.3g} rad s, RMS {tp.rms_error:.3g} -> "
                f"{tpd.rms_error:.3g} rad (P -> PD)",
                tpd.iae < tp.iae and tpd.rms_error < tp.rms_error,
                (
                    "Same gains as for the step; the reference is an assumption "
                    + (
                        f"({SINE_AMPLITUDE_RAD:g} rad, {SINE_FREQUENCY_HZ:g} Hz)."
                        if name == "sine"
                        else f"({RAMP_SLOPE_RAD_S:g} rad/s)."
                    )
                    + " Each loop keeps its own step-chosen gains, as the paper compares its two "
                    "designs."
                ),
            )
        )
    # Compare over the common window [0, shortest horizon] (the P steps run longer).
    iae = {
        k: tuple(_iae_until(sims[f"{c}_{k}"], sims[f"pd_{k}"].t[-1]) for c in ("p", "pd"))
        for k in ("step", "step_down", "sine", "ramp")
    }
    claims.append(
        _claim(
            "Velocity feedback gives the better response for every input (Conclusions)",
            "qualitative",
            "; ".join(f"{k}: IAE {a:.3g} -> {b:.3g} rad s" for k, (a, b) in iae.items()),
            all(b < a for a, b in iae.values()),
            "IAE of theta_load against the reference over the PD horizon of each input, "
            "P -> PD, Table 1 friction.",
        )
    )
    claims.append(
        _claim(
            "Simulated and experimental Bode diagrams agree (Fig. 2)",
            "graphical agreement",
            None,
            False,
            "Cannot be checked: the paper publishes no experimental frequency-response data.",
        )
    )
    return claims


def _iae_until(res: SimResult, t_end: float) -> float:
    """IAE [rad s] of theta_load against the reference over [0, t_end]."""
    k = int(np.searchsorted(res.t, t_end, side="right"))
    return tracking_metrics(res.t[:k], res.ref[:k], res.position[:k]).iae


def _saturated(res: SimResult) -> float:
    return float(np.mean(np.abs(res.u) >= res.params.u_max * (1 - 1e-9)))
