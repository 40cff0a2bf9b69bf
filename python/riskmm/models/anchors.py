"""Anchors of the detection head and the box encoding between anchors and boxes (paper III-A).

Anchor grid: one anchor per BEV cell centre, class size and yaw (OpenCOOD's PointPillars: each
class size of ``ModelConfig.anchor_sizes`` at the yaws ``anchor_yaws``, 0 and 90 degrees). Anchor
``a = size_index · n_yaws + yaw_index``, so the class of anchor ``a`` is ``a // n_yaws``. The grid
is the fusion / target grid (:class:`riskmm.data.raster.BevGrid`: row ``i`` along y, column ``j``
along x, centre ``(x_min + (j+½)·res, y_min + (i+½)·res)``). Head outputs are laid out
``[B, n_anchor·K, H, W]`` and the *flat anchor index* is ``a·H·W + i·W + j`` (the row of
``anchors.reshape(-1, 7)``).

Boxes are ``(x, y, z, l, w, h, yaw)`` in the ego frame (m, rad; z the box centre). Encoding as
SECOND / OpenCOOD (``diag = sqrt(l_a² + w_a²)``)::

    dx = (x - x_a) / diag,  dy = (y - y_a) / diag,  dz = (z - z_a) / h_a,
    dl = log(l / l_a),      dw = log(w / w_a),      dh = log(h / h_a),   dyaw = yaw - yaw_a.

The yaw residual is regressed through the sin-difference (:func:`add_sin_difference`), which is
blind to a half turn; the direction classifier (2 bins of width π, offset :data:`DIR_OFFSET`)
supplies it (:func:`direction_target`, :func:`apply_direction`).
"""

from __future__ import annotations

import math

import torch

from riskmm.frames import box7_to_5
from riskmm.grid import BevGrid

#: Start of direction bin 0 (OpenCOOD's ``dir_offset``): bins are [π/4, 5π/4) and [5π/4, 9π/4),
#: so neither anchor yaw (0, π/2) sits on a bin edge.
DIR_OFFSET = math.pi / 4
DIR_BINS = 2
#: Largest decoded size residual: boxes at most e^8 ≈ 3000 times their anchor.
MAX_LOG_SIZE = 8.0


def make_anchors(
    grid: BevGrid,
    sizes: tuple[tuple[float, float, float], ...],
    z: tuple[float, ...],
    yaws: tuple[float, ...],
) -> torch.Tensor:
    """Anchors ``[n_anchor, H, W, 7]`` float32 (x, y, z, l, w, h, yaw), ego frame, m / rad, with
    ``n_anchor = len(sizes) · len(yaws)`` ordered size-major (module docstring)."""
    if len(z) != len(sizes):
        raise ValueError(f"z: needs one entry per anchor size ({len(sizes)}), got {len(z)}")
    h, w = grid.shape
    r = grid.resolution
    xs = grid.x_min + (torch.arange(w, dtype=torch.float64) + 0.5) * r
    ys = grid.y_min + (torch.arange(h, dtype=torch.float64) + 0.5) * r
    cy, cx = torch.meshgrid(ys, xs, indexing="ij")  # [H, W]
    out = []
    for (length, width, height), zc in zip(sizes, z, strict=True):
        for yaw in yaws:
            a = torch.empty(h, w, 7, dtype=torch.float64)
            a[..., 0], a[..., 1] = cx, cy
            a[..., 2:7] = torch.tensor([zc, length, width, height, yaw], dtype=torch.float64)
            out.append(a)
    return torch.stack(out).float()


