"""riskmm.ops.voxelize / voxelize_batch / pillar_point_features against a plain-numpy reference of
the spconv PointToVoxel semantics written here, and against spconv itself when it is installed."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st

from riskmm import ops

VS = (0.5, 0.5, 2.0)
PR = (-4.0, -3.0, -2.0, 4.0, 3.0, 2.0)


def reference_voxelize(points, voxel_size, pc_range, max_points, max_voxels):
    """spconv's CPU loop, point by point, in float32; non-finite points dropped."""
    pts = np.asarray(points, dtype=np.float32)
    vs = np.asarray(voxel_size, dtype=np.float32)
    lo = np.asarray(pc_range[:3], dtype=np.float32)
    hi = np.asarray(pc_range[3:], dtype=np.float32)
    grid = [math.floor(float((hi[i] - lo[i]) / vs[i]) + 0.5) for i in range(3)]
    table: dict[tuple[int, int, int], int] = {}
    coords, rows = [], []
    for p in pts:
        if not np.isfinite(p).all():
            continue
        c = [int(np.floor((p[i] - lo[i]) / vs[i])) for i in range(3)]
        if any(c[i] < 0 or c[i] >= grid[i] for i in range(3)):
            continue
        key = (c[2], c[1], c[0])
        if key not in table:
            if len(coords) >= max_voxels:
                continue
            table[key] = len(coords)
            coords.append(key)
            rows.append([])
        v = table[key]
        if len(rows[v]) < max_points:
            rows[v].append(p)
    m, f = len(coords), pts.shape[1]
    voxels = np.zeros((m, max_points, f), dtype=np.float32)
    for v, r in enumerate(rows):
        for s, p in enumerate(r):
            voxels[v, s] = p
    return (
        voxels,
        np.asarray(coords, dtype=np.int32).reshape(m, 3),
        np.asarray([len(r) for r in rows], dtype=np.int32),
    )


def reference_pillar_features(voxels, num_points, coords, voxel_size, pc_range):
    m, p, f = voxels.shape
    out = np.zeros((m, p, f + 6), dtype=np.float64)
    for v in range(m):
        n = num_points[v]
        pts = voxels[v, :n].astype(np.float64)
        mean = pts[:, :3].mean(0) if n else np.zeros(3)
        z, y, x = coords[v, -3:]
        centre = [
            x * voxel_size[0] + voxel_size[0] / 2 + pc_range[0],
            y * voxel_size[1] + voxel_size[1] / 2 + pc_range[1],
            z * voxel_size[2] + voxel_size[2] / 2 + pc_range[2],
        ]
        out[v, :n, :f] = pts
        out[v, :n, f : f + 3] = pts[:, :3] - mean
        out[v, :n, f + 3 :] = pts[:, :3] - centre
    return out


def assert_same(got, expect):
    for g, e, name in zip(got, expect, ("voxels", "coords", "num_points"), strict=True):
        g = g.numpy() if isinstance(g, torch.Tensor) else g
        assert g.shape == e.shape, name
        assert g.dtype == e.dtype, name
        np.testing.assert_array_equal(g, e, err_msg=name)


# Coordinates on and around cell edges and the range bounds, plus arbitrary values, plus the odd
# non-finite one: the cases where floor/bounds rules matter.
_edges = [lo + k * s / 2 for lo, s in ((-4.0, 0.5),) for k in range(-2, 36)]
coord = st.one_of(
    st.sampled_from(_edges),
    st.floats(-5.0, 5.0, width=32),
    st.sampled_from([math.nan, math.inf, -math.inf]),
)


@st.composite
def clouds(draw, max_n=120, f=None):
    f = draw(st.integers(3, 6)) if f is None else f
    n = draw(st.integers(0, max_n))
    pool = draw(st.lists(st.lists(coord, min_size=f, max_size=f), min_size=1, max_size=max_n))
    # Sampling rows from a pool gives exact duplicates and crowded voxels.
    rows = [pool[draw(st.integers(0, len(pool) - 1))] for _ in range(n)]
    return np.asarray(rows, dtype=np.float32).reshape(n, f)


@given(clouds(), st.integers(1, 5), st.integers(1, 40))
def test_voxelize_matches_reference(points, max_points, max_voxels):
    expect = reference_voxelize(points, VS, PR, max_points, max_voxels)
    got = ops.voxelize(
        torch.from_numpy(points),
        voxel_size=VS,
        pc_range=PR,
        max_points=max_points,
        max_voxels=max_voxels,
    )
    assert_same(got, expect)
    twin = ops.voxelize_torch(
        torch.from_numpy(points),
        voxel_size=VS,
        pc_range=PR,
        max_points=max_points,
        max_voxels=max_voxels,
    )
    assert_same(twin, expect)


