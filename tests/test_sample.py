"""Rasterisation (occupancy, flow, map per cell) on hand cases and brute force, and the sample
builder on a small scene written here in the V2XPnP-Seq layout: frames, targets, noise, delay,
workers, bad input."""

from __future__ import annotations

import math
import warnings
from dataclasses import replace

import numpy as np
import pytest
import shapely
import torch
from hypothesis import given
from hypothesis import strategies as st
from torch.utils.data import DataLoader

from riskmm.data import (
    BevGrid,
    Crosswalk,
    DataError,
    Lane,
    RoadLine,
    SampleConfig,
    V2XSampleDataset,
    VectorMap,
    collate,
    gather_cell_map,
    load_frames,
    make_loader,
    occupancy_flow,
    rasterize_boxes,
    save_vector_map,
    write_frame,
    write_points,
    x_to_world,
)
from riskmm.data.raster import map_cell_features, map_segments, resample_polyline
from riskmm.data.sample import _noisy_pose
from riskmm.data.transforms import invert, transform_points
from riskmm.data.v2xpnp import Frame

# ---------------------------------------------------------------------------------------------
# Occupancy


def test_rasterize_axis_aligned_hand_case():
    grid = BevGrid(0.0, 0.0, 4.0, 2.0, 1.0)  # 2 rows x 4 columns
    owner = rasterize_boxes(np.array([[1.5, 0.5, 2.0, 1.0, 0.0]]), grid)
    np.testing.assert_array_equal(owner, [[0, 0, 0, -1], [-1, -1, -1, -1]])
    # A pedestrian smaller than a cell still occupies the cell of its centre.
    owner = rasterize_boxes(np.array([[3.2, 1.7, 0.3, 0.3, 0.4]]), grid)
    assert (owner >= 0).sum() == 1 and owner[1, 3] == 0
    # Overlap: the later box owns the shared cells.
    owner = rasterize_boxes(np.array([[1.0, 1.0, 2.0, 2.0, 0.0], [2.0, 1.0, 2.0, 2.0, 0.0]]), grid)
    np.testing.assert_array_equal(owner, [[0, 1, 1, -1], [0, 1, 1, -1]])
    # Outside the grid: nothing.
    assert (rasterize_boxes(np.array([[-9.0, 1.0, 2.0, 2.0, 0.0]]), grid) < 0).all()


@given(
    st.floats(-6, 6),
    st.floats(-4, 4),
    st.floats(0.2, 6),
    st.floats(0.2, 3),
    st.floats(-math.pi, math.pi),
)
def test_rasterize_matches_shapely(cx, cy, length, width, yaw):
    grid = BevGrid(-5.0, -3.0, 5.0, 3.0, 0.5)
    owner = rasterize_boxes(np.array([[cx, cy, length, width, yaw]]), grid)
    c, s = math.cos(yaw), math.sin(yaw)
    corners = [
        (cx + c * dx - s * dy, cy + s * dx + c * dy)
        for dx, dy in [(length / 2, width / 2), (-length / 2, width / 2)]
        + [(-length / 2, -width / 2), (length / 2, -width / 2)]
    ]
    poly = shapely.Polygon(corners)
    xs, ys = grid.centres()
    expect = np.zeros(grid.shape, bool)
    for i, y in enumerate(ys):
        for j, x in enumerate(xs):
            expect[i, j] = poly.distance(shapely.Point(x, y)) <= 1e-9
    jc, ic = math.floor((cx + 5.0) / 0.5), math.floor((cy + 3.0) / 0.5)
    if 0 <= ic < grid.height and 0 <= jc < grid.width:
        expect[ic, jc] = True
    got = owner >= 0
    # Cell centres within 1e-7 of the outline may go either way (floating point).
    near_edge = np.array(
        [[abs(poly.exterior.distance(shapely.Point(x, y))) < 1e-7 for x in xs] for y in ys]
    )
    assert ((got == expect) | near_edge).all()


def test_flow_translation_hand_case():
    grid = BevGrid(0.0, 0.0, 8.0, 4.0, 0.5)
    # A 1 m x 1 m box moving +1 m in x and +0.5 m in y per step, gone at step 2.
    boxes = np.array([[[2.0, 2.0, 1.0, 1.0, 0.0], [3.0, 2.5, 1.0, 1.0, 0.0], [0, 0, 0, 0, 0]]])
    valid = np.array([[True, True, False]])
    occ, flow = occupancy_flow(boxes, valid, grid)
    assert occ.shape == (3, 8, 16) and flow.shape == (2, 8, 16, 2)
    # Step 0: centres 1.75 / 2.25 in x and y -> columns 3, 4 and rows 3, 4 (plus boundary cells at
    # exactly ±0.5 m: 1.5 and 2.5 are cell edges, not centres, so exactly a 2 x 2 block).
    np.testing.assert_array_equal(np.argwhere(occ[0]), [[3, 3], [3, 4], [4, 3], [4, 4]])
    for i, j in np.argwhere(occ[0]):
        np.testing.assert_allclose(flow[0, i, j], [1.0, 2.0])  # (Δrow, Δcol) in cells
    assert (flow[0][occ[0] == 0] == 0).all()
    assert occ[2].sum() == 0
    assert (flow[1] == 0).all()  # the object is gone at step 2: no flow from step 1


def test_flow_rotation_matches_rigid_motion():
    grid = BevGrid(-4.0, -4.0, 4.0, 4.0, 0.5)
    boxes = np.array([[[0.3, -0.2, 4.0, 2.0, 0.2], [1.3, 0.8, 4.0, 2.0, 0.2 + math.pi / 2]]])
    occ, flow = occupancy_flow(boxes, np.ones((1, 2), bool), grid)
    xs, ys = grid.centres()
    cells = np.argwhere(occ[0])
    assert len(cells) > 10
    for i, j in cells:
        px, py = xs[j] - 0.3, ys[i] + 0.2
        nx, ny = 1.3 - py, 0.8 + px  # rotate by +90 degrees, then move to the new centre
        want = [(ny - ys[i]) / 0.5, (nx - xs[j]) / 0.5]
        np.testing.assert_allclose(flow[0, i, j], want, rtol=1e-6, atol=1e-6)


