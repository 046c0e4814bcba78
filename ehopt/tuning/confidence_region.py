"""The identified confidence region as a set of parameter scenarios (a box and its corners).

A tuning study (`ehopt.tuning.study_file`, section ``[confidence_region]``) can tune for the
worst case over the parameters identified by ``python studies/identify.py``
(its ``summary.json``) or ``ehopt identify --json`` (the printed object). The
region is the box ``estimate ± z*std`` of the chosen estimated parameters,
``z`` the two-sided normal quantile of the confidence ``level`` (1.96 for
0.95): each side is the per-parameter interval, so the box's joint coverage is
not ``level`` (it is ``level**k`` for independent estimates, more for correlated
ones). The scenarios are its centre (the estimates) and its ``2**k`` corners.

Corners outside the physically possible range are clipped to it: the ranges
are those the identification NLP itself keeps to (the family's table's
``PHYSICAL_BOUNDS``, within a factor 10 of the nominal value for the other parameters,
the Coulomb level below the largest drive the pressure limits allow (the rotary servo's
Tc below the motor torque Vm*Ps), the deadband below 0.9 of the saturation), and every
point is then validated by the family's parameter table. Errors name ``confidence_region.<key>`` and
the bad value (`RegionError`); this module only reads and computes, it never solves.
"""

from __future__ import annotations

import itertools
import json
import math
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from statistics import NormalDist

from ehopt.model.paramset import ParameterError, ParamSet
from ehopt.model.presets import family_of

__all__ = [
    "CENTRE",
    "ConfidenceRegion",
    "MAX_REGION_PARAMETERS",
    "REGION_KEYS",
    "RegionError",
    "RegionPoint",
    "parse_region",
    "valid_range",
]

REGION_KEYS = frozenset({"file", "experiment", "parameters", "level"})
MAX_REGION_PARAMETERS = 4  # 2**k corners per scenario: the NLP grows with every one
DEFAULT_LEVEL = 0.95
CENTRE = "centre"
_W = "confidence_region"


class RegionError(ValueError):
    """A ``[confidence_region]`` entry is invalid; the message names the key and value."""


@dataclass(frozen=True)
class RegionPoint:
    """One parameter set of the region.

    Attributes
    ----------
    label : ``"centre"`` or the corner, e.g. ``"Le+Tc-"`` (+: estimate + z*std)
    values : parameter values used [SI], after clipping
    unclipped : the box's values before clipping [SI]
    clipped : names whose value was clipped to the physical range
    """

    label: str
    values: dict[str, float]
    unclipped: dict[str, float]
    clipped: tuple[str, ...]

    def to_dict(self) -> dict:
        return {
            "label": self.label,
            "kind": "centre" if self.label == CENTRE else "corner",
            "values": dict(self.values),
            "unclipped": dict(self.unclipped),
            "clipped": list(self.clipped),
        }


@dataclass(frozen=True)
class ConfidenceRegion:
    """The confidence box of identified parameters and its points (centre first).

    Attributes
    ----------
    file : the path as written in the study; path : the file read
    file_format : which writer made it (identify study summary or ``ehopt identify --json``)
    experiment : which fit of the file; level : confidence level; z : normal quantile
    names : parameters spanning the box, in the study's order
    centre, std, half_width : per parameter [SI] (half_width = z*std)
    valid : physical range per parameter [SI]; identifiable : the fit's flag (None: unknown)
    points : the centre and the 2**k corners
    units : SI unit per parameter (the family's table's)
    """

    file: str
    path: str
    file_format: str
    experiment: str
    level: float
    z: float
    names: tuple[str, ...]
    centre: dict[str, float]
    std: dict[str, float]
    half_width: dict[str, float]
    valid: dict[str, tuple[float, float]]
    identifiable: dict[str, bool | None]
    points: tuple[RegionPoint, ...]
    units: Mapping[str, str]

    def to_dict(self) -> dict:
        """JSON-able record for the study summary (points[0] is the centre)."""
        return {
            "file": self.file,
            "path": self.path,
            "format": self.file_format,
            "experiment": self.experiment,
            "level": self.level,
            "z": self.z,
            "parameters": list(self.names),
            "units": {n: self.units[n] for n in self.names},
            "centre": dict(self.centre),
            "std": dict(self.std),
            "half_width": dict(self.half_width),
            "valid_range": {n: list(v) for n, v in self.valid.items()},
            "identifiable": dict(self.identifiable),
            "points": [p.to_dict() for p in self.points],
            "clipped_points": [p.label for p in self.points if p.clipped],
            "note": (
                "box estimate ± z*std, z the two-sided normal quantile of the level (per-parameter "
                "intervals); corners clipped to the physical range; parameters not listed keep "
                "the study's values"
            ),
        }


