"""Servo parameters: one source of truth, SI units, provenance per field.

A `Params` instance is frozen and validated on construction, so every
downstream function (model, simulation, tuning) can trust its numbers.
Presets are TOML files shipped in ``ehopt/presets``; each entry carries its
value, unit and source (``table1``, ``text``, ``assumption`` or ``user``).
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from types import MappingProxyType

import numpy as np

SOURCES = ("table1", "text", "assumption", "user")

# Physically possible ranges [SI] of the parameters an identification may estimate:
# the identification NLP never leaves them, and confidence regions are clipped to them.
PHYSICAL_BOUNDS: dict[str, tuple[float, float]] = {
    "tau": (1e-4, 0.1),  # servovalve lag: 0.1 ms .. 100 ms
    "Kh": (1e7, 3e9),  # air-laden oil .. stiffer than pure mineral oil
    "Le": (0.0, 1e-9),  # no leakage .. a hundred times Table 1
    "B": (0.0, 1.0),
    "Tc": (0.0, 10.0),  # capped again below by the largest motor torque Vm*Ps
    "beta": (0.0, 1.0),  # capped below by u_max
    "J": (1e-5, 1.0),
}


class ParameterError(ValueError):
    """A parameter value, name, unit or preset is invalid."""


@dataclass(frozen=True)
class Source:
    """Where a parameter value comes from.

    Attributes
    ----------
    kind : one of ``SOURCES``
    note : one-line description or reason (for assumptions: why)
    """

    kind: str
    note: str = ""


def _p(unit: str, description: str, rule: str, **alt_units: float):
    """Field metadata: SI unit, description, sign rule, accepted other units."""
    units = {unit: 1.0, **{k.replace("_per_", "/"): v for k, v in alt_units.items()}}
    return field(metadata={"unit": unit, "description": description, "rule": rule, "units": units})


@dataclass(frozen=True)
class Params:
    """Physical parameters of the electro-hydraulic rotary servo (SI units).

    Field order is the canonical order of the parameter vector ``p`` used by
    the symbolic model. Use `load_preset` to build one and `with_` to vary it.
    """

    tau: float = _p("s", "valve time constant", "positive", ms=1e-3)
    Ka: float = _p("1", "operational amplifier gain", "nonzero")
    Kx: float = _p("m^3/s/V", "valve flow gain at zero load pressure", "nonzero")
    Vc: float = _p("m^3", "volume of oil in motor and hoses", "positive", cm3=1e-6)
    Vm: float = _p("m^3/rad", "motor displacement", "positive")
    Le: float = _p("m^3/s/Pa", "leakage coefficient", "nonnegative")
    Kh: float = _p("Pa", "bulk modulus of the oil", "positive", bar=1e5, MPa=1e6, GPa=1e9)
    B: float = _p("N m s/rad", "viscous friction coefficient", "nonnegative")
    J: float = _p("kg m^2", "motor and load inertia", "positive")
    Tc: float = _p("N m", "Coulomb friction torque", "nonnegative")
    Kt: float = _p("V s/rad", "tachogenerator constant", "positive")
    Ks: float = _p("V/rad", "position transducer constant", "positive")
    n: float = _p("1", "gear ratio (theta_load = theta/n)", "positive")
    Ps: float = _p("Pa", "supply pressure", "positive", bar=1e5, MPa=1e6)
    beta: float = _p("V", "valve deadband half-width", "nonnegative")
    u_max: float = _p("V", "amplifier saturation", "positive")
    provenance: Mapping[str, Source] = field(
        default_factory=dict, compare=False, repr=False, metadata={"unit": None}
    )

    def __post_init__(self) -> None:
        for name in self.names():
            _check_value(name, getattr(self, name))
        if self.beta >= self.u_max:
            raise ParameterError(
                f"beta = {self.beta} V must be below u_max = {self.u_max} V, "
                "otherwise the saturated drive can never open the valve"
            )
        prov = {name: self.provenance.get(name, Source("user")) for name in self.names()}
        unknown = set(self.provenance) - set(self.names())
        if unknown:
            raise ParameterError(f"provenance for unknown parameter(s): {sorted(unknown)}")
        object.__setattr__(self, "provenance", MappingProxyType(prov))

    @staticmethod
    def names() -> tuple[str, ...]:
        """Canonical parameter names, in vector order."""
        return tuple(f.name for f in dataclasses.fields(Params) if f.metadata.get("unit"))

    @staticmethod
    def unit(name: str) -> str:
        """SI unit of parameter ``name``."""
        return _field(name).metadata["unit"]

    @staticmethod
    def description(name: str) -> str:
        """One-line description of parameter ``name``."""
        return _field(name).metadata["description"]

    def to_vector(self) -> np.ndarray:
        """Values in canonical order, shape (16,), SI units."""
        return np.array([getattr(self, name) for name in self.names()], dtype=float)

    def to_dict(self) -> dict[str, float]:
        """``{name: value}`` in SI units, canonical order."""
        return {name: float(getattr(self, name)) for name in self.names()}

    def table(self) -> list[dict[str, str | float]]:
        """Rows of name, value, unit, description, source and note, for reports."""
        return [
            {
                "name": name,
                "value": float(getattr(self, name)),
                "unit": self.unit(name),
                "description": self.description(name),
                "source": self.provenance[name].kind,
                "note": self.provenance[name].note,
            }
            for name in self.names()
        ]

    def with_(self, **changes: float) -> Params:
        """A copy with some values changed (SI units); changed fields get source ``user``."""
        for name in changes:
            _field(name)
        prov = dict(self.provenance)
        for name, value in changes.items():
            prov[name] = Source("user", f"set to {value} {self.unit(name)}")
        return dataclasses.replace(self, **changes, provenance=prov)

    @property
    def breakaway_voltage(self) -> float:
        """Valve drive |Vx| [V] that holds the breakaway pressure against leakage.

        At rest the motor starts only when Vm*p_load exceeds Tc; holding that
        pressure needs the leakage flow Le*Tc/Vm, i.e. |Vx| = Tc*Le/(Vm*|Kx|)
        (times the sqrt load factor, ignored here).
        """
        return self.Tc * self.Le / (self.Vm * abs(self.Kx))


def _field(name: str) -> dataclasses.Field:
    for f in dataclasses.fields(Params):
        if f.name == name and f.metadata.get("unit"):
            return f
    raise ParameterError(
        f"unknown parameter name {name!r}; known names: {', '.join(Params.names())}"
    )


def _check_value(name: str, value: object) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.floating, np.integer)):
        raise ParameterError(f"parameter {name} = {value!r} is not a number")
    value = float(value)
    if not math.isfinite(value):
        raise ParameterError(f"parameter {name} = {value} is not finite")
    rule = _field(name).metadata["rule"]
    bad = {
        "positive": value <= 0,
        "nonnegative": value < 0,
        "nonzero": value == 0,
    }[rule]
    if bad:
        raise ParameterError(f"parameter {name} = {value} {Params.unit(name)} must be {rule}")


def parse_assignment(text: str) -> tuple[str, float]:
    """Parse a CLI ``name=value`` (SI units) into ``(name, value)``."""
    name, sep, raw = text.partition("=")
    name = name.strip()
    if not sep:
        raise ParameterError(f"--set {text!r}: expected name=value, e.g. u_max=1.0")
    _field(name)
    try:
        value = float(raw)
    except ValueError:
        raise ParameterError(f"--set {text!r}: value {raw!r} of {name} is not a number") from None
    _check_value(name, value)
    return name, value


def params_from_mapping(data: Mapping[str, object], origin: str = "mapping") -> Params:
    """Build `Params` from a parsed preset: ``{name: {value, unit, source, note}}``.

    Units other than SI are accepted where listed in the field metadata (e.g.
    ``bar`` for ``Ps``) and converted; any other unit is an error.
    """
    values: dict[str, float] = {}
    prov: dict[str, Source] = {}
    for name, entry in data.items():
        f = _field(name)
        where = f"{origin}: [{name}]"
        if not isinstance(entry, Mapping) or "value" not in entry or "unit" not in entry:
            raise ParameterError(f"{where} needs a table with at least 'value' and 'unit'")
        extra = set(entry) - {"value", "unit", "source", "note"}
        if extra:
            raise ParameterError(f"{where}: unknown key(s) {sorted(extra)}")
        unit = entry["unit"]
        units = f.metadata["units"]
        if unit not in units:
            raise ParameterError(f"{where}: unit {unit!r} not accepted; use one of {sorted(units)}")
        value = entry["value"]
        _check_value(name, value)
        source = entry.get("source", "user")
        if source not in SOURCES:
            raise ParameterError(f"{where}: source {source!r} not one of {SOURCES}")
        values[name] = float(value) * units[unit]
        prov[name] = Source(source, str(entry.get("note", "")))
    missing = [name for name in Params.names() if name not in values]
    if missing:
        raise ParameterError(f"{origin}: missing parameter(s) {missing}")
    return Params(**values, provenance=prov)


def load_preset(name_or_path: str | Path = "paper") -> Params:
    """Load a preset by name (shipped in ``ehopt/presets``) or from a TOML path."""
    path = Path(name_or_path)
    if path.suffix == ".toml":
        if not path.is_file():
            raise ParameterError(f"preset file {str(path)!r} does not exist")
        text = path.read_text()
        origin = str(path)
    else:
        shipped = resources.files("ehopt") / "presets" / f"{name_or_path}.toml"
        if not shipped.is_file():
            raise ParameterError(f"unknown preset {str(name_or_path)!r}; shipped: {list_presets()}")
        text = shipped.read_text()
        origin = f"preset {name_or_path}"
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise ParameterError(f"{origin}: invalid TOML: {err}") from None
    return params_from_mapping(data, origin)


def list_presets() -> list[str]:
    """Names of the parameter presets shipped with the package.

    ``ehopt/presets`` also holds other TOML files (operating points,
    uncertainty); a parameter preset is one whose tables are all parameters.
    """
    folder = resources.files("ehopt") / "presets"
    names = []
    for entry in folder.iterdir():
        if entry.name.endswith(".toml"):
            tables = tomllib.loads(entry.read_text())
            if tables and set(tables) <= set(Params.names()):
                names.append(entry.name[:-5])
    return sorted(names)
