"""The physical limit: minimum-time optimal control of the servo step.

May import: ehopt.model, ehopt.sim.
"""

from ehopt.limit.time_optimal import (
    OptimalControlError,
    TimeOptimalResult,
    time_optimal_arrival,
    time_optimal_step,
)

__all__ = ["OptimalControlError", "TimeOptimalResult", "time_optimal_arrival", "time_optimal_step"]