@given(
    st.integers(3, 6).flatmap(lambda f: st.lists(clouds(max_n=60, f=f), min_size=0, max_size=4)),
    st.integers(1, 4),
    st.integers(1, 30),
)
def test_voxelize_batch_is_clouds_one_by_one(cloud_list, max_points, max_voxels):
    kw = dict(voxel_size=VS, pc_range=PR, max_points=max_points, max_voxels=max_voxels)
    v, c, n = ops.voxelize_batch([torch.from_numpy(x) for x in cloud_list], **kw)
    parts = [reference_voxelize(x, VS, PR, max_points, max_voxels) for x in cloud_list]
    if parts:
        ev = np.concatenate([p[0] for p in parts])
        ec = np.concatenate(
            [np.column_stack([np.full(len(p[1]), b, np.int32), p[1]]) for b, p in enumerate(parts)]
        ).astype(np.int32)
        en = np.concatenate([p[2] for p in parts])
        assert_same((v, c, n), (ev, ec.reshape(-1, 4), en))
        # The torch twin: one vectorised pass over all clouds, the cap per cloud.
        twin = ops.voxel._batch_torch(
            [torch.from_numpy(x) for x in cloud_list], VS, PR, max_points, max_voxels
        )
        assert_same(twin, (ev, ec.reshape(-1, 4), en))
    else:
        assert v.shape == (0, max_points, 4) and c.shape == (0, 4) and n.shape == (0,)


@given(clouds(), st.integers(1, 5))
def test_pillar_point_features_match_reference(points, max_points):
    v, c, n = ops.voxelize(
        torch.from_numpy(points), voxel_size=VS, pc_range=PR, max_points=max_points
    )
    expect = reference_pillar_features(v.numpy(), n.numpy(), c.numpy(), VS, PR)
    got = ops.pillar_point_features(v, n, c, voxel_size=VS, pc_range=PR)
    assert got.shape == (v.shape[0], max_points, points.shape[1] + 6)
    np.testing.assert_allclose(got.numpy(), expect, rtol=0, atol=2e-6)
    twin = ops.pillar_point_features_torch(v, n, c, voxel_size=VS, pc_range=PR)
    np.testing.assert_allclose(twin.numpy(), expect, rtol=0, atol=2e-6)


def test_pillar_features_are_the_ten_pointpillars_channels():
    pts = torch.tensor([[0.1, 0.2, 0.0, 0.5], [0.3, 0.4, -1.0, 0.7]])
    v, c, n = ops.voxelize(pts, voxel_size=VS, pc_range=PR, max_points=3)
    feats = ops.pillar_point_features(v, n, c, voxel_size=VS, pc_range=PR)
    # Cells (x, y) = (floor(4.1 / 0.5), floor(3.2 / 0.5)) = (8, 6) for both; z = floor(2 / 2) = 1
    # and floor(1 / 2) = 0, so two voxels with centres (0.25, 0.25, 1.0) and (0.25, 0.25, -1.0).
    # One point each: the offsets from the mean are 0.
    assert c.tolist() == [[1, 6, 8], [0, 6, 8]]
    expect = torch.tensor(
        [
            [[0.1, 0.2, 0.0, 0.5, 0, 0, 0, -0.15, -0.05, -1.0], [0.0] * 10, [0.0] * 10],
            [[0.3, 0.4, -1.0, 0.7, 0, 0, 0, 0.05, 0.15, 0.0], [0.0] * 10, [0.0] * 10],
        ]
    )
    torch.testing.assert_close(feats, expect, rtol=0, atol=1e-6)


def test_overflow_of_max_points_and_max_voxels_keeps_first_come():
    # Five points in one cell, then points in three new cells.
    pts = torch.tensor(
        [[0.1 * i, 0.1, 0.1, float(i)] for i in range(5)]
        + [[1.1, 0.1, 0.1, 10.0], [2.1, 0.1, 0.1, 11.0], [3.1, 0.1, 0.1, 12.0]]
    )
    v, c, n = ops.voxelize(pts, voxel_size=VS, pc_range=PR, max_points=3, max_voxels=2)
    assert n.tolist() == [3, 1]
    assert v[0, :, 3].tolist() == [0.0, 1.0, 2.0]
    assert v[1, 0, 3].item() == 10.0 and v[1, 1:].abs().sum() == 0
    assert c.tolist() == [[1, 6, 8], [1, 6, 10]]


def test_points_on_range_bounds():
    # min bound is inside (cell 0), max bound is outside (cell == grid).
    pts = torch.tensor([[-4.0, -3.0, -2.0, 1.0], [4.0, 0.0, 0.0, 1.0], [0.0, 3.0, 0.0, 1.0]])
    v, c, n = ops.voxelize(pts, voxel_size=VS, pc_range=PR)
    assert c.tolist() == [[0, 0, 0]] and n.tolist() == [1]


def test_empty_cloud_and_shapes():
    v, c, n = ops.voxelize(torch.zeros((0, 5)), voxel_size=VS, pc_range=PR, max_points=7)
    assert v.shape == (0, 7, 5) and c.shape == (0, 3) and n.shape == (0,)
    assert v.dtype == torch.float32 and c.dtype == torch.int32 and n.dtype == torch.int32


def test_non_contiguous_and_numpy_inputs():
    rng = np.random.default_rng(0)
    base = rng.uniform(-4, 4, size=(500, 8)).astype(np.float32)
    strided = torch.from_numpy(base)[:, ::2]  # [500, 4], non-contiguous
    assert not strided.is_contiguous()
    got = ops.voxelize(strided, voxel_size=VS, pc_range=PR, max_points=4)
    assert_same(got, reference_voxelize(strided.numpy(), VS, PR, 4, 32000))
    got_np = ops.voxelize(np.ascontiguousarray(base[:, :4]), voxel_size=VS, pc_range=PR)
    assert_same(got_np, reference_voxelize(base[:, :4], VS, PR, 32, 32000))


