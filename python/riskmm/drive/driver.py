"""The inference API on raw frames (DESIGN §9): what a simulator or a car calls.

``Driver.from_checkpoint(path, device=None)``, ``driver.reset()``, ``driver.step(frame) ->
Decision``. A frame is one key frame, in memory, as V2XPnP-Seq stores it:

* ``agents``: a list of ``{"agent_id": int, "points": [N, 4] float32 (its sensor frame),
  "lidar_pose": [6] (x, y, z, roll, yaw, pitch; metres, degrees, world: as the YAML),
  "timestamp_s": float}``, the ego among them;
* ``ego_id``; ``map``: the scene's :class:`riskmm.data.VectorMap` (world frame);
* ``command``: ``"left"`` | ``"straight"`` | ``"right"`` (the navigation's; required when the
  model reads the route command);
* optional ``ego_size`` (length, width; default ``data.ego_size``).

The driver keeps ``data.history`` frames per agent (and the ego's last three poses, for its speed
and acceleration as the samples compute them), applies ``delay_ms`` to the other agents (the
samples' rule: an agent's message is its latest frame at least the delay old and less than a key
step older than that, else it is left out), keeps the agents within ``data.comm_range`` (nearest
``max_agents``), and builds the model's batch exactly as :class:`riskmm.data.V2XSampleDataset`
builds a sample: each history cloud moved into its agent's latest frame and cropped to the voxel
grid (``move_and_crop``), one transform per agent to the ego, the map per cell, and the ego as the
only planned vehicle (pose 0, its speed and acceleration from its poses, its command, its lane
route). So a frame built from a recorded sample gives that sample's plan (``tests``: to 1e-5).

A Decision: ``plan [F, 3]`` (ego frame), ``control (a, δ)`` (what starts the plan: the constant
acceleration that reaches its first pose in 0.5 s and the steering of the first step's
curvature, kinematic bicycle, for every planner alike; a simulator tracks the whole plan,
``riskmm.drive.world.Tracker``), ``risk_map [H, W]`` (or None), ``Q R g h`` (the ego's MPC
weights over its steps: diag(Q) [T, 4], R [T, 2, 2], g [T, 4], h [T, 2]; or None),
``detections`` (as ``detect``), ``latency_ms`` (the model's forward and decoding). Bad input is
a ``ValueError`` naming the field; a step never changes the caller's arrays.
"""

from __future__ import annotations

import math
import os
import time
from collections import deque
from dataclasses import dataclass

import numpy as np
import torch

from riskmm.data._points import move_and_crop
from riskmm.data.batching import collate
from riskmm.data.raster import map_cell_features, map_segments
from riskmm.data.route import COMMANDS, LaneGraph, one_hot, route_in_frame
from riskmm.data.sample import crop_box
from riskmm.data.transforms import invert, x_to_world, yaw_of
from riskmm.data.vector_map import VectorMap, iter_polylines
from riskmm.frames import KEY_DT, RAW_DT

_EYE4 = np.eye(4)
MAP_REACH = 100.0  # m: some map feature must lie this close to the ego (else: the wrong frame?)


@dataclass
class Decision:
    """One step's output (module docstring)."""

    plan: np.ndarray
    control: tuple[float, float]
    risk_map: np.ndarray | None
    Q: np.ndarray | None
    R: np.ndarray | None
    g: np.ndarray | None
    h: np.ndarray | None
    detections: dict
    latency_ms: float


@dataclass
class _Received:
    t: float
    points: np.ndarray
    to_world: np.ndarray  # [4, 4] (OpenCOOD's x_to_world of lidar_pose)


def _planar(t: np.ndarray) -> np.ndarray:
    return np.array([t[0, 3], t[1, 3], yaw_of(t)])


