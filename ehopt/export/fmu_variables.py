"""The FMU's variables, their C layout and its ``modelDescription.xml`` (FMI 2.0).

One table, `fmu_variables`, says everything about a variable: name, type,
causality, variability, start value, unit, description and validity rule.
The XML and the C configuration header (`config_header`) are both written
from it, so the value references the importer uses and the indices the C
core reads agree by construction. Units are written in Modelica's unit syntax
(``m3/s``, ``N.m.s/rad``), which Simulink, OpenModelica and Dymola read, each
defined by its SI base-unit exponents.
"""

from __future__ import annotations

import dataclasses
import math
import re
import xml.etree.ElementTree as ET
from dataclasses import dataclass

from ehopt.export.cwrite import c_double
from ehopt.model.implementation import MAX_BITS, MAX_DELAY_SAMPLES, Implementation
from ehopt.model.params import Params

__all__ = ["FMI_UNITS", "FmuVariable", "config_header", "fmu_variables", "model_description"]

# ehopt unit -> (Modelica unit string, SI base-unit exponents); "1": dimensionless, no unit
FMI_UNITS: dict[str, tuple[str, dict[str, int]] | None] = {
    "1": None,
    "s": ("s", {"s": 1}),
    "rad": ("rad", {"rad": 1}),
    "rad/s": ("rad/s", {"rad": 1, "s": -1}),
    "Pa": ("Pa", {"kg": 1, "m": -1, "s": -2}),
    "V": ("V", {"kg": 1, "m": 2, "s": -3, "A": -1}),
    "m^3": ("m3", {"m": 3}),
    "m^3/s": ("m3/s", {"m": 3, "s": -1}),
    "m^3/rad": ("m3/rad", {"m": 3, "rad": -1}),
    "m^3/s/V": ("m3/(s.V)", {"kg": -1, "m": 1, "s": 2, "A": 1}),
    "m^3/s/Pa": ("m3/(s.Pa)", {"kg": -1, "m": 4, "s": 1}),
    "N m": ("N.m", {"kg": 1, "m": 2, "s": -2}),
    "N m s/rad": ("N.m.s/rad", {"kg": 1, "m": 2, "s": -1, "rad": -1}),
    "kg m^2": ("kg.m2", {"kg": 1, "m": 2}),
    "V s/rad": ("V.s/rad", {"kg": 1, "m": 2, "s": -2, "A": -1, "rad": -1}),
    "V/rad": ("V/rad", {"kg": 1, "m": 2, "s": -3, "A": -1, "rad": -1}),
    # rates of the states (der(...) variables)
    "rad/s^2": ("rad/s2", {"rad": 1, "s": -2}),
    "Pa/s": ("Pa/s", {"kg": 1, "m": -1, "s": -3}),
    "m^3/s^2": ("m3/s2", {"m": 3, "s": -2}),
}

RULES = ("any", "positive", "nonnegative", "nonzero")
STATES = ("theta", "omega", "p_load", "q")


@dataclass(frozen=True)
class FmuVariable:
    """One scalar variable of the FMU.

    Attributes
    ----------
    name : FMI name (flat naming convention)
    type : ``"Real"`` or ``"Integer"``
    causality : ``parameter``, ``input``, ``output`` or ``local``
    variability : ``tunable``, ``fixed``, ``continuous`` or ``discrete``
    start : start value (None for calculated variables)
    unit : ehopt unit string (a key of `FMI_UNITS`)
    description : one line
    rule : validity of a settable value: one of `RULES`, within [lo, hi]
    lo, hi : closed bounds of a settable value
    derivative : for ``der(x)`` variables, the name of the state x
    """

    name: str
    type: str
    causality: str
    variability: str
    start: float | int | None
    unit: str = "1"
    description: str = ""
    rule: str = "any"
    lo: float = -math.inf
    hi: float = math.inf
    derivative: str | None = None

    @property
    def macro(self) -> str:
        """C name of its value reference, e.g. ``VR_THETA_LOAD``, ``VR_DER_OMEGA``."""
        return "VR_" + re.sub(r"\W+", "_", self.name).strip("_").upper()

    @property
    def settable(self) -> str | None:
        """When the importer may set it: ``always`` (tunable, input), ``init`` (fixed), None."""
        if self.causality == "input" or self.variability == "tunable":
            return "always"
        return "init" if self.causality == "parameter" else None


