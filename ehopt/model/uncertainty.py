"""Parameter uncertainty: distributions from TOML, strict validation, sampling.

A `Uncertainty` describes how a servo family's parameters spread around their
nominal values: an oil temperature ``T`` (which moves the bulk modulus, the
leakage and the viscous friction through per-parameter temperature laws)
and independent per-parameter distributions (uniform, normal with optional
truncation, lognormal), either as factors on the nominal value or as
absolute values with a unit. The shipped ``uncertainty.toml`` documents the
schema; every key is checked and unknown ones rejected, naming the table and
key, before anything is sampled.

An uncertainty file belongs to one family's parameter table: ``family = "name"``
in its ``[settings]`` (without it the rotary servo's, as every file was before
families; not at the top level, which marks a parameter preset) picks the table its
parameter names are checked against, and `Uncertainty.sample` refuses a nominal of
another family. Each family's shipped preset is named by `uncertainty_preset`
(``uncertainty`` for the rotary servo, ``uncertainty_<family>`` for the others:
``uncertainty_cylinder``); `default_uncertainty` loads it.
"""

from __future__ import annotations

import math
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import numpy as np

from ehopt.model.families.rotary_params import Params
from ehopt.model.family import Family
from ehopt.model.paramset import ParameterError, ParamSet, unchecked
from ehopt.model.presets import resolve_family

__all__ = [
    "Distribution",
    "ParameterSpread",
    "Samples",
    "Uncertainty",
    "UncertaintyError",
    "clopper_pearson_upper",
    "default_uncertainty",
    "load_uncertainty",
    "uncertainty_from_mapping",
    "uncertainty_preset",
]

DEFAULT_FAMILY = "rotary"  # the family of a file without a ``family`` key

DISTRIBUTIONS = {
    "uniform": ("low", "high"),
    "normal": ("mean", "std"),
    "lognormal": ("median", "sigma"),
}
_OPTIONAL = {"normal": ("low", "high")}
LAWS = ("none", "linear", "exponential")
SCALES = ("relative", "absolute")


class UncertaintyError(ParameterError):
    """An uncertainty file or table is invalid; the message names table and key."""


@dataclass(frozen=True)
class Distribution:
    """A scalar distribution; ``kind`` one of ``DISTRIBUTIONS``, arguments in ``args``."""

    kind: str
    args: Mapping[str, float]

    def support(self) -> tuple[float, float]:
        """Smallest and largest value the distribution can produce."""
        a = self.args
        if self.kind == "uniform":
            return a["low"], a["high"]
        if self.kind == "normal":
            return a.get("low", -math.inf), a.get("high", math.inf)
        return 0.0, math.inf

    def sample(self, rng: np.random.Generator, n: int) -> np.ndarray:
        """``n`` independent draws (n,)."""
        a = self.args
        if self.kind == "uniform":
            return rng.uniform(a["low"], a["high"], n)
        if self.kind == "lognormal":
            return a["median"] * np.exp(a["sigma"] * rng.standard_normal(n))
        lo = (a.get("low", -math.inf) - a["mean"]) / a["std"]
        hi = (a.get("high", math.inf) - a["mean"]) / a["std"]
        from scipy import stats  # imported here: scipy.stats takes ~1 s to import

        return stats.truncnorm.rvs(lo, hi, loc=a["mean"], scale=a["std"], size=n, random_state=rng)

    def describe(self) -> str:
        args = ", ".join(f"{k} = {v:g}" for k, v in self.args.items())
        return f"{self.kind}({args})"


@dataclass(frozen=True)
class ParameterSpread:
    """How one parameter varies: distribution, scale, unit factor, temperature law."""

    name: str
    distribution: Distribution
    scale: str
    unit: str
    to_si: float
    law: str
    coefficient: float
    note: str

    def temperature_factor(self, dT: np.ndarray) -> np.ndarray:
        """Multiplicative temperature factor for ``dT = T - T_ref`` [K]."""
        if self.law == "linear":
            return 1 + self.coefficient * dT
        if self.law == "exponential":
            return np.exp(self.coefficient * dT)
        return np.ones_like(dT)

    def describe(self) -> str:
        what = "x nominal" if self.scale == "relative" else self.unit
        law = "" if self.law == "none" else f", {self.law} in T with {self.coefficient:g} /K"
        return f"{self.name}: {self.distribution.describe()} {what}{law}"


