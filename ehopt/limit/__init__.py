"""The physical limit: minimum-time optimal control of the servo step.

May import: ehopt.model, ehopt.sim.
"""

from ehopt.limit.dispatch import arrival_limit, rise_limit
from ehopt.limit.family_limit import (
    FamilyLimitResult,
    family_arrival_limit,
    family_rise_limit,
    family_time_optimal,
)
from ehopt.limit.time_optimal import (
    OptimalControlError,
    TimeOptimalResult,
    time_optimal_arrival,
    time_optimal_step,
)

__all__ = [
    "FamilyLimitResult",
    "OptimalControlError",
    "TimeOptimalResult",
    "arrival_limit",
    "family_arrival_limit",
    "family_rise_limit",
    "family_time_optimal",
    "rise_limit",
    "time_optimal_arrival",
    "time_optimal_step",
]
