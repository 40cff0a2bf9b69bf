"""The model's heads (paper III-A detection / prediction, III-B occupancy / flow): anchors and box
encoding, target assignment, focal / Dice / BCE / flow losses against hand values, decoding of
perfect targets, trajectory accumulation, and an overfit smoke test on a toy batch."""

import math

import pytest
import torch

from riskmm.config import ModelConfig, load_config
from riskmm.data import toy_batch
from riskmm.data.raster import BevGrid
from riskmm.metrics import average_precision
from riskmm.models.anchors import (
    add_sin_difference,
    apply_direction,
    bev,
    decode_boxes,
    direction_target,
    encode_boxes,
    limit_period,
    make_anchors,
)
from riskmm.models.detection_head import (
    DetectionHead,
    DetectionTargets,
    assign_targets,
    sigmoid_focal_loss,
)
from riskmm.models.occupancy_head import FlowHead, OccupancyHead, flow_loss, occupancy_loss
from riskmm.models.prediction_head import PredictionHead, accumulate

DEMO = load_config("demo")


def anchor_maps(x: torch.Tensor, n_anchor: int, h: int, w: int) -> torch.Tensor:
    """Inverse of ``flatten_anchor_maps``: ``[B, N, K]`` → ``[B, n_a·K, H, W]``."""
    b, _, k = x.shape
    return x.view(b, n_anchor, h, w, k).permute(0, 1, 4, 2, 3).reshape(b, n_anchor * k, h, w)


def perfect_outputs(head: DetectionHead, t: DetectionTargets) -> dict:
    """Head outputs that the targets would score perfectly: logit ±8, residuals, dir one-hot."""
    h, w = head.grid.shape
    n_a = head.n_anchor
    cls = torch.where(t.positive, 8.0, -8.0)
    direction = torch.nn.functional.one_hot(t.dir, 2).float() * 16 - 8
    return {
        "cls": cls.view(-1, n_a, h, w),
        "box": anchor_maps(t.box, n_a, h, w),
        "dir": anchor_maps(direction, n_a, h, w),
    }


# --- anchors ------------------------------------------------------------------------------------


def test_anchor_grid_layout():
    grid = BevGrid(0.0, -4.0, 8.0, 4.0, 2.0)  # 4 x 4 cells
    cfg = ModelConfig()
    a = make_anchors(grid, cfg.anchor_sizes, cfg.anchor_z, cfg.anchor_yaws)
    assert a.shape == (6, 4, 4, 7)
    # Cell (row 1, column 2): centre x = 0 + 2.5·2, y = -4 + 1.5·2.
    assert a[3, 1, 2].tolist() == pytest.approx([5.0, -1.0, -0.6, 8.0, 3.0, 3.0, math.pi / 2])
    assert a[4, 0, 0].tolist() == pytest.approx([1.0, -3.0, -0.9, 0.8, 0.6, 1.73, 0.0])


def test_encode_decode_round_trip():
    g = torch.Generator().manual_seed(0)
    n = 200
    anchors = torch.cat(
        [
            torch.rand(n, 3, generator=g, dtype=torch.float64) * 40 - 20,
            torch.rand(n, 3, generator=g, dtype=torch.float64) * 4 + 0.5,
            torch.rand(n, 1, generator=g, dtype=torch.float64) * math.pi,
        ],
        1,
    )
    boxes = anchors.clone()
    boxes[:, :3] += torch.randn(n, 3, generator=g, dtype=torch.float64)
    boxes[:, 3:6] *= torch.rand(n, 3, generator=g, dtype=torch.float64) + 0.5
    boxes[:, 6] = torch.rand(n, generator=g, dtype=torch.float64) * 2 * math.pi - math.pi
    res = encode_boxes(boxes, anchors)
    # SECOND's encoding, by hand for one box.
    diag = math.hypot(anchors[0, 3], anchors[0, 4])
    assert res[0, 0].item() == pytest.approx((boxes[0, 0] - anchors[0, 0]).item() / diag)
    assert res[0, 5].item() == pytest.approx(math.log(boxes[0, 5] / anchors[0, 5]))
    back = decode_boxes(res, anchors)
    torch.testing.assert_close(back, boxes, rtol=0, atol=1e-9)
    # Yaw known up to a half turn (sin-difference) + the direction bin = the heading.
    flipped = back[:, 6] + math.pi * torch.randint(-2, 3, (n,), generator=g).double()
    yaw = apply_direction(flipped, direction_target(boxes[:, 6]))
    torch.testing.assert_close(yaw, limit_period(boxes[:, 6], 0.5, 2 * math.pi), atol=1e-9, rtol=0)
    assert bool(((yaw >= -math.pi) & (yaw < math.pi)).all())


