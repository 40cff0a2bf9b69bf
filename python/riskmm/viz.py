"""``riskmm.viz``: the names the interpretation figures had before they moved to
:mod:`riskmm.report.figures` (and the command to :mod:`riskmm.cli.viz`); kept so existing imports
keep working."""

from riskmm.cli.viz import add_parser, run_cli
from riskmm.report.figures import agent_clouds, cost_figure, render, scene_figure

__all__ = ["add_parser", "agent_clouds", "cost_figure", "render", "run_cli", "scene_figure"]
