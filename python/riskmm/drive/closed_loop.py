"""Closed-loop episodes (DESIGN §9, §4 "Closed loop"): policies, the episode loop, per-episode
metrics, their aggregation with bootstrap intervals over episodes, and the animation.

Policies (each ``reset()`` / ``step(frame) -> plan [F, 3]``, ego frame; a
:class:`riskmm.drive.Driver` is one through :class:`DriverPolicy`):

* ``expert``: the generator's own driver (the ego left to the traffic's rules: the recorded log);
* ``constant_velocity``: straight on at the current speed;
* ``route_cv``: the current speed along the centre line of the lane the command selects (the
  same reference as the open-loop ``route_cv``, ``riskmm.data.route``);
* a checkpoint: its :class:`~riskmm.drive.Driver` on the frame's LiDAR, map and command.

Metrics of one episode (DESIGN §4): ``collision`` (the ego's box overlapped a road user's at
some step), ``collision_at_fault`` (the first collision touched the ego's front half),
``drivable`` (1 when the ego's box left the drivable area), ``progress`` (the ego's arc length
along its route over the expert's in the same time, capped at 1; 1 when the expert moved less
than 1 m), ``ttc_ok`` (no key frame k ≥ 1 with a TTC below 0.9 s inside the 3.5 m band against a
road user: CR's rule, ``ops.time_to_collision`` on the realised 2 Hz trajectories), ``comfort``
(|jerk| ≤ 4 m/s³ and |lateral acceleration| ≤ 4 m/s² at every 10 Hz step of the realised motion)
and ``score = (1 − collision_at_fault)(1 − drivable)(5·progress + 5·ttc_ok + 2·comfort) / 12``
(NAVSIM's PDMS form). Aggregates: means over episodes with 95 % bootstrap intervals over the
episodes (1000 resamples, seed 0), and paired differences between policies on the same episodes.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from riskmm.data.route import COMMANDS, LaneGraph, route_in_frame
from riskmm.data.synth.scene import setup_scene
from riskmm.drive.world import EGO_ID, KEY_STEP, StepRecord, Tracker, World, plan_to_world
from riskmm.frames import KEY_DT

RULE_POLICIES = ("expert", "constant_velocity", "route_cv")
METRIC_KEYS = (
    "collision",
    "collision_at_fault",
    "drivable",
    "progress",
    "ttc_ok",
    "comfort",
    "score",
)
JERK_MAX = 4.0  # m/s³
LAT_ACC_MAX = 4.0  # m/s²


class RulePolicy:
    """``constant_velocity`` / ``route_cv`` (module docstring), on the frame's ``ego_state``."""

    def __init__(self, name: str, steps: int = 6):
        if name not in ("constant_velocity", "route_cv"):
            raise ValueError(f"policy: expected constant_velocity or route_cv, got {name!r}")
        self.name, self.steps = name, steps
        self._graph: tuple | None = None  # (vmap, its LaneGraph): an episode has one map

    def reset(self) -> None:
        pass

    def step(self, frame: dict) -> np.ndarray:
        x, y, yaw, v = (float(a) for a in frame["ego_state"])
        t = KEY_DT * np.arange(1, self.steps + 1)
        if self.name == "constant_velocity":
            return np.stack([v * t, np.zeros_like(t), np.zeros_like(t)], 1)
        from riskmm.engine.evaluation import route_cv_plan

        vmap = frame["map"]
        if self._graph is None or self._graph[0] is not vmap:
            self._graph = (vmap, LaneGraph(vmap))
        graph = self._graph[1]
        route, _ = graph.route((x, y, yaw), COMMANDS.index(frame["command"]))
        return route_cv_plan(route_in_frame(route, (x, y, yaw)), v, self.steps)


class DriverPolicy:
    """A :class:`riskmm.drive.Driver` as a policy (keeps its last Decision for the animation)."""

    def __init__(self, driver):
        self.driver = driver
        self.last = None

    def reset(self) -> None:
        self.driver.reset()
        self.last = None

    def step(self, frame: dict) -> np.ndarray:
        self.last = self.driver.step(frame)
        return self.last.plan


