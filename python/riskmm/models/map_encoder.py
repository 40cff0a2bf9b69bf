"""Map feature extraction (paper Sec. III-A): HD-map polylines per cell fused into F_s → F_p.

The paper's ``F_m [H, W, N_m, N_w, N_a]`` is never built densely: a polyline (map segment) is the
same wherever it is listed, so

1. each waypoint's attributes ``[x − c_x, y − c_y, dir_x, dir_y, class one-hot (4)]`` (position
   relative to the polyline's centre c, in units of 10 m) go through a waypoint MLP, and a masked
   max over the waypoints gives one token per polyline ``[S, C_m]``;
2. feature cell (i, j) reads map cell ``(floor((i+½)·res_f / res_m), floor((j+½)·res_f / res_m))``
   of ``map_cell_index`` (the map grid is coarser; this is ``(i·res_f/res_m, j·res_f/res_m)``
   rounded down for integer ratios), i.e. its ``N_m`` nearest polylines (``-1`` = none, masked);
3. per cell, multi-head attention with the F_s token as the query over the ``[F_s, N_m map
   tokens]`` sequence, the map tokens carrying their polyline centre's offset from the cell centre
   (/ 30 m, through a linear embedding): ``F_p = F_s + Out(MHSA)``. Only the F_s token's output is
   used, so only that query is computed; keys and values of the map tokens are projected once per
   polyline and gathered. A cell whose map list is empty keeps F_s exactly.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from riskmm.grid import BevGrid


class MapEncoder(nn.Module):
    """``forward(F_s [B, C, H, W], polylines [S, N_w, 8], polyline_mask [S, N_w] bool,
    cell_index [B, H_m, W_m, N_m] int64) -> F_p [B, C, H, W]``.

    ``polylines`` are the batch's map segments (ego frame, m; attributes as
    ``riskmm.data.raster``: x, y, dir_x, dir_y, is_lane, is_boundary, is_crosswalk, is_road_line),
    ``cell_index`` indexes them (concatenated over the batch), nearest first.

    Args:
        channels: C of F_s / F_p.
        map_channels: C_m of the polyline tokens.
        heads: attention heads (C divisible by heads).
        grid: the feature grid (H × W); map_grid: the map grid (H_m × W_m, same extent).
    """

    def __init__(
        self, channels: int, map_channels: int, heads: int, grid: BevGrid, map_grid: BevGrid
    ):
        super().__init__()
        if channels % heads:
            raise ValueError(f"heads: must divide channels ({channels}), got {heads}")
        self.heads = heads
        self.waypoint_mlp = nn.Sequential(
            nn.Linear(8, map_channels),
            nn.ReLU(inplace=True),
            nn.Linear(map_channels, map_channels),
        )
        self.q = nn.Linear(channels, channels)
        self.kv_cell = nn.Linear(channels, 2 * channels)
        self.kv_map = nn.Linear(map_channels, 2 * channels)
        self.kv_pos = nn.Linear(2, 2 * channels)
        self.out = nn.Linear(channels, channels)
        xs, ys = grid.centres()
        rows = torch.from_numpy((ys - map_grid.y_min) // map_grid.resolution).long()
        cols = torch.from_numpy((xs - map_grid.x_min) // map_grid.resolution).long()
        self.register_buffer("map_rows", rows.clamp(0, map_grid.height - 1), persistent=False)
        self.register_buffer("map_cols", cols.clamp(0, map_grid.width - 1), persistent=False)
        centres = torch.stack(
            torch.meshgrid(torch.from_numpy(xs), torch.from_numpy(ys), indexing="xy"), -1
        )  # [H, W, 2] (x, y)
        self.register_buffer("cell_xy", centres.float(), persistent=False)

    def polyline_tokens(
        self, polylines: torch.Tensor, polyline_mask: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``[S, C_m]`` tokens (waypoint MLP + masked max) and ``[S, 2]`` polyline centres (m)."""
        m = polyline_mask.bool()
        count = m.sum(1, keepdim=True).clamp(min=1)
        centre = (polylines[..., :2] * m[..., None]).sum(1) / count  # [S, 2]
        attrs = torch.cat([(polylines[..., :2] - centre[:, None]) / 10.0, polylines[..., 2:]], -1)
        f = self.waypoint_mlp(attrs).masked_fill(~m[..., None], float("-inf")).amax(1)
        return torch.where(m.any(1, keepdim=True), f, f.new_zeros(())), centre

    def forward(
        self,
        features: torch.Tensor,
        polylines: torch.Tensor,
        polyline_mask: torch.Tensor,
        cell_index: torch.Tensor,
    ) -> torch.Tensor:
        b, c, h, w = features.shape
        nh, dh = self.heads, c // self.heads
        idx = cell_index[:, self.map_rows][:, :, self.map_cols]  # [B, H, W, N_m]
        has = (idx >= 0) & (idx < polylines.shape[0])
        if polylines.shape[0] == 0:  # (cells without any polyline keep F_s below)
            return features
        tokens, centre = self.polyline_tokens(polylines, polyline_mask)
        safe = torch.where(has, idx, torch.zeros_like(idx))
        rel = (centre[safe] - self.cell_xy[:, :, None]) / 30.0  # [B, H, W, N_m, 2]
        kv_m = self.kv_map(tokens)[safe] + self.kv_pos(rel)  # [B, H, W, N_m, 2C]
        cell = features.permute(0, 2, 3, 1)  # [B, H, W, C]
        kv = torch.cat([self.kv_cell(cell)[..., None, :], kv_m], -2)  # [B, H, W, 1+N_m, 2C]
        k, v = kv.unflatten(-1, (2, nh, dh)).unbind(-3)  # [B, H, W, 1+N_m, h, d]
        q = self.q(cell).unflatten(-1, (nh, dh))  # [B, H, W, h, d]
        score = torch.einsum("byxhd,byxnhd->byxhn", q, k) / math.sqrt(dh)
        keys = torch.cat([has.new_ones(b, h, w, 1), has], -1)  # [B, H, W, 1+N_m]
        score = score.masked_fill(~keys[..., None, :], float("-inf"))
        y = torch.einsum("byxhn,byxnhd->byxhd", torch.softmax(score, -1), v).flatten(-2)
        out = cell + self.out(y)
        out = torch.where(has.any(-1, keepdim=True), out, cell)  # no map: keep F_s
        return out.permute(0, 3, 1, 2).contiguous()
