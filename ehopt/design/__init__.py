"""The interactive design page (``ehopt design``): inputs, views, session, save, server.

A local web page over the whole pipeline: move Kp and Kd and see the exact step
responses, the time-optimal limit, the (Kp, Kd) landscape, the root locus and the
Bode plot at an operating point; tune from the current gains; save a study file and
a report. Any servo family's study: the page reads what it shows from the family
(`ehopt.model.family.Family`: names, display units, overrides, operating points).
The server (Starlette on uvicorn, the optional extra ``design``) binds 127.0.0.1 only
and serves every script and style from this package (``static/``, uPlot vendored
with its licence).

May import: ehopt.model, ehopt.sim, ehopt.linear, ehopt.limit, ehopt.tuning,
ehopt.report, ehopt.io, ehopt.progress.
"""

from ehopt.design.inputs import DesignState, FieldError, parse_state
from ehopt.design.session import DesignSession

__all__ = ["DesignSession", "DesignState", "FieldError", "parse_state"]
