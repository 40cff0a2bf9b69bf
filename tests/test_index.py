"""The frame index (riskmm.data.index): samples identical with and without it, invalidation on
file changes, corrupt cache files, read-only data, disabling it; the fast YAML subset parser and
the scandir discovery it relies on."""

from __future__ import annotations

import math
import os
import random
import shutil
import time
import warnings
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml

import riskmm.data.index as index_mod
import riskmm.data.sample as sample_mod
from riskmm.data import (
    Agent,
    DataError,
    SampleConfig,
    Scenario,
    V2XSampleDataset,
    discover,
    read_frame,
    write_frame,
    write_points,
)
from riskmm.data.frame_io import _fast_yaml, _YamlLoader, frame_table
from riskmm.data.index import CACHE_NAME, ENV_VAR, parse_agent, parse_agents
from riskmm.data.v2xpnp import find_map

CFG = SampleConfig(history=2, future=2, map_resolution=3.2, map_max_distance=10.0)
PAST = time.time() - 1000.0  # file times well before any scan (not "racy")


def _write_scene(root: Path, name: str, seed: int) -> None:
    """3 agents (CAV 1 and infrastructure -1 at 2 Hz, CAV 2 at 10 Hz), 9 key frames, 4 moving
    objects, tiny clouds; no map (an empty one is used)."""
    rng = np.random.default_rng(seed)
    d = root / "train" / name
    for ts in range(0, 41):
        tsec = ts * 0.1
        objs = {
            10 + k: {
                "location": [float(8.0 * tsec + 5 * k), float(1.5 * k), 0.8],
                "angle": [0.0, float(10.0 * k), 0.0],
                "extent": [2.2, 0.9, 0.8],
                **({"center": [0.0, 0.0, 0.1]} if k % 2 else {}),
                "obj_type": ("Car", "Bus", "Pedestrian", "Van")[k],
            }
            for k in range(4)
        }
        poses = {1: [8.0 * tsec, 0.0, 1.9, 0.0, 0.0, 0.0], 2: [8.0 * tsec - 10, 3.5, 1.9, 0, 0, 0]}
        poses[-1] = [20.0, 10.0, 5.0, 0.0, -90.0, 0.0]
        for aid, pose in poses.items():
            if ts % 5 and aid != 2:
                continue
            stem = d / str(aid) / f"{ts:06d}"
            write_frame(stem.with_suffix(".yaml"), pose, objs)
            pts = rng.uniform([-20, -20, -1], [20, 20, 1], (16, 3))
            pts = np.concatenate([pts, rng.uniform(0, 1, (16, 1))], 1)
            write_points(stem.with_suffix(".bin"), pts)


def _age(root: Path, t: float = PAST) -> None:
    for p in root.rglob("*"):
        os.utime(p, (t, t))


