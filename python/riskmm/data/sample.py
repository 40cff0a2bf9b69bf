"""The training-sample builder: ``V2XSampleDataset``, one sample per (scenario, ego CAV, key frame).

DESIGN §2, §5, §6; issues 5 and 8. Batching the samples is ``riskmm.data.batching``.

A sample is everything the model needs at one key frame t of one ego CAV, in the ego LiDAR frame at
t (x forward, y left, z up; metres, radians, seconds). Shapes below are per sample; ``A`` agents,
``T_h = history`` frames per agent, ``F = future`` steps, ``N`` points, ``G`` GT objects, ``V``
planner vehicles, ``S`` map segments; ``[H, W]`` the BEV target grid, ``[H_m, W_m]`` the map grid.

Agents (ego at index 0, then the others within ``comm_range`` of the ego by ascending id; agent a's
history frame k is its frame at ``s_a − 5k`` raw steps, k = 0 its latest, ``s_a`` the time of the
message it sent, see Delay):
    ``agent_ids [A]`` int64, ``agent_is_cav [A]`` bool, ``agent_hist_valid [A, T_h]`` bool,
    ``agent_time_offset [A, T_h]`` float32 (age in s: ``(t − ts_k)·0.1``, delay included),
    ``agent_to_ego [A, 4, 4]`` float32: agent a's LiDAR frame at its latest time ``s_a`` → the ego
    LiDAR frame at t, with the pose noise (the ego's is the identity). It is the only transform a
    model needs: every cloud is already in its agent's latest frame, so the fused feature of agent
    a is warped to the ego with ``agent_to_ego[a]``.
    ``agent_pose [A, 3]`` float32: (x, y, yaw) of that frame in the ego frame (the planar part of
    ``agent_to_ego``, for position embeddings and range checks).
LiDAR (every history cloud of every agent, concatenated):
    ``points [N, 4]`` float32 (x, y, z, intensity), each cloud in its agent's LiDAR frame at its
    latest time ``s_a`` (the agent aligns its own history with its own odometry, so temporal fusion
    sees aligned frames); ``point_cloud [N]`` int64, the cloud of each point, ``c = a·T_h + k``,
    non-decreasing. Only points inside the voxel grid of ``pc_range`` (``voxel_size``; with a
    margin of 0.1 % of a voxel, so every point the voxeliser keeps is here) and finite are kept;
    the model voxelises them (``riskmm.ops.voxelize_dynamic``). A missing history frame is an
    empty cloud (``agent_hist_valid`` False).
Targets (GT at a time ts = the union, by track id, of the annotations at ts of the sample's agents
— the ego and the other agents above, i.e. in range and not dropped by the delay; an agent's labels
are taken at ts, not at its delayed frame; the ego's own box removed; the ego's labels win a tie):
    ``gt_boxes [G, 7]`` float32 (x, y, z, l, w, h, yaw) at t with centres in the evaluation range,
    ``gt_classes [G]`` int64 (index into ``CLASS_NAMES``), ``gt_ids [G]`` int64 (track ids),
    ``gt_future [G, F, 2]`` and ``gt_future_yaw [G, F]`` float32 at t + 5k (k = 1..F, ego frame
    at t), ``gt_future_valid [G, F]`` bool;
    ``occupancy [F+1, H, W]`` float32 in {0, 1} and ``flow [F, H, W, 2]`` float32
    (``raster.occupancy_flow``: flow in cells, (Δrow, Δcol)) over every object of
    ``occupancy_classes`` present at any step.
Planner (the ego at index 0, then every GT vehicle / truck of ``gt_ids``, in that order):
    ``veh_ids [V]`` int64 (the ego's is its agent id), ``veh_is_ego [V]`` bool,
    ``veh_pose [V, 3]`` float32 (x, y, yaw at t, ego frame), ``veh_size [V, 2]`` (length, width),
    ``veh_speed [V]`` (m/s along its heading at t: the second-order backward difference of its
    positions at the two previous key frames and t, ``(3 p_t − 4 p_{t−1} + p_{t−2}) / (2·0.5 s)``,
    exact under constant acceleration; the first-order one from the previous key frame when the
    one before is missing, else the displacement to the next key frame; key frames only, so a
    scene stored with raw 10 Hz frames gives the same inputs; ``veh_speed_valid [V]`` bool),
    ``veh_accel [V]`` (m/s² along its heading, ``(p_t − 2 p_{t−1} + p_{t−2}) / (0.5 s)²``; 0
    without the two previous key frames),
    ``veh_future [V, F, 3]`` (x, y, yaw in the vehicle's own frame at t: x forward along its
    heading),
    ``veh_future_valid [V, F]`` bool; ``veh_command [V, 3]`` float32 one-hot (left, straight,
    right) from the heading change over the next 40 m of the vehicle's whole remaining recorded
    path (``riskmm.data.route``: where it goes, never when), ``veh_route [V, P, 3]`` float32 the
    lane-graph route that command selects (x, y, yaw every 1 m from its projection onto its lane,
    own frame at t; P = 81) and ``veh_route_on_lane [V]`` bool (False: no lane matched, the route
    is the straight line ahead).
Map (``riskmm.data.raster``): ``map_polylines [S, N_w, 8]`` float32 (ego frame),
    ``map_polyline_mask [S, N_w]`` bool, ``map_cell_index [H_m, W_m, N_m]`` int64 into
    ``map_polylines`` (``-1`` none).
Meta: ``index``, ``scenario``, ``split``, ``ego_id``, ``timestamp`` (plain Python values).

Noise (paper's robustness study, as OpenCOOD's pose noise): every non-ego agent's shared pose
``[x, y, z, roll, yaw, pitch]`` gets ``x, y += N(0, σ_pos)`` (m) and ``yaw += N(0, σ_yaw)`` (deg) at
its latest frame (one localisation error per message; its history clouds are aligned with its own,
exact odometry). Draws come from ``numpy.random.default_rng([seed, index])``: the same sample always
gets the same noise, whichever worker builds it.

Delay: a non-ego agent's message is the one it sent ``delay_ms`` ago: ``d = floor(delay_ms / 100 +
0.5)`` raw 10 Hz steps, and its latest frame is ``s_a`` = its latest timestamp ``≤ t − d`` (so on
data stored only at 2 Hz any delay of 50 .. 500 ms selects the previous key frame, i.e. rounds up to
what was really sent), provided ``s_a > t − d − 5``; otherwise the agent is left out. Its history,
pose and range check all use ``s_a``; the ego always uses t.

Building a sample is a short sequence of stages, each returning a small dataclass (see
``V2XSampleDataset.__getitem__``): agents (delay, range, noisy poses) → LiDAR → ground truth →
occupancy / flow → planner (``riskmm.data.planner_vehicles``) → map. Everything is numpy except
the LiDAR stage's move, crop and concatenation, one Rust call (``riskmm.data._points``).

Workers: samples are identical for any ``num_workers``, forked or spawned.
:func:`~riskmm.data.batching.make_loader` uses persistent workers. Vector maps are cached per
process (``riskmm.data.scene_cache``).

``skip_bad``: the frame YAMLs a sample needs from the agents (key frames, delayed frames and their
history) are read when the dataset is built (bad ones raise, or are
skipped and counted in one warning); other raw 10 Hz frames (neighbours for the other vehicles'
speeds) when first needed (raise, or are skipped with a warning); a bad LiDAR file raises when its
sample is built, or with ``skip_bad`` that history frame is marked invalid (empty cloud) and a
warning names it.
"""

