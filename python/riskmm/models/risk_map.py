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
from riskmm.models.islands import float32_island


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


def vehicle_frame_offsets(centres: torch.Tensor, pose: torch.Tensor) -> torch.Tensor:
    """``[N, H·W, 2]`` each cell centre ``centres [H·W, 2]`` in the own frame of each vehicle at
    ``pose [N, 3]`` (x forward along its heading, y left; m)."""
    d = centres[None] - pose[:, None, :2]
    c, s = pose[:, 2, None].cos(), pose[:, 2, None].sin()
    return torch.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], -1)


def carry_map(
    risk_map: torch.Tensor, grid: BevGrid, veh_xy: torch.Tensor, veh_yaw: torch.Tensor
) -> torch.Tensor:
    """A fixed map ``[H, W]`` / ``[H·W]`` (ego frame of a vehicle at the origin heading +x)
    carried to vehicles at ``veh_xy [B, V, 2]``, ``veh_yaw [B, V]`` (ego frame): ``[B, V, H·W]``,
    each row the map read (bilinearly, zero outside the grid) at every cell centre expressed in
    that vehicle's own frame, renormalised to sum to 1 (the map itself where a row's mass all
    fell outside). For the ego (origin, yaw 0) the row is the map."""
    h, w = grid.shape
    m = risk_map.reshape(1, 1, h, w).to(veh_xy.dtype)
    b, v = veh_xy.shape[:2]
    centres = cell_centres(grid, veh_xy.dtype, veh_xy.device)
    pose = torch.cat([veh_xy, veh_yaw[..., None].to(veh_xy.dtype)], -1).reshape(b * v, 3)
    own = vehicle_frame_offsets(centres, pose)  # [B·V, H·W, 2]
    u = (own[..., 0] - grid.x_min) / (grid.x_max - grid.x_min) * 2 - 1
    t = (own[..., 1] - grid.y_min) / (grid.y_max - grid.y_min) * 2 - 1
    loc = torch.stack([u, t], -1)[None]  # [1, B·V, H·W, 2]
    out = nn.functional.grid_sample(m, loc, mode="bilinear", align_corners=False)[0, 0]
    total = out.sum(-1, keepdim=True)
    flat = m.reshape(1, h * w)
    out = torch.where(total > 1e-12, out / total.clamp(min=1e-12), flat.expand_as(out))
    return out.reshape(b, v, h * w)


GEOMETRY_SCALE = 20.0  # m
GEOMETRY_DIM = 5


def geometry_features(offsets: torch.Tensor) -> torch.Tensor:
    """``[..., 2]`` own-frame offsets (m) -> ``[..., 5]``: ``x/s, y/s, (x/s)², (y/s)²,
    exp(-|p|/s)`` with ``s = GEOMETRY_SCALE``: the W_r-weighted mean of these says where the
    vehicle looks (ahead / behind, left / right), how spread out, and how close."""
    p = offsets / GEOMETRY_SCALE
    return torch.cat([p, p.square(), torch.exp(-p.norm(dim=-1, keepdim=True))], -1)


