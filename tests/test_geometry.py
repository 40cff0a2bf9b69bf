"""Geometry ops (DESIGN §3): box_iou_bev / boxes_overlap / nms_bev against shapely, and
time_to_collision against a brute-force shapely search over finely sampled tau."""

import math

import numpy as np
import pytest
import shapely
import torch
from hypothesis import given
from hypothesis import strategies as st
from shapely import affinity
from shapely.geometry import box as shapely_box

from riskmm import _core
from riskmm.ops import (
    box_iou_bev,
    box_iou_bev_torch,
    boxes_overlap,
    boxes_overlap_torch,
    nms_bev,
    time_to_collision,
)

PI = math.pi


# ---------------------------------------------------------------------------------------------
# independent references
# ---------------------------------------------------------------------------------------------


def poly(b):
    """shapely polygon of a box row (x, y, length, width, yaw)."""
    x, y, l, w, yaw = (float(v) for v in b)
    p = shapely_box(-l / 2, -w / 2, l / 2, w / 2)
    p = affinity.rotate(p, yaw, origin=(0, 0), use_radians=True)
    return affinity.translate(p, x, y)


def iou_ref(a, b):
    out = np.zeros((len(a), len(b)))
    pa, pb = [poly(r) for r in a], [poly(r) for r in b]
    for i, p in enumerate(pa):
        for j, q in enumerate(pb):
            inter = p.intersection(q).area
            union = p.area + q.area - inter
            out[i, j] = inter / union if union > 0 else 0.0
    return out


def overlap_ref(a, b):
    return np.array([[poly(r).intersects(poly(s)) for s in b] for r in a])


def random_boxes(rng, n, spread=6.0):
    return np.stack(
        [
            rng.uniform(-spread, spread, n),
            rng.uniform(-spread, spread, n),
            rng.uniform(0.5, 6.0, n),
            rng.uniform(0.5, 3.0, n),
            rng.uniform(-2 * PI, 2 * PI, n),
        ],
        1,
    )


# ---------------------------------------------------------------------------------------------
# IoU / overlap
# ---------------------------------------------------------------------------------------------


def test_iou_and_overlap_match_shapely_on_random_boxes():
    rng = np.random.default_rng(0)
    a, b = random_boxes(rng, 50), random_boxes(rng, 40)
    iou = box_iou_bev(torch.from_numpy(a), torch.from_numpy(b)).numpy()
    ref = iou_ref(a, b)
    assert (ref > 0).mean() > 0.1  # the draw really exercises overlapping pairs
    np.testing.assert_allclose(iou, ref, atol=1e-10)
    ov = boxes_overlap(torch.from_numpy(a), torch.from_numpy(b)).numpy()
    np.testing.assert_array_equal(ov, overlap_ref(a, b))


def test_iou_mixed_sizes():
    # A 100 m long, thin box (a wall) among small boxes spread along it: the row culling must use
    # the largest radius of the other set, not just each row's own.
    rng = np.random.default_rng(5)
    small = random_boxes(rng, 60, spread=50.0)
    small[:, 1] = rng.uniform(-2, 2, 60)
    wall = np.array([[0.0, 0.0, 100.0, 0.5, 0.01], [30.0, 0.0, 0.3, 0.3, 0.0]])
    for a, b in ((small, wall), (wall, small), (np.concatenate([small, wall]), small)):
        np.testing.assert_allclose(box_iou_bev(a, b).numpy(), iou_ref(a, b), atol=1e-10)
        np.testing.assert_array_equal(boxes_overlap(a, b).numpy(), overlap_ref(a, b))
    assert overlap_ref(small, wall)[:, 0].sum() > 10


