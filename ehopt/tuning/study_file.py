"""Tuning study files (TOML): scenarios, tolerances, margins, continuation, gains.

A study file describes one PD tuning problem for `ehopt.tuning.gains`. Every key is
checked before any solver runs; a bad file raises `StudyError` naming the
key (``section.key`` or ``scenarios[i].key``) and the offending value.
Unknown sections and keys are errors, not silently ignored.

Schema (all keys optional except at least one ``[[scenarios]]`` entry with
``amplitude``; units in brackets)::

    [study]
    name = "tune_pd"               # results folder name, letters/digits/_/-
    preset = "paper"               # shipped preset name or a preset TOML path (its family:
                                   # "paper" the rotary servo, "cylinder" the cylinder)
    description = "..."

    [parameters]                   # overrides of the preset for all scenarios [SI]
    u_max = 1.0

    [[scenarios]]                  # one per step response the gains must satisfy
    name = "step_up"
    amplitude = 1.0                # signed step from rest at the reference origin [rad, m]
    t_final = 1.0                  # horizon of NLP and certification [s]
    parameters = { Kh = 1.2e9 }    # variation of this scenario [SI], canonical names

    [tolerances]
    final_error_pct = 1.0          # |final error| allowed [% of step] (NLP + certification)
    overshoot_pct = 0.01           # overshoot allowed on the exact plant [% of step]
    overshoot_margin_pct = 0.0     # NLP keeps the smooth response this far below target
                                   # (negative: lets it overshoot by less than overshoot_pct)

    [margins]
    phase_margin_deg = 45.0        # NLP constraint at the nominal point; false: none
    modulus_margin = 0.5           # least |1 + L(jw)| over frequency (1/Ms); default: none

    [continuation]
    width_factors = [10.0, 1.0, 0.1]   # Smoothing().scaled(f), solved in this order

    [gains]
    kp_initial = 3.0
    kd_initial = 3.0
    kp_max = 100.0
    kd_max = 100.0

    [objective]
    tie_break = 0.0                # weight of the mean rise time beside the max (0: min-max)
    gain_weight = 0.0              # [s] per unit of Kp + Kd: the smallest gains on a plateau

    [baselines]
    p_only = true                  # also tune the best P-only design
    time_optimal = true            # the physical limit per scenario (ehopt.limit.time_optimal)
    landscape = true               # exact rise/overshoot over a (Kp, Kd) grid

    [implementation]               # the loop as built: sampled, delayed, converters, noise
    controller = "sampled"         # (keys: ehopt.tuning.deployable_file); with [deployable]
    sample_time_s = 1e-3           # the study also designs and certifies the deployable
                                   # gains for it (ehopt.tuning.deployable)
    [deployable]
    draws = 2000                   # Monte-Carlo certification, trade-off over Ts, ...

    [confidence_region]            # tune for the worst case over identified parameters
    file = "results/identify/summary.json"  # `python studies/identify.py` summary or
                                   # `ehopt identify --json` output; relative to this file
    experiment = "fast_step"       # which fit, when the file holds several
    parameters = ["Le", "Tc"]      # estimated parameters spanning the box (default: all), <= 4
    level = 0.95                   # confidence level: box estimate +- z*std, z = 1.96

With ``[confidence_region]`` every ``[[scenarios]]`` entry becomes 1 + 2^k
scenarios: the centre (the estimates) and the corners of the box, named
``<name>@centre`` and e.g. ``<name>@Le+Tc-`` (+: estimate + z*std), corners
clipped to the physical range (`ehopt.tuning.confidence_region`); the region's
parameters may not also be set in ``[parameters]`` or a scenario's
``parameters``, and the other parameters keep the study's values.
"""

from __future__ import annotations

import math
import re
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

