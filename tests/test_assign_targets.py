"""Target assignment (``assign_targets``): the batched, loop-free implementation against a
per-sample, per-box reference (the implementation it replaced, kept here verbatim in spirit: a
Python loop over samples and GT boxes), bit for bit, on random scenes with ties, padding, boxes
off the grid and samples without boxes."""

import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from riskmm.config import ModelConfig, load_config
from riskmm.data import toy_batch
from riskmm.data.raster import BevGrid
from riskmm.errors import NonFiniteError
from riskmm.models.anchors import bev, direction_target, encode_boxes, make_anchors
from riskmm.models.detection_head import DetectionHead, DetectionTargets, assign_targets
from riskmm.ops.geometry import box_iou_bev


def reference_assign(anchors, anchor_class, gt_boxes, gt_classes, gt_mask, pos_iou, neg_iou, grid):
    """One sample at a time, one GT box at a time (the window of each box drawn in a loop)."""
    b_n, n = gt_boxes.shape[0], anchors.shape[0]
    labels = torch.zeros(b_n, n, dtype=torch.int64)
    gt_index = torch.full((b_n, n), -1, dtype=torch.int64)
    box = torch.zeros(b_n, n, 7, dtype=anchors.dtype)
    direction = torch.zeros(b_n, n, dtype=torch.int64)
    for b in range(b_n):
        rows = torch.nonzero(gt_mask[b]).squeeze(1)
        if rows.numel() == 0:
            continue
        gt = gt_boxes[b, rows].to(anchors.dtype)
        if grid is None:
            cand = torch.arange(n)
        else:
            h, w = grid.shape
            reach = 0.5 * torch.hypot(anchors[:, 3], anchors[:, 4]).max().item()
            near = torch.zeros(h, w, dtype=torch.bool)
            res = grid.resolution
            half = 0.5 * torch.hypot(gt[:, 3], gt[:, 4])
            for (x, y), r in zip(gt[:, :2].tolist(), half.tolist(), strict=True):
                r = r + reach + res
                j0 = math.floor((x - r - grid.x_min) / res)
                j1 = math.ceil((x + r - grid.x_min) / res)
                i0 = math.floor((y - r - grid.y_min) / res)
                i1 = math.ceil((y + r - grid.y_min) / res)
                near[max(i0, 0) : max(i1, 0), max(j0, 0) : max(j1, 0)] = True
            cells = torch.nonzero(near.reshape(-1)).squeeze(1)
            offsets = torch.arange(n // (h * w))[:, None] * (h * w)
            cand = (offsets + cells[None]).reshape(-1)
        if cand.numel() == 0:
            continue
        iou = box_iou_bev(bev(anchors[cand]), bev(gt)).to(anchors.dtype)
        same = anchor_class[cand, None] == gt_classes[b, rows][None]
        iou = torch.where(same, iou, torch.zeros_like(iou))
        best_iou, best_gt = iou.max(1)
        lab = torch.full((cand.numel(),), -1, dtype=torch.int64)
        lab[best_iou < neg_iou] = 0
        lab[(best_iou >= pos_iou) & (best_iou > 0)] = 1
        gt_best_iou, gt_best_anchor = iou.max(0)
        has = gt_best_iou > 0
        lab[gt_best_anchor[has]] = 1
        best_gt[gt_best_anchor[has]] = torch.nonzero(has).squeeze(1)
        pos = lab == 1
        idx = cand[pos]
        labels[b, cand] = lab
        gt_index[b, idx] = rows[best_gt[pos]]
        matched = gt[best_gt[pos]]
        box[b, idx] = encode_boxes(matched, anchors[idx])
        direction[b, idx] = direction_target(matched[:, 6])
    return DetectionTargets(labels, gt_index, box, direction)


GRID = BevGrid(-8.0, -6.0, 8.0, 6.0, 1.0)  # 12 rows x 16 columns
CFG = ModelConfig()


def _setup(grid):
    h, w = grid.shape
    anchors = make_anchors(grid, CFG.anchor_sizes, CFG.anchor_z, CFG.anchor_yaws).reshape(-1, 7)
    cls = (torch.arange(CFG.num_anchors) // len(CFG.anchor_yaws)).repeat_interleave(h * w)
    return anchors, cls


def assert_same(got: DetectionTargets, want: DetectionTargets) -> None:
    for name in ("labels", "gt_index", "box", "dir"):
        a, b = getattr(got, name), getattr(want, name)
        assert a.dtype == b.dtype and a.shape == b.shape, name
        assert torch.equal(a, b), name


# A box: on a cell centre, on an anchor, or anywhere (partly or wholly off the grid).
_coord = st.one_of(
    st.integers(-9, 9).map(lambda v: v + 0.5),
    st.floats(-12.0, 12.0, allow_nan=False, width=32),
)
_box = st.tuples(
    _coord,
    _coord,
    st.sampled_from([3.9, 0.8, 1.76, 2.0]),
    st.sampled_from([1.6, 0.6, 0.6, 0.5]),
    st.sampled_from([0.0, math.pi / 2, math.pi / 4, -2.0]),
    st.integers(0, 2),
)


@settings(max_examples=60, deadline=None)
@given(
    st.lists(st.lists(_box, min_size=0, max_size=6), min_size=1, max_size=3),
    st.integers(0, 3),
    st.booleans(),
    st.sampled_from([(0.6, 0.45), (0.5, 0.35), (0.6, 0.0)]),
)
def test_batched_assignment_equals_per_box_reference(samples, pad, use_grid, thresholds):
    anchors, cls = _setup(GRID)
    g_n = max(len(s) for s in samples) + pad
    gt = torch.zeros(len(samples), g_n, 7)
    classes = torch.zeros(len(samples), g_n, dtype=torch.int64)
    mask = torch.zeros(len(samples), g_n, dtype=torch.bool)
    for b, boxes in enumerate(samples):
        for g, (x, y, length, width, yaw, c) in enumerate(boxes):
            gt[b, g] = torch.tensor([x, y, -1.0, length, width, 1.5, yaw])
            classes[b, g] = c
            mask[b, g] = True
    if samples[0] and pad:  # a duplicate box: ties between GTs and between anchors
        gt[0, -1], classes[0, -1], mask[0, -1] = gt[0, 0], classes[0, 0], True
    grid = GRID if use_grid else None
    got = assign_targets(anchors, cls, gt, classes, mask, *thresholds, grid)
    want = reference_assign(anchors, cls, gt, classes, mask, *thresholds, grid)
    assert_same(got, want)


def test_demo_batch_targets_equal_reference():
    """The demo's grid and a toy batch of its data layout: the same targets bit for bit."""
    demo = load_config("demo")
    grid = demo.data.bev_grid()
    head = DetectionHead(demo.model, grid)
    for seed in (0, 1, 2):
        batch = toy_batch(demo.data, seed=seed)
        args = (batch["gt_boxes"], batch["gt_classes"], batch["gt_mask"])
        got = assign_targets(head.anchors, head.anchor_class, *args, 0.6, 0.45, grid)
        want = reference_assign(head.anchors, head.anchor_class, *args, 0.6, 0.45, grid)
        assert_same(got, want)
        assert int(got.positive.sum()) >= int(batch["gt_mask"].sum())  # every GT has an anchor


def test_empty_inputs():
    anchors, cls = _setup(GRID)
    for b_n, g_n in ((0, 3), (2, 0), (2, 3)):
        gt = torch.zeros(b_n, g_n, 7)
        t = assign_targets(
            anchors,
            cls,
            gt,
            torch.zeros(b_n, g_n, dtype=torch.int64),
            torch.zeros(b_n, g_n, dtype=torch.bool),
            0.6,
            0.45,
            GRID,
        )
        assert t.labels.shape == (b_n, anchors.shape[0]) and not bool(t.labels.any())
        assert bool((t.gt_index == -1).all()) and not bool(t.box.any())


def test_host_syncs_do_not_grow_with_samples_or_boxes():
    """The count of syncing calls (riskmm.engine.syncs) is the same for 1 sample with 2 boxes and 4
    samples with 12 boxes each; the per-box reference's grows with both."""
    from riskmm.engine.syncs import CountSyncs

    demo = load_config("demo")
    head = DetectionHead(demo.model, demo.data.bev_grid())
    counts, ref = [], []
    for b_n, boxes in ((1, 2), (4, 12)):
        batch = toy_batch(demo.data, batch_size=b_n, boxes=boxes, seed=0)
        args = (head.anchors, head.anchor_class, batch["gt_boxes"], batch["gt_classes"])
        args = (*args, batch["gt_mask"], 0.6, 0.45, head.grid)
        for fn, out in ((assign_targets, counts), (reference_assign, ref)):
            with CountSyncs() as c:
                fn(*args)
            out.append(c.total)
    assert counts[0] == counts[1] <= 12, counts
    assert ref[1] > 3 * ref[0], ref


def test_far_boxes_are_not_culled_by_rounding():
    """The bounding-circle cull is computed in float64: a pair 1e7 m out whose exact IoU is > 0
    (a float32 gap would read +1 m) is still assigned, as by the reference."""
    anchors = torch.tensor([[10000002.0, 3162.32568359375, -1.0, 3.9, 1.6, 1.5, 2.777661102557713]])
    cls = torch.zeros(1, dtype=torch.int64)
    gt = torch.tensor([[[0.0, 0.0, -1.0, 2e7, 6324.5498046875, 1.5, 0.0]]])
    classes = torch.zeros(1, 1, dtype=torch.int64)
    mask = torch.ones(1, 1, dtype=torch.bool)
    assert box_iou_bev(bev(anchors), bev(gt[0])).item() > 0
    got = assign_targets(anchors, cls, gt, classes, mask, 0.6, 0.45, None)
    assert_same(got, reference_assign(anchors, cls, gt, classes, mask, 0.6, 0.45, None))
    assert got.labels.tolist() == [[1]] and got.gt_index.tolist() == [[0]]


@pytest.mark.parametrize("use_grid", [False, True])
@pytest.mark.parametrize(
    "column, value, error, match",
    [
        (0, math.nan, NonFiniteError, "non-finite"),
        (1, math.inf, NonFiniteError, "non-finite"),
        (4, math.nan, NonFiniteError, "non-finite"),
        (6, -math.inf, NonFiniteError, "non-finite"),
        (3, -1.0, ValueError, "negative length or width"),
    ],
)
def test_bad_real_boxes_raise_naming_gt_boxes(use_grid, column, value, error, match):
    anchors, cls = _setup(GRID)
    car = [-1.0, 3.9, 1.6, 1.5, 0.0]
    gt = torch.tensor([[[0.5, 0.5, *car], [2.5, 1.5, *car]]])
    classes = torch.zeros(1, 2, dtype=torch.int64)
    mask = torch.tensor([[True, False]])
    grid = GRID if use_grid else None
    padded = gt.clone()
    padded[0, 1, column] = value  # a padding row may hold anything
    ok = assign_targets(anchors, cls, padded, classes, mask, 0.6, 0.45, grid)
    assert_same(ok, reference_assign(anchors, cls, padded, classes, mask, 0.6, 0.45, grid))
    gt[0, 0, column] = value
    with pytest.raises(error, match=f"gt_boxes: .*{match}"):
        assign_targets(anchors, cls, gt, classes, mask, 0.6, 0.45, grid)