def test_kitti_like_grid_and_large_cloud():
    rng = np.random.default_rng(1)
    n = 20000
    r = rng.uniform(2, 70, n)
    a = rng.uniform(0, 2 * np.pi, n)
    pts = np.stack([r * np.cos(a), r * np.sin(a), rng.uniform(-3, 1, n), rng.uniform(0, 1, n)], 1)
    pts = pts.astype(np.float32)
    kw = dict(voxel_size=(0.4, 0.4, 4.0), pc_range=(-70.4, -40.0, -3.0, 70.4, 40.0, 1.0))
    got = ops.voxelize(torch.from_numpy(pts), **kw, max_points=5, max_voxels=3000)
    assert_same(got, reference_voxelize(pts, kw["voxel_size"], kw["pc_range"], 5, 3000))
    assert ops.grid_size(**kw) == (352, 200, 1)


@pytest.mark.parametrize(
    "kwargs, exc, match",
    [
        (dict(points=torch.zeros((4, 4), dtype=torch.float64)), TypeError, "points"),
        (dict(points=torch.zeros((4,))), ValueError, "points"),
        (dict(points=torch.zeros((4, 2))), ValueError, "points"),
        (dict(voxel_size=(0.5, 0.0, 1.0)), ValueError, "voxel_size"),
        (dict(voxel_size=(0.5, 0.5)), ValueError, "voxel_size"),
        (dict(voxel_size=(0.5, math.nan, 1.0)), ValueError, "voxel_size"),
        (dict(pc_range=(4.0, -3.0, -2.0, -4.0, 3.0, 2.0)), ValueError, "pc_range"),
        (dict(max_points=0), ValueError, "max_points"),
        (dict(max_voxels=0), ValueError, "max_voxels"),
        (dict(max_voxels=2.5), TypeError, "max_voxels"),
        (dict(points=[[0.0, 0.0, 0.0]]), TypeError, "points"),
    ],
)
def test_bad_input_names_the_argument(kwargs, exc, match):
    args = dict(points=torch.zeros((4, 4)), voxel_size=VS, pc_range=PR)
    args.update(kwargs)
    points = args.pop("points")
    with pytest.raises(exc, match=match):
        ops.voxelize(points, **args)


def test_bad_batch_input():
    with pytest.raises(ValueError, match=r"clouds\[1\]"):
        ops.voxelize_batch([torch.zeros((3, 4)), torch.zeros((3, 5))], voxel_size=VS, pc_range=PR)
    with pytest.raises(TypeError, match=r"clouds\[0\]"):
        ops.voxelize_batch([torch.zeros((3, 4), dtype=torch.float16)], voxel_size=VS, pc_range=PR)
    with pytest.raises(TypeError, match="clouds"):
        ops.voxelize_batch(torch.zeros((3, 4)), voxel_size=VS, pc_range=PR)


def test_rust_core_errors_are_python_exceptions():
    from riskmm import _core

    pts = np.zeros((3, 4), dtype=np.float32)
    with pytest.raises(ValueError, match="voxel_size"):
        _core.voxelize(pts, (0.0, 1.0, 1.0), PR, 1, 1)
    with pytest.raises(ValueError, match="max_voxels"):
        _core.voxelize(pts, VS, PR, 1, 0)
    with pytest.raises(ValueError, match="num_points"):
        _core.pillar_point_features(
            np.zeros((1, 2, 4), np.float32),
            np.array([3], np.int32),
            np.zeros((1, 3), np.int32),
            VS,
            PR,
        )


def _spconv():
    try:
        from spconv.pytorch.utils import PointToVoxel
    except Exception:  # noqa: BLE001 - any import failure means "not available"
        return None
    return PointToVoxel


@pytest.mark.skipif(_spconv() is None, reason="spconv is not installed (pip install riskmm[bench])")
@given(clouds(), st.integers(1, 5), st.integers(1, 40))
def test_equal_to_spconv_point_to_voxel(points, max_points, max_voxels):
    finite = points[np.isfinite(points).all(1)]
    gen = _spconv()(
        vsize_xyz=list(VS),
        coors_range_xyz=list(PR),
        num_point_features=finite.shape[1],
        max_num_voxels=max_voxels,
        max_num_points_per_voxel=max_points,
    )
    expect = [t.numpy() for t in gen(torch.from_numpy(np.ascontiguousarray(finite)))]
    got = ops.voxelize(
        torch.from_numpy(finite),
        voxel_size=VS,
        pc_range=PR,
        max_points=max_points,
        max_voxels=max_voxels,
    )
    assert_same(got, expect)


@pytest.mark.skipif(_spconv() is None, reason="spconv is not installed (pip install riskmm[bench])")
def test_equal_to_spconv_on_a_lidar_sized_cloud():
    rng = np.random.default_rng(2)
    n = 100_000
    r = 2 + 70 * rng.uniform(0, 1, n) ** 2
    a = rng.uniform(0, 2 * np.pi, n)
    pts = np.stack([r * np.cos(a), r * np.sin(a), rng.uniform(-3, 1, n), rng.uniform(0, 1, n)], 1)
    pts = pts.astype(np.float32)
    vs, pr = [0.16, 0.16, 4.0], [-70.4, -40.0, -3.0, 70.4, 40.0, 1.0]
    gen = _spconv()(vs, pr, 4, 16000, 32)
    expect = [t.numpy() for t in gen(torch.from_numpy(pts))]
    got = ops.voxelize(torch.from_numpy(pts), voxel_size=vs, pc_range=pr, max_voxels=16000)
    assert_same(got, expect)


