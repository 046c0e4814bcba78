"""Exact simulation: event-driven closed loop, sampled plant, batches, sweeps, metrics, data.

May import: ehopt.model.
"""

from ehopt.sim.closed_loop import SimResult, simulate
from ehopt.sim.hybrid import SimulationError
from ehopt.sim.metrics import StepMetrics, TrackingMetrics, step_metrics, tracking_metrics
from ehopt.sim.plant import SampledPlant

__all__ = [
    "SampledPlant",
    "SimResult",
    "SimulationError",
    "StepMetrics",
    "TrackingMetrics",
    "simulate",
    "step_metrics",
    "tracking_metrics",
]