def test_sin_difference_and_direction_bins():
    p = torch.tensor([[0.0] * 6 + [0.3], [0.0] * 6 + [2.0]])
    t = torch.tensor([[0.0] * 6 + [0.1], [0.0] * 6 + [2.0 - math.pi]])
    a, b = add_sin_difference(p, t)
    assert (a - b)[:, 6].tolist() == pytest.approx([math.sin(0.2), 0.0], abs=1e-6)
    # Bins of width π starting at π/4.
    yaws = torch.tensor([0.0, math.pi / 2, math.pi, -math.pi / 2, math.pi / 4 + 1e-3])
    assert direction_target(yaws).tolist() == [1, 0, 0, 1, 0]


# --- detection: losses, targets, decoding -------------------------------------------------------


def test_focal_loss_hand_value():
    logits = torch.tensor([2.0, -1.0, 0.0])
    target = torch.tensor([1.0, 0.0, 0.0])
    got = sigmoid_focal_loss(logits, target, alpha=0.25, gamma=2.0)
    # 0.25·(1 - σ(2))²·(-log σ(2)); 0.75·σ(-1)²·(-log(1 - σ(-1))); 0.75·0.5²·log 2
    want = [0.0004508907088100953, 0.016993543131350493, 0.75 * 0.25 * math.log(2)]
    assert got.tolist() == pytest.approx(want, rel=1e-5)


def test_detection_cls_loss_normalised_by_positives():
    grid = BevGrid(0.0, 0.0, 3.2, 3.2, 1.6)  # 2 x 2 cells, 6 anchors each: N = 24
    head = DetectionHead(ModelConfig(channels=4), grid)
    labels = torch.zeros(1, 24, dtype=torch.int64)
    labels[0, :2] = 1
    labels[0, 2:5] = -1  # ignored: no loss
    t = DetectionTargets(
        labels, torch.zeros(1, 24, dtype=torch.int64), torch.zeros(1, 24, 7), labels.clamp(0)
    )
    out = {
        "cls": torch.zeros(1, 6, 2, 2),
        "box": torch.zeros(1, 42, 2, 2),
        "dir": torch.zeros(1, 12, 2, 2),
    }
    loss = head.loss(out, {}, t)
    ln2 = math.log(2)
    # logit 0: p = 0.5; positives 0.25·0.25·ln2, negatives 0.75·0.25·ln2, over 2 positives.
    assert loss["det_cls"].item() == pytest.approx((2 * 0.0625 + 19 * 0.1875) * ln2 / 2)
    assert loss["det_box"].item() == 0.0
    assert loss["det_dir"].item() == pytest.approx(ln2)  # two even bins


