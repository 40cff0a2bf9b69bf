"""Voxelisation benchmark, in one run, on

* one 64-beam-like LiDAR sweep (~100k points), and
* a 20-cloud V2X sample (4 agents x 5 history frames), which riskmm voxelises with one batch call
  and the others cloud by cloud (spconv's CPU op takes one cloud):

riskmm's dynamic voxeliser (``voxelize_dynamic`` / ``voxelize_dynamic_batch``: coords + each
point's voxel, no padding; the model's input path) against spconv 2.x's CPU ``PointToVoxel``
(its plain call, and ``generate_voxel_with_id``, which also returns the point -> voxel map that
equals riskmm's), riskmm's padded ``voxelize`` (the path the sample builder used so far), a
vectorised numpy implementation and the torch twins. Outputs are checked identical before timing.

Timing takes turns in blocks of calls (``round_robin``), so slow changes of the load of a shared
machine hit all implementations alike; the medians are compared.

Run: ``PYTHONPATH=python python benches/voxelize.py`` (after ``PROFILE=release
tools/dev_build.sh``); ``--no-write`` prints only.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).parent))
from _results import machine, write_section  # noqa: E402
from riskmm import _core, ops  # noqa: E402

VOXEL_SIZE = (0.4, 0.4, 4.0)
PC_RANGE = (-70.4, -40.0, -3.0, 70.4, 40.0, 1.0)
MAX_POINTS, MAX_VOXELS = 32, 32000
GOAL_NOTE = (
    "Goal (issue 8): dynamic voxelisation >= 5x spconv's PointToVoxel on the one-cloud and the "
    "20-cloud case. Notes on reading the numbers: spconv's CPU op fills its padded buffers with "
    "torch ops, which with torch's default thread count run on OpenMP threads that a loaded "
    "machine slows several times over, so the goal is checked against its fastest row (torch "
    "limited to 1 thread). riskmm's batch is bound by memory traffic (it reads every point once, "
    "16 bytes, and writes an int64 point_voxel, 8 bytes, plus the first-touch page faults of "
    "that output) and uses the pool's threads, which other jobs on a shared machine take from "
    "it (wall above CPU time below means it waited for a core). A parallel numbering of one "
    "cloud was built and dropped: 1.7x slower than the sequential pass at 2 cores "
    "(crates/riskmm_core/src/voxel/dynamic.rs)."
)


def lidar_sweep(rng: np.random.Generator, beams: int = 64, azimuths: int = 1800) -> np.ndarray:
    """A 64-beam-like sweep: ground returns plus random vertical obstacles, range ≤ 100 m."""
    elev = np.deg2rad(np.linspace(-25.0, 3.0, beams))[:, None]
    azim = np.linspace(-np.pi, np.pi, azimuths, endpoint=False)[None, :] + rng.normal(
        0, 1e-3, (beams, azimuths)
    )
    height = 1.9
    ground = np.where(elev < 0, height / np.tan(-np.minimum(elev, -1e-3)), np.inf)
    obstacle = rng.exponential(35.0, (beams, azimuths)) + 2.0
    r = np.minimum(np.minimum(ground, obstacle), 100.0) + rng.normal(0, 0.02, (beams, azimuths))
    keep = (r < 99.0) & (rng.uniform(size=r.shape) > 0.1)  # ~10% dropped returns
    x = r * np.cos(elev) * np.cos(azim)
    y = r * np.cos(elev) * np.sin(azim)
    z = r * np.sin(elev) + height * 0.0
    pts = np.stack([x, y, z, rng.uniform(0, 1, r.shape)], -1)[keep]
    return pts.astype(np.float32)


def numpy_voxelize(points, voxel_size, pc_range, max_points, max_voxels):
    """Vectorised numpy version of the same semantics (what a user would write without spconv)."""
    vs = np.asarray(voxel_size, np.float32)
    lo = np.asarray(pc_range[:3], np.float32)
    hi = np.asarray(pc_range[3:], np.float32)
    grid = np.floor((hi - lo) / vs + np.float32(0.5)).astype(np.int64)
    cell = np.floor((points[:, :3] - lo) / vs)
    ok = np.isfinite(points).all(1) & (cell >= 0).all(1) & (cell < grid).all(1)
    idx = np.nonzero(ok)[0]
    ci = cell[idx].astype(np.int64)
    lin = (ci[:, 2] * grid[1] + ci[:, 1]) * grid[0] + ci[:, 0]
    uniq, first, inv = np.unique(lin, return_index=True, return_inverse=True)
    order = np.argsort(first, kind="stable")
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    vid = rank[inv]
    perm = np.argsort(vid, kind="stable")
    counts = np.bincount(vid, minlength=len(uniq))
    starts = np.cumsum(counts) - counts
    slot = np.empty_like(vid)
    slot[perm] = np.arange(len(vid)) - starts[vid[perm]]
    m = min(len(uniq), max_voxels)
    keep = (vid < m) & (slot < max_points)
    voxels = np.zeros((m, max_points, points.shape[1]), np.float32)
    voxels[vid[keep], slot[keep]] = points[idx[keep]]
    cells = uniq[order[:m]]
    gx, gy = grid[0], grid[1]
    coords = np.stack([cells // (gx * gy), (cells // gx) % gy, cells % gx], 1).astype(np.int32)
    return voxels, coords, np.minimum(counts[:m], max_points).astype(np.int32)


def spconv_generator():
    try:
        from spconv.pytorch.utils import PointToVoxel
    except Exception as e:  # noqa: BLE001
        print(f"spconv unavailable ({e}); its rows are skipped", file=sys.stderr)
        return None
    return PointToVoxel(
        vsize_xyz=list(VOXEL_SIZE),
        coors_range_xyz=list(PC_RANGE),
        num_point_features=4,
        max_num_voxels=MAX_VOXELS,
        max_num_points_per_voxel=MAX_POINTS,
    )


def check_equal(a, b, what):
    for x, y in zip(a, b, strict=True):
        x = x.numpy() if isinstance(x, torch.Tensor) else x
        y = y.numpy() if isinstance(y, torch.Tensor) else y
        if x.shape != y.shape or not np.array_equal(x, y):
            raise AssertionError(f"{what}: outputs differ")


def one_torch_thread(fn):
    """``fn`` run with torch limited to one thread (spconv's CPU op fills its buffers with torch
    ops; on a loaded machine their OpenMP threads cost more than they save)."""

    def run():
        n = torch.get_num_threads()
        torch.set_num_threads(1)
        try:
            return fn()
        finally:
            torch.set_num_threads(n)

    return run


def round_robin(fns: dict, repeat: int, block: int = 5) -> tuple[dict, dict]:
    """Median wall time and median process CPU time (s, all threads) of each ``fns[label]()``.

    The implementations take turns in blocks: one untimed call, then ``block`` timed calls,
    then the next implementation, until each has ``repeat`` timed calls. Turns spread slow
    changes of the machine's load over all of them; blocks keep one implementation's after-effects
    (torch's and OpenMP's worker threads spin for a while after an op returns) out of the next
    one's timings, which a call-by-call alternation does not.
    """
    import statistics
    import time

    wall: dict = {k: [] for k in fns}
    cpu: dict = {k: [] for k in fns}
    while any(len(v) < repeat for v in wall.values()):
        for label, fn in fns.items():
            fn()
            for _ in range(min(block, repeat - len(wall[label]))):
                c0, t0 = time.process_time(), time.perf_counter()
                fn()
                wall[label].append(time.perf_counter() - t0)
                cpu[label].append(time.process_time() - c0)
    med = lambda d: {k: statistics.median(v) for k, v in d.items()}  # noqa: E731
    return med(wall), med(cpu)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--repeat", type=int, default=25)
    parser.add_argument("--no-write", action="store_true", help="print only")
    args = parser.parse_args()
    rng = np.random.default_rng(0)
    grid = dict(voxel_size=VOXEL_SIZE, pc_range=PC_RANGE)
    kw = dict(**grid, max_points=MAX_POINTS, max_voxels=MAX_VOXELS)
    gen = spconv_generator()

    one = lidar_sweep(rng)
    one_t = torch.from_numpy(one)
    clouds = [lidar_sweep(rng, azimuths=1024) for _ in range(20)]
    clouds_t = [torch.from_numpy(c) for c in clouds]

    # Identical outputs first: padded path vs numpy and spconv, dynamic path vs padded coords,
    # spconv's coords and its point -> voxel map, and the twins.
    ours = ops.voxelize(one_t, **kw)
    check_equal(ours, numpy_voxelize(one, *kw.values()), "numpy vs riskmm (one cloud)")
    dyn = ops.voxelize_dynamic(one_t, **grid)
    check_equal(dyn, ops.voxelize_dynamic_torch(one_t, **grid), "dynamic twin (one cloud)")
    check_equal(dyn[:1], ours[1:2], "dynamic vs padded coords (one cloud)")
    if gen is not None:
        check_equal(ours, gen(one_t), "spconv vs riskmm (one cloud)")
        _, sc, _, spv = gen.generate_voxel_with_id(one_t)
        check_equal(dyn, (sc, spv), "spconv generate_voxel_with_id vs dynamic (one cloud)")
    batch = ops.voxelize_batch(clouds_t, **kw)
    dyn_batch = ops.voxelize_dynamic_batch(clouds_t, **grid)
    check_equal(dyn_batch[:1], batch[1:2], "dynamic vs padded coords (batch)")
    m, n0 = 0, 0
    for b, c in enumerate(clouds_t):
        v, crd, n = ops.voxelize(c, **kw)
        check_equal(
            (v, crd), (batch[0][m : m + len(v)], batch[1][m : m + len(v), 1:]), f"batch {b}"
        )
        pv = dyn_batch[1][n0 : n0 + len(c)]
        if gen is not None:
            check_equal((v, crd, n), gen(c), f"spconv vs riskmm (cloud {b})")
            spv = gen.generate_voxel_with_id(c)[3]
            check_equal((torch.where(pv >= 0, pv - m, pv),), (spv,), f"spconv ids (cloud {b})")
        m += len(v)
        n0 += len(c)

    impl = {
        "riskmm `voxelize_dynamic` (Rust)": (
            lambda: ops.voxelize_dynamic(one_t, **grid),
            lambda: ops.voxelize_dynamic_batch(clouds_t, **grid),
        ),
        "riskmm `voxelize` (Rust, padded [M, 32, 4])": (
            lambda: ops.voxelize(one_t, **kw),
            lambda: ops.voxelize_batch(clouds_t, **kw),
        ),
    }
    spconv_rows = []
    if gen is not None:
        spconv_rows = [
            "spconv 2.x PointToVoxel (CPU, padded)",
            "spconv 2.x PointToVoxel (CPU, padded), torch 1 thread",
            "spconv 2.x PointToVoxel.generate_voxel_with_id (CPU), torch 1 thread",
        ]
        impl[spconv_rows[0]] = (lambda: gen(one_t), lambda: [gen(c) for c in clouds_t])
        impl[spconv_rows[1]] = (
            one_torch_thread(lambda: gen(one_t)),
            one_torch_thread(lambda: [gen(c) for c in clouds_t]),
        )
        impl[spconv_rows[2]] = (
            one_torch_thread(lambda: gen.generate_voxel_with_id(one_t)),
            one_torch_thread(lambda: [gen.generate_voxel_with_id(c) for c in clouds_t]),
        )
    impl["numpy (vectorised, padded, same semantics)"] = (
        lambda: numpy_voxelize(one, *kw.values()),
        lambda: [numpy_voxelize(c, *kw.values()) for c in clouds],
    )
    impl["riskmm `voxelize_dynamic_torch` (twin, CPU)"] = (
        lambda: ops.voxelize_dynamic_torch(one_t, **grid),
        lambda: [ops.voxelize_dynamic_torch(c, **grid) for c in clouds_t],
    )
    load0 = os.getloadavg()[0]
    t1, c1 = round_robin({k: f for k, (f, _) in impl.items()}, args.repeat)
    t20, c20 = round_robin({k: f for k, (_, f) in impl.items()}, max(5, args.repeat // 3), 2)
    load1 = os.getloadavg()[0]

    ref = next(iter(impl))
    n20 = sum(len(c) for c in clouds)
    lines = [
        "## Voxelisation (`riskmm.ops.voxelize_dynamic` / `voxelize` and their batch forms)",
        "",
        f"Command: `PYTHONPATH=python python benches/voxelize.py` (after `PROFILE=release "
        f"tools/dev_build.sh`) — {machine()}, riskmm pool {_core.num_threads()} threads.",
        f"Grid {VOXEL_SIZE} m over {PC_RANGE}; padded paths max_points {MAX_POINTS}, max_voxels "
        f"{MAX_VOXELS}. One cloud: {len(one)} points ({len(dyn[0])} voxels). Batch: 20 clouds, "
        f"{n20} points ({len(dyn_batch[0])} voxels); riskmm uses one batch call, the others "
        "loop. The dynamic path returns coords [M, 3|4] and point_voxel [N]; spconv's "
        "`generate_voxel_with_id` returns the same map (checked equal) plus the padded voxels. "
        f"Outputs checked identical before timing. Medians of {args.repeat} (one cloud) / "
        f"{max(5, args.repeat // 3)} (batch) runs, taking turns in blocks; load average "
        f"{load0:.1f} before, {load1:.1f} after.",
        "",
        "| implementation | one cloud: wall ms | × | CPU ms | × | 20 clouds: wall ms | × "
        "| CPU ms | × |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for label in impl:
        cells = []
        for w, c in ((t1, c1), (t20, c20)):
            cells += [
                f"{w[label] * 1e3:.2f}",
                f"{w[label] / w[ref]:.1f}x",
                f"{c[label] * 1e3:.2f}",
                f"{c[label] / c[ref]:.1f}x",
            ]
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    lines += [
        "",
        "× = time / riskmm `voxelize_dynamic` time (how many times faster the dynamic path is). "
        "Wall = latency of the call; CPU = process CPU time over all threads (riskmm uses the "
        "pool's threads, spconv one), which other jobs on a shared machine disturb less.",
        "",
        GOAL_NOTE,
    ]
    if spconv_rows:
        # Against spconv at its fastest here: with torch's default thread count its buffer fills
        # run on OpenMP threads, which a loaded 2-core machine slows several times over.
        b1 = min(spconv_rows, key=t1.get)
        b20 = min(spconv_rows, key=t20.get)
        lines.append(
            f"This run, against spconv's fastest row: {t1[b1] / t1[ref]:.1f}x on one cloud "
            f"({b1}) and {t20[b20] / t20[ref]:.1f}x on 20 clouds ({b20}), wall; CPU time "
            f"{c1[b1] / c1[ref]:.1f}x and {c20[b20] / c20[ref]:.1f}x."
        )
    text = "\n".join(lines)
    print(text)
    if not args.no_write:
        write_section("voxelize", text)


if __name__ == "__main__":
    main()
