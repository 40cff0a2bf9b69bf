"""Closed loop (issue 21, DESIGN §9): the Driver on raw frames, the world (bicycle ego, reacting
traffic, collisions), the expert reproducing the recorded scene, the episode metrics by hand,
and ``riskmm drive``'s failures."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
import torch
import yaml

from riskmm.data.synth import SensorConfig, SynthConfig
from riskmm.drive import Driver, World, bicycle_step, frame_from_recording
from riskmm.drive.closed_loop import episode_metrics
from riskmm.drive.world import DT, EGO_ID, StepRecord

SYN = SynthConfig(
    duration_s=4.0,
    warmup_s=3.0,
    cav_lidar=SensorConfig(beams=4, azimuths=64),
    infra_lidar=SensorConfig(beams=4, fov_deg=(-40.0, 5.0), azimuths=64),
)


# ---------------------------------------------------------------------------------------------
# the ego's motion


def test_the_ego_obeys_the_kinematic_bicycle_model():
    """World positions against an independent integration (scipy, tight tolerances) of
    ẋ = v cos ψ, ẏ = v sin ψ, ψ̇ = v tan δ / L, v̇ = a under piecewise-constant controls."""
    from scipy.integrate import solve_ivp

    rng = np.random.default_rng(0)
    controls = [(rng.uniform(-1.5, 1.5), rng.uniform(-0.3, 0.3)) for _ in range(40)]
    wb = 2.7
    state = np.array([3.0, -1.0, 0.4, 6.0])
    ref = state.copy()
    for a, d in controls:
        state = bicycle_step(state, (a, d), wb)

        def f(_t, s, a=a, d=d):
            return [s[3] * math.cos(s[2]), s[3] * math.sin(s[2]), s[3] * math.tan(d) / wb, a]

        ref = solve_ivp(f, (0.0, DT), ref, rtol=1e-12, atol=1e-12).y[:, -1]
        np.testing.assert_allclose(state, ref, atol=1e-6)
    # a braking command never reverses it
    s = bicycle_step(np.array([0.0, 0.0, 0.0, 0.2]), (-5.0, 0.0), wb)
    assert s[3] == pytest.approx(0.0, abs=1e-12) and s[0] == pytest.approx(0.01, abs=1e-9)


# ---------------------------------------------------------------------------------------------
# the traffic reacts


def _world_alone(index: int) -> World:
    """A world with only the ego left (no other traffic, no spawns) on a straight approach."""
    w = World("crossroad", 11, index, SYN)
    t = w.traffic
    t.vehicles = [w.ego]
    t.pedestrians, t.parked = [], []
    t._next_spawn = [math.inf] * len(t._next_spawn)
    t._next_ped = math.inf
    return w


def _straight_world() -> World:
    for index in range(12):
        w = _world_alone(index)
        if w.route.s_in - w.ego.s > 45.0 and w.ego.v > 3.0:
            return w
    raise AssertionError("no scene with a long straight approach")


def test_braking_to_a_stop_makes_the_follower_stop_without_a_collision():
    w = _straight_world()
    follower = w.traffic._make_vehicle(w.ego.route, w.ego.s - 18.0, v=w.ego.v)
    w.traffic.vehicles.append(follower)
    speeds = []
    for _ in range(120):  # 12 s: brake at 2 m/s² to a stop, then stand
        rec = w.step((-2.0, 0.0))
        assert not rec.collision
        speeds.append(follower.v)
    assert w.state[3] == 0.0
    assert follower.v < 0.05 and max(speeds) > 1.0  # it was moving, it stopped
    gap = (w.ego.s - w.ego.length / 2) - (follower.s + follower.length / 2)
    assert 0.5 < gap < 10.0  # behind the ego, at a standstill distance


def test_accelerating_into_a_stopped_car_is_an_at_fault_collision_at_the_right_step():
    from shapely.geometry import Polygon

    w = _straight_world()
    s_obs = w.ego.s + 25.0
    obstacle = w.traffic._make_vehicle(w.ego.route, s_obs, v=0.0)
    obstacle.pose = w.route.pose_at(s_obs)  # held in place
    w.traffic.vehicles.append(obstacle)
    ox, oy, oyaw = obstacle.pose

    def poly(x, y, yaw, length, width):
        c, s = math.cos(yaw), math.sin(yaw)
        return Polygon(
            [
                (x + c * dx - s * dy, y + s * dx + c * dy)
                for dx, dy in (
                    (-length / 2, -width / 2),
                    (length / 2, -width / 2),
                    (length / 2, width / 2),
                    (-length / 2, width / 2),
                )
            ]
        )

    other = poly(ox, oy, oyaw, obstacle.length, obstacle.width)
    # independently: straight ahead at 2 m/s² from the ego's start (closed form)
    x0, y0, yaw0, v0 = w.state
    expected = None
    for k in range(1, 200):
        t = k * DT
        d = v0 * t + t * t
        e = poly(x0 + d * math.cos(yaw0), y0 + d * math.sin(yaw0), yaw0, w.ego.length, w.ego.width)
        if e.intersects(other):
            expected = k
            break
    assert expected is not None
    first = None
    for k in range(1, 200):
        rec = w.step((2.0, 0.0))
        if rec.collision:
            first = k
            assert rec.at_fault
            break
    assert first == expected


# ---------------------------------------------------------------------------------------------
# the expert is the recording


def test_the_expert_reproduces_the_recorded_scene(tmp_path):
    from riskmm.data.synth.scene import generate_scene

    cfg = replace(SYN, duration_s=3.0)
    scen = generate_scene(tmp_path, "train", "s", "t_junction", 5, 2, cfg)
    w = World("t_junction", 5, 2, cfg, driven=False)
    n = int(round(cfg.duration_s / DT))
    checked = 0
    for step in range(n + 1):
        if step % 5 == 0:
            objs = {o.track_id: o for o in w.objects()}
            for agent_dir in scen.iterdir():
                if not agent_dir.is_dir():
                    continue
                rec = yaml.safe_load((agent_dir / f"{step:06d}.yaml").read_text())
                for tid, v in rec["vehicles"].items():
                    o = objs[int(tid)]
                    assert v["location"][0] == pytest.approx(o.x, abs=1e-6)
                    assert v["location"][1] == pytest.approx(o.y, abs=1e-6)
                    yaw = math.radians(v["angle"][1])
                    assert math.remainder(yaw - o.yaw, 2 * math.pi) == pytest.approx(0, abs=1e-6)
                    checked += 1
                # the agent's own pose: the CAVs' follow their boxes
                if int(agent_dir.name) in objs:
                    o = objs[int(agent_dir.name)]
                    assert rec["lidar_pose"][0] == pytest.approx(o.x, abs=1e-6)
        if step < n:
            w.step()
    assert checked > 50


def test_an_episode_from_a_prepared_set_up_is_the_episode_from_a_fresh_one():
    """``run_policies`` sets each scene up once: an episode started from that set-up (a deep
    copy) is, step for step, the one a fresh set-up gives, and the set-up is left as it was."""
    from riskmm.data.synth.scene import setup_scene
    from riskmm.drive import RulePolicy
    from riskmm.drive.closed_loop import run_episode

    sc = {"kind": "crossroad", "seed": 3, "index": 1}
    cfg = replace(SYN, warmup_s=2.0)
    prepared = setup_scene(sc["kind"], sc["seed"], sc["index"], cfg)
    before = [(v.track_id, v.s, v.v) for v in prepared.traffic.vehicles]
    fresh_expert = run_episode(sc, "expert", "expert", cfg, 3.0)
    for _ in range(2):  # the second run would differ if the first had moved the set-up
        expert = run_episode(sc, "expert", "expert", cfg, 3.0, prepared=prepared)
        assert expert.s_path == fresh_expert.s_path
        fresh = run_episode(sc, RulePolicy("route_cv"), "route_cv", cfg, 3.0, expert.s_path)
        again = run_episode(
            sc, RulePolicy("route_cv"), "route_cv", cfg, 3.0, expert.s_path, prepared=prepared
        )
        assert len(again.records) == len(fresh.records) > 10
        for a, b in zip(again.records, fresh.records, strict=True):
            np.testing.assert_array_equal(a.ego, b.ego)
            assert [(o.track_id, o.x, o.y, o.yaw) for o in a.objects] == [
                (o.track_id, o.x, o.y, o.yaw) for o in b.objects
            ]
        assert again.metrics == fresh.metrics
    assert [(v.track_id, v.s, v.v) for v in prepared.traffic.vehicles] == before
    # what a Driver sees: the same LiDAR from every agent
    w_fresh, w_prep = World(**sc, synth=cfg), World(**sc, synth=cfg, prepared=prepared)
    f_fresh, f_prep = w_fresh.frame(w_fresh.net.vector_map()), w_prep.frame(w_prep.net.vector_map())
    assert len(f_prep["agents"]) == len(f_fresh["agents"]) == 4
    for a, b in zip(f_prep["agents"], f_fresh["agents"], strict=True):
        assert len(a["points"]) > 0
        np.testing.assert_array_equal(a["points"], b["points"])
        np.testing.assert_array_equal(a["lidar_pose"], b["lidar_pose"])


# ---------------------------------------------------------------------------------------------
# the Driver


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    from _tiny_data import tiny_synth

    return tiny_synth(tmp_path_factory)


def _model():
    from riskmm.config import load_config
    from riskmm.models import build_model

    cfg = load_config("demo", ["model.channels=8", "model.pfn_channels=8", "model.map_channels=8"])
    torch.manual_seed(0)
    return build_model(cfg).eval(), cfg


def test_the_drivers_plan_equals_the_models_on_a_recorded_frame(tiny):
    from riskmm.data import V2XSampleDataset, collate

    model, cfg = _model()
    ds = V2XSampleDataset(tiny, "train", cfg.data, index_cache=False)
    i = len(ds) - 1
    s = ds[i]
    with torch.no_grad():
        want = model(collate([s]), stage=2)["plan"][0].numpy()
    drv = Driver(model, cfg, "cpu")
    t = s["timestamp"]
    for ts in range(t - 10, t + 1, 5):  # the history the samples read, and the speed's frames
        fr = frame_from_recording(tiny, "train", s["scenario"], s["ego_id"], ts)
        assert fr["command"] == ("left", "straight", "right")[int(s["veh_command"][0].argmax())]
        fr["ego_size"] = tuple(s["veh_size"][0].tolist())
        copies = [a["points"].copy() for a in fr["agents"]]
        d = drv.step(fr)
        for a, c in zip(fr["agents"], copies, strict=True):
            assert np.array_equal(a["points"], c)  # the caller's arrays are not changed
    np.testing.assert_allclose(d.plan, want, atol=1e-5)
    assert d.plan.shape == (cfg.data.future, 3)
    assert d.risk_map.shape == model.grid.shape
    assert d.Q.shape == (cfg.data.future + 1, 4) and np.isfinite(d.control).all()
    assert d.latency_ms > 0 and set(d.detections) >= {"boxes", "scores", "future"}


def _frame(tiny, ts=20):
    from riskmm.data.v2xpnp import discover

    scen = discover(tiny, "train")[0]
    return frame_from_recording(tiny, "train", scen.name, 1, ts)


@pytest.mark.parametrize(
    "break_it, field",
    [
        (lambda f: f.pop("map"), "map"),
        (lambda f: f.update(ego_id=99), "ego_id"),
        (lambda f: f["agents"][0].update(points=np.zeros((5, 3), np.float32)), "points"),
        (lambda f: f["agents"][0]["points"].__setitem__((0, 0), np.nan), "points"),
        (lambda f: f["agents"][0].update(lidar_pose=[0.0, 1.0]), "lidar_pose"),
        (lambda f: f.update(command="uturn"), "command"),
        (lambda f: f["agents"][0].pop("timestamp_s"), "timestamp_s"),
        (lambda f: f.update(agents=[]), "agents"),
    ],
)
def test_a_bad_frame_is_a_value_error_naming_the_field(tiny, break_it, field):
    model, cfg = _model()
    drv = Driver(model, cfg, "cpu")
    f = _frame(tiny)
    f["agents"] = [dict(a) for a in f["agents"]]
    break_it(f)
    with pytest.raises(ValueError, match=field):
        drv.step(f)


def test_time_going_backwards_and_a_map_in_another_frame_are_refused(tiny):
    from riskmm.data.vector_map import Lane, VectorMap

    model, cfg = _model()
    drv = Driver(model, cfg, "cpu")
    drv.step(_frame(tiny, 20))
    with pytest.raises(ValueError, match="timestamp_s"):
        drv.step(_frame(tiny, 15))
    drv.reset()
    f = _frame(tiny, 20)
    far = np.array([[5000.0, 5000.0, 0.0], [5050.0, 5000.0, 0.0]])
    f["map"] = VectorMap(lanes=[Lane(1, -1, far)])
    with pytest.raises(ValueError, match="map: no map feature within"):
        drv.step(f)


# ---------------------------------------------------------------------------------------------
# metrics by hand


class _Obj:
    def __init__(self, tid, x, y, yaw=0.0, length=4.5, width=1.8):
        self.track_id, self.x, self.y, self.yaw = tid, x, y, yaw
        self.length, self.width = length, width


def test_episode_metrics_and_the_score_by_hand():
    """Two cars on a line: the ego at 10 m/s behind a car at 4 m/s; 1 s of 10 Hz records, the
    expert's progress 12 m, the ego's 10 m."""
    recs, key_states, key_objects = [], [], []
    s_path = [0.0]
    for k in range(11):
        t = k * DT
        ego = np.array([10.0 * t, 0.0, 0.0, 10.0])
        other = _Obj(7, 8.0 + 4.0 * t, 0.0)
        if k:
            recs.append(StepRecord(t, ego, 0.0, [other], False, False, False))
            s_path.append(10.0 * t)
        if k % 5 == 0:
            key_states.append(ego)
            key_objects.append([_Obj(EGO_ID, *ego[:2]), other])
    expert = [1.2 * v for v in s_path]
    m = episode_metrics(recs, s_path, expert, key_states, key_objects, (4.5, 1.8))
    # At k = 1 (0.5 s) the gap is 8 + 2 - 5 - 4.5 = 0.5 m closing at 6 m/s: TTC 0.083 s, lateral 0
    assert m["ttc_ok"] == 0.0
    assert m["collision"] == 0.0 and m["drivable"] == 0.0 and m["comfort"] == 1.0
    assert m["progress"] == pytest.approx(10.0 / 12.0)
    assert m["score"] == pytest.approx((5 * 10 / 12 + 5 * 0 + 2 * 1) / 12)
    # an at-fault collision zeroes the score; one that is not the ego's fault does not
    hit = [replace_rec(r, collision=True, at_fault=True) for r in recs]
    assert episode_metrics(hit, s_path, expert, key_states, key_objects, (4.5, 1.8))["score"] == 0
    hit = [replace_rec(r, collision=True, at_fault=False) for r in recs]
    m2 = episode_metrics(hit, s_path, expert, key_states, key_objects, (4.5, 1.8))
    assert m2["collision"] == 1.0 and m2["score"] == pytest.approx(m["score"])
    # discomfort: a 1 m/s² jump in 0.1 s is 10 m/s³
    jerky = [replace_rec(r, accel=float(i % 2)) for i, r in enumerate(recs)]
    assert (
        episode_metrics(jerky, s_path, expert, key_states, key_objects, (4.5, 1.8))["comfort"]
        == 0.0
    )
    # off the road: the drivable factor zeroes the score
    off = [replace_rec(r, off_road=True) for r in recs]
    assert episode_metrics(off, s_path, expert, key_states, key_objects, (4.5, 1.8))["score"] == 0


def replace_rec(r: StepRecord, **kw) -> StepRecord:
    return StepRecord(**{**r.__dict__, **kw})


# ---------------------------------------------------------------------------------------------
# the command


def test_riskmm_drive_fails_in_one_line_on_a_missing_checkpoint_or_an_unwritable_out(
    tmp_path, capsys
):
    from riskmm.cli import main

    assert main(["drive", "--checkpoint", str(tmp_path / "nope.pt"), "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "nope.pt" in err[0]
    blocker = tmp_path / "file"
    blocker.write_text("x")
    assert main(["drive", "--policy", "route_cv", "--out", str(blocker / "sub")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--out" in err[0]


def test_riskmm_drive_runs_rule_policies_and_writes_the_json(tmp_path):
    import json

    from riskmm.cli import main

    out = tmp_path / "d"
    args = ["drive", "--policy", "route_cv", "constant_velocity", "--scenes", "2"]
    args += ["--horizon-s", "2", "--out", str(out), "--no-progress", "--beams", "4"]
    assert main([*args, "--azimuths", "64"]) == 0
    rep = json.loads((out / "closed_loop.json").read_text())
    assert set(rep["policies"]) == {"expert", "route_cv", "constant_velocity"}
    for p in rep["policies"].values():
        assert p["aggregate"]["episodes"] == 2 and len(p["episodes"]) == 2
        for k in ("collision", "progress", "score"):
            lo, hi = p["aggregate"][f"{k}_ci95"]
            assert lo <= p["aggregate"][k] <= hi
    assert rep["policies"]["expert"]["aggregate"]["progress"] == 1.0


def test_ctrl_c_during_riskmm_drive_exits_130_after_writing_the_episodes_done(tmp_path):
    """Issue 21: Ctrl-C exits 130 in one line, and closed_loop.json holds what was done."""
    import json
    import os
    import signal
    import subprocess
    import sys
    import time
    from pathlib import Path

    import riskmm
    from _signals import default_signals

    root = str(Path(riskmm.__file__).resolve().parent.parent)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([root, os.environ.get("PYTHONPATH", "")])}
    out = tmp_path / "d"
    args = ["drive", "--policy", "route_cv", "--scenes", "400", "--horizon-s", "2"]
    args += ["--beams", "4", "--azimuths", "64", "--no-progress", "--out", str(out)]
    proc = subprocess.Popen(
        [sys.executable, "-m", "riskmm", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
        preexec_fn=default_signals,
    )
    deadline = time.monotonic() + 120
    while not out.exists() and time.monotonic() < deadline and proc.poll() is None:
        time.sleep(0.05)
    time.sleep(8.0)  # some expert episodes (a few tenths of a second each) are done by then
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err[-2000:]
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("riskmm drive: interrupted"), err[-2000:]
    rep = json.loads((out / "closed_loop.json").read_text())
    assert rep["settings"]["interrupted"] is True
    assert set(rep["policies"]) == {"expert", "route_cv"}
    expert = rep["policies"]["expert"]["episodes"]
    assert 0 < len(expert) < 400
    assert all(e["progress"] == 1.0 and 0.0 <= e["score"] <= 1.0 for e in expert)


@pytest.mark.parametrize("delay_ms", [0, 50, 100, 150, 220, 250, 400])
def test_the_drivers_delay_picks_the_frame_the_samples_delay_rule_picks(delay_ms):
    """The Driver's message of another agent under ``data.delay_ms`` is the frame
    ``riskmm.data.sample``'s delay rule gives (whole raw steps, rounded half up)."""
    from collections import deque

    from riskmm.config import load_config
    from riskmm.data.sample import _sent_timestamp
    from riskmm.drive.driver import _Received

    model, _ = _model()
    cfg = load_config("demo", [f"data.delay_ms={delay_ms}"])
    drv = Driver(model, cfg, "cpu")
    rng = np.random.default_rng(delay_ms)
    have = sorted(int(s) for s in rng.choice(np.arange(0, 60), size=35, replace=False))
    drv._hist[2] = deque(_Received(0.1 * s, np.zeros((0, 4), np.float32), np.eye(4)) for s in have)
    for t in range(20, 60):
        want = _sent_timestamp(dict.fromkeys(have), t, cfg.data.delay_steps)
        got = drv._sent(2, 0.1 * t)
        assert (None if got is None else round(got.t / 0.1)) == want, (t, want, got)


def test_a_refused_frame_leaves_the_driver_as_it_was(tiny):
    """Every check runs before the driver keeps anything: the corrected frame is then taken."""
    model, cfg = _model()
    drv = Driver(model, cfg, "cpu")
    for bad in (dict(ego_size=(0.0, 2.0)), dict(command="uturn")):
        f = {**_frame(tiny), **bad}
        with pytest.raises(ValueError, match="ego_size" if "ego_size" in bad else "command"):
            drv.step(f)
        assert drv._hist == {} and drv._last_t is None
    assert drv.step(_frame(tiny)).plan.shape == (cfg.data.future, 3)


@pytest.mark.parametrize("plan", [np.full((7, 3), np.nan), np.zeros((1, 3)), np.zeros((7, 2))])
def test_the_tracker_refuses_a_plan_it_cannot_follow(plan):
    from riskmm.drive.world import Tracker

    with pytest.raises(ValueError, match="plan"):
        Tracker(2.7).set_plan(plan, 0.0)