def test_occupancy_flow_bad_shapes():
    grid = BevGrid()
    with pytest.raises(ValueError, match="boxes"):
        occupancy_flow(np.zeros((2, 3, 4)), np.zeros((2, 3), bool), grid)
    with pytest.raises(ValueError, match="valid"):
        occupancy_flow(np.zeros((2, 3, 5)), np.zeros((2, 4), bool), grid)
    with pytest.raises(ValueError, match="resolution"):
        BevGrid(resolution=0.0)


# ---------------------------------------------------------------------------------------------
# Map per cell


def test_resample_and_segments_hand_case():
    q = resample_polyline(np.array([[0.0, 0.0, 0.0], [9.5, 0.0, 0.0]]), 1.0)
    np.testing.assert_allclose(q[:, 0], [0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 9.5])
    segs = map_segments([(np.array([[0.0, 0.0, 0.0], [9.5, 0.0, 0.0]]), 3)], 5, 1.0)
    assert segs.points.shape == (3, 5, 2)
    np.testing.assert_allclose(segs.points[0, :, 0], [0, 1, 2, 3, 4])
    np.testing.assert_allclose(segs.points[1, :, 0], [4, 5, 6, 7, 8])  # shares the end point
    np.testing.assert_allclose(segs.points[2, :3, 0], [8, 9, 9.5])
    np.testing.assert_array_equal(segs.mask[2], [True, True, True, False, False])
    np.testing.assert_allclose(segs.dirs[segs.mask], np.tile([1.0, 0.0], (13, 1)))
    assert (segs.cls == 3).all()


def test_map_cell_features_brute_force():
    rng = np.random.default_rng(3)
    polys = [(rng.uniform(-30, 30, size=(3, 3)), int(rng.integers(0, 4))) for _ in range(12)]
    segs = map_segments(polys, 6, 2.0)
    ego = x_to_world([5.0, -3.0, 0.0, 0.0, 30.0, 0.0])
    w2e = invert(ego)
    grid = BevGrid(-20.0, -10.0, 20.0, 10.0, 4.0)
    feats, mask, idx = map_cell_features(segs, w2e, grid, 4, 6.0)
    assert feats.shape[1:] == (6, 8) and idx.shape == (5, 10, 4)
    # Polylines in the ego frame, attributes as documented.
    pts_e = segs.points @ w2e[:2, :2].T + w2e[:2, 3]
    xs, ys = grid.centres()
    for i, y in enumerate(ys):
        for j, x in enumerate(xs):
            d = []
            for si in range(len(segs.cls)):
                p = pts_e[si][segs.mask[si]].mean(0)  # the segment's centre
                d.append((float(np.hypot(p[0] - x, p[1] - y)), si))
            want = [si for dist, si in sorted(d)[:4] if dist <= 6.0]
            got = idx[i, j][idx[i, j] >= 0]
            # got indexes the kept subset: match through the waypoint coordinates.
            got_pts = [feats[g][mask[g], :2] for g in got]
            want_pts = [pts_e[si][segs.mask[si]] for si in want]
            assert len(got_pts) == len(want_pts)
            for a, b in zip(got_pts, want_pts, strict=True):
                np.testing.assert_allclose(a, b, atol=1e-4)
    for g in range(len(feats)):
        m = mask[g]
        np.testing.assert_allclose(np.hypot(feats[g, m, 2], feats[g, m, 3]), 1.0, atol=1e-5)
        assert (feats[g, m, 4:].sum(-1) == 1).all() and (feats[g, ~m] == 0).all()
    dense = gather_cell_map(torch.from_numpy(feats), torch.from_numpy(idx))
    assert dense.shape == (5, 10, 4, 6, 8)
    i, j, k = np.argwhere(idx >= 0)[0]
    assert torch.equal(dense[i, j, k], torch.from_numpy(feats[idx[i, j, k]]))
    i, j, k = np.argwhere(idx < 0)[0]
    assert (dense[i, j, k] == 0).all()


# ---------------------------------------------------------------------------------------------
# The scene (V2XPnP layout)

N_KEY = 14  # key frames 0, 5, ..., 65
LANDMARKS = np.array([[30.0, -10.0, 0.2], [10.0, 12.0, 0.5], [-20.0, 5.0, 1.0], [45.0, 20.0, 0.3]])


def _objects(tsec: float) -> dict[int, tuple]:
    """Track -> (x, y, yaw deg, half extents, type): constant-velocity motion."""
    return {
        10: (8.0 * tsec, 0.0, 0.0, (2.3, 1.0, 0.8), "Car"),  # CAV 1's own box
        11: (-10.0 + 7.0 * tsec, 3.5, 0.0, (2.2, 0.9, 0.8), "Car"),  # CAV 2's own box
        20: (20.0 - 6.0 * tsec, -3.5, 180.0, (2.0, 0.9, 0.75), "Car"),
        21: (35.0, 10.0 - 3.0 * tsec, -90.0, (5.0, 1.3, 1.6), "Bus"),
        22: (15.0 + 0.5 * tsec, 6.0, 0.0, (0.3, 0.3, 0.9), "Pedestrian"),
    }


def _poses(tsec: float) -> dict[int, list[float]]:
    return {
        1: [8.0 * tsec, 0.0, 1.9, 0.0, 0.0, 0.0],
        2: [-10.0 + 7.0 * tsec, 3.5, 1.9, 0.0, 0.0, 0.0],
        -1: [25.0, 15.0, 5.0, 0.0, -90.0, 0.0],
        -2: [300.0, 0.0, 5.0, 0.0, 0.0, 0.0],  # out of communication range
    }