@dataclass
class Episode:
    """One episode's outcome: the scene, the policy, the per-step records, the metrics."""

    scene: dict
    policy: str
    records: list[StepRecord]
    metrics: dict
    frames: list[dict] = field(default_factory=list)  # for the animation (when kept)
    seconds: float = 0.0


def run_episode(
    scene: dict,
    policy,
    name: str,
    synth,
    horizon_s: float,
    expert_s: Sequence[float] | None = None,
    keep_frames: bool = False,
    prepared=None,
) -> Episode:
    """One episode of ``policy`` (``"expert"``, a :class:`RulePolicy` or a
    :class:`DriverPolicy`) in the world of ``scene`` (``kind``, ``seed``, ``index``), up to
    ``horizon_s``, a collision or leaving the drivable area. ``expert_s``: the expert's arc
    length along the ego's route at every step (for ``progress``; None: this is the expert).
    ``prepared``: the scene's ``setup_scene`` computed before (:class:`World`; the same
    episode)."""
    t0 = time.perf_counter()
    expert = policy == "expert"
    world = World(
        scene["kind"], scene["seed"], scene["index"], synth, driven=not expert, prepared=prepared
    )
    vmap = world.net.vector_map() if not expert else None
    tracker = Tracker(world.wheelbase)
    if not expert:
        policy.reset()
    n_steps = int(round(horizon_s / 0.1))
    records, s_path, frames = [], [world.ego_s()], []
    key_objects = [world.objects()]
    key_states = [world.state.copy()]
    for step in range(n_steps):
        if not expert and step % KEY_STEP == 0:
            lidar = isinstance(policy, DriverPolicy)
            frame = world.frame(vmap) if lidar else _light_frame(world, vmap)
            plan = np.asarray(policy.step(frame), np.float64)
            tracker.set_plan(plan_to_world(plan, world.state), world.time)
            if keep_frames:
                frames.append(_snapshot(world, frame, plan, getattr(policy, "last", None)))
        control = None if expert else tracker.control(world.state, world.time)
        rec = world.step(control)
        records.append(rec)
        s_path.append(float(world.ego.s))  # the step's own projection onto the route
        if (step + 1) % KEY_STEP == 0:
            key_objects.append(rec.objects)
            key_states.append(rec.ego.copy())
        if rec.collision or rec.off_road:
            break
    metrics = episode_metrics(
        records, s_path, expert_s, key_states, key_objects, (world.ego.length, world.ego.width)
    )
    ep = Episode(scene, name, records, metrics, frames, time.perf_counter() - t0)
    ep.s_path = s_path
    return ep


def _light_frame(world: World, vmap) -> dict:
    """A frame without LiDAR (the rule policies read the true ego state, the map, the command)."""
    return {
        "agents": [],
        "ego_id": EGO_ID,
        "map": vmap,
        "command": world.command(),
        "ego_state": world.state.copy(),
    }


def _snapshot(world: World, frame: dict, plan: np.ndarray, decision) -> dict:
    return {
        "t": world.time,
        "state": world.state.copy(),
        "objects": world.objects(),
        "agents": [
            {k: a[k] for k in ("agent_id", "points", "lidar_pose")} for a in frame["agents"]
        ],
        "plan": plan,
        "risk_map": None if decision is None else decision.risk_map,
    }


