"""The page's inputs: field specifications and strict validation of a request's state.

Every request of the page carries the whole design state (gains, step amplitudes,
parameter overrides, operating point); the server keeps none of it, so two tabs
never interfere. `parse_state` checks each field before anything is simulated and
raises `FieldError` naming the field, the value as sent and the reason; the page
shows that message beside the field and keeps its last good state.

Fields (keys as the page sends them): ``kp``, ``kd`` (log sliders), ``amp.<i>``
(signed step of scenario i in the family's display unit of its position: rad for the
rotary servo, mm for the cylinder; `FieldSpec.factor` converts from SI),
``param.<name>`` for the parameters the family offers (`Family.page_overrides`: the
rotary servo's Tc, Le, Kh, B, u_max; the cylinder's m, Fc, Kh, Ci, B, air_fraction; SI
units), ``op`` (one of the family's named operating points) and the implementation of
the controller (`ehopt.model.implementation`): ``impl.ts`` (sample time [s], 0 for the
analog loop, else one of `TS_CHOICES`, which divide or are multiples of the page's 1 ms
output step) and ``impl.delay`` (delay [samples]).
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping
from dataclasses import dataclass

from ehopt.model.family import Family, PageOverride
from ehopt.model.implementation import MAX_DELAY_SAMPLES, Implementation
from ehopt.model.paramset import ParameterError, ParamSet
from ehopt.model.presets import family_of

__all__ = [
    "DesignState",
    "FieldError",
    "FieldSpec",
    "TS_CHOICES",
    "amplitude_field",
    "gain_fields",
    "implementation_fields",
    "override_field",
    "parse_number",
    "parse_state",
]

KP_MIN = 0.05  # below it no loop of Table 1 breaks away from friction within seconds
KD_SLIDER_MIN = 0.05  # log slider's left end; the number field also takes Kd = 0 (P-control)
# sample times [s]: each divides the 1 ms output step or is a whole multiple of it
TS_CHOICES = (0.0, 1e-4, 2e-4, 2.5e-4, 5e-4, 1e-3, 2e-3, 5e-3, 1e-2)


class FieldError(ValueError):
    """A field of the page's state is invalid.

    Attributes
    ----------
    field : key of the field (``kp``, ``amp.0``, ``param.Tc``, ``op``, ...)
    value : the value as sent (echoed back to the page)
    """

    def __init__(self, field: str, value: object, message: str):
        super().__init__(message)
        self.field = field
        self.value = value

    def to_dict(self) -> dict:
        shown = self.value if isinstance(self.value, (str, int, float, bool)) else repr(self.value)
        return {"error": str(self), "field": self.field, "value": shown}


@dataclass(frozen=True)
class FieldSpec:
    """One input of the page: a number field with a slider.

    Attributes
    ----------
    key, label, unit : request key, shown name, SI unit
    lo, hi : accepted range of the number field (inclusive)
    slider_lo, slider_hi, scale : slider range and ``"log"`` or ``"lin"`` mapping
    value : initial value
    help : one line shown on hover
    choices : the only values allowed (the slider steps through them), or empty
    factor : shown = SI * factor (the numbers above are shown values: a cylinder's step
        in mm, factor 1e3)
    """

    key: str
    label: str
    unit: str
    lo: float
    hi: float
    slider_lo: float
    slider_hi: float
    scale: str
    value: float
    help: str = ""
    choices: tuple[float, ...] = ()
    factor: float = 1.0

    def to_dict(self) -> dict:
        d = {k: getattr(self, k) for k in self.__dataclass_fields__}
        d["choices"] = list(self.choices)
        return d


@dataclass(frozen=True)
class DesignState:
    """A validated state of the page.

    Attributes
    ----------
    kp, kd : gains [1]
    amplitudes : signed step per scenario [the family's position unit, SI], in the study's
        order
    overrides : ``{name: value}`` of the page's overrides that differ from the study [SI]
    op : name of the operating point of the linear analysis
    ts : sample time of the controller [s], 0 for the analog loop
    delay : computation delay [samples] (sampled only)
    """

    kp: float
    kd: float
    amplitudes: tuple[float, ...]
    overrides: tuple[tuple[str, float], ...]
    op: str
    ts: float = 0.0
    delay: int = 0

    @property
    def implementation(self) -> Implementation | None:
        """The sampled controller (ideal converters, no noise), or None for the analog loop."""
        if self.ts == 0:
            return None
        return Implementation(controller="sampled", sample_time_s=self.ts,
                              delay_samples=self.delay)  # fmt: skip

    def to_dict(self) -> dict:
        return {
            "kp": self.kp,
            "kd": self.kd,
            "amplitudes": list(self.amplitudes),
            "overrides": dict(self.overrides),
            "op": self.op,
            "impl": {"ts": self.ts, "delay": self.delay},
        }


def parse_number(field: str, label: str, raw: object, lo: float, hi: float) -> float:
    """``raw`` (a JSON number or numeric text) as a float within ``[lo, hi]``; else FieldError."""
    if isinstance(raw, bool) or raw is None:
        raise FieldError(field, raw, f"{label} = {raw!r} is not a number")
    if isinstance(raw, str):
        text = raw.strip()
        try:
            value = float(text)
        except ValueError:
            raise FieldError(field, raw, f"{label} = {raw!r} is not a number") from None
    elif isinstance(raw, (int, float)):
        value = float(raw)
    else:
        raise FieldError(field, raw, f"{label} = {raw!r} is not a number")
    if not math.isfinite(value):
        raise FieldError(field, raw, f"{label} = {raw!r} is not a finite number")
    if not lo <= value <= hi:
        raise FieldError(field, raw, f"{label} = {value:g} is out of range [{lo:g}, {hi:g}]")
    return value


def gain_fields(
    kp: float, kd: float, kp_max: float, kd_max: float, family: Family
) -> tuple[FieldSpec, ...]:
    """The Kp and Kd fields (log sliders) starting at ``kp``, ``kd``; help in the family's names."""
    pos, speed = family.position, family.speed
    law = (f"u = Ka*(Kp*{pos.gain}*(ref - {pos.quantity.name}) - "
           f"Kd*{speed.gain}*{speed.quantity.name})")  # fmt: skip
    return (
        FieldSpec("kp", "Kp", "1", KP_MIN, kp_max, KP_MIN, kp_max, "log", kp,
                  f"position gain: {law}"),
        FieldSpec("kd", "Kd", "1", 0.0, kd_max, KD_SLIDER_MIN, kd_max, "log", kd,
                  f"velocity-feedback gain ({law}); 0 is P-control"),
    )  # fmt: skip


def amplitude_range(params: ParamSet) -> tuple[float, float, float]:
    """``(least |A|, lowest A, highest A)`` of a step the page accepts [position unit, SI]:
    `Family.page_amplitude`, and inside the family's position range from its origin."""
    family = family_of(params)
    least, largest = family.page_amplitude
    low, high = -largest, largest
    span = family.limits(params).position
    if span is not None:
        origin = float(family.reference_origin(params))
        low, high = max(low, span[0] - origin), min(high, span[1] - origin)
    return least, low, high


def amplitude_field(i: int, name: str, amplitude: float, params: ParamSet) -> FieldSpec:
    """The signed step of scenario ``i``, in the display unit of the family's position."""
    q = family_of(params).position.quantity
    f = q.display_factor
    least, low, high = amplitude_range(params)
    return FieldSpec(
        f"amp.{i}", f"step {name}", q.shown_unit, f * low, f * high, f * low, f * high, "lin",
        f * amplitude,
        f"signed step of the {q.description} of scenario {name!r} from rest, "
        f"{f * least:g} <= |A| <= {f * max(-low, high):g} {q.shown_unit}",
        factor=f,
    )  # fmt: skip


def override_field(ov: PageOverride, value: float, params: ParamSet) -> FieldSpec:
    """The field of a parameter override (`PageOverride`) starting at ``value`` [SI]."""
    table = type(params)
    lo, hi = ov.bounds if ov.bounds is not None else table.PHYSICAL_BOUNDS[ov.name]
    if ov.cap is not None:
        hi = min(hi, ov.cap(params))
    s_lo, s_hi = ov.slider if ov.slider is not None else (lo, hi)
    s_lo, s_hi = max(s_lo, lo), min(max(s_hi, value), hi)
    if ov.scale == "log" and s_lo <= 0:
        raise ValueError(f"override {ov.name!r}: a log slider needs a positive left end, "
                         f"got {s_lo:g}")  # fmt: skip
    return FieldSpec(
        f"param.{ov.name}", ov.name, table.unit(ov.name), lo, hi, s_lo, s_hi, ov.scale, value,
        table.description(ov.name),
    )  # fmt: skip


def implementation_fields() -> tuple[FieldSpec, ...]:
    """Sample time (0: analog) and delay of the controller, as choices."""
    return (
        FieldSpec("impl.ts", "Ts", "s", 0.0, max(TS_CHOICES), 0.0, max(TS_CHOICES), "choice",
                  0.0, "controller sample time; 0 is the paper's analog loop", TS_CHOICES),
        FieldSpec("impl.delay", "delay", "samples", 0, MAX_DELAY_SAMPLES, 0, MAX_DELAY_SAMPLES,
                  "choice", 0, "samples from reading the sensors to the valve (sampled only)",
                  tuple(range(MAX_DELAY_SAMPLES + 1))),
    )  # fmt: skip


def _implementation(raw: object, fields: Mapping[str, FieldSpec]) -> tuple[float, int]:
    if raw is None:
        return 0.0, 0
    if not isinstance(raw, Mapping) or set(raw) - {"ts", "delay"}:
        raise FieldError("impl", raw, 'impl must be an object {"ts": seconds, "delay": samples}')
    ts = parse_number("impl.ts", "Ts", raw.get("ts", 0.0), 0.0, fields["impl.ts"].hi)
    if not any(abs(ts - c) <= 1e-12 for c in TS_CHOICES):
        raise FieldError("impl.ts", raw.get("ts"), f"Ts = {ts:g} s: choose one of "
                         f"{', '.join(f'{c:g}' for c in TS_CHOICES)} s (0: analog; each divides "
                         "or is a multiple of the 1 ms output step)")  # fmt: skip
    ts = min(TS_CHOICES, key=lambda c: abs(c - ts))
    delay = parse_number("impl.delay", "delay", raw.get("delay", 0), 0, MAX_DELAY_SAMPLES)
    if delay != int(delay):
        raise FieldError("impl.delay", raw.get("delay"), f"delay = {delay:g}: a whole number "
                         "of samples")  # fmt: skip
    if delay and ts == 0:
        raise FieldError("impl.delay", raw.get("delay"), f"delay = {int(delay)} samples needs "
                         "a sampled controller: set Ts > 0")  # fmt: skip
    return ts, int(delay)


def _pick(raw: Mapping, key: str) -> object:
    if key not in raw:
        raise FieldError(key, None, f"missing field {key!r}")
    return raw[key]


def parse_state(
    raw: object,
    fields: Mapping[str, FieldSpec],
    n_scenarios: int,
    base: ParamSet,
    op_names: tuple[str, ...],
) -> DesignState:
    """Validate the page's state.

    Parameters
    ----------
    raw : the request body: ``{"kp", "kd", "amplitudes": [...], "params": {...}, "op",
        "impl": {"ts", "delay"}}`` (``impl`` optional: the analog loop); the amplitudes
        as the fields show them (their `FieldSpec.factor` times SI)
    fields : the page's `FieldSpec` by key (ranges; the ``param.<name>`` keys are the
        overrides the page offers)
    n_scenarios : number of step scenarios of the study
    base : the study's parameters (the overrides apply on top, checked by its table)
    op_names : the named operating points

    Returns
    -------
    DesignState (amplitudes in SI)

    Raises
    ------
    FieldError naming the first bad field.
    """
    if not isinstance(raw, Mapping):
        raise FieldError("state", raw, f"the state must be a JSON object, got {raw!r}")
    unknown = sorted(set(raw) - {"kp", "kd", "amplitudes", "params", "op", "impl"})
    if unknown:
        raise FieldError(unknown[0], raw[unknown[0]], f"unknown field {unknown[0]!r}")
    gains = {}
    for key in ("kp", "kd"):
        f = fields[key]
        gains[key] = parse_number(key, f.label, _pick(raw, key), f.lo, f.hi)
    amps_raw = _pick(raw, "amplitudes")
    if not isinstance(amps_raw, list) or len(amps_raw) != n_scenarios:
        raise FieldError(
            "amplitudes", amps_raw, f"amplitudes must be a list of {n_scenarios} numbers"
        )
    amps = []
    least = family_of(base).page_amplitude[0]
    for i, a in enumerate(amps_raw):
        f = fields[f"amp.{i}"]
        value = parse_number(f.key, f.label, a, f.lo, f.hi)
        if abs(value) < least * f.factor:
            raise FieldError(f.key, a, f"{f.label} = {value:g} {f.unit}: |A| must be >= "
                             f"{least * f.factor:g} {f.unit}")  # fmt: skip
        amps.append(value if f.factor == 1.0 else value / f.factor)
    params_raw = _pick(raw, "params")
    if not isinstance(params_raw, Mapping):
        raise FieldError("params", params_raw, "params must be an object {name: value}")
    names = tuple(k.removeprefix("param.") for k in fields if k.startswith("param."))
    extra = sorted(set(params_raw) - set(names))
    if extra:
        raise FieldError(
            f"param.{extra[0]}", params_raw[extra[0]],
            f"parameter {extra[0]!r} cannot be set here; the page overrides {', '.join(names)}",
        )  # fmt: skip
    overrides = {}
    for name in names:
        f = fields[f"param.{name}"]
        value = parse_number(f.key, name, _pick(params_raw, name) if name in params_raw else
                             getattr(base, name), f.lo, f.hi)  # fmt: skip
        if value != getattr(base, name):
            overrides[name] = value
    if overrides:
        try:
            base.with_(**overrides)
        except ParameterError as err:
            # the override the table's message names (u_max in "beta ... below u_max"), else
            # the first one
            named = [n for n in overrides if re.search(rf"\b{re.escape(n)}\b", str(err))]
            name = named[0] if named else next(iter(overrides))
            raise FieldError(f"param.{name}", overrides[name], str(err)) from None
    op = _pick(raw, "op")
    if op not in op_names:
        raise FieldError("op", op, f"operating point {op!r} is not one of {', '.join(op_names)}")
    ts, delay = _implementation(raw.get("impl"), fields)
    return DesignState(
        gains["kp"], gains["kd"], tuple(amps), tuple(overrides.items()), op, ts, delay
    )