@pytest.fixture(scope="module")
def data(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("index_data")
    _write_scene(root, "scene_a", 0)
    _write_scene(root, "scene_b", 1)
    _age(root)
    return root


@pytest.fixture
def root(data, tmp_path, monkeypatch) -> Path:
    """A fresh copy of the data (file times kept), and a private user cache folder."""
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    monkeypatch.delenv(ENV_VAR, raising=False)
    r = tmp_path / "data"
    shutil.copytree(data, r)
    for p in r.rglob(CACHE_NAME):
        p.unlink()
    return r


def _caches(root: Path) -> list[Path]:
    return sorted(root.rglob(CACHE_NAME))


def _count_parses(monkeypatch) -> list[int]:
    """Counts the agents parsed by the index (parse_agent calls, serial at this size)."""
    calls: list[int] = []
    real = index_mod.parse_agent

    def counting(items):
        calls.append(len(items))
        return real(items)

    monkeypatch.setattr(index_mod, "parse_agent", counting)
    return calls


def _samples(ds) -> list[dict]:
    return [ds[i] for i in range(len(ds))]


def _assert_same(a: list[dict], b: list[dict]) -> None:
    assert len(a) == len(b)
    for sa, sb in zip(a, b, strict=True):
        assert sa.keys() == sb.keys()
        for k in sa:
            if isinstance(sa[k], torch.Tensor):
                assert sa[k].dtype == sb[k].dtype and sa[k].shape == sb[k].shape, k
                assert sa[k].numpy().tobytes() == sb[k].numpy().tobytes(), k
            else:
                assert sa[k] == sb[k], k


def _build(root, cfg=CFG, **kw):
    index_mod._ALIVE.clear()  # what files give (not what an earlier dataset still holds)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # "no vector map"
        return V2XSampleDataset(root, "train", cfg, **kw)


# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("delay_ms", [0, 300])
def test_samples_identical_with_and_without_the_cache(root, monkeypatch, delay_ms):
    cfg = replace(CFG, delay_ms=delay_ms, pos_noise_std=0.5, heading_noise_std=1.0)
    plain = _build(root, cfg, index_cache=False)
    assert not _caches(root)
    assert all(af._parsed is None for sc in plain.scenes for af in sc.frames.values())
    ref = _samples(plain)
    assert len(ref) == 2 * 6  # key frames 5 .. 30 of each scene's CAV 1
    calls = _count_parses(monkeypatch)
    first = _build(root, cfg)
    assert len(calls) == 6 and len(_caches(root)) == 2  # 2 scenes x 3 agents parsed, written
    calls.clear()
    monkeypatch.setattr(sample_mod, "read_frame", None)  # nothing may parse a YAML now
    second = _build(root, cfg)
    assert calls == []
    assert first.index == second.index == plain.index
    _assert_same(_samples(first), ref)
    _assert_same(_samples(second), ref)


@pytest.mark.filterwarnings("ignore:.*no vector map")
def test_bad_files_are_reported_the_same(root, monkeypatch):
    (root / "train/scene_a/-1/000015.yaml").write_text("lidar_pose: [1, 2,\n")  # a key frame
    (root / "train/scene_b/2/000013.yaml").write_text("no: pose\n")  # raw, read with a delay
    _age(root)
    cfg = replace(CFG, skip_bad=True, delay_ms=200)
    results = []
    for kw in ({"index_cache": False}, {}, {}):
        with pytest.warns(UserWarning, match="skipped 2 bad frame files") as rec:
            ds = V2XSampleDataset(root, "train", cfg, **kw)
        msgs = sorted(str(w.message) for w in rec if "bad frame" in str(w.message))
        results.append((ds.index, msgs, _samples(ds)))
    assert len(_caches(root)) == 2
    for index, msgs, samples in results[1:]:
        assert index == results[0][0] and msgs == results[0][1]
        _assert_same(samples, results[0][2])
    for kw in ({"index_cache": False}, {}):
        with pytest.raises(DataError, match=r"scene_a/-1/000015.yaml: corrupt frame yaml"):
            _build(root, **kw)


def test_moved_data_keeps_its_cache_and_names_the_new_files(root, tmp_path, monkeypatch):
    (root / "train/scene_a/-1/000015.yaml").write_text("lidar_pose: [1, 2,\n")
    _age(root)
    with pytest.raises(DataError):
        _build(root)
    ref = _samples(_build(root, replace(CFG, skip_bad=True)))
    moved = tmp_path / "moved"
    shutil.copytree(root, moved)  # times kept: the cache files stay valid
    calls = _count_parses(monkeypatch)
    with pytest.raises(DataError, match=str(moved / "train/scene_a/-1/000015.yaml")):
        _build(moved)
    _assert_same(_samples(_build(moved, replace(CFG, skip_bad=True))), ref)
    assert calls == []


@pytest.mark.parametrize("change", ["touch", "edit", "add", "remove"])
def test_changed_files_invalidate(root, monkeypatch, change):
    _build(root)  # the caches
    assert len(_caches(root)) == 2
    agent = root / "train/scene_a/1"
    if change == "touch":
        os.utime(agent / "000010.yaml", (PAST + 10, PAST + 10))
    elif change == "edit":  # same size, new time: another object position
        p = agent / "000020.yaml"
        text = p.read_text()
        p.write_text(text.replace("location: [", "location: [1", 1).replace(", 0.8]", ", 0.]", 1))
        assert len(p.read_text()) == len(text)
        os.utime(p, (PAST, PAST + 5))
    elif change == "add":  # one more key frame of every agent: one more sample
        for a in ("1", "2", "-1"):
            for suffix in (".yaml", ".bin"):
                shutil.copy(
                    root / "train/scene_a" / a / f"000040{suffix}",
                    agent.parent / a / f"000045{suffix}",
                )
        _age(agent.parent)
    else:  # CAV 1's last key frame gone: one sample fewer
        (agent / "000040.yaml").unlink()
        (agent / "000040.bin").unlink()
    calls = _count_parses(monkeypatch)
    ds = _build(root)
    assert len(calls) == 3  # scene_a's three agents, not scene_b's
    ref = _build(root, index_cache=False)
    assert ds.index == ref.index
    assert len(ds) == 12 + {"add": 1, "remove": -1}.get(change, 0)
    _assert_same(_samples(ds), _samples(ref))
    calls.clear()
    _build(root)  # rewritten: nothing to parse now
    assert calls == []


def test_recently_modified_files_are_not_cached(root, monkeypatch):
    p = root / "train/scene_b/1/000010.yaml"
    os.utime(p, None)  # now: within the racy window
    calls = _count_parses(monkeypatch)
    _build(root)
    _build(root)
    assert len(calls) == 6 + 3  # both scenes, then scene_b again (its cache was not written)
    assert [c.parent.name for c in _caches(root)] == ["scene_a"]


@pytest.mark.parametrize(
    "damage",
    [
        lambda b: b"",
        lambda b: b[: len(b) // 2],
        lambda b: b[:-1] + bytes([b[-1] ^ 1]),  # a payload bit (CRC)
        lambda b: b.replace(b'"version":1', b'"version":9'),
        lambda b: b"RISKMMIX" + b"\xff" * 8 + b"{}",
        lambda b: b"\x80\x04junk" * 100,
    ],
)
def test_a_corrupt_cache_file_is_rebuilt(root, monkeypatch, damage):
    ref = _samples(_build(root))
    cache = root / "train/scene_a" / CACHE_NAME
    cache.write_bytes(damage(cache.read_bytes()))
    calls = _count_parses(monkeypatch)
    _assert_same(_samples(_build(root)), ref)
    assert len(calls) == 3
    calls.clear()
    _build(root)
    assert calls == []  # rewritten whole


def _read_only(monkeypatch, root: Path) -> None:
    """Makes ``root`` read-only: by permissions, and (for root, whom they do not stop) by
    refusing to open files there for writing."""
    for p in [root, *root.rglob("*")]:
        if p.is_dir():
            p.chmod(0o555)
    real_open = open

    def guarded(file, mode="r", *args, **kwargs):
        if any(c in mode for c in "wax+") and Path(file).resolve().is_relative_to(root.resolve()):
            raise PermissionError(13, "Read-only file system", str(file))
        return real_open(file, mode, *args, **kwargs)

    monkeypatch.setattr(index_mod, "open", guarded, raising=False)


def test_read_only_data_uses_the_user_cache(root, tmp_path, monkeypatch):
    ref = _samples(_build(root, index_cache=False))
    _read_only(monkeypatch, root)
    try:
        calls = _count_parses(monkeypatch)
        _assert_same(_samples(_build(root)), ref)
        assert len(calls) == 6 and not _caches(root)
        user = sorted((tmp_path / "xdg" / "riskmm" / "index").iterdir())
        assert len(user) == 2 and all(p.name.endswith(".bin") for p in user)
        calls.clear()
        _assert_same(_samples(_build(root)), ref)
        assert calls == []  # read back from the user cache
        # No writable place at all: built in memory, every time.
        monkeypatch.setenv("XDG_CACHE_HOME", "/proc/riskmm-no-such-dir")
        _assert_same(_samples(_build(root)), ref)
        assert len(calls) == 6
    finally:
        for p in [root, *root.rglob("*")]:
            if p.is_dir():
                p.chmod(0o755)


def test_disabling_the_cache(root, monkeypatch):
    ref = _samples(_build(root, index_cache=False))
    for value in ("0", "false", "OFF", "no"):
        monkeypatch.setenv(ENV_VAR, value)
        ds = _build(root)
        assert all(af._parsed is None for sc in ds.scenes for af in sc.frames.values())
        assert not _caches(root)
    _assert_same(_samples(ds), ref)
    _build(root, index_cache=True)  # the argument wins over the variable
    assert len(_caches(root)) == 2
    monkeypatch.setenv(ENV_VAR, "1")
    calls = _count_parses(monkeypatch)
    _assert_same(_samples(_build(root)), ref)
    assert calls == []


def test_datasets_alive_share_their_index(root, monkeypatch):
    a = _build(root)
    calls = _count_parses(monkeypatch)
    monkeypatch.setattr(index_mod, "read_cache", None)  # neither parsed nor read again
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        b = V2XSampleDataset(root, "train", replace(CFG, delay_ms=100))
    assert calls == []
    pairs = [
        (fa._parsed, fb._parsed)
        for sa, sb in zip(a.scenes, b.scenes, strict=True)
        for fa, fb in zip(sa.frames.values(), sb.frames.values(), strict=True)
    ]
    assert pairs and all(x is y for x, y in pairs)


def test_parallel_parse_equals_serial(data, monkeypatch):
    monkeypatch.setattr(index_mod, "_PARALLEL_MIN_FILES", 0)
    scenarios = discover(data, "train")
    tasks = [
        [(ts, str(p)) for ts, p in a.yaml_paths.items()]
        for sc in scenarios
        for a in sc.agents.values()
    ]
    serial = parse_agents(tasks, workers=1)
    parallel = parse_agents(tasks, workers=2)
    for a, b in zip(serial, parallel, strict=True):
        for attr in (
            "timestamps",
            "lidar_pose",
            "lidar_to_world",
            "offsets",
            "track_ids",
            "boxes",
            "types",
        ):
            assert getattr(a, attr).tobytes() == getattr(b, attr).tobytes()
        assert a.type_names == b.type_names and a.errors == b.errors


def test_index_frames_equal_read_frame(data):
    for sc in discover(data, "train"):
        for agent in sc.agents.values():
            ai = parse_agent(list(agent.yaml_paths.items()))
            for ts, path in agent.yaml_paths.items():
                want, got = read_frame(path), ai.frame(ts)
                assert got.lidar_to_world.tobytes() == want.lidar_to_world.tobytes()
                assert got.lidar_pose.tobytes() == want.lidar_pose.tobytes()
                assert list(got.objects.items()) == list(want.objects.items())
                assert frame_table(path.read_text()) is not None  # the fast path was taken


# ---------------------------------------------------------------------------------------------
# The fast YAML subset: equal to PyYAML wherever it answers


def _same(a, b) -> bool:
    if type(a) is not type(b):
        return False
    if isinstance(a, dict):
        return [(type(k), k) for k in a] == [(type(k), k) for k in b] and all(
            _same(a[k], b[k]) for k in a
        )
    if isinstance(a, list):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b, strict=True))
    if isinstance(a, float):
        return (math.isnan(a) and math.isnan(b)) or (
            a == b and math.copysign(1, a) == math.copysign(1, b)
        )
    return a == b