def valid_range(name: str, base: ParamSet) -> tuple[float, float]:
    """Physically possible range [SI] of parameter ``name`` (the identification NLP's bounds)."""
    bounds = type(base).PHYSICAL_BOUNDS
    if name in bounds:
        lo, hi = bounds[name]
    else:  # geometry, valve and electronics constants: within a factor 10, sign kept
        value = getattr(base, name)
        lo, hi = sorted((value / 10, value * 10))
    family = family_of(base)
    if name == family.friction.coulomb:
        hi = min(hi, _largest_drive(base))  # the moving part cannot break away from more
    if name == family.deadband:
        hi = min(hi, 0.9 * getattr(base, family.saturation))  # at u_max: never opens
    return float(lo), float(hi)


def _largest_drive(base: ParamSet) -> float:
    """Upper bound [N or N m] of the friction element's drive with every pressure at the
    limit's largest magnitude (the rotary servo: Vm*Ps); inf where a drive term is not a
    pressure or the family states no pressure limit."""
    family = family_of(base)
    limits = family.limits(base)
    if limits.pressure is None:
        return math.inf
    p_max = max(abs(limits.pressure[0]), abs(limits.pressure[1]))
    total = 0.0
    for state, name, _ in family.friction.drive_terms:
        if state not in limits.pressure_states:
            return math.inf
        total += abs(getattr(base, name)) * p_max
    return total + sum(abs(getattr(base, name)) for name, _ in family.friction.drive_offset)


# ----------------------------------------------------------------------------- the file


def _read(table: Mapping, base_dir: Path | None) -> tuple[str, Path, object]:
    raw = table.get("file")
    if raw is None:
        raise RegionError(
            f"{_W}.file is missing: give the JSON of `python studies/identify.py` "
            "(results/identify/summary.json) or of `ehopt identify --json`"
        )
    if not isinstance(raw, str) or not raw.strip():
        raise RegionError(f"{_W}.file = {raw!r} must be a non-empty path")
    path = Path(raw)
    if not path.is_absolute() and base_dir is not None:
        path = base_dir / path  # relative to the study file, as study.preset
    if not path.is_file():
        raise RegionError(f"{_W}.file = {raw!r} does not exist (looked for {path})")
    try:
        return raw, path, json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise RegionError(f"{_W}.file = {raw!r} is not JSON: {err}") from None


def _fits(raw: str, data) -> tuple[str, dict[str, Mapping], dict[str, str]]:
    """(format, experiment name -> fit with ``parameters`` rows, alias -> name)."""
    if isinstance(data, dict) and isinstance(data.get("experiments"), dict):
        # studies/identify.py: the noisy fit of each experiment (noise_free is its bias
        # check), then the identifiability fits ("fast_step: Tc, B, Kh, tau", ...)
        fits = {n: (b or {}).get("noisy") for n, b in data["experiments"].items()}
        fits.update(data.get("identifiability") or {})
        fmt, aliases = "studies/identify.py summary", {}
    elif isinstance(data, dict) and isinstance(data.get("parameters"), list):
        # `ehopt identify --json`: one fit; named by its CSV's stem, or its path as printed
        where = str(data.get("data") or "fit")
        fits = {Path(where).stem: data}
        fmt, aliases = "ehopt identify --json", {where: Path(where).stem}
    else:
        raise RegionError(
            f"{_W}.file = {raw!r} holds no identification results: expected the summary of "
            "`python studies/identify.py` (an 'experiments' table) or the output of "
            "`ehopt identify --json` (a 'parameters' list)"
        )
    for name, fit in fits.items():
        rows = fit.get("parameters") if isinstance(fit, dict) else None
        if not isinstance(rows, list) or not all(
            isinstance(r, dict) and isinstance(r.get("name"), str) for r in rows
        ):
            raise RegionError(
                f"{_W}.file = {raw!r}: fit {name!r} has no list of parameter rows "
                "(name, estimate, std)"
            )
    return fmt, fits, aliases


def _experiment(table: Mapping, raw: str, fits: dict, aliases: dict) -> str:
    known = ", ".join(repr(n) for n in fits)
    exp = table.get("experiment")
    if exp is None:
        if len(fits) != 1:
            raise RegionError(
                f"{_W}.experiment is missing: {raw!r} holds {len(fits)} fits; known: {known}"
            )
        return next(iter(fits))
    if not isinstance(exp, str) or aliases.get(exp, exp) not in fits:
        raise RegionError(f"{_W}.experiment = {exp!r} is not in {raw!r}; known: {known}")
    return aliases.get(exp, exp)


def _finite(value) -> bool:
    return not isinstance(value, bool) and isinstance(value, (int, float)) and math.isfinite(value)


# ----------------------------------------------------------------------------- the region


