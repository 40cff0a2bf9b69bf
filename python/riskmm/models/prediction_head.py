"""Trajectory prediction head (paper III-A, "auxiliary cooperative prediction"): per-anchor
position offsets for each future step, accumulated from the detected box centre into a
trajectory.

Shapes (B samples, C channels, H × W fusion grid, n_a anchors per cell, N = n_a·H·W, S = 6 future
steps at 0.5 s; anchors as :mod:`riskmm.models.anchors`)::

    forward(F_p [B, C, H, W]) -> offsets [B, n_a·S·2, H, W]   metres, ego frame at t;
                                                             channel = (a·S + s)·2 + xy
    trajectory_k = centre + Σ_{s <= k} offset_s               [.., S, 2], ego frame, m

``centre`` is the anchor's decoded box centre (the detection head's regression, detached so the
prediction loss does not move the boxes). Loss (``pred``): on the positive anchors of the detection
targets, the squared L2 distance between the accumulated trajectory and the assigned GT's
``gt_future``, averaged over the valid steps (``gt_future_valid``), in m².
"""

from __future__ import annotations

import torch
from torch import nn

from riskmm.config import ModelConfig
from riskmm.grid import BevGrid
from riskmm.models.anchors import decode_boxes, make_anchors
from riskmm.models.detection_head import (
    DetectionTargets,
    assign_targets,
    flatten_anchor_maps,
)
from riskmm.models.islands import float32_island

FUTURE_STEPS = 6


def accumulate(centres: torch.Tensor, offsets: torch.Tensor) -> torch.Tensor:
    """Trajectories ``[..., S, 2]`` = ``centres [..., 2]`` + cumulative sum of ``offsets
    [..., S, 2]`` over the steps."""
    return centres[..., None, :] + torch.cumsum(offsets, dim=-2)


class PredictionHead(nn.Module):
    """Two convolutions (3×3 + ReLU, 1×1) on F_p → per-anchor offsets for ``steps`` future steps
    (module docstring for shapes and the loss).

    Args:
        cfg: anchors and assignment settings (shared with :class:`DetectionHead`).
        grid: the fusion grid.
        steps: future steps S (the data's ``future``, 6 in the paper).
        in_channels: channels of F_p (default ``cfg.channels``).
    """

    def __init__(
        self,
        cfg: ModelConfig,
        grid: BevGrid,
        *,
        steps: int = FUTURE_STEPS,
        in_channels: int | None = None,
    ):
        super().__init__()
        self.cfg, self.grid, self.steps = cfg, grid, steps
        c = in_channels or cfg.channels
        self.n_anchor = cfg.num_anchors
        self.conv = nn.Sequential(nn.Conv2d(c, c, 3, padding=1), nn.ReLU(inplace=True))
        self.offsets = nn.Conv2d(c, self.n_anchor * steps * 2, 1)
        nn.init.normal_(self.offsets.weight, std=1e-3)
        nn.init.zeros_(self.offsets.bias)
        h, w = grid.shape
        n_yaw = len(cfg.anchor_yaws)
        anchors = make_anchors(grid, cfg.anchor_sizes, cfg.anchor_z, cfg.anchor_yaws)
        cls = torch.arange(self.n_anchor) // n_yaw
        self.register_buffer("anchors", anchors.reshape(-1, 7), persistent=False)  # [N, 7]
        self.register_buffer("anchor_class", cls.repeat_interleave(h * w), persistent=False)

    @property
    def loss_weights(self) -> dict[str, float]:
        return {"pred": self.cfg.pred_weight}

    def forward(self, feature: torch.Tensor) -> torch.Tensor:
        """``F_p [B, C, H, W]`` → offsets ``[B, n_a·S·2, H, W]`` (m)."""
        return self.offsets(self.conv(feature))

    def anchor_offsets(self, offsets: torch.Tensor) -> torch.Tensor:
        """``[B, n_a·S·2, H, W]`` → ``[B, N, S, 2]`` in flat anchor order."""
        flat = flatten_anchor_maps(offsets, self.n_anchor)  # [B, N, S·2]
        return flat.view(*flat.shape[:2], self.steps, 2)

    @float32_island
    def loss(
        self,
        out: torch.Tensor,
        det_out: dict,
        batch: dict,
        targets: DetectionTargets | None = None,
    ) -> dict[str, torch.Tensor]:
        """``pred``: mean L2 distance (m) of the accumulated trajectories of positive anchors
        to their GT's ``gt_future`` over valid steps (the paper's L2 loss; the distance rather
        than its square keeps the term at the detection terms' scale: an untrained head is off
        by tens of m² at 3 s, which drowned the detection gradient). ``det_out``: the detection
        head's forward output (its box residuals give the centres); ``targets``: precomputed
        ``DetectionHead.targets(batch)`` (recomputed when None)."""
        if targets is None:
            targets = assign_targets(
                self.anchors,
                self.anchor_class,
                batch["gt_boxes"],
                batch["gt_classes"],
                batch["gt_mask"],
                self.cfg.pos_iou,
                self.cfg.neg_iou,
                self.grid,
            )
        pos = targets.positive  # [B, N]
        b_idx, a_idx = torch.nonzero(pos, as_tuple=True)
        off = self.anchor_offsets(out)[b_idx, a_idx]  # [P, S, 2]
        residuals = flatten_anchor_maps(det_out["box"], self.n_anchor)[b_idx, a_idx]
        centres = decode_boxes(residuals.detach(), self.anchors[a_idx])[:, :2]
        traj = accumulate(centres, off)
        g_idx = targets.gt_index[b_idx, a_idx]
        gt = batch["gt_future"].to(traj.device, traj.dtype)[b_idx, g_idx]  # [P, S, 2]
        valid = batch["gt_future_valid"].to(traj.device)[b_idx, g_idx].to(traj.dtype)  # [P, S]
        err = (((traj - gt) ** 2).sum(-1) + 1e-18).sqrt() * valid  # eps: finite grad at 0
        return {"pred": err.sum() / valid.sum().clamp(min=1)}

    @torch.no_grad()
    @float32_island  # trajectories in metres (riskmm.models.islands)
    def decode(self, offsets: torch.Tensor, detections: list[dict]) -> list[dict]:
        """Adds ``future [K, S, 2]`` (ego frame, m) to each sample's detection dict (from
        ``DetectionHead.decode``): its offsets accumulated from the detected box centre. The
        dicts are updated in place and returned."""
        per_anchor = self.anchor_offsets(offsets)  # [B, N, S, 2]
        for b, det in enumerate(detections):
            off = per_anchor[b, det["anchor_index"]]
            det["future"] = accumulate(det["boxes"][:, :2].to(off.dtype), off)
        return detections


__all__ = ["FUTURE_STEPS", "PredictionHead", "accumulate"]