def test_hard_cases():
    r = np.array(
        [
            [0.0, 0.0, 4.0, 2.0, 0.3],  # 0
            [0.0, 0.0, 4.0, 2.0, 0.3],  # 1 identical to 0
            [0.0, 0.0, 4.0, 2.0, 0.3 + PI],  # 2 rotated by pi: the same rectangle
            [0.0, 0.0, 4.0, 2.0, 0.3 + PI / 2],  # 3 rotated by pi/2
            [0.0, 0.0, 1.0, 0.5, 0.3],  # 4 inside 0
            [0.0, 0.0, 0.0, 2.0, 0.0],  # 5 zero length (a segment)
            [0.0, 0.0, 0.0, 0.0, 0.0],  # 6 a point
        ]
    )
    iou = box_iou_bev(r, r).numpy()
    # identical and pi-rotated: IoU 1.
    assert iou[0, 1] == pytest.approx(1.0, abs=1e-12)
    assert iou[0, 2] == pytest.approx(1.0, abs=1e-12)
    # pi/2: the 4x2 and the 2x4 rectangle share a 2x2 square: 4 / (8 + 8 - 4) = 1/3.
    assert iou[0, 3] == pytest.approx(1 / 3, abs=1e-12)
    # inside: area ratio 0.5 / 8.
    assert iou[0, 4] == pytest.approx(0.5 / 8, abs=1e-12)
    # zero area: IoU 0 with anything, itself included, but it overlaps what it touches.
    assert (iou[5] == 0).all() and (iou[:, 6] == 0).all()
    ov = boxes_overlap(r, r).numpy()
    assert ov[0, 5] and ov[5, 6] and ov[6, 6]
    np.testing.assert_allclose(iou, iou_ref(r, r), atol=1e-12)


def test_touching_edges_and_corners():
    a = np.array([[0.0, 0.0, 2.0, 2.0, 0.0]])
    b = np.array(
        [
            [2.0, 0.0, 2.0, 2.0, 0.0],  # shares the edge x = 1
            [2.0, 2.0, 2.0, 2.0, 0.0],  # shares the corner (1, 1)
            [2.0, 0.5, 2.0, 2.0, 0.0],  # shares part of the edge
            [2.0 + 1e-9, 0.0, 2.0, 2.0, 0.0],  # a hair apart
            [1.0 + math.sqrt(2), 0.0, 2.0, 2.0, PI / 4],  # a diamond touching at its corner
        ]
    )
    np.testing.assert_array_equal(box_iou_bev(a, b).numpy(), 0.0)
    assert boxes_overlap(a, b).numpy().tolist() == [[True, True, True, False, True]]
    np.testing.assert_array_equal(overlap_ref(a, b[:4]), [[True, True, True, False]])


def test_aligned_is_the_diagonal():
    rng = np.random.default_rng(1)
    a, b = random_boxes(rng, 30), random_boxes(rng, 30)
    full = box_iou_bev(a, b).numpy()
    np.testing.assert_allclose(box_iou_bev(a, b, aligned=True).numpy(), np.diag(full), atol=0)
    ov = boxes_overlap(a, b).numpy()
    np.testing.assert_array_equal(boxes_overlap(a, b, aligned=True).numpy(), np.diag(ov))
    with pytest.raises(ValueError, match="b"):
        box_iou_bev(a, b[:3], aligned=True)


def test_torch_twins_match_rust():
    rng = np.random.default_rng(2)
    a, b = random_boxes(rng, 40, spread=4.0), random_boxes(rng, 35, spread=4.0)
    hard = np.array([[0, 0, 4, 2, 0.3], [0, 0, 4, 2, 0.3 + PI], [0, 0, 4, 2, 0.3 + PI / 2.0]])
    a = np.concatenate([a, hard])
    b = np.concatenate([b, hard])
    ta, tb = torch.from_numpy(a), torch.from_numpy(b)
    np.testing.assert_allclose(
        box_iou_bev_torch(ta, tb).numpy(), box_iou_bev(ta, tb).numpy(), atol=1e-9
    )
    np.testing.assert_array_equal(
        boxes_overlap_torch(ta, tb).numpy(), boxes_overlap(ta, tb).numpy()
    )
    np.testing.assert_allclose(
        box_iou_bev_torch(ta[:30], tb[:30], aligned=True).numpy(),
        box_iou_bev(ta[:30], tb[:30], aligned=True).numpy(),
        atol=1e-9,
    )


def test_dtypes_inputs_and_empty():
    a = torch.tensor([[0.0, 0.0, 2.0, 2.0, 0.0], [1.0, 0.0, 2.0, 2.0, 0.0]])
    out = box_iou_bev(a, a)
    assert out.dtype == torch.float32 and out.shape == (2, 2)
    assert out[0, 1].item() == pytest.approx(1 / 3)  # 2x2 squares shifted by 1: 2 / 6
    assert box_iou_bev(a, a.double()).dtype == torch.float64
    assert box_iou_bev(a.numpy(), a.numpy()).dtype == torch.float32  # numpy in, torch out
    assert box_iou_bev(torch.zeros(0, 5), a).shape == (0, 2)
    assert box_iou_bev(a, torch.zeros(0, 5)).shape == (2, 0)
    assert boxes_overlap(torch.zeros(0, 5), a).shape == (0, 2)
    assert boxes_overlap(a, a).dtype == torch.bool
    assert nms_bev(torch.zeros(0, 5), torch.zeros(0), 0.5).shape == (0,)


