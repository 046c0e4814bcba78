"""PD tuning: the NLP, exact certification, baselines, study files, robust designs.

May import: ehopt.model, ehopt.sim, ehopt.linear, ehopt.limit.
"""

from ehopt.tuning.certification import Certification, certify
from ehopt.tuning.gains import NlpResult, Scenario, TuneError, TuneOptions, solve_gains
from ehopt.tuning.study import StudyOutput, run, tune
from ehopt.tuning.study_file import Study, StudyError, default_study, load_study

__all__ = [
    "Certification",
    "NlpResult",
    "Scenario",
    "Study",
    "StudyError",
    "StudyOutput",
    "TuneError",
    "TuneOptions",
    "certify",
    "default_study",
    "load_study",
    "run",
    "solve_gains",
    "tune",
]