class RiskMap(nn.Module):
    """Eq. 3 (module docstring).

    Args:
        channels: C of the feature map.
        heads: attention heads (must divide C).
        grid: the feature's BEV grid (``cfg.data.bev_grid()``).
        feature: ``"residual"`` (F_r = LayerNorm(F_v + attention), the paper) or ``"attention"``
            (F_r = LayerNorm(attention): the scene reaches F_r through W_r alone).
        context: width of an optional per-vehicle context vector (heading, speed, command)
            added to each query through a linear map (0: none, the paper).
        geometry: also return the W_r-weighted mean of :func:`geometry_features` of every cell
            in the vehicle's own frame (``[ΣV, 5]``; where the vehicle looks).

    ``forward(feature [B, C, H, W], veh_xy [B, V, 2] (ego frame, m), veh_mask [B, V] bool,
    veh_yaw [B, V] | None, context [B, V, k] | None) -> (F_r [ΣV, C], W_r [ΣV, H·W],
    geometry [ΣV, 5] | None)``.

    ``override`` (an attribute, for the ablations "does the plan depend on the map / read the
    scene through it?"): None (default) is the learned map; ``"uniform"`` replaces every head's
    weights by the uniform distribution over the cells, so F_r becomes what the mean of the scene
    gives; a tensor ``[H, W]`` or ``[H·W]`` (a map in the ego frame of a vehicle at the origin
    heading +x, e.g. the mean learned ego map over the train split) replaces every head's
    weights of every vehicle by that map carried to the vehicle's pose (:func:`carry_map`): a map
    that ignores the scene but sits where maps usually sit.
    """

    def __init__(
        self,
        channels: int,
        heads: int,
        grid: BevGrid,
        *,
        feature: str = "residual",
        context: int = 0,
        geometry: bool = False,
    ):
        super().__init__()
        if channels % heads:
            raise ValueError(f"heads: must divide channels ({channels}), got {heads}")
        if feature not in ("residual", "attention"):
            raise ValueError(f"feature: expected 'residual' or 'attention', got {feature!r}")
        self.grid = grid
        self.channels, self.heads = channels, heads
        self.feature, self.geometry = feature, bool(geometry)
        self.override: str | None = None
        self.pos = PositionEmbedding(channels, grid)
        self.attn = nn.MultiheadAttention(channels, heads, batch_first=True)
        self.norm = nn.LayerNorm(channels)
        self.context = nn.Linear(context, channels) if context else None
        self.register_buffer("centres", cell_centres(grid), persistent=False)  # [H·W, 2]

    def _attend(self, queries, keys, values, fixed=None):
        """Multi-head attention with nn.MultiheadAttention's parameters, computed explicitly so
        the weights can be overridden: ``[B, V, C], [B, N, C], [B, N, C] -> out [B, V, C],
        weights [B, V, N]`` (mean over heads). ``fixed [B, V, N]``: every head's weights (the
        override by a given map)."""
        b, v, c = queries.shape
        n, h = keys.shape[1], self.heads
        wq, wk, wv = self.attn.in_proj_weight.chunk(3)
        bq, bk, bv = self.attn.in_proj_bias.chunk(3)
        q = nn.functional.linear(queries, wq, bq).view(b, v, h, c // h).transpose(1, 2)
        k = nn.functional.linear(keys, wk, bk).view(b, n, h, c // h).transpose(1, 2)
        val = nn.functional.linear(values, wv, bv).view(b, n, h, c // h).transpose(1, 2)
        if fixed is not None:
            w = fixed[:, None].to(q.dtype).expand(b, h, v, n)
        elif self.override == "uniform":
            w = q.new_full((b, h, v, n), 1.0 / n)
        elif self.override is None:
            w = torch.softmax(q @ k.transpose(-1, -2) / math.sqrt(c // h), -1)  # [B, h, V, N]
        else:
            raise ValueError(
                f"override: expected None, 'uniform' or a map tensor, got {self.override!r}"
            )
        out = (w @ val).transpose(1, 2).reshape(b, v, c)
        return self.attn.out_proj(out), w.mean(1)

    @float32_island  # positions, softmax over the cells (riskmm.models.islands)
    def forward(
        self,
        feature: torch.Tensor,
        veh_xy: torch.Tensor,
        veh_mask: torch.Tensor,
        veh_yaw: torch.Tensor | None = None,
        context: torch.Tensor | None = None,
    ):
        b, c, h, w = feature.shape
        if (h, w) != self.grid.shape or c != self.channels:
            raise ValueError(
                f"feature: expected [B, {self.channels}, {self.grid.height}, {self.grid.width}], "
                f"got {tuple(feature.shape)}"
            )
        cells = feature.flatten(2).transpose(1, 2)  # [B, H·W, C]
        centres = self.centres.to(feature.dtype)
        keys = cells + self.pos(centres)[None]
        f_v = sample_cells(feature, veh_xy, self.grid)  # [B, V, C]
        queries = f_v + self.pos(veh_xy.to(feature.dtype))
        if self.context is not None:
            if context is None:
                raise ValueError("context: this risk map reads a per-vehicle context")
            queries = queries + self.context(context.to(feature.dtype))
        fixed = None
        if torch.is_tensor(self.override):
            if veh_yaw is None:
                raise ValueError("veh_yaw: a fixed risk map is carried to each vehicle's pose")
            fixed = carry_map(self.override, self.grid, veh_xy, veh_yaw)
        out, weights = self._attend(queries, keys, cells, fixed)  # [B, V, C], [B, V, H·W]
        f_r = self.norm(f_v + out) if self.feature == "residual" else self.norm(out)
        mask = veh_mask.bool()
        w_r = weights[mask]
        geom = None
        if self.geometry:
            if veh_yaw is None:
                raise ValueError("veh_yaw: the risk map's geometry needs the vehicles' headings")
            pose = torch.cat([veh_xy, veh_yaw[..., None]], -1)[mask].to(feature.dtype)
            phi = geometry_features(vehicle_frame_offsets(centres, pose))  # [ΣV, H·W, 5]
            geom = (w_r[:, None, :] @ phi)[:, 0]  # [ΣV, 5]
        return f_r[mask], w_r, geom


__all__ = [
    "GEOMETRY_DIM",
    "PositionEmbedding",
    "RiskMap",
    "carry_map",
    "cell_centres",
    "geometry_features",
    "sample_cells",
    "vehicle_frame_offsets",
]