_ODD = ["yes", "No", "on", "Null", "~", "012", "0x1F", "1_0", ".5", "-.5", "1:30", "2001-12-14"]
_ODD += ["=", "<<", "-", "- x", "a: b", "a:b", "[", "]", ",", "'q'", "#c", "&a", "*a", "{}", "é"]
_PLAIN = ["Car", "Van", "e5", "a.b", "x-y", "_z", "NaN", "inf", "nan", "E", "n", "y", "1e5"]
_PLAIN += ["1.5e3", "+1", "-0", "-0.0", "00.5", "1.", "1.e5", "1.0e-05"]


def _random_doc(rng: random.Random) -> str:
    def tok():
        k = rng.random()
        if k < 0.35:
            return repr(rng.uniform(-1e4, 1e4) * 10 ** rng.randint(-8, 8))
        if k < 0.5:
            return str(rng.randint(-(10**6), 10**6))
        return rng.choice(_ODD) if rng.random() < 0.08 else rng.choice(_PLAIN)

    def flow(d=0):
        items = [
            flow(d + 1) if d < 2 and rng.random() < 0.2 else tok() for _ in range(rng.randint(0, 4))
        ]
        return "[" + rng.choice([", ", ",", " , "]).join(items) + "]"

    def key():
        if rng.random() < 0.1:
            return rng.choice(["on", "012", "1.5", "k k", "- k", ""])
        return rng.choice(["a", "lidar_pose", "vehicles", str(rng.randint(0, 99)), "b.c", "x-1"])

    lines: list[str] = []

    def block(ind, d):
        for _ in range(rng.randint(1, 4)):
            r = rng.random()
            if d < 3 and r < 0.3:
                lines.append(" " * ind + key() + ":")
                block(ind + rng.choice([2, 4]), d + 1)
            elif d < 3 and r < 0.45:
                lines.append(" " * ind + key() + ":")
                s = ind + rng.choice([0, 2])
                for _ in range(rng.randint(1, 3)):
                    q = rng.random()
                    if q < 0.5:
                        lines.append(" " * s + "- " + rng.choice([tok(), flow()]))
                    elif q < 0.75:
                        lines.extend([" " * s + "- - " + tok(), " " * (s + 2) + "- " + tok()])
                    else:
                        lines.extend([" " * s + "- k: " + tok(), " " * (s + 2) + "j: " + flow()])
            elif r < 0.7:
                lines.append(" " * ind + key() + ": " + flow())
            elif r < 0.75:
                lines.append(" " * ind + key() + ":")
            else:
                lines.append(" " * ind + key() + ": " + tok())

    block(0, 0)
    text = "\n".join(lines) + rng.choice(["\n", "", "\n\n"])
    if rng.random() < 0.15:  # a stray character
        i = rng.randrange(len(text))
        text = text[:i] + rng.choice([" ", "\n", ":", "-", "[", "]", ",", "\n  ", "\n-"]) + text[i:]
    return text