def episode_metrics(
    records: list[StepRecord],
    s_path: Sequence[float],
    expert_s: Sequence[float] | None,
    key_states: list[np.ndarray],
    key_objects: list,
    ego_size: tuple[float, float],
) -> dict:
    """The metrics of one episode (module docstring) from its records."""
    collision = any(r.collision for r in records)
    first = next((r for r in records if r.collision), None)
    at_fault = bool(first.at_fault) if first is not None else False
    drivable = any(r.off_road for r in records)
    if expert_s is None:
        progress = 1.0
    else:
        n = min(len(s_path), len(expert_s)) - 1
        d_expert = expert_s[n] - expert_s[0]
        d_mine = s_path[n] - s_path[0]
        progress = 1.0 if d_expert < 1.0 else float(np.clip(d_mine / d_expert, 0.0, 1.0))
    ttc_ok = _ttc_ok(key_states, key_objects, ego_size)
    comfort = _comfort(records)
    score = (1 - at_fault) * (1 - drivable) * (5 * progress + 5 * ttc_ok + 2 * comfort) / 12
    return {
        "collision": float(collision),
        "collision_at_fault": float(at_fault),
        "drivable": float(drivable),
        "progress": float(progress),
        "ttc_ok": float(ttc_ok),
        "comfort": float(comfort),
        "score": float(score),
        "steps": len(records),
    }


def _ttc_ok(key_states, key_objects, ego_size) -> bool:
    """No key frame k ≥ 1 with TTC < 0.9 s inside the 3.5 m band (CR's rule) against a road
    user of the realised scene."""
    import torch

    from riskmm.metrics.planning import LATERAL_THRESHOLD, TTC_THRESHOLD
    from riskmm.ops import time_to_collision

    k = len(key_states)
    if k < 2:
        return True
    ids = sorted({o.track_id for objs in key_objects for o in objs if o.track_id != EGO_ID})
    if not ids:
        return True
    col = {tid: j for j, tid in enumerate(ids)}
    agents = np.zeros((len(ids), k, 3))
    valid = np.zeros((len(ids), k), bool)
    sizes = np.zeros((len(ids), 2))
    for step, objs in enumerate(key_objects):
        for o in objs:
            if o.track_id == EGO_ID:
                continue
            j = col[o.track_id]
            agents[j, step] = (o.x, o.y, o.yaw)
            valid[j, step] = True
            sizes[j] = (o.length, o.width)
    ego = np.stack([s[:3] for s in key_states])[None]
    ttc, lat = time_to_collision(
        torch.tensor(ego),
        torch.tensor([ego_size], dtype=torch.float64),
        torch.tensor(agents[None]),
        torch.tensor(sizes[None]),
        torch.tensor(valid[None]),
        dt=KEY_DT,
        horizon=TTC_THRESHOLD,
    )
    hit = (ttc < TTC_THRESHOLD) & (lat < LATERAL_THRESHOLD)
    return not bool(hit[..., 1:].any())


def _comfort(records: list[StepRecord]) -> bool:
    """|jerk| ≤ 4 m/s³ and |lateral acceleration| ≤ 4 m/s² at every step (module docstring)."""
    if len(records) < 2:
        return True
    a = np.array([r.accel for r in records])
    ego = np.stack([r.ego for r in records])
    jerk = np.diff(a) / 0.1
    yaw_rate = np.diff(np.unwrap(ego[:, 2])) / 0.1
    lat = ego[1:, 3] * yaw_rate
    return bool((np.abs(jerk) <= JERK_MAX + 1e-9).all() and (np.abs(lat) <= LAT_ACC_MAX).all())


def aggregate(episodes: Sequence[Episode], n_boot: int = 1000, seed: int = 0) -> dict:
    """Means over episodes of every metric with 95 % bootstrap intervals over episodes."""
    from riskmm.metrics.bootstrap import ci95

    vals = {k: np.array([e.metrics[k] for e in episodes], np.float64) for k in METRIC_KEYS}
    n = len(episodes)
    idx = np.random.default_rng(seed).integers(0, n, size=(n_boot, n)) if n else None
    out = {"episodes": n}
    for k, v in vals.items():
        out[k] = float(v.mean()) if n else float("nan")
        out[f"{k}_ci95"] = ci95(v[idx].mean(1)) if n else [float("nan")] * 2
    return out


