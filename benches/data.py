"""The training-sample builder (riskmm.data.V2XSampleDataset + collate): sample size, build time
against the time of just reading the sample's LiDAR files, and DataLoader throughput with 0, 1
and 2 workers; next to the padded-pillar path it replaced (issue 8: the same samples plus
``voxelize_batch`` + ``pillar_point_features`` into ``[M, 32, 10]``). Writes the "data" section
of RESULTS.md.

    PYTHONPATH=python python benches/data.py [--source synth|fixture] [--scenes 1]

``--startup`` measures only the dataset's start-up instead (construction with and without the
frame index, riskmm.data.index; each in a fresh process) and prints it (RESULTS.md untouched):

    PYTHONPATH=python python benches/data.py --startup [--scenes 30] [--data DIR]
"""

from __future__ import annotations

import argparse
import math
import os
import resource
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _results import machine, write_section  # noqa: E402
from riskmm.data import (  # noqa: E402
    Crosswalk,
    Lane,
    RoadLine,
    SampleConfig,
    V2XSampleDataset,
    VectorMap,
    collate,
    read_points,
    save_vector_map,
    write_frame,
    write_points,
)
from riskmm.data.batching import _keep_freed_memory, _WorkerInit  # noqa: E402


def _lidar_rings(rng: np.random.Generator, height: float, points: int) -> np.ndarray:
    """A spinning LiDAR's pattern over flat ground: 32 beams from -25 to +3 degrees, ground hits
    within 70 m, the other beams on a wall 20 - 70 m away; ``[~points, 4]``."""
    beams, az = 32, max(points // 32, 1)
    elev = np.radians(np.linspace(-25.0, 3.0, beams))[:, None].repeat(az, 1)
    azim = np.linspace(-math.pi, math.pi, az, endpoint=False)[None, :] + rng.normal(
        0, 1e-3, (1, az)
    )
    ground = height / np.tan(np.maximum(-elev, 1e-6))
    wall = rng.uniform(20.0, 70.0, elev.shape)
    r = np.where((elev < 0) & (ground <= 70.0), ground, wall)
    z = np.where((elev < 0) & (ground <= 70.0), -height, r * np.tan(elev))
    pts = np.stack([r * np.cos(azim), r * np.sin(azim), z, rng.uniform(0, 1, r.shape)], -1)
    return pts.reshape(-1, 4)


def write_fixture(root: Path, scenes: int, points: int, seed: int = 0) -> str:
    """Straight-road scenes: 2 CAVs, 2 infrastructure units, 12 vehicles; clouds of ``points``
    points per frame in a spinning LiDAR's ring pattern (binary PCD for CAVs, .bin for
    infrastructure), 2 Hz, 15 s."""
    rng = np.random.default_rng(seed)
    for s in range(scenes):
        d = root / "train" / f"fixture_{s:03d}"
        n_veh = 12
        x0 = rng.uniform(-60, 60, n_veh)
        lane = rng.integers(-1, 2, n_veh) * 3.5
        v = rng.uniform(4, 12, n_veh) * np.sign(lane + 0.1)
        for ts in range(0, 151, 5):
            tsec = ts * 0.1
            xs = x0 + v * tsec
            objs = {
                100 + i: {
                    "location": [float(xs[i]), float(lane[i]), 0.8],
                    "angle": [0.0, 0.0 if v[i] > 0 else 180.0, 0.0],
                    "extent": [2.3, 1.0, 0.8],
                    "obj_type": "Car",
                }
                for i in range(n_veh)
            }
            poses = {
                1: [float(xs[0]), float(lane[0]), 1.9, 0.0, 0.0 if v[0] > 0 else 180.0, 0.0],
                2: [float(xs[1]), float(lane[1]), 1.9, 0.0, 0.0 if v[1] > 0 else 180.0, 0.0],
                -1: [0.0, 12.0, 5.0, 0.0, -90.0, 0.0],
                -2: [30.0, -12.0, 5.0, 0.0, 90.0, 0.0],
            }
            for aid, pose in poses.items():
                pts = _lidar_rings(rng, pose[2], points)
                stem = d / str(aid) / f"{ts:06d}"
                write_frame(stem.with_suffix(".yaml"), pose, objs)
                write_points(stem.with_suffix(".bin" if aid < 0 else ".pcd"), pts)
        line = lambda y: np.array([[-120.0, y, 0.0], [120.0, y, 0.0]])  # noqa: E731
        vm = VectorMap(
            lanes=[Lane(i, -1, line(y), 1) for i, y in enumerate((-3.5, 0.0, 3.5))],
            crosswalks=[
                Crosswalk(10, np.array([[10.0, -6, 0], [14, -6, 0], [14, 6, 0], [10, 6, 0]]))
            ],
            road_lines=[RoadLine(20 + i, line(y), "Solid") for i, y in enumerate((-5.25, 5.25))],
        )
        save_vector_map(vm, d / "map.pkl")
    return f"fixture ({scenes} straight-road scenes, 4 agents, {points} points per cloud)"


def write_synth(root: Path, scenes: int, seed: int = 0, small_lidar: bool = False) -> str:
    from dataclasses import replace

    from riskmm.data.synth import SynthConfig, generate_dataset

    cfg = SynthConfig(split=(1.0, 0.0, 0.0))
    what = "default SynthConfig"
    if small_lidar:  # the frame YAMLs are the same; the clouds cheaper to ray-cast
        cfg = replace(
            cfg,
            cav_lidar=replace(cfg.cav_lidar, beams=16, azimuths=512),
            infra_lidar=replace(cfg.infra_lidar, beams=16, azimuths=512),
        )
        what += " with 16 x 512 LiDARs"
    generate_dataset(root, scenes, seed, config=cfg, progress=False)
    return f"`riskmm synth` ({scenes} scene(s), seed {seed}, {what}, all train)"


# ---------------------------------------------------------------------------------------------
# The padded-pillar path of before issue 8, rebuilt on top of today's samples for comparison


class PaddedPillars(Dataset):
    """Today's sample with its points replaced by what the sample held before issue 8:
    ``pillar_features [M, 32, 10]``, ``pillar_coords [M, 4]`` (cloud, z, y, x),
    ``pillar_num_points [M]`` (``max_voxels`` 32000 per cloud)."""

    def __init__(self, ds: V2XSampleDataset):
        self.ds = ds

    def __len__(self) -> int:
        return len(self.ds)

    def __getitem__(self, i: int) -> dict:
        from riskmm.ops import pillar_point_features, voxelize_batch

        s = self.ds[i]
        cfg = self.ds.cfg
        n_clouds = len(s["agent_ids"]) * cfg.history
        sizes = torch.bincount(s["point_cloud"], minlength=n_clouds).tolist()
        clouds = list(torch.split(s.pop("points"), sizes))
        s.pop("point_cloud")
        kw = dict(voxel_size=cfg.voxel_size, pc_range=cfg.pc_range)
        vox, coords, npts = voxelize_batch(clouds, max_points=32, max_voxels=32000, **kw)
        s["pillar_features"] = pillar_point_features(vox, npts, coords, **kw)
        s["pillar_coords"], s["pillar_num_points"] = coords, npts
        return s


def collate_pillars(samples: list[dict]) -> dict:
    keys = ("pillar_features", "pillar_coords", "pillar_num_points")
    pillars = [{k: s.pop(k) for k in keys} for s in samples]
    for s in samples:  # collate wants the point fields; the pillars travel beside them
        s["points"], s["point_cloud"] = torch.zeros(0, 4), torch.zeros(0, dtype=torch.int64)
    out = collate(samples)
    for k in keys:
        out[k] = torch.cat([p[k] for p in pillars])
    return out


# ---------------------------------------------------------------------------------------------


def nbytes(sample: dict) -> int:
    return sum(v.numel() * v.element_size() for v in sample.values() if torch.is_tensor(v))


def lidar_paths(ds: V2XSampleDataset, i: int) -> list[Path]:
    """The LiDAR files sample i reads (its agents' valid history frames)."""
    s = ds[i]
    si, _, t = ds.index[i]
    agents = ds.scenes[si].scenario.agents
    paths = []
    for a, aid in enumerate(s["agent_ids"].tolist()):
        for k in range(ds.cfg.history):
            if s["agent_hist_valid"][a, k]:
                ts = t - round(float(s["agent_time_offset"][a, k]) / 0.1)
                paths.append(agents[aid].lidar_paths[ts])
    return paths


def per_sample_times(ds, n: int) -> dict[str, list[float]]:
    """Per sample, wall and CPU seconds of: the build (``ds[i]``); reading its LiDAR files and
    holding them (what any builder must do at least); reading them one by one, each dropped
    before the next is read (the allocator then reuses one buffer: a lower bound)."""
    out: dict[str, list[float]] = {}

    def timed(name, fn):
        w, c = time.perf_counter(), time.process_time()
        r = fn()
        out.setdefault(name, []).append(time.perf_counter() - w)
        out.setdefault(name + "_cpu", []).append(time.process_time() - c)
        return r

    for i in range(n):
        paths = lidar_paths(ds, i)
        for p in paths:  # the page cache warm for every timing
            read_points(p)
        timed("read_drop", lambda paths=paths: [len(read_points(p)) for p in paths])
        held = timed("read_hold", lambda paths=paths: [read_points(p) for p in paths])
        del held
        s = timed("build", lambda i=i: ds[i])
        out.setdefault("bytes", []).append(nbytes(s))
        del s
    return out


def _cpu(who) -> float:
    r = resource.getrusage(who)
    return r.ru_utime + r.ru_stime


def throughput(ds, workers: int, batch: int, passes: int, collate_fn) -> tuple[float, float]:
    """Samples per second over ``passes`` epochs (worker start-up and the first batch
    excluded), and CPU seconds per sample of all processes together (main and workers, start-up
    included: a machine-independent view of the cost when other jobs hold the cores)."""
    kw = {}
    if workers:  # as make_loader sets them up
        kw = dict(persistent_workers=True, multiprocessing_context="fork")
        kw["worker_init_fn"] = _WorkerInit(None)
    cpu0 = _cpu(resource.RUSAGE_SELF) + _cpu(resource.RUSAGE_CHILDREN)
    loader = DataLoader(ds, batch_size=batch, num_workers=workers, collate_fn=collate_fn, **kw)
    it = iter(loader)
    first = len(next(it)["index"])
    n = 0
    t0 = time.perf_counter()
    for p in range(passes):
        for b in it if p == 0 else loader:
            n += len(b["index"])
    secs = time.perf_counter() - t0
    if workers:
        it._shutdown_workers()  # joined, so their CPU time is counted in RUSAGE_CHILDREN
    del it, loader
    cpu = _cpu(resource.RUSAGE_SELF) + _cpu(resource.RUSAGE_CHILDREN) - cpu0
    return n / secs, cpu / (n + first)


# ---------------------------------------------------------------------------------------------
# Start-up: building the dataset, with and without the frame index (riskmm.data.index)

_STARTUP_CHILD = r"""
import json, resource, sys, time
t0 = time.perf_counter()
from riskmm.data import SampleConfig, V2XSampleDataset
t_import = time.perf_counter() - t0
root, mode = sys.argv[1], sys.argv[2]
cfg = SampleConfig(delay_ms=300, pos_noise_std=0.2) if mode == "other" else SampleConfig()
cpu = lambda who: sum(resource.getrusage(who)[:2])
c0 = cpu(resource.RUSAGE_SELF)
t0 = time.perf_counter()
ds = V2XSampleDataset(root, "train", cfg, index_cache=mode != "off")
wall = time.perf_counter() - t0
print(json.dumps({"n": len(ds), "wall": wall, "cpu": cpu(resource.RUSAGE_SELF) - c0,
                  "cpu_workers": cpu(resource.RUSAGE_CHILDREN), "import": t_import}))
"""


def startup(root: Path, what: str) -> None:
    """Prints the construction time of ``V2XSampleDataset(root, "train")`` (fresh process each:
    what each torchrun rank and sweep setting pays): without the index, then the first build of
    the index (every frame YAML parsed, cache files written), then with the cache, then with the
    cache and another SampleConfig (as a sweep setting)."""
    import glob
    import json
    import subprocess

    from riskmm.data.index import CACHE_NAME, RACY_NS

    yamls = glob.glob(os.path.join(root, "train", "*", "*", "*.yaml"))
    for p in glob.glob(os.path.join(root, "train", "*", CACHE_NAME)):
        os.unlink(p)
    # Files modified within RACY_NS of the scan are not written to the cache: let them age.
    newest = max(os.stat(p).st_mtime_ns for p in yamls)
    time.sleep(max(0.0, (newest + RACY_NS - time.time_ns()) / 1e9 + 0.1))
    env = dict(os.environ, XDG_CACHE_HOME=tempfile.mkdtemp(prefix="riskmm_bench_xdg_"))
    rows = []
    for mode, label in (
        ("off", "no index (index_cache=False: the YAMLs it needs parsed)"),
        ("on", "first, index built (every YAML parsed, cache files written)"),
        ("on", "second (cache read)"),
        ("on", "third (cache read)"),
        ("other", "cache read, another SampleConfig (delay 300 ms, pose noise)"),
    ):
        out = subprocess.run(
            [sys.executable, "-c", _STARTUP_CHILD, str(root), mode],
            env=env,
            check=True,
            capture_output=True,
            text=True,
        ).stdout
        r = json.loads(out.strip().splitlines()[-1])
        rows.append((label, r))
    n = rows[0][1]["n"]
    cmd = "PYTHONPATH=python python benches/data.py " + " ".join(sys.argv[1:])
    print(f"\n## data: start-up (not written to RESULTS.md)\n\nCommand: `{cmd.strip()}`")
    print(
        f"Machine: {machine()}; load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} "
        f"cores at the end\nData: {what}; {n} samples, {len(yamls)} frame YAMLs "
        f"({len(yamls) / n:.1f} per sample); each construction in a fresh process (the import, "
        f"~{statistics.median(r['import'] for _, r in rows):.1f} s, not counted)\n"
    )
    print("| construction | wall s | ms / sample | CPU s (main + index workers) |")
    print("|---|---:|---:|---:|")
    for label, r in rows:
        cpu = f"{r['cpu']:.2f}" + (f" + {r['cpu_workers']:.2f}" if r["cpu_workers"] else "")
        print(f"| {label} | {r['wall']:.2f} | {1e3 * r['wall'] / r['n']:.2f} | {cpu} |")
    first, second = rows[1][1], rows[2][1]
    print(
        f"\nGoals: first <= 5 ms per sample (got {1e3 * first['wall'] / n:.2f}), second <= 1 ms "
        f"per sample (got {1e3 * second['wall'] / n:.2f})."
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--source", choices=("synth", "fixture"), default="synth")
    ap.add_argument("--scenes", type=int, default=1)
    ap.add_argument("--points", type=int, default=30000, help="points per cloud (fixture)")
    ap.add_argument("--batch", type=int, default=2)
    ap.add_argument("--passes", type=int, default=1, help="epochs per throughput run")
    ap.add_argument("--repeats", type=int, default=3, help="interleaved throughput runs")
    ap.add_argument("--no-padded", action="store_true", help="skip the old padded-pillar path")
    ap.add_argument(
        "--startup", action="store_true", help="only the start-up (dataset construction) section"
    )
    ap.add_argument("--data", type=Path, help="--startup on this existing set (train split)")
    args = ap.parse_args()
    if args.startup:
        if args.data is not None:
            return startup(args.data, f"{args.data} (given)")
        tmp = Path(tempfile.mkdtemp(prefix="riskmm_bench_data_"))
        try:
            scenes = args.scenes if "--scenes" in sys.argv else 30
            startup(tmp, write_synth(tmp, scenes, small_lidar=True))
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
        return
    tmp = Path(tempfile.mkdtemp(prefix="riskmm_bench_data_"))
    try:
        t0 = time.perf_counter()
        if args.source == "synth":
            what = write_synth(tmp, args.scenes)
        else:
            what = write_fixture(tmp, args.scenes, args.points)
        t_write = time.perf_counter() - t0
        ds = V2XSampleDataset(tmp, "train", SampleConfig())
        n = len(ds)
        print(f"{what}: {n} samples, written in {t_write:.1f} s")
        ds[0]  # the map and the frames of the first sample: not part of the timings
        t = per_sample_times(ds, n)
        med = {k: statistics.median(v) for k, v in t.items()}
        ratio = med["build"] / med["read_hold"]
        s0 = ds[0]
        n_points = statistics.median(len(ds[i]["points"]) for i in range(min(n, 5)))
        # From here on every process keeps freed memory, as make_loader's workers do, so the
        # worker rows compare like with like.
        _keep_freed_memory()
        kept = []
        for i in range(n):
            t0 = time.perf_counter()
            ds[i]
            kept.append(time.perf_counter() - t0)
        med["build_kept"] = statistics.median(kept)
        # Repeated and interleaved (0, 1, 2, 0, 1, 2, ...), so that every set-up sees the same
        # mix of the machine's other load; the table gives medians, the ratios their range.
        runs: dict[tuple[str, int], list[tuple[float, float]]] = {}
        for rep in range(args.repeats):
            for workers in (0, 1, 2):
                rate, cpu = throughput(ds, workers, args.batch, args.passes, collate)
                runs.setdefault(("points (today)", workers), []).append((rate, cpu))
                print(
                    f"[{rep}] num_workers={workers}: {rate:.1f} samples/s, {1e3 * cpu:.0f} ms CPU"
                )
        old = None
        if not args.no_padded:
            pp = PaddedPillars(ds)
            pp[0]
            t_old, size_old = [], []
            for i in range(n):
                t0 = time.perf_counter()
                s = pp[i]
                t_old.append(time.perf_counter() - t0)
                size_old.append(nbytes(s))
            old = (statistics.median(t_old), statistics.median(size_old))
            for workers in (0, 2):
                rate, cpu = throughput(pp, workers, args.batch, args.passes, collate_pillars)
                runs.setdefault(("padded pillars (before)", workers), []).append((rate, cpu))
                print(f"padded pillars, num_workers={workers}: {rate:.1f} samples/s")
        mb = med["bytes"] / 1e6
        cmd = "PYTHONPATH=python python benches/data.py " + " ".join(sys.argv[1:])
        # Per repetition, the rate relative to that repetition's 0-worker run.
        rel = {
            key: [r / runs[(key[0], 0)][i][0] for i, (r, _) in enumerate(v)]
            for key, v in runs.items()
        }
        today = {w: rel[("points (today)", w)] for w in (0, 1, 2)}
        base = {w: statistics.median(v) for w, v in today.items()}
        span = (min(today[2]), max(today[2]))
        ms = lambda k: f"{1e3 * med[k]:.1f} ms (CPU {1e3 * med[k + '_cpu']:.1f} ms)"  # noqa: E731
        body = [
            "## data: sample builder",
            "",
            f"Command: `{cmd.strip()}`  ",
            f"Machine: {machine()}; the {os.cpu_count()} cores are shared with other jobs, so "
            "absolute times are noisy (CPU times are given too); ratios come from the same run.  ",
            f"Data: {what}; {n} samples (ego CAV key frames with full history and future), "
            f"default `SampleConfig` ({len(s0['agent_ids'])} agents x 5 history clouds, "
            f"~{n_points / 1e3:.0f}k points per sample inside the voxel grid, 176x100 "
            f"occupancy/flow, map 88x50x5 cells); batch {args.batch}, collate included, "
            f"{args.passes} pass(es) per throughput run.",
            "",
            "| per sample (median over the samples) | value |",
            "|---|---:|",
            f"| size of the tensors | {mb:.1f} MB |",
            f"| build (`dataset[i]`) | {ms('build')} |",
            f"| reading its {len(lidar_paths(ds, 0))} LiDAR files, holding them | "
            f"{ms('read_hold')} |",
            f"| reading them one at a time, each dropped (lower bound) | {ms('read_drop')} |",
            f"| build / read (held) | {ratio:.2f}x (CPU "
            f"{med['build_cpu'] / med['read_hold_cpu']:.2f}x; against the lower bound "
            f"{med['build'] / med['read_drop']:.2f}x) |",
            f"| build, the process keeping freed memory (`make_loader`'s workers) | "
            f"{1e3 * med['build_kept']:.1f} ms ({med['build_kept'] / med['read_hold']:.2f}x "
            "the held read) |",
        ]
        if old is not None:
            body += [
                f"| padded-pillar path (before issue 8): size | {old[1] / 1e6:.1f} MB |",
                f"| padded-pillar path: build | {1e3 * old[0]:.1f} ms "
                f"({old[0] / med['read_hold']:.1f}x the held read) |",
            ]
        body += [
            "",
            "| sample format | num_workers | samples/s | vs 0 workers | CPU ms / sample, all "
            "processes |",
            "|---|---:|---:|---:|---:|",
        ]
        for (kind, w), v in runs.items():
            rate = statistics.median(r for r, _ in v)
            cpu = statistics.median(c for _, c in v)
            lo, hi = min(rel[(kind, w)]), max(rel[(kind, w)])
            ratio_txt = f"{statistics.median(rel[(kind, w)]):.2f}x"
            if len(v) > 1 and w:
                ratio_txt += f" ({lo:.2f} - {hi:.2f})"
            body.append(f"| {kind} | {w} | {rate:.1f} | {ratio_txt} | {1e3 * cpu:.0f} |")
        body += [
            "",
            f"Goals (issue 8): <= 25 MB per sample (got {mb:.1f} MB); build <= 5x the read of "
            f"its clouds (got {ratio:.2f}x wall against the held read); DataLoader workers that "
            f"speed up (2 workers: {base[2]:.2f}x, range {span[0]:.2f} - {span[1]:.2f}x over "
            f"{args.repeats} interleaved repetitions; 1 worker: {base[1]:.2f}x; here, with the "
            f"load average at {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores at the end of "
            "the run: extra processes only speed up where cores are free; the last "
            "column shows what a sample costs in each set-up, so with free cores the rate scales "
            "by about workers x (CPU per sample at 0 workers / CPU per sample with workers)). "
            "The builder is numpy except its LiDAR stage (move, crop, concatenate: one Rust call, "
            "`riskmm._core.move_and_crop`); a batch is collated (numpy, one thread) in "
            "the worker straight into shared memory (no second copy), and workers keep freed "
            "memory for reuse (glibc `mallopt`, as `make_loader` sets them up; in this run the "
            "main process too, so every row has the same allocator). Worker start-up and the "
            "first batch are excluded from samples/s. The padded-pillar rows run today's builder "
            "plus `voxelize_batch` + `pillar_point_features` (max 32 points, 32000 pillars per "
            "cloud), i.e. what the sample held before issue 8.",
        ]
        write_section("data", "\n".join(body))
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    torch.manual_seed(0)
    main()