def make_scene(root, name="scene_a", split="train"):
    rng = np.random.default_rng(0)
    d = root / split / name
    for ts in range(0, 5 * (N_KEY - 1) + 1):
        tsec = ts * 0.1
        objs = _objects(tsec)
        for aid, pose in _poses(tsec).items():
            if ts % 5 and aid != 2:  # agent 2 records at 10 Hz, the others at 2 Hz
                continue
            seen = {
                tid: {
                    "location": [x, y, 0.8],
                    "center": [0.0, 0.0, 0.1],
                    "angle": [0.0, yaw, 0.0],
                    "extent": list(ext),
                    "obj_type": typ,
                }
                for tid, (x, y, yaw, ext, typ) in objs.items()
                if not (tid == 21 and aid > 0)  # the bus is annotated by the infrastructure only
            }
            stem = d / str(aid) / f"{ts:06d}"
            write_frame(stem.with_suffix(".yaml"), pose, seen)
            w2s = invert(x_to_world(pose))
            marks = LANDMARKS @ w2s[:3, :3].T + w2s[:3, 3]
            noise = rng.uniform([-30, -20, -1.5], [30, 20, 0.5], size=(20, 3))
            pts = np.concatenate(
                [
                    np.concatenate([marks, np.full((len(marks), 1), 0.9)], 1),
                    np.concatenate([noise, rng.uniform(0, 0.5, (20, 1))], 1),
                    [[100.0, 0.0, 0.0, 0.7], [0.0, 0.0, -20.0, 0.7]],  # outside the voxel grid
                ]
            ).astype(np.float32)
            suffix = ".bin" if aid < 0 else ".pcd"
            write_points(stem.with_suffix(suffix), pts, "ascii" if aid == 2 else "binary")
    vm = VectorMap(
        lanes=[
            Lane(1, -1, np.array([[-60.0, 0.0, 0.0], [80.0, 0.0, 0.0]]), 1, [], ["2_-1"]),
            Lane(2, -1, np.array([[80.0, -3.5, 0.0], [-60.0, -3.5, 0.0]]), 1, ["1_-1"], []),
        ],
        crosswalks=[Crosswalk(5, np.array([[30.0, -8, 0], [34, -8, 0], [34, 8, 0], [30, 8, 0]]))],
        road_lines=[RoadLine(7, np.array([[-60.0, 1.75, 0.0], [80.0, 1.75, 0.0]]), "Solid")],
    )
    save_vector_map(vm, d / "map.pkl")
    return d


@pytest.fixture(scope="module")
def scene_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("v2x")
    make_scene(root)
    return root


CFG = SampleConfig(map_resolution=3.2, map_max_distance=10.0)


def test_index_and_key_frames(scene_root):
    ds = V2XSampleDataset(scene_root, "train", CFG)
    # Ego = CAV 1; key frames with 4 earlier and 6 later key frames: 20 .. 35.
    assert [(e, t) for _, e, t in ds.index] == [(1, 20), (1, 25), (1, 30), (1, 35)]
    both = V2XSampleDataset(scene_root, "train", SampleConfig(ego="all_cavs"))
    assert sorted({e for _, e, _ in both.index}) == [1, 2]
    loose = V2XSampleDataset(
        scene_root, "train", SampleConfig(require_full_history=False, require_full_future=False)
    )
    assert [t for _, _, t in loose.index] == list(range(0, 66, 5))