def test_fast_yaml_equals_pyyaml():
    rng = random.Random(0)
    fast = 0
    for _ in range(3000):
        text = _random_doc(rng)
        try:
            want, ok = yaml.load(text, Loader=_YamlLoader), True
        except yaml.YAMLError:
            want, ok = None, False
        got = _fast_yaml(text)
        if got is not None:
            fast += 1
            assert ok and _same(got, want), (text, got, want)
    assert fast > 500  # the subset is exercised
    # What write_frame and PyYAML's dump emit, block and flow style, wrapped lines included.
    doc = {
        "lidar_pose": [-14.289470672607422, 0.1, 1e-05, -0.0, 1e20, 3],
        "vehicles": {12: {"angle": [0.0, -92.5, 0.0], "obj_type": "Car", "speed": 3}},
        "extra": {"deep": [[1.0, 2.0], [3.0, [4.0]]], "m": [{"a": 1, "b": [1.5]}]},
    }
    for style in (None, False, True):
        text = yaml.safe_dump(doc, sort_keys=False, default_flow_style=style, width=40)
        if style is not True:  # a flow mapping ({...}) is left to PyYAML
            assert _same(_fast_yaml(text), yaml.load(text, Loader=_YamlLoader)), text
        else:
            assert _fast_yaml(text) is None
    assert _fast_yaml("a:\nb: 1\n") == {"a": None, "b": 1}
    for text in ("a: null\n", "a: yes\n", "a: 012\n", "a: 'x'\n", "a: 1 # c\n", "a: 1\n\nb: 2\n"):
        assert _fast_yaml(text) is None, text  # left to PyYAML