class Driver:
    """A trained model driving from raw frames (module docstring)."""

    def __init__(self, model: torch.nn.Module, cfg, device: torch.device | str | None = None):
        self.model, self.cfg = model, cfg
        self.device = torch.device(device or ("cuda" if torch.cuda.is_available() else "cpu"))
        self.model.to(self.device).eval()
        self.lo, self.hi = crop_box(cfg.data)
        self._map: tuple | None = None  # the last map's (vmap, segments, lane graph, points)
        self.reset()

    @classmethod
    def from_checkpoint(cls, path: str | os.PathLike, device=None, overrides=()) -> Driver:
        """A driver from a training checkpoint (``riskmm.engine.checkpoint``; a missing or
        foreign file is a ``CheckpointError`` naming it)."""
        from riskmm.engine.checkpoint import model_from_checkpoint

        dev = torch.device(device or ("cuda" if torch.cuda.is_available() else "cpu"))
        model, cfg, _ = model_from_checkpoint(path, overrides, device=dev)
        return cls(model, cfg, dev)

    def reset(self) -> None:
        """Forgets every agent's history (a new episode)."""
        keep = self.cfg.data.history + int(math.ceil(self.cfg.data.delay_ms / 500.0)) + 2
        self._hist: dict[int, deque[_Received]] = {}
        self._keep = keep
        self._last_t: float | None = None
        self._ego_id: int | None = None

    # -- input checks ------------------------------------------------------------------------

    def _check(self, frame) -> None:
        if not isinstance(frame, dict):
            raise ValueError("frame: expected a dict with agents, ego_id, map, command")
        for k in ("agents", "ego_id", "map"):
            if k not in frame:
                raise ValueError(f"frame: missing field {k!r}")
        if not isinstance(frame["map"], VectorMap):
            raise ValueError("map: expected a riskmm.data.VectorMap (world frame)")
        agents = frame["agents"]
        if not isinstance(agents, list | tuple) or not agents:
            raise ValueError("agents: expected a non-empty list of agent dicts")
        ids = []
        for i, a in enumerate(agents):
            for k in ("agent_id", "points", "lidar_pose", "timestamp_s"):
                if k not in a:
                    raise ValueError(f"agents[{i}]: missing field {k!r}")
            pts = np.asarray(a["points"])
            if pts.ndim != 2 or pts.shape[1] != 4:
                raise ValueError(f"agents[{i}].points: expected [N, 4], got {pts.shape}")
            if not np.isfinite(pts).all():
                raise ValueError(f"agents[{i}].points: contains NaN or inf")
            pose = np.asarray(a["lidar_pose"], np.float64)
            if pose.shape != (6,) or not np.isfinite(pose).all():
                raise ValueError(f"agents[{i}].lidar_pose: expected 6 finite numbers")
            if not math.isfinite(float(a["timestamp_s"])):
                raise ValueError(f"agents[{i}].timestamp_s: not finite")
            ids.append(int(a["agent_id"]))
        if len(set(ids)) != len(ids):
            raise ValueError("agents: an agent_id appears twice")
        ego = int(frame["ego_id"])
        if ego not in ids:
            raise ValueError(f"ego_id: agent {ego} is not among the frame's agents")
        if self._ego_id is not None and ego != self._ego_id:
            raise ValueError(f"ego_id: {ego}, but this episode's ego is {self._ego_id} (reset)")
        t = float(next(a for a in agents if int(a["agent_id"]) == ego)["timestamp_s"])
        if self._last_t is not None and t <= self._last_t:
            raise ValueError(
                f"timestamp_s: the ego's {t} s does not come after the last frame's "
                f"{self._last_t} s"
            )
        cmd = frame.get("command")
        if self.model.config.route_command and cmd not in COMMANDS:
            raise ValueError(f"command: expected one of {COMMANDS}, got {cmd!r}")
        if cmd is not None and cmd not in COMMANDS:
            raise ValueError(f"command: expected one of {COMMANDS} or None, got {cmd!r}")
        size = frame.get("ego_size", self.cfg.data.ego_size)
        try:
            length, width = (float(v) for v in size)
        except (TypeError, ValueError):
            raise ValueError("ego_size: expected (length, width) in metres") from None
        if not (length > 0 and width > 0):
            raise ValueError("ego_size: length and width must be > 0")
        ego_pose = next(a for a in agents if int(a["agent_id"]) == ego)["lidar_pose"]
        ego_xy = np.asarray(ego_pose, np.float64)[:2]
        allp = self._map_entry(frame["map"])[3]
        if len(allp) and np.hypot(*(allp - ego_xy).T).min() > MAP_REACH:
            raise ValueError(
                f"map: no map feature within {MAP_REACH:.0f} m of the ego at ({ego_xy[0]:.1f}, "
                f"{ego_xy[1]:.1f}): is the map in the world frame of the lidar poses?"
            )

    # -- one step ----------------------------------------------------------------------------

    @torch.no_grad()
    def step(self, frame: dict) -> Decision:
        """The decision for one key frame (module docstring)."""
        self._check(frame)
        ego = int(frame["ego_id"])
        for a in frame["agents"]:
            q = self._hist.setdefault(int(a["agent_id"]), deque(maxlen=self._keep))
            q.append(
                _Received(
                    float(a["timestamp_s"]),
                    np.array(a["points"], dtype=np.float32, copy=True),
                    x_to_world(np.asarray(a["lidar_pose"], np.float64)),
                )
            )
        t = float(self._hist[ego][-1].t)
        self._last_t, self._ego_id = t, ego
        sample = self._sample(frame, ego, t)
        batch = collate([sample])
        if self.device.type != "cpu":
            batch = {k: v.to(self.device) if torch.is_tensor(v) else v for k, v in batch.items()}
        t0 = time.perf_counter()
        out = self.model(batch, stage=2)
        det = self.model.detect(out)[0]
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)
        latency = 1000.0 * (time.perf_counter() - t0)
        return self._decision(out, det, batch, latency)

    def _decision(self, out, det, batch, latency) -> Decision:
        plan = out["plan"][0].detach().cpu().double().numpy()
        cost = out.get("cost")
        risk = out.get("risk_map")
        grid = self.model.grid
        q = r = g = h = None
        control = _control_from_plan(plan, float(batch["veh_speed"][0, 0]))
        if cost is not None:
            q = torch.diagonal(cost["Q"][0], dim1=-2, dim2=-1).cpu().numpy()
            r, g, h = (cost[k][0].cpu().numpy() for k in ("R", "g", "h"))
        return Decision(
            plan=plan,
            control=control,
            risk_map=None if risk is None else risk[0].reshape(grid.shape).cpu().numpy(),
            Q=q,
            R=r,
            g=g,
            h=h,
            detections={k: v.detach().cpu().numpy() for k, v in det.items()},
            latency_ms=latency,
        )

    # -- the sample (V2XSampleDataset's stages, on the received frames) ------------------------

    def _sent(self, aid: int, t: float) -> _Received | None:
        """The latest frame of agent ``aid`` the ego has at ``t`` (the delay rule)."""
        q = self._hist.get(aid)
        if not q:
            return None
        d = self.cfg.data.delay_steps * RAW_DT  # whole raw steps, rounded as the samples'
        for r in reversed(q):
            if r.t <= t - d + 1e-6:
                return r if r.t > t - d - KEY_DT + 1e-6 else None
        return None

    def _sample(self, frame: dict, ego: int, t: float) -> dict:
        cfg = self.cfg.data
        sent = {ego: self._hist[ego][-1]}
        for aid in sorted(self._hist):
            if aid != ego:
                r = self._sent(aid, t)
                if r is not None:
                    sent[aid] = r
        e2w = sent[ego].to_world
        pos = {a: r.to_world[:2, 3] for a, r in sent.items()}
        dist = {a: float(np.hypot(*(pos[a] - pos[ego]))) for a in pos}
        others = sorted(a for a in pos if a != ego and dist[a] <= cfg.comm_range)
        if cfg.max_agents is not None:
            others = sorted(sorted(others, key=lambda a: (dist[a], a))[: cfg.max_agents - 1])
        ids = [ego, *others]
        w2e = invert(e2w)
        to_ego = np.stack([_EYE4 if a == ego else w2e @ sent[a].to_world for a in ids])
        # LiDAR: every history frame of every agent, moved into its latest frame, cropped
        th = cfg.history
        hist_valid = np.zeros((len(ids), th), bool)
        age = np.zeros((len(ids), th))
        clouds, moves, cloud_ids = [], [], []
        for ai, aid in enumerate(ids):
            latest = sent[aid]
            latest_inv = invert(latest.to_world)
            frames = {round(r.t / KEY_DT): r for r in self._hist[aid]}
            for k in range(th):
                ts = latest.t - KEY_DT * k
                age[ai, k] = t - ts
                r = frames.get(round(ts / KEY_DT))
                if r is None or abs(r.t - ts) > 1e-6:
                    continue
                h2l = latest_inv @ r.to_world
                clouds.append(r.points)
                moves.append(h2l if np.abs(h2l - _EYE4).max() > 1e-9 else None)
                cloud_ids.append(ai * th + k)
                hist_valid[ai, k] = True
        points, point_cloud = move_and_crop(clouds, moves, cloud_ids, self.lo, self.hi)
        polylines, pmask, cell_index = self._map_cells(frame["map"], w2e)
        veh = self._ego_vehicle(frame, ego, e2w)
        f32 = lambda a: torch.as_tensor(np.asarray(a), dtype=torch.float32)  # noqa: E731
        h, w = cfg.bev_grid().shape
        f = cfg.future
        pose = np.stack([to_ego[:, 0, 3], to_ego[:, 1, 3], yaw_of(to_ego)], -1)
        return {
            "index": 0,
            "scenario": "drive",
            "split": "drive",
            "ego_id": ego,
            "timestamp": int(round(t / 0.1)),
            "agent_ids": torch.as_tensor(ids, dtype=torch.int64),
            "agent_is_cav": torch.as_tensor([a > 0 for a in ids]),
            "agent_hist_valid": torch.from_numpy(hist_valid),
            "agent_time_offset": f32(age),
            "agent_to_ego": f32(to_ego),
            "agent_pose": f32(pose),
            "points": torch.from_numpy(points),
            "point_cloud": torch.from_numpy(point_cloud),
            "gt_boxes": torch.zeros(0, 7),
            "gt_classes": torch.zeros(0, dtype=torch.int64),
            "gt_ids": torch.zeros(0, dtype=torch.int64),
            "gt_future": torch.zeros(0, f, 2),
            "gt_future_yaw": torch.zeros(0, f),
            "gt_future_valid": torch.zeros(0, f, dtype=torch.bool),
            "occupancy": torch.zeros(f + 1, h, w),
            "flow": torch.zeros(f, h, w, 2),
            **veh,
            "map_polylines": torch.from_numpy(polylines),
            "map_polyline_mask": torch.from_numpy(pmask),
            "map_cell_index": torch.from_numpy(cell_index),
        }

    def _map_entry(self, vmap: VectorMap) -> tuple:
        """(vmap, segments, lane graph, every map point [P, 2]) of the frame's map, built once
        per map (the last one is kept: an episode has one)."""
        if self._map is None or self._map[0] is not vmap:
            cfg = self.cfg.data
            segs = map_segments(iter_polylines(vmap), cfg.map_waypoints, cfg.map_spacing)
            pts = [np.asarray(ln.polyline, np.float64)[:, :2] for ln in vmap.lanes]
            pts += [np.asarray(c.polygon, np.float64)[:, :2] for c in vmap.crosswalks]
            pts += [np.asarray(r.polyline, np.float64)[:, :2] for r in vmap.road_lines]
            allp = np.concatenate(pts) if pts else np.zeros((0, 2))
            self._map = (vmap, segs, LaneGraph(vmap), allp)
        return self._map

    def _map_cells(self, vmap: VectorMap, w2e: np.ndarray):
        cfg = self.cfg.data
        segs = self._map_entry(vmap)[1]
        return map_cell_features(segs, w2e, cfg.map_grid(), cfg.map_polylines, cfg.map_max_distance)

    def _ego_vehicle(self, frame: dict, ego: int, e2w: np.ndarray) -> dict:
        """The ego as the only planned vehicle: the samples' keys (``veh_*``)."""
        cfg = self.cfg.data
        q = self._hist[ego]
        p0 = _planar(e2w)
        heading = np.array([math.cos(p0[2]), math.sin(p0[2])])
        speed = accel = 0.0
        valid = False
        by_step = {round(r.t / KEY_DT): r for r in q}
        k0 = round(q[-1].t / KEY_DT)
        p1 = by_step.get(k0 - 1)
        if p1 is not None:
            pk = _planar(p1.to_world)
            speed = float((p0[:2] - pk[:2]) @ heading) / KEY_DT
            valid = True
            p2 = by_step.get(k0 - 2)
            if p2 is not None:
                pj = _planar(p2.to_world)
                speed = float((3 * p0[:2] - 4 * pk[:2] + pj[:2]) @ heading) / (2 * KEY_DT)
                accel = float((p0[:2] - 2 * pk[:2] + pj[:2]) @ heading) / KEY_DT**2
        length, width = (float(v) for v in frame.get("ego_size", cfg.ego_size))  # checked
        cmd = COMMANDS.index(frame.get("command") or "straight")
        graph = self._map_entry(frame["map"])[2]
        route, on_lane = graph.route(p0, cmd)
        f = cfg.future
        return {
            "veh_ids": torch.as_tensor([ego], dtype=torch.int64),
            "veh_is_ego": torch.ones(1, dtype=torch.bool),
            "veh_pose": torch.zeros(1, 3),
            "veh_size": torch.tensor([[length, width]]),
            "veh_speed": torch.tensor([speed], dtype=torch.float32),
            "veh_accel": torch.tensor([accel], dtype=torch.float32),
            "veh_speed_valid": torch.tensor([valid]),
            "veh_future": torch.zeros(1, f, 3),
            "veh_future_valid": torch.zeros(1, f, dtype=torch.bool),
            "veh_command": torch.from_numpy(one_hot([cmd])),
            "veh_route": torch.as_tensor(route_in_frame(route, p0)[None], dtype=torch.float32),
            "veh_route_on_lane": torch.tensor([bool(on_lane)]),
        }


