"""The sampled PD law as C for the target: ``ehopt_pd.h`` and ``ehopt_pd.c``.

The generated ``ehopt_pd_step`` computes exactly what
`ehopt.sim.sampled.PDLaw.step` computes, operation by operation, with the
design's constants baked in (printed with ``%.17g``)::

    y    = y + a*(omega - y)     (a = 1 - exp(-Ts/tau_f), from PDLaw; y = omega without filter)
    e1   = Ks*ref - Ks*theta_load
    e2   = -Kt*y
    u    = Ka*(Kp*e1 + Kd*e2),  clipped to [-u_max, u_max]

C99, no allocation, no library call at all (the filter coefficient is computed
here, not in C). The converters' rounding and the computation delay are
hardware and timing, not part of the step: the user's scheduler writes the
returned value to the output converter at the next tick. Compiled with
``-ffp-contract=off`` the C returns the same bits as the Python law.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from ehopt.export.cwrite import c_double, comment_block, generator_line, write_files_atomic
from ehopt.export.design import Design
from ehopt.model.implementation import Implementation
from ehopt.sim.sampled import PDLaw

__all__ = ["PD_FILES", "PDExport", "pd_sources", "write_pd"]

PD_FILES = ("ehopt_pd.h", "ehopt_pd.c")
STATE_SIZE = 8  # ehopt_pd_t.state: [0] filtered speed, the rest reserved (kept at zero)
TYPEDEF = (
    f"typedef struct {{ double state[{STATE_SIZE}]; }} ehopt_pd_t;"
    "   /* filter state; zero-initialised by init */"
)


@dataclass(frozen=True)
class PDExport:
    """The written controller.

    Attributes
    ----------
    files : paths of ``ehopt_pd.h`` and ``ehopt_pd.c``
    design : the design the constants come from
    constants : ``{name: value}`` baked into the C (SI units)
    success : True (a failure raises instead)
    stats : sizes of the files [bytes]
    """

    files: tuple[Path, ...]
    design: Design
    constants: dict
    success: bool = True
    stats: dict = field(default_factory=dict)


def _constants(design: Design) -> tuple[dict[str, float], bool]:
    """The law's constants, taken from the same `PDLaw` the simulator runs; filter on/off."""
    law = PDLaw(design.params, design.kp, design.kd, design.implementation)
    p = design.params
    constants = {
        "KP": law.kp,
        "KD": law.kd,
        "KS": p.Ks,
        "KT": p.Kt,
        "KA": p.Ka,
        "U_MAX": p.u_max,
        "ALPHA": law.alpha,
    }
    return constants, law.alpha != 1.0


def _timing_lines(imp: Implementation, note: str) -> list[str]:
    ts = imp.sample_time_s
    lines = [
        f"{'Exported' if note else 'Designed'} for the sample time Ts = {c_double(ts)} s "
        f"({1 / ts:g} Hz): call ehopt_pd_step once per sample, at t_k = k*Ts.",
    ]
    if not note:
        lines.append(f"The design assumed: {imp.describe()}.")
    if imp.delay_samples:
        lines.append(
            f"Delay: the loop was designed with the value computed at t_k reaching the valve "
            f"amplifier at t_(k+{imp.delay_samples}) (write it at the next tick)."
        )
    return lines


