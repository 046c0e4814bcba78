"""The servo as data and symbols: parameters, presets, nonlinearities, equations, references.

May import: ehopt.io only (the bottom of the pipeline).
"""

from ehopt.model.params import ParameterError, Params, list_presets, load_preset
from ehopt.model.references import Reference, ReferenceError, from_csv, ramp, series, sine, step
from ehopt.model.servo import ServoModel, Smoothing, controller_voltage, servo_model
from ehopt.model.uncertainty import Uncertainty, UncertaintyError, load_uncertainty

__all__ = [
    "ParameterError",
    "Params",
    "Reference",
    "ReferenceError",
    "ServoModel",
    "Smoothing",
    "Uncertainty",
    "UncertaintyError",
    "controller_voltage",
    "from_csv",
    "list_presets",
    "load_preset",
    "load_uncertainty",
    "ramp",
    "series",
    "servo_model",
    "sine",
    "step",
]
