"""The sampled PD law as C for the target: ``ehopt_pd.h`` and ``ehopt_pd.c``.

The generated ``ehopt_pd_step`` computes exactly what
`ehopt.sim.sampled.PDLaw.step` computes, operation by operation, with the
design's constants baked in (printed with ``%.17g``)::

    d    = (x - x_prev)/Ts           (only without a speed sensor: speed_source =
                                      "position_difference"; x_prev = x at the first call)
    y    = y + a*(speed - y)         (a = 1 - exp(-Ts/tau_f), from PDLaw; y = speed without filter)
    u    = the family's law (`Family.c_law`), e.g. the rotary servo's
           e1 = Ks*ref - Ks*theta_load, e2 = -Kt*y, u = Ka*(Kp*e1 + Kd*e2),
           then clipped to [-u_max, u_max]

With a speed sensor the step is ``ehopt_pd_step(c, ref, position, speed)``; without
one ``ehopt_pd_step(c, ref, position)`` keeps the previous reading and the filter
in the caller's ``ehopt_pd_t`` (static memory). The argument names and units are
the family's (its position and speed outputs), the wording of the header its
`ExportText`. C99, no allocation, no library call at all (the filter coefficient is
computed here, not in C). The converters' rounding and the computation delay are
hardware and timing, not part of the step: the user's scheduler writes the
returned value to the output converter at the next tick. Compiled with
``-ffp-contract=off`` the C returns the same bits as the Python law.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from ehopt.export.cwrite import c_double, comment_block, generator_line, write_files_atomic
from ehopt.export.design import Design
from ehopt.model.family import CLaw, Family
from ehopt.model.implementation import Implementation
from ehopt.model.presets import family_of
from ehopt.sim.sampled import PDLaw

__all__ = ["PD_FILES", "PDExport", "pd_sources", "write_pd"]

PD_FILES = ("ehopt_pd.h", "ehopt_pd.c")
# ehopt_pd_t.state: [0] filtered speed; without a speed sensor [1] the previous position
# reading and [2] 1 once there is one; the rest reserved (kept at zero)
STATE_SIZE = 8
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
    p, family = design.params, law.family
    constants = {"KP": law.kp, "KD": law.kd}
    constants.update({name.upper(): getattr(p, name) for name in _c_law(family).constants})
    constants["U_MAX"] = law.u_max
    if design.implementation.differentiates_position:
        constants["TS"] = design.implementation.sample_time_s
    constants["ALPHA"] = law.alpha
    return constants, law.alpha != 1.0


def _c_law(family: Family) -> CLaw:
    if family.c_law is None:
        raise ValueError(f"the {family.name} family states no C law (Family.c_law)")
    return family.c_law


def _timing_lines(imp: Implementation, note: str, family: Family) -> list[str]:
    ts = imp.sample_time_s
    lines = [
        f"{'Exported' if note else 'Designed'} for the sample time Ts = {c_double(ts)} s "
        f"({1 / ts:g} Hz): call ehopt_pd_step once per sample, at t_k = k*Ts.",
    ]
    if not note:
        lines.append(f"The design assumed: {imp.describe(family)}.")
    if imp.delay_samples:
        lines.append(
            f"Delay: the loop was designed with the value computed at t_k reaching the valve "
            f"amplifier at t_(k+{imp.delay_samples}) (write it at the next tick)."
        )
    return lines


def _names(family: Family, law: CLaw) -> tuple[str, str, str]:
    """C names of the reference, position and speed arguments (the family's outputs)."""
    pos, speed = family.position.quantity.name, family.speed.quantity.name
    names = (f"{pos}_ref", pos, speed)
    taken = {"c", "u", "y", "d", *law.temporaries, *(n.upper() for n in law.constants)}
    for name in names:
        if name in taken or not name.isidentifier():
            raise ValueError(
                f"the {family.name} family's output name {name!r} cannot be a C argument of "
                "ehopt_pd_step (it is a local name of the step or not an identifier)"
            )
    return names


def _law_text(lines, ref: str, pos: str, **constants: str) -> list[str]:
    names = {"ref": ref, "pos": pos, "speed": "y", "kp": "KP", "kd": "KD", **constants}
    return [line.format(**names) for line in lines]


def pd_sources(design: Design, command: str = "ehopt export pd") -> dict[str, str]:
    """The header and source text, ``{"ehopt_pd.h": ..., "ehopt_pd.c": ...}``.

    Raises
    ------
    ValueError if the design has no sample time (an analog design: give one with
    `Implementation`, e.g. ``Implementation("sampled", sample_time_s=1e-3)``), or if
    its family states no C law.
    """
    if not design.sampled:
        raise ValueError(
            f"design '{design.name}' is analog (no sample time): the C step needs the sample "
            "time it runs at"
        )
    imp = design.implementation
    k, filtered = _constants(design)
    p, family = design.params, family_of(design.params)
    law, words = _c_law(family), family.wording()
    ref, pos, speed = _names(family, law)
    diff = imp.differentiates_position
    cnames = {name: name.upper() for name in law.constants}
    shown = _law_text(law.shown, ref, pos, **cnames)
    shown[-1] += ", clipped to [-U_MAX, U_MAX]"
    q_pos, q_speed = family.position.quantity, family.speed.quantity
    filter_text = f"ALPHA = {c_double(k['ALPHA'])} (tau_f = {imp.speed_filter_s:g} s)"
    units = words.units_from_position if diff else words.units
    if not units:
        read = (
            f"the speed [{q_speed.unit}] is the difference of two position readings over Ts"
            if diff
            else f"{speed} [{q_speed.unit}] ({words.speed_noun})"
        )
        units = (
            f"Units: {ref}, {pos} [{q_pos.unit}] ({words.position_noun}); {read}; return value "
            "u [V] (the amplifier voltage, Ka included, saturated at +-u_max).",
        )
    source_of = "d" if diff else speed
    speed_lines = [
        f"  d  = ({pos} - {pos}_prev)/TS   (speed from the position difference; {pos}_prev = "
        f"{pos} at the first call)"
    ] if diff else []  # fmt: skip
    filter_line = f"  y  = y + ALPHA*({source_of} - y)   (speed filter)"
    speed_lines.append(filter_line if filtered else f"  y  = {source_of}")
    gains = ", ".join(
        f"{cnames[n]} = {c_double(getattr(p, n))}"
        + ("" if type(p).unit(n) == "1" else f" {type(p).unit(n)}")
        for n in law.constants
    )
    about = [
        *words.about,
        generator_line(command),
        *design.provenance_lines(),
        "",
        *_timing_lines(imp, design.note, family),
        "",
        *units,
        "",
        "Law (per call, in this order; constants below):",
        *speed_lines,
        *(f"  {line}" for line in shown),
        f"  KP = {c_double(k['KP'])} [1], KD = {c_double(k['KD'])} [1]",
        f"  {gains}",
        f"  U_MAX = {c_double(k['U_MAX'])} V"
        + (f", TS = {c_double(k['TS'])} s" if diff else "")
        + (f", {filter_text}" if filtered else ""),
        "",
        "Not in the step: converter rounding and the delay (hardware and timing).",
        "C99, no allocation, no library calls; state lives in the caller's ehopt_pd_t.",
    ]
    if diff:
        args = f"double {ref}, double {pos}"
        call = (
            f"/* One call per sample: reference and measured {words.position_noun} "
            f"[{q_pos.unit}]; the speed\n   [{q_speed.unit}] is the difference of this reading "
            "and the previous one over Ts, filtered (state in c).\n   Returns the amplifier "
            "voltage u [V], saturated at +-u_max (the paper's law, Ka included). */"
        )
        extra = "#define EHOPT_PD_SPEED_FROM_POSITION 1 /* no speed argument: see the step */\n"
    else:
        args = f"double {ref}, double {pos}, double {speed}"
        call = (
            f"/* One call per sample: reference and measured {words.position_noun} "
            f"[{q_pos.unit}], measured {words.speed_noun} [{q_speed.unit}];\n   returns the "
            "amplifier voltage u [V], saturated at +-u_max (the paper's law, Ka included). */"
        )
        extra = ""
    header = (
        comment_block(about)
        + f"""#ifndef EHOPT_PD_H
#define EHOPT_PD_H

#ifdef __cplusplus
extern "C" {{
#endif

#define EHOPT_PD_SAMPLE_TIME_S {c_double(imp.sample_time_s)} /* [s] */
#define EHOPT_PD_DELAY_SAMPLES {imp.delay_samples} /* [samples], as designed */
#define EHOPT_PD_U_MAX_V {c_double(k["U_MAX"])} /* [V] */
{extra}
{TYPEDEF}

/* Reset the controller: every state entry to zero (the {family.moving_part} at rest). */
void   ehopt_pd_init(ehopt_pd_t *c);

{call}
double ehopt_pd_step(ehopt_pd_t *c, {args});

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
    locals_ = ", ".join(["d"] * diff + ["y", *law.temporaries, "u"])
    lines = []
    if diff:  # the previous reading in state[1]; state[2] = 1 once there is one
        lines += [
            "    if (c->state[2] == 0.0) {",
            f"        c->state[1] = {pos};",
            "        c->state[2] = 1.0;",
            "    }",
            f"    d = ({pos} - c->state[1]) / TS;",
            f"    c->state[1] = {pos};",
        ]
    lines.append(
        f"    y = c->state[0] + ALPHA * ({source_of} - c->state[0]);"
        if filtered
        else f"    y = {source_of};"
    )
    lines.append("    c->state[0] = y;")
    lines += [f"    {line}" for line in _law_text(law.statements, ref, pos, **cnames)]
    step_body = "\n".join(lines)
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

double ehopt_pd_step(ehopt_pd_t *c, {args})
{{
    double {locals_};
{step_body}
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
