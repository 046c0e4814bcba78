"""Uncertainty: identification from measured data, Monte-Carlo robustness studies.

May import: ehopt.model, ehopt.sim, ehopt.linear, ehopt.limit, ehopt.tuning.
"""

from ehopt.uq.identification import Experiment, IdentificationError, IdentificationResult, identify

__all__ = ["Experiment", "IdentificationError", "IdentificationResult", "identify"]