def paired(
    a: Sequence[Episode],
    b: Sequence[Episode],
    key: str,
    lower: bool,
    n_boot: int = 1000,
    seed: int = 0,
) -> dict:
    """The claim "policy a is better than b on ``key``" over the same episodes (in the same
    order): the mean difference, its 95 % bootstrap interval over episodes, and ``held`` when
    the interval excludes 0 on the claimed side."""
    from riskmm.metrics.bootstrap import ci95

    da = np.array([e.metrics[key] for e in a])
    db = np.array([e.metrics[key] for e in b])
    if len(da) != len(db) or len(da) < 2:
        return {"held": False, "diff": float("nan"), "ci95": [float("nan")] * 2}
    d = da - db
    idx = np.random.default_rng(seed).integers(0, len(d), size=(n_boot, len(d)))
    lo, hi = ci95(d[idx].mean(1))
    held = bool(np.isfinite([lo, hi]).all() and (hi < 0 if lower else lo > 0))
    return {"held": held, "diff": float(d.mean()), "ci95": [lo, hi]}


def episode_scenes(n: int, seed: int) -> list[dict]:
    """``n`` scenes of the generator's plan for ``seed`` (kinds cycling), as episode specs."""
    from riskmm.data.synth import SynthConfig, scene_plan

    plan = scene_plan(n, seed, SynthConfig(split=(1.0, 0.0, 0.0)))
    return [{"kind": kind, "seed": seed, "index": i, "name": name} for i, _, name, kind in plan]


def run_policies(
    scenes: Sequence[dict],
    policies: dict[str, object],
    synth,
    horizon_s: float,
    progress: bool = False,
    keep_frames: Callable[[str, int], bool] | None = None,
    done: dict | None = None,
) -> dict[str, list[Episode]]:
    """Every policy on every scene (the expert first: its progress along the route is what
    ``progress`` divides by). ``policies``: name -> ``"expert"`` or a policy object. ``done``:
    a dict filled as episodes finish (what an interrupted run has)."""
    from tqdm import tqdm

    out: dict[str, list[Episode]] = {name: [] for name in policies} if done is None else done
    out.update({name: [] for name in policies})
    expert_paths, prepared = [], []
    for sc in tqdm(scenes, desc="expert", disable=not progress):
        # each scene is set up once (warm-up, CAV choice) and every policy starts from a copy
        prepared.append(setup_scene(sc["kind"], sc["seed"], sc["index"], synth))
        ep = run_episode(sc, "expert", "expert", synth, horizon_s, prepared=prepared[-1])
        expert_paths.append(ep.s_path)
        if "expert" in policies:
            out["expert"].append(ep)
    for name, pol in policies.items():
        if pol == "expert":
            continue
        for i, sc in enumerate(tqdm(scenes, desc=name, disable=not progress)):
            keep = bool(keep_frames and keep_frames(name, i))
            ep = run_episode(
                sc, pol, name, synth, horizon_s, expert_paths[i], keep, prepared=prepared[i]
            )
            out[name].append(ep)
    return out


def animate(ep: Episode, path, grid) -> None:
    """An animated GIF of one episode at 2 Hz in the ego's frame: every agent's LiDAR, the road
    users' boxes, the ego's plan and, underneath, its risk map (when the policy has one)."""
    from matplotlib.animation import FuncAnimation, PillowWriter

    from riskmm.data.transforms import invert, se2, x_to_world
    from riskmm.report.figures import _box_corners, pyplot

    plt = pyplot()
    fig, ax = plt.subplots(figsize=(7, 4.2), dpi=80)
    extent = (grid.x_min, grid.x_max, grid.y_min, grid.y_max)

    def draw(i):
        ax.clear()
        fr = ep.frames[i]
        st = fr["state"]
        w2e = invert(se2(st[0], st[1], st[2]))
        if fr["risk_map"] is not None:
            ax.imshow(fr["risk_map"], origin="lower", extent=extent, cmap="magma", alpha=0.8)
        for a in fr["agents"]:
            t = w2e @ x_to_world(a["lidar_pose"])
            p = a["points"][::4, :3] @ t[:3, :3].T + t[:3, 3]
            ax.scatter(p[:, 0], p[:, 1], s=0.2, alpha=0.5)
        for o in fr["objects"]:
            c = (
                np.c_[_box_corners((o.x, o.y, o.length, o.width, o.yaw)), np.zeros(5), np.ones(5)]
                @ w2e.T
            )
            colour = "tab:blue" if o.track_id == EGO_ID else "tab:green"
            ax.plot(c[:, 0], c[:, 1], color=colour, lw=1)
        plan = np.concatenate([[[0.0, 0.0]], fr["plan"][:, :2]])
        ax.plot(plan[:, 0], plan[:, 1], "o-", color="tab:cyan", ms=2, lw=1.5)
        ax.set_xlim(extent[0], extent[1])
        ax.set_ylim(extent[2], extent[3])
        ax.set_aspect("equal")
        ax.set_title(f"{ep.policy} — {ep.scene['name']} — t = {fr['t']:.1f} s", fontsize=8)

    anim = FuncAnimation(fig, draw, frames=len(ep.frames))
    anim.save(str(path), writer=PillowWriter(fps=2))
    plt.close(fig)