@dataclass(frozen=True)
class Samples:
    """Parameter samples: ``values`` (n, n_p) SI in the table's order (rotary: (n, 16) in
    `Params.names()` order), ``temperature`` (n,); ``params_type`` the family's table."""

    values: np.ndarray
    temperature: np.ndarray
    varied: tuple[str, ...]
    seed: int | None
    params_type: type[ParamSet] = Params

    def params(self, i: int) -> ParamSet:
        """Sample ``i`` as a validated parameter set of the family."""
        names = self.params_type.names()
        return self.params_type(**dict(zip(names, self.values[i].tolist(), strict=True)))

    def column(self, name: str) -> np.ndarray:
        """All samples of one parameter (n,) [SI]."""
        return self.values[:, self.params_type.names().index(name)]


@dataclass(frozen=True)
class Uncertainty:
    """Oil temperature plus per-parameter spreads (see module docstring).

    ``params_type`` is the parameter table of the family the spreads are for.
    """

    temperature: Distribution
    reference_temperature: float
    spreads: tuple[ParameterSpread, ...]
    description: str = ""
    origin: str = "uncertainty"
    params_type: type[ParamSet] = Params

    @property
    def family(self) -> Family:
        """The servo family whose parameters the spreads are for."""
        return self.params_type.family

    @property
    def varied(self) -> tuple[str, ...]:
        return tuple(s.name for s in self.spreads)

    def sample(self, nominal: ParamSet, n: int, seed: int | None = 0) -> Samples:
        """Draw ``n`` parameter sets around ``nominal`` (reproducible with ``seed``).

        Raises
        ------
        UncertaintyError if a draw breaks a parameter rule (e.g. a relative
        spread of a parameter whose nominal value is 0 cannot move it).
        """
        if isinstance(n, bool) or not isinstance(n, int) or n < 1:
            raise UncertaintyError(f"number of samples n = {n!r} must be an integer >= 1")
        self._check_nominal(nominal)
        rng = np.random.default_rng(seed)
        temp = self.temperature.sample(rng, n)
        dT = temp - self.reference_temperature
        values = np.tile(nominal.to_vector(), (n, 1))
        names = self.params_type.names()
        for spread in self.spreads:
            if spread.scale == "relative" and getattr(nominal, spread.name) == 0:
                raise UncertaintyError(
                    f"{self.origin}: [parameters.{spread.name}] is a relative spread, but the "
                    f"nominal {spread.name} is 0, so it cannot vary; use scale = 'absolute'"
                )
            draw = spread.distribution.sample(rng, n)
            base = draw * getattr(nominal, spread.name) if spread.scale == "relative" else draw
            if spread.scale == "absolute":
                base = base * spread.to_si
            values[:, names.index(spread.name)] = base * spread.temperature_factor(dT)
        _check_samples(values, self.origin, self.params_type)
        return Samples(values, temp, self.varied, seed, self.params_type)

    def _check_nominal(self, nominal: ParamSet) -> None:
        if not isinstance(nominal, self.params_type):
            theirs = type(nominal).family
            raise UncertaintyError(
                f"{self.origin} spreads the {self.family.name} family's parameters; the "
                f"nominal is a {theirs.name if theirs else type(nominal).__name__} parameter "
                f"set (use that family's uncertainty, e.g. {uncertainty_preset(theirs)!r})"
                if theirs is not None
                else f"{self.origin}: the nominal is not a {self.params_type.__name__}"
            )

    def at_temperature(self, nominal: ParamSet, temperature: float) -> ParamSet:
        """``nominal`` moved by the temperature laws alone to oil at ``temperature`` [degC].

        Every other spread stays at the nominal value (no rig-to-rig spread): the
        hot- and cold-oil ends of the preset are ``at_temperature`` of the ends of
        the temperature distribution's support (`temperature_ends`).
        """
        if not math.isfinite(temperature):
            raise UncertaintyError(f"temperature = {temperature} degC must be finite")
        self._check_nominal(nominal)
        dT = np.array([temperature - self.reference_temperature])
        changes = {
            s.name: float(getattr(nominal, s.name) * s.temperature_factor(dT)[0])
            for s in self.spreads
            if s.law != "none"
        }
        return nominal.with_(**changes)

    def temperature_ends(self) -> dict[str, float]:
        """``{"cold_oil": low, "hot_oil": high}`` [degC]: the support of the temperature draw."""
        low, high = self.temperature.support()
        if not (math.isfinite(low) and math.isfinite(high)):
            raise UncertaintyError(
                f"{self.origin}: [temperature] {self.temperature.describe()} has no finite "
                "ends; give it low and high bounds"
            )
        return {"cold_oil": low, "hot_oil": high}

    def describe(self) -> list[str]:
        """One line per random input, for reports."""
        lines = [
            f"oil temperature: {self.temperature.describe()} degC "
            f"(nominal values at {self.reference_temperature:g} degC)"
        ]
        return lines + [s.describe() for s in self.spreads]

    def to_dict(self) -> dict:
        family = {} if self.family.name == DEFAULT_FAMILY else {"family": self.family.name}
        return {
            **family,
            "origin": self.origin,
            "description": self.description,
            "temperature": {
                "distribution": self.temperature.kind,
                **self.temperature.args,
                "reference_degC": self.reference_temperature,
            },
            "parameters": {
                s.name: {
                    "distribution": s.distribution.kind,
                    **s.distribution.args,
                    "scale": s.scale,
                    "unit": s.unit,
                    "temperature_law": s.law,
                    "temperature_coefficient_per_K": s.coefficient,
                    "note": s.note,
                }
                for s in self.spreads
            },
        }