@pytest.mark.parametrize("fn", [box_iou_bev, boxes_overlap, box_iou_bev_torch, boxes_overlap_torch])
def test_bad_boxes(fn):
    good = torch.zeros(2, 5)
    with pytest.raises(ValueError, match="a:"):
        fn(torch.zeros(2, 4), good)
    with pytest.raises(ValueError, match="b:"):
        fn(good, torch.zeros(5))
    nan = good.clone()
    nan[1, 2] = float("nan")
    with pytest.raises(ValueError, match="b: contains NaN"):
        fn(good, nan)
    neg = good.clone()
    neg[0, 3] = -1.0
    with pytest.raises(ValueError, match="a: length and width"):
        fn(neg, good)
    with pytest.raises(TypeError, match="a:"):
        fn(torch.zeros(2, 5, dtype=torch.int64), good)
    with pytest.raises(TypeError, match="b:"):
        fn(good, [[0.0] * 5])


def test_core_rejects_bad_boxes_itself():
    # The Rust layer checks again (a caller of riskmm._core gets ValueError, never a panic).
    with pytest.raises(ValueError, match="a"):
        _core.box_iou_bev(np.full((1, 5), np.nan), np.zeros((1, 5)), False)
    with pytest.raises(ValueError, match="b"):
        _core.boxes_overlap(np.zeros((1, 5)), np.zeros((1, 4)), False)


# ---------------------------------------------------------------------------------------------
# NMS
# ---------------------------------------------------------------------------------------------


def nms_ref(boxes, scores, thr):
    order = sorted(range(len(scores)), key=lambda i: (-scores[i], i))
    polys = [poly(b) for b in boxes]
    kept = []
    for i in order:
        ok = True
        for k in kept:
            inter = polys[i].intersection(polys[k]).area
            if inter / (polys[i].area + polys[k].area - inter) > thr:
                ok = False
                break
        if ok:
            kept.append(i)
    return kept


def test_nms_matches_reference():
    rng = np.random.default_rng(3)
    boxes = random_boxes(rng, 80, spread=5.0)
    scores = rng.uniform(0, 1, 80)
    scores[10] = scores[20]  # a tie: lower index first
    for thr in (0.1, 0.3, 0.7):
        got = nms_bev(torch.from_numpy(boxes), torch.from_numpy(scores), thr).tolist()
        assert got == nms_ref(boxes, scores, thr)


def test_nms_bad_input():
    b = torch.zeros(3, 5)
    b[:, 2:4] = 1.0
    with pytest.raises(ValueError, match="scores"):
        nms_bev(b, torch.zeros(2), 0.5)
    with pytest.raises(ValueError, match="scores: contains NaN"):
        nms_bev(b, torch.tensor([0.1, float("nan"), 0.2]), 0.5)
    with pytest.raises(ValueError, match="iou_threshold"):
        nms_bev(b, torch.zeros(3), float("nan"))
    with pytest.raises(ValueError, match="boxes"):
        nms_bev(torch.zeros(3, 6), torch.zeros(3), 0.5)


# ---------------------------------------------------------------------------------------------
# hypothesis properties
# ---------------------------------------------------------------------------------------------

coord = st.floats(-20, 20, allow_nan=False)
extent = st.floats(0.1, 8, allow_nan=False)
angle = st.floats(-7, 7, allow_nan=False)
box_st = st.tuples(coord, coord, extent, extent, angle)


def rigid(boxes, dx, dy, th):
    """Applies the same rotation about the origin and translation to every box."""
    c, s = math.cos(th), math.sin(th)
    out = boxes.copy()
    out[:, 0] = c * boxes[:, 0] - s * boxes[:, 1] + dx
    out[:, 1] = s * boxes[:, 0] + c * boxes[:, 1] + dy
    out[:, 4] = boxes[:, 4] + th
    return out


