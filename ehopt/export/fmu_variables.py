"""The FMU's variables, their C layout and its ``modelDescription.xml`` (FMI 2.0).

One table, `fmu_variables`, says everything about a variable: name, type,
causality, variability, start value, unit, description and validity rule; the
names, units and descriptions come from the servo family (its parameter table,
states, position and speed outputs and `ExportText`), `roles` says which
variables the C core reads as the reference, the readings and the converter
figures. The XML and the C configuration header
(`ehopt.export.fmu_config.config_header`) are both written from it, so the value
references the importer uses and the indices the C core reads agree by
construction. Units are written in Modelica's unit syntax
(``m3/s``, ``N.m.s/rad``), which Simulink, OpenModelica and Dymola read, each
defined by its SI base-unit exponents.
"""

from __future__ import annotations

import dataclasses
import math
import re
import xml.etree.ElementTree as ET
from dataclasses import dataclass

import casadi as ca

from ehopt.model.implementation import MAX_BITS, MAX_DELAY_SAMPLES, Implementation
from ehopt.model.paramset import ParamSet
from ehopt.model.presets import family_of

__all__ = [
    "FMI_UNITS",
    "FmuVariable",
    "Roles",
    "fmu_variables",
    "model_description",
    "rate_unit",
    "roles",
    "start_parameter",
]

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
    "m": ("m", {"m": 1}),
    "m/s": ("m/s", {"m": 1, "s": -1}),
    "m^2": ("m2", {"m": 2}),
    "kg": ("kg", {"kg": 1}),
    "N": ("N", {"kg": 1, "m": 1, "s": -2}),
    "N s/m": ("N.s/m", {"kg": 1, "s": -1}),
    "V/m": ("V/m", {"kg": 1, "m": 1, "s": -3, "A": -1}),
    "V s/m": ("V.s/m", {"kg": 1, "m": 1, "s": -2, "A": -1}),
    # rates of the states (der(...) variables)
    "rad/s^2": ("rad/s2", {"rad": 1, "s": -2}),
    "m/s^2": ("m/s2", {"m": 1, "s": -2}),
    "1/s": ("1/s", {"s": -1}),
    "Pa/s": ("Pa/s", {"kg": 1, "m": -1, "s": -3}),
    "m^3/s^2": ("m3/s2", {"m": 3, "s": -2}),
}

RULES = ("any", "positive", "nonnegative", "nonzero")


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
    depends : for outputs, the knowns (states, inputs) it depends on at the same instant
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
    depends: tuple[str, ...] | None = None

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


def rate_unit(unit: str) -> str:
    """Unit of a state's time derivative: ``rad`` -> ``rad/s``, ``m^3/s`` -> ``m^3/s^2``."""
    if unit == "1":
        return "1/s"
    return unit[:-2] + "/s^2" if unit.endswith("/s") else unit + "/s"


def unit_tag(unit: str) -> str:
    """A unit as part of a variable name: ``rad`` -> ``rad``, ``m/s`` -> ``m_s``."""
    return re.sub(r"\W+", "_", unit).strip("_")


@dataclass(frozen=True)
class Roles:
    """Which FMU variables play the roles the C core reads (the family's names).

    Attributes
    ----------
    ref : the closed loop's position reference (input); None for the plant
    position, speed : the family's position and speed outputs
    start : the start position: the family's parameter that is its reference origin and
        initial position (`start_parameter`, the cylinder's x0), else the FMU's own fixed
        parameter ``<position>_start``
    states, derivatives : the variables of the states and of their derivatives, in order
    measured_position, measured_speed : the sampled controller's readings (or None)
    position_range, position_noise, speed_range, speed_noise : converter figures (or None)
    """

    ref: str | None
    position: str
    speed: str
    start: str
    states: tuple[str, ...]
    derivatives: tuple[str, ...]
    measured_position: str | None = None
    measured_speed: str | None = None
    position_range: str | None = None
    position_noise: str | None = None
    speed_range: str | None = None
    speed_noise: str | None = None


def start_parameter(family) -> str | None:
    """The parameter that is the family's initial position, or None.

    A family whose reference origin is one of its parameters (`Family.reference_origin`
    of the symbols is that symbol: the cylinder's ``x0``, the initial piston position)
    starts there; its FMU starts at rest at that parameter as set at initialisation,
    with no second start variable that could disagree with it. A family whose origin
    is a constant (the rotary servo's 0 rad) gets the FMU's ``<position>_start``.
    """
    names = family.params_type.names()
    symbols = family.symbols(ca.SX.sym("p", len(names)))
    origin = family.reference_origin(symbols)
    if not isinstance(origin, ca.SX):
        return None
    return next((n for n in names if ca.is_equal(origin, symbols[n])), None)


