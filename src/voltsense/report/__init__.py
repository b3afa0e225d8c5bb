"""The report of a simulated day: the paper's figures, tables and one HTML page."""

from voltsense.report.figures import all_figures, comparison_figure
from voltsense.report.html import estimation_table, write_report

__all__ = ["all_figures", "comparison_figure", "estimation_table", "write_report"]
