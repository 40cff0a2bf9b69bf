"""Driving in closed loop (DESIGN §9): the :class:`Driver` on raw frames, the closed-loop
:class:`World` (a synthesised scene whose traffic reacts to the ego), the episodes and their
metrics (:mod:`riskmm.drive.closed_loop`); ``riskmm drive`` on the command line."""

from riskmm.drive.closed_loop import (
    METRIC_KEYS,
    RULE_POLICIES,
    DriverPolicy,
    Episode,
    RulePolicy,
    aggregate,
    episode_scenes,
    run_episode,
    run_policies,
)
from riskmm.drive.driver import Decision, Driver, frame_from_recording
from riskmm.drive.world import World, bicycle_step

__all__ = [
    "METRIC_KEYS",
    "RULE_POLICIES",
    "Decision",
    "Driver",
    "DriverPolicy",
    "Episode",
    "RulePolicy",
    "World",
    "aggregate",
    "bicycle_step",
    "episode_scenes",
    "frame_from_recording",
    "run_episode",
    "run_policies",
]
