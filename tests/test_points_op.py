"""riskmm.data._points.move_and_crop (the Rust op ``riskmm._core.move_and_crop``) against the numpy
code of the sample builder it replaced, kept here as the reference: the same bits, not just close
values."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from riskmm.data._points import move_and_crop
from riskmm.data.transforms import x_to_world

LO = np.array([-70.4004, -40.0004, -8.012], np.float32)
HI = np.array([70.4004, 40.0004, 4.012], np.float32)


def reference(clouds, moves, cloud_ids, lo, hi):
    """``V2XSampleDataset._lidar`` / ``_move_and_crop`` before the Rust op, verbatim (on copies:
    it moved the clouds in place)."""
    clouds = [np.require(c, np.float32, "CW").copy() for c in clouds]
    keeps = []
    for pts, move in zip(clouds, moves, strict=True):
        if move is None:
            x, y, z = pts[:, 0], pts[:, 1], pts[:, 2]
        else:
            r = move[:3, :3].astype(np.float32)
            o = move[:3, 3].astype(np.float32)
            x0, y0, z0 = pts[:, 0].copy(), pts[:, 1].copy(), pts[:, 2].copy()
            with np.errstate(invalid="ignore", over="ignore"):  # inf - inf, huge products
                x, y, z = (r[i, 0] * x0 + r[i, 1] * y0 + r[i, 2] * z0 + o[i] for i in range(3))
            pts[:, 0], pts[:, 1], pts[:, 2] = x, y, z
        keep = np.isfinite(pts[:, 3])
        for i, c in enumerate((x, y, z)):
            keep &= (c >= lo[i]) & (c <= hi[i])  # NaN compares False
        keeps.append(keep)
    sizes = [int(keep.sum()) for keep in keeps]
    points = np.empty((sum(sizes), 4), np.float32)
    start = 0
    for pts, keep, n in zip(clouds, keeps, sizes, strict=True):
        if n == len(pts):
            points[start : start + n] = pts
        else:
            np.compress(keep, pts, axis=0, out=points[start : start + n])
        start += n
    point_cloud = np.repeat(np.asarray(cloud_ids, np.int64), sizes)
    return points, point_cloud


def assert_same_bits(got, want):
    for g, w in zip(got, want, strict=True):
        assert g.dtype == w.dtype and g.shape == w.shape
        assert g.tobytes() == w.tobytes()


def cloud(rng: np.random.Generator, n: int, special: float = 0.05) -> np.ndarray:
    """``[n, 4]`` float32 around the grid (some outside), a share of coordinates and intensities
    NaN / ±inf, some exactly on the bounds or a few ulps off them."""
    pts = rng.uniform(1.3 * LO.min(), 1.3 * HI.max(), (n, 4)).astype(np.float32)
    pts[:, 2] = rng.uniform(-12, 8, n)
    pts[:, 3] = rng.uniform(0, 1, n)
    for axis in range(3):
        face = rng.uniform(size=n) < 0.1
        side = np.where(rng.uniform(size=n) < 0.5, LO[axis], HI[axis])
        ulps = rng.integers(-3, 4, n).astype(np.float32)
        pts[face, axis] = (side + ulps * np.spacing(side))[face]
    bad = rng.uniform(size=(n, 4)) < special
    pts[bad] = rng.choice(np.array([np.nan, np.inf, -np.inf], np.float32), int(bad.sum()))
    return pts


def move(kind: str, rng: np.random.Generator) -> np.ndarray | None:
    if kind == "none":
        return None
    if kind == "identity":
        return np.eye(4)
    pose = [*rng.uniform(-20, 20, 3), *rng.uniform(-5, 5, 1), *rng.uniform(-180, 180, 1), 0.0]
    return x_to_world(np.array(pose))


@given(
    st.lists(
        st.tuples(st.integers(0, 300), st.sampled_from(["none", "identity", "rigid"])),
        max_size=6,
    ),
    st.integers(0, 2**32 - 1),
)
def test_matches_the_numpy_reference(spec, seed):
    rng = np.random.default_rng(seed)
    clouds = [cloud(rng, n) for n, _ in spec]
    moves = [move(kind, rng) for _, kind in spec]
    ids = [int(i) for i in rng.integers(0, 100, len(spec))]
    before = [c.copy() for c in clouds]
    got = move_and_crop(clouds, moves, ids, LO, HI)
    assert_same_bits(got, reference(clouds, moves, ids, LO, HI))
    for c, b in zip(clouds, before, strict=True):  # the inputs are not touched
        assert c.tobytes() == b.tobytes()


@given(
    st.lists(st.floats(width=32, allow_nan=True, allow_infinity=True), min_size=4, max_size=4),
    st.lists(st.floats(-1e3, 1e3), min_size=12, max_size=12),
)
def test_any_values_and_any_matrix(point, entries):
    """Extreme coordinates (subnormals, huge values, NaN, inf) through arbitrary (not only rigid)
    float64 matrices: still the reference's bits."""
    pts = np.array([point, [0.0, 0.0, 0.0, 1.0], [1.0, -2.0, 3.0, 0.5]], np.float32)
    m = np.eye(4)
    m[:3, :] = np.array(entries).reshape(3, 4)
    lo, hi = np.float32([-1e30, -1e30, -1e30]), np.float32([1e30, 1e30, 1e30])
    for mv in (None, m):
        assert_same_bits(
            move_and_crop([pts], [mv], [7], lo, hi), reference([pts], [mv], [7], lo, hi)
        )


