"""The design leaves the tool: C for the target (the sampled PD law) and FMUs for system simulators.

``pd``       ``ehopt_pd.h`` / ``ehopt_pd.c``: the sampled PD law, bit-identical to the Python law
``fmu``      FMI 2.0 FMUs of the plant and of the closed loop (CasADi-generated model equations);
             ``fmu_variables`` their variable table and model description, ``fmu_config``
             the C header the one C core reads
             (both artefacts of any servo family, its names and units: `Family.c_law`,
             `Family.rest_state_expr`, `Family.export_text`)
``mpc``      the NMPC as a self-contained C folder (one real-time iteration per call);
             ``mpc_settings`` which NMPC (measured-output or full-state) and its settings,
             from a saved study or the defaults; ``mpc_runtime`` builds the folder and
             runs it through ctypes as a controller
``design``   the design an artefact is built from (a saved tuning study, or given gains)
``cbuild``, ``cwrite``  compiling C with the system compiler; exact constants and atomic files

May import: ehopt.model, ehopt.sim, ehopt.linear, ehopt.limit, ehopt.tuning, ehopt.mpc,
ehopt.io, ehopt.progress.
"""

from ehopt.export.design import DESIGNS, Design, DesignError, design_from_gains, load_design
from ehopt.export.fmu import FMU_KINDS, FMUExport, build_fmu
from ehopt.export.pd import PDExport, pd_sources, write_pd

__all__ = [
    "DESIGNS",
    "FMU_KINDS",
    "Design",
    "DesignError",
    "FMUExport",
    "PDExport",
    "build_fmu",
    "design_from_gains",
    "load_design",
    "pd_sources",
    "write_pd",
]
