"""Risk map generation (paper Sec. III-B, Eq. 3): multi-head cross-attention from each vehicle's
cell to the whole scene.

    F_r, W_r = MHCA(Q: [F_v, P_v], K: [F_p', P_p], V: F_p')

* ``F_p' [B, C, H, W]``: the occupancy feature (M2's OccupancyHead), ego frame at t; rows follow y,
  columns x (``BevGrid``: cell (i, j) has centre (x_min + (j + ½)·res, y_min + (i + ½)·res)).
* ``F_v [ΣV, C]``: the feature under each vehicle, bilinearly sampled at its centre ``veh_xy``
  (so a vehicle between cells reads a blend of them, and the sample is differentiable in the
  feature); ``P_v`` the position embedding of that point, ``P_p`` of every cell centre, from the
  same function (:class:`PositionEmbedding`), so "where" is comparable between queries and keys.
* Queries are ``F_v + P_v``, keys ``F_p' + P_p``, values ``F_p'`` (added, not concatenated: the
  usual DETR form; the paper's ``[·, ·]`` pairs a feature with its embedding).
* ``W_r [ΣV, H·W]``: the attention weights averaged over the heads (each row a distribution over
  the cells: the vehicle's risk map). ``F_r [ΣV, C]`` = LayerNorm(F_v + MHCA output): the residual
  keeps the vehicle's own cell in the risk feature the cost map decodes.

Vehicles are padded ``[B, V]`` with ``veh_mask``; outputs are flattened by the mask, batch-major,
then vehicle index (the order of ``batch["veh_*"][veh_mask]``).
"""

from __future__ import annotations

import math

import torch
from torch import nn

from riskmm.grid import BevGrid


class PositionEmbedding(nn.Module):
    """Sinusoidal features of ego-frame points (x, y in m), then a learned linear map to C.

    Wavelengths run geometrically from 2 cells to twice the grid's larger extent, so both "which
    cell" and "which side of the scene" are linear in the features. ``forward(xy [..., 2]) ->
    [..., C]``.
    """

    def __init__(self, channels: int, grid: BevGrid, num_freqs: int | None = None):
        super().__init__()
        nf = num_freqs or max(1, channels // 4)
        extent = max(grid.x_max - grid.x_min, grid.y_max - grid.y_min)
        lo, hi = 2.0 * grid.resolution, 2.0 * extent
        wavelengths = lo * (hi / lo) ** (torch.arange(nf, dtype=torch.float64) / max(nf - 1, 1))
        self.register_buffer("omega", (2 * math.pi / wavelengths).float(), persistent=False)
        self.register_buffer(
            "centre",
            torch.tensor(
                [(grid.x_min + grid.x_max) / 2, (grid.y_min + grid.y_max) / 2],
                dtype=torch.float32,
            ),
            persistent=False,
        )
        self.proj = nn.Linear(4 * nf, channels)

    def forward(self, xy: torch.Tensor) -> torch.Tensor:
        p = (xy - self.centre.to(xy.dtype))[..., None] * self.omega.to(xy.dtype)  # [..., 2, nf]
        feats = torch.cat([p.sin(), p.cos()], -1).flatten(-2)  # [..., 4·nf]
        return self.proj(feats)


def cell_centres(grid: BevGrid, dtype=torch.float32, device=None) -> torch.Tensor:
    """``[H·W, 2]`` (x, y) centres of the grid's cells, row-major (row = y index)."""
    xs, ys = grid.centres()
    x = torch.as_tensor(xs, dtype=dtype, device=device)
    y = torch.as_tensor(ys, dtype=dtype, device=device)
    yy, xx = torch.meshgrid(y, x, indexing="ij")
    return torch.stack([xx, yy], -1).reshape(-1, 2)


def sample_cells(feature: torch.Tensor, xy: torch.Tensor, grid: BevGrid) -> torch.Tensor:
    """Bilinear sample of ``feature [B, C, H, W]`` at ego-frame points ``xy [B, V, 2]`` (m) ->
    ``[B, V, C]`` (points outside the grid read the border cells)."""
    u = (xy[..., 0] - grid.x_min) / (grid.x_max - grid.x_min) * 2 - 1
    v = (xy[..., 1] - grid.y_min) / (grid.y_max - grid.y_min) * 2 - 1
    loc = torch.stack([u, v], -1)[:, :, None, :].to(feature.dtype)  # [B, V, 1, 2]
    out = nn.functional.grid_sample(
        feature, loc, mode="bilinear", padding_mode="border", align_corners=False
    )  # [B, C, V, 1]
    return out[..., 0].transpose(1, 2)


class RiskMap(nn.Module):
    """Eq. 3 (module docstring).

    Args:
        channels: C of the feature map.
        heads: attention heads (must divide C).
        grid: the feature's BEV grid (``cfg.data.bev_grid()``).

    ``forward(feature [B, C, H, W], veh_xy [B, V, 2] (ego frame, m), veh_mask [B, V] bool) ->
    (F_r [ΣV, C], W_r [ΣV, H·W])``.
    """

    def __init__(self, channels: int, heads: int, grid: BevGrid):
        super().__init__()
        if channels % heads:
            raise ValueError(f"heads: must divide channels ({channels}), got {heads}")
        self.grid = grid
        self.channels = channels
        self.pos = PositionEmbedding(channels, grid)
        self.attn = nn.MultiheadAttention(channels, heads, batch_first=True)
        self.norm = nn.LayerNorm(channels)
        self.register_buffer("centres", cell_centres(grid), persistent=False)  # [H·W, 2]

    def forward(
        self, feature: torch.Tensor, veh_xy: torch.Tensor, veh_mask: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        b, c, h, w = feature.shape
        if (h, w) != self.grid.shape or c != self.channels:
            raise ValueError(
                f"feature: expected [B, {self.channels}, {self.grid.height}, {self.grid.width}], "
                f"got {tuple(feature.shape)}"
            )
        cells = feature.flatten(2).transpose(1, 2)  # [B, H·W, C]
        keys = cells + self.pos(self.centres.to(feature.dtype))[None]
        f_v = sample_cells(feature, veh_xy, self.grid)  # [B, V, C]
        queries = f_v + self.pos(veh_xy.to(feature.dtype))
        out, weights = self.attn(
            queries, keys, cells, need_weights=True, average_attn_weights=True
        )  # [B, V, C], [B, V, H·W]
        f_r = self.norm(f_v + out)
        mask = veh_mask.bool()
        return f_r[mask], weights[mask]


__all__ = ["PositionEmbedding", "RiskMap", "cell_centres", "sample_cells"]
