"""One synthetic V2X scene: a road network, its traffic, two CAVs and two infrastructure LiDARs,
ray-cast and written in the V2XPnP-Seq layout (DESIGN §5).

Per scene, under ``<root>/<split>/<scenario>/``::

    map.pkl                       the vector map (``save_vector_map``; where the reader looks first)
    <agent_id>/<ts:06d>.yaml      lidar_pose + vehicles, one per key frame
    <agent_id>/<ts:06d>.pcd       binary PCD, fields x y z intensity (float32), sensor frame

Agents: CAVs ``1`` and ``2`` are two cars of the traffic (their track id equals their agent id in
every YAML, so the ego's box can be told apart); infrastructure units ``-1`` and ``-2`` stand on
opposite corners of the junction. Timestamps are raw 10 Hz frame numbers; only key frames
(``ts % 5 == 0``, 2 Hz) are written: ``000000, 000005, ...`` (every raw frame with
``SynthConfig.raw_frames``). A scene folder's last file is the marker ``.riskmm_synth``.

CAVs: the traffic is a pure function of its seed, so a copy is first simulated through the
recording window and the CAVs are two cars that drive at least ``MIN_TRAVEL`` m in it (preferring
ones that enter the junction and brake), not ones standing in a queue.

Labels: each agent's YAML lists every labelled object (moving and parked vehicles, pedestrians)
whose centre is within ``label_range`` metres (horizontal) of the agent's LiDAR, whether or not
it is visible, except the agent's own vehicle (OPV2V / OpenCOOD convention). Buildings and the
roundabout island are occluders in the ray cast but are not labelled. Object ``location`` is the
box's ground point (z = 0) and ``center`` = [0, 0, half height] (OpenCOOD adds it to location);
``angle`` = [roll, yaw, pitch] degrees; ``extent`` = half sizes.
"""

from __future__ import annotations

import copy
import math
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import yaml

from riskmm.data.synth.roads import build_network
from riskmm.data.synth.traffic import DT, LabelledObject, Traffic, TrafficConfig
from riskmm.data.transforms import x_to_world
from riskmm.data.vector_map import save_vector_map
from riskmm.ops.lidar import raycast_lidar, uniform_beams

KEY_STEP = 5  # raw frames per key frame
MARKER = ".riskmm_synth"  # written last in each scene folder (what --overwrite may remove)
_Dumper = getattr(yaml, "CSafeDumper", yaml.SafeDumper)


@dataclass
class SensorConfig:
    """A spinning LiDAR: ``beams`` elevations evenly from ``fov_deg[0]`` to ``fov_deg[1]``."""

    beams: int = 32
    fov_deg: tuple[float, float] = (-25.0, 3.0)
    azimuths: int = 1024
    max_range: float = 100.0
    range_noise: float = 0.02  # m


@dataclass
class SynthConfig:
    """Settings of :func:`riskmm.data.synth.generate_dataset`.

    Attributes:
        duration_s: recorded length of a scene (s); key frames every 0.5 s.
        warmup_s: simulated before recording so queues and interactions have formed.
        kinds: network kinds, cycled over the scenes.
        split: (train, validate, test) fractions of the scenes.
        cav_lidar / infra_lidar: the two sensor models (an infrastructure unit looks further down).
        infra_height: (min, max) mounting height of an infrastructure LiDAR (m).
        label_range: objects within this horizontal distance of an agent are in its YAML (m).
        traffic: traffic density and composition.
        raw_frames: also write the raw 10 Hz frames between key frames (timestamps stepping by
            1, as the real data), e.g. for the delay sweep (0 - 500 ms in 100 ms steps).
        raw_splits: the splits whose scenes get their raw frames too (as ``raw_frames``), e.g.
            ``("test",)``: a real delay axis for evaluation without the cost for training.
    """

    duration_s: float = 15.0
    warmup_s: float = 10.0
    kinds: tuple[str, ...] = ("crossroad", "t_junction", "roundabout")
    split: tuple[float, float, float] = (0.7, 0.15, 0.15)
    cav_lidar: SensorConfig = field(default_factory=SensorConfig)
    infra_lidar: SensorConfig = field(
        default_factory=lambda: SensorConfig(beams=32, fov_deg=(-40.0, 5.0))
    )
    infra_height: tuple[float, float] = (4.5, 6.0)
    label_range: float = 100.0
    traffic: TrafficConfig = field(default_factory=TrafficConfig)
    raw_frames: bool = False
    raw_splits: tuple[str, ...] = ()

    def __post_init__(self):
        bad = [s for s in self.raw_splits if s not in ("train", "validate", "test")]
        if bad:
            raise ValueError(f"raw_splits: unknown split {bad[0]!r} (train, validate, test)")


