"""Warping shared features into the ego frame (paper Sec. III-A "V2X metadata sharing"; DESIGN §6).

``warp_to_ego(features, agent_to_ego, grid)``: every agent's BEV feature lies on ``grid`` in its
own frame (cell (i, j) centred at ``(x_min + (j+½)·res, y_min + (i+½)·res)``); the output puts
the value at agent a's cell centre p at the ego-frame point ``agent_to_ego[a]·p`` (z = 0 plane),
i.e. ego cell q samples the agent's feature at ``agent_to_ego[a]⁻¹·q``, bilinearly, zeros outside
(``torch.nn.functional.grid_sample``, ``align_corners=False``, so normalised ±1 are the grid's
outer edges and cell centres map to cell centres). Pose noise and delay reach the model only
through these poses and the stale frames the data gives.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from riskmm.grid import BevGrid
from riskmm.models.islands import float32_island


def ego_to_agent_affine(agent_to_ego: torch.Tensor, grid: BevGrid) -> torch.Tensor:
    """``[..., 2, 3]`` affine in grid_sample's normalised coordinates mapping an ego-grid point to
    the agent-grid point it samples (float64 maths, returned as float32)."""
    inv = torch.linalg.inv(agent_to_ego.double())  # ego -> agent
    rot, trans = inv[..., :2, :2], inv[..., :2, 3]  # planar part, z = 0
    # Metric (x, y) = S⁻¹ (n − o): normalised n = S·x + o with S = diag(2/Wr, 2/Hr).
    sx = 2.0 / (grid.x_max - grid.x_min)
    sy = 2.0 / (grid.y_max - grid.y_min)
    s = torch.tensor([sx, sy], dtype=torch.float64, device=agent_to_ego.device)
    o = torch.tensor(
        [-1.0 - sx * grid.x_min, -1.0 - sy * grid.y_min],
        dtype=torch.float64,
        device=agent_to_ego.device,
    )
    # n_a = S (R S⁻¹ (n_e − o) + t) + o = A n_e + c
    a = s[:, None] * rot / s[None, :]
    c = s * trans + o - (a @ o[:, None]).squeeze(-1)
    return torch.cat([a, c[..., None]], -1).float()


@float32_island  # the sampling grid in float32 (riskmm.models.islands)
def warp_to_ego(features: torch.Tensor, agent_to_ego: torch.Tensor, grid: BevGrid) -> torch.Tensor:
    """``features [B, A, C, H, W]`` (each agent's frame) → ``[B, A, C, H, W]`` in the ego frame.

    Args:
        features: BEV features on ``grid`` (H = grid.height rows along y, W = grid.width along x).
        agent_to_ego: ``[B, A, 4, 4]`` agent frame → ego frame (m).
        grid: the BEV grid of the features (the same extent in every agent's frame).
    """
    b, a, c, h, w = features.shape
    if (h, w) != grid.shape:
        raise ValueError(f"features: grid is {grid.shape} (H, W), features have {(h, w)}")
    if agent_to_ego.shape != (b, a, 4, 4):
        raise ValueError(f"agent_to_ego: expected {(b, a, 4, 4)}, got {tuple(agent_to_ego.shape)}")
    theta = ego_to_agent_affine(agent_to_ego, grid).to(features.dtype).reshape(b * a, 2, 3)
    flat = features.reshape(b * a, c, h, w)
    sample_at = F.affine_grid(theta, [b * a, c, h, w], align_corners=False)
    out = F.grid_sample(flat, sample_at, mode="bilinear", padding_mode="zeros", align_corners=False)
    return out.view(b, a, c, h, w)


@float32_island  # point coordinates in float32 (riskmm.models.islands)
def project_points_to_ego(
    points: torch.Tensor, point_cloud: torch.Tensor, agent_to_ego: torch.Tensor, history: int
) -> torch.Tensor:
    """The point-level alternative to :func:`warp_to_ego` (``model.project_first``, OpenCOOD's
    ``proj_first``): every point moved from its agent's frame into the ego frame.

    Args:
        points: ``[N, F]`` (x, y, z, …) in each cloud's agent frame; columns past 3 are kept.
        point_cloud: ``[N]`` int64 cloud of each point, ``(b·A + a)·T_h + k`` (collate's layout).
        agent_to_ego: ``[B, A, 4, 4]`` agent frame → ego frame.
        history: T_h, the frames per agent.

    Returns ``[N, F]``: ``x' = R x + t`` of the point's agent a in sample b.
    """
    if points.ndim != 2 or points.shape[1] < 3:
        raise ValueError(f"points: expected [N, F >= 3], got {tuple(points.shape)}")
    if point_cloud.shape != points.shape[:1]:
        raise ValueError(
            f"point_cloud: expected [{points.shape[0]}], got {tuple(point_cloud.shape)}"
        )
    tf = agent_to_ego.reshape(-1, 4, 4).to(points.dtype)
    agent = torch.div(point_cloud, history, rounding_mode="floor")
    lo, hi = torch.aminmax(agent) if agent.numel() else (0, 0)  # one reduction, one sync
    if int(lo) < 0 or int(hi) >= tf.shape[0]:
        raise ValueError("point_cloud: cloud index outside the batch's agents x history frames")
    rot, trans = tf[:, :3, :3], tf[:, :3, 3]
    xyz = torch.einsum("nij,nj->ni", rot[agent], points[:, :3]) + trans[agent]
    return torch.cat([xyz, points[:, 3:]], 1)
