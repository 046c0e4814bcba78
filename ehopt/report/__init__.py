"""Design reports from saved results folders: document model, shared sections, builders.

May import: ehopt.model and ehopt.io; never a solver.
"""

from ehopt.report.builders import ReportError, build_report
from ehopt.report.document import Report, write_report

__all__ = ["Report", "ReportError", "build_report", "write_report"]