from __future__ import annotations

import math
import os
import warnings
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
import torch
from torch.utils.data import Dataset

from riskmm.config import SampleConfig
from riskmm.data._points import move_and_crop
from riskmm.data.batching import collate, make_loader
from riskmm.data.frame_io import Frame, Object, read_frame
from riskmm.data.index import AgentIndex, cache_enabled, index_scenarios
from riskmm.data.planner_vehicles import planner_stage
from riskmm.data.points_io import read_points
from riskmm.data.raster import (
    MapSegments,
    map_cell_features,
    map_segments,
    occupancy_flow,
)
from riskmm.data.scene_cache import load_scene_map
from riskmm.data.transforms import (
    boxes_to_frame,
    invert,
    x_to_world,
    yaw_of,
)
from riskmm.data.v2xpnp import (
    CLASS_NAMES,
    KEY_FRAME_STEP,
    RAW_DT,
    Scenario,
    discover,
    warn_skipped,
)
from riskmm.data.vector_map import DataError
from riskmm.frames import box7_to_5

_EYE4 = np.eye(4)


def _noisy_pose(frame: Frame, rng: np.random.Generator, cfg: SampleConfig) -> np.ndarray:
    pose = np.asarray(frame.lidar_pose, dtype=np.float64).copy()
    if cfg.pos_noise_std > 0 or cfg.heading_noise_std > 0:
        n = rng.normal(size=3)
        pose[0] += cfg.pos_noise_std * n[0]
        pose[1] += cfg.pos_noise_std * n[1]
        pose[4] += cfg.heading_noise_std * n[2]
    return x_to_world(pose)