# ------------------------------------------------------------------------------------------------
# dynamic voxels: voxelize_dynamic / voxelize_dynamic_batch / pillar_segments /
# point_features_dynamic
# ------------------------------------------------------------------------------------------------


def reference_voxelize_dynamic(points, voxel_size, pc_range):
    """Point by point in float32, as ``reference_voxelize`` but with no caps and no padding."""
    pts = np.asarray(points, dtype=np.float32)
    vs = np.asarray(voxel_size, dtype=np.float32)
    lo = np.asarray(pc_range[:3], dtype=np.float32)
    hi = np.asarray(pc_range[3:], dtype=np.float32)
    grid = [math.floor(float((hi[i] - lo[i]) / vs[i]) + 0.5) for i in range(3)]
    table: dict[tuple[int, int, int], int] = {}
    coords, point_voxel = [], []
    for p in pts:
        c = [int(np.floor((p[i] - lo[i]) / vs[i])) if np.isfinite(p[i]) else -1 for i in range(3)]
        if not np.isfinite(p).all() or any(c[i] < 0 or c[i] >= grid[i] for i in range(3)):
            point_voxel.append(-1)
            continue
        key = (c[2], c[1], c[0])
        if key not in table:
            table[key] = len(coords)
            coords.append(key)
        point_voxel.append(table[key])
    return (
        np.asarray(coords, dtype=np.int32).reshape(len(coords), 3),
        np.asarray(point_voxel, dtype=np.int64),
    )


def reference_segments(point_voxel, m):
    order = [i for v in range(m) for i in range(len(point_voxel)) if point_voxel[i] == v]
    counts = [int((np.asarray(point_voxel) == v).sum()) for v in range(m)]
    return np.asarray(order, dtype=np.int64), np.asarray(counts, dtype=np.int64)


def assert_equal_arrays(got, expect, names):
    for g, e, name in zip(got, expect, names, strict=True):
        g = g.numpy() if isinstance(g, torch.Tensor) else g
        assert g.shape == e.shape and g.dtype == e.dtype, (name, g.shape, e.shape, g.dtype)
        np.testing.assert_array_equal(g, e, err_msg=name)


DYN = ("coords", "point_voxel")


@given(clouds())
def test_voxelize_dynamic_matches_reference(points):
    expect = reference_voxelize_dynamic(points, VS, PR)
    t = torch.from_numpy(points)
    assert_equal_arrays(ops.voxelize_dynamic(t, voxel_size=VS, pc_range=PR), expect, DYN)
    assert_equal_arrays(ops.voxelize_dynamic_torch(t, voxel_size=VS, pc_range=PR), expect, DYN)


@given(clouds())
def test_voxelize_dynamic_agrees_with_padded_voxelize(points):
    """Same voxels as ``voxelize`` without caps, and each voxel holds its points in input order."""
    t = torch.from_numpy(points)
    coords, pv = ops.voxelize_dynamic(t, voxel_size=VS, pc_range=PR)
    v, c, n = ops.voxelize(t, voxel_size=VS, pc_range=PR, max_points=200, max_voxels=10**6)
    assert torch.equal(coords, c)
    counts = torch.bincount(pv[pv >= 0], minlength=coords.shape[0])
    assert counts.tolist() == n.tolist()
    for vox in range(coords.shape[0]):
        mine = t[(pv == vox).nonzero().squeeze(1)]
        assert torch.equal(mine, v[vox, : n[vox]])


@given(
    st.integers(3, 6).flatmap(lambda f: st.lists(clouds(max_n=60, f=f), min_size=0, max_size=5)),
)
def test_voxelize_dynamic_batch_offsets(cloud_list):
    ts = [torch.from_numpy(x) for x in cloud_list]
    got = ops.voxelize_dynamic_batch(ts, voxel_size=VS, pc_range=PR)
    coords, pvs, m = [], [], 0
    for b, x in enumerate(cloud_list):
        c, pv = reference_voxelize_dynamic(x, VS, PR)
        coords.append(np.column_stack([np.full(len(c), b, np.int32), c]).astype(np.int32))
        pvs.append(np.where(pv >= 0, pv + m, pv))
        m += len(c)
    expect = (
        np.concatenate(coords).reshape(-1, 4) if coords else np.zeros((0, 4), np.int32),
        np.concatenate(pvs).astype(np.int64) if pvs else np.zeros((0,), np.int64),
    )
    assert_equal_arrays(got, expect, DYN)
    if ts:
        twin = ops.voxel._dynamic_batch_torch(ts, VS, PR)
        assert_equal_arrays(twin, expect, DYN)


def _sweep(n, seed):
    rng = np.random.default_rng(seed)
    r = 2 + 70 * rng.uniform(0, 1, n) ** 2
    a = rng.uniform(0, 2 * np.pi, n)
    pts = np.stack([r * np.cos(a), r * np.sin(a), rng.uniform(-3, 1, n), rng.uniform(0, 1, n)], 1)
    return pts.astype(np.float32)


