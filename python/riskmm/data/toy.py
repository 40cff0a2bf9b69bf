"""A toy batch in exactly the layout of :func:`riskmm.data.collate` (DESIGN §5), made in memory.

For shape tests of the model and for benchmarks that should not read files: ``toy_batch`` places
random boxes in the evaluation range, moves them at constant speed for the future steps, and
samples LiDAR points on the boxes' sides and on the ground for every agent and history frame, in
that agent's own frame. Geometry is consistent (the points of a box land on it after
``agent_to_ego``; occupancy, flow, futures and planner targets come from the same boxes), so a
model can also overfit it; it is not a realistic scene (use ``riskmm synth`` for that).

Batch keys (B samples, A agents padded, T_h history frames, G GT boxes, V vehicles, ego first):
    points [ΣN, 4] float32 (x, y, z, intensity; each cloud in its agent's frame),
    point_cloud [ΣN] int64 = (b·A + a)·T_h + k,
    agent_ids [B, A] int64, agent_mask [B, A] bool, agent_is_cav [B, A] bool,
    agent_hist_valid [B, A, T_h] bool, agent_time_offset [B, A, T_h] float32 (s),
    agent_to_ego [B, A, 4, 4] float32 (agent's latest frame -> ego frame at t),
    agent_pose [B, A, 3] float32 (x, y, yaw of that frame in the ego frame),
    map_polylines [ΣS, N_w, 8], map_polyline_mask [ΣS, N_w], map_cell_index [B, H_m, W_m, N_m],
    gt_boxes [B, G, 7] (x, y, z, l, w, h, yaw), gt_classes [B, G], gt_ids [B, G],
    gt_future [B, G, 6, 2], gt_future_yaw [B, G, 6], gt_future_valid [B, G, 6], gt_mask [B, G],
    occupancy [B, 7, H, W], flow [B, 6, H, W, 2],
    veh_ids [B, V], veh_is_ego [B, V], veh_pose [B, V, 3], veh_size [B, V, 2], veh_speed [B, V],
    veh_accel [B, V] (0), veh_speed_valid [B, V], veh_future [B, V, 6, 3],
    veh_future_valid [B, V, 6], veh_mask [B, V],
    veh_command [B, V, 3] (all "straight"), veh_route [B, V, 81, 3] (the line ahead),
    veh_route_on_lane [B, V],
    and the meta lists index, scenario, split, ego_id, timestamp.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from riskmm.config import SampleConfig
from riskmm.data.raster import N_A, occupancy_flow
from riskmm.data.route import ROUTE_POINTS, ROUTE_SPACING
from riskmm.data.transforms import invert, se2


def _box_points(box: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """n points on the four vertical sides of a box (x, y, z, l, w, h, yaw), world frame."""
    x, y, z, length, width, height, yaw = box
    side = rng.integers(0, 4, n)
    u = rng.uniform(-0.5, 0.5, n)
    lx = np.where(side < 2, u * length, np.where(side == 2, 0.5, -0.5) * length)
    ly = np.where(side < 2, np.where(side == 0, 0.5, -0.5) * width, u * width)
    c, s = math.cos(yaw), math.sin(yaw)
    pz = z + rng.uniform(-0.5, 0.5, n) * height
    return np.stack([x + c * lx - s * ly, y + s * lx + c * ly, pz], 1)


def toy_batch(
    config: SampleConfig | None = None,
    batch_size: int = 2,
    agents: int = 3,
    boxes: int = 6,
    points_per_box: int = 60,
    ground_points: int = 500,
    seed: int = 0,
) -> dict:
    """A batch of ``batch_size`` toy samples (module docstring); sample b has ``agents - b % 2``
    agents (so agent padding is exercised) and ``boxes`` GT vehicles, the first ``boxes // 2`` of
    which are planner vehicles after the ego."""
    cfg = config or SampleConfig()
    rng = np.random.default_rng(seed)
    th, tf = cfg.history, cfg.future
    grid, mgrid = cfg.bev_grid(), cfg.map_grid()
    x0, y0, x1, y1 = cfg.eval_range
    b_n, a_n = batch_size, agents
    out: dict = {
        "index": list(range(b_n)),
        "scenario": [f"toy_{b}" for b in range(b_n)],
        "split": ["toy"] * b_n,
        "ego_id": [1] * b_n,
        "timestamp": [0] * b_n,
    }
    v_n = 1 + boxes // 2
    f32 = np.float32
    agent_ids = np.zeros((b_n, a_n), np.int64)
    agent_mask = np.zeros((b_n, a_n), bool)
    agent_is_cav = np.zeros((b_n, a_n), bool)
    hist_valid = np.zeros((b_n, a_n, th), bool)
    age = np.zeros((b_n, a_n, th), f32)
    a2e = np.tile(np.eye(4, dtype=f32), (b_n, a_n, 1, 1))
    agent_pose = np.zeros((b_n, a_n, 3), f32)
    gt_boxes = np.zeros((b_n, boxes, 7), f32)
    gt_future = np.zeros((b_n, boxes, tf, 2), f32)
    gt_future_yaw = np.zeros((b_n, boxes, tf), f32)
    occ = np.zeros((b_n, tf + 1, *grid.shape), f32)
    flow = np.zeros((b_n, tf, *grid.shape, 2), f32)
    veh = {
        "veh_pose": np.zeros((b_n, v_n, 3), f32),
        "veh_size": np.zeros((b_n, v_n, 2), f32),
        "veh_speed": np.zeros((b_n, v_n), f32),
        "veh_accel": np.zeros((b_n, v_n), f32),  # constant speeds
        "veh_future": np.zeros((b_n, v_n, tf, 3), f32),
        "veh_command": np.zeros((b_n, v_n, 3), f32),
        "veh_route": np.zeros((b_n, v_n, ROUTE_POINTS, 3), f32),
    }
    # every toy vehicle drives straight on: command "straight", route the line ahead (own frame)
    veh["veh_command"][..., 1] = 1.0
    veh["veh_route"][..., 0] = ROUTE_SPACING * np.arange(ROUTE_POINTS)
    points, point_cloud = [], []
    polylines, cells, n_poly = [], [], 0
    for b in range(b_n):
        n_agents = a_n - b % 2
        # Boxes (ego frame = world here): position, heading, speed.
        xy = rng.uniform([x0 + 8, y0 + 6], [x1 - 8, y1 - 6], (boxes, 2))
        yaw = rng.uniform(-math.pi, math.pi, boxes)
        speed = rng.uniform(0, 8, boxes)
        gt_boxes[b, :, :2] = xy
        gt_boxes[b, :, 2] = -1.0
        gt_boxes[b, :, 3:6] = (4.2, 1.8, 1.6)
        gt_boxes[b, :, 6] = yaw
        ks = np.arange(1, tf + 1) * 0.5
        heading = np.stack([np.cos(yaw), np.sin(yaw)], 1)
        gt_future[b] = xy[:, None] + speed[:, None, None] * ks[None, :, None] * heading[:, None]
        gt_future_yaw[b] = yaw[:, None]
        track = np.zeros((boxes, tf + 1, 5))
        track[:, 0, :2] = xy
        track[:, 1:, :2] = gt_future[b]
        track[..., 2:4] = (4.2, 1.8)
        track[..., 4] = yaw[:, None]
        o, f = occupancy_flow(track, np.ones((boxes, tf + 1), bool), grid)
        occ[b], flow[b] = o, f
        # Planner vehicles: the ego (at the origin, heading +x, 6 m/s), then half of the boxes.
        ego_speed = 6.0
        veh["veh_size"][b, 0] = (4.9, 2.1)
        veh["veh_speed"][b, 0] = ego_speed
        veh["veh_future"][b, 0, :, 0] = ego_speed * ks
        for v in range(1, v_n):
            j = v - 1
            veh["veh_pose"][b, v] = (*xy[j], yaw[j])
            veh["veh_size"][b, v] = (4.2, 1.8)
            veh["veh_speed"][b, v] = speed[j]
            veh["veh_future"][b, v, :, 0] = speed[j] * ks
        # Agents: the ego at the origin, the others around it; clouds in each agent's own frame.
        for a in range(n_agents):
            agent_ids[b, a] = 1 + a if a < 2 else -(a - 1)
            agent_mask[b, a] = True
            agent_is_cav[b, a] = a < 2
            pose = np.zeros(3) if a == 0 else rng.uniform([-20, -15, -math.pi], [20, 15, math.pi])
            t_ae = se2(*pose)
            a2e[b, a] = t_ae
            agent_pose[b, a] = pose
            e2a = invert(t_ae)
            for k in range(th):
                hist_valid[b, a, k] = True
                age[b, a, k] = 0.5 * k
                # Boxes k frames ago (constant velocity backwards), seen from this agent.
                past = xy - speed[:, None] * 0.5 * k * heading
                pts = [
                    _box_points(
                        np.array([*past[j], -1.0, 4.2, 1.8, 1.6, yaw[j]]), points_per_box, rng
                    )
                    for j in range(boxes)
                ]
                ground = np.column_stack(
                    [
                        rng.uniform(x0, x1, ground_points),
                        rng.uniform(y0, y1, ground_points),
                        np.full(ground_points, -1.8),
                    ]
                )
                world = np.concatenate([*pts, ground])
                local = world @ e2a[:3, :3].T + e2a[:3, 3]
                cloud = np.column_stack([local, rng.uniform(0, 1, len(local))]).astype(f32)
                points.append(cloud)
                point_cloud.append(np.full(len(cloud), (b * a_n + a) * th + k, np.int64))
        # Map: one straight lane through each box, per cell the nearest few within range.
        s_n = boxes
        lines = np.zeros((s_n, cfg.map_waypoints, N_A), f32)
        t = np.linspace(-5, 5, cfg.map_waypoints)
        lines[:, :, 0] = xy[:, None, 0] + t[None] * heading[:, None, 0]
        lines[:, :, 1] = xy[:, None, 1] + t[None] * heading[:, None, 1]
        lines[:, :, 2:4] = heading[:, None]
        lines[:, :, 4] = 1.0
        polylines.append(lines)
        xs, ys = mgrid.centres()
        cx, cy = np.meshgrid(xs, ys)
        d = np.hypot(cx[..., None] - xy[:, 0], cy[..., None] - xy[:, 1])  # [H_m, W_m, S]
        order = np.argsort(d, axis=-1, kind="stable")[..., : cfg.map_polylines]
        near = np.take_along_axis(d, order, -1) <= cfg.map_max_distance
        idx = np.where(near, order + n_poly, -1)
        if idx.shape[-1] < cfg.map_polylines:
            pad = np.full((*idx.shape[:2], cfg.map_polylines - idx.shape[-1]), -1)
            idx = np.concatenate([idx, pad], -1)
        cells.append(idx)
        n_poly += s_n
    t = torch.from_numpy
    out.update(
        points=t(np.concatenate(points)),
        point_cloud=t(np.concatenate(point_cloud)),
        agent_ids=t(agent_ids),
        agent_mask=t(agent_mask),
        agent_is_cav=t(agent_is_cav),
        agent_hist_valid=t(hist_valid),
        agent_time_offset=t(age),
        agent_to_ego=t(a2e),
        agent_pose=t(agent_pose),
        map_polylines=t(np.concatenate(polylines)),
        map_polyline_mask=torch.ones(n_poly, cfg.map_waypoints, dtype=torch.bool),
        map_cell_index=t(np.stack(cells).astype(np.int64)),
        gt_boxes=t(gt_boxes),
        gt_classes=torch.zeros(b_n, boxes, dtype=torch.int64),
        gt_ids=torch.arange(boxes).repeat(b_n, 1),
        gt_future=t(gt_future),
        gt_future_yaw=t(gt_future_yaw),
        gt_future_valid=torch.ones(b_n, boxes, tf, dtype=torch.bool),
        gt_mask=torch.ones(b_n, boxes, dtype=torch.bool),
        occupancy=t(occ),
        flow=t(flow),
        veh_ids=torch.arange(v_n).repeat(b_n, 1),
        veh_is_ego=torch.arange(v_n).repeat(b_n, 1) == 0,
        veh_speed_valid=torch.ones(b_n, v_n, dtype=torch.bool),
        veh_future_valid=torch.ones(b_n, v_n, tf, dtype=torch.bool),
        veh_route_on_lane=torch.ones(b_n, v_n, dtype=torch.bool),
        veh_mask=torch.ones(b_n, v_n, dtype=torch.bool),
        **{k: t(v) for k, v in veh.items()},
    )
    return out


__all__ = ["toy_batch"]