def _sent_timestamp(frames: Mapping[int, Frame], t: int, delay_steps: int) -> int | None:
    """The latest frame of an agent's message at t (module docstring, Delay): its latest timestamp
    ``s ≤ t − d`` with ``s > t − d − 5``, or None (the agent is left out)."""
    latest = t - delay_steps
    return next((s for s in range(latest, latest - KEY_FRAME_STEP, -1) if s in frames), None)


def crop_box(cfg: SampleConfig) -> tuple[np.ndarray, np.ndarray]:
    """``(lo, hi)`` float32 (x, y, z): the voxel grid of ``cfg.pc_range`` / ``voxel_size`` with a
    margin of 0.1 % of a voxel, the box a sample's points are cropped to (module docstring)."""
    pc = np.asarray(cfg.pc_range, np.float64)
    vs = np.asarray(cfg.voxel_size, np.float64)
    cells = np.round((pc[3:] - pc[:3]) / vs)
    lo = (pc[:3] - 1e-3 * vs).astype(np.float32)
    hi = (pc[:3] + cells * vs + 1e-3 * vs).astype(np.float32)
    return lo, hi


class _AgentFrames(Mapping):
    """One agent's frames by timestamp, parsed on demand and cached (per process).

    Iteration and ``in`` see every timestamp with a YAML on disk that has not turned out bad;
    ``[ts]`` / ``.get(ts)`` parse it on first use. A bad YAML raises :class:`DataError`, or with
    ``skip_bad`` is dropped (as if absent) and reported (in ``bad``, or in a warning). With the
    agent's ``parsed`` index (``riskmm.data.index``) nothing is parsed: ``load`` only checks for
    the file's recorded error, and a frame is rebuilt from the index on first use."""

    def __init__(
        self, paths: dict[int, os.PathLike], skip_bad: bool, parsed: AgentIndex | None = None
    ):
        self._paths = dict(sorted(paths.items()))
        self._cache: dict[int, Frame] = {}
        self._skip_bad = skip_bad
        self._parsed = parsed

    def load(self, ts: int, bad: list[str] | None = None) -> None:
        if ts in self._cache or ts not in self._paths:
            return
        try:
            if self._parsed is None:
                self._cache[ts] = read_frame(self._paths[ts])
            elif (err := self._parsed.error(ts, self._paths[ts])) is not None:
                raise DataError(err)
        except DataError as e:
            if not self._skip_bad:
                raise
            del self._paths[ts]
            if bad is not None:
                bad.append(str(e))
            else:
                warnings.warn(f"skipped bad frame file: {e}", UserWarning, stacklevel=4)

    def __getitem__(self, ts: int) -> Frame:
        if ts not in self._cache:
            self.load(ts)
            if ts not in self._paths:
                raise KeyError(ts)
            if ts not in self._cache:  # a good file, from the index
                self._cache[ts] = self._parsed.frame(ts)
        return self._cache[ts]

    def __contains__(self, ts: object) -> bool:
        return ts in self._paths

    def __iter__(self):
        return iter(self._paths)

    def __len__(self) -> int:
        return len(self._paths)


@dataclass
class _Scene:
    scenario: Scenario
    frames: dict[int, _AgentFrames]  # (or plain dicts of frames)
    unions: dict[tuple, dict[int, Object]] = field(default_factory=dict)
    # track id -> (key timestamps [K], world x, y, yaw [K, 3]) over every agent's labels, and each
    # CAV's own LiDAR path under its agent id (``planner_vehicles.scene_tracks``; built on first
    # use)
    tracks: dict[int, tuple[np.ndarray, np.ndarray]] | None = None