def parse_region(table: Mapping, base: ParamSet, base_dir: Path | None = None) -> ConfidenceRegion:
    """Validate a ``[confidence_region]`` table and build the box, its centre and corners.

    Parameters
    ----------
    table : the TOML table (keys ``file``, ``experiment``, ``parameters``, ``level``;
        unknown keys are the caller's check, see ``REGION_KEYS``)
    base : the study's parameters (clipping ranges, validation of every point)
    base_dir : folder a relative ``file`` is resolved against (the study file's)

    Returns
    -------
    ConfidenceRegion

    Raises
    ------
    RegionError naming ``confidence_region.<key>`` and the bad value.
    """
    raw, path, data = _read(table, base_dir)
    fmt, fits, aliases = _fits(raw, data)
    exp = _experiment(table, raw, fits, aliases)
    fit = fits[exp]
    if fit.get("success") is False:
        raise RegionError(
            f"{_W}.experiment = {exp!r}: that fit did not converge ({fit.get('status')}); its "
            "estimates are not valid"
        )
    rows = {r["name"]: r for r in fit["parameters"]}
    estimated = ", ".join(rows)

    names_raw = table.get("parameters", list(rows))
    if (
        not isinstance(names_raw, list)
        or not names_raw
        or not all(isinstance(n, str) for n in names_raw)
    ):
        raise RegionError(
            f"{_W}.parameters = {names_raw!r} must be a non-empty list of parameter names "
            f"(estimated in {exp!r}: {estimated})"
        )
    names = tuple(names_raw)
    dups = sorted({n for n in names if names.count(n) > 1})
    if dups:
        raise RegionError(f"{_W}.parameters = {names_raw!r} names {dups[0]!r} twice")
    for n in names:
        if n not in rows:
            raise RegionError(
                f"{_W}.parameters = {names_raw!r}: {n!r} was not estimated in {exp!r} of "
                f"{raw!r}; estimated: {estimated}"
            )
    k = len(names)
    if k > MAX_REGION_PARAMETERS:
        raise RegionError(
            f"{_W}.parameters = {names_raw!r}: {k} parameters make 2^{k} = {2**k} corners per "
            f"scenario, each one more step response in the NLP; at most "
            f"{MAX_REGION_PARAMETERS} (list the ones the design is sensitive to)"
        )

    level = table.get("level", DEFAULT_LEVEL)
    if not _finite(level) or not 0 < level < 1:
        raise RegionError(f"{_W}.level = {level!r} must lie in (0, 1), e.g. 0.95")
    level = float(level)
    z = NormalDist().inv_cdf(0.5 + level / 2)

    centre, std, valid = {}, {}, {}
    for n in names:
        est, s = rows[n].get("estimate"), rows[n].get("std")
        if not _finite(est):
            raise RegionError(
                f"{_W}.parameters: the estimate of {n} in {exp!r} is {est!r}, not a finite number"
            )
        if s is None or not _finite(s):
            raise RegionError(
                f"{_W}.parameters = {names_raw!r}: the std of {n} in {exp!r} is {s!r} (missing, "
                "or not finite in the fit, which stores an infinite std as null): no interval "
                "to span; drop it from the list"
            )
        if s <= 0:
            raise RegionError(
                f"{_W}.parameters: the std of {n} in {exp!r} is {s!r}; it must be > 0"
            )
        lo, hi = valid_range(n, base)
        if not lo <= est <= hi:
            raise RegionError(
                f"{_W}.experiment = {exp!r}: the estimate {n} = {est:g} {type(base).unit(n)} lies "
                f"outside its physical range [{lo:g}, {hi:g}]"
            )
        centre[n], std[n], valid[n] = float(est), float(s), (lo, hi)
    half = {n: z * std[n] for n in names}

    points = [RegionPoint(CENTRE, dict(centre), dict(centre), ())]
    for signs in itertools.product("-+", repeat=k):
        label = "".join(f"{n}{sg}" for n, sg in zip(names, signs, strict=True))
        box = {
            n: centre[n] + (half[n] if sg == "+" else -half[n])
            for n, sg in zip(names, signs, strict=True)
        }
        values = {n: min(max(v, valid[n][0]), valid[n][1]) for n, v in box.items()}
        points.append(
            RegionPoint(label, values, box, tuple(n for n in names if values[n] != box[n]))
        )
    for p in points:
        try:
            base.with_(**p.values)
        except ParameterError as err:
            raise RegionError(f"{_W}: point {p.label}: {err}") from None
    return ConfidenceRegion(
        file=raw,
        path=str(path),
        file_format=fmt,
        experiment=exp,
        level=level,
        z=z,
        names=names,
        centre=centre,
        std=std,
        half_width=half,
        valid=valid,
        identifiable={n: rows[n].get("identifiable") for n in names},
        points=tuple(points),
        units={n: type(base).unit(n) for n in names},
    )