def test_assignment_hand_built():
    grid = BevGrid(0.0, 0.0, 24.0, 8.0, 1.6)  # 5 rows x 15 columns
    cfg = ModelConfig()
    h, w = grid.shape
    anchors = make_anchors(grid, cfg.anchor_sizes, cfg.anchor_z, cfg.anchor_yaws).reshape(-1, 7)
    cls = (torch.arange(6) // 2).repeat_interleave(h * w)

    def flat(a, i, j):
        return a * h * w + i * w + j

    car = [3.9, 1.6, 1.56]
    gt = torch.tensor(
        [
            [[5.6, 4.0, -1.0, *car, 0.0],  # exactly on the yaw-0 car anchor of cell (2, 3)
             [12.4, 4.0, -1.0, *car, 0.0],  # 0.4 m past the centre of cell (2, 7)
             [20.0, 4.0, -1.0, *car, math.pi / 4],  # rotated: below pos_iou everywhere
             [0.0, 0.0, 0.0, 1.0, 1.0, 1.0, 0.0]]  # padding
        ]
    )  # fmt: skip
    mask = torch.tensor([[True, True, True, False]])
    classes = torch.zeros(1, 4, dtype=torch.int64)
    t = assign_targets(anchors, cls, gt, classes, mask, 0.6, 0.45, grid)
    lab = t.labels[0]
    assert lab[flat(0, 2, 3)] == 1 and t.gt_index[0, flat(0, 2, 3)] == 0
    assert t.box[0, flat(0, 2, 3)].abs().max() < 1e-6  # the anchor is the box
    assert lab[flat(1, 2, 3)] == 0  # 90° anchor: IoU 2.56 / 9.92 = 0.26
    assert lab[flat(2, 2, 3)] == 0 and lab[flat(4, 2, 3)] == 0  # other class sizes
    # GT 1: IoU (3.9 - d) / (3.9 + d) with the anchors at d = 0.4 (0.81), 1.2 (0.53), 2.0 (0.32).
    assert lab[flat(0, 2, 7)] == 1 and t.gt_index[0, flat(0, 2, 7)] == 1
    assert lab[flat(0, 2, 8)] == -1
    assert lab[flat(0, 2, 6)] == 0
    # GT 2 keeps its best anchor although below pos_iou.
    pos2 = torch.nonzero(t.gt_index[0] == 2).squeeze(1)
    assert len(pos2) == 1 and lab[pos2] == 1
    assert t.dir[0, pos2] == 0  # yaw π/4 is the start of bin 0
    assert lab[flat(0, 0, 0)] == 0 and lab[flat(0, 4, 14)] == 0  # far anchors
    assert int((lab == 1).sum()) == 3
    # The grid's reach filter changes nothing.
    full = assign_targets(anchors, cls, gt, classes, mask, 0.6, 0.45)
    for name in ("labels", "gt_index", "box", "dir"):
        assert torch.equal(getattr(full, name), getattr(t, name)), name


def test_decode_perfect_targets_recovers_gt():
    grid = DEMO.data.bev_grid()
    batch = toy_batch(DEMO.data, seed=1)
    head = DetectionHead(DEMO.model, grid)
    t = head.targets(batch)
    dets = head.decode(perfect_outputs(head, t))
    for b, det in enumerate(dets):
        gt = batch["gt_boxes"][b]
        assert det["boxes"].shape == gt.shape  # one detection per GT after NMS
        assert det["labels"].tolist() == [0] * len(gt)
        assert bool((t.labels[b, det["anchor_index"]] == 1).all())
        err = (det["boxes"][:, None, :6] - gt[None, :, :6]).abs().amax(-1).amin(1)
        assert err.max() < 1e-4
        dyaw = limit_period(det["boxes"][:, None, 6] - gt[None, :, 6], 0.5, 2 * math.pi)
        assert dyaw.abs().amin(1).max() < 1e-4
    ap = average_precision(
        [bev(d["boxes"]) for d in dets],
        [d["scores"] for d in dets],
        [bev(g) for g in batch["gt_boxes"]],
        0.5,
    )
    assert ap == 1.0


def test_losses_without_gt_and_default_targets():
    grid = DEMO.data.bev_grid()
    batch = toy_batch(DEMO.data, seed=4)
    det, pred = DetectionHead(DEMO.model, grid), PredictionHead(DEMO.model, grid)
    feature = torch.randn(2, DEMO.model.channels, *grid.shape)
    out, off = det(feature), pred(feature)
    t = det.targets(batch)
    # Targets computed inside the losses equal the shared ones.
    for k, v in det.loss(out, batch).items():
        assert v.item() == pytest.approx(det.loss(out, batch, t)[k].item())
    assert pred.loss(off, out, batch)["pred"].item() == pytest.approx(
        pred.loss(off, out, batch, t)["pred"].item()
    )
    # No GT at all: every anchor negative, box / dir / pred terms 0, still differentiable.
    batch["gt_mask"][:] = False
    t = det.targets(batch)
    assert int(t.labels.abs().sum()) == 0
    terms = {**det.loss(out, batch, t), **pred.loss(off, out, batch, t)}
    assert terms["det_cls"].item() > 0
    assert terms["det_box"].item() == terms["det_dir"].item() == terms["pred"].item() == 0.0
    sum(terms.values()).backward()
    assert det.cls.weight.grad is not None


def test_decode_limits_and_empty():
    grid = BevGrid(0.0, 0.0, 16.0, 16.0, 1.6)
    cfg = ModelConfig(channels=4, max_detections=5, pre_nms_top_k=20)
    head = DetectionHead(cfg, grid)
    out = head(torch.zeros(2, 4, 10, 10))
    assert out["cls"].shape == (2, 6, 10, 10)
    assert out["box"].shape == (2, 42, 10, 10) and out["dir"].shape == (2, 12, 10, 10)
    # Prior init: no score above the threshold.
    assert all(len(d["boxes"]) == 0 for d in head.decode(out))
    out["cls"] = torch.full_like(out["cls"], 3.0)  # every anchor scores σ(3) = 0.95
    out["cls"][0, 0, 4, 4] = 5.0
    dets = head.decode(out)
    assert [len(d["boxes"]) for d in dets] == [5, 5]
    assert dets[0]["anchor_index"][0] == 4 * 10 + 4
    assert bool((dets[0]["scores"][:-1] >= dets[0]["scores"][1:]).all())


# --- prediction ---------------------------------------------------------------------------------


def test_prediction_accumulation_hand_cumsum():
    grid = BevGrid(0.0, 0.0, 3.2, 3.2, 1.6)  # 2 x 2 cells
    head = PredictionHead(ModelConfig(channels=4), grid)
    off = torch.zeros(1, 6, 2, 2, 6, 2)  # [B, n_a, H, W, S, 2]
    steps = torch.tensor([[1.0, 0.0], [1.0, 0.0], [0.0, 1.0], [0.5, 0.5], [0.0, 0.0], [-1.0, 2.0]])
    off[0, 3, 1, 0] = steps  # anchor 3 of cell (1, 0): flat index 3·4 + 1·2 + 0 = 14
    maps = anchor_maps(off.view(1, 24, 12), 6, 2, 2)
    det = [
        {"boxes": torch.tensor([[1.0, 2.0, 0, 4, 2, 1.5, 0]]), "anchor_index": torch.tensor([14])}
    ]
    fut = head.decode(maps, det)[0]["future"][0]
    want = [[2.0, 2.0], [3.0, 2.0], [3.0, 3.0], [3.5, 3.5], [3.5, 3.5], [2.5, 5.5]]
    assert fut.tolist() == want
    assert accumulate(torch.tensor([1.0, 2.0]), steps).tolist() == want


def test_prediction_loss_on_positive_anchors():
    grid = DEMO.data.bev_grid()
    batch = toy_batch(DEMO.data, seed=2)
    batch["gt_future_valid"][0, 0, 3:] = False
    det = DetectionHead(DEMO.model, grid)
    pred = PredictionHead(DEMO.model, grid)
    t = det.targets(batch)
    det_out = perfect_outputs(det, t)  # decoded centres = GT centres
    h, w = grid.shape
    zero = torch.zeros(2, 6 * 12, h, w)
    got = pred.loss(zero, det_out, batch, t)["pred"]
    # Zero offsets: each positive anchor predicts its GT centre at every step.
    b, a = torch.nonzero(t.positive, as_tuple=True)
    g = t.gt_index[b, a]
    centre = batch["gt_boxes"][b, g, None, :2]
    valid = batch["gt_future_valid"][b, g].float()
    dist = ((batch["gt_future"][b, g] - centre) ** 2).sum(-1).sqrt()
    want = (dist * valid).sum() / valid.sum()
    assert got.item() == pytest.approx(want.item(), rel=1e-5)
    # Offsets that step along the GT future: zero loss.
    fut = batch["gt_future"][b, g]
    steps = torch.diff(torch.cat([centre, fut], 1), dim=1)  # [P, 6, 2]
    flat = torch.zeros(2, 6 * h * w, 12)
    flat[b, a] = steps.reshape(-1, 12)
    perfect = pred.loss(anchor_maps(flat, 6, h, w), det_out, batch, t)["pred"]
    assert perfect.item() < 1e-6  # m (float32 rounding of the accumulated steps)


# --- occupancy and flow -------------------------------------------------------------------------


def test_occupancy_losses_hand_values():
    ln3 = math.log(3)
    logits = torch.tensor([[[[0.0, ln3], [-ln3, 0.0]]]])  # p = 0.5, 0.75, 0.25, 0.5
    occ = torch.tensor([[[[1.0, 1.0], [0.0, 0.0]]]])
    loss = occupancy_loss(logits, {"occupancy": occ})
    bce = (2 * math.log(2) + 2 * math.log(4 / 3)) / 4
    assert loss["occ_bce"].item() == pytest.approx(bce, rel=1e-6)
    # 1 - (2·1.25 + 1) / (2 + 2 + 1)
    assert loss["occ_dice"].item() == pytest.approx(0.3, rel=1e-6)


def test_flow_loss_weighted_hand_value():
    gt = torch.tensor([[0.0, 0.0], [2.0, 0.0]]).view(1, 1, 1, 2, 2)  # still cell, moving cell
    flow = torch.tensor([[0.5, -2.0], [2.0, 1.5]]).view(1, 1, 1, 2, 2)
    # still: 0.5·(0.5·0.5² + (2 - 0.5)) = 0.8125; moving: 2.0·(0 + (1.5 - 0.5)) = 2.0
    got = flow_loss(flow, {"flow": gt})["flow"]
    assert got.item() == pytest.approx((0.8125 + 2.0) / 4)


@pytest.mark.parametrize("shape", [(50, 88), (13, 7)])
def test_occupancy_and_flow_head_shapes(shape):
    grid = BevGrid(0.0, 0.0, shape[1] * 1.6, shape[0] * 1.6, 1.6)
    cfg = ModelConfig(channels=8)
    occ_head, flow_head = OccupancyHead(cfg, grid), FlowHead(cfg, grid)
    logits, feature = occ_head(torch.randn(2, 8, *shape))
    assert logits.shape == (2, 7, *shape) and feature.shape == (2, 8, *shape)
    flow = flow_head(feature)
    assert flow.shape == (2, 6, *shape, 2)
    batch = {"occupancy": torch.zeros(2, 7, *shape), "flow": torch.zeros(2, 6, *shape, 2)}
    terms = {**occ_head.loss(logits, batch), **flow_head.loss(flow, batch)}
    assert set(terms) == {"occ_bce", "occ_dice", "flow"}
    sum(terms.values()).backward()
    assert occ_head.feature[0][0].weight.grad is not None


# --- overfit ------------------------------------------------------------------------------------


@pytest.fixture
def one_thread():
    """One torch thread: on a loaded 2-core machine two threads spin against the other jobs and
    run this small loop ~10x slower."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def test_detection_overfits_toy_batch(one_thread):
    """A trainable F_p (the stand-in for the encoder) and the two heads on a fixed toy batch: the
    detection loss falls >= 5x and AP@0.5 reaches >= 0.9 in 60 Adam steps."""
    torch.manual_seed(0)
    cfg = load_config("demo", ["model.channels=16"])
    grid = cfg.data.bev_grid()
    batch = toy_batch(cfg.data, seed=3)
    det, pred = DetectionHead(cfg.model, grid), PredictionHead(cfg.model, grid)
    feature = torch.nn.Parameter(0.1 * torch.randn(2, 16, *grid.shape))
    opt = torch.optim.Adam([feature, *det.parameters(), *pred.parameters()], lr=1e-2)
    t = det.targets(batch)
    history = []
    for _ in range(60):
        out = det(feature)
        terms = det.loss(out, batch, t)
        det_loss = sum(det.loss_weights[k] * v for k, v in terms.items())
        pred_loss = pred.loss(pred(feature), out, batch, t)["pred"]
        opt.zero_grad()
        (det_loss + 0.01 * pred_loss).backward()
        opt.step()
        history.append((det_loss.item(), pred_loss.item()))
    assert history[0][0] / history[-1][0] >= 5
    assert history[0][1] / history[-1][1] >= 5
    dets = pred.decode(pred(feature), det.decode(det(feature)))
    ap = average_precision(
        [bev(d["boxes"]) for d in dets],
        [d["scores"] for d in dets],
        [bev(g) for g in batch["gt_boxes"]],
        0.5,
    )
    assert ap >= 0.9
    assert dets[0]["future"].shape == (len(dets[0]["boxes"]), 6, 2)