def test_sample_frames_and_targets(scene_root):
    ds = V2XSampleDataset(scene_root, "train", CFG)
    s = ds[1]
    t = 25
    assert (s["ego_id"], s["timestamp"], s["scenario"], s["split"]) == (1, t, "scene_a", "train")
    ex = 8.0 * t * 0.1  # ego position (x), y = 0, z = 1.9, yaw 0
    assert s["agent_ids"].tolist() == [1, -1, 2]  # ego, then in-range agents by id; -2 too far
    assert s["agent_is_cav"].tolist() == [True, False, True]
    assert s["agent_hist_valid"].all()
    np.testing.assert_allclose(s["agent_time_offset"][0], [0, 0.5, 1.0, 1.5, 2.0])
    # One transform per agent: its latest frame (here t) -> the ego frame at t.
    np.testing.assert_allclose(s["agent_pose"][0], [0, 0, 0], atol=1e-6)
    np.testing.assert_allclose(s["agent_pose"][2], [-10 + 7 * 2.5 - ex, 3.5, 0], atol=1e-5)
    np.testing.assert_allclose(s["agent_pose"][1], [25 - ex, 15, -math.pi / 2], atol=1e-5)
    assert s["agent_to_ego"].shape == (3, 4, 4) and s["agent_pose"].shape == (3, 3)
    assert torch.equal(s["agent_to_ego"][0], torch.eye(4))
    np.testing.assert_allclose(
        s["agent_to_ego"][2].numpy(),
        [[1, 0, 0, -10 + 7 * 2.5 - ex], [0, 1, 0, 3.5], [0, 0, 1, 0], [0, 0, 0, 1]],
        atol=1e-5,
    )
    # Every cloud is in its agent's frame at its latest time: the landmarks, warped with
    # agent_to_ego, land where they are in the ego frame, whichever history frame saw them.
    pts, cloud = s["points"], s["point_cloud"]
    assert pts.dtype == torch.float32 and pts.shape[1] == 4 and cloud.dtype == torch.int64
    assert cloud.shape == (len(pts),) and (cloud[1:] >= cloud[:-1]).all()
    marks_ego = LANDMARKS - [ex, 0.0, 1.9]
    th = 5
    for c in range(len(s["agent_ids"]) * th):
        a = c // th
        mine = pts[cloud == c]
        assert 23 <= len(mine) <= 24, c  # 20 noise points + the landmarks inside the grid
        mk = mine[(mine[:, 3] - 0.9).abs() < 1e-6, :3].double().numpy()
        t_a = s["agent_to_ego"][a].double().numpy()
        mk_ego = mk @ t_a[:3, :3].T + t_a[:3, 3]
        assert len(mk_ego) >= 3, c  # landmarks inside the agent's voxel grid
        for m in mk_ego:
            assert np.min(np.linalg.norm(marks_ego - m, axis=1)) < 1e-3, (c, m)
    # Only points of the voxel grid are kept: every cloud's two far points (intensity 0.7) are not.
    assert not ((pts[:, 3] - 0.7).abs() < 1e-6).any()
    lo, hi = np.array(CFG.pc_range[:3]), np.array(CFG.pc_range[3:])
    assert ((pts[:, :3].numpy() >= lo - 1e-3) & (pts[:, :3].numpy() <= hi + 1e-3)).all()
    for old in ("pillar_features", "pillar_coords", "pillar_num_points", "pillar_voxels"):
        assert old not in s
    # Ground truth at t: union of annotations (the bus comes from the infrastructure), ego removed.
    assert s["gt_ids"].tolist() == [11, 20, 21, 22]
    tsec = t * 0.1
    want = np.array(
        [
            [-10 + 7 * tsec - ex, 3.5, 0.9 - 1.9, 4.4, 1.8, 1.6, 0.0],
            [20 - 6 * tsec - ex, -3.5, -1.0, 4.0, 1.8, 1.5, math.pi],
            [35 - ex, 10 - 3 * tsec, -1.0, 10.0, 2.6, 3.2, -math.pi / 2],
            [15 + 0.5 * tsec - ex, 6.0, -1.0, 0.6, 0.6, 1.8, 0.0],
        ]
    )
    got = s["gt_boxes"].double().numpy()
    np.testing.assert_allclose(got[:, :6], want[:, :6], atol=1e-5)
    np.testing.assert_allclose(np.cos(got[:, 6] - want[:, 6]), 1.0, atol=1e-6)
    assert s["gt_classes"].tolist() == [0, 0, 1, 2]
    for k in range(1, 7):
        tk = (t + 5 * k) * 0.1
        np.testing.assert_allclose(s["gt_future"][1, k - 1], [20 - 6 * tk - ex, -3.5], atol=1e-4)
        np.testing.assert_allclose(s["gt_future"][2, k - 1], [35 - ex, 10 - 3 * tk], atol=1e-4)
    assert s["gt_future_valid"].all()
    # Planner: the ego then the GT vehicles and trucks; own-frame futures and speeds.
    assert s["veh_ids"].tolist() == [1, 11, 20, 21]
    assert s["veh_is_ego"].tolist() == [True, False, False, False]
    np.testing.assert_allclose(s["veh_speed"], [8.0, 7.0, 6.0, 3.0], atol=1e-4)
    assert s["veh_speed_valid"].all()
    np.testing.assert_allclose(s["veh_size"], [[4.6, 2.0], [4.4, 1.8], [4.0, 1.8], [10.0, 2.6]])
    for k in range(1, 7):
        np.testing.assert_allclose(
            s["veh_future"][:, k - 1, :2],
            [[4 * k, 0], [3.5 * k, 0], [3 * k, 0], [1.5 * k, 0]],
            atol=1e-4,
        )
    np.testing.assert_allclose(s["veh_future"][..., 2], 0.0, atol=1e-6)
    np.testing.assert_allclose(s["veh_pose"][2, :2], [20 - 6 * tsec - ex, -3.5], atol=1e-5)
    assert math.cos(float(s["veh_pose"][2, 2]) - math.pi) == pytest.approx(1.0)
    # Occupancy: every object but the ego, at every step; flow moves the bus 3 m/s * 0.5 s = 1.5 m
    # in -y, i.e. -1.875 rows at 0.8 m cells.
    occ, flow = s["occupancy"], s["flow"]
    assert occ.shape == (7, 100, 176) and flow.shape == (6, 100, 176, 2)
    row = int((10 - 3 * tsec + 40) / 0.8)
    col = int((35 - ex + 70.4) / 0.8)
    assert occ[0, row, col] == 1
    np.testing.assert_allclose(flow[0, row, col], [-1.875, 0.0], atol=1e-4)
    ego_cell = (int(40 / 0.8), int(70.4 / 0.8))
    assert occ[0][ego_cell] == 0  # the ego's own box is not an obstacle
    # Map: lanes near the ego, ego frame.
    pl, pm, ci = s["map_polylines"], s["map_polyline_mask"], s["map_cell_index"]
    assert pl.shape[1:] == (10, 8) and ci.shape == (25, 44, 5)
    listed = ci[12, 22][ci[12, 22] >= 0]  # cell at x = 1.6, y = 0.0 in the ego frame
    assert len(listed) == 5
    dist = [float(torch.linalg.norm(pl[g][pm[g], :2].mean(0) - torch.tensor([1.6, 0.0])))
            for g in listed]  # fmt: skip
    assert dist == sorted(dist) and max(dist) <= 10.0
    ys_listed = sorted({round(float(pl[g][pm[g], 1].mean()), 3) for g in listed})
    assert ys_listed == [-3.5, 0.0, 1.75]  # lane 2, lane 1, the road line (ego at y = 0)
    lane1 = [g for g in listed if abs(float(pl[g][pm[g], 1].mean())) < 1e-4]
    assert (pl[lane1[0]][pm[lane1[0]], 4] == 1).all()  # flagged as a lane centre
    np.testing.assert_allclose(pl[lane1[0]][pm[lane1[0]], 2:4], [[1.0, 0.0]] * 10, atol=1e-6)


