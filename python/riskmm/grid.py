"""The BEV grid (DESIGN §2) and the rule that ties the model's grids to the data's, once.

Ego frame, x forward, y left; cell (row i, column j) covers ``x ∈ [x_min + j·res, x_min +
(j+1)·res)``, ``y ∈ [y_min + i·res, y_min + (i+1)·res)``; row index follows y, column index follows
x. This module imports numpy alone, so the config, the data code and the models can all use it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class BevGrid:
    """A BEV grid over ``[x_min, x_max) × [y_min, y_max)`` (ego frame, m) with square cells."""

    x_min: float = -70.4
    y_min: float = -40.0
    x_max: float = 70.4
    y_max: float = 40.0
    resolution: float = 0.8

    def __post_init__(self):
        if not self.resolution > 0:
            raise ValueError(f"resolution: must be > 0, got {self.resolution}")
        if not (self.x_max > self.x_min and self.y_max > self.y_min):
            raise ValueError("grid: max must exceed min on x and y")

    @property
    def width(self) -> int:  # columns, along x
        return int(round((self.x_max - self.x_min) / self.resolution))

    @property
    def height(self) -> int:  # rows, along y
        return int(round((self.y_max - self.y_min) / self.resolution))

    @property
    def shape(self) -> tuple[int, int]:
        return self.height, self.width

    def centres(self) -> tuple[np.ndarray, np.ndarray]:
        """Cell-centre coordinates: ``xs [W]``, ``ys [H]`` (float64)."""
        r = self.resolution
        return (
            self.x_min + (np.arange(self.width) + 0.5) * r,
            self.y_min + (np.arange(self.height) + 0.5) * r,
        )


def check_model_grids(
    pc_range, eval_range, voxel_size, bev_resolution: float, out_stride: int
) -> None:
    """The model's pillar grid must cover exactly the evaluation range (features are warped and
    fused on that grid) and the backbone's output (stride ``out_stride`` over the pillars) must be
    the fusion / target grid of ``bev_resolution``. ValueError naming the key otherwise."""
    x0, y0, x1, y1 = eval_range
    pr = pc_range
    if any(
        abs(a - b) > 1e-6
        for a, b in zip((pr[0], pr[1], pr[3], pr[4]), (x0, y0, x1, y1), strict=True)
    ):
        raise ValueError(
            f"data.pc_range: its x/y extent {(pr[0], pr[1], pr[3], pr[4])} must equal "
            f"data.eval_range {tuple(eval_range)} (features are warped on that grid)"
        )
    res = voxel_size[0] * out_stride
    if abs(res - bev_resolution) > 1e-6:
        raise ValueError(
            f"data.bev_resolution: must equal voxel_size × backbone_out_stride = {res:g} m"
        )


__all__ = ["BevGrid", "check_model_grids"]