def _control_from_plan(plan: np.ndarray, speed: float) -> tuple[float, float]:
    """(a, δ) that start the plan: the acceleration to its first step's mean speed and the
    steering of its first step's curvature (kinematic bicycle, wheelbase 2.7 m)."""
    d = float(np.hypot(*plan[0, :2]))
    v1 = 2.0 * d / KEY_DT - speed  # constant acceleration over the first step
    a = (v1 - speed) / KEY_DT
    kappa = 2.0 * float(plan[0, 1]) / max(d * d, 1e-6)
    return float(a), float(math.atan(2.7 * kappa))


def frame_from_recording(root, split: str, scenario: str, ego: int, ts: int) -> dict:
    """The frame of key timestamp ``ts`` of a recorded scene on disk (V2XPnP-Seq layout): every
    agent's LiDAR and pose at ``ts`` (those that have that frame), the map, the command from the
    ego's recorded path (``riskmm.data.route``, as the samples carry it)."""
    from pathlib import Path

    from riskmm.data.frame_io import read_frame
    from riskmm.data.points_io import read_points
    from riskmm.data.route import command_from_path
    from riskmm.data.v2xpnp import discover
    from riskmm.data.vector_map import load_vector_map

    scen = next((s for s in discover(root, split) if s.name == scenario), None)
    if scen is None:
        raise ValueError(f"scenario: {scenario!r} not in {Path(root) / split}")
    agents = []
    for aid, ag in sorted(scen.agents.items()):
        if ts not in ag.yaml_paths:
            continue
        fr = read_frame(ag.yaml_paths[ts])
        agents.append(
            {
                "agent_id": aid,
                "points": read_points(ag.lidar_paths[ts]),
                "lidar_pose": np.asarray(fr.lidar_pose, np.float64),
                "timestamp_s": ts * 0.1,
            }
        )
    ego_agent = scen.agents[ego]
    keys = sorted(k for k in ego_agent.yaml_paths if k % 5 == 0 and k >= ts)
    path = np.array([_planar(read_frame(ego_agent.yaml_paths[k]).lidar_to_world) for k in keys])
    cmd = COMMANDS[command_from_path(path[:, :2], path[:, 2])]
    vmap = load_vector_map(scen.map_path) if scen.map_path is not None else VectorMap()
    return {"agents": agents, "ego_id": ego, "map": vmap, "command": cmd}


__all__ = ["Decision", "Driver", "frame_from_recording"]