def test_voxelize_dynamic_large_cloud_and_batch():
    """A LiDAR-sized cloud (several parallel tasks in the cell pass): Rust = twin = padded."""
    kw = dict(voxel_size=(0.16, 0.16, 4.0), pc_range=(-70.4, -40.0, -3.0, 70.4, 40.0, 1.0))
    pts = _sweep(150_000, 3)
    pts[::97, 0] = np.nan
    t = torch.from_numpy(pts)
    got = ops.voxelize_dynamic(t, **kw)
    twin = ops.voxelize_dynamic_torch(t, **kw)
    assert_equal_arrays(got, [x.numpy() for x in twin], DYN)
    _, c, n = ops.voxelize(t, **kw, max_points=1, max_voxels=10**6)
    assert torch.equal(got[0], c) and int((got[1] >= 0).sum()) > 0
    assert bool((got[1][::97] == -1).all())
    clouds_ = [t, t[:1000], torch.zeros((0, 4)), t[5000:]]
    bc, bpv = ops.voxelize_dynamic_batch(clouds_, **kw)
    tc, tpv = ops.voxel._dynamic_batch_torch(clouds_, *kw.values())
    assert torch.equal(bc, tc) and torch.equal(bpv, tpv)


@given(clouds())
def test_pillar_segments_is_a_stable_counting_sort(points):
    coords, pv = ops.voxelize_dynamic(torch.from_numpy(points), voxel_size=VS, pc_range=PR)
    expect = reference_segments(pv.numpy(), coords.shape[0])
    assert_equal_arrays(ops.pillar_segments(pv, coords.shape[0]), expect, ("order", "counts"))
    assert_equal_arrays(ops.pillar_segments_torch(pv, coords.shape[0]), expect, ("order", "counts"))


@given(st.integers(3, 6).flatmap(lambda f: st.lists(clouds(f=f), min_size=1, max_size=3)))
def test_point_features_dynamic_equal_padded_features(cloud_list):
    """Bit-equal to ``pillar_point_features`` row for row when no voxel is capped."""
    ts = [torch.from_numpy(x) for x in cloud_list]
    kw = dict(voxel_size=VS, pc_range=PR)
    coords, pv = ops.voxelize_dynamic_batch(ts, **kw)
    pts = torch.cat(ts)
    feats = ops.point_features_dynamic(pts, pv, coords, **kw)
    f = pts.shape[1]
    assert feats.shape == (pts.shape[0], f + 6) and feats.dtype == torch.float32
    v, c, n = ops.voxelize_batch(ts, **kw, max_points=200, max_voxels=10**6)
    assert torch.equal(c, coords)
    padded = ops.pillar_point_features(v, n, c, **kw)
    order, counts = ops.pillar_segments(pv, coords.shape[0])
    expect = torch.zeros_like(feats)
    slot = torch.cat([torch.arange(k) for k in counts.tolist()]) if len(counts) else order
    vox = torch.repeat_interleave(torch.arange(len(counts)), counts)
    expect[order] = padded[vox, slot]
    assert torch.equal(feats, expect)
    twin = ops.point_features_dynamic_torch(pts, pv, coords, **kw)
    torch.testing.assert_close(twin, expect, rtol=0, atol=1e-5)
    # One cloud with [M, 3] coords: the rows of cloud 0 (its voxels come first in the batch).
    c0, pv0 = ops.voxelize_dynamic(ts[0], **kw)
    single = ops.point_features_dynamic(ts[0], pv0, c0, **kw)
    assert torch.equal(single, feats[: len(ts[0])])


def test_point_features_dynamic_ten_channels_by_hand():
    pts = torch.tensor([[0.1, 0.2, 0.0, 0.5], [0.3, 0.4, 0.5, 0.7], [9.0, 0.0, 0.0, 1.0]])
    coords, pv = ops.voxelize_dynamic(pts, voxel_size=VS, pc_range=PR)
    assert pv.tolist() == [0, 0, -1] and coords.tolist() == [[1, 6, 8]]
    feats = ops.point_features_dynamic(pts, pv, coords, voxel_size=VS, pc_range=PR)
    # Mean (0.2, 0.3, 0.25); centre of cell (x 8, y 6, z 1) is (0.25, 0.25, 1.0).
    expect = torch.tensor(
        [
            [0.1, 0.2, 0.0, 0.5, -0.1, -0.1, -0.25, -0.15, -0.05, -1.0],
            [0.3, 0.4, 0.5, 0.7, 0.1, 0.1, 0.25, 0.05, 0.15, -0.5],
            [0.0] * 10,
        ]
    )
    torch.testing.assert_close(feats, expect, rtol=0, atol=1e-6)


def test_dynamic_empty_inputs():
    kw = dict(voxel_size=VS, pc_range=PR)
    c, pv = ops.voxelize_dynamic(torch.zeros((0, 4)), **kw)
    assert c.shape == (0, 3) and c.dtype == torch.int32
    assert pv.shape == (0,) and pv.dtype == torch.int64
    c, pv = ops.voxelize_dynamic_batch([], **kw)
    assert c.shape == (0, 4) and pv.shape == (0,)
    order, counts = ops.pillar_segments(torch.full((3,), -1), 0)
    assert order.shape == (0,) and counts.shape == (0,)
    feats = ops.point_features_dynamic(torch.ones((2, 4)), torch.full((2,), -1), c, **kw)
    assert torch.equal(feats, torch.zeros((2, 10)))


