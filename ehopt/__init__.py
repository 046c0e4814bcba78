"""ehopt: model-based design of an electro-hydraulic rotary position servo.

The seed paper's servo (Moog two-stage servovalve, axial-piston motor,
tachogenerator, 70 bar supply) modelled symbolically in CasADi, simulated
exactly (stiction, hard saturation), linearised, tuned and compared.

The pipeline, one subpackage per stage (imports run down this list only)::

    model   parameters, presets, nonlinearities, servo equations, references, uncertainty
    sim     exact event-driven simulation, sampled plant, batches, sweeps, metrics, data
    linear  trim, exact linearisation, margins, root loci, Bode, sine sweeps
    limit   minimum-time optimal control: the physical limit
    tuning  the PD tuning NLP, certification, baselines, study files, robust designs
    mpc     nonlinear MPC: OCP, real-time controller, comparison study
    uq      identification from measured data, Monte-Carlo robustness studies
    export  the design as artefacts: the sampled PD law as C, FMUs (plant, closed loop)
    report  design reports from saved results folders (never solves)
    cli     the ``ehopt`` command, one module per command

The names most users need are importable from here (loaded on first use, so
``import ehopt`` stays light): ``from ehopt import load_preset, step, simulate,
linearize, tune``.
"""

from importlib import import_module
from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("ehopt")
except PackageNotFoundError:  # running from a source tree that is not installed
    __version__ = "0.0.0+unknown"

# public name -> module that defines it
_API = {
    "Params": "ehopt.model.families.rotary_params",
    "load_preset": "ehopt.model.presets",
    "list_presets": "ehopt.model.presets",
    "step": "ehopt.model.references",
    "sine": "ehopt.model.references",
    "ramp": "ehopt.model.references",
    "series": "ehopt.model.references",
    "load_uncertainty": "ehopt.model.uncertainty",
    "simulate": "ehopt.sim.closed_loop",
    "SimResult": "ehopt.sim.closed_loop",
    "SimulationError": "ehopt.sim.events",
    "SampledPlant": "ehopt.sim.plant",
    "monte_carlo": "ehopt.sim.sweep",
    "trim": "ehopt.linear.rotary.operating_points",
    "linearize": "ehopt.linear.linearization",
    "loop_margins": "ehopt.linear.linearization",
    "time_optimal_step": "ehopt.limit.time_optimal",
    "tune": "ehopt.tuning.study",
    "load_study": "ehopt.tuning.study_file",
    "default_study": "ehopt.tuning.study_file",
    "solve_gains": "ehopt.tuning.gains",
    "certify": "ehopt.tuning.certification",
    "NMPC": "ehopt.mpc.controller",
    "MPCConfig": "ehopt.mpc.controller",
    "run_closed_loop": "ehopt.mpc.controller",
    "identify": "ehopt.uq.identification",
    "build_report": "ehopt.report.builders",
    "write_report": "ehopt.report.document",
}

__all__ = ["__version__", *_API]


def __getattr__(name: str):
    module = _API.get(name)
    if module is None:
        raise AttributeError(f"module 'ehopt' has no attribute {name!r}")
    value = getattr(import_module(module), name)
    globals()[name] = value  # later lookups skip __getattr__
    return value


def __dir__() -> list[str]:
    return sorted(__all__)
