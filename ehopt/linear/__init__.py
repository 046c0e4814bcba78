"""Linear analysis: trim, exact linearisation, margins, root loci, Bode, sine sweeps.

May import: ehopt.model, ehopt.sim.
"""

from ehopt.linear.linearization import LinearPlant, Margins, linearize, loop_margins
from ehopt.linear.rotary.operating_points import (
    OperatingPoint,
    OperatingSpec,
    TrimError,
    load_operating_points,
    trim,
)

__all__ = [
    "LinearPlant",
    "Margins",
    "OperatingPoint",
    "OperatingSpec",
    "TrimError",
    "linearize",
    "load_operating_points",
    "loop_margins",
    "trim",
]