def test_yawed_ego_rotates_boxes_into_its_frame(tmp_path):
    """An ego turned 30 degrees (standing still at (5, -3)): a car placed at (10, 2) m ahead-left in
    the ego frame, heading 15 degrees there, driving 2 m/s; boxes, futures and speed by hand."""
    yaw_e = math.radians(30.0)
    c, s_ = math.cos(yaw_e), math.sin(yaw_e)
    ego = [5.0, -3.0, 1.9, 0.0, 30.0, 0.0]
    d = tmp_path / "train" / "turned"
    for ts in range(0, 51, 5):
        tsec = ts * 0.1
        # In the ego frame: start (10, 2), heading 15 deg, 2 m/s along it.
        h = math.radians(15.0)
        lx, ly = 10.0 + 2.0 * tsec * math.cos(h), 2.0 + 2.0 * tsec * math.sin(h)
        wx, wy = 5.0 + c * lx - s_ * ly, -3.0 + s_ * lx + c * ly
        car = {"location": [wx, wy, 0.7], "center": [0.0, 0.0, 0.05], "angle": [0.0, 45.0, 0.0],
               "extent": [2.25, 0.95, 0.75], "obj_type": "Car"}  # fmt: skip
        stem = d / "1" / f"{ts:06d}"
        write_frame(stem.with_suffix(".yaml"), ego, {30: car})
        write_points(stem.with_suffix(".bin"), np.array([[5.0, 1.0, -1.0, 0.5]], np.float32))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # no map in this scene
        ds = V2XSampleDataset(tmp_path, "train", SampleConfig(map_resolution=3.2))
        sm = ds[0]
    assert sm["timestamp"] == 20 and sm["gt_ids"].tolist() == [30]
    x0, y0 = 10.0 + 2.0 * 2.0 * math.cos(math.radians(15)), 2.0 + 4.0 * math.sin(math.radians(15))
    np.testing.assert_allclose(
        sm["gt_boxes"][0].numpy(), [x0, y0, 0.75 - 1.9, 4.5, 1.9, 1.5, math.radians(15)], atol=1e-4
    )
    for k in range(1, 7):
        dk = 2.0 * 0.5 * k
        want = [x0 + dk * math.cos(math.radians(15)), y0 + dk * math.sin(math.radians(15))]
        np.testing.assert_allclose(sm["gt_future"][0, k - 1].numpy(), want, atol=1e-4)
        np.testing.assert_allclose(sm["veh_future"][1, k - 1].numpy(), [dk, 0.0, 0.0], atol=1e-4)
    np.testing.assert_allclose(sm["veh_pose"][1].numpy(), [x0, y0, math.radians(15)], atol=1e-4)
    assert sm["veh_speed"][1].item() == pytest.approx(2.0, abs=1e-3)
    np.testing.assert_allclose(sm["veh_pose"][0].numpy(), [0, 0, 0], atol=1e-6)
    np.testing.assert_allclose(sm["veh_future"][0].numpy(), 0.0, atol=1e-5)  # the ego stands
    # The cloud's single point is in the ego frame already (identity history transforms).
    assert sm["point_cloud"].tolist() == [0, 1, 2, 3, 4]
    np.testing.assert_allclose(sm["points"].numpy(), [[5.0, 1.0, -1.0, 0.5]] * 5)


def test_workers_give_identical_samples(scene_root):
    cfg = SampleConfig(
        map_resolution=3.2, map_max_distance=10.0, pos_noise_std=0.5, heading_noise_std=1.0
    )
    ds = V2XSampleDataset(scene_root, "train", cfg)
    runs = []
    for workers in (0, 2):  # in-process, then forked workers (the Rust ops rebuild their pool)
        loader = DataLoader(ds, batch_size=2, num_workers=workers, collate_fn=collate)
        runs.append(list(loader))
    runs.append(list(make_loader(ds, 2, num_workers=2, multiprocessing_context="spawn")))
    assert len(runs[0]) == 2
    for b0, b1 in [(runs[0], runs[1]), (runs[0], runs[2])]:
        check_same_batches(b0, b1)


def check_same_batches(r0, r1):
    assert len(r0) == len(r1)
    for b0, b1 in zip(r0, r1, strict=True):
        assert b0.keys() == b1.keys()
        for k in b0:
            if isinstance(b0[k], torch.Tensor):
                assert torch.equal(b0[k], b1[k]), k
            else:
                assert b0[k] == b1[k], k


def _voxels(points: torch.Tensor, cfg: SampleConfig):
    from riskmm.ops import voxelize

    return voxelize(
        points, voxel_size=cfg.voxel_size, pc_range=cfg.pc_range, max_points=64, max_voxels=10**6
    )


def test_cropping_keeps_every_point_the_voxeliser_keeps(scene_root):
    """Points hugging the grid's faces (within a few float32 ulps), outside, inside and
    non-finite: voxelising the cropped cloud gives exactly the voxels of the full one."""
    cfg = SampleConfig(voxel_size=(0.4, 0.4, 12.0), pc_range=(-70.4, -40.0, -8.0, 70.4, 40.0, 4.0))
    ds = V2XSampleDataset(scene_root, "train", cfg)
    rng = np.random.default_rng(5)
    lo, hi = np.array(cfg.pc_range[:3], np.float32), np.array(cfg.pc_range[3:], np.float32)
    pts = rng.uniform(lo - 2, hi + 2, size=(4000, 3)).astype(np.float32)
    for axis in range(3):  # pin a third of the points to a face, nudged by a few ulps
        face = rng.integers(0, 3, 4000) == axis
        side = np.where(rng.uniform(size=4000) < 0.5, lo[axis], hi[axis])
        ulps = rng.integers(-4, 5, 4000).astype(np.float32)
        pts[face, axis] = (side + ulps * np.spacing(side))[face]
    cloud = np.concatenate([pts, rng.uniform(0, 1, (4000, 1)).astype(np.float32)], 1)
    cloud[:5, 0] = np.nan
    cloud[5:8, 3] = np.inf
    kept = ds._crop(cloud)
    assert 0 < len(kept) < len(cloud) and np.isfinite(kept).all()
    full, cropped = _voxels(torch.from_numpy(cloud), cfg), _voxels(torch.from_numpy(kept), cfg)
    for a, b in zip(full, cropped, strict=True):
        assert torch.equal(a, b)


