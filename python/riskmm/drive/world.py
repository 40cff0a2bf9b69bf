"""The closed-loop world (DESIGN §9): a synthesised scene after its warm-up, in which the ego (CAV
1) is driven by a policy and everything else moves by the generator's own rules and reacts to it.

* Setup: :func:`riskmm.data.synth.scene.setup_scene` (the generator's network, traffic after the
  warm-up, CAV choice and sensors), so a world and a recorded scene of the same ``(kind, seed,
  index, SynthConfig)`` start from the same state.
* Time: 10 Hz steps (``DT`` = 0.1 s, the generator's); a key frame every ``KEY_STEP`` = 5 steps
  (2 Hz), where the policy gets a frame (LiDAR ray-cast from the true poses of the four agents,
  the ego's new one included, as the generator casts: same poses as written, same seeded range
  noise, so the expert's frames are the recorded scene's) and returns a plan.
* The ego: with the ``expert`` policy the world leaves it to the traffic (IDM along its route:
  the recorded scene, exactly). Otherwise its pose is the world's (``Vehicle.pose``): it moves by
  the kinematic bicycle model of DESIGN §3, ``ẋ = v cos ψ, ẏ = v sin ψ, ψ̇ = v tan δ / L,
  v̇ = a`` (``L`` = 0.6 × its length, as the planner's wheelbase; integrated by RK4 in
  ``SUBSTEPS`` sub-steps per 0.1 s; the speed never goes below 0: a braking command that would
  reverse it stops it), from the controls of :class:`Tracker`, which follows the latest plan
  between key frames. The traffic sees it where it is: a vehicle whose route corridor it occupies
  treats it as a leader, and yielding reads its progress ``s`` along its route (its projection).
* Checks every step: collision (the ego's box overlaps a road user's box: a moving or parked
  vehicle or a pedestrian; ``at_fault`` when the ego's front half overlaps it) and the drivable
  area (every corner of the ego's box within ``DRIVABLE_MARGIN`` of a lane centre line's half
  width). An episode ends at its horizon, at a collision or when the ego leaves the drivable area.

Deterministic in (scene, policy): the traffic is a pure function of its state and no step draws
random numbers except the generator's own (spawns) and the LiDAR's seeded range noise.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import torch

from riskmm.data.route import command_from_path
from riskmm.data.synth.roads import LANE_WIDTH
from riskmm.data.synth.scene import (
    KEY_STEP,
    SceneSetup,
    SynthConfig,
    _noise_seed,
    _r,
    agent_pose,
    cast_agent,
    setup_scene,
)
from riskmm.data.synth.traffic import DT, LabelledObject
from riskmm.models.planner import MIN_WHEELBASE, WHEELBASE_RATIO
from riskmm.ops.lidar import uniform_beams

EGO_ID = 1  # the ego is CAV 1 (track id = agent id)
SUBSTEPS = 10  # RK4 sub-steps per 0.1 s step
DRIVABLE_MARGIN = 0.5  # m beyond half a lane width still counts as road (a shoulder)


def bicycle_step(
    state: Sequence[float], control: Sequence[float], wheelbase: float, dt: float = DT
) -> np.ndarray:
    """The ego's state ``(x, y, yaw, v)`` after ``dt`` s at constant ``control = (a, δ)``
    (module docstring: RK4, ``SUBSTEPS`` sub-steps; the acceleration is limited so that the speed
    does not go below 0 within the step)."""
    x = np.asarray(state, np.float64).copy()
    a, delta = float(control[0]), float(control[1])
    if x[3] + a * dt < 0.0:
        a = -x[3] / dt
    k = math.tan(delta) / wheelbase

    def f(s):
        return np.array([s[3] * math.cos(s[2]), s[3] * math.sin(s[2]), s[3] * k, a])

    h = dt / SUBSTEPS
    for _ in range(SUBSTEPS):
        k1 = f(x)
        k2 = f(x + 0.5 * h * k1)
        k3 = f(x + 0.5 * h * k2)
        k4 = f(x + h * k3)
        x = x + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
    x[3] = max(x[3], 0.0)
    return x


@dataclass
class Tracker:
    """Follows a plan (world frame poses every 0.5 s from the plan's time) at 10 Hz: the speed by
    a proportional law on the plan's speed profile with its acceleration as feed-forward, the
    path by pure pursuit at a look-ahead of ``max(4 m, v · 1 s)``; commands bounded (a in
    [−6, 3] m/s², |δ| ≤ 0.6 rad) and the acceleration's change limited to ``JERK`` m/s³ (a real
    car's actuation is smooth)."""

    wheelbase: float
    JERK: float = 4.0
    last_a: float = 0.0
    plan: np.ndarray | None = None  # [K+1, 3] world (x, y, yaw) at t0, t0 + 0.5, ...
    t0: float = 0.0

    def set_plan(self, plan_world: np.ndarray, t0: float) -> None:
        p = np.asarray(plan_world, np.float64)
        if p.ndim != 2 or p.shape[0] < 2 or p.shape[1] != 3 or not np.isfinite(p).all():
            raise ValueError(
                f"plan: expected finite [K, 3] poses (the start and K - 1 >= 1 planned steps), "
                f"got shape {p.shape}{'' if np.isfinite(p).all() else ' with NaN or inf'}"
            )
        self.plan, self.t0 = p, float(t0)

    def control(self, state: np.ndarray, t: float) -> tuple[float, float]:
        if self.plan is None:
            return 0.0, 0.0
        p = self.plan
        seg = np.hypot(*np.diff(p[:, :2], axis=0).T)  # [K]
        v_plan = seg / 0.5
        tau = np.clip((t - self.t0) / 0.5, 0.0, len(seg) - 1e-9)
        i = int(tau)
        v_des = float(v_plan[min(i, len(v_plan) - 1)])
        a_ff = float((v_plan[min(i + 1, len(v_plan) - 1)] - v_plan[max(i - 1, 0)]) / 1.0)
        a = float(np.clip(1.5 * (v_des - state[3]) + a_ff, -6.0, 3.0))
        a = float(np.clip(a, self.last_a - self.JERK * DT, self.last_a + self.JERK * DT))
        self.last_a = a
        # pure pursuit on the planned polyline (continued straight past its end)
        ld = max(4.0, state[3] * 1.0)
        pts = np.concatenate(
            [p[:, :2], p[-1:, :2] + 50.0 * np.array([[math.cos(p[-1, 2]), math.sin(p[-1, 2])]])]
        )
        rel = pts - state[:2]
        dist = np.hypot(*rel.T)
        ahead = np.flatnonzero(dist >= ld)
        target = pts[ahead[0]] if len(ahead) else pts[-1]
        dx, dy = target - state[:2]
        alpha = math.atan2(dy, dx) - state[2]
        alpha = math.atan2(math.sin(alpha), math.cos(alpha))
        delta = math.atan2(2.0 * self.wheelbase * math.sin(alpha), max(math.hypot(dx, dy), 1e-6))
        return a, float(np.clip(delta, -0.6, 0.6))


@dataclass
class StepRecord:
    """What one 10 Hz step of an episode leaves behind."""

    t: float
    ego: np.ndarray  # (x, y, yaw, v)
    accel: float
    objects: list[LabelledObject]
    collision: bool
    at_fault: bool
    off_road: bool


@dataclass
class World:
    """One closed-loop episode's world (module docstring). ``driven``: False for the expert.
    ``prepared``: this scene's :func:`setup_scene` computed before (the warm-up and the CAV
    choice, ~1 s a scene; several policies on one scene share it): the world starts from a deep
    copy of it, exactly as from a fresh set-up."""

    kind: str
    seed: int
    index: int
    synth: SynthConfig = field(default_factory=SynthConfig)
    driven: bool = True
    prepared: SceneSetup | None = field(default=None, repr=False)

    def __post_init__(self):
        if self.prepared is None:
            self.setup: SceneSetup = setup_scene(self.kind, self.seed, self.index, self.synth)
        else:
            self.setup = copy.deepcopy(self.prepared)
            self.prepared = None  # the world never touches the caller's set-up
        self.net, self.traffic = self.setup.net, self.setup.traffic
        self.ego = next(v for v in self.traffic.vehicles if v.track_id == EGO_ID)
        self.route = self.net.routes[self.ego.route]
        self.step_count = 0
        self.wheelbase = max(WHEELBASE_RATIO * self.ego.length, MIN_WHEELBASE)  # the planner's
        x, y, yaw = self.route.pose_at(self.ego.s)
        self.state = np.array([x, y, yaw, self.ego.v], np.float64)
        self.s_start = float(self.ego.s)
        if self.driven:
            self.ego.pose = (x, y, yaw)
        self.beams = {  # per sensor of this world's agents (a prepared set-up holds copies)
            id(a.sensor): uniform_beams(a.sensor.beams, *a.sensor.fov_deg)
            for a in self.setup.agents
        }
        lanes = [np.asarray(seg.points, np.float64) for seg in self.net.lanes.values()]
        self._seg_a = np.concatenate([p[:-1] for p in lanes])
        self._seg_d = np.concatenate([np.diff(p, axis=0) for p in lanes])
        self._seg_dd = np.maximum((self._seg_d**2).sum(1), 1e-12)

    # -- time --------------------------------------------------------------------------------

    @property
    def time(self) -> float:
        return self.step_count * DT

    def ts(self) -> int:
        """The current raw timestamp (as the recording's, from the start of the window)."""
        return self.step_count

    # -- what the policy sees ----------------------------------------------------------------

    def objects(self) -> list[LabelledObject]:
        return self.traffic.objects()

    def command(self) -> str:
        """The navigation's command: the heading change over the next 40 m of the ego's route
        from where it is (its projection onto the route)."""
        r, s0 = self.route, self.ego_s()
        keep = (r.s >= s0) & (r.s <= s0 + 60.0)
        pts, yaw = r.points[keep], r.yaw[keep]
        if len(pts) == 0:
            return "straight"
        return ("left", "straight", "right")[command_from_path(pts, yaw)]

    def frame(self, map_: object) -> dict:
        """The key frame the policy gets (DESIGN §9): every agent's LiDAR ray-cast from the
        true poses now (sensor frame), its pose as the YAML writes it (degrees) and timestamp,
        the map and the command; plus ``ego_state`` (the true x, y, yaw, v: what the rule-based
        policies use, the Driver ignores it) and ``ego_size``."""
        objects = self.objects()
        by_id = {o.track_id: o for o in objects}
        agents = []
        for a in self.setup.agents:
            pose = [_r(v) for v in agent_pose(a, by_id)]  # as the generator writes it
            seed = _noise_seed(self.seed, self.index, a.agent_id, self.ts())
            pts = cast_agent(
                a,
                pose,
                objects,
                self.setup.buildings,
                self.setup.building_reflectivity,
                self.beams[id(a.sensor)],
                seed,
            )
            agents.append(
                {
                    "agent_id": a.agent_id,
                    "points": pts,
                    "lidar_pose": np.array(pose),
                    "timestamp_s": self.time,
                }
            )
        return {
            "agents": agents,
            "ego_id": EGO_ID,
            "map": map_,
            "command": self.command(),
            "ego_size": (self.ego.length, self.ego.width),
            "ego_state": self.state.copy(),
        }

    # -- stepping ----------------------------------------------------------------------------

    def ego_s(self) -> float:
        """The ego's progress along its route: the arc length of its projection onto it."""
        if not self.driven:
            return float(self.ego.s)
        return project_onto(self.route.points, self.route.s, self.state[:2])

    def step(self, control: Sequence[float] | None = None) -> StepRecord:
        """One 10 Hz step: the ego by the bicycle model from ``control`` (ignored for the
        expert), then the traffic (which sees the ego's new pose), then the checks."""
        if self.driven:
            if control is None:
                raise ValueError("control: a driven ego needs (a, δ) every step")
            self.state = bicycle_step(self.state, control, self.wheelbase)
            self.ego.pose = (float(self.state[0]), float(self.state[1]), float(self.state[2]))
            self.ego.v = float(self.state[3])
            self.ego.s = self.ego_s()
            accel = float(control[0])
        else:
            v_before = self.ego.v
        self.traffic.step()
        self.step_count += 1
        if not self.driven:
            x, y, yaw = self.route.pose_at(self.ego.s)
            self.state = np.array([x, y, yaw, self.ego.v], np.float64)
            accel = (self.ego.v - v_before) / DT
        objects = self.objects()
        collision, at_fault = self.collision(objects)
        return StepRecord(
            self.time,
            self.state.copy(),
            accel,
            objects,
            collision,
            at_fault,
            self.off_road(),
        )

    # -- checks ------------------------------------------------------------------------------

    def ego_box(self) -> np.ndarray:
        x, y, yaw, _ = self.state
        return np.array([x, y, self.ego.length, self.ego.width, yaw])

    def collision(self, objects: list[LabelledObject]) -> tuple[bool, bool]:
        """(the ego's box overlaps a road user's, its front half does)."""
        from riskmm.ops import boxes_overlap

        others = [o for o in objects if o.track_id != EGO_ID]
        if not others:
            return False, False
        b = torch.tensor(
            [[o.x, o.y, o.length, o.width, o.yaw] for o in others], dtype=torch.float64
        )
        ego = torch.tensor(self.ego_box()[None], dtype=torch.float64)
        hit = bool(boxes_overlap(ego, b).any())
        if not hit:
            return False, False
        x, y, length, width, yaw = self.ego_box()
        front = np.array(
            [
                [
                    x + 0.25 * length * math.cos(yaw),
                    y + 0.25 * length * math.sin(yaw),
                    0.5 * length,
                    width,
                    yaw,
                ]
            ]
        )
        return True, bool(boxes_overlap(torch.tensor(front), b).any())

    def off_road(self) -> bool:
        """Whether a corner of the ego's box lies off every lane (module docstring)."""
        x, y, length, width, yaw = self.ego_box()
        c, s = math.cos(yaw), math.sin(yaw)
        corners = np.array(
            [
                [x + c * dx - s * dy, y + s * dx + c * dy]
                for dx in (-length / 2, length / 2)
                for dy in (-width / 2, width / 2)
            ]
        )
        rel = corners[:, None, :] - self._seg_a[None]
        t = np.clip((rel * self._seg_d[None]).sum(-1) / self._seg_dd[None], 0.0, 1.0)
        d = np.hypot(*(rel - t[..., None] * self._seg_d[None]).transpose(2, 0, 1))
        return bool((d.min(1) > LANE_WIDTH / 2 + DRIVABLE_MARGIN).any())


def project_onto(points: np.ndarray, s: np.ndarray, xy: np.ndarray) -> float:
    """Arc length of the projection of ``xy`` onto the polyline ``points [K, 2]`` (arc lengths
    ``s [K]``), clamped to it."""
    a, d = points[:-1], np.diff(points, axis=0)
    dd = np.maximum((d**2).sum(1), 1e-12)
    t = np.clip(((xy - a) * d).sum(1) / dd, 0.0, 1.0)
    dist = np.hypot(*(a + t[:, None] * d - xy).T)
    i = int(np.argmin(dist))
    return float(s[i] + t[i] * (s[i + 1] - s[i]))


def plan_to_world(plan: np.ndarray, state: np.ndarray) -> np.ndarray:
    """An ego-frame plan ``[K, 3]`` (x, y, yaw) made at ``state`` (x, y, yaw, v) -> world poses
    ``[K+1, 3]`` with the current pose first."""
    p = np.asarray(plan, np.float64)
    c, s = math.cos(state[2]), math.sin(state[2])
    xy = np.stack([state[0] + c * p[:, 0] - s * p[:, 1], state[1] + s * p[:, 0] + c * p[:, 1]], 1)
    yaw = p[:, 2] + state[2]
    return np.concatenate([state[None, :3], np.concatenate([xy, yaw[:, None]], 1)])


__all__ = [
    "DT",
    "EGO_ID",
    "KEY_STEP",
    "StepRecord",
    "Tracker",
    "World",
    "bicycle_step",
    "plan_to_world",
    "project_onto",
]