def _real(name, causality, variability, start, unit, description, **kw) -> FmuVariable:
    return FmuVariable(name, "Real", causality, variability, start, unit, description, **kw)


def fmu_variables(
    kind: str, params: Params, kp: float, kd: float, implementation: Implementation | None
) -> tuple[list[FmuVariable], list[FmuVariable]]:
    """Real and Integer variables of a ``plant`` or ``closed-loop`` FMU, in value-reference order.

    The 16 parameters come first, in `Params.names()` order, so the C core hands
    ``r[0..15]`` to the CasADi model as its parameter vector ``p``.
    """
    reals = [
        _real(
            name,
            "parameter",
            "tunable",
            float(getattr(params, name)),
            Params.unit(name),
            f"{Params.description(name)} [{Params.unit(name)}]",
            rule=_field_rule(name),
        )
        for name in Params.names()
    ]
    closed = kind == "closed-loop"
    if closed:
        reals += [
            _real("theta_load_ref", "input", "continuous", 0.0, "rad", "load-angle reference"),
            _real("Kp", "parameter", "tunable", kp, "1", "position gain", rule="nonnegative"),
            _real(
                "Kd", "parameter", "tunable", kd, "1", "velocity-feedback gain", rule="nonnegative"
            ),  # fmt: skip
        ]
    else:
        reals.append(
            _real("u", "input", "continuous", 0.0, "V", "amplifier voltage before saturation")
        )
    reals += [
        _real("theta_load", "output", "continuous", None, "rad", "load angle theta/n"),
        _real("omega", "output", "continuous", None, "rad/s", "motor speed (state)"),
        _real("p_load", "output", "continuous", None, "Pa", "load pressure (state)"),
        _real("q", "output", "continuous", None, "m^3/s", "valve no-load flow, lagged (state)"),
    ]
    if closed:
        what = "held at the valve" if implementation else "after saturation"
        reals.append(_real("u", "output", "continuous", None, "V", f"amplifier voltage {what}"))
    units = {"theta": "rad", "omega": "rad/s", "p_load": "Pa", "q": "m^3/s"}
    rates = {"rad": "rad/s", "rad/s": "rad/s^2", "Pa": "Pa/s", "m^3/s": "m^3/s^2"}
    reals.append(_real("theta", "local", "continuous", None, "rad", "motor shaft angle (state)"))
    for state in STATES:
        reals.append(
            _real(
                f"der({state})",
                "local",
                "continuous",
                None,
                rates[units[state]],
                f"time derivative of {state}",
                derivative=state,
            )
        )
    reals += [
        _real(
            "theta_load_start",
            "parameter",
            "fixed",
            0.0,
            "rad",
            "initial load angle; the servo starts at rest (omega, p_load, q = 0)",
        ),
        _real(
            "h_internal",
            "parameter",
            "fixed",
            1e-5,
            "s",
            "internal RK4 step (co-simulation); stick/slip switches located inside it",
            rule="positive",
            hi=1e-3,
        ),
    ]
    integers = [
        FmuVariable(
            "friction_mode",
            "Integer",
            "local",
            "discrete",
            None,
            description="friction mode: +1 slipping forward, 0 stuck, -1 slipping backward",
        )
    ]
    if implementation is not None:
        imp = implementation
        reals += [
            _real("sample_time_s", "parameter", "fixed", imp.sample_time_s, "s",
                  "controller sample time Ts", rule="positive", lo=1e-5, hi=0.1),
            _real("position_range_rad", "parameter", "fixed", imp.position_range_rad, "rad",
                  "position converter range +-", rule="positive"),
            _real("speed_range_rad_s", "parameter", "fixed", imp.speed_range_rad_s, "rad/s",
                  "speed converter range +-", rule="positive"),
            _real("position_noise_rms_rad", "parameter", "fixed", imp.position_noise_rms_rad,
                  "rad", "load-angle sensor noise, rms per sample (FMU's own realisation)",
                  rule="nonnegative"),
            _real("speed_noise_rms_rad_s", "parameter", "fixed", imp.speed_noise_rms_rad_s,
                  "rad/s", "motor-speed sensor noise, rms per sample (FMU's own realisation)",
                  rule="nonnegative"),
            _real("speed_filter_s", "parameter", "fixed", imp.speed_filter_s, "s",
                  "speed filter time constant (0: none)", rule="nonnegative"),
            _real("theta_load_measured", "local", "discrete", None, "rad",
                  "load angle as the controller read it at the last sample"),
            _real("omega_measured", "local", "discrete", None, "rad/s",
                  "motor speed as the controller read it at the last sample"),
        ]  # fmt: skip
        bits = f"converter resolution [bits], 0 = ideal, up to {MAX_BITS}"
        integers += [
            FmuVariable("delay_samples", "Integer", "parameter", "fixed", imp.delay_samples,
                        description="computation delay [samples]", lo=0, hi=MAX_DELAY_SAMPLES),
            FmuVariable("position_bits", "Integer", "parameter", "fixed", imp.position_bits,
                        description=f"position {bits}", lo=0, hi=MAX_BITS),
            FmuVariable("speed_bits", "Integer", "parameter", "fixed", imp.speed_bits,
                        description=f"speed {bits}", lo=0, hi=MAX_BITS),
            FmuVariable("output_bits", "Integer", "parameter", "fixed", imp.output_bits,
                        description=f"output {bits} over +-u_max", lo=0, hi=MAX_BITS),
            FmuVariable("noise_seed", "Integer", "parameter", "fixed", imp.noise_seed,
                        description="seed of the FMU's sensor noise", lo=0, hi=2**31 - 1),
        ]  # fmt: skip
    names = [v.name for v in reals + integers]
    assert len(set(names)) == len(names) and [v.name for v in reals[:16]] == list(Params.names())
    return reals, integers