@dataclass
class AgentSensor:
    agent_id: int
    sensor: SensorConfig
    track_id: int | None  # the CAV's own track id (None for infrastructure)
    pose: list[float] | None = None  # lidar_pose, degrees


def _r(v: float, nd: int = 6) -> float:
    out = round(float(v), nd)
    return 0.0 if out == 0.0 else out  # no "-0.0" in the files


def _deg(yaw: float) -> float:
    return math.degrees(math.remainder(yaw, 2 * math.pi))


MIN_TRAVEL = 20.0  # m a CAV should drive during the recording window


@dataclass
class _Track:
    """What a vehicle does during the recording window (from a simulated copy of the traffic)."""

    travel: float = 0.0  # m driven
    braked: bool = False  # decelerated harder than 1 m/s² (queue, yield, pedestrian, turn)
    crossed: bool = False  # its front crossed the stop / yield line into the junction
    present: bool = True  # still in the scene at the end


def _preview(traffic: Traffic, n_steps: int) -> dict[int, _Track]:
    """Simulates a copy of ``traffic`` through the recording window (the simulation is a pure
    function of its state, so this is what the recorded scene will do, up to the CAVs' slow-down
    at the end of their route) and summarises each vehicle present now."""
    sim = copy.deepcopy(traffic, memo={id(traffic.net): traffic.net})
    tracks = {v.track_id: _Track() for v in sim.vehicles}
    start = {v.track_id: (v.s, v.v, v.entered) for v in sim.vehicles}
    for _ in range(n_steps):
        before = {v.track_id: v.v for v in sim.vehicles}
        sim.step()
        for v in sim.vehicles:
            tr = tracks.get(v.track_id)
            if tr is not None and (before.get(v.track_id, v.v) - v.v) / DT > 1.0:
                tr.braked = True
    now = {v.track_id: v for v in sim.vehicles}
    for tid, tr in tracks.items():
        s0, _, entered0 = start[tid]
        v = now.get(tid)
        if v is None:  # left the scene at the end of its route
            tr.present = False
            tr.travel = float("inf")
            tr.crossed = entered0 is None
            continue
        tr.travel = v.s - s0
        tr.crossed = entered0 is None and v.entered is not None
    return tracks


def _choose_cavs(traffic: Traffic, rng: np.random.Generator, n_steps: int) -> list[int]:
    """Indices of two vehicles to become CAVs.

    From a simulated copy of the recording window (:func:`_preview`): cars that stay in the scene
    and drive at least ``MIN_TRAVEL`` metres, preferring ones that enter the junction and brake
    on the way (they interact and see the junction), then ones that drive the furthest; two
    different approaches when possible, so that each sees the junction and the other CAV."""
    net = traffic.net
    tracks = _preview(traffic, n_steps)
    scored = []
    for i, v in enumerate(traffic.vehicles):
        tr = tracks[v.track_id]
        r = net.routes[v.route]
        # A CAV stays at the end of its route (it is never removed), so it needs road ahead.
        if not tr.present or r.length - (v.s + v.length / 2) < 40.0:
            continue
        moves = tr.travel >= MIN_TRAVEL
        rank = 0 if moves and tr.crossed and tr.braked else (1 if moves and tr.crossed else 2)
        if not moves:
            rank = 3
        if v.obj_type != "Car":
            rank += 4
        scored.append((rank, -round(tr.travel, 3), float(rng.uniform()), i))
    scored.sort()
    chosen: list[int] = []
    for rank, *_, i in scored:
        arm = net.routes[traffic.vehicles[i].route].arm_in
        if rank < 3 and any(net.routes[traffic.vehicles[j].route].arm_in == arm for j in chosen):
            continue  # a second CAV from another approach if there is one
        chosen.append(i)
        if len(chosen) == 2:
            return chosen
    for *_, i in scored:  # fall back to whatever is left
        if i not in chosen:
            chosen.append(i)
        if len(chosen) == 2:
            return chosen
    raise RuntimeError("scene has fewer than two vehicles to carry the CAV sensors")