@given(
    st.lists(box_st, min_size=1, max_size=6),
    st.lists(box_st, min_size=1, max_size=6),
    coord,
    coord,
    angle,
)
def test_iou_properties(a, b, dx, dy, th):
    a, b = np.array(a), np.array(b)
    iou = box_iou_bev(a, b).numpy()
    assert ((iou >= 0) & (iou <= 1)).all()
    np.testing.assert_allclose(iou, box_iou_bev(b, a).numpy().T, atol=1e-9)  # symmetric
    np.testing.assert_allclose(np.diag(box_iou_bev(a, a).numpy()), 1.0, atol=1e-9)
    # Invariant under a rigid motion of the scene and under yaw + pi of one box.
    np.testing.assert_allclose(
        iou, box_iou_bev(rigid(a, dx, dy, th), rigid(b, dx, dy, th)).numpy(), atol=1e-7
    )
    flipped = a.copy()
    flipped[:, 4] += PI
    np.testing.assert_allclose(iou, box_iou_bev(flipped, b).numpy(), atol=1e-9)
    # IoU > 0 implies overlap; the aligned variant is the diagonal.
    ov = boxes_overlap(a, b).numpy()
    assert not ((iou > 1e-12) & ~ov).any()
    k = min(len(a), len(b))
    np.testing.assert_allclose(
        box_iou_bev(a[:k], b[:k], aligned=True).numpy(), np.diag(iou[:k, :k])
    )


@given(st.lists(box_st, min_size=0, max_size=12), st.floats(0.0, 0.9))
def test_nms_properties(boxes, thr):
    boxes = np.array(boxes).reshape(-1, 5)
    scores = np.linspace(1.0, 0.0, len(boxes))[::-1].copy()  # distinct, increasing with index
    kept = nms_bev(boxes, scores, thr).tolist()
    iou = box_iou_bev(boxes, boxes).numpy()
    # Kept boxes never suppress each other; every dropped box is suppressed by a better kept one.
    for i in kept:
        assert all(iou[i, j] <= thr for j in kept if j != i)
    for d in set(range(len(boxes))) - set(kept):
        assert any(iou[d, k] > thr and scores[k] > scores[d] for k in kept)
    assert kept == sorted(kept, key=lambda i: -scores[i])


# ---------------------------------------------------------------------------------------------
# time to collision
# ---------------------------------------------------------------------------------------------

TAU_STEP = 1e-3
TAUS = np.arange(0.0, 0.9 + TAU_STEP / 2, TAU_STEP)  # 0, 0.001, ..., 0.9


def corners(x, y, l, w, yaw):
    """[S, 4, 2] corners of boxes at the S positions (x, y), written independently of the ops."""
    loc = np.array([[l, w], [-l, w], [-l, -w], [l, -w]]) / 2
    c, s = math.cos(yaw), math.sin(yaw)
    rot = loc @ np.array([[c, s], [-s, c]])
    return np.stack([x, y], -1)[:, None, :] + rot[None]


def velocities(p, ok):
    """Finite-difference velocities [T, 2] by DESIGN §3, as a plain loop."""
    t = len(p)
    v = np.zeros((t, 2))
    for k in range(t):
        kk = min(k, t - 2)
        if t >= 2 and ok[kk] and ok[kk + 1]:
            v[k] = (p[kk + 1, :2] - p[kk, :2]) / 0.5
    return v


def ttc_brute(ego, ego_size, agents, agent_size, valid):
    """Earliest sampled tau (step 1 ms) at which the shapely polygons intersect."""
    b, n, t = valid.shape
    ttc = np.full((b, n, t), np.inf)
    lateral = np.zeros((b, n, t))
    for s in range(b):
        ve = velocities(ego[s], np.ones(t, bool))
        for j in range(n):
            va = velocities(agents[s, j], valid[s, j])
            for k in range(t):
                p, q = ego[s, k], agents[s, j, k]
                lateral[s, j, k] = abs(
                    -(q[0] - p[0]) * math.sin(p[2]) + (q[1] - p[1]) * math.cos(p[2])
                )
                if k == 0 or not valid[s, j, k]:
                    continue
                ce = corners(p[0] + ve[k, 0] * TAUS, p[1] + ve[k, 1] * TAUS, *ego_size[s], p[2])
                ca = corners(
                    q[0] + va[k, 0] * TAUS, q[1] + va[k, 1] * TAUS, *agent_size[s, j], q[2]
                )
                hit = shapely.intersects(shapely.polygons(ce), shapely.polygons(ca))
                if hit.any():
                    ttc[s, j, k] = TAUS[np.argmax(hit)]
    return ttc, lateral


