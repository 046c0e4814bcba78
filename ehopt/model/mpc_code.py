"""What the exported C NMPC (`ehopt.export.mpc`) asks of a servo family beyond its model.

The generated CasADi functions (model step, preview, linearisation, condensing,
filter) come from the family's expressions; the hand-written driver and the
documented header around them need a few things more, which a family declares as an
`MPCCode` (`ehopt.model.family.MPCSpec.code`):

- the PD fallback law as C99 statements (the family's `Family.controller` written
  out, with the constants it reads and their units), and the map of the position
  state to the load position as a C expression (rotary: ``theta / n``);
- how the header, the README and the example speak of the servo: its states, its
  sensors (in the order of `MPCSpec.sensors`, with units), what the estimator
  estimates, the references (absolute or relative, in which unit) and the example's step.

Each family declares its own, with every field: the rotary servo's
(`ehopt.model.families.rotary_code`, the words and the law its C exports have always
been generated with), the cylinder's (`ehopt.model.families.cylinder_code`).
Placeholders ``@NAME@`` of ``text`` entries are the template tokens of
``ehopt/export/c/*.in``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

__all__ = ["TEXT_KEYS", "MPCCode", "MPCDefaults", "family_code"]


@dataclass(frozen=True)
class MPCDefaults:
    """The export's NMPC settings when no study is given (``ehopt export mpc`` without
    ``--study``; `ehopt.export.mpc_settings.default_settings`), each family's own.

    Attributes
    ----------
    dt, horizon : sample time Ts [s] and horizon N [intervals]
    tightening : ``(OCPConfig field, value)`` of the measured-output NMPC's tightened bound
        (None: the rotary servo's `ehopt.mpc.measured_study.ROBUST`)
    ocp : further ``(OCPConfig field, value)`` of both NMPCs (e.g. ``terminal_scale``)
    weights : ``(Weights field, value)`` changes of the cost weights
    implementation : name of the loop in `ehopt.model.implementation` whose converters and
        noise the estimator assumes (at Ts, the compensated delay)
    estimator : ``(EstimatorConfig field, value)`` changes (its process noise per state)
    qp_violation_tol : relative primal violation accepted from the QP (`MPCConfig`)
    qp_solver : the Python twin's dense QP solver (`MPCConfig`; the C step has its own)
    fallback_kp, fallback_kd : the PD fallback's gains [1]
    study : the ``results/<study>`` folder of the family's ``mpc_compare`` study
    """

    dt: float
    horizon: int
    implementation: str
    fallback_kp: float
    fallback_kd: float
    study: str
    tightening: tuple[tuple[str, Any], ...] | None = None
    ocp: tuple[tuple[str, Any], ...] = ()
    weights: tuple[tuple[str, float], ...] = ()
    estimator: tuple[tuple[str, Any], ...] = ()
    qp_violation_tol: float = 1e-6
    qp_solver: str = "qpoases"

    def __post_init__(self) -> None:
        if not (self.dt > 0 and self.horizon >= 2):
            raise ValueError(f"MPCDefaults: dt = {self.dt} s must be > 0, horizon = "
                             f"{self.horizon} >= 2")  # fmt: skip


# the template tokens every family's ``text`` states (``@NAME@`` placeholders of the templates)
TEXT_KEYS = (
    "SERVO",
    "MODEL",
    "UNITS_NOTE",
    "REFERENCES_NOTE",
    "STEP_ARGS_NOTE",
    "MEASURED_NOTE",
    "ESTIMATE_DECL",
    "C_DRIVER_NOTE",
    "C_START_NOTE",
    "DEVIATION_NOUN",
    "EXAMPLE_NOTE",
    "EXAMPLE_REF_NOTE",
    "EXAMPLE_Y_NOTE",
    "EXAMPLE_COLUMNS",
    "EXAMPLE_FINAL",
)


@dataclass(frozen=True)
class MPCCode:
    """What the C NMPC export needs of a family (see the module docstring).

    Attributes
    ----------
    text : ``(token, text)`` for every key of `TEXT_KEYS`: comment paragraphs (already
        laid out as comment lines), names and notes of the templates
    fallback : C99 statements computing ``const double u`` [V] before saturation from the
        state ``x[]`` [SI] and the absolute position reference ``ref0``, with the macros
        ``EHOPT_MPC_KP``, ``EHOPT_MPC_KD`` and those of ``constants``
    fallback_doc : the config header's comment on the fallback law
    constants : ``(macro, parameter, comment)`` written as ``EHOPT_MPC_<macro>``: the fallback
        law's constants, in the config header's order
    position_constants : the same for the constants of ``to_load`` (after the input bound)
    to_load : C format of the load position from the position state's value ``{}`` [SI]
    from_load : the inverse, from a load position ``{}``
    state_doc : the states with units, as the scale comment lists them
    state_list : the state names, as the notes list them
    sensors : ``(description with unit, short name, unit)`` of each sensor, in the order
        of `MPCSpec.sensors` (the measurement vector ``y``)
    sensors_remark : appended to the header's "Sensors:" line of a measured-output export
    sensors_words : the sensors in a few words (the notes)
    estimates : what the estimator estimates besides the measured states (the header)
    sensor_note : a sentence on sensors the C step does not read ("" if none)
    position_symbol, speed_symbol, position_unit : the load position's and speed's
        symbols and the position's unit in the notes
    nominal : what ``ehopt_mpc_step``'s nominal model assumes of the estimated parameter
    deviation_words : the estimated deviation in a few words (README)
    example_step : the example's step [load position unit], relative to the reference origin
    example_words : the example's step in words (README)
    clip_doc : the config header's comment on the clip range of ``1 + d``
    readme_servo, readme_y : the README's servo and its measurement vector in words
    filter_restart : the C step restarts a diverged filter (a non-finite estimate) from
        the measurement, as `ehopt.mpc.measured.MeasuredNMPC` does (False: the rotary
        servo's C step, as its exports have been generated, has no such branch)
    defaults : the export's settings without a study (`MPCDefaults`)
    """

    text: tuple[tuple[str, str], ...]
    fallback: tuple[str, ...]
    fallback_doc: str
    constants: tuple[tuple[str, str, str], ...]
    position_constants: tuple[tuple[str, str, str], ...]
    to_load: str
    from_load: str
    state_doc: str
    state_list: str
    sensors: tuple[tuple[str, str, str], ...]
    sensors_remark: str
    sensors_words: str
    estimates: str
    sensor_note: str
    position_symbol: str
    speed_symbol: str
    position_unit: str
    nominal: str
    deviation_words: str
    example_step: float
    example_words: str
    clip_doc: str
    readme_servo: str
    readme_y: str
    filter_restart: bool
    defaults: MPCDefaults

    def __post_init__(self) -> None:
        keys = [key for key, _ in self.text]
        missing = [key for key in TEXT_KEYS if key not in keys]
        if missing or len(set(keys)) != len(keys):
            raise ValueError(
                f"MPCCode.text: needs each of {', '.join(TEXT_KEYS)} once (missing: "
                f"{', '.join(missing) or 'none'})"
            )
        for name in ("to_load", "from_load"):
            if getattr(self, name).count("{}") != 1:
                raise ValueError(f"MPCCode.{name} = {getattr(self, name)!r}: one '{{}}' needed")
        if not self.fallback or not any("const double u =" in s for s in self.fallback):
            raise ValueError("MPCCode.fallback: the statements must define 'const double u'")

    def words(self) -> dict[str, str]:
        """``text`` as a dict (token -> text)."""
        return dict(self.text)


def family_code(family) -> MPCCode:
    """The `MPCCode` a family (`ehopt.model.family.Family`) declares in ``family.mpc.code``;
    ValueError naming the field when it declares no NMPC or no code."""
    spec = family.mpc
    if spec is None:
        raise ValueError(f"the {family.name} family declares no MPCSpec (Family.mpc): no NMPC")
    if spec.code is None:
        raise ValueError(
            f"the {family.name} family declares no MPCCode (MPCSpec.code): no C export of its "
            "NMPC and no default NMPC settings"
        )
    return spec.code