def encode_boxes(boxes: torch.Tensor, anchors: torch.Tensor) -> torch.Tensor:
    """Residuals ``[..., 7]`` of ``boxes [..., 7]`` w.r.t. ``anchors [..., 7]`` (module
    docstring; the yaw residual is the plain difference, not wrapped)."""
    xa, ya, za, la, wa, ha, ra = anchors.unbind(-1)
    xg, yg, zg, lg, wg, hg, rg = boxes.unbind(-1)
    diag = torch.sqrt(la**2 + wa**2)
    return torch.stack(
        [
            (xg - xa) / diag,
            (yg - ya) / diag,
            (zg - za) / ha,
            torch.log(lg / la),
            torch.log(wg / wa),
            torch.log(hg / ha),
            rg - ra,
        ],
        -1,
    )


def decode_boxes(residuals: torch.Tensor, anchors: torch.Tensor) -> torch.Tensor:
    """Boxes ``[..., 7]`` from ``residuals [..., 7]`` and ``anchors [..., 7]`` (the inverse of
    :func:`encode_boxes`; the yaw is ``yaw_a + dyaw``, before :func:`apply_direction`). Log-size
    residuals are capped at :data:`MAX_LOG_SIZE` so an untrained head gives finite boxes."""
    xa, ya, za, la, wa, ha, ra = anchors.unbind(-1)
    dx, dy, dz, dl, dw, dh, dr = residuals.unbind(-1)
    dl, dw, dh = (d.clamp(max=MAX_LOG_SIZE) for d in (dl, dw, dh))
    diag = torch.sqrt(la**2 + wa**2)
    return torch.stack(
        [
            xa + dx * diag,
            ya + dy * diag,
            za + dz * ha,
            la * torch.exp(dl),
            wa * torch.exp(dw),
            ha * torch.exp(dh),
            ra + dr,
        ],
        -1,
    )


def add_sin_difference(
    pred: torch.Tensor, target: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """SECOND's sin-difference: replaces the yaw residuals (last entry of ``[..., 7]``) by
    ``sin(p)·cos(t)`` and ``cos(p)·sin(t)``, so that their difference is ``sin(p - t)``: a
    smooth-L1 on the pair then penalises the yaw error modulo π."""
    p, t = pred[..., 6:7], target[..., 6:7]
    pred = torch.cat([pred[..., :6], torch.sin(p) * torch.cos(t)], -1)
    target = torch.cat([target[..., :6], torch.cos(p) * torch.sin(t)], -1)
    return pred, target


def limit_period(val: torch.Tensor, offset: float = 0.5, period: float = math.pi) -> torch.Tensor:
    """``val`` wrapped into ``[-offset·period, (1 - offset)·period)``."""
    return val - torch.floor(val / period + offset) * period


def direction_target(yaw: torch.Tensor) -> torch.Tensor:
    """Direction bin (int64, 0 or 1) of box yaws: ``floor(((yaw - DIR_OFFSET) mod 2π) / π)``."""
    rot = limit_period(yaw - DIR_OFFSET, 0.0, 2 * math.pi)
    return torch.floor(rot / (2 * math.pi / DIR_BINS)).long().clamp(0, DIR_BINS - 1)


def apply_direction(yaw: torch.Tensor, direction: torch.Tensor) -> torch.Tensor:
    """Yaw moved by a multiple of π into the half turn of bin ``direction`` (0 or 1), then
    wrapped to ``[-π, π)``: the decoded box's heading."""
    rot = limit_period(yaw - DIR_OFFSET, 0.0, math.pi)
    out = rot + DIR_OFFSET + math.pi * direction.to(yaw.dtype)
    return limit_period(out, 0.5, 2 * math.pi)


def bev(boxes: torch.Tensor) -> torch.Tensor:
    """``[..., 7]`` (x, y, z, l, w, h, yaw) → ``[..., 5]`` (x, y, l, w, yaw) for the BEV ops."""
    return box7_to_5(boxes)


__all__ = [
    "DIR_BINS",
    "DIR_OFFSET",
    "add_sin_difference",
    "apply_direction",
    "bev",
    "decode_boxes",
    "direction_target",
    "encode_boxes",
    "limit_period",
    "make_anchors",
]