def _yaml_frame(pose: list[float], objects: list[LabelledObject]) -> str:
    vehicles = {}
    for o in objects:
        vehicles[int(o.track_id)] = {
            "angle": [0.0, _r(_deg(o.yaw)), 0.0],
            "center": [0.0, 0.0, _r(o.height / 2)],
            "extent": [_r(o.length / 2), _r(o.width / 2), _r(o.height / 2)],
            "location": [_r(o.x), _r(o.y), 0.0],
            "obj_type": o.obj_type,
        }
    data = {"lidar_pose": [_r(v) for v in pose], "vehicles": vehicles}
    return yaml.dump(data, Dumper=_Dumper, sort_keys=False, default_flow_style=None, width=120)


def _write_pcd(path: Path, points: np.ndarray) -> None:
    from pypcd4 import Encoding, PointCloud

    pc = PointCloud.from_xyzi_points(np.ascontiguousarray(points, dtype=np.float32))
    pc.save(os.fspath(path), encoding=Encoding.BINARY)


def _noise_seed(seed: int, index: int, agent: int, ts: int) -> int:
    return (seed * 1_000_003 + index * 7_919 + (agent + 8) * 104_729 + ts * 31) % (2**63)


@dataclass
class SimulatedScene:
    """A scene's simulation before any ray casting: the network, the four agents (CAV poses are
    filled per frame), the buildings and ``frames``: ``(ts, objects)`` per written timestamp."""

    net: object
    agents: list[AgentSensor]
    buildings: np.ndarray
    building_reflectivity: np.ndarray
    frames: list[tuple[int, list[LabelledObject]]]


@dataclass
class SceneSetup:
    """A scene at the start of its recording window: the network, its traffic after the warm-up
    with the two CAVs chosen and marked (track ids 1 and 2), the four agents' sensors, the
    occluders, and the window's length in 10 Hz steps. What :func:`simulate_scene` records and
    the closed-loop world (``riskmm.drive``) drives, from the same rules."""

    net: object
    traffic: Traffic
    agents: list[AgentSensor]
    buildings: np.ndarray
    building_reflectivity: np.ndarray
    n_steps: int


def setup_scene(kind: str, seed: int, index: int, cfg: SynthConfig) -> SceneSetup:
    """Builds the network, simulates the warm-up and picks the CAVs; deterministic in ``(seed,
    index, kind, cfg)``."""
    rng = np.random.default_rng([seed, index])
    net = build_network(kind, rng)
    traffic = Traffic(net, rng, cfg.traffic)
    for _ in range(int(round(cfg.warmup_s / DT))):
        traffic.step()
    agents = [AgentSensor(1, cfg.cav_lidar, 1), AgentSensor(2, cfg.cav_lidar, 2)]
    for agent_id, (x, y, yaw) in zip((-1, -2), net.infra_sites, strict=True):
        height = float(rng.uniform(*cfg.infra_height))
        pitch = float(rng.uniform(-4.0, 0.0))  # tilted slightly down (OpenCOOD pitch sign)
        pose = [x, y, height, 0.0, _deg(yaw), pitch]
        agents.append(AgentSensor(agent_id, cfg.infra_lidar, None, pose))
    buildings = np.array(net.buildings, dtype=np.float32).reshape(-1, 7)
    b_refl = np.asarray(rng.uniform(0.2, 0.7, len(buildings)), dtype=np.float32)
    n_steps = int(round(cfg.duration_s / DT))
    # Every draw from ``rng`` the recording needs is made above, so the preview copy (which
    # carries the generator's state) replays exactly the traffic recorded below; the choice
    # itself draws from its own generator.
    cav_idx = _choose_cavs(traffic, np.random.default_rng([seed, index, 1]), n_steps)
    for agent_id, i in zip((1, 2), cav_idx, strict=True):
        traffic.vehicles[i].track_id = agent_id
        traffic.vehicles[i].is_cav = True
    return SceneSetup(net, traffic, agents, buildings, b_refl, n_steps)