@pytest.mark.parametrize(
    "call, exc, match",
    [
        (
            lambda: ops.voxelize_dynamic(
                torch.zeros((4, 4), dtype=torch.float64), voxel_size=VS, pc_range=PR
            ),
            TypeError,
            "points",
        ),
        (
            lambda: ops.voxelize_dynamic(torch.zeros((4, 2)), voxel_size=VS, pc_range=PR),
            ValueError,
            "points",
        ),
        (
            lambda: ops.voxelize_dynamic(
                torch.zeros((4, 4)), voxel_size=(0.5, -1.0, 1.0), pc_range=PR
            ),
            ValueError,
            "voxel_size",
        ),
        (
            lambda: ops.voxelize_dynamic(
                torch.zeros((4, 4)), voxel_size=VS, pc_range=(0, 0, 0, 0, 1, 1)
            ),
            ValueError,
            "pc_range",
        ),
        (
            lambda: ops.voxelize_dynamic(
                torch.zeros((4, 4)), voxel_size=(1e-7,) * 3, pc_range=(0, 0, 0, 90, 90, 90)
            ),
            ValueError,
            "voxel_size",
        ),
        (
            lambda: ops.voxelize_dynamic_batch(
                [torch.zeros((3, 4)), torch.zeros((3, 5))], voxel_size=VS, pc_range=PR
            ),
            ValueError,
            r"clouds\[1\]",
        ),
        (
            lambda: ops.voxelize_dynamic_batch(torch.zeros((3, 4)), voxel_size=VS, pc_range=PR),
            TypeError,
            "clouds",
        ),
        (lambda: ops.pillar_segments(torch.tensor([0, 3]), 3), ValueError, "point_voxel"),
        (lambda: ops.pillar_segments(torch.tensor([0, -2]), 3), ValueError, "point_voxel"),
        (lambda: ops.pillar_segments_torch(torch.tensor([0, 3]), 3), ValueError, "point_voxel"),
        (
            lambda: ops.pillar_segments(torch.tensor([0, 1], dtype=torch.int32), 3),
            TypeError,
            "point_voxel",
        ),
        (lambda: ops.pillar_segments(torch.tensor([0]), -1), ValueError, "num_voxels"),
        (lambda: ops.pillar_segments(torch.tensor([0]), 1.0), TypeError, "num_voxels"),
        (
            lambda: ops.point_features_dynamic(
                torch.zeros((2, 4)),
                torch.zeros(3, dtype=torch.int64),
                torch.zeros((1, 3), dtype=torch.int32),
                voxel_size=VS,
                pc_range=PR,
            ),
            ValueError,
            "point_voxel",
        ),
        (
            lambda: ops.point_features_dynamic(
                torch.zeros((2, 4)),
                torch.tensor([0, 1]),
                torch.zeros((1, 3), dtype=torch.int32),
                voxel_size=VS,
                pc_range=PR,
            ),
            ValueError,
            "point_voxel",
        ),
        (
            lambda: ops.point_features_dynamic(
                torch.zeros((2, 4)),
                torch.tensor([0, 0]),
                torch.zeros((1, 2), dtype=torch.int32),
                voxel_size=VS,
                pc_range=PR,
            ),
            ValueError,
            "coords",
        ),
        (
            lambda: ops.point_features_dynamic(
                torch.zeros((2, 4)),
                torch.tensor([0, 0]),
                torch.zeros((1, 3), dtype=torch.int64),
                voxel_size=VS,
                pc_range=PR,
            ),
            TypeError,
            "coords",
        ),
    ],
)
def test_dynamic_bad_input_names_the_argument(call, exc, match):
    with pytest.raises(exc, match=match):
        call()


@pytest.mark.skipif(_spconv() is None, reason="spconv is not installed (pip install riskmm[bench])")
@given(clouds())
def test_voxelize_dynamic_coords_equal_spconv(points):
    finite = np.ascontiguousarray(points[np.isfinite(points).all(1)])
    gen = _spconv()(
        vsize_xyz=list(VS),
        coors_range_xyz=list(PR),
        num_point_features=finite.shape[1],
        max_num_voxels=10**5,
        max_num_points_per_voxel=1,
    )
    _, expect, _, expect_pv = gen.generate_voxel_with_id(torch.from_numpy(finite))
    coords, pv = ops.voxelize_dynamic(torch.from_numpy(points), voxel_size=VS, pc_range=PR)
    assert torch.equal(coords, expect)
    # spconv's point -> voxel map (its pc_voxel_id) is ours on the finite points.
    assert torch.equal(pv[torch.from_numpy(np.isfinite(points).all(1))], expect_pv)


@pytest.mark.skipif(_spconv() is None, reason="spconv is not installed (pip install riskmm[bench])")
def test_voxelize_dynamic_coords_equal_spconv_on_a_lidar_sized_cloud():
    pts = _sweep(100_000, 2)
    vs, pr = [0.16, 0.16, 4.0], [-70.4, -40.0, -3.0, 70.4, 40.0, 1.0]
    gen = _spconv()(vs, pr, 4, 10**6, 1)
    _, expect, _, expect_pv = gen.generate_voxel_with_id(torch.from_numpy(pts))
    coords, pv = ops.voxelize_dynamic(torch.from_numpy(pts), voxel_size=vs, pc_range=pr)
    assert torch.equal(coords, expect) and torch.equal(pv, expect_pv)
    assert int((pv >= 0).sum()) > 80_000


