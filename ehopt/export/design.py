"""The design an artefact is built from: gains, plant parameters, controller as built, provenance.

A saved tuning study (``results/tune_pd/summary.json``; any family's, whose
``params`` keys name it, e.g. ``results/tune_pd_cylinder``) holds the designs
`DESIGNS`: ``pd`` (the analog design: ``kp``, ``kd``) and ``deployable`` (the
same keys plus ``implementation``, the sampled controller as
`Implementation.to_dict` writes it). `load_design` reads one of them with the
study's plant parameters and provenance block, and checks every value before
anything is generated; `design_from_gains` builds the same record from
command-line gains. Errors are `DesignError` and name the file and key.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

from ehopt.model.implementation import (
    Implementation,
    ImplementationError,
    default_implementation,
    implementation_from_mapping,
)
from ehopt.model.paramset import ParameterError, ParamSet, Source
from ehopt.model.presets import family_of_table

__all__ = ["DESIGNS", "Design", "DesignError", "design_from_gains", "load_design"]

DESIGNS = ("pd", "deployable")


class DesignError(ValueError):
    """A study folder, a design in it or a design value is missing or invalid."""


@dataclass(frozen=True)
class Design:
    """One controller design, ready to be exported.

    Attributes
    ----------
    name : ``"pd"``, ``"deployable"`` (from a study) or ``"gains"`` (given directly)
    kp, kd : the paper's gains Kp, Kd [1]
    params : plant and controller parameters (SI) the design was made for (its family's
        table: the summary's ``params`` keys name the family)
    implementation : the controller as built; None for the analog loop
    study_dir : the results folder it was read from (None for given gains)
    provenance : the study's provenance block (commit, date, versions); {} for given gains
    certified : the study's verdict on the exact plant (None: not stated)
    note : what the export changed, e.g. a sample time given for an analog design ("": none)
    """

    name: str
    kp: float
    kd: float
    params: ParamSet
    implementation: Implementation | None = None
    study_dir: Path | None = None
    provenance: Mapping = field(default_factory=dict)
    certified: bool | None = None
    note: str = ""

    @property
    def sampled(self) -> bool:
        """The controller is sampled (has a sample time)."""
        return self.implementation is not None and self.implementation.sampled

    def describe(self) -> str:
        """One line: which design, from where (for messages)."""
        if self.study_dir is None:
            return f"gains given directly (Kp = {self.kp:.17g}, Kd = {self.kd:.17g})"
        return f"design '{self.name}' of the study in {self.study_dir}"

    def provenance_lines(self) -> list[str]:
        """Where the design comes from, one fact a line (for a generated file's header)."""
        if self.study_dir is None:
            return [f"Design: {self.describe()}."]
        prov = self.provenance
        verdict = {True: "certified", False: "NOT certified", None: "not stated"}
        dirty = {True: " (with uncommitted changes)", False: "", None: ""}
        return [
            f"Design: '{self.name}' (Kp = {self.kp:.17g}, Kd = {self.kd:.17g}), "
            f"on the exact plant: {verdict[self.certified]}.",
            *([f"Note: {self.note}."] if self.note else []),
            f"Study: {prov.get('study') or '?'}, results folder {self.study_dir}",
            f"Study run: {prov.get('date_utc') or '?'}",
            f"Study commit: {prov.get('git_commit') or '?'}{dirty[prov.get('git_dirty')]}",
        ]


def _gain(where: str, value: object) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise DesignError(f"{where} = {value!r}: must be a number")
    if not (math.isfinite(value) and value >= 0):
        raise DesignError(f"{where} = {value}: must be finite and >= 0")
    return float(value)


def _params(summary: Mapping, origin: str) -> ParamSet:
    values = summary.get("params")
    if not isinstance(values, Mapping):
        raise DesignError(f"{origin}: no 'params' table (the plant the design was made for)")
    sources = {}
    for row in summary.get("params_table") or ():
        if isinstance(row, Mapping) and row.get("name") in values:
            sources[row["name"]] = Source(str(row.get("source", "user")), str(row.get("note", "")))
    try:
        return family_of_table(values).params_type(**values, provenance=sources)
    except (TypeError, ParameterError) as err:
        raise DesignError(f"{origin}: params: {err}") from None


def _defaults(params: ParamSet) -> Implementation | None:
    """The family's deployable loop: the hardware figures a saved table leaves unset."""
    try:
        return default_implementation(params)
    except ImplementationError:
        return None  # a family of the user's own: its table states every figure


def load_design(study_dir: str | Path, name: str) -> Design:
    """Read design ``name`` (one of `DESIGNS`) from a tuning study's results folder.

    Parameters
    ----------
    study_dir : folder holding ``summary.json`` (e.g. ``results/tune_pd``)
    name : ``"pd"`` or ``"deployable"``

    Returns
    -------
    Design

    Raises
    ------
    DesignError if the folder, the summary, the design or one of its values is
    missing or invalid (the message names the file and the key).
    """
    if name not in DESIGNS:
        raise DesignError(f"design {name!r}: must be one of {', '.join(DESIGNS)}")
    folder = Path(study_dir)
    path = folder / "summary.json"
    if not path.is_file():
        raise DesignError(f"study {str(folder)!r}: no summary.json there (run the tuning study)")
    try:
        summary = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise DesignError(f"{path}: cannot be read as JSON ({err})") from None
    if not isinstance(summary, Mapping):
        raise DesignError(f"{path}: does not hold a JSON object")
    entry = summary.get(name)
    if not isinstance(entry, Mapping) or "kp" not in entry or "kd" not in entry:
        present = [d for d in DESIGNS if isinstance(summary.get(d), Mapping)]
        raise DesignError(
            f"design {name!r} is not in {path} (designs there: {', '.join(present) or 'none'})"
        )
    kp = _gain(f"{path}: {name}.kp", entry["kp"])
    kd = _gain(f"{path}: {name}.kd", entry["kd"])
    params = _params(summary, str(path))
    implementation = None
    if "implementation" in entry:
        table = entry["implementation"]
        if not isinstance(table, Mapping):
            raise DesignError(f"{path}: {name}.implementation must be a table, got {table!r}")
        try:
            implementation = implementation_from_mapping(
                table, f"{name}.implementation", _defaults(params)
            )
        except ImplementationError as err:
            raise DesignError(f"{path}: {err}") from None
        if not implementation.sampled:
            implementation = None
    elif name == "deployable":
        raise DesignError(f"{path}: deployable has no 'implementation' (the controller as built)")
    certified = entry.get("certified")
    prov = summary.get("provenance")
    return Design(
        name=name,
        kp=kp,
        kd=kd,
        params=params,
        implementation=implementation,
        study_dir=folder,
        provenance=dict(prov) if isinstance(prov, Mapping) else {},
        certified=certified if isinstance(certified, bool) else None,
    )


def design_from_gains(
    kp: float, kd: float, params: ParamSet, implementation: Implementation | None = None
) -> Design:
    """A design from gains given directly (command-line ``--kp``, ``--kd``)."""
    if implementation is not None and not implementation.sampled:
        implementation = None
    return Design("gains", _gain("kp", kp), _gain("kd", kd), params, implementation)