class V2XSampleDataset(Dataset):
    """Samples (module docstring) of the V2XPnP-Seq layout under ``root``.

    Args:
        root: dataset root (``<root>/<split>/<scenario>/<agent>/...``).
        split: ``"train"``, ``"validate"`` or ``"test"`` (or several).
        config: :class:`SampleConfig`.
        index_cache: use the frame index (``riskmm.data.index``: every frame YAML parsed once,
            cached beside the data, reused by every later dataset, rank and setting); False
            parses the YAMLs this dataset needs instead; None (default): on unless
            ``$RISKMM_INDEX_CACHE`` is ``0`` / ``false`` / ``off`` / ``no``.
        progress: a progress bar while the index is first built (None, default: when 20 or more
            scenarios need parsing; False: never).
    """

    def __init__(
        self,
        root: str | os.PathLike,
        split: str | Sequence[str] = "train",
        config: SampleConfig | None = None,
        *,
        index_cache: bool | None = None,
        progress: bool | None = None,
    ):
        self.cfg = config or SampleConfig()
        self.root = os.fspath(root)
        cfg = self.cfg
        bad: list[str] = []
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            scenarios = discover(root, split, skip_bad=cfg.skip_bad)
        for w in caught:  # re-issue discovery's warning from here, merged with ours below
            bad.append(str(w.message))
        self.scenes: list[_Scene] = []
        self.index: list[tuple[int, int, int]] = []  # (scene, ego id, t)
        # With the frame index (the default) no YAML is parsed here once its cache exists (the
        # first time, every YAML of the split is parsed, in parallel). Without it only the frames
        # the samples need are parsed here (key frames, each sample's delayed frames and their
        # history); any other raw 10 Hz frame is parsed when a sample first asks for it (see
        # ``_AgentFrames``).
        parsed = (
            index_scenarios(scenarios, progress=progress) if cache_enabled(index_cache) else None
        )
        for n_sc, sc in enumerate(scenarios):
            frames: dict[int, _AgentFrames] = {}
            for aid, agent in sc.agents.items():
                pa = None if parsed is None else parsed[n_sc][aid]
                af = _AgentFrames(agent.yaml_paths, cfg.skip_bad, pa)
                for ts in list(af):
                    if ts % KEY_FRAME_STEP == 0:
                        af.load(ts, bad)
                if len(af):
                    frames[aid] = af
            scene = _Scene(sc, frames)
            si = len(self.scenes)
            self.scenes.append(scene)
            cavs = sorted(a for a in frames if a > 0)
            egos = cavs[:1] if cfg.ego == "first_cav" else cavs
            for ego in egos:
                for t in list(frames[ego]):
                    if t % KEY_FRAME_STEP == 0 and self._usable(frames[ego], t):
                        self.index.append((si, ego, t))
                        self._preload(frames, ego, t, bad)
        warn_skipped(bad, "bad frame files")
        no_map = [sc.name for sc in scenarios if sc.map_path is None]
        if no_map:  # once per dataset: their samples get an empty map
            shown = ", ".join(no_map[:3]) + (" ..." if len(no_map) > 3 else "")
            warnings.warn(
                f"{len(no_map)} scenario(s) have no vector map, an empty map is used: {shown} "
                "(put <scenario>/map.pkl or <root>/maps/<scenario>.pkl)",
                UserWarning,
                stacklevel=2,
            )
        self._maps: dict[int, MapSegments] = {}  # scene -> its segments (this process)
        # The voxel grid the points are cropped to (module docstring, LiDAR).
        self._grid_lo, self._grid_hi = crop_box(cfg)

    def _preload(self, frames: dict[int, _AgentFrames], ego: int, t: int, bad: list[str]) -> None:
        """Parses the frames sample (ego, t) reads from the agents' files (bad ones are dropped
        now, so the delayed-frame choice in ``_agents`` is the one made here)."""
        step, d = KEY_FRAME_STEP, self.cfg.delay_steps

        def loaded(af: _AgentFrames) -> Callable[[int], bool]:
            def present(ts: int) -> bool:
                af.load(ts, bad)  # a bad file is dropped here, so ``in`` turns False
                return ts in af

            return present

        for aid, af in frames.items():
            if aid == ego:  # the ego reads its key frames (speed from key frames): loaded above
                continue
            # A candidate that turns out bad is dropped, and the next earlier one is tried.
            s = _sent_timestamp(af, t, d)
            while s is not None and not loaded(af)(s):
                s = _sent_timestamp(af, t, d)
            if s is not None:
                for k in range(1, self.cfg.history):
                    af.load(s - step * k, bad)

    def _usable(self, ego_frames: dict[int, Frame], t: int) -> bool:
        step = KEY_FRAME_STEP
        if self.cfg.require_full_history and any(
            t - step * k not in ego_frames for k in range(1, self.cfg.history)
        ):
            return False
        if self.cfg.require_full_future and any(
            t + step * k not in ego_frames for k in range(1, self.cfg.future + 1)
        ):
            return False
        return True

    def __len__(self) -> int:
        return len(self.index)

    # -- helpers -------------------------------------------------------------------------------

    def _union(self, scene: _Scene, ts: int, agents: tuple[int, ...]) -> dict[int, Object]:
        """The annotations at ``ts`` of ``agents`` by track id (an agent with a lower id wins a
        tie; the sample's ego is preferred by the caller through ``_gt_at``)."""
        key = (ts, agents)
        if key not in scene.unions:
            u: dict[int, Object] = {}
            for aid in sorted(agents):
                f = scene.frames[aid].get(ts) if aid in scene.frames else None
                if f is not None:
                    for tid, o in f.objects.items():
                        u.setdefault(tid, o)
            if len(scene.unions) > 4096:  # per process; bounded (it is only a cache)
                scene.unions.clear()
            scene.unions[key] = u
        return scene.unions[key]

    def _gt_at(self, scene: _Scene, ego: int, ts: int, agents: Sequence[int]) -> dict[int, Object]:
        """GT at ``ts``: the union of the labels at ``ts`` of the sample's agents (the ego and the
        in-range, not dropped agents), the ego's own labels preferred."""
        own = scene.frames[ego].get(ts)
        u = dict(self._union(scene, ts, tuple(sorted(agents))))
        if own is not None:
            u.update(own.objects)
        return u

    def _map(self, si: int) -> MapSegments:
        """The scene's map segments (world frame): from the process-wide cache; a bad map raises,
        or with ``skip_bad`` is replaced by an empty map with one warning per dataset."""
        if si not in self._maps:
            sc = self.scenes[si].scenario
            segs = None
            if sc.map_path is not None:
                try:
                    segs = load_scene_map(sc.map_path, self.cfg.map_waypoints, self.cfg.map_spacing)
                except DataError as e:
                    if not self.cfg.skip_bad:
                        raise
                    warnings.warn(f"skipped bad map (empty map used): {e}", stacklevel=3)
            if segs is None:
                segs = map_segments((), self.cfg.map_waypoints, self.cfg.map_spacing)
            self._maps[si] = segs
        return self._maps[si]

    def _points(self, path) -> np.ndarray | None:
        try:
            return read_points(path)
        except DataError as e:
            if not self.cfg.skip_bad:
                raise
            warnings.warn(f"skipped bad LiDAR frame: {e}", stacklevel=3)
            return None

    # -- the sample: one stage per concern, top to bottom -------------------------------------

    def __getitem__(self, index: int) -> dict:
        if not 0 <= index < len(self.index):
            raise IndexError(f"index: {index} out of range for {len(self.index)} samples")
        si, ego, t = self.index[index]
        scene = self.scenes[si]
        rng = np.random.default_rng([self.cfg.seed, index])  # the pose noise of this sample
        agents = self._agents(scene, ego, t, rng)
        lidar = self._lidar(scene, agents, t)
        gt = self._ground_truth(scene, agents, t)
        rasters = self._occupancy_flow(agents, gt)
        planner = planner_stage(self, scene, agents, gt, t)
        map_cells = self._map_cells(si, agents)
        meta = {
            "index": index,
            "scenario": scene.scenario.name,
            "split": scene.scenario.split,
            "ego_id": ego,
            "timestamp": t,
        }
        return _as_tensors(meta, agents, lidar, gt, rasters, planner, map_cells)

    def _agents(self, scene: _Scene, ego: int, t: int, rng: np.random.Generator) -> _Agents:
        """Stage 1: the message each agent sent (delay), those in range of the ego (nearest
        ``max_agents``), and each one's shared (noisy) pose in the ego frame."""
        cfg, frames = self.cfg, scene.frames
        sent = {ego: t}
        for aid in sorted(frames):
            if aid != ego:
                s = _sent_timestamp(frames[aid], t, cfg.delay_steps)
                if s is not None:
                    sent[aid] = s
        pos = {a: frames[a][s].lidar_to_world[:2, 3] for a, s in sent.items()}
        dist = {a: float(np.hypot(*(pos[a] - pos[ego]))) for a in pos}
        others = sorted(a for a in pos if a != ego and dist[a] <= cfg.comm_range)
        if cfg.max_agents is not None:
            others = sorted(sorted(others, key=lambda a: (dist[a], a))[: cfg.max_agents - 1])
        ids = [ego, *others]
        ego_to_world = frames[ego][t].lidar_to_world
        w2e = invert(ego_to_world)
        # One noise draw per non-ego agent, in agent order (the ego's pose is exact).
        to_ego = np.stack(
            [_EYE4 if a == ego else w2e @ _noisy_pose(frames[a][sent[a]], rng, cfg) for a in ids]
        )
        return _Agents(ids, [sent[a] for a in ids], to_ego, ego_to_world)

    def _lidar(self, scene: _Scene, agents: _Agents, t: int) -> _Lidar:
        """Stage 2: every history cloud, moved into its agent's latest frame with the agent's own
        odometry, cropped to the voxel grid, concatenated with its cloud index ``a·T_h + k``."""
        th, step = self.cfg.history, KEY_FRAME_STEP
        n_a = len(agents.ids)
        hist_valid = np.zeros((n_a, th), bool)
        age = np.zeros((n_a, th))
        clouds, moves, cloud_ids = [], [], []
        for ai, (aid, s) in enumerate(zip(agents.ids, agents.sent, strict=True)):
            af = scene.frames[aid]
            latest_inv = invert(af[s].lidar_to_world)
            for k in range(th):
                ts = s - step * k
                age[ai, k] = (t - ts) * RAW_DT
                f = af.get(ts)
                pts = (
                    None if f is None else self._points(scene.scenario.agents[aid].lidar_paths[ts])
                )
                if pts is None:
                    continue
                hist_to_latest = latest_inv @ f.lidar_to_world
                # The latest frame (and a standing infrastructure unit) needs no move.
                moved = np.abs(hist_to_latest - _EYE4).max() > 1e-9
                clouds.append(np.require(pts, np.float32, "C"))
                moves.append(hist_to_latest if moved else None)
                cloud_ids.append(ai * th + k)
                hist_valid[ai, k] = True
        # One Rust pass (riskmm.data._points): moved, cropped and concatenated straight into the
        # output, with the cloud of each point.
        points, point_cloud = move_and_crop(clouds, moves, cloud_ids, self._grid_lo, self._grid_hi)
        return _Lidar(points, point_cloud, hist_valid, age)

    def _crop(self, pts: np.ndarray) -> np.ndarray:
        """The points of ``pts [N, 4]`` that are finite and inside the voxel grid (module
        docstring, LiDAR), as ``_lidar`` keeps them."""
        return move_and_crop([pts], [None], [0], self._grid_lo, self._grid_hi)[0]

    def _ground_truth(self, scene: _Scene, agents: _Agents, t: int) -> _GroundTruth:
        """Stage 3: the GT union at t .. t + 5F, the ego's own box found and removed, the objects
        at t inside the evaluation range with their futures (ego frame at t)."""
        cfg, ego = self.cfg, agents.ids[0]
        times = [t + KEY_FRAME_STEP * k for k in range(cfg.future + 1)]
        steps = [self._gt_at(scene, ego, ts, agents.ids) for ts in times]
        ego_track, ego_obj = self._ego_track(steps[0], agents.ego_to_world)
        ego_size = (ego_obj.length, ego_obj.width) if ego_obj is not None else tuple(cfg.ego_size)
        tids = sorted(tid for tid in steps[0] if tid != ego_track)
        now, _ = _track_boxes(steps[:1], tids, agents.ego_to_world)
        x0, y0, x1, y1 = cfg.eval_range
        bx, by = now[:, 0, 0], now[:, 0, 1]
        inside = (bx >= x0) & (bx <= x1) & (by >= y0) & (by <= y1)
        ids = [tid for tid, ok in zip(tids, inside, strict=True) if ok]
        fut, fut_valid = _track_boxes(steps[1:], ids, agents.ego_to_world)
        return _GroundTruth(
            times=times,
            steps=steps,
            ego_track=ego_track,
            ego_size=ego_size,
            ids=ids,
            boxes=now[inside, 0],
            classes=[CLASS_NAMES.index(steps[0][i].category) for i in ids],
            future=fut[..., :2],
            future_yaw=fut[..., 6],
            future_valid=fut_valid,
        )

    def _occupancy_flow(self, agents: _Agents, gt: _GroundTruth) -> _Rasters:
        """Stage 4: occupancy and flow over every object of ``occupancy_classes`` at any step (the
        ego excluded)."""
        classes = self.cfg.occupancy_classes
        ids = sorted(
            {
                tid
                for objs in gt.steps
                for tid, o in objs.items()
                if tid != gt.ego_track and o.category in classes
            }
        )
        boxes, valid = _track_boxes(gt.steps, ids, agents.ego_to_world)
        occupancy, flow = occupancy_flow(box7_to_5(boxes), valid, self.cfg.bev_grid())
        return _Rasters(occupancy, flow)

    def _map_cells(self, si: int, agents: _Agents) -> _MapCells:
        """Stage 6: the map segments near the ego, in its frame, and the nearest ones per cell."""
        cfg = self.cfg
        polylines, mask, cell_index = map_cell_features(
            self._map(si),
            invert(agents.ego_to_world),
            cfg.map_grid(),
            cfg.map_polylines,
            cfg.map_max_distance,
        )
        return _MapCells(polylines, mask, cell_index)

    def _ego_track(self, gt: dict[int, Object], ego_T: np.ndarray):
        """The annotation of the ego itself: nearest to the ego LiDAR (xy) within the radius."""
        e = ego_T[:2, 3]
        best, best_d = None, self.cfg.ego_match_radius
        for tid in sorted(gt):
            o = gt[tid]
            d = math.hypot(o.x - e[0], o.y - e[1])
            if d <= best_d:
                best, best_d = tid, d
        return best, (gt[best] if best is not None else None)