from ehopt.model.implementation import Implementation
from ehopt.model.paramset import ParameterError, ParamSet
from ehopt.model.presets import family_of, load_preset
from ehopt.tuning.confidence_region import REGION_KEYS, ConfidenceRegion, RegionError, parse_region
from ehopt.tuning.deployable import DeployableSpec
from ehopt.tuning.deployable_file import DeployableFileError, parse_deployable
from ehopt.tuning.gains import Scenario, TuneOptions
from ehopt.tuning.nlp import SEGMENT_FRACTION

__all__ = [
    "DEFAULT_STUDY_TOML",
    "ScenarioSpec",
    "Study",
    "StudyError",
    "default_study",
    "load_study",
    "parse_study",
]

MAX_T_FINAL = 10.0  # s; longer horizons make the NLP slow for no information
MAX_SCENARIOS = 12

DEFAULT_STUDY_TOML = """\
# Default PD tuning study (the built-in default of `python studies/tune_pd.py`).
# Minimum 10-90 % rise time with zero overshoot, shared gains, min-max over the steps
# of the paper's Figs. 3-8: a step up of 1 rad and a step down of 0.65 rad (load angle).

[study]
name = "tune_pd"
preset = "paper"
description = "Kp, Kd for minimum rise time, no overshoot, steps up 1 rad and down 0.65 rad"

[[scenarios]]
name = "step_up_1rad"
amplitude = 1.0
t_final = 1.0

[[scenarios]]
name = "step_down_0.65rad"
amplitude = -0.65
t_final = 1.0

[tolerances]
# 1 % of the step: friction makes any P/PD loop stall short of the target, by up to
# stall_voltage/(|Ka|*Kp*Ks) load rad (0.0193/Kp rad for Table 1); 1 % of the 0.65 rad
# step needs Kp >= 2.96, which the fast designs exceed.
final_error_pct = 1.0
overshoot_pct = 0.01
overshoot_margin_pct = 0.0

[margins]
phase_margin_deg = 45.0

[continuation]
width_factors = [10.0, 1.0, 0.1]

[gains]
kp_initial = 3.0
kd_initial = 3.0
kp_max = 100.0
kd_max = 100.0

[objective]
tie_break = 0.0

[baselines]
p_only = true
time_optimal = true
landscape = true

[implementation]
# The loop the deployable design is for: a microcontroller that samples at 1 kHz and
# writes its output one sample later, 12-bit converters, a noisy tachogenerator. Keys
# left out take the stated assumptions of ehopt.model.implementation (the report lists
# them with their sources).
controller = "sampled"
sample_time_s = 1e-3
delay_samples = 1
position_bits = 12
speed_bits = 12
output_bits = 12
speed_noise_rms_rad_s = 0.2

[deployable]
# Robust over the oil temperature and rig-to-rig spread of the shipped uncertainty preset,
# certified by Monte Carlo on the exact sampled plant with noise: P(overshoot > 0.1 %)
# with its 95 % upper bound at most 1 %. The trade-off curve redoes the design at other
# sample times (same delay in samples, converters and noise). Each point is a full
# design whose NLP grid follows the samples: a point below 1 ms (e.g. 5e-4) costs about
# a minute, so the default curve starts at the design's own 1 ms.
uncertainty = "uncertainty"
draws = 2000
threshold_pct = 0.1
max_probability = 0.01
tradeoff_sample_times_s = [1e-3, 2e-3, 2.5e-3, 4e-3, 5e-3]
"""

_SECTIONS = {
    "study": {"name", "preset", "description"},
    "parameters": None,  # parameter names, checked against the preset's table
    "scenarios": {"name", "amplitude", "t_final", "parameters"},
    "tolerances": {"final_error_pct", "overshoot_pct", "overshoot_margin_pct"},
    "margins": {"phase_margin_deg", "modulus_margin"},
    "continuation": {"width_factors"},
    "gains": {"kp_initial", "kd_initial", "kp_max", "kd_max"},
    "objective": {"tie_break", "gain_weight"},
    "baselines": {"p_only", "time_optimal", "landscape"},
    "confidence_region": set(REGION_KEYS),
    "implementation": None,  # keys checked by ehopt.model.implementation
    "deployable": None,  # keys checked by ehopt.tuning.deployable_file
}