def _check_samples(values: np.ndarray, origin: str, cls: type[ParamSet] = Params) -> None:
    """Every draw a valid parameter set of ``cls``: its sign rules, the deadband below the
    saturation, then the table's own cross-field rules (`ParamSet.check`), naming the draw."""
    names = cls.names()
    for j, name in enumerate(names):
        col = values[:, j]
        rule = cls.field_of(name).metadata["rule"]
        bad = {
            "positive": ~(col > 0),
            "nonnegative": ~(col >= 0),
            "nonzero": ~(col != 0),
            "any": np.zeros(col.shape, dtype=bool),
        }[rule] | ~np.isfinite(col)
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            raise UncertaintyError(
                f"{origin}: sample {i} has {name} = {col[i]:g} {cls.unit(name)}, "
                f"which must be {rule}; narrow the distribution of {name}"
            )
    family = cls.family
    if family is not None and family.deadband is not None:
        beta = values[:, names.index(family.deadband)]
        u_max = values[:, names.index(family.saturation)]
        if np.any(beta >= u_max):
            i = int(np.flatnonzero(beta >= u_max)[0])
            raise UncertaintyError(
                f"{origin}: sample {i} has {family.deadband} = {beta[i]:g} V >= "
                f"{family.saturation} = {u_max[i]:g} V"
            )
    for row in np.unique(values, axis=0) if len(values) > 1 else values:
        try:  # the sign rules hold column-wise (above): the cross-field rules alone
            cls.check(unchecked(cls, dict(zip(names, row.tolist(), strict=True))))
        except ParameterError as err:
            k = int(np.flatnonzero(np.all(values == row, axis=1))[0])
            raise UncertaintyError(
                f"{origin}: sample {k} is not a valid parameter set: {err}; narrow the "
                "distributions"
            ) from None


def _number(where: str, key: str, value: object) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise UncertaintyError(f"{where}: {key} = {value!r} is not a number")
    if not math.isfinite(value):
        raise UncertaintyError(f"{where}: {key} = {value} is not finite")
    return float(value)


def _distribution(where: str, table: Mapping, extra_keys: set[str]) -> Distribution:
    kind = table.get("distribution")
    if kind not in DISTRIBUTIONS:
        raise UncertaintyError(
            f"{where}: distribution = {kind!r} must be one of {sorted(DISTRIBUTIONS)}"
        )
    needed, optional = DISTRIBUTIONS[kind], _OPTIONAL.get(kind, ())
    allowed = {"distribution", *needed, *optional, *extra_keys}
    unknown = sorted(set(table) - allowed)
    if unknown:
        raise UncertaintyError(
            f"{where}: unknown key(s) {unknown} for a {kind} distribution; "
            f"allowed: {sorted(allowed)}"
        )
    missing = [k for k in needed if k not in table]
    if missing:
        raise UncertaintyError(f"{where}: a {kind} distribution needs {missing}")
    args = {k: _number(where, k, table[k]) for k in (*needed, *optional) if k in table}
    if kind == "uniform" and not args["low"] < args["high"]:
        raise UncertaintyError(
            f"{where}: low = {args['low']:g} must be below high = {args['high']:g}"
        )
    if kind == "normal":
        if args["std"] <= 0:
            raise UncertaintyError(f"{where}: std = {args['std']:g} must be > 0")
        lo, hi = args.get("low", -math.inf), args.get("high", math.inf)
        if not lo < hi:
            raise UncertaintyError(f"{where}: low = {lo:g} must be below high = {hi:g}")
        if not lo <= args["mean"] <= hi:
            raise UncertaintyError(f"{where}: mean = {args['mean']:g} outside [low, high]")
    if kind == "lognormal":
        if args["median"] <= 0:
            raise UncertaintyError(f"{where}: median = {args['median']:g} must be > 0")
        if args["sigma"] <= 0:
            raise UncertaintyError(f"{where}: sigma = {args['sigma']:g} must be > 0")
    return Distribution(kind, args)