# ---------------------------------------------------------------------------------------------
# The stages' results


@dataclass
class _Agents:
    """Stage 1. ``ids [A]`` (ego first), ``sent [A]`` the latest timestamp of each agent's
    message, ``to_ego [A, 4, 4]`` float64 (latest frame → ego at t, noisy; the ego's identity),
    ``ego_to_world [4, 4]`` the exact ego LiDAR pose at t."""

    ids: list[int]
    sent: list[int]
    to_ego: np.ndarray
    ego_to_world: np.ndarray


@dataclass
class _Lidar:
    """Stage 2. ``points [N, 4]`` float32, ``point_cloud [N]`` int64, ``hist_valid [A, T_h]``,
    ``time_offset [A, T_h]`` (s)."""

    points: np.ndarray
    point_cloud: np.ndarray
    hist_valid: np.ndarray
    time_offset: np.ndarray


@dataclass
class _GroundTruth:
    """Stage 3. ``steps[k]``: the GT union (world frame, by track id) at ``times[k] = t + 5k``,
    k = 0..F, the ego's own annotation (``ego_track``) included; the G objects at t in the
    evaluation range: ``ids``, ``boxes [G, 7]``, ``classes``, ``future [G, F, 2]``,
    ``future_yaw [G, F]``, ``future_valid [G, F]`` (ego frame at t)."""

    times: list[int]
    steps: list[dict[int, Object]]
    ego_track: int | None
    ego_size: tuple[float, float]
    ids: list[int]
    boxes: np.ndarray
    classes: list[int]
    future: np.ndarray
    future_yaw: np.ndarray
    future_valid: np.ndarray


