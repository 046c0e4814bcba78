"""The servo-family interface: what every stage of the pipeline asks of a servo.

A family is data plus CasADi expressions, not a subclass tree (the shape of
acados' ``AcadosModel`` and PyBaMM's model dictionaries): its states with units
and solver scales, its parameter table (a `ParamSet` subclass), the smooth and
the exact right-hand sides, its friction element (which state slides, the
driving force or torque as an affine form of the states, the Coulomb level) from
which the exact simulator's stick/slip logic works, its load position and speed
outputs with the transducer gains, the paper's controller law in its own units,
the rest state at a position, and the limits a design must respect.

Simulation, linearisation, tuning and reports read these fields instead of a
servo's own names; what a stage needs of a family beyond its physics (the NMPC's
spec, the design page's overrides, the exported C's law and words, the reports'
model text) is declared in `ehopt.model.family_stages`. A user's family is the same
object built in their own file (`studies/custom_servo.py`); ``load_preset(path,
family=...)`` or the preset's ``family`` key picks it.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any, Protocol

import casadi as ca
import numpy as np

from ehopt.model.family_identification import IdentificationSpec
from ehopt.model.family_stages import (
    CLaw,
    ExportText,
    ModelText,
    MPCSpec,
    PageOverride,
    ParamRule,
    default_page_overrides,
)
from ehopt.model.paramset import ParamSet

__all__ = [
    "EXACT_INTEGRATORS",
    "CLaw",
    "ExportText",
    "Family",
    "FamilyModel",
    "FrictionElement",
    "IdentificationSpec",
    "Limits",
    "ModelText",
    "MPCSpec",
    "OperatingPointSpec",
    "Output",
    "PageOverride",
    "ParamRule",
    "Quantity",
    "Smoothing",
    "default_page_overrides",
    "state_output",
]

EXACT_INTEGRATORS = ("cvodes", "dopri5")  # see `Family.exact_integrator`


@dataclass(frozen=True)
class Smoothing:
    """Widths of the smooth nonlinearities (units of each argument).

    Attributes
    ----------
    voltage : V, for the saturation and deadband corners
    flow : m^3/s (rotary: the flow-direction sign) or 1 (cylinder: the spool-position sign)
    pressure_ratio : 1, for the signed square roots of pressure drops over the supply pressure
    speed : unit of the family's sliding speed (rad/s, m/s), for the Coulomb friction sign
    """

    voltage: float = 1e-3
    flow: float = 1e-7
    pressure_ratio: float = 1e-3
    speed: float = 0.1

    def __post_init__(self) -> None:
        for name, value in vars(self).items():
            if not (np.isfinite(value) and value > 0):
                raise ValueError(f"Smoothing.{name} = {value} must be a positive finite width")

    def scaled(self, factor: float) -> Smoothing:
        """All widths multiplied by ``factor`` (continuation: shrink towards exact)."""
        return Smoothing(*(factor * v for v in vars(self).values()))


@dataclass(frozen=True)
class Quantity:
    """A named physical quantity: a state or an output.

    Attributes
    ----------
    name : identifier used in CSV columns, JSON and FMUs
    unit : SI unit
    scale : nominal magnitude [unit]; solvers work on value / scale
    description : one line for tables and reports
    display_unit, display_factor : how reports and the page show it (value * factor)
    symbol : how figures label it (empty: ``name``)
    """

    name: str
    unit: str
    scale: float = 1.0
    description: str = ""
    display_unit: str = ""
    display_factor: float = 1.0
    symbol: str = ""

    @property
    def shown_unit(self) -> str:
        return self.display_unit or self.unit


@dataclass(frozen=True)
class Output:
    """A measured output: its quantity and the parameter of its transducer gain [V per unit]."""

    quantity: Quantity
    gain: str


@dataclass(frozen=True)
class FrictionElement:
    """Coulomb friction with stiction at one sliding contact, as the exact simulator needs it.

    The driving force or torque is affine in the states:
    ``drive(x) = sum(sign * p[name] * x[i] for i, name, sign in drive_terms)
    + sum(sign * p[name] for name, sign in drive_offset)``. Stuck, the contact breaks
    away when ``|drive| > p[coulomb]``; slipping with sign s, it sticks when ``s*speed``
    turns negative and ``|drive| <= p[coulomb]``.

    Attributes
    ----------
    speed_state, position_state : state indices of the sliding speed and its position
        (both held while stuck)
    drive_terms : ``(state index, parameter name, sign)`` of the drive
    drive_offset : ``(parameter name, sign)`` constant part of the drive
    coulomb : parameter name of the Coulomb level (stiction at the same level)
    kind, unit : "torque" [N m] or "force" [N], for messages and reports
    """

    speed_state: int
    position_state: int
    drive_terms: tuple[tuple[int, str, float], ...]
    coulomb: str
    kind: str
    unit: str
    drive_offset: tuple[tuple[str, float], ...] = ()

    def coefficients(self, params: ParamSet) -> tuple[tuple[tuple[int, float], ...], float | None]:
        """``((state index, coefficient), ...), offset`` of the drive for ``params`` (SI)."""
        terms = tuple((i, sign * getattr(params, name)) for i, name, sign in self.drive_terms)
        if not self.drive_offset:
            return terms, None
        return terms, float(sum(sign * getattr(params, n) for n, sign in self.drive_offset))

    def drive(self, x: np.ndarray, params: ParamSet, scale: np.ndarray | None = None):
        """Driving force/torque at states ``x`` (..., n) [SI]; ``scale``: x is scaled by it."""
        terms, offset = self.coefficients(params)
        total = None
        for i, c in terms:
            term = (c if scale is None else c * scale[i]) * x[..., i]
            total = term if total is None else total + term
        return total if offset is None else total + offset

    def drive_expr(self, x, value_of: Callable[[str], Any]):
        """The drive as a CasADi expression of states ``x``; ``value_of(name)`` gives each
        parameter's symbol (a term of sign +1 is the plain product, as the rotary servo's
        ``Vm*p_load`` has always been written)."""
        total = None
        for i, name, sign in self.drive_terms:
            c = value_of(name) if sign == 1.0 else sign * value_of(name)
            total = c * x[i] if total is None else total + c * x[i]
        for name, sign in self.drive_offset:
            total = total + (value_of(name) if sign == 1.0 else sign * value_of(name))
        return total

    def level(self, params: ParamSet) -> float:
        """Coulomb (and stiction) level [N or N m]."""
        return float(getattr(params, self.coulomb))


def state_output(index: int) -> Callable[[Any, Any], Any]:
    """``f(x, P) -> x[index]`` for `Family.position_of` / `speed_of`: numpy states (..., n)
    with a `ParamSet`, or an SX state vector with a ``{name: SX}`` mapping."""

    def output(x, P):
        if isinstance(P, Mapping):
            return x[index]
        return np.asarray(x)[..., index]

    return output


@dataclass(frozen=True)
class Limits:
    """What a design must respect.

    Attributes
    ----------
    position : (low, high) absolute load-position range [position unit], None: unbounded
    pressure : (low, high) pressure range [Pa] of the pressure states, None: not checked
    pressure_states : indices of the states that are pressures
    """

    position: tuple[float, float] | None = None
    pressure: tuple[float, float] | None = None
    pressure_states: tuple[int, ...] = ()


@dataclass(frozen=True)
class OperatingPointSpec:
    """A named operating point of a family: at rest (``u = 0``) or slewing at drive ``u``.

    Attributes
    ----------
    description : one line
    position : load position [the family's position unit] where it is taken
    u : valve drive [V]; 0 is at rest in the family's rest state
    direction : sign of the motion the drive ``u`` gives (+1, -1; ignored at rest)
    """

    description: str
    position: float
    u: float = 0.0
    direction: int = 1


class FamilyModel(Protocol):
    """The symbolic model a family builds (a frozen container of CasADi symbols).

    ``x`` (n,), ``u`` (1,) amplifier voltage before saturation [V], ``mode`` (1,) friction
    mode -1/0/+1 (exact model only), ``p`` the parameter vector in the table's order,
    ``xdot`` (n,) [SI], ``disturbance`` an extra input set to 0 in closed loop (or None).
    """

    x: ca.SX
    u: ca.SX
    mode: ca.SX
    p: ca.SX
    xdot: ca.SX
    smoothing: Smoothing | None

    @property
    def state_names(self) -> tuple[str, ...]: ...

    @property
    def state_units(self) -> tuple[str, ...]: ...

    @property
    def state_scale(self) -> np.ndarray: ...

    @property
    def disturbance(self) -> ca.SX | None: ...


@dataclass(frozen=True)
class Family:
    """A servo family: everything the pipeline asks of a servo (see the module docstring).

    Attributes
    ----------
    name : identifier (``rotary``, ``cylinder``), as a preset's ``family`` key names it
    title : one line for reports
    params_type : its `ParamSet` subclass (linked back: ``params_type.family is self``)
    states : the state quantities, in vector order (the exact and smooth models' ``x``)
    position, speed : the measured load position and speed (quantity, transducer gain)
    friction : the stick/slip element of the exact model
    build : ``build(smoothing, form) -> FamilyModel``; smoothing None: the exact model
        with friction modes; ``form`` one of ``forms`` (state forms of the same physics)
    position_of, speed_of : ``f(x, params) -> value`` on states (..., n) for numpy
        arrays with a `ParamSet`, or on SX with a ``{name: SX}`` mapping
    controller : ``u(x, r, kp, kd, P)`` [V] before saturation, the paper's law in the
        family's units, with ``r`` the absolute position reference
    reference_origin : ``P -> position`` of reference 0 (references are relative to it);
        ``P`` a `ParamSet` (a number) or a ``{name: SX}`` mapping (an expression)
    rest_state : ``(params, position) -> x`` (n,), the servo at rest at that position
    limits : ``params -> Limits``
    default_smoothing : widths of the smooth twin, in the family's units
    saturation : parameter name of the amplifier saturation [V]
    deadband : parameter name of the valve deadband half-width [V] (None: no deadband)
    forms : names of the state forms ``build`` accepts; the first is the default
    form_states : ``(form, x, params) -> x`` the states (N, n) of another of ``forms`` as
        the first form's (NaN where they cannot be recovered), what a simulation record
        of that form writes; None: no other form has a record
    derived : ``params -> {name: (value, unit, description)}``, figures derived from the
        table that ``ehopt params`` shows
    operating_points : ``params -> {name: OperatingPointSpec}``, where linear analysis
        may be asked for (the first is the default)
    rest_frequency : ``(params, position) -> omega_h`` [rad/s], the family's closed form
        of its hydraulic natural frequency at rest (None: none stated)
    sampled_law : ``(params, kp, kd, r, y, v) -> u`` [V] before saturation: the law a
        sampled controller computes from the position reading ``y`` and speed ``v``
        (the operations in the order the exported C performs them); None: the symbolic
        ``controller`` evaluated on ``x = (y, v)``
    stall_voltage : ``params -> |u|`` [V], the largest amplifier output at which the
        servo, at rest, stays stuck for good against its Coulomb friction (the final
        error of a P/PD loop is then at most ``stall_voltage / (|Ka| Kp Ks)``); None:
        no bound stated (taken as 0)
    moving_part : what moves against the friction, in words ("motor", "piston")
    slew_speed : ``(params, direction) -> speed`` [position unit/s], an upper bound of the
        load speed at full drive in direction +1 / -1 with no load to help it (what a
        study checks its horizons against: a 10-90 % rise takes at least
        ``0.8 |A| / slew_speed``); None: none stated
    exact_integrator : what integrates the exact closed loop (`ehopt.sim.closed_loop`):
        ``"cvodes"`` (default: the event-driven CVODES paths of `ehopt.sim.hybrid`) or
        ``"dopri5"`` (`ehopt.sim.compiled_hybrid`: the whole event-driven run in compiled
        C, explicit Dormand-Prince 5(4), for a model that is not stiff at its operating
        points; CVODES without a C compiler, or if the run stops)
    fixed_step : ``(s, u, P, h, trapezoidal) -> s_next``, the family's own fixed-step
        scheme of its exact plant for the batch simulators (`ehopt.sim.batch`): ``s`` the
        states with time appended (SX, n + 1), ``u`` the held amplifier voltage [V], ``P``
        the ``{name: SX}`` parameters, ``h`` the step [s], ``trapezoidal`` the position by
        the trapezoidal rule (the sampled batch asks for it); None: the batch simulators'
        generic scheme from ``build`` and ``friction`` (`ehopt.sim.batch.generic_step_expr`)
    rest_state_expr : ``(P, position) -> x`` (SX, n), `rest_state` as a CasADi expression
        of the ``{name: SX}`` parameters and an SX position (an FMU starts at rest under
        its tunable parameters); None: no FMU of the family
    c_law : the sampled law as C99 (`CLaw`; `ehopt.export.pd`, sampled FMUs); None: no
        C controller of the family
    param_rules : the table's cross-field rules as the FMU's C checks them (`ParamRule`),
        beside the deadband-below-saturation rule every FMU checks; () none
    export_text : how generated artefacts speak of the family (`ExportText`); None:
        generic wording from ``title`` and the quantities' descriptions
    model_text : how reports describe its equations and parameters (`ModelText`); None:
        its states from the quantities (`report_text`)
    time_optimal : the family's own time-optimal solvers ``(rise, arrival)``, each a
        callable or a ``"module:function"`` path, called as ``f(params, amplitude, *,
        quick, raise_on_failure)`` by `ehopt.limit.dispatch`; None: the generic family
        OCP of `ehopt.limit.family_limit`
    linear_study : the family's own linearisation study for ``ehopt linearize`` (a callable
        or a ``"module:function"`` path, called as ``f(params, spec, kp, kd, *, quick, sweep,
        amplitudes, frequencies, scaling)`` with ``spec`` a point of
        `ehopt.linear.rotary.operating_points` written as conditions); None: the generic study of
        the family's named ``operating_points`` (`ehopt.linear.family_study`)
    page_overrides : the parameters the design page offers to override (`PageOverride`);
        None: `default_page_overrides` of the table
    page_states : indices of the states the design page plots beside the position, in
        their display units (the cylinder's chamber pressures); () none
    page_amplitude : (least, largest) ``|step|`` the design page accepts [position unit];
        a step must also stay inside ``limits(params).position``
    mpc : what the NMPC asks of the family (`MPCSpec`); None: no NMPC for it
    identification : what closed-loop identification needs (`IdentificationSpec`: the
        measured channels it fits, the constants it refuses, its smoothing, bounds)
    """

    name: str
    title: str
    params_type: type[ParamSet]
    states: tuple[Quantity, ...]
    position: Output
    speed: Output
    friction: FrictionElement
    build: Callable[[Smoothing | None, str], Any]
    position_of: Callable[[Any, Any], Any]
    speed_of: Callable[[Any, Any], Any]
    controller: Callable[..., ca.SX]
    reference_origin: Callable[[Any], Any]
    rest_state: Callable[[ParamSet, float], np.ndarray]
    limits: Callable[[ParamSet], Limits]
    default_smoothing: Smoothing = field(default_factory=Smoothing)
    saturation: str = "u_max"
    deadband: str | None = "beta"
    forms: tuple[str, ...] = ("default",)
    form_states: Callable[[str, np.ndarray, ParamSet], np.ndarray] | None = None
    derived: Callable[[ParamSet], dict[str, tuple[float, str, str]]] = lambda params: {}
    operating_points: Callable[[ParamSet], dict[str, OperatingPointSpec]] = lambda params: {}
    rest_frequency: Callable[[ParamSet, float], float] | None = None
    sampled_law: Callable[..., float] | None = None
    stall_voltage: Callable[[ParamSet], float] | None = None
    slew_speed: Callable[[ParamSet, int], float] | None = None
    moving_part: str = "load"
    exact_integrator: str = "cvodes"
    fixed_step: Callable[..., Any] | None = None
    rest_state_expr: Callable[[Mapping[str, Any], Any], Any] | None = None
    c_law: CLaw | None = None
    param_rules: tuple[ParamRule, ...] = ()
    export_text: ExportText | None = None
    model_text: ModelText | None = None

    time_optimal: tuple[Any, Any] | None = None
    linear_study: Any | None = None
    page_overrides: tuple[PageOverride, ...] | None = None
    page_states: tuple[int, ...] = ()
    page_amplitude: tuple[float, float] = (0.01, 3.0)

    def overrides(self) -> tuple[PageOverride, ...]:
        """The design page's parameter overrides (`page_overrides` or the default)."""
        if self.page_overrides is None:
            return default_page_overrides(self.params_type)
        return self.page_overrides

    identification: IdentificationSpec = field(default_factory=IdentificationSpec)

    mpc: MPCSpec | None = None

    def rise_time_bound(self, params: ParamSet, amplitude: float) -> float:
        """Lower bound [s] of any 10-90 % rise time of a step ``amplitude`` (0: none stated)."""
        if self.slew_speed is None:
            return 0.0
        return 0.8 * abs(amplitude) / self.slew_speed(params, 1 if amplitude > 0 else -1)

    def __post_init__(self) -> None:
        if self.exact_integrator not in EXACT_INTEGRATORS:
            raise ValueError(
                f"exact_integrator = {self.exact_integrator!r}: one of {EXACT_INTEGRATORS}"
            )
        self._check_page()
        for rule in self.param_rules:
            for name in rule.parameters():
                if name not in self.params_type.names():
                    raise ValueError(f"param_rules: {name!r} ({rule.name} rule) is not a "
                                     f"parameter of {self.params_type.__name__}")  # fmt: skip
        linked = self.params_type.__dict__.get("family")
        if linked is not None and linked.name != self.name:
            raise ValueError(
                f"{self.params_type.__name__} already belongs to family {linked.name!r}"
            )
        self.params_type.family = self  # a table belongs to its one family

    def _check_page(self) -> None:
        """The design page's fields name states and parameters the family has."""
        for i in self.page_states:
            if not (isinstance(i, int) and 0 <= i < len(self.states)):
                raise ValueError(f"page_states: {i!r} is no state index of {self.name!r} "
                                 f"(0..{len(self.states) - 1})")  # fmt: skip
        least, largest = self.page_amplitude
        if not 0 < least < largest:
            raise ValueError(f"page_amplitude = {self.page_amplitude!r}: needs 0 < least < largest")
        names = self.params_type.names()
        for ov in self.page_overrides or ():
            if ov.name not in names:
                raise ValueError(f"page_overrides: {ov.name!r} is not a parameter of "
                                 f"{self.params_type.__name__}")  # fmt: skip
            if ov.bounds is None and ov.name not in self.params_type.PHYSICAL_BOUNDS:
                raise ValueError(f"page_overrides: {ov.name!r} has no bounds and "
                                 f"{self.params_type.__name__} states no physical bounds "
                                 "for it")  # fmt: skip

    def model(self, smoothing: Smoothing | None = None, form: str | None = None):
        """The symbolic model (`FamilyModel`) in ``form`` (default: the first of ``forms``)."""
        form = self.forms[0] if form is None else form
        if form not in self.forms:
            raise ValueError(f"form = {form!r}: the {self.name} family has forms {self.forms}")
        return self.build(smoothing, form)

    @property
    def n_states(self) -> int:
        return len(self.states)

    @property
    def state_names(self) -> tuple[str, ...]:
        return tuple(q.name for q in self.states)

    @property
    def state_units(self) -> tuple[str, ...]:
        return tuple(q.unit for q in self.states)

    @property
    def state_scale(self) -> np.ndarray:
        return np.array([q.scale for q in self.states], dtype=float)

    def symbols(self, p: ca.SX) -> Mapping[str, ca.SX]:
        """Name each entry of the parameter vector ``p`` (the table's order)."""
        return {name: p[i] for i, name in enumerate(self.params_type.names())}

    def csv_columns(self) -> tuple[tuple[str, str], ...]:
        """``(name, unit)`` of a simulation record: t, ref, position, the other states, u."""
        pos = self.position.quantity
        rest = [(q.name, q.unit) for i, q in enumerate(self.states) if i != self._position_index]
        return (("t", "s"), ("ref", pos.unit), (pos.name, pos.unit), *rest, ("u", "V"))

    def wording(self) -> ExportText:
        """`export_text`, or generic wording from the title and the quantities."""
        if self.export_text is not None:
            return self.export_text
        return ExportText(
            about=(f"ehopt_pd: the PD law of the {self.title}.",),
            plant=self.title,
            position_noun=self.position.quantity.description or self.position.quantity.name,
            speed_noun=self.speed.quantity.description or self.speed.quantity.name,
        )

    def report_text(self) -> ModelText:
        """`model_text`, or the states from the quantities when the family states none."""
        if self.model_text is not None:
            return self.model_text
        states = ", ".join(q.name for q in self.states)
        return ModelText(
            caption=f"{self.title}, states [{states}]",
            notes=tuple(f"{q.name} [{q.unit}]: {q.description or q.name}" for q in self.states)
            + ("Friction with stiction is simulated exactly by stick/slip events.",),
        )

    @property
    def _position_index(self) -> int:
        return self.friction.position_state
