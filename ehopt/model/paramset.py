"""Parameter tables of any servo family: SI units, sign rules and provenance per field.

A family's parameters are a frozen dataclass deriving from `ParamSet`; each
field is declared with `param` (SI unit, description, sign rule, other accepted
units). The field order is the order of the parameter vector ``p`` of the
family's symbolic model. An instance is validated on construction (every value
a finite number obeying its rule, then the family's own cross-field checks in
`ParamSet.check`), so every downstream function can trust its numbers.

Presets are TOML files: a table per parameter with ``value``, ``unit``,
``source`` and ``note`` (`params_from_mapping`), and optionally a top-level
``family = "name"`` (read by `ehopt.model.presets`).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import TYPE_CHECKING, ClassVar, Self

import numpy as np

if TYPE_CHECKING:  # a family links its table to itself; no import at run time
    from ehopt.model.family import Family

__all__ = [
    "SOURCES",
    "ParamSet",
    "ParameterError",
    "Source",
    "check_value",
    "param",
    "params_from_mapping",
    "unchecked",
]

SOURCES = ("table1", "text", "assumption", "user")
RULES = ("positive", "nonnegative", "nonzero", "any")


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


def param(unit: str, description: str, rule: str, **alt_units: float):
    """Field metadata: SI unit, description, sign rule, accepted other units.

    ``alt_units`` maps a unit name (``_per_`` spelled for ``/``) to its factor to SI,
    e.g. ``bar=1e5``.
    """
    if rule not in RULES:
        raise ValueError(f"rule {rule!r} must be one of {RULES}")
    units = {unit: 1.0, **{k.replace("_per_", "/"): v for k, v in alt_units.items()}}
    return field(metadata={"unit": unit, "description": description, "rule": rule, "units": units})


@dataclass(frozen=True)
class ParamSet:
    """Base of a family's parameter table (SI units, provenance per field).

    Subclasses are frozen dataclasses whose fields are declared with `param`;
    they may override `check` for cross-field rules. ``family`` is the
    `ehopt.model.family.Family` the table belongs to, linked when the family
    is created.
    """

    provenance: Mapping[str, Source] = field(
        default_factory=dict, compare=False, repr=False, metadata={"unit": None}, kw_only=True
    )
    family: ClassVar[Family | None] = None
    # physically possible ranges [SI] of the parameters an identification may estimate
    PHYSICAL_BOUNDS: ClassVar[Mapping[str, tuple[float, float]]] = MappingProxyType({})

    def __post_init__(self) -> None:
        for name in self.names():
            check_value(type(self), name, getattr(self, name))
        self.check()
        prov = {name: self.provenance.get(name, Source("user")) for name in self.names()}
        unknown = set(self.provenance) - set(self.names())
        if unknown:
            raise ParameterError(f"provenance for unknown parameter(s): {sorted(unknown)}")
        object.__setattr__(self, "provenance", MappingProxyType(prov))

    def __reduce__(self):
        # the read-only provenance view cannot be pickled: rebuild from plain dicts, so a
        # parameter set crosses to worker processes (Monte Carlo, mpc_compare --workers)
        return (_rebuild, (type(self), self.to_dict(), dict(self.provenance)))

    def check(self) -> None:
        """Cross-field rules of the family (raise `ParameterError` naming the fields)."""

    @classmethod
    def names(cls) -> tuple[str, ...]:
        """Canonical parameter names, in vector order."""
        return tuple(f.name for f in dataclasses.fields(cls) if f.metadata.get("unit"))

    @classmethod
    def field_of(cls, name: str) -> dataclasses.Field:
        """The dataclass field of parameter ``name`` (ParameterError naming the known ones)."""
        for f in dataclasses.fields(cls):
            if f.name == name and f.metadata.get("unit"):
                return f
        raise ParameterError(
            f"unknown parameter name {name!r}; known names: {', '.join(cls.names())}"
        )

    @classmethod
    def unit(cls, name: str) -> str:
        """SI unit of parameter ``name``."""
        return cls.field_of(name).metadata["unit"]

    @classmethod
    def description(cls, name: str) -> str:
        """One-line description of parameter ``name``."""
        return cls.field_of(name).metadata["description"]

    def to_vector(self) -> np.ndarray:
        """Values in canonical order, shape (len(names()),), SI units."""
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

    def with_(self, **changes: float) -> Self:
        """A copy with some values changed (SI units); changed fields get source ``user``."""
        for name in changes:
            self.field_of(name)
        prov = dict(self.provenance)
        for name, value in changes.items():
            prov[name] = Source("user", f"set to {value} {self.unit(name)}")
        return dataclasses.replace(self, **changes, provenance=prov)


def _rebuild(cls: type[ParamSet], values: dict, provenance: dict) -> ParamSet:
    return cls(**values, provenance=provenance)


def unchecked(cls: type[ParamSet], values: Mapping[str, float]) -> ParamSet:
    """A ``cls`` table of ``values`` [SI] built without validation (no rules, no `check`).

    For rows already checked elsewhere (the batch simulators' parameter rows, uncertainty
    draws checked column-wise), where building a validated table per row would cost more
    than the check: ``cls.check(table)`` then runs the cross-field rules alone. Every
    parameter must be given; provenance is empty.
    """
    table = object.__new__(cls)
    for name in cls.names():
        object.__setattr__(table, name, float(values[name]))
    object.__setattr__(table, "provenance", MappingProxyType({}))
    return table


def check_value(cls: type[ParamSet], name: str, value: object) -> None:
    """Raise `ParameterError` unless ``value`` is a finite number obeying ``name``'s rule."""
    if isinstance(value, bool) or not isinstance(value, (int, float, np.floating, np.integer)):
        raise ParameterError(f"parameter {name} = {value!r} is not a number")
    value = float(value)
    if not math.isfinite(value):
        raise ParameterError(f"parameter {name} = {value} is not finite")
    rule = cls.field_of(name).metadata["rule"]
    bad = {
        "positive": value <= 0,
        "nonnegative": value < 0,
        "nonzero": value == 0,
        "any": False,
    }[rule]
    if bad:
        raise ParameterError(f"parameter {name} = {value} {cls.unit(name)} must be {rule}")


def params_from_mapping(
    cls: type[ParamSet], data: Mapping[str, object], origin: str = "mapping"
) -> ParamSet:
    """Build a ``cls`` table from a parsed preset: ``{name: {value, unit, source, note}}``.

    Units other than SI are accepted where listed in the field metadata (e.g.
    ``bar`` for a pressure) and converted; any other unit is an error.
    """
    values: dict[str, float] = {}
    prov: dict[str, Source] = {}
    for name, entry in data.items():
        f = cls.field_of(name)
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
        check_value(cls, name, value)
        source = entry.get("source", "user")
        if source not in SOURCES:
            raise ParameterError(f"{where}: source {source!r} not one of {SOURCES}")
        values[name] = float(value) * units[unit]
        prov[name] = Source(source, str(entry.get("note", "")))
    missing = [name for name in cls.names() if name not in values]
    if missing:
        raise ParameterError(f"{origin}: missing parameter(s) {missing}")
    return cls(**values, provenance=prov)