def random_scenarios(rng, b, n, t=7):
    """Ego driving roughly along +x; agents around it with random headings and speeds."""
    ego = np.zeros((b, t, 3))
    speed = rng.uniform(0, 12, b)
    yaw_rate = rng.uniform(-0.2, 0.2, b)
    for k in range(1, t):
        ego[:, k, 2] = ego[:, k - 1, 2] + yaw_rate * 0.5
        ego[:, k, 0] = ego[:, k - 1, 0] + speed * 0.5 * np.cos(ego[:, k, 2])
        ego[:, k, 1] = ego[:, k - 1, 1] + speed * 0.5 * np.sin(ego[:, k, 2])
    agents = np.zeros((b, n, t, 3))
    start = rng.uniform([-5, -12], [40, 12], (b, n, 2))
    head = rng.uniform(-PI, PI, (b, n))
    v = rng.uniform(0, 12, (b, n))
    for k in range(t):
        agents[:, :, k, 0] = start[..., 0] + v * 0.5 * k * np.cos(head)
        agents[:, :, k, 1] = start[..., 1] + v * 0.5 * k * np.sin(head)
        agents[:, :, k, 2] = head
    ego_size = np.stack([rng.uniform(3.5, 5.5, b), rng.uniform(1.6, 2.2, b)], 1)
    agent_size = np.stack([rng.uniform(0.5, 6, (b, n)), rng.uniform(0.5, 2.5, (b, n))], -1)
    valid = rng.uniform(size=(b, n, t)) > 0.15
    return ego, ego_size, agents, agent_size, valid


def test_ttc_matches_brute_force():
    rng = np.random.default_rng(4)
    args = random_scenarios(rng, 12, 6)
    ttc, lateral = (x.numpy() for x in time_to_collision(*(torch.from_numpy(a) for a in args)))
    ref, lat_ref = ttc_brute(*args)
    finite = np.isfinite(ref)
    assert 20 < finite.sum() < finite.size  # both outcomes are exercised
    assert (ref[finite] == 0).sum() > 0 and (ref[finite] > 0).sum() > 5
    np.testing.assert_array_equal(np.isfinite(ttc), finite)
    # The sampled time is the first sample at or after the true time of impact.
    assert (ttc[finite] <= ref[finite] + 1e-9).all()
    assert (ttc[finite] >= ref[finite] - TAU_STEP - 1e-9).all()
    np.testing.assert_allclose(lateral, lat_ref, atol=1e-9)


def one(ego, agent, valid=None, ego_size=(4.0, 2.0), agent_size=(4.0, 2.0)):
    ego = torch.tensor(ego, dtype=torch.float64)[None]
    agent = torch.tensor(agent, dtype=torch.float64)[None, None]
    t = ego.shape[1]
    valid = (
        torch.ones(1, 1, t, dtype=torch.bool) if valid is None else torch.tensor(valid)[None, None]
    )
    ttc, lat = time_to_collision(
        ego,
        torch.tensor([ego_size], dtype=torch.float64),
        agent,
        torch.tensor([[agent_size]], dtype=torch.float64),
        valid,
    )
    return ttc[0, 0].numpy(), lat[0, 0].numpy()


def test_ttc_head_on():
    # Ego +x at 10 m/s, agent -x at 10 m/s, both 4 m long. k = 1: ego at 5, agent at 25, gap
    # 25 - 5 - 4 = 16 m closing at 20 m/s -> 0.8 s; k = 2: gap 6 m -> 0.3 s; k = 3: both at 15,
    # overlapping -> 0; from k = 4 on they have passed through each other and separate -> inf.
    ego = [[5.0 * k, 0.0, 0.0] for k in range(7)]
    agent = [[30.0 - 5.0 * k, 0.0, PI] for k in range(7)]
    ttc, lat = one(ego, agent)
    assert math.isinf(ttc[0])
    np.testing.assert_allclose(ttc[1:3], [0.8, 0.3], atol=1e-6)
    assert ttc[3] == 0.0 and np.isinf(ttc[4:]).all()
    np.testing.assert_allclose(lat, 0.0, atol=1e-12)


def test_ttc_crossing():
    # Ego +x at 10 m/s; agent heading +y at 10 m/s, crossing x = 10. At k = 1 the ego is at (5, 0)
    # and the agent at (10, -5): x-extents meet when 7 + 10 tau >= 9 (tau >= 0.2), y-extents when
    # -5 + 2 + 10 tau >= -1 (tau >= 0.2) -> TTC 0.2 s, lateral |(-5)| = 5 m.
    ego = [[5.0 * k, 0.0, 0.0] for k in range(7)]
    agent = [[10.0, -10.0 + 5.0 * k, PI / 2] for k in range(7)]
    ttc, lat = one(ego, agent)
    assert ttc[1] == pytest.approx(0.2, abs=1e-6)
    assert lat[1] == pytest.approx(5.0)