def _field_rule(name: str) -> str:
    field = next(f for f in dataclasses.fields(Params) if f.name == name)
    return field.metadata["rule"]


# ----------------------------------------------------------------------------- XML


def _fmt(value: float | int) -> str:
    return str(value) if isinstance(value, int) else repr(float(value))


def model_description(
    *,
    model_name: str,
    model_identifier: str,
    guid: str,
    description: str,
    reals: list[FmuVariable],
    integers: list[FmuVariable],
    sources: list[str],
    generated: str,
    model_exchange: bool,
) -> str:
    """``modelDescription.xml`` text (FMI 2.0: Co-Simulation, and Model Exchange if asked).

    Each output lists what it depends on at the same instant (`output_dependencies`):
    the continuous states it is computed from and, for the analog closed loop's ``u``,
    the input; so no importer sees a direct feedthrough that is not there.
    """
    import ehopt

    n_events = 2 if model_exchange else 0
    root = ET.Element(
        "fmiModelDescription",
        {
            "fmiVersion": "2.0",
            "modelName": model_name,
            "guid": guid,
            "description": description,
            "generationTool": f"ehopt {ehopt.__version__} (CasADi-generated model equations)",
            "generationDateAndTime": generated,
            "variableNamingConvention": "flat",
            "numberOfEventIndicators": str(n_events),
        },
    )
    common = {
        "modelIdentifier": model_identifier,
        "canGetAndSetFMUstate": "false",
        "canSerializeFMUstate": "false",
        "canNotUseMemoryManagementFunctions": "false",
        "providesDirectionalDerivative": "false",
    }
    if model_exchange:
        me_attrs = {**common, "completedIntegratorStepNotNeeded": "true"}
        me = ET.SubElement(root, "ModelExchange", me_attrs)
        _source_files(me, sources)
    cs = ET.SubElement(
        root,
        "CoSimulation",
        {
            **common,
            "canHandleVariableCommunicationStepSize": "true",
            "canInterpolateInputs": "false",
            "maxOutputDerivativeOrder": "0",
        },
    )
    _source_files(cs, sources)
    units = ET.SubElement(root, "UnitDefinitions")
    used = dict(FMI_UNITS[v.unit] for v in reals if FMI_UNITS[v.unit])
    for name, exponents in sorted(used.items()):
        unit = ET.SubElement(units, "Unit", {"name": name})
        ET.SubElement(unit, "BaseUnit", {k: str(e) for k, e in exponents.items()})
    experiment = {"startTime": "0.0", "stopTime": "1.0", "stepSize": "0.001"}
    ET.SubElement(root, "DefaultExperiment", experiment)
    variables = ET.SubElement(root, "ModelVariables")
    index: dict[str, int] = {}
    for vr_list in (reals, integers):
        for vr, v in enumerate(vr_list):
            attrs = {
                "name": v.name,
                "valueReference": str(vr),
                "description": v.description,
                "causality": v.causality,
                "variability": v.variability,
            }
            if v.start is None and v.causality in ("output", "local"):
                attrs["initial"] = "calculated"
            sv = ET.SubElement(variables, "ScalarVariable", attrs)
            typ = {}
            if v.start is not None:
                typ["start"] = _fmt(v.start)
            if _fmi_unit(v.unit):
                typ["unit"] = _fmi_unit(v.unit)
            if v.derivative is not None:
                typ["derivative"] = str(index[v.derivative])
            ET.SubElement(sv, v.type, typ)
            index[v.name] = len(index) + 1
    structure = ET.SubElement(root, "ModelStructure")
    outputs = ET.SubElement(structure, "Outputs")
    for name, deps in output_dependencies(reals).items():
        known = " ".join(str(index[d]) for d in deps)
        ET.SubElement(outputs, "Unknown", {"index": str(index[name]), "dependencies": known})
    derivs = ET.SubElement(structure, "Derivatives")
    for v in reals:
        if v.derivative is not None:
            ET.SubElement(derivs, "Unknown", {"index": str(index[v.name])})
    initial = ET.SubElement(structure, "InitialUnknowns")
    for v in reals:
        if v.start is None and v.variability == "continuous":
            ET.SubElement(initial, "Unknown", {"index": str(index[v.name])})
    ET.indent(root)
    return '<?xml version="1.0" encoding="UTF-8"?>\n' + ET.tostring(root, encoding="unicode") + "\n"