@dataclass
class _Rasters:
    """Stage 4. ``occupancy [F+1, H, W]``, ``flow [F, H, W, 2]`` float32."""

    occupancy: np.ndarray
    flow: np.ndarray


@dataclass
class _MapCells:
    """Stage 6. ``polylines [S, N_w, 8]``, ``mask [S, N_w]``, ``cell_index [H_m, W_m, N_m]``."""

    polylines: np.ndarray
    mask: np.ndarray
    cell_index: np.ndarray


def _track_boxes(
    steps: Sequence[Mapping[int, Object]], tids: Sequence[int], frame_to_world: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Boxes ``[n, K, 7]`` (zeros where absent) and presence ``[n, K]`` of the tracks ``tids``
    over the K steps, in the frame (one ``boxes_to_frame`` for all)."""
    n, k_steps = len(tids), len(steps)
    rows, js, ks = [], [], []
    for k, objs in enumerate(steps):
        for j, tid in enumerate(tids):
            o = objs.get(tid)
            if o is not None:
                rows.append((o.x, o.y, o.z, o.length, o.width, o.height, o.yaw))
                js.append(j)
                ks.append(k)
    boxes = np.zeros((n, k_steps, 7))
    valid = np.zeros((n, k_steps), bool)
    if rows:
        boxes[js, ks] = boxes_to_frame(np.array(rows, np.float64), frame_to_world)
        valid[js, ks] = True
    return boxes, valid


def _as_tensors(meta, agents, lidar, gt, rasters, planner, map_cells) -> dict:
    """The sample dict (module docstring) from the stages' results."""
    f32 = lambda a: torch.as_tensor(np.asarray(a), dtype=torch.float32)  # noqa: E731
    i64 = lambda a: torch.as_tensor(np.asarray(a), dtype=torch.int64)  # noqa: E731
    b = lambda a: torch.as_tensor(np.asarray(a), dtype=torch.bool)  # noqa: E731
    to_ego = agents.to_ego
    pose = np.stack([to_ego[:, 0, 3], to_ego[:, 1, 3], yaw_of(to_ego)], -1)
    return {
        **meta,
        "agent_ids": i64(agents.ids),
        "agent_is_cav": b([a > 0 for a in agents.ids]),
        "agent_hist_valid": b(lidar.hist_valid),
        "agent_time_offset": f32(lidar.time_offset),
        "agent_to_ego": f32(to_ego),
        "agent_pose": f32(pose),
        "points": torch.from_numpy(lidar.points),
        "point_cloud": torch.from_numpy(lidar.point_cloud),
        "gt_boxes": f32(gt.boxes.reshape(-1, 7)),
        "gt_classes": i64(gt.classes),
        "gt_ids": i64(gt.ids),
        "gt_future": f32(gt.future),
        "gt_future_yaw": f32(gt.future_yaw),
        "gt_future_valid": b(gt.future_valid),
        "occupancy": torch.from_numpy(rasters.occupancy),
        "flow": torch.from_numpy(rasters.flow),
        "veh_ids": i64(planner.ids),
        "veh_is_ego": b([i == 0 for i in range(len(planner.ids))]),
        "veh_pose": f32(planner.pose),
        "veh_size": f32(planner.size),
        "veh_speed": f32(planner.speed),
        "veh_accel": f32(planner.accel),
        "veh_speed_valid": b(planner.speed_valid),
        "veh_future": f32(planner.future),
        "veh_future_valid": b(planner.future_valid),
        "veh_command": f32(planner.command),
        "veh_route": f32(planner.route),
        "veh_route_on_lane": b(planner.route_on_lane),
        "map_polylines": torch.from_numpy(map_cells.polylines),
        "map_polyline_mask": torch.from_numpy(map_cells.mask),
        "map_cell_index": torch.from_numpy(map_cells.cell_index),
    }


__all__ = [
    "SampleConfig",
    "V2XSampleDataset",
    "collate",
    "crop_box",
    "load_scene_map",
    "make_loader",
]