# ------------------------------------------------------------------------------------------------
# sizes that cannot exist: MemoryError / ValueError, quickly, without allocating
# ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("max_points", [2**62, 2**40, 2**63 - 1])
def test_huge_max_points_is_a_memory_error(max_points):
    kw = dict(voxel_size=VS, pc_range=PR, max_points=max_points)
    pts = torch.rand(50, 4)
    with pytest.raises(MemoryError, match="voxels"):
        ops.voxelize(pts, **kw)
    with pytest.raises(MemoryError, match="voxels"):
        ops.voxelize_batch([pts, pts], **kw)
    with pytest.raises(MemoryError, match="voxels"):
        ops.voxelize_torch(pts, **kw)


def test_sizes_past_the_index_range_are_value_errors():
    with pytest.raises(ValueError, match="max_points"):
        ops.voxelize(torch.rand(5, 4), voxel_size=VS, pc_range=PR, max_points=2**64)
    with pytest.raises(ValueError, match="max_voxels"):
        ops.voxelize(torch.rand(5, 4), voxel_size=VS, pc_range=PR, max_voxels=2**63)
    # 1e9 cells per axis pass the per-axis limit, but 1e27 cells in all do not fit an index.
    with pytest.raises(ValueError, match="voxel_size"):
        ops.voxelize_dynamic(
            torch.rand(5, 4), voxel_size=(1e-3,) * 3, pc_range=(0, 0, 0, 1e6, 1e6, 1e6)
        )


def _count_threads(n_workers, env, monkeypatch):
    import torch.utils.data as tud

    from riskmm import _core

    class Threads(tud.Dataset):
        def __len__(self):
            return n_workers

        def __getitem__(self, i):
            return _core.num_threads()

    for k in ("RISKMM_NUM_THREADS", "RAYON_NUM_THREADS", "LOCAL_WORLD_SIZE"):
        monkeypatch.delenv(k, raising=False)
    for k, v in env.items():
        monkeypatch.setenv(k, v)
    loader = tud.DataLoader(
        Threads(), batch_size=None, num_workers=n_workers, multiprocessing_context="fork"
    )
    return sorted(int(x) for x in loader)


@pytest.mark.parametrize(
    "n_workers, env, expect",
    [
        (2, {"RAYON_NUM_THREADS": "4"}, 2),  # a worker gets its share: 4 cores / 2 workers
        (2, {"RAYON_NUM_THREADS": "3"}, 1),  # rounded down
        (2, {"RAYON_NUM_THREADS": "1"}, 1),  # never less than 1
        (2, {"RAYON_NUM_THREADS": "4", "RISKMM_NUM_THREADS": "3"}, 3),  # explicit wins
        # torchrun: 16 cores shared by 4 ranks, each rank's 2 workers get 2 threads each
        (2, {"RAYON_NUM_THREADS": "16", "LOCAL_WORLD_SIZE": "4"}, 2),
        (2, {"RAYON_NUM_THREADS": "4", "LOCAL_WORLD_SIZE": "8"}, 1),  # never less than 1
    ],
)
def test_forked_dataloader_worker_pool_is_its_share_of_the_cores(
    n_workers, env, expect, monkeypatch
):
    assert _count_threads(n_workers, env, monkeypatch) == [expect] * n_workers


def test_batch_twins_take_one_pass_over_all_clouds(monkeypatch):
    """The batch twins (the path of CUDA tensors) run the grid rule once for the whole batch, not
    once per cloud (each pass costs host syncs: nonzero, unique)."""
    calls = []
    real = ops.voxel._first_appearance
    monkeypatch.setattr(
        ops.voxel, "_first_appearance", lambda *a, **k: calls.append(1) or real(*a, **k)
    )
    clouds_ = [torch.from_numpy(_sweep(500, s)) for s in range(12)]
    c, pv = ops.voxel._dynamic_batch_torch(clouds_, VS, PR)
    v, bc, n = ops.voxel._batch_torch(clouds_, VS, PR, 4, 50)
    assert len(calls) == 2
    rc, rpv = ops.voxelize_dynamic_batch(clouds_, voxel_size=VS, pc_range=PR)
    assert torch.equal(c, rc) and torch.equal(pv, rpv)
    got = ops.voxelize_batch(clouds_, voxel_size=VS, pc_range=PR, max_points=4, max_voxels=50)
    assert all(torch.equal(a, b) for a, b in zip((v, bc, n), got, strict=True))