def simulate_scene(kind: str, seed: int, index: int, cfg: SynthConfig) -> SimulatedScene:
    """Builds the network, simulates the traffic (warm-up, then the recording window) and picks
    the CAVs; deterministic in ``(seed, index, kind, cfg)``. ``frames`` holds the key frames
    (``ts % 5 == 0``), or every raw 10 Hz frame with ``cfg.raw_frames``."""
    st = setup_scene(kind, seed, index, cfg)
    frames = []
    for ts in range(st.n_steps + 1):
        if cfg.raw_frames or ts % KEY_STEP == 0:
            frames.append((ts, st.traffic.objects()))
        if ts < st.n_steps:
            st.traffic.step()
    return SimulatedScene(st.net, st.agents, st.buildings, st.building_reflectivity, frames)


def agent_pose(agent: AgentSensor, by_id: dict[int, LabelledObject]) -> list[float]:
    """The LiDAR pose (``lidar_pose``: x, y, z, roll, yaw, pitch; degrees) of ``agent`` among the
    objects of a frame: a CAV's sits 0.3 m above its box, an infrastructure unit's is fixed."""
    if agent.track_id is None:
        return list(agent.pose)
    o = by_id[agent.track_id]
    return [o.x, o.y, o.height + 0.3, 0.0, _deg(o.yaw), 0.0]


def cast_agent(
    agent: AgentSensor,
    pose: list[float],
    objects: list[LabelledObject],
    buildings: np.ndarray,
    building_reflectivity: np.ndarray,
    beams: torch.Tensor,
    seed: int,
) -> np.ndarray:
    """One agent's LiDAR sweep ``[N, 4]`` float32 (sensor frame) from ``pose`` against every
    object but its own vehicle and the occluders; ``seed`` the range noise's."""
    others = [o for o in objects if o.track_id != agent.track_id]
    boxes = np.concatenate(
        [np.array([o.box() for o in others], dtype=np.float32).reshape(-1, 7), buildings]
    )
    refl = np.concatenate(
        [np.array([o.reflectivity for o in others], dtype=np.float32), building_reflectivity]
    )
    points = raycast_lidar(
        torch.from_numpy(x_to_world(pose)),
        beams,
        agent.sensor.azimuths,
        agent.sensor.max_range,
        torch.from_numpy(boxes),
        ground_z=0.0,
        reflectivity=torch.from_numpy(refl),
        ground_reflectivity=0.25,
        range_noise=agent.sensor.range_noise,
        min_range=1.0,
        seed=seed,
    )
    return points.numpy()


def generate_scene(
    root: str | os.PathLike,
    split: str,
    name: str,
    kind: str,
    seed: int,
    index: int,
    cfg: SynthConfig,
) -> Path:
    """Simulates, ray-casts and writes one scene; returns its folder. Deterministic in
    ``(seed, index, kind, cfg)``."""
    sim = simulate_scene(kind, seed, index, cfg)
    agents = sim.agents
    beams = {id(s): uniform_beams(s.beams, *s.fov_deg) for s in (cfg.cav_lidar, cfg.infra_lidar)}
    buildings, b_refl = sim.buildings, sim.building_reflectivity

    scen = Path(os.fspath(root)) / split / name
    for a in agents:
        (scen / str(a.agent_id)).mkdir(parents=True, exist_ok=True)
    save_vector_map(sim.net.vector_map(), scen / "map.pkl")

    for ts, objects in sim.frames:
        by_id = {o.track_id: o for o in objects}
        for a in agents:
            pose_r = [_r(v) for v in agent_pose(a, by_id)]  # cast from the pose as written
            seed_a = _noise_seed(seed, index, a.agent_id, ts)
            points = cast_agent(a, pose_r, objects, buildings, b_refl, beams[id(a.sensor)], seed_a)
            others = [o for o in objects if o.track_id != a.track_id]
            near = [
                o for o in others if math.hypot(o.x - pose_r[0], o.y - pose_r[1]) <= cfg.label_range
            ]
            stem = scen / str(a.agent_id) / f"{ts:06d}"
            stem.with_suffix(".yaml").write_text(_yaml_frame(pose_r, near))
            _write_pcd(stem.with_suffix(".pcd"), points)
    (scen / MARKER).write_text(f"riskmm synth scene {name} (seed {seed}, index {index})\n")
    return scen