def pd_sources(design: Design, command: str = "ehopt export pd") -> dict[str, str]:
    """The header and source text, ``{"ehopt_pd.h": ..., "ehopt_pd.c": ...}``.

    Raises
    ------
    ValueError if the design has no sample time (an analog design: give one with
    `Implementation`, e.g. ``Implementation("sampled", sample_time_s=1e-3)``).
    """
    if not design.sampled:
        raise ValueError(
            f"design '{design.name}' is analog (no sample time): the C step needs the sample "
            "time it runs at"
        )
    imp = design.implementation
    k, filtered = _constants(design)
    p = design.params
    filter_text = f"ALPHA = {c_double(k['ALPHA'])} (tau_f = {imp.speed_filter_s:g} s)"
    about = [
        "ehopt_pd: the paper's PD law with velocity feedback for the electro-hydraulic",
        "rotary servo (A. A. Aly, Velocity Feedback Control of a Mechatronics System).",
        generator_line(command),
        *design.provenance_lines(),
        "",
        *_timing_lines(imp, design.note),
        "",
        "Units: theta_load_ref, theta_load [rad] (load side, theta_load = theta_motor/n);",
        "omega [rad/s] (motor speed, as the tachogenerator measures it); return value u [V]",
        "(the amplifier voltage, Ka included, saturated at +-u_max).",
        "",
        "Law (per call, in this order; constants below):",
        "  y  = y + ALPHA*(omega - y)   (speed filter)" if filtered else "  y  = omega",
        "  e1 = KS*theta_load_ref - KS*theta_load",
        "  e2 = -KT*y",
        "  u  = KA*(KP*e1 + KD*e2), clipped to [-U_MAX, U_MAX]",
        f"  KP = {c_double(k['KP'])} [1], KD = {c_double(k['KD'])} [1]",
        f"  KS = {c_double(p.Ks)} V/rad, KT = {c_double(p.Kt)} V s/rad, KA = {c_double(p.Ka)}",
        f"  U_MAX = {c_double(p.u_max)} V" + (f", {filter_text}" if filtered else ""),
        "",
        "Not in the step: converter rounding and the delay (hardware and timing).",
        "C99, no allocation, no library calls; state lives in the caller's ehopt_pd_t.",
    ]
    header = (
        comment_block(about)
        + f"""#ifndef EHOPT_PD_H
#define EHOPT_PD_H

#ifdef __cplusplus
extern "C" {{
#endif

#define EHOPT_PD_SAMPLE_TIME_S {c_double(imp.sample_time_s)} /* [s] */
#define EHOPT_PD_DELAY_SAMPLES {imp.delay_samples} /* [samples], as designed */
#define EHOPT_PD_U_MAX_V {c_double(p.u_max)} /* [V] */

{TYPEDEF}

/* Reset the controller: every state entry to zero (the motor at rest). */
void   ehopt_pd_init(ehopt_pd_t *c);

/* One call per sample: reference and measured load angle [rad], measured motor speed [rad/s];
   returns the amplifier voltage u [V], saturated at +-u_max (the paper's law, Ka included). */
double ehopt_pd_step(ehopt_pd_t *c, double theta_load_ref, double theta_load, double omega);

#ifdef __cplusplus
}}
#endif

#endif /* EHOPT_PD_H */
"""
    )
    consts = "\n".join(
        f"static const double {name} = {c_double(value)};"
        for name, value in k.items()
        if filtered or name != "ALPHA"
    )
    speed = "    y = c->state[0] + ALPHA * (omega - c->state[0]);" if filtered else "    y = omega;"
    source = (
        comment_block(
            [
                "ehopt_pd.c: see ehopt_pd.h. " + generator_line(command),
                "Same operations, in the same order, as ehopt.sim.sampled.PDLaw.step;",
                "compile without floating-point contraction (-ffp-contract=off) for the",
                "same bits as the Python law.",
            ]
        )
        + f"""#include "ehopt_pd.h"

{consts}

void ehopt_pd_init(ehopt_pd_t *c)
{{
    int i;
    for (i = 0; i < {STATE_SIZE}; ++i) {{
        c->state[i] = 0.0;
    }}
}}

double ehopt_pd_step(ehopt_pd_t *c, double theta_load_ref, double theta_load, double omega)
{{
    double y, e1, e2, u;
{speed}
    c->state[0] = y;
    e1 = KS * theta_load_ref - KS * theta_load;
    e2 = -KT * y;
    u = KA * (KP * e1 + KD * e2);
    if (u < -U_MAX) {{
        u = -U_MAX;
    }} else if (u > U_MAX) {{
        u = U_MAX;
    }}
    return u;
}}
"""
    )
    return {PD_FILES[0]: header, PD_FILES[1]: source}


def write_pd(design: Design, out_dir: str | Path, command: str = "ehopt export pd") -> PDExport:
    """Write ``ehopt_pd.h`` and ``ehopt_pd.c`` into ``out_dir`` (an existing folder), atomically.

    Raises
    ------
    ValueError for an analog design; FileNotFoundError if ``out_dir`` does not exist.
    """
    texts = pd_sources(design, command)
    paths = write_files_atomic(out_dir, texts)
    constants, _ = _constants(design)
    stats = {name: len(text.encode()) for name, text in texts.items()}
    return PDExport(tuple(paths), design, constants, True, {"bytes": stats})
