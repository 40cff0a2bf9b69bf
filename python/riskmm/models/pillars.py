"""LiDAR feature extraction, part 1: dynamic pillars and PillarVFE (paper Sec. III-A, PointPillars).

Every history cloud of every agent (cloud ``c = (b·A + a)·T_h + k``, in agent a's own frame) is cut
into pillars of ``voxel_size`` over ``pc_range`` without padding or a point cap
(``ops.voxelize_dynamic_batch``, DESIGN §3). Each point gets the 10 PointPillars features
``[x, y, z, r, x−x̄, y−ȳ, z−z̄, x−x_c, y−y_c, z−z_c]`` (x̄ the mean of its pillar's points, x_c the
pillar's cell centre; ``ops.point_features_dynamic``), then a shared ``Linear(10, C) +
BatchNorm1d + ReLU``; a pillar's feature is the max over its points, taken with
``torch.segment_reduce`` on the points grouped by pillar (``ops.pillar_segments``, an O(N)
counting sort), so no padded ``[M, 32, C]`` tensor is ever built. The pillars are written to a BEV
canvas per cloud ``[n, C, H_p, W_p]`` (row = y, column = x, as the grids of
``riskmm.data.raster``).

Only the *active* clouds are encoded (agent present and history frame valid); the caller gets the
canvases of those and their cloud indices, so the backbone never runs on empty frames.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn

from riskmm import ops

N_POINT_FEATURES = 10


def split_clouds(
    points: torch.Tensor, point_cloud: torch.Tensor, clouds: torch.Tensor
) -> tuple[list[torch.Tensor], torch.Tensor]:
    """The points of each cloud in ``clouds`` (ascending cloud indices), as the list
    ``voxelize_dynamic_batch`` takes, and ``[N']`` the rows of ``points`` they came from (in the
    order of their concatenation). Points of other clouds are left out."""
    order = torch.argsort(point_cloud, stable=True)
    if bool((point_cloud[1:] >= point_cloud[:-1]).all()):  # collate's layout: already grouped
        order = torch.arange(point_cloud.numel(), device=points.device)
    pc = point_cloud[order]
    sizes = (
        torch.searchsorted(pc, clouds, right=True) - torch.searchsorted(pc, clouds)
    ).tolist()  # the sizes on the host (one sync, whatever the number of clouds)
    # pc is sorted and clouds ascending: the points of the wanted clouds, cloud after cloud.
    rows = order[torch.isin(pc, clouds)]
    return list(torch.split(points[rows], sizes)), rows


def pack_clouds(
    points: torch.Tensor, point_cloud: torch.Tensor, clouds: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`split_clouds` without the host: ``(points [N', F], rank [N'])``, the points of the
    clouds in ``clouds`` (ascending) concatenated cloud after cloud (their order within a cloud
    kept) and each one's index into ``clouds``; no size leaves the device (the GPU path)."""
    order = torch.argsort(point_cloud, stable=True)
    pc = point_cloud[order]
    keep = torch.isin(pc, clouds)
    return points[order[keep]], torch.searchsorted(clouds, pc[keep])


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
        self.norm = nn.BatchNorm1d(out_channels, eps=1e-3)

    def forward(
        self, points: torch.Tensor, point_cloud: torch.Tensor, active: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        clouds = active.nonzero().squeeze(1)  # [n] the clouds to encode
        n, c = clouds.numel(), self.out_channels
        kw = dict(voxel_size=self.voxel_size, pc_range=self.pc_range)
        # coords [M, 4] (i, z, y, x) with i the index into `clouds`; pv [N'] pillar or -1.
        if points.device.type == "cpu":
            parts, _ = split_clouds(points, point_cloud, clouds)
            pts = torch.cat(parts) if parts else points[:0]
            coords, pv = ops.voxelize_dynamic_batch(parts, **kw)
        else:  # packed: each point's cloud stays on the device (no host round trip)
            pts, rank = pack_clouds(points, point_cloud, clouds)
            coords, pv = ops.voxelize_dynamic_packed(pts, rank, n, **kw)
        m = coords.shape[0]
        feats = ops.point_features_dynamic(pts, pv, coords, **kw)  # [N', 10]
        order, counts = ops.pillar_segments(pv, m)  # points grouped by pillar
        x = torch.relu(self.norm(self.linear(feats[order])))  # [N'', C]
        pillar = torch.segment_reduce(x, "max", lengths=counts, axis=0, unsafe=True)  # [M, C]
        h, w = self.grid_shape
        # Built as [n, H, W, C] (a pillar's C values are contiguous: cheap to scatter) and
        # returned as its [n, C, H, W] view in channels_last layout, which the convs prefer.
        canvas = x.new_zeros(n, h * w, c)
        coords = coords.long()
        canvas[coords[:, 0], coords[:, 2] * w + coords[:, 3]] = pillar
        return canvas.view(n, h, w, c).permute(0, 3, 1, 2), clouds
