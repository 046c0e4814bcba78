"""Parameter presets: TOML files that name their servo family and give its table.

A preset is a top-level ``family = "name"`` (one of `ehopt.model.families.FAMILIES`;
a preset without the key is a rotary one, as every preset was before families) and
one table per parameter with ``value``, ``unit``, ``source`` and ``note``
(`ehopt.model.paramset.params_from_mapping`). Shipped presets live in
``ehopt/presets``; other TOML files there (operating points, uncertainty) are not
presets.
"""

from __future__ import annotations

import tomllib
from importlib import resources
from pathlib import Path

from ehopt.model.families import FAMILIES
from ehopt.model.family import Family
from ehopt.model.paramset import ParameterError, ParamSet, params_from_mapping

__all__ = [
    "family_of",
    "family_of_table",
    "list_presets",
    "load_preset",
    "params_from_preset",
    "resolve_family",
]

DEFAULT_FAMILY = "rotary"


def family_of(params: ParamSet) -> Family:
    """The family a parameter table belongs to."""
    family = type(params).family
    if family is None:
        raise ParameterError(f"{type(params).__name__} belongs to no servo family")
    return family


def family_of_table(names) -> Family:
    """The family whose parameter table has exactly these names (a saved summary's
    ``params`` keys): a shipped one or one built in this process (a user's); the rotary
    servo when none matches (summaries written before families were the rotary servo's)."""
    names = set(names)
    for family in _known_families():
        if set(family.params_type.names()) == names:
            return family
    return FAMILIES[DEFAULT_FAMILY]


def _known_families() -> list[Family]:
    """The shipped families, then any built in this process (a table knows its family)."""
    found = list(FAMILIES.values())
    stack = list(ParamSet.__subclasses__())
    while stack:
        cls = stack.pop()
        stack.extend(cls.__subclasses__())
        family = cls.__dict__.get("family")
        if family is not None and all(family is not f for f in found):
            found.append(family)
    return found


def resolve_family(
    name, family: Family | None, origin: str, error: type[Exception] = ParameterError,
    key: str = "family",
) -> Family:  # fmt: skip
    """The family a file names (``name``, its ``key``; None: the rotary servo), or
    ``family`` when one is given (then a named one must match it); ``error`` names the
    file (``origin``) and the value."""
    if name is not None and not isinstance(name, str):
        raise error(f"{origin}: {key} = {name!r} must be a string")
    if family is None:
        wanted = DEFAULT_FAMILY if name is None else name
        if wanted not in FAMILIES:
            raise error(
                f"{origin}: family = {wanted!r} is not a known servo family; "
                f"known: {', '.join(FAMILIES)} (or pass your own Family)"
            )
        return FAMILIES[wanted]
    if name is not None and name != family.name:
        raise error(f"{origin}: family = {name!r} but the family given is {family.name!r}")
    return family


def params_from_preset(data: dict, origin: str, family: Family | None = None) -> ParamSet:
    """Parameters of a parsed preset (``family`` overrides and must match its key)."""
    data = dict(data)
    family = resolve_family(data.pop("family", None), family, origin)
    return params_from_mapping(family.params_type, data, origin)


def load_preset(name_or_path: str | Path = "paper", family: Family | None = None) -> ParamSet:
    """Load a preset by name (shipped in ``ehopt/presets``) or from a TOML path.

    Parameters
    ----------
    name_or_path : a shipped preset's name (``paper``, ``cylinder``) or a ``.toml`` path
    family : a family of your own for the preset's table (default: its ``family`` key)
    """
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
    return params_from_preset(data, origin, family)


def list_presets() -> list[str]:
    """Names of the parameter presets shipped with the package (those with a ``family`` key)."""
    folder = resources.files("ehopt") / "presets"
    names = []
    for entry in folder.iterdir():
        if entry.name.endswith(".toml") and "family" in tomllib.loads(entry.read_text()):
            names.append(entry.name[:-5])
    return sorted(names)
