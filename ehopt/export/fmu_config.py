"""The FMU's C configuration header ``ehopt_fmu_config.h``, written from its variable table.

The C core (``ehopt/export/c/ehopt_servo.c``, ``ehopt_fmu.c``) is the same for every
servo family; what differs is in this header: value references and start values of the
variables (`ehopt.export.fmu_variables.fmu_variables`), the role aliases ``VRR_*`` (the
reference, the position and speed outputs, the start position, the converter figures,
the saturation and deadband parameters), the states' and derivatives' value references,
the state indices of the friction element, and, for a sampled controller, the family's
law (`Family.c_law`) as ``ehopt_sampled_law``: the operations of its Python
``sampled_law`` in their order; and the family's cross-field rules (`Family.param_rules`)
as tables of the words of their messages (names, units, bounds' names, reasons) beside
``ehopt_rules`` of the generated model, which evaluates them.
"""

from __future__ import annotations

import math

from ehopt.export.cwrite import c_double
from ehopt.export.fmu_variables import FmuVariable, Roles
from ehopt.model.implementation import MAX_DELAY_SAMPLES

__all__ = ["config_header"]

_KIND = {"always": "EHOPT_SET_ALWAYS", "init": "EHOPT_SET_INIT", None: "EHOPT_SET_NEVER"}


def _c_bound(value: float) -> str:
    if math.isinf(value):
        return "HUGE_VAL" if value > 0 else "-HUGE_VAL"
    return c_double(value)


def _law_function(family, macro: dict[str, str]) -> list[str]:
    """``ehopt_sampled_law(r, ref, pos, speed)`` from the family's `CLaw` (r: the reals)."""
    law = family.c_law
    if law is None:
        raise ValueError(f"the {family.name} family states no C law (Family.c_law)")
    names = {"ref": "ref", "pos": "pos", "speed": "speed", "kp": f"r[{macro['Kp']}]",
             "kd": f"r[{macro['Kd']}]", **{n: f"r[{macro[n]}]" for n in law.constants}}  # fmt: skip
    local = ", ".join([*law.temporaries, "u"])
    return [
        "#ifdef EHOPT_WITH_LAW",
        f"/* the {family.name} family's sampled law (Family.c_law): u [V] before saturation */",
        "static double ehopt_sampled_law(const double *r, double ref, double pos, double speed)",
        "{",
        f"    double {local};",
        *(f"    {line.format(**names)}" for line in law.statements),
        "    return u;",
        "}",
        "#endif",
    ]


def _c_string(text: str) -> str:
    """``text`` as a C string literal (quotes and backslashes escaped)."""
    return '"' + text.replace("\\", "\\\\").replace('"', '\\"') + '"'


def _rule_tables(family, macro: dict[str, str], table) -> str:
    """The words of the family's `ParamRule` messages, one entry per rule (none: nothing)."""
    rules = family.param_rules
    if not rules:
        return ""

    def label(bound) -> str:
        return bound if isinstance(bound, str) else ""

    def suffix(unit: str) -> str:  # after a number: " m^2"; nothing for a dimensionless one
        return "" if unit == "1" else " " + unit

    def strings(values) -> tuple[str, list[str]]:
        return "char *const", [_c_string(v) for v in values]

    def ints(values) -> tuple[str, list[str]]:
        return "int", [str(v) for v in values]

    rows = {
        "ehopt_rule_name": strings(r.name for r in rules),
        "ehopt_rule_unit": strings(suffix(r.unit or table.unit(r.name)) for r in rules),
        "ehopt_rule_lo_name": strings(label(r.lo) for r in rules),
        "ehopt_rule_hi_name": strings(label(r.hi) for r in rules),
        "ehopt_rule_has_lo": ints(int(r.lo is not None) for r in rules),
        "ehopt_rule_has_hi": ints(int(r.hi is not None) for r in rules),
        # the value reference of the parameter named first (-1: none)
        "ehopt_rule_blame": ints(macro[r.blame] if r.blame else -1 for r in rules),
        "ehopt_rule_blame_unit": strings(
            suffix(table.unit(r.blame)) if r.blame else "" for r in rules
        ),
        "ehopt_rule_why": strings(r.why for r in rules),
    }
    return "".join(
        f"static const {ctype} {name}[] = {{\n    " + ",\n    ".join(values) + "\n};\n"
        for name, (ctype, values) in rows.items()
    )


