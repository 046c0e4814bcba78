"""Which NMPC a C export holds, and its settings: from a saved ``mpc_compare`` study or defaults.

Method: an export holds one of two NMPCs (`NMPC_KINDS`), both the real-time
iteration of `ehopt.mpc.controller.NMPC` on the same model:

- ``"measured"`` (the measured-output NMPC, the default of ``ehopt export mpc``):
  the NMPC a user runs on the rig's sensors. The OCP's no-overshoot rows are
  tightened for model mismatch and noise (`ehopt.mpc.measured_study.ROBUST`, or
  the study's ``measured.tightening``), an extended Kalman filter
  (`ehopt.mpc.estimator`) estimates the state and the leakage deviation from
  the load angle and the motor speed (the study's ``measured.estimator``, or
  `default_estimator`: the deployable loop's noise and converters at Ts), and
  one sample of computation delay is compensated (the study's
  ``measured.delay_samples``, else 1). Its folder holds ``ehopt_mpc_step_measured``
  and, with the same settings, the full-state ``ehopt_mpc_step``.
- ``"full-state"``: the study's ideal NMPC (nominal bound, the state measured
  without noise, no delay unless asked); its folder holds ``ehopt_mpc_step``
  only (no estimator: its bound is not made for noisy, estimated states).

`study_settings` reads them from a study's ``summary.json`` (`config_from_study`,
`measured_from_study`), `default_settings` forms them from model parameters;
both take the same overrides and raise ValueError naming the key or field.

Any servo family with an NMPC (`ehopt.model.family.MPCSpec`): a summary's
parameters name its family (`study_family`), and the defaults without a study are
the family's `ehopt.model.mpc_code.MPCDefaults` (the rotary servo's: 2 ms, N = 20,
`ROBUST`, the deployable loop's sensors; the cylinder's: its own).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from ehopt.model import implementation as implementations
from ehopt.model.family import Family, Smoothing
from ehopt.model.mpc_code import MPCDefaults, family_code
from ehopt.model.paramset import ParamSet as Params
from ehopt.model.presets import DEFAULT_FAMILY, FAMILIES, family_of
from ehopt.mpc.config import OCPConfig, Weights
from ehopt.mpc.controller import MPCConfig
from ehopt.mpc.estimator import EstimatorConfig
from ehopt.mpc.measured import estimator_config, rig_implementation
from ehopt.mpc.measured_study import ROBUST

__all__ = [
    "DEFAULT_DELAY_SAMPLES",
    "NMPC_KINDS",
    "ExportSettings",
    "config_from_study",
    "default_estimator",
    "default_settings",
    "measured_from_study",
    "nmpc_name",
    "study_family",
    "study_settings",
]

NMPC_KINDS = ("measured", "full-state")
DEFAULT_DELAY_SAMPLES = {"measured": 1, "full-state": 0}


@dataclass(frozen=True)
class ExportSettings:
    """Everything an export of the NMPC is generated from.

    Attributes
    ----------
    params : model parameters of the prediction model (and the PD fallback)
    config : NMPC options: OCP (horizon, Ts [s], bound), PD fallback gains [1],
        compensated delay [samples]
    estimator : the EKF of ``ehopt_mpc_step_measured`` (measured-output NMPC); None for
        the full-state NMPC (no estimator, no measured step in the folder)
    source : where the settings come from (one line, for the header and the CLI)
    """

    params: Params
    config: MPCConfig
    estimator: EstimatorConfig | None
    source: str

    @property
    def nmpc(self) -> str:
        """``"measured-output"`` or ``"full-state"`` (the header's words)."""
        return nmpc_name(self.estimator)


def nmpc_name(estimator: EstimatorConfig | None) -> str:
    """``"measured-output"`` with an estimator, else ``"full-state"`` (a folder's NMPC)."""
    return "full-state" if estimator is None else "measured-output"


def _defaults(params: Params | None) -> MPCDefaults:
    """The family's `MPCDefaults` (``params`` None: the default family's, the rotary servo)."""
    family = FAMILIES[DEFAULT_FAMILY] if params is None else family_of(params)
    return family_code(family).defaults


def default_estimator(config: MPCConfig, params: Params | None = None) -> EstimatorConfig:
    """The EKF of the defaults: the family's deployable loop's sensors (noise, converters)
    at Ts (`MPCDefaults.implementation`, ``estimator``); ``params`` None: the rotary servo's."""
    d = _defaults(params)
    imp = getattr(implementations, d.implementation, None)
    if not isinstance(imp, implementations.Implementation):
        raise ValueError(
            f"MPCDefaults.implementation = {d.implementation!r}: no such loop in "
            "ehopt.model.implementation"
        )
    rig = rig_implementation(imp, config.ocp.dt, config.delay_samples)
    return estimator_config(rig, params, **dict(d.estimator))


def study_family(summary: dict) -> Family:
    """The servo family of a saved summary: the one whose parameter table its ``params``
    fill (ValueError naming ``params`` otherwise)."""
    values = summary.get("params")
    if isinstance(values, dict):
        for family in FAMILIES.values():
            if set(values) == set(family.params_type.names()):
                return family
    names = "; ".join(f"{f.name}: {', '.join(f.params_type.names())}" for f in FAMILIES.values())
    raise ValueError(f"params: expected every parameter of one servo family ({names})")


def _check_kind(nmpc: str) -> None:
    if nmpc not in NMPC_KINDS:
        raise ValueError(f"nmpc = {nmpc!r} must be one of {', '.join(NMPC_KINDS)}")


def _finish(
    params: Params,
    ocp: OCPConfig,
    nmpc: str,
    *,
    tightening: dict,
    estimator: EstimatorConfig | None,
    delay: int,
    kp: float,
    kd: float,
    source: str,
    qp: dict | None = None,
) -> ExportSettings:
    if nmpc == "measured":
        ocp = dataclasses.replace(ocp, **tightening)
    config = MPCConfig(ocp=ocp, fallback_kp=kp, fallback_kd=kd, delay_samples=delay, **(qp or {}))
    if nmpc == "measured" and estimator is None:
        estimator = default_estimator(config, params)
    return ExportSettings(params, config, estimator if nmpc == "measured" else None, source)


def default_settings(
    params: Params,
    nmpc: str = "measured",
    *,
    dt: float | None = None,
    horizon: int | None = None,
    delay_samples: int | None = None,
    kp: float | None = None,
    kd: float | None = None,
) -> ExportSettings:
    """The NMPC ``nmpc`` of the default configuration for ``params``.

    The family's `MPCDefaults` (rotary: Ts ``dt`` 2 ms, ``horizon`` 20 intervals, the PD
    fallback's ``kp``, ``kd`` 3, the tightening `ROBUST`), the compensated delay
    [samples] (default `DEFAULT_DELAY_SAMPLES`); the measured-output NMPC adds its
    tightening and `default_estimator`. Raises ValueError naming the field (e.g. a delay
    not below the horizon).
    """
    _check_kind(nmpc)
    d = _defaults(params)
    try:
        ocp = OCPConfig(
            dt=d.dt if dt is None else dt,
            horizon=d.horizon if horizon is None else horizon,
            smoothing=family_of(params).default_smoothing,
            **({"weights": Weights(**dict(d.weights))} if d.weights else {}),
            **dict(d.ocp),
        )
    except TypeError as err:
        raise ValueError(f"MPCDefaults.ocp/weights: {err}") from None
    rotary = d.tightening is None
    what = (
        (
            "tightened bound ehopt.mpc.measured_study.ROBUST, the deployable loop's sensors"
            if rotary
            else f"the {family_of(params).name} family's tightened bound (MPCDefaults), "
            f"the sensors of {d.implementation}"
        )
        if nmpc == "measured"
        else "nominal bound"
    )
    return _finish(
        params,
        ocp,
        nmpc,
        tightening=ROBUST if rotary else dict(d.tightening),
        estimator=None,
        delay=DEFAULT_DELAY_SAMPLES[nmpc] if delay_samples is None else delay_samples,
        kp=d.fallback_kp if kp is None else kp,
        kd=d.fallback_kd if kd is None else kd,
        source=f"ehopt's default configuration ({what}; no study)",
        qp={"qp_violation_tol": d.qp_violation_tol, "qp_solver": d.qp_solver},
    )


def study_settings(
    summary: dict,
    nmpc: str = "measured",
    *,
    label: str = "the study",
    dt: float | None = None,
    horizon: int | None = None,
    delay_samples: int | None = None,
    kp: float | None = None,
    kd: float | None = None,
) -> ExportSettings:
    """The NMPC ``nmpc`` of a saved ``mpc_compare`` summary (``label``: its folder, for
    the source line); the overrides as `default_settings` (defaults: the study's).

    The measured-output NMPC takes the study's ``measured`` block (its tightening,
    estimator and delay); the full-state one its ``mpc_config`` with delay 0. Raises
    ValueError naming the summary key.
    """
    _check_kind(nmpc)
    if isinstance(summary.get("study"), dict):  # a family study (ehopt.mpc.family_study)
        return _family_study_settings(summary, nmpc, label, dt, horizon, delay_samples, kp, kd)
    params, ocp, kp0, kd0 = config_from_study(summary, dt=dt, horizon=horizon)
    tightening, estimator, delay = {}, None, DEFAULT_DELAY_SAMPLES[nmpc]
    if nmpc == "measured":
        tightening, estimator, delay = measured_from_study(summary)
        source = f"the measured-output NMPC of {label} (summary.json: mpc_config, measured)"
    else:
        source = f"the full-state NMPC of {label} (summary.json: mpc_config)"
    return _finish(
        params,
        ocp,
        nmpc,
        tightening=tightening,
        estimator=estimator,
        delay=delay if delay_samples is None else delay_samples,
        kp=kp0 if kp is None else kp,
        kd=kd0 if kd is None else kd,
        source=source,
    )


def _saved_ocp(cfg: dict, dt: float | None, horizon: int | None, **fields) -> OCPConfig:
    """The `OCPConfig` a study saved as ``cfg`` (its ``mpc_config`` or ``measured.config``).

    ``dt`` [s] and ``horizon`` override the study's; the integrator substeps and the lead
    time then follow their defaults for the new sample time. Keys a study of an earlier
    version (or of another family) did not save take the `OCPConfig` defaults; ``fields``
    are further `OCPConfig` fields the caller reads itself. Raises KeyError for a missing
    required key, TypeError or ValueError for a bad value (the callers name the summary).
    """
    same_dt = dt is None or dt == cfg["dt_s"]
    terminal = cfg.get("terminal_scale")
    return OCPConfig(
        dt=float(cfg["dt_s"]) if dt is None else dt,
        horizon=int(cfg["horizon"]) if horizon is None else horizon,
        integrator=cfg["integrator"],
        substeps=int(cfg["substeps"]) if same_dt else None,
        smoothing=Smoothing(**cfg["smoothing"]),
        weights=Weights(**cfg["weights"]),
        tail_time=float(cfg["tail_time_s"]),
        tail_steps=int(cfg["tail_steps"]),
        tail_model=tuple((str(n), float(f)) for n, f in cfg.get("tail_model", ())),
        lead_time=float(cfg["lead_time_s"]) if same_dt else None,
        tail_lead_time=float(cfg.get("tail_lead_time_s", 0.0)),
        backoff_rad=float(cfg.get("backoff_rad", 0.0)),
        terminal_scale=None if terminal is None else float(terminal),
        bound_unit=float(cfg.get("bound_unit", 1.0)),
        **fields,
    )


def _family_study_settings(summary, nmpc, label, dt, horizon, delay, kp, kd) -> ExportSettings:
    """`study_settings` of a family study's summary (`ehopt.mpc.family_study`: ``family``,
    ``params``, ``mpc_config``, ``measured.config``, ``measured.estimator``)."""
    name = summary.get("family")
    if name not in FAMILIES:
        raise ValueError(f"family = {name!r}: one of {', '.join(FAMILIES)}")
    family = FAMILIES[name]
    study = str(summary["study"].get("name", ""))
    if not study.startswith("mpc_compare"):
        raise ValueError(f"study.name = {study!r}: expected an mpc_compare study")
    key = "params"
    try:
        params = family.params_type(**summary["params"])
        key = "mpc_config" if nmpc == "full-state" else "measured"
        cfg = summary[key] if nmpc == "full-state" else summary[key]["config"]
        ocp = _saved_ocp(cfg, dt, horizon)
        config = MPCConfig(
            ocp=ocp,
            qp_solver=str(cfg.get("qp_solver", "qpoases")),
            qp_violation_tol=float(cfg.get("qp_violation_tol", 1e-6)),
            fallback_kp=float(cfg["fallback_kp"]) if kp is None else kp,
            fallback_kd=float(cfg["fallback_kd"]) if kd is None else kd,
            delay_samples=int(cfg["delay_samples"]) if delay is None else delay,
        )
        estimator = None
        if nmpc == "measured":
            e = summary["measured"]["estimator"]
            out = tuple(float(v) for v in e["output_sigma"])
            estimator = EstimatorConfig(
                position_sigma_rad=out[0],
                output_sigma=out,
                process_sigma=tuple(float(v) for v in e["process_sigma"]),
                initial_sigma=tuple(float(v) for v in e["initial_sigma"]),
                leak_range=tuple(float(v) for v in e["leak_range"]),
            )
    except KeyError as err:
        raise ValueError(f"summary.json has no {err.args[0]!r} ({key})") from None
    except (TypeError, ValueError) as err:
        raise ValueError(f"summary.json {key}: {err}") from None
    what = "measured.config, measured.estimator" if nmpc == "measured" else "mpc_config"
    source = f"the {nmpc_name(estimator)} NMPC of {label} (summary.json: {what})"
    return ExportSettings(params, config, estimator, source)


def config_from_study(
    summary: dict, *, dt: float | None = None, horizon: int | None = None
) -> tuple[Params, OCPConfig, float, float]:
    """Model parameters, OCP and fallback PD gains of a saved ``mpc_compare`` summary.

    ``dt`` [s] and ``horizon`` override the study's; the integrator substeps and
    the lead time then follow their defaults for the new sample time. Raises
    ValueError naming the summary key and its value.
    """
    if summary.get("study") != "mpc_compare":
        raise ValueError(f"study = {summary.get('study')!r}: expected 'mpc_compare'")
    try:
        cfg, values, gains = summary["mpc_config"], summary["params"], summary["pd_gains"]
    except KeyError as err:
        raise ValueError(f"summary.json has no {err.args[0]!r}") from None
    family = study_family(summary)
    try:
        params = family.params_type(**values)
    except (TypeError, ValueError) as err:
        raise ValueError(f"params: {err}") from None
    try:
        # the rotary study has always saved its constraint form: required here
        ocp = _saved_ocp(cfg, dt, horizon, constraints=cfg["constraints"])
    except KeyError as err:
        raise ValueError(f"mpc_config has no {err.args[0]!r}") from None
    except (TypeError, ValueError) as err:
        raise ValueError(f"mpc_config: {err}") from None
    kp, kd = gains.get("kp"), gains.get("kd")
    for name, value in (("kp", kp), ("kd", kd)):
        if not isinstance(value, (int, float)) or not (value >= 0 and value < float("inf")):
            raise ValueError(f"pd_gains.{name} = {value!r} must be a finite number >= 0")
    return params, ocp, float(kp), float(kd)


def measured_from_study(summary: dict) -> tuple[dict, EstimatorConfig, int]:
    """The measured-output NMPC of a saved ``mpc_compare`` summary (its ``measured`` block).

    Returns ``(tightening, estimator, delay_samples)``: the OCP fields ``lead_time``,
    ``tail_lead_time``, ``tail_model``, ``backoff_rad``, the EKF's noise levels and the
    compensated delay. Raises ValueError naming the key.
    """
    m = summary.get("measured")
    if not isinstance(m, dict):
        raise ValueError(
            "summary.json has no 'measured' block (a study run before the measured-output NMPC)"
        )
    try:
        t, e = m["tightening"], m["estimator"]
        tightening = {
            "lead_time": float(t["lead_time_s"]),
            "tail_lead_time": float(t["tail_lead_time_s"]),
            "tail_model": tuple((str(n), float(f)) for n, f in t["tail_model"]),
            "backoff_rad": float(t["backoff_rad"]),
        }
        out = e.get("output_sigma")
        estimator = EstimatorConfig(
            position_sigma_rad=float(e["position_sigma_rad"]),
            speed_sigma_rad_s=float(e["speed_sigma_rad_s"]),
            pressure_sigma_pa=None,
            output_sigma=None if out is None else tuple(float(v) for v in out),
            process_sigma=tuple(float(v) for v in e["process_sigma"]),
            initial_sigma=tuple(float(v) for v in e["initial_sigma"]),
            leak_range=tuple(float(v) for v in e["leak_range"]),
        )
        delay = int(m["delay_samples"])
    except KeyError as err:
        raise ValueError(f"measured has no {err.args[0]!r}") from None
    except (TypeError, ValueError) as err:
        raise ValueError(f"measured: {err}") from None
    return tightening, estimator, delay