def test_points_voxelise_like_the_files(scene_root):
    """The sample's cloud of a moving agent's history frame equals its file moved into the
    agent's latest frame, as far as the voxeliser can tell (same voxels, same points)."""
    from riskmm.data import read_frame, read_points

    ds = V2XSampleDataset(scene_root, "train", CFG)
    s = ds[1]  # t = 25
    a = s["agent_ids"].tolist().index(2)
    d = scene_root / "train" / "scene_a" / "2"
    latest = read_frame(d / "000025.yaml").lidar_to_world
    for k in (0, 2):
        hist = read_frame(d / f"{25 - 5 * k:06d}.yaml").lidar_to_world
        raw = read_points(d / f"{25 - 5 * k:06d}.pcd")
        moved = transform_points(invert(latest) @ hist, raw)
        mine = s["points"][s["point_cloud"] == a * 5 + k]
        for x, y in zip(_voxels(torch.from_numpy(moved), CFG), _voxels(mine, CFG), strict=True):
            torch.testing.assert_close(x, y, rtol=0, atol=1e-5)


def test_collate_offsets_and_padding(scene_root):
    ds = V2XSampleDataset(scene_root, "train", CFG)
    s0 = ds[0]
    s1 = V2XSampleDataset(scene_root, "train", replace(CFG, max_agents=2))[3]  # fewer agents
    a0, a1 = len(s0["agent_ids"]), len(s1["agent_ids"])
    assert (a0, a1) == (3, 2)
    b = collate([s1, s0])  # the smaller sample first: its rows are padded
    assert b["agent_mask"].tolist() == [[True, True, False], [True, True, True]]
    assert b["agent_ids"].shape == (2, 3) and b["agent_ids"][0, 2] == 0
    assert b["agent_to_ego"].shape == (2, 3, 4, 4)
    assert torch.equal(b["agent_to_ego"][0, 2], torch.eye(4))  # padded agent: the identity
    assert torch.equal(b["agent_to_ego"][1], s0["agent_to_ego"])
    assert b["agent_hist_valid"].shape == (2, 3, 5) and not b["agent_hist_valid"][0, 2].any()
    assert b["agent_time_offset"].shape == (2, 3, 5) and b["agent_pose"].shape == (2, 3, 3)
    assert "record_len" not in b and "agent_sample" not in b
    # Points: concatenated; cloud (b * A + a) * T_h + k with the padded A = 3.
    n1 = len(s1["points"])
    assert torch.equal(b["points"], torch.cat([s1["points"], s0["points"]]))
    assert torch.equal(b["point_cloud"][:n1], s1["point_cloud"])
    assert torch.equal(b["point_cloud"][n1:], s0["point_cloud"] + 3 * 5)
    c = b["point_cloud"]
    assert (c[1:] >= c[:-1]).all() and c.max() < 2 * 3 * 5
    sample, agent, frame = c // 15, (c // 5) % 3, c % 5
    assert sample[:n1].eq(0).all() and sample[n1:].eq(1).all()
    assert torch.equal(agent[n1:] * 5 + frame[n1:], s0["point_cloud"])
    # Map: polylines concatenated, cell indices offset.
    p1 = len(s1["map_polylines"])
    i0 = b["map_cell_index"][1]
    assert torch.equal(i0[i0 >= 0] - p1, s0["map_cell_index"][s0["map_cell_index"] >= 0])
    assert torch.equal(b["map_cell_index"][0], s1["map_cell_index"])
    assert b["map_polylines"].shape[0] == p1 + len(s0["map_polylines"])
    assert b["map_cell_index"].shape == (2, 25, 44, 5)
    # Rasters stacked; GT and vehicles padded with masks.
    assert b["occupancy"].shape == (2, 7, 100, 176) and b["flow"].shape == (2, 6, 100, 176, 2)
    g = max(len(s0["gt_ids"]), len(s1["gt_ids"]))
    assert b["gt_boxes"].shape == (2, g, 7)
    assert b["gt_mask"].sum() == len(s0["gt_ids"]) + len(s1["gt_ids"])
    assert torch.equal(b["gt_boxes"][1][b["gt_mask"][1]], s0["gt_boxes"])
    assert b["veh_future"].shape[1:] == (b["veh_mask"].shape[1], 6, 3)
    assert b["veh_is_ego"][:, 0].all() and b["veh_mask"][:, 0].all()
    assert b["index"] == [s1["index"], s0["index"]]
    with pytest.raises(ValueError, match="samples"):
        collate([])


# ---------------------------------------------------------------------------------------------
# Noise and delay


def test_pose_noise_semantics(scene_root):
    clean = V2XSampleDataset(scene_root, "train", CFG)
    cfg = SampleConfig(
        map_resolution=3.2, map_max_distance=10.0, pos_noise_std=0.6, heading_noise_std=2.0
    )
    noisy, again = (
        V2XSampleDataset(scene_root, "train", cfg),
        V2XSampleDataset(scene_root, "train", cfg),
    )
    s, n, n2 = clean[0], noisy[0], again[0]
    assert torch.equal(n["agent_to_ego"], n2["agent_to_ego"])  # seeded per sample index
    assert torch.equal(n["agent_to_ego"][0], s["agent_to_ego"][0])  # the ego is never perturbed
    assert not torch.allclose(n["agent_to_ego"][1:], s["agent_to_ego"][1:])
    # One localisation error per message, planar: the error is a rotation about z and a shift
    # in x, y; the clouds (aligned with the agent's exact odometry) do not change.
    for a in (1, 2):
        e = n["agent_to_ego"][a].double() @ torch.linalg.inv(s["agent_to_ego"][a].double())
        assert not torch.allclose(e, torch.eye(4, dtype=torch.float64), atol=1e-4)
        torch.testing.assert_close(
            e[2], torch.tensor([0, 0, 1, 0.0], dtype=e.dtype), atol=1e-5, rtol=0
        )
        np.testing.assert_allclose(
            n["agent_pose"][a, 2] - s["agent_pose"][a, 2], math.atan2(e[1, 0], e[0, 0]), atol=1e-4
        )
    assert torch.equal(n["points"], s["points"]) and torch.equal(n["point_cloud"], s["point_cloud"])
    assert not torch.equal(noisy[1]["agent_to_ego"], n["agent_to_ego"])
    other_seed = V2XSampleDataset(
        scene_root, "train", SampleConfig(pos_noise_std=0.6, heading_noise_std=2.0, seed=1)
    )
    assert not torch.equal(other_seed[0]["agent_to_ego"], n["agent_to_ego"])
    # Targets do not change with noise.
    assert torch.equal(n["gt_boxes"], s["gt_boxes"])


