"""How the controller is built: analog, or sampled with delay, converters, noise and a filter.

The paper's loop is analog: the amplifier sees ``u = Ka*(Kp*e1 + Kd*e2)`` at
every instant from noise-free sensors. A loop a user builds is usually
digital. `Implementation` states it, in the order a sample goes through it
(design.md, "Sampled loop"):

1. at ``t_k = k*Ts`` the converters read the position transducer and the
   tachogenerator: load angle and motor speed plus white noise (rms
   ``position_noise_rms_rad``, ``speed_noise_rms_rad_s``), clipped to the
   converter's range and rounded to its resolution (``*_bits`` over
   ``+-*_range``; 0 bits: ideal);
2. the controller takes the speed from its sensor (``speed_source = "sensor"``)
   or, where the servo has none (most cylinders), as the difference of two
   position readings over Ts (``"position_difference"``), filters it (first
   order, time constant ``speed_filter_s``; 0: none), computes the paper's law, saturates at
   ``+-u_max`` and the output converter rounds it (``output_bits`` over
   ``+-u_max``);
3. that value reaches the valve amplifier ``delay_samples`` samples later, at
   ``t_(k+d)``, and is held until the next one arrives (zero-order hold); before
   the first computed value arrives the output is 0 V.

The analog loop is the limit ``Ts -> 0``, ``d = 0``, ideal converters, no noise:
``controller = "analog"`` (and nothing else may be set then). Every hardware
figure of `DEPLOYABLE` is an assumption; `ASSUMPTIONS` says where it comes from.

Each servo family has its own deployable loop: `default_implementation` gives it
(the rotary servo's `DEPLOYABLE`; the cylinder's `CYLINDER_DEPLOYABLE`, a linear
position transducer and no velocity sensor) and `default_assumptions` the reasons.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, fields

__all__ = [
    "ASSUMPTIONS",
    "CONTROLLERS",
    "CYLINDER_ASSUMPTIONS",
    "CYLINDER_DEPLOYABLE",
    "DEPLOYABLE",
    "Implementation",
    "ImplementationError",
    "SPEED_SOURCES",
    "default_assumptions",
    "default_implementation",
    "quantize",
]

CONTROLLERS = ("analog", "sampled")
PRESSURE_FIELDS = ("pressure_bits", "pressure_range_pa", "pressure_noise_rms_pa")
SPEED_SOURCES = ("sensor", "position_difference")
MAX_BITS = 24
MAX_DELAY_SAMPLES = 7  # the exported C controller keeps no delay line; 7 is already 7 Ts late


class ImplementationError(ValueError):
    """An implementation value is invalid; the message names the key as in ``[implementation]``."""


@dataclass(frozen=True)
class Implementation:
    """The controller as built (see the module docstring for the order of operations).

    Attributes
    ----------
    controller : ``"analog"`` (the paper's continuous loop) or ``"sampled"``
    sample_time_s : Ts [s], sampled only
    delay_samples : computation delay d [samples], an integer >= 0
    position_bits, speed_bits, output_bits : converter resolutions [bits], 0 = ideal
    position_range_rad : the position converter reads load angles in +-range [rad]
    speed_range_rad_s : the speed converter reads motor speeds in +-range [rad/s]
    position_noise_rms_rad, speed_noise_rms_rad_s : white sensor noise, rms per sample
    noise_seed : seed of the noise realisation (the same seed, the same noise)
    speed_filter_s : time constant of the first-order speed filter [s], 0 = none
    speed_source : ``"sensor"`` (a tachogenerator or velocity transducer) or
        ``"position_difference"`` (the sampled position differenced over Ts: no speed
        converter, its noise that of the position transducer)
    pressure_bits, pressure_range_pa, pressure_noise_rms_pa : the pressure transducers'
        converter [bits over +-range, as the others; 0 = ideal], range [Pa] and white noise rms
        [Pa], the same for each pressure a controller reads (the measured-output NMPC
        of a family whose sensors include pressures, `ehopt.mpc.measured`); range 0:
        no pressure transducers (the rotary servo's rig, the default); a P/PD loop
        reads none

    Positions and speeds are in the servo family's units (the names say rad for the
    rotary servo, which came first; a cylinder's are metres and m/s).
    """

    controller: str = "analog"
    sample_time_s: float = 0.0
    delay_samples: int = 0
    position_bits: int = 0
    speed_bits: int = 0
    output_bits: int = 0
    position_range_rad: float = math.pi
    speed_range_rad_s: float = 200.0
    position_noise_rms_rad: float = 0.0
    speed_noise_rms_rad_s: float = 0.0
    noise_seed: int = 0
    speed_filter_s: float = 0.0
    speed_source: str = "sensor"
    pressure_bits: int = 0
    pressure_range_pa: float = 0.0
    pressure_noise_rms_pa: float = 0.0

    def __post_init__(self) -> None:
        if self.controller not in CONTROLLERS:
            raise ImplementationError(
                f"controller = {self.controller!r}: must be one of {', '.join(CONTROLLERS)}"
            )
        if self.speed_source not in SPEED_SOURCES:
            raise ImplementationError(
                f"speed_source = {self.speed_source!r}: must be one of {', '.join(SPEED_SOURCES)}"
            )
        for name in ("delay_samples", "position_bits", "speed_bits", "output_bits", "noise_seed"):
            _integer(name, getattr(self, name))
        self._check_pressure()
        for name in ("sample_time_s", "position_range_rad", "speed_range_rad_s"):
            _finite(name, getattr(self, name))
        for name in ("position_noise_rms_rad", "speed_noise_rms_rad_s", "speed_filter_s"):
            if _finite(name, getattr(self, name)) < 0:
                raise ImplementationError(f"{name} = {getattr(self, name)}: must be >= 0")
        for name in ("position_range_rad", "speed_range_rad_s"):
            if getattr(self, name) <= 0:
                raise ImplementationError(f"{name} = {getattr(self, name)}: must be > 0")
        for name in ("position_bits", "speed_bits", "output_bits"):
            if not 0 <= getattr(self, name) <= MAX_BITS:
                raise ImplementationError(
                    f"{name} = {getattr(self, name)}: must lie in 0..{MAX_BITS} (0: ideal)"
                )
        if not 0 <= self.delay_samples <= MAX_DELAY_SAMPLES:
            raise ImplementationError(
                f"delay_samples = {self.delay_samples}: must lie in 0..{MAX_DELAY_SAMPLES}"
            )
        if self.noise_seed < 0:
            raise ImplementationError(f"noise_seed = {self.noise_seed}: must be >= 0")
        if self.controller == "analog":
            digital = [
                f.name
                for f in fields(self)
                if f.name not in ("controller", "position_range_rad", "speed_range_rad_s")
                and f.name not in ("noise_seed", "speed_source", *PRESSURE_FIELDS)
                and getattr(self, f.name) != 0
            ]
            if self.speed_source != "sensor":
                digital.append("speed_source")
            if digital:
                raise ImplementationError(
                    f"{digital[0]} = {getattr(self, digital[0])}: only with controller = "
                    "'sampled' (the analog loop is continuous, ideal and noise-free)"
                )
        elif not 1e-5 <= self.sample_time_s <= 0.1:
            raise ImplementationError(
                f"sample_time_s = {self.sample_time_s}: must lie in [1e-05, 0.1] s for a "
                "sampled controller"
            )

    def _check_pressure(self) -> None:
        _integer("pressure_bits", self.pressure_bits)
        for name in ("pressure_range_pa", "pressure_noise_rms_pa"):
            if _finite(name, getattr(self, name)) < 0:
                raise ImplementationError(f"{name} = {getattr(self, name)}: must be >= 0")
        if not 0 <= self.pressure_bits <= MAX_BITS:
            raise ImplementationError(
                f"pressure_bits = {self.pressure_bits}: must lie in 0..{MAX_BITS} (0: ideal)"
            )
        if self.pressure_range_pa == 0 and (self.pressure_bits or self.pressure_noise_rms_pa):
            raise ImplementationError(
                f"pressure_range_pa = 0 (no pressure transducers) but pressure_bits = "
                f"{self.pressure_bits}, pressure_noise_rms_pa = {self.pressure_noise_rms_pa}"
            )

    @property
    def has_pressure_sensors(self) -> bool:
        """Pressure transducers are stated (``pressure_range_pa > 0``)."""
        return self.pressure_range_pa > 0

    @property
    def pressure_step_pa(self) -> float:
        """Resolution of the pressure converter [Pa] over +-range (0: ideal)."""
        return _step(self.pressure_range_pa, self.pressure_bits)

    @property
    def sampled(self) -> bool:
        return self.controller == "sampled"

    @property
    def noisy(self) -> bool:
        return self.position_noise_rms_rad > 0 or self.speed_noise_rms_rad_s > 0

    @property
    def position_step_rad(self) -> float:
        """Resolution of the position converter [rad] (0: ideal)."""
        return _step(self.position_range_rad, self.position_bits)

    @property
    def speed_step_rad_s(self) -> float:
        """Resolution of the speed converter [rad/s] (0: ideal)."""
        return _step(self.speed_range_rad_s, self.speed_bits)

    def output_step_V(self, u_max: float) -> float:  # noqa: N802 (a unit)
        """Resolution of the output converter over +-u_max [V] (0: ideal)."""
        return _step(u_max, self.output_bits)

    def with_(self, **changes) -> Implementation:
        """A copy with some fields changed (validated again)."""
        values = {f.name: getattr(self, f.name) for f in fields(self)}
        unknown = set(changes) - set(values)
        if unknown:
            raise ImplementationError(f"unknown implementation key(s): {sorted(unknown)}")
        return Implementation(**{**values, **changes})

    def to_dict(self) -> dict:
        """The fields as plain values (what a study file's ``[implementation]`` table holds).

        ``speed_source`` is written only when it is not the sensor, and the pressure
        transducers' fields only when there are some, so the tables of results saved
        before they existed read back equal.
        """
        out = {f.name: getattr(self, f.name) for f in fields(self)}
        if out["speed_source"] == "sensor":
            del out["speed_source"]
        if not self.has_pressure_sensors:  # none stated: the tables saved before them
            for name in PRESSURE_FIELDS:
                del out[name]
        return out

    @property
    def differentiates_position(self) -> bool:
        """The speed is the differenced position (no speed sensor)."""
        return self.speed_source == "position_difference"

    def describe(self, family=None) -> str:
        """One line, e.g. ``sampled at 1 kHz (Ts = 1 ms), 1 sample delay, 12-bit ...``.

        ``family``: a servo family whose position and speed units the noise is shown in
        (e.g. the cylinder's um and mm/s); None: the rotary servo's mrad and rad/s.
        """
        if family is not None and family.position.quantity.unit == "rad":
            family = None  # the default text's units (mrad, rad/s) are its own
        if not self.sampled:
            return "analog controller (continuous, ideal sensors, no noise)"
        parts = [
            f"sampled at {1 / self.sample_time_s:g} Hz (Ts = {1e3 * self.sample_time_s:g} ms)",
            f"{self.delay_samples} sample{'s' if self.delay_samples != 1 else ''} of delay",
        ]
        bits = {
            "position": self.position_bits,
            "speed": self.speed_bits,
            "output": self.output_bits,
        }
        conv = ", ".join(f"{k} {b}-bit" if b else f"{k} ideal" for k, b in bits.items())
        parts.append(f"converters: {conv}")
        if self.noisy and family is None:
            parts.append(
                f"noise {1e3 * self.position_noise_rms_rad:g} mrad and "
                f"{self.speed_noise_rms_rad_s:g} rad/s rms"
            )
        elif self.noisy:
            pos, spd = family.position.quantity, family.speed.quantity
            noise = [f"{pos.display_factor * self.position_noise_rms_rad:g} {pos.shown_unit}"]
            if not self.differentiates_position:
                speed = spd.display_factor * self.speed_noise_rms_rad_s
                noise.append(f"{speed:g} {spd.shown_unit}")
            parts.append(f"noise {' and '.join(noise)} rms")
        if self.speed_filter_s > 0:
            parts.append(f"speed filter {1e3 * self.speed_filter_s:g} ms")
        if self.differentiates_position:
            parts.append("speed from the position difference (no speed sensor)")
        return "; ".join(parts)


def implementation_from_mapping(
    data: Mapping[str, object], origin: str, defaults: Implementation | None = None
) -> Implementation:
    """An `Implementation` from a parsed ``[implementation]`` table; errors name the key.

    A sampled table's unset hardware figures are those of ``defaults`` (default:
    `DEPLOYABLE`, the rotary servo's; a cylinder study: ``default_implementation(family)``).
    """
    known = {f.name for f in fields(Implementation)}
    unknown = sorted(set(data) - known)
    if unknown:
        raise ImplementationError(
            f"{origin}: unknown key(s) {unknown}; known: {', '.join(sorted(known))}"
        )
    values = dict(data)
    if values.get("controller", "analog") == "sampled":
        base = DEPLOYABLE if defaults is None else defaults
        values = {**base.to_dict(), **values}  # unset hardware figures: the stated defaults
    try:
        return Implementation(**values)
    except ImplementationError as err:
        raise ImplementationError(f"{origin}.{err}") from None
    except TypeError as err:  # a wrong type that the dataclass cannot take
        raise ImplementationError(f"{origin}: {err}") from None


def quantize(value: float, step: float, full_scale: float) -> float:
    """Clip ``value`` to ``+-full_scale`` and round it to a multiple of ``step`` (0: no rounding).

    Rounding is ``step*floor(value/step + 0.5)`` (half up), the same in the exported C.
    """
    v = min(max(value, -full_scale), full_scale)
    if step <= 0:
        return v
    return step * math.floor(v / step + 0.5)


def _step(full_scale: float, bits: int) -> float:
    return 0.0 if bits == 0 else 2.0 * full_scale / 2.0**bits


def _integer(name: str, value: object) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise ImplementationError(f"{name} = {value!r}: must be a whole number")
    return value


def _finite(name: str, value: object) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ImplementationError(f"{name} = {value!r}: must be a number")
    if not math.isfinite(value):
        raise ImplementationError(f"{name} = {value}: must be finite")
    return float(value)


# The main job's deployable loop. Every hardware figure is an assumption (ASSUMPTIONS).
DEPLOYABLE = Implementation(
    controller="sampled",
    sample_time_s=1e-3,
    delay_samples=1,
    position_bits=12,
    speed_bits=12,
    output_bits=12,
    position_range_rad=math.pi,
    speed_range_rad_s=200.0,
    position_noise_rms_rad=2e-4,
    speed_noise_rms_rad_s=0.2,
    noise_seed=0,
    speed_filter_s=0.0,
)

ASSUMPTIONS: dict[str, str] = {
    "sample_time_s": "1 kHz: a common servo-loop rate of microcontroller and PLC motion tasks",
    "delay_samples": (
        "one sample: a controller that samples, computes and writes its output at the next "
        "tick (the usual single-rate task timing)"
    ),
    "position_bits": (
        "12-bit converter over +-pi rad load angle: 1.53 mrad steps (a common on-chip ADC)"
    ),
    "speed_bits": (
        "12-bit converter over +-200 rad/s motor speed: 0.098 rad/s steps; +-200 rad/s "
        "covers the valve's no-load speed |Kx|*u_max/Vm = 190 rad/s"
    ),
    "output_bits": "12-bit output converter over +-u_max (a common on-chip DAC)",
    "position_noise_rms_rad": (
        "0.2 mrad rms (0.7 mV on the 3.44 V/rad transducer): wiper and pickup noise of a "
        "potentiometric transducer, below the 12-bit converter's own rounding (0.44 mrad rms)"
    ),
    "speed_noise_rms_rad_s": (
        "0.2 rad/s rms (5.2 mV on the 26 mV/(rad/s) tachogenerator): brush and pickup noise "
        "of a DC tachogenerator, 0.1 % of the 200 rad/s full scale; at 0.5 rad/s rms the "
        "valve dither it causes at rest already breaks the cold-oil motor loose (see the "
        "deployable design's report)"
    ),
    "speed_filter_s": "none: the paper's loop feeds the tachogenerator back unfiltered",
}


# The differential cylinder's deployable loop (preset "cylinder": 300 mm stroke, a
# 33.33 V/m transducer, +-10 V valve command). Every figure is an assumption
# (CYLINDER_ASSUMPTIONS): a typical PLC or motion controller with a linear position
# transducer and no velocity sensor. Positions are metres, speeds m/s (the field names
# say rad for the rotary servo, which came first).
CYLINDER_DEPLOYABLE = Implementation(
    controller="sampled",
    sample_time_s=1e-3,
    delay_samples=1,
    position_bits=16,
    speed_bits=0,
    output_bits=16,
    position_range_rad=0.3,
    speed_range_rad_s=1.0,
    position_noise_rms_rad=5e-6,
    speed_noise_rms_rad_s=0.0,
    noise_seed=0,
    speed_filter_s=1e-3,
    speed_source="position_difference",
    pressure_bits=16,
    pressure_range_pa=250e5,
    pressure_noise_rms_pa=1e4,
)

CYLINDER_ASSUMPTIONS: dict[str, str] = {
    "sample_time_s": (
        "1 kHz: a common cycle of PLC and motion-controller position loops (the rotary "
        "servo's rate too)"
    ),
    "delay_samples": (
        "one sample: the controller reads, computes and writes its output at the next tick"
    ),
    "position_bits": (
        "16-bit +-10 V input converter (a common PLC analog input) reading the 0-10 V "
        "transducer over the 300 mm stroke: +-0.3 m full scale, 9.2 um steps"
    ),
    "position_range_rad": (
        "+-0.3 m: the +-10 V input over the 33.33 V/m transducer (the piston position is "
        "absolute, 0 to 0.3 m)"
    ),
    "position_noise_rms_rad": (
        "5 um rms (0.17 mV on the 33.33 V/m signal): a contactless (magnetostrictive) "
        "linear transducer with analog output and a shielded cable, repeatability of a "
        "few um; of the order of the converter's own rounding (2.6 um rms)"
    ),
    "speed_source": (
        "no velocity sensor, as on most cylinders: the speed is the position reading "
        "differenced over Ts (9.2 mm/s per converter step at 1 kHz)"
    ),
    "speed_filter_s": (
        "1 ms first-order filter on the differenced speed (corner 1000 rad/s, above the "
        "preset's hydraulic mode of about 870 rad/s): it smooths the converter steps of "
        "the difference without much lag at the loop's frequencies"
    ),
    "speed_bits": "no speed converter (the speed is differenced from the position)",
    "speed_range_rad_s": "unused: no speed converter (1 m/s, above the preset's speeds)",
    "speed_noise_rms_rad_s": "no speed sensor: its noise is the position's, differenced",
    "output_bits": "16-bit +-10 V output converter (a common PLC analog output) over +-u_max",
    "pressure_range_pa": (
        "0-250 bar absolute: a common industrial pressure transducer range above the "
        "140 bar supply (0-10 V output; only the measured-output NMPC reads it, a P/PD "
        "loop does not)"
    ),
    "pressure_bits": (
        "16-bit +-10 V input converter (as the position's) reading the 0-10 V transducer: "
        "+-250 bar full scale, 763 Pa (7.6 mbar) steps"
    ),
    "pressure_noise_rms_pa": (
        "0.1 bar rms (0.04 % of 250 bar): noise of a strain-gauge transducer with analog "
        "output and a shielded cable, below its typical 0.25-0.5 % full-scale accuracy"
    ),
}

_DEFAULTS = {
    "rotary": (DEPLOYABLE, ASSUMPTIONS),
    "cylinder": (CYLINDER_DEPLOYABLE, CYLINDER_ASSUMPTIONS),
}


def _family_name(family) -> str:
    if isinstance(family, str):
        return family
    name = getattr(family, "name", None)  # a Family
    if name is None and getattr(type(family), "family", None) is not None:
        name = type(family).family.name  # a parameter set
    if not isinstance(name, str):
        raise ImplementationError(f"{family!r} is neither a servo family nor its parameters")
    return name


def default_implementation(family) -> Implementation:
    """The deployable loop a family's design is for: its stated assumptions.

    ``family``: a `Family`, its name or one of its parameter sets. The rotary servo:
    `DEPLOYABLE`; the cylinder: `CYLINDER_DEPLOYABLE`. A family of your own has none:
    state its ``[implementation]`` in the study file.
    """
    name = _family_name(family)
    if name not in _DEFAULTS:
        raise ImplementationError(
            f"the {name} family has no default deployable implementation; state every "
            "hardware figure in the study file's [implementation] table"
        )
    return _DEFAULTS[name][0]


def default_assumptions(family) -> dict[str, str]:
    """Where each hardware figure of `default_implementation` comes from."""
    name = _family_name(family)
    default_implementation(name)
    return dict(_DEFAULTS[name][1])
