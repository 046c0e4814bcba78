"""The rotary servo's parameters (Table 1 of the seed paper): SI units, provenance per field.

A `Params` instance is frozen and validated on construction, so every
downstream function (model, simulation, tuning) can trust its numbers. It is
the rotary family's `ehopt.model.paramset.ParamSet`; other families declare
their own table the same way. Presets are TOML files shipped in
``ehopt/presets``; each entry carries its value, unit and source (``table1``,
``text``, ``assumption`` or ``user``), and the preset names its family
(`ehopt.model.presets.load_preset` reads one).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass
from types import MappingProxyType
from typing import ClassVar

from ehopt.model.paramset import (
    SOURCES,
    ParameterError,
    ParamSet,
    Source,
    check_value,
    param,
)
from ehopt.model.paramset import params_from_mapping as _from_mapping

__all__ = [
    "PHYSICAL_BOUNDS",
    "SOURCES",
    "ParameterError",
    "Params",
    "Source",
    "parse_assignment",
    "params_from_mapping",
]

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

_p = param


@dataclass(frozen=True)
class Params(ParamSet):
    """Physical parameters of the electro-hydraulic rotary servo (SI units).

    Field order is the canonical order of the parameter vector ``p`` used by
    the symbolic model. Use `load_preset` to build one and `with_` to vary it.
    The rotary family's parameter table (`ehopt.model.families.rotary`).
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

    PHYSICAL_BOUNDS: ClassVar[Mapping[str, tuple[float, float]]] = MappingProxyType(PHYSICAL_BOUNDS)

    def check(self) -> None:
        if self.beta >= self.u_max:
            raise ParameterError(
                f"beta = {self.beta} V must be below u_max = {self.u_max} V, "
                "otherwise the saturated drive can never open the valve"
            )

    @property
    def breakaway_voltage(self) -> float:
        """Valve drive |Vx| [V] that holds the breakaway pressure against leakage.

        At rest the motor starts only when Vm*p_load exceeds Tc; holding that
        pressure needs the leakage flow Le*Tc/Vm, i.e. |Vx| = Tc*Le/(Vm*|Kx|)
        (times the sqrt load factor, ignored here).
        """
        return self.Tc * self.Le / (self.Vm * abs(self.Kx))


def _field(name: str) -> dataclasses.Field:
    return Params.field_of(name)


def _check_value(name: str, value: object) -> None:
    check_value(Params, name, value)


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
    """Build the rotary `Params` from a parsed preset: ``{name: {value, unit, source, note}}``."""
    return _from_mapping(Params, data, origin)