class StudyError(ValueError):
    """A study file is invalid; the message names the key and its value."""


@dataclass(frozen=True)
class ScenarioSpec:
    """A scenario of the study: step, horizon and parameter changes (SI).

    With a confidence region, one per written scenario and region point: ``changes``
    then hold the point's values too, ``written_name`` and ``region_point`` say which.
    """

    name: str
    amplitude: float
    t_final: float
    changes: dict[str, float] = field(default_factory=dict)
    # with a [confidence_region]: the scenario as written and the region's point
    written_name: str | None = None
    region_point: str | None = None


@dataclass(frozen=True)
class Study:
    """A validated tuning study.

    Attributes
    ----------
    name, description : labels; preset : preset name or path
    base : plant parameters after the global ``[parameters]`` overrides
    scenario_specs : the scenarios (as written, or expanded over the region)
    options : NLP settings
    p_only, time_optimal, landscape : which baselines to compute
    source : path of the file, or ``"<default>"``
    region : the ``[confidence_region]``, or None
    implementation : the ``[implementation]``, or None
    deployable : the deployable design's settings (``[deployable]``), or None
    """

    name: str
    description: str
    preset: str
    base: ParamSet
    scenario_specs: tuple[ScenarioSpec, ...]
    options: TuneOptions
    p_only: bool
    time_optimal: bool
    landscape: bool
    source: str
    region: ConfidenceRegion | None = None
    implementation: Implementation | None = None
    deployable: DeployableSpec | None = None

    @property
    def scenarios(self) -> tuple[Scenario, ...]:
        """`ehopt.tuning.gains.Scenario` objects with each scenario's parameters."""
        return tuple(
            Scenario(
                s.name,
                s.amplitude,
                s.t_final,
                self.base.with_(**s.changes) if s.changes else self.base,
            )
            for s in self.scenario_specs
        )


# ----------------------------------------------------------------------------- value checks


