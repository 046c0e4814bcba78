"""Nonlinear MPC: the OCP transcription, the real-time controller, the comparison study.

May import: ehopt.model, ehopt.sim, ehopt.linear, ehopt.limit, ehopt.tuning.
"""

from ehopt.mpc.config import OCPConfig, Weights
from ehopt.mpc.controller import NMPC, ClosedLoopResult, MPCConfig, run_closed_loop

__all__ = ["NMPC", "ClosedLoopResult", "MPCConfig", "OCPConfig", "Weights", "run_closed_loop"]
