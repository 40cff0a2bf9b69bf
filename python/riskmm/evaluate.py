"""``riskmm.evaluate``: the names evaluation had before it moved to :mod:`riskmm.engine.evaluation`
(metrics), :mod:`riskmm.report` (tables, figures) and :mod:`riskmm.cli.eval` (the command); kept so
existing imports keep working."""

from riskmm.cli.eval import add_parser, run_cli
from riskmm.engine.evaluation import (
    METRICS,
    SWEEP_GRID,
    SWEEP_LABELS,
    SWEEP_METRICS,
    evaluate,
    sweep,
)
from riskmm.report.figures import plot_sweep
from riskmm.report.tables import json_safe, markdown_table, result_rows

__all__ = [
    "METRICS",
    "SWEEP_GRID",
    "SWEEP_LABELS",
    "SWEEP_METRICS",
    "add_parser",
    "evaluate",
    "json_safe",
    "markdown_table",
    "plot_sweep",
    "result_rows",
    "run_cli",
    "sweep",
]
