"""servotune.report: figures and the self-contained HTML report of ``servotune reproduce``."""

from servotune.report.html import build_report, format_value, render_report
from servotune.report.results import non_finite, to_jsonable, write_json

__all__ = ["build_report", "render_report", "format_value", "to_jsonable", "non_finite",
           "write_json"]