def test_large_clouds_across_chunks():
    """Clouds longer than the op's parallel chunks (8192 points), all kinds of moves, one that
    keeps everything and one that keeps nothing."""
    rng = np.random.default_rng(0)
    clouds = [cloud(rng, n) for n in (20000, 8192, 8193, 30000, 5)]
    inside = rng.uniform(-1, 1, (17000, 4)).astype(np.float32)
    clouds += [inside, inside + np.float32(1000)]
    kinds = ["rigid", "none", "identity", "rigid", "rigid", "none", "none"]
    moves = [move(k, rng) for k in kinds]
    ids = list(range(0, 5 * len(clouds), 5))
    got = move_and_crop(clouds, moves, ids, LO, HI)
    assert_same_bits(got, reference(clouds, moves, ids, LO, HI))
    assert (got[1] == 25).sum() == len(inside) and not (got[1] == 30).any()


def test_empty_and_non_contiguous():
    rng = np.random.default_rng(1)
    wide = cloud(rng, 400)
    clouds = [np.zeros((0, 4), np.float32), wide[::3], np.asfortranarray(wide[:50])]
    moves = [None, move("rigid", rng), None]
    got = move_and_crop(clouds, moves, [0, 1, 2], LO, HI)
    assert_same_bits(got, reference(clouds, moves, [0, 1, 2], LO, HI))
    pts, ids = move_and_crop([], [], [], LO, HI)
    assert pts.shape == (0, 4) and pts.dtype == np.float32
    assert ids.shape == (0,) and ids.dtype == np.int64


def test_bad_input_names_the_argument():
    pts = np.zeros((3, 4), np.float32)
    with pytest.raises(TypeError, match=r"clouds\[1\].*float32.*float64"):
        move_and_crop([pts, pts.astype(np.float64)], [None, None], [0, 1], LO, HI)
    with pytest.raises(ValueError, match=r"clouds\[0\].*\[N, 4\].*\[3, 3\]"):
        move_and_crop([pts[:, :3]], [None], [0], LO, HI)
    with pytest.raises(TypeError, match=r"clouds\[0\]"):
        move_and_crop([pts.reshape(-1)], [None], [0], LO, HI)
    with pytest.raises(TypeError, match=r"clouds\[0\].*list"):
        move_and_crop([[[0.0] * 4]], [None], [0], LO, HI)
    with pytest.raises(ValueError, match=r"moves\[0\].*\[4, 4\]"):
        move_and_crop([pts], [np.eye(3)], [0], LO, HI)
    with pytest.raises(TypeError, match=r"moves\[0\].*float64"):
        move_and_crop([pts], [np.eye(4, dtype=np.float32)], [0], LO, HI)
    with pytest.raises(ValueError, match=r"moves: expected one per cloud \(1\), got 2"):
        move_and_crop([pts], [None, None], [0], LO, HI)
    with pytest.raises(ValueError, match=r"cloud_ids: expected one per cloud \(1\), got 0"):
        move_and_crop([pts], [None], [], LO, HI)
    with pytest.raises(TypeError, match="cloud_ids"):
        move_and_crop([pts], [None], ["a"], LO, HI)
    with pytest.raises(ValueError, match="lo: expected 3 values"):
        move_and_crop([pts], [None], [0], LO[:2], HI)
    with pytest.raises(ValueError, match="hi: expected 3 values"):
        move_and_crop([pts], [None], [0], LO, 1.0)