def roles(family, kind: str, implementation: Implementation | None) -> Roles:
    """The role variables' names for a ``kind`` FMU of ``family``."""
    pos, speed = family.position.quantity, family.speed.quantity
    states = family.state_names
    sampled = {}
    if implementation is not None:
        pt, st = unit_tag(pos.unit), unit_tag(speed.unit)
        diff = implementation.differentiates_position
        sampled = {
            "measured_position": f"{pos.name}_measured",
            "measured_speed": f"{speed.name}_measured",
            "position_range": f"position_range_{pt}",
            "position_noise": f"position_noise_rms_{pt}",
            "speed_range": None if diff else f"speed_range_{st}",
            "speed_noise": None if diff else f"speed_noise_rms_{st}",
        }
    return Roles(
        ref=f"{pos.name}_ref" if kind == "closed-loop" else None,
        position=pos.name,
        speed=speed.name,
        start=start_parameter(family) or f"{pos.name}_start",
        states=states,
        derivatives=tuple(f"der({n})" for n in states),
        **sampled,
    )


def _hyphen(noun: str) -> str:
    return noun.replace(" ", "-")


def fmu_variables(
    kind: str, params: ParamSet, kp: float, kd: float, implementation: Implementation | None
) -> tuple[list[FmuVariable], list[FmuVariable]]:
    """Real and Integer variables of a ``plant`` or ``closed-loop`` FMU, in value-reference order.

    The parameters come first, in the family's table order (``type(params).names()``), so
    the C core hands ``r[0..n_p-1]`` to the CasADi model as its parameter vector ``p``.
    Then the input (``u`` [V], or the position reference ``<position>_ref``), the outputs
    (the family's position output if it is not a state, its speed output if it is not a
    state, the states but the position state it replaces, and ``u`` of the closed loop),
    the position state if hidden, the derivatives, the start position (unless it is a
    parameter of the table: `start_parameter`) and the internal step.
    """
    family = family_of(params)
    table = type(params)
    words = family.wording()
    role = roles(family, kind, implementation)
    pos_q, speed_q = family.position.quantity, family.speed.quantity
    i_pos, i_speed = family.friction.position_state, family.friction.speed_state
    states, names = family.states, family.state_names
    own_start = role.start not in table.names()
    # the start parameter acts once, at initialisation (a later change moves nothing)
    starts = f"; the servo starts at rest there ({words.rest}), as set at initialisation"
    reals = [
        _real(
            name,
            "parameter",
            "tunable",
            float(getattr(params, name)),
            table.unit(name),
            f"{table.description(name)} [{table.unit(name)}]"
            + (starts if name == role.start else ""),
            rule=_field_rule(table, name),
        )
        for name in table.names()
    ]
    closed = kind == "closed-loop"
    origin = float(family.reference_origin(params))
    if closed:
        reals += [
            _real(role.ref, "input", "continuous", origin, pos_q.unit,
                  f"{_hyphen(words.position_noun)} reference"),
            _real("Kp", "parameter", "tunable", kp, "1", "position gain", rule="nonnegative"),
            _real(
                "Kd", "parameter", "tunable", kd, "1", "velocity-feedback gain", rule="nonnegative"
            ),
        ]  # fmt: skip
    else:
        reals.append(
            _real("u", "input", "continuous", 0.0, "V", "amplifier voltage before saturation")
        )
    hidden = pos_q.name not in names  # the position output replaces its state as an output
    if hidden:
        reals.append(_real(pos_q.name, "output", "continuous", None, pos_q.unit,
                           pos_q.description, depends=(names[i_pos],)))  # fmt: skip
    if speed_q.name not in names:
        reals.append(_real(speed_q.name, "output", "continuous", None, speed_q.unit,
                           speed_q.description, depends=(names[i_speed],)))  # fmt: skip
    notes = dict(words.state_notes)
    for i, q in enumerate(states):
        if not (hidden and i == i_pos):
            text = f"{notes.get(q.name, q.description)} (state)"
            reals.append(_real(q.name, "output", "continuous", None, q.unit, text,
                               depends=(q.name,)))  # fmt: skip
    if closed:
        what = "held at the valve" if implementation else "after saturation"
        # analog: u = sat(the law of the position, the speed and the reference); sampled: held
        deps = () if implementation else (names[i_pos], names[i_speed], role.ref)
        reals.append(_real("u", "output", "continuous", None, "V", f"amplifier voltage {what}",
                           depends=deps))  # fmt: skip
    if hidden:
        q = states[i_pos]
        reals.append(_real(q.name, "local", "continuous", None, q.unit, f"{q.description} (state)"))
    for q in states:
        reals.append(
            _real(
                f"der({q.name})",
                "local",
                "continuous",
                None,
                rate_unit(q.unit),
                f"time derivative of {q.name}",
                derivative=q.name,
            )
        )
    if own_start:
        reals.append(
            _real(
                role.start,
                "parameter",
                "fixed",
                origin,
                pos_q.unit,
                f"initial {words.position_noun}; the servo starts at rest ({words.rest})",
            )
        )
    reals += [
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
        more_reals, more_ints = _sampled_variables(family, role, implementation)
        reals += more_reals
        integers += more_ints
    names_all = [v.name for v in reals + integers]
    assert len(set(names_all)) == len(names_all)
    assert [v.name for v in reals[: len(table.names())]] == list(table.names())
    return reals, integers


def _sampled_variables(family, role: Roles, imp: Implementation):
    """The sampled controller's parameters and readings (speed ones only with a sensor)."""
    words = family.wording()
    pos_q, speed_q = family.position.quantity, family.speed.quantity
    diff = imp.differentiates_position
    reals = [
        _real("sample_time_s", "parameter", "fixed", imp.sample_time_s, "s",
              "controller sample time Ts", rule="positive", lo=1e-5, hi=0.1),
        _real(role.position_range, "parameter", "fixed", imp.position_range_rad, pos_q.unit,
              "position converter range +-", rule="positive"),
    ]  # fmt: skip
    if not diff:
        reals.append(_real(role.speed_range, "parameter", "fixed", imp.speed_range_rad_s,
                           speed_q.unit, "speed converter range +-", rule="positive"))  # fmt: skip
    reals.append(
        _real(role.position_noise, "parameter", "fixed", imp.position_noise_rms_rad, pos_q.unit,
              f"{_hyphen(words.position_noun)} sensor noise, rms per sample (FMU's own "
              "realisation)", rule="nonnegative")
    )  # fmt: skip
    if not diff:
        reals.append(
            _real(role.speed_noise, "parameter", "fixed", imp.speed_noise_rms_rad_s, speed_q.unit,
                  f"{_hyphen(words.speed_noun)} sensor noise, rms per sample (FMU's own "
                  "realisation)", rule="nonnegative")
        )  # fmt: skip
    read = (
        "computed it at the last sample: the difference of two position readings over Ts, "
        "before the filter"
        if diff
        else "read it at the last sample"
    )
    reals += [
        _real("speed_filter_s", "parameter", "fixed", imp.speed_filter_s, "s",
              "speed filter time constant (0: none)", rule="nonnegative"),
        _real(role.measured_position, "local", "discrete", None, pos_q.unit,
              f"{words.position_noun} as the controller read it at the last sample"),
        _real(role.measured_speed, "local", "discrete", None, speed_q.unit,
              f"{words.speed_noun} as the controller {read}"),
    ]  # fmt: skip
    bits = f"converter resolution [bits], 0 = ideal, up to {MAX_BITS}"
    integers = [
        FmuVariable("delay_samples", "Integer", "parameter", "fixed", imp.delay_samples,
                    description="computation delay [samples]", lo=0, hi=MAX_DELAY_SAMPLES),
        FmuVariable("position_bits", "Integer", "parameter", "fixed", imp.position_bits,
                    description=f"position {bits}", lo=0, hi=MAX_BITS),
    ]  # fmt: skip
    if not diff:
        integers.append(FmuVariable("speed_bits", "Integer", "parameter", "fixed", imp.speed_bits,
                                    description=f"speed {bits}", lo=0, hi=MAX_BITS))  # fmt: skip
    integers += [
        FmuVariable("output_bits", "Integer", "parameter", "fixed", imp.output_bits,
                    description=f"output {bits} over +-u_max", lo=0, hi=MAX_BITS),
        FmuVariable("noise_seed", "Integer", "parameter", "fixed", imp.noise_seed,
                    description="seed of the FMU's sensor noise", lo=0, hi=2**31 - 1),
    ]  # fmt: skip
    return reals, integers


def _field_rule(table: type[ParamSet], name: str) -> str:
    field = next(f for f in dataclasses.fields(table) if f.name == name)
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
    range_indicators: bool = False,
) -> str:
    """``modelDescription.xml`` text (FMI 2.0: Co-Simulation, and Model Exchange if asked).

    Each output lists what it depends on at the same instant (`output_dependencies`):
    the continuous states it is computed from and, for the analog closed loop's ``u``,
    the input; so no importer sees a direct feedthrough that is not there. Model
    Exchange has two event indicators for the friction switches and, with
    ``range_indicators`` (a position range, the cylinder's stroke), two for its ends.
    """
    import ehopt

    n_events = (2 + 2 * range_indicators) if model_exchange else 0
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
    return {v.name: v.depends or () for v in reals if v.causality == "output"}


def _fmi_unit(unit: str) -> str | None:
    entry = FMI_UNITS[unit]
    return entry[0] if entry else None


def _source_files(parent: ET.Element, sources: list[str]) -> None:
    files = ET.SubElement(parent, "SourceFiles")
    for name in sources:
        ET.SubElement(files, "File", {"name": name})
