"""LiDAR feature extraction, part 1: dynamic pillars and PillarVFE (paper Sec. III-A, PointPillars).

Every history cloud of every agent (cloud ``c = (b·A + a)·T_h + k``, in agent a's own frame) is cut
into pillars of ``voxel_size`` over ``pc_range`` without padding or a point cap (dynamic
voxelisation, DESIGN §3 ``voxelize_dynamic_batch``). Each point gets the 10 PointPillars features
``[x, y, z, r, x−x̄, y−ȳ, z−z̄, x−x_c, y−y_c, z−z_c]`` (x̄ the mean of its pillar's points, x_c the
pillar's cell centre), then a shared ``Linear(10, C) + BatchNorm1d + ReLU``; a pillar's feature is
the max over its points (``torch.scatter_reduce`` "amax": no padded [M, 32, C] tensor is ever
built), written to a BEV canvas per cloud ``[n_clouds, C, H_p, W_p]`` (row = y, column = x, as the
BEV grids of ``riskmm.data.raster``).

Only the *active* clouds are encoded (agent present and history frame valid); the caller gets the
canvases of those and their cloud indices, so the backbone never runs on empty frames.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn

from riskmm import ops

N_POINT_FEATURES = 10


def dynamic_pillars(
    points: torch.Tensor,
    point_cloud: torch.Tensor,
    n_clouds: int,
    *,
    voxel_size: Sequence[float],
    pc_range: Sequence[float],
) -> tuple[torch.Tensor, torch.Tensor]:
    """Dynamic voxelisation of a whole batch (DESIGN §3 ``voxelize_dynamic_batch``).

    Args:
        points: ``[N, F>=3]`` float32, each point in its cloud's sensor frame (m).
        point_cloud: ``[N]`` int64 cloud index in ``0 .. n_clouds-1``.

    Returns:
        ``coords [M, 4]`` int64 as (cloud, z, y, x) and ``point_voxel [N]`` int64, the pillar of
        each point or ``-1`` (outside the grid, non-finite, or cloud index out of range).

    Uses ``riskmm.ops.voxelize_dynamic_batch`` (Rust) when the package has it; otherwise the
    vectorised torch rule below, which is the same grid and cell rule as ``ops.voxelize``
    (``floor((p − min) / size)`` in float32) with pillars numbered by (cloud, z, y, x).
    """
    op = getattr(ops, "voxelize_dynamic_batch", None)
    if op is not None and points.device.type == "cpu":
        counts = torch.bincount(point_cloud.clamp(0, n_clouds - 1), minlength=n_clouds)
        order = None
        if not bool((point_cloud[1:] >= point_cloud[:-1]).all()):
            order = torch.argsort(point_cloud, stable=True)
            points = points[order]
        clouds = list(torch.split(points.contiguous(), counts.tolist()))
        coords, pv = op(clouds, voxel_size=voxel_size, pc_range=pc_range)
        coords, pv = coords.long(), pv.long()
        if order is not None:
            back = torch.empty_like(pv)
            back[order] = pv
            pv = back
        return coords, pv
    gx, gy, gz = ops.grid_size(voxel_size, pc_range)
    dev = points.device
    lo = torch.tensor(pc_range[:3], dtype=torch.float32, device=dev)
    size = torch.tensor(voxel_size, dtype=torch.float32, device=dev)
    top = torch.tensor([gx, gy, gz], dtype=torch.float32, device=dev)
    cell = torch.floor((points[:, :3].detach() - lo) / size)  # [N, 3] (x, y, z)
    ok = (
        torch.isfinite(points.detach()).all(1)
        & (cell >= 0).all(1)
        & (cell < top).all(1)
        & (point_cloud >= 0)
        & (point_cloud < n_clouds)
    )
    ci = torch.where(ok[:, None], cell, torch.zeros_like(cell)).long()
    key = ((point_cloud * gz + ci[:, 2]) * gy + ci[:, 1]) * gx + ci[:, 0]
    key = torch.where(ok, key, torch.full_like(key, -1))
    uniq, inv = torch.unique(key, return_inverse=True)
    if uniq.numel() and uniq[0] < 0:  # dropped points sort first
        uniq, inv = uniq[1:], inv - 1
    coords = torch.stack(
        [uniq // (gz * gy * gx), (uniq // (gy * gx)) % gz, (uniq // gx) % gy, uniq % gx], 1
    )
    return coords, inv


def point_features(
    points: torch.Tensor,
    point_voxel: torch.Tensor,
    coords: torch.Tensor,
    *,
    voxel_size: Sequence[float],
    pc_range: Sequence[float],
) -> torch.Tensor:
    """The 10 PointPillars features per point of a dynamic voxelisation.

    Args:
        points: ``[N, 4]`` (x, y, z, intensity) float32.
        point_voxel: ``[N]`` int64 pillar index (``>= 0``: only kept points are passed).
        coords: ``[M, 4]`` (cloud, z, y, x).

    Returns:
        ``[N, 10]`` float32 ``[x, y, z, r, x−x̄, y−ȳ, z−z̄, x−x_c, y−y_c, z−z_c]``.
    """
    m = coords.shape[0]
    xyz = points[:, :3]
    count = torch.bincount(point_voxel, minlength=m).clamp(min=1).to(points.dtype)
    mean = xyz.new_zeros(m, 3).index_add_(0, point_voxel, xyz) / count[:, None]
    size = torch.tensor(voxel_size, dtype=points.dtype, device=points.device)
    lo = torch.tensor(pc_range[:3], dtype=points.dtype, device=points.device)
    centre = (coords[:, 1:].flip(1).to(points.dtype) + 0.5) * size + lo  # [M, 3] (x, y, z)
    return torch.cat([points[:, :4], xyz - mean[point_voxel], xyz - centre[point_voxel]], 1)


class PillarVFE(nn.Module):
    """Dynamic PillarVFE: points → pillar features → BEV canvas per active cloud.

    Args:
        out_channels: C, the pillar feature channels (``ModelConfig.pfn_channels``).
        voxel_size: (x, y, z) pillar size in m (the z size spans ``pc_range``'s z).
        pc_range: (x_min, y_min, z_min, x_max, y_max, z_max) in m, each agent's own frame.

    ``forward(points [N, 4], point_cloud [N], active [n_clouds] bool) -> (canvas [n_active, C,
    H_p, W_p], clouds [n_active] int64)``: ``canvas[i]`` is cloud ``clouds[i]``'s BEV feature
    (zeros where it has no point; channels_last memory layout), ``H_p × W_p`` =
    ``ops.grid_size``'s (y, x) cells.
    """

    def __init__(
        self, out_channels: int, *, voxel_size: Sequence[float], pc_range: Sequence[float]
    ):
        super().__init__()
        self.voxel_size = tuple(float(v) for v in voxel_size)
        self.pc_range = tuple(float(v) for v in pc_range)
        gx, gy, gz = ops.grid_size(self.voxel_size, self.pc_range)
        if gz != 1:
            raise ValueError(f"voxel_size: pillars need one z cell over pc_range, got {gz}")
        self.grid_shape = (gy, gx)  # (H_p, W_p)
        self.out_channels = out_channels
        self.linear = nn.Linear(N_POINT_FEATURES, out_channels, bias=False)
        self.norm = nn.BatchNorm1d(out_channels, eps=1e-3, momentum=0.01)

    def forward(
        self, points: torch.Tensor, point_cloud: torch.Tensor, active: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        n_clouds = active.numel()
        clouds = active.nonzero().squeeze(1)  # [n_active]
        compact = torch.full((n_clouds,), -1, dtype=torch.long, device=active.device)
        compact[clouds] = torch.arange(clouds.numel(), device=active.device)
        # Points of inactive clouds (none in well-formed batches) are dropped with the rest.
        pc = compact[point_cloud.clamp(0, n_clouds - 1)]
        pc = torch.where((point_cloud >= 0) & (point_cloud < n_clouds), pc, -1)
        coords, pv = dynamic_pillars(
            points, pc, clouds.numel(), voxel_size=self.voxel_size, pc_range=self.pc_range
        )
        keep = pv >= 0
        pts, pv = points[keep], pv[keep]
        feats = point_features(pts, pv, coords, voxel_size=self.voxel_size, pc_range=self.pc_range)
        x = torch.relu(self.norm(self.linear(feats)))  # [N', C]
        m, c = coords.shape[0], self.out_channels
        pillar = x.new_zeros(m, c).scatter_reduce(
            0, pv[:, None].expand(-1, c), x, reduce="amax", include_self=False
        )  # [M, C]
        h, w = self.grid_shape
        # Built as [n, H, W, C] (a pillar's C values are contiguous: cheap to scatter) and
        # returned as its [n, C, H, W] view in channels_last layout, which the convs prefer.
        canvas = x.new_zeros(clouds.numel(), h * w, c)
        canvas[coords[:, 0], coords[:, 2] * w + coords[:, 3]] = pillar
        return canvas.view(clouds.numel(), h, w, c).permute(0, 3, 1, 2), clouds