def test_noise_distribution():
    f = Frame(x_to_world([1, 2, 0, 0, 30, 0]), {}, np.array([1.0, 2.0, 0.0, 0.0, 30.0, 0.0]))
    cfg = SampleConfig(pos_noise_std=0.5, heading_noise_std=2.0)
    rng = np.random.default_rng(0)
    draws = np.array([_noisy_pose(f, rng, cfg)[[0, 1], 3] for _ in range(4000)])
    yaws = np.array([math.degrees(math.atan2(m[1, 0], m[0, 0])) for m in
                     (_noisy_pose(f, rng, cfg) for _ in range(4000))])  # fmt: skip
    np.testing.assert_allclose(draws.mean(0), [1, 2], atol=0.03)
    np.testing.assert_allclose(draws.std(0), [0.5, 0.5], rtol=0.05)
    assert abs(yaws.mean() - 30) < 0.1 and abs(yaws.std() - 2.0) < 0.1


@pytest.mark.parametrize(
    "delay_ms, steps, off_cav2, off_infra",
    [(0, 0, 0.0, 0.0), (40, 0, 0.0, 0.0), (50, 1, 0.1, 0.5), (149, 1, 0.1, 0.5),
     (150, 2, 0.2, 0.5), (200, 2, 0.2, 0.5), (500, 5, 0.5, 0.5), (700, 7, 0.7, 1.0)],
)  # fmt: skip
def test_delay_semantics(scene_root, delay_ms, steps, off_cav2, off_infra):
    """Hand table at t = 25: d raw steps (half up); CAV 2 (10 Hz) sends frame 25 - d, the 2 Hz
    infrastructure its latest key frame <= 25 - d (20 for d = 1..5, 15 for d = 7)."""
    assert SampleConfig(delay_ms=delay_ms).delay_steps == steps
    cfg = SampleConfig(map_resolution=3.2, map_max_distance=10.0, delay_ms=delay_ms)
    s = V2XSampleDataset(scene_root, "train", cfg)[1]  # t = 25
    ids = s["agent_ids"].tolist()
    assert ids == [1, -1, 2]
    off = s["agent_time_offset"]
    np.testing.assert_allclose(off[0], [0, 0.5, 1.0, 1.5, 2.0], atol=1e-6)  # the ego: no delay
    np.testing.assert_allclose(off[2], off_cav2 + np.arange(5) * 0.5, atol=1e-6)  # 10 Hz agent
    np.testing.assert_allclose(off[1], off_infra + np.arange(5) * 0.5, atol=1e-6)  # 2 Hz agent
    # The shared pose is the one at the sent time: CAV 2 moves 7 m/s.
    ex = 8.0 * 2.5
    np.testing.assert_allclose(
        s["agent_pose"][2], [-10 + 7 * (2.5 - off_cav2) - ex, 3.5, 0.0], atol=1e-5
    )


def test_gt_is_the_union_over_the_agents_in_the_sample(scene_root):
    """The bus (track 21) is labelled only by the infrastructure units -1 (in range) and -2 (at
    300 m, never in range): it is GT only while -1 is one of the sample's agents."""

    def gt(**kw):
        s = V2XSampleDataset(scene_root, "train", replace(CFG, **kw))[1]  # t = 25
        return s["agent_ids"].tolist(), s["gt_ids"].tolist(), s["veh_ids"].tolist()

    agents, ids, veh = gt()
    assert agents == [1, -1, 2] and 21 in ids and 21 in veh
    agents, ids, veh = gt(comm_range=14.0)  # CAV 2 at 13.0 m is in, -1 at 15.8 m is not
    assert agents == [1, 2] and 21 not in ids and 21 not in veh and {20, 22} <= set(ids)
    agents, ids, _ = gt(max_agents=2)  # the nearest other agent is CAV 2
    assert agents == [1, 2] and 21 not in ids
    agents, ids, _ = gt(max_agents=1)
    assert agents == [1] and 21 not in ids and 11 in ids  # CAV 2's box is labelled by the ego


# ---------------------------------------------------------------------------------------------
# Bad input


def _copy_scene(src, dst):
    import shutil

    shutil.copytree(src, dst)
    return dst


def test_bad_yaml_and_skip_bad(scene_root, tmp_path):
    root = _copy_scene(scene_root, tmp_path / "r")
    bad = root / "train" / "scene_a" / "-1" / "000010.yaml"
    bad.write_text("lidar_pose: [1, 2,\n")
    with pytest.raises(DataError, match="-1/000010.yaml"):
        V2XSampleDataset(root, "train", CFG)
    (root / "train" / "scene_a" / "2" / "000003.yaml").write_text("no: pose\n")
    # Raw frame 3 of CAV 2 is read only when a sample needs it: with a 200 ms delay the frame
    # sent at t = 23 has history 18, 13, 8, 3.
    with pytest.warns(UserWarning, match=r"skipped 1 bad frame files"):
        ds = V2XSampleDataset(root, "train", SampleConfig(skip_bad=True))
    assert len(ds) == 4
    with pytest.warns(UserWarning, match=r"skipped 2 bad frame files"):
        ds = V2XSampleDataset(root, "train", SampleConfig(skip_bad=True, delay_ms=200))
    assert len(ds) == 4
    assert ds[1]["agent_hist_valid"][2].tolist() == [True, True, True, True, False]  # t = 25