def test_ttc_parallel_lane():
    # Agent in the next lane, 3.7 m to the left, slower: boxes never meet, lateral 3.7 m.
    ego = [[5.0 * k, 0.0, 0.0] for k in range(7)]
    agent = [[8.0 + 3.0 * k, 3.7, 0.0] for k in range(7)]
    ttc, lat = one(ego, agent)
    assert np.isinf(ttc).all()
    np.testing.assert_allclose(lat, 3.7, atol=1e-12)
    assert (lat >= 3.5).all()


def test_ttc_already_overlapping_and_stationary():
    # Overlapping at every step (agent 1 m ahead, same motion) -> 0 for k >= 1.
    ego = [[5.0 * k, 0.0, 0.0] for k in range(7)]
    ttc, _ = one(ego, [[1.0 + 5.0 * k, 0.5, 0.2] for k in range(7)])
    assert math.isinf(ttc[0]) and (ttc[1:] == 0).all()
    # Both stationary and apart -> inf.
    still = [[0.0, 0.0, 0.0]] * 7
    ttc, _ = one(still, [[20.0, 0.0, 0.0]] * 7)
    assert np.isinf(ttc).all()
    # Stationary ego, agent parked across its nose (overlapping) -> 0 at every k >= 1.
    ttc, _ = one(still, [[2.5, 1.0, PI / 2]] * 7)
    assert (ttc[1:] == 0).all()


def test_ttc_invalid_agent():
    still = [[0.0, 0.0, 0.0]] * 7
    # Agent at 8 m at k = 1, moving -x at 10 m/s: gap 4 m -> 0.4 s...
    agent = [[13.0 - 5.0 * k, 0.0, 0.0] for k in range(7)]
    ttc, _ = one(still, agent)
    assert ttc[1] == pytest.approx(0.4, abs=1e-6)
    # ... but with step 2 invalid its velocity at k = 1 is 0: no collision within the horizon.
    valid = [True] * 7
    valid[2] = False
    ttc, _ = one(still, agent, valid)
    assert math.isinf(ttc[1]) and math.isinf(ttc[2])
    # Entirely invalid: inf everywhere, even though it overlaps the ego at some steps.
    ttc, _ = one(still, agent, [False] * 7)
    assert np.isinf(ttc).all()
    # NaN padding is allowed where invalid.
    padded = [row if k < 4 else [math.nan] * 3 for k, row in enumerate(agent)]
    ttc, lat = one(still, padded, [True] * 4 + [False] * 3)
    assert np.isinf(ttc[4:]).all() and np.isnan(lat[4:]).all()


def test_ttc_last_step_repeats_previous():
    # T = 3: the velocity at k = 2 is (p2 - p1) / dt for ego and agent.
    ego = [[0.0, 0.0, 0.0], [5.0, 0.0, 0.0], [10.0, 0.0, 0.0]]
    agent = [[40.0, 0.0, 0.0], [20.0, 0.0, 0.0], [19.0, 0.0, 0.0]]
    ttc, _ = one(ego, agent)
    # k = 2: ego at 10 moving +10 m/s, agent at 19 moving -2 m/s -> gap 5 m at 12 m/s.
    assert ttc[2] == pytest.approx(5 / 12, abs=1e-6)


def test_ttc_shapes_and_errors():
    b, n, t = 2, 3, 7
    ego = torch.zeros(b, t, 3)
    es = torch.full((b, 2), 2.0)
    ag = torch.zeros(b, n, t, 3)
    asz = torch.full((b, n, 2), 2.0)
    va = torch.ones(b, n, t, dtype=torch.bool)
    ttc, lat = time_to_collision(ego, es, ag, asz, va)
    assert ttc.shape == lat.shape == (b, n, t) and ttc.dtype == torch.float32
    e0 = time_to_collision(ego[:0], es[:0], ag[:0], asz[:0], va[:0])
    assert e0[0].shape == (0, n, t)
    e1 = time_to_collision(ego, es, ag[:, :0], asz[:, :0], va[:, :0])
    assert e1[0].shape == (b, 0, t)
    cases = {
        "ego:": (ego[..., :2], es, ag, asz, va),
        "ego_size:": (ego, es[:1], ag, asz, va),
        "agents:": (ego, es, ag[:, :, :3], asz, va),
        "agent_size:": (ego, es, ag, asz[..., :1], va),
        "valid:": (ego, es, ag, asz, va[:, :2]),
    }
    for name, args in cases.items():
        with pytest.raises(ValueError, match=name):
            time_to_collision(*args)
    bad = ego.clone()
    bad[0, 3, 1] = float("nan")
    with pytest.raises(ValueError, match="ego: contains NaN"):
        time_to_collision(bad, es, ag, asz, va)
    bad = ag.clone()
    bad[1, 2, 3, 0] = float("inf")
    with pytest.raises(ValueError, match="agents:"):
        time_to_collision(ego, es, bad, asz, va)
    with pytest.raises(ValueError, match="agent_size"):
        time_to_collision(ego, es, ag, -asz, va)
    with pytest.raises(TypeError, match="valid"):
        time_to_collision(ego, es, ag, asz, va.float())
    with pytest.raises(ValueError, match="dt"):
        time_to_collision(ego, es, ag, asz, va, dt=0.0)
    with pytest.raises(ValueError, match="horizon"):
        time_to_collision(ego, es, ag, asz, va, horizon=-1.0)


