"""ehopt: model-based design of an electro-hydraulic rotary position servo.

The seed paper's servo (Moog two-stage servovalve, axial-piston motor,
tachogenerator, 70 bar supply) modelled symbolically in CasADi, simulated
exactly (stiction, hard saturation), linearised, tuned and compared.
"""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("ehopt")
except PackageNotFoundError:  # running from a source tree that is not installed
    __version__ = "0.0.0+unknown"