@pytest.mark.parametrize("delay_ms", [0, 100, 300])
def test_only_needed_frames_are_parsed_and_samples_are_unchanged(scene_root, delay_ms, monkeypatch):
    """Without the index cache, building the dataset parses the key frames and what the samples
    read from the agents, not every raw frame; the samples equal those built from every frame
    parsed up front (the indexed path is tested against both in tests/test_index.py)."""
    import riskmm.data.sample as sample_mod

    parsed = []
    real = sample_mod.read_frame
    monkeypatch.setattr(sample_mod, "read_frame", lambda p: parsed.append(p) or real(p))
    cfg = replace(CFG, delay_ms=delay_ms)
    ds = V2XSampleDataset(scene_root, "train", cfg, index_cache=False)
    n_yaml = len(list(scene_root.glob("train/*/*/*.yaml")))
    assert n_yaml == 4 * 14 + 52  # agent 2 at 10 Hz
    assert len(parsed) < 4 * 14 + 20  # 56 key frames + few raw ones of CAV 2
    ref = V2XSampleDataset(scene_root, "train", cfg)
    for scene in ref.scenes:  # the old way: every frame read, plain dicts
        scene.frames = load_frames(scene.scenario)
        scene.unions.clear()
    assert len(ds) == len(ref) == 4
    for i in range(len(ds)):
        a, b = ds[i], ref[i]
        assert a.keys() == b.keys()
        for k in a:
            if isinstance(a[k], torch.Tensor):
                assert torch.equal(a[k], b[k]), (i, k)
            else:
                assert a[k] == b[k], (i, k)


def test_missing_map_warns_once_per_dataset(scene_root, tmp_path):
    root = tmp_path / "r"
    for name in ("scene_a", "scene_b"):
        _copy_scene(scene_root / "train" / "scene_a", root / "train" / name)
        (root / "train" / name / "map.pkl").unlink()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        ds = V2XSampleDataset(root, "train", CFG)
        s = ds[0]
    msgs = [str(w.message) for w in caught if "vector map" in str(w.message)]
    assert len(msgs) == 1 and "2 scenario(s)" in msgs[0] and "scene_a" in msgs[0]
    assert len(s["map_polylines"]) == 0


def test_bad_pcd_and_map(scene_root, tmp_path):
    root = _copy_scene(scene_root, tmp_path / "r")
    (root / "train" / "scene_a" / "2" / "000025.pcd").write_bytes(b"garbage")
    ds = V2XSampleDataset(root, "train", CFG)
    with pytest.raises(DataError, match="2/000025.pcd"):
        ds[1]
    ds = V2XSampleDataset(root, "train", SampleConfig(map_resolution=3.2, skip_bad=True))
    with pytest.warns(UserWarning, match="000025.pcd"):
        s = ds[1]
    assert s["agent_hist_valid"][2].tolist() == [False, True, True, True, True]
    (root / "train" / "scene_a" / "map.pkl").write_bytes(b"\x80\x04junk")
    ds = V2XSampleDataset(root, "train", CFG)
    with pytest.raises(DataError, match="map.pkl"):
        ds[0]
    ds = V2XSampleDataset(root, "train", SampleConfig(map_resolution=3.2, skip_bad=True))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        s = ds[0]
    assert any("map.pkl" in str(w.message) for w in caught)
    assert len(s["map_polylines"]) == 0 and (s["map_cell_index"] < 0).all()


def test_config_validation(scene_root):
    bad = {
        "max_agents": [0, -1, 1.5],
        "history": [0, 2.0],
        "future": [0],
        "map_polylines": [0],
        "map_waypoints": [1],
        "comm_range": [0.0, -5.0, math.inf],
        "bev_resolution": [0.0],
        "map_resolution": [-1.0],
        "map_spacing": [0.0],
        "voxel_size": [(0.4, 0.0, 12.0), (0.4, 0.4)],
        "ego_size": [(4.9, -1.0)],
        "eval_range": [(10.0, -40.0, -10.0, 40.0), (0.0, 0.0, 1.0)],
        "pc_range": [(-70.4, -40.0, 4.0, 70.4, 40.0, -8.0)],
        "heading_noise_std": [math.nan],
        "ego_match_radius": [-1.0],
    }
    for name, values in bad.items():
        for v in values:
            with pytest.raises(ValueError, match=name):
                SampleConfig(**{name: v})
    assert SampleConfig(max_agents=1).max_agents == 1
    with pytest.raises(ValueError, match="ego"):
        SampleConfig(ego="infra")
    with pytest.raises(ValueError, match="delay_ms"):
        SampleConfig(delay_ms=-1)
    with pytest.raises(ValueError, match="occupancy_classes"):
        SampleConfig(occupancy_classes=("bicycle",))
    ds = V2XSampleDataset(scene_root, "train", CFG)
    with pytest.raises(IndexError, match="index"):
        ds[len(ds)]


def test_map_is_loaded_once_per_process(scene_root, monkeypatch):
    """Every sample of a scene, and every dataset over it, shares one load of its map file."""
    import riskmm.data.scene_cache as cache_mod

    cache_mod.clear()
    loads = []
    real = cache_mod.load_vector_map
    monkeypatch.setattr(cache_mod, "load_vector_map", lambda p: loads.append(p) or real(p))
    a = V2XSampleDataset(scene_root, "train", CFG)
    b = V2XSampleDataset(scene_root, "train", replace(CFG, delay_ms=100))
    first = a[0]
    for ds in (a, b):
        for i in range(len(ds)):
            ds[i]
    assert len(loads) == 1
    other = V2XSampleDataset(scene_root, "train", replace(CFG, map_waypoints=6))[0]  # re-cut
    # other segment settings re-cut the map, from the file loaded once
    assert len(loads) == 1 and other["map_polylines"].shape[1] == 6
    assert torch.equal(a[0]["map_polylines"], first["map_polylines"])
