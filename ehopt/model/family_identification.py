"""What closed-loop identification asks of a servo family (`IdentificationSpec`).

A field of `ehopt.model.family.Family` (``Family.identification``), in a module of its
own: the measured channels a fit uses, the constants it refuses to estimate, its
smoothing, integrator steps and bounds. `ehopt.uq.identification` reads it; nothing
here solves.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from ehopt.model.paramset import ParamSet

if TYPE_CHECKING:  # the family module imports this one
    from ehopt.model.family import Smoothing

__all__ = ["IdentificationSpec"]


@dataclass(frozen=True)
class IdentificationSpec:
    """What closed-loop identification (`ehopt.uq.identification`) asks of a family.

    Attributes
    ----------
    measured : names of states measured besides the load position and the amplifier
        voltage ``u``, fitted when a record has their columns (a cylinder's chamber
        pressures); () : the position and ``u`` only
    estimate : the parameters an identification estimates when none are named
    known : parameters of the loop's electronics and geometry, known from the set-up and
        not identifiable from closed-loop data (`identify` refuses to estimate them)
    smoothing : widths of the smooth model the fit uses (None: ``default_smoothing``)
    inertia : parameter name of the mass or inertia the friction force or torque
        accelerates: the fit then takes the Coulomb sign as ``erf(speed/smoothing.speed)``
        (less creep while stuck than the algebraic sign); None: the model's own sign
    typical : ``((name, scale), ...)``: scale [SI] of parameters whose nominal may be 0
    upper : ``params -> {name: cap}``, caps [SI] below the table's ``PHYSICAL_BOUNDS``
        (the largest friction the supply can overcome, ...)
    state_box : ``params -> (n,)`` bounds of ``|x_i / scale_i|`` on the shooting nodes
        (generous, never active at a fit); None: 1e3 on every scaled state
    substeps : integrator steps per sample of the fit (its default)
    integration_check : after the fit, estimate the bias its own integrator error puts into
        the estimates (`ehopt.uq.fit_check`) and warn where it exceeds half a standard
        deviation
    """

    measured: tuple[str, ...] = ()
    estimate: tuple[str, ...] = ()
    known: tuple[str, ...] = ("Ka", "Ks", "Kt", "u_max")
    smoothing: Smoothing | None = None
    inertia: str | None = None
    typical: tuple[tuple[str, float], ...] = ()
    upper: Callable[[ParamSet], dict[str, float]] = lambda params: {}
    state_box: Callable[[ParamSet], np.ndarray] | None = None
    substeps: int = 8
    integration_check: bool = True
