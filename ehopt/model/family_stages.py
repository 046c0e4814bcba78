"""What the stages downstream of the model ask of a family beyond its physics.

`ehopt.model.family.Family` holds the physics (states, equations, friction, outputs,
limits); a stage that needs a family's own choice reads one of these declarations from
it: the NMPC its spec (`MPCSpec`: trim, brake voltage, estimated parameter, sensors,
its C code), the design page its parameter overrides (`PageOverride`), the exported C
law and artefacts their code and words (`CLaw`, `ExportText`) and the cross-field rules
of the parameters they check (`ParamRule`), the reports the model's description
(`ModelText`). Each is plain frozen data with callables, as the family is.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from ehopt.model.mpc_code import MPCCode
from ehopt.model.paramset import ParamSet

__all__ = [
    "CLaw",
    "ExportText",
    "MPCSpec",
    "ModelText",
    "PageOverride",
    "ParamRule",
    "default_page_overrides",
]


def _identity(params: ParamSet, value):
    return value


@dataclass(frozen=True)
class MPCSpec:
    """What the NMPC (`ehopt.mpc`) asks of a family beyond its model.

    The NMPC predicts with the family's smooth model on the scaled states, constrains
    the load position (no overshoot), tracks a quasi-steady state at the reference's
    speed, brakes its terminal tail at full reverse drive and, on measured outputs,
    estimates the state and one slowly varying model parameter from the sensors.

    Attributes
    ----------
    trim : ``(params, speed, dist) -> (states, u)``: the quasi-steady state at the load
        speed ``speed`` [position unit/s] (CasADi SX or DM), a tuple of the n state
        expressions in SI with the position entry 0 (the preview sets it), and the
        amplifier voltage [V]; ``dist`` the estimated deviation (see ``disturbance``);
        it is only the cost's target, so it need not be the smooth model's equilibrium
    brake_voltage : ``(params, side) -> u`` [V] that brakes a motion in direction
        ``side`` (+1, -1; a number or SX) at full drive
    disturbance : ``(name, kind, scale)``: the model parameter an estimator tracks as a
        slowly varying deviation ``d`` [1]: ``kind = "relative"``: ``p (1 + d)``;
        ``"additive"``: ``p + scale d`` (``scale`` in the parameter's unit)
    sensors : state indices the measured-output NMPC reads, in the order of its
        measurement vector ``y``; the position state reads as the load position
        (``to_load``), every other in SI
    to_load, from_load : ``(params, value)`` state units of the position state (and
        of its speed) to the load position's units and back (rotary: ``theta/n`` and
        ``n theta_load``; a number or SX)
    form : state form of the prediction model (None: the family's first)
    saturation_factor : the prediction model's smooth saturation corner is moved out to
        this multiple of the saturation parameter (the input bound ``|u| <= u_max`` is
        hard; a corner on it makes Gauss-Newton cycle); 1: kept (a family whose
        equations use the saturation parameter elsewhere, such as the cylinder's spool
        normalisation ``Vx/u_max``)
    disturbed_ode : the family's own ``(params, smoothing) -> f(z, u, delta)`` on the
        scaled states (None: the generic one from ``disturbance``; the rotary servo keeps
        the form its committed results and C exports were generated with)
    code : what the exported C NMPC needs of the family (`ehopt.model.mpc_code.MPCCode`:
        its fallback law and position map as C, its header's words, its default NMPC
        settings); None (default): the family's NMPC runs in Python with settings given,
        it has no C export
    hold_saturated : None (default: off) or a fraction ``f`` in (0, 1]: the estimator does
        not update the deviation ``d`` from a measurement taken after a sample over which
        the valve held a command with ``|u| >= f u_max`` (a Schmidt "consider" update:
        the gain row of ``d`` is zero, so ``d`` and its variance are kept while the
        covariance of the states with it stays consistent). Why: at the input bound the
        drive no longer responds to the command, so an acceleration the model gets wrong
        there (a force disturbance acting as a mass or friction error, or the chamber's
        air near cavitation) is attributed to ``d`` and the estimate jumps; the NMPC then
        brakes on a wrong force when it leaves the bound. A family whose disturbance is
        observable at the bound (the rotary servo's leakage: a flow at the load pressure)
        leaves it off
    w_matrix : the matrix the prediction's ROS2 steps put in ``W = I - gamma h J``
        (`ehopt.mpc.prediction.w_jacobian`): ``"jacobian"`` (default) the model's
        Jacobian, ``"stable_diagonal"`` the Jacobian without its positive diagonal entries
        (ROS2 is a W-method: second order with any W). For a model with a strongly
        positive diagonal (the cylinder's air law: a chamber compressed from near
        cavitation stiffens, ``d p'/d p > 0`` up to thousands of 1/s) whose ``J_ii h``
        crosses ``1/gamma`` and makes W singular; the rotary servo keeps the Jacobian
    """

    trim: Callable[..., Any]
    brake_voltage: Callable[[ParamSet, Any], Any]
    disturbance: tuple[str, str, float]
    sensors: tuple[int, ...]
    to_load: Callable[[ParamSet, Any], Any] = _identity
    from_load: Callable[[ParamSet, Any], Any] = _identity
    form: str | None = None
    saturation_factor: float = 10.0
    disturbed_ode: Callable[..., Any] | None = None
    code: MPCCode | None = None
    hold_saturated: float | None = None
    w_matrix: str = "jacobian"

    def __post_init__(self) -> None:
        if self.w_matrix not in ("jacobian", "stable_diagonal"):
            raise ValueError(
                f"MPCSpec.w_matrix = {self.w_matrix!r}: 'jacobian' or 'stable_diagonal'"
            )
        h = self.hold_saturated
        if h is not None and not (isinstance(h, (int, float)) and np.isfinite(h) and 0 < h <= 1):
            raise ValueError(f"MPCSpec.hold_saturated = {h!r}: None or a fraction in (0, 1]")
        name, kind, scale = self.disturbance
        if kind not in ("relative", "additive"):
            raise ValueError(f"MPCSpec.disturbance kind = {kind!r}: 'relative' or 'additive'")
        if not (np.isfinite(scale) and scale > 0):
            raise ValueError(f"MPCSpec.disturbance scale = {scale}: must be positive")
        if not self.sensors or len(set(self.sensors)) != len(self.sensors):
            raise ValueError(f"MPCSpec.sensors = {self.sensors!r}: distinct state indices")


@dataclass(frozen=True)
class PageOverride:
    """A parameter the design page (`ehopt.design`) offers to override, with its ranges.

    Attributes
    ----------
    name : the parameter's name in the family's table
    bounds : (lo, hi) the page accepts [SI]; None: the table's ``PHYSICAL_BOUNDS[name]``
    slider : (lo, hi) of the slider [SI], within ``bounds`` (the number field takes all of
        ``bounds``); None: ``bounds``
    scale : the slider's mapping, ``"lin"`` or ``"log"``
    cap : ``params -> hi`` [SI], an upper bound from the other parameters (applied below
        ``bounds``' own), or None
    """

    name: str
    bounds: tuple[float, float] | None = None
    slider: tuple[float, float] | None = None
    scale: str = "lin"
    cap: Callable[[ParamSet], float] | None = None

    def __post_init__(self) -> None:
        if self.scale not in ("lin", "log"):
            raise ValueError(f"PageOverride {self.name!r}: scale = {self.scale!r}, 'lin' or 'log'")


def default_page_overrides(params_type: type[ParamSet]) -> tuple[PageOverride, ...]:
    """What the page offers when a family declares nothing: every parameter with physical
    bounds, in the table's order, on a log slider where they span two decades and more."""
    out = []
    for name in params_type.names():
        bounds = params_type.PHYSICAL_BOUNDS.get(name)
        if bounds is None:
            continue
        lo, hi = bounds
        out.append(PageOverride(name, scale="log" if lo > 0 and hi >= 100 * lo else "lin"))
    return tuple(out)


@dataclass(frozen=True)
class CLaw:
    """A family's sampled law (`Family.sampled_law`) written as C99 for the exported
    controllers (`ehopt.export.pd`, the sampled FMU): the same operations in the same
    order, so that the C (compiled without contraction) returns the Python law's bits.

    Attributes
    ----------
    statements : C99 statements that compute ``u`` [V] before saturation; placeholders
        ``{ref}`` (the absolute position reference), ``{pos}`` (the position reading),
        ``{speed}`` (the speed the law uses, after the filter), ``{kp}``, ``{kd}`` and
        ``{<name>}`` for each parameter of ``constants``
    temporaries : the local doubles the statements assign besides ``u``
    constants : the parameters the statements read, in the order a header lists them
    shown : the same law for a header, a line each, placeholders as in ``statements``
        (a generated header appends the saturation to the last line)
    """

    statements: tuple[str, ...]
    temporaries: tuple[str, ...] = ()
    constants: tuple[str, ...] = ()
    shown: tuple[str, ...] = ()


@dataclass(frozen=True)
class ParamRule:
    """A rule on more than one parameter, as the exported C checks it (an FMU at
    initialisation and before each step): ``lo < value < hi``, strict as the table's own
    `ParamSet.check` rules are. The table's ``check`` stays the Python statement of the
    rule; a family's rules must reject the same tables (its tests compare them).

    Attributes
    ----------
    name : the checked quantity: a parameter, or (with ``expr``) a quantity derived from them
    lo, hi : the bounds: a parameter's name, a number in the quantity's unit, or None (none)
    expr : ``P -> SX``, the derived quantity from the ``{name: SX}`` parameters; None: the
        parameter ``name`` itself
    unit : the derived quantity's unit (None: the parameter's)
    blame : the parameter a derived quantity's message names first, with its value (the
        cylinder's F_ext for its null pressures); None: none
    why : the reason, stated after the rule
    """

    name: str
    lo: str | float | None = None
    hi: str | float | None = None
    expr: Callable[[Any], Any] | None = None
    unit: str | None = None
    blame: str | None = None
    why: str = ""

    def __post_init__(self) -> None:
        if self.lo is None and self.hi is None:
            raise ValueError(f"ParamRule {self.name!r}: needs a bound (lo or hi)")
        if (self.expr is None) != (self.unit is None):
            raise ValueError(
                f"ParamRule {self.name!r}: a derived quantity (expr) states its unit, a "
                "parameter takes its table's"
            )

    def parameters(self) -> tuple[str, ...]:
        """The parameters it names (the quantity unless derived, the bounds, the blame)."""
        named = [] if self.expr is not None else [self.name]
        named += [b for b in (self.lo, self.hi, self.blame) if isinstance(b, str)]
        return tuple(named)


@dataclass(frozen=True)
class ExportText:
    """How a family's generated artefacts (C headers, FMU descriptions) speak of it.

    Attributes
    ----------
    about : the first lines of a generated controller header: the law, for which servo
    units : the units paragraph of that header (arguments and return value), for a loop
        with a speed sensor
    units_from_position : the same for a loop whose speed is the position's difference
        (no speed argument); empty: generic wording
    formula : the controller law in one line (an FMU's description)
    plant : the plant in one line (an FMU's description)
    position_noun, speed_noun : what the position and speed readings are called
    rest : the rest state in words, after "the servo starts at rest" in parentheses
        (an FMU's start-position parameter)
    model_name : the stem of an FMU's model identifier (``<model_name>_plant``); empty:
        ``ehopt_<family name>``
    state_notes : ``(state name, description)`` pairs where an FMU variable's text differs
        from the state quantity's description
    """

    about: tuple[str, ...] = ()
    units: tuple[str, ...] = ()
    units_from_position: tuple[str, ...] = ()
    formula: str = "the family's controller law"
    plant: str = ""
    position_noun: str = ""
    speed_noun: str = ""
    rest: str = "at rest"
    model_name: str = ""
    state_notes: tuple[tuple[str, str], ...] = ()


@dataclass(frozen=True)
class ModelText:
    """How a report describes a family's model and its parameter table (`ehopt.report`).

    Attributes
    ----------
    equations : the equations as implemented, one mathtext line each (``$...$``)
    caption : the equations' caption, naming the states
    notes : bullets after the equations: the conventions, what the symbols are
    params_caption : the parameter table's caption (units, what each source means)
    assumptions_title : title of the section listing the values no source fixes
    speed_sensor : what measures the speed (the sampled loop's speed converter reads it)
    """

    equations: tuple[str, ...] = ()
    caption: str = ""
    notes: tuple[str, ...] = ()
    params_caption: str = (
        "SI units; source: assumption = not given by a source, user = set for this run"
    )
    assumptions_title: str = "Assumptions"
    speed_sensor: str = "speed sensor"