__all__ = [
    "METRIC_KEYS",
    "RULE_POLICIES",
    "DriverPolicy",
    "Episode",
    "RulePolicy",
    "aggregate",
    "animate",
    "episode_metrics",
    "episode_scenes",
    "paired",
    "run_episode",
    "run_policies",
]


def synth_for_drive(beams: int = 16, azimuths: int = 512, warmup_s: float = 5.0):
    """The world's sensors and warm-up: the demo's LiDARs (16 beams × 512 azimuths) by default,
    the resolution the demo's models were trained on."""
    from dataclasses import replace

    from riskmm.data.synth import SynthConfig

    syn = SynthConfig(warmup_s=warmup_s)
    return replace(
        syn,
        cav_lidar=replace(syn.cav_lidar, beams=beams, azimuths=azimuths),
        infra_lidar=replace(syn.infra_lidar, beams=beams, azimuths=azimuths),
    )


#: The demo's closed-loop orderings: (policy a, metric, policy b, a is lower).
CLOSED_LOOP_CLAIMS = (
    ("riskmm", "collision", "ego_only", True),
    ("riskmm_star", "collision", "riskmm", True),
    ("riskmm", "score", "route_cv", False),
)


def closed_loop_report(episodes: dict[str, list[Episode]], settings: dict, claims=()) -> dict:
    """``closed_loop.json``'s content: per policy its aggregate and every episode's metrics, the
    paired orderings ``claims`` (``(a, metric, b, lower)``, the key ``"<a> <metric> <|> <b>"``)
    where both policies ran, and ``settings``."""
    out = {"settings": settings, "policies": {}, "orderings": {}}
    for name, eps in episodes.items():
        out["policies"][name] = {
            "aggregate": aggregate(eps),
            "episodes": [
                {"scene": e.scene, "seconds": round(e.seconds, 3), **e.metrics} for e in eps
            ],
        }
    for a, metric, b, lower in claims:
        if a in episodes and b in episodes and episodes[a] and episodes[b]:
            key = f"{a} {metric} {'<' if lower else '>'} {b}"
            out["orderings"][key] = paired(episodes[a], episodes[b], metric, lower)
    return out


def closed_loop_table(report: dict) -> str:
    """A markdown table of the aggregates (mean [95 % interval])."""
    keys = ("collision", "collision_at_fault", "drivable", "progress", "ttc_ok", "comfort", "score")
    lines = ["| policy | episodes | " + " | ".join(keys) + " |", "|---" * (len(keys) + 2) + "|"]
    for name, p in report["policies"].items():
        a = p["aggregate"]
        cells = [f"{a[k]:.3f} [{a[k + '_ci95'][0]:.2f}, {a[k + '_ci95'][1]:.2f}]" for k in keys]
        lines.append(f"| {name} | {a['episodes']} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


__all__ += ["CLOSED_LOOP_CLAIMS", "closed_loop_report", "closed_loop_table", "synth_for_drive"]