_SPREAD_KEYS = {"scale", "unit", "temperature_law", "temperature_coefficient", "note"}


def _spread(
    name: str,
    table: object,
    origin: str,
    t_range: tuple[float, float],
    t_ref: float,
    cls: type[ParamSet] = Params,
):
    where = f"{origin}: [parameters.{name}]"
    try:
        f = cls.field_of(name)
    except ParameterError:
        family = cls.family.name if cls.family is not None else cls.__name__
        raise UncertaintyError(
            f"{where}: unknown parameter {name!r} of the {family} family; known: "
            f"{', '.join(cls.names())}"
        ) from None
    if not isinstance(table, Mapping):
        raise UncertaintyError(f"{where} must be a table")
    dist = _distribution(where, table, _SPREAD_KEYS)
    scale = table.get("scale")
    if scale not in SCALES:
        raise UncertaintyError(f"{where}: scale = {scale!r} must be one of {list(SCALES)}")
    units = f.metadata["units"]
    if scale == "absolute":
        unit = table.get("unit")
        if unit not in units:
            raise UncertaintyError(
                f"{where}: unit = {unit!r} not accepted for {name}; use one of {sorted(units)}"
            )
        to_si = units[unit]
    else:
        if "unit" in table:
            raise UncertaintyError(f"{where}: unit is only used with scale = 'absolute'")
        unit, to_si = "1", 1.0
    law = table.get("temperature_law", "none")
    if law not in LAWS:
        raise UncertaintyError(f"{where}: temperature_law = {law!r} must be one of {list(LAWS)}")
    if law == "none":
        if "temperature_coefficient" in table:
            raise UncertaintyError(
                f"{where}: temperature_coefficient needs temperature_law 'linear' or 'exponential'"
            )
        coef = 0.0
    else:
        if "temperature_coefficient" not in table:
            raise UncertaintyError(
                f"{where}: temperature_law = {law!r} needs temperature_coefficient"
            )
        coef = _number(where, "temperature_coefficient", table["temperature_coefficient"])
    note = table.get("note", "")
    if not isinstance(note, str):
        raise UncertaintyError(f"{where}: note must be text")
    # The support must respect the parameter's sign rule (temperature factors are > 0).
    rule = f.metadata["rule"]
    lo, hi = dist.support()
    if law == "linear":
        worst = min(1 + coef * (t_range[0] - t_ref), 1 + coef * (t_range[1] - t_ref))
        if not worst > 0:
            raise UncertaintyError(
                f"{where}: temperature factor 1 + {coef:g}*(T - {t_ref:g}) reaches {worst:g} "
                f"over T in [{t_range[0]:g}, {t_range[1]:g}] degC; it must stay > 0"
            )
    if rule in ("positive", "nonnegative"):
        limit_ok = lo > 0 if rule == "positive" else lo >= 0
        if dist.kind == "lognormal":
            limit_ok = True
        if not limit_ok:
            raise UncertaintyError(
                f"{where}: the distribution reaches {lo:g}, but {name} must be {rule}; "
                "give a low bound (truncation) inside the allowed range"
            )
    return ParameterSpread(name, dist, scale, unit, to_si, law, coef, note)


def _family(settings: Mapping, origin: str, family: Family | None) -> Family:
    """The family of a parsed file: its ``[settings] family`` (default rotary), or ``family``."""
    return resolve_family(
        settings.get("family"), family, origin, UncertaintyError, key="[settings] family"
    )