pose_st = st.tuples(st.floats(-15, 15), st.floats(-15, 15), angle)


@given(
    st.lists(pose_st, min_size=3, max_size=3),
    st.lists(st.lists(pose_st, min_size=3, max_size=3), min_size=1, max_size=3),
    st.floats(-30, 30),
    st.floats(-30, 30),
)
def test_ttc_properties(ego, agents, dx, dy):
    ego = torch.tensor([ego], dtype=torch.float64)
    ag = torch.tensor([agents], dtype=torch.float64)
    n = ag.shape[1]
    es = torch.tensor([[4.0, 2.0]], dtype=torch.float64)
    asz = torch.full((1, n, 2), 1.5, dtype=torch.float64)
    va = torch.ones(1, n, 3, dtype=torch.bool)
    ttc, lat = time_to_collision(ego, es, ag, asz, va)
    fin = torch.isfinite(ttc)
    assert ((ttc[fin] >= 0) & (ttc[fin] <= 0.9)).all()
    assert torch.isinf(ttc[..., 0]).all()
    # TTC is 0 exactly where the boxes overlap at that step.
    eb = torch.cat([ego[0], es.expand(3, 2)], 1)[:, [0, 1, 3, 4, 2]]
    for j in range(n):
        abx = torch.cat([ag[0, j], asz[0, j].expand(3, 2)], 1)[:, [0, 1, 3, 4, 2]]
        ov = boxes_overlap(eb, abx, aligned=True)
        assert ((ttc[0, j, 1:] == 0) == ov[1:]).all()
    # Translating the whole scene changes nothing (up to GJK tolerance).
    shift = torch.tensor([dx, dy, 0.0], dtype=torch.float64)
    ttc2, lat2 = time_to_collision(ego + shift, es, ag + shift, asz, va)
    # The only allowed difference: an entry whose contact grazes the horizon's edge, in that
    # very entry (the finite one of the two lies within 1e-6 s of 0.9 s).
    differ = torch.isfinite(ttc2) != fin
    finite_one = torch.where(fin, ttc, ttc2)
    assert ((finite_one[differ] - 0.9).abs() < 1e-6).all()
    both = fin & torch.isfinite(ttc2)
    torch.testing.assert_close(ttc2[both], ttc[both], atol=1e-6, rtol=0)
    torch.testing.assert_close(lat2, lat, atol=1e-8, rtol=0)


@pytest.mark.parametrize("scale", [1e-6, 1e-3, 1e3])
def test_torch_twin_is_scale_free(scale):
    # The twin's tolerances are relative: tiny (1e-6 m) and large boxes match shapely as
    # metre-sized ones do. (With absolute slacks a 1e-6 m pair gave 0.2023 instead of 0.3153.)
    rng = np.random.default_rng(5)
    a = random_boxes(rng, 30, spread=3.0) * [scale, scale, scale, scale, 1]
    b = random_boxes(rng, 30, spread=3.0) * [scale, scale, scale, scale, 1]
    ref = iou_ref(a, b)
    assert (ref > 0).mean() > 0.2
    twin = box_iou_bev_torch(torch.from_numpy(a), torch.from_numpy(b)).numpy()
    np.testing.assert_allclose(twin, ref, atol=1e-9, rtol=0)
    np.testing.assert_allclose(box_iou_bev(a, b).numpy(), ref, atol=1e-9, rtol=0)
    # Hard cases at that scale: identical, rotated by pi / 2 and pi, touching along an edge.
    base = np.array([[0.0, 0.0, 4.0, 2.0, 0.3]])
    c, s = math.cos(0.3), math.sin(0.3)
    others = np.array(
        [
            [0.0, 0.0, 4.0, 2.0, 0.3],
            [0.0, 0.0, 4.0, 2.0, 0.3 + PI / 2],
            [0.0, 0.0, 4.0, 2.0, 0.3 + PI],
            [4.0 * c, 4.0 * s, 4.0, 2.0, 0.3],
        ]
    )
    k = np.array([scale, scale, scale, scale, 1.0])
    got = box_iou_bev_torch(torch.from_numpy(base * k), torch.from_numpy(others * k)).numpy()
    np.testing.assert_allclose(got[0], [1.0, 1 / 3, 1.0, 0.0], atol=1e-9)


