"""The synthetic scene generator: determinism, on-disk format, occlusion that cooperation removes,
interacting traffic. Files are read back with pypcd4 / pyyaml and the dataset reader."""

import hashlib
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import yaml
from shapely.geometry import Polygon

from riskmm.cli import main
from riskmm.data import load_vector_map, read_frame, read_points
from riskmm.data.synth import (
    SensorConfig,
    SynthConfig,
    Traffic,
    build_network,
    generate_dataset,
    occlusion_stats,
    scene_plan,
)
from riskmm.data.synth.scene import simulate_scene
from riskmm.data.synth.traffic import VEHICLE_TYPES

SMALL = SynthConfig(
    duration_s=3.0,
    warmup_s=4.0,
    cav_lidar=SensorConfig(beams=8, azimuths=256),
    infra_lidar=SensorConfig(beams=8, fov_deg=(-40.0, 5.0), azimuths=256),
)


def tree_digest(root: Path) -> dict[str, str]:
    return {
        str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


@pytest.fixture(scope="module")
def small_set(tmp_path_factory):
    root = tmp_path_factory.mktemp("synth_a")
    generate_dataset(root, 2, seed=7, config=SMALL, progress=False)
    return root


@pytest.fixture(scope="module")
def occlusion_set(tmp_path_factory):
    """Default sensors (32 beams x 1024 azimuths), one scene of each kind, 5 s."""
    root = tmp_path_factory.mktemp("synth_occ")
    cfg = SynthConfig(duration_s=5.0, warmup_s=8.0)
    generate_dataset(root, 3, seed=11, config=cfg, progress=False)
    return root


def test_same_seed_gives_byte_identical_files(small_set, tmp_path):
    generate_dataset(tmp_path / "b", 2, seed=7, config=SMALL, progress=False)
    a, b = tree_digest(small_set), tree_digest(tmp_path / "b")
    assert len(a) > 50 and a == b
    generate_dataset(tmp_path / "c", 1, seed=8, config=SMALL, progress=False)
    c = tree_digest(tmp_path / "c")
    assert not set(a.items()) & set(c.items())  # another seed: no file alike


def test_parallel_workers_give_the_same_files(small_set, tmp_path):
    generate_dataset(tmp_path / "p", 2, seed=7, config=SMALL, workers=2, progress=False)
    assert tree_digest(tmp_path / "p") == tree_digest(small_set)


def test_layout_and_yaml_format(small_set):
    scenarios = sorted(p for p in small_set.glob("*/*") if p.is_dir())
    assert len(scenarios) == 2
    for scen in scenarios:
        assert scen.parent.name in ("train", "validate", "test")
        assert (scen / "map.pkl").is_file()
        agents = sorted(int(p.name) for p in scen.iterdir() if p.is_dir())
        assert agents == [-2, -1, 1, 2]
        for a in agents:
            stamps = sorted(int(p.stem) for p in (scen / str(a)).glob("*.yaml"))
            assert stamps == list(range(0, 31, 5))  # 3 s at 2 Hz, raw 10 Hz numbering
            assert [p.name for p in sorted((scen / str(a)).glob("*.yaml"))][:2] == [
                "000000.yaml",
                "000005.yaml",
            ]
            for ts in stamps:
                assert (scen / str(a) / f"{ts:06d}.pcd").is_file()
        data = yaml.safe_load((scen / "1" / "000005.yaml").read_text())
        assert list(data) == ["lidar_pose", "vehicles"]
        assert len(data["lidar_pose"]) == 6
        sizes = {t[0]: t[1:4] for t in VEHICLE_TYPES}
        for tid, v in data["vehicles"].items():
            assert isinstance(tid, int) and tid != 1  # the ego is not in its own labels
            assert set(v) == {"location", "angle", "extent", "center", "obj_type"}
            assert -180.0 <= v["angle"][1] <= 180.0 and v["angle"][0] == v["angle"][2] == 0.0
            assert v["location"][2] == 0.0 and v["center"][2] == v["extent"][2]  # box on ground
            if v["obj_type"] in sizes:  # half extents: twice is within the type's full size
                (l0, l1), (w0, w1), (h0, h1) = sizes[v["obj_type"]]
                ln, wd, ht = (2 * e for e in v["extent"])
                assert l0 - 1e-5 <= ln <= l1 + 1e-5 and w0 - 1e-5 <= wd <= w1 + 1e-5
                assert h0 - 1e-5 <= ht <= h1 + 1e-5


def test_angles_are_degrees_and_cav_pose_matches_its_label(small_set):
    scen = sorted(p for p in small_set.glob("*/*") if p.is_dir())[0]
    for ts in (0, 15, 30):
        for cav in (1, 2):
            own = yaml.safe_load((scen / str(cav) / f"{ts:06d}.yaml").read_text())["lidar_pose"]
            # Another agent labels the CAV with track id == agent id at the same place / heading.
            seen = [
                yaml.safe_load((scen / str(a) / f"{ts:06d}.yaml").read_text())["vehicles"]
                for a in (-1, -2, 3 - cav)
            ]
            label = next(v[cav] for v in seen if cav in v)
            assert math.isclose(own[0], label["location"][0], abs_tol=1e-5)
            assert math.isclose(own[1], label["location"][1], abs_tol=1e-5)
            assert math.isclose(own[4], label["angle"][1], abs_tol=1e-5)  # yaw, in degrees
            frame = read_frame(scen / str(cav) / f"{ts:06d}.yaml")
            assert math.isclose(
                math.atan2(frame.lidar_to_world[1, 0], frame.lidar_to_world[0, 0]),
                math.radians(own[4]),
                abs_tol=1e-6,
            )
            assert own[2] > 2 * label["extent"][2]  # mounted on the roof


def test_pcd_files_are_binary_xyzi_and_in_the_sensor_frame(small_set):
    from pypcd4 import PointCloud

    scen = sorted(p for p in small_set.glob("*/*") if p.is_dir())[1]
    for a in (1, -1):
        path = scen / str(a) / "000010.pcd"
        header = path.read_bytes()[:400].decode("latin1")
        assert "FIELDS x y z intensity" in header and "DATA binary\n" in header
        pc = PointCloud.from_path(path)
        pts = pc.numpy(("x", "y", "z", "intensity"))
        assert pts.shape[0] > 500 and pts.dtype == np.float32
        np.testing.assert_array_equal(read_points(path), pts)
        assert np.all((pts[:, 3] >= 0) & (pts[:, 3] <= 1))
        frame = read_frame(path.with_suffix(".yaml"))
        t = frame.lidar_to_world
        world = pts[:, :3].astype(np.float64) @ t[:3, :3].T + t[:3, 3]
        # Sensor-frame clouds: in the world most points are ground returns at z = 0 (noise 2 cm).
        assert np.median(np.abs(world[:, 2])) < 0.1
        assert np.abs(pts[:, 2]).max() > 0.5  # ... and in the sensor frame they are not


def test_map_pickle_loads_with_the_reader(small_set):
    for scen in sorted(p for p in small_set.glob("*/*") if p.is_dir()):
        vmap = load_vector_map(scen / "map.pkl")
        assert len(vmap.lanes) >= 12 and vmap.crosswalks and vmap.road_lines
        assert vmap.duplicate_keys == 0 and vmap.dynamic_states is None
        for ln in vmap.lanes:
            assert ln.polyline.shape[1] == 3 and len(ln.polyline) >= 2
            assert ln.lane_id == -1 and ln.type == 1
            # Every entry / exit name resolves to a lane of the map.
            assert len(vmap.successors(ln)) == len(ln.exit_lanes)
            assert len(vmap.predecessors(ln)) == len(ln.entry_lanes)
        # The graph is connected: every lane that leads somewhere leads to a lane listing it back.
        for ln in vmap.lanes:
            for nxt in vmap.successors(ln):
                assert ln.name in nxt.entry_lanes
                np.testing.assert_allclose(ln.polyline[-1], nxt.polyline[0], atol=1e-6)


def test_occlusion_exists_and_cooperation_removes_it(occlusion_set):
    st = occlusion_stats(occlusion_set)
    frac = st["fraction"]
    print(
        f"\nGT vehicles within 50 m of an ego CAV: {int(st['vehicles'])}, without ego-LiDAR points:"
        f" {int(st['no_ego_points'])}, of those with points from another agent: "
        f"{int(st['seen_by_others_only'])} -> fraction {frac:.3f}"
    )
    assert st["vehicles"] > 200
    assert frac > 0.05


def test_traffic_interacts_without_collisions():
    """Vehicles brake and wait (speed drops to ~0 and recovers) and never overlap (shapely)."""
    stopped_then_moved = 0
    for kind, seed in (("crossroad", 1), ("t_junction", 2), ("roundabout", 3)):
        rng = np.random.default_rng(seed)
        traffic = Traffic(build_network(kind, rng), rng)
        speeds: dict[int, list[float]] = {}
        for step in range(250):
            traffic.step()
            for v in traffic.vehicles:
                speeds.setdefault(v.track_id, []).append(v.v)
            if step % 5:
                continue
            # Vehicles (moving and parked) never overlap each other or a pedestrian; pedestrians
            # may brush past each other (they are not modelled as avoiding one another).
            boxes = traffic.objects()
            is_ped = [o.obj_type == "Pedestrian" for o in boxes]
            polys = []
            for o in boxes:
                c, s = math.cos(o.yaw), math.sin(o.yaw)
                corners = np.array([[1, 1], [1, -1], [-1, -1], [-1, 1]]) * [
                    o.length / 2,
                    o.width / 2,
                ]
                polys.append(Polygon(corners @ np.array([[c, s], [-s, c]]) + [o.x, o.y]))
            for i in range(len(polys)):
                for j in range(i + 1, len(polys)):
                    if is_ped[i] and is_ped[j]:
                        continue
                    assert polys[i].intersection(polys[j]).area < 0.05, (kind, step)
        for sp in speeds.values():
            sp = np.array(sp)
            low = np.flatnonzero(sp < 0.2)
            if len(low) and sp[: low[0]].max(initial=0) > 3.0 and sp[low[-1] :].max() > 3.0:
                stopped_then_moved += 1
    assert stopped_then_moved >= 5


def test_ego_cav_drives_over_the_sample_futures():
    """CAVs are picked from a preview of the recording window, so the ego (CAV 1) moves: over the
    3 s future of every key frame with a full 2 s history, the median displacement is > 5 m and
    few samples stand still (before: about half moved < 1 m)."""
    cfg = SynthConfig()
    disp = []
    for i, _, _, kind in scene_plan(6, 0, cfg):
        sim = simulate_scene(kind, 0, i, cfg)
        pos = {ts: {o.track_id: (o.x, o.y) for o in objs} for ts, objs in sim.frames}
        last = max(pos)
        for t in range(20, last - 30 + 1, 5):
            disp.append(math.dist(pos[t][1], pos[t + 30][1]))
    disp = np.array(disp)
    print(f"\nego 3 s displacement: median {np.median(disp):.1f} m, <1 m {np.mean(disp < 1):.2f}")
    assert len(disp) == 6 * 21
    assert np.median(disp) > 5.0
    assert np.mean(disp < 1.0) < 0.15


def test_minor_road_is_not_starved_by_a_standing_major_road_vehicle():
    """T-junction: a stem vehicle waiting at its line gets to go within a bounded time (the gap
    rule and the waiting cap), instead of waiting behind main-road queues for the whole run."""
    longest = []
    for seed in (1, 2, 5):
        rng = np.random.default_rng(seed)
        traffic = Traffic(build_network("t_junction", rng), rng)
        waited: dict[int, int] = {}
        worst = 0
        for _ in range(450):
            traffic.step()
            for v in traffic.vehicles:
                r = traffic.net.routes[v.route]
                at_line = v.entered is None and v.arrived is not None and r.priority == 0
                waited[v.track_id] = waited.get(v.track_id, 0) + 1 if at_line else 0
                worst = max(worst, waited[v.track_id])
        longest.append(worst * 0.1)
    assert max(longest) < 30.0, longest


def test_scene_plan_splits_and_bad_input(tmp_path):
    plan = scene_plan(20, 0, SynthConfig())
    splits = [p[1] for p in plan]
    assert splits.count("validate") == 3 and splits.count("test") == 3
    assert len({p[2] for p in plan}) == 20 and {p[3] for p in plan} == {
        "crossroad",
        "t_junction",
        "roundabout",
    }
    with pytest.raises(ValueError, match="num_scenes"):
        scene_plan(0, 0, SynthConfig())
    with pytest.raises(ValueError, match="seed"):
        scene_plan(2, -1, SynthConfig())
    with pytest.raises(ValueError, match="kinds"):
        scene_plan(2, 0, SynthConfig(kinds=("highway",)))
    with pytest.raises(ValueError, match="split"):
        scene_plan(2, 0, SynthConfig(split=(1.0, -1.0, 0.0)))
    with pytest.raises(ValueError, match="duration_s"):
        scene_plan(2, 0, SynthConfig(duration_s=0.0))
    with pytest.raises(ValueError, match="workers"):
        generate_dataset("/nonexistent", 1, workers=0)
    with pytest.raises(ValueError, match="num_azimuths"):
        generate_dataset(
            tmp_path, 1, config=replace(SMALL, cav_lidar=SensorConfig(azimuths=0)), progress=False
        )


def test_cli_writes_a_set(tmp_path, capsys):
    rc = main(
        [
            "synth",
            "--out",
            str(tmp_path),
            "--scenes",
            "1",
            "--seed",
            "3",
            "--duration",
            "1",
            "--warmup",
            "1",
            "--beams",
            "4",
            "--azimuths",
            "64",
            "--kinds",
            "roundabout",
            "--no-progress",
        ]
    )
    assert rc == 0
    assert "wrote 1 scenes" in capsys.readouterr().out
    scen = next(tmp_path.glob("*/*roundabout"))
    assert sorted(p.name for p in (scen / "-1").iterdir()) == [
        "000000.pcd",
        "000000.yaml",
        "000005.pcd",
        "000005.yaml",
        "000010.pcd",
        "000010.yaml",
    ]
    assert main(["synth", "--out", str(tmp_path), "--scenes", "0", "--no-progress"]) == 2


def test_out_dir_must_be_empty_unless_overwrite(tmp_path):
    cfg = replace(SMALL, duration_s=0.5, warmup_s=0.5)
    root = tmp_path / "set"
    generate_dataset(root, 2, seed=1, config=cfg, progress=False)
    before = tree_digest(root)
    with pytest.raises(FileExistsError, match="out_dir"):
        generate_dataset(root, 1, seed=1, config=cfg, progress=False)
    assert tree_digest(root) == before  # nothing touched
    # A different split / fewer scenes: the old scenes are gone, none is in two splits.
    generate_dataset(
        root, 1, seed=1, config=replace(cfg, split=(0.0, 0.0, 1.0)), progress=False, overwrite=True
    )
    scenes = sorted(str(p.relative_to(root)) for p in root.glob("*/*") if p.is_dir())
    assert scenes == ["test/synth_1_0000_crossroad"]
    # A set from before the marker file: recognised by its names and layout.
    (root / "test" / "synth_1_0000_crossroad" / ".riskmm_synth").unlink()
    generate_dataset(root, 1, seed=2, config=cfg, progress=False, overwrite=True)
    assert [p.name for p in root.glob("*/*")] == ["synth_2_0000_crossroad"]
    # Foreign files are never deleted: overwrite refuses.
    (root / "notes.txt").write_text("mine")
    with pytest.raises(FileExistsError, match="notes.txt"):
        generate_dataset(root, 1, seed=1, config=cfg, progress=False, overwrite=True)
    assert (root / "notes.txt").read_text() == "mine"
    assert [p.name for p in root.glob("*/*")] == ["synth_2_0000_crossroad"]  # nothing removed
    assert main(["synth", "--out", str(root), "--scenes", "1", "--no-progress"]) == 2


def test_cli_overwrite_and_raw_frames(tmp_path):
    args = ["synth", "--out", str(tmp_path), "--scenes", "1", "--duration", "1", "--warmup", "1"]
    args += ["--beams", "4", "--azimuths", "64", "--kinds", "t_junction", "--no-progress"]
    assert main(args) == 0
    assert main(args) == 2  # not empty
    assert main([*args, "--overwrite", "--raw-frames"]) == 0
    scen = next(tmp_path.glob("*/*t_junction"))
    stamps = sorted(int(p.stem) for p in (scen / "1").glob("*.yaml"))
    assert stamps == list(range(11))  # every raw 10 Hz frame
    assert all((scen / "1" / f"{ts:06d}.pcd").is_file() for ts in stamps)


def test_raw_frames_make_a_100ms_delay_pick_the_previous_raw_frame(tmp_path):
    from riskmm.data import SampleConfig, V2XSampleDataset

    cfg = replace(SMALL, duration_s=1.0, raw_frames=True, split=(1.0, 0.0, 0.0))
    generate_dataset(tmp_path, 1, seed=4, config=cfg, progress=False)
    scen = next(tmp_path.glob("train/*"))
    sc = dict(history=2, future=1, comm_range=500.0)
    ds0 = V2XSampleDataset(tmp_path, "train", SampleConfig(**sc))
    ds1 = V2XSampleDataset(tmp_path, "train", SampleConfig(**sc, delay_ms=100.0))
    assert len(ds0) == len(ds1) == 1  # t = 5 (history t, t - 5; future t + 5)
    s0, s1 = ds0[0], ds1[0]
    t = s1["timestamp"]
    assert t == 5 and s1["agent_ids"].tolist() == s0["agent_ids"].tolist()
    assert len(s1["agent_ids"]) == 4
    ego_T = read_frame(scen / "1" / f"{t:06d}.yaml").lidar_to_world
    for ai, aid in enumerate(s1["agent_ids"].tolist()):
        sent = t if ai == 0 else t - 1  # 100 ms = one raw step
        assert s1["agent_time_offset"][ai, 0].item() == pytest.approx((t - sent) * 0.1)
        own = read_frame(scen / str(aid) / f"{sent:06d}.yaml").lidar_to_world
        np.testing.assert_allclose(
            s1["agent_to_ego"][ai].numpy(), np.linalg.inv(ego_T) @ own, atol=1e-4
        )
    assert s0["agent_time_offset"][:, 0].abs().max().item() == 0.0


def test_occlusion_stats_max_frames_counts_in_total(small_set, tmp_path):
    import shutil

    first = sorted(p for p in small_set.glob("*/*") if p.is_dir())[0]
    shutil.copytree(first, tmp_path / first.parent.name / first.name)
    # Each scene has 7 key frames: max_frames=7 is exactly the first scene (not 7 per scene).
    assert occlusion_stats(small_set, max_frames=7) == occlusion_stats(tmp_path)
    assert occlusion_stats(small_set)["vehicles"] > occlusion_stats(tmp_path)["vehicles"]