def config_header(
    *,
    model_identifier: str,
    guid: str,
    kind: str,
    sampled: bool,
    model_exchange: bool,
    reals: list[FmuVariable],
    integers: list[FmuVariable],
    work: dict[str, int],
    state_nominal: tuple[float, ...],
    family,
    roles: Roles,
    speed_from_position: bool = False,
    has_range: bool = False,
) -> str:
    """``ehopt_fmu_config.h``: value references, start values, rules and names for the C core.

    ``work``: sizes of the CasADi work arrays (``ARG``, ``RES``, ``IW``, ``W``);
    ``state_nominal``: magnitudes of the states (model exchange); ``family``: the servo
    family; ``roles``: which variables the core reads (`ehopt.export.fmu_variables.roles`);
    ``speed_from_position``: the sampled controller differentiates the position reading;
    ``has_range``: the model has ``ehopt_range`` (the position's range, checked).

    Raises
    ------
    ValueError if two variables map to the same C name, or a sampled family has no C law.
    """
    macro = {v.name: v.macro for v in reals}
    clash = len(set(macro.values())) != len(macro)
    if clash or len({v.macro for v in integers}) != len(integers):
        seen: dict[str, str] = {}
        for v in reals + integers:
            if v.macro in seen and seen[v.macro] != v.name:
                raise ValueError(f"FMU variables {seen[v.macro]!r} and {v.name!r} share {v.macro}")
            seen[v.macro] = v.name
        raise ValueError("two FMU variables share a C name")

    def table(ctype: str, name: str, items: list[str]) -> str:
        return f"static const {ctype} {name}[] = {{\n    " + ",\n    ".join(items) + "\n};\n"

    n_params = len(family.params_type.names())
    pos = family.position.quantity
    aliases = {
        "REF": roles.ref,
        "POSITION": roles.position,
        "SPEED": roles.speed,
        "START": roles.start,
        "SATURATION": family.saturation,
        "DEADBAND": family.deadband,
        "POSITION_MEASURED": roles.measured_position,
        "SPEED_MEASURED": roles.measured_speed,
        "POSITION_RANGE": roles.position_range,
        "POSITION_NOISE": roles.position_noise,
        "SPEED_RANGE": roles.speed_range,
        "SPEED_NOISE": roles.speed_noise,
    }
    lines = [
        "/* ehopt_fmu_config.h: generated by ehopt from the FMU's variable table. */",
        "#ifndef EHOPT_FMU_CONFIG_H",
        "#define EHOPT_FMU_CONFIG_H",
        "#include <math.h>",
        f'#define EHOPT_MODEL_IDENTIFIER "{model_identifier}"',
        f'#define EHOPT_GUID "{guid}"',
        f"#define EHOPT_CLOSED_LOOP {int(kind == 'closed-loop')}",
        f"#define EHOPT_SAMPLED {int(sampled)}",
        f"#define EHOPT_MODEL_EXCHANGE {int(model_exchange)}",
        f"#define EHOPT_N_PARAMS {n_params}",
        f"#define EHOPT_N_REAL {len(reals)}",
        f"#define EHOPT_N_INTEGER {len(integers)}",
        f"#define EHOPT_MAX_DELAY {MAX_DELAY_SAMPLES}",
        *(f"#define EHOPT_SZ_{name} {size}" for name, size in work.items()),
        f"#define EHOPT_N_STATES {family.n_states}",
        f"#define EHOPT_SPEED_STATE {family.friction.speed_state}",
        f"#define EHOPT_POSITION_STATE {family.friction.position_state}",
        f"#define EHOPT_SPEED_FROM_POSITION {int(speed_from_position)}",
        f"#define EHOPT_HAS_DEADBAND {int(family.deadband is not None)}",
        f"#define EHOPT_HAS_RANGE {int(has_range)}",
        f"#define EHOPT_N_RULES {len(family.param_rules)}",
        f'#define EHOPT_SATURATION_NAME "{family.saturation}"',
        f'#define EHOPT_DEADBAND_NAME "{family.deadband or ""}"',
        f'#define EHOPT_POSITION_NAME "{pos.name}"',
        f'#define EHOPT_POSITION_UNIT "{pos.unit}"',
    ]
    lines += [f"#define {v.macro} {i}" for i, v in enumerate(reals)]
    lines += [f"#define VRI_{v.macro[3:]} {i}" for i, v in enumerate(integers)]
    lines += [f"#define VRR_{role} {macro[name]}" for role, name in aliases.items() if name]
    lines.append("enum { EHOPT_SET_NEVER, EHOPT_SET_INIT, EHOPT_SET_ALWAYS };")
    lines.append(
        "enum { EHOPT_RULE_ANY, EHOPT_RULE_POSITIVE, EHOPT_RULE_NONNEGATIVE, EHOPT_RULE_NONZERO };"
    )
    body = "\n".join(lines) + "\n"
    body += table("double", "ehopt_real_start", [c_double(v.start or 0.0) for v in reals])
    body += table("int", "ehopt_real_set", [_KIND[v.settable] for v in reals])
    body += table("int", "ehopt_real_rule", [f"EHOPT_RULE_{v.rule.upper()}" for v in reals])
    body += table("double", "ehopt_real_lo", [_c_bound(v.lo) for v in reals])
    body += table("double", "ehopt_real_hi", [_c_bound(v.hi) for v in reals])
    body += table("char *const", "ehopt_real_name", [f'"{v.name}"' for v in reals])
    body += table("double", "ehopt_state_nominal", [c_double(v) for v in state_nominal])
    body += table("int", "ehopt_state_vr", [macro[n] for n in roles.states])
    body += table("int", "ehopt_der_vr", [macro[n] for n in roles.derivatives])
    body += table("int", "ehopt_int_start", [str(int(v.start or 0)) for v in integers])
    body += table("int", "ehopt_int_set", [_KIND[v.settable] for v in integers])
    body += table("int", "ehopt_int_lo", [str(int(max(v.lo, -(2**31 - 1)))) for v in integers])
    body += table("int", "ehopt_int_hi", [str(int(min(v.hi, 2**31 - 1))) for v in integers])
    body += table("char *const", "ehopt_int_name", [f'"{v.name}"' for v in integers])
    body += _rule_tables(family, macro, family.params_type)
    if sampled:
        body += "\n".join(_law_function(family, macro)) + "\n"
    return body + "#endif\n"