def test_ttc_contact_tolerance():
    # Documented: parry's shape cast may report contact for gaps below ~1e-8 m. A gap of 1e-6 m
    # (boxes sliding past each other edge to edge, random headings) never counts as contact,
    # and a closing gap gives its exact time.
    rng = np.random.default_rng(6)
    b = 400
    yaw = rng.uniform(-PI, PI, b)
    normal = np.stack([-np.sin(yaw), np.cos(yaw)], 1)
    tangent = np.stack([np.cos(yaw), np.sin(yaw)], 1)
    ego = np.zeros((b, 3, 3))
    ego[:, :, 2] = yaw[:, None]
    start = normal * (2 + 1e-6) + tangent * rng.uniform(-3, 3, (b, 1))
    vel = tangent * rng.uniform(-10, 10, (b, 1))
    agents = np.zeros((b, 1, 3, 3))
    for k in range(3):
        agents[:, 0, k, :2] = start + vel * 0.5 * max(k - 1, 0)
        agents[:, 0, k, 2] = yaw
    size = np.tile([4.0, 2.0], (b, 1))
    args = (ego, size, agents, size[:, None], np.ones((b, 1, 3), bool))
    ttc, _ = time_to_collision(*(torch.from_numpy(a) for a in args))
    assert torch.isinf(ttc[:, 0, 1]).all()
    # Closing at 1 m/s across a gap of g: TTC = g s, to within 1e-9 s.
    for gap in (1e-3, 1e-6):
        agents2 = agents.copy()
        for k in range(3):
            agents2[:, 0, k, :2] = normal * (2 + gap - 0.5 * max(k - 1, 0))
        args2 = (ego, size, agents2, size[:, None], np.ones((b, 1, 3), bool))
        ttc2, _ = time_to_collision(*(torch.from_numpy(a) for a in args2))
        np.testing.assert_allclose(ttc2[:, 0, 1].numpy(), gap, atol=1e-9, rtol=0)


@given(st.lists(box_st, min_size=1, max_size=8), st.lists(box_st, min_size=1, max_size=8))
def test_torch_twin_properties(a, b):
    a, b = torch.tensor(a, dtype=torch.float64), torch.tensor(b, dtype=torch.float64)
    ours = box_iou_bev(a, b)
    twin = box_iou_bev_torch(a, b)
    torch.testing.assert_close(twin, ours, atol=1e-7, rtol=0)
    ov, ov_twin = boxes_overlap(a, b), boxes_overlap_torch(a, b)
    # The two overlap tests may only disagree on (numerically) touching pairs, whose IoU is 0.
    assert (ours[ov != ov_twin] == 0).all()


def test_stub_lists_the_geometry_functions():
    import ast
    import inspect
    from pathlib import Path

    stub = Path(_core.__file__).with_name("_core.pyi")
    tree = ast.parse(stub.read_text())
    stubs = {
        f.name: [a.arg for a in f.args.args] for f in tree.body if isinstance(f, ast.FunctionDef)
    }
    for name in ("box_iou_bev", "boxes_overlap", "nms_bev", "time_to_collision"):
        fn = getattr(_core, name)
        sig = inspect.signature(fn)
        assert stubs[name] == list(sig.parameters), name


@pytest.mark.parametrize("op", [box_iou_bev, boxes_overlap])
def test_pairwise_output_too_large_is_a_memory_error(op):
    """2^20 x 2^20 pairs (8 TB of float64) must be refused before anything is allocated."""
    a = torch.zeros((2**20, 5), dtype=torch.float64)
    a[:, 2:4] = 1.0
    with pytest.raises(MemoryError, match="pairwise boxes"):
        op(a, a)