def output_dependencies(reals: list[FmuVariable]) -> dict[str, tuple[str, ...]]:
    """Output -> the knowns (states, inputs) it depends on at the same instant."""
    names = {v.name for v in reals}
    deps: dict[str, tuple[str, ...]] = {
        "theta_load": ("theta",),
        "omega": ("omega",),  # the output is the state itself
        "p_load": ("p_load",),
        "q": ("q",),
    }
    if "u" in names and "theta_load_ref" in names:  # closed loop
        # analog: u = sat(Ka*(Kp*(Ks*ref - Ks*theta/n) - Kd*Kt*omega)); sampled: a held value
        deps["u"] = () if "sample_time_s" in names else ("theta", "omega", "theta_load_ref")
    return deps


def _fmi_unit(unit: str) -> str | None:
    entry = FMI_UNITS[unit]
    return entry[0] if entry else None


def _source_files(parent: ET.Element, sources: list[str]) -> None:
    files = ET.SubElement(parent, "SourceFiles")
    for name in sources:
        ET.SubElement(files, "File", {"name": name})


# ----------------------------------------------------------------------------- C layout

_KIND = {"always": "EHOPT_SET_ALWAYS", "init": "EHOPT_SET_INIT", None: "EHOPT_SET_NEVER"}


def _c_bound(value: float) -> str:
    if math.isinf(value):
        return "HUGE_VAL" if value > 0 else "-HUGE_VAL"
    return c_double(value)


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
) -> str:
    """``ehopt_fmu_config.h``: value references, start values, rules and names for the C core.

    ``work``: sizes of the CasADi work arrays (``ARG``, ``RES``, ``IW``, ``W``);
    ``state_nominal``: magnitudes of the four states (model exchange).
    """

    def table(ctype: str, name: str, items: list[str]) -> str:
        return f"static const {ctype} {name}[] = {{\n    " + ",\n    ".join(items) + "\n};\n"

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
        f"#define EHOPT_N_PARAMS {len(Params.names())}",
        f"#define EHOPT_N_REAL {len(reals)}",
        f"#define EHOPT_N_INTEGER {len(integers)}",
        f"#define EHOPT_MAX_DELAY {MAX_DELAY_SAMPLES}",
        *(f"#define EHOPT_SZ_{name} {size}" for name, size in work.items()),
    ]
    lines += [f"#define {v.macro} {i}" for i, v in enumerate(reals)]
    lines += [f"#define VRI_{v.macro[3:]} {i}" for i, v in enumerate(integers)]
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
    body += table("int", "ehopt_int_start", [str(int(v.start or 0)) for v in integers])
    body += table("int", "ehopt_int_set", [_KIND[v.settable] for v in integers])
    body += table("int", "ehopt_int_lo", [str(int(max(v.lo, -(2**31 - 1)))) for v in integers])
    body += table("int", "ehopt_int_hi", [str(int(min(v.hi, 2**31 - 1))) for v in integers])
    body += table("char *const", "ehopt_int_name", [f'"{v.name}"' for v in integers])
    return body + "#endif\n"
