"""The servo as data and symbols: parameters, presets, nonlinearities, equations, references.

May import: ehopt.io only (the bottom of the pipeline).
"""

from ehopt.model.families.rotary_params import Params
from ehopt.model.families.rotary_servo import ServoModel, controller_voltage, servo_model
from ehopt.model.family import Smoothing
from ehopt.model.paramset import ParameterError
from ehopt.model.presets import list_presets, load_preset
from ehopt.model.references import Reference, ReferenceError, from_csv, ramp, series, sine, step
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
