"""The planner stage of a sample: the ego and every GT vehicle / truck (the ``veh_*`` keys).

Pose, size, speed and acceleration, future, route command and route of each vehicle, as the
``riskmm.data.sample`` module docstring (Planner) defines them; ``V2XSampleDataset.__getitem__``
calls :func:`planner_stage`."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from riskmm.data.route import (
    ROUTE_POINTS,
    LaneGraph,
    command_from_path,
    one_hot,
    route_in_frame,
)
from riskmm.data.scene_cache import load_lane_graph
from riskmm.data.transforms import to_local_xy_yaw, yaw_of
from riskmm.data.vector_map import DataError
from riskmm.frames import KEY_FRAME_STEP, RAW_DT

if TYPE_CHECKING:
    from riskmm.data.sample import V2XSampleDataset, _Agents, _GroundTruth, _Scene


def _planar(t: np.ndarray) -> np.ndarray:
    return np.array([t[0, 3], t[1, 3], yaw_of(t)])


# Raw-step offsets searched for a vehicle's speed at t, in order: the previous key frame, else
# the next one. Key frames only, never the raw 10 Hz frames between them, so that a sample's
# inputs are the same whether or not its scene was stored with raw frames (DESIGN §8: one
# derivation in every split).
_SPEED_OFFSETS = (-KEY_FRAME_STEP, KEY_FRAME_STEP)


def _speed_neighbour(t: int, present: Callable[[int], bool]) -> int | None:
    """The first offset of ``_SPEED_OFFSETS`` whose timestamp ``t + dt`` is ``present``."""
    return next((dt for dt in _SPEED_OFFSETS if present(t + dt)), None)


@dataclass
class PlannerVehicles:
    """Stage 5 (V vehicles, ego first): ``pose [V, 3]`` (ego frame), ``size [V, 2]``, ``speed
    [V]``, ``accel [V]``, ``speed_valid [V]``, ``future [V, F, 3]`` (own frame at t),
    ``future_valid [V, F]``, ``command [V, 3]`` one-hot, ``route [V, P, 3]`` (own frame),
    ``route_on_lane [V]``."""

    ids: list[int]
    pose: np.ndarray
    size: np.ndarray
    speed: np.ndarray
    accel: np.ndarray
    speed_valid: np.ndarray
    future: np.ndarray
    future_valid: np.ndarray
    command: np.ndarray
    route: np.ndarray
    route_on_lane: np.ndarray


def planner_stage(
    dataset: V2XSampleDataset, scene: _Scene, agents: _Agents, gt: _GroundTruth, t: int
) -> PlannerVehicles:
    """Stage 5: the ego and every GT vehicle / truck; pose at t (ego frame), size, speed from
    the neighbouring key frame (``_speed_neighbour``), future in its own frame at t, route
    command and route."""
    cfg, ego = dataset.cfg, agents.ids[0]
    ego_frames = scene.frames[ego]
    now = gt.steps[0]
    ids = [ego] + [tid for tid in gt.ids if now[tid].category in cfg.planner_classes]
    objects = dict(zip(gt.times, gt.steps, strict=True))  # GT by timestamp, more on demand

    def world_pose(vi: int, ts: int) -> np.ndarray | None:  # planar (x, y, yaw), world
        if vi == 0:
            f = ego_frames.get(ts)
            return None if f is None else _planar(f.lidar_to_world)
        if ts not in objects:
            objects[ts] = dataset._gt_at(scene, ego, ts, agents.ids)
        o = objects[ts].get(ids[vi])
        return None if o is None else np.array([o.x, o.y, o.yaw])

    n_v, n_f = len(ids), cfg.future
    poses = np.zeros((n_v, n_f + 1, 3))
    valid = np.zeros((n_v, n_f + 1), bool)
    speed = np.zeros(n_v)
    accel = np.zeros(n_v)
    speed_valid = np.zeros(n_v, bool)
    for vi in range(n_v):
        for k, ts in enumerate(gt.times):
            p = world_pose(vi, ts)
            if p is not None:
                poses[vi, k], valid[vi, k] = p, True
        dt = _speed_neighbour(t, lambda ts, vi=vi: world_pose(vi, ts) is not None)
        if dt is not None:
            p0, pk = poses[vi, 0], world_pose(vi, t + dt)
            disp = (p0[:2] - pk[:2]) if dt < 0 else (pk[:2] - p0[:2])
            heading = np.array([math.cos(p0[2]), math.sin(p0[2])])
            speed[vi] = float(disp @ heading) / (abs(dt) * RAW_DT)
            p2 = world_pose(vi, t + 2 * dt) if dt < 0 else None
            if p2 is not None:  # second order: (3 p_t - 4 p_t-1 + p_t-2) / (2 dt)
                d2 = 3.0 * p0[:2] - 4.0 * pk[:2] + p2[:2]
                speed[vi] = float(d2 @ heading) / (2.0 * abs(dt) * RAW_DT)
                dd = p0[:2] - 2.0 * pk[:2] + p2[:2]  # (p_t - 2 p_t-1 + p_t-2) / dt²
                accel[vi] = float(dd @ heading) / (abs(dt) * RAW_DT) ** 2
            speed_valid[vi] = True
    future = to_local_xy_yaw(poses[:, 1:], poses[:, :1]) * valid[:, 1:, None]
    size = np.array(
        [gt.ego_size] + [(now[i].length, now[i].width) for i in ids[1:]], np.float64
    ).reshape(n_v, 2)
    # Where each vehicle is going (riskmm.data.route): its command from its whole remaining
    # recorded path (key frames only), and the lane-graph route that command selects.
    tracks = scene_tracks(scene)
    lanes = scene_lanes(scene, cfg.skip_bad)
    commands = np.ones(n_v, np.int64)
    routes = np.zeros((n_v, ROUTE_POINTS, 3))
    on_lane = np.zeros(n_v, bool)
    for vi in range(n_v):
        if vi == 0:
            ts_k = sorted(ts for ts in ego_frames if ts % KEY_FRAME_STEP == 0 and ts >= t)
            path = np.array([_planar(ego_frames[ts].lidar_to_world) for ts in ts_k])
        else:
            ts_all, xyy = tracks[ids[vi]]
            path = xyy[ts_all >= t]
        if len(path) == 0:
            path = poses[vi, :1]
        commands[vi] = command_from_path(path[:, :2], path[:, 2])
        route, on_lane[vi] = lanes.route(poses[vi, 0], int(commands[vi]))
        routes[vi] = route_in_frame(route, poses[vi, 0])
    return PlannerVehicles(
        ids=ids,
        pose=to_local_xy_yaw(poses[:, 0], _planar(agents.ego_to_world)),
        size=size,
        speed=speed,
        accel=accel,
        speed_valid=speed_valid,
        future=future,
        future_valid=valid[:, 1:],
        command=one_hot(commands),
        route=routes,
        route_on_lane=on_lane,
    )


def scene_tracks(scene: _Scene) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """Every labelled track of the scene over its key frames: track id -> (timestamps [K]
    sorted, world (x, y, yaw) [K, 3]), from the union of every agent's labels (the agent with
    the lowest id wins a tie). Key frames only, so raw frames change nothing."""
    if scene.tracks is None:
        rows: dict[int, dict[int, tuple[float, float, float]]] = {}
        for aid in sorted(scene.frames):
            af = scene.frames[aid]
            for ts in af:
                if ts % KEY_FRAME_STEP:
                    continue
                f = af.get(ts)
                if f is None:
                    continue
                for tid, o in f.objects.items():
                    rows.setdefault(tid, {}).setdefault(ts, (o.x, o.y, o.yaw))
        scene.tracks = {
            tid: (
                np.array(sorted(r), np.int64),
                np.array([r[ts] for ts in sorted(r)], np.float64).reshape(-1, 3),
            )
            for tid, r in rows.items()
        }
    return scene.tracks


def scene_lanes(scene: _Scene, skip_bad: bool) -> LaneGraph:
    """The scene's lane graph (routes), cached per process; an unreadable map gives an empty
    graph under ``skip_bad`` (its warning comes from ``V2XSampleDataset._map``), else raises."""
    try:
        return load_lane_graph(scene.scenario.map_path)
    except DataError:
        if not skip_bad:
            raise
        return LaneGraph(None)
