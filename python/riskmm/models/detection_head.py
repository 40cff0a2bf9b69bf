"""Detection head (paper III-A, "auxiliary cooperative detection"): per-anchor class score, box
residuals and direction bin from F_p, trained with focal + smooth-L1 + cross-entropy losses and
decoded with rotated NMS.

Shapes (B samples, C channels, H × W fusion grid, n_a = ``cfg.num_anchors`` anchors per cell,
N = n_a·H·W anchors per sample; anchor layout and encoding in :mod:`riskmm.models.anchors`)::

    forward(F_p [B, C, H, W]) -> dict(cls [B, n_a, H, W]      one logit per anchor (its size
                                                             gives the class),
                                      box [B, n_a·7, H, W]    residuals (dx, dy, dz, dl, dw, dh,
                                                             dyaw), channel = a·7 + k,
                                      dir [B, n_a·2, H, W]    direction logits, channel = a·2 + k)
    loss(out, batch) -> dict(det_cls, det_box, det_dir)      unweighted; :attr:`loss_weights`
    decode(out) -> per sample dict(boxes [K, 7], scores [K], labels [K], anchor_index [K])

Target assignment (:func:`assign_targets`): per sample, BEV rotated IoU (``ops.box_iou_bev``)
between every anchor and the sample's GT boxes *of the anchor's class* (other classes count as
IoU 0); an anchor is positive if its best IoU is ``>= pos_iou`` or it is the best anchor of some
GT (IoU > 0), negative if its best IoU is ``< neg_iou`` and it is not such a best anchor, ignored
otherwise. Losses: sigmoid focal loss (``focal_alpha``, ``focal_gamma``) over positives and
negatives, smooth-L1 (β = 1/9, SECOND's σ = 3) on the residuals of positives with the
sin-difference on the yaw, cross-entropy of the direction bin on positives; each a sum over the
batch divided by the batch's number of positives (at least 1).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from riskmm.config import ModelConfig
from riskmm.errors import NonFiniteError
from riskmm.grid import BevGrid
from riskmm.models.anchors import (
    DIR_BINS,
    add_sin_difference,
    apply_direction,
    bev,
    decode_boxes,
    direction_target,
    encode_boxes,
    make_anchors,
)
from riskmm.models.islands import float32_island
from riskmm.ops.geometry import box_iou_bev, nms_bev

SMOOTH_L1_BETA = 1.0 / 9.0
CLS_PRIOR = 0.01  # initial anchor score (RetinaNet): keeps the early focal loss and NMS sane
# Pairs whose bounding circles are further apart than this (m) skip the exact IoU (it is 0): a
# margin far above the float64 rounding of the gap, so no overlapping pair is ever skipped.
_CIRCLE_MARGIN = 0.05


@dataclass
class DetectionTargets:
    """Per-anchor training targets of a batch (N = n_a·H·W flat anchors, see anchors module).

    labels [B, N] int64: 1 positive, 0 negative, -1 ignored; gt_index [B, N] int64: row of
    ``batch["gt_boxes"][b]`` assigned to a positive anchor (-1 elsewhere); box [B, N, 7]: encoded
    residual targets (0 where not positive); dir [B, N] int64: direction bin (0 where not
    positive)."""

    labels: torch.Tensor
    gt_index: torch.Tensor
    box: torch.Tensor
    dir: torch.Tensor

    @property
    def positive(self) -> torch.Tensor:
        return self.labels == 1


@torch.no_grad()
def assign_targets(
    anchors: torch.Tensor,
    anchor_class: torch.Tensor,
    gt_boxes: torch.Tensor,
    gt_classes: torch.Tensor,
    gt_mask: torch.Tensor,
    pos_iou: float,
    neg_iou: float,
    grid: BevGrid | None = None,
) -> DetectionTargets:
    """Targets of flat ``anchors [N, 7]`` (class ``anchor_class [N]``) for ``gt_boxes [B, G, 7]``
    with ``gt_classes [B, G]`` and ``gt_mask [B, G]`` (module docstring for the rule).

    With ``grid`` (the anchors are :func:`make_anchors` of it, flattened), the IoU is computed
    only for anchors whose cell lies within reach of some GT box (centre distance below the sum of
    the half diagonals); the others cannot overlap a GT and are negatives.

    The whole batch is assigned at once, without a loop over samples or boxes: the candidate
    anchors of every sample, one aligned IoU call over each candidate × its sample's GT boxes,
    and the per-anchor and per-GT maxima on a ``[B, M_max, G]`` table padded with -1 (below any
    IoU, so padding never wins a maximum; pairs whose bounding circles do not meet hold IoU 0). A
    constant number of host syncs, whatever the number of samples or boxes.

    Raises :class:`riskmm.errors.NonFiniteError` (a ValueError) for a real box (``gt_mask``) with
    a non-finite x, y, length, width or yaw, ValueError for a negative length or width, both
    naming ``gt_boxes``; padding rows are never read."""
    b_n, n = gt_boxes.shape[0], anchors.shape[0]
    dev, dtype = anchors.device, anchors.dtype
    labels = torch.zeros(b_n, n, dtype=torch.int64, device=dev)
    gt_index = torch.full((b_n, n), -1, dtype=torch.int64, device=dev)
    box = torch.zeros(b_n, n, 7, dtype=dtype, device=dev)
    direction = torch.zeros(b_n, n, dtype=torch.int64, device=dev)
    out = DetectionTargets(labels, gt_index, box, direction)
    g_n = gt_boxes.shape[1]
    if b_n == 0 or n == 0 or g_n == 0:
        return out
    valid = gt_mask.to(dev).bool()  # [B, G]
    gt = gt_boxes.to(dev, dtype)  # [B, G, 7]
    gt_cls = gt_classes.to(dev)
    _check_real_boxes(gt, valid)
    # Candidates [B, N]: (sample, anchor) pairs to test, in flat anchor order per sample.
    cand_b, cand_a = _candidates(anchors, gt, valid, grid).nonzero(as_tuple=True)
    k = cand_b.numel()
    if k == 0:
        return out
    per_sample = torch.bincount(cand_b, minlength=b_n)
    slot = torch.arange(k, device=dev) - (torch.cumsum(per_sample, 0) - per_sample)[cand_b]
    m_max = int(per_sample.max())
    # One aligned IoU call over the pairs (candidate, real GT box of its sample) whose bounding
    # circles meet (with a margin; in float64, so the margin dwarfs the rounding at any
    # coordinate below ~1e12 m); the other pairs cannot overlap: IoU 0.
    a64, g64 = anchors.to(torch.float64), gt.to(torch.float64)
    radius = 0.5 * torch.hypot(a64[:, 3], a64[:, 4])
    gt_radius = 0.5 * torch.hypot(g64[..., 3], g64[..., 4])  # [B, G]
    gap = torch.hypot(
        a64[cand_a, None, 0] - g64[cand_b, :, 0], a64[cand_a, None, 1] - g64[cand_b, :, 1]
    ) - (radius[cand_a, None] + gt_radius[cand_b])  # [K, G]
    meet = valid[cand_b] & (gap <= _CIRCLE_MARGIN)
    pair_k, pair_g = meet.nonzero(as_tuple=True)
    pb, pa = cand_b[pair_k], cand_a[pair_k]
    iou_p = box_iou_bev(bev(anchors[pa]), bev(gt[pb, pair_g]), aligned=True).to(dtype)
    iou_p = torch.where(anchor_class[pa] == gt_cls[pb, pair_g], iou_p, torch.zeros_like(iou_p))
    iou = torch.full((b_n, m_max, g_n), -1.0, dtype=dtype, device=dev)
    iou[cand_b, slot] = torch.where(valid[cand_b], 0.0, -1.0).to(dtype)  # skipped pairs: 0
    iou[pb, slot[pair_k], pair_g] = iou_p
    best_iou, best_gt = iou.max(2)  # per candidate [B, M_max]
    lab = torch.full((b_n, m_max), -1, dtype=torch.int64, device=dev)
    lab[best_iou < neg_iou] = 0
    lab[(best_iou >= pos_iou) & (best_iou > 0)] = 1
    # Every GT keeps its best anchor, even below pos_iou (a GT between anchors, rotated).
    gt_best_iou, gt_best_anchor = iou.max(1)  # per GT [B, G] (padded GTs: -1)
    hb, hg = (gt_best_iou > 0).nonzero(as_tuple=True)
    lab[hb, gt_best_anchor[hb, hg]] = 1
    best_gt[hb, gt_best_anchor[hb, hg]] = hg
    lab_k, gt_k = lab[cand_b, slot], best_gt[cand_b, slot]  # back to the candidates [K]
    labels[cand_b, cand_a] = lab_k
    pos = (lab_k == 1).nonzero().squeeze(1)
    qb, qa, qg = cand_b[pos], cand_a[pos], gt_k[pos]
    gt_index[qb, qa] = qg
    matched = gt[qb, qg]
    box[qb, qa] = encode_boxes(matched, anchors[qa])
    direction[qb, qa] = direction_target(matched[:, 6])
    return out


def _check_real_boxes(gt: torch.Tensor, valid: torch.Tensor) -> None:
    """The real boxes (``valid``) of ``gt [B, G, 7]`` have finite x, y, length, width, yaw and
    sizes >= 0 (padding rows may hold anything); one host read for both checks."""
    b5 = bev(gt)
    bad, negative = torch.stack(
        [
            ((~torch.isfinite(b5)).any(-1) & valid).any(),
            ((b5[..., 2:4] < 0).any(-1) & valid).any(),
        ]
    ).tolist()
    if bad:
        raise NonFiniteError(
            "gt_boxes: a real box (gt_mask) has a non-finite x, y, length, width or yaw"
        )
    if negative:
        raise ValueError("gt_boxes: a real box (gt_mask) has a negative length or width")


def _candidates(
    anchors: torch.Tensor, gt: torch.Tensor, valid: torch.Tensor, grid: BevGrid | None
) -> torch.Tensor:
    """``[B, N]`` bool: the anchors that can overlap one of sample b's real boxes ``gt [B, G,
    7]`` (``valid [B, G]``); every anchor of a sample with a box when there is no grid.

    A box reaches the cells whose centres lie in its square window of half side = its half
    diagonal + the largest anchor's + one cell (the window is on cell centres); vectorised over
    all boxes, with the windows' union per sample as one ``[B, H, G] @ [B, G, W]`` product."""
    b_n, n = valid.shape[0], anchors.shape[0]
    if grid is None:
        return valid.any(1, keepdim=True).expand(b_n, n)
    h, w = grid.shape
    res = grid.resolution
    f64 = torch.float64
    reach = (0.5 * torch.hypot(anchors[:, 3], anchors[:, 4])).max().to(f64)
    r = (0.5 * torch.hypot(gt[..., 3], gt[..., 4])).to(f64) + reach + res  # [B, G]
    x, y = gt[..., 0].to(f64), gt[..., 1].to(f64)
    j0, j1 = torch.floor((x - r - grid.x_min) / res), torch.ceil((x + r - grid.x_min) / res)
    i0, i1 = torch.floor((y - r - grid.y_min) / res), torch.ceil((y + r - grid.y_min) / res)
    cols = torch.arange(w, dtype=f64, device=gt.device)
    rows = torch.arange(h, dtype=f64, device=gt.device)
    in_cols = (cols >= j0[..., None]) & (cols < j1[..., None]) & valid[..., None]  # [B, G, W]
    in_rows = (rows >= i0[..., None]) & (rows < i1[..., None])  # [B, G, H]
    hits = torch.bmm(in_rows.transpose(1, 2).float(), in_cols.float())  # [B, H, W] boxes
    near = (hits > 0).reshape(b_n, 1, h * w)
    return near.expand(b_n, n // (h * w), h * w).reshape(b_n, n)


def sigmoid_focal_loss(
    logits: torch.Tensor, targets: torch.Tensor, alpha: float, gamma: float
) -> torch.Tensor:
    """Element-wise focal loss (Lin et al.): ``-α_t (1 - p_t)^γ log p_t`` with ``p = σ(logit)``,
    ``p_t = p`` for target 1 and ``1 - p`` for 0, ``α_t = α`` / ``1 - α``."""
    p = torch.sigmoid(logits)
    ce = F.binary_cross_entropy_with_logits(logits, targets, reduction="none")
    p_t = p * targets + (1 - p) * (1 - targets)
    alpha_t = alpha * targets + (1 - alpha) * (1 - targets)
    return alpha_t * (1 - p_t) ** gamma * ce


def flatten_anchor_maps(x: torch.Tensor, n_anchor: int) -> torch.Tensor:
    """``[B, n_a·K, H, W]`` head output → ``[B, N, K]`` in flat anchor order (N = n_a·H·W)."""
    b, ch, h, w = x.shape
    k = ch // n_anchor
    # [B, n_a, K, H, W] -> [B, n_a, H, W, K]
    return x.view(b, n_anchor, k, h, w).permute(0, 1, 3, 4, 2).reshape(b, n_anchor * h * w, k)


class DetectionHead(nn.Module):
    """Two convolutions (3×3 + ReLU, then 1×1 per output) on F_p → per-anchor class logit, box
    residuals, direction logits (module docstring for shapes, targets and losses).

    Args:
        cfg: anchors (``anchor_sizes``, ``anchor_z``, ``anchor_yaws``), assignment (``pos_iou``,
            ``neg_iou``), loss (``focal_alpha``, ``focal_gamma``) and decoding
            (``score_threshold``, ``pre_nms_top_k``, ``nms_iou``, ``max_detections``) settings.
        grid: the fusion grid F_p lives on (``cfg.data.bev_grid()``).
        in_channels: channels of F_p (default ``cfg.channels``).
    """

    def __init__(self, cfg: ModelConfig, grid: BevGrid, *, in_channels: int | None = None):
        super().__init__()
        self.cfg, self.grid = cfg, grid
        c = in_channels or cfg.channels
        self.n_yaw = len(cfg.anchor_yaws)
        self.n_anchor = cfg.num_anchors
        self.conv = nn.Sequential(nn.Conv2d(c, c, 3, padding=1), nn.ReLU(inplace=True))
        self.cls = nn.Conv2d(c, self.n_anchor, 1)
        self.box = nn.Conv2d(c, self.n_anchor * 7, 1)
        self.dir = nn.Conv2d(c, self.n_anchor * DIR_BINS, 1)
        nn.init.constant_(self.cls.bias, -math.log((1 - CLS_PRIOR) / CLS_PRIOR))
        nn.init.normal_(self.box.weight, std=1e-3)
        nn.init.zeros_(self.box.bias)
        anchors = make_anchors(grid, cfg.anchor_sizes, cfg.anchor_z, cfg.anchor_yaws)
        h, w = grid.shape
        cls = torch.arange(self.n_anchor) // self.n_yaw
        self.register_buffer("anchors", anchors.reshape(-1, 7), persistent=False)  # [N, 7]
        self.register_buffer("anchor_class", cls.repeat_interleave(h * w), persistent=False)  # [N]

    @property
    def loss_weights(self) -> dict[str, float]:
        """Config weight of each loss term (the composition multiplies and sums)."""
        c = self.cfg
        return {"det_cls": c.det_weight, "det_box": c.box_weight, "det_dir": c.dir_weight}

    def forward(self, feature: torch.Tensor) -> dict[str, torch.Tensor]:
        """``F_p [B, C, H, W]`` → ``dict(cls, box, dir)`` (shapes in the module docstring)."""
        h, w = self.grid.shape
        if feature.shape[-2:] != (h, w):
            raise ValueError(
                f"feature: expected the grid's {h} x {w} cells, got {tuple(feature.shape)}"
            )
        x = self.conv(feature)
        return {"cls": self.cls(x), "box": self.box(x), "dir": self.dir(x)}

    def targets(self, batch: dict) -> DetectionTargets:
        """Anchor targets of ``batch`` (``gt_boxes``, ``gt_classes``, ``gt_mask``)."""
        return assign_targets(
            self.anchors,
            self.anchor_class,
            batch["gt_boxes"],
            batch["gt_classes"],
            batch["gt_mask"],
            self.cfg.pos_iou,
            self.cfg.neg_iou,
            self.grid,
        )

    def decoded_boxes(self, out: dict) -> torch.Tensor:
        """``[B, N, 7]`` boxes of every anchor (yaw before the direction bin), differentiable."""
        return decode_boxes(flatten_anchor_maps(out["box"], self.n_anchor), self.anchors)

    @float32_island
    def loss(
        self, out: dict, batch: dict, targets: DetectionTargets | None = None
    ) -> dict[str, torch.Tensor]:
        """Unweighted ``det_cls`` (focal), ``det_box`` (smooth-L1, sin-difference yaw) and
        ``det_dir`` (cross-entropy), each normalised by the batch's positives. ``targets``:
        precomputed :meth:`targets` (shared with the prediction head)."""
        t = targets if targets is not None else self.targets(batch)
        cfg = self.cfg
        cls = out["cls"].reshape(out["cls"].shape[0], -1)  # [B, N]
        box = flatten_anchor_maps(out["box"], self.n_anchor)  # [B, N, 7]
        direction = flatten_anchor_maps(out["dir"], self.n_anchor)  # [B, N, 2]
        pos = t.positive
        n_pos = pos.sum().clamp(min=1).to(cls.dtype)
        care = (t.labels >= 0).to(cls.dtype)
        focal = sigmoid_focal_loss(cls, pos.to(cls.dtype), cfg.focal_alpha, cfg.focal_gamma)
        p, q = add_sin_difference(box[pos], t.box[pos].to(box.dtype))
        box_loss = F.smooth_l1_loss(p, q, reduction="sum", beta=SMOOTH_L1_BETA)
        dir_loss = F.cross_entropy(direction[pos], t.dir[pos], reduction="sum")
        return {
            "det_cls": (focal * care).sum() / n_pos,
            "det_box": box_loss / n_pos,
            "det_dir": dir_loss / n_pos,
        }

    @torch.no_grad()
    @float32_island  # boxes in metres, ops.nms_bev (riskmm.models.islands)
    def decode(self, out: dict) -> list[dict[str, torch.Tensor]]:
        """Detections per sample: anchors scoring ``> score_threshold`` (at most
        ``pre_nms_top_k`` per class), decoded, direction applied (yaw in [-π, π)), rotated NMS
        per class (``nms_iou``), then the ``max_detections`` best over all classes by score.

        Returns per sample ``dict(boxes [K, 7] (x, y, z, l, w, h, yaw) ego frame, scores [K],
        labels [K] int64 (class index), anchor_index [K] int64 (flat anchor index))``, by
        decreasing score."""
        cfg = self.cfg
        scores = torch.sigmoid(out["cls"].reshape(out["cls"].shape[0], -1))  # [B, N]
        box = flatten_anchor_maps(out["box"], self.n_anchor)
        direction = flatten_anchor_maps(out["dir"], self.n_anchor).argmax(-1)  # [B, N]
        n_class = len(cfg.anchor_sizes)
        result = []
        for b in range(scores.shape[0]):
            keep_idx = []
            for c in range(n_class):
                sel = torch.nonzero((self.anchor_class == c) & (scores[b] > cfg.score_threshold))
                sel = sel.squeeze(1)
                if sel.numel() > cfg.pre_nms_top_k:
                    top = scores[b, sel].topk(cfg.pre_nms_top_k).indices
                    sel = sel[top]
                if sel.numel() == 0:
                    continue
                boxes = self._boxes(box[b, sel], direction[b, sel], sel)
                kept = nms_bev(bev(boxes), scores[b, sel], cfg.nms_iou)
                keep_idx.append(sel[kept])
            idx = torch.cat(keep_idx) if keep_idx else scores.new_zeros(0, dtype=torch.int64)
            order = scores[b, idx].argsort(descending=True, stable=True)[: cfg.max_detections]
            idx = idx[order]
            result.append(
                {
                    "boxes": self._boxes(box[b, idx], direction[b, idx], idx),
                    "scores": scores[b, idx],
                    "labels": self.anchor_class[idx],
                    "anchor_index": idx,
                }
            )
        return result

    def _boxes(self, residuals, direction, idx):
        boxes = decode_boxes(residuals, self.anchors[idx])
        yaw = apply_direction(boxes[:, 6], direction)
        return torch.cat([boxes[:, :6], yaw[:, None]], 1)


__all__ = [
    "DetectionHead",
    "DetectionTargets",
    "assign_targets",
    "flatten_anchor_maps",
    "sigmoid_focal_loss",
]
