"""Where a vehicle is going (issue 20, DESIGN §5 / §8): the route command from the recorded path
(not the clock), the lane route it selects, route_cv along it, Frenet coordinates, and the
samples' inputs being the same with and without raw frames."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from riskmm.config import SampleConfig
from riskmm.data import V2XSampleDataset
from riskmm.data.route import (
    LaneGraph,
    command_from_path,
    heading_change,
    route_in_frame,
    straight_route,
)
from riskmm.data.transforms import invert, x_to_world
from riskmm.data.v2xpnp import write_frame, write_points
from riskmm.data.vector_map import Lane, VectorMap, save_vector_map
from riskmm.engine.evaluation import route_cv_plan
from riskmm.frames import ROUTE_POINTS, ROUTE_SPACING
from riskmm.frenet import cartesian_to_frenet, frenet_to_cartesian, path_pose

# ---------------------------------------------------------------------------------------------
# A stop line at x = 20, then a left turn: a quarter circle of radius R about (20, R) and the road
# north. The waiting car stands at x = 10 until WAIT s, then accelerates at ACC m/s² along it.

R, WAIT, ACC, N_KEY = 10.0, 3.0, 2.0, 16


def left_path(s: float) -> tuple[float, float, float]:
    """(x, y, yaw) at arc length ``s`` from (10, 0) along the left-turn route."""
    if s <= 10.0:
        return 10.0 + s, 0.0, 0.0
    a = s - 10.0
    if a <= R * math.pi / 2:
        th = a / R
        return 20.0 + R * math.sin(th), R - R * math.cos(th), th
    return 20.0 + R, R + (a - R * math.pi / 2), math.pi / 2


def wait_then_go(tsec: float) -> float:
    return 0.0 if tsec <= WAIT else 0.5 * ACC * (tsec - WAIT) ** 2


def junction_map() -> VectorMap:
    arc = [left_path(10.0 + R * math.pi / 2 * k / 32)[:2] for k in range(33)]
    north = [(20.0 + R, R + 5.0 * k) for k in range(1, 11)]
    left = np.array([(*p, 0.0) for p in arc + north])
    return VectorMap(
        lanes=[
            Lane(1, -1, np.array([[-60.0, 0.0, 0.0], [20.0, 0.0, 0.0]]), 1, [], ["2_-1", "3_-1"]),
            Lane(2, -1, np.array([[20.0, 0.0, 0.0], [90.0, 0.0, 0.0]]), 1, ["1_-1"], []),
            Lane(3, -1, left, 1, ["1_-1"], []),
        ]
    )


def make_waiting_scene(root):
    """CAV 1 waits at the stop line, then turns left; CAV 2 waits 12 m behind it and starts 2 s
    later (its recording ends before it reaches the line); track 40 does as CAV 1, 3.5 m to the
    right of it (off the map)."""
    d = root / "train" / "wait"
    rng = np.random.default_rng(0)
    for ts in range(0, 5 * (N_KEY - 1) + 1, 5):
        tsec = ts * 0.1
        x1, y1, yaw1 = left_path(wait_then_go(tsec))
        x2, y2, yaw2 = left_path(wait_then_go(max(tsec - 2.0, 0.0)))
        x2 -= 12.0 if x2 <= 20.0 else 0.0
        poses = {
            1: [x1, y1, 1.9, 0.0, math.degrees(yaw1), 0.0],
            2: [x2, y2, 1.9, 0.0, math.degrees(yaw2), 0.0],
        }
        ext = [2.3, 1.0, 0.8]
        objs = {
            1: (x1, y1, yaw1),
            2: (x2, y2, yaw2),
            40: (x1 + 3.5 * math.sin(yaw1), y1 - 3.5 * math.cos(yaw1), yaw1),
        }
        for aid, pose in poses.items():
            seen = {
                tid: {
                    "location": [x, y, 0.8],
                    "angle": [0.0, math.degrees(yaw), 0.0],
                    "extent": ext,
                    "obj_type": "Car",
                }
                for tid, (x, y, yaw) in objs.items()
                if tid != aid
            }
            stem = d / str(aid) / f"{ts:06d}"
            write_frame(stem.with_suffix(".yaml"), pose, seen)
            w2s = invert(x_to_world(pose))
            pts = rng.uniform([-20, -20, -1.5], [20, 20, 0.5], size=(30, 3)) @ w2s[:3, :3].T
            pts = np.concatenate([pts, np.full((30, 1), 0.5)], 1).astype(np.float32)
            write_points(stem.with_suffix(".pcd"), pts)
    save_vector_map(junction_map(), d / "map.pkl")
    return root


@pytest.fixture(scope="module")
def waiting_root(tmp_path_factory):
    return make_waiting_scene(tmp_path_factory.mktemp("route"))


CFG = SampleConfig(history=2, ego="all_cavs", map_resolution=3.2, map_max_distance=10.0)


def test_a_car_waiting_at_the_stop_line_before_a_left_turn_is_told_left(waiting_root):
    ds = V2XSampleDataset(waiting_root, "train", CFG, index_cache=False)
    waiting = 0
    for i in range(len(ds)):
        s = ds[i]
        t = s["timestamp"] * 0.1
        ids = s["veh_ids"].tolist()
        cmd = s["veh_command"].argmax(-1).tolist()
        assert s["veh_command"].sum(-1).eq(1).all()  # one-hot
        if s["ego_id"] == 1 and t <= WAIT:
            waiting += 1
            assert float(s["veh_speed"][0]) == pytest.approx(0.0, abs=1e-6)
            # the ego (its own LiDAR path) and the other waiting car (its labelled track)
            assert cmd[0] == 0, f"ego at t={t}: {cmd[0]}"
            assert cmd[ids.index(40)] == 0, f"track 40 at t={t}"
        if s["ego_id"] == 2:
            # CAV 2's recorded path ends before the stop line (6 m): straight, whatever comes
            assert cmd[0] == 1
            if t <= WAIT:
                assert cmd[ids.index(1)] == 0  # CAV 1 as a vehicle of CAV 2's sample
    assert waiting >= 5


def test_speed_and_acceleration_are_exact_under_constant_acceleration(waiting_root):
    """The second-order backward differences of the key-frame positions (DESIGN §5): exact for
    CAV 1 accelerating at 2 m/s² on the straight before the stop line."""
    ds = V2XSampleDataset(waiting_root, "train", CFG, index_cache=False)
    got = {}
    for i in range(len(ds)):
        s = ds[i]
        if s["ego_id"] == 1:
            got[round(s["timestamp"] * 0.1, 1)] = (
                float(s["veh_speed"][0]),
                float(s["veh_accel"][0]),
            )
    assert got[4.5] == pytest.approx((ACC * 1.5, ACC), abs=1e-4)  # s = (t - 3)², t = 3.5 .. 4.5
    assert got[2.0] == pytest.approx((0.0, 0.0), abs=1e-6)  # waiting


def test_the_command_reads_the_path_not_the_clock():
    # the same path driven early or late gives the same command
    s = np.linspace(0.0, 50.0, 60)
    path = np.array([left_path(v) for v in s])
    late = np.concatenate([np.repeat(path[:1], 30, 0), path])
    assert command_from_path(path[:, :2], path[:, 2]) == 0
    assert command_from_path(late[:, :2], late[:, 2]) == 0
    mirrored = path * np.array([1.0, -1.0, -1.0])
    assert command_from_path(mirrored[:, :2], mirrored[:, 2]) == 2
    straight = np.stack([s, np.zeros_like(s), np.full_like(s, 0.2)], 1)  # 11° drift: straight
    assert command_from_path(straight[:, :2], straight[:, 2]) == 1
    assert command_from_path(np.zeros((1, 2)), np.zeros(1)) == 1  # never moves
    # shorter than 40 m: what it has (here 10 m straight + 12 m of the arc: 69°)
    short = np.array([left_path(v) for v in np.linspace(0.0, 22.0, 23)])
    assert heading_change(short[:, :2], short[:, 2]) == pytest.approx(1.2, abs=1e-6)
    # over exactly 40 m: 10 m straight + 30 m at radius 10 (capped at 90°)
    assert heading_change(path[:, :2], path[:, 2]) == pytest.approx(math.pi / 2, abs=0.03)


@given(st.floats(-math.pi, math.pi), st.floats(0.0, 200.0), st.floats(-50, 50))
@settings(max_examples=60, deadline=None)
def test_heading_change_is_invariant_to_rotation_and_translation(rot, dx, dy):
    s = np.linspace(0.0, 45.0, 40)
    path = np.array([left_path(v) for v in s])
    c, sn = math.cos(rot), math.sin(rot)
    xy = path[:, :2] @ np.array([[c, sn], [-sn, c]]) + np.array([dx, dy])
    yaw = path[:, 2] + rot
    assert heading_change(xy, yaw) == pytest.approx(heading_change(path[:, :2], path[:, 2]))


# ---------------------------------------------------------------------------------------------
# the lane route and route_cv


def test_the_route_follows_the_lane_the_command_selects_on_a_curved_road():
    graph = LaneGraph(junction_map())
    pose = (12.0, 0.3, 0.05)  # a little left of the lane, heading slightly left
    left, on = graph.route(pose, 0)
    assert on and left.shape == (ROUTE_POINTS, 3)
    # every route point lies on the centre line: 8 m straight from the projection (12, 0), then
    # the arc, then north
    for k in range(0, 60, 3):
        ex = left_path(2.0 + k * ROUTE_SPACING)
        assert left[k, :2] == pytest.approx(ex[:2], abs=0.03)
        assert math.remainder(left[k, 2] - ex[2], 2 * math.pi) == pytest.approx(0.0, abs=0.06)
    straight, on = graph.route(pose, 1)
    assert on and straight[40, :2] == pytest.approx((52.0, 0.0), abs=1e-6)
    # no right turn here: the branch nearest to "right" is straight on
    right, _ = graph.route(pose, 2)
    np.testing.assert_allclose(right, straight)
    # off the map (parked beside the road): the straight line ahead
    off, on = graph.route((12.0, 8.0, 0.0), 0)
    assert not on
    np.testing.assert_allclose(off, straight_route((12.0, 8.0, 0.0)))
    # facing the other way: no lane (heading mismatch)
    _, on = graph.route((12.0, 0.0, math.pi), 0)
    assert not on


def test_route_cv_keeps_the_speed_along_the_centre_line():
    graph = LaneGraph(junction_map())
    pose = (12.0, 0.0, 0.0)
    route = route_in_frame(graph.route(pose, 0)[0], pose)
    plan = route_cv_plan(route, 8.0, 6)  # 4, 8, ..., 24 m along the route
    for k in range(6):
        x, y, yaw = left_path(2.0 + 4.0 * (k + 1))
        assert plan[k, :2] == pytest.approx((x - 12.0, y), abs=0.03)
        assert plan[k, 2] == pytest.approx(yaw, abs=0.06)
    # arc lengths between consecutive poses: the speed times 0.5 s (chords, on the curve)
    steps = np.hypot(*np.diff(np.concatenate([[[0, 0]], plan[:, :2]]), axis=0).T)
    assert steps == pytest.approx(np.full(6, 4.0), abs=0.1)


def test_samples_carry_the_route_in_each_vehicles_own_frame(waiting_root):
    ds = V2XSampleDataset(waiting_root, "train", CFG, index_cache=False)
    s = ds[0]
    assert s["veh_route"].shape == (len(s["veh_ids"]), ROUTE_POINTS, 3)
    assert bool(s["veh_route_on_lane"][0])  # the ego is on lane 1
    r = s["veh_route"][0].numpy()
    assert r[0] == pytest.approx((0.0, 0.0, 0.0), abs=1e-4)  # starts at the ego (on the line)
    ids = s["veh_ids"].tolist()
    assert not bool(s["veh_route_on_lane"][ids.index(40)])  # 3.5 m off the only lanes


# ---------------------------------------------------------------------------------------------
# Frenet coordinates


def _curve(n=1, points=81):
    s = torch.arange(points, dtype=torch.float64) * ROUTE_SPACING
    path = torch.tensor([left_path(float(v)) for v in s], dtype=torch.float64)
    return path[None].expand(n, -1, -1).clone()


@given(
    st.lists(st.floats(-3.0, 95.0), min_size=1, max_size=6),
    st.floats(-1.5, 1.5),
    st.floats(-0.5, 0.5),
)
@settings(max_examples=60, deadline=None)
def test_frenet_round_trip(s_list, lat, phi):
    path = _curve()
    s = torch.tensor([s_list], dtype=torch.float64)
    lat_t, phi_t = torch.full_like(s, lat), torch.full_like(s, phi)
    xy = frenet_to_cartesian(path, s, lat_t, phi_t, ROUTE_SPACING)
    s2, l2, p2 = cartesian_to_frenet(path, xy, ROUTE_SPACING)
    # on the arc (radius 10) a lateral offset is unambiguous within 1.5 m; polyline corners
    # bend the normal by up to one sample's angle (0.1 rad), hence the tolerances
    torch.testing.assert_close(s2, s, atol=0.2, rtol=0)
    torch.testing.assert_close(l2, lat_t, atol=0.02, rtol=0)
    torch.testing.assert_close(p2, phi_t, atol=0.06, rtol=0)


def test_path_pose_interpolates_and_extends_straight():
    path = _curve()
    p = path_pose(path, torch.tensor([[0.0, 0.5, 80.0, 85.0, -2.0]], dtype=torch.float64), 1.0)
    torch.testing.assert_close(p[0, 1, :2], 0.5 * (path[0, 0, :2] + path[0, 1, :2]))
    end = path[0, -1]
    d = path[0, -1, :2] - path[0, -2, :2]
    torch.testing.assert_close(p[0, 3, :2], end[:2] + 5.0 * d)  # 5 m past the end, straight
    torch.testing.assert_close(p[0, 3, 2], end[2])
    torch.testing.assert_close(
        p[0, 4, :2], path[0, 0, :2] - 2.0 * (path[0, 1, :2] - path[0, 0, :2])
    )


def test_frenet_gradients_match_finite_differences():
    path = _curve()
    s = torch.tensor([[3.3, 17.6, 30.2]], dtype=torch.float64, requires_grad=True)
    lat = torch.tensor([[0.2, -0.4, 0.7]], dtype=torch.float64, requires_grad=True)
    phi = torch.tensor([[0.1, -0.2, 0.05]], dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(
        lambda a, b, c: frenet_to_cartesian(path, a, b, c, ROUTE_SPACING), (s, lat, phi)
    )


# ---------------------------------------------------------------------------------------------
# every input the same with and without raw frames (DESIGN §8)


def test_raw_frames_change_no_model_input_of_a_key_frame_sample(tmp_path):
    from riskmm.data.synth import SensorConfig, SynthConfig, generate_scene

    cfg = SynthConfig(
        duration_s=4.0,
        warmup_s=3.0,
        cav_lidar=SensorConfig(beams=4, azimuths=128),
        infra_lidar=SensorConfig(beams=4, fov_deg=(-40.0, 5.0), azimuths=128),
    )
    generate_scene(tmp_path / "key", "train", "s", "crossroad", 3, 0, cfg)
    generate_scene(tmp_path / "raw", "train", "s", "crossroad", 3, 0, replace(cfg, raw_frames=True))
    scfg = SampleConfig(history=2, ego="all_cavs")
    a = V2XSampleDataset(tmp_path / "key", "train", scfg, index_cache=False)
    b = V2XSampleDataset(tmp_path / "raw", "train", scfg, index_cache=False)
    assert len(a) == len(b) > 0
    # the raw set really has more frames (so the test could fail)
    assert sum(len(f) for f in b.scenes[0].frames.values()) > 4 * sum(
        len(f) for f in a.scenes[0].frames.values()
    )
    for i in range(len(a)):
        sa, sb = a[i], b[i]
        assert sa.keys() == sb.keys()
        for k in sa:
            if torch.is_tensor(sa[k]):
                assert torch.equal(sa[k], sb[k]), f"sample {i}: {k} differs"
            else:
                assert sa[k] == sb[k], k
