"""The shipped servo families, by name: the seed's rotary servo and the differential cylinder.

A family is an `ehopt.model.family.Family`; a preset's ``family`` key names one of
`FAMILIES`, and a user's own family is passed in where a preset is loaded
(``load_preset(path, family=...)``).
"""

from types import MappingProxyType

from ehopt.model.families.cylinder import CYLINDER
from ehopt.model.families.rotary import ROTARY

FAMILIES = MappingProxyType({f.name: f for f in (ROTARY, CYLINDER)})

__all__ = ["CYLINDER", "FAMILIES", "ROTARY"]
