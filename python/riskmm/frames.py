"""Time steps, frames and box conversions shared by the data code, the models and the metrics.

Frames (DESIGN §2): every sample is in the ego LiDAR frame at the current time t (x forward, y
left, z up; metres, radians); each planned vehicle's future is in its own frame at t. Time: raw
V2XPnP frames are 10 Hz (``RAW_DT``), key frames every ``KEY_FRAME_STEP`` raw steps, so history,
future and the MPC step ``KEY_DT = 0.5`` s. The horizon itself is ``data.future`` (config), never a
constant here.
"""

from __future__ import annotations

import numpy as np

RAW_DT = 0.1  # s between raw timestamps (10 Hz)
KEY_FRAME_STEP = 5  # raw frames per key frame (2 Hz)
KEY_DT = RAW_DT * KEY_FRAME_STEP  # s between key frames = the MPC / planning step (0.5 s)
# A vehicle's lane route (sample key ``veh_route``, riskmm.data.route; riskmm.frenet): points every
# ROUTE_SPACING m from its projection onto its lane, ROUTE_POINTS of them (0 .. 80 m).
ROUTE_SPACING = 1.0
ROUTE_POINTS = 81

#: Columns of a 7-column box (x, y, z, l, w, h, yaw) that make its BEV box (x, y, l, w, yaw).
BOX5_COLUMNS = (0, 1, 3, 4, 6)


def box7_to_5(boxes):
    """``[..., 7]`` (x, y, z, l, w, h, yaw) -> ``[..., 5]`` (x, y, l, w, yaw); numpy or torch."""
    return boxes[..., list(BOX5_COLUMNS)]


def wrap_angle(a):
    """Angles wrapped to one turn around 0.

    A torch tensor: ``atan2(sin a, cos a)`` in (-π, π], differentiable (the planner's losses).
    Anything else (numpy, floats): ``(a + π) mod 2π − π`` in [-π, π), exact for the data code's
    bookkeeping. The two differ only in rounding and at ±π itself; each caller kept the form it had,
    so no sample or loss changed in the move."""
    try:
        import torch
    except ImportError:  # pragma: no cover - torch is a dependency
        torch = None
    if torch is not None and torch.is_tensor(a):
        return torch.atan2(a.sin(), a.cos())
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


__all__ = [
    "BOX5_COLUMNS",
    "KEY_DT",
    "KEY_FRAME_STEP",
    "RAW_DT",
    "ROUTE_POINTS",
    "ROUTE_SPACING",
    "box7_to_5",
    "wrap_angle",
]
