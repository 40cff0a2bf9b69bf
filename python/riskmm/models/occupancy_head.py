"""Occupancy and flow prediction (paper III-B, "occupancy prediction").

Shapes (B samples, C channels, H × W fusion grid = the occupancy / flow target grid, T = 7 steps:
now and the 6 future steps at 0.5 s)::

    OccupancyHead: F_p [B, C, H, W] -> (logits O [B, T, H, W], feature F_p' [B, C, H, W])
    FlowHead:      F_p (or F_p') [B, C, H, W] -> flow [B, T-1, H, W, 2]

F_p' is the occupancy feature (two 3×3 conv + BN + ReLU on F_p); the occupancy logits are a 1×1
conv of it, and the risk map (:mod:`riskmm.models.risk_map`) attends over it. Flow is in cells,
``(Δrow, Δcol)`` from step k to k+1, as ``batch["flow"]`` (:mod:`riskmm.data.raster`). The flow
head is a small FPN: three bottom-up stages (strides 1, 2, 4), 1×1 lateral convs, a top-down path
adding the upsampled coarser level, and a 3×3 + 1×1 output on the finest level.

Losses (unweighted; ``occupancy_weight`` / ``flow_weight`` in the composition):
``occ_bce`` the mean binary cross-entropy of O against ``batch["occupancy"]``; ``occ_dice`` the
mean over samples and steps of ``1 - (2 Σ p·o + 1) / (Σ p + Σ o + 1)`` (p = σ(O), sums over the
cells; the +1 keeps an empty step finite); ``flow`` the mean over cells, steps and both
components of ``w · smooth_l1(f, f_gt)`` (β = 1 cell) with ``w = 0.5`` where the GT flow vector of
the cell is zero and ``2.0`` elsewhere (the paper's w_l, w_h).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from riskmm.config import ModelConfig
from riskmm.grid import BevGrid
from riskmm.models.islands import float32_island

OCCUPANCY_STEPS = 7
FLOW_W_LOW = 0.5  # paper w_l: cells whose GT flow is zero
FLOW_W_HIGH = 2.0  # paper w_h: moving cells
OCC_PRIOR = 0.05  # initial occupancy probability: most cells are empty


def _conv_bn_relu(c_in: int, c_out: int, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(c_in, c_out, 3, stride=stride, padding=1, bias=False),
        nn.BatchNorm2d(c_out),
        nn.ReLU(inplace=True),
    )


def occupancy_loss(logits: torch.Tensor, batch: dict) -> dict[str, torch.Tensor]:
    """``occ_bce`` and ``occ_dice`` of ``logits [B, T, H, W]`` against ``batch["occupancy"]``
    ``[B, T, H, W]`` in {0, 1} (module docstring)."""
    target = batch["occupancy"].to(logits.device, logits.dtype)
    if target.shape != logits.shape:
        raise ValueError(
            f"logits: expected the targets' shape {tuple(target.shape)}, got {tuple(logits.shape)}"
        )
    bce = F.binary_cross_entropy_with_logits(logits, target)
    p = torch.sigmoid(logits)
    inter = (p * target).sum((-2, -1))  # [B, T]
    total = p.sum((-2, -1)) + target.sum((-2, -1))
    dice = 1 - (2 * inter + 1) / (total + 1)
    return {"occ_bce": bce, "occ_dice": dice.mean()}


def flow_loss(
    flow: torch.Tensor, batch: dict, w_low: float = FLOW_W_LOW, w_high: float = FLOW_W_HIGH
) -> dict[str, torch.Tensor]:
    """``flow``: weighted smooth-L1 of ``flow [B, T-1, H, W, 2]`` against ``batch["flow"]``
    (cells; ``w_low`` where the GT vector is zero, ``w_high`` elsewhere; module docstring)."""
    target = batch["flow"].to(flow.device, flow.dtype)
    if target.shape != flow.shape:
        raise ValueError(
            f"flow: expected the targets' shape {tuple(target.shape)}, got {tuple(flow.shape)}"
        )
    still = (target == 0).all(-1, keepdim=True)  # [B, T-1, H, W, 1]
    w = torch.where(still, w_low, w_high).to(flow.dtype)
    err = F.smooth_l1_loss(flow, target, reduction="none", beta=1.0)
    return {"flow": (w * err).mean()}


class OccupancyHead(nn.Module):
    """F_p → occupancy logits O and the occupancy feature F_p' (module docstring).

    Args:
        cfg: ``channels`` (C of F_p and F_p'), ``occupancy_weight``.
        grid: the fusion / target grid.
        steps: T, now plus the future steps (7 in the paper).
        in_channels: channels of F_p (default ``cfg.channels``).
    """

    def __init__(
        self,
        cfg: ModelConfig,
        grid: BevGrid,
        *,
        steps: int = OCCUPANCY_STEPS,
        in_channels: int | None = None,
    ):
        super().__init__()
        self.cfg, self.grid, self.steps = cfg, grid, steps
        c_in, c = in_channels or cfg.channels, cfg.channels
        self.feature = nn.Sequential(_conv_bn_relu(c_in, c), _conv_bn_relu(c, c))
        self.logits = nn.Conv2d(c, steps, 1)
        nn.init.constant_(self.logits.bias, -math.log((1 - OCC_PRIOR) / OCC_PRIOR))

    @property
    def loss_weights(self) -> dict[str, float]:
        w = self.cfg.occupancy_weight
        return {"occ_bce": w, "occ_dice": w}

    def forward(self, feature: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``F_p [B, C, H, W]`` → ``(logits [B, T, H, W], F_p' [B, C, H, W])``."""
        occ_feature = self.feature(feature)
        return self.logits(occ_feature), occ_feature

    @float32_island
    def loss(self, logits: torch.Tensor, batch: dict) -> dict[str, torch.Tensor]:
        return occupancy_loss(logits, batch)


class FlowHead(nn.Module):
    """Small FPN on F_p (or F_p') → flow ``[B, T-1, H, W, 2]`` in cells (module docstring).

    Args:
        cfg: ``channels`` (C; the coarser FPN levels use 2C), ``flow_weight``.
        grid: the fusion / target grid.
        steps: T-1 flow steps (6 in the paper).
        in_channels: channels of the input feature (default ``cfg.channels``).
    """

    def __init__(
        self,
        cfg: ModelConfig,
        grid: BevGrid,
        *,
        steps: int = OCCUPANCY_STEPS - 1,
        in_channels: int | None = None,
    ):
        super().__init__()
        self.cfg, self.grid, self.steps = cfg, grid, steps
        c_in, c = in_channels or cfg.channels, cfg.channels
        self.down1 = _conv_bn_relu(c_in, c)  # stride 1
        self.down2 = _conv_bn_relu(c, 2 * c, stride=2)  # stride 2
        self.down3 = _conv_bn_relu(2 * c, 2 * c, stride=2)  # stride 4
        self.lateral1 = nn.Conv2d(c, c, 1)
        self.lateral2 = nn.Conv2d(2 * c, c, 1)
        self.lateral3 = nn.Conv2d(2 * c, c, 1)
        self.out = nn.Sequential(
            nn.Conv2d(c, c, 3, padding=1), nn.ReLU(inplace=True), nn.Conv2d(c, steps * 2, 1)
        )

    @property
    def loss_weights(self) -> dict[str, float]:
        return {"flow": self.cfg.flow_weight}

    def forward(self, feature: torch.Tensor) -> torch.Tensor:
        """``[B, C, H, W]`` → flow ``[B, T-1, H, W, 2]`` (Δrow, Δcol) in cells."""
        c1 = self.down1(feature)
        c2 = self.down2(c1)
        c3 = self.down3(c2)
        p3 = self.lateral3(c3)
        p2 = self.lateral2(c2) + F.interpolate(p3, size=c2.shape[-2:], mode="nearest")
        p1 = self.lateral1(c1) + F.interpolate(p2, size=c1.shape[-2:], mode="nearest")
        x = self.out(p1)  # [B, (T-1)·2, H, W]
        b, _, h, w = x.shape
        return x.view(b, self.steps, 2, h, w).permute(0, 1, 3, 4, 2)

    @float32_island
    def loss(self, flow: torch.Tensor, batch: dict) -> dict[str, torch.Tensor]:
        return flow_loss(flow, batch)


__all__ = [
    "FLOW_W_HIGH",
    "FLOW_W_LOW",
    "OCCUPANCY_STEPS",
    "FlowHead",
    "OccupancyHead",
    "flow_loss",
    "occupancy_loss",
]