def test_bad_frames_give_read_frames_errors(tmp_path):
    """Outside the subset or invalid: frame_table declines and read_frame decides."""
    cases = {
        "lidar_pose: [1, 2, 3]\n": "expected 6",
        "lidar_pose: [1, 2, 3, 4, 5, .nan]\n": "finite",
        "lidar_pose: [0, 0, 0, 0, 0, 0]\nvehicles:\n  1:\n    location: [1, 2]\n": "no 'angle'",
        "lidar_pose: [0, 0, 0, 0, 0, 0]\nvehicles:\n  1.5:\n    location: [1, 2, 3]\n": "integer",
        "lidar_pose: [0, 0, 0, 0, 0, 0]\nvehicles:\n  1:\n    location: [1, 2, 3]\n"
        "    angle: [0, 0, 0]\n    extent: [1, 0, 1]\n": "half sizes",
        "lidar_pose: [1, 2,\n": "corrupt",
    }
    for i, (text, match) in enumerate(cases.items()):
        p = tmp_path / f"{i}.yaml"
        p.write_text(text)
        assert frame_table(text) is None
        with pytest.raises(DataError, match=match):
            read_frame(p)
        ai = parse_agent([(0, str(p))])
        assert match in ai.error(0, p) and ai.error(0, p).startswith(str(p))


