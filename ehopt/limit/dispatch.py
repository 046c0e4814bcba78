"""The physical limit of a step of any servo: the family's own solver or the generic OCP.

`rise_limit` and `arrival_limit` are what a study calls. A family that declares
``Family.time_optimal = (rise, arrival)`` (callables or ``"module:function"`` paths,
resolved here so that `ehopt.model` never imports `ehopt.limit`) is solved by its own
functions: the rotary servo declares `ehopt.limit.time_optimal.time_optimal_step` and
`~ehopt.limit.time_optimal.time_optimal_arrival`, called with the same arguments as
before, so its results do not move. Every other family gets the generic three-phase
collocation of `ehopt.limit.family_limit`.

Both kinds of result carry what a study reads: ``rise_time_s, t10_s, t90_s,
arrival_time_s, slew_bound_s, success, status, iterations, wall_time_s, exact`` (the
open-loop replay, with ``to_dict``), ``t`` (N+1,), ``u`` (N,), ``theta_load`` (N+1,, the
load position) and ``to_dict()``.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from typing import Any

from ehopt.limit.family_limit import family_arrival_limit, family_rise_limit
from ehopt.model.family import Family
from ehopt.model.paramset import ParamSet
from ehopt.model.presets import family_of

__all__ = ["arrival_limit", "limit_solver", "rise_limit"]

OBJECTIVES = ("rise", "arrival")


def _resolve(entry: Any, family: Family, objective: str) -> Callable:
    if callable(entry):
        return entry
    if isinstance(entry, str) and entry.count(":") == 1:
        module, name = entry.split(":")
        try:
            fn = getattr(importlib.import_module(module), name)
        except (ImportError, AttributeError) as err:
            raise ValueError(
                f"Family.time_optimal of {family.name!r}: {objective} solver {entry!r} "
                f"cannot be imported ({err})"
            ) from None
        if callable(fn):
            return fn
    raise ValueError(
        f"Family.time_optimal of {family.name!r}: {objective} solver {entry!r} must be a "
        "callable or a 'module:function' path"
    )


def limit_solver(family: Family, objective: str) -> Callable:
    """The function that solves ``objective`` (``"rise"`` or ``"arrival"``) for ``family``."""
    if objective not in OBJECTIVES:
        raise ValueError(f"objective = {objective!r} must be one of {OBJECTIVES}")
    own = family.time_optimal
    if own is None:
        return family_rise_limit if objective == "rise" else family_arrival_limit
    if not (isinstance(own, tuple) and len(own) == 2):
        raise ValueError(
            f"Family.time_optimal of {family.name!r} = {own!r} must be a pair (rise, arrival)"
        )
    return _resolve(own[OBJECTIVES.index(objective)], family, objective)


def rise_limit(
    params: ParamSet, amplitude: float, *, quick: bool = False, raise_on_failure: bool = False,
    **kwargs,
):  # fmt: skip
    """Minimum 10-90 % rise time of a step of ``amplitude`` (relative to the family's
    reference origin) of the servo ``params`` describes.

    Parameters
    ----------
    params : a family's parameter table (SI)
    amplitude : signed step [the family's position unit]
    quick : the solvers' coarse grid
    raise_on_failure : raise `ehopt.limit.time_optimal.OptimalControlError` if IPOPT
        fails; False (default, as a study wants it): return the result with
        ``success=False`` and IPOPT's status
    kwargs : passed on to the family's solver (`time_optimal_step` for the rotary servo,
        `family_time_optimal` otherwise)

    Raises
    ------
    ValueError for a bad step (naming the field) before any solver runs.
    """
    fn = limit_solver(family_of(params), "rise")
    return fn(params, amplitude, quick=quick, raise_on_failure=raise_on_failure, **kwargs)


def arrival_limit(
    params: ParamSet, amplitude: float, *, quick: bool = False, raise_on_failure: bool = False,
    **kwargs,
):  # fmt: skip
    """Minimum time to arrive at rest at the target; as `rise_limit`."""
    fn = limit_solver(family_of(params), "arrival")
    return fn(params, amplitude, quick=quick, raise_on_failure=raise_on_failure, **kwargs)