@given(
    st.lists(clouds(max_n=60, f=4), min_size=1, max_size=5),
    st.integers(0, 2**31 - 1),
)
def test_the_packed_form_equals_the_batch_form(cloud_list, seed):
    """``voxelize_dynamic_packed`` (the pillars' GPU path) on the concatenated clouds and their
    cloud index gives ``voxelize_dynamic_batch``'s result, Rust and twin alike; and the pillars'
    ``pack_clouds`` (no host read) packs exactly what ``split_clouds`` splits."""
    from riskmm.models.pillars import pack_clouds, split_clouds

    ts = [torch.from_numpy(x) for x in cloud_list]
    want = ops.voxelize_dynamic_batch(ts, voxel_size=VS, pc_range=PR)
    cat = torch.cat(ts)
    cl = torch.cat([torch.full((len(t),), i, dtype=torch.int64) for i, t in enumerate(ts)])
    got = ops.voxelize_dynamic_packed(cat, cl, len(ts), voxel_size=VS, pc_range=PR)
    twin = ops.voxel._dynamic_packed_torch(cat, cl, VS, PR)
    for a, b in ((got, want), (twin, want)):
        assert torch.equal(a[0], b[0]) and torch.equal(a[1], b[1])
    # pack vs split on a shuffled, partly skipped set of clouds
    rng = np.random.default_rng(seed)
    n_c = len(ts) + 2
    point_cloud = torch.from_numpy(rng.integers(0, n_c, len(cat)))
    clouds_ = torch.from_numpy(np.sort(rng.choice(n_c, size=max(1, n_c // 2), replace=False)))
    parts, _ = split_clouds(cat, point_cloud, clouds_)
    pts, rank = pack_clouds(cat, point_cloud, clouds_)
    torch.testing.assert_close(pts, torch.cat(parts), rtol=0, atol=0, equal_nan=True)
    assert rank.tolist() == [i for i, p in enumerate(parts) for _ in range(len(p))]


def test_batch_twins_syncs_do_not_grow_with_the_clouds():
    from riskmm.engine.syncs import CountSyncs

    totals = []
    for n in (1, 12):
        clouds_ = [torch.from_numpy(_sweep(300, s)) for s in range(n)]
        with CountSyncs() as c:
            ops.voxel._dynamic_batch_torch(clouds_, VS, PR)
            ops.voxel._batch_torch(clouds_, VS, PR, 4, 50)
        totals.append(c.total)
    assert totals[0] == totals[1], totals


def test_rust_core_reads_fortran_ordered_arrays_in_logical_order():
    """``riskmm._core`` called directly with Fortran-ordered arrays (contiguous, but column-major
    in memory) gives the C-ordered array's result: the bindings copy them in logical order."""
    from riskmm import _core

    pts = _sweep(2000, 5)
    kw = ((0.5, 0.5, 8.0), (-40.0, -40.0, -4.0, 40.0, 40.0, 4.0))
    f = np.asfortranarray(pts)
    assert not f.flags.c_contiguous and f.flags.f_contiguous
    for got, want in (
        (_core.voxelize(f, *kw, 8, 10_000), _core.voxelize(pts, *kw, 8, 10_000)),
        (_core.voxelize_dynamic(f, *kw), _core.voxelize_dynamic(pts, *kw)),
        (
            _core.voxelize_dynamic_batch([f, pts[:10]], *kw),
            _core.voxelize_dynamic_batch([pts, pts[:10]], *kw),
        ),
    ):
        assert all(np.array_equal(a, b) for a, b in zip(got, want, strict=True))
    boxes = np.random.default_rng(0).uniform(1, 5, (6, 5))
    assert np.array_equal(
        _core.box_iou_bev(np.asfortranarray(boxes), boxes, False),
        _core.box_iou_bev(boxes, boxes, False),
    )


def test_batch_twins_fall_back_where_cloud_and_cell_overflow_one_key():
    """A grid the Rust op accepts (4e18 cells) and 4 clouds: (cloud, cell) does not fit one int64
    key, so the twins go cloud by cloud, and still equal the Rust op."""
    vs, pr = (1.0, 1.0, 1.0), (0.0, 0.0, 0.0, 1e9, 1e9, 4.0)
    clouds_ = [torch.tensor([[0.5, 0.5, 0.5, 1.0], [7.5, 3.5, 2.5, 2.0]]) for _ in range(4)]
    rc, rpv = ops.voxelize_dynamic_batch(clouds_, voxel_size=vs, pc_range=pr)
    tc, tpv = ops.voxel._dynamic_batch_torch(clouds_, vs, pr)
    assert torch.equal(rc, tc) and torch.equal(rpv, tpv)
    got = ops.voxelize_batch(clouds_, voxel_size=vs, pc_range=pr, max_points=2, max_voxels=10)
    twin = ops.voxel._batch_torch(clouds_, vs, pr, 2, 10)
    assert all(torch.equal(a, b) for a, b in zip(got, twin, strict=True))


@pytest.mark.parametrize(
    "cloud, n_clouds, field",
    [
        ([0, 1, 0, 1], 2, "cloud"),  # not non-decreasing: the split would mix clouds
        ([0, 0, 1, 2], 2, "cloud"),  # a cloud past n_clouds
        ([-1, 0, 0, 1], 2, "cloud"),
        ([0, 0, 1, 1], -1, "n_clouds"),
        ([0, 0, 1, 1], 2.0, "n_clouds"),
    ],
)
def test_packed_clouds_the_host_path_cannot_split_are_refused(cloud, n_clouds, field):
    from riskmm.ops import voxelize_dynamic_packed

    pts = torch.rand(4, 4) * 10.0
    with pytest.raises(ValueError, match=field):
        voxelize_dynamic_packed(
            pts,
            torch.tensor(cloud),
            n_clouds,
            voxel_size=(0.4, 0.4, 4.0),
            pc_range=(0, 0, -3, 12.8, 12.8, 1),
        )
