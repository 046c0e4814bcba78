"""The ``[implementation]`` and ``[deployable]`` tables of a tuning study file.

``[implementation]`` states the loop the user builds (`ehopt.model.implementation`);
every key it does not give takes the stated hardware default of
`ehopt.model.implementation.DEPLOYABLE`, recorded as an assumption.
``[deployable]`` asks for the deployable design of `ehopt.tuning.deployable`
and says how to certify it::

    [implementation]
    controller = "sampled"          # "analog" | "sampled"
    sample_time_s = 1e-3            # Ts [s]
    delay_samples = 1               # computation delay [samples]
    position_bits = 12              # converters [bits] over the ranges below (0: ideal)
    speed_bits = 12
    output_bits = 12                # over +-u_max
    position_range_rad = 3.14159    # +- [rad] load angle
    speed_range_rad_s = 200.0       # +- [rad/s] motor speed
    position_noise_rms_rad = 2e-4   # white sensor noise, rms per sample
    speed_noise_rms_rad_s = 0.2
    noise_seed = 0
    speed_filter_s = 0.0            # first-order speed filter [s] (0: none)

    [deployable]
    uncertainty = "uncertainty"     # parameter spread: shipped preset, TOML path, or "none"
    draws = 2000                    # Monte-Carlo draws of the certification (>= 100)
    threshold_pct = 0.1             # an overshoot above this fails a draw [% of step]
    max_probability = 0.01          # certified when the 95 % bound of P(fail) is at most this
    seed = 0                        # of the draws (the scenario pool: seed + 1000)
    pool = 256                      # parameter draws searched for critical scenarios
    critical = 3                    # critical draws added per round
    rounds = 6                      # design rounds at most
    tradeoff_sample_times_s = [1e-3, 2e-3, 2.5e-3, 4e-3, 5e-3]   # [] for no trade-off curve
    tradeoff_draws = 500            # Monte-Carlo draws per point of the curve

Errors name the key (``implementation.sample_time_s``, ``deployable.draws``)
and its value; a sample time that leaves fewer than `MIN_SAMPLES_PER_RISE`
samples in the fastest possible rise of a scenario's step (its slew-rate
bound) is refused, as is a horizon that is not a whole number of samples.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from pathlib import Path

from ehopt.model.implementation import (
    DEPLOYABLE,
    Implementation,
    ImplementationError,
    default_implementation,
    implementation_from_mapping,
)
from ehopt.model.presets import family_of
from ehopt.model.uncertainty import UncertaintyError, load_uncertainty, uncertainty_preset
from ehopt.tuning.deployable import MAX_ITER, DeployableSpec

__all__ = ["DEPLOYABLE_KEYS", "DeployableFileError", "MIN_SAMPLES_PER_RISE", "parse_deployable"]

DEPLOYABLE_KEYS = {
    "uncertainty",
    "draws",
    "threshold_pct",
    "max_probability",
    "seed",
    "pool",
    "critical",
    "rounds",
    "tradeoff_sample_times_s",
    "tradeoff_draws",
    "max_iter",
}
MIN_SAMPLES_PER_RISE = 4
MIN_DRAWS = 100


class DeployableFileError(ValueError):
    """An ``[implementation]`` or ``[deployable]`` value is invalid (names the key)."""


def _integer(where: str, value, low: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise DeployableFileError(f"{where} = {value!r} must be a whole number")
    if value < low:
        raise DeployableFileError(f"{where} = {value} must be >= {low}")
    return value


def _fraction(where: str, value, low: float, high: float) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise DeployableFileError(f"{where} = {value!r} must be a finite number")
    if not low < value < high:
        raise DeployableFileError(f"{where} = {value:g} must lie in ({low:g}, {high:g})")
    return float(value)


def check_sample_time(where: str, ts: float, scenarios) -> None:
    """Ts must leave enough samples in each step's fastest rise and divide its horizon.

    ``scenarios``: ``(name, params, amplitude, t_final)`` tuples.
    """
    for name, params, amplitude, t_final in scenarios:
        bound = family_of(params).rise_time_bound(params, amplitude)
        if ts > bound / MIN_SAMPLES_PER_RISE:
            raise DeployableFileError(
                f"{where} = {ts:g} s is too long for scenario {name!r}: even at full valve "
                f"flow its 10-90 % rise takes only {bound:.4g} s (slew-rate bound), and the "
                f"controller must sample it at least {MIN_SAMPLES_PER_RISE} times: use "
                f"{where} <= {bound / MIN_SAMPLES_PER_RISE:.3g} s"
            )
        n = round(t_final / ts)
        if n < 1 or abs(n * ts - t_final) > 1e-9 * t_final:
            raise DeployableFileError(
                f"{where} = {ts:g} s does not divide scenario {name!r}'s t_final = "
                f"{t_final:g} s into whole samples"
            )


def parse_deployable(
    implementation: Mapping | None,
    deployable: Mapping | None,
    scenarios,
    base_dir: Path | None,
    nominal,
) -> tuple[Implementation | None, DeployableSpec | None]:
    """The implementation and the deployable-design settings of a study file.

    Parameters
    ----------
    implementation, deployable : the parsed tables (None: absent)
    scenarios : ``(name, params, amplitude, t_final)`` of the study's scenarios
    base_dir : folder relative uncertainty paths are resolved against
    nominal : the study's parameters (the uncertainty is drawn around them, checked here)
    """
    if implementation is None:
        if deployable is not None:
            raise DeployableFileError(
                "[deployable] needs an [implementation] table: the loop the design is for"
            )
        return None, None
    try:
        # unset hardware figures: the family's stated deployable loop (the rotary servo's
        # DEPLOYABLE, the cylinder's without a speed sensor); a family with none has them
        # all from the table
        try:
            defaults = default_implementation(nominal)
        except ImplementationError:
            defaults = None
        imp = implementation_from_mapping(dict(implementation), "implementation", defaults)
    except ImplementationError as err:
        raise DeployableFileError(str(err)) from None
    assumed = ()
    if imp.sampled:
        keys = (DEPLOYABLE if defaults is None else defaults).to_dict()
        assumed = tuple(k for k in keys if k not in implementation and k != "controller")
        check_sample_time("implementation.sample_time_s", imp.sample_time_s, scenarios)
    if deployable is None:
        return imp, None
    extra = sorted(set(deployable) - DEPLOYABLE_KEYS)
    if extra:
        raise DeployableFileError(
            f"unknown key deployable.{extra[0]} = {deployable[extra[0]]!r}; "
            f"allowed: {sorted(DEPLOYABLE_KEYS)}"
        )
    d = dict(deployable)
    unc_name = d.get("uncertainty", uncertainty_preset(nominal))
    if not isinstance(unc_name, str) or not unc_name.strip():
        raise DeployableFileError(f"deployable.uncertainty = {unc_name!r} must be a name or path")
    uncertainty = None
    if unc_name != "none":
        ref = unc_name
        if ref.endswith(".toml") and base_dir is not None and not Path(ref).is_absolute():
            ref = str(base_dir / ref)
        try:
            uncertainty = load_uncertainty(ref)
            uncertainty.sample(nominal, 2, seed=0)  # a spread that cannot apply fails here
        except UncertaintyError as err:
            raise DeployableFileError(f"deployable.uncertainty = {unc_name!r}: {err}") from None
    times = d.get("tradeoff_sample_times_s", [])
    if not isinstance(times, list):
        raise DeployableFileError(f"deployable.tradeoff_sample_times_s = {times!r} must be a list")
    checked = []
    for i, ts in enumerate(times):
        where = f"deployable.tradeoff_sample_times_s[{i}]"
        if isinstance(ts, bool) or not isinstance(ts, (int, float)) or not math.isfinite(ts):
            raise DeployableFileError(f"{where} = {ts!r} must be a finite number")
        if not imp.sampled:
            raise DeployableFileError(f"{where}: a trade-off over Ts needs a sampled controller")
        try:
            imp.with_(sample_time_s=float(ts))
        except ImplementationError as err:
            raise DeployableFileError(f"{where}: {err}") from None
        check_sample_time(where, float(ts), scenarios)
        checked.append(float(ts))
    if len(set(checked)) != len(checked):
        raise DeployableFileError(f"deployable.tradeoff_sample_times_s = {times} repeats a value")
    spec = DeployableSpec(
        implementation=imp,
        assumed=assumed,
        uncertainty=uncertainty,
        draws=_integer("deployable.draws", d.get("draws", 2000), MIN_DRAWS),
        threshold_pct=_fraction("deployable.threshold_pct", d.get("threshold_pct", 0.1), 0, 100),
        max_probability=_fraction(
            "deployable.max_probability", d.get("max_probability", 0.01), 0, 1
        ),
        seed=_integer("deployable.seed", d.get("seed", 0), 0),
        pool=_integer("deployable.pool", d.get("pool", 256), 0),
        critical=_integer("deployable.critical", d.get("critical", 3), 1),
        max_iter=_integer("deployable.max_iter", d.get("max_iter", MAX_ITER), 10),
        rounds=_integer("deployable.rounds", d.get("rounds", 6), 1),
        tradeoff_sample_times_s=tuple(sorted(checked)),
        tradeoff_draws=_integer(
            "deployable.tradeoff_draws", d.get("tradeoff_draws", 500), MIN_DRAWS
        ),
    )
    return imp, spec