# ---------------------------------------------------------------------------------------------
# Discovery (os.scandir) against the pathlib walk it replaced


def _reference_discover(root: Path, split: str) -> list[Scenario]:
    out = []
    sdir = root / split
    for scen_dir in sorted(p for p in sdir.iterdir() if p.is_dir()):
        agents = {}
        for adir in sorted(p for p in scen_dir.iterdir() if p.is_dir()):
            try:
                aid = int(adir.name)
            except ValueError:
                continue
            if aid == 0:
                continue
            agent = Agent(id=aid, path=adir)
            for y in sorted(adir.glob("*.yaml")):
                try:
                    ts = int(y.stem)
                except ValueError:
                    continue
                cands = (y.with_suffix(s) for s in (".pcd", ".bin"))
                lidar = next((c for c in cands if c.is_file()), None)
                if lidar is not None:
                    agent.yaml_paths[ts] = y
                    agent.lidar_paths[ts] = lidar
            if agent.yaml_paths:
                agents[aid] = agent
        if agents:
            out.append(Scenario(split, scen_dir.name, scen_dir, agents, find_map(root, scen_dir)))
    return out


def test_discovery_matches_the_pathlib_walk(tmp_path):
    t = tmp_path / "odd"
    names = [
        "s1/1/000000.yaml", "s1/1/000000.pcd", "s1/1/5.yaml", "s1/1/000005.yaml", "s1/1/000005.bin",
        "s1/1/5.pcd", "s1/01/000010.yaml", "s1/01/000010.pcd", "s1/-1/.5.yaml", "s1/-1/ 7.yaml",
        "s1/-1/ 7.bin", "s1/-1/+8.yaml", "s1/-1/+8.pcd", "s1/0/1.yaml", "s1/0/1.pcd", "s1/x/1.yaml",
        "s0/2/3.yaml", "s0/2/3.pcd", "s0/2/4.yaml", "s0/2/4.pcd.bak", "s1/map.pkl", "s2/3/9.YAML",
        "s0/2/1_0.yaml", "s0/2/1_0.bin", "s0/2/..yaml", "s0/2/..pcd",
    ]  # fmt: skip
    for rel in names:
        p = t / "train" / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text("x")
    a = t / "train/s0/2"
    (a / "6.yaml").mkdir()
    (a / "6.pcd").write_text("x")
    (a / "7.yaml").write_text("x")
    (a / "7.pcd").mkdir()
    os.symlink(a, t / "train/s0/3")
    os.symlink(a / "3.pcd", a / "8.pcd")
    (a / "8.yaml").write_text("x")
    os.symlink(t / "nowhere", a / "9.pcd")
    (a / "9.yaml").write_text("x")
    (a / "9.bin").write_text("x")

    def key(scs):
        def agent(i, g):
            return i, g.path, list(g.yaml_paths.items()), list(g.lidar_paths.items())

        return [
            (s.split, s.name, s.path, s.map_path, [agent(i, g) for i, g in s.agents.items()])
            for s in scs
        ]

    with pytest.warns(UserWarning, match="without a LiDAR file"):
        got = discover(t, "train", skip_bad=True)
    assert key(got) == key(_reference_discover(t, "train"))
    with pytest.raises(DataError, match="4.yaml: no LiDAR file 4.pcd or .bin beside it"):
        discover(t, "train")


@pytest.mark.parametrize("progress, shown", [(None, False), (True, True), (False, False)])
def test_the_index_progress_bar_follows_the_caller(root, monkeypatch, progress, shown):
    """``V2XSampleDataset(progress=...)``: None shows the bar only for 20+ scenarios to parse (2
    here), True whenever something is parsed, False never (``--no-progress``)."""
    seen = []
    real = index_mod.parse_agents
    monkeypatch.setattr(
        index_mod, "parse_agents", lambda t, w, progress: seen.append(progress) or real(t, w)
    )
    _build(root, progress=progress)
    assert seen == [shown]