def _number(where: str, value, *, positive=False, nonnegative=False, nonzero=False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise StudyError(f"{where} = {value!r} is not a number")
    value = float(value)
    if not math.isfinite(value):
        raise StudyError(f"{where} = {value} is not finite")
    if positive and value <= 0:
        raise StudyError(f"{where} = {value:g} must be > 0")
    if nonnegative and value < 0:
        raise StudyError(f"{where} = {value:g} must be >= 0 (a tolerance cannot be negative)")
    if nonzero and value == 0:
        raise StudyError(f"{where} = 0 must be non-zero")
    return value


def _bool(where: str, value) -> bool:
    if not isinstance(value, bool):
        raise StudyError(f"{where} = {value!r} must be true or false")
    return value


def _text(where: str, value) -> str:
    if not isinstance(value, str) or not value.strip():
        raise StudyError(f"{where} = {value!r} must be a non-empty string")
    return value


def _table(where: str, value) -> dict:
    if not isinstance(value, dict):
        raise StudyError(f"{where} must be a table, got {value!r}")
    return value


def _known(where: str, table: dict, allowed: set[str]) -> None:
    extra = sorted(set(table) - allowed)
    if extra:
        raise StudyError(
            f"unknown key {where}.{extra[0]} = {table[extra[0]]!r}; allowed: {sorted(allowed)}"
        )


def _changes(where: str, table, params_type: type[ParamSet]) -> dict[str, float]:
    table = _table(where, table)
    names = params_type.names()
    out = {}
    for key, value in table.items():
        if key not in names:
            raise StudyError(
                f"unknown parameter {where}.{key} = {value!r}; canonical names: {', '.join(names)}"
            )
        out[key] = _number(f"{where}.{key}", value)
    return out


# ----------------------------------------------------------------------------- parsing


def parse_study(text: str, source: str = "<string>", base_dir: Path | None = None) -> Study:
    """Parse and validate a study from TOML text.

    Parameters
    ----------
    text : TOML text; source : name used in messages
    base_dir : folder relative preset paths are resolved against

    Returns
    -------
    Study

    Raises
    ------
    StudyError naming the key and value.
    """
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise StudyError(f"{source}: invalid TOML: {err}") from None
    try:
        return _parse(data, source, base_dir)
    except StudyError as err:
        raise StudyError(f"{source}: {err}") from None


def _parse(data: dict, source: str, base_dir: Path | None) -> Study:
    for key in data:
        if key not in _SECTIONS:
            raise StudyError(f"unknown section [{key}]; allowed: {sorted(_SECTIONS)}")
    sections = {}
    for key, allowed in _SECTIONS.items():
        if key == "scenarios":
            continue
        sections[key] = _table(f"[{key}]", data.get(key, {}))
        if allowed is not None:
            _known(key, sections[key], allowed)
    meta = sections["study"]
    name = _text("study.name", meta.get("name", "tune_pd"))
    if not re.fullmatch(r"[A-Za-z0-9_.-]+", name):
        raise StudyError(f"study.name = {name!r} may only hold letters, digits, '_', '-', '.'")
    description = str(meta.get("description", ""))
    preset = _text("study.preset", meta.get("preset", "paper"))
    preset_ref = preset
    if preset.endswith(".toml") and base_dir is not None and not Path(preset).is_absolute():
        preset_ref = str(base_dir / preset)
    try:
        base = load_preset(preset_ref)
        changes = _changes("parameters", sections["parameters"], type(base))
        base = base.with_(**changes) if changes else base
    except ParameterError as err:
        raise StudyError(f"study.preset / [parameters]: {err}") from None

    scen_raw = data.get("scenarios")
    if scen_raw is None:
        raise StudyError("no [[scenarios]]: a tuning study needs at least one step")
    if not isinstance(scen_raw, list) or not scen_raw:
        raise StudyError(f"scenarios = {scen_raw!r} must be a non-empty array of tables")
    if len(scen_raw) > MAX_SCENARIOS:
        raise StudyError(f"{len(scen_raw)} scenarios: at most {MAX_SCENARIOS} are supported")
    specs = []
    for i, raw in enumerate(scen_raw):
        where = f"scenarios[{i}]"
        raw = _table(where, raw)
        _known(where, raw, _SECTIONS["scenarios"])
        if "amplitude" not in raw:
            unit = family_of(base).position.quantity.unit
            raise StudyError(
                f"{where}.amplitude is missing (signed step from the reference origin [{unit}])"
            )
        sname = _text(f"{where}.name", raw.get("name", f"scenario_{i}"))
        amp = _number(f"{where}.amplitude", raw["amplitude"], nonzero=True)
        t_final = _number(f"{where}.t_final", raw.get("t_final", 1.0), positive=True)
        if t_final > MAX_T_FINAL:
            raise StudyError(f"{where}.t_final = {t_final:g} s exceeds {MAX_T_FINAL:g} s")
        sch = _changes(f"{where}.parameters", raw.get("parameters", {}), type(base))
        try:
            params = base.with_(**sch) if sch else base
        except ParameterError as err:
            raise StudyError(f"{where}.parameters: {err}") from None
        _check_horizon(f"{where}.t_final", params, amp, t_final)
        if any(s.name == sname for s in specs):
            raise StudyError(f"{where}.name = {sname!r} is used twice")
        specs.append(ScenarioSpec(sname, amp, t_final, sch))
    region = None
    if "confidence_region" in data:
        try:
            region = parse_region(sections["confidence_region"], base, base_dir)
        except RegionError as err:
            raise StudyError(str(err)) from None
        specs = _expand(specs, region, base, changes)

    tol = sections["tolerances"]
    fe = _number("tolerances.final_error_pct", tol.get("final_error_pct", 1.0), nonnegative=True)
    if fe == 0:
        raise StudyError(
            "tolerances.final_error_pct = 0: with friction a P/PD loop always stalls short of "
            "the target; give a positive tolerance"
        )
    if fe >= 100:
        raise StudyError(f"tolerances.final_error_pct = {fe:g} must be below 100")
    os_tol = _number("tolerances.overshoot_pct", tol.get("overshoot_pct", 0.01), nonnegative=True)
    margin = _number("tolerances.overshoot_margin_pct", tol.get("overshoot_margin_pct", 0.0))
    if margin <= -os_tol and margin < 0:
        raise StudyError(
            f"tolerances.overshoot_margin_pct = {margin:g}: a negative margin lets the NLP's "
            f"smooth response overshoot by |margin|, which must stay below "
            f"tolerances.overshoot_pct = {os_tol:g}"
        )
    if margin >= 10:
        raise StudyError(f"tolerances.overshoot_margin_pct = {margin:g} must be below 10")

    pm_raw = sections["margins"].get("phase_margin_deg", 45.0)
    if pm_raw is False:
        pm = None
    else:
        pm = _number("margins.phase_margin_deg", pm_raw)
        if not 0 < pm < 90:
            raise StudyError(
                f"margins.phase_margin_deg = {pm:g} must lie in (0, 90) deg, or be false"
            )

    mm = sections["margins"].get("modulus_margin")
    if mm is not None:
        mm = _number("margins.modulus_margin", mm)
        if not 0 < mm < 1:
            raise StudyError(
                f"margins.modulus_margin = {mm:g} must lie in (0, 1) (the least distance of "
                "the Nyquist curve from -1; 0.5 means a sensitivity peak of 2, 6 dB)"
            )

    wf = sections["continuation"].get("width_factors", [10.0, 1.0, 0.1])
    if not isinstance(wf, list) or not wf:
        raise StudyError(f"continuation.width_factors = {wf!r} must be a non-empty list")
    factors = tuple(
        _number(f"continuation.width_factors[{i}]", f, positive=True) for i, f in enumerate(wf)
    )

    g = sections["gains"]
    kp0 = _number("gains.kp_initial", g.get("kp_initial", 3.0), positive=True)
    kd0 = _number("gains.kd_initial", g.get("kd_initial", 3.0), nonnegative=True)
    kp_max = _number("gains.kp_max", g.get("kp_max", 100.0), positive=True)
    kd_max = _number("gains.kd_max", g.get("kd_max", 100.0), positive=True)
    if kp0 > kp_max:
        raise StudyError(f"gains.kp_initial = {kp0:g} exceeds gains.kp_max = {kp_max:g}")
    if kd0 > kd_max:
        raise StudyError(f"gains.kd_initial = {kd0:g} exceeds gains.kd_max = {kd_max:g}")
    tie = _number(
        "objective.tie_break", sections["objective"].get("tie_break", 0.0), nonnegative=True
    )
    gain_weight = _number(
        "objective.gain_weight", sections["objective"].get("gain_weight", 0.0), nonnegative=True
    )

    scen_tuples = [
        (sp.name, base.with_(**sp.changes) if sp.changes else base, sp.amplitude, sp.t_final)
        for sp in specs
    ]
    try:
        implementation, deployable = parse_deployable(
            data.get("implementation"), data.get("deployable"), scen_tuples, base_dir, base
        )
    except DeployableFileError as err:
        raise StudyError(str(err)) from None

    b = sections["baselines"]
    options = TuneOptions(
        final_error_pct=fe,
        overshoot_margin_pct=margin,
        certify_overshoot_pct=os_tol,
        phase_margin_deg=pm,
        modulus_margin=mm,
        width_factors=factors,
        tie_break=tie,
        gain_weight=gain_weight,
        kp_initial=kp0,
        kd_initial=kd0,
        kp_max=kp_max,
        kd_max=kd_max,
    )
    return Study(
        name=name,
        description=description,
        preset=preset,
        base=base,
        scenario_specs=tuple(specs),
        options=options,
        p_only=_bool("baselines.p_only", b.get("p_only", True)),
        time_optimal=_bool("baselines.time_optimal", b.get("time_optimal", True)),
        landscape=_bool("baselines.landscape", b.get("landscape", True)),
        source=source,
        region=region,
        implementation=implementation,
        deployable=deployable,
    )


def _check_horizon(where: str, params: ParamSet, amp: float, t_final: float) -> None:
    """The rise and t10 must each fit in SEGMENT_FRACTION*t_final even at full valve flow;
    the step must stay inside the family's position range."""
    family = family_of(params)
    unit = family.position.quantity.unit
    span = family.limits(params).position
    if span is not None:
        target = float(family.reference_origin(params)) + amp
        if not span[0] < target < span[1]:
            raise StudyError(
                f"{where.rsplit('.', 1)[0]}.amplitude = {amp:g} {unit} leaves the "
                f"{family.name}'s position range ({span[0]:g}, {span[1]:g}) {unit}: the target "
                f"is {target:g} {unit}"
            )
    slew = family.rise_time_bound(params, amp)
    need = slew / SEGMENT_FRACTION
    if t_final < need:
        raise StudyError(
            f"{where} = {t_final:g} s is too short for a {amp:g} {unit} step: even at "
            f"full valve flow the 10-90 % rise takes >= {slew:.4g} s (slew-rate bound "
            f"0.8*|A|/v_max, v_max the largest no-load speed), and the rise and t10 must "
            f"each fit in {SEGMENT_FRACTION:g}*t_final: use t_final >= {need:.3g} s"
        )


def _expand(
    specs: list[ScenarioSpec], region: ConfidenceRegion, base: ParamSet, changes: dict[str, float]
) -> list[ScenarioSpec]:
    """Every written scenario at the region's centre and corners (``name@point``)."""
    spanned = f"confidence_region.parameters = {list(region.names)}"
    for n in region.names:
        if n in changes:
            raise StudyError(
                f"parameters.{n} = {changes[n]!r} is also spanned by {spanned}: the region "
                "sets it, remove one of the two"
            )
    out: list[ScenarioSpec] = []
    for i, spec in enumerate(specs):
        for n in region.names:
            if n in spec.changes:
                raise StudyError(
                    f"scenarios[{i}].parameters.{n} = {spec.changes[n]!r} is also spanned by "
                    f"{spanned}: the region sets it, remove one of the two"
                )
        for point in region.points:
            where = f"scenarios[{i}] at confidence_region point {point.label}"
            sch = {**spec.changes, **point.values}
            try:
                params = base.with_(**sch)
            except ParameterError as err:
                raise StudyError(f"{where}: {err}") from None
            _check_horizon(f"{where}: scenarios[{i}].t_final", params, spec.amplitude, spec.t_final)
            name = f"{spec.name}@{point.label}"
            if any(s.name == name for s in out):
                raise StudyError(f"{where}: scenario name {name!r} is used twice")
            out.append(
                ScenarioSpec(name, spec.amplitude, spec.t_final, sch, spec.name, point.label)
            )
    return out


def load_study(path: str | Path) -> Study:
    """Read and validate a study file (see the module docstring for the schema)."""
    path = Path(path)
    if not path.is_file():
        raise StudyError(f"study file {str(path)!r} does not exist")
    return parse_study(path.read_text(), str(path), base_dir=path.parent)


def default_study() -> Study:
    """The built-in default study (identical to ``studies/tune_pd.toml``)."""
    return parse_study(DEFAULT_STUDY_TOML, "<default>")