def uncertainty_from_mapping(
    data: Mapping, origin: str = "uncertainty", family: Family | None = None
) -> Uncertainty:
    """Build and validate an `Uncertainty` from a parsed TOML mapping.

    ``family``: the servo family whose table the names are checked against (default:
    the file's ``[settings] family``, the rotary servo without one; given, it must match).
    """
    unknown = sorted(set(data) - {"settings", "temperature", "parameters"})
    if unknown:
        raise UncertaintyError(
            f"{origin}: unknown table(s) {unknown}; allowed: settings, temperature, parameters"
        )
    settings = data.get("settings", {})
    if not isinstance(settings, Mapping) or set(settings) - {"description", "family"}:
        raise UncertaintyError(f"{origin}: [settings] may only hold 'description' and 'family'")
    cls = _family(settings, origin, family).params_type
    if "temperature" not in data or not isinstance(data["temperature"], Mapping):
        raise UncertaintyError(f"{origin}: missing [temperature] table")
    ttable = data["temperature"]
    where = f"{origin}: [temperature]"
    temp = _distribution(where, ttable, {"reference", "unit", "note"})
    if ttable.get("unit", "degC") != "degC":
        raise UncertaintyError(f"{where}: unit = {ttable['unit']!r} must be 'degC'")
    if "reference" not in ttable:
        raise UncertaintyError(f"{where}: needs reference (temperature of the nominal values)")
    t_ref = _number(where, "reference", ttable["reference"])
    t_range = temp.support()
    if not (math.isfinite(t_range[0]) and math.isfinite(t_range[1])):
        raise UncertaintyError(f"{where}: the temperature needs a bounded distribution (low, high)")
    if t_range[0] < -273.15:
        raise UncertaintyError(f"{where}: low = {t_range[0]:g} degC is below absolute zero")
    params = data.get("parameters", {})
    if not isinstance(params, Mapping) or not params:
        raise UncertaintyError(f"{origin}: [parameters] needs at least one [parameters.NAME] table")
    unknown = [name for name in params if name not in cls.names()]
    if unknown:
        family = cls.family.name if cls.family is not None else cls.__name__
        raise UncertaintyError(
            f"{origin}: [parameters]: unknown parameter{'s' if len(unknown) > 1 else ''} "
            f"{', '.join(map(repr, unknown))} of the {family} family; known: "
            f"{', '.join(cls.names())}"
        )
    spreads = tuple(_spread(n, t, origin, t_range, t_ref, cls) for n, t in params.items())
    description = settings.get("description", "")
    if not isinstance(description, str):
        raise UncertaintyError(f"{origin}: [settings] description must be text")
    return Uncertainty(temp, t_ref, spreads, description, origin, cls)


def uncertainty_preset(family: Family | ParamSet | str) -> str:
    """Name of the family's shipped uncertainty preset: ``uncertainty`` for the rotary
    servo (the name it had before families), ``uncertainty_<name>`` for the others."""
    if isinstance(family, ParamSet):
        family = type(family).family
    name = family if isinstance(family, str) else family.name
    return "uncertainty" if name == DEFAULT_FAMILY else f"uncertainty_{name}"


def default_uncertainty(family: Family | ParamSet | str) -> Uncertainty:
    """The shipped uncertainty preset of ``family`` (a family, its name or a parameter set).

    Raises
    ------
    UncertaintyError if the family has none shipped (a user's family: load your own file).
    """
    if isinstance(family, ParamSet):
        family = type(family).family
    name = uncertainty_preset(family)
    shipped = resources.files("ehopt") / "presets" / f"{name}.toml"
    label = family if isinstance(family, str) else family.name
    if not shipped.is_file():
        raise UncertaintyError(
            f"the {label} family ships no uncertainty preset ({name}.toml); load your own "
            "file with load_uncertainty(path)"
        )
    return load_uncertainty(name, family=None if isinstance(family, str) else family)


def load_uncertainty(
    name_or_path: str | Path = "uncertainty", family: Family | None = None
) -> Uncertainty:
    """Load a shipped uncertainty preset by name or a TOML file by path.

    ``family``: a family of your own for the file's names (default: its ``family`` key).
    """
    path = Path(name_or_path)
    if path.suffix == ".toml":
        if not path.is_file():
            raise UncertaintyError(f"uncertainty file {str(path)!r} does not exist")
        text, origin = path.read_text(), str(path)
    else:
        shipped = resources.files("ehopt") / "presets" / f"{name_or_path}.toml"
        if not shipped.is_file():
            raise UncertaintyError(f"unknown uncertainty preset {str(name_or_path)!r}")
        text, origin = shipped.read_text(), f"preset {name_or_path}"
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise UncertaintyError(f"{origin}: invalid TOML: {err}") from None
    return uncertainty_from_mapping(data, origin, family)


def clopper_pearson_upper(failures: int, n: int, confidence: float = 0.95) -> float:
    """One-sided upper confidence bound (Clopper-Pearson, exact) of a binomial probability from
    ``failures`` of ``n`` draws: what the Monte-Carlo certificates of the tuning and the NMPC
    studies state beside their failure rate."""
    if not 0 <= failures <= n or n < 1:
        raise ValueError(f"failures = {failures} of n = {n} draws is not a count")
    if failures == n:
        return 1.0
    from scipy import stats  # imported here: scipy.stats takes ~1 s to import

    return float(stats.beta.ppf(confidence, failures + 1, n - failures))
